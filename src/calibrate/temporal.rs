//! Temporal calibration: the lag between two streams that saw the same periodic motion.
//!
//! The fixed signal (from the images: the floor's line height or angle) and the moving one (a
//! sensor's rotation or a tracker's position, projected on its principal axis of motion) are
//! detrended and normalised over their overlap; the moving signal is interpolated at the fixed
//! samples' times shifted by a candidate lag L. The lag with the highest correlation (either sign:
//! the projection's sign is arbitrary) is searched coarsely (10 ms), then at 1 ms, then refined
//! below a millisecond by the vertex of a parabola through the correlations at the best
//! millisecond and its neighbours. L is the time by which the moving stream lags the fixed one:
//! the fixed signal at t matches the moving signal at t + L. The correlation at L is the quality;
//! too little motion in either signal, or a best correlation below the threshold, is refused.

use nalgebra::{Matrix3, SymmetricEigen, UnitQuaternion, Vector3};
use serde::Serialize;

/// A scalar signal sampled at increasing times (seconds).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Signal {
    pub times_s: Vec<f64>,
    pub values: Vec<f64>,
}

impl Signal {
    /// Linear interpolation at `t`; `None` outside the samples.
    pub fn at(&self, t: f64) -> Option<f64> {
        let i = self.times_s.partition_point(|&x| x <= t);
        if i == 0 || i == self.times_s.len() {
            return (self.times_s.last() == Some(&t)).then(|| *self.values.last().expect("one"));
        }
        let (t0, t1) = (self.times_s[i - 1], self.times_s[i]);
        let w = (t - t0) / (t1 - t0);
        Some(self.values[i - 1] * (1.0 - w) + self.values[i] * w)
    }

    /// The value at `t` averaged over ± `half_window_s`: the local least-squares line through
    /// the samples there, tent-weighted, evaluated at `t` (blended into the linear
    /// interpolation as the window empties); `None` outside the samples.
    pub fn smoothed_at(&self, t: f64, half_window_s: f64) -> Option<f64> {
        let inner = self.at(t)?;
        let lo = self.times_s.partition_point(|&x| x < t - half_window_s);
        let hi = self.times_s.partition_point(|&x| x <= t + half_window_s);
        // Tent weights (zero at the window's edges): the value is continuous in `t`, so a
        // correlation over shifted times is a smooth function of the shift.
        let (ts, vs) = (&self.times_s[lo..hi], &self.values[lo..hi]);
        let w = |x: f64| (1.0 - (x - t).abs() / half_window_s).max(0.0);
        let sw: f64 = ts.iter().map(|&x| w(x)).sum();
        if sw <= 0.0 {
            return Some(inner);
        }
        let mt = ts.iter().map(|&x| w(x) * x).sum::<f64>() / sw;
        let mv = ts.iter().zip(vs).map(|(&x, &v)| w(x) * v).sum::<f64>() / sw;
        let (mut stv, mut stt) = (0.0, 0.0);
        for (&a, &b) in ts.iter().zip(vs) {
            stv += w(a) * (a - mt) * (b - mv);
            stt += w(a) * (a - mt) * (a - mt);
        }
        // A least-squares line weighted by tents: blended with the interpolation as the
        // window empties, so that it stays continuous.
        let fit = if stt > 0.0 {
            mv + stv / stt * (t - mt)
        } else {
            mv
        };
        let blend = (sw / 2.0).min(1.0);
        Some(blend * fit + (1.0 - blend) * inner)
    }

    /// The median interval between samples (seconds; 0 with fewer than two).
    pub fn median_interval(&self) -> f64 {
        median_interval(self.times_s.iter().copied()).unwrap_or(0.0)
    }

    /// The standard deviation of the values about their linear trend (0 for no values; never
    /// −0: an empty f64 sum is −0.0, which would print as "-0.0000").
    pub fn detrended_sd(&self) -> f64 {
        let d = detrend(&self.times_s, &self.values);
        (d.iter().map(|x| x * x).fold(0.0, |a, b| a + b) / d.len().max(1) as f64).sqrt()
    }

    /// Positions projected on their principal axis of motion.
    pub fn principal_axis_of_positions(times_s: &[f64], positions: &[Vector3<f64>]) -> Signal {
        Signal {
            times_s: times_s.to_vec(),
            values: project_principal(positions),
        }
    }

