//! The consumer's end: attach to a ring, read frames without ever returning a torn one, report
//! every frame lost, follow a restarted producer.
//!
//! Reading frame n: its slot's sequence must read 2n+2 before the payload is copied (atomic word
//! loads into the caller's buffer) and still read 2n+2 after; otherwise the writer has lapped the
//! reader and the copy is discarded. A reader more than a ring behind jumps to the newest frame
//! and reports the indices it skipped. Waiting sleeps on the ring's futex word, so a blocked
//! reader burns no CPU and wakes within microseconds of a commit.

use crate::frame::RfFrame;
use crate::layout::*;
use crate::ring::{futex_wait, SharedMap};
use crate::RingError;
use freehand_clock::HostTime;
use serde::Serialize;
use std::fs::OpenOptions;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{fence, Ordering};
use std::time::{Duration, Instant};

/// Frames lost between two frames read: ring indices `first .. first + count`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Lost {
    pub first: u64,
    pub count: u64,
}

/// What [`RingReader::read`] got.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReadEvent {
    /// A frame, with the frames lost just before it (if any).
    Frame { lost: Option<Lost> },
    /// No frame within the timeout.
    TimedOut,
    /// The producer restarted (new epoch, or the file was replaced): the reader read every frame
    /// the old ring had committed, attached to the new ring and goes on from its first frame.
    /// `lost`: frames of the old ring not delivered since the last frame read (its ring indices).
    /// The geometry may have changed.
    Reattached { epoch: u64, lost: Option<Lost> },
}

/// Whether the ring's producer is there ([`RingReader::producer`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Producer {
    /// Its process runs (it may still be stalled: no frame for a while).
    Running { pid: u32 },
    /// It closed the ring (a clean stop).
    Closed,
    /// Its process is gone without closing the ring (killed, crashed).
    Gone { pid: u32 },
    /// The ring does not say (a producer that does not write its pid).
    Unknown,
}

/// Counters over the reader's life.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct ReaderStats {
    pub frames: u64,
    pub lost: u64,
    /// Copies discarded because the writer overwrote the slot meanwhile.
    pub torn: u64,
    /// Times the reader was lapped.
    pub overruns: u64,
    pub reattached: u64,
}

/// No frame for this long: the reader checks, at each wait, whether the file was replaced.
pub const IDLE: Duration = Duration::from_millis(50);
/// While frames come: how often the reader checks whether the file was replaced.
const IDENTITY_CHECK: Duration = Duration::from_secs(1);
/// A reader that has not caught up for this long checks all the same.
const OUTPACED_CHECK: Duration = Duration::from_secs(2);

pub struct RingReader {
    path: PathBuf,
    map: SharedMap,
    identity: (u64, u64),
    geometry: Geometry,
    slot_count: u32,
    stride: u64,
    epoch: u64,
    next: u64,
    pending_loss: Option<Lost>,
    last_identity_check: Instant,
    last_frame: Instant,
    stats: ReaderStats,
}

/// What an attempt to copy the next frame did.
enum Copy {
    Copied,
    /// The frame was overwritten before or while it was copied: counted lost, move on.
    Lost,
    /// Its slot is still being written.
    Busy,
}

impl RingReader {
    /// Attaches to the ring at `path`, positioned at its newest committed frame (the frames
    /// before it were committed before this reader existed: they are not losses).
    pub fn open(path: &Path) -> Result<RingReader, RingError> {
        let mut reader = RingReader::attach(path)?;
        reader.next = reader
            .map
            .header()
            .write_seq
            .load(Ordering::Acquire)
            .saturating_sub(1);
        Ok(reader)
    }

