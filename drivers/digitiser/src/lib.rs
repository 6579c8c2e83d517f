//! The digitiser's RF ring in shared memory: both ends, for freehand.
//!
//! The digitiser's acquisition process (the vendor SDK; in C, with `include/freehand_ring.h`)
//! writes RF frames into a file under /dev/shm; freehand reads them. Layout: docs/rf-ring.md.
//! - [`layout`]: the header and slot structs, the geometry, their validation;
//! - [`ring`]: the mapping and the futex, the crate's only `unsafe` code;
//! - [`RingWriter`]: create a ring, commit frames (wait-free);
//! - [`RingReader`]: read frames, never torn, every loss reported, producer restarts followed;
//! - [`RfFrame`]: a preallocated frame buffer;
//! - [`emulator`]: frames from a source (a synthetic test pattern, a capture) paced into a ring.

pub mod emulator;
pub mod frame;
pub mod layout;
pub mod reader;
pub mod ring;
pub mod writer;

pub use frame::RfFrame;
pub use layout::Geometry;
pub use reader::{Lost, Producer, ReadEvent, ReaderStats, RingReader};
pub use writer::{RingWriter, WriterStats};

use std::path::PathBuf;

/// Why a ring could not be created or attached.
#[derive(Debug, thiserror::Error)]
pub enum RingError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a freehand RF ring (magic 0x{found:016X} at offset 0)")]
    Magic { path: PathBuf, found: u64 },
    #[error(
        "{path}: ring layout version {found}, this build reads version {}",
        layout::LAYOUT_VERSION
    )]
    Version { path: PathBuf, found: u32 },
    #[error("{path}: impossible ring geometry: {reason}")]
    Geometry { path: PathBuf, reason: String },
    #[error("{path}: the producer has not finished creating the ring")]
    NotReady { path: PathBuf },
    #[error("{path}: permission denied ({mode}): this process (uid {uid}, gid {gid}) maps the ring read-write; the producer must create it mode 0660 in a group this process is in (docs/rf-ring.md)")]
    Permission {
        path: PathBuf,
        /// The file's mode and owner as found, e.g. "mode 0644, owner uid 1001 gid 1001".
        mode: String,
        uid: u32,
        gid: u32,
    },
    #[error("{path}: frame buffer of {} × {} samples for a ring of {} × {}: make the buffer from the ring's geometry", buffer.vectors, buffer.samples, ring.vectors, ring.samples)]
    Buffer {
        path: PathBuf,
        ring: Geometry,
        buffer: Geometry,
    },
}

