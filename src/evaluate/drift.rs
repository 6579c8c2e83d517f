//! Drift correction against a simulated session's truth, in the form of the paper's Tables 3 and
//! 4: the sweep tracked from its images, then corrected with the MT9-B (orientation-only, batch)
//! and, when the session has one, with the 6-DOF tracker (batch); each method's accumulated
//! elevational length and tilt per part of the sweep.
//!
//! Inputs as the daemon will have them: the frames' commit times on the host clock, the MT9-B's
//! samples replayed from the serial capture on the same clock, shifted by the calibration file's
//! temporal offset and fitted at each frame's time (a local quadratic fit over ± 1.5 frames;
//! the tracker's samples the same way),
//! turned into the B-scan's orientation M_f = R_GS(f) · R_SB with the calibration's R_SB.
//!
//! Where the MT9-B's heading disagrees with the images' ([`crate::drift::magnetic`]) the
//! orientation methods take it from the images instead (the batch methods with the repairs over
//! the finished sweep, the incremental one with the repairs as they came live). Each part
//! reports, besides length and tilt, the worst yaw error over its frames: a heading disturbance
//! that comes and goes within a part leaves its end unchanged.

use super::sensorless::{
    elevation_and_tilt, part_error, sweep_parts, track_frames, tracker as tracker_for,
    BiasReduction, PartError, SessionFrames,
};
use crate::calibrate::streams::{seconds, OrientationTrack};
use crate::capture::tracker::TrackerSample;
use crate::drift::magnetic::{self, heading_errors, HeadingConfig, HeadingMonitor};
use crate::drift::{
    correct_orientation, correct_six_dof_weighted, fuse_orientations, CorrectionError,
    IncrementalOrientation, IncrementalSixDof, OrientationFusion, SixDofCurves,
};
use crate::orientation::{
    local_polynomial_fit, local_quadratic_fit, tilt_yaw_roll, SMOOTHING_FRAMES,
};
use crate::sensorless::{DecorrelationCurves, PatchGrid, SensorlessTracker, TrackedFrame};
use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use serde::Serialize;
use std::collections::BTreeMap;

/// Why a drift evaluation could not run.
#[derive(Debug, thiserror::Error)]
pub enum DriftEvaluationError {
    #[error("no MT9-B orientation at frame {frame} (t = {time_s:.3} s): the sensor's stream has a gap there or does not cover it")]
    NoOrientation { frame: usize, time_s: f64 },
    #[error("no tracker pose at frame {frame} (t = {time_s:.3} s): the tracker's stream does not cover it")]
    NoTrackerPose { frame: usize, time_s: f64 },
    #[error(transparent)]
    Correction(#[from] CorrectionError),
}

/// One method's result on a part.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MethodResult {
    pub length_mm: f64,
    pub length_error_mm: f64,
    pub length_error_percent: f64,
    pub tilt_deg: f64,
    pub tilt_error_deg: f64,
    /// The largest |yaw error| over the part's frames, each frame's yaw accumulated from the
    /// part's first (degrees).
    pub worst_yaw_error_deg: f64,
}

impl MethodResult {
    fn new(p: &PartError, worst_yaw_error_deg: f64) -> MethodResult {
        MethodResult {
            length_mm: p.length_mm,
            length_error_mm: p.length_error_mm,
            length_error_percent: p.length_error_percent,
            tilt_deg: p.tilt_deg,
            tilt_error_deg: p.tilt_error_deg,
            worst_yaw_error_deg,
        }
    }
}

/// Every frame's yaw (about the B-scan's y; degrees) against the part's first frame `a`, worst
/// over frames a..=b against the truth's.
fn worst_yaw_error(truth: &[Isometry3<f64>], poses: &[Isometry3<f64>], a: usize, b: usize) -> f64 {
    let yaw = |p: &[Isometry3<f64>], f: usize| {
        tilt_yaw_roll(&(p[a].rotation.inverse() * p[f].rotation))[1].to_degrees()
    };
    (a..=b)
        .map(|f| (yaw(poses, f) - yaw(truth, f)).abs())
        .fold(0.0, f64::max)
}

/// A part of the sweep with every method's result.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DriftPart {
    pub part: &'static str,
    pub frames: [usize; 2],
    pub true_length_mm: f64,
    pub true_tilt_deg: f64,
    pub methods: BTreeMap<&'static str, MethodResult>,
}

/// The evaluation of a session.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DriftEvaluation {
    pub session: String,
    pub parts: Vec<DriftPart>,
    /// The frames whose measured heading was found disturbed (a magnetic disturbance): the
    /// orientation methods took their heading from the images.
    pub heading_disturbed_frames: Vec<usize>,
    /// Per frame, the truth's and every method's accumulated elevation at the frame centre (mm)
    /// and tilt (degrees): the figure's traces ([`DriftEvaluation::figure_svg`]).
    #[serde(skip)]
    pub series: Vec<Series>,
}

/// One reconstruction's per-frame series.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    pub name: &'static str,
    pub elevation_mm: Vec<f64>,
    pub tilt_deg: Vec<f64>,
}

/// The MT9-B's B-scan orientation M_f at every frame: the track at the frame's commit time minus
/// the sensor offset (the offset is added to the sensor's timestamps), fitted over
/// ± [`SMOOTHING_FRAMES`] frame intervals, times R_SB.
pub fn measured_orientations(
    session: &SessionFrames,
    sensor: &OrientationTrack,
    r_sb: UnitQuaternion<f64>,
    sensor_offset_s: f64,
) -> Result<Vec<UnitQuaternion<f64>>, DriftEvaluationError> {
    let times = frame_times(session);
    let half_window = SMOOTHING_FRAMES * frame_interval(&times);
    times
        .iter()
        .enumerate()
        .map(|(frame, &t)| {
            sensor
                .at(t - sensor_offset_s, half_window)
                .map(|q_gs| q_gs * r_sb)
                .ok_or(DriftEvaluationError::NoOrientation { frame, time_s: t })
        })
        .collect()
}

/// The frames' times on the host clock (their commit times), seconds.
fn frame_times(session: &SessionFrames) -> Vec<f64> {
    session
        .envelopes
        .iter()
        .map(|e| seconds(e.committed.as_nanos()))
        .collect()
}

/// The shortest interval between frames (s), at most 0.1 s.
fn frame_interval(times: &[f64]) -> f64 {
    times
        .windows(2)
        .map(|w| w[1] - w[0])
        .fold(f64::INFINITY, f64::min)
        .min(0.1)
}

