//! `freehand export`: a session directory as sequence files for 3D Slicer / PLUS.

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
    /// Also write each frame's ImageToReferenceTransform from these poses: truth, or a
    /// drift-correction method's (sensorless, orientation, orientation_filtered,
    /// orientation_incremental, six_dof, six_dof_incremental), computed as `freehand evaluate
    /// drift` computes them: a method needs --curves and --calibration (or --true-calibration).
    #[arg(long)]
    pub poses: Option<String>,
    #[command(flatten)]
    pub source: super::evaluate::MethodSource,
}

pub fn run(a: ExportArgs) -> anyhow::Result<()> {
    let dir = SessionDir::new(&a.session);
    let poses = match &a.poses {
        Some(m) => Some((m.as_str(), a.source.poses(&dir, m, "--poses")?)),
        None => None,
    };
    let corrected = poses.as_ref().map(|(m, p)| (*m, p.as_slice()));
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
