//! `freehand sensor …`: the MT9-B — an emulated device on a pty, and the driver's tools (probe,
//! stream, record, replay).

use super::secs;
use anyhow::{anyhow, bail, Context};
use clap::{Args, Subcommand};
use freehand::capture::serial::{self, SerialRecorder, SharedRecorder};
use freehand::config::{BaudValue, Config};
use freehand::daemon::{runtime, SensorDriver};
use freehand::session_dir::SessionDir;
use freehand::shutdown::Shutdown;
use freehand::xbus::emulator::{self, EmulatorOptions, SensorErrors, StoredSettings};
use freehand::xbus::message::baud_code;
use freehand::xbus::{Event, LinkObserver};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

#[derive(Subcommand)]
pub enum SensorCommand {
    /// Run an emulated MT9-B on a pseudo-terminal and print its path.
    Emulate(EmulateArgs),
    /// Connect, identify and configure the sensor, print what it is, and exit.
    Probe(PortArgs),
    /// Stream samples as NDJSON on stdout.
    Stream {
        #[command(flatten)]
        port: PortArgs,
        /// Stop after this long (default: until interrupted).
        #[arg(long)]
        seconds: Option<f64>,
    },
    /// Record the raw serial stream (with every link event) to a capture file.
    Record {
        #[command(flatten)]
        port: PortArgs,
        /// The capture to write (never overwritten).
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        seconds: Option<f64>,
    },
    /// Replay a serial capture through the same session code; samples as NDJSON on stdout.
    Replay {
        file: PathBuf,
        /// At the recorded pace instead of as fast as possible.
        #[arg(long)]
        realtime: bool,
        /// Print only the summary.
        #[arg(long)]
        quiet: bool,
    },
}

#[derive(Args, Clone)]
pub struct PortArgs {
    /// Serial port (overrides sensor.port).
    #[arg(long)]
    port: Option<PathBuf>,
    /// Baud rate, or "auto" (overrides sensor.baud).
    #[arg(long)]
    baud: Option<String>,
}

#[derive(Args)]
pub struct EmulateArgs {
    /// A simulator session directory: the device follows its trajectory, with its calibration,
    /// latency and sensor errors (time 0 = when the emulator starts).
    #[arg(long)]
    source: Option<PathBuf>,
    /// Stable path of the emulated port (a symlink to the current pty).
    #[arg(long, default_value = "/tmp/freehand-mt9b")]
    link: PathBuf,
    /// The device's baud rate.
    #[arg(long, default_value_t = 115_200)]
    baud: u32,
    /// Probability that a byte sent to the host has a bit flipped.
    #[arg(long, default_value_t = 0.0)]
    corrupt_rate: f64,
    /// Probability that a byte sent to the host is lost.
    #[arg(long, default_value_t = 0.0)]
    drop_rate: f64,
    /// Seed of the line faults and the sensor noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// USB-serial latency timer in ms (bytes arrive in bursts this far apart).
    #[arg(long, default_value_t = 16.0)]
    usb_latency_ms: f64,
    /// Device clock error in ppm (positive: slow).
    #[arg(long, default_value_t = 300.0)]
    clock_drift_ppm: f64,
    /// White orientation noise, degrees per axis and sample.
    #[arg(long, default_value_t = 0.05)]
    noise_deg: f64,
    /// Magnetic disturbance: peak heading error (degrees) at --magnetic-at seconds.
    #[arg(long, default_value_t = 0.0)]
    magnetic_peak_deg: f64,
    #[arg(long, default_value_t = 30.0)]
    magnetic_at: f64,
    /// Stall (send nothing) every N seconds, for --stall-for seconds.
    #[arg(long)]
    stall_every: Option<f64>,
    #[arg(long, default_value_t = 0.5)]
    stall_for: f64,
    /// Unplug every N seconds, for --unplug-for seconds.
    #[arg(long)]
    unplug_every: Option<f64>,
    #[arg(long, default_value_t = 1.0)]
    unplug_for: f64,
}

