//! Calibration inputs from recorded data: simulator session directories (docs/simulator.md)
//! and sequence files (docs/sequence-files.md) — the frames' lines, the sensor's and the
//! tracker's streams, the mechanism experiment's held orientations — and the export of a
//! session as sequence files that 3D Slicer opens.

use super::evaluate::HeldOrientation;
use super::line::{ImageView, LineDetector, LineDetectorConfig};
use super::streams::{seconds, FrameLine, OrientationTrack, PositionTrack};
use super::CalibrateError;
use crate::capture::rf::{RfReader, RfRecord};
use crate::capture::sequence::{
    transform_field, Element, ImageGeometry, ImageOrientation, Sequence, SequenceFrame,
};
use crate::capture::tracker;
use crate::orientation::mean_rotation;
use crate::signal::{EnvelopeConfig, EnvelopeDetector};
use freehand_digitiser::RfFrame;
use nalgebra::{Matrix4, Vector3};
use std::path::Path;

/// 8-bit images are B-mode: log-compressed over this range (as `export_session` writes them);
/// the line detector works on amplitudes, so they are expanded back.
pub const BMODE_DYNAMIC_RANGE_DB: f32 = 50.0;

/// The floor's line in every valid image of a video sequence, at the frames' `Timestamp`s.
/// 16-bit images are taken as envelope amplitudes, 8-bit ones as B-mode over
/// [`BMODE_DYNAMIC_RANGE_DB`].
pub fn lines_of_sequence(seq: &Sequence) -> Result<Vec<FrameLine>, CalibrateError> {
    let g = seq.image.as_ref().ok_or_else(|| {
        CalibrateError::Session(format!(
            "{}: a tracker-only sequence (DimSize 0 0 N) has no images",
            seq.file.display()
        ))
    })?;
    let mut detector = LineDetector::new(LineDetectorConfig::default());
    let mut out = Vec::new();
    for k in 0..seq.frames.len() {
        if !seq.image_ok(k) {
            continue;
        }
        let Some((mut values, vectors, samples)) = seq.bscan(k) else {
            continue;
        };
        if g.element == Element::U8 {
            for v in &mut values {
                *v = 10f32.powf((*v / 255.0 - 1.0) * BMODE_DYNAMIC_RANGE_DB / 20.0);
            }
        }
        let line = detector.detect(ImageView {
            values: &values,
            vectors,
            samples,
            vector_pitch_mm: g.spacing[0],
            axial_spacing_mm: g.spacing[1],
        });
        out.push(FrameLine {
            frame_number: k as u64,
            time_s: seq.timestamp(k)?,
            line,
        });
    }
    Ok(out)
}

/// The origin of transform `name` (e.g. `ProbeToReference`) in every frame where it is valid.
pub fn positions_of_sequence(seq: &Sequence, name: &str) -> Result<PositionTrack, CalibrateError> {
    let mut track = PositionTrack::default();
    for k in 0..seq.frames.len() {
        if let Some(m) = seq.transform(k, name)? {
            let t = seq.timestamp(k)?;
            if track.times_s.last().is_none_or(|&last| t > last) {
                track.times_s.push(t);
                track
                    .positions
                    .push(Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]));
            }
        }
    }
    if track.times_s.len() < 2 {
        return Err(CalibrateError::Session(format!(
            "{}: transform {name} is valid in {} frames",
            seq.file.display(),
            track.times_s.len()
        )));
    }
    Ok(track)
}

/// The MT9-B stream of a session directory.
pub fn session_sensor(dir: &Path) -> Result<OrientationTrack, CalibrateError> {
    Ok(OrientationTrack::of_serial_capture(
        &dir.join("sensor.cap"),
    )?)
}

/// The tracker stream of a session directory.
pub fn session_tracker(dir: &Path) -> Result<PositionTrack, CalibrateError> {
    Ok(PositionTrack::of_tracker_capture(&dir.join("tracker.cap"))?)
}

