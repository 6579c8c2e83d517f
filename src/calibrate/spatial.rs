//! Plane-based spatial calibration of an orientation sensor (orientation only): R_SB, the rotation
//! from B-scan to sensor coordinates, from images of a flat floor and the sensor's readings.
//!
//! Unknowns: R_SB (3) and the floor's normal n in G (2). Image k shows the floor as a line of
//! direction u_k; the model predicts the intersection of the B-scan plane with the floor,
//! ẑ × (R_SBᵀ R_GS(k)ᵀ n) in B-scan coordinates, and the residual is the in-plane angle between
//! the two (lines are undirected: modulo 180°). Levenberg–Marquardt from many starting rotations
//! (the problem is not convex) finds the minimum; outliers beyond 3 RMS are dropped and the fit
//! repeated. R_SB·Rz(180°) fits equally well (the mirror solution); the one whose mean axial
//! direction R_GS R_SB ŷ points down (−z in G: the floor is viewed from above) is kept.
//!
//! The report carries what a user needs to trust the result: residual RMS, the conditioning of
//! the problem and the weakest direction, standard deviations of tilt, yaw and roll from the
//! fit's covariance, and the range of motion about each B-scan axis, with a warning naming the
//! motion that is missing.

use crate::optimize::LeastSquares;
use crate::orientation::{mean_rotation, tilt_yaw_roll};
use nalgebra::{DMatrix, DVector, UnitQuaternion, Vector3};
use rand::SeedableRng;
use serde::Serialize;
use std::f64::consts::{FRAC_PI_2, PI};

/// One image's line with the sensor's orientation at that image's time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LineObservation {
    /// Line angle in the B-scan (radians, see [`super::line::Line::angle`]).
    pub angle: f64,
    /// The angle's standard deviation (line fit and sensor noise together): the weight of the
    /// observation is its inverse square.
    pub angle_sd: f64,
    pub q_gs: UnitQuaternion<f64>,
}

/// The least angular uncertainty an observation is given (the sensor's noise after smoothing,
/// timing): no single line, however clean, outweighs the rest.
pub const MIN_ANGLE_SD_DEG: f64 = 0.1;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SpatialError {
    #[error("{0} images with a line, at least {MIN_IMAGES} are needed")]
    TooFewImages(usize),
    #[error(
        "too little motion: the problem is singular (condition number {condition:.3e}); \
         {missing}"
    )]
    TooLittleMotion { condition: f64, missing: String },
}

/// Fewest images a calibration accepts.
pub const MIN_IMAGES: usize = 10;
/// Motion about a B-scan axis below this range (degrees, 5th to 95th percentile) is reported as
/// missing.
pub const MIN_RANGE_DEG: f64 = 4.0;
/// Condition numbers above this make a warning; above [`SINGULAR`], an error.
pub const ILL_CONDITIONED: f64 = 200.0;
const SINGULAR: f64 = 1e6;

/// The result of a spatial calibration.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SpatialCalibration {
    /// R_SB: B-scan → sensor, scalar first.
    #[serde(serialize_with = "quaternion")]
    pub r_sb: UnitQuaternion<f64>,
    /// R_SB as (tilt, yaw, roll) about the B-scan axes, degrees (R = Rz(roll)·Ry(yaw)·Rx(tilt)).
    pub tilt_yaw_roll_deg: [f64; 3],
    /// Standard deviations of tilt, yaw and roll from the fit's covariance, degrees.
    pub sd_tilt_yaw_roll_deg: [f64; 3],
    /// The floor's normal in G (pointing up).
    pub plane_normal: [f64; 3],
    pub residual_rms_deg: f64,
    /// Ratio of the largest to the smallest singular value of the Jacobian.
    pub condition: f64,
    pub images_used: usize,
    /// Images left out: no line (counted by the caller) and outliers of the fit.
    pub images_rejected: usize,
    /// Range (5th to 95th percentile) of the B-scan's rotation about its x (tilt), y (yaw) and
    /// z (roll) axes over the images, degrees.
    pub motion_range_deg: [f64; 3],
    /// Whether the mirror solution was the one found first (and turned by 180°).
    pub mirrored: bool,
    pub warnings: Vec<String>,
}

fn quaternion<S: serde::Serializer>(q: &UnitQuaternion<f64>, s: S) -> Result<S::Ok, S::Error> {
    serde::Serialize::serialize(&[q.w, q.i, q.j, q.k], s)
}

