//! Xbus messages: message identifiers, error codes, baud-rate codes and the typed [`Message`].
//!
//! Owns the meaning of a frame's MID and payload for every control message the driver and the
//! emulator exchange. Data payloads (MTData, MTData2) are left as bytes here; `mtdata` and
//! `mtdata2` decode them. "Set" messages without data are requests, answered by MID+1 with the
//! value; with data they set it and are acknowledged by MID+1 without data.

use crate::frame::{self, Frame, BID_MASTER};
use serde::{Deserialize, Serialize};
use std::fmt;

/// Message identifiers used by the MT9-B / MTi family.
pub mod mid {
    pub const REQ_DID: u8 = 0x00;
    pub const DEVICE_ID: u8 = 0x01;
    pub const SET_PERIOD: u8 = 0x04;
    pub const REQ_DATA_LENGTH: u8 = 0x0A;
    pub const DATA_LENGTH: u8 = 0x0B;
    pub const REQ_CONFIGURATION: u8 = 0x0C;
    pub const CONFIGURATION: u8 = 0x0D;
    pub const RESTORE_FACTORY_DEF: u8 = 0x0E;
    pub const GO_TO_MEASUREMENT: u8 = 0x10;
    pub const REQ_FW_REV: u8 = 0x12;
    pub const FIRMWARE_REV: u8 = 0x13;
    pub const SET_BAUDRATE: u8 = 0x18;
    pub const REQ_PRODUCT_CODE: u8 = 0x1C;
    pub const PRODUCT_CODE: u8 = 0x1D;
    pub const GO_TO_CONFIG: u8 = 0x30;
    pub const MT_DATA: u8 = 0x32;
    pub const REQ_DATA: u8 = 0x34;
    pub const MT_DATA2: u8 = 0x36;
    pub const WAKE_UP: u8 = 0x3E;
    pub const WAKE_UP_ACK: u8 = 0x3F;
    pub const RESET: u8 = 0x40;
    pub const ERROR: u8 = 0x42;
    pub const WARNING: u8 = 0x43;
    pub const SET_OUTPUT_CONFIGURATION: u8 = 0xC0;
    pub const SET_OUTPUT_MODE: u8 = 0xD0;
    pub const SET_OUTPUT_SETTINGS: u8 = 0xD2;
    pub const SET_OUTPUT_SKIP_FACTOR: u8 = 0xD4;
    pub const SET_SYNC_IN_SETTINGS: u8 = 0xD6;
    pub const SET_SYNC_OUT_SETTINGS: u8 = 0xD8;
    pub const SET_ERROR_MODE: u8 = 0xDA;
    pub const SET_TRANSMIT_DELAY: u8 = 0xDC;
    pub const SET_OBJECT_ALIGNMENT: u8 = 0xE0;
}

