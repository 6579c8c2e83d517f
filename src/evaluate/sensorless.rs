//! Running the sensorless tracker over a simulated session and comparing it with the truth:
//! accumulated elevational length and tilt, separately for the forward and reverse parts of a
//! sweep (the form of the paper's Tables 3 and 4), and an SVG plot.

use crate::capture::rf::{RfReader, RfRecord};
use crate::capture::CaptureError;
use crate::sensorless::calibrate::{calibrate, calibrate_tilt_shift};
use crate::sensorless::curves::{CurveError, DecorrelationCurves};
use crate::sensorless::tracker::{
    PatchGrid, SensorlessTracker, TrackedFrame, MAX_SPECKLE_CONTRAST,
};
use crate::session_dir::{SessionDir, SessionDirError};
use crate::signal::{EnvelopeConfig, EnvelopeDetector, EnvelopeError, EnvelopeFrame};
use crate::sim::Scenario;
use freehand_digitiser::RfFrame;
use nalgebra::{Isometry3, Point3, Vector3};
use serde::Serialize;
use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum EvaluateError {
    #[error(transparent)]
    Capture(#[from] CaptureError),
    #[error(transparent)]
    Curves(#[from] CurveError),
    #[error("{0}")]
    Envelope(#[from] EnvelopeError),
    #[error("{file}: {reason}")]
    Session { file: PathBuf, reason: String },
    #[error(transparent)]
    Scenario(#[from] crate::toml_file::TomlFileError),
    #[error(transparent)]
    Truth(#[from] SessionDirError),
}

/// A session's frames with their true poses.
pub struct SessionFrames {
    pub scenario: Scenario,
    pub envelopes: Vec<EnvelopeFrame>,
    /// `phantom_from_bscan` of every frame.
    pub truth: Vec<Isometry3<f64>>,
}

/// Loads a session directory: envelopes of its RF frames and the true poses.
pub fn load_session(dir: &SessionDir) -> Result<SessionFrames, EvaluateError> {
    let bad = |file: PathBuf, reason: String| EvaluateError::Session { file, reason };
    let scenario = Scenario::of_session(dir)?;
    let truth: Vec<Isometry3<f64>> = dir
        .read_truth_frames()?
        .into_iter()
        .map(|t| t.pose)
        .collect();
    let mut reader = RfReader::open(&dir.rf_capture())?;
    let g = *reader.geometry();
    let mut detector = EnvelopeDetector::new(g, &EnvelopeConfig::default())?;
    let mut rf = RfFrame::new(g);
    let mut envelopes = Vec::new();
    while let Some(r) = reader.next(&mut rf) {
        if r? == RfRecord::Frame {
            let mut e = detector.new_frame();
            detector.process(&rf, &mut e);
            envelopes.push(e);
        }
    }
    if envelopes.len() != truth.len() {
        return Err(bad(
            dir.rf_capture(),
            format!("{} frames, truth has {}", envelopes.len(), truth.len()),
        ));
    }
    Ok(SessionFrames {
        scenario,
        envelopes,
        truth,
    })
}

/// Curves from a session of pure elevational motion (the decorrelation-steps scenario).
pub fn calibrate_session(
    session: &SessionFrames,
    grid: &PatchGrid,
) -> Result<DecorrelationCurves, EvaluateError> {
    let frames: Vec<(f64, EnvelopeFrame)> = session
        .truth
        .iter()
        .zip(&session.envelopes)
        .map(|(p, e)| (p.translation.vector.z, e.clone()))
        .collect();
    Ok(calibrate(&frames, grid, 4.0, 0.05, 1.5)?)
}

/// `curves` with each band's tilt shift measured on a session of speckle that turns as it moves
/// (config/scenarios/decorrelation-tilt-steps.toml), pairs up to 1.5 mm apart as the curves'.
pub fn calibrate_tilt_session(
    curves: &DecorrelationCurves,
    session: &SessionFrames,
    grid: &PatchGrid,
) -> DecorrelationCurves {
    calibrate_tilt_shift(curves, &session.truth, &session.envelopes, grid, 1.5)
}

/// One part of a sweep (forward or reverse).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PartError {
    pub part: &'static str,
    pub frames: [usize; 2],
    pub true_length_mm: f64,
    pub length_mm: f64,
    pub length_error_mm: f64,
    pub length_error_percent: f64,
    pub true_tilt_deg: f64,
    pub tilt_deg: f64,
    pub tilt_error_deg: f64,
}

/// The evaluation of a session.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Evaluation {
    pub session: String,
    pub frames: usize,
    pub parts: Vec<PartError>,
    /// Per frame: true and reconstructed elevation (mm) and tilt (degrees).
    pub true_elevation_mm: Vec<f64>,
    pub elevation_mm: Vec<f64>,
    pub true_tilt_deg: Vec<f64>,
    pub tilt_deg: Vec<f64>,
}

/// The bias reductions beyond the plain method that an evaluation turns on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct BiasReduction {
    /// Leave out patches that are not fully developed speckle (intensity contrast above
    /// [`MAX_SPECKLE_CONTRAST`]).
    pub speckle_selection: bool,
    /// Compensate the correlation lost to electronic noise (per-patch S / (S + N) from the
    /// envelope's noise estimate, against the calibration's).
    pub noise: bool,
}

/// The tracker with the bias reductions `reduction` turns on.
pub fn tracker(
    curves: &DecorrelationCurves,
    grid: &PatchGrid,
    reduction: BiasReduction,
) -> SensorlessTracker {
    let mut tracker = default_tracker(curves, grid);
    if reduction.speckle_selection {
        tracker = tracker.with_speckle_selection(MAX_SPECKLE_CONTRAST);
    }
    if reduction.noise {
        tracker = tracker.with_noise_compensation();
    }
    tracker
}

/// The tracker with the default settings (references 1–4, no bias reduction turned on).
pub fn default_tracker(curves: &DecorrelationCurves, grid: &PatchGrid) -> SensorlessTracker {
    SensorlessTracker::new(curves.clone(), grid.clone(), vec![1, 2])
}

/// Elevational offset (mm) of the frame centre `c` and tilt (degrees) of every pose relative to
/// the first.
pub fn elevation_and_tilt(poses: &[Isometry3<f64>], c: Vector3<f64>) -> (Vec<f64>, Vec<f64>) {
    let first_inv = poses[0].inverse();
    poses
        .iter()
        .map(|p| {
            let rel = first_inv * p;
            (
                (rel * Point3::from(c)).z - c.z,
                rel.rotation.euler_angles().0.to_degrees(),
            )
        })
        .unzip()
}

/// A turn counts when the motion comes back this far from its furthest point (tremor is not a
/// direction change).
pub const TURN_MM: f64 = 0.5;

/// The frames where the true elevational motion turns back: each is the furthest point of its
/// leg, once the motion has come back from it by more than [`TURN_MM`].
pub fn turns(true_elevation: &[f64]) -> Vec<usize> {
    let mut turns = Vec::new();
    let (mut extreme, mut direction) = (0, 0.0f64);
    for (i, &z) in true_elevation.iter().enumerate() {
        let from = z - true_elevation[extreme];
        if direction == 0.0 {
            if from.abs() > TURN_MM {
                direction = from.signum();
                extreme = i;
            }
        } else if from * direction > 0.0 {
            extreme = i;
        } else if -from * direction > TURN_MM {
            turns.push(extreme);
            direction = -direction;
            extreme = i;
        }
    }
    turns
}

/// How far a held probe's place wanders (the hand's tremor): frames that all stay within this
/// of each other are held at one place.
pub const HOLD_BAND_MM: f64 = 0.06;

/// The fewest frames that make a hold (0.27 s at 30 frames/s): fewer are a turn's own
/// slowing down.
pub const HOLD_MIN_FRAMES: usize = 8;

/// The last frame of the hold at turn `t` (a [`turns`] frame): the last of the frames after it
/// that all stay within [`HOLD_BAND_MM`] of each other, when there are at least
/// [`HOLD_MIN_FRAMES`] — `t` itself otherwise (the probe goes straight back). While held the
/// probe goes neither on nor back, so a turn through a hold is decided when it leaves.
pub fn turn_hold_end(true_elevation: &[f64], t: usize) -> usize {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    let held = true_elevation[t + 1..]
        .iter()
        .take_while(|&&z| {
            (lo, hi) = (lo.min(z), hi.max(z));
            hi - lo <= HOLD_BAND_MM
        })
        .count();
    if held >= HOLD_MIN_FRAMES {
        t + held
    } else {
        t
    }
}

/// The parts of a sweep, split at its [`turns`]: "forward", then "reverse", "forward" … .
pub fn sweep_parts(true_elevation: &[f64]) -> Vec<(&'static str, usize, usize)> {
    let n = true_elevation.len();
    let mut bounds = vec![0];
    bounds.extend(turns(true_elevation));
    bounds.push(n.saturating_sub(1));
    bounds
        .windows(2)
        .enumerate()
        .map(|(k, w)| {
            let name = if k % 2 == 0 { "forward" } else { "reverse" };
            (name, w[0], w[1])
        })
        .collect()
}

/// Length (along the true direction of motion) and tilt of frames `a..=b` of a reconstruction
/// against the truth.
pub fn part_error(
    (part, a, b): (&'static str, usize, usize),
    truth: (&[f64], &[f64]),
    reconstruction: (&[f64], &[f64]),
) -> PartError {
    let (true_elevation, true_tilt) = truth;
    let (elevation, tilt) = reconstruction;
    let true_step = true_elevation[b] - true_elevation[a];
    let true_length = true_step.abs();
    // Along the part's true direction: a part tracked the wrong way has a negative length
    // (an error below −100 %), not the length of its mirror image.
    let length = (elevation[b] - elevation[a]) * if true_step < 0.0 { -1.0 } else { 1.0 };
    let tt = true_tilt[b] - true_tilt[a];
    let tr = tilt[b] - tilt[a];
    PartError {
        part,
        frames: [a, b],
        true_length_mm: true_length,
        length_mm: length,
        length_error_mm: length - true_length,
        length_error_percent: if true_length > 0.0 {
            (length - true_length) / true_length * 100.0
        } else {
            0.0
        },
        true_tilt_deg: tt,
        tilt_deg: tr,
        tilt_error_deg: tr - tt,
    }
}

/// Every one of `frames` frames pushed into `tracker` by `push` (given the frame's index): each
/// frame's state as pushed (what went out live) and as it finally stands (revised by a turn
/// found later, or by later frames seeing a frame placed unseen).
pub fn track_frames(
    tracker: &mut SensorlessTracker,
    frames: usize,
    push: &mut dyn FnMut(&mut SensorlessTracker, usize) -> TrackedFrame,
) -> (Vec<TrackedFrame>, Vec<TrackedFrame>) {
    let (mut pushed, mut last) = (Vec::with_capacity(frames), Vec::with_capacity(frames));
    for f in 0..frames {
        let state = push(tracker, f);
        pushed.push(state);
        last.push(state);
        tracker.apply_revision(&mut last);
    }
    (pushed, last)
}

/// Tracks the session's frames and compares with the truth.
pub fn evaluate(
    session: &SessionFrames,
    curves: &DecorrelationCurves,
    grid: &PatchGrid,
    reduction: BiasReduction,
) -> Evaluation {
    let mut tracker = tracker(curves, grid, reduction);
    let (_, states) = track_frames(&mut tracker, session.envelopes.len(), &mut |t, f| {
        t.push(&session.envelopes[f])
    });
    let elevation: Vec<f64> = states.iter().map(|t| t.elevation_mm).collect();
    let tilt: Vec<f64> = states.iter().map(|t| t.tilt.to_degrees()).collect();
    let (true_elevation, true_tilt) = elevation_and_tilt(&session.truth, session.scenario.centre());
    let parts = sweep_parts(&true_elevation)
        .into_iter()
        .map(|span| part_error(span, (&true_elevation, &true_tilt), (&elevation, &tilt)))
        .collect();
    Evaluation {
        session: session.scenario.name.clone(),
        frames: elevation.len(),
        parts,
        true_elevation_mm: true_elevation,
        elevation_mm: elevation,
        true_tilt_deg: true_tilt,
        tilt_deg: tilt,
    }
}

/// Accumulated elevational offset and tilt against frame number, truth and reconstruction.
pub fn plot_svg(e: &Evaluation) -> String {
    super::figure::elevation_tilt_svg(
        &e.session,
        &[
            super::figure::Trace {
                name: "truth",
                elevation_mm: &e.true_elevation_mm,
                tilt_deg: &e.true_tilt_deg,
            },
            super::figure::Trace {
                name: "sensorless",
                elevation_mm: &e.elevation_mm,
                tilt_deg: &e.tilt_deg,
            },
        ],
    )
}

impl Evaluation {
    /// The paper's table form.
    pub fn table(&self) -> String {
        let mut s = format!("{} ({} frames)\n", self.session, self.frames);
        s += "part      frames     length (mm)   sensorless (mm)   error (mm)   error (%)   tilt (°)   sensorless (°)   tilt error (°)\n";
        for p in &self.parts {
            s += &format!(
                "{:<9} {:>4}–{:<4}  {:>11.2}   {:>15.2}   {:>10.2}   {:>9.1}   {:>8.2}   {:>14.2}   {:>14.2}\n",
                p.part, p.frames[0], p.frames[1], p.true_length_mm, p.length_mm, p.length_error_mm, p.length_error_percent, p.true_tilt_deg, p.tilt_deg, p.tilt_error_deg
            );
        }
        s
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_part_tracked_the_wrong_way_has_a_negative_length() {
        // Out 2 mm and back; the reconstruction goes on instead of coming back.
        let truth = [0.0, 1.0, 2.0, 1.0, 0.0];
        let tracked = [0.0, 1.0, 2.0, 3.0, 4.0];
        let tilt = [0.0; 5];
        let back = super::part_error(("reverse", 2, 4), (&truth, &tilt), (&tracked, &tilt));
        assert_eq!((back.true_length_mm, back.length_mm), (2.0, -2.0));
        assert_eq!(back.length_error_percent, -200.0);
        let forward = super::part_error(("forward", 0, 2), (&truth, &tilt), (&tracked, &tilt));
        assert_eq!(forward.length_error_percent, 0.0);
    }

    #[test]
    fn turns_are_the_furthest_points_of_legs_that_come_back_more_than_half_a_millimetre() {
        let tremor = |i: usize| 0.02 * (i as f64 * 2.1).sin();
        // Frames 0..=n at `base(frame)` with `scale` of the tremor.
        let trembling = |n: usize, scale: f64, base: &dyn Fn(f64) -> f64| -> Vec<f64> {
            (0..=n)
                .map(|i| base(i as f64) + scale * tremor(i))
                .collect()
        };
        // Out to 5 at frame 50, back to 2 at frame 80, out again to 4 at frame 100.
        let z = trembling(100, 1.0, &|i| {
            if i <= 50.0 {
                0.1 * i
            } else if i <= 80.0 {
                5.0 - 0.1 * (i - 50.0)
            } else {
                2.0 + 0.1 * (i - 80.0)
            }
        });
        let t = super::turns(&z);
        assert_eq!(t.len(), 2, "{t:?}");
        assert!(t[0].abs_diff(50) <= 1 && t[1].abs_diff(80) <= 1, "{t:?}");
        let parts = super::sweep_parts(&z);
        assert_eq!(
            parts.iter().map(|p| p.0).collect::<Vec<_>>(),
            ["forward", "reverse", "forward"]
        );
        assert_eq!((parts[0].1, parts[2].2), (0, 100));
        // Tremor alone, and a sweep backwards from the start: no turn.
        assert!(super::turns(&(0..100).map(tremor).collect::<Vec<_>>()).is_empty());
        assert!(super::turns(&(0..100).map(|i| -0.1 * i as f64).collect::<Vec<_>>()).is_empty());
        // Straight back: the turn is its own hold's end; held 20 frames (trembling) first: the
        // hold ends at the last held frame.
        assert_eq!(super::turn_hold_end(&z, t[0]), t[0]);
        let held = trembling(80, 0.8, &|i| {
            if i <= 40.0 {
                0.1 * i
            } else if i <= 60.0 {
                4.0
            } else {
                4.0 - 0.1 * (i - 60.0)
            }
        });
        let t = super::turns(&held);
        assert_eq!(t.len(), 1, "{t:?}");
        assert!((40..=60).contains(&t[0]), "{t:?}");
        assert_eq!(super::turn_hold_end(&held, t[0]), 60);
    }
}
