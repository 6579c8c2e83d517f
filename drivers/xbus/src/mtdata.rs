//! Legacy MTData (MID 0x32): the MT9-B's data message.
//!
//! Its payload has no item ids: which blocks it holds, and how they are encoded, follow from the
//! output mode and output settings the device was configured with. Blocks appear in this order:
//! raw inertial (10 × u16), raw GPS (44 bytes), temperature, calibrated acc / gyr / mag (each can be
//! disabled), orientation (quaternion 4, Euler 3 or matrix 9 values), auxiliary (AIN1, AIN2 as
//! u16, each can be disabled), position (3), velocity (3), status (1 byte), sample counter (u16),
//! UTC time (12 bytes). Values are float32, fixed 12.20, fixed 16.32 or float64.

use crate::data::{read_values, write_values, CoordinateFrame, DataPacket, UtcTime};
use crate::message::{OrientationMode, OutputMode, OutputSettings};

const RAW_GPS_SIZE: usize = 44;

/// An MTData payload that does not fit the configured layout.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("MTData payload of {actual} bytes, but the configured output mode 0x{mode:04X} and settings 0x{settings:08X} give {expected}")]
pub struct LayoutMismatch {
    pub actual: usize,
    pub expected: usize,
    pub mode: u16,
    pub settings: u32,
}

/// The MTData block layout for one output configuration.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MtDataLayout {
    pub mode: OutputMode,
    pub settings: OutputSettings,
}

impl MtDataLayout {
    pub fn new(mode: OutputMode, settings: OutputSettings) -> MtDataLayout {
        MtDataLayout { mode, settings }
    }

    fn orientation_values(&self) -> usize {
        match self.settings.orientation_mode() {
            OrientationMode::Quaternion => 4,
            OrientationMode::Euler => 3,
            OrientationMode::Matrix => 9,
        }
    }

    fn calibrated_blocks(&self) -> [bool; 3] {
        let s = self.settings;
        [
            !s.has(OutputSettings::NO_ACCELERATION),
            !s.has(OutputSettings::NO_RATE_OF_TURN),
            !s.has(OutputSettings::NO_MAGNETIC_FIELD),
        ]
    }

    /// The payload length this layout gives (the device's DataLength).
    pub fn payload_len(&self) -> usize {
        let (m, s) = (self.mode, self.settings);
        let v = s.data_format().size();
        let mut n = 0;
        if m.has(OutputMode::RAW_INERTIAL) {
            n += 20;
        }
        if m.has(OutputMode::RAW_GPS) {
            n += RAW_GPS_SIZE;
        }
        if m.has(OutputMode::TEMPERATURE) {
            n += v;
        }
        if m.has(OutputMode::CALIBRATED) {
            n += self.calibrated_blocks().iter().filter(|&&b| b).count() * 3 * v;
        }
        if m.has(OutputMode::ORIENTATION) {
            n += self.orientation_values() * v;
        }
        if m.has(OutputMode::AUXILIARY) {
            n += 2
                * (!s.has(OutputSettings::NO_AIN1) as usize
                    + !s.has(OutputSettings::NO_AIN2) as usize);
        }
        if m.has(OutputMode::POSITION) {
            n += 3 * v;
        }
        if m.has(OutputMode::VELOCITY) {
            n += 3 * v;
        }
        if m.has(OutputMode::STATUS) {
            n += 1;
        }
        if s.has(OutputSettings::SAMPLE_COUNTER) {
            n += 2;
        }
        if s.has(OutputSettings::UTC_TIME) {
            n += UtcTime::WIRE_SIZE;
        }
        n
    }

