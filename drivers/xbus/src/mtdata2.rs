//! MTData2 (MID 0x36): self-describing data items `ID (u16) SIZE (u8) DATA`.
//!
//! An item id holds the data type (bits 4–15), the coordinate frame (bits 2–3: ENU, NED, NWU) and
//! the precision (bits 0–1: float32, fixed 12.20, fixed 16.32, float64). Unknown ids and items
//! whose size does not fit their id are skipped and counted, never fatal; a truncated item ends
//! the message and is counted as malformed.

use crate::data::{read_values, write_values, CoordinateFrame, DataPacket, UtcTime};
use crate::message::DataFormat;
use crate::mtdata::column_to_row_major;

/// Data type ids (the id with the coordinate and precision bits cleared).
pub mod id {
    pub const TEMPERATURE: u16 = 0x0810;
    pub const UTC_TIME: u16 = 0x1010;
    pub const PACKET_COUNTER: u16 = 0x1020;
    pub const ITOW: u16 = 0x1030;
    pub const GPS_AGE: u16 = 0x1040;
    pub const PRESSURE_AGE: u16 = 0x1050;
    pub const SAMPLE_TIME_FINE: u16 = 0x1060;
    pub const SAMPLE_TIME_COARSE: u16 = 0x1070;
    pub const FRAME_RANGE: u16 = 0x1080;
    pub const PACKET_COUNTER8: u16 = 0x1090;
    pub const SAMPLE_TIME64: u16 = 0x10A0;
    pub const QUATERNION: u16 = 0x2010;
    pub const ROTATION_MATRIX: u16 = 0x2020;
    pub const EULER_ANGLES: u16 = 0x2030;
    pub const BARO_PRESSURE: u16 = 0x3010;
    pub const DELTA_V: u16 = 0x4010;
    pub const ACCELERATION: u16 = 0x4020;
    pub const FREE_ACCELERATION: u16 = 0x4030;
    pub const ACCELERATION_HR: u16 = 0x4040;
    pub const ALTITUDE_MSL: u16 = 0x5010;
    pub const ALTITUDE_ELLIPSOID: u16 = 0x5020;
    pub const POSITION_ECEF: u16 = 0x5030;
    pub const LAT_LON: u16 = 0x5040;
    pub const GNSS_PVT_DATA: u16 = 0x7010;
    pub const GNSS_SAT_INFO: u16 = 0x7020;
    pub const GNSS_PVT_PULSE: u16 = 0x7030;
    pub const RATE_OF_TURN: u16 = 0x8020;
    pub const DELTA_Q: u16 = 0x8030;
    pub const RATE_OF_TURN_HR: u16 = 0x8040;
    pub const RAW_ACC_GYR_MAG_TEMP: u16 = 0xA010;
    pub const RAW_GYRO_TEMP: u16 = 0xA020;
    pub const RAW_ACC: u16 = 0xA030;
    pub const RAW_GYR: u16 = 0xA040;
    pub const RAW_MAG: u16 = 0xA050;
    pub const RAW_DELTA_Q: u16 = 0xA060;
    pub const RAW_DELTA_V: u16 = 0xA070;
    pub const RAW_BLOB: u16 = 0xA080;
    pub const MAGNETIC_FIELD: u16 = 0xC020;
    pub const VELOCITY_XYZ: u16 = 0xD010;
    pub const STATUS_BYTE: u16 = 0xE010;
    pub const STATUS_WORD: u16 = 0xE020;
    pub const RSSI: u16 = 0xE040;
    pub const DEVICE_ID: u16 = 0xE080;
    pub const LOCATION_ID: u16 = 0xE090;

    /// Ids this decoder knows but does not decode into [`crate::DataPacket`] (GNSS blocks, raw
    /// sensor blobs, ages): skipped without counting them as unknown.
    pub const RECOGNISED: [u16; 15] = [
        GPS_AGE,
        PRESSURE_AGE,
        SAMPLE_TIME64,
        ALTITUDE_MSL,
        GNSS_PVT_DATA,
        GNSS_SAT_INFO,
        GNSS_PVT_PULSE,
        RAW_GYRO_TEMP,
        RAW_ACC,
        RAW_GYR,
        RAW_MAG,
        RAW_DELTA_Q,
        RAW_DELTA_V,
        RAW_BLOB,
        0x0000,
    ];
}

const TYPE_MASK: u16 = 0xFFF0;

/// Decodes an MTData2 payload. Never fails: what cannot be read is counted in the packet.
pub fn decode(mut d: &[u8]) -> DataPacket {
    let mut p = DataPacket::default();
    while !d.is_empty() {
        if d.len() < 3 {
            p.malformed_items += 1;
            break;
        }
        let data_id = u16::from_be_bytes([d[0], d[1]]);
        let size = d[2] as usize;
        if d.len() < 3 + size {
            p.malformed_items += 1;
            break;
        }
        let item = &d[3..3 + size];
        d = &d[3 + size..];
        if !decode_item(&mut p, data_id, item) {
            p.malformed_items += 1;
        }
    }
    p
}