pub fn run(config: &Config, command: SensorCommand) -> anyhow::Result<()> {
    match command {
        SensorCommand::Emulate(args) => emulate(args),
        SensorCommand::Probe(port) => probe(&with_port(config, &port)?),
        SensorCommand::Stream { port, seconds } => {
            stream(&with_port(config, &port)?, seconds.map(secs), None)
        }
        SensorCommand::Record { port, out, seconds } => {
            stream(&with_port(config, &port)?, seconds.map(secs), Some(out))
        }
        SensorCommand::Replay {
            file,
            realtime,
            quiet,
        } => replay(&file, realtime, quiet),
    }
}

/// The configuration with the command line's port and baud applied.
fn with_port(config: &Config, port: &PortArgs) -> anyhow::Result<Config> {
    let mut c = config.clone();
    if let Some(p) = &port.port {
        c.sensor.port = p.clone();
    }
    if let Some(b) = &port.baud {
        c.sensor.baud = match b.parse::<u32>() {
            Ok(rate) => BaudValue::Rate(rate),
            Err(_) => BaudValue::Word(b.clone()),
        };
    }
    c.validate(Path::new("the command line"))?;
    Ok(c)
}

fn emulate(a: EmulateArgs) -> anyhow::Result<()> {
    let baud_code = baud_code(a.baud)
        .ok_or_else(|| anyhow!("--baud {}: not a rate the MT9-B supports", a.baud))?;
    let mut options = EmulatorOptions::new(&a.link);
    options.spec.settings = StoredSettings {
        baud_code,
        ..StoredSettings::default()
    };
    options.spec.clock_drift_ppm = a.clock_drift_ppm;
    options.spec.errors = SensorErrors {
        noise_deg: a.noise_deg,
        magnetic_peak_deg: a.magnetic_peak_deg,
        magnetic_at_s: a.magnetic_at,
        seed: a.seed,
        ..SensorErrors::default()
    };
    options.corrupt_rate = a.corrupt_rate;
    options.drop_rate = a.drop_rate;
    options.fault_seed = a.seed;
    options.usb_latency = secs(a.usb_latency_ms / 1000.0);
    if let Some(dir) = &a.source {
        follow_session(&mut options, &SessionDir::new(dir))?;
    }
    options.stall_every = a.stall_every.map(secs);
    options.stall_for = secs(a.stall_for);
    options.unplug_every = a.unplug_every.map(secs);
    options.unplug_for = secs(a.unplug_for);
    let shutdown = Shutdown::on_signals()?;
    let emulator = emulator::spawn(options)?;
    println!("{}", emulator.pty_path());
    eprintln!(
        "emulated MT9-B on {} (stable link {}); Ctrl-C stops it",
        emulator.pty_path(),
        a.link.display()
    );
    shutdown.wait();
    drop(emulator);
    Ok(())
}

/// The emulated device follows a simulator session's trajectory, with its calibration, latency,
/// clock drift and sensor errors.
pub(super) fn follow_session(
    options: &mut EmulatorOptions,
    dir: &SessionDir,
) -> anyhow::Result<()> {
    let scenario = freehand::sim::Scenario::of_session(dir)?;
    let sensor = scenario.sensor.clone();
    options.spec.clock_drift_ppm = sensor.clock_drift_ppm;
    options.spec.errors = sensor.errors(scenario.seed);
    let latency = sensor.latency_ms * 1e-3;
    options.script = Box::new(move |t: f64| scenario.true_q_gs(t - latency));
    Ok(())
}

fn probe(config: &Config) -> anyhow::Result<()> {
    let rt = runtime()?;
    rt.block_on(async {
        let shutdown = Shutdown::new();
        let mut sensor = SensorDriver::start(config, None, &shutdown)?;
        let mut device = None;
        let outcome = tokio::time::timeout(Duration::from_secs(15), async {
            while let Some(e) = sensor.events.recv().await {
                match e {
                    Event::Identified(d) => device = Some(d),
                    // The rate found (autodetected or configured), before the link closes.
                    Event::Measuring(c) => return Ok((c, sensor.stats.borrow().baud)),
                    Event::Failed(f) => tracing::warn!("{f}"),
                    _ => {}
                }
            }
            Err("the driver stopped".to_string())
        })
        .await;
        shutdown.trigger();
        sensor.task.await?;
        let port = config.sensor.port.display();
        let (configuration, baud) = match outcome {
            Ok(Ok(found)) => found,
            Ok(Err(e)) => bail!("{port}: {e}"),
            Err(_) => bail!(
                "{port}: no MT9-B answered within 15 s (baud {:?})",
                config.sensor.baud
            ),
        };
        let report = serde_json::json!({
            "port": config.sensor.port,
            "baud": baud,
            "device": device,
            "configuration": configuration,
        });
        println!("{}", serde_json::to_string_pretty(&report)?);
        Ok(())
    })
}