    /// Decodes a payload. The layout's length is checked first, so every block read is in bounds.
    pub fn decode(&self, d: &[u8]) -> Result<DataPacket, LayoutMismatch> {
        let expected = self.payload_len();
        if d.len() != expected {
            return Err(LayoutMismatch {
                actual: d.len(),
                expected,
                mode: self.mode.0,
                settings: self.settings.0,
            });
        }
        let (m, s) = (self.mode, self.settings);
        let f = s.data_format();
        let v = f.size();
        let mut p = DataPacket::default();
        let mut at = 0;
        let mut take = |n: usize| {
            let block = &d[at..at + n];
            at += n;
            block
        };
        if m.has(OutputMode::RAW_INERTIAL) {
            let b = take(20);
            let mut raw = [0u16; 10];
            for (i, r) in raw.iter_mut().enumerate() {
                *r = u16::from_be_bytes([b[2 * i], b[2 * i + 1]]);
            }
            p.raw_inertial = Some(raw);
        }
        if m.has(OutputMode::RAW_GPS) {
            take(RAW_GPS_SIZE);
        }
        if m.has(OutputMode::TEMPERATURE) {
            p.temperature = read_values::<1>(take(v), f).map(|[t]| t);
        }
        if m.has(OutputMode::CALIBRATED) {
            let [acc, gyr, mag] = self.calibrated_blocks();
            if acc {
                p.acceleration = read_values(take(3 * v), f);
            }
            if gyr {
                p.rate_of_turn = read_values(take(3 * v), f);
            }
            if mag {
                p.magnetic_field = read_values(take(3 * v), f);
            }
        }
        if m.has(OutputMode::ORIENTATION) {
            let b = take(self.orientation_values() * v);
            match s.orientation_mode() {
                OrientationMode::Quaternion => p.quaternion = read_values(b, f),
                OrientationMode::Euler => p.euler_deg = read_values(b, f),
                OrientationMode::Matrix => {
                    // Elements a..i arrive column by column: R_GS = [[a,d,g],[b,e,h],[c,f,i]].
                    p.rotation_matrix = read_values::<9>(b, f).map(column_to_row_major);
                }
            }
            p.orientation_frame = Some(if s.has(OutputSettings::COORDINATES_NED) {
                CoordinateFrame::Ned
            } else {
                CoordinateFrame::Nwu
            });
        }
        if m.has(OutputMode::AUXILIARY) {
            if !s.has(OutputSettings::NO_AIN1) {
                let b = take(2);
                p.analog_in1 = Some(u16::from_be_bytes([b[0], b[1]]));
            }
            if !s.has(OutputSettings::NO_AIN2) {
                let b = take(2);
                p.analog_in2 = Some(u16::from_be_bytes([b[0], b[1]]));
            }
        }
        if m.has(OutputMode::POSITION) {
            p.position = read_values(take(3 * v), f);
        }
        if m.has(OutputMode::VELOCITY) {
            p.velocity = read_values(take(3 * v), f);
        }
        if m.has(OutputMode::STATUS) {
            p.status_byte = Some(take(1)[0]);
        }
        if s.has(OutputSettings::SAMPLE_COUNTER) {
            let b = take(2);
            p.packet_counter = Some(u16::from_be_bytes([b[0], b[1]]));
        }
        if s.has(OutputSettings::UTC_TIME) {
            p.utc_time = UtcTime::parse(take(UtcTime::WIRE_SIZE));
        }
        Ok(p)
    }

