//! `freehand export`: a session directory as sequence files for 3D Slicer / PLUS.

use clap::Args;
use freehand::session_dir::scanner::{export_scanner, ScannerSettings};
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
    /// orientation_incremental, six_dof, six_dof_filtered, six_dof_incremental), computed as
    /// `freehand evaluate drift` computes them: a method needs --curves and --calibration (or
    /// --true-calibration).
    #[arg(long)]
    pub poses: Option<String>,
    #[command(flatten)]
    pub source: super::evaluate::MethodSource,
    /// Write the video as a commercial scanner's, grabbed by PLUS: scan-converted into a black
    /// canvas, log-compressed with gain, annotations burnt in, at a lower frame rate with
    /// jittered, PLUS-filtered timestamps and no transforms; --tracker-out then writes PLUS's
    /// tracker buffer (ProbeToTracker, ReferenceToTracker, StylusToTracker).
    #[arg(long, conflicts_with = "poses")]
    pub bmode: bool,
    /// The scanner's canvas, WIDTHxHEIGHT pixels.
    #[arg(long, default_value = "820x616", requires = "bmode", value_parser = parse_canvas)]
    pub canvas: [usize; 2],
    /// Frames per second: the session's rate divided by a whole number (default: the session's).
    #[arg(long, requires = "bmode")]
    pub frame_rate: Option<f64>,
    #[arg(
        long,
        default_value_t = 0.0,
        allow_negative_numbers = true,
        requires = "bmode"
    )]
    pub gain_db: f64,
    #[arg(long, default_value_t = 60.0, requires = "bmode")]
    pub dynamic_range_db: f64,
    /// Standard deviation of the video's receive stamps, ms (the tracker's: a third of it).
    #[arg(long, default_value_t = 3.0, requires = "bmode")]
    pub jitter_ms: f64,
    /// Leave the annotations out.
    #[arg(long, requires = "bmode")]
    pub no_overlay: bool,
    /// The seed of the stamps' jitter and the tracker's occlusions.
    #[arg(long, default_value_t = 1, requires = "bmode")]
    pub seed: u64,
}

fn parse_canvas(s: &str) -> Result<[usize; 2], String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected WIDTHxHEIGHT, found \"{s}\""))?;
    let n = |v: &str| {
        v.trim()
            .parse::<usize>()
            .map_err(|_| format!("expected WIDTHxHEIGHT in pixels, found \"{s}\""))
    };
    Ok([n(w)?, n(h)?])
}

pub fn run(a: ExportArgs) -> anyhow::Result<()> {
    let dir = SessionDir::new(&a.session);
    if a.bmode {
        let settings = ScannerSettings {
            canvas: a.canvas,
            gain_db: a.gain_db,
            dynamic_range_db: a.dynamic_range_db,
            frame_rate_hz: a.frame_rate,
            jitter_ms: a.jitter_ms,
            tracker_jitter_ms: a.jitter_ms / 3.0,
            overlay: !a.no_overlay,
            seed: a.seed,
        };
        let s = export_scanner(
            &dir,
            &a.out,
            a.tracker_out.as_deref(),
            a.compress,
            &settings,
        )?;
        let [x, y, w, h] = s.scan_area;
        println!(
            "{} of {} frames at {:.2} frames/s to {} ({} × {} canvas, {:.4} mm pixels, scan {w} × {h} at ({x}, {y})){}",
            s.frames,
            s.session_frames,
            s.frame_rate_hz,
            a.out.display(),
            a.canvas[0],
            a.canvas[1],
            s.pixel_mm,
            match &a.tracker_out {
                Some(t) => format!(", {} tracker samples to {}", s.tracker_samples, t.display()),
                None => String::new(),
            }
        );
        return Ok(());
    }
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
