//! Scenario files (TOML): phantom, trajectory, sensors, noise and seed of a simulated session.

use super::beam::ProbeModel;
use super::phantom::PhantomSpec;
use super::trajectory::{rotation, TrajectorySpec};
use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The emulated MT9-B of a session.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorSpec {
    pub enabled: bool,
    /// R_SB as tilt, yaw, roll (degrees): B-scan → sensor.
    pub calibration_deg: [f64; 3],
    /// The reconstruction (phantom) frame in G, as tilt, yaw, roll (degrees). The default turns
    /// the phantom's y (depth) to −z in G, so the probe points down.
    pub global_from_phantom_deg: [f64; 3],
    pub rate_hz: f64,
    /// White orientation noise per axis and sample, degrees (the emulator's `SensorErrors`).
    pub noise_deg: f64,
    /// The orientation-dependent error's RMS over all orientations, degrees: [tilt, heading]
    /// (the emulator's `SensorErrors`); off by default, Xsens' static accuracy is [0.5, 1.0].
    pub static_accuracy_deg: [f64; 2],
    pub heading_walk_deg_per_sqrt_s: f64,
    pub magnetic_peak_deg: f64,
    pub magnetic_at_s: f64,
    /// The disturbance's time scale: the heading error is a Gaussian bump of this standard
    /// deviation (s) about `magnetic_at_s`.
    pub magnetic_width_s: f64,
    /// The sensor reports the orientation of this long ago (its lag behind the frames), ms.
    pub latency_ms: f64,
    pub clock_drift_ppm: f64,
    /// Which MT9-B: the seed of its orientation-dependent error, the same in every session with
    /// it whatever the session's seed (the paper used one device throughout).
    pub device_seed: u64,
}

impl Default for SensorSpec {
    fn default() -> Self {
        SensorSpec {
            enabled: true,
            calibration_deg: [3.0, -8.0, 175.0],
            global_from_phantom_deg: [-90.0, 0.0, 0.0],
            rate_hz: 100.0,
            noise_deg: 0.05,
            static_accuracy_deg: [0.0, 0.0],
            heading_walk_deg_per_sqrt_s: 0.02,
            magnetic_peak_deg: 0.0,
            magnetic_at_s: 0.0,
            magnetic_width_s: 1.0,
            latency_ms: 12.0,
            clock_drift_ppm: 300.0,
            device_seed: 1,
        }
    }
}

impl SensorSpec {
    /// The emulated device's error model for this sensor (noise drawn from `seed`, the
    /// orientation-dependent error from `device_seed`).
    pub fn errors(&self, seed: u64) -> freehand_xbus::emulator::SensorErrors {
        freehand_xbus::emulator::SensorErrors {
            noise_deg: self.noise_deg,
            static_accuracy_deg: self.static_accuracy_deg,
            heading_walk_deg_per_sqrt_s: self.heading_walk_deg_per_sqrt_s,
            magnetic_peak_deg: self.magnetic_peak_deg,
            magnetic_at_s: self.magnetic_at_s,
            magnetic_width_s: self.magnetic_width_s,
            seed,
            device_seed: self.device_seed,
        }
    }

    pub fn r_sb(&self) -> UnitQuaternion<f64> {
        let [t, y, r] = self.calibration_deg.map(f64::to_radians);
        rotation(t, y, r)
    }

    pub fn global_from_phantom(&self) -> UnitQuaternion<f64> {
        let [t, y, r] = self.global_from_phantom_deg.map(f64::to_radians);
        rotation(t, y, r)
    }
}

/// The 6-DOF optical tracker of a session. Its error (`super::tracker_error`): a volumetric part
/// fixed for the session and smooth over space, and a jitter drawn anew each sample.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackerSpec {
    pub enabled: bool,
    pub rate_hz: f64,
    /// Volumetric accuracy: the RMS (3D) position error over the measurement volume (mm).
    pub position_rms_mm: f64,
    /// The same for the orientation (degrees).
    pub rotation_rms_deg: f64,
    /// Jitter: the RMS (3D) sample-to-sample position scatter of a still tool (mm).
    pub jitter_mm: f64,
    /// The same for the orientation (degrees).
    pub jitter_deg: f64,
    pub latency_ms: f64,
}

impl Default for TrackerSpec {
    fn default() -> Self {
        TrackerSpec {
            enabled: true,
            rate_hz: 60.0,
            position_rms_mm: 0.25,
            rotation_rms_deg: 0.1,
            jitter_mm: 0.08,
            jitter_deg: 0.05,
            latency_ms: 20.0,
        }
    }
}

