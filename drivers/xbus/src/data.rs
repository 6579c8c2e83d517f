//! The decoded content of a data message, shared by MTData and MTData2, and its orientation.
//!
//! Owns [`DataPacket`] (every item either data message can carry, by name), the number formats of
//! the wire (float32, fixed 12.20, fixed 16.32, float64) and the conversion of every orientation
//! representation to one unit quaternion q_GS in the design's global frame G (x magnetic north,
//! y west, z up: Xsens' NWU).

use crate::message::DataFormat;
use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};
use serde::Serialize;

/// Global frame an orientation or vector item is expressed in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "UPPERCASE")]
pub enum CoordinateFrame {
    /// x north, y west, z up: the legacy MT default and the design's G.
    #[default]
    Nwu,
    /// x east, y north, z up: the MTData2 default.
    Enu,
    /// x north, y east, z down.
    Ned,
}

impl CoordinateFrame {
    /// From the MTData2 data-id coordinate bits (bits 2–3).
    pub fn from_data_id(id: u16) -> CoordinateFrame {
        match id & 0x000C {
            0x0004 => CoordinateFrame::Ned,
            0x0008 => CoordinateFrame::Nwu,
            _ => CoordinateFrame::Enu,
        }
    }

    pub fn data_id_bits(self) -> u16 {
        match self {
            CoordinateFrame::Enu => 0,
            CoordinateFrame::Ned => 0x0004,
            CoordinateFrame::Nwu => 0x0008,
        }
    }
}

/// UTC time item (12 bytes on the wire).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct UtcTime {
    pub nanoseconds: u32,
    pub year: u16,
    pub month: u8,
    pub day: u8,
    pub hour: u8,
    pub minute: u8,
    pub second: u8,
    pub flags: u8,
}

impl UtcTime {
    pub const WIRE_SIZE: usize = 12;

    pub fn parse(d: &[u8]) -> Option<UtcTime> {
        (d.len() == Self::WIRE_SIZE).then(|| UtcTime {
            nanoseconds: u32::from_be_bytes([d[0], d[1], d[2], d[3]]),
            year: u16::from_be_bytes([d[4], d[5]]),
            month: d[6],
            day: d[7],
            hour: d[8],
            minute: d[9],
            second: d[10],
            flags: d[11],
        })
    }

    pub fn write(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.nanoseconds.to_be_bytes());
        out.extend_from_slice(&self.year.to_be_bytes());
        out.extend_from_slice(&[
            self.month,
            self.day,
            self.hour,
            self.minute,
            self.second,
            self.flags,
        ]);
    }
}

/// Everything a data message can carry. Items absent from the message are `None`.
#[serde_with::skip_serializing_none]
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct DataPacket {
    pub packet_counter: Option<u16>,
    pub packet_counter8: Option<u8>,
    pub sample_time_fine: Option<u32>,
    pub sample_time_coarse: Option<u32>,
    pub utc_time: Option<UtcTime>,
    pub itow: Option<u32>,
    pub frame_range: Option<[u16; 2]>,
    /// q_GS as sent, scalar first, in `orientation_frame`.
    pub quaternion: Option<[f64; 4]>,
    /// R_GS as sent, row-major, in `orientation_frame`.
    pub rotation_matrix: Option<[f64; 9]>,
    /// Roll, pitch, yaw in degrees (R_GS = Rz(yaw)·Ry(pitch)·Rx(roll)), in `orientation_frame`.
    pub euler_deg: Option<[f64; 3]>,
    pub orientation_frame: Option<CoordinateFrame>,
    pub delta_q: Option<[f64; 4]>,
    pub delta_v: Option<[f64; 3]>,
    pub acceleration: Option<[f64; 3]>,
    pub free_acceleration: Option<[f64; 3]>,
    pub acceleration_hr: Option<[f64; 3]>,
    pub rate_of_turn: Option<[f64; 3]>,
    pub rate_of_turn_hr: Option<[f64; 3]>,
    pub magnetic_field: Option<[f64; 3]>,
    pub temperature: Option<f64>,
    pub baro_pressure: Option<u32>,
    pub lat_lon: Option<[f64; 2]>,
    pub altitude_ellipsoid: Option<f64>,
    pub position_ecef: Option<[f64; 3]>,
    /// Legacy MTData position: latitude, longitude, altitude.
    pub position: Option<[f64; 3]>,
    pub velocity: Option<[f64; 3]>,
    pub status_byte: Option<u8>,
    pub status_word: Option<u32>,
    pub rssi: Option<i8>,
    pub device_id: Option<u32>,
    pub location_id: Option<u16>,
    /// Raw sensor readings: acc xyz, gyr xyz, mag xyz, temperature.
    pub raw_inertial: Option<[u16; 10]>,
    pub analog_in1: Option<u16>,
    pub analog_in2: Option<u16>,
    /// MTData2 items with an id this decoder does not know: skipped.
    #[serde(skip_serializing_if = "is_zero")]
    pub unknown_items: u16,
    /// MTData2 items with a known id but a size that does not fit it: skipped.
    #[serde(skip_serializing_if = "is_zero")]
    pub malformed_items: u16,
}