    /// Attaches to the ring at `path`, positioned at its first frame.
    fn attach(path: &Path) -> Result<RingReader, RingError> {
        let io = |source| RingError::Io {
            path: path.into(),
            source,
        };
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .open(path)
            .map_err(|e| {
                if e.kind() == std::io::ErrorKind::PermissionDenied {
                    RingError::permission(path, e)
                } else {
                    io(e)
                }
            })?;
        let meta = file.metadata().map_err(io)?;
        let map = SharedMap::map(&file).map_err(|e| match e.kind() {
            std::io::ErrorKind::InvalidData => RingError::Geometry {
                path: path.into(),
                reason: format!("file of {} bytes: {e}", meta.len()),
            },
            _ => io(e),
        })?;
        let (geometry, slot_count, stride, epoch) = validate(&map, path)?;
        Ok(RingReader {
            path: path.into(),
            map,
            identity: (meta.dev(), meta.ino()),
            geometry,
            slot_count,
            stride,
            epoch,
            next: 0,
            pending_loss: None,
            last_identity_check: Instant::now(),
            last_frame: Instant::now(),
            stats: ReaderStats::default(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Whether the producer is there: the ring's state and its pid (signal 0: a process of
    /// another user counts as running; a pid namespace apart from the producer's cannot tell).
    pub fn producer(&self) -> Producer {
        let h = self.map.header();
        if h.state.load(Ordering::Acquire) == STATE_CLOSED {
            return Producer::Closed;
        }
        let pid = h.producer_pid.load(Ordering::Relaxed);
        if pid == 0 || pid > i32::MAX as u32 {
            return Producer::Unknown;
        }
        match nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), None) {
            Err(nix::errno::Errno::ESRCH) => Producer::Gone { pid },
            _ => Producer::Running { pid },
        }
    }

    /// How long since the last frame read (or since attaching).
    pub fn idle(&self) -> Duration {
        self.last_frame.elapsed()
    }

    pub fn geometry(&self) -> &Geometry {
        &self.geometry
    }

    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    pub fn stats(&self) -> ReaderStats {
        self.stats
    }

    /// Reads the next frame into `out`, waiting up to `timeout`. `out` must have the ring's
    /// geometry (after a [`ReadEvent::Reattached`] that changed it, make a new one); a buffer of
    /// another geometry is an error, never a silently wrong frame. The deadline holds whatever
    /// the producer does (a slot that stays "being written" included).
    pub fn read(&mut self, out: &mut RfFrame, timeout: Duration) -> Result<ReadEvent, RingError> {
        if out.geometry() != &self.geometry {
            return Err(RingError::Buffer {
                path: self.path.clone(),
                ring: self.geometry,
                buffer: *out.geometry(),
            });
        }
        let deadline = Instant::now() + timeout;
        loop {
            // A reader that never catches up (a producer faster than it, committing into a
            // ring already replaced) still looks once a second; what it had not read of the old
            // ring is then reported lost.
            if self.last_identity_check.elapsed() >= OUTPACED_CHECK {
                if let Some(event) = self.check_producer()? {
                    return Ok(event);
                }
            }
            let h = self.map.header();
            let written = h.write_seq.load(Ordering::Acquire);
            if written > self.next {
                if written - self.next > self.slot_count as u64 {
                    // Lapped: everything from `next` up to the newest frame is gone.
                    self.stats.overruns += 1;
                    self.lose(written - 1 - self.next);
                }
                match self.try_copy(out) {
                    Copy::Copied => {
                        self.last_frame = Instant::now();
                        return Ok(ReadEvent::Frame {
                            lost: self.pending_loss.take(),
                        });
                    }
                    Copy::Lost => continue,
                    Copy::Busy => {
                        // A commit takes microseconds; a slot busy past the deadline is a
                        // producer that died mid-commit or does not follow the protocol.
                        if Instant::now() >= deadline {
                            return Ok(ReadEvent::TimedOut);
                        }
                        std::thread::yield_now();
                        continue;
                    }
                }
            }
            // Caught up: the time to look for a restarted producer.
            if let Some(event) = self.check_producer()? {
                return Ok(event);
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(ReadEvent::TimedOut);
            }
            // Sleep until a commit, the deadline, or the next identity check.
            let h = self.map.header();
            let seen = h.notify.load(Ordering::SeqCst);
            h.waiters.fetch_add(1, Ordering::SeqCst);
            if h.write_seq.load(Ordering::SeqCst) <= self.next {
                futex_wait(&h.notify, seen, (deadline - now).min(IDLE));
            }
            h.waiters.fetch_sub(1, Ordering::SeqCst);
        }
    }

    /// Counts `count` frames from `next` as lost and moves past them.
    fn lose(&mut self, count: u64) {
        if count == 0 {
            return;
        }
        self.stats.lost += count;
        match &mut self.pending_loss {
            Some(l) => l.count += count,
            None => {
                self.pending_loss = Some(Lost {
                    first: self.next,
                    count,
                })
            }
        }
        self.next += count;
    }

    /// Copies frame `next` if it is intact.
    fn try_copy(&mut self, out: &mut RfFrame) -> Copy {
        let n = self.next;
        let offset = HEADER_SIZE + (n % self.slot_count as u64) * self.stride;
        let words = out.words_mut();
        let Some((slot, payload)) = self.map.slot(offset, words.len()) else {
            // Unreachable: the slots were validated at attach and `out` has the ring's geometry.
            self.lose(1);
            return Copy::Lost;
        };
        let expected = 2 * n + 2;
        let before = slot.seq.load(Ordering::Acquire);
        if before != expected {
            if before > expected {
                // Overwritten by a later frame before we got to it.
                self.lose(1);
                return Copy::Lost;
            }
            // Below: the writer is committing it right now; look again.
            return Copy::Busy;
        }
        for (dst, src) in words.iter_mut().zip(payload) {
            *dst = src.load(Ordering::Relaxed);
        }
        let frame_number = slot.frame_number.load(Ordering::Relaxed);
        let ticks = slot.digitiser_ticks.load(Ordering::Relaxed);
        let host_ns = slot.host_ns.load(Ordering::Relaxed);
        fence(Ordering::Acquire);
        if slot.seq.load(Ordering::Relaxed) != expected {
            self.stats.torn += 1;
            self.lose(1);
            return Copy::Lost;
        }
        out.ring_index = n;
        out.frame_number = frame_number;
        out.digitiser_ticks = ticks;
        out.committed = HostTime::from_nanos(host_ns);
        self.next = n + 1;
        self.stats.frames += 1;
        Copy::Copied
    }

    /// Re-attaches when the producer restarted; `None` while the ring is the same. Called when
    /// caught up (the old ring has nothing left to read), or after [`OUTPACED_CHECK`] without
    /// catching up (what is left of the old ring is then counted lost).
    fn check_producer(&mut self) -> Result<Option<ReadEvent>, RingError> {
        let h = self.map.header();
        let epoch = h.epoch.load(Ordering::Acquire);
        let closed = h.state.load(Ordering::Acquire) == STATE_CLOSED;
        let interval = if closed {
            Duration::ZERO
        } else if self.last_frame.elapsed() >= IDLE {
            IDLE
        } else {
            IDENTITY_CHECK
        };
        let mut replaced = false;
        if self.last_identity_check.elapsed() >= interval {
            self.last_identity_check = Instant::now();
            replaced = match std::fs::metadata(&self.path) {
                Ok(m) => (m.dev(), m.ino()) != self.identity,
                Err(_) => false,
            };
        }
        if epoch == self.epoch && !replaced {
            return Ok(None);
        }
        match RingReader::attach(&self.path) {
            Ok(fresh) if fresh.epoch != self.epoch || replaced => {
                tracing::info!(ring = %self.path.display(), epoch = fresh.epoch, "RF ring producer restarted: re-attached");
                let unread = self
                    .map
                    .header()
                    .write_seq
                    .load(Ordering::Acquire)
                    .saturating_sub(self.next);
                self.lose(unread);
                let lost = self.pending_loss.take();
                let stats = self.stats;
                *self = fresh;
                self.stats = stats;
                self.stats.reattached += 1;
                Ok(Some(ReadEvent::Reattached {
                    epoch: self.epoch,
                    lost,
                }))
            }
            Ok(_) => Ok(None),
            // The new ring is still being made, or not there yet: keep waiting on the old one.
            Err(RingError::Io { .. }) | Err(RingError::NotReady { .. }) => Ok(None),
            Err(e) => Err(e),
        }
    }
}

/// Checks a mapped header; returns geometry, slot count, stride and epoch.
fn validate(map: &SharedMap, path: &Path) -> Result<(Geometry, u32, u64, u64), RingError> {
    let h = map.header();
    let a = Ordering::Acquire;
    let magic = h.magic.load(a);
    if magic != MAGIC {
        return Err(RingError::Magic {
            path: path.into(),
            found: magic,
        });
    }
    let version = h.version.load(a);
    if version != LAYOUT_VERSION {
        return Err(RingError::Version {
            path: path.into(),
            found: version,
        });
    }
    if h.state.load(a) == STATE_INITIALISING {
        return Err(RingError::NotReady { path: path.into() });
    }
    let bad = |reason: String| RingError::Geometry {
        path: path.into(),
        reason,
    };
    if h.header_size.load(a) as u64 != HEADER_SIZE {
        return Err(bad(format!(
            "header size {} (expected {HEADER_SIZE})",
            h.header_size.load(a)
        )));
    }
    if h.sample_type.load(a) != SAMPLE_INT16 {
        return Err(bad(format!(
            "sample type {} (only 1 = int16 is defined)",
            h.sample_type.load(a)
        )));
    }
    let geometry = Geometry {
        vectors: h.vectors.load(a),
        samples: h.samples.load(a),
        sample_bits: h.sample_bits.load(a),
        sample_rate_hz: f64::from_bits(h.sample_rate_hz.load(a)),
        vector_pitch_mm: f64::from_bits(h.vector_pitch_mm.load(a)),
        axial_spacing_mm: f64::from_bits(h.axial_spacing_mm.load(a)),
    };
    geometry.check().map_err(|r| bad(r.to_string()))?;
    let payload = h.payload_bytes.load(a);
    if payload != geometry.payload_bytes() {
        return Err(bad(format!(
            "payload of {payload} bytes for {} int16 samples",
            geometry.len()
        )));
    }
    let slot_count = h.slot_count.load(a);
    if slot_count < 2 {
        return Err(bad(format!("{slot_count} slots (at least 2)")));
    }
    let stride = h.slot_stride.load(a);
    if stride < SLOT_HEADER_SIZE + payload.div_ceil(8) * 8 || stride % 8 != 0 {
        return Err(bad(format!(
            "slot stride {stride} too small for a {payload}-byte payload, or not a multiple of 8"
        )));
    }
    let needed = HEADER_SIZE + stride * slot_count as u64;
    if map.len() < needed {
        return Err(bad(format!(
            "file of {} bytes, {slot_count} slots of {stride} need {needed}",
            map.len()
        )));
    }
    Ok((geometry, slot_count, stride, h.epoch.load(a)))
}
