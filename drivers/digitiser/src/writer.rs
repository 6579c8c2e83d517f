//! The producer's end: create a ring and commit frames into it, never waiting for readers.
//!
//! Wait-free: a commit is a fixed sequence of atomic stores (seqlock odd, payload, metadata,
//! seqlock even, write sequence) plus, only when a reader sleeps, one futex wake. Readers that
//! fall behind are lapped; they detect it and report the loss.
//!
//! The writer trusts nothing in the mapping: its bounds (stride, payload, slot count) are its
//! own, fixed at create, so another process scribbling on the header cannot steer its writes. A
//! reader killed while it slept leaves the header's waiter count one too high for good; the
//! writer notices that its wakes wake nobody ([`STALE_AFTER`] commits in a row) and from then on
//! wakes only when the count rises above that stale level, so a dead reader costs at most
//! [`STALE_AFTER`] futex calls, not one per commit forever.

use crate::layout::*;
use crate::ring::{futex_wake, SharedMap};
use crate::RingError;
use freehand_clock::HostTime;
use serde::Serialize;
use std::fs::OpenOptions;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{fence, Ordering};

/// Commits in a row whose wake woke no reader before the waiter count is taken as stale.
pub const STALE_AFTER: u32 = 8;

/// The ring file's mode: the producer and the daemon share a group, and the reader maps the ring
/// read-write (it registers as a waiter in the header). Set explicitly, whatever the umask.
pub const RING_MODE: u32 = 0o660;

/// What the writer's wakes did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct WriterStats {
    /// Futex wakes made (commits that found a reader waiting).
    pub wakes: u64,
    /// Readers those wakes woke.
    pub woken: u64,
    /// Waiters counted in the header that no wake finds (readers that died while waiting).
    pub stale_waiters: u32,
}

pub struct RingWriter {
    path: PathBuf,
    map: SharedMap,
    geometry: Geometry,
    slot_count: u32,
    stride: u64,
    epoch: u64,
    next: u64,
    /// Consecutive wakes that woke nobody.
    idle_wakes: u32,
    stats: WriterStats,
}

impl RingWriter {
    /// Creates (or replaces) the ring at `path` with `slot_count` slots of `geometry`. The file is
    /// built under a temporary name and renamed into place, so a reader never maps a half-made
    /// ring, and readers of a previous ring at `path` see it replaced and re-attach.
    pub fn create(
        path: &Path,
        geometry: Geometry,
        slot_count: u32,
    ) -> Result<RingWriter, RingError> {
        let bad = |reason: &str| RingError::Geometry {
            path: path.into(),
            reason: reason.into(),
        };
        geometry.check().map_err(bad)?;
        if slot_count < 2 {
            return Err(bad("a ring needs at least 2 slots"));
        }
        let io = |source| RingError::Io {
            path: path.into(),
            source,
        };
        let stride = geometry.slot_stride();
        let len = HEADER_SIZE + stride * slot_count as u64;
        let tmp = path.with_extension(format!("tmp-{}", std::process::id()));
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(&tmp)
            .map_err(io)?;
        file.set_permissions(std::fs::Permissions::from_mode(RING_MODE))
            .map_err(io)?;
        file.set_len(len).map_err(io)?;
        let map = SharedMap::map(&file).map_err(io)?;
        let epoch = (HostTime::now().as_nanos() << 16) ^ std::process::id() as u64 | 1;
        let h = map.header();
        let r = Ordering::Relaxed;
        h.magic.store(MAGIC, r);
        h.version.store(LAYOUT_VERSION, r);
        h.header_size.store(HEADER_SIZE as u32, r);
        h.epoch.store(epoch, r);
        h.vectors.store(geometry.vectors, r);
        h.samples.store(geometry.samples, r);
        h.sample_type.store(SAMPLE_INT16, r);
        h.sample_bits.store(geometry.sample_bits, r);
        h.sample_rate_hz.store(geometry.sample_rate_hz.to_bits(), r);
        h.vector_pitch_mm
            .store(geometry.vector_pitch_mm.to_bits(), r);
        h.axial_spacing_mm
            .store(geometry.axial_spacing_mm.to_bits(), r);
        h.slot_count.store(slot_count, r);
        h.slot_stride.store(stride, r);
        h.payload_bytes.store(geometry.payload_bytes(), r);
        h.write_seq.store(0, r);
        h.notify.store(0, r);
        h.waiters.store(0, r);
        h.producer_pid.store(std::process::id(), r);
        h.state.store(STATE_READY, Ordering::Release);
        std::fs::rename(&tmp, path).map_err(io)?;
        tracing::info!(ring = %path.display(), slots = slot_count, epoch, "RF ring created");
        Ok(RingWriter {
            path: path.into(),
            map,
            geometry,
            slot_count,
            stride,
            epoch,
            next: 0,
            idle_wakes: 0,
            stats: WriterStats::default(),
        })
    }

