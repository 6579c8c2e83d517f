//! Typed, validated configuration (TOML).
//!
//! Owns the configuration's shape, its defaults (`config/freehand.toml` lists the same values, and
//! a test keeps the two equal) and its validation. Every error names the file and the key: an
//! unknown key, a value of the wrong type, a value out of range.

use crate::drift::sweep::SweepConfig;
use crate::signal::{EnvelopeConfig, EnvelopeDetector, EnvelopeError};
use crate::toml_file::{parse_toml, read_text, TomlFileError};
use freehand_digitiser::Geometry;
use freehand_xbus::message::{baud_code, period_for_rate, DataFormat, OrientationMode};
use freehand_xbus::{Baud, PortSettings, SessionConfig, StopBits};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The whole configuration.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub log: LogConfig,
    pub sensor: SensorConfig,
    pub digitiser: DigitiserConfig,
    pub envelope: EnvelopeConfig,
    pub tracking: TrackingConfig,
    pub align: AlignSection,
    pub publish: PublishConfig,
    pub realtime: RealtimeConfig,
    pub igtl: IgtlConfig,
    pub record: RecordConfig,
}

/// Recordings made on request (`freehand control start-recording`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecordConfig {
    /// Each recording goes into a new directory `recording-<Unix seconds>` here.
    pub dir: PathBuf,
}

impl Default for RecordConfig {
    fn default() -> Self {
        RecordConfig {
            dir: PathBuf::from("/var/lib/freehand/recordings"),
        }
    }
}

/// The OpenIGTLink server (3D Slicer, PLUS clients): off unless enabled.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IgtlConfig {
    pub enabled: bool,
    /// Where it listens: loopback by default (another address opens the daemon to the network).
    pub address: String,
    /// Messages queued per client; a slower client loses the oldest (counted).
    pub client_queue: usize,
}

impl Default for IgtlConfig {
    fn default() -> Self {
        IgtlConfig {
            enabled: false,
            address: "127.0.0.1:18944".into(),
            client_queue: 64,
        }
    }
}

/// Real-time scheduling of the frame path (off by default).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RealtimeConfig {
    /// `SCHED_FIFO` priority (1–99) of the frame path's threads (ring → envelope, tracking,
    /// publishing); 0: the normal policy. Needs `CAP_SYS_NICE` (or root).
    pub priority: u8,
    /// Lock every page of the process in memory (`mlockall`), so that no frame waits for a
    /// page-in. Needs `CAP_IPC_LOCK` or a high enough `LimitMEMLOCK`.
    pub lock_memory: bool,
}

/// Sensorless tracking and sweeps.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackingConfig {
    /// The probe's decorrelation curves (`freehand sensorless calibrate`); without them the
    /// images are not tracked and poses carry the orientation only.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub curves: Option<PathBuf>,
    /// References always used, frames back (each frame adds the tracker's adaptive ones).
    pub references: Vec<usize>,
    /// Elevational speed above which the probe moves (mm/s), over a window (s); stillness
    /// longer than still_for_s ends a sweep.
    pub moving_mm_s: f64,
    pub window_s: f64,
    pub still_for_s: f64,
    /// A sweep longer than this many frames is ended.
    pub max_sweep_frames: usize,
    /// The elevational speeds the tracker is trusted at (mm/s): a sweep's frames outside are
    /// flagged `SPEED_BELOW_RANGE` / `SPEED_ABOVE_RANGE`.
    pub speed_range_mm_s: [f64; 2],
}

impl Default for TrackingConfig {
    fn default() -> Self {
        let sweep = SweepConfig::default();
        TrackingConfig {
            curves: None,
            references: vec![1, 2],
            moving_mm_s: sweep.moving_mm_s,
            window_s: sweep.window_s,
            still_for_s: sweep.still_for_s,
            max_sweep_frames: 1800,
            speed_range_mm_s: [1.0, 10.0],
        }
    }
}

impl TrackingConfig {
    pub fn sweep(&self) -> SweepConfig {
        SweepConfig {
            moving_mm_s: self.moving_mm_s,
            still_for_s: self.still_for_s,
            window_s: self.window_s,
        }
    }
}

/// The alignment of the MT9-B's samples with the frames.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AlignSection {
    /// How long past a frame's smoothing window (and the sensor's lag) the samples after it are
    /// waited for before its first pose, ms; then the orientation is extrapolated (and refined
    /// for the final revision when the samples come). 0: never wait.
    pub max_wait_ms: f64,
    /// A sensor silent for longer than this is missing (sensorless-only poses), ms.
    pub missing_after_ms: f64,
    /// Half-width of the window of samples fitted around a frame's time (a local quadratic fit),
    /// ms (0: interpolate between the two samples around it).
    pub smoothing_ms: f64,
}