/// A human name for a MID ("GoToConfigAck", "MTData2", …); acknowledgements are the request's
/// name with "Ack" for odd MIDs that have no name of their own.
pub fn mid_name(m: u8) -> &'static str {
    let name = match m {
        mid::REQ_DID => "ReqDID",
        mid::DEVICE_ID => "DeviceID",
        mid::SET_PERIOD => "SetPeriod",
        mid::REQ_DATA_LENGTH => "ReqDataLength",
        mid::DATA_LENGTH => "DataLength",
        mid::REQ_CONFIGURATION => "ReqConfiguration",
        mid::CONFIGURATION => "Configuration",
        mid::RESTORE_FACTORY_DEF => "RestoreFactoryDef",
        mid::GO_TO_MEASUREMENT => "GoToMeasurement",
        mid::REQ_FW_REV => "ReqFWRev",
        mid::FIRMWARE_REV => "FirmwareRev",
        mid::SET_BAUDRATE => "SetBaudrate",
        mid::REQ_PRODUCT_CODE => "ReqProductCode",
        mid::PRODUCT_CODE => "ProductCode",
        mid::GO_TO_CONFIG => "GoToConfig",
        mid::MT_DATA => "MTData",
        mid::REQ_DATA => "ReqData",
        mid::MT_DATA2 => "MTData2",
        mid::WAKE_UP => "WakeUp",
        mid::WAKE_UP_ACK => "WakeUpAck",
        mid::RESET => "Reset",
        mid::ERROR => "Error",
        mid::WARNING => "Warning",
        mid::SET_OUTPUT_CONFIGURATION => "SetOutputConfiguration",
        mid::SET_OUTPUT_MODE => "SetOutputMode",
        mid::SET_OUTPUT_SETTINGS => "SetOutputSettings",
        mid::SET_OUTPUT_SKIP_FACTOR => "SetOutputSkipFactor",
        mid::SET_SYNC_IN_SETTINGS => "SetSyncInSettings",
        mid::SET_SYNC_OUT_SETTINGS => "SetSyncOutSettings",
        mid::SET_ERROR_MODE => "SetErrorMode",
        mid::SET_TRANSMIT_DELAY => "SetTransmitDelay",
        mid::SET_OBJECT_ALIGNMENT => "SetObjectAlignment",
        _ => "",
    };
    if !name.is_empty() {
        return name;
    }
    match m {
        0x05 => "SetPeriodAck",
        0x0F => "RestoreFactoryDefAck",
        0x11 => "GoToMeasurementAck",
        0x19 => "SetBaudrateAck",
        0x31 => "GoToConfigAck",
        0x41 => "ResetAck",
        0xC1 => "SetOutputConfigurationAck",
        0xD1 => "SetOutputModeAck",
        0xD3 => "SetOutputSettingsAck",
        0xD5 => "SetOutputSkipFactorAck",
        0xD7 => "SetSyncInSettingsAck",
        0xD9 => "SetSyncOutSettingsAck",
        0xDB => "SetErrorModeAck",
        0xDD => "SetTransmitDelayAck",
        0xE1 => "SetObjectAlignmentAck",
        _ => "Unknown",
    }
}

/// Error codes a device reports in an Error (0x42) message.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum ErrorCode {
    NoBus,
    BusNotReady,
    InvalidPeriod,
    InvalidMessage,
    /// Xbus Master bus initialisation failed at device N (1..=8).
    InitBusFailed(u8),
    TimerOverflow,
    InvalidBaudrate,
    InvalidParameter,
    DeviceError,
    DataOverflow,
    BufferOverflow,
    Other(u8),
}

impl ErrorCode {
    pub fn from_code(code: u8) -> ErrorCode {
        match code {
            0x01 => ErrorCode::NoBus,
            0x02 => ErrorCode::BusNotReady,
            0x03 => ErrorCode::InvalidPeriod,
            0x04 => ErrorCode::InvalidMessage,
            0x10..=0x17 => ErrorCode::InitBusFailed(code - 0x0F),
            0x1E => ErrorCode::TimerOverflow,
            0x20 => ErrorCode::InvalidBaudrate,
            0x21 => ErrorCode::InvalidParameter,
            0x28 => ErrorCode::DeviceError,
            0x29 => ErrorCode::DataOverflow,
            0x2A => ErrorCode::BufferOverflow,
            other => ErrorCode::Other(other),
        }
    }

    pub fn code(self) -> u8 {
        match self {
            ErrorCode::NoBus => 0x01,
            ErrorCode::BusNotReady => 0x02,
            ErrorCode::InvalidPeriod => 0x03,
            ErrorCode::InvalidMessage => 0x04,
            ErrorCode::InitBusFailed(n) => 0x0F + n,
            ErrorCode::TimerOverflow => 0x1E,
            ErrorCode::InvalidBaudrate => 0x20,
            ErrorCode::InvalidParameter => 0x21,
            ErrorCode::DeviceError => 0x28,
            ErrorCode::DataOverflow => 0x29,
            ErrorCode::BufferOverflow => 0x2A,
            ErrorCode::Other(c) => c,
        }
    }
}

