//! The C header against the Rust layout: a producer written in C with
//! `include/freehand_ring.h`, compiled here by the system C compiler, creates a ring and commits
//! frames; the Rust reader reads every one of them intact. The producer keeps its own bounds (a
//! header scribbled on by another process does not steer its writes), makes the ring mode 0660
//! with its pid, and a reader that died waiting costs it a bounded number of wakes.

use freehand_digitiser::layout::{RingHeader, SlotHeader};
use freehand_digitiser::ring::SharedMap;
use freehand_digitiser::{Producer, ReadEvent, RfFrame, RingReader};
use std::mem::{offset_of, size_of};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

fn compile(dir: &Path) -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let exe = dir.join("producer");
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let status = Command::new(&cc)
        .args(["-std=c11", "-D_GNU_SOURCE", "-O2", "-Wall", "-Werror", "-I"])
        .arg(root.join("include"))
        .arg(root.join("tests/c/producer.c"))
        .arg("-o")
        .arg(&exe)
        .status()
        .unwrap_or_else(|e| panic!("cannot run the C compiler `{cc}`: {e}"));
    assert!(status.success(), "the C producer does not compile");
    exe
}

#[test]
fn c_layout_matches_rust() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(compile(dir.path()))
        .arg("--layout")
        .output()
        .unwrap();
    let text = String::from_utf8(out.stdout).unwrap();
    let words: Vec<&str> = text.split_whitespace().collect();
    let c: std::collections::HashMap<&str, usize> = words
        .chunks(2)
        .map(|p| (p[0], p[1].parse().unwrap()))
        .collect();
    assert_eq!(c["epoch"], offset_of!(RingHeader, epoch));
    assert_eq!(c["vectors"], offset_of!(RingHeader, vectors));
    assert_eq!(c["sample_rate_hz"], offset_of!(RingHeader, sample_rate_hz));
    assert_eq!(c["slot_count"], offset_of!(RingHeader, slot_count));
    assert_eq!(c["state"], offset_of!(RingHeader, state));
    assert_eq!(c["slot_stride"], offset_of!(RingHeader, slot_stride));
    assert_eq!(c["payload_bytes"], offset_of!(RingHeader, payload_bytes));
    assert_eq!(c["write_seq"], offset_of!(RingHeader, write_seq));
    assert_eq!(c["notify"], offset_of!(RingHeader, notify));
    assert_eq!(c["waiters"], offset_of!(RingHeader, waiters));
    assert_eq!(c["producer_pid"], offset_of!(RingHeader, producer_pid));
    assert_eq!(c["header"], size_of::<RingHeader>());
    assert_eq!(c["seq"], offset_of!(SlotHeader, seq));
    assert_eq!(c["frame_number"], offset_of!(SlotHeader, frame_number));
    assert_eq!(
        c["digitiser_ticks"],
        offset_of!(SlotHeader, digitiser_ticks)
    );
    assert_eq!(c["host_ns"], offset_of!(SlotHeader, host_ns));
    assert_eq!(c["payload_len"], offset_of!(SlotHeader, payload_len));
    assert_eq!(c["slot"], size_of::<SlotHeader>());
}

/// Waits for the producer's ring to appear and attaches.
fn attach(ring: &Path) -> RingReader {
    let start = Instant::now();
    loop {
        match RingReader::open(ring) {
            Ok(r) => return r,
            Err(_) if start.elapsed() < Duration::from_secs(5) => {
                std::thread::sleep(Duration::from_millis(1))
            }
            Err(e) => panic!("{e}"),
        }
    }
}

/// The ring mapped as any process with write access could map it.
fn map(ring: &Path) -> SharedMap {
    let file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(ring)
        .unwrap();
    SharedMap::map(&file).unwrap()
}

/// The producer's `wakes N` line.
fn wakes(stdout: &[u8]) -> u64 {
    let text = String::from_utf8_lossy(stdout);
    text.lines()
        .find_map(|l| l.strip_prefix("wakes "))
        .unwrap_or_else(|| panic!("no wakes line in {text:?}"))
        .parse()
        .unwrap()
}

