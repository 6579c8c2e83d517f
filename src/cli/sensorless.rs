//! `freehand sensorless calibrate`: decorrelation curves from a session of elevational steps, and
//! their tilt shift from one that also turns.

use clap::Subcommand;
use freehand::evaluate::sensorless::{calibrate_session, calibrate_tilt_session, load_session};
use freehand::sensorless::PatchGrid;
use freehand::session_dir::SessionDir;
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum SensorlessCommand {
    /// Calibrate decorrelation curves from a session of pure elevational steps
    /// (config/scenarios/decorrelation-steps.toml).
    Calibrate {
        session: PathBuf,
        /// A session of speckle that turns as it moves, out and back
        /// (config/scenarios/decorrelation-tilt-steps.toml): measures how a relative tilt shifts
        /// the distances the curves read at each depth (the beam's curved wavefront). The tracker
        /// takes it out of every pair's plane — without it the images read their tilt about
        /// twice too large — and, where a sensor measured the tilt, out of the distances.
        #[arg(long)]
        tilt_steps: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
    },
}

pub fn run(command: SensorlessCommand) -> anyhow::Result<()> {
    match command {
        SensorlessCommand::Calibrate {
            session,
            tilt_steps,
            out,
        } => {
            let frames = load_session(&SessionDir::new(session))?;
            let mut curves = calibrate_session(&frames, &PatchGrid::default())?;
            if let Some(tilt) = tilt_steps {
                let turning = load_session(&SessionDir::new(&tilt))?;
                curves = calibrate_tilt_session(&curves, &turning, &PatchGrid::default());
                if !curves.has_tilt_shift() {
                    anyhow::bail!(
                        "{}: too few pairs of frames a band's curve reads to measure its tilt shift \
                         (expected speckle turning as it moves, as config/scenarios/decorrelation-tilt-steps.toml)",
                        tilt.display()
                    );
                }
                for b in &curves.bands {
                    eprintln!(
                        "band {:5.1} mm: tilt shift {:+.2} mm per rad",
                        b.depth_mm,
                        b.tilt_shift_mm.unwrap_or(f64::NAN)
                    );
                }
            }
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
