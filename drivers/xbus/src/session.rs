//! The device session as a sans-IO state machine.
//!
//! A [`Session`] is fed [`LinkEvent`]s — the line opened at a baud rate, bytes received, the line
//! closed, a timer fired — and answers with bytes to send ([`Session::poll_transmit`]), events
//! ([`Session::poll_event`]) and the next instant it wants a timer ([`Session::poll_timeout`]).
//! It never reads a clock: every input carries its host time. The live serial driver, the replay
//! of a recorded capture and the tests therefore run exactly this code, and a capture that
//! records every link event (timers included) replays to the same samples.
//!
//! Sequence on every (re)connection: enter configuration (GoToConfig, or WakeUpAck when the device
//! announces itself after power-up), identify (ReqDID, ReqProductCode, ReqFWRev), configure
//! (SetPeriod, SetOutputSkipFactor, SetOutputMode, SetOutputSettings), read the configuration back
//! and check it, GoToMeasurement, then stream. Each step is retried on timeout; data messages
//! that arrive while a reply is awaited are skipped and counted; a device Error is reported naming
//! the step. While measuring, silence longer than the stall timeout fails the session, so the
//! driver reconnects; the gap is reported when samples resume.

use crate::data::DataPacket;
use crate::frame::{Decoder, DecoderStats, Frame};
use crate::message::{
    mid_name, DataFormat, DeviceConfiguration, ErrorCode, Message, OrientationMode, OutputMode,
    OutputSettings, Setting, SettingKind, PERIOD_CLOCK_HZ,
};
use crate::mtdata::MtDataLayout;
use crate::mtdata2;
use crate::timing::{Continuity, SampleTime, SampleTimer};
use freehand_clock::HostTime;
use nalgebra::UnitQuaternion;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::fmt;
use std::time::Duration;

const MAX_SESSION_PAYLOAD: usize = 254;

/// What the session asks of the device. Serialisable: a capture stores it, so that its replay
/// decodes with the configuration it was recorded with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionConfig {
    /// Sample period in units of 1/115200 s (1152 = 100 Hz).
    pub period: u16,
    pub skip_factor: u16,
    pub output_mode: OutputMode,
    pub output_settings: OutputSettings,
    /// How long to wait for each reply.
    pub reply_timeout: Duration,
    /// How many times a request is re-sent before the step fails.
    pub retries: u32,
    /// Silence while measuring after which the link is considered lost.
    pub stall_timeout: Duration,
    /// Samples the clock model fits over.
    pub clock_window: usize,
}

impl SessionConfig {
    /// Orientation output with the sample counter, at `rate_hz`, in the given representation and
    /// number format; `calibrated` adds acc/gyr/mag, `temperature` the temperature.
    pub fn orientation(
        rate_hz: f64,
        orientation: OrientationMode,
        format: DataFormat,
        calibrated: bool,
        temperature: bool,
    ) -> SessionConfig {
        let mut mode = OutputMode::ORIENTATION;
        if calibrated {
            mode |= OutputMode::CALIBRATED;
        }
        if temperature {
            mode |= OutputMode::TEMPERATURE;
        }
        SessionConfig {
            period: (PERIOD_CLOCK_HZ as f64 / rate_hz)
                .round()
                .clamp(1.0, 65535.0) as u16,
            skip_factor: 0,
            output_mode: OutputMode(mode),
            output_settings: OutputSettings(OutputSettings::SAMPLE_COUNTER)
                .with_orientation_mode(orientation)
                .with_data_format(format),
            reply_timeout: Duration::from_millis(500),
            retries: 3,
            stall_timeout: Duration::from_millis(1000),
            clock_window: 1000,
        }
    }

    /// Output period in nanoseconds (period × (skip factor + 1)).
    pub fn output_period_ns(&self) -> f64 {
        self.period as f64 * (self.skip_factor as f64 + 1.0) * 1e9 / PERIOD_CLOCK_HZ as f64
    }
}

