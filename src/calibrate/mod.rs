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

/// How many of a video's frames made its image signal, and why the others did not.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct ImageSignalFrames {
    pub frames: usize,
    pub used: usize,
    pub without_line: usize,
    /// Timestamps not after the previous frame's (a device's clock stepping back).
    pub out_of_order: usize,
    /// Lines far from their neighbours' (a reverberation or a structure taken for the floor).
    pub outliers: usize,
}

/// An outlier is further from its neighbours' interpolation than this many robust standard
/// deviations (1.4826 × the median absolute residual) of all frames' residuals.
const OUTLIER_SDS: f64 = 6.0;

/// The image signal of the frames that have a line: frames whose times do not increase are left
/// out, then outliers — one at a time, the worst first, while its residual from the linear
/// interpolation of its two neighbours exceeds [`OUTLIER_SDS`] robust sds (an outlier drags its
/// neighbours' residuals to half its own, so the worst is the outlier itself).
pub fn image_signal(lines: &[FrameLine], kind: ImageSignal) -> (Signal, ImageSignalFrames) {
    let mut s = Signal::default();
    let mut count = ImageSignalFrames {
        frames: lines.len(),
        ..ImageSignalFrames::default()
    };
    for f in lines {
        let Some(l) = f.line.line() else {
            count.without_line += 1;
            continue;
        };
        if s.times_s.last().is_some_and(|&t| f.time_s <= t) || !f.time_s.is_finite() {
            count.out_of_order += 1;
            continue;
        }
        s.times_s.push(f.time_s);
        s.values.push(match kind {
            ImageSignal::Height => l.height_mm,
            ImageSignal::Angle => l.angle,
        });
    }
    let residual = |s: &Signal, i: usize| -> f64 {
        let (t, v) = (&s.times_s, &s.values);
        let w = (t[i] - t[i - 1]) / (t[i + 1] - t[i - 1]);
        v[i] - (v[i - 1] * (1.0 - w) + v[i + 1] * w)
    };
    if s.values.len() >= 5 {
        let mut r: Vec<f64> = (1..s.values.len() - 1)
            .map(|i| residual(&s, i).abs())
            .collect();
        let mid = r.len() / 2;
        let sd = 1.4826 * *r.select_nth_unstable_by(mid, f64::total_cmp).1;
        let limit = OUTLIER_SDS * sd.max(1e-9);
        while s.values.len() >= 5 && count.outliers < lines.len() / 5 {
            let Some((worst, r)) = (1..s.values.len() - 1)
                .map(|i| (i, residual(&s, i).abs()))
                .max_by(|a, b| a.1.total_cmp(&b.1))
            else {
                break;
            };
            if r <= limit {
                break;
            }
            s.times_s.remove(worst);
            s.values.remove(worst);
            count.outliers += 1;
        }
    }
    count.used = s.values.len();
    (s, count)
}

/// The median interval between frames (seconds; 1/30 with fewer than two frames).
pub fn frame_interval(lines: &[FrameLine]) -> f64 {
    temporal::median_interval(lines.iter().map(|l| l.time_s)).unwrap_or(1.0 / 30.0)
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
    let (fixed, frames) = image_signal(lines, kind);
    let moving = Signal::principal_axis_of_rotations(&sensor.times_s, &sensor.q);
    let mut config = TemporalConfig::height_against_rotation();
    if kind == ImageSignal::Angle {
        config.min_fixed_sd = 0.2f64.to_radians();
        config.fixed_label = "line angle, rad";
    }
    let mut lag = temporal::measure_lag(&fixed, &moving, &config).map_err(|source| {
        CalibrateError::Temporal {
            stream: "MT9-B",
            source,
        }
    })?;
    lag.image_frames = Some(frames);
    Ok(lag)
}

/// A 6-DOF tracker's lag behind the frames: line height against the tracker's position along
/// its principal axis.
pub fn tracker_lag(
    lines: &[FrameLine],
    tracker: &PositionTrack,
) -> Result<TemporalCalibration, CalibrateError> {
    let (fixed, frames) = image_signal(lines, ImageSignal::Height);
    let moving = Signal::principal_axis_of_positions(&tracker.times_s, &tracker.positions);
    let mut lag =
        temporal::measure_lag(&fixed, &moving, &TemporalConfig::height_against_position())
            .map_err(|source| CalibrateError::Temporal {
                stream: "tracker",
                source,
            })?;
    lag.image_frames = Some(frames);
    Ok(lag)
}

#[cfg(test)]
mod tests {
    use super::line::{Line, LineResult};
    use super::*;

    fn frame(k: usize, t: f64, height: Option<f64>) -> FrameLine {
        FrameLine {
            frame_number: k as u64,
            time_s: t,
            line: match height {
                Some(h) => LineResult::Line(Line {
                    angle: 0.0,
                    angle_sd: 0.001,
                    height_mm: h,
                    height_sd_mm: 0.01,
                    residual_rms_mm: 0.01,
                    inliers: 30,
                    vectors_with_echo: 32,
                    reverberations: 0,
                }),
                None => LineResult::NoLine {
                    reason: "none".into(),
                },
            },
        }
    }

    #[test]
    fn the_image_signal_leaves_out_frames_without_a_line_out_of_order_and_outliers() {
        // 10 frames/s of a 1.5 Hz motion of ±5 mm (the interpolation between neighbours misses
        // by up to 2 mm): a reverberation taken for the floor (twice the depth) at frame 20, a
        // line 1 mm off at 35, no line at 40, a stamp stepping back at 50.
        let motion = |t: f64| 18.0 + 5.0 * (std::f64::consts::TAU * 1.5 * t).sin();
        let mut lines: Vec<FrameLine> = (0..80)
            .map(|k| {
                let t = k as f64 * 0.1;
                frame(k, t, Some(motion(t)))
            })
            .collect();
        lines[20] = frame(20, 2.0, Some(2.0 * motion(2.0)));
        lines[40] = frame(40, 4.0, None);
        lines[50].time_s = lines[49].time_s - 0.01;
        lines[35] = frame(35, 3.5, Some(motion(3.5) + 1.0));
        let (signal, count) = image_signal(&lines, ImageSignal::Height);
        assert_eq!(
            (
                count.frames,
                count.without_line,
                count.out_of_order,
                count.outliers
            ),
            (80, 1, 1, 1),
            "{count:?}"
        );
        assert_eq!(count.used, 77);
        assert!(!signal.times_s.contains(&2.0), "the reverberation is out");
        assert!(
            signal.times_s.contains(&3.5),
            "1 mm off is within the motion's own misfit"
        );
        assert!(signal.times_s.windows(2).all(|w| w[1] > w[0]));
    }
}