/// The tracker's pose at every frame: its samples (sorted by time) at the frame's time minus the
/// tracker offset, fitted over ± [`SMOOTHING_FRAMES`] frame intervals as the MT9-B's are (a
/// parabola in time through the translations and the rotation vectors, which averages the
/// tracker's jitter), or interpolated between the two neighbours where that window holds fewer
/// than three samples (translation linearly, rotation by SLERP); within one sample interval
/// before the first or after the last sample, that sample.
pub fn tracker_poses(
    session: &SessionFrames,
    samples: &[TrackerSample],
    tracker_offset_s: f64,
) -> Result<Vec<Isometry3<f64>>, DriftEvaluationError> {
    let times = frame_times(session);
    let half_window = SMOOTHING_FRAMES * frame_interval(&times);
    times
        .into_iter()
        .enumerate()
        .map(|(frame, t)| {
            tracker_pose_at(samples, t - tracker_offset_s, half_window)
                .ok_or(DriftEvaluationError::NoTrackerPose { frame, time_s: t })
        })
        .collect()
}

/// The tracker's pose at `at` (its clock) from its samples (sorted by time), as
/// [`tracker_poses`] takes it; `None` outside the samples.
fn tracker_pose_at(samples: &[TrackerSample], at: f64, half_window: f64) -> Option<Isometry3<f64>> {
    let time = |s: &TrackerSample| seconds(s.at.as_nanos());
    let interval = samples
        .windows(2)
        .map(|w| time(&w[1]) - time(&w[0]))
        .fold(f64::INFINITY, f64::min);
    let i = samples.partition_point(|s| time(s) < at);
    let (a, b) = match (
        i.checked_sub(1).and_then(|k| samples.get(k)),
        samples.get(i),
    ) {
        (Some(a), Some(b)) => {
            let window = &samples[samples.partition_point(|s| time(s) < at - half_window)
                ..samples.partition_point(|s| time(s) <= at + half_window)];
            if window.len() >= 3 {
                let rotation =
                    local_quadratic_fit(window.iter().map(|s| (time(s), s.pose.rotation)), at);
                let translation = local_polynomial_fit(
                    window.iter().map(|s| (time(s), s.pose.translation.vector)),
                    at,
                    2,
                );
                if let (Some(rotation), Some(translation)) = (rotation, translation) {
                    return Some(Isometry3::from_parts(translation.into(), rotation));
                }
            }
            (a, b)
        }
        (None, Some(b)) if time(b) - at <= interval => (b, b),
        (Some(a), None) if at - time(a) <= interval => (a, a),
        _ => return None,
    };
    let span = time(b) - time(a);
    let u = if span > 0.0 {
        (at - time(a)) / span
    } else {
        0.0
    };
    let translation = a
        .pose
        .translation
        .vector
        .lerp(&b.pose.translation.vector, u);
    let rotation = a.pose.rotation.slerp(&b.pose.rotation, u);
    Some(Isometry3::from_parts(translation.into(), rotation))
}

/// How far back (frame intervals) the live 6-DOF fit's tracker positions reach
/// ([`carried_tracker_poses`]): about twelve samples at 60 Hz. The mean's jitter falls as the
/// span grows and what the track misreads of the motion across it (its distances a few per cent
/// long) rises; 3, 4, 6 and 9 were measured (docs/drift-correction.md, twenty-fourth change).
pub const CARRIED_FRAMES: f64 = 6.0;

/// How many frames back [`track_scale`] compares the track with the tracker.
pub const TRACK_SCALE_FRAMES: usize = 20;

