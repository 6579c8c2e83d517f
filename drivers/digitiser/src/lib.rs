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
pub use reader::{Lost, ReadEvent, ReaderStats, RingReader};
pub use writer::RingWriter;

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
        assert_eq!(ev, ReadEvent::Reattached { epoch: w2.epoch() });
        assert_eq!(r.geometry(), &g2);
        let mut f2 = RfFrame::new(g2);
        assert_eq!(
            r.read(&mut f2, Duration::ZERO).unwrap(),
            ReadEvent::Frame { lost: None }
        );
        assert_eq!(f2.frame_number, 7);
        assert_eq!(r.stats().reattached, 1);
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
