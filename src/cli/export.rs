//! `freehand export`: a session directory as sequence files for 3D Slicer / PLUS.

use anyhow::anyhow;
use clap::Args;
use freehand::session_dir::{export::export_session, SessionDir};
use std::path::PathBuf;

#[derive(Args)]
pub struct ExportArgs {
    /// A session directory (rf.cap; truth and tracker.cap when present).
    pub session: PathBuf,
    /// The video sequence to write (.igs.mha, .mhd, .seq.nrrd, .igs.nrrd).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write the tracker's own stream as a tracker-only sequence.
    #[arg(long)]
    pub tracker_out: Option<PathBuf>,
    /// Compress the pixel data (zlib; gzip in NRRD).
    #[arg(long)]
    pub compress: bool,
    /// Also write each frame's ImageToReferenceTransform from this drift-correction method's
    /// poses (sensorless, orientation, orientation_filtered, orientation_incremental, six_dof,
    /// six_dof_incremental),
    /// computed as `freehand evaluate drift` computes them: needs --curves and --calibration (or
    /// --true-calibration).
    #[arg(long, requires = "curves")]
    pub poses: Option<String>,
    /// Decorrelation curves, for --poses.
    #[arg(long, requires = "poses")]
    pub curves: Option<PathBuf>,
    /// The calibration file (R_SB, the sensor offset), for --poses.
    #[arg(long, requires = "poses", conflicts_with = "true_calibration")]
    pub calibration: Option<PathBuf>,
    /// The simulator's true calibration instead (ablations only), for --poses.
    #[arg(long, requires = "poses")]
    pub true_calibration: bool,
}

pub fn run(a: ExportArgs) -> anyhow::Result<()> {
    let dir = SessionDir::new(&a.session);
    let methods = match (&a.poses, &a.curves) {
        (Some(m), Some(curves)) => {
            if a.calibration.is_none() && !a.true_calibration {
                return Err(anyhow!(
                    "--poses {m}: needs --calibration (or --true-calibration)"
                ));
            }
            let o = super::evaluate::DriftOptions::new(
                curves.clone(),
                a.calibration.clone(),
                a.true_calibration,
            );
            Some(super::evaluate::drift_methods_of(&dir, &o)?.1.poses)
        }
        _ => None,
    };
    let corrected = match (&a.poses, &methods) {
        (Some(m), Some(methods)) => {
            let (name, poses) = methods.iter().find(|(n, _)| n == m).ok_or_else(|| {
                let known: Vec<&str> = methods.iter().map(|(n, _)| *n).collect();
                anyhow!(
                    "--poses {m}: not a method of this session (it has {})",
                    known.join(", ")
                )
            })?;
            Some((*name, poses.as_slice()))
        }
        _ => None,
    };
    let s = export_session(
        &dir,
        &a.out,
        a.tracker_out.as_deref(),
        a.compress,
        corrected,
    )?;
    println!(
        "{} frames to {}{}",
        s.frames,
        a.out.display(),
        match &a.tracker_out {
            Some(t) => format!(", {} tracker samples to {}", s.tracker_samples, t.display()),
            None => String::new(),
        }
    );
    Ok(())
}
