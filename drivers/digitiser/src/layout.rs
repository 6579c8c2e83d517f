//! The ring's memory layout (docs/rf-ring.md; C: include/freehand_ring.h) and its validation.
//!
//! Every field lives in shared memory that another process may be writing, so every field is an
//! atomic: a view of the mapping as these structs is valid for any bit pattern, and all access
//! goes through atomic loads and stores. Offsets are fixed by `#[repr(C)]` and checked by tests
//! (here, and against the C header compiled by the system C compiler).

use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicU32, AtomicU64};

/// "FHRING" and the layout's byte-order probe.
pub const MAGIC: u64 = u64::from_le_bytes(*b"FHRING\x01\x02");
pub const LAYOUT_VERSION: u32 = 1;
/// The header occupies the first page; slots follow.
pub const HEADER_SIZE: u64 = 4096;
/// Each slot starts with this header; the payload follows.
pub const SLOT_HEADER_SIZE: u64 = 64;
/// Sample type codes.
pub const SAMPLE_INT16: u32 = 1;

/// Ring states (`RingHeader::state`).
pub const STATE_INITIALISING: u32 = 0;
pub const STATE_READY: u32 = 1;
pub const STATE_CLOSED: u32 = 2;

/// The ring header, at offset 0.
#[repr(C)]
pub struct RingHeader {
    pub magic: AtomicU64,
    pub version: AtomicU32,
    pub header_size: AtomicU32,
    /// Changes every time a producer (re)creates the ring.
    pub epoch: AtomicU64,
    pub vectors: AtomicU32,
    pub samples: AtomicU32,
    pub sample_type: AtomicU32,
    pub sample_bits: AtomicU32,
    /// f64 bit patterns.
    pub sample_rate_hz: AtomicU64,
    pub vector_pitch_mm: AtomicU64,
    pub axial_spacing_mm: AtomicU64,
    pub slot_count: AtomicU32,
    pub state: AtomicU32,
    pub slot_stride: AtomicU64,
    pub payload_bytes: AtomicU64,
    /// Frames committed so far: frame n (from 0) lives in slot n mod slot_count.
    pub write_seq: AtomicU64,
    /// Futex word: incremented after every commit.
    pub notify: AtomicU32,
    /// Readers blocked on `notify`; the writer wakes them only when there are any.
    pub waiters: AtomicU32,
    /// The producer's process id, for readers to tell a stalled producer from a gone one; 0:
    /// not given (a producer older than the field: the header's unused bytes are zero).
    pub producer_pid: AtomicU32,
    pub _reserved: AtomicU32,
}

/// The header of each slot.
#[repr(C)]
pub struct SlotHeader {
    /// Seqlock: 2n+1 while frame n is being written, 2n+2 once it is committed.
    pub seq: AtomicU64,
    pub frame_number: AtomicU64,
    /// Digitiser timestamp in sample-clock ticks.
    pub digitiser_ticks: AtomicU64,
    /// Host CLOCK_MONOTONIC ns at commit.
    pub host_ns: AtomicU64,
    pub payload_len: AtomicU32,
    pub _reserved: [AtomicU32; 7],
}

/// The geometry of the frames a ring carries.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Geometry {
    pub vectors: u32,
    pub samples: u32,
    /// Significant bits of each int16 sample.
    pub sample_bits: u32,
    pub sample_rate_hz: f64,
    /// Lateral distance between vectors.
    pub vector_pitch_mm: f64,
    /// Axial distance between samples (c / 2 fs).
    pub axial_spacing_mm: f64,
}

/// Speed of sound in soft tissue, m/s.
pub const SPEED_OF_SOUND: f64 = 1540.0;

impl Geometry {
    /// The cart's probe and digitiser: 127 vectors × 3818 samples, 14-bit, 66.67 MHz, 0.3 mm pitch.
    pub fn linear_probe() -> Geometry {
        Geometry::new(127, 3818, 14, 66.67e6, 0.3)
    }

