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
//!   with P_f the tracker's poses. 30 parameters; 18 for a track made with measured
//!   orientations, whose C_f is Trans(x, y, z) alone ([`SixDofCurves::Position`]).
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

    /// Analytic, in one pass over the sweep (by forward differences it took 16, most of the
    /// daemon's fit). As the 6-DOF one ([`SixDofProblem`]): a change of C_k turns every frame
    /// from k on by a world angle ω, so frame f's residual rotation M_f⁻¹ · rot(Q_f) turns by
    /// M_f⁻¹ ω, whose (tilt, yaw, roll) rates [`angle_rates`] gives; ω summed over frames
    /// 1..=f per parameter, weighted by the cubic's power of t_k. Checked against central
    /// differences (tests).
    fn jacobian_into(
        &self,
        p: &OrientationParameters,
        _: &mut crate::optimize::Scratch,
        j: &mut Vec<f64>,
    ) {
        let n = self.relative.len();
        let m = 3 * n;
        j.clear();
        j.resize(15 * m, 0.0);
        let rotation_vector = Vector3::new(p[12], p[13], p[14]);
        let o_jacobian = left_jacobian(&rotation_vector);
        let o_axes: [Vector3<f64>; 3] = std::array::from_fn(|k| o_jacobian.column(k).into_owned());
        let mut sum_omega = [Vector3::zeros(); 12];
        let mut q = UnitQuaternion::from_scaled_axis(rotation_vector);
        for f in 0..n {
            if f > 0 {
                let a = q * self.relative[f].rotation;
                let t = t_of(f, n);
                let angles = [cubic(&p[0..4], t), cubic(&p[4..8], t), cubic(&p[8..12], t)];
                let (turn, omegas) = turned(&a, angles);
                q = a * turn;
                let powers = [t * t * t, t * t, t, 1.0];
                for (curve, omega) in omegas.iter().enumerate() {
                    for (k, power) in powers.iter().enumerate() {
                        sum_omega[4 * curve + k] += *power * omega;
                    }
                }
            }
            let Some(measured) = self.measured[f] else {
                continue;
            };
            let residual = measured.inverse() * q;
            let rates = angle_rates(tilt_yaw_roll(&residual));
            let mut put = |k: usize, omega: Vector3<f64>| {
                let d = rates * (measured.inverse() * omega);
                j[k * m + 3 * f..k * m + 3 * f + 3].copy_from_slice(d.as_slice());
            };
            for (k, omega) in sum_omega.iter().enumerate() {
                put(k, *omega);
            }
            for (axis, omega) in o_axes.iter().enumerate() {
                put(12 + axis, *omega);
            }
        }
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

/// What the 6-DOF fit's C_f corrects, by what the track's orientations are.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SixDofCurves {
    /// The images' own track, whose orientation drifts as its positions do: cubics of x, y, z,
    /// tilt, yaw and roll (the paper's 24 coefficients).
    PositionAndOrientation,
    /// A track made with measured orientations (`SensorlessTracker::push_oriented`): they do not
    /// drift, so C_f is Trans(x, y, z) alone. Rotation cubics there have only the tracker's
    /// position jitter to follow, through the corners 40 mm apart (the paper's data sets,
    /// docs/drift-correction.md: 10 of 144 parts' tilt above 0.05° with them, 4 without).
    Position,
}

impl SixDofCurves {
    fn count(self) -> usize {
        match self {
            SixDofCurves::PositionAndOrientation => 6,
            SixDofCurves::Position => 3,
        }
    }

    /// The cubics' coefficients (a, b, c, d per curve), which come first.
    pub(super) fn coefficients(self) -> usize {
        4 * self.count()
    }

    /// The cubics' coefficients, then O's six.
    pub(super) fn parameters(self) -> usize {
        self.coefficients() + 6
    }
}

