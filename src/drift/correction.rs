//! Drift correction of a finished sweep, batch, as the paper does it (DESIGN.md):
//!
//!   Q_0 = O,   Q_f = Q_{f−1} · R_f · C_f,
//!
//! R_f = S_{f−1}⁻¹ S_f the sensorless relative motion, C_f a correction in frame f's B-scan
//! coordinates whose parameters follow cubic curves of t = f / (F − 1), O the initial offset.
//! The cubic form keeps the correction smooth: it cannot follow the sensor's noise, so the
//! sensorless reconstruction's fine detail survives.
//!
//! - [`correct_orientation`] (an orientation sensor, the MT9-B): C_f a rotation about the frame
//!   centre (3 cubics), O a rotation from the reconstruction frame to G (3 parameters);
//!   minimises Σ_f tilt² + yaw² + roll² of M_f⁻¹ · O · rot(Q_f) with M_f the measured B-scan
//!   orientations. 15 parameters.
//! - [`correct_six_dof`] (a 6-DOF tracker): C_f = Trans(x, y, z) · Rz(ψ) Ry(φ) Rx(θ) (6 cubics),
//!   O rigid (6); minimises the distances of the frames' corners, Σ_f Σ_c |Q_f w_c − P_f w_c|²,
//!   with P_f the tracker's poses. 30 parameters.
//!
//! Plain inputs, no files; poses are `recon_from_bscan` ([`Isometry3`]).

use crate::optimize::{levenberg_marquardt, LeastSquares};
use crate::orientation::{rotation, tilt_yaw_roll};
use nalgebra::{DVector, Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

/// Why a sweep could not be corrected.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CorrectionError {
    #[error("{frames} frames: a correction needs at least {needed}")]
    TooFewFrames { frames: usize, needed: usize },
    #[error("{poses} sensorless poses but {measurements} measurements")]
    Mismatch { poses: usize, measurements: usize },
}

/// The curves' parameters live in a flat space: a step is added.
fn added(p: &[f64], step: &[f64]) -> Vec<f64> {
    p.iter().zip(step).map(|(a, b)| a + b).collect()
}

/// Coefficients of a cubic a t³ + b t² + c t + d.
fn cubic(p: &[f64], t: f64) -> f64 {
    ((p[0] * t + p[1]) * t + p[2]) * t + p[3]
}

/// The relative motions R_f = S_{f−1}⁻¹ S_f (R_0 = identity).
fn relative_motions(sensorless: &[Isometry3<f64>]) -> Vec<Isometry3<f64>> {
    std::iter::once(Isometry3::identity())
        .chain(sensorless.windows(2).map(|w| w[0].inverse() * w[1]))
        .collect()
}

/// The sweep grew from `frames` to `frames + 1` frames: the cubics (a, b, c, d each, t = f /
/// (F − 1)) rescaled so that they keep their shape in frames — a coefficient of tᵏ scales by
/// (F / (F − 1))ᵏ.
pub(super) fn keep_cubics_in_frames(cubics: &mut [f64], frames: usize) {
    let scale = frames as f64 / (frames - 1) as f64;
    for curve in cubics.chunks_mut(4) {
        curve[0] *= scale.powi(3);
        curve[1] *= scale.powi(2);
        curve[2] *= scale;
    }
}

fn t_of(f: usize, frames: usize) -> f64 {
    f as f64 / (frames - 1).max(1) as f64
}

/// Q_f for every frame from the offset and the corrections.
fn compose(
    offset: Isometry3<f64>,
    relative: &[Isometry3<f64>],
    correction: impl Fn(usize) -> Isometry3<f64>,
) -> Vec<Isometry3<f64>> {
    let mut out = Vec::with_capacity(relative.len());
    compose_each(offset, relative, correction, |_, q| out.push(*q));
    out
}

/// Q_f of every frame in turn, to `visit` (nothing stored).
fn compose_each(
    offset: Isometry3<f64>,
    relative: &[Isometry3<f64>],
    correction: impl Fn(usize) -> Isometry3<f64>,
    mut visit: impl FnMut(usize, &Isometry3<f64>),
) {
    let mut q = offset;
    for (f, r) in relative.iter().enumerate() {
        if f > 0 {
            q = q * r * correction(f);
        }
        visit(f, &q);
    }
}

