//! The shared mapping: the one module of freehand with `unsafe` code.
//!
//! It owns three things and nothing else: mapping the ring file, viewing parts of the mapping as
//! the atomic structs of `layout` (header, slot headers, payload words), and the futex calls that
//! let a reader sleep until the writer commits. Everything built on it is safe code.
//!
//! Soundness rests on one rule: every byte of the mapping is only ever accessed through atomics.
//! Another process writes the same memory at any time, so a plain read would be a data race even
//! when a sequence check discards it later (see DESIGN.md, "Notes from the field"); atomic word
//! loads are as fast as memcpy and sound. The views are bounds- and alignment-checked here.
//!
//! What it cannot defend against: another process truncating the file under the mapping (the
//! access then faults, SIGBUS). Producers only ever replace the file (rename), never shrink it.

use crate::layout::{RingHeader, SlotHeader, HEADER_SIZE, SLOT_HEADER_SIZE};
use std::fs::File;
use std::io;
use std::mem::{align_of, size_of};
use std::sync::atomic::{AtomicU32, AtomicU64};
use std::time::Duration;

/// A ring file mapped read-write and shared with other processes.
pub struct SharedMap {
    // Kept for the unmap on drop. A raw map: it hands out a pointer only, never a `&[u8]` or
    // `&mut [u8]` (a reference to memory other processes write would be unsound by itself).
    _map: memmap2::MmapRaw,
    base: *mut u8,
    len: u64,
}

// SAFETY: the mapping is process-wide memory; every access through `SharedMap` is an atomic
// operation on a properly aligned, in-bounds word, so sharing it between threads is sound.
unsafe impl Send for SharedMap {}
// SAFETY: as for Send: `&SharedMap` only hands out atomics.
unsafe impl Sync for SharedMap {}

impl SharedMap {
    /// Maps the whole of `file` (at least the header page).
    pub fn map(file: &File) -> io::Result<SharedMap> {
        let len = file.metadata()?.len();
        if len < HEADER_SIZE {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                "shorter than the ring header",
            ));
        }
        // The file is shared with other processes that may modify it while it is mapped; that is
        // what the ring is for. `map_raw` is safe because it makes no reference to the memory:
        // every access below goes through `view`, as atomics (see the module documentation).
        let map = memmap2::MmapOptions::new()
            .len(len as usize)
            .map_raw(file)?;
        let base = map.as_mut_ptr();
        Ok(SharedMap {
            _map: map,
            base,
            len,
        })
    }

    pub fn len(&self) -> u64 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// `T` at byte `offset`, if it fits and is aligned.
    fn view<T>(&self, offset: u64, count: usize) -> Option<&[T]> {
        let bytes = (size_of::<T>() as u64).checked_mul(count as u64)?;
        if offset.checked_add(bytes)? > self.len || offset % align_of::<T>() as u64 != 0 {
            return None;
        }
        // SAFETY: in bounds and aligned (checked above; the mapping itself is page-aligned); the
        // memory stays mapped for the lifetime of `&self`; `T` is only ever instantiated with
        // atomics (or structs of atomics), which are valid for every bit pattern and allow
        // concurrent mutation through shared references.
        Some(unsafe {
            std::slice::from_raw_parts(self.base.add(offset as usize) as *const T, count)
        })
    }

    /// The ring header.
    pub fn header(&self) -> &RingHeader {
        &self
            .view::<RingHeader>(0, 1)
            .expect("the mapping holds at least the header page")[0]
    }

    /// The header and the payload words of the slot at `offset` (`payload_words` words).
    pub fn slot(&self, offset: u64, payload_words: usize) -> Option<(&SlotHeader, &[AtomicU64])> {
        let header = &self.view::<SlotHeader>(offset, 1)?[0];
        let payload = self.view::<AtomicU64>(offset + SLOT_HEADER_SIZE, payload_words)?;
        Some((header, payload))
    }
}

/// Sleeps until `word` no longer holds `expected`, a wake-up, or `timeout`; works across
/// processes (the word is in shared memory: no FUTEX_PRIVATE_FLAG). Spurious returns are fine:
/// callers re-check their condition.
pub fn futex_wait(word: &AtomicU32, expected: u32, timeout: Duration) {
    let ts = libc::timespec {
        tv_sec: timeout.as_secs() as libc::time_t,
        tv_nsec: timeout.subsec_nanos() as libc::c_long,
    };
    // SAFETY: FUTEX_WAIT reads the aligned u32 behind `word` (valid for the call) and the
    // timespec on our stack; it writes nothing. Errors (EAGAIN when the word already changed,
    // EINTR, ETIMEDOUT) all mean "re-check", which every caller does.
    unsafe {
        libc::syscall(
            libc::SYS_futex,
            word.as_ptr(),
            libc::FUTEX_WAIT,
            expected,
            &ts as *const libc::timespec,
            std::ptr::null::<u32>(),
            0u32,
        );
    }
}

/// Wakes every thread of every process sleeping on `word`; returns how many it woke.
pub fn futex_wake(word: &AtomicU32) -> u32 {
    // SAFETY: FUTEX_WAKE only uses the address of `word` as a key; it reads and writes no memory.
    let woken = unsafe {
        libc::syscall(
            libc::SYS_futex,
            word.as_ptr(),
            libc::FUTEX_WAKE,
            i32::MAX,
            0usize,
            0usize,
            0u32,
        )
    };
    woken.max(0) as u32
}