/// How long the images' track is against the tracker lately: the slope of the tracker's
/// elevational displacements on the track's, both in the frame's own axes, over the last
/// [`TRACK_SCALE_FRAMES`] frames whose readings are complete — `poses` (the parabola's) reach
/// ± 1.5 frame intervals, so the newest two are left out and nothing after the newest frame is
/// used. 1 with fewer than eight frames or where the track moved less than 0.25 mm (standard
/// deviation of its displacements: a still probe, or tremor); within 0.8–1.2.
fn track_scale(centre: Point3<f64>, track: &[Isometry3<f64>], poses: &[Isometry3<f64>]) -> f64 {
    if track.len() < 8 {
        return 1.0;
    }
    let newest = track.len() - 3;
    let oldest = newest.saturating_sub(TRACK_SCALE_FRAMES);
    let (track_to, poses_to) = (track[newest].inverse(), poses[newest].inverse());
    let pairs: Vec<(f64, f64)> = (oldest..=newest)
        .map(|j| {
            (
                (track_to * track[j] * centre).z - centre.z,
                (poses_to * poses[j] * centre).z - centre.z,
            )
        })
        .collect();
    let n = pairs.len() as f64;
    let (mean_track, mean_tracker) = (
        pairs.iter().map(|p| p.0).sum::<f64>() / n,
        pairs.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let spread: f64 = pairs.iter().map(|p| (p.0 - mean_track).powi(2)).sum();
    if spread < n * 0.25 * 0.25 {
        return 1.0;
    }
    let covariance: f64 = pairs
        .iter()
        .map(|p| (p.0 - mean_track) * (p.1 - mean_tracker))
        .sum();
    (covariance / spread).clamp(0.8, 1.2)
}

/// The tracker's poses at the frames as the live 6-DOF fit takes them: each frame's centre from
/// the tracker's samples of the last [`CARRIED_FRAMES`] frame intervals (within the track's
/// span), each carried to the frame's time along the images' track — A = S_f⁻¹ · S(τ), S
/// interpolated between its frames, the centre P_k · A⁻¹ · c — and averaged; the rotation stays
/// `poses`' (the parabola of [`tracker_poses`]). Where fewer than three samples fall in the
/// span, the pose stays as it is.
///
/// The track's motion is scaled by [`track_scale`] first: carried along a track 3–4 % long, the
/// samples (on average three frame intervals back) land some 0.006 mm ahead of the frame.
///
/// Why: each pose the live fit publishes is pinned to the newest tracker pose, and the parabola
/// through ± [`SMOOTHING_FRAMES`] frame intervals cuts a reversal's corner (a V of speed v read
/// 3hv/16 short at its apex, h the half-window) and leaves about 0.6 of a sample's jitter. The
/// images see the turn; carried along them the samples keep it, and a mean of twelve leaves 0.3
/// of the jitter. Frame f's value needs the track up to frame f only (`track` as pushed).
pub fn carried_tracker_poses(
    times: &[f64],
    centre: Point3<f64>,
    track: &[Isometry3<f64>],
    samples: &[TrackerSample],
    tracker_offset_s: f64,
    poses: &[Isometry3<f64>],
) -> Vec<Isometry3<f64>> {
    if times.len() < 2 {
        return poses.to_vec();
    }
    let span = CARRIED_FRAMES * frame_interval(times);
    // A sample's time on the frames' clock (the offset is added to the tracker's stamps).
    let time = |s: &TrackerSample| seconds(s.at.as_nanos()) + tracker_offset_s;
    let track_at = |tau: f64| -> Isometry3<f64> {
        let j = times
            .partition_point(|&t| t <= tau)
            .clamp(1, times.len() - 1)
            - 1;
        let gap = times[j + 1] - times[j];
        let u = if gap > 0.0 {
            ((tau - times[j]) / gap).clamp(0.0, 1.0)
        } else {
            0.0
        };
        track[j].lerp_slerp(&track[j + 1], u)
    };
    times
        .iter()
        .zip(track.iter().zip(poses))
        .enumerate()
        .map(|(f, (&t, (s_f, pose)))| {
            let scale = track_scale(centre, &track[..=f], &poses[..=f]);
            let from = (t - span).max(times[0]);
            let window = &samples[samples.partition_point(|s| time(s) < from)
                ..samples.partition_point(|s| time(s) <= t)];
            if window.len() < 3 {
                return *pose;
            }
            let to_frame = s_f.inverse();
            let sum: Vector3<f64> = window
                .iter()
                .map(|s| {
                    let mut motion = to_frame * track_at(time(s));
                    motion.translation.vector *= scale;
                    (s.pose * (motion.inverse() * centre)).coords
                })
                .sum();
            let carried = sum / window.len() as f64;
            Isometry3::from_parts(
                (carried - pose.rotation * centre.coords).into(),
                pose.rotation,
            )
        })
        .collect()
}

/// How far before the sweep's first frame and after its last the tracker's samples are read
/// for those two frames ([`sweep_end_readings`]).
pub const SWEEP_END_SPAN_S: f64 = 0.5;

/// The variance of a frame's tracker reading through the parabola of [`tracker_poses`], in
/// samples' variances: it keeps about 0.6 of a sample's jitter.
const PARABOLA_VARIANCE: f64 = 0.36;

/// The sweep's first and last frames read through the tracker's samples before and after the
/// sweep, with the weights the batch 6-DOF fit gives them (every other frame: its pose in
/// `poses`, the parabola's, weight 1).
///
/// Why: the corrected sweep's ends are a polynomial's ends, where one reading moves the fit
/// most, and the parabola there is half stillness, half motion (a sweep that starts at speed v
/// is read 3hv/32 ahead for a half-window h). The tracker streams before the operator records
/// and after the sweep: its samples of the [`SWEEP_END_SPAN_S`] before the first frame (after
/// the last) see no motion of the sweep's and average some thirty samples
/// ([`still_or_moving_reading`]: their mean where the probe was still, the line through them
/// where it moved). The frame's weight is [`PARABOLA_VARIANCE`] over the reading's variance in
/// samples' variances along the sweep (at least 1: about 11 for thirty still samples, 2.9 by the
/// line). The position is the frame centre's; the rotation stays the parabola's. Where fewer
/// than ten samples are there, the frame keeps its pose and weight 1.
pub fn sweep_end_readings(
    times: &[f64],
    centre: Point3<f64>,
    samples: &[TrackerSample],
    tracker_offset_s: f64,
    poses: &[Isometry3<f64>],
) -> (Vec<Isometry3<f64>>, Vec<f64>) {
    let mut poses = poses.to_vec();
    let mut weights = vec![1.0; poses.len()];
    let (Some(&first), Some(&last)) = (times.first(), times.last()) else {
        return (poses, weights);
    };
    // A sample's time on the frames' clock (the offset is added to the tracker's stamps).
    let time = |s: &TrackerSample| seconds(s.at.as_nanos()) + tracker_offset_s;
    let mut read = |f: usize, from: f64, to: f64| {
        let window = &samples[samples.partition_point(|s| time(s) < from)
            ..samples.partition_point(|s| time(s) <= to)];
        if window.len() < 10 {
            return;
        }
        // In the frame's axes: along the sweep (z), across it and axially.
        let rotation = poses[f].rotation;
        let Some((in_frame, variance)) = still_or_moving_reading(window.iter().map(|s| {
            (
                time(s) - times[f],
                rotation.inverse() * (s.pose * centre).coords,
            )
        })) else {
            return;
        };
        let at_frame = rotation * in_frame;
        poses[f] = Isometry3::from_parts((at_frame - rotation * centre.coords).into(), rotation);
        // The weight is the elevation's: the reading is there for the sweep's length.
        weights[f] = (PARABOLA_VARIANCE / variance.z).max(1.0);
    };
    read(0, first - SWEEP_END_SPAN_S, first);
    let end = times.len() - 1;
    read(end, last, last + SWEEP_END_SPAN_S);
    (poses, weights)
}

/// A position at time 0 from samples `(t, position)` taken on one side of it, while the probe
/// was still or moving steadily: per component, the samples' mean where they show no motion,
/// the line through them where they do; with each component's variance in samples' variances.
///
/// The line reads the position at 0 without bias either way, but extrapolated past the
/// samples' span it keeps four times the variance of their mean (1/n + t̄²/Σ(t − t̄)², t̄ half
/// the span away): the mean is the better reading where the probe was still, as a sweep
/// detected by stillness starts and ends, and a biased one where it moved. So a component
/// takes the line only where its slope is significant — beyond [`MOVING_T_SQUARED`] times its
/// variance from the line's residuals.
/// Over half a second of the simulated tracker (thirty samples, 0.046 mm of jitter per axis)
/// that is 0.15 mm/s: a probe creeping slower than that reads up to about 0.04 mm behind, twice
/// the line's own standard deviation, where a still one reads with half of it. Each component
/// on its own: the probe's pressure moves it axially over half a second (1.5 Hz) while it stays
/// where it is along the sweep. `None` with fewer than three samples or all at one time.
fn still_or_moving_reading<I>(samples: I) -> Option<(Vector3<f64>, Vector3<f64>)>
where
    I: Iterator<Item = (f64, Vector3<f64>)> + Clone,
{
    let (mut n, mut sum_t, mut sum_p) = (0usize, 0.0, Vector3::zeros());
    for (t, p) in samples.clone() {
        n += 1;
        sum_t += t;
        sum_p += p;
    }
    if n < 3 {
        return None;
    }
    let (mean_t, mean_p) = (sum_t / n as f64, sum_p / n as f64);
    let (mut spread, mut moment) = (0.0, Vector3::zeros());
    for (t, p) in samples.clone() {
        spread += (t - mean_t).powi(2);
        moment += (t - mean_t) * (p - mean_p);
    }
    if spread <= 0.0 {
        return None;
    }
    let slope = moment / spread;
    let residual = samples
        .map(|(t, p)| (p - mean_p - slope * (t - mean_t)).map(|r| r * r))
        .fold(Vector3::zeros(), |sum, r| sum + r);
    let (mut reading, mut variance) = (mean_p, Vector3::repeat(1.0 / n as f64));
    for k in 0..3 {
        let slope_variance = residual[k] / (n - 2) as f64 / spread;
        if slope[k] * slope[k] > MOVING_T_SQUARED * slope_variance {
            reading[k] -= slope[k] * mean_t;
            variance[k] += mean_t * mean_t / spread;
        }
    }
    Some((reading, variance))
}

/// A slope is motion beyond this many times its variance (the square of Student's t, exceeded
/// with probability 0.01 by a still probe's samples).
const MOVING_T_SQUARED: f64 = 6.63;

/// What the correction uses besides the images: the MT9-B's stream with its calibration, and the
/// tracker's samples with their offset when the session has a tracker.
pub struct DriftInputs<'a> {
    pub sensor: &'a OrientationTrack,
    pub r_sb: UnitQuaternion<f64>,
    pub sensor_offset_s: f64,
    pub tracker: Option<(&'a [TrackerSample], f64)>,
}

/// A method's name and its pose of every frame.
pub type MethodPoses = (&'static str, Vec<Isometry3<f64>>);

/// What [`drift_methods`] gives: every method's poses, and the frames whose measured heading was
/// found disturbed (a magnetic disturbance) and taken from the images.
pub struct DriftMethods {
    pub poses: Vec<MethodPoses>,
    pub heading_disturbed: Vec<bool>,
}

impl DriftMethods {
    /// Every method against the session's truth ([`compare`]), with the disturbed frames.
    pub fn evaluation(&self, session: &SessionFrames) -> DriftEvaluation {
        let mut evaluation = compare(
            &session.scenario.name,
            &session.truth,
            session.scenario.centre(),
            &self.poses,
        );
        evaluation.heading_disturbed_frames = (0..self.heading_disturbed.len())
            .filter(|&f| self.heading_disturbed[f])
            .collect();
        evaluation
    }
}

/// The methods of [`drift_methods`], by name.
pub const METHODS: [&str; 7] = [
    "sensorless",
    "orientation",
    "orientation_filtered",
    "orientation_incremental",
    "six_dof",
    "six_dof_filtered",
    "six_dof_incremental",
];

/// Tracks the session, corrects it with the MT9-B (and the tracker, when given) and compares
/// every method with the truth.
pub fn evaluate_drift(
    session: &SessionFrames,
    inputs: &DriftInputs<'_>,
    curves: &DecorrelationCurves,
    grid: &PatchGrid,
    reduction: BiasReduction,
) -> Result<DriftEvaluation, DriftEvaluationError> {
    Ok(drift_methods(session, inputs, curves, grid, reduction)?.evaluation(session))
}

/// Every method's pose of every frame (`recon_from_bscan`, the reconstruction's frame each):
/// the images alone, corrected with the MT9-B (batch, filtered, incremental as first
/// published) and, with a tracker, 6-DOF (batch, and on the sweep filtered with the tracker's
/// orientations batch and incremental as first published) — in the order of [`METHODS`] (the
/// six_dof methods only with a tracker); and the frames whose measured heading was found
/// disturbed over the whole sweep.
pub fn drift_methods(
    session: &SessionFrames,
    inputs: &DriftInputs<'_>,
    curves: &DecorrelationCurves,
    grid: &PatchGrid,
    reduction: BiasReduction,
) -> Result<DriftMethods, DriftEvaluationError> {
    let centre = session.scenario.centre();
    let poses = |states: &[TrackedFrame]| -> Vec<Isometry3<f64>> {
        states
            .iter()
            .map(|t| SensorlessTracker::pose(t, centre))
            .collect()
    };
    // Each frame's state as pushed (what went out live) and as it finally stands (a turn found
    // later revises the frames since): the incremental methods take the first, the batch ones
    // the second.
    let track = |push: &mut dyn FnMut(&mut SensorlessTracker, usize) -> TrackedFrame| {
        let mut tracker = tracker_for(curves, grid, reduction);
        track_frames(&mut tracker, session.envelopes.len(), push)
    };
    let (_, last) = track(&mut |t, f| t.push(&session.envelopes[f]));
    let sensorless = poses(&last);
    let measured =
        measured_orientations(session, inputs.sensor, inputs.r_sb, inputs.sensor_offset_s)?;
    // The same sweep tracked with the measured orientation: tilt and yaw from the sensor, the
    // distance estimates through the RANSAC filter; the images' own yaw beside, to check the
    // sensor's heading with. Where it is disturbed the measurement is repaired (the heading
    // from the images) and the sweep tracked again with it.
    let oriented = |measured: &[UnitQuaternion<f64>]| {
        track(&mut |t, f| t.push_oriented(&session.envelopes[f], measured[f]))
    };
    let (mut pushed, mut last) = oriented(&measured);
    let image_yaw: Vec<f64> = last.iter().map(|t| t.image_yaw).collect();
    let errors = heading_errors(&image_yaw, &measured, HeadingConfig::default());
    let fixed: Vec<UnitQuaternion<f64>> = measured
        .iter()
        .zip(&errors)
        .map(|(m, e)| e.map_or(*m, |e| magnetic::repaired(*m, e)))
        .collect();
    if errors.iter().any(Option::is_some) {
        (pushed, last) = oriented(&fixed);
    }
    let (filtered_live, filtered) = (poses(&pushed), poses(&last));
    let image_yaw_live: Vec<f64> = pushed.iter().map(|t| t.image_yaw).collect();
    // The filtered sweep corrected incrementally, each frame's pose as first published (what
    // a subscriber saw live): the heading checked frame by frame, the frames of a disturbance
    // repaired once it is seen (late measurements, as the daemon gives them).
    let mut incremental = IncrementalOrientation::new(centre);
    let mut monitor = HeadingMonitor::new(HeadingConfig::default());
    let mut published = Vec::with_capacity(filtered_live.len());
    for (f, ((s, m), yaw)) in filtered_live
        .iter()
        .zip(&measured)
        .zip(&image_yaw_live)
        .enumerate()
    {
        let check = monitor.push(*yaw, Some(*m));
        if let Some(since) = check.since.or(check.ended) {
            // The disturbance's frames before this one repaired again: their errors are
            // revised as the frames after them come, and bridged to the sensor's when it ends
            // (`HeadingMonitor::heading_error`).
            for (k, m) in measured.iter().enumerate().take(f).skip(since) {
                if let Some(e) = monitor.heading_error(k) {
                    incremental.set_measured(k, magnetic::repaired(*m, e));
                }
            }
        }
        let now = if check.disturbed() {
            monitor
                .heading_error(f)
                .map_or(*m, |e| magnetic::repaired(*m, e))
        } else {
            *m
        };
        published.push(incremental.push(*s, now));
    }
    let corrected = correct_orientation(&sensorless, &fixed, centre)?;
    let filtered = correct_orientation(&filtered, &fixed, centre)?;
    let disturbed = errors.iter().map(Option::is_some).collect();
    let six_dof = match inputs.tracker {
        Some((samples, offset)) => {
            let p = tracker_poses(session, samples, offset)?;
            // The tracker measures orientation too (optically: no magnetic disturbance), and
            // turned halfway to the MT9-B's inclination (`drift::fusion`) it is what the sweep
            // is tracked with — tilt and yaw per pair, the distances through the RANSAC filter —
            // for the filtered 6-DOF fit (G's vertical in the tracker's frame from the whole
            // sweep) and, as pushed, the incremental one (the vertical from the frames so far),
            // as the orientation methods do with the MT9-B alone. That track's orientations are
            // measured, so its fit corrects positions only.
            let rotations: Vec<UnitQuaternion<f64>> = p.iter().map(|p| p.rotation).collect();
            let (_, by_sensors) = oriented(&fuse_orientations(&rotations, &measured));
            let mut fusion = OrientationFusion::default();
            let live: Vec<UnitQuaternion<f64>> = rotations
                .iter()
                .zip(&measured)
                .map(|(p, m)| {
                    fusion.observe(p, m);
                    fusion.fused(p, m)
                })
                .collect();
            let (pushed, _) = oriented(&live);
            Some(six_dof_methods(
                &SixDofTracks {
                    times: &frame_times(session),
                    sensorless: &sensorless,
                    by_sensors: &poses(&by_sensors),
                    pushed: &poses(&pushed),
                    samples,
                    tracker_offset_s: offset,
                    tracker: &p,
                },
                centre,
            )?)
        }
        None => None,
    };
    let mut methods = vec![
        ("sensorless", sensorless),
        ("orientation", corrected.poses),
        ("orientation_filtered", filtered.poses),
        ("orientation_incremental", published),
    ];
    methods.extend(six_dof.into_iter().flatten());
    Ok(DriftMethods {
        poses: methods,
        heading_disturbed: disturbed,
    })
}

/// What the 6-DOF methods correct, and with what ([`six_dof_methods`]).
pub struct SixDofTracks<'a> {
    /// The frames' times on the host clock (s).
    pub times: &'a [f64],
    /// The images alone, every frame as it finally stands.
    pub sensorless: &'a [Isometry3<f64>],
    /// The sweep tracked with the sensors' orientations, every frame as it finally stands.
    pub by_sensors: &'a [Isometry3<f64>],
    /// The same, every frame as it was pushed (what went out live).
    pub pushed: &'a [Isometry3<f64>],
    /// The tracker's samples (sorted by time) and its offset (added to their stamps).
    pub samples: &'a [TrackerSample],
    pub tracker_offset_s: f64,
    /// The tracker's pose at every frame ([`tracker_poses`]).
    pub tracker: &'a [Isometry3<f64>],
}

/// The 6-DOF methods of [`drift_methods`], in the order of [`METHODS`]: the images alone
/// corrected batch (the paper's `six_dof`), the sweep tracked with the sensors' orientations
/// corrected batch in position (`six_dof_filtered`) and live, each frame as first published
/// (`six_dof_incremental`).
///
/// The batch fits read the sweep's first and last frames through the samples before and after
/// the sweep ([`sweep_end_readings`]), weighted; the live one its first frame so, the samples
/// before it being there when it is pushed (unweighted: weighted, it did worse), and every later
/// frame from the tracker's recent samples carried along the track as pushed, its stretch
/// against the tracker taken out ([`carried_tracker_poses`]; the batch fits average the jitter
/// over the whole sweep themselves).
pub fn six_dof_methods(
    tracks: &SixDofTracks<'_>,
    centre: Vector3<f64>,
) -> Result<[MethodPoses; 3], CorrectionError> {
    let (width, depth) = (2.0 * centre.x, 2.0 * centre.y);
    let centre = Point3::from(centre);
    let (times, samples, offset) = (tracks.times, tracks.samples, tracks.tracker_offset_s);
    let carried = carried_tracker_poses(
        times,
        centre,
        tracks.pushed,
        samples,
        offset,
        tracks.tracker,
    );
    let (ends, end_weights) = sweep_end_readings(times, centre, samples, offset, tracks.tracker);
    let mut incremental = IncrementalSixDof::new(width, depth, SixDofCurves::Position);
    let published: Vec<Isometry3<f64>> = tracks
        .pushed
        .iter()
        .zip(&carried)
        .enumerate()
        .map(|(f, (s, p))| incremental.push(*s, if f == 0 { ends[0] } else { *p }))
        .collect();
    let batch = |track: &[Isometry3<f64>], curves| {
        correct_six_dof_weighted(track, &ends, &end_weights, width, depth, curves).map(|c| c.poses)
    };
    Ok([
        (
            "six_dof",
            batch(tracks.sensorless, SixDofCurves::PositionAndOrientation)?,
        ),
        (
            "six_dof_filtered",
            batch(tracks.by_sensors, SixDofCurves::Position)?,
        ),
        ("six_dof_incremental", published),
    ])
}

/// Every method's poses (one per frame, any reference frame) against the true poses, per part
/// of the sweep (forward, and reverse when the sweep turns back).
pub fn compare(
    session: &str,
    truth: &[Isometry3<f64>],
    centre: Vector3<f64>,
    methods: &[MethodPoses],
) -> DriftEvaluation {
    let true_poses = truth;
    let truth = elevation_and_tilt(truth, centre);
    let series: Vec<_> = methods
        .iter()
        .map(|(name, poses)| (*name, elevation_and_tilt(poses, centre)))
        .collect();
    let parts = sweep_parts(&truth.0)
        .into_iter()
        .map(|span| {
            // The part's true length and tilt (the truth measured against itself).
            let reference = part_error(span, (&truth.0, &truth.1), (&truth.0, &truth.1));
            DriftPart {
                part: span.0,
                frames: reference.frames,
                true_length_mm: reference.true_length_mm,
                true_tilt_deg: reference.true_tilt_deg,
                methods: series
                    .iter()
                    .zip(methods)
                    .map(|((name, (e, t)), (_, poses))| {
                        (
                            *name,
                            MethodResult::new(
                                &part_error(span, (&truth.0, &truth.1), (e, t)),
                                worst_yaw_error(true_poses, poses, span.1, span.2),
                            ),
                        )
                    })
                    .collect(),
            }
        })
        .collect();
    let series = std::iter::once(("truth", &truth))
        .chain(series.iter().map(|(name, s)| (*name, s)))
        .map(|(name, (e, t))| Series {
            name,
            elevation_mm: e.clone(),
            tilt_deg: t.clone(),
        })
        .collect();
    DriftEvaluation {
        session: session.to_string(),
        parts,
        heading_disturbed_frames: Vec::new(),
        series,
    }
}

impl DriftEvaluation {
    /// The paper's Figure 6 for this sweep (SVG): accumulated elevation and tilt, every method
    /// against the truth.
    pub fn figure_svg(&self) -> String {
        super::figure::elevation_tilt_svg(&self.session, &self.traces())
    }

    /// The same figure as an RGB raster (for PNG): width, height, 3 bytes a pixel.
    pub fn figure_rgb(&self) -> (usize, usize, Vec<u8>) {
        super::figure::elevation_tilt_rgb(&self.session, &self.traces())
    }

    fn traces(&self) -> Vec<super::figure::Trace<'_>> {
        self.series
            .iter()
            .map(|s| super::figure::Trace {
                name: s.name,
                elevation_mm: &s.elevation_mm,
                tilt_deg: &s.tilt_deg,
            })
            .collect()
    }

    /// The paper's table form: one row per part and method.
    pub fn table(&self) -> String {
        let mut s = format!("{}\n", self.session);
        s += "part      frames     method                    length (mm)  true (mm)  error (%)   tilt (°)  true (°)  tilt error (°)  worst yaw error (°)\n";
        for p in &self.parts {
            for (name, m) in &p.methods {
                s += &format!(
                    "{:<9} {:>4}–{:<4}  {:<24} {:>11.2}  {:>9.2}  {:>9.1}  {:>9.2}  {:>8.2}  {:>14.2}  {:>19.2}\n",
                    p.part,
                    p.frames[0],
                    p.frames[1],
                    name,
                    m.length_mm,
                    p.true_length_mm,
                    m.length_error_percent,
                    m.tilt_deg,
                    p.true_tilt_deg,
                    m.tilt_error_deg,
                    m.worst_yaw_error_deg
                );
            }
        }
        if !self.heading_disturbed_frames.is_empty() {
            s += &format!(
                "heading disturbed (magnetic) at {} frames, {}–{}: the heading from the images there, tilt and roll from the MT9-B\n",
                self.heading_disturbed_frames.len(),
                self.heading_disturbed_frames[0],
                self.heading_disturbed_frames[self.heading_disturbed_frames.len() - 1]
            );
        }
        s
    }
}

