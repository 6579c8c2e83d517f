//! A virtual MT9-B as a sans-IO state machine: bytes from the host in, bytes to the host out,
//! every input stamped with host time.
//!
//! Behaves like the device where the driver can tell: after power-up it sends WakeUp and waits
//! 500 ms for WakeUpAck, then starts measuring with its stored settings; configuration messages
//! are answered with MID+1, requests (a Set without data) with the value; an unknown message gets
//! Error 0x04, a period outside 225..=11520 Error 0x03, a baud code it does not know Error 0x20, an
//! output too long to send within the period at the line's baud rate Error 0x1E. While measuring
//! it sends MTData on its own clock, which runs off nominal by a configurable drift.

use super::motion::{ErrorState, OrientationScript, SensorErrors};
use crate::data::{from_nwu, CoordinateFrame, DataPacket};
use crate::frame::Decoder;
use crate::message::{
    baud_from_code, DeviceConfiguration, ErrorCode, Message, OrientationMode, OutputMode,
    OutputSettings, Setting, PERIOD_CLOCK_HZ, PERIOD_RANGE,
};
use crate::mtdata::MtDataLayout;
use freehand_clock::HostTime;
use nalgebra::{UnitQuaternion, Vector3};
use std::time::Duration;

/// Valid sample periods (512 Hz down to 10 Hz).
const WAKE_UP_WINDOW: Duration = Duration::from_millis(500);
/// Earth's field in G (north, west, up), normalised units as the MT9 reports them.
const EARTH_FIELD: [f64; 3] = [0.48, 0.0, -0.88];
const GRAVITY: f64 = 9.81;

/// The settings the device stores across power cycles.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StoredSettings {
    pub period: u16,
    pub skip_factor: u16,
    pub output_mode: OutputMode,
    pub output_settings: OutputSettings,
    pub baud_code: u8,
}

impl Default for StoredSettings {
    /// Factory defaults: 100 Hz, calibrated data and quaternion with sample counter, 115200 baud.
    fn default() -> Self {
        StoredSettings {
            period: 1152,
            skip_factor: 0,
            output_mode: OutputMode(OutputMode::CALIBRATED | OutputMode::ORIENTATION),
            output_settings: OutputSettings(OutputSettings::SAMPLE_COUNTER),
            baud_code: 0x02,
        }
    }
}

/// How the emulated device is built.
pub struct DeviceSpec {
    pub device_id: u32,
    pub product_code: &'static str,
    pub firmware: (u8, u8, u8),
    pub settings: StoredSettings,
    /// Device clock rate error: positive means the device clock runs slow (its periods are
    /// longer in host time), in parts per million.
    pub clock_drift_ppm: f64,
    pub errors: SensorErrors,
}

impl Default for DeviceSpec {
    fn default() -> Self {
        DeviceSpec {
            device_id: 0x0050_0123,
            product_code: "MT9-B",
            firmware: (2, 4, 1),
            settings: StoredSettings::default(),
            clock_drift_ppm: 300.0,
            errors: SensorErrors::default(),
        }
    }
}

/// What the device sent for one sample, with the truth behind it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EmittedSample {
    /// The 16-bit counter as sent.
    pub counter: u16,
    /// Host time at which the sample was taken.
    pub acquired: HostTime,
    pub truth: UnitQuaternion<f64>,
    pub measured: UnitQuaternion<f64>,
}

/// Receives every sample the device sends.
pub type SampleObserver = Box<dyn FnMut(&EmittedSample) + Send>;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Mode {
    Off,
    WakingUp { until: HostTime },
    Config,
    Measuring { start: HostTime, next: u64 },
}

/// The virtual device. See the module documentation.
pub struct VirtualMt9b {
    spec: DeviceSpec,
    settings: StoredSettings,
    /// The baud code the UART runs at: a new one takes effect at the next power-up or reset.
    active_baud_code: u8,
    mode: Mode,
    origin: HostTime,
    script: Box<dyn OrientationScript>,
    errors: ErrorState,
    decoder: Decoder,
    out: Vec<u8>,
    scratch: Vec<u8>,
    on_sample: Option<SampleObserver>,
    last_truth: Option<(f64, UnitQuaternion<f64>)>,
}

