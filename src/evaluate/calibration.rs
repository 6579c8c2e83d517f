//! The accuracy evaluations of the reference paper: calibration precision (Table 1: the spread
//! of repeated calibrations about their mean) and orientation accuracy (Table 2: the error in
//! the rotation between every pair of a known set of orientations, about the pair's average
//! axes, with each calibration), and the held orientations of a mechanism session.

use crate::calibrate::streams::{seconds, OrientationTrack};
use crate::calibrate::CalibrateError;
use crate::orientation::{about_average_axes, mean_rotation, tilt_yaw_roll};
use crate::session_dir::SessionDir;
use nalgebra::UnitQuaternion;
use serde::Serialize;

/// Mean and standard deviation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Spread {
    pub mean: f64,
    pub sd: f64,
}

impl Spread {
    fn of(values: impl Iterator<Item = f64>) -> Spread {
        let (mut n, mut s, mut ss) = (0.0, 0.0, 0.0);
        for v in values {
            n += 1.0;
            s += v;
            ss += v * v;
        }
        let mean = s / n;
        let var = if n > 1.0 {
            (ss - n * mean * mean) / (n - 1.0)
        } else {
            0.0
        };
        Spread {
            mean,
            sd: var.max(0.0).sqrt(),
        }
    }
}

/// Table 1: repeated calibrations of R_SB.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PrecisionReport {
    pub calibrations: usize,
    /// The mean calibration as (tilt, yaw, roll), degrees.
    pub mean_tilt_yaw_roll_deg: [f64; 3],
    /// Standard deviation of the calibrations about their mean, about the B-scan axes (tilt,
    /// yaw, roll), degrees.
    pub sd_tilt_yaw_roll_deg: [f64; 3],
    /// When the truth is known: the mean calibration's error about each axis, and its angle.
    pub mean_error_tilt_yaw_roll_deg: Option<[f64; 3]>,
    pub mean_error_deg: Option<f64>,
    /// Each calibration's deviation from the mean (tilt, yaw, roll), degrees.
    pub deviations_deg: Vec<[f64; 3]>,
}

/// The spread of calibrations `r_sb` about their mean (R_i = R̄ · Δ_i, Δ_i about B-scan axes).
pub fn calibration_precision(
    r_sb: &[UnitQuaternion<f64>],
    truth: Option<UnitQuaternion<f64>>,
) -> Option<PrecisionReport> {
    let mean = mean_rotation(r_sb)?;
    let deviations: Vec<[f64; 3]> = r_sb
        .iter()
        .map(|r| {
            let v = (mean.inverse() * r).scaled_axis();
            [v.x, v.y, v.z].map(f64::to_degrees)
        })
        .collect();
    let sd = std::array::from_fn(|k| Spread::of(deviations.iter().map(|d| d[k])).sd);
    let error = truth.map(|t| (t.inverse() * mean).scaled_axis());
    Some(PrecisionReport {
        calibrations: r_sb.len(),
        mean_tilt_yaw_roll_deg: tilt_yaw_roll(&mean).map(f64::to_degrees),
        sd_tilt_yaw_roll_deg: sd,
        mean_error_tilt_yaw_roll_deg: error.map(|v| [v.x, v.y, v.z].map(f64::to_degrees)),
        mean_error_deg: error.map(|v| v.norm().to_degrees()),
        deviations_deg: deviations,
    })
}

impl PrecisionReport {
    /// The paper's Table 1 form.
    pub fn table(&self) -> String {
        let [t, y, r] = self.sd_tilt_yaw_roll_deg;
        let mut s = format!(
            "Calibration precision ({} calibrations): standard deviation about the mean \
             calibration, degrees\n\n{:<28}{:>8}{:>8}{:>8}\n{:<28}{r:>8.3}{y:>8.3}{t:>8.3}\n",
            self.calibrations, "", "Roll", "Yaw", "Tilt", "Standard deviation"
        );
        let [mt, my, mr] = self.mean_tilt_yaw_roll_deg;
        s += &format!("{:<28}{mr:>8.3}{my:>8.3}{mt:>8.3}\n", "Mean calibration");
        if let (Some([et, ey, er]), Some(a)) =
            (self.mean_error_tilt_yaw_roll_deg, self.mean_error_deg)
        {
            s += &format!(
                "{:<28}{er:>8.3}{ey:>8.3}{et:>8.3}   ({a:.3}° in all)\n",
                "Mean error (vs truth)"
            );
        }
        s
    }
}

/// Table 2: errors of the rotations between pairs of known orientations.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct AccuracyReport {
    pub orientations: usize,
    pub calibrations: usize,
    pub pairs: usize,
    /// Error (measured − true) about the pair's average axes: tilt, yaw, roll, degrees.
    pub tilt_deg: Spread,
    pub yaw_deg: Spread,
    pub roll_deg: Spread,
}

/// One held orientation: the true `world_from_bscan` rotation (any fixed world frame) and the
/// sensor's q_GS averaged over the hold.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HeldOrientation {
    pub truth: UnitQuaternion<f64>,
    pub q_gs: UnitQuaternion<f64>,
}

/// Every pair of `held` with every calibration: the measured B-scan orientations are
/// M = q_GS · R_SB; the rotation between the two frames of a pair, measured and true, is taken
/// about the pair's average axes and the difference is the error.
pub fn orientation_accuracy(
    held: &[HeldOrientation],
    r_sb: &[UnitQuaternion<f64>],
) -> AccuracyReport {
    let mut errors: Vec<[f64; 3]> = Vec::new();
    for c in r_sb {
        let measured: Vec<UnitQuaternion<f64>> = held.iter().map(|h| h.q_gs * c).collect();
        for i in 0..held.len() {
            for j in i + 1..held.len() {
                let m = about_average_axes(&measured[i], &measured[j]);
                let t = about_average_axes(&held[i].truth, &held[j].truth);
                errors.push(std::array::from_fn(|k| (m[k] - t[k]).to_degrees()));
            }
        }
    }
    let axis = |k: usize| Spread::of(errors.iter().map(|e| e[k]));
    AccuracyReport {
        orientations: held.len(),
        calibrations: r_sb.len(),
        pairs: errors.len(),
        tilt_deg: axis(0),
        yaw_deg: axis(1),
        roll_deg: axis(2),
    }
}

