//! OpenIGTLink messages as 3D Slicer and PLUS read them: header version 2 (the 58-byte header
//! with the body's CRC-64, then the 12-byte extended header, the content and an empty metadata
//! section), message types TRANSFORM, IMAGE and STATUS. Encoding only — bytes into a buffer, no
//! I/O: the daemon's server (`daemon::igtl_server`) moves them. Format: docs/openigtlink.md.
//!
//! All numbers are big-endian. The CRC is CRC-64/ECMA-182 (polynomial 0x42F0E1EBA9EA3693, no
//! reflection, initial value and final XOR 0) over the whole body.

use nalgebra::{Matrix4, Vector4};

/// Header bytes before the body.
pub const HEADER_SIZE: usize = 58;
const HEADER_VERSION: u16 = 2;
const EXTENDED_HEADER_SIZE: u16 = 12;
/// The metadata header of no entries: its count, 0.
const METADATA_HEADER_SIZE: u16 = 2;
// Slice-by-16 tables: an IMAGE body is tens to hundreds of kB.
const CRC64: crc::Crc<u64, crc::Table<16>> =
    crc::Crc::<u64, crc::Table<16>>::new(&crc::CRC_64_ECMA_182);

/// STATUS codes (the protocol's).
pub mod status {
    pub const OK: u16 = 1;
    pub const NOT_READY: u16 = 11;
    pub const DISCONNECTED: u16 = 12;
}

/// The CRC-64 of `body`, as the header carries it.
pub fn crc64(body: &[u8]) -> u64 {
    CRC64.checksum(body)
}

/// The header's timestamp: seconds since 1970 and the fraction of a second in 2⁻³² s.
fn timestamp(unix_ns: u64) -> (u32, u32) {
    let seconds = unix_ns / 1_000_000_000;
    let nanos = unix_ns % 1_000_000_000;
    (seconds as u32, ((nanos << 32) / 1_000_000_000) as u32)
}

/// An 8-bit image with the transform from its pixel indices (i along a row, j down the rows)
/// to the reference frame's millimetres: pixel spacing in its first two columns' lengths.
pub struct Image<'a> {
    pub width: u16,
    pub height: u16,
    /// Row after row, `width` pixels each.
    pub pixels: &'a [u8],
    pub ijk_to_world: &'a Matrix4<f64>,
}

/// Encodes messages, numbering them (the extended header's message id).
#[derive(Debug, Default)]
pub struct MessageWriter {
    next_id: u32,
}

fn name<const N: usize>(out: &mut Vec<u8>, text: &str) {
    let mut field = [0u8; N];
    let bytes = text.as_bytes();
    let n = bytes.len().min(N);
    field[..n].copy_from_slice(&bytes[..n]);
    out.extend_from_slice(&field);
}

fn f32s(out: &mut Vec<u8>, values: impl IntoIterator<Item = f64>) {
    for v in values {
        out.extend_from_slice(&(v as f32).to_be_bytes());
    }
}

impl MessageWriter {
    /// One message of `kind` from `device` at `unix_ns` into `out` (cleared first): header,
    /// extended header, the content `content` writes, the empty metadata.
    fn message(
        &mut self,
        out: &mut Vec<u8>,
        kind: &str,
        device: &str,
        unix_ns: u64,
        content: impl FnOnce(&mut Vec<u8>),
    ) {
        out.clear();
        out.resize(HEADER_SIZE, 0);
        out.extend_from_slice(&EXTENDED_HEADER_SIZE.to_be_bytes());
        out.extend_from_slice(&METADATA_HEADER_SIZE.to_be_bytes());
        out.extend_from_slice(&0u32.to_be_bytes());
        out.extend_from_slice(&self.next_id.to_be_bytes());
        self.next_id = self.next_id.wrapping_add(1);
        content(out);
        out.extend_from_slice(&0u16.to_be_bytes());
        let body = &out[HEADER_SIZE..];
        let (body_size, crc) = (body.len() as u64, crc64(body));
        let mut header = Vec::with_capacity(HEADER_SIZE);
        header.extend_from_slice(&HEADER_VERSION.to_be_bytes());
        name::<12>(&mut header, kind);
        name::<20>(&mut header, device);
        let (s, f) = timestamp(unix_ns);
        header.extend_from_slice(&s.to_be_bytes());
        header.extend_from_slice(&f.to_be_bytes());
        header.extend_from_slice(&body_size.to_be_bytes());
        header.extend_from_slice(&crc.to_be_bytes());
        out[..HEADER_SIZE].copy_from_slice(&header);
    }

    /// TRANSFORM: the upper 3 × 4 of `m`, column after column (R11 R21 R31 R12 … TX TY TZ).
    pub fn transform(&mut self, out: &mut Vec<u8>, device: &str, unix_ns: u64, m: &Matrix4<f64>) {
        self.message(out, "TRANSFORM", device, unix_ns, |c| {
            f32s(
                c,
                (0..4).flat_map(|col| (0..3).map(move |row| m[(row, col)])),
            );
        });
    }

