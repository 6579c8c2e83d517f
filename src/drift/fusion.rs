//! The B-scan's orientation from both sensors, where a session has the optical tracker and the
//! MT9-B: the tracker's orientation turned halfway to the MT9-B's inclination — tilt and roll,
//! what the MT9-B measures from gravity — its heading the tracker's alone.
//!
//! The two measure the same orientation with independent errors of the same size (0.05° a
//! sample: Xsens' stated angular resolution, the tracker's jitter), so halfway halves the
//! variance of a frame's inclination. The MT9-B's heading is its magnetometer's, which a
//! ferromagnetic part near the probe bends (`super::magnetic`): the fusion takes only the
//! direction of gravity from it, M_f⁻¹ · z_G in the B-scan's axes, which no heading error
//! changes, so a magnetic disturbance does not reach the fused orientation at all.
//!
//! The MT9-B reads in G, the tracker in its own frame: the fusion needs only where G's vertical
//! lies in the tracker's frame, u = the mean of P_f · M_f⁻¹ · z_G over the frames seen (not G's
//! heading there, which a disturbance would bias). The batch ([`fuse_orientations`]) takes it
//! over the whole sweep; live ([`OrientationFusion`]) over the frames so far, so the first
//! frames lean on the tracker (frame 0's fused orientation is exactly the tracker's). Plain
//! values in and out; nothing allocated.

use nalgebra::{UnitQuaternion, Vector3};

/// How far the fused inclination goes from the tracker's towards the MT9-B's: the two weighted
/// alike. Measured on the paper's data sets at the small geometry (docs/drift-correction.md,
/// twenty-third change): the filtered 6-DOF fit's tilt is worse with the MT9-B's inclination
/// alone (1.0) than with the tracker's alone (0.0), and best of 0.5, 0.65 and 1.0 at 0.5.
const SENSOR_SHARE: f64 = 0.5;

/// The live fusion of one sweep: G's vertical in the tracker's frame over the frames so far.
#[derive(Clone, Debug, Default)]
pub struct OrientationFusion {
    /// Σ P_f · M_f⁻¹ · z_G.
    vertical_sum: Vector3<f64>,
}

impl OrientationFusion {
    /// Adds a frame's pair to the vertical's estimate: `tracker` (the rotation of
    /// `tracker_from_bscan`) and `sensor` (M_f = R_GS · R_SB, `global_from_bscan`).
    pub fn observe(&mut self, tracker: &UnitQuaternion<f64>, sensor: &UnitQuaternion<f64>) {
        self.vertical_sum += tracker * gravity_in_bscan(sensor);
    }

    /// The frame's fused orientation (in the tracker's frame) with the vertical as it stands;
    /// the tracker's own before any frame is observed.
    pub fn fused(
        &self,
        tracker: &UnitQuaternion<f64>,
        sensor: &UnitQuaternion<f64>,
    ) -> UnitQuaternion<f64> {
        let Some(vertical) = self.vertical_sum.try_normalize(1e-12) else {
            return *tracker;
        };
        // The vertical as the tracker has it in the B-scan's axes, turned onto the MT9-B's by
        // a rotation about a horizontal axis; the fused orientation reads it halfway.
        let by_tracker = tracker.inverse() * vertical;
        match UnitQuaternion::rotation_between(&by_tracker, &gravity_in_bscan(sensor)) {
            Some(turn) => tracker * turn.powf(SENSOR_SHARE).inverse(),
            None => *tracker,
        }
    }
}

/// G's vertical in the B-scan's axes as the MT9-B reads it: what its accelerometers measure.
fn gravity_in_bscan(sensor: &UnitQuaternion<f64>) -> Vector3<f64> {
    sensor.inverse() * Vector3::z()
}