/// A corrected sweep.
#[derive(Clone, Debug)]
pub struct CorrectedSweep {
    /// Q_f: `reference_from_bscan` of every frame (G for the orientation sensor, the tracker's
    /// frame for the 6-DOF correction).
    pub poses: Vec<Isometry3<f64>>,
    /// The fitted parameters: the cubics' coefficients (a, b, c, d per curve), then the offset.
    pub parameters: Vec<f64>,
    /// Root mean square of the residuals at the solution (radians for the orientation, mm for
    /// the corners).
    pub residual_rms: f64,
}

pub(super) struct OrientationProblem<'a> {
    pub(super) relative: &'a [Isometry3<f64>],
    /// M_f, or `None` where the sensor measured nothing (the frame adds no residual).
    pub(super) measured: &'a [Option<UnitQuaternion<f64>>],
    pub(super) centre: Vector3<f64>,
}

/// The orientation fit's parameters: 12 cubic coefficients (tilt, yaw, roll), then O as a
/// rotation vector.
pub(super) type OrientationParameters = [f64; 15];

impl OrientationProblem<'_> {
    /// Q_f of every frame in turn, to `visit`.
    pub(super) fn each_pose(
        &self,
        p: &OrientationParameters,
        visit: impl FnMut(usize, &Isometry3<f64>),
    ) {
        let n = self.relative.len();
        let about_centre = |f: usize| {
            let t = t_of(f, n);
            let r = rotation(cubic(&p[0..4], t), cubic(&p[4..8], t), cubic(&p[8..12], t));
            Isometry3::from_parts(Translation3::from(self.centre), r)
                * Isometry3::translation(-self.centre.x, -self.centre.y, -self.centre.z)
        };
        let offset = UnitQuaternion::from_scaled_axis(Vector3::new(p[12], p[13], p[14]));
        compose_each(
            Isometry3::from_parts(Translation3::identity(), offset),
            self.relative,
            about_centre,
            visit,
        );
    }

    pub(super) fn poses(&self, p: &OrientationParameters) -> Vec<Isometry3<f64>> {
        let mut out = Vec::with_capacity(self.relative.len());
        self.poses_into(p, &mut out);
        out
    }

    /// The poses into `out` (its old contents replaced; no allocation within its capacity).
    pub(super) fn poses_into(&self, p: &OrientationParameters, out: &mut Vec<Isometry3<f64>>) {
        out.clear();
        self.each_pose(p, |_, q| out.push(*q));
    }
}

impl LeastSquares for OrientationProblem<'_> {
    type Point = OrientationParameters;

    fn dimension(&self) -> usize {
        15
    }

    fn residuals(&self, p: &OrientationParameters) -> DVector<f64> {
        let mut r = Vec::new();
        self.residuals_into(p, &mut r);
        DVector::from_vec(r)
    }

    fn residuals_into(&self, p: &OrientationParameters, out: &mut Vec<f64>) {
        out.clear();
        out.resize(3 * self.relative.len(), 0.0);
        self.each_pose(p, |f, q| {
            if let Some(m) = self.measured[f] {
                let [t, y, roll] = tilt_yaw_roll(&(m.inverse() * q.rotation));
                out[3 * f] = t;
                out[3 * f + 1] = y;
                out[3 * f + 2] = roll;
            }
        });
    }

    fn moved(&self, p: &OrientationParameters, step: &[f64]) -> OrientationParameters {
        std::array::from_fn(|k| p[k] + step[k])
    }

    /// Forward differences: each evaluation is a pass over the sweep (16 instead of 30; the
    /// daemon fits three steps per frame).
    fn jacobian_into(
        &self,
        p: &OrientationParameters,
        scratch: &mut crate::optimize::Scratch,
        j: &mut Vec<f64>,
    ) {
        crate::optimize::forward_differences(self, p, scratch, j);
    }
}