impl VirtualMt9b {
    /// A device whose script time 0 is `origin`. It is off until [`VirtualMt9b::power_on`].
    pub fn new(
        spec: DeviceSpec,
        script: Box<dyn OrientationScript>,
        origin: HostTime,
    ) -> VirtualMt9b {
        VirtualMt9b {
            settings: spec.settings,
            active_baud_code: spec.settings.baud_code,
            errors: ErrorState::new(spec.errors.clone()),
            spec,
            mode: Mode::Off,
            origin,
            script,
            decoder: Decoder::default(),
            out: Vec::with_capacity(4096),
            scratch: Vec::with_capacity(256),
            on_sample: None,
            last_truth: None,
        }
    }

    /// Calls `f` for every sample sent (ground truth for tests and the simulator).
    pub fn on_sample(&mut self, f: impl FnMut(&EmittedSample) + Send + 'static) {
        self.on_sample = Some(Box::new(f));
    }

    /// The baud rate the device's UART runs at.
    pub fn baud(&self) -> u32 {
        baud_from_code(self.active_baud_code).unwrap_or(115_200)
    }

    pub fn settings(&self) -> StoredSettings {
        self.settings
    }

    pub fn is_measuring(&self) -> bool {
        matches!(self.mode, Mode::Measuring { .. })
    }

    /// Power (or plug) the device in: it announces itself with WakeUp.
    pub fn power_on(&mut self, now: HostTime) {
        self.decoder.clear();
        self.active_baud_code = self.settings.baud_code;
        self.send(Message::WakeUp);
        self.mode = Mode::WakingUp {
            until: now + WAKE_UP_WINDOW,
        };
    }

    /// Power off (unplug): nothing more is sent or heard.
    pub fn power_off(&mut self) {
        self.mode = Mode::Off;
        self.out.clear();
    }

    /// Bytes from the host.
    pub fn handle_received(&mut self, bytes: &[u8], now: HostTime) {
        if self.mode == Mode::Off {
            return;
        }
        self.handle_timeout(now);
        let mut requests: Vec<(u8, Vec<u8>)> = Vec::new();
        self.decoder
            .decode(bytes, |f| requests.push((f.mid, f.payload.to_vec())));
        for (mid, payload) in requests {
            let frame = crate::frame::Frame {
                bid: 0xFF,
                mid,
                payload: &payload,
            };
            self.on_message(Message::parse(&frame), now);
        }
    }

    /// Emits every sample due by `now` and leaves the wake-up window when it has passed.
    pub fn handle_timeout(&mut self, now: HostTime) {
        if let Mode::WakingUp { until } = self.mode {
            if now >= until {
                self.start_measuring(until);
            }
        }
        while let Mode::Measuring { start, next } = self.mode {
            let at = self.sample_time(start, next);
            if at > now {
                break;
            }
            self.emit_sample(next, at);
            self.mode = Mode::Measuring {
                start,
                next: next + 1,
            };
        }
    }

    /// When the device next has something to do.
    pub fn poll_timeout(&self) -> Option<HostTime> {
        match self.mode {
            Mode::WakingUp { until } => Some(until),
            Mode::Measuring { start, next } => Some(self.sample_time(start, next)),
            Mode::Off | Mode::Config => None,
        }
    }

    /// Appends the bytes the device sent to `out`; false when it sent nothing.
    pub fn poll_transmit(&mut self, out: &mut Vec<u8>) -> bool {
        let sent = !self.out.is_empty();
        out.append(&mut self.out);
        sent
    }

    fn period_ns(&self) -> f64 {
        let s = &self.settings;
        s.period as f64 * (s.skip_factor as f64 + 1.0) * 1e9 / PERIOD_CLOCK_HZ as f64
            * (1.0 + self.spec.clock_drift_ppm * 1e-6)
    }

