//! A session directory as sequence files that 3D Slicer and PLUS open (docs/sequence-files.md):
//! the frames as a B-mode video with their poses, and the tracker's own stream.

use super::bmode::BModeFrames;
use super::SessionDir;
use crate::capture::sequence::{Sequence, SequenceError, SequenceFrame};
use crate::capture::{tracker, CaptureError};
use crate::signal::EnvelopeError;
use nalgebra::Matrix4;
use std::path::{Path, PathBuf};

/// Why an export failed; every error names the file.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Capture(#[from] CaptureError),
    #[error("{file}: {source}")]
    Envelope {
        file: PathBuf,
        source: EnvelopeError,
    },
    #[error(transparent)]
    Sequence(#[from] SequenceError),
    #[error("{0}")]
    Settings(String),
}

fn seconds(ns: u64) -> f64 {
    ns as f64 * 1e-9
}

/// What an export wrote.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ExportSummary {
    pub frames: usize,
    pub tracker_samples: usize,
}

/// Exports a session's frames as a B-mode video sequence (8-bit, log-compressed to 50 dB, MF),
/// with per frame `ImageToProbeTransform` (pixels to millimetres), `ProbeToReferenceTransform`
/// (the truth, when the session has one: Reference is the phantom) and the tracker sample
/// nearest in time as `ProbeToTrackerTransform` (INVALID when none is within a tracker
/// interval); and, when `tracker_out` is given, the tracker's own stream as a tracker-only
/// sequence, every sample at its own time. Timestamps are host seconds. With `corrected`
/// (a method's name and its pose of every frame, `recon_from_bscan`), each frame also gets
/// `ImageToReferenceTransform` = pose · ImageToProbe, Reference being that method's
/// reconstruction frame, and the header names the method (`ImageToReferenceMethod`).
pub fn export_session(
    dir: &SessionDir,
    video_out: &Path,
    tracker_out: Option<&Path>,
    compress: bool,
    corrected: Option<(&str, &[nalgebra::Isometry3<f64>])>,
) -> Result<ExportSummary, ExportError> {
    let mut bmode = BModeFrames::open(dir)?;
    let image = bmode.image().clone();
    let image_to_probe = bmode.image_to_probe();
    let mut video = Sequence::new(video_out, Some(image));
    if let Some((method, _)) = corrected {
        video
            .extra
            .push(("ImageToReferenceMethod".into(), method.to_string()));
    }
    let truth = dir.read_truth_frames().ok();
    let tracker_path = dir.tracker_capture();
    let tracker = if tracker_path.exists() {
        Some(tracker::read_all(&tracker_path)?.0)
    } else {
        None
    };
    let tracker_interval = tracker.as_ref().and_then(|t| {
        t.windows(2)
            .map(|w| seconds(w[1].at.as_nanos()) - seconds(w[0].at.as_nanos()))
            .reduce(f64::min)
    });
    let mut k = 0usize;
    while let Some(frame) = bmode.next() {
        let (t, pixels) = frame?;
        let mut f = SequenceFrame::default();
        f.set("FrameNumber", k.to_string());
        f.set("Timestamp", format!("{t:.6}"));
        f.set("UnfilteredTimestamp", format!("{t:.6}"));
        f.set("ImageStatus", "OK");
        f.set_transform("ImageToProbe", Some(&image_to_probe));
        if let Some((_, poses)) = corrected {
            let image_to_reference = poses.get(k).map(|p| p.to_homogeneous() * image_to_probe);
            f.set_transform("ImageToReference", image_to_reference.as_ref());
        }
        if let Some(p) = truth.as_ref().and_then(|tr| tr.get(k)) {
            f.set_transform("ProbeToReference", Some(&p.pose.to_homogeneous()));
        }
        if let (Some(samples), Some(dt)) = (&tracker, tracker_interval) {
            let i = samples.partition_point(|s| seconds(s.at.as_nanos()) < t);
            let nearest = [i.checked_sub(1), Some(i)]
                .into_iter()
                .flatten()
                .filter_map(|i| samples.get(i))
                .min_by(|a, b| {
                    (seconds(a.at.as_nanos()) - t)
                        .abs()
                        .total_cmp(&(seconds(b.at.as_nanos()) - t).abs())
                });
            let seen = nearest.filter(|s| (seconds(s.at.as_nanos()) - t).abs() <= dt);
            f.set_transform(
                "ProbeToTracker",
                seen.map(|s| s.pose.to_homogeneous()).as_ref(),
            );
        }
        video.push_frame(f, Some(pixels));
        k += 1;
    }
    video.write(video_out, compress)?;
    let mut tracker_samples = 0;
    if let (Some(out), Some(samples)) = (tracker_out, &tracker) {
        let mut seq = Sequence::new(out, None);
        for (n, s) in samples.iter().enumerate() {
            let mut f = SequenceFrame::default();
            f.set("FrameNumber", n.to_string());
            f.set("Timestamp", format!("{:.6}", seconds(s.at.as_nanos())));
            f.set(
                "UnfilteredTimestamp",
                format!("{:.6}", seconds(s.at.as_nanos())),
            );
            f.set("ImageStatus", "INVALID");
            f.set_transform("ProbeToTracker", Some(&s.pose.to_homogeneous()));
            // The simulated tracker measures in the phantom's frame: the reference is the
            // tracker itself.
            f.set_transform("ReferenceToTracker", Some(&Matrix4::identity()));
            seq.push_frame(f, None);
        }
        seq.write(out, compress)?;
        tracker_samples = samples.len();
    }
    Ok(ExportSummary {
        frames: k,
        tracker_samples,
    })
}
