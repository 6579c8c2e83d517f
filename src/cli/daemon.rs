//! `freehand run`: the daemon (systemd: systemd/freehand.service), stopped by SIGINT or SIGTERM;
//! `freehand replay`: its pipeline driven from a recording or a simulator's session.

use anyhow::Context;
use freehand::config::Config;
use freehand::daemon::replay::{self, Pace};
use freehand::shutdown::Shutdown;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct RunArgs {
    /// Record everything the daemon receives into this directory (created; not one that holds
    /// a recording already): `freehand replay DIR` drives the pipeline from it.
    #[arg(long)]
    pub record: Option<PathBuf>,
}

#[derive(clap::Args)]
pub struct ReplayArgs {
    /// A recording (`freehand run --record DIR`) or a simulator's session directory. A
    /// recording replays with the configuration it was recorded with, publishing as --config
    /// says ([publish], [igtl], [log]); a session with --config's.
    pub dir: PathBuf,
    /// At the recorded pace (default: as fast as the pipeline allows).
    #[arg(long, conflicts_with = "fast")]
    pub realtime: bool,
    /// As fast as the pipeline allows (the default).
    #[arg(long)]
    pub fast: bool,
    /// Publish under this service prefix instead of the configured one.
    #[arg(long)]
    pub prefix: Option<String>,
    /// Seconds to wait after the services are up before the first frame (for subscribers to
    /// connect).
    #[arg(long, default_value_t = 0.0)]
    pub start_in: f64,
}

pub fn run(config: &Config, args: RunArgs) -> anyhow::Result<()> {
    let shutdown = Shutdown::on_signals()?;
    freehand::daemon::run(config, args.record.as_deref(), &shutdown)?;
    Ok(())
}

pub fn replay(config: &Config, args: ReplayArgs) -> anyhow::Result<()> {
    let shutdown = Shutdown::on_signals()?;
    let mut replayed = replay::replay_config(&args.dir, config)?;
    if let Some(p) = args.prefix {
        replayed.publish.prefix = p;
    }
    let pace = if args.realtime {
        Pace::Realtime
    } else {
        Pace::Fast
    };
    let report = replay::replay(
        &args.dir,
        &replayed,
        pace,
        super::secs(args.start_in),
        &shutdown,
    )
    .with_context(|| format!("replaying {}", args.dir.display()))?;
    let inputs = if report.steps > 0 {
        format!("{} journal steps", report.steps)
    } else {
        format!("{} samples", report.samples)
    };
    eprintln!(
        "{}: {} frames, {inputs} replayed in {:.2} s ({:.0} frames/s); {} poses published",
        args.dir.display(),
        report.frames,
        report.elapsed.as_secs_f64(),
        report.frames_per_second(),
        report.poses_published
    );
    if report.steps == 0 {
        eprintln!("a simulator's session: each frame tracked as it was committed");
    } else if report.inexact.is_empty() {
        eprintln!("exact: the recording holds everything the live pipeline took");
    } else {
        for why in &report.inexact {
            eprintln!("not exact: {why}");
        }
    }
    Ok(())
}