    fn sample_time(&self, start: HostTime, k: u64) -> HostTime {
        start.offset_nanos((k as f64 * self.period_ns()).round() as i64)
    }

    fn layout(&self) -> MtDataLayout {
        MtDataLayout::new(self.settings.output_mode, self.settings.output_settings)
    }

    fn send(&mut self, msg: Message<'_>) {
        let _ = msg.encode(&mut self.out);
    }

    fn start_measuring(&mut self, now: HostTime) {
        self.mode = Mode::Measuring {
            start: now,
            next: 0,
        };
        self.last_truth = None;
    }

    fn configuration(&self) -> DeviceConfiguration {
        let s = &self.settings;
        DeviceConfiguration {
            master_device_id: self.spec.device_id,
            period: s.period,
            skip_factor: s.skip_factor,
            sync_in_mode: 0,
            sync_in_skip_factor: 0,
            sync_in_offset: 0,
            date: *b"20040401",
            time: *b"12000000",
            device_count: 1,
            device_id: self.spec.device_id,
            data_length: self.layout().payload_len() as u16,
            output_mode: s.output_mode,
            output_settings: s.output_settings,
        }
    }

    fn on_message(&mut self, msg: Message<'_>, now: HostTime) {
        match (self.mode, msg) {
            (_, Message::GoToConfig) => {
                self.mode = Mode::Config;
                self.send(Message::GoToConfigAck);
            }
            (_, Message::Reset) => {
                self.send(Message::ResetAck);
                self.power_on(now);
            }
            (Mode::WakingUp { .. }, Message::WakeUpAck) => self.mode = Mode::Config,
            // A late acknowledgement of the wake-up changes nothing.
            (_, Message::WakeUpAck) => {}
            (Mode::Config, msg) => self.on_config_message(msg, now),
            (_, _) => self.send(Message::Error(ErrorCode::InvalidMessage)),
        }
    }

    fn on_config_message(&mut self, msg: Message<'_>, now: HostTime) {
        let reply = match msg {
            Message::ReqDid => Message::DeviceId(self.spec.device_id),
            Message::ReqProductCode => Message::ProductCode(self.spec.product_code),
            Message::ReqFwRev => {
                let (major, minor, revision) = self.spec.firmware;
                Message::FirmwareRev {
                    major,
                    minor,
                    revision,
                }
            }
            Message::ReqConfiguration => Message::Configuration(self.configuration()),
            Message::Other {
                mid: crate::message::mid::REQ_DATA_LENGTH,
                payload: [],
            } => {
                let len = (self.layout().payload_len() as u16).to_be_bytes();
                self.scratch.clear();
                self.scratch.extend_from_slice(&len);
                let payload = std::mem::take(&mut self.scratch);
                self.send(Message::Other {
                    mid: crate::message::mid::DATA_LENGTH,
                    payload: &payload,
                });
                self.scratch = payload;
                return;
            }
            Message::GoToMeasurement => {
                let wire_ns = (self.layout().payload_len() + 5) as f64 * 10e9 / self.baud() as f64;
                if wire_ns > self.period_ns() {
                    Message::Error(ErrorCode::TimerOverflow)
                } else {
                    self.send(Message::GoToMeasurementAck);
                    self.start_measuring(now);
                    return;
                }
            }
            Message::Request(kind) => {
                let s = self.settings;
                match kind {
                    crate::message::SettingKind::Period => {
                        Message::Value(Setting::Period(s.period))
                    }
                    crate::message::SettingKind::OutputMode => {
                        Message::Value(Setting::OutputMode(s.output_mode))
                    }
                    crate::message::SettingKind::OutputSettings => {
                        Message::Value(Setting::OutputSettings(s.output_settings))
                    }
                    crate::message::SettingKind::OutputSkipFactor => {
                        Message::Value(Setting::OutputSkipFactor(s.skip_factor))
                    }
                    crate::message::SettingKind::Baudrate => {
                        Message::Value(Setting::Baudrate(s.baud_code))
                    }
                    crate::message::SettingKind::OutputConfiguration => {
                        Message::Error(ErrorCode::InvalidMessage)
                    }
                }
            }
            Message::Set(setting) => match self.apply(setting) {
                Ok(()) => Message::SetAck(setting.kind()),
                Err(code) => Message::Error(code),
            },
            _ => Message::Error(ErrorCode::InvalidMessage),
        };
        self.send(reply);
    }