/// One method's errors over many parts: medians and worst cases of |length error| and
/// |tilt error|.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MethodSummary {
    pub method: &'static str,
    pub parts: usize,
    pub median_length_error_percent: f64,
    pub worst_length_error_percent: f64,
    pub median_tilt_error_deg: f64,
    pub worst_tilt_error_deg: f64,
    /// Of the parts' worst yaw errors.
    pub median_yaw_error_deg: f64,
    pub worst_yaw_error_deg: f64,
}

/// Every method's medians and worst cases over the parts of `evaluations`.
pub fn summary(evaluations: &[DriftEvaluation]) -> Vec<MethodSummary> {
    let mut by: BTreeMap<&'static str, Vec<&MethodResult>> = BTreeMap::new();
    for e in evaluations {
        for p in &e.parts {
            for (name, m) in &p.methods {
                by.entry(name).or_default().push(m);
            }
        }
    }
    by.into_iter()
        .map(|(method, results)| {
            let length: Vec<f64> = results
                .iter()
                .map(|m| m.length_error_percent.abs())
                .collect();
            let tilt: Vec<f64> = results.iter().map(|m| m.tilt_error_deg.abs()).collect();
            let yaw: Vec<f64> = results.iter().map(|m| m.worst_yaw_error_deg).collect();
            MethodSummary {
                method,
                parts: results.len(),
                worst_length_error_percent: length.iter().copied().fold(0.0, f64::max),
                worst_tilt_error_deg: tilt.iter().copied().fold(0.0, f64::max),
                median_length_error_percent: super::quantile(&length, 0.5),
                median_tilt_error_deg: super::quantile(&tilt, 0.5),
                worst_yaw_error_deg: yaw.iter().copied().fold(0.0, f64::max),
                median_yaw_error_deg: super::quantile(&yaw, 0.5),
            }
        })
        .collect()
}

