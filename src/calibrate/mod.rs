//! Calibration of the orientation sensor against the B-scans: line detection of the water-bath
//! floor, plane-based spatial calibration (R_SB), temporal calibration (the lag between two
//! streams), the calibration file, and the calibration inputs read from recordings. The paper's
//! accuracy evaluations are in [`crate::evaluate::calibration`].

pub mod file;
pub mod inputs;
pub mod line;
pub mod spatial;
pub mod streams;
pub mod temporal;

use crate::session_dir::SessionDir;
use line::{LineDetector, LineDetectorConfig};
use spatial::{SpatialCalibration, SpatialError};
use streams::{FrameLine, OrientationTrack, PositionTrack, StreamError};
use temporal::{Signal, TemporalCalibration, TemporalConfig, TemporalError};

#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    #[error(transparent)]
    Stream(#[from] StreamError),
    #[error("spatial calibration: {0}")]
    Spatial(#[from] SpatialError),
    #[error("temporal calibration of the {stream}: {source}")]
    Temporal {
        stream: &'static str,
        source: TemporalError,
    },
    #[error(transparent)]
    Config(#[from] crate::toml_file::TomlFileError),
    #[error(transparent)]
    Sequence(#[from] crate::capture::sequence::SequenceError),
    #[error("{0}")]
    Session(String),
}

/// Which property of the floor's line the image signal is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ImageSignal {
    /// Depth of the line at mid-width (mm): follows the probe's height over the floor.
    Height,
    /// Angle of the line (radians): follows in-plane rotation.
    Angle,
}

/// The image signal of the frames that have a line.
pub fn image_signal(lines: &[FrameLine], kind: ImageSignal) -> Signal {
    let mut s = Signal::default();
    for f in lines {
        if let Some(l) = f.line.line() {
            s.times_s.push(f.time_s);
            s.values.push(match kind {
                ImageSignal::Height => l.height_mm,
                ImageSignal::Angle => l.angle,
            });
        }
    }
    s
}

/// The median interval between frames (seconds).
pub fn frame_interval(lines: &[FrameLine]) -> f64 {
    let mut d: Vec<f64> = lines
        .windows(2)
        .map(|w| w[1].time_s - w[0].time_s)
        .collect();
    if d.is_empty() {
        return 1.0 / 30.0;
    }
    let mid = d.len() / 2;
    *d.select_nth_unstable_by(mid, f64::total_cmp).1
}

/// Lines of every frame of a session directory's RF capture.
pub fn session_lines(dir: &SessionDir) -> Result<Vec<FrameLine>, CalibrateError> {
    let mut detector = LineDetector::new(LineDetectorConfig::default());
    Ok(streams::lines_of_capture(&dir.rf_capture(), &mut detector)?)
}

/// Spatial calibration from the lines and the sensor's orientations (offset added to the
/// sensor's timestamps).
pub fn spatial_calibration(
    lines: &[FrameLine],
    sensor: &OrientationTrack,
    sensor_offset_s: f64,
) -> Result<SpatialCalibration, CalibrateError> {
    let (obs, rejected) =
        spatial::observations(lines, sensor, sensor_offset_s, frame_interval(lines));
    Ok(spatial::calibrate_spatial(&obs, rejected)?)
}

/// The MT9-B's lag behind the frames: line height against the sensor's rotation about its
/// principal axis.
pub fn sensor_lag(
    lines: &[FrameLine],
    sensor: &OrientationTrack,
    kind: ImageSignal,
) -> Result<TemporalCalibration, CalibrateError> {
    let fixed = image_signal(lines, kind);
    let moving = Signal::principal_axis_of_rotations(&sensor.times_s, &sensor.q);
    let mut config = TemporalConfig::height_against_rotation();
    if kind == ImageSignal::Angle {
        config.min_fixed_sd = 0.2f64.to_radians();
    }
    temporal::measure_lag(&fixed, &moving, &config).map_err(|source| CalibrateError::Temporal {
        stream: "MT9-B",
        source,
    })
}

/// A 6-DOF tracker's lag behind the frames: line height against the tracker's position along
/// its principal axis.
pub fn tracker_lag(
    lines: &[FrameLine],
    tracker: &PositionTrack,
) -> Result<TemporalCalibration, CalibrateError> {
    position_lag(&image_signal(lines, ImageSignal::Height), tracker)
}

/// The lag of a tracker's positions behind a fixed signal (line height, mm).
pub fn position_lag(
    fixed: &Signal,
    tracker: &PositionTrack,
) -> Result<TemporalCalibration, CalibrateError> {
    let moving = Signal::principal_axis_of_positions(&tracker.times_s, &tracker.positions);
    temporal::measure_lag(fixed, &moving, &TemporalConfig::height_against_position()).map_err(
        |source| CalibrateError::Temporal {
            stream: "tracker",
            source,
        },
    )
}