/// Every frame's fused orientation over a finished sweep, the vertical from all its frames.
pub fn fuse_orientations(
    tracker: &[UnitQuaternion<f64>],
    sensor: &[UnitQuaternion<f64>],
) -> Vec<UnitQuaternion<f64>> {
    let mut fusion = OrientationFusion::default();
    for (p, m) in tracker.iter().zip(sensor) {
        fusion.observe(p, m);
    }
    tracker
        .iter()
        .zip(sensor)
        .map(|(p, m)| fusion.fused(p, m))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::orientation::{rotation, tilt_yaw_roll};

    /// A sweep's true orientations (tracker frame), the tracker's and the MT9-B's readings with
    /// independent errors (the MT9-B's `global_from_bscan`: the B-scan's depth axis down in G,
    /// as the cart holds it) and the MT9-B's readings with a 3° magnetic heading error over the
    /// sweep's middle.
    struct Sweep {
        truth: Vec<UnitQuaternion<f64>>,
        tracker: Vec<UnitQuaternion<f64>>,
        sensor: Vec<UnitQuaternion<f64>>,
        disturbed: Vec<UnitQuaternion<f64>>,
    }

    fn sweep() -> Sweep {
        let global_from_tracker = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.7)
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -std::f64::consts::FRAC_PI_2);
        let mut s = Sweep {
            truth: Vec::new(),
            tracker: Vec::new(),
            sensor: Vec::new(),
            disturbed: Vec::new(),
        };
        for f in 0..200 {
            let t = f as f64 / 199.0;
            let q = rotation((5.0 * t).to_radians(), (-3.0 * t).to_radians(), 0.2 * t);
            let e = 0.05f64.to_radians();
            let noise = |a: f64, b: f64, c: f64| {
                rotation(
                    e * (f as f64 * a).sin(),
                    e * (f as f64 * b).cos(),
                    e * (f as f64 * c).sin(),
                )
            };
            let m = global_from_tracker * q * noise(1.3, 0.7, 2.9);
            let heading = if (60..140).contains(&f) { 3f64 } else { 0.0 };
            s.truth.push(q);
            s.tracker.push(q * noise(2.3, 1.7, 3.1));
            s.sensor.push(m);
            s.disturbed.push(
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), heading.to_radians()) * m,
            );
        }
        s
    }

    /// Tilt, yaw and roll of each frame relative to frame 0, against the truth's (degrees).
    fn relative_errors(truth: &[UnitQuaternion<f64>], q: &[UnitQuaternion<f64>]) -> Vec<[f64; 3]> {
        q.iter()
            .zip(truth)
            .map(|(qf, t)| {
                let e =
                    tilt_yaw_roll(&((q[0].inverse() * qf).inverse() * (truth[0].inverse() * t)));
                e.map(f64::to_degrees)
            })
            .collect()
    }

    fn rms(errors: &[[f64; 3]], axis: usize) -> f64 {
        (errors.iter().map(|e| e[axis] * e[axis]).sum::<f64>() / errors.len() as f64).sqrt()
    }

    #[test]
    fn tilt_and_roll_are_averaged_and_the_heading_is_the_trackers() {
        let s = sweep();
        let fused = fuse_orientations(&s.tracker, &s.sensor);
        let (alone, both) = (
            relative_errors(&s.truth, &s.tracker),
            relative_errors(&s.truth, &fused),
        );
        for (axis, name) in [(0, "tilt"), (2, "roll")] {
            let (a, b) = (rms(&alone, axis), rms(&both, axis));
            eprintln!("{name}: tracker alone {a:.4}°, fused {b:.4}°");
            assert!(b < 0.8 * a, "{name}: {b}° fused against {a}° alone");
        }
        // Yaw (the depth axis is the vertical here): the tracker's.
        let (a, b) = (rms(&alone, 1), rms(&both, 1));
        assert!(
            (a - b).abs() < 0.1 * a,
            "yaw: {b}° fused against {a}° alone"
        );
        // A heading disturbance of the MT9-B changes nothing.
        let with_disturbance = fuse_orientations(&s.tracker, &s.disturbed);
        for (f, (a, b)) in fused.iter().zip(&with_disturbance).enumerate() {
            assert!(
                a.angle_to(b) < 1e-12,
                "frame {f}: {}°",
                a.angle_to(b).to_degrees()
            );
        }
    }

    #[test]
    fn the_live_fusion_starts_at_the_tracker_and_ends_at_the_batch() {
        let s = sweep();
        let batch = fuse_orientations(&s.tracker, &s.sensor);
        let mut live = OrientationFusion::default();
        assert_eq!(live.fused(&s.tracker[0], &s.sensor[0]), s.tracker[0]);
        let mut last = s.tracker[0];
        for (f, (p, m)) in s.tracker.iter().zip(&s.sensor).enumerate() {
            live.observe(p, m);
            last = live.fused(p, m);
            if f == 0 {
                assert!(last.angle_to(p) < 1e-12, "frame 0 is the tracker's");
            }
        }
        assert!(last.angle_to(batch.last().unwrap()) < 1e-12);
    }
}