impl AccuracyReport {
    /// The paper's Table 2 form.
    pub fn table(&self) -> String {
        let cell = |s: &Spread| format!("{:+.4} ± {:.4}", s.mean, s.sd);
        format!(
            "Orientation accuracy: {} orientations, {} calibrations, {} frame pairs; error \
             (mean ± sd) about the pair's average axes, degrees\n\n{:<20}{:>20}{:>20}{:>20}\n\
             {:<20}{:>20}{:>20}{:>20}\n",
            self.orientations,
            self.calibrations,
            self.pairs,
            "",
            "Roll",
            "Yaw",
            "Tilt",
            "Frame pairs",
            cell(&self.roll_deg),
            cell(&self.yaw_deg),
            cell(&self.tilt_deg),
        )
    }
}

/// The held orientations of a mechanism session: consecutive frames with the same true
/// orientation form a hold; the sensor's q_GS is averaged over the middle of it (a fifth of the
/// hold, at most 0.1 s, is left at each end for the settling and the smoothing), with
/// `sensor_offset_s` added to the sensor's timestamps.
pub fn held_orientations(
    dir: &SessionDir,
    sensor: &OrientationTrack,
    sensor_offset_s: f64,
) -> Result<Vec<HeldOrientation>, CalibrateError> {
    let truth = dir
        .read_truth_frames()
        .map_err(|e| CalibrateError::Session(e.to_string()))?;
    let interval = truth
        .windows(2)
        .map(|w| seconds(w[1].acquired_ns) - seconds(w[0].acquired_ns))
        .fold(f64::INFINITY, f64::min);
    let mut held = Vec::new();
    let mut start = 0;
    while start < truth.len() {
        let mut end = start + 1;
        while end < truth.len()
            && truth[end]
                .pose
                .rotation
                .angle_to(&truth[start].pose.rotation)
                < 1e-9
        {
            end += 1;
        }
        let t0 = seconds(truth[start].acquired_ns);
        let t1 = seconds(truth[end - 1].acquired_ns) + interval;
        let margin = (0.2 * (t1 - t0)).min(0.1);
        let samples: Vec<_> = sensor
            .times_s
            .iter()
            .zip(&sensor.q)
            .filter(|(t, _)| (t0 + margin..=t1 - margin).contains(&(**t + sensor_offset_s)))
            .map(|(_, q)| *q)
            .collect();
        if let Some(q_gs) = mean_rotation(&samples) {
            held.push(HeldOrientation {
                truth: truth[start].pose.rotation,
                q_gs,
            });
        }
        start = end;
    }
    if held.len() < 2 {
        return Err(CalibrateError::Session(format!(
            "{}: {} held orientations with sensor readings, at least 2 needed",
            dir.root().display(),
            held.len()
        )));
    }
    Ok(held)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::orientation::rotation;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    #[test]
    fn precision_is_the_spread_about_the_mean() {
        let truth = rotation(0.05, -0.14, 3.05);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let n = |sd: f64| Normal::new(0.0, f64::to_radians(sd)).unwrap();
        let (nt, ny, nr) = (n(0.5), n(1.0), n(0.08));
        let cals: Vec<_> = (0..4000)
            .map(|_| {
                truth
                    * rotation(
                        nt.sample(&mut rng),
                        ny.sample(&mut rng),
                        nr.sample(&mut rng),
                    )
            })
            .collect();
        let p = calibration_precision(&cals, Some(truth)).unwrap();
        let [t, y, r] = p.sd_tilt_yaw_roll_deg;
        assert!(
            (t - 0.5).abs() < 0.05 && (y - 1.0).abs() < 0.1 && (r - 0.08).abs() < 0.01,
            "{p:?}"
        );
        assert!(p.mean_error_deg.unwrap() < 0.1);
        assert!(p.table().contains("Standard deviation"));
    }

    #[test]
    fn accuracy_is_exact_for_exact_readings_and_sees_a_wrong_calibration() {
        let r_sb = rotation(0.05, -0.14, 3.05);
        let o = rotation(-std::f64::consts::FRAC_PI_2, 0.0, 0.0);
        let mut held = Vec::new();
        for t in [-16.4f64, -8.0, 0.0, 2.2] {
            for y in [-5.5f64, 0.0, 5.5] {
                let truth = rotation(t.to_radians(), y.to_radians(), 0.0);
                held.push(HeldOrientation {
                    truth,
                    q_gs: o * truth * r_sb.inverse(),
                });
            }
        }
        let a = orientation_accuracy(&held, &[r_sb]);
        assert_eq!(a.pairs, 66);
        for s in [a.tilt_deg, a.yaw_deg, a.roll_deg] {
            assert!(s.mean.abs() < 1e-9 && s.sd < 1e-9, "{a:?}");
        }
        // A calibration 2° wrong in roll mixes tilt into yaw and shows as errors.
        let wrong = r_sb * rotation(0.0, 0.0, 2f64.to_radians());
        let a = orientation_accuracy(&held, &[wrong]);
        assert!(a.yaw_deg.sd > 0.05 || a.tilt_deg.sd > 0.05, "{a:?}");
        assert!(a.table().contains("Frame pairs"));
    }
}