fn is_zero(n: &u16) -> bool {
    *n == 0
}

/// How far a quaternion's norm, or a matrix's orthogonality, may be off. Devices send normalised
/// values: the coarsest format (fixed 12.20) is off by ~2e-6. A looser bound would let through
/// corruptions that the 8-bit checksum misses (two bit flips that cancel in the sum).
const NORM_TOLERANCE: f64 = 1e-4;

/// Why an orientation could not be turned into q_GS.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum OrientationError {
    #[error("the data message carries no orientation")]
    Missing,
    #[error("the orientation is not a rotation (norm or orthogonality off by more than 1e-4)")]
    NotARotation,
}

impl DataPacket {
    /// The orientation as q_GS in the design's global frame (NWU), from whichever
    /// representation the message carries.
    pub fn orientation(&self) -> Result<UnitQuaternion<f64>, OrientationError> {
        let in_frame = if let Some([w, x, y, z]) = self.quaternion {
            let q = Quaternion::new(w, x, y, z);
            if (q.norm() - 1.0).abs() > NORM_TOLERANCE {
                return Err(OrientationError::NotARotation);
            }
            UnitQuaternion::from_quaternion(q)
        } else if let Some(m) = self.rotation_matrix {
            let m = Matrix3::from_row_slice(&m);
            let off = (m.transpose() * m - Matrix3::identity()).abs().max();
            if off > NORM_TOLERANCE || !m.iter().all(|v| v.is_finite()) {
                return Err(OrientationError::NotARotation);
            }
            UnitQuaternion::from_matrix(&m)
        } else if let Some([roll, pitch, yaw]) = self.euler_deg {
            if ![roll, pitch, yaw].iter().all(|v| v.is_finite()) {
                return Err(OrientationError::NotARotation);
            }
            UnitQuaternion::from_euler_angles(
                roll.to_radians(),
                pitch.to_radians(),
                yaw.to_radians(),
            )
        } else {
            return Err(OrientationError::Missing);
        };
        Ok(to_nwu(in_frame, self.orientation_frame.unwrap_or_default()))
    }
}

/// Re-expresses q_FS (orientation relative to global frame F) as q_GS with G = NWU.
///
/// ENU → NWU: G = Rz(−90°)·F. NED → NWU: G = Rx(180°)·F; in NED output Xsens also turns the
/// sensor frame by 180° about x (x forward, y right, z down), which is undone on the right.
pub fn to_nwu(q_fs: UnitQuaternion<f64>, frame: CoordinateFrame) -> UnitQuaternion<f64> {
    match frame {
        CoordinateFrame::Nwu => q_fs,
        CoordinateFrame::Enu => {
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -std::f64::consts::FRAC_PI_2) * q_fs
        }
        CoordinateFrame::Ned => {
            let flip = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
            flip * q_fs * flip
        }
    }
}

/// The inverse of [`to_nwu`]: q_GS (NWU) expressed in frame `frame`.
pub fn from_nwu(q_gs: UnitQuaternion<f64>, frame: CoordinateFrame) -> UnitQuaternion<f64> {
    match frame {
        CoordinateFrame::Nwu => q_gs,
        CoordinateFrame::Enu => {
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2) * q_gs
        }
        CoordinateFrame::Ned => to_nwu(q_gs, CoordinateFrame::Ned),
    }
}

/// Reads `N` values of `format` from the front of `d`; `None` when `d` is too short.
pub fn read_values<const N: usize>(d: &[u8], format: DataFormat) -> Option<[f64; N]> {
    let size = format.size();
    if d.len() < N * size {
        return None;
    }
    let mut out = [0.0; N];
    for (i, v) in out.iter_mut().enumerate() {
        *v = read_value(&d[i * size..(i + 1) * size], format);
    }
    Some(out)
}

fn read_value(b: &[u8], format: DataFormat) -> f64 {
    match format {
        DataFormat::Float32 => f32::from_be_bytes([b[0], b[1], b[2], b[3]]) as f64,
        DataFormat::Fixed1220 => {
            i32::from_be_bytes([b[0], b[1], b[2], b[3]]) as f64 / (1u64 << 20) as f64
        }
        DataFormat::Fixed1632 => {
            // Four bytes of fraction, then the signed 16-bit integer part.
            let frac = u32::from_be_bytes([b[0], b[1], b[2], b[3]]) as i64;
            let int = i16::from_be_bytes([b[4], b[5]]) as i64;
            ((int << 32) | frac) as f64 / (1u64 << 32) as f64
        }
        DataFormat::Float64 => f64::from_be_bytes(b[..8].try_into().expect("8 bytes")),
    }
}