/// The summary as a table.
pub fn summary_table(summary: &[MethodSummary]) -> String {
    let mut s = String::from(
        "method                    parts  |length error| median (%)  worst (%)  |tilt error| median (°)  worst (°)  yaw error median (°)  worst (°)\n",
    );
    for m in summary {
        s += &format!(
            "{:<24}  {:>5}  {:>25.1}  {:>9.1}  {:>23.3}  {:>9.3}  {:>20.3}  {:>9.3}\n",
            m.method,
            m.parts,
            m.median_length_error_percent,
            m.worst_length_error_percent,
            m.median_tilt_error_deg,
            m.worst_tilt_error_deg,
            m.median_yaw_error_deg,
            m.worst_yaw_error_deg
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The tracker's 60 Hz samples with 0.08 mm of jitter, read at 30 frames/s: the parabola over
    /// ± 1.5 frame intervals keeps less of the jitter than the two nearest samples interpolated
    /// (by the noise budget 0.62 of a sample's against ~0.8), and follows the hand's tremor.
    #[test]
    fn tracker_poses_average_the_jitter_the_interpolation_keeps() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let truth = |t: f64| 2.0 * t + 0.02 * (std::f64::consts::TAU * 9.0 * t).sin();
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let jitter = Normal::new(0.0, 0.08).unwrap();
        let samples: Vec<TrackerSample> = (0..600)
            .map(|k| {
                let t = 1.0 + k as f64 / 60.0;
                TrackerSample {
                    counter: k,
                    at: freehand_clock::HostTime::from_nanos((t * 1e9).round() as u64),
                    pose: Isometry3::translation(0.0, 0.0, truth(t) + jitter.sample(&mut rng)),
                }
            })
            .collect();
        let (mut fitted, mut interpolated, mut n) = (0.0, 0.0, 0.0);
        for f in 3..290 {
            let t = 1.0037 + f as f64 / 30.0;
            let fit = tracker_pose_at(&samples, t, SMOOTHING_FRAMES / 30.0).unwrap();
            let nearest = tracker_pose_at(&samples, t, 0.0).unwrap();
            fitted += (fit.translation.z - truth(t)).powi(2);
            interpolated += (nearest.translation.z - truth(t)).powi(2);
            n += 1.0;
        }
        let (fitted, interpolated) = ((fitted / n).sqrt(), (interpolated / n).sqrt());
        assert!(fitted < 0.85 * interpolated, "{fitted} {interpolated}");
    }

    /// `count` tracker samples at 60 Hz from 0.3 s of the true poses `truth`, each with
    /// `sigma` mm of jitter per axis, stamped `latency` late.
    fn tracker_samples(
        truth: &dyn Fn(f64) -> Isometry3<f64>,
        count: u64,
        latency: f64,
        sigma: f64,
        seed: u64,
    ) -> Vec<TrackerSample> {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let jitter = Normal::new(0.0, sigma).unwrap();
        (0..count)
            .map(|k| {
                let t = 0.3 + k as f64 / 60.0;
                let noise = Vector3::from_fn(|_, _| jitter.sample(&mut rng));
                TrackerSample {
                    counter: k,
                    at: freehand_clock::HostTime::from_nanos(((t + latency) * 1e9).round() as u64),
                    pose: Isometry3::translation(noise.x, noise.y, noise.z) * truth(t),
                }
            })
            .collect()
    }

    /// The tracker's poses at 30 frames/s frames' `times` by the parabola of [`tracker_poses`].
    fn parabola_at(times: &[f64], samples: &[TrackerSample], latency: f64) -> Vec<Isometry3<f64>> {
        times
            .iter()
            .map(|&t| tracker_pose_at(samples, t + latency, SMOOTHING_FRAMES / 30.0).unwrap())
            .collect()
    }

    /// A sweep that goes 2.5 mm out at 2.5 mm/s and turns straight back, its images' track 3 %
    /// long, the tracker 20 ms late in a frame of its own: carried along the track, the
    /// tracker's samples keep the turn the parabola cuts, and average more of the jitter.
    #[test]
    fn the_live_tracker_positions_keep_the_turn_and_less_of_the_jitter() {
        let elevation = |t: f64| {
            let moved = (t - 1.0).max(0.0);
            2.5 * moved.min(1.0) - 2.5 * (moved - 1.0).max(0.0)
        };
        let tracker_from_recon =
            Isometry3::new(Vector3::new(5.0, -3.0, 100.0), Vector3::new(0.2, 0.5, -0.3));
        let centre = Point3::new(3.0, 20.0, 0.0);
        let times: Vec<f64> = (0..60).map(|f| 1.0 + f as f64 / 30.0).collect();
        let track: Vec<Isometry3<f64>> = times
            .iter()
            .map(|&t| Isometry3::translation(0.0, 0.0, 1.03 * elevation(t)))
            .collect();
        let truth = |t: f64| tracker_from_recon * Isometry3::translation(0.0, 0.0, elevation(t));
        let latency = 0.02;
        let errors = |sigma: f64| {
            let samples = tracker_samples(&truth, 180, latency, sigma, 11);
            let parabola = parabola_at(&times, &samples, latency);
            let carried =
                carried_tracker_poses(&times, centre, &track, &samples, -latency, &parabola);
            let error = |poses: &[Isometry3<f64>], f: usize| {
                (poses[f] * centre - truth(times[f]) * centre).norm()
            };
            let rms = |poses: &[Isometry3<f64>]| {
                let n = (6..60).count() as f64;
                ((6..60).map(|f| error(poses, f).powi(2)).sum::<f64>() / n).sqrt()
            };
            // Frame 30 is the turn's apex.
            (
                (error(&parabola, 30), error(&carried, 30)),
                (rms(&parabola), rms(&carried)),
            )
        };
        let ((parabola, carried), _) = errors(0.0);
        assert!(
            parabola > 0.015,
            "the parabola cuts the turn by {parabola} mm"
        );
        assert!(carried < 0.4 * parabola, "carried {carried} mm at the turn");
        let (_, (parabola, carried)) = errors(0.046);
        assert!(
            carried < 0.7 * parabola,
            "jitter left: {carried} against {parabola} mm RMS"
        );
    }

    /// A sweep that starts at 2.5 mm/s from stillness and stops dead, the tracker 20 ms late,
    /// streaming 0.7 s before and 0.5 s after: the parabola reads the first frame ahead of where
    /// the probe is and the last behind; the samples before (after) do not, and being the
    /// probe's stillness, their mean keeps less of the jitter than the line through them would
    /// (a quarter: its variance 1/n against the line's 4/n) — about the weight it is given.
    #[test]
    fn the_sweeps_ends_are_read_through_the_samples_before_and_after_it() {
        let elevation = |t: f64| 2.5 * (t - 1.0).clamp(0.0, 1.0);
        let centre = Point3::new(3.0, 20.0, 0.0);
        let truth = |t: f64| Isometry3::translation(0.0, 0.0, elevation(t));
        let times: Vec<f64> = (0..31).map(|f| 1.0 + f as f64 / 30.0).collect();
        let latency = 0.02;
        let readings = |seed: u64, sigma: f64| {
            let samples = tracker_samples(&truth, 133, latency, sigma, seed);
            let parabola = parabola_at(&times, &samples, latency);
            let (ends, weights) = sweep_end_readings(&times, centre, &samples, -latency, &parabola);
            let error = |poses: &[Isometry3<f64>], f: usize| {
                (poses[f] * centre - truth(times[f]) * centre).norm()
            };
            assert!(weights[1..30].iter().all(|&w| w == 1.0));
            assert_eq!(ends[1..30], parabola[1..30]);
            (
                [error(&parabola, 0), error(&parabola, 30)],
                [error(&ends, 0), error(&ends, 30)],
                [weights[0], weights[30]],
            )
        };
        let (parabola, ends, weights) = readings(1, 0.0);
        for end in 0..2 {
            assert!(parabola[end] > 0.008, "the parabola off by {parabola:?} mm");
            assert!(ends[end] < 1e-9, "the ends off by {ends:?} mm");
        }
        // 31 samples before, 31 after: their mean keeps 1/31 of a sample's variance.
        for w in weights {
            assert!((10.0..12.0).contains(&w), "weights {weights:?}");
        }
        let draws = 200;
        let (mut p2, mut e2) = ([0.0; 2], [0.0; 2]);
        for seed in 0..draws {
            let (parabola, ends, _) = readings(100 + seed, 0.046);
            for end in 0..2 {
                p2[end] += parabola[end].powi(2) / draws as f64;
                e2[end] += ends[end].powi(2) / draws as f64;
            }
        }
        // 3D: the parabola keeps about 0.36 of a sample's variance, the mean 1/31.
        for end in 0..2 {
            assert!(
                e2[end] < p2[end] / 6.0,
                "mean square errors: parabola {p2:?}, ends {e2:?}"
            );
        }
    }

    /// A sweep recorded with the probe already moving (2.5 mm/s along the sweep, steadily,
    /// before its first frame) and pushed axially (1 mm/s), the tracker with its jitter: the
    /// samples' mean would read frame 0 0.6 mm behind; the line through them reads it where the
    /// probe is on average, at the line's weight, every draw. With only the axial motion, the
    /// elevation is still and keeps the mean's weight but where a still probe's slope passes
    /// the 1 % test by chance.
    #[test]
    fn a_probe_moving_before_the_sweep_is_read_by_the_line_through_the_samples() {
        let centre = Point3::new(3.0, 20.0, 0.0);
        let times: Vec<f64> = (0..31).map(|f| 1.0 + f as f64 / 30.0).collect();
        let latency = 0.02;
        let draws = 200;
        for along in [2.5, 0.0] {
            let truth = move |t: f64| Isometry3::translation(0.0, t.min(1.0), along * (t - 1.0));
            let (mut mean_error, mut by_line) = (Vector3::zeros(), 0);
            for seed in 0..draws {
                let samples = tracker_samples(&truth, 133, latency, 0.046, 300 + seed);
                let parabola = parabola_at(&times, &samples, latency);
                let (ends, weights) =
                    sweep_end_readings(&times, centre, &samples, -latency, &parabola);
                mean_error += (ends[0] * centre - truth(times[0]) * centre) / draws as f64;
                if weights[0] < 3.0 {
                    by_line += 1;
                }
            }
            assert!(
                mean_error.norm() < 0.005,
                "{along} mm/s: frame 0 read {mean_error:?} mm off on average"
            );
            if along > 0.0 {
                assert_eq!(by_line, draws, "{along} mm/s: read by the line");
            } else {
                assert!(by_line <= 8, "still: {by_line} of {draws} read by the line");
            }
        }
    }

    /// A track 4 % long against the tracker reads 1/1.04 of it, from the frames whose readings
    /// are complete; a still one, or one too short yet, reads 1.
    #[test]
    fn the_tracks_stretch_is_measured_against_the_tracker() {
        let centre = Point3::new(3.0, 20.0, 0.0);
        let tracker_from_recon =
            Isometry3::new(Vector3::new(5.0, -3.0, 100.0), Vector3::new(0.2, 0.5, -0.3));
        let elevation = |f: usize| 0.08 * f as f64;
        let track: Vec<Isometry3<f64>> = (0..30)
            .map(|f| Isometry3::translation(0.0, 0.0, 1.04 * elevation(f)))
            .collect();
        let mut poses: Vec<Isometry3<f64>> = (0..30)
            .map(|f| tracker_from_recon * Isometry3::translation(0.0, 0.0, elevation(f)))
            .collect();
        let scale = track_scale(centre, &track, &poses);
        assert!((scale - 1.0 / 1.04).abs() < 1e-9, "scale {scale}");
        // The newest two frames' readings are not complete yet: what they say is not used.
        poses[29] = Isometry3::translation(0.0, 0.0, 5.0) * poses[29];
        poses[28] = Isometry3::translation(0.0, 0.0, -5.0) * poses[28];
        assert!((track_scale(centre, &track, &poses) - scale).abs() < 1e-12);
        assert_eq!(track_scale(centre, &track[..7], &poses[..7]), 1.0);
        let still = vec![Isometry3::identity(); 30];
        assert_eq!(track_scale(centre, &still, &poses), 1.0);
    }

    /// The line assumes steady motion, not stillness: a probe already moving before the first
    /// frame and on after the last is read where it is. A tracker that streams only while the
    /// frames do leaves the ends the parabola's, weight 1.
    #[test]
    fn the_sweeps_ends_need_steady_motion_around_them_and_samples_there() {
        let centre = Point3::new(3.0, 20.0, 0.0);
        let truth = |t: f64| Isometry3::translation(0.1 * t, 0.0, 2.5 * t);
        let times: Vec<f64> = (0..31).map(|f| 1.0 + f as f64 / 30.0).collect();
        let latency = 0.02;
        let samples = tracker_samples(&truth, 133, latency, 0.0, 1);
        let parabola = parabola_at(&times, &samples, latency);
        let (ends, weights) = sweep_end_readings(&times, centre, &samples, -latency, &parabola);
        for f in [0, 30] {
            let error = (ends[f] * centre - truth(times[f]) * centre).norm();
            assert!(error < 1e-9, "frame {f} read {error} mm off");
            assert!(weights[f] > 2.5, "frame {f}: weight {}", weights[f]);
        }
        let during: Vec<TrackerSample> = samples
            .into_iter()
            .filter(|s| {
                let t = seconds(s.at.as_nanos()) - latency;
                (times[0] - 1e-6..=times[30] + 1e-6).contains(&t)
            })
            .collect();
        let parabola = parabola_at(&times, &during, latency);
        let (ends, weights) = sweep_end_readings(&times, centre, &during, -latency, &parabola);
        assert_eq!(ends, parabola);
        assert!(weights.iter().all(|&w| w == 1.0), "{weights:?}");
    }

    /// The 6-DOF methods take the sweep's ends from the samples around it: a sweep from
    /// stillness at 2.5 mm/s that stops dead, its track 3 % long, an exact tracker 20 ms late.
    /// The parabola's readings alone leave the batch fit's ends off; with the sweep's ends read
    /// through the samples before and after it, both batch fits put them where the probe was,
    /// and the live fit its first frame.
    #[test]
    fn the_six_dof_methods_read_the_sweeps_ends_through_the_samples_around_it() {
        use crate::drift::correct_six_dof;
        let elevation = |t: f64| 2.5 * (t - 1.0).clamp(0.0, 1.0);
        let tracker_from_recon =
            Isometry3::new(Vector3::new(5.0, -3.0, 100.0), Vector3::new(0.2, 0.5, -0.3));
        let truth = |t: f64| tracker_from_recon * Isometry3::translation(0.0, 0.0, elevation(t));
        let centre = Vector3::new(3.0, 20.0, 0.0);
        let times: Vec<f64> = (0..31).map(|f| 1.0 + f as f64 / 30.0).collect();
        let track: Vec<Isometry3<f64>> = times
            .iter()
            .map(|&t| Isometry3::translation(0.0, 0.0, 1.03 * elevation(t)))
            .collect();
        let latency = 0.02;
        let samples = tracker_samples(&truth, 133, latency, 0.0, 1);
        let parabola = parabola_at(&times, &samples, latency);
        let methods = six_dof_methods(
            &SixDofTracks {
                times: &times,
                sensorless: &track,
                by_sensors: &track,
                pushed: &track,
                samples: &samples,
                tracker_offset_s: -latency,
                tracker: &parabola,
            },
            centre,
        )
        .unwrap();
        let c = Point3::from(centre);
        let off = |poses: &[Isometry3<f64>], f: usize| (poses[f] * c - truth(times[f]) * c).norm();
        let ends_off = |poses: &[Isometry3<f64>]| off(poses, 0).max(off(poses, 30));
        let (width, depth) = (2.0 * centre.x, 2.0 * centre.y);
        let by_parabola = correct_six_dof(&track, &parabola, width, depth, SixDofCurves::Position)
            .unwrap()
            .poses;
        assert!(
            ends_off(&by_parabola) > 0.004,
            "the parabola alone: ends {} mm off",
            ends_off(&by_parabola)
        );
        for (name, poses) in &methods[..2] {
            assert!(
                ends_off(poses) < 1e-6,
                "{name}: ends {} mm off",
                ends_off(poses)
            );
        }
        let (name, live) = &methods[2];
        assert_eq!(*name, "six_dof_incremental");
        assert!(off(&parabola, 0) > 0.008 && off(live, 0) < 1e-9);
    }

    fn part(errors: &[(&'static str, f64, f64)]) -> DriftPart {
        DriftPart {
            part: "forward",
            frames: [0, 10],
            true_length_mm: 4.0,
            true_tilt_deg: 0.0,
            methods: errors
                .iter()
                .map(|&(name, length, tilt)| {
                    (
                        name,
                        MethodResult {
                            length_mm: 4.0 * (1.0 + length / 100.0),
                            length_error_mm: 0.04 * length,
                            length_error_percent: length,
                            tilt_deg: tilt,
                            tilt_error_deg: tilt,
                            worst_yaw_error_deg: tilt.abs(),
                        },
                    )
                })
                .collect(),
        }
    }

    #[test]
    fn the_summary_takes_medians_and_worst_cases_of_the_magnitudes() {
        let e = DriftEvaluation {
            session: "s".into(),
            parts: vec![
                part(&[("a", -10.0, 0.5), ("b", 1.0, -0.1)]),
                part(&[("a", 2.0, -0.2), ("b", -3.0, 0.05)]),
                part(&[("a", 4.0, 0.1), ("b", 0.5, 0.0)]),
            ],
            heading_disturbed_frames: Vec::new(),
            series: Vec::new(),
        };
        let s = summary(&[e]);
        assert_eq!(s.len(), 2);
        assert_eq!((s[0].method, s[0].parts), ("a", 3));
        assert_eq!(s[0].median_length_error_percent, 4.0);
        assert_eq!(s[0].worst_length_error_percent, 10.0);
        assert_eq!(s[0].median_tilt_error_deg, 0.2);
        assert_eq!(s[1].worst_tilt_error_deg, 0.1);
        assert!(summary_table(&s).lines().count() == 3);
    }
}
