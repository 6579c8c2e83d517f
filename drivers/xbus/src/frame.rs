//! Xbus framing: `FA BID MID LEN [EXT_HI EXT_LO] DATA CS`.
//!
//! Owns the byte-level codec and nothing above it: [`encode`] writes a frame, [`Decoder`] finds
//! frames in a byte stream delivered in any chunking. The checksum makes every byte after the
//! preamble sum to 0 mod 256. `LEN = 0xFF` announces a 16-bit extended length.
//!
//! Resynchronisation: a preamble byte is only a *candidate* frame start. When the candidate fails
//! (length over the bound, bad checksum) the decoder rescans from the byte after that false
//! preamble, so a valid frame that starts inside garbage or inside a damaged frame is never lost.
//!
//! Real-time: the decoder's buffer is allocated once; decoding allocates nothing
//! (tests/no_allocation.rs).

use serde::Serialize;

pub const PREAMBLE: u8 = 0xFA;
/// Bus identifier of a standalone device ("master" address).
pub const BID_MASTER: u8 = 0xFF;
/// `LEN` value announcing an extended (16-bit) length.
const LEN_EXTENDED: u8 = 0xFF;
/// Largest payload any Xsens device sends (the documented extended-length limit).
pub const MAX_PAYLOAD: usize = 2048;

/// A decoded frame, borrowing its payload from the decoder or the input.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Frame<'a> {
    pub bid: u8,
    pub mid: u8,
    pub payload: &'a [u8],
}

/// Why a frame could not be encoded.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum EncodeError {
    #[error("payload of {len} bytes exceeds the Xbus maximum of {MAX_PAYLOAD}")]
    PayloadTooLong { len: usize },
}

/// Appends the frame `bid, mid, payload` to `out`.
pub fn encode(bid: u8, mid: u8, payload: &[u8], out: &mut Vec<u8>) -> Result<(), EncodeError> {
    if payload.len() > MAX_PAYLOAD {
        return Err(EncodeError::PayloadTooLong { len: payload.len() });
    }
    let start = out.len();
    out.push(PREAMBLE);
    out.push(bid);
    out.push(mid);
    if payload.len() < LEN_EXTENDED as usize {
        out.push(payload.len() as u8);
    } else {
        out.push(LEN_EXTENDED);
        out.extend_from_slice(&(payload.len() as u16).to_be_bytes());
    }
    out.extend_from_slice(payload);
    let sum = out[start + 1..].iter().fold(0u8, |s, &b| s.wrapping_add(b));
    out.push(sum.wrapping_neg());
    Ok(())
}

/// What went wrong in a byte stream so far.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct DecoderStats {
    /// Valid frames returned.
    pub frames: u64,
    /// Bytes that belonged to no valid frame.
    pub garbage_bytes: u64,
    /// Candidate frames whose checksum did not match.
    pub checksum_errors: u64,
    /// Candidate frames announcing a payload over the bound.
    pub oversize_frames: u64,
}

/// Incremental frame decoder. Push bytes with [`Decoder::push`], take frames with
/// [`Decoder::next_frame`]; or use [`Decoder::decode`] for both.
#[derive(Debug)]
pub struct Decoder {
    buf: Box<[u8]>,
    start: usize,
    end: usize,
    max_payload: usize,
    stats: DecoderStats,
}

impl Default for Decoder {
    fn default() -> Self {
        Decoder::new(MAX_PAYLOAD)
    }
}

/// Where a candidate frame at the buffer's start stands.
enum Candidate {
    /// A valid frame of this many bytes.
    Frame(usize),
    /// More bytes are needed to decide.
    Incomplete,
    /// Not a frame: drop the first byte and rescan.
    False,
}

impl Decoder {
    /// A decoder accepting payloads up to `max_payload` bytes (at most [`MAX_PAYLOAD`]).
    pub fn new(max_payload: usize) -> Decoder {
        let max_payload = max_payload.min(MAX_PAYLOAD);
        // Room for one whole frame of the maximum size plus a chunk of input behind it.
        let capacity = 2 * (max_payload + 7) + 4096;
        Decoder {
            buf: vec![0; capacity].into_boxed_slice(),
            start: 0,
            end: 0,
            max_payload,
            stats: DecoderStats::default(),
        }
    }

    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Bytes held, waiting for the rest of a frame.
    pub fn pending(&self) -> usize {
        self.end - self.start
    }

    /// Discards buffered bytes (the line was reopened). They count as garbage.
    pub fn clear(&mut self) {
        self.stats.garbage_bytes += self.pending() as u64;
        self.start = 0;
        self.end = 0;
    }

    /// Copies as much of `input` as fits into the buffer; returns how many bytes were taken.
    /// Take frames with [`Decoder::next_frame`] until it returns `None`, then push the rest.
    pub fn push(&mut self, input: &[u8]) -> usize {
        if self.start > 0 && self.buf.len() - self.end < input.len() {
            self.buf.copy_within(self.start..self.end, 0);
            self.end -= self.start;
            self.start = 0;
        }
        let n = input.len().min(self.buf.len() - self.end);
        self.buf[self.end..self.end + n].copy_from_slice(&input[..n]);
        self.end += n;
        n
    }