    /// IMAGE (image header version 1): one 8-bit component, RAS (so that Slicer places it
    /// exactly as the TRANSFORM of the same matrix), the matrix as direction columns scaled by
    /// the spacing and the image's centre, the whole image as its subvolume.
    pub fn image(&mut self, out: &mut Vec<u8>, device: &str, unix_ns: u64, image: &Image<'_>) {
        let m = image.ijk_to_world;
        let (w, h) = (image.width, image.height);
        let centre = m * Vector4::new((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0, 0.0, 1.0);
        self.message(out, "IMAGE", device, unix_ns, |c| {
            c.extend_from_slice(&1u16.to_be_bytes());
            c.extend_from_slice(&[1, 3, 1, 1]); // components, uint8, big-endian, RAS
            for d in [w, h, 1] {
                c.extend_from_slice(&d.to_be_bytes());
            }
            f32s(
                c,
                (0..3).flat_map(|col| (0..3).map(move |row| m[(row, col)])),
            );
            f32s(c, (0..3).map(|row| centre[row]));
            for d in [0, 0, 0, w, h, 1] {
                c.extend_from_slice(&d.to_be_bytes());
            }
            c.extend_from_slice(image.pixels);
        });
    }

    /// STATUS: code, subcode, error name (20 characters at most) and a message.
    pub fn status(
        &mut self,
        out: &mut Vec<u8>,
        device: &str,
        unix_ns: u64,
        code: u16,
        error_name: &str,
        message: &str,
    ) {
        self.message(out, "STATUS", device, unix_ns, |c| {
            c.extend_from_slice(&code.to_be_bytes());
            c.extend_from_slice(&0i64.to_be_bytes());
            name::<20>(c, error_name);
            c.extend_from_slice(message.as_bytes());
            c.push(0);
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn be_u64(b: &[u8]) -> u64 {
        u64::from_be_bytes(b.try_into().unwrap())
    }

    #[test]
    fn the_crc_is_ecma_182_as_openigtlink_computes_it() {
        // CRC-64/ECMA-182's check value (the CRC of "123456789").
        assert_eq!(crc64(b"123456789"), 0x6C40_DF5F_0B49_7347);
    }

    #[test]
    fn a_transform_message_has_its_header_body_size_crc_and_column_major_matrix() {
        let mut m = Matrix4::identity();
        m[(0, 1)] = 2.0;
        m[(1, 3)] = -7.5;
        let mut out = Vec::new();
        let mut w = MessageWriter::default();
        w.transform(&mut out, "ImageToReference", 1_500_000_000_250_000_000, &m);
        assert_eq!(&out[0..2], &[0, 2]);
        assert_eq!(&out[2..14], b"TRANSFORM\0\0\0");
        assert_eq!(&out[14..30], b"ImageToReference");
        assert_eq!(&out[30..34], &[0, 0, 0, 0]);
        assert_eq!(
            u32::from_be_bytes(out[34..38].try_into().unwrap()),
            1_500_000_000
        );
        // A quarter of a second.
        assert_eq!(u32::from_be_bytes(out[38..42].try_into().unwrap()), 1 << 30);
        let body = &out[HEADER_SIZE..];
        assert_eq!(be_u64(&out[42..50]), body.len() as u64);
        assert_eq!(body.len(), 12 + 48 + 2);
        assert_eq!(be_u64(&out[50..58]), crc64(body));
        // Extended header: its size, the metadata header's, the metadata's, the message id.
        assert_eq!(&body[..12], &[0, 12, 0, 2, 0, 0, 0, 0, 0, 0, 0, 0]);
        let f = |k: usize| f32::from_be_bytes(body[12 + 4 * k..16 + 4 * k].try_into().unwrap());
        let column_major: Vec<f32> = (0..12).map(f).collect();
        assert_eq!(
            column_major,
            [1.0, 0.0, 0.0, 2.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, -7.5, 0.0]
        );
        w.transform(&mut out, "x", 0, &m);
        assert_eq!(&out[HEADER_SIZE + 8..HEADER_SIZE + 12], &[0, 0, 0, 1]);
    }

    #[test]
    fn an_image_message_places_its_centre_and_carries_its_pixels_row_after_row() {
        let mut m = Matrix4::identity();
        m[(0, 0)] = 0.3;
        m[(1, 1)] = 0.05;
        m[(0, 3)] = 10.0;
        let pixels: Vec<u8> = (0..12).collect();
        let image = Image {
            width: 4,
            height: 3,
            pixels: &pixels,
            ijk_to_world: &m,
        };
        let mut out = Vec::new();
        MessageWriter::default().image(&mut out, "Image_Reference", 0, &image);
        let c = &out[HEADER_SIZE + 12..out.len() - 2];
        assert_eq!(&c[..6], &[0, 1, 1, 3, 1, 1]);
        assert_eq!(&c[6..12], &[0, 4, 0, 3, 0, 1]);
        let f = |k: usize| f32::from_be_bytes(c[12 + 4 * k..16 + 4 * k].try_into().unwrap());
        assert_eq!((f(0), f(4), f(8)), (0.3, 0.05, 1.0));
        // The centre: origin + (w−1)/2 · t + (h−1)/2 · s.
        assert_eq!((f(9), f(10), f(11)), (10.0 + 1.5 * 0.3, 0.05, 0.0));
        assert_eq!(&c[60..72], &[0, 0, 0, 0, 0, 0, 0, 4, 0, 3, 0, 1]);
        assert_eq!(&c[72..], &pixels[..]);
    }
}