    fn apply(&mut self, setting: Setting<'_>) -> Result<(), ErrorCode> {
        let s = &mut self.settings;
        match setting {
            Setting::Period(p) if PERIOD_RANGE.contains(&p) => s.period = p,
            Setting::Period(_) => return Err(ErrorCode::InvalidPeriod),
            Setting::OutputSkipFactor(k) => s.skip_factor = k,
            Setting::OutputMode(m) => {
                // Raw inertial output combines with raw GPS only.
                if m.has(OutputMode::RAW_INERTIAL)
                    && m.0 & !(OutputMode::RAW_INERTIAL | OutputMode::RAW_GPS) != 0
                {
                    return Err(ErrorCode::InvalidParameter);
                }
                s.output_mode = m;
            }
            Setting::OutputSettings(v) => s.output_settings = v,
            Setting::Baudrate(code) if baud_from_code(code).is_some() => s.baud_code = code,
            Setting::Baudrate(_) => return Err(ErrorCode::InvalidBaudrate),
            // MTData2 configuration is for later devices; the MT9-B does not know the message.
            Setting::OutputConfiguration(_) => return Err(ErrorCode::InvalidMessage),
        }
        Ok(())
    }

    fn emit_sample(&mut self, k: u64, at: HostTime) {
        let t = at.signed_nanos_since(self.origin) as f64 * 1e-9;
        let truth = self.script.orientation(t);
        let measured = self.errors.measure(t, truth);
        let counter = k as u16;
        let s = self.settings;
        let frame = if s.output_settings.has(OutputSettings::COORDINATES_NED) {
            CoordinateFrame::Ned
        } else {
            CoordinateFrame::Nwu
        };
        let q = from_nwu(measured, frame);
        let mut p = DataPacket {
            packet_counter: Some(counter),
            temperature: Some(24.0 + 0.5 * (t / 60.0).sin()),
            ..Default::default()
        };
        match s.output_settings.orientation_mode() {
            OrientationMode::Quaternion => p.quaternion = Some([q.w, q.i, q.j, q.k]),
            OrientationMode::Euler => {
                let (r, pi, y) = q.euler_angles();
                p.euler_deg = Some([r.to_degrees(), pi.to_degrees(), y.to_degrees()]);
            }
            OrientationMode::Matrix => {
                let m = q.to_rotation_matrix();
                let mut row_major = [0.0; 9];
                for (i, v) in row_major.iter_mut().enumerate() {
                    *v = m[(i / 3, i % 3)];
                }
                p.rotation_matrix = Some(row_major);
            }
        }
        // Calibrated inertial data, in the sensor frame.
        let to_sensor = measured.inverse();
        let g = to_sensor * Vector3::new(0.0, 0.0, GRAVITY);
        let mag = to_sensor * Vector3::from(EARTH_FIELD);
        let omega = match self.last_truth {
            Some((t0, q0)) if t > t0 => (q0.inverse() * truth).scaled_axis() / (t - t0),
            _ => Vector3::zeros(),
        };
        self.last_truth = Some((t, truth));
        p.acceleration = Some(g.into());
        p.magnetic_field = Some(mag.into());
        p.rate_of_turn = Some(omega.into());
        let layout = self.layout();
        self.scratch.clear();
        layout.encode(&p, &mut self.scratch);
        let payload = std::mem::take(&mut self.scratch);
        self.send(Message::MtData(&payload));
        self.scratch = payload;
        if let Some(f) = self.on_sample.as_mut() {
            f(&EmittedSample {
                counter,
                acquired: at,
                truth,
                measured,
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::mid;

    fn at(ms: u64) -> HostTime {
        HostTime::from_nanos(1_000_000_000 + ms * 1_000_000)
    }

    fn device() -> VirtualMt9b {
        let spec = DeviceSpec {
            errors: SensorErrors::none(),
            clock_drift_ppm: 0.0,
            ..Default::default()
        };
        VirtualMt9b::new(spec, Box::new(super::super::ProbeWobble::default()), at(0))
    }

    fn replies(dev: &mut VirtualMt9b, msg: Message<'_>, now: HostTime) -> Vec<(u8, Vec<u8>)> {
        let mut bytes = Vec::new();
        msg.encode(&mut bytes).unwrap();
        dev.handle_received(&bytes, now);
        let mut out = Vec::new();
        dev.poll_transmit(&mut out);
        let mut frames = Vec::new();
        Decoder::default().decode(&out, |f| frames.push((f.mid, f.payload.to_vec())));
        frames
    }

    #[test]
    fn wakes_up_then_measures_with_stored_settings_at_the_configured_rate() {
        let mut dev = device();
        dev.power_on(at(0));
        let mut out = Vec::new();
        dev.poll_transmit(&mut out);
        assert_eq!(out, [0xFA, 0xFF, 0x3E, 0x00, 0xC3]);
        dev.handle_timeout(at(499));
        assert!(!dev.is_measuring());
        dev.handle_timeout(at(1500));
        let mut out = Vec::new();
        dev.poll_transmit(&mut out);
        let mut counters = Vec::new();
        let layout = dev.layout();
        Decoder::default().decode(&out, |f| {
            assert_eq!(f.mid, mid::MT_DATA);
            counters.push(layout.decode(f.payload).unwrap().packet_counter.unwrap());
        });
        // 100 Hz from 500 ms to 1500 ms inclusive.
        assert_eq!(counters, (0..=100).collect::<Vec<u16>>());
    }

    #[test]
    fn answers_configuration_like_the_device() {
        let mut dev = device();
        dev.power_on(at(0));
        dev.poll_transmit(&mut Vec::new());
        assert_eq!(replies(&mut dev, Message::WakeUpAck, at(10)), vec![]);
        assert_eq!(
            replies(&mut dev, Message::ReqDid, at(11)),
            vec![(0x01, vec![0x00, 0x50, 0x01, 0x23])]
        );
        assert_eq!(
            replies(&mut dev, Message::Set(Setting::Period(100)), at(12)),
            vec![(0x42, vec![0x03])]
        );
        assert_eq!(
            replies(&mut dev, Message::Set(Setting::Period(225)), at(13)),
            vec![(0x05, vec![])]
        );
        assert_eq!(
            replies(
                &mut dev,
                Message::Request(crate::message::SettingKind::Period),
                at(14)
            ),
            vec![(0x05, vec![0x00, 0xE1])]
        );
        assert_eq!(
            replies(
                &mut dev,
                Message::Other {
                    mid: 0x77,
                    payload: &[]
                },
                at(15)
            ),
            vec![(0x42, vec![0x04])]
        );
        assert_eq!(
            replies(&mut dev, Message::Set(Setting::Baudrate(0x55)), at(16)),
            vec![(0x42, vec![0x20])]
        );
        // 512 Hz with calibrated data does not fit 115200 baud: timer overflow. A new baud rate
        // is acknowledged but only taken at the next reset.
        assert_eq!(
            replies(&mut dev, Message::Set(Setting::Baudrate(0x09)), at(17)),
            vec![(0x19, vec![])]
        );
        assert_eq!(
            replies(&mut dev, Message::GoToMeasurement, at(18)),
            vec![(0x42, vec![0x1E])]
        );
        assert_eq!(dev.baud(), 115_200);
        let conf = replies(&mut dev, Message::ReqConfiguration, at(19));
        assert_eq!(conf[0].0, 0x0D);
        assert_eq!(DeviceConfiguration::parse(&conf[0].1).unwrap().period, 225);
    }
}