    /// A geometry with the axial spacing c / 2 fs.
    pub fn new(
        vectors: u32,
        samples: u32,
        sample_bits: u32,
        sample_rate_hz: f64,
        vector_pitch_mm: f64,
    ) -> Geometry {
        Geometry {
            vectors,
            samples,
            sample_bits,
            sample_rate_hz,
            vector_pitch_mm,
            axial_spacing_mm: SPEED_OF_SOUND * 1e3 / (2.0 * sample_rate_hz),
        }
    }

    /// Samples per frame.
    pub fn len(&self) -> usize {
        self.vectors as usize * self.samples as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Payload bytes per frame (int16 samples).
    pub fn payload_bytes(&self) -> u64 {
        self.len() as u64 * 2
    }

    /// Bytes from one slot to the next: header and payload, rounded up to a cache line.
    pub fn slot_stride(&self) -> u64 {
        (SLOT_HEADER_SIZE + self.payload_bytes()).div_ceil(64) * 64
    }

    /// Checks the geometry is one a ring can carry.
    pub fn check(&self) -> Result<(), &'static str> {
        if self.vectors == 0 || self.samples == 0 {
            return Err("zero vectors or samples per vector");
        }
        if self.vectors > 4096 || self.samples > 65536 {
            return Err("more than 4096 vectors or 65536 samples per vector");
        }
        if !(1..=16).contains(&self.sample_bits) {
            return Err("sample bits outside 1..=16 for int16 samples");
        }
        for v in [
            self.sample_rate_hz,
            self.vector_pitch_mm,
            self.axial_spacing_mm,
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err("sample rate, vector pitch and axial spacing must be positive");
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::{align_of, offset_of, size_of};

    #[test]
    fn offsets_are_the_documented_ones() {
        assert_eq!(offset_of!(RingHeader, magic), 0);
        assert_eq!(offset_of!(RingHeader, version), 8);
        assert_eq!(offset_of!(RingHeader, header_size), 12);
        assert_eq!(offset_of!(RingHeader, epoch), 16);
        assert_eq!(offset_of!(RingHeader, vectors), 24);
        assert_eq!(offset_of!(RingHeader, samples), 28);
        assert_eq!(offset_of!(RingHeader, sample_type), 32);
        assert_eq!(offset_of!(RingHeader, sample_bits), 36);
        assert_eq!(offset_of!(RingHeader, sample_rate_hz), 40);
        assert_eq!(offset_of!(RingHeader, vector_pitch_mm), 48);
        assert_eq!(offset_of!(RingHeader, axial_spacing_mm), 56);
        assert_eq!(offset_of!(RingHeader, slot_count), 64);
        assert_eq!(offset_of!(RingHeader, state), 68);
        assert_eq!(offset_of!(RingHeader, slot_stride), 72);
        assert_eq!(offset_of!(RingHeader, payload_bytes), 80);
        assert_eq!(offset_of!(RingHeader, write_seq), 88);
        assert_eq!(offset_of!(RingHeader, notify), 96);
        assert_eq!(offset_of!(RingHeader, waiters), 100);
        assert_eq!(offset_of!(RingHeader, producer_pid), 104);
        assert_eq!(size_of::<RingHeader>(), 112);
        assert_eq!(align_of::<RingHeader>(), 8);
        assert_eq!(offset_of!(SlotHeader, seq), 0);
        assert_eq!(offset_of!(SlotHeader, frame_number), 8);
        assert_eq!(offset_of!(SlotHeader, digitiser_ticks), 16);
        assert_eq!(offset_of!(SlotHeader, host_ns), 24);
        assert_eq!(offset_of!(SlotHeader, payload_len), 32);
        assert_eq!(size_of::<SlotHeader>() as u64, SLOT_HEADER_SIZE);
    }

    #[test]
    fn design_geometry() {
        let g = Geometry::linear_probe();
        assert!((g.axial_spacing_mm - 0.01155).abs() < 1e-4);
        assert_eq!(g.payload_bytes(), 969_772);
        assert_eq!(g.slot_stride() % 64, 0);
        assert!(g.check().is_ok());
        assert!(Geometry { vectors: 0, ..g }.check().is_err());
        assert!(Geometry {
            sample_bits: 20,
            ..g
        }
        .check()
        .is_err());
    }
}