pub(super) struct SixDofProblem<'a> {
    pub(super) relative: &'a [Isometry3<f64>],
    pub(super) tracker: &'a [Isometry3<f64>],
    /// Each frame's weight, the inverse of its tracker reading's variance relative to the
    /// others' (empty: all 1).
    pub(super) weights: &'a [f64],
    pub(super) corners: [Point3<f64>; 4],
    pub(super) curves: SixDofCurves,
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
pub(super) fn six_dof_start(
    s0: &Isometry3<f64>,
    p0: &Isometry3<f64>,
    curves: SixDofCurves,
) -> Vec<f64> {
    let mut start = vec![0.0; curves.parameters()];
    let o = p0 * s0.inverse();
    let k = curves.coefficients();
    start[k..k + 3].copy_from_slice(o.translation.vector.as_slice());
    start[k + 3..k + 6].copy_from_slice(o.rotation.scaled_axis().as_slice());
    start
}

impl SixDofProblem<'_> {
    /// The square root of frame f's weight, which scales its residuals.
    fn scale(&self, f: usize) -> f64 {
        self.weights.get(f).map_or(1.0, |w| w.sqrt())
    }

    /// O, the parameters' last six: translation and rotation vector.
    fn offset(&self, p: &[f64]) -> Isometry3<f64> {
        let k = self.curves.coefficients();
        Isometry3::from_parts(
            Translation3::new(p[k], p[k + 1], p[k + 2]),
            UnitQuaternion::from_scaled_axis(Vector3::new(p[k + 3], p[k + 4], p[k + 5])),
        )
    }

    /// The cubics' (tilt, yaw, roll) at t: zero for [`SixDofCurves::Position`].
    fn angles(&self, p: &[f64], t: f64) -> [f64; 3] {
        match self.curves {
            SixDofCurves::PositionAndOrientation => {
                std::array::from_fn(|k| cubic(&p[4 * (k + 3)..4 * (k + 4)], t))
            }
            SixDofCurves::Position => [0.0; 3],
        }
    }

    /// Q_f of every frame in turn, to `visit`. Parameters: the cubics' coefficients (x, y, z,
    /// and tilt, yaw, roll where they are fitted), then O as translation and rotation vector.
    fn each_pose(&self, p: &[f64], visit: impl FnMut(usize, &Isometry3<f64>)) {
        let n = self.relative.len();
        let correction = |f: usize| {
            let t = t_of(f, n);
            let c = |k: usize| cubic(&p[4 * k..4 * k + 4], t);
            let [tilt, yaw, roll] = self.angles(p, t);
            Isometry3::from_parts(
                Translation3::new(c(0), c(1), c(2)),
                rotation(tilt, yaw, roll),
            )
        };
        compose_each(self.offset(p), self.relative, correction, visit);
    }

    pub(super) fn poses(&self, p: &[f64]) -> Vec<Isometry3<f64>> {
        let mut out = Vec::with_capacity(self.relative.len());
        self.each_pose(p, |_, q| out.push(*q));
        out
    }
}

