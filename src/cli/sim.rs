//! `freehand sim run`: a scenario rendered into a session directory.

use clap::Subcommand;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Subcommand)]
pub enum SimCommand {
    /// Render a scenario into a session directory (captures, ground truth, metadata).
    Run {
        scenario: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
}

pub fn run(command: SimCommand) -> anyhow::Result<()> {
    match command {
        SimCommand::Run { scenario, out } => {
            let s = freehand::sim::Scenario::load(&scenario)?;
            let t = Instant::now();
            let summary = freehand::sim::session::run(&s, &out)?;
            eprintln!(
                "{}: {} frames, {} MT9-B samples, {} tracker samples in {} ({:.1} s)",
                s.name,
                summary.frames,
                summary.sensor_samples,
                summary.tracker_samples,
                out.display(),
                t.elapsed().as_secs_f64()
            );
            Ok(())
        }
    }
}