impl fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let text = match self {
            ErrorCode::NoBus => "no bus communication possible".to_string(),
            ErrorCode::BusNotReady => "Xbus not ready".to_string(),
            ErrorCode::InvalidPeriod => "invalid sample period".to_string(),
            ErrorCode::InvalidMessage => "invalid message".to_string(),
            ErrorCode::InitBusFailed(n) => format!("bus initialisation failed at device {n}"),
            ErrorCode::TimerOverflow => "timer overflow: period too short for the output".into(),
            ErrorCode::InvalidBaudrate => "invalid baud rate".to_string(),
            ErrorCode::InvalidParameter => "invalid parameter".to_string(),
            ErrorCode::DeviceError => "device error".to_string(),
            ErrorCode::DataOverflow => "data overflow".to_string(),
            ErrorCode::BufferOverflow => "buffer overflow".to_string(),
            ErrorCode::Other(_) => "unknown error".to_string(),
        };
        write!(f, "0x{:02X} ({text})", self.code())
    }
}

/// Baud rates and their SetBaudrate codes.
pub const BAUD_CODES: [(u8, u32); 15] = [
    (0x80, 921_600),
    (0x0A, 921_600),
    (0x00, 460_800),
    (0x01, 230_400),
    (0x02, 115_200),
    (0x03, 76_800),
    (0x04, 57_600),
    (0x05, 38_400),
    (0x06, 28_800),
    (0x07, 19_200),
    (0x08, 14_400),
    (0x09, 9_600),
    (0x0B, 4_800),
    (0x0C, 2_000_000),
    (0x0D, 4_000_000),
];

pub fn baud_from_code(code: u8) -> Option<u32> {
    BAUD_CODES.iter().find(|(c, _)| *c == code).map(|&(_, b)| b)
}

pub fn baud_code(baud: u32) -> Option<u8> {
    BAUD_CODES.iter().find(|(_, b)| *b == baud).map(|&(c, _)| c)
}

/// The sample-period clock: periods are counted in units of 1/115200 s.
pub const PERIOD_CLOCK_HZ: u32 = 115_200;

/// The sample periods the device accepts (SetPeriod), in ticks of [`PERIOD_CLOCK_HZ`]:
/// 10 to 512 samples per second.
pub const PERIOD_RANGE: std::ops::RangeInclusive<u16> = 225..=11520;

/// The SetPeriod value for `rate_hz` samples per second, or why the device cannot sample at that
/// rate.
pub fn period_for_rate(rate_hz: f64) -> Result<u16, String> {
    let period = (PERIOD_CLOCK_HZ as f64 / rate_hz).round();
    let (lo, hi) = (*PERIOD_RANGE.start() as f64, *PERIOD_RANGE.end() as f64);
    if rate_hz.is_finite() && (lo..=hi).contains(&period) {
        Ok(period as u16)
    } else {
        Err(format!(
            "{rate_hz} Hz is outside the device's {:.0}–{:.0} Hz",
            PERIOD_CLOCK_HZ as f64 / hi,
            PERIOD_CLOCK_HZ as f64 / lo
        ))
    }
}

/// Legacy output mode (SetOutputMode, 16 bits): which blocks MTData carries.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct OutputMode(pub u16);

impl OutputMode {
    pub const TEMPERATURE: u16 = 0x0001;
    pub const CALIBRATED: u16 = 0x0002;
    pub const ORIENTATION: u16 = 0x0004;
    pub const AUXILIARY: u16 = 0x0008;
    pub const POSITION: u16 = 0x0010;
    pub const VELOCITY: u16 = 0x0020;
    pub const STATUS: u16 = 0x0800;
    pub const RAW_GPS: u16 = 0x1000;
    pub const RAW_INERTIAL: u16 = 0x4000;

    pub fn has(self, bit: u16) -> bool {
        self.0 & bit != 0
    }
}

/// Legacy output settings (SetOutputSettings, 32 bits): how MTData's blocks are encoded.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct OutputSettings(pub u32);

/// Orientation representation in MTData.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OrientationMode {
    Quaternion,
    Euler,
    Matrix,
}

/// Number format of MTData values (also MTData2 precision).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum DataFormat {
    #[serde(rename = "float")]
    Float32,
    #[serde(rename = "fixed12.20")]
    Fixed1220,
    #[serde(rename = "fixed16.32")]
    Fixed1632,
    #[serde(rename = "double")]
    Float64,
}