impl Default for SessionConfig {
    fn default() -> Self {
        SessionConfig::orientation(
            100.0,
            OrientationMode::Quaternion,
            DataFormat::Float32,
            false,
            false,
        )
    }
}

/// One step of the connection sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Step {
    EnterConfig,
    ReadDeviceId,
    ReadProductCode,
    ReadFirmware,
    SetPeriod,
    SetSkipFactor,
    SetOutputMode,
    SetOutputSettings,
    ReadConfiguration,
    EnterMeasurement,
}

const STEPS: [Step; 10] = [
    Step::EnterConfig,
    Step::ReadDeviceId,
    Step::ReadProductCode,
    Step::ReadFirmware,
    Step::SetPeriod,
    Step::SetSkipFactor,
    Step::SetOutputMode,
    Step::SetOutputSettings,
    Step::ReadConfiguration,
    Step::EnterMeasurement,
];

impl fmt::Display for Step {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = match self {
            Step::EnterConfig => "entering configuration mode (GoToConfig)",
            Step::ReadDeviceId => "reading the device id (ReqDID)",
            Step::ReadProductCode => "reading the product code (ReqProductCode)",
            Step::ReadFirmware => "reading the firmware revision (ReqFWRev)",
            Step::SetPeriod => "setting the sample period (SetPeriod)",
            Step::SetSkipFactor => "setting the output skip factor (SetOutputSkipFactor)",
            Step::SetOutputMode => "setting the output mode (SetOutputMode)",
            Step::SetOutputSettings => "setting the output settings (SetOutputSettings)",
            Step::ReadConfiguration => "reading the configuration back (ReqConfiguration)",
            Step::EnterMeasurement => "entering measurement mode (GoToMeasurement)",
        };
        f.write_str(s)
    }
}

/// Why a session stopped. The driver reconnects after any of them.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum SessionError {
    #[error("no reply while {step}: {attempts} attempts, {timeout:?} each")]
    Timeout {
        step: Step,
        attempts: u32,
        timeout: Duration,
    },
    #[error("the device answered with error {code} while {step}")]
    Device { step: Step, code: ErrorCode },
    #[error("the device's configuration does not match what was set: {what}")]
    ConfigMismatch { what: String },
    #[error("no data for {0:?} while measuring")]
    Stalled(Duration),
    #[error("the line closed while measuring: {reason}")]
    LinkClosed { reason: String },
}

/// What identifies the device.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct DeviceInfo {
    pub device_id: u32,
    pub product_code: String,
    pub firmware: (u8, u8, u8),
}

/// One orientation sample.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Sample {
    /// Connection epoch (1 for the first connection): the counter restarts with each.
    pub epoch: u32,
    #[serde(flatten)]
    pub time: SampleTime,
    /// q_GS in the design's global frame (x north, y west, z up), scalar first when serialised.
    #[serde(serialize_with = "serialize_quaternion")]
    pub q_gs: UnitQuaternion<f64>,
    /// Everything else the message carried.
    pub packet: DataPacket,
}

fn serialize_quaternion<S: serde::Serializer>(
    q: &UnitQuaternion<f64>,
    s: S,
) -> Result<S::Ok, S::Error> {
    [q.w, q.i, q.j, q.k].serialize(s)
}

/// A stretch of time with no samples: the link was lost, or the device stalled.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Gap {
    /// Acquisition time of the last sample before the gap.
    pub last_before: HostTime,
    /// Acquisition time of the first sample after it.
    pub first_after: HostTime,
    /// Samples the device would have sent in between, at the configured rate.
    pub missed_samples: u64,
}

impl Gap {
    pub fn duration(&self) -> Duration {
        self.first_after.saturating_duration_since(self.last_before)
    }
}