/// Decodes one item into `p`; false when its size does not fit its id.
fn decode_item(p: &mut DataPacket, data_id: u16, b: &[u8]) -> bool {
    let f = DataFormat::from_code(data_id as u8);
    let frame = CoordinateFrame::from_data_id(data_id);
    // Reads exactly n values of the item's precision.
    fn vals<const N: usize>(b: &[u8], f: DataFormat) -> Option<[f64; N]> {
        (b.len() == N * f.size())
            .then(|| read_values::<N>(b, f))
            .flatten()
    }
    let u16_of = |b: &[u8]| (b.len() == 2).then(|| u16::from_be_bytes([b[0], b[1]]));
    let u32_of = |b: &[u8]| (b.len() == 4).then(|| u32::from_be_bytes([b[0], b[1], b[2], b[3]]));
    let u8_of = |b: &[u8]| (b.len() == 1).then(|| b[0]);
    macro_rules! set {
        ($field:ident, $value:expr) => {{
            let value = $value;
            let ok = value.is_some();
            if ok {
                p.$field = value;
            }
            ok
        }};
    }
    match data_id & TYPE_MASK {
        id::TEMPERATURE => set!(temperature, vals::<1>(b, f).map(|[t]| t)),
        id::UTC_TIME => set!(utc_time, UtcTime::parse(b)),
        id::PACKET_COUNTER => set!(packet_counter, u16_of(b)),
        id::PACKET_COUNTER8 => set!(packet_counter8, u8_of(b)),
        id::ITOW => set!(itow, u32_of(b)),
        id::SAMPLE_TIME_FINE => set!(sample_time_fine, u32_of(b)),
        id::SAMPLE_TIME_COARSE => set!(sample_time_coarse, u32_of(b)),
        id::FRAME_RANGE => set!(
            frame_range,
            (b.len() == 4).then(|| [
                u16::from_be_bytes([b[0], b[1]]),
                u16::from_be_bytes([b[2], b[3]])
            ])
        ),
        id::QUATERNION | id::ROTATION_MATRIX | id::EULER_ANGLES => {
            let ok = match data_id & TYPE_MASK {
                id::QUATERNION => set!(quaternion, vals::<4>(b, f)),
                id::ROTATION_MATRIX => {
                    set!(rotation_matrix, vals::<9>(b, f).map(column_to_row_major))
                }
                _ => set!(euler_deg, vals::<3>(b, f)),
            };
            if ok {
                p.orientation_frame = Some(frame);
            }
            ok
        }
        id::BARO_PRESSURE => set!(baro_pressure, u32_of(b)),
        id::DELTA_V => set!(delta_v, vals::<3>(b, f)),
        id::ACCELERATION => set!(acceleration, vals::<3>(b, f)),
        id::FREE_ACCELERATION => set!(free_acceleration, vals::<3>(b, f)),
        id::ACCELERATION_HR => set!(acceleration_hr, vals::<3>(b, f)),
        id::ALTITUDE_ELLIPSOID => set!(altitude_ellipsoid, vals::<1>(b, f).map(|[a]| a)),
        id::POSITION_ECEF => set!(position_ecef, vals::<3>(b, f)),
        id::LAT_LON => set!(lat_lon, vals::<2>(b, f)),
        id::RATE_OF_TURN => set!(rate_of_turn, vals::<3>(b, f)),
        id::DELTA_Q => set!(delta_q, vals::<4>(b, f)),
        id::RATE_OF_TURN_HR => set!(rate_of_turn_hr, vals::<3>(b, f)),
        id::RAW_ACC_GYR_MAG_TEMP => set!(
            raw_inertial,
            (b.len() == 20).then(|| {
                let mut raw = [0u16; 10];
                for (i, r) in raw.iter_mut().enumerate() {
                    *r = u16::from_be_bytes([b[2 * i], b[2 * i + 1]]);
                }
                raw
            })
        ),
        id::MAGNETIC_FIELD => set!(magnetic_field, vals::<3>(b, f)),
        id::VELOCITY_XYZ => set!(velocity, vals::<3>(b, f)),
        id::STATUS_BYTE => set!(status_byte, u8_of(b)),
        id::STATUS_WORD => set!(status_word, u32_of(b)),
        id::RSSI => set!(rssi, u8_of(b).map(|r| r as i8)),
        id::DEVICE_ID => set!(device_id, u32_of(b)),
        id::LOCATION_ID => set!(location_id, u16_of(b)),
        other if id::RECOGNISED.contains(&other) => true,
        _ => {
            p.unknown_items += 1;
            true
        }
    }
}

/// Builds MTData2 payloads item by item (the emulator's and the tests' side).
#[derive(Debug, Default)]
pub struct Mtdata2Writer {
    pub payload: Vec<u8>,
}

impl Mtdata2Writer {
    pub fn clear(&mut self) {
        self.payload.clear();
    }

    /// An item of raw bytes.
    pub fn raw(&mut self, data_id: u16, data: &[u8]) -> &mut Self {
        self.payload.extend_from_slice(&data_id.to_be_bytes());
        self.payload.push(data.len() as u8);
        self.payload.extend_from_slice(data);
        self
    }