/// The model: parameters are a rotation vector δ applied on the B-scan side of R0 (R_SB = R0·e^δ)
/// and two tangent coordinates moving n0.
#[derive(Clone, Copy)]
struct Estimate {
    r_sb: UnitQuaternion<f64>,
    normal: Vector3<f64>,
}

impl Estimate {
    fn moved(&self, p: &[f64]) -> Estimate {
        let (e1, e2) = tangent_basis(&self.normal);
        Estimate {
            r_sb: self.r_sb * UnitQuaternion::from_scaled_axis(Vector3::new(p[0], p[1], p[2])),
            normal: (self.normal + e1 * p[3] + e2 * p[4]).normalize(),
        }
    }
}

fn tangent_basis(n: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let a = if n.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let e1 = n.cross(&a).normalize();
    (e1, n.cross(&e1))
}

/// The in-plane angle from the line `angle` to the predicted line, in (−π/2, π/2].
fn residual(e: &Estimate, o: &LineObservation) -> f64 {
    let n_b = e.r_sb.inverse() * (o.q_gs.inverse() * e.normal);
    // ẑ × n_B: the B-scan plane's intersection with the floor.
    let predicted = n_b.x.atan2(-n_b.y);
    wrap_half_turn(predicted - o.angle)
}

/// An angle modulo π, into (−π/2, π/2].
fn wrap_half_turn(a: f64) -> f64 {
    let r = (a + FRAC_PI_2).rem_euclid(PI) - FRAC_PI_2;
    if r <= -FRAC_PI_2 {
        r + PI
    } else {
        r
    }
}

/// The calibration as a least-squares problem: residuals in units of their standard deviations.
struct Problem<'a>(&'a [LineObservation]);

impl LeastSquares for Problem<'_> {
    type Point = Estimate;

    fn dimension(&self) -> usize {
        5
    }

    fn residuals(&self, e: &Estimate) -> DVector<f64> {
        residuals(e, self.0)
    }

    fn moved(&self, e: &Estimate, step: &[f64]) -> Estimate {
        e.moved(step)
    }

    fn jacobian_into(&self, e: &Estimate, _: &mut crate::optimize::Scratch, j: &mut Vec<f64>) {
        crate::optimize::write_matrix(&jacobian(e, self.0), j);
    }
}

fn residuals(e: &Estimate, obs: &[LineObservation]) -> DVector<f64> {
    DVector::from_iterator(obs.len(), obs.iter().map(|o| residual(e, o) / o.angle_sd))
}

/// Central differences of the wrapped angle residuals.
fn jacobian(e: &Estimate, obs: &[LineObservation]) -> DMatrix<f64> {
    const H: f64 = 1e-6;
    let mut j = DMatrix::zeros(obs.len(), 5);
    for k in 0..5 {
        let mut p = [0.0; 5];
        p[k] = H;
        let plus = e.moved(&p);
        p[k] = -H;
        let minus = e.moved(&p);
        for (i, o) in obs.iter().enumerate() {
            j[(i, k)] =
                wrap_half_turn(residual(&plus, o) - residual(&minus, o)) / (2.0 * H * o.angle_sd);
        }
    }
    j
}

fn levenberg_marquardt(
    start: Estimate,
    obs: &[LineObservation],
    iterations: usize,
) -> (Estimate, f64) {
    crate::optimize::levenberg_marquardt(&Problem(obs), start, iterations)
}

