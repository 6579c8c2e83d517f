//! What the emulated sensor measures: a scripted true orientation and the sensor's errors.
//!
//! The true orientation q_GS(t) comes from an [`OrientationScript`]; the built-in [`ProbeWobble`]
//! tilts, yaws and rolls a probe slowly, as a sonographer's hand does. [`SensorErrors`] turn it into
//! what an MT9-B reports: white orientation noise (about 0.3° per axis), a heading bias that drifts
//! as a random walk, and a magnetic disturbance — a heading error that rises and falls while a
//! ferromagnetic object is near — all in the global frame, deterministic from a seed.

use nalgebra::{UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

/// The true orientation of the sensor over time (seconds since the emulator started).
pub trait OrientationScript: Send {
    fn orientation(&self, t: f64) -> UnitQuaternion<f64>;
}

/// Slow sinusoidal tilt, yaw and roll about a base orientation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProbeWobble {
    /// Amplitudes in degrees: rotation about x, y and z of the global frame.
    pub amplitude_deg: [f64; 3],
    /// Frequencies in Hz.
    pub frequency_hz: [f64; 3],
}

impl Default for ProbeWobble {
    fn default() -> Self {
        ProbeWobble {
            amplitude_deg: [12.0, 6.0, 20.0],
            frequency_hz: [0.21, 0.13, 0.05],
        }
    }
}

impl OrientationScript for ProbeWobble {
    fn orientation(&self, t: f64) -> UnitQuaternion<f64> {
        let angle = |i: usize| {
            self.amplitude_deg[i].to_radians()
                * (std::f64::consts::TAU * self.frequency_hz[i] * t).sin()
        };
        UnitQuaternion::from_euler_angles(angle(0), angle(1), angle(2))
    }
}

impl<F: Fn(f64) -> UnitQuaternion<f64> + Send> OrientationScript for F {
    fn orientation(&self, t: f64) -> UnitQuaternion<f64> {
        self(t)
    }
}

/// The sensor's error model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorErrors {
    /// White orientation noise, standard deviation per axis, degrees.
    pub noise_deg: f64,
    /// Heading bias random walk, degrees per √s.
    pub heading_walk_deg_per_sqrt_s: f64,
    /// Magnetic disturbance: peak heading error (degrees), centre time and half-width (s).
    pub magnetic_peak_deg: f64,
    pub magnetic_at_s: f64,
    pub magnetic_width_s: f64,
    pub seed: u64,
}

impl Default for SensorErrors {
    fn default() -> Self {
        SensorErrors {
            noise_deg: 0.3,
            heading_walk_deg_per_sqrt_s: 0.02,
            magnetic_peak_deg: 0.0,
            magnetic_at_s: 0.0,
            magnetic_width_s: 1.0,
            seed: 1,
        }
    }
}

impl SensorErrors {
    /// No error at all: the sensor reports the truth.
    pub fn none() -> SensorErrors {
        SensorErrors {
            noise_deg: 0.0,
            heading_walk_deg_per_sqrt_s: 0.0,
            ..SensorErrors::default()
        }
    }
}

/// Applies [`SensorErrors`] sample by sample.
pub struct ErrorState {
    errors: SensorErrors,
    rng: rand_pcg::Pcg64,
    unit: Normal<f64>,
    heading_bias: f64,
    last_t: Option<f64>,
}

impl ErrorState {
    pub fn new(errors: SensorErrors) -> ErrorState {
        ErrorState {
            rng: rand_pcg::Pcg64::seed_from_u64(errors.seed),
            unit: Normal::new(0.0, 1.0).expect("unit normal"),
            errors,
            heading_bias: 0.0,
            last_t: None,
        }
    }

    /// The measured orientation at time `t` given the truth.
    pub fn measure(&mut self, t: f64, truth: UnitQuaternion<f64>) -> UnitQuaternion<f64> {
        let e = &self.errors;
        let dt = self.last_t.map_or(0.0, |last| (t - last).max(0.0));
        self.last_t = Some(t);
        self.heading_bias += e.heading_walk_deg_per_sqrt_s.to_radians()
            * dt.sqrt()
            * self.unit.sample(&mut self.rng);
        let u = (t - e.magnetic_at_s) / e.magnetic_width_s.max(1e-9);
        let magnetic = e.magnetic_peak_deg.to_radians() * (-0.5 * u * u).exp();
        let heading =
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.heading_bias + magnetic);
        let sigma = e.noise_deg.to_radians();
        let noise = UnitQuaternion::from_scaled_axis(Vector3::new(
            sigma * self.unit.sample(&mut self.rng),
            sigma * self.unit.sample(&mut self.rng),
            sigma * self.unit.sample(&mut self.rng),
        ));
        noise * heading * truth
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_has_the_configured_spread_and_magnetic_bump_its_peak() {
        let mut state = ErrorState::new(SensorErrors {
            heading_walk_deg_per_sqrt_s: 0.0,
            ..SensorErrors::default()
        });
        let n = 4000;
        let mut sum_sq = 0.0;
        for k in 0..n {
            let q = state.measure(k as f64 * 0.01, UnitQuaternion::identity());
            sum_sq += q.scaled_axis().norm_squared();
        }
        // Three axes of 0.3°: RMS angle 0.3·√3 degrees.
        let rms = (sum_sq / n as f64).sqrt().to_degrees();
        assert!((rms - 0.3 * 3f64.sqrt()).abs() < 0.03, "{rms}");

        let mut bump = ErrorState::new(SensorErrors {
            magnetic_peak_deg: 5.0,
            magnetic_at_s: 2.0,
            ..SensorErrors::none()
        });
        let at_peak = bump.measure(2.0, UnitQuaternion::identity());
        assert!((at_peak.angle().to_degrees() - 5.0).abs() < 1e-9);
        let far = bump.measure(20.0, UnitQuaternion::identity());
        assert!(far.angle() < 1e-9);
    }
}
