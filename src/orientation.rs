//! Rotations in the B-scan's terms (DESIGN.md, conventions): tilt about x, yaw about y, roll
//! about z; the rotation between two frames about the pair's average axes; the mean of a set of
//! rotations. Radians inside; callers convert at the edges.

use nalgebra::{UnitQuaternion, Vector3};
use std::borrow::Borrow;

/// Rotation from (tilt, yaw, roll) in radians about the B-scan x, y, z axes:
/// Rz(roll)·Ry(yaw)·Rx(tilt), the order of the design's correction C_f.
pub fn rotation(tilt: f64, yaw: f64, roll: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll)
        * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), yaw)
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), tilt)
}

/// The inverse of [`rotation`]: (tilt, yaw, roll) in radians.
pub fn tilt_yaw_roll(q: &UnitQuaternion<f64>) -> [f64; 3] {
    let (tilt, yaw, roll) = q.euler_angles();
    [tilt, yaw, roll]
}

/// The rotation from orientation `a` to orientation `b` (both `world_from_bscan`) as
/// (tilt, yaw, roll) about the pair's average axes: the rotation vector of `b·a⁻¹` expressed in
/// the axes of the orientation halfway between them. For the small rotations between frames this
/// is the angle about each axis; it does not depend on which of the two frames comes first
/// except for the sign.
pub fn about_average_axes(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> [f64; 3] {
    let average = a.slerp(b, 0.5);
    let v = average.inverse() * (b * a.inverse()).scaled_axis();
    [v.x, v.y, v.z]
}

/// The mean of rotations that are close together: the normalised sum of their quaternions, each
/// taken on the hemisphere of the first (q and −q are the same rotation). `None` for none.
pub fn mean_rotation<B: Borrow<UnitQuaternion<f64>>>(
    qs: impl IntoIterator<Item = B>,
) -> Option<UnitQuaternion<f64>> {
    let mut qs = qs.into_iter();
    let first = *qs.next()?.borrow();
    let mut sum = first.into_inner().coords;
    for q in qs {
        let c = q.borrow().into_inner().coords;
        sum += if c.dot(&first.coords) < 0.0 { -c } else { c };
    }
    Some(UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(
        sum,
    )))
}

/// A local linear fit of rotations, evaluated at `t`: the samples `(time s, rotation)` as rotation
/// vectors about their mean, a straight line in time through them. It averages the white noise
/// of the samples (a SLERP between two would keep it); for extrapolating past the samples, where
/// a curve would carry its noise further. `None` for fewer than two samples.
pub fn local_linear_fit<I>(samples: I, t: f64) -> Option<UnitQuaternion<f64>>
where
    I: Iterator<Item = (f64, UnitQuaternion<f64>)> + Clone,
{
    local_rotation_fit(samples, t, 1)
}

/// A local quadratic fit of rotations, evaluated at `t` within the samples: as
/// [`local_linear_fit`] with a parabola in time. A line through a window is its samples' mean
/// at the window's middle, so it averages a motion's curvature away with the noise — hand
/// tremor (8–12 Hz) over ± one frame interval at 30 frames/s to ~60 % of itself; a parabola
/// keeps the curvature and takes a wider window for the same noise ([`SMOOTHING_FRAMES`]).
/// A line for two samples; `None` for fewer.
pub fn local_quadratic_fit<I>(samples: I, t: f64) -> Option<UnitQuaternion<f64>>
where
    I: Iterator<Item = (f64, UnitQuaternion<f64>)> + Clone,
{
    local_rotation_fit(samples, t, 2)
}

/// The half-width of the window [`local_quadratic_fit`] takes around a frame, in frame intervals.
/// By the noise budget of a 100 Hz sensor with 0.05° of white noise a sample and 0.1° of 8–10 Hz
/// tremor, at 30 frames/s: the line over ± 1 interval errs 0.035° a frame (0.029° of it the tremor
/// averaged away, the same at every seed), the parabola over ± 1.5 intervals 0.025° (0.009° of it
/// tremor), its least (± 1 interval: 0.030°, ± 2: 0.027°).
pub const SMOOTHING_FRAMES: f64 = 1.5;