#[test]
fn a_header_scribbled_on_does_not_steer_the_c_producer() {
    let dir = tempfile::tempdir().unwrap();
    let exe = compile(dir.path());
    let ring = dir.path().join("ring");
    let mut child = Command::new(exe)
        .arg(&ring)
        .arg("200")
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut reader = attach(&ring);
    let g = *reader.geometry();
    assert_eq!(
        reader.producer(),
        Producer::Running { pid: child.id() },
        "the producer's pid is in the header"
    );
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(&ring).unwrap().permissions().mode() & 0o777;
    assert_eq!(
        mode, 0o660,
        "the ring is group read-write whatever the umask"
    );
    // Another process rewrites the bounds: a stride far past the mapping, one slot.
    let m = map(&ring);
    m.header().slot_stride.store(1 << 40, Ordering::SeqCst);
    m.header().slot_count.store(1, Ordering::SeqCst);
    m.header().payload_bytes.store(1 << 30, Ordering::SeqCst);
    let status = child.wait().unwrap();
    assert!(status.success(), "the producer crashed: {status}");
    // Its frames still land where the reader (with the bounds it validated) expects them.
    let mut frame = RfFrame::new(g);
    let mut read = 0;
    while let ReadEvent::Frame { .. } = reader.read(&mut frame, Duration::ZERO).unwrap() {
        let k = frame.frame_number - 1000;
        for (i, &s) in frame.samples().iter().enumerate() {
            assert_eq!(s, (k as i64 * 7 + i as i64) as i16, "frame {k} sample {i}");
        }
        read += 1;
    }
    assert!(read > 0);
}

#[test]
fn a_reader_that_died_waiting_costs_the_c_producer_a_bounded_number_of_wakes() {
    let dir = tempfile::tempdir().unwrap();
    let exe = compile(dir.path());
    let ring = dir.path().join("ring");
    let child = Command::new(exe)
        .arg(&ring)
        .arg("200")
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let _reader = attach(&ring);
    // A reader killed in its wait: counted, never to decrement the count.
    map(&ring).header().waiters.fetch_add(1, Ordering::SeqCst);
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let n = wakes(&out.stdout);
    assert!(n <= 8, "{n} wakes for 200 commits with a dead waiter");
}

#[test]
fn rust_reader_reads_the_c_producers_frames() {
    let dir = tempfile::tempdir().unwrap();
    let exe = compile(dir.path());
    let ring = dir.path().join("ring");
    let frames = 300;
    let mut child = Command::new(exe)
        .arg(&ring)
        .arg(frames.to_string())
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    let mut reader = attach(&ring);
    let g = *reader.geometry();
    assert_eq!((g.vectors, g.samples, g.sample_bits), (4, 37, 14));
    let mut frame = RfFrame::new(g);
    let mut seen = Vec::new();
    let mut lost = 0;
    while seen.last().copied() != Some(frames as u64 - 1 + 1000)
        && start.elapsed() < Duration::from_secs(10)
    {
        if let ReadEvent::Frame { lost: gap } =
            reader.read(&mut frame, Duration::from_millis(100)).unwrap()
        {
            lost += gap.map_or(0, |l| l.count);
            let k = frame.frame_number - 1000;
            assert_eq!(frame.digitiser_ticks, k * 2222);
            for (i, &s) in frame.samples().iter().enumerate() {
                assert_eq!(s, (k as i64 * 7 + i as i64) as i16, "frame {k} sample {i}");
            }
            seen.push(frame.frame_number);
        }
    }
    assert!(child.wait().unwrap().success());
    assert_eq!(lost, 0, "a reader keeping up loses nothing");
    assert!(seen.len() >= frames - 1, "{} frames", seen.len());
    assert!(seen.windows(2).all(|w| w[1] == w[0] + 1));
}
