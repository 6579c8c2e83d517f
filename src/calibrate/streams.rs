//! The streams a calibration works on, read from captures: the floor's line in every frame of an
//! RF capture, the MT9-B's orientations (a serial capture replayed through the driver's session)
//! and a tracker's poses, each on the host clock.

use super::line::{ImageView, LineDetector, LineResult};
use crate::capture::rf::{RfReader, RfRecord};
use crate::capture::{serial, tracker, CaptureError};
use crate::orientation::local_quadratic_fit;
use crate::signal::{EnvelopeConfig, EnvelopeDetector, EnvelopeError};
use freehand_digitiser::RfFrame;
use freehand_xbus::Event;
use nalgebra::{UnitQuaternion, Vector3};
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    #[error(transparent)]
    Capture(#[from] CaptureError),
    #[error("{file}: {source}")]
    Envelope {
        file: std::path::PathBuf,
        source: EnvelopeError,
    },
    #[error("{file}: {reason}")]
    Empty {
        file: std::path::PathBuf,
        reason: &'static str,
    },
}

/// The line found (or not) in one frame, at the frame's time.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameLine {
    pub frame_number: u64,
    /// Host time of the frame, seconds.
    pub time_s: f64,
    pub line: LineResult,
}

/// Host nanoseconds as seconds.
pub fn seconds(ns: u64) -> f64 {
    ns as f64 * 1e-9
}

/// Detects the floor's line in every frame of an RF capture (envelope with the default
/// configuration). The frame's time is its commit time on the host clock.
pub fn lines_of_capture(
    rf_capture: &Path,
    detector: &mut LineDetector,
) -> Result<Vec<FrameLine>, StreamError> {
    let mut reader = RfReader::open(rf_capture)?;
    let g = *reader.geometry();
    let mut envelope = EnvelopeDetector::new(g, &EnvelopeConfig::default()).map_err(|source| {
        StreamError::Envelope {
            file: rf_capture.into(),
            source,
        }
    })?;
    let mut rf = RfFrame::new(g);
    let mut e = envelope.new_frame();
    let mut out = Vec::new();
    while let Some(r) = reader.next(&mut rf) {
        if r? == RfRecord::Frame {
            envelope.process(&rf, &mut e);
            out.push(FrameLine {
                frame_number: e.frame_number,
                time_s: seconds(e.committed.as_nanos()),
                line: detector.detect(ImageView::from(&e)),
            });
        }
    }
    if out.is_empty() {
        return Err(StreamError::Empty {
            file: rf_capture.into(),
            reason: "no frames",
        });
    }
    Ok(out)
}

/// Orientation samples in time order, with smoothing interpolation.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OrientationTrack {
    pub times_s: Vec<f64>,
    pub q: Vec<UnitQuaternion<f64>>,
}

impl OrientationTrack {
    /// Replays an MT9-B serial capture: every sample's q_GS at its acquisition time.
    pub fn of_serial_capture(file: &Path) -> Result<OrientationTrack, StreamError> {
        let mut track = OrientationTrack::default();
        let mut damaged = 0u64;
        serial::replay(
            file,
            false,
            |e| {
                if let Event::Sample(s) = e {
                    track.push(seconds(s.time.acquired.as_nanos()), s.q_gs);
                }
            },
            |_| damaged += 1,
        )?;
        if damaged > 0 {
            tracing::warn!(file = %file.display(), damaged, "damaged records skipped");
        }
        if track.times_s.len() < 2 {
            return Err(StreamError::Empty {
                file: file.into(),
                reason: "fewer than two orientation samples",
            });
        }
        Ok(track)
    }

    /// Appends a sample; out-of-order samples are dropped.
    pub fn push(&mut self, time_s: f64, q: UnitQuaternion<f64>) {
        if self.times_s.last().is_none_or(|&t| time_s > t) {
            self.times_s.push(time_s);
            self.q.push(q);
        }
    }

    pub fn len(&self) -> usize {
        self.times_s.len()
    }

    pub fn is_empty(&self) -> bool {
        self.times_s.is_empty()
    }

    /// The orientation at `t`: a local quadratic fit of the rotation (as rotation vectors about
    /// the samples' mean) over the samples within ± `half_window_s`, which averages the sensor's
    /// white noise and keeps the hand's tremor (`orientation::local_quadratic_fit`; the window
    /// for a frame: `orientation::SMOOTHING_FRAMES` frame intervals); `None` outside the track
    /// or where it has fewer than two samples in the window (a gap).
    pub fn at(&self, t: f64, half_window_s: f64) -> Option<UnitQuaternion<f64>> {
        let lo = self.times_s.partition_point(|&x| x < t - half_window_s);
        let hi = self.times_s.partition_point(|&x| x <= t + half_window_s);
        if hi < lo + 2 || t < self.times_s[0] || t > *self.times_s.last()? {
            return None;
        }
        local_quadratic_fit(
            self.times_s[lo..hi]
                .iter()
                .copied()
                .zip(self.q[lo..hi].iter().copied()),
            t,
        )
    }
}

/// A tracker's positions (the tool's origin in tracker coordinates) at their host times.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PositionTrack {
    pub times_s: Vec<f64>,
    pub positions: Vec<Vector3<f64>>,
}

impl PositionTrack {
    pub fn of_tracker_capture(file: &Path) -> Result<PositionTrack, StreamError> {
        let (samples, damaged) = tracker::read_all(file)?;
        if !damaged.is_empty() {
            tracing::warn!(file = %file.display(), damaged = damaged.len(), "damaged records skipped");
        }
        let mut track = PositionTrack::default();
        for s in samples {
            if track
                .times_s
                .last()
                .is_none_or(|&t| seconds(s.at.as_nanos()) > t)
            {
                track.times_s.push(seconds(s.at.as_nanos()));
                track.positions.push(s.pose.translation.vector);
            }
        }
        if track.times_s.len() < 2 {
            return Err(StreamError::Empty {
                file: file.into(),
                reason: "fewer than two tracker samples",
            });
        }
        Ok(track)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::orientation::rotation;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    #[test]
    fn smoothing_interpolation_follows_motion_and_averages_noise() {
        let truth = |t: f64| rotation(0.3 * (2.0 * t).sin(), 0.5 * t, -0.2 * t.cos());
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let noise = Normal::new(0.0, 0.3f64.to_radians()).unwrap();
        let mut track = OrientationTrack::default();
        for k in 0..1000 {
            let t = k as f64 * 0.01;
            let n = Vector3::from_fn(|_, _| noise.sample(&mut rng));
            track.push(t, UnitQuaternion::from_scaled_axis(n) * truth(t));
        }
        let mut sq = 0.0;
        let mut count = 0;
        for k in 10..980 {
            let t = k as f64 * 0.01 + 0.0037;
            let q = track
                .at(t, crate::orientation::SMOOTHING_FRAMES / 30.0)
                .unwrap();
            sq += q.angle_to(&truth(t)).to_degrees().powi(2);
            count += 1;
        }
        let rms = (sq / count as f64).sqrt();
        // Raw noise of 0.3° per axis is √3 · 0.3° = 0.52° RMS; a parabola through about 10
        // samples keeps 0.48 of it (0.25° RMS).
        assert!(rms < 0.3, "{rms}");
        assert!(track.at(-1.0, 0.03).is_none() && track.at(20.0, 0.03).is_none());
    }
}