/// Calibrates from `observations`; `no_line` images (rejected before) are counted in the report.
pub fn calibrate_spatial(
    observations: &[LineObservation],
    no_line: usize,
) -> Result<SpatialCalibration, SpatialError> {
    if observations.len() < MIN_IMAGES {
        return Err(SpatialError::TooFewImages(observations.len()));
    }
    let floor = MIN_ANGLE_SD_DEG.to_radians();
    let observations: Vec<LineObservation> = observations
        .iter()
        .map(|o| LineObservation {
            angle_sd: o.angle_sd.max(floor),
            ..*o
        })
        .collect();
    let observations = &observations[..];
    // Coarse: short LM runs from deterministic random rotations, the floor horizontal.
    let mut rng = rand_pcg::Pcg64::seed_from_u64(0x5eed);
    let up = Vector3::z();
    let mut best: Option<(Estimate, f64)> = None;
    for _ in 0..48 {
        // A uniformly random rotation: a normalised 4-D Gaussian.
        let mut g =
            || rand_distr::Distribution::<f64>::sample(&rand_distr::StandardNormal, &mut rng);
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(g(), g(), g(), g()));
        let start = Estimate {
            r_sb: q,
            normal: up,
        };
        let (e, c) = levenberg_marquardt(start, observations, 8);
        if best.as_ref().is_none_or(|b| c < b.1) {
            best = Some((e, c));
        }
    }
    let (mut e, _) = levenberg_marquardt(best.expect("starts").0, observations, 100);
    // Outliers: beyond 3 RMS of the first fit's normalised residuals (and at least 3 σ).
    let r = residuals(&e, observations);
    let rms = (r.norm_squared() / r.len() as f64).sqrt();
    let limit = (3.0 * rms).max(3.0);
    let kept: Vec<LineObservation> = observations
        .iter()
        .zip(r.iter())
        .filter(|(_, r)| r.abs() <= limit)
        .map(|(o, _)| *o)
        .collect();
    if kept.len() < MIN_IMAGES {
        return Err(SpatialError::TooFewImages(kept.len()));
    }
    let outliers = observations.len() - kept.len();
    if outliers > 0 {
        e = levenberg_marquardt(e, &kept, 100).0;
    }
    // The mirror ambiguity: the mean axial direction must point down in G.
    let down = |e: &Estimate| {
        kept.iter()
            .map(|o| (o.q_gs * e.r_sb * Vector3::y()).z)
            .sum::<f64>()
    };
    let mirrored = down(&e) > 0.0;
    if mirrored {
        e.r_sb *= UnitQuaternion::from_axis_angle(&Vector3::z_axis(), PI);
    }
    if e.normal.z < 0.0 {
        e.normal = -e.normal;
    }

    let r = residuals(&e, &kept);
    let dof = (kept.len() as f64 - 5.0).max(1.0);
    // Scale the covariance by the fit's own χ²/dof: the stated uncertainties may be optimistic.
    let sigma2 = (r.norm_squared() / dof).max(1.0);
    let angles: Vec<f64> = kept.iter().map(|o| residual(&e, o)).collect();
    let residual_rms = (angles.iter().map(|a| a * a).sum::<f64>() / angles.len() as f64).sqrt();
    let j = jacobian(&e, &kept);
    let svd = j.clone().svd(false, true);
    let s = &svd.singular_values;
    let (s_max, s_min) = (s.max(), s.min());
    let condition = if s_min > 0.0 {
        s_max / s_min
    } else {
        f64::INFINITY
    };
    let motion_range_deg = motion_ranges(&kept, &e.r_sb);
    let missing = missing_motion(&motion_range_deg);
    if condition > SINGULAR {
        return Err(SpatialError::TooLittleMotion {
            condition,
            missing: missing.unwrap_or_else(|| weakest(&svd)),
        });
    }
    let mut warnings = Vec::new();
    if let Some(m) = missing {
        warnings.push(m);
    }
    if condition > ILL_CONDITIONED {
        warnings.push(format!(
            "poorly conditioned (condition number {condition:.0}): {}",
            weakest(&svd)
        ));
    }
    let covariance = (j.transpose() * &j)
        .try_inverse()
        .map(|c| c * sigma2)
        .unwrap_or_else(|| DMatrix::from_element(5, 5, f64::INFINITY));
    let sd = |k: usize| covariance[(k, k)].sqrt().to_degrees();
    Ok(SpatialCalibration {
        r_sb: e.r_sb,
        tilt_yaw_roll_deg: tilt_yaw_roll(&e.r_sb).map(f64::to_degrees),
        sd_tilt_yaw_roll_deg: [sd(0), sd(1), sd(2)],
        plane_normal: [e.normal.x, e.normal.y, e.normal.z],
        residual_rms_deg: residual_rms.to_degrees(),
        condition,
        images_used: kept.len(),
        images_rejected: no_line + outliers,
        motion_range_deg,
        mirrored,
        warnings,
    })
}

const AXES: [&str; 3] = [
    "tilt (rock the probe about its lateral axis, fanning the image plane)",
    "yaw (turn the probe about its beam axis)",
    "roll (rock the probe within the image plane)",
];