/// Appends values in `format` (fixed-point values saturate at their range).
pub fn write_values(values: &[f64], format: DataFormat, out: &mut Vec<u8>) {
    for &v in values {
        match format {
            DataFormat::Float32 => out.extend_from_slice(&(v as f32).to_be_bytes()),
            DataFormat::Fixed1220 => {
                let raw = (v * (1u64 << 20) as f64).round() as i32;
                out.extend_from_slice(&raw.to_be_bytes());
            }
            DataFormat::Fixed1632 => {
                let raw = (v * (1u64 << 32) as f64).round() as i64;
                let raw = raw.clamp(-(1i64 << 47), (1i64 << 47) - 1);
                out.extend_from_slice(&(raw as u32).to_be_bytes());
                out.extend_from_slice(&((raw >> 32) as i16).to_be_bytes());
            }
            DataFormat::Float64 => out.extend_from_slice(&v.to_be_bytes()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_format_round_trips_within_its_resolution() {
        for (format, tol) in [
            (DataFormat::Float32, 1e-6),
            (DataFormat::Fixed1220, 1e-6),
            (DataFormat::Fixed1632, 1e-9),
            (DataFormat::Float64, 0.0),
        ] {
            let values = [
                0.5,
                -0.25,
                std::f64::consts::FRAC_1_SQRT_2,
                -1.0,
                123.456,
                -2047.9,
            ];
            let mut bytes = Vec::new();
            write_values(&values, format, &mut bytes);
            assert_eq!(bytes.len(), values.len() * format.size());
            let back: [f64; 6] = read_values(&bytes, format).unwrap();
            for (a, b) in values.iter().zip(back) {
                assert!(
                    (a - b).abs() <= tol * a.abs().max(1.0),
                    "{format:?} {a} {b}"
                );
            }
        }
        assert!(read_values::<2>(&[0; 7], DataFormat::Float32).is_none());
    }

    #[test]
    fn fixed_1632_layout_is_fraction_then_integer() {
        let mut bytes = Vec::new();
        write_values(&[-1.5], DataFormat::Fixed1632, &mut bytes);
        // −1.5 = −2 + 0.5: integer part −2 (FFFE), fraction 0x80000000.
        assert_eq!(bytes, [0x80, 0, 0, 0, 0xFF, 0xFE]);
    }

    #[test]
    fn representations_agree_on_q_gs() {
        let q = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1);
        let m = q.to_rotation_matrix();
        let row_major: Vec<f64> = m.matrix().transpose().iter().copied().collect();
        let (r, p, y) = q.euler_angles();
        let quat = DataPacket {
            quaternion: Some([q.w, q.i, q.j, q.k]),
            ..Default::default()
        };
        let mat = DataPacket {
            rotation_matrix: Some(row_major.try_into().unwrap()),
            ..Default::default()
        };
        let eul = DataPacket {
            euler_deg: Some([r.to_degrees(), p.to_degrees(), y.to_degrees()]),
            ..Default::default()
        };
        for packet in [quat, mat, eul] {
            let got = packet.orientation().unwrap();
            assert!(got.angle_to(&q) < 1e-9, "{packet:?}");
        }
    }

    #[test]
    fn frames_convert_to_nwu() {
        // A sensor aligned with ENU has its x axis east, which is −y in NWU.
        let x_east = to_nwu(UnitQuaternion::identity(), CoordinateFrame::Enu) * Vector3::x();
        assert!((x_east - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
        for frame in [
            CoordinateFrame::Enu,
            CoordinateFrame::Ned,
            CoordinateFrame::Nwu,
        ] {
            let q = UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3);
            assert!(to_nwu(from_nwu(q, frame), frame).angle_to(&q) < 1e-12);
        }
        // NED: a level sensor pointing north reads identity in NED too.
        let level_north = to_nwu(UnitQuaternion::identity(), CoordinateFrame::Ned);
        assert!(level_north.angle() < 1e-12);
    }

    #[test]
    fn non_rotations_are_refused() {
        let bad = DataPacket {
            quaternion: Some([2.0, 0.0, 0.0, 0.0]),
            ..Default::default()
        };
        assert_eq!(bad.orientation(), Err(OrientationError::NotARotation));
        assert_eq!(
            DataPacket::default().orientation(),
            Err(OrientationError::Missing)
        );
    }
}