impl Default for AlignSection {
    fn default() -> Self {
        AlignSection {
            max_wait_ms: 0.0,
            missing_after_ms: 250.0,
            smoothing_ms: 50.0,
        }
    }
}

/// The iceoryx2 services.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PublishConfig {
    /// Services are `<prefix>/pose`, `<prefix>/envelope`, `<prefix>/status`, `<prefix>/control`.
    pub prefix: String,
    /// Publish the envelope frames too.
    pub envelopes: bool,
}

impl Default for PublishConfig {
    fn default() -> Self {
        PublishConfig {
            prefix: "freehand".into(),
            envelopes: true,
        }
    }
}

/// The digitiser's ring.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DigitiserConfig {
    pub ring: PathBuf,
}

impl Default for DigitiserConfig {
    fn default() -> Self {
        DigitiserConfig {
            ring: "/dev/shm/freehand-rf".into(),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// A tracing filter; `RUST_LOG` wins when set.
    pub level: String,
}

impl Default for LogConfig {
    fn default() -> Self {
        LogConfig {
            level: "info".into(),
        }
    }
}

/// `"auto"` or a baud rate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum BaudValue {
    Rate(u32),
    Word(String),
}

/// The MT9-B and its serial line.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorConfig {
    pub port: PathBuf,
    pub baud: BaudValue,
    pub stop_bits: u8,
    pub rate_hz: f64,
    pub orientation: OrientationMode,
    pub format: DataFormat,
    pub calibrated: bool,
    pub temperature: bool,
    pub reply_timeout_ms: u64,
    pub retries: u32,
    pub stall_timeout_ms: u64,
    pub reconnect_min_ms: u64,
    pub reconnect_max_ms: u64,
    pub clock_window: usize,
    /// The sensor's calibration file (R_SB and the temporal offset, from `freehand calibrate`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub calibration: Option<PathBuf>,
}

impl Default for SensorConfig {
    fn default() -> Self {
        SensorConfig {
            port: "/dev/serial/by-id/usb-Xsens_MT9-B-if00-port0".into(),
            baud: BaudValue::Word("auto".into()),
            stop_bits: 1,
            rate_hz: 100.0,
            orientation: OrientationMode::Quaternion,
            format: DataFormat::Float32,
            calibrated: false,
            temperature: false,
            reply_timeout_ms: 500,
            retries: 3,
            stall_timeout_ms: 1000,
            reconnect_min_ms: 100,
            reconnect_max_ms: 500,
            clock_window: 1000,
            calibration: None,
        }
    }
}

impl SensorConfig {
    /// The session this configuration asks for (valid once [`Config::validate`] passed).
    pub fn session_config(&self) -> SessionConfig {
        let mut c = SessionConfig::orientation(
            self.rate_hz,
            self.orientation,
            self.format,
            self.calibrated,
            self.temperature,
        );
        c.reply_timeout = Duration::from_millis(self.reply_timeout_ms);
        c.retries = self.retries;
        c.stall_timeout = Duration::from_millis(self.stall_timeout_ms);
        c.clock_window = self.clock_window;
        c
    }

    pub fn port_settings(&self) -> PortSettings {
        PortSettings {
            path: self.port.clone(),
            baud: match self.baud {
                BaudValue::Rate(b) => Baud::Fixed(b),
                BaudValue::Word(_) => Baud::Auto,
            },
            stop_bits: if self.stop_bits == 2 {
                StopBits::Two
            } else {
                StopBits::One
            },
            reconnect_min: Duration::from_millis(self.reconnect_min_ms),
            reconnect_max: Duration::from_millis(self.reconnect_max_ms),
        }
    }
}

impl Config {
    /// Reads and validates a configuration file.
    pub fn load(file: &Path) -> Result<Config, TomlFileError> {
        Config::parse(&read_text(file)?, file)
    }

    /// Parses and validates configuration text; `file` names it in errors.
    pub fn parse(text: &str, file: &Path) -> Result<Config, TomlFileError> {
        let config: Config = parse_toml(text, file)?;
        config.validate(file)?;
        Ok(config)
    }