    /// An item of values in `format` and `frame` (the id's low bits are set from both).
    pub fn values(
        &mut self,
        type_id: u16,
        frame: CoordinateFrame,
        format: DataFormat,
        values: &[f64],
    ) -> &mut Self {
        let data_id = (type_id & TYPE_MASK) | frame.data_id_bits() | format.code() as u16;
        self.payload.extend_from_slice(&data_id.to_be_bytes());
        self.payload.push((values.len() * format.size()) as u8);
        write_values(values, format, &mut self.payload);
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    #[test]
    fn items_decode_by_name_with_precision_and_frame() {
        let q = UnitQuaternion::from_euler_angles(0.2, 0.1, -0.4);
        let m = q.to_rotation_matrix();
        // Column-major on the wire.
        let columns: Vec<f64> = m.matrix().iter().copied().collect();
        let mut w = Mtdata2Writer::default();
        w.raw(id::PACKET_COUNTER, &513u16.to_be_bytes())
            .raw(id::SAMPLE_TIME_FINE, &123_456u32.to_be_bytes())
            .raw(id::SAMPLE_TIME_COARSE, &12u32.to_be_bytes())
            .values(
                id::QUATERNION,
                CoordinateFrame::Enu,
                DataFormat::Fixed1632,
                &[q.w, q.i, q.j, q.k],
            )
            .values(
                id::ROTATION_MATRIX,
                CoordinateFrame::Enu,
                DataFormat::Float64,
                &columns,
            )
            .values(
                id::EULER_ANGLES,
                CoordinateFrame::Enu,
                DataFormat::Float32,
                &[1.0, 2.0, 3.0],
            )
            .values(
                id::DELTA_Q,
                CoordinateFrame::Enu,
                DataFormat::Float32,
                &[1.0, 0.0, 0.0, 0.0],
            )
            .values(
                id::ACCELERATION,
                CoordinateFrame::Enu,
                DataFormat::Fixed1220,
                &[0.0, 0.0, 9.81],
            )
            .values(
                id::DELTA_V,
                CoordinateFrame::Enu,
                DataFormat::Float32,
                &[0.1, 0.0, 0.0],
            )
            .values(
                id::RATE_OF_TURN,
                CoordinateFrame::Enu,
                DataFormat::Float32,
                &[0.0, 0.5, 0.0],
            )
            .values(
                id::MAGNETIC_FIELD,
                CoordinateFrame::Enu,
                DataFormat::Float32,
                &[0.3, 0.0, -0.6],
            )
            .values(
                id::TEMPERATURE,
                CoordinateFrame::Enu,
                DataFormat::Float32,
                &[31.5],
            )
            .raw(id::STATUS_BYTE, &[3])
            .raw(id::STATUS_WORD, &0x0000_0107u32.to_be_bytes())
            .raw(0x7777, &[1, 2, 3])
            .raw(id::GNSS_PVT_DATA, &[0; 94]);
        let p = decode(&w.payload);
        assert_eq!(p.packet_counter, Some(513));
        assert_eq!(p.sample_time_fine, Some(123_456));
        assert_eq!(p.sample_time_coarse, Some(12));
        assert_eq!(p.euler_deg, Some([1.0, 2.0, 3.0]));
        assert_eq!(p.delta_q, Some([1.0, 0.0, 0.0, 0.0]));
        assert!((p.acceleration.unwrap()[2] - 9.81).abs() < 1e-6);
        assert_eq!(p.temperature, Some(31.5));
        assert_eq!(p.status_byte, Some(3));
        assert_eq!(p.status_word, Some(0x107));
        assert_eq!(p.orientation_frame, Some(CoordinateFrame::Enu));
        assert_eq!(p.unknown_items, 1);
        assert_eq!(p.malformed_items, 0);
        let m_back = p.rotation_matrix.unwrap();
        let row_major: Vec<f64> = m.matrix().transpose().iter().copied().collect();
        for (a, b) in m_back.iter().zip(&row_major) {
            assert!((a - b).abs() < 1e-12);
        }
        let wq = p.quaternion.unwrap();
        assert!((wq[0] - q.w).abs() < 1e-9 && (wq[3] - q.k).abs() < 1e-9);
    }

    #[test]
    fn bad_sizes_and_truncation_are_counted_not_fatal() {
        let mut w = Mtdata2Writer::default();
        w.raw(id::PACKET_COUNTER, &[1, 2, 3])
            .values(
                id::QUATERNION,
                CoordinateFrame::Nwu,
                DataFormat::Float32,
                &[1.0, 0.0, 0.0],
            )
            .raw(id::STATUS_BYTE, &[9]);
        let mut payload = w.payload.clone();
        payload.extend_from_slice(&[0x10, 0x20, 0x05, 0x00]);
        let p = decode(&payload);
        assert_eq!(p.packet_counter, None);
        assert_eq!(p.quaternion, None);
        assert_eq!(p.status_byte, Some(9));
        assert_eq!(p.malformed_items, 3);
    }
}