impl RingError {
    /// A refused open of the ring at `path`, with the file's mode and owner and who asked.
    pub(crate) fn permission(path: &std::path::Path, _refusal: std::io::Error) -> RingError {
        use std::os::unix::fs::MetadataExt;
        let mode = match std::fs::metadata(path) {
            Ok(m) => format!(
                "mode {:04o}, owner uid {} gid {}",
                m.mode() & 0o7777,
                m.uid(),
                m.gid()
            ),
            Err(e) => format!("mode unknown: {e}"),
        };
        RingError::Permission {
            path: path.into(),
            mode,
            uid: nix::unistd::geteuid().as_raw(),
            gid: nix::unistd::getegid().as_raw(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn small() -> Geometry {
        Geometry::new(3, 5, 14, 66.67e6, 0.3)
    }

    fn pattern(k: u64, g: &Geometry) -> Vec<i16> {
        (0..g.len())
            .map(|i| (k as i16).wrapping_mul(31).wrapping_add(i as i16))
            .collect()
    }

    /// The ring as any other process with write access maps it.
    fn mapped_by_another_process(path: &std::path::Path) -> ring::SharedMap {
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(path)
            .unwrap();
        ring::SharedMap::map(&file).unwrap()
    }

    #[test]
    fn frames_round_trip_and_lapping_is_reported() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ring");
        let g = small();
        let mut w = RingWriter::create(&path, g, 4).unwrap();
        w.commit(100, 1000, &pattern(0, &g));
        let mut r = RingReader::open(&path).unwrap();
        let mut f = RfFrame::new(g);
        assert_eq!(
            r.read(&mut f, Duration::ZERO).unwrap(),
            ReadEvent::Frame { lost: None }
        );
        assert_eq!(
            (f.ring_index, f.frame_number, f.digitiser_ticks),
            (0, 100, 1000)
        );
        assert_eq!(f.samples(), &pattern(0, &g)[..]);
        assert_eq!(
            r.read(&mut f, Duration::from_millis(5)).unwrap(),
            ReadEvent::TimedOut
        );
        // Ten more frames into a 4-slot ring: the reader is lapped.
        for k in 1..=10 {
            w.commit(100 + k, 1000 + k, &pattern(k, &g));
        }
        let ev = r.read(&mut f, Duration::ZERO).unwrap();
        assert_eq!(
            ev,
            ReadEvent::Frame {
                lost: Some(Lost { first: 1, count: 9 })
            }
        );
        assert_eq!(f.ring_index, 10);
        assert_eq!(f.samples(), &pattern(10, &g)[..]);
        assert_eq!(r.stats().lost, 9);
        assert_eq!(r.stats().overruns, 1);
    }

    #[test]
    fn a_restarted_producer_is_followed() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ring");
        let g = small();
        let mut w = RingWriter::create(&path, g, 4).unwrap();
        w.commit(1, 1, &pattern(1, &g));
        let mut r = RingReader::open(&path).unwrap();
        let mut f = RfFrame::new(g);
        r.read(&mut f, Duration::ZERO).unwrap();
        drop(w);
        let g2 = Geometry::new(2, 8, 14, 40e6, 0.2);
        let mut w2 = RingWriter::create(&path, g2, 3).unwrap();
        w2.commit(7, 7, &pattern(7, &g2));
        let ev = r.read(&mut f, Duration::from_secs(1)).unwrap();
        assert_eq!(
            ev,
            ReadEvent::Reattached {
                epoch: w2.epoch(),
                lost: None
            }
        );
        assert_eq!(r.geometry(), &g2);
        // The old buffer is refused, not filled with the wrong geometry.
        let e = r.read(&mut f, Duration::ZERO).unwrap_err().to_string();
        assert!(
            e.contains("frame buffer of 3 × 5 samples for a ring of 2 × 8"),
            "{e}"
        );
        let mut f2 = RfFrame::new(g2);
        assert_eq!(
            r.read(&mut f2, Duration::ZERO).unwrap(),
            ReadEvent::Frame { lost: None }
        );
        assert_eq!(f2.frame_number, 7);
        assert_eq!(r.stats().reattached, 1);
    }

    #[test]
    fn a_restart_delivers_the_old_rings_last_frames_and_the_new_rings_first() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ring");
        let g = small();
        let mut w = RingWriter::create(&path, g, 8).unwrap();
        w.commit(1, 1, &pattern(1, &g));
        let mut r = RingReader::open(&path).unwrap();
        let mut f = RfFrame::new(g);
        assert_eq!(f.ring_index, 0);
        r.read(&mut f, Duration::ZERO).unwrap();
        // Two more frames the reader has not read yet, then the producer is replaced and the
        // new one commits three before the reader looks.
        w.commit(2, 2, &pattern(2, &g));
        w.commit(3, 3, &pattern(3, &g));
        std::mem::forget(w); // killed: the old ring is never closed
        let mut w2 = RingWriter::create(&path, g, 8).unwrap();
        for k in 10..13 {
            w2.commit(k, k, &pattern(k, &g));
        }
        let mut numbers = Vec::new();
        let mut reattached = 0;
        while numbers.len() < 5 {
            match r.read(&mut f, Duration::from_secs(1)).unwrap() {
                ReadEvent::Frame { lost } => {
                    assert_eq!(lost, None);
                    numbers.push(f.frame_number);
                }
                ReadEvent::Reattached { lost, .. } => {
                    assert_eq!(lost, None);
                    reattached += 1;
                }
                ReadEvent::TimedOut => panic!("frames {numbers:?} only"),
            }
        }
        assert_eq!(numbers, [2, 3, 10, 11, 12]);
        assert_eq!((reattached, r.stats().lost), (1, 0));
    }