/// `sensor stream` (samples as NDJSON) and `sensor record` (every link event to a capture).
fn stream(config: &Config, limit: Option<Duration>, record: Option<PathBuf>) -> anyhow::Result<()> {
    let recorder = match &record {
        Some(out) => Some(Arc::new(Mutex::new(SerialRecorder::create(
            out,
            &config.sensor.port,
            &config.sensor.session_config(),
        )?))),
        None => None,
    };
    let observer = recorder
        .clone()
        .map(|r| Box::new(SharedRecorder(r)) as Box<dyn LinkObserver>);
    let shutdown = Shutdown::on_signals()?.with_limit(limit)?;
    let rt = runtime()?;
    rt.block_on(async {
        let mut sensor = SensorDriver::start(config, observer, &shutdown)?;
        let stdout = std::io::stdout();
        let mut out = std::io::BufWriter::new(stdout.lock());
        let mut samples = 0u64;
        while let Some(e) = sensor.events.recv().await {
            match e {
                Event::Sample(s) => {
                    samples += 1;
                    if record.is_none() {
                        serde_json::to_writer(&mut out, &s)?;
                        out.write_all(b"\n")?;
                        out.flush()?;
                    }
                }
                // The driver closing the line as the command stops is no loss.
                Event::Failed(_) if shutdown.is_triggered() => {}
                Event::Failed(f) => tracing::warn!("{f}"),
                other => tracing::info!(event = ?other, "sensor"),
            }
        }
        let session = sensor.task.await?;
        let s = session.stats();
        eprintln!(
            "{samples} samples; {} dropped, {} checksum errors, {} garbage bytes, {} gaps",
            s.dropped_samples, s.decoder.checksum_errors, s.decoder.garbage_bytes, s.gaps
        );
        if let (Some(out), Some(recorder)) = (record, recorder) {
            // The driver has ended: its observer thread let go of the recorder.
            let recorder = Arc::try_unwrap(recorder)
                .map_err(|_| anyhow!("{}: the recorder is still in use", out.display()))?
                .into_inner()
                .unwrap_or_else(|poisoned| poisoned.into_inner());
            let (records, errors) = (recorder.records, recorder.write_errors);
            let first_error = recorder.first_error.clone();
            // After a failed write, finishing fails the same way; the first error and the count
            // of events lost say more, so they come first.
            let finished = recorder.finish();
            if let Some(e) = first_error {
                bail!("{e}: {errors} link events not recorded ({records} were); the capture is complete up to the first of them");
            }
            finished.with_context(|| format!("finishing {}", out.display()))?;
            eprintln!("{records} link events recorded to {}", out.display());
        }
        Ok(())
    })
}

fn replay(file: &Path, realtime: bool, quiet: bool) -> anyhow::Result<()> {
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    let mut write_error = None;
    let summary = serial::replay(
        file,
        realtime,
        |event| {
            if let (Event::Sample(s), false) = (&event, quiet) {
                if let Err(e) = serde_json::to_writer(&mut out, s)
                    .map_err(std::io::Error::from)
                    .and_then(|_| out.write_all(b"\n"))
                {
                    write_error.get_or_insert(e);
                }
            } else if !matches!(event, Event::Sample(_)) {
                tracing::info!(event = ?event, "replay");
            }
        },
        |damage| eprintln!("freehand: {damage}"),
    )?;
    out.flush().context("stdout")?;
    if let Some(e) = write_error {
        return Err(e).context("stdout");
    }
    let s = summary.stats;
    eprintln!(
        "{}: {} records, {} samples, {} dropped, {} checksum errors, {} gaps, {} damaged records{}{}",
        file.display(),
        summary.records,
        s.samples,
        s.dropped_samples,
        s.decoder.checksum_errors,
        s.gaps,
        summary.corrupt_records,
        summary.truncated_at.map(|o| format!(", truncated at offset {o}")).unwrap_or_default(),
        if summary.diverged > 0 { format!(", {} sent records differ from the replay", summary.diverged) } else { String::new() },
    );
    Ok(())
}
