//! The RF ring: commit-to-reader latency with the reader waiting (futex), against a polling
//! reader in the same run; and sustained copy throughput of full 127 × 3818 frames, against
//! plain memcpy of the same bytes.
//!
//! Run: `cargo bench -p freehand-digitiser --bench ring`. Results: BENCHMARKS.md.

use criterion::{black_box, criterion_group, Criterion, Throughput};
use freehand_clock::HostTime;
use freehand_digitiser::{Geometry, ReadEvent, RfFrame, RingReader, RingWriter};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// How the reader waits.
#[derive(Clone, Copy)]
enum Waiting {
    /// `RingReader::read` with a timeout: sleeps on the ring's futex.
    Futex,
    /// The naive alternative: poll without blocking, sleep 100 µs between polls.
    Poll100us,
}

/// Commits `frames` frames at `fps`; the reader measures commit → frame copied out.
fn latency(path: &Path, g: Geometry, fps: f64, frames: usize, waiting: Waiting) -> Vec<f64> {
    let mut writer = RingWriter::create(path, g, 8).unwrap();
    let mut reader = RingReader::open(path).unwrap();
    let done = Arc::new(AtomicBool::new(false));
    let writer_done = done.clone();
    let producer = std::thread::spawn(move || {
        let samples = vec![7i16; g.len()];
        let period = Duration::from_secs_f64(1.0 / fps);
        for k in 0..frames as u64 {
            std::thread::sleep(period);
            writer.commit(k, k, &samples);
        }
        std::thread::sleep(Duration::from_millis(50));
        writer_done.store(true, Ordering::SeqCst);
    });
    let mut frame = RfFrame::new(g);
    let mut us = Vec::with_capacity(frames);
    while !done.load(Ordering::SeqCst) {
        let timeout = match waiting {
            Waiting::Futex => Duration::from_millis(20),
            Waiting::Poll100us => Duration::ZERO,
        };
        match reader.read(&mut frame, timeout).unwrap() {
            ReadEvent::Frame { .. } => {
                let now = HostTime::now();
                us.push(now.signed_nanos_since(frame.committed) as f64 / 1e3);
            }
            ReadEvent::TimedOut => {
                if let Waiting::Poll100us = waiting {
                    std::thread::sleep(Duration::from_micros(100));
                }
            }
            ReadEvent::Reattached { .. } => {}
        }
    }
    producer.join().unwrap();
    us
}

fn report(label: &str, mut us: Vec<f64>) {
    us.sort_by(f64::total_cmp);
    let q = |p: f64| us[((us.len() - 1) as f64 * p) as usize];
    println!(
        "latency {label}: n {} p50 {:.1} µs p99 {:.1} µs max {:.1} µs",
        us.len(),
        q(0.5),
        q(0.99),
        us[us.len() - 1]
    );
}

fn latency_harness() {
    let dir = tempfile::tempdir().unwrap();
    let small = Geometry::new(1, 32, 14, 66.67e6, 0.3);
    let full = Geometry::linear_probe();
    for (label, waiting) in [
        ("futex", Waiting::Futex),
        ("poll-100us (baseline)", Waiting::Poll100us),
    ] {
        report(
            &format!("{label}, 64-byte frames at 1000/s"),
            latency(&dir.path().join("l1"), small, 1000.0, 3000, waiting),
        );
        report(
            &format!("{label}, full frames at 30/s"),
            latency(&dir.path().join("l2"), full, 30.0, 300, waiting),
        );
    }
}

fn throughput(c: &mut Criterion) {
    let dir = tempfile::tempdir().unwrap();
    let g = Geometry::linear_probe();
    let path = dir.path().join("t");
    let mut writer = RingWriter::create(&path, g, 8).unwrap();
    let mut reader = RingReader::open(&path).unwrap();
    let source = RfFrame::new(g);
    let mut frame = RfFrame::new(g);
    let mut group = c.benchmark_group("ring-full-frame");
    group.throughput(Throughput::Bytes(g.payload_bytes()));
    group.bench_function("commit", |b| {
        b.iter(|| writer.commit_words(1, 2, black_box(source.words())))
    });
    group.bench_function("commit+read", |b| {
        b.iter(|| {
            writer.commit_words(1, 2, source.words());
            black_box(reader.read(&mut frame, Duration::ZERO).unwrap());
        })
    });
    let mut dst = vec![0u64; source.words().len()];
    group.bench_function("memcpy (baseline)", |b| {
        b.iter(|| {
            dst.copy_from_slice(black_box(source.words()));
            black_box(&dst);
        })
    });
    group.finish();
}

criterion_group!(benches, throughput);

fn main() {
    latency_harness();
    benches();
    Criterion::default().configure_from_args().final_summary();
}
