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
/// of the samples (a SLERP between two would keep it). `None` for fewer than two samples.
pub fn local_linear_fit<I>(samples: I, t: f64) -> Option<UnitQuaternion<f64>>
where
    I: Iterator<Item = (f64, UnitQuaternion<f64>)> + Clone,
{
    let centre = mean_rotation(samples.clone().map(|(_, q)| q))?;
    let (mut n, mut st) = (0.0, 0.0);
    for (ts, _) in samples.clone() {
        n += 1.0;
        st += ts;
    }
    if n < 2.0 {
        return None;
    }
    let mean_t = st / n;
    let (mut sv, mut stv, mut stt) = (Vector3::zeros(), Vector3::zeros(), 0.0);
    for (ts, q) in samples {
        let v = (centre.inverse() * q).scaled_axis();
        let dt = ts - mean_t;
        sv += v;
        stv += v * dt;
        stt += dt * dt;
    }
    let slope = if stt > 0.0 {
        stv / stt
    } else {
        Vector3::zeros()
    };
    let v = sv / n + slope * (t - mean_t);
    Some(centre * UnitQuaternion::from_scaled_axis(v))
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
}