impl LeastSquares for SixDofProblem<'_> {
    type Point = Vec<f64>;

    fn dimension(&self) -> usize {
        self.curves.parameters()
    }

    fn residuals(&self, p: &Vec<f64>) -> DVector<f64> {
        let mut r = Vec::new();
        self.residuals_into(p, &mut r);
        DVector::from_vec(r)
    }

    /// In place: a pass over the sweep, nothing allocated.
    fn residuals_into(&self, p: &Vec<f64>, out: &mut Vec<f64>) {
        out.clear();
        out.resize(12 * self.relative.len(), 0.0);
        self.each_pose(p, |f, q| {
            let t = &self.tracker[f];
            let scale = self.scale(f);
            for (c, w) in self.corners.iter().enumerate() {
                let d = (q * w - t * w) * scale;
                out[12 * f + 3 * c..12 * f + 3 * c + 3].copy_from_slice(d.as_slice());
            }
        });
    }

    fn moved(&self, p: &Vec<f64>, step: &[f64]) -> Vec<f64> {
        added(p, step)
    }

    /// Analytic, in one pass over the sweep (by differences it took 60 passes: most of an
    /// incremental fit's time). A change of C_k moves every frame from k on rigidly, by a world
    /// twist (ω, v): a point x of frame f ≥ k moves by ω × x + v. So ∂(Q_f w)/∂p_j = S_ω × x + S_v
    /// with (S_ω, S_v) the twists of parameter j summed over frames 1..=f, weighted by the
    /// cubic's power of t_k. Checked against central differences (tests).
    fn jacobian_into(&self, p: &Vec<f64>, _: &mut crate::optimize::Scratch, j: &mut Vec<f64>) {
        let n = self.relative.len();
        let m = 12 * n;
        let curves = self.curves.count();
        let coefficients = self.curves.coefficients();
        j.clear();
        j.resize(self.curves.parameters() * m, 0.0);
        let offset = self.offset(p);
        let rotation_vector = offset.rotation.scaled_axis();
        // The world angular change of a unit step of each component of O's rotation vector.
        let o_jacobian = left_jacobian(&rotation_vector);
        let o_axes: [Vector3<f64>; 3] = std::array::from_fn(|k| o_jacobian.column(k).into_owned());
        let mut sum_omega = [Vector3::zeros(); 24];
        let mut sum_v = [Vector3::zeros(); 24];
        let mut q = offset;
        for f in 0..n {
            if f > 0 {
                // Q_f = A · Trans(c) · Rz(roll) Ry(yaw) Rx(tilt), A = Q_{f−1} R_f.
                let a = q * self.relative[f];
                let t = t_of(f, n);
                let c = |k: usize| cubic(&p[4 * k..4 * k + 4], t);
                let ra = a.rotation;
                let (turn, omegas) = turned(&ra, self.angles(p, t));
                q = a * Isometry3::from_parts(Translation3::new(c(0), c(1), c(2)), turn);
                let origin = q.translation.vector;
                // The world twist of a unit change of each curve: the translations move the
                // frame along A's axes; the angles turn it about its origin.
                let powers = [t * t * t, t * t, t, 1.0];
                for curve in 0..curves {
                    let (omega, v) = if curve < 3 {
                        (Vector3::zeros(), ra * Vector3::ith(curve, 1.0))
                    } else {
                        let omega = omegas[curve - 3];
                        (omega, -omega.cross(&origin))
                    };
                    for (k, power) in powers.iter().enumerate() {
                        sum_omega[4 * curve + k] += *power * omega;
                        sum_v[4 * curve + k] += *power * v;
                    }
                }
            }
            for (c, w) in self.corners.iter().enumerate() {
                let x = (q * w).coords;
                let row = 12 * f + 3 * c;
                let scale = self.scale(f);
                let mut put = |k: usize, d: Vector3<f64>| {
                    j[k * m + row..k * m + row + 3].copy_from_slice((d * scale).as_slice());
                };
                for k in 0..coefficients {
                    put(k, sum_omega[k].cross(&x) + sum_v[k]);
                }
                for (axis, omega) in o_axes.iter().enumerate() {
                    put(coefficients + axis, Vector3::ith(axis, 1.0));
                    put(
                        coefficients + 3 + axis,
                        omega.cross(&(x - offset.translation.vector)),
                    );
                }
            }
        }
    }
}

/// The left Jacobian of SO(3) at rotation vector `r`: exp(r + δ) = exp(J δ) · exp(r) to first
/// order, so J δ is the world angular change a step δ of the rotation vector makes.
fn left_jacobian(r: &Vector3<f64>) -> nalgebra::Matrix3<f64> {
    let theta = r.norm();
    let k = r.cross_matrix();
    let (a, b) = if theta < 1e-4 {
        (
            0.5 - theta * theta / 24.0,
            1.0 / 6.0 - theta * theta / 120.0,
        )
    } else {
        let t2 = theta * theta;
        (
            (1.0 - theta.cos()) / t2,
            (theta - theta.sin()) / (t2 * theta),
        )
    };
    nalgebra::Matrix3::identity() + a * k + b * k * k
}

/// rotation(tilt, yaw, roll) = Rz(roll) Ry(yaw) Rx(tilt) following `before` (world), and the
/// world axes a unit change of each angle turns it about: tilt's x as yaw and roll leave it,
/// yaw's y as roll leaves it, roll's z.
fn turned(
    before: &UnitQuaternion<f64>,
    [tilt, yaw, roll]: [f64; 3],
) -> (UnitQuaternion<f64>, [Vector3<f64>; 3]) {
    let rz = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll);
    let ry = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), yaw);
    let rx = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), tilt);
    let axes = [
        before * (rz * ry * Vector3::x()),
        before * (rz * Vector3::y()),
        before * Vector3::z(),
    ];
    (rz * ry * rx, axes)
}