    /// The next complete frame in the buffer, if any.
    pub fn next_frame(&mut self) -> Option<Frame<'_>> {
        loop {
            let window = &self.buf[self.start..self.end];
            let Some(at) = window.iter().position(|&b| b == PREAMBLE) else {
                self.stats.garbage_bytes += window.len() as u64;
                self.start = 0;
                self.end = 0;
                return None;
            };
            self.stats.garbage_bytes += at as u64;
            self.start += at;
            match self.candidate() {
                Candidate::Frame(len) => {
                    let frame_start = self.start;
                    self.start += len;
                    self.stats.frames += 1;
                    let bytes = &self.buf[frame_start..frame_start + len];
                    let header = if bytes[3] == LEN_EXTENDED { 6 } else { 4 };
                    return Some(Frame {
                        bid: bytes[1],
                        mid: bytes[2],
                        payload: &bytes[header..len - 1],
                    });
                }
                Candidate::Incomplete => return None,
                Candidate::False => {
                    self.stats.garbage_bytes += 1;
                    self.start += 1;
                }
            }
        }
    }

    fn candidate(&mut self) -> Candidate {
        let w = &self.buf[self.start..self.end];
        if w.len() < 4 {
            return Candidate::Incomplete;
        }
        let (header, payload_len) = if w[3] == LEN_EXTENDED {
            if w.len() < 6 {
                return Candidate::Incomplete;
            }
            (6, u16::from_be_bytes([w[4], w[5]]) as usize)
        } else {
            (4, w[3] as usize)
        };
        if payload_len > self.max_payload {
            self.stats.oversize_frames += 1;
            return Candidate::False;
        }
        let total = header + payload_len + 1;
        if w.len() < total {
            return Candidate::Incomplete;
        }
        let sum = w[1..total].iter().fold(0u8, |s, &b| s.wrapping_add(b));
        if sum == 0 {
            Candidate::Frame(total)
        } else {
            self.stats.checksum_errors += 1;
            Candidate::False
        }
    }

    /// Feeds `input` and calls `on_frame` for every complete frame, in order.
    pub fn decode(&mut self, mut input: &[u8], mut on_frame: impl FnMut(Frame<'_>)) {
        loop {
            let n = self.push(input);
            input = &input[n..];
            while let Some(frame) = self.next_frame() {
                on_frame(frame);
            }
            if input.is_empty() {
                return;
            }
            if n == 0 {
                // The buffer is full of an incomplete candidate that can never complete within
                // the bound: impossible by construction (capacity > 2 frames), but never spin.
                self.stats.garbage_bytes += 1;
                self.start += 1;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frames_of(decoder: &mut Decoder, bytes: &[u8]) -> Vec<(u8, u8, Vec<u8>)> {
        let mut out = Vec::new();
        decoder.decode(bytes, |f| out.push((f.bid, f.mid, f.payload.to_vec())));
        out
    }

    #[test]
    fn byte_exact_vectors() {
        let mut out = Vec::new();
        encode(0xFF, 0x30, &[], &mut out).unwrap();
        assert_eq!(out, [0xFA, 0xFF, 0x30, 0x00, 0xD1]);
        out.clear();
        encode(0xFF, 0x42, &[0x04], &mut out).unwrap();
        assert_eq!(out, [0xFA, 0xFF, 0x42, 0x01, 0x04, 0xBA]);
    }

    #[test]
    fn extended_length_round_trip() {
        let payload: Vec<u8> = (0..600u32).map(|i| i as u8).collect();
        let mut out = Vec::new();
        encode(0xFF, 0x36, &payload, &mut out).unwrap();
        assert_eq!(&out[3..6], &[0xFF, 0x02, 0x58]);
        let mut d = Decoder::default();
        let frames = frames_of(&mut d, &out);
        assert_eq!(frames, vec![(0xFF, 0x36, payload)]);
        assert!(encode(0xFF, 0x36, &[0; MAX_PAYLOAD + 1], &mut out).is_err());
    }

    #[test]
    fn frame_after_false_preamble_is_not_lost() {
        // A false preamble whose "length" swallows the real frame that follows.
        let mut real = Vec::new();
        encode(0xFF, 0x31, &[], &mut real).unwrap();
        let mut bytes = vec![0x00, 0xFA, 0xFF, 0x32, 0x03, 0x11];
        bytes.extend_from_slice(&real);
        let mut d = Decoder::default();
        assert_eq!(frames_of(&mut d, &bytes), vec![(0xFF, 0x31, vec![])]);
        let s = d.stats();
        assert_eq!(s.checksum_errors, 1);
        assert_eq!(s.garbage_bytes, 6);
    }

    #[test]
    fn oversize_candidate_is_rejected_and_counted() {
        let mut bytes = vec![0xFA, 0xFF, 0x36, 0xFF, 0xFF, 0xFF];
        encode(0xFF, 0x11, &[], &mut bytes).unwrap();
        let mut d = Decoder::new(512);
        assert_eq!(frames_of(&mut d, &bytes), vec![(0xFF, 0x11, vec![])]);
        assert_eq!(d.stats().oversize_frames, 1);
    }

    #[test]
    fn byte_at_a_time_equals_whole() {
        let mut bytes = Vec::new();
        for i in 0..20u8 {
            encode(0xFF, 0x32, &[i; 18], &mut bytes).unwrap();
            bytes.push(0x55);
        }
        let whole = frames_of(&mut Decoder::default(), &bytes);
        let mut d = Decoder::default();
        let mut split = Vec::new();
        for b in &bytes {
            split.extend(frames_of(&mut d, std::slice::from_ref(b)));
        }
        assert_eq!(whole.len(), 20);
        assert_eq!(whole, split);
        assert_eq!(d.stats().garbage_bytes, 20);
    }
}