/// The orientation fit's start: no correction, O from the first measured frame k
/// (O = M_k · rot(S_0⁻¹ S_k)⁻¹, S_0 the sweep's first sensorless pose).
pub(super) fn orientation_start(
    s0: &Isometry3<f64>,
    sk: &Isometry3<f64>,
    mk: &UnitQuaternion<f64>,
) -> OrientationParameters {
    let mut start = [0.0; 15];
    let o = mk * (s0.inverse() * sk).rotation.inverse();
    start[12..15].copy_from_slice(o.scaled_axis().as_slice());
    start
}

/// Orientation-only correction: `sensorless` poses (`recon_from_bscan`, S_0 = I) and the measured
/// B-scan orientations M_f = R_GS(f) · R_SB at the frames' times; `centre` the frame centre
/// (B-scan mm). The corrected poses are `global_from_bscan`.
pub fn correct_orientation(
    sensorless: &[Isometry3<f64>],
    measured: &[UnitQuaternion<f64>],
    centre: Vector3<f64>,
) -> Result<CorrectedSweep, CorrectionError> {
    check(sensorless.len(), measured.len(), 4)?;
    let relative = relative_motions(sensorless);
    let measured: Vec<Option<UnitQuaternion<f64>>> = measured.iter().copied().map(Some).collect();
    let problem = OrientationProblem {
        relative: &relative,
        measured: &measured,
        centre,
    };
    let start = orientation_start(
        &sensorless[0],
        &sensorless[0],
        &measured[0].expect("measured"),
    );
    let (p, cost) = levenberg_marquardt(&problem, start, 100);
    Ok(CorrectedSweep {
        poses: problem.poses(&p),
        residual_rms: (cost / (3 * sensorless.len()) as f64).sqrt(),
        parameters: p.to_vec(),
    })
}

pub(super) struct SixDofProblem<'a> {
    pub(super) relative: &'a [Isometry3<f64>],
    pub(super) tracker: &'a [Isometry3<f64>],
    pub(super) corners: [Point3<f64>; 4],
}

/// The image's corners w_1..w_4 (B-scan mm) for an image `width_mm` × `depth_mm`.
pub fn corners(width_mm: f64, depth_mm: f64) -> [Point3<f64>; 4] {
    [
        Point3::new(0.0, 0.0, 0.0),
        Point3::new(width_mm, 0.0, 0.0),
        Point3::new(0.0, depth_mm, 0.0),
        Point3::new(width_mm, depth_mm, 0.0),
    ]
}

/// The 6-DOF fit's start: no correction, O the first tracker pose relative to S_0.
pub(super) fn six_dof_start(s0: &Isometry3<f64>, p0: &Isometry3<f64>) -> Vec<f64> {
    let mut start = vec![0.0; 30];
    let o = p0 * s0.inverse();
    start[24..27].copy_from_slice(o.translation.vector.as_slice());
    start[27..30].copy_from_slice(o.rotation.scaled_axis().as_slice());
    start
}

impl SixDofProblem<'_> {
    /// Parameters: 24 cubic coefficients (x, y, z, tilt, yaw, roll), then O as translation and
    /// rotation vector.
    pub(super) fn poses(&self, p: &[f64]) -> Vec<Isometry3<f64>> {
        let n = self.relative.len();
        let correction = |f: usize| {
            let t = t_of(f, n);
            let c = |k: usize| cubic(&p[4 * k..4 * k + 4], t);
            Isometry3::from_parts(
                Translation3::new(c(0), c(1), c(2)),
                rotation(c(3), c(4), c(5)),
            )
        };
        let offset = Isometry3::from_parts(
            Translation3::new(p[24], p[25], p[26]),
            UnitQuaternion::from_scaled_axis(Vector3::new(p[27], p[28], p[29])),
        );
        compose(offset, self.relative, correction)
    }
}

impl LeastSquares for SixDofProblem<'_> {
    type Point = Vec<f64>;

    fn dimension(&self) -> usize {
        30
    }

    fn residuals(&self, p: &Vec<f64>) -> DVector<f64> {
        let poses = self.poses(p);
        let mut r = DVector::zeros(12 * poses.len());
        for (f, (q, t)) in poses.iter().zip(self.tracker).enumerate() {
            for (c, w) in self.corners.iter().enumerate() {
                let d = q * w - t * w;
                for a in 0..3 {
                    r[12 * f + 3 * c + a] = d[a];
                }
            }
        }
        r
    }

    fn moved(&self, p: &Vec<f64>, step: &[f64]) -> Vec<f64> {
        added(p, step)
    }
}

