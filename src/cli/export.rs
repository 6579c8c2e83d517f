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
}

pub fn run(a: ExportArgs) -> anyhow::Result<()> {
    let dir = SessionDir::new(&a.session);
    let s = export_session(&dir, &a.out, a.tracker_out.as_deref(), a.compress)?;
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