fn local_rotation_fit<I>(samples: I, t: f64, degree: usize) -> Option<UnitQuaternion<f64>>
where
    I: Iterator<Item = (f64, UnitQuaternion<f64>)> + Clone,
{
    let centre = mean_rotation(samples.clone().map(|(_, q)| q))?;
    let v = local_polynomial_fit(
        samples.map(|(ts, q)| (ts, (centre.inverse() * q).scaled_axis())),
        t,
        degree,
    )?;
    Some(centre * UnitQuaternion::from_scaled_axis(v))
}

/// A least-squares polynomial in time of `degree` (1 or 2; lower when the samples are too few
/// for it) through `(time s, vector)` samples, evaluated at `t` (their mean where they are all at
/// one time). `None` for fewer than two samples.
pub fn local_polynomial_fit<I>(samples: I, t: f64, degree: usize) -> Option<Vector3<f64>>
where
    I: Iterator<Item = (f64, Vector3<f64>)> + Clone,
{
    Some(LocalPolynomial::fit(samples, degree)?.at(t))
}

/// The polynomial of [`local_polynomial_fit`], fitted once to be evaluated at several times.
#[derive(Clone, Copy, Debug)]
pub struct LocalPolynomial {
    /// The samples' mean time, which the polynomial is written about (so that the normal
    /// equations stay well conditioned).
    mean_t: f64,
    degree: usize,
    /// Row k: the coefficient of (t − mean_t)ᵏ of each component.
    coefficients: nalgebra::Matrix3<f64>,
}

impl LocalPolynomial {
    /// The least-squares fit of [`local_polynomial_fit`]; `None` for fewer than two samples.
    pub fn fit<I>(samples: I, degree: usize) -> Option<LocalPolynomial>
    where
        I: Iterator<Item = (f64, Vector3<f64>)> + Clone,
    {
        let (mut n, mut st) = (0usize, 0.0);
        for (ts, _) in samples.clone() {
            n += 1;
            st += ts;
        }
        if n < 2 {
            return None;
        }
        let degree = degree.clamp(1, 2).min(n - 1);
        let mean_t = st / n as f64;
        let (mut normal, mut moments) = (nalgebra::Matrix3::zeros(), nalgebra::Matrix3::zeros());
        for (ts, v) in samples {
            let b = basis(ts - mean_t, degree);
            normal += b * b.transpose();
            moments += b * v.transpose();
        }
        if degree == 1 {
            // The unused third row and column: the identity, so the system stays solvable.
            normal[(2, 2)] = 1.0;
        }
        let coefficients = match normal.cholesky() {
            Some(c) => c.solve(&moments),
            // Samples all at one time: their mean, a constant.
            None => {
                let mut mean = nalgebra::Matrix3::zeros();
                mean.set_row(0, &(moments.row(0) / n as f64));
                mean
            }
        };
        Some(LocalPolynomial {
            mean_t,
            degree,
            coefficients,
        })
    }

    /// The polynomial's value at `t`.
    pub fn at(&self, t: f64) -> Vector3<f64> {
        self.coefficients.transpose() * basis(t - self.mean_t, self.degree)
    }
}