    /// Encodes a packet in this layout (the emulator's side). Blocks the layout holds but the
    /// packet lacks are written as zeros, so the length always matches.
    pub fn encode(&self, p: &DataPacket, out: &mut Vec<u8>) {
        let (m, s) = (self.mode, self.settings);
        let f = s.data_format();
        let start = out.len();
        if m.has(OutputMode::RAW_INERTIAL) {
            for r in p.raw_inertial.unwrap_or_default() {
                out.extend_from_slice(&r.to_be_bytes());
            }
        }
        if m.has(OutputMode::RAW_GPS) {
            out.extend_from_slice(&[0; RAW_GPS_SIZE]);
        }
        if m.has(OutputMode::TEMPERATURE) {
            write_values(&[p.temperature.unwrap_or_default()], f, out);
        }
        if m.has(OutputMode::CALIBRATED) {
            let [acc, gyr, mag] = self.calibrated_blocks();
            for (on, block) in [
                (acc, p.acceleration),
                (gyr, p.rate_of_turn),
                (mag, p.magnetic_field),
            ] {
                if on {
                    write_values(&block.unwrap_or_default(), f, out);
                }
            }
        }
        if m.has(OutputMode::ORIENTATION) {
            match s.orientation_mode() {
                OrientationMode::Quaternion => {
                    write_values(&p.quaternion.unwrap_or([1.0, 0.0, 0.0, 0.0]), f, out)
                }
                OrientationMode::Euler => write_values(&p.euler_deg.unwrap_or_default(), f, out),
                OrientationMode::Matrix => {
                    let identity = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
                    // Row-major is its own inverse under this transpose.
                    let columns = column_to_row_major(p.rotation_matrix.unwrap_or(identity));
                    write_values(&columns, f, out)
                }
            }
        }
        if m.has(OutputMode::AUXILIARY) {
            if !s.has(OutputSettings::NO_AIN1) {
                out.extend_from_slice(&p.analog_in1.unwrap_or_default().to_be_bytes());
            }
            if !s.has(OutputSettings::NO_AIN2) {
                out.extend_from_slice(&p.analog_in2.unwrap_or_default().to_be_bytes());
            }
        }
        if m.has(OutputMode::POSITION) {
            write_values(&p.position.unwrap_or_default(), f, out);
        }
        if m.has(OutputMode::VELOCITY) {
            write_values(&p.velocity.unwrap_or_default(), f, out);
        }
        if m.has(OutputMode::STATUS) {
            out.push(p.status_byte.unwrap_or_default());
        }
        if s.has(OutputSettings::SAMPLE_COUNTER) {
            out.extend_from_slice(&p.packet_counter.unwrap_or_default().to_be_bytes());
        }
        if s.has(OutputSettings::UTC_TIME) {
            match p.utc_time {
                Some(t) => t.write(out),
                None => out.extend_from_slice(&[0; UtcTime::WIRE_SIZE]),
            }
        }
        debug_assert_eq!(out.len() - start, self.payload_len());
    }
}