/// The held orientations of a mechanism session: consecutive frames with the same true
/// orientation form a hold; the sensor's q_GS is averaged over the middle of it (a fifth of the
/// hold, at most 0.1 s, is left at each end for the settling and the smoothing), with
/// `sensor_offset_s` added to the sensor's timestamps.
pub fn held_orientations(
    dir: &Path,
    sensor: &OrientationTrack,
    sensor_offset_s: f64,
) -> Result<Vec<HeldOrientation>, CalibrateError> {
    let truth = crate::sim::session::read_truth_frames(dir)
        .map_err(|e| CalibrateError::Session(e.to_string()))?;
    let interval = truth
        .windows(2)
        .map(|w| seconds(w[1].acquired_ns) - seconds(w[0].acquired_ns))
        .fold(f64::INFINITY, f64::min);
    let mut held = Vec::new();
    let mut start = 0;
    while start < truth.len() {
        let mut end = start + 1;
        while end < truth.len()
            && truth[end]
                .pose
                .rotation
                .angle_to(&truth[start].pose.rotation)
                < 1e-9
        {
            end += 1;
        }
        let t0 = seconds(truth[start].acquired_ns);
        let t1 = seconds(truth[end - 1].acquired_ns) + interval;
        let margin = (0.2 * (t1 - t0)).min(0.1);
        let samples: Vec<_> = sensor
            .times_s
            .iter()
            .zip(&sensor.q)
            .filter(|(t, _)| (t0 + margin..=t1 - margin).contains(&(**t + sensor_offset_s)))
            .map(|(_, q)| *q)
            .collect();
        if let Some(q_gs) = mean_rotation(&samples) {
            held.push(HeldOrientation {
                truth: truth[start].pose.rotation,
                q_gs,
            });
        }
        start = end;
    }
    if held.len() < 2 {
        return Err(CalibrateError::Session(format!(
            "{}: {} held orientations with sensor readings, at least 2 needed",
            dir.display(),
            held.len()
        )));
    }
    Ok(held)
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
/// sequence, every sample at its own time. Timestamps are host seconds.
pub fn export_session(
    dir: &Path,
    video_out: &Path,
    tracker_out: Option<&Path>,
    compress: bool,
) -> Result<ExportSummary, CalibrateError> {
    let rf_path = dir.join("rf.cap");
    let mut reader = RfReader::open(&rf_path).map_err(super::streams::StreamError::from)?;
    let g = *reader.geometry();
    let config = EnvelopeConfig {
        log_compression: true,
        dynamic_range_db: BMODE_DYNAMIC_RANGE_DB as f64,
        ..EnvelopeConfig::default()
    };
    let mut envelope = EnvelopeDetector::new(g, &config)
        .map_err(|e| CalibrateError::Session(format!("{}: {e}", rf_path.display())))?;
    let mut e = envelope.new_frame();
    let eg = e.geometry;
    let image = ImageGeometry {
        width: eg.vectors as usize,
        height: eg.samples as usize,
        element: Element::U8,
        spacing: [eg.vector_pitch_mm, eg.axial_spacing_mm, 1.0],
        orientation: ImageOrientation::parse("MF").expect("MF"),
    };
    let mut video = Sequence::new(video_out, Some(image));
    let truth = crate::sim::session::read_truth_frames(dir).ok();
    let tracker_path = dir.join("tracker.cap");
    let tracker = if tracker_path.exists() {
        Some(
            tracker::read_all(&tracker_path)
                .map_err(super::streams::StreamError::from)?
                .0,
        )
    } else {
        None
    };
    let tracker_interval = tracker.as_ref().and_then(|t| {
        t.windows(2)
            .map(|w| seconds(w[1].at.as_nanos()) - seconds(w[0].at.as_nanos()))
            .reduce(f64::min)
    });
    let mut image_to_probe = Matrix4::identity();
    image_to_probe[(0, 0)] = eg.vector_pitch_mm;
    image_to_probe[(1, 1)] = eg.axial_spacing_mm;
    let mut rf = RfFrame::new(g);
    let mut scaled = vec![0.0f32; e.data.len()];
    let mut k = 0usize;
    while let Some(r) = reader.next(&mut rf) {
        if r.map_err(super::streams::StreamError::from)? != RfRecord::Frame {
            continue;
        }
        envelope.process(&rf, &mut e);
        for (s, v) in scaled.iter_mut().zip(&e.data) {
            *s = v * 255.0;
        }
        let t = seconds(e.committed.as_nanos());
        let mut f = SequenceFrame::default();
        f.set("FrameNumber", k.to_string());
        f.set("Timestamp", format!("{t:.6}"));
        f.set("UnfilteredTimestamp", format!("{t:.6}"));
        f.set("ImageStatus", "OK");
        f.set("ImageToProbeTransform", transform_field(&image_to_probe));
        f.set("ImageToProbeTransformStatus", "OK");
        if let Some(p) = truth.as_ref().and_then(|tr| tr.get(k)) {
            f.set(
                "ProbeToReferenceTransform",
                transform_field(&p.pose.to_homogeneous()),
            );
            f.set("ProbeToReferenceTransformStatus", "OK");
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
            match nearest.filter(|s| (seconds(s.at.as_nanos()) - t).abs() <= dt) {
                Some(s) => {
                    f.set(
                        "ProbeToTrackerTransform",
                        transform_field(&s.pose.to_homogeneous()),
                    );
                    f.set("ProbeToTrackerTransformStatus", "OK");
                }
                None => {
                    f.set(
                        "ProbeToTrackerTransform",
                        transform_field(&Matrix4::identity()),
                    );
                    f.set("ProbeToTrackerTransformStatus", "INVALID");
                }
            }
        }
        video.push_frame(f, Some(&scaled));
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
            f.set(
                "ProbeToTrackerTransform",
                transform_field(&s.pose.to_homogeneous()),
            );
            f.set("ProbeToTrackerTransformStatus", "OK");
            // The simulated tracker measures in the phantom's frame: the reference is the
            // tracker itself.
            f.set(
                "ReferenceToTrackerTransform",
                transform_field(&Matrix4::identity()),
            );
            f.set("ReferenceToTrackerTransformStatus", "OK");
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