/// 6-DOF correction: `sensorless` poses (`recon_from_bscan`) and the tracker's poses P_f
/// (`tracker_from_bscan`) at the frames' times; `width_mm` × `depth_mm` the image (its corners
/// w_1..w_4). The corrected poses are `tracker_from_bscan`.
pub fn correct_six_dof(
    sensorless: &[Isometry3<f64>],
    tracker: &[Isometry3<f64>],
    width_mm: f64,
    depth_mm: f64,
) -> Result<CorrectedSweep, CorrectionError> {
    check(sensorless.len(), tracker.len(), SIX_DOF_MIN_FRAMES)?;
    let relative = relative_motions(sensorless);
    let problem = SixDofProblem {
        relative: &relative,
        tracker,
        corners: corners(width_mm, depth_mm),
    };
    let start = six_dof_start(&sensorless[0], &tracker[0]);
    let (p, cost) = levenberg_marquardt(&problem, start, SIX_DOF_ITERATIONS);
    Ok(CorrectedSweep {
        poses: problem.poses(&p),
        residual_rms: (cost / (4 * sensorless.len()) as f64).sqrt(),
        parameters: p,
    })
}

/// Levenberg–Marquardt iterations of the batch 6-DOF fit.
pub(super) const SIX_DOF_ITERATIONS: usize = 100;

/// Frames a 6-DOF correction needs (30 parameters, 12 residuals a frame).
pub(super) const SIX_DOF_MIN_FRAMES: usize = 8;