/// Transposes a 3×3 matrix held as 9 values (column-major ↔ row-major).
pub(crate) fn column_to_row_major(c: [f64; 9]) -> [f64; 9] {
    [c[0], c[3], c[6], c[1], c[4], c[7], c[2], c[5], c[8]]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::Decoder;
    use crate::message::{DataFormat, Message};

    #[test]
    fn byte_exact_quaternion_with_counter() {
        let bytes = [
            0xFA, 0xFF, 0x32, 0x12, 0x3F, 0x80, 0x00, 0x00, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
            0x00, 0x01, 0xFD,
        ];
        let layout = MtDataLayout::new(
            OutputMode(OutputMode::ORIENTATION),
            OutputSettings(OutputSettings::SAMPLE_COUNTER),
        );
        let mut decoder = Decoder::default();
        let mut packets = Vec::new();
        decoder.decode(&bytes, |f| match Message::parse(&f) {
            Message::MtData(d) => packets.push(layout.decode(d).unwrap()),
            other => panic!("{other:?}"),
        });
        assert_eq!(packets.len(), 1);
        assert_eq!(packets[0].quaternion, Some([1.0, 0.0, 0.0, 0.0]));
        assert_eq!(packets[0].packet_counter, Some(1));

        let mut payload = Vec::new();
        layout.encode(&packets[0], &mut payload);
        let mut frame = Vec::new();
        Message::MtData(&payload).encode(&mut frame).unwrap();
        assert_eq!(frame, bytes);
    }

    #[test]
    fn every_block_and_format_round_trips() {
        let everything = OutputMode(
            OutputMode::RAW_INERTIAL
                | OutputMode::TEMPERATURE
                | OutputMode::CALIBRATED
                | OutputMode::ORIENTATION
                | OutputMode::AUXILIARY
                | OutputMode::POSITION
                | OutputMode::VELOCITY
                | OutputMode::STATUS,
        );
        let packet = DataPacket {
            raw_inertial: Some([1, 2, 3, 4, 5, 6, 7, 8, 9, 10]),
            temperature: Some(24.5),
            acceleration: Some([0.1, -0.2, 9.81]),
            rate_of_turn: Some([0.01, 0.02, -0.03]),
            magnetic_field: Some([0.5, -0.1, 0.8]),
            quaternion: Some([0.5, 0.5, -0.5, 0.5]),
            euler_deg: Some([10.0, -20.0, 170.0]),
            rotation_matrix: Some([0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
            analog_in1: Some(1000),
            analog_in2: Some(2000),
            position: Some([52.2, 0.12, 15.0]),
            velocity: Some([0.0, 1.0, -1.0]),
            status_byte: Some(0x05),
            packet_counter: Some(65535),
            utc_time: Some(UtcTime {
                nanoseconds: 5,
                year: 2026,
                month: 12,
                day: 13,
                hour: 17,
                minute: 0,
                second: 1,
                flags: 7,
            }),
            ..Default::default()
        };
        for format in [
            DataFormat::Float32,
            DataFormat::Fixed1220,
            DataFormat::Fixed1632,
            DataFormat::Float64,
        ] {
            for mode in [
                OrientationMode::Quaternion,
                OrientationMode::Euler,
                OrientationMode::Matrix,
            ] {
                let settings =
                    OutputSettings(OutputSettings::SAMPLE_COUNTER | OutputSettings::UTC_TIME)
                        .with_data_format(format)
                        .with_orientation_mode(mode);
                let layout = MtDataLayout::new(everything, settings);
                let mut payload = Vec::new();
                layout.encode(&packet, &mut payload);
                assert_eq!(payload.len(), layout.payload_len());
                let back = layout.decode(&payload).unwrap();
                assert_eq!(back.packet_counter, packet.packet_counter);
                assert_eq!(back.raw_inertial, packet.raw_inertial);
                assert_eq!(back.utc_time, packet.utc_time);
                assert_eq!(back.status_byte, Some(5));
                assert_eq!(back.analog_in2, Some(2000));
                let q = back.orientation().unwrap();
                let want = match mode {
                    OrientationMode::Quaternion => DataPacket {
                        quaternion: packet.quaternion,
                        ..Default::default()
                    },
                    OrientationMode::Euler => DataPacket {
                        euler_deg: packet.euler_deg,
                        ..Default::default()
                    },
                    OrientationMode::Matrix => DataPacket {
                        rotation_matrix: packet.rotation_matrix,
                        ..Default::default()
                    },
                }
                .orientation()
                .unwrap();
                assert!(q.angle_to(&want) < 1e-5, "{format:?} {mode:?}");
                let t = back.temperature.unwrap();
                assert!((t - 24.5).abs() < 1e-5);
                assert!((back.position.unwrap()[0] - 52.2).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn disabled_sensors_and_aux_shrink_the_layout() {
        let mode = OutputMode(OutputMode::CALIBRATED | OutputMode::AUXILIARY);
        let full = MtDataLayout::new(mode, OutputSettings(0));
        let lean = MtDataLayout::new(
            mode,
            OutputSettings(
                OutputSettings::NO_ACCELERATION
                    | OutputSettings::NO_MAGNETIC_FIELD
                    | OutputSettings::NO_AIN1,
            ),
        );
        assert_eq!(full.payload_len(), 36 + 4);
        assert_eq!(lean.payload_len(), 12 + 2);
        let packet = DataPacket {
            rate_of_turn: Some([1.0, 2.0, 3.0]),
            analog_in2: Some(7),
            ..Default::default()
        };
        let mut payload = Vec::new();
        lean.encode(&packet, &mut payload);
        let back = lean.decode(&payload).unwrap();
        assert_eq!(back.acceleration, None);
        assert_eq!(back.rate_of_turn, Some([1.0, 2.0, 3.0]));
        assert_eq!(back.analog_in1, None);
        assert_eq!(back.analog_in2, Some(7));
        let err = full.decode(&payload).unwrap_err();
        assert_eq!((err.actual, err.expected), (14, 40));
    }
}