    /// What the wakes did so far.
    pub fn stats(&self) -> WriterStats {
        self.stats
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn geometry(&self) -> &Geometry {
        &self.geometry
    }

    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    /// Frames committed so far.
    pub fn committed(&self) -> u64 {
        self.next
    }

    /// Commits one frame of int16 samples (`geometry.len()` of them); returns its ring index.
    pub fn commit(&mut self, frame_number: u64, digitiser_ticks: u64, samples: &[i16]) -> u64 {
        assert_eq!(
            samples.len(),
            self.geometry.len(),
            "frame size differs from the ring's geometry"
        );
        let bytes: &[u8] = bytemuck::cast_slice(samples);
        self.commit_with(frame_number, digitiser_ticks, |payload| {
            for (word, chunk) in payload.iter().zip(bytes.chunks(8)) {
                let mut b = [0u8; 8];
                b[..chunk.len()].copy_from_slice(chunk);
                word.store(u64::from_ne_bytes(b), Ordering::Relaxed);
            }
        })
    }

    /// Commits one frame whose payload is already in words (an [`crate::RfFrame`]'s).
    pub fn commit_words(&mut self, frame_number: u64, digitiser_ticks: u64, words: &[u64]) -> u64 {
        self.commit_with(frame_number, digitiser_ticks, |payload| {
            for (dst, &w) in payload.iter().zip(words) {
                dst.store(w, Ordering::Relaxed);
            }
        })
    }

    fn commit_with(
        &mut self,
        frame_number: u64,
        ticks: u64,
        fill: impl FnOnce(&[std::sync::atomic::AtomicU64]),
    ) -> u64 {
        let n = self.next;
        let offset = HEADER_SIZE + (n % self.slot_count as u64) * self.stride;
        let words = (self.geometry.payload_bytes() as usize).div_ceil(8);
        let (slot, payload) = self
            .map
            .slot(offset, words)
            .expect("slots are inside the mapping by construction");
        slot.seq.store(2 * n + 1, Ordering::Relaxed);
        // Readers that see the payload change must see the odd sequence first.
        fence(Ordering::Release);
        fill(payload);
        slot.frame_number.store(frame_number, Ordering::Relaxed);
        slot.digitiser_ticks.store(ticks, Ordering::Relaxed);
        slot.payload_len
            .store(self.geometry.payload_bytes() as u32, Ordering::Relaxed);
        slot.host_ns
            .store(HostTime::now().as_nanos(), Ordering::Relaxed);
        slot.seq.store(2 * n + 2, Ordering::Release);
        let h = self.map.header();
        h.write_seq.store(n + 1, Ordering::SeqCst);
        h.notify.fetch_add(1, Ordering::SeqCst);
        self.wake_waiters(h.waiters.load(Ordering::SeqCst));
        self.next = n + 1;
        n
    }

    /// Wakes the sleeping readers when the header counts more than the stale ones.
    fn wake_waiters(&mut self, waiters: u32) {
        // A live reader counted as stale has since stopped waiting: the level follows it down.
        self.stats.stale_waiters = self.stats.stale_waiters.min(waiters);
        if waiters <= self.stats.stale_waiters {
            return;
        }
        let woken = futex_wake(&self.map.header().notify);
        self.stats.wakes += 1;
        self.stats.woken += woken as u64;
        if woken > 0 {
            self.idle_wakes = 0;
            return;
        }
        self.idle_wakes += 1;
        if self.idle_wakes >= STALE_AFTER {
            self.idle_wakes = 0;
            self.stats.stale_waiters = waiters;
            tracing::warn!(ring = %self.path.display(), waiters, "RF ring: waiters counted that no wake finds (a reader died while waiting); waking only above that count");
        }
    }
}

impl Drop for RingWriter {
    fn drop(&mut self) {
        let h = self.map.header();
        h.state.store(STATE_CLOSED, Ordering::SeqCst);
        h.notify.fetch_add(1, Ordering::SeqCst);
        futex_wake(&h.notify);
    }
}