/// The 5th–95th percentile range of the B-scan's rotation about each of its axes, about the
/// mean orientation.
fn motion_ranges(obs: &[LineObservation], r_sb: &UnitQuaternion<f64>) -> [f64; 3] {
    let m: Vec<UnitQuaternion<f64>> = obs.iter().map(|o| o.q_gs * r_sb).collect();
    let mean = mean_rotation(&m).expect("images");
    let v: Vec<Vector3<f64>> = m
        .iter()
        .map(|q| (mean.inverse() * q).scaled_axis())
        .collect();
    std::array::from_fn(|axis| {
        let mut a: Vec<f64> = v.iter().map(|v| v[axis]).collect();
        a.sort_by(f64::total_cmp);
        let at = |p: f64| a[((a.len() - 1) as f64 * p).round() as usize];
        (at(0.95) - at(0.05)).to_degrees()
    })
}

fn missing_motion(range: &[f64; 3]) -> Option<String> {
    let missing: Vec<String> = (0..3)
        .filter(|&k| range[k] < MIN_RANGE_DEG)
        .map(|k| format!("{} only {:.1}°", AXES[k], range[k]))
        .collect();
    (!missing.is_empty()).then(|| {
        format!(
            "the motions do not exercise every degree of freedom: {}; at least {MIN_RANGE_DEG}° \
             about every axis is needed",
            missing.join(", ")
        )
    })
}

/// The parameter combination the data determine least well, in words.
fn weakest(svd: &nalgebra::SVD<f64, nalgebra::Dyn, nalgebra::Dyn>) -> String {
    let v_t = svd.v_t.as_ref().expect("computed");
    let k = svd.singular_values.imin();
    let row = v_t.row(k);
    let names = [
        "tilt of R_SB",
        "yaw of R_SB",
        "roll of R_SB",
        "the floor's normal",
        "the floor's normal",
    ];
    let i = (0..5)
        .max_by(|&a, &b| row[a].abs().total_cmp(&row[b].abs()))
        .expect("5");
    format!("the {} is least determined", names[i])
}