impl DataFormat {
    /// Bytes per value on the wire.
    pub fn size(self) -> usize {
        match self {
            DataFormat::Float32 | DataFormat::Fixed1220 => 4,
            DataFormat::Fixed1632 => 6,
            DataFormat::Float64 => 8,
        }
    }

    /// The two-bit code shared by output settings (bits 8–9) and MTData2 ids (bits 0–1).
    pub fn code(self) -> u8 {
        match self {
            DataFormat::Float32 => 0,
            DataFormat::Fixed1220 => 1,
            DataFormat::Fixed1632 => 2,
            DataFormat::Float64 => 3,
        }
    }

    pub fn from_code(code: u8) -> DataFormat {
        match code & 3 {
            0 => DataFormat::Float32,
            1 => DataFormat::Fixed1220,
            2 => DataFormat::Fixed1632,
            _ => DataFormat::Float64,
        }
    }
}

impl OutputSettings {
    pub const SAMPLE_COUNTER: u32 = 0x0000_0001;
    pub const UTC_TIME: u32 = 0x0000_0002;
    pub const ORIENTATION_EULER: u32 = 0x0000_0004;
    pub const ORIENTATION_MATRIX: u32 = 0x0000_0008;
    pub const NO_ACCELERATION: u32 = 0x0000_0010;
    pub const NO_RATE_OF_TURN: u32 = 0x0000_0020;
    pub const NO_MAGNETIC_FIELD: u32 = 0x0000_0040;
    pub const NO_AIN1: u32 = 0x0000_0400;
    pub const NO_AIN2: u32 = 0x0000_0800;
    pub const COORDINATES_NED: u32 = 0x8000_0000;

    pub fn has(self, bit: u32) -> bool {
        self.0 & bit != 0
    }

    pub fn orientation_mode(self) -> OrientationMode {
        match (self.0 >> 2) & 3 {
            1 => OrientationMode::Euler,
            2 => OrientationMode::Matrix,
            _ => OrientationMode::Quaternion,
        }
    }

    pub fn data_format(self) -> DataFormat {
        DataFormat::from_code((self.0 >> 8) as u8)
    }

    pub fn with_orientation_mode(self, mode: OrientationMode) -> OutputSettings {
        let bits = match mode {
            OrientationMode::Quaternion => 0,
            OrientationMode::Euler => Self::ORIENTATION_EULER,
            OrientationMode::Matrix => Self::ORIENTATION_MATRIX,
        };
        OutputSettings((self.0 & !0x0C) | bits)
    }

    pub fn with_data_format(self, format: DataFormat) -> OutputSettings {
        OutputSettings((self.0 & !0x300) | ((format.code() as u32) << 8))
    }
}

/// The settings that SetX / ReqX messages carry.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum SettingKind {
    Period,
    OutputMode,
    OutputSettings,
    OutputSkipFactor,
    Baudrate,
    OutputConfiguration,
}

impl SettingKind {
    pub const ALL: [SettingKind; 6] = [
        SettingKind::Period,
        SettingKind::OutputMode,
        SettingKind::OutputSettings,
        SettingKind::OutputSkipFactor,
        SettingKind::Baudrate,
        SettingKind::OutputConfiguration,
    ];

    pub fn mid(self) -> u8 {
        match self {
            SettingKind::Period => mid::SET_PERIOD,
            SettingKind::OutputMode => mid::SET_OUTPUT_MODE,
            SettingKind::OutputSettings => mid::SET_OUTPUT_SETTINGS,
            SettingKind::OutputSkipFactor => mid::SET_OUTPUT_SKIP_FACTOR,
            SettingKind::Baudrate => mid::SET_BAUDRATE,
            SettingKind::OutputConfiguration => mid::SET_OUTPUT_CONFIGURATION,
        }
    }

    fn from_mid(m: u8) -> Option<SettingKind> {
        SettingKind::ALL.into_iter().find(|k| k.mid() == m)
    }
}