    #[test]
    fn a_reader_outpaced_by_a_replaced_producer_still_follows_the_new_ring() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ring");
        let g = small();
        let mut old = RingWriter::create(&path, g, 64).unwrap();
        old.commit(0, 0, &pattern(0, &g));
        let mut r = RingReader::open(&path).unwrap();
        let mut f = RfFrame::new(g);
        r.read(&mut f, Duration::ZERO).unwrap();
        // Another producer takes the path; the old one goes on, twice as fast as the reader.
        let mut new = RingWriter::create(&path, g, 8).unwrap();
        new.commit(100, 0, &pattern(100, &g));
        let start = std::time::Instant::now();
        let lost = loop {
            assert!(
                start.elapsed() < Duration::from_secs(5),
                "never re-attached"
            );
            for _ in 0..2 {
                let k = old.committed();
                old.commit(k, k, &pattern(k, &g));
            }
            match r.read(&mut f, Duration::ZERO).unwrap() {
                ReadEvent::Reattached { lost, .. } => break lost,
                _ => std::thread::sleep(Duration::from_millis(2)),
            }
        };
        let lost = lost.expect("the old ring's unread frames reported");
        assert!(lost.count > 0);
        assert_eq!(r.stats().frames + r.stats().lost, old.committed());
        assert_eq!(
            r.read(&mut f, Duration::ZERO).unwrap(),
            ReadEvent::Frame { lost: None }
        );
        assert_eq!(f.frame_number, 100);
    }

    #[test]
    fn frames_a_restarted_producer_committed_past_a_ring_are_reported_lost() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ring");
        let g = small();
        let w = RingWriter::create(&path, g, 4).unwrap();
        let mut r = RingReader::open(&path).unwrap();
        let mut f = RfFrame::new(g);
        drop(w);
        let mut w2 = RingWriter::create(&path, g, 4).unwrap();
        for k in 0..10 {
            w2.commit(k, k, &pattern(k, &g));
        }
        assert!(matches!(
            r.read(&mut f, Duration::from_secs(1)).unwrap(),
            ReadEvent::Reattached { lost: None, .. }
        ));
        assert_eq!(
            r.read(&mut f, Duration::ZERO).unwrap(),
            ReadEvent::Frame {
                lost: Some(Lost { first: 0, count: 9 })
            }
        );
        assert_eq!(f.frame_number, 9);
    }

    #[test]
    fn a_slot_left_half_written_does_not_hold_the_reader_past_its_deadline() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ring");
        let g = small();
        let mut w = RingWriter::create(&path, g, 4).unwrap();
        let mut r = RingReader::open(&path).unwrap();
        let mut f = RfFrame::new(g);
        // A producer not following the protocol: the write sequence runs ahead of the slots.
        let map = mapped_by_another_process(&path);
        map.header()
            .write_seq
            .store(1, std::sync::atomic::Ordering::SeqCst);
        let start = std::time::Instant::now();
        assert_eq!(
            r.read(&mut f, Duration::from_millis(50)).unwrap(),
            ReadEvent::TimedOut
        );
        assert!(start.elapsed() < Duration::from_secs(2));
        // The producer commits it after all: it is read.
        map.header()
            .write_seq
            .store(0, std::sync::atomic::Ordering::SeqCst);
        w.commit(5, 5, &pattern(5, &g));
        assert_eq!(
            r.read(&mut f, Duration::ZERO).unwrap(),
            ReadEvent::Frame { lost: None }
        );
        assert_eq!(f.frame_number, 5);
    }

    #[test]
    fn a_reader_that_died_waiting_costs_the_writer_a_bounded_number_of_wakes() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ring");
        let g = small();
        let mut w = RingWriter::create(&path, g, 4).unwrap();
        // A reader killed in its wait: counted in the header, never to decrement it.
        let map = mapped_by_another_process(&path);
        map.header()
            .waiters
            .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        for k in 0..200 {
            w.commit(k, k, &pattern(k, &g));
        }
        let s = w.stats();
        assert_eq!(s.wakes, writer::STALE_AFTER as u64, "{s:?}");
        assert_eq!((s.woken, s.stale_waiters), (0, 1));
        // A live reader waiting on top of the dead one is still woken.
        let mut r = RingReader::open(&path).unwrap();
        let t = std::thread::spawn(move || {
            let mut f = RfFrame::new(g);
            r.read(&mut f, Duration::ZERO).unwrap();
            let ev = r.read(&mut f, Duration::from_secs(5)).unwrap();
            (ev, f.frame_number)
        });
        let before = w.stats().woken;
        let start = std::time::Instant::now();
        while w.stats().woken == before && start.elapsed() < Duration::from_secs(5) {
            std::thread::sleep(Duration::from_millis(20));
            w.commit(500, 0, &pattern(0, &g));
        }
        let (ev, n) = t.join().unwrap();
        assert_eq!((ev, n), (ReadEvent::Frame { lost: None }, 500));
        assert!(w.stats().woken > before, "{:?}", w.stats());
    }

    #[test]
    fn the_ring_is_group_writable_whatever_the_umask_and_says_who_made_it() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ring");
        let w = RingWriter::create(&path, small(), 4).unwrap();
        let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o660);
        let r = RingReader::open(&path).unwrap();
        assert_eq!(
            r.producer(),
            Producer::Running {
                pid: std::process::id()
            }
        );
        drop(w);
        assert_eq!(r.producer(), Producer::Closed);
    }

    #[test]
    fn a_refused_open_names_the_mode_and_who_asked() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ring");
        drop(RingWriter::create(&path, small(), 4).unwrap());
        let denied = std::io::Error::from(std::io::ErrorKind::PermissionDenied);
        let e = RingError::permission(&path, denied).to_string();
        assert!(e.contains("permission denied (mode 0660, owner uid"), "{e}");
        assert!(e.contains("mode 0660 in a group this process is in"), "{e}");
    }

    #[test]
    fn bad_headers_are_refused_saying_why() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ring");
        std::fs::write(&path, vec![0u8; 8192]).unwrap();
        let e = RingReader::open(&path).err().unwrap().to_string();
        assert!(
            e.contains("not a freehand RF ring (magic 0x0000000000000000"),
            "{e}"
        );
        std::fs::write(&path, b"short").unwrap();
        let e = RingReader::open(&path).err().unwrap().to_string();
        assert!(
            e.contains("impossible ring geometry: file of 5 bytes"),
            "{e}"
        );
        drop(RingWriter::create(&path, small(), 4).unwrap());
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[8] = 9; // version
        std::fs::write(&path, &bytes).unwrap();
        let e = RingReader::open(&path).err().unwrap().to_string();
        assert!(e.contains("ring layout version 9"), "{e}");
        bytes[8] = 1;
        bytes[24..28].copy_from_slice(&0u32.to_le_bytes()); // vectors
        std::fs::write(&path, &bytes).unwrap();
        let e = RingReader::open(&path).err().unwrap().to_string();
        assert!(e.contains("impossible ring geometry: zero vectors"), "{e}");
        bytes[24..28].copy_from_slice(&3u32.to_le_bytes());
        bytes.truncate(4200);
        std::fs::write(&path, &bytes).unwrap();
        let e = RingReader::open(&path).err().unwrap().to_string();
        assert!(e.contains("need"), "{e}");
        assert!(RingWriter::create(
            &path,
            Geometry {
                samples: 0,
                ..small()
            },
            4
        )
        .is_err());
    }

    #[test]
    fn a_waiting_reader_wakes_on_commit() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ring");
        let g = small();
        let mut w = RingWriter::create(&path, g, 4).unwrap();
        let mut r = RingReader::open(&path).unwrap();
        let t = std::thread::spawn(move || {
            let mut f = RfFrame::new(g);
            let start = std::time::Instant::now();
            let ev = r.read(&mut f, Duration::from_secs(5)).unwrap();
            (ev, f.frame_number, start.elapsed())
        });
        std::thread::sleep(Duration::from_millis(100));
        w.commit(42, 0, &pattern(0, &g));
        let (ev, n, waited) = t.join().unwrap();
        assert_eq!(ev, ReadEvent::Frame { lost: None });
        assert_eq!(n, 42);
        assert!(waited < Duration::from_secs(1), "{waited:?}");
    }
}