/// Pairs every frame's line with the sensor's orientation at the frame's time. `sensor_offset_s`
/// is added to the sensor's timestamps to put them on the frames' timeline (the negative of the
/// sensor's lag, from temporal calibration); the orientation is fitted over
/// ± [`SMOOTHING_FRAMES`](crate::orientation::SMOOTHING_FRAMES) frame intervals. Returns the
/// observations and the number of frames without a line or without a sensor reading.
pub fn observations(
    lines: &[super::streams::FrameLine],
    sensor: &super::streams::OrientationTrack,
    sensor_offset_s: f64,
    frame_interval_s: f64,
) -> (Vec<LineObservation>, usize) {
    let mut rejected = 0;
    let mut out = Vec::with_capacity(lines.len());
    for f in lines {
        let q = sensor.at(
            f.time_s - sensor_offset_s,
            crate::orientation::SMOOTHING_FRAMES * frame_interval_s,
        );
        match (f.line.line(), q) {
            (Some(l), Some(q_gs)) => out.push(LineObservation {
                angle: l.angle,
                // The smoothed sensor's own uncertainty is covered by MIN_ANGLE_SD_DEG.
                angle_sd: l.angle_sd,
                q_gs,
            }),
            _ => rejected += 1,
        }
    }
    (out, rejected)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rotation from degrees (tilt, yaw, roll).
    fn from_degrees(tilt_yaw_roll_deg: [f64; 3]) -> UnitQuaternion<f64> {
        let [t, y, r] = tilt_yaw_roll_deg.map(f64::to_radians);
        crate::orientation::rotation(t, y, r)
    }
    use rand_distr::{Distribution, Normal};

    /// Observations of a floor with normal `n` in G for orientations of the B-scan
    /// `global_from_bscan`, noise `noise_deg` on the line angle.
    fn observe(
        r_sb: &UnitQuaternion<f64>,
        n: Vector3<f64>,
        poses: &[UnitQuaternion<f64>],
        noise_deg: f64,
        seed: u64,
    ) -> Vec<LineObservation> {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let noise = Normal::new(0.0, noise_deg.to_radians()).unwrap();
        poses
            .iter()
            .map(|m| {
                let n_b = m.inverse() * n;
                let dir = Vector3::z().cross(&n_b);
                let angle = wrap_half_turn(dir.y.atan2(dir.x) + noise.sample(&mut rng));
                LineObservation {
                    angle,
                    angle_sd: noise_deg.to_radians(),
                    q_gs: m * r_sb.inverse(),
                }
            })
            .collect()
    }

    /// The probe looking down (B-scan y → −z in G), wobbling by the amplitudes about each axis.
    fn wobble(amplitude_deg: [f64; 3], n: usize) -> Vec<UnitQuaternion<f64>> {
        let down = from_degrees([-90.0, 0.0, 0.0]);
        (0..n)
            .map(|k| {
                let t = k as f64 / n as f64;
                let [a, b, c] = amplitude_deg;
                down * from_degrees([
                    a * (2.0 * PI * 1.0 * t).sin(),
                    b * (2.0 * PI * 1.618 * t).sin(),
                    c * (2.0 * PI * 2.414 * t).sin(),
                ])
            })
            .collect()
    }

    #[test]
    fn recovers_r_sb_and_resolves_the_mirror() {
        let n = Vector3::new(0.05, -0.03, 1.0).normalize();
        for truth in [[3.0, -8.0, 175.0], [-20.0, 40.0, 10.0], [90.0, 0.0, -45.0]] {
            let r_sb = from_degrees(truth);
            let obs = observe(&r_sb, n, &wobble([20.0, 90.0, 25.0], 200), 0.05, 1);
            let c = calibrate_spatial(&obs, 3).unwrap();
            let err = c.r_sb.angle_to(&r_sb).to_degrees();
            assert!(err < 0.2, "{truth:?}: {err}° off, {c:?}");
            assert!(c.warnings.is_empty(), "{c:?}");
            assert!((c.residual_rms_deg - 0.05).abs() < 0.01, "{c:?}");
            assert!(Vector3::from(c.plane_normal).angle(&n).to_degrees() < 0.2);
            assert_eq!(c.images_used + c.images_rejected, 203);
            // The mirror fits the same lines: only the gravity check tells them apart.
            let mirror = Estimate {
                r_sb: c.r_sb * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), PI),
                normal: Vector3::from(c.plane_normal),
            };
            let direct = Estimate {
                r_sb: c.r_sb,
                normal: mirror.normal,
            };
            assert!(
                (residuals(&mirror, &obs).norm() - residuals(&direct, &obs).norm()).abs() < 1e-9
            );
        }
    }

    #[test]
    fn outliers_are_dropped_and_counted() {
        let r_sb = from_degrees([3.0, -8.0, 175.0]);
        let n = Vector3::z();
        let mut obs = observe(&r_sb, n, &wobble([20.0, 90.0, 25.0], 150), 0.05, 2);
        for o in obs.iter_mut().step_by(15) {
            o.angle = wrap_half_turn(o.angle + 0.3);
        }
        let c = calibrate_spatial(&obs, 0).unwrap();
        assert_eq!(c.images_rejected, 10, "{c:?}");
        assert!(c.r_sb.angle_to(&r_sb).to_degrees() < 0.2, "{c:?}");
    }

    #[test]
    fn too_little_motion_is_named() {
        let r_sb = from_degrees([3.0, -8.0, 175.0]);
        let n = Vector3::z();
        // No yaw at all: a warning (or refusal) naming yaw.
        let obs = observe(&r_sb, n, &wobble([10.0, 0.0, 12.0], 150), 0.05, 3);
        match calibrate_spatial(&obs, 0) {
            Ok(c) => assert!(
                c.warnings.iter().any(|w| w.contains("yaw")),
                "{:?}",
                c.warnings
            ),
            Err(e) => assert!(e.to_string().contains("yaw"), "{e}"),
        }
        // Held still: refused or warned about every axis.
        let still = observe(&r_sb, n, &wobble([0.0, 0.0, 0.0], 50), 0.05, 4);
        match calibrate_spatial(&still, 0) {
            Ok(c) => {
                let w = c.warnings.join("; ");
                assert!(
                    w.contains("tilt") && w.contains("yaw") && w.contains("roll"),
                    "{w}"
                )
            }
            Err(e) => assert!(matches!(e, SpatialError::TooLittleMotion { .. }), "{e}"),
        }
        assert_eq!(
            calibrate_spatial(&still[..5], 0).unwrap_err(),
            SpatialError::TooFewImages(5)
        );
    }
}