/// A setting's value.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Setting<'a> {
    /// Sample period in units of 1/115200 s (1152 = 100 Hz, 225 = 512 Hz).
    Period(u16),
    OutputMode(OutputMode),
    OutputSettings(OutputSettings),
    OutputSkipFactor(u16),
    /// A SetBaudrate code (see [`BAUD_CODES`]); takes effect after a reset.
    Baudrate(u8),
    /// MTData2 output configuration: (data id, output frequency in Hz) pairs.
    OutputConfiguration(OutputConfiguration<'a>),
}

impl<'a> Setting<'a> {
    pub fn kind(&self) -> SettingKind {
        match self {
            Setting::Period(_) => SettingKind::Period,
            Setting::OutputMode(_) => SettingKind::OutputMode,
            Setting::OutputSettings(_) => SettingKind::OutputSettings,
            Setting::OutputSkipFactor(_) => SettingKind::OutputSkipFactor,
            Setting::Baudrate(_) => SettingKind::Baudrate,
            Setting::OutputConfiguration(_) => SettingKind::OutputConfiguration,
        }
    }

    fn parse(kind: SettingKind, d: &'a [u8]) -> Option<Setting<'a>> {
        let u16_at = |d: &[u8]| (d.len() == 2).then(|| u16::from_be_bytes([d[0], d[1]]));
        Some(match kind {
            SettingKind::Period => Setting::Period(u16_at(d)?),
            SettingKind::OutputMode => Setting::OutputMode(OutputMode(u16_at(d)?)),
            SettingKind::OutputSettings => {
                let b: [u8; 4] = d.try_into().ok()?;
                Setting::OutputSettings(OutputSettings(u32::from_be_bytes(b)))
            }
            SettingKind::OutputSkipFactor => Setting::OutputSkipFactor(u16_at(d)?),
            SettingKind::Baudrate => match d {
                [code] => Setting::Baudrate(*code),
                _ => return None,
            },
            SettingKind::OutputConfiguration => {
                if d.len() % 4 != 0 {
                    return None;
                }
                Setting::OutputConfiguration(OutputConfiguration(d))
            }
        })
    }

    fn write(&self, out: &mut Vec<u8>) {
        match self {
            Setting::Period(v)
            | Setting::OutputSkipFactor(v)
            | Setting::OutputMode(OutputMode(v)) => out.extend_from_slice(&v.to_be_bytes()),
            Setting::OutputSettings(OutputSettings(v)) => out.extend_from_slice(&v.to_be_bytes()),
            Setting::Baudrate(code) => out.push(*code),
            Setting::OutputConfiguration(c) => out.extend_from_slice(c.0),
        }
    }
}

/// MTData2 output configuration as on the wire: 4 bytes per entry (data id, frequency).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct OutputConfiguration<'a>(pub &'a [u8]);

impl<'a> OutputConfiguration<'a> {
    pub fn entries(&self) -> impl Iterator<Item = (u16, u16)> + 'a {
        self.0.chunks_exact(4).map(|c| {
            (
                u16::from_be_bytes([c[0], c[1]]),
                u16::from_be_bytes([c[2], c[3]]),
            )
        })
    }
}

/// The device's configuration block (Configuration, 0x0D): 98 bytes of master settings and 20
/// bytes per device.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct DeviceConfiguration {
    pub master_device_id: u32,
    pub period: u16,
    pub skip_factor: u16,
    pub sync_in_mode: u16,
    pub sync_in_skip_factor: u16,
    pub sync_in_offset: u32,
    pub date: [u8; 8],
    pub time: [u8; 8],
    pub device_count: u16,
    pub device_id: u32,
    pub data_length: u16,
    pub output_mode: OutputMode,
    pub output_settings: OutputSettings,
}

impl DeviceConfiguration {
    pub const WIRE_SIZE: usize = 118;