fn check(poses: usize, measurements: usize, needed: usize) -> Result<(), CorrectionError> {
    if poses != measurements {
        return Err(CorrectionError::Mismatch {
            poses,
            measurements,
        });
    }
    if poses < needed {
        return Err(CorrectionError::TooFewFrames {
            frames: poses,
            needed,
        });
    }
    Ok(())
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    pub(in crate::drift) const CENTRE: Vector3<f64> = Vector3::new(19.0, 22.0, 0.0);

    /// A true sweep: 15 mm in elevation over 120 frames with a slow tilt and yaw and a wobble,
    /// rotations about the frame centre (`recon_from_bscan`, frame 0 at the identity).
    pub(in crate::drift) fn truth() -> Vec<Isometry3<f64>> {
        (0..120)
            .map(|f| {
                let t = f as f64 / 119.0;
                let r = rotation(
                    (4.0 * t + 0.3 * (9.0 * t).sin()).to_radians(),
                    (-2.0 * t).to_radians(),
                    (1.0 * t * t).to_radians(),
                );
                Isometry3::translation(0.5 * t, 0.2 * t, 15.0 * t)
                    * Isometry3::from_parts(Translation3::from(CENTRE), r)
                    * Isometry3::translation(-CENTRE.x, -CENTRE.y, 0.0)
            })
            .collect()
    }

    /// The sensorless reconstruction with drift: every relative motion stretched by 12 % in
    /// elevation and turned by a small biased tilt and yaw, plus frame-to-frame jitter.
    pub(in crate::drift) fn drifted(truth: &[Isometry3<f64>]) -> Vec<Isometry3<f64>> {
        let mut s = vec![Isometry3::identity()];
        for (f, w) in truth.windows(2).enumerate() {
            let r = w[0].inverse() * w[1];
            let mut v = r.translation.vector;
            v.z *= 1.12;
            let jitter = 0.01 * ((f as f64 * 2.3).sin());
            let bias = rotation((0.03 + jitter).to_radians(), (-0.02f64).to_radians(), 0.0);
            let drifted = Isometry3::from_parts(Translation3::from(v), r.rotation * bias);
            s.push(s[f] * drifted);
        }
        s
    }

    /// A 6-DOF tracker's poses of the true sweep: its frame somewhere else, 0.25 mm of noise
    /// per axis; and its frame.
    pub(in crate::drift) fn tracked(
        truth: &[Isometry3<f64>],
    ) -> (Vec<Isometry3<f64>>, Isometry3<f64>) {
        let tracker_from_recon = Isometry3::from_parts(
            Translation3::new(100.0, -40.0, 250.0),
            rotation(0.3, -0.2, 1.0),
        );
        let tracker = truth
            .iter()
            .enumerate()
            .map(|(f, p)| {
                let n = 0.25;
                Isometry3::translation(
                    n * (f as f64 * 1.9).sin(),
                    n * (f as f64 * 0.9).cos(),
                    n * (f as f64 * 2.7).sin(),
                ) * tracker_from_recon
                    * p
            })
            .collect();
        (tracker, tracker_from_recon)
    }

    fn angle_deg(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
        a.angle_to(b).to_degrees()
    }

    #[test]
    fn orientation_correction_removes_injected_angular_drift() {
        let truth = truth();
        let sensorless = drifted(&truth);
        // The reconstruction frame in G, and a sensor with 0.2° of white noise.
        let o = rotation(-90f64.to_radians(), 0.0, 0.5);
        let measured: Vec<UnitQuaternion<f64>> = truth
            .iter()
            .enumerate()
            .map(|(f, p)| {
                let n = 0.2f64.to_radians();
                let noise = rotation(
                    n * (f as f64 * 1.3).sin(),
                    n * (f as f64 * 2.1).cos(),
                    n * (f as f64 * 0.7).sin(),
                );
                o * p.rotation * noise
            })
            .collect();
        let before = sensorless
            .iter()
            .zip(&truth)
            .map(|(s, t)| angle_deg(&s.rotation, &t.rotation))
            .fold(0.0, f64::max);
        assert!(before > 3.0, "the drift is there: {before}°");
        let c = correct_orientation(&sensorless, &measured, CENTRE).unwrap();
        let worst = c
            .poses
            .iter()
            .zip(&truth)
            .map(|(q, t)| angle_deg(&q.rotation, &(o * t.rotation)))
            .fold(0.0, f64::max);
        eprintln!("orientation: before {before:.2}°, after {worst:.3}°");
        assert!(
            worst < 0.15,
            "worst orientation error after correction {worst}°"
        );
        // The correction is smooth: it does not follow the sensor's noise.
        assert!(
            c.residual_rms.to_degrees() > 0.1,
            "{}",
            c.residual_rms.to_degrees()
        );
    }

    #[test]
    fn six_dof_correction_removes_stretch_and_drift() {
        let truth = truth();
        let sensorless = drifted(&truth);
        let (tracker, tracker_from_recon) = tracked(&truth);
        let length = |poses: &[Isometry3<f64>]| {
            let c = Point3::from(CENTRE);
            (poses[poses.len() - 1] * c - poses[0] * c).norm()
        };
        let true_length = length(&truth);
        let sensorless_error = (length(&sensorless) - true_length) / true_length;
        assert!(sensorless_error > 0.1, "{sensorless_error}");
        let c = correct_six_dof(&sensorless, &tracker, 38.0, 44.0).unwrap();
        let corrected_error = (length(&c.poses) - true_length) / true_length;
        eprintln!("length error: sensorless {sensorless_error:.4}, corrected {corrected_error:.5}; rms {:.3} mm", c.residual_rms);
        assert!(
            corrected_error.abs() < 0.01,
            "length error {corrected_error}"
        );
        let worst_tilt = c
            .poses
            .iter()
            .zip(&truth)
            .map(|(q, t)| angle_deg(&q.rotation, &(tracker_from_recon.rotation * t.rotation)))
            .fold(0.0, f64::max);
        assert!(worst_tilt < 0.1, "{worst_tilt}°");
    }

    #[test]
    fn too_few_frames_and_mismatched_inputs_are_refused() {
        let p = vec![Isometry3::identity(); 3];
        let m = vec![UnitQuaternion::identity(); 3];
        assert_eq!(
            correct_orientation(&p, &m, CENTRE).unwrap_err(),
            CorrectionError::TooFewFrames {
                frames: 3,
                needed: 4
            }
        );
        assert!(matches!(
            correct_six_dof(&p, &p[..2], 1.0, 1.0),
            Err(CorrectionError::Mismatch { .. })
        ));
    }
}
