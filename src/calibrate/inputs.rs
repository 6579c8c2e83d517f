//! Calibration inputs from recorded data: session directories (docs/simulator.md) and sequence
//! files (docs/sequence-files.md) — the frames' lines, the sensor's and the tracker's streams.

use super::line::{Amplitude, ImageView, LineDetector, LineDetectorConfig, ScanArea};
use super::streams::{FrameLine, OrientationTrack, PositionTrack};
use super::CalibrateError;
use crate::capture::sequence::{
    describe_transform_path, Element, FrameTimeSource, Sequence, TransformStep,
};
use crate::session_dir::SessionDir;
use nalgebra::Vector3;

/// Frames the scan area of a video is found from, spread over the recording.
const SCAN_AREA_FRAMES: usize = 16;

/// The floor's line in every valid image of a video sequence, at the frames' times as PLUS
/// defines them ([`Sequence::frame_times`]), searched in the recording's scan area
/// ([`ScanArea::of_frames`]: the black canvas and burnt-in annotations left out). 8-bit images
/// are log-compressed B-mode, 16-bit ones envelope amplitudes. Also says where the times came
/// from and the scan area found.
pub fn lines_of_sequence(seq: &Sequence) -> Result<SequenceLines, CalibrateError> {
    let g = seq.image.as_ref().ok_or_else(|| {
        CalibrateError::Session(format!(
            "{}: a tracker-only sequence (DimSize 0 0 N) has no images",
            seq.file.display()
        ))
    })?;
    let amplitude = match g.element {
        Element::U8 => Amplitude::Log,
        Element::U16 => Amplitude::Linear,
    };
    let (times, time_source) = seq.frame_times()?;
    let valid: Vec<usize> = (0..seq.frames.len()).filter(|&k| seq.image_ok(k)).collect();
    let (mut stored, mut values) = (Vec::new(), Vec::new());
    let picks: Vec<Vec<f32>> = (0..SCAN_AREA_FRAMES.min(valid.len()))
        .filter_map(|i| {
            let k = valid[i * valid.len() / SCAN_AREA_FRAMES.min(valid.len())];
            seq.bscan_into(k, &mut stored, &mut values)
                .map(|_| values.clone())
        })
        .collect();
    let (vectors, samples) = (g.width, g.height);
    let area = ScanArea::of_frames(picks.iter().map(Vec::as_slice), vectors, samples);
    drop(picks);
    let mut detector = LineDetector::new(LineDetectorConfig::default());
    let mut lines = Vec::with_capacity(valid.len());
    for k in valid {
        if seq.bscan_into(k, &mut stored, &mut values).is_none() {
            continue;
        }
        let line = detector.detect_in(
            ImageView {
                values: &values,
                vectors,
                samples,
                vector_pitch_mm: g.spacing[0],
                axial_spacing_mm: g.spacing[1],
                amplitude,
            },
            &area,
        );
        lines.push(FrameLine {
            frame_number: k as u64,
            time_s: times[k],
            line,
        });
    }
    Ok(SequenceLines {
        lines,
        time_source,
        scan_area: [
            area.vectors.start,
            area.samples.start,
            area.vectors.len(),
            area.samples.len(),
        ],
    })
}

/// The lines of a video sequence with what a user checks them by.
#[derive(Clone, Debug, PartialEq)]
pub struct SequenceLines {
    pub lines: Vec<FrameLine>,
    pub time_source: FrameTimeSource,
    /// The scan area found: first column, first row, columns, rows (the file's pixels in the
    /// B-scan layout).
    pub scan_area: [usize; 4],
}

/// The origin of transform `name` (e.g. `ProbeToReference`) in every frame where it is valid,
/// at the frames' times as PLUS defines them, and the path of stored transforms it was composed
/// from.
pub fn positions_of_sequence(
    seq: &Sequence,
    name: &str,
) -> Result<(PositionTrack, Vec<TransformStep>), CalibrateError> {
    let path = seq.transform_path(name)?;
    let (times, _) = seq.frame_times()?;
    let mut track = PositionTrack::default();
    for (k, &t) in times.iter().enumerate() {
        if let Some(m) = seq.transform_along(k, &path)? {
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
            "{}: transform {name} ({}) is valid in {} frames",
            seq.file.display(),
            describe_transform_path(&path),
            track.times_s.len()
        )));
    }
    Ok((track, path))
}

/// The MT9-B stream of a session directory.
pub fn session_sensor(dir: &SessionDir) -> Result<OrientationTrack, CalibrateError> {
    Ok(OrientationTrack::of_serial_capture(&dir.sensor_capture())?)
}

/// The tracker stream of a session directory.
pub fn session_tracker(dir: &SessionDir) -> Result<PositionTrack, CalibrateError> {
    Ok(PositionTrack::of_tracker_capture(&dir.tracker_capture())?)
}