    pub fn parse(d: &[u8]) -> Option<DeviceConfiguration> {
        if d.len() < Self::WIRE_SIZE {
            return None;
        }
        let u16_at = |i: usize| u16::from_be_bytes([d[i], d[i + 1]]);
        let u32_at = |i: usize| u32::from_be_bytes([d[i], d[i + 1], d[i + 2], d[i + 3]]);
        Some(DeviceConfiguration {
            master_device_id: u32_at(0),
            period: u16_at(4),
            skip_factor: u16_at(6),
            sync_in_mode: u16_at(8),
            sync_in_skip_factor: u16_at(10),
            sync_in_offset: u32_at(12),
            date: d[16..24].try_into().ok()?,
            time: d[24..32].try_into().ok()?,
            // 32..96: reserved, reserved for the client
            device_count: u16_at(96),
            device_id: u32_at(98),
            data_length: u16_at(102),
            output_mode: OutputMode(u16_at(104)),
            output_settings: OutputSettings(u32_at(106)),
            // 110..118: reserved
        })
    }

    pub fn write(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.master_device_id.to_be_bytes());
        out.extend_from_slice(&self.period.to_be_bytes());
        out.extend_from_slice(&self.skip_factor.to_be_bytes());
        out.extend_from_slice(&self.sync_in_mode.to_be_bytes());
        out.extend_from_slice(&self.sync_in_skip_factor.to_be_bytes());
        out.extend_from_slice(&self.sync_in_offset.to_be_bytes());
        out.extend_from_slice(&self.date);
        out.extend_from_slice(&self.time);
        out.extend_from_slice(&[0; 64]);
        out.extend_from_slice(&self.device_count.to_be_bytes());
        out.extend_from_slice(&self.device_id.to_be_bytes());
        out.extend_from_slice(&self.data_length.to_be_bytes());
        out.extend_from_slice(&self.output_mode.0.to_be_bytes());
        out.extend_from_slice(&self.output_settings.0.to_be_bytes());
        out.extend_from_slice(&[0; 8]);
    }
}

