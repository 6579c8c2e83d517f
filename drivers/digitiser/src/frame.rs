//! An RF frame buffer: int16 samples, vector after vector, with the frame's identity and times.
//!
//! The samples are stored in 64-bit words so that the ring reader can fill the buffer with atomic
//! word loads (the ring's payload is shared memory); the samples are a view of those words.
//! Allocated once per buffer; reading a frame into it allocates nothing (tests/no_allocation.rs).

use crate::layout::Geometry;
use freehand_clock::HostTime;

#[derive(Clone, Debug, PartialEq)]
pub struct RfFrame {
    geometry: Geometry,
    /// The producer's commit index (0, 1, 2, …; gaps are frames lost to this reader).
    pub ring_index: u64,
    /// The digitiser's own frame number.
    pub frame_number: u64,
    /// Digitiser timestamp, sample-clock ticks.
    pub digitiser_ticks: u64,
    /// Host CLOCK_MONOTONIC at commit.
    pub committed: HostTime,
    words: Vec<u64>,
}

impl RfFrame {
    /// A zeroed frame of `geometry`.
    pub fn new(geometry: Geometry) -> RfFrame {
        RfFrame {
            geometry,
            ring_index: 0,
            frame_number: 0,
            digitiser_ticks: 0,
            committed: HostTime::from_nanos(0),
            words: vec![0; (geometry.payload_bytes() as usize).div_ceil(8)],
        }
    }

    pub fn geometry(&self) -> &Geometry {
        &self.geometry
    }

    /// All samples, vector after vector (little-endian int16 on the wire; native here).
    pub fn samples(&self) -> &[i16] {
        &bytemuck::cast_slice(&self.words)[..self.geometry.len()]
    }

    pub fn samples_mut(&mut self) -> &mut [i16] {
        let n = self.geometry.len();
        &mut bytemuck::cast_slice_mut(&mut self.words)[..n]
    }

    /// The samples of vector `v`.
    pub fn vector(&self, v: usize) -> &[i16] {
        let n = self.geometry.samples as usize;
        &self.samples()[v * n..(v + 1) * n]
    }

    /// The payload as the words the ring stores.
    pub fn words(&self) -> &[u64] {
        &self.words
    }

    pub fn words_mut(&mut self) -> &mut [u64] {
        &mut self.words
    }
}
