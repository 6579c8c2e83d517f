//! `freehand sensorless calibrate`: decorrelation curves from a session of elevational steps.

use clap::Subcommand;
use freehand::evaluate::sensorless::{calibrate_session, load_session};
use freehand::sensorless::PatchGrid;
use freehand::session_dir::SessionDir;
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum SensorlessCommand {
    /// Calibrate decorrelation curves from a session of pure elevational steps
    /// (config/scenarios/decorrelation-steps.toml).
    Calibrate {
        session: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
}

pub fn run(command: SensorlessCommand) -> anyhow::Result<()> {
    match command {
        SensorlessCommand::Calibrate { session, out } => {
            let frames = load_session(&SessionDir::new(session))?;
            let curves = calibrate_session(&frames, &PatchGrid::default())?;
            curves.save(&out)?;
            eprintln!(
                "{} depth bands from {} frames written to {}",
                curves.bands.len(),
                frames.envelopes.len(),
                out.display()
            );
            Ok(())
        }
    }
}