/// 1, dt and (for degree 2) dt².
fn basis(dt: f64, degree: usize) -> Vector3<f64> {
    Vector3::new(1.0, dt, if degree == 2 { dt * dt } else { 0.0 })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angles_round_trip_and_pairs_are_measured_about_average_axes() {
        let (t, y, r) = (0.1, -0.2, 2.9);
        let q = rotation(t, y, r);
        let [t2, y2, r2] = tilt_yaw_roll(&q);
        assert!((t - t2).abs() < 1e-12 && (y - y2).abs() < 1e-12 && (r - r2).abs() < 1e-12);
        // A pure tilt between two frames of any common orientation reads as tilt only.
        let base = rotation(0.3, 0.5, -1.0);
        let a = base * rotation(-0.01, 0.0, 0.0);
        let b = base * rotation(0.01, 0.0, 0.0);
        let [dt, dy, dr] = about_average_axes(&a, &b);
        assert!((dt - 0.02).abs() < 1e-9 && dy.abs() < 1e-9 && dr.abs() < 1e-9);
        let m = mean_rotation([a, a, a]).unwrap();
        assert!(m.angle_to(&a) < 1e-12);
        let flipped = UnitQuaternion::new_unchecked(-b.into_inner());
        let m = mean_rotation([&a, &flipped]).unwrap();
        assert!(m.angle_to(&base) < 1e-6, "{}", m.angle_to(&base));
    }

    /// Why frames take the parabola over ± 1.5 frame intervals and not the line over ± 1: on a
    /// 100 Hz sensor with 0.05° of white noise, 0.1° of 8.1 Hz tremor about x read at 30
    /// frames/s. The line averages the tremor away (at its peaks it reads ~60 % of it, the same
    /// every sweep); the parabola keeps it, and its wider window keeps the noise below the
    /// line's total error.
    #[test]
    fn the_parabola_keeps_the_tremor_the_line_averages_away() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let amplitude = 0.1f64.to_radians();
        let truth = |t: f64| {
            rotation(
                amplitude * (std::f64::consts::TAU * 8.1 * t).sin(),
                0.02 * t,
                0.0,
            )
        };
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        let noise = Normal::new(0.0, 0.05f64.to_radians()).unwrap();
        let samples: Vec<(f64, UnitQuaternion<f64>)> = (0..2500)
            .map(|k| {
                let t = k as f64 * 0.01;
                let n = Vector3::from_fn(|_, _| noise.sample(&mut rng));
                (t, UnitQuaternion::from_scaled_axis(n) * truth(t))
            })
            .collect();
        let frame = 1.0 / 30.0;
        let at = |t: f64, half: f64, fit: fn(_, f64) -> Option<UnitQuaternion<f64>>| {
            let window = samples
                .iter()
                .copied()
                .filter(move |(ts, _)| (ts - t).abs() <= half);
            fit(window, t).unwrap()
        };
        let (mut line, mut parabola, mut peak_line, mut peak_parabola) = (0.0, 0.0, 0.0, 0.0);
        let frames: Vec<f64> = (1..290).map(|f| 0.05 + f as f64 * frame).collect();
        for &t in &frames {
            // About x, the tremor's axis (the noise is on every axis).
            let error = |q: UnitQuaternion<f64>| {
                (truth(t).inverse() * q)
                    .scaled_axis()
                    .x
                    .to_degrees()
                    .powi(2)
            };
            line += error(at(t, frame, local_linear_fit));
            parabola += error(at(t, SMOOTHING_FRAMES * frame, local_quadratic_fit));
        }
        let n = frames.len() as f64;
        let (line, parabola) = ((line / n).sqrt(), (parabola / n).sqrt());
        // The tremor's peaks (no noise there to average: the mean over many).
        for k in 0..200 {
            let t = (2.25 + k as f64) / 8.1;
            let tilt = |q: UnitQuaternion<f64>| tilt_yaw_roll(&q)[0] / amplitude;
            peak_line += tilt(at(t, frame, local_linear_fit)) / 200.0;
            peak_parabola += tilt(at(t, SMOOTHING_FRAMES * frame, local_quadratic_fit)) / 200.0;
        }
        assert!(
            peak_line < 0.7 && peak_parabola > 0.85,
            "{peak_line} {peak_parabola}"
        );
        assert!(parabola < 0.85 * line, "{parabola} {line}");
    }
}