    /// Checks every value that the types alone do not.
    pub fn validate(&self, file: &Path) -> Result<(), TomlFileError> {
        let invalid = |key: &str, reason: String| TomlFileError::Invalid {
            file: file.into(),
            key: key.into(),
            reason,
        };
        if self.igtl.address.parse::<std::net::SocketAddr>().is_err() {
            return Err(invalid(
                "igtl.address",
                format!(
                    "expected an address and port such as \"127.0.0.1:18944\", found \"{}\"",
                    self.igtl.address
                ),
            ));
        }
        if self.igtl.client_queue == 0 {
            return Err(invalid(
                "igtl.client_queue",
                "expected at least 1 message".into(),
            ));
        }
        if let Err(e) = tracing_subscriber::EnvFilter::try_new(&self.log.level) {
            return Err(invalid("log.level", format!("not a log filter: {e}")));
        }
        let s = &self.sensor;
        match &s.baud {
            BaudValue::Word(w) if w == "auto" => {}
            BaudValue::Word(w) => {
                return Err(invalid(
                    "sensor.baud",
                    format!("expected \"auto\" or a baud rate, found \"{w}\""),
                ))
            }
            BaudValue::Rate(b) if baud_code(*b).is_none() => {
                return Err(invalid(
                    "sensor.baud",
                    format!("{b} is not a baud rate the device supports"),
                ))
            }
            BaudValue::Rate(_) => {}
        }
        if !matches!(s.stop_bits, 1 | 2) {
            return Err(invalid(
                "sensor.stop_bits",
                format!("expected 1 or 2, found {}", s.stop_bits),
            ));
        }
        if let Err(reason) = period_for_rate(s.rate_hz) {
            return Err(invalid("sensor.rate_hz", reason));
        }
        if !(1..=60_000).contains(&s.reply_timeout_ms) {
            return Err(invalid(
                "sensor.reply_timeout_ms",
                format!("expected 1 to 60000 ms, found {}", s.reply_timeout_ms),
            ));
        }
        let period_ms = 1000.0 / s.rate_hz;
        if (s.stall_timeout_ms as f64) < 5.0 * period_ms {
            return Err(invalid(
                "sensor.stall_timeout_ms",
                format!(
                    "{} ms is shorter than 5 sample periods ({:.0} ms)",
                    s.stall_timeout_ms,
                    5.0 * period_ms
                ),
            ));
        }
        if s.reconnect_min_ms == 0 || s.reconnect_min_ms > s.reconnect_max_ms {
            return Err(invalid(
                "sensor.reconnect_min_ms",
                format!(
                    "expected 1 ms to reconnect_max_ms ({} ms), found {}",
                    s.reconnect_max_ms, s.reconnect_min_ms
                ),
            ));
        }
        if s.clock_window < 2 {
            return Err(invalid(
                "sensor.clock_window",
                format!("expected at least 2 samples, found {}", s.clock_window),
            ));
        }
        let t = &self.tracking;
        if t.references.is_empty()
            || t.references.contains(&0)
            || t.references.iter().any(|&r| r > 16)
        {
            return Err(invalid(
                "tracking.references",
                format!(
                    "expected 1 to 16 frames back each, found {:?}",
                    t.references
                ),
            ));
        }
        for (key, value) in [
            ("tracking.moving_mm_s", t.moving_mm_s),
            ("tracking.window_s", t.window_s),
            ("tracking.still_for_s", t.still_for_s),
            ("align.missing_after_ms", self.align.missing_after_ms),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(invalid(
                    key,
                    format!("expected a positive number, found {value}"),
                ));
            }
        }
        if self.realtime.priority > 99 {
            return Err(invalid(
                "realtime.priority",
                format!(
                    "expected 0 (off) or a SCHED_FIFO priority 1 to 99, found {}",
                    self.realtime.priority
                ),
            ));
        }
        if !(self.align.max_wait_ms.is_finite() && (0.0..=1000.0).contains(&self.align.max_wait_ms))
        {
            return Err(invalid(
                "align.max_wait_ms",
                format!("expected 0 to 1000 ms, found {}", self.align.max_wait_ms),
            ));
        }
        if !(self.align.smoothing_ms.is_finite()
            && (0.0..=500.0).contains(&self.align.smoothing_ms))
        {
            return Err(invalid(
                "align.smoothing_ms",
                format!("expected 0 to 500 ms, found {}", self.align.smoothing_ms),
            ));
        }
        let [low, high] = t.speed_range_mm_s;
        if !(low.is_finite() && high.is_finite() && 0.0 <= low && low < high) {
            return Err(invalid(
                "tracking.speed_range_mm_s",
                format!("expected [low, high] with 0 <= low < high mm/s, found [{low}, {high}]"),
            ));
        }
        if t.max_sweep_frames < 8 {
            return Err(invalid(
                "tracking.max_sweep_frames",
                format!("expected at least 8, found {}", t.max_sweep_frames),
            ));
        }
        if crate::publish::ServiceNames::check_prefix(&self.publish.prefix).is_err() {
            return Err(invalid(
                "publish.prefix",
                format!(
                    "\"{}\" is not an iceoryx2 service name",
                    self.publish.prefix
                ),
            ));
        }
        if self.envelope.decimation == 0 {
            return Err(invalid("envelope.decimation", "expected at least 1".into()));
        }
        // The envelope must work for the cart's probe; a ring of another geometry is checked
        // again when it is attached.
        if let Err(e) = EnvelopeDetector::new(Geometry::linear_probe(), &self.envelope) {
            let key = match e {
                EnvelopeError::Band { .. } => "envelope.band_mhz",
                EnvelopeError::Decimation { .. } => "envelope.decimation",
                EnvelopeError::DynamicRange(_) => "envelope.dynamic_range_db",
            };
            return Err(invalid(key, e.to_string()));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(text: &str) -> String {
        Config::parse(text, Path::new("cart.toml"))
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn shipped_file_is_the_default() {
        let shipped = include_str!("../config/freehand.toml");
        assert_eq!(
            Config::parse(shipped, Path::new("config/freehand.toml")).unwrap(),
            Config::default()
        );
    }

    #[test]
    fn values_override_key_by_key() {
        let c = Config::parse(
            "[sensor]\nport = \"/dev/ttyUSB3\"\nbaud = 460800\n",
            Path::new("x.toml"),
        )
        .unwrap();
        assert_eq!(c.sensor.port, PathBuf::from("/dev/ttyUSB3"));
        assert_eq!(c.sensor.port_settings().baud, Baud::Fixed(460_800));
        assert_eq!(c.sensor.rate_hz, 100.0);
        assert_eq!(c.sensor.session_config().period, 1152);
    }

    #[test]
    fn errors_name_the_file_and_the_key() {
        let e = err("[sensor]\nprot = \"/dev/ttyUSB0\"\n");
        assert!(
            e.starts_with("cart.toml: key `sensor.prot`: unknown field `prot`"),
            "{e}"
        );
        let e = err("[sensor]\nrate_hz = \"fast\"\n");
        assert!(
            e.starts_with("cart.toml: key `sensor.rate_hz`: invalid type"),
            "{e}"
        );
        assert!(e.contains("line 2"), "{e}");
        assert_eq!(
            err("[sensor]\nrate_hz = 1000\n"),
            "cart.toml: key `sensor.rate_hz`: 1000 Hz is outside the device's 10–512 Hz"
        );
        // Rates round to the nearest whole period (at most 0.22% off in the valid range).
        let c = Config::parse("[sensor]\nrate_hz = 70\n", Path::new("x.toml")).unwrap();
        assert_eq!(c.sensor.session_config().period, 1646);
        assert_eq!(
            err("[sensor]\nbaud = \"fast\"\n"),
            "cart.toml: key `sensor.baud`: expected \"auto\" or a baud rate, found \"fast\""
        );
        assert_eq!(
            err("[sensor]\nbaud = 12345\n"),
            "cart.toml: key `sensor.baud`: 12345 is not a baud rate the device supports"
        );
        assert_eq!(
            err("[sensor]\nstop_bits = 3\n"),
            "cart.toml: key `sensor.stop_bits`: expected 1 or 2, found 3"
        );
        assert!(err("[sensor]\nformat = \"half\"\n")
            .starts_with("cart.toml: key `sensor.format`: unknown variant `half`"));
        assert!(err("[log]\nlevel = \"loud=[\"\n")
            .starts_with("cart.toml: key `log.level`: not a log filter"));
        assert!(
            err("[sensor\n").starts_with("cart.toml: line 1:"),
            "{}",
            err("[sensor\n")
        );
        assert!(err("[sensor]\nstall_timeout_ms = 20\n").contains("shorter than 5 sample periods"));
        assert_eq!(
            err("[realtime]\npriority = 120\n"),
            "cart.toml: key `realtime.priority`: expected 0 (off) or a SCHED_FIFO priority 1 to 99, found 120"
        );
        assert!(err("[envelope]\ndecimation = 12\n")
            .starts_with("cart.toml: key `envelope.decimation`: decimation 12 leaves"));
        assert!(err("[envelope]\nband_mhz = [5.0, 40.0]\n")
            .starts_with("cart.toml: key `envelope.band_mhz`"));
        assert!(
            err("[envelope]\nband_mhz = [5.0]\n").starts_with("cart.toml: key `envelope.band_mhz`")
        );
        assert!(err("[envelope]\ndecimation = 0\n")
            .starts_with("cart.toml: key `envelope.decimation`: expected at least 1"));
    }
}
