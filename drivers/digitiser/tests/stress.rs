//! Concurrent writer and reader over the ring.
//!
//! - More than a million small frames with checksummed payloads, the writer faster than the
//!   reader: no torn frame is ever accepted, and every frame the reader did not get is reported
//!   lost.
//! - Large frames into a two-slot ring: the writer overwrites the slot being copied (on two cores
//!   because both run at once, on one because the scheduler preempts a copy that takes a
//!   millisecond), so the reader must catch and discard [`MIN_TORN`] torn copies: the torn path is
//!   shown to run whatever the machine's load. Small frames cannot show it on a busy machine:
//!   with one core between the two threads a 64-byte copy is practically never interrupted.

use freehand_digitiser::{Geometry, ReadEvent, RfFrame, RingReader, RingWriter};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

const FRAMES: u64 = 1_200_000;
const SAMPLES: usize = 32;
/// Torn copies the large-frame reader must have seen and discarded.
const MIN_TORN: u64 = 3;
/// A large frame: 128 vectors of 32 768 samples (8 MiB), whose copy takes about a millisecond.
const LARGE_VECTORS: u32 = 128;
const LARGE_SAMPLES: u32 = 32 << 10;
/// The large-frame writer's limit while waiting for torn copies.
const LARGE_MAX_FRAMES: u64 = 20_000;

/// Frame k: its index in the first four samples, a CRC of the rest in the next two, then data.
fn payload(k: u64, out: &mut [i16]) {
    let mut x = k.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    for s in out[6..].iter_mut() {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        *s = x as i16;
    }
    for (i, s) in out[..4].iter_mut().enumerate() {
        *s = (k >> (16 * i)) as i16;
    }
    let crc = crc32fast::hash(bytemuck::cast_slice(&out[6..]));
    out[4] = crc as i16;
    out[5] = (crc >> 16) as i16;
}

#[test]
fn a_million_frames_no_torn_frame_every_loss_reported() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("stress-ring");
    let g = Geometry::new(1, SAMPLES as u32, 14, 66.67e6, 0.3);
    let mut writer = RingWriter::create(&path, g, 8).unwrap();
    let mut reader = RingReader::open(&path).unwrap();
    let done = Arc::new(AtomicBool::new(false));
    let writer_done = done.clone();
    let producer = std::thread::spawn(move || {
        let mut buf = vec![0i16; SAMPLES];
        for k in 0..FRAMES {
            payload(k, &mut buf);
            writer.commit(k, k * 10, &buf);
        }
        writer_done.store(true, Ordering::SeqCst);
        // Keep the ring open until the reader has drained it.
        std::thread::sleep(Duration::from_millis(300));
        writer.committed()
    });

    let mut frame = RfFrame::new(g);
    let mut expect_next = 0u64;
    let (mut read, mut lost) = (0u64, 0u64);
    let mut expected = vec![0i16; SAMPLES];
    loop {
        match reader.read(&mut frame, Duration::from_millis(100)).unwrap() {
            ReadEvent::Frame { lost: gap } => {
                if let Some(gap) = gap {
                    assert_eq!(
                        gap.first, expect_next,
                        "a loss is reported where it happened"
                    );
                    lost += gap.count;
                    expect_next += gap.count;
                }
                assert_eq!(
                    frame.ring_index, expect_next,
                    "no frame skipped without a loss report"
                );
                let s = frame.samples();
                let k = (0..4).fold(0u64, |acc, i| acc | ((s[i] as u16 as u64) << (16 * i)));
                assert_eq!(k, frame.ring_index, "payload of another frame");
                assert_eq!(frame.frame_number, k);
                payload(k, &mut expected);
                assert_eq!(s, &expected[..], "torn frame {k} accepted");
                read += 1;
                expect_next += 1;
                // The reader is slower than the writer: a little work per frame.
                if read % 64 == 0 {
                    std::thread::yield_now();
                }
            }
            ReadEvent::TimedOut if done.load(Ordering::SeqCst) => break,
            ReadEvent::TimedOut => {}
            ReadEvent::Reattached { .. } => panic!("no restart in this test"),
        }
    }
    let committed = producer.join().unwrap();
    assert_eq!(committed, FRAMES);
    // The reader started at the newest frame when it attached (frame 0 here).
    assert_eq!(read + lost, committed, "read {read} + lost {lost}");
    let stats = reader.stats();
    assert_eq!(stats.frames, read);
    assert_eq!(stats.lost, lost);
    eprintln!(
        "read {read}, lost {lost} in {} overruns, {} torn copies discarded",
        stats.overruns, stats.torn
    );
    assert!(
        lost > 0,
        "the writer was faster: some frames must have been lapped"
    );
}

#[test]
fn large_frames_torn_copies_are_caught_and_discarded() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("torn-ring");
    let g = Geometry::new(LARGE_VECTORS, LARGE_SAMPLES, 14, 66.67e6, 0.3);
    let mut writer = RingWriter::create(&path, g, 2).unwrap();
    let mut reader = RingReader::open(&path).unwrap();
    let done = Arc::new(AtomicBool::new(false));
    let enough_torn = Arc::new(AtomicBool::new(false));
    let writer_done = done.clone();
    let writer_may_stop = enough_torn.clone();
    let producer = std::thread::spawn(move || {
        // Frame k: every word holds k, so any mix of two frames is seen.
        let mut words = vec![0u64; (LARGE_VECTORS * LARGE_SAMPLES) as usize / 4];
        let mut k = 0;
        while !writer_may_stop.load(Ordering::Relaxed) && k < LARGE_MAX_FRAMES {
            words.fill(k);
            writer.commit_words(k, k, &words);
            k += 1;
        }
        writer_done.store(true, Ordering::SeqCst);
        std::thread::sleep(Duration::from_millis(300));
        writer.committed()
    });

    let mut frame = RfFrame::new(g);
    let mut read = 0u64;
    loop {
        match reader.read(&mut frame, Duration::from_millis(100)).unwrap() {
            ReadEvent::Frame { .. } => {
                let k = frame.ring_index;
                assert_eq!(frame.frame_number, k);
                if let Some(w) = frame.words().iter().find(|&&w| w != k) {
                    panic!("torn frame {k} accepted: it holds words of frame {w}");
                }
                read += 1;
                if reader.stats().torn >= MIN_TORN {
                    enough_torn.store(true, Ordering::Relaxed);
                }
            }
            ReadEvent::TimedOut if done.load(Ordering::SeqCst) => break,
            ReadEvent::TimedOut => {}
            ReadEvent::Reattached { .. } => panic!("no restart in this test"),
        }
    }
    let committed = producer.join().unwrap();
    let stats = reader.stats();
    eprintln!(
        "large frames: read {read} of {committed}, {} torn copies discarded",
        stats.torn
    );
    assert!(
        stats.torn >= MIN_TORN,
        "{} torn copies in {committed} frames: the torn path did not run",
        stats.torn
    );
}