/// The rates of (tilt, yaw, roll) of a rotation with those angles per unit of a (world)
/// angular change ω: the inverse of ω = ṫilt·Rz Ry x + ẏaw·Rz y + ṙoll·z. Singular only at
/// a yaw of ±90°; the residuals it serves are small angles.
fn angle_rates([_, yaw, roll]: [f64; 3]) -> nalgebra::Matrix3<f64> {
    let (sy, cy) = yaw.sin_cos();
    let (sr, cr) = roll.sin_cos();
    let b = nalgebra::Matrix3::new(cr * cy, -sr, 0.0, sr * cy, cr, 0.0, -sy, 0.0, 1.0);
    b.try_inverse().unwrap_or_else(nalgebra::Matrix3::zeros)
}

/// 6-DOF correction: `sensorless` poses (`recon_from_bscan`) and the tracker's poses P_f
/// (`tracker_from_bscan`) at the frames' times; `width_mm` × `depth_mm` the image (its corners
/// w_1..w_4); `curves` by what the track's orientations are. The corrected poses are
/// `tracker_from_bscan`.
pub fn correct_six_dof(
    sensorless: &[Isometry3<f64>],
    tracker: &[Isometry3<f64>],
    width_mm: f64,
    depth_mm: f64,
    curves: SixDofCurves,
) -> Result<CorrectedSweep, CorrectionError> {
    correct_six_dof_weighted(sensorless, tracker, &[], width_mm, depth_mm, curves)
}