    /// Rotations projected on their principal axis: each orientation's rotation vector about
    /// the mean orientation, projected on the axis about which it turns most. Radians.
    pub fn principal_axis_of_rotations(times_s: &[f64], q: &[UnitQuaternion<f64>]) -> Signal {
        let mean = crate::orientation::mean_rotation(q).unwrap_or_else(UnitQuaternion::identity);
        let v: Vec<Vector3<f64>> = q
            .iter()
            .map(|q| (mean.inverse() * q).scaled_axis())
            .collect();
        Signal {
            times_s: times_s.to_vec(),
            values: project_principal(&v),
        }
    }
}

fn project_principal(v: &[Vector3<f64>]) -> Vec<f64> {
    let n = v.len().max(1) as f64;
    let mean = v.iter().sum::<Vector3<f64>>() / n;
    let mut c = Matrix3::zeros();
    for x in v {
        let d = x - mean;
        c += d * d.transpose();
    }
    let eig = SymmetricEigen::new(c);
    let axis = eig.eigenvectors.column(eig.eigenvalues.imax()).into_owned();
    v.iter().map(|x| (x - mean).dot(&axis)).collect()
}

/// The median interval between successive times; `None` with fewer than two.
pub fn median_interval(times: impl Iterator<Item = f64>) -> Option<f64> {
    let times: Vec<f64> = times.collect();
    let mut d: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
    if d.is_empty() {
        return None;
    }
    let mid = d.len() / 2;
    Some(*d.select_nth_unstable_by(mid, f64::total_cmp).1)
}

/// Values minus their least-squares line in time.
fn detrend(t: &[f64], v: &[f64]) -> Vec<f64> {
    let n = v.len() as f64;
    if v.len() < 2 {
        return vec![0.0; v.len()];
    }
    let mt = t.iter().sum::<f64>() / n;
    let mv = v.iter().sum::<f64>() / n;
    let (mut stv, mut stt) = (0.0, 0.0);
    for (t, v) in t.iter().zip(v) {
        stv += (t - mt) * (v - mv);
        stt += (t - mt) * (t - mt);
    }
    let slope = if stt > 0.0 { stv / stt } else { 0.0 };
    t.iter()
        .zip(v)
        .map(|(t, v)| v - mv - slope * (t - mt))
        .collect()
}

/// Search settings and acceptance thresholds.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TemporalConfig {
    /// Lags searched: ± this, clamped below a quarter of the motion's period: a sinusoid
    /// shifted by half a period matches with the opposite sign, so only |L| < P/4 is
    /// unambiguous when both signs are tried.
    pub max_lag_s: f64,
    pub coarse_step_s: f64,
    /// Least correlation accepted.
    pub min_quality: f64,
    /// Least motion (detrended standard deviation) in the fixed and the moving signal, in their
    /// units.
    pub min_fixed_sd: f64,
    pub min_moving_sd: f64,
    /// What each signal is, with its unit (for messages): "line height, mm".
    pub fixed_label: &'static str,
    pub moving_label: &'static str,
}

impl TemporalConfig {
    /// Line height (mm) against a rotation (radians): 0.1 mm and 0.2°.
    pub fn height_against_rotation() -> TemporalConfig {
        TemporalConfig {
            max_lag_s: 0.3,
            coarse_step_s: 0.01,
            min_quality: 0.8,
            min_fixed_sd: 0.1,
            min_moving_sd: 0.2f64.to_radians(),
            fixed_label: "line height, mm",
            moving_label: "rotation about its principal axis, rad",
        }
    }

    /// Line height (mm) against a position (mm): 0.1 mm each.
    pub fn height_against_position() -> TemporalConfig {
        TemporalConfig {
            min_moving_sd: 0.1,
            moving_label: "position along its principal axis, mm",
            ..TemporalConfig::height_against_rotation()
        }
    }
}

/// The measured lag.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TemporalCalibration {
    /// How long the moving stream lags the fixed one (negative: it leads).
    pub lag_s: f64,
    /// Correlation of the normalised signals at the lag (1 is a perfect match).
    pub quality: f64,
    /// −1 when the moving signal matched with its sign flipped.
    pub sign: i8,
    /// Fixed samples that overlapped the moving signal at the lag.
    pub samples: usize,
    /// The motion in each signal (detrended standard deviation, their units).
    pub fixed_sd: f64,
    pub moving_sd: f64,
    /// The lags searched (after clamping to the motion's period).
    pub searched_s: f64,
    /// When the fixed signal is a video's line: how many frames made it.
    pub image_frames: Option<super::ImageSignalFrames>,
}

