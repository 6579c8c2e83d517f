//! The C header against the Rust layout: a producer written in C with
//! `include/freehand_ring.h`, compiled here by the system C compiler, creates a ring and commits
//! frames; the Rust reader reads every one of them intact.

use freehand_digitiser::layout::{RingHeader, SlotHeader};
use freehand_digitiser::{ReadEvent, RfFrame, RingReader};
use std::mem::{offset_of, size_of};
use std::path::{Path, PathBuf};
use std::process::Command;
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

#[test]
fn rust_reader_reads_the_c_producers_frames() {
    let dir = tempfile::tempdir().unwrap();
    let exe = compile(dir.path());
    let ring = dir.path().join("ring");
    let frames = 300;
    let mut child = Command::new(exe)
        .arg(&ring)
        .arg(frames.to_string())
        .spawn()
        .unwrap();
    let start = Instant::now();
    let mut reader = loop {
        match RingReader::open(&ring) {
            Ok(r) => break r,
            Err(_) if start.elapsed() < Duration::from_secs(5) => {
                std::thread::sleep(Duration::from_millis(1))
            }
            Err(e) => panic!("{e}"),
        }
    };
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
