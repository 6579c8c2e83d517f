//! Calibration inputs from recorded data: session directories (docs/simulator.md) and sequence
//! files (docs/sequence-files.md) — the frames' lines, the sensor's and the tracker's streams.

use super::line::{ImageView, LineDetector, LineDetectorConfig};
use super::streams::{FrameLine, OrientationTrack, PositionTrack};
use super::CalibrateError;
use crate::capture::sequence::{Element, Sequence, BMODE_DYNAMIC_RANGE_DB};
use crate::session_dir::SessionDir;
use nalgebra::Vector3;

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
pub fn session_sensor(dir: &SessionDir) -> Result<OrientationTrack, CalibrateError> {
    Ok(OrientationTrack::of_serial_capture(&dir.sensor_capture())?)
}

/// The tracker stream of a session directory.
pub fn session_tracker(dir: &SessionDir) -> Result<PositionTrack, CalibrateError> {
    Ok(PositionTrack::of_tracker_capture(&dir.tracker_capture())?)
}