#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum TemporalError {
    #[error("the {stream} signal has {samples} samples; at least {needed} are needed (for images: frames where a line was found)")]
    TooFewSamples {
        stream: &'static str,
        samples: usize,
        needed: usize,
    },
    #[error("too little motion in the {stream} signal ({label}): detrended sd {sd:.4} over {samples} samples, at least {needed} needed")]
    TooLittleMotion {
        stream: &'static str,
        label: &'static str,
        sd: f64,
        samples: usize,
        needed: f64,
    },
    #[error("the signals overlap in only {0} samples at some lag; at least 20 are needed")]
    TooShort(usize),
    #[error("the signals do not match: best correlation {quality:.3} at {lag_ms:.1} ms, {needed} needed")]
    NoMatch {
        quality: f64,
        lag_ms: f64,
        needed: f64,
    },
}

/// Correlation of the fixed signal with the moving one shifted by `lag`, over the fixed times in
/// `window` (the same span at every lag, so the correlation is a smooth function of it). The
/// signals are compared on a common grid, the times of the sparser one: each of its samples is a
/// measurement, the denser one interpolated between samples much closer together (a video at 8
/// frames/s against a tracker at 60 Hz: interpolating the video would compare the tracker with
/// straight lines between frames); the denser is averaged over the sparser's interval about each
/// time ([`Signal::smoothed_at`]), so that its noise averages as it did before resampling.
fn correlation(fixed: &Signal, moving: &Signal, lag: f64, window: (f64, f64)) -> (f64, usize) {
    let (mut t, mut f, mut m) = (Vec::new(), Vec::new(), Vec::new());
    let inside = |tf: f64| (window.0..=window.1).contains(&tf);
    if moving.times_s.len() < fixed.times_s.len() {
        let h = 0.5 * moving.median_interval();
        for (&tm, &mi) in moving.times_s.iter().zip(&moving.values) {
            let tf = tm - lag;
            if let (true, Some(fi)) = (inside(tf), fixed.smoothed_at(tf, h)) {
                t.push(tf);
                f.push(fi);
                m.push(mi);
            }
        }
    } else {
        let h = 0.5 * fixed.median_interval();
        for (&tf, &fi) in fixed.times_s.iter().zip(&fixed.values) {
            if let (true, Some(mi)) = (inside(tf), moving.smoothed_at(tf + lag, h)) {
                t.push(tf);
                f.push(fi);
                m.push(mi);
            }
        }
    }
    if t.len() < 3 {
        return (0.0, t.len());
    }
    let (f, m) = (detrend(&t, &f), detrend(&t, &m));
    let (sf, sm) = (
        f.iter().map(|x| x * x).sum::<f64>().sqrt(),
        m.iter().map(|x| x * x).sum::<f64>().sqrt(),
    );
    if sf == 0.0 || sm == 0.0 {
        return (0.0, t.len());
    }
    (
        f.iter().zip(&m).map(|(a, b)| a * b).sum::<f64>() / (sf * sm),
        t.len(),
    )
}

/// The dominant period of a signal, from its detrended crossings of ± half its standard
/// deviation (the hysteresis keeps noise from adding crossings).
fn period(s: &Signal) -> Option<f64> {
    let d = detrend(&s.times_s, &s.values);
    let h = 0.5 * (d.iter().map(|x| x * x).sum::<f64>() / d.len().max(1) as f64).sqrt();
    let mut state = 0i8;
    let (mut crossings, mut first, mut last) = (0usize, 0.0, 0.0);
    for (&t, &x) in s.times_s.iter().zip(&d) {
        let now = if x > h {
            1
        } else if x < -h {
            -1
        } else {
            state
        };
        if state != 0 && now != state {
            if crossings == 0 {
                first = t;
            }
            last = t;
            crossings += 1;
        }
        state = now;
    }
    (crossings >= 3).then(|| 2.0 * (last - first) / (crossings - 1) as f64)
}

/// Milliseconds either side of the best one the correlation peak's parabola is fitted over.
const PEAK_FIT_MS: i32 = 5;

/// The vertex of the least-squares parabola y = a + b·x + c·x² through the points; `None` when
/// it opens upwards or the points do not determine it.
fn parabola_vertex(x: &[f64], y: &[f64]) -> Option<f64> {
    let mut m = nalgebra::Matrix3::zeros();
    let mut r = nalgebra::Vector3::zeros();
    for (&x, &y) in x.iter().zip(y) {
        let p = nalgebra::Vector3::new(1.0, x, x * x);
        m += p * p.transpose();
        r += p * y;
    }
    let c = m.lu().solve(&r)?;
    (c[2] < 0.0).then(|| -c[1] / (2.0 * c[2]))
}

