//! The `freehand` command line: one file per command group, each with its arguments and its
//! `run`. The work is done by the library; these files parse, print and write files.

pub mod bench;
pub mod calibrate;
pub mod daemon;
pub mod demo;
pub mod digitiser;
pub mod evaluate;
pub mod export;
pub mod reconstruct;
pub mod sensor;
pub mod sensorless;
pub mod seq;
pub mod sim;
pub mod subscribe;
pub mod xbus;

use clap::{Parser, Subcommand};
use freehand::config::Config;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Parser)]
#[command(
    name = "freehand",
    version,
    about = "Acquisition daemon for hybrid freehand 3D ultrasound"
)]
pub struct Cli {
    /// Configuration file (TOML); built-in defaults (config/freehand.toml) when absent.
    #[arg(long, global = true)]
    pub config: Option<PathBuf>,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
    /// Run the daemon: stream the orientation sensor named in the configuration.
    Run(daemon::RunArgs),
    /// Drive the daemon's pipeline from a recording (run --record) or a simulator's session,
    /// publishing the same services.
    Replay(daemon::ReplayArgs),
    /// Run the whole chain on simulated hardware and print what it does.
    Demo(demo::DemoArgs),
    /// The MT9-B orientation sensor.
    #[command(subcommand)]
    Sensor(sensor::SensorCommand),
    /// Xbus protocol tools.
    #[command(subcommand)]
    Xbus(xbus::XbusCommand),
    /// The digitiser's shared-memory RF ring.
    #[command(subcommand)]
    Digitiser(digitiser::DigitiserCommand),
    /// The acquisition simulator.
    #[command(subcommand)]
    Sim(sim::SimCommand),
    /// Sensorless tracking tools.
    #[command(subcommand)]
    Sensorless(sensorless::SensorlessCommand),
    /// Calibration of the orientation sensor: spatial (R_SB) and temporal (lag).
    #[command(subcommand)]
    Calibrate(calibrate::CalibrateCommand),
    /// Export a session (images and poses) as sequence files for 3D Slicer / PLUS.
    Export(export::ExportArgs),
    /// Reconstruct a volume from a session or a sequence file (as PLUS does).
    Reconstruct(reconstruct::ReconstructArgs),
    /// Sequence files (PLUS / 3D Slicer).
    #[command(subcommand)]
    Seq(seq::SeqCommand),
    /// Print what the daemon publishes (iceoryx2) as NDJSON.
    Subscribe(subscribe::SubscribeArgs),
    /// Send the daemon a request: start or end a sweep, or reset.
    Control(subscribe::ControlArgs),
    /// Evaluations against ground truth.
    #[command(subcommand)]
    Evaluate(evaluate::EvaluateCommand),
    /// Latency harnesses.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
}

impl Command {
    /// The demo narrates for a person: only warnings from the log unless a configuration asks
    /// otherwise.
    pub fn log_level<'a>(&self, config: &'a Config, configured: bool) -> &'a str {
        match self {
            // iceoryx2's note that it runs on its default config, and the emulated MT9-B's link
            // closing at the demo's end, are expected.
            Command::Demo(_) if !configured => {
                "warn,iceoryx2_bb_loggers=error,freehand_xbus::port=error"
            }
            _ => config.log.level.as_str(),
        }
    }

    pub fn run(self, config: &Config) -> anyhow::Result<()> {
        match self {
            Command::Run(args) => daemon::run(config, args),
            Command::Replay(args) => daemon::replay(config, args),
            Command::Demo(args) => demo::run(config, args),
            Command::Sensor(c) => sensor::run(config, c),
            Command::Xbus(c) => xbus::run(c),
            Command::Digitiser(c) => digitiser::run(c),
            Command::Sim(c) => sim::run(c),
            Command::Sensorless(c) => sensorless::run(c),
            Command::Calibrate(c) => calibrate::run(c),
            Command::Export(args) => export::run(args),
            Command::Reconstruct(args) => reconstruct::run(args),
            Command::Seq(c) => seq::run(c),
            Command::Evaluate(c) => evaluate::run(c),
            Command::Subscribe(args) => subscribe::run(config, args),
            Command::Bench(c) => bench::run(c),
            Command::Control(args) => subscribe::control(config, args),
        }
    }
}

/// A progress bar of `len` steps of `unit` on stderr when it is a terminal (hidden otherwise).
pub fn progress(len: usize, unit: &str, message: String) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len as u64).with_style(
        indicatif::ProgressStyle::with_template(&format!(
            "  {{msg}} [{{bar:30}}] {{pos}}/{{len}} {unit}, {{eta}} left"
        ))
        .expect("a valid template")
        .progress_chars("=> "),
    );
    bar.set_message(message);
    bar
}

/// Renders a scenario into `dir` with a progress bar on a terminal (nothing when stderr is not
/// one).
pub fn render_session(
    scenario: &freehand::sim::Scenario,
    dir: &std::path::Path,
) -> anyhow::Result<freehand::session_dir::SessionSummary> {
    let bar = progress(
        scenario.frames(),
        "frames",
        format!("rendering {}", scenario.name),
    );
    let summary = freehand::sim::session::run_with_progress(scenario, dir, &mut |done, _| {
        bar.set_position(done as u64)
    })?;
    bar.finish_and_clear();
    Ok(summary)
}

/// Seconds from the command line as a duration (negative: zero).
pub fn secs(s: f64) -> Duration {
    Duration::from_secs_f64(s.max(0.0))
}