/// What the session reports.
// Samples travel by value through bounded channels: boxing them would allocate per sample.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    Identified(DeviceInfo),
    Measuring(DeviceConfiguration),
    Sample(Sample),
    Gap(Gap),
    /// An Error message while measuring (the session goes on).
    DeviceError(ErrorCode),
    Failed(SessionError),
}

/// An input to the session, with its host time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LinkEvent<'a> {
    /// The line was opened at this baud rate.
    Opened { at: HostTime, baud: u32 },
    /// Bytes arrived; `at` is when the read returned (the last byte's arrival).
    Received { at: HostTime, bytes: &'a [u8] },
    /// The session's bytes were written (recorded for inspection; the session ignores it).
    Sent { at: HostTime, bytes: &'a [u8] },
    /// The timer the session asked for fired.
    Timer { at: HostTime },
    /// The line closed or failed.
    Closed { at: HostTime, reason: &'a str },
}

impl LinkEvent<'_> {
    pub fn at(&self) -> HostTime {
        match *self {
            LinkEvent::Opened { at, .. }
            | LinkEvent::Received { at, .. }
            | LinkEvent::Sent { at, .. }
            | LinkEvent::Timer { at }
            | LinkEvent::Closed { at, .. } => at,
        }
    }
}

/// Receives every link event, in order (the capture recorder).
pub trait LinkObserver: Send {
    fn observe(&mut self, event: &LinkEvent<'_>);
}

/// Counters of everything that can go wrong, over the session's whole life.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct SessionStats {
    #[serde(flatten)]
    pub decoder: DecoderStats,
    pub samples: u64,
    pub dropped_samples: u64,
    /// Samples whose counter contradicted their neighbours (corruption the checksum missed).
    pub rejected_counters: u64,
    /// Data messages skipped while a reply was awaited.
    pub skipped_while_configuring: u64,
    /// Data messages that did not fit the configuration or held no valid rotation.
    pub bad_data: u64,
    /// MTData2 items skipped (unknown id or wrong size).
    pub skipped_items: u64,
    pub device_errors: u64,
    pub retries: u64,
    pub connections: u64,
    pub failures: u64,
    pub gaps: u64,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum State {
    Closed,
    Awaiting {
        step: usize,
        attempts: u32,
        deadline: HostTime,
    },
    Measuring {
        last_data: HostTime,
    },
    Failed,
}

/// A decoded sample waiting for its neighbour check.
#[derive(Clone, Copy, Debug)]
struct Measured {
    packet: DataPacket,
    q_gs: UnitQuaternion<f64>,
}

/// Fastest rotation of a hand-held probe, with the sensor's noise and disturbances on top: a
/// sample further than this from both neighbours is corrupt.
const MAX_ROTATION_DEG_PER_S: f64 = 400.0;
const ROTATION_FLOOR_DEG: f64 = 5.0;

impl Continuity for Measured {
    fn distance(&self, other: &Measured) -> f64 {
        self.q_gs.angle_to(&other.q_gs).to_degrees()
    }

    fn allowed(seconds: f64) -> f64 {
        ROTATION_FLOOR_DEG + MAX_ROTATION_DEG_PER_S * seconds
    }
}

/// The device session. See the module documentation.
#[derive(Debug)]
pub struct Session {
    decoder: Decoder,
    core: Core,
}

#[derive(Debug)]
struct Core {
    config: SessionConfig,
    layout: MtDataLayout,
    state: State,
    epoch: u32,
    timer: SampleTimer<Measured>,
    device: DeviceInfo,
    /// Acquisition time of the last sample, and whether a gap is to be reported before the next.
    last_sample: Option<HostTime>,
    gap_pending: bool,
    transmit: Vec<u8>,
    events: VecDeque<Event>,
    stats: SessionStats,
}

impl Session {
    pub fn new(config: SessionConfig) -> Session {
        let layout = MtDataLayout::new(config.output_mode, config.output_settings);
        let timer = SampleTimer::new(config.output_period_ns(), config.clock_window);
        Session {
            // The MT9-B's longest message is its 118-byte configuration: a tight bound lets a
            // false frame start be ruled out after a few bytes, instead of holding real frames
            // back while up to 2 KiB of "payload" arrive.
            decoder: Decoder::new(MAX_SESSION_PAYLOAD.max(layout.payload_len())),
            core: Core {
                config,
                layout,
                state: State::Closed,
                epoch: 0,
                timer,
                device: DeviceInfo::default(),
                last_sample: None,
                gap_pending: false,
                transmit: Vec::with_capacity(256),
                events: VecDeque::with_capacity(64),
                stats: SessionStats::default(),
            },
        }
    }

    pub fn config(&self) -> &SessionConfig {
        &self.core.config
    }

    pub fn stats(&self) -> SessionStats {
        let mut s = self.core.stats;
        s.decoder = self.decoder.stats();
        s.dropped_samples = self.core.timer.dropped();
        s.rejected_counters = self.core.timer.rejected();
        s
    }

    /// Device clock rate error (ppm) fitted on the current connection.
    pub fn clock_rate_error_ppm(&self) -> Option<f64> {
        self.core.timer.rate_error_ppm()
    }

    pub fn device(&self) -> &DeviceInfo {
        &self.core.device
    }

    pub fn is_measuring(&self) -> bool {
        matches!(self.core.state, State::Measuring { .. })
    }

    /// True once the session failed; the driver should close and reopen the line.
    pub fn has_failed(&self) -> bool {
        self.core.state == State::Failed
    }

    /// The step the session is waiting on, if any.
    pub fn awaiting(&self) -> Option<Step> {
        match self.core.state {
            State::Awaiting { step, .. } => Some(STEPS[step]),
            _ => None,
        }
    }

    /// Applies one link event.
    pub fn handle(&mut self, event: &LinkEvent<'_>) {
        match *event {
            LinkEvent::Opened { at, baud } => {
                self.decoder.clear();
                self.core.connect(at, baud);
            }
            LinkEvent::Received { at, bytes } => {
                let core = &mut self.core;
                self.decoder
                    .decode(bytes, |frame| core.on_frame(&frame, at));
            }
            LinkEvent::Timer { at } => self.core.on_timer(at),
            LinkEvent::Closed { reason, .. } => self.core.close(reason),
            LinkEvent::Sent { .. } => {}
        }
    }

    /// When the session next wants a [`LinkEvent::Timer`].
    pub fn poll_timeout(&self) -> Option<HostTime> {
        match self.core.state {
            State::Awaiting { deadline, .. } => Some(deadline),
            State::Measuring { last_data } => Some(last_data + self.core.config.stall_timeout),
            State::Closed | State::Failed => None,
        }
    }

    /// Moves the bytes to send into `out`; false when there are none.
    pub fn poll_transmit(&mut self, out: &mut Vec<u8>) -> bool {
        if self.core.transmit.is_empty() {
            return false;
        }
        out.append(&mut self.core.transmit);
        true
    }

    pub fn poll_event(&mut self) -> Option<Event> {
        self.core.events.pop_front()
    }
}

impl Core {
    fn connect(&mut self, at: HostTime, baud: u32) {
        self.epoch += 1;
        self.stats.connections += 1;
        self.timer.restart(baud);
        self.transmit.clear();
        if self.last_sample.is_some() {
            self.gap_pending = true;
        }
        self.start_step(0, at);
    }

    /// The line closed; while measuring, that ends the stream as a failure would (unplugged):
    /// the consumer hears of it at once, not only at the gap once the device is back.
    fn close(&mut self, reason: &str) {
        if self.last_sample.is_some() {
            self.gap_pending = true;
        }
        if matches!(self.state, State::Measuring { .. }) {
            self.events
                .push_back(Event::Failed(SessionError::LinkClosed {
                    reason: reason.to_string(),
                }));
        }
        self.state = State::Closed;
    }

    fn fail(&mut self, error: SessionError) {
        tracing::warn!(%error, "MT session failed");
        self.stats.failures += 1;
        self.state = State::Failed;
        if self.last_sample.is_some() {
            self.gap_pending = true;
        }
        self.events.push_back(Event::Failed(error));
    }

    fn send(&mut self, msg: Message<'_>) {
        // Control messages are a few bytes: they cannot exceed the frame limit.
        let _ = msg.encode(&mut self.transmit);
    }

    fn request(&self, step: Step) -> Message<'static> {
        let c = &self.config;
        match step {
            Step::EnterConfig => Message::GoToConfig,
            Step::ReadDeviceId => Message::ReqDid,
            Step::ReadProductCode => Message::ReqProductCode,
            Step::ReadFirmware => Message::ReqFwRev,
            Step::SetPeriod => Message::Set(Setting::Period(c.period)),
            Step::SetSkipFactor => Message::Set(Setting::OutputSkipFactor(c.skip_factor)),
            Step::SetOutputMode => Message::Set(Setting::OutputMode(c.output_mode)),
            Step::SetOutputSettings => Message::Set(Setting::OutputSettings(c.output_settings)),
            Step::ReadConfiguration => Message::ReqConfiguration,
            Step::EnterMeasurement => Message::GoToMeasurement,
        }
    }

    fn start_step(&mut self, step: usize, at: HostTime) {
        self.send(self.request(STEPS[step]));
        self.state = State::Awaiting {
            step,
            attempts: 1,
            deadline: at + self.config.reply_timeout,
        };
    }

    fn advance(&mut self, step: usize, at: HostTime) {
        if step + 1 < STEPS.len() {
            self.start_step(step + 1, at);
        } else {
            tracing::info!(
                device = format_args!("{:08X}", self.device.device_id),
                "MT measuring"
            );
            self.state = State::Measuring { last_data: at };
        }
    }

    fn on_timer(&mut self, at: HostTime) {
        match self.state {
            State::Awaiting {
                step,
                attempts,
                deadline,
            } if at >= deadline => {
                if attempts <= self.config.retries {
                    self.stats.retries += 1;
                    self.send(self.request(STEPS[step]));
                    self.state = State::Awaiting {
                        step,
                        attempts: attempts + 1,
                        deadline: at + self.config.reply_timeout,
                    };
                } else {
                    self.fail(SessionError::Timeout {
                        step: STEPS[step],
                        attempts,
                        timeout: self.config.reply_timeout,
                    });
                }
            }
            State::Measuring { last_data } if at >= last_data + self.config.stall_timeout => {
                self.fail(SessionError::Stalled(
                    at.saturating_duration_since(last_data),
                ));
            }
            _ => {}
        }
    }

    fn on_frame(&mut self, frame: &Frame<'_>, at: HostTime) {
        let msg = Message::parse(frame);
        match self.state {
            State::Awaiting { step, .. } => self.on_reply(step, msg, at),
            State::Measuring { .. } => self.on_measurement(msg, frame, at),
            State::Closed | State::Failed => {}
        }
    }

    fn on_reply(&mut self, step: usize, msg: Message<'_>, at: HostTime) {
        let current = STEPS[step];
        match msg {
            Message::MtData(_) | Message::MtData2(_) => {
                self.stats.skipped_while_configuring += 1;
                return;
            }
            Message::WakeUp => {
                // The device just powered up and offers configuration mode.
                self.send(Message::WakeUpAck);
                if current == Step::EnterConfig {
                    self.advance(step, at);
                } else {
                    self.start_step(1, at);
                }
                return;
            }
            Message::Error(code) => {
                self.fail(SessionError::Device {
                    step: current,
                    code,
                });
                return;
            }
            _ => {}
        }
        let accepted = match (current, msg) {
            (Step::EnterConfig, Message::GoToConfigAck) => true,
            (Step::ReadDeviceId, Message::DeviceId(id)) => {
                self.device.device_id = id;
                true
            }
            (Step::ReadProductCode, Message::ProductCode(code)) => {
                self.device.product_code = code.to_string();
                true
            }
            (
                Step::ReadFirmware,
                Message::FirmwareRev {
                    major,
                    minor,
                    revision,
                },
            ) => {
                self.device.firmware = (major, minor, revision);
                self.events
                    .push_back(Event::Identified(self.device.clone()));
                true
            }
            (Step::SetPeriod, Message::SetAck(SettingKind::Period))
            | (Step::SetSkipFactor, Message::SetAck(SettingKind::OutputSkipFactor))
            | (Step::SetOutputMode, Message::SetAck(SettingKind::OutputMode))
            | (Step::SetOutputSettings, Message::SetAck(SettingKind::OutputSettings)) => true,
            (Step::ReadConfiguration, Message::Configuration(conf)) => {
                if let Some(what) = self.mismatch(&conf) {
                    self.fail(SessionError::ConfigMismatch { what });
                    return;
                }
                self.events.push_back(Event::Measuring(conf));
                true
            }
            (Step::EnterMeasurement, Message::GoToMeasurementAck) => true,
            _ => {
                tracing::debug!(mid = mid_name(msg.mid()), step = %current, "ignored while configuring");
                false
            }
        };
        if accepted {
            self.advance(step, at);
        }
    }

    fn mismatch(&self, conf: &DeviceConfiguration) -> Option<String> {
        let c = &self.config;
        let expected_len = self.layout.payload_len();
        if conf.period != c.period {
            Some(format!("period {} instead of {}", conf.period, c.period))
        } else if conf.skip_factor != c.skip_factor {
            Some(format!(
                "skip factor {} instead of {}",
                conf.skip_factor, c.skip_factor
            ))
        } else if conf.output_mode != c.output_mode {
            Some(format!(
                "output mode 0x{:04X} instead of 0x{:04X}",
                conf.output_mode.0, c.output_mode.0
            ))
        } else if conf.output_settings != c.output_settings {
            Some(format!(
                "output settings 0x{:08X} instead of 0x{:08X}",
                conf.output_settings.0, c.output_settings.0
            ))
        } else if conf.data_length as usize != expected_len {
            Some(format!(
                "data length {} instead of {expected_len}",
                conf.data_length
            ))
        } else {
            None
        }
    }

    fn on_measurement(&mut self, msg: Message<'_>, frame: &Frame<'_>, at: HostTime) {
        let packet = match msg {
            Message::MtData(d) => match self.layout.decode(d) {
                Ok(p) => p,
                Err(e) => {
                    tracing::debug!(%e, "MTData does not fit the configuration");
                    self.stats.bad_data += 1;
                    return;
                }
            },
            Message::MtData2(d) => {
                let p = mtdata2::decode(d);
                self.stats.skipped_items += (p.unknown_items + p.malformed_items) as u64;
                p
            }
            Message::Error(code) => {
                self.stats.device_errors += 1;
                tracing::warn!(%code, "MT reported an error while measuring");
                self.events.push_back(Event::DeviceError(code));
                return;
            }
            Message::WakeUp => {
                // Power-cycled without the line closing: configure it again.
                self.send(Message::WakeUpAck);
                self.epoch += 1;
                self.timer.restart(0);
                self.gap_pending = self.last_sample.is_some();
                self.start_step(1, at);
                return;
            }
            _ => return,
        };
        let Ok(q_gs) = packet.orientation() else {
            self.stats.bad_data += 1;
            return;
        };
        self.state = State::Measuring { last_data: at };
        let frame_len = frame.payload.len() + if frame.payload.len() < 255 { 5 } else { 7 };
        let measured = Measured { packet, q_gs };
        let Some((time, Measured { packet, q_gs })) =
            self.timer
                .on_sample(packet.packet_counter, at, frame_len, measured)
        else {
            return;
        };
        if self.gap_pending {
            if let Some(last_before) = self.last_sample {
                let gap = Gap {
                    last_before,
                    first_after: time.acquired,
                    missed_samples: (time.acquired.signed_nanos_since(last_before) as f64
                        / self.config.output_period_ns())
                    .round()
                    .max(1.0) as u64
                        - 1,
                };
                tracing::warn!(duration = ?gap.duration(), missed = gap.missed_samples, "MT stream gap");
                self.stats.gaps += 1;
                self.events.push_back(Event::Gap(gap));
            }
            self.gap_pending = false;
        }
        self.last_sample = Some(time.acquired);
        self.stats.samples += 1;
        self.events.push_back(Event::Sample(Sample {
            epoch: self.epoch,
            time,
            q_gs,
            packet,
        }));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(ms: u64) -> HostTime {
        HostTime::from_nanos(1_000_000_000 + ms * 1_000_000)
    }

    fn reply(session: &mut Session, at: HostTime, msg: Message<'_>) {
        let mut bytes = Vec::new();
        msg.encode(&mut bytes).unwrap();
        session.handle(&LinkEvent::Received { at, bytes: &bytes });
    }

    fn sent(session: &mut Session) -> Vec<u8> {
        let mut out = Vec::new();
        session.poll_transmit(&mut out);
        out
    }

    #[test]
    fn timeout_names_the_step_after_retries() {
        let mut s = Session::new(SessionConfig::default());
        s.handle(&LinkEvent::Opened {
            at: t(0),
            baud: 115_200,
        });
        assert_eq!(sent(&mut s), [0xFA, 0xFF, 0x30, 0x00, 0xD1]);
        for k in 1..=3 {
            let deadline = s.poll_timeout().unwrap();
            s.handle(&LinkEvent::Timer { at: deadline });
            assert_eq!(sent(&mut s), [0xFA, 0xFF, 0x30, 0x00, 0xD1], "retry {k}");
        }
        let deadline = s.poll_timeout().unwrap();
        s.handle(&LinkEvent::Timer { at: deadline });
        let Some(Event::Failed(e)) = s.poll_event() else {
            panic!()
        };
        assert_eq!(
            e.to_string(),
            "no reply while entering configuration mode (GoToConfig): 4 attempts, 500ms each"
        );
        assert!(s.has_failed());
        assert_eq!(s.stats().retries, 3);
    }

    #[test]
    fn data_while_waiting_is_skipped_and_errors_name_the_step() {
        let mut s = Session::new(SessionConfig::default());
        s.handle(&LinkEvent::Opened {
            at: t(0),
            baud: 115_200,
        });
        sent(&mut s);
        reply(&mut s, t(1), Message::MtData(&[0; 18]));
        reply(&mut s, t(2), Message::GoToConfigAck);
        assert_eq!(s.awaiting(), Some(Step::ReadDeviceId));
        assert_eq!(s.stats().skipped_while_configuring, 1);
        reply(&mut s, t(3), Message::DeviceId(0x0050_0123));
        reply(&mut s, t(4), Message::ProductCode("MT9-B"));
        reply(
            &mut s,
            t(5),
            Message::FirmwareRev {
                major: 1,
                minor: 2,
                revision: 3,
            },
        );
        assert!(matches!(s.poll_event(), Some(Event::Identified(d)) if d.product_code == "MT9-B"));
        assert_eq!(s.awaiting(), Some(Step::SetPeriod));
        reply(&mut s, t(6), Message::Error(ErrorCode::InvalidPeriod));
        let Some(Event::Failed(e)) = s.poll_event() else {
            panic!()
        };
        assert_eq!(
            e.to_string(),
            "the device answered with error 0x03 (invalid sample period) while setting the sample period (SetPeriod)"
        );
    }
}