/// Samples each signal needs before its motion is even looked at (as many as the overlap needs).
const MIN_SAMPLES: usize = 20;

/// Measures the lag of `moving` behind `fixed`.
pub fn measure_lag(
    fixed: &Signal,
    moving: &Signal,
    config: &TemporalConfig,
) -> Result<TemporalCalibration, TemporalError> {
    for (stream, signal) in [("fixed", fixed), ("moving", moving)] {
        if signal.values.len() < MIN_SAMPLES {
            return Err(TemporalError::TooFewSamples {
                stream,
                samples: signal.values.len(),
                needed: MIN_SAMPLES,
            });
        }
    }
    let (fixed_sd, moving_sd) = (fixed.detrended_sd(), moving.detrended_sd());
    if fixed_sd.is_nan() || fixed_sd < config.min_fixed_sd {
        return Err(TemporalError::TooLittleMotion {
            stream: "fixed",
            label: config.fixed_label,
            sd: fixed_sd,
            samples: fixed.values.len(),
            needed: config.min_fixed_sd,
        });
    }
    if moving_sd.is_nan() || moving_sd < config.min_moving_sd {
        return Err(TemporalError::TooLittleMotion {
            stream: "moving",
            label: config.moving_label,
            sd: moving_sd,
            samples: moving.values.len(),
            needed: config.min_moving_sd,
        });
    }
    let mut max_lag = config.max_lag_s;
    if let Some(p) = period(fixed) {
        max_lag = max_lag.min(0.24 * p);
    }
    // The span of fixed times that overlaps the moving signal at every lag searched.
    let (Some(&m0), Some(&m1)) = (moving.times_s.first(), moving.times_s.last()) else {
        return Err(TemporalError::TooShort(0));
    };
    let (Some(&f0), Some(&f1)) = (fixed.times_s.first(), fixed.times_s.last()) else {
        return Err(TemporalError::TooShort(0));
    };
    let margin = max_lag + config.coarse_step_s + 2e-3;
    let window = ((m0 + margin).max(f0), (m1 - margin).min(f1));
    let score = |lag: f64| correlation(fixed, moving, lag, window);
    // Coarse, both signs.
    let steps = (max_lag / config.coarse_step_s).ceil() as i64;
    let mut best = (f64::NEG_INFINITY, 0.0, 1i8, 0usize);
    let mut fewest = usize::MAX;
    for k in -steps..=steps {
        let lag = k as f64 * config.coarse_step_s;
        let (r, n) = score(lag);
        fewest = fewest.min(n);
        for sign in [1i8, -1] {
            let v = r * sign as f64;
            if n >= 20 && v > best.0 {
                best = (v, lag, sign, n);
            }
        }
    }
    if best.3 < 20 {
        return Err(TemporalError::TooShort(fewest));
    }
    let sign = best.2 as f64;
    // Fine: 1 ms steps around the coarse best.
    let coarse = best.1;
    let ms = (config.coarse_step_s / 1e-3).ceil() as i64;
    let mut fine = (f64::NEG_INFINITY, coarse, 0usize);
    for k in -ms..=ms {
        let lag = coarse + k as f64 * 1e-3;
        if lag.abs() > max_lag {
            continue;
        }
        let (r, n) = score(lag);
        if n >= 20 && r * sign > fine.0 {
            fine = (r * sign, lag, n);
        }
    }
    // Sub-millisecond: the vertex of the least-squares parabola through the correlations at
    // the best millisecond ± 5 ms (over a few milliseconds a correlation peak of a motion of a
    // second's period changes by parts in 10⁵: three points would fit its ripple).
    let ks: Vec<f64> = (-PEAK_FIT_MS..=PEAK_FIT_MS)
        .map(f64::from)
        .filter(|k| (fine.1 + k * 1e-3).abs() <= max_lag + 1e-12)
        .collect();
    let rs: Vec<f64> = ks
        .iter()
        .map(|k| score(fine.1 + k * 1e-3).0 * sign)
        .collect();
    let offset = parabola_vertex(&ks, &rs)
        .filter(|o| o.abs() <= PEAK_FIT_MS as f64)
        .unwrap_or(0.0);
    let lag = fine.1 + offset * 1e-3;
    let (quality, samples) = score(lag);
    let quality = quality * sign;
    if quality < config.min_quality {
        return Err(TemporalError::NoMatch {
            quality,
            lag_ms: lag * 1e3,
            needed: config.min_quality,
        });
    }
    Ok(TemporalCalibration {
        lag_s: lag,
        quality,
        sign: best.2,
        samples,
        fixed_sd,
        moving_sd,
        searched_s: max_lag,
        image_frames: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    fn sampled(rate: f64, duration: f64, f: impl Fn(f64) -> f64, noise: f64, seed: u64) -> Signal {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let n = Normal::new(0.0, noise.max(1e-300)).unwrap();
        let times_s: Vec<f64> = (0..(rate * duration) as usize)
            .map(|k| 0.013 + k as f64 / rate)
            .collect();
        let values = times_s.iter().map(|&t| f(t) + n.sample(&mut rng)).collect();
        Signal { times_s, values }
    }

    #[test]
    fn finds_the_lag_to_a_fraction_of_a_millisecond_with_either_sign() {
        let motion = |t: f64| (std::f64::consts::TAU * 1.0 * t).sin();
        for (true_lag, sign) in [(0.0123, 1.0), (-0.0417, -1.0), (0.1994, 1.0)] {
            // Images at 30 frames/s (height in mm, noise 0.03 mm), sensor at 100 Hz seeing the
            // motion late by the lag.
            let fixed = sampled(30.0, 4.0, |t| 2.0 * motion(t) + 15.0, 0.03, 1);
            let moving = sampled(
                100.0,
                4.5,
                |t| sign * 0.05 * motion(t - true_lag) + 0.01 * t,
                0.001,
                2,
            );
            let c =
                measure_lag(&fixed, &moving, &TemporalConfig::height_against_rotation()).unwrap();
            assert!((c.lag_s - true_lag).abs() < 1e-3, "{true_lag}: {c:?}");
            assert_eq!(c.sign as f64, sign);
            assert!(c.quality > 0.98, "{c:?}");
        }
    }

    #[test]
    fn refuses_too_little_motion_and_signals_that_do_not_match() {
        let motion = |t: f64| (std::f64::consts::TAU * t).sin();
        let fixed = sampled(30.0, 4.0, |t| 2.0 * motion(t), 0.03, 3);
        let still = sampled(100.0, 4.0, |_| 0.3, 0.0001, 4);
        assert!(matches!(
            measure_lag(&fixed, &still, &TemporalConfig::height_against_rotation()),
            Err(TemporalError::TooLittleMotion {
                stream: "moving",
                ..
            })
        ));
        let flat = sampled(30.0, 4.0, |_| 15.0, 0.01, 5);
        let moving = sampled(100.0, 4.0, |t| 0.05 * motion(t), 0.0, 6);
        assert!(matches!(
            measure_lag(&flat, &moving, &TemporalConfig::height_against_rotation()),
            Err(TemporalError::TooLittleMotion {
                stream: "fixed",
                ..
            })
        ));
        // Images in which no line was found: said as such, not as "-0.0000" of motion.
        let empty = Signal {
            times_s: Vec::new(),
            values: Vec::new(),
        };
        assert_eq!(empty.detrended_sd().to_string(), "0");
        let e = measure_lag(&empty, &moving, &TemporalConfig::height_against_rotation())
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("the fixed signal has 0 samples; at least 20 are needed"),
            "{e}"
        );
        // A different motion (a third of the frequency, noise): no match.
        let other = sampled(100.0, 4.0, |t| 0.05 * (2.1 * t).sin().powi(3), 0.02, 7);
        let e =
            measure_lag(&fixed, &other, &TemporalConfig::height_against_rotation()).unwrap_err();
        assert!(matches!(e, TemporalError::NoMatch { .. }), "{e}");
    }

    #[test]
    fn principal_axes_project_the_motion() {
        let times: Vec<f64> = (0..200).map(|k| k as f64 * 0.01).collect();
        let axis = Vector3::new(1.0, 2.0, -0.5).normalize();
        let p: Vec<Vector3<f64>> = times
            .iter()
            .map(|&t| Vector3::new(10.0, 5.0, 3.0) + axis * (3.0 * t).sin())
            .collect();
        let s = Signal::principal_axis_of_positions(&times, &p);
        for (t, v) in times.iter().zip(&s.values) {
            assert!((v.abs() - (3.0 * t).sin().abs()).abs() < 0.02, "{t} {v}");
        }
        let q: Vec<UnitQuaternion<f64>> = times
            .iter()
            .map(|&t| UnitQuaternion::from_scaled_axis(axis * 0.1 * (3.0 * t).sin()))
            .collect();
        let s = Signal::principal_axis_of_rotations(&times, &q);
        assert!((s.detrended_sd() - 0.1 * (3.0 * 0.0f64).cos() / 2f64.sqrt()).abs() < 0.03);
    }
}