/// A typed Xbus message.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Message<'a> {
    WakeUp,
    WakeUpAck,
    GoToConfig,
    GoToConfigAck,
    GoToMeasurement,
    GoToMeasurementAck,
    Reset,
    ResetAck,
    ReqDid,
    DeviceId(u32),
    ReqFwRev,
    FirmwareRev {
        major: u8,
        minor: u8,
        revision: u8,
    },
    ReqProductCode,
    ProductCode(&'a str),
    ReqConfiguration,
    Configuration(DeviceConfiguration),
    /// Ask for a setting's current value (a Set message without data).
    Request(SettingKind),
    /// Set a setting.
    Set(Setting<'a>),
    /// Acknowledges a Set (no data).
    SetAck(SettingKind),
    /// Answers a Request with the value.
    Value(Setting<'a>),
    Error(ErrorCode),
    MtData(&'a [u8]),
    MtData2(&'a [u8]),
    /// Any other MID, or a known MID with a payload that does not fit it.
    Other {
        mid: u8,
        payload: &'a [u8],
    },
}

impl<'a> Message<'a> {
    /// Interprets a frame.
    pub fn parse(frame: &Frame<'a>) -> Message<'a> {
        let d = frame.payload;
        let m = frame.mid;
        let msg = match (m, d.len()) {
            (mid::WAKE_UP, 0) => Some(Message::WakeUp),
            (mid::WAKE_UP_ACK, 0) => Some(Message::WakeUpAck),
            (mid::GO_TO_CONFIG, 0) => Some(Message::GoToConfig),
            (0x31, 0) => Some(Message::GoToConfigAck),
            (mid::GO_TO_MEASUREMENT, 0) => Some(Message::GoToMeasurement),
            (0x11, 0) => Some(Message::GoToMeasurementAck),
            (mid::RESET, 0) => Some(Message::Reset),
            (0x41, 0) => Some(Message::ResetAck),
            (mid::REQ_DID, 0) => Some(Message::ReqDid),
            (mid::DEVICE_ID, 4) => Some(Message::DeviceId(u32::from_be_bytes([
                d[0], d[1], d[2], d[3],
            ]))),
            (mid::REQ_FW_REV, 0) => Some(Message::ReqFwRev),
            (mid::FIRMWARE_REV, 3..) => Some(Message::FirmwareRev {
                major: d[0],
                minor: d[1],
                revision: d[2],
            }),
            (mid::REQ_PRODUCT_CODE, 0) => Some(Message::ReqProductCode),
            (mid::PRODUCT_CODE, _) => std::str::from_utf8(d)
                .ok()
                .map(|s| Message::ProductCode(s.trim_end_matches(['\0', ' ']))),
            (mid::REQ_CONFIGURATION, 0) => Some(Message::ReqConfiguration),
            (mid::CONFIGURATION, _) => DeviceConfiguration::parse(d).map(Message::Configuration),
            (mid::ERROR, 1..) => Some(Message::Error(ErrorCode::from_code(d[0]))),
            (mid::MT_DATA, _) => Some(Message::MtData(d)),
            (mid::MT_DATA2, _) => Some(Message::MtData2(d)),
            _ => {
                if let Some(kind) = SettingKind::from_mid(m) {
                    if d.is_empty() {
                        Some(Message::Request(kind))
                    } else {
                        Setting::parse(kind, d).map(Message::Set)
                    }
                } else if let Some(kind) = m.checked_sub(1).and_then(SettingKind::from_mid) {
                    if d.is_empty() {
                        Some(Message::SetAck(kind))
                    } else {
                        Setting::parse(kind, d).map(Message::Value)
                    }
                } else {
                    None
                }
            }
        };
        msg.unwrap_or(Message::Other { mid: m, payload: d })
    }

    /// The message's MID.
    pub fn mid(&self) -> u8 {
        match self {
            Message::WakeUp => mid::WAKE_UP,
            Message::WakeUpAck => mid::WAKE_UP_ACK,
            Message::GoToConfig => mid::GO_TO_CONFIG,
            Message::GoToConfigAck => mid::GO_TO_CONFIG + 1,
            Message::GoToMeasurement => mid::GO_TO_MEASUREMENT,
            Message::GoToMeasurementAck => mid::GO_TO_MEASUREMENT + 1,
            Message::Reset => mid::RESET,
            Message::ResetAck => mid::RESET + 1,
            Message::ReqDid => mid::REQ_DID,
            Message::DeviceId(_) => mid::DEVICE_ID,
            Message::ReqFwRev => mid::REQ_FW_REV,
            Message::FirmwareRev { .. } => mid::FIRMWARE_REV,
            Message::ReqProductCode => mid::REQ_PRODUCT_CODE,
            Message::ProductCode(_) => mid::PRODUCT_CODE,
            Message::ReqConfiguration => mid::REQ_CONFIGURATION,
            Message::Configuration(_) => mid::CONFIGURATION,
            Message::Request(k) => k.mid(),
            Message::Set(s) => s.kind().mid(),
            Message::SetAck(k) => k.mid() + 1,
            Message::Value(s) => s.kind().mid() + 1,
            Message::Error(_) => mid::ERROR,
            Message::MtData(_) => mid::MT_DATA,
            Message::MtData2(_) => mid::MT_DATA2,
            Message::Other { mid, .. } => *mid,
        }
    }

    /// Appends the message as a frame from or to the master address.
    pub fn encode(&self, out: &mut Vec<u8>) -> Result<(), frame::EncodeError> {
        let mut payload = Vec::new();
        let data: &[u8] = match self {
            Message::DeviceId(id) => {
                payload.extend_from_slice(&id.to_be_bytes());
                &payload
            }
            Message::FirmwareRev {
                major,
                minor,
                revision,
            } => {
                payload.extend_from_slice(&[*major, *minor, *revision]);
                &payload
            }
            Message::ProductCode(code) => code.as_bytes(),
            Message::Configuration(c) => {
                c.write(&mut payload);
                &payload
            }
            Message::Set(s) | Message::Value(s) => {
                s.write(&mut payload);
                &payload
            }
            Message::Error(code) => {
                payload.push(code.code());
                &payload
            }
            Message::MtData(d) | Message::MtData2(d) | Message::Other { payload: d, .. } => d,
            _ => &[],
        };
        frame::encode(BID_MASTER, self.mid(), data, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::Decoder;

    fn round_trip(msg: Message<'_>) {
        let mut bytes = Vec::new();
        msg.encode(&mut bytes).unwrap();
        let mut d = Decoder::default();
        let mut seen = 0;
        d.decode(&bytes, |f| {
            assert_eq!(Message::parse(&f), msg);
            seen += 1;
        });
        assert_eq!(seen, 1, "{msg:?}");
    }

    #[test]
    fn every_control_message_round_trips() {
        let config = DeviceConfiguration {
            master_device_id: 0x0050_0123,
            period: 1152,
            skip_factor: 0,
            sync_in_mode: 0,
            sync_in_skip_factor: 0,
            sync_in_offset: 0,
            date: *b"20261213",
            time: *b"12000000",
            device_count: 1,
            device_id: 0x0050_0123,
            data_length: 18,
            output_mode: OutputMode(OutputMode::ORIENTATION),
            output_settings: OutputSettings(OutputSettings::SAMPLE_COUNTER),
        };
        let oc = [0x20, 0x10, 0x00, 0x64, 0x10, 0x20, 0xFF, 0xFF];
        for msg in [
            Message::WakeUp,
            Message::WakeUpAck,
            Message::GoToConfig,
            Message::GoToConfigAck,
            Message::GoToMeasurement,
            Message::GoToMeasurementAck,
            Message::Reset,
            Message::ResetAck,
            Message::ReqDid,
            Message::DeviceId(0x0050_0123),
            Message::ReqFwRev,
            Message::FirmwareRev {
                major: 2,
                minor: 3,
                revision: 1,
            },
            Message::ReqProductCode,
            Message::ProductCode("MT9-B"),
            Message::ReqConfiguration,
            Message::Configuration(config),
            Message::Request(SettingKind::Period),
            Message::Set(Setting::Period(1152)),
            Message::SetAck(SettingKind::Period),
            Message::Value(Setting::Period(225)),
            Message::Set(Setting::OutputMode(OutputMode(0x0006))),
            Message::Set(Setting::OutputSettings(OutputSettings(0x8000_0305))),
            Message::Value(Setting::OutputSkipFactor(3)),
            Message::Set(Setting::Baudrate(0x02)),
            Message::Set(Setting::OutputConfiguration(OutputConfiguration(&oc))),
            Message::SetAck(SettingKind::OutputConfiguration),
            Message::Error(ErrorCode::InvalidPeriod),
            Message::Error(ErrorCode::InitBusFailed(3)),
            Message::MtData(&[1, 2, 3]),
            Message::MtData2(&[0x10, 0x20, 0x02, 0x00, 0x01]),
            Message::Other {
                mid: 0x77,
                payload: &[9],
            },
        ] {
            round_trip(msg);
        }
    }

    #[test]
    fn error_0x04_is_byte_exact_and_named() {
        let mut bytes = Vec::new();
        Message::Error(ErrorCode::InvalidMessage)
            .encode(&mut bytes)
            .unwrap();
        assert_eq!(bytes, [0xFA, 0xFF, 0x42, 0x01, 0x04, 0xBA]);
        assert_eq!(
            ErrorCode::InvalidPeriod.to_string(),
            "0x03 (invalid sample period)"
        );
        for code in 0..=255u8 {
            assert_eq!(ErrorCode::from_code(code).code(), code);
        }
    }

    #[test]
    fn names_and_codes() {
        assert_eq!(mid_name(0x31), "GoToConfigAck");
        assert_eq!(mid_name(0x36), "MTData2");
        assert_eq!(mid_name(0xD3), "SetOutputSettingsAck");
        assert_eq!(baud_from_code(0x02), Some(115_200));
        assert_eq!(baud_code(460_800), Some(0x00));
        let s = OutputSettings(0)
            .with_orientation_mode(OrientationMode::Matrix)
            .with_data_format(DataFormat::Fixed1632);
        assert_eq!(s.orientation_mode(), OrientationMode::Matrix);
        assert_eq!(s.data_format(), DataFormat::Fixed1632);
        assert_eq!(s.0, 0x0208);
    }

    #[test]
    fn config_output_configuration_entries() {
        let oc = OutputConfiguration(&[0x20, 0x10, 0x00, 0x64, 0x10, 0x20, 0xFF, 0xFF]);
        assert_eq!(
            oc.entries().collect::<Vec<_>>(),
            vec![(0x2010, 100), (0x1020, 0xFFFF)]
        );
    }
}