/// A whole simulated session.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    pub seed: u64,
    #[serde(default = "default_fps")]
    pub fps: f64,
    /// Where the B-scan origin starts, phantom mm.
    #[serde(default)]
    pub start_mm: [f64; 3],
    #[serde(default)]
    pub probe: ProbeModel,
    pub phantom: PhantomSpec,
    pub trajectory: TrajectorySpec,
    #[serde(default)]
    pub sensor: SensorSpec,
    #[serde(default)]
    pub tracker: TrackerSpec,
    /// Electronic noise on (off: the validation of speckle statistics).
    #[serde(default = "yes")]
    pub electronic_noise: bool,
}

fn default_fps() -> f64 {
    30.0
}

fn yes() -> bool {
    true
}

use crate::session_dir::{SessionDir, SessionDirError};
use crate::toml_file::TomlFileError;

impl Scenario {
    pub fn load(file: &Path) -> Result<Scenario, TomlFileError> {
        Scenario::parse(&crate::toml_file::read_text(file)?, file)
    }

    pub fn parse(text: &str, file: &Path) -> Result<Scenario, TomlFileError> {
        let invalid = |key: String, reason: String| TomlFileError::Invalid {
            file: file.into(),
            key,
            reason,
        };
        let scenario: Scenario = crate::toml_file::parse_toml(text, file)?;
        scenario
            .trajectory
            .check()
            .map_err(|r| invalid("trajectory".into(), r))?;
        scenario
            .probe
            .check()
            .map_err(|r| invalid("probe".into(), r))?;
        if !(super::trajectory::positive(scenario.fps) && scenario.fps <= 1000.0) {
            return Err(invalid(
                "fps".into(),
                format!("{} is not a frame rate in (0, 1000]", scenario.fps),
            ));
        }
        if scenario.phantom.density_per_mm3 < 0.0 {
            return Err(invalid(
                "phantom.density_per_mm3".into(),
                "must not be negative".into(),
            ));
        }
        if let Err(reason) = freehand_xbus::message::period_for_rate(scenario.sensor.rate_hz) {
            return Err(invalid("sensor.rate_hz".into(), reason));
        }
        if !super::trajectory::positive(scenario.tracker.rate_hz) {
            return Err(invalid("tracker.rate_hz".into(), "must be positive".into()));
        }
        Ok(scenario)
    }

    /// The scenario a session directory was made from (its `session.json`).
    pub fn of_session(dir: &SessionDir) -> Result<Scenario, TomlFileError> {
        let invalid = |key: &str, reason: String| TomlFileError::Invalid {
            file: dir.metadata_file(),
            key: key.into(),
            reason,
        };
        let meta = dir.read_metadata().map_err(|e| match e {
            SessionDirError::Io { path, source } => TomlFileError::Read { file: path, source },
            other => invalid("", other.to_string()),
        })?;
        serde_json::from_value(meta.scenario).map_err(|e| invalid("scenario", e.to_string()))
    }

    /// How long the probe moves (s): the trajectory's with this scenario's seed.
    pub fn duration_s(&self) -> f64 {
        self.trajectory.duration_s(self.seed)
    }

    pub fn frames(&self) -> usize {
        (self.duration_s() * self.fps).floor() as usize + 1
    }

    /// The frame centre c = (width/2, depth/2, 0), B-scan mm.
    pub fn centre(&self) -> Vector3<f64> {
        let g = self.probe.geometry();
        Vector3::new(
            (g.vectors - 1) as f64 * g.vector_pitch_mm / 2.0,
            (g.samples - 1) as f64 * g.axial_spacing_mm / 2.0,
            0.0,
        )
    }

    /// `phantom_from_bscan` at time `t` after the start.
    pub fn pose(&self, t: f64) -> nalgebra::Isometry3<f64> {
        self.trajectory
            .pose(t, Vector3::from(self.start_mm), self.centre(), self.seed)
    }

    /// The true sensor orientation q_GS at time `t`: M = R_GS · R_SB is the B-scan's orientation
    /// in G, so R_GS = O · R(t) · R_SB⁻¹.
    pub fn true_q_gs(&self, t: f64) -> UnitQuaternion<f64> {
        self.sensor.global_from_phantom() * self.pose(t).rotation * self.sensor.r_sb().inverse()
    }
}