/// [`correct_six_dof`] with each frame's corner distances weighted: `weights[f]` the inverse of
/// frame f's tracker reading's variance relative to the others' (the sweep's first and last
/// frames read through the samples before and after the sweep, `evaluate::drift`); empty: all
/// 1. The residual RMS is of the weighted distances.
pub fn correct_six_dof_weighted(
    sensorless: &[Isometry3<f64>],
    tracker: &[Isometry3<f64>],
    weights: &[f64],
    width_mm: f64,
    depth_mm: f64,
    curves: SixDofCurves,
) -> Result<CorrectedSweep, CorrectionError> {
    check(sensorless.len(), tracker.len(), SIX_DOF_MIN_FRAMES)?;
    if !weights.is_empty() {
        check(sensorless.len(), weights.len(), SIX_DOF_MIN_FRAMES)?;
    }
    let relative = relative_motions(sensorless);
    let problem = SixDofProblem {
        relative: &relative,
        tracker,
        weights,
        corners: corners(width_mm, depth_mm),
        curves,
    };
    let start = six_dof_start(&sensorless[0], &tracker[0], curves);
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

    /// The orientation fit's analytic Jacobian is the one central differences give, at
    /// parameters far from zero, every third frame unmeasured, the sensor's frame turned from
    /// the reconstruction's by over a radian.
    #[test]
    fn the_orientation_jacobian_is_the_derivative_of_the_residuals() {
        let truth = truth();
        let sensorless = drifted(&truth);
        let relative = relative_motions(&sensorless);
        let o = rotation(0.9, -0.4, 0.3);
        let measured: Vec<Option<UnitQuaternion<f64>>> = truth
            .iter()
            .enumerate()
            .map(|(f, t)| (f % 3 != 1).then(|| o * t.rotation * rotation(0.01, -0.02, 0.015)))
            .collect();
        let problem = OrientationProblem {
            relative: &relative,
            measured: &measured,
            centre: CENTRE,
        };
        let mut p: OrientationParameters = std::array::from_fn(|k| 0.02 * ((k as f64) * 1.7).cos());
        p[12..15].copy_from_slice(o.scaled_axis().as_slice());
        assert_jacobian_is_the_derivative(&problem, &p);
    }

    /// Column by column, within 1e-6 of the largest entry (at least 1) of central differences'.
    fn assert_jacobian_is_the_derivative<P: LeastSquares>(problem: &P, p: &P::Point) {
        let (mut analytic, mut numeric) = (Vec::new(), Vec::new());
        let mut scratch = crate::optimize::Scratch::default();
        problem.jacobian_into(p, &mut scratch, &mut analytic);
        crate::optimize::central_differences(problem, p, &mut scratch, &mut numeric);
        assert_eq!(analytic.len(), numeric.len());
        let m = analytic.len() / problem.dimension();
        for (k, (a, b)) in analytic.chunks(m).zip(numeric.chunks(m)).enumerate() {
            let worst = a
                .iter()
                .zip(b)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            let scale = b.iter().map(|b| b.abs()).fold(1.0, f64::max);
            assert!(
                worst < 1e-6 * scale,
                "parameter {k}: {worst} off (scale {scale})"
            );
        }
    }

    /// The 6-DOF fit's analytic Jacobian is the one central differences give, at parameters
    /// far from zero (curves, offset turned by over a radian) on a drifted sweep.
    #[test]
    fn the_six_dof_jacobian_is_the_derivative_of_the_residuals() {
        let truth = truth();
        let sensorless = drifted(&truth);
        let (tracker, _) = tracked(&truth);
        let relative = relative_motions(&sensorless);
        // Uneven weights, as the sweep's ends get them.
        let weights: Vec<f64> = (0..relative.len()).map(|f| 1.0 + (f % 3) as f64).collect();
        for curves in [SixDofCurves::PositionAndOrientation, SixDofCurves::Position] {
            let problem = SixDofProblem {
                relative: &relative,
                tracker: &tracker,
                weights: &weights,
                corners: corners(38.0, 44.0),
                curves,
            };
            let rotation = curves.parameters() - 3;
            let p: Vec<f64> = (0..curves.parameters())
                .map(|k| {
                    if k >= rotation {
                        0.7 - 0.3 * (k - rotation) as f64
                    } else {
                        0.05 * ((k as f64) * 1.3).sin()
                    }
                })
                .collect();
            assert_jacobian_is_the_derivative(&problem, &p);
        }
    }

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
        let c = correct_six_dof(
            &sensorless,
            &tracker,
            38.0,
            44.0,
            SixDofCurves::PositionAndOrientation,
        )
        .unwrap();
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

    /// A track made with measured (here exact) orientations and stretched distances: the fit of
    /// positions alone removes the stretch and keeps every orientation the track was made with;
    /// the rotation cubics, given the same track, turn it after the tracker's position noise.
    #[test]
    fn a_track_with_measured_orientations_keeps_them_through_the_position_fit() {
        let truth = truth();
        let mut oriented = vec![Isometry3::identity()];
        for (f, w) in truth.windows(2).enumerate() {
            let r = w[0].inverse() * w[1];
            let mut v = r.translation.vector;
            v.z *= 1.12;
            oriented.push(oriented[f] * Isometry3::from_parts(Translation3::from(v), r.rotation));
        }
        let (tracker, _) = tracked(&truth);
        let worst_turn = |curves: SixDofCurves| {
            let c = correct_six_dof(&oriented, &tracker, 38.0, 44.0, curves).unwrap();
            let (q0, t0) = (c.poses[0], truth[0]);
            let turn = c
                .poses
                .iter()
                .zip(&truth)
                .map(|(q, t)| angle_deg(&(q0.inverse() * q).rotation, &(t0.inverse() * t).rotation))
                .fold(0.0, f64::max);
            let c_mm = Point3::from(CENTRE);
            let length = (c.poses[119] * c_mm - c.poses[0] * c_mm).norm();
            let true_length = (truth[119] * c_mm - truth[0] * c_mm).norm();
            (turn, (length - true_length) / true_length)
        };
        let (kept, length_error) = worst_turn(SixDofCurves::Position);
        let (turned, _) = worst_turn(SixDofCurves::PositionAndOrientation);
        eprintln!("relative orientation off by {kept:.2e}° (positions), {turned:.4}° (and orientations); length {length_error:.4}");
        assert!(kept < 1e-9, "{kept}°");
        assert!(length_error.abs() < 0.01, "length error {length_error}");
        // (0.0018° here, where the constructed noise is fast; on the paper's data sets the
        // rotation cubics left 10 of 144 parts' tilt above 0.05°, against 4 without them.)
        assert!(turned > 1e-3, "{turned}°");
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
            correct_six_dof(&p, &p[..2], 1.0, 1.0, SixDofCurves::Position),
            Err(CorrectionError::Mismatch { .. })
        ));
    }
}
