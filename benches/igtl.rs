//! The OpenIGTLink server's work per frame, on one core, at the cart's full geometry: the
//! envelope (127 vectors × 477 samples) made an 8-bit B-mode image (log compression, rows across
//! the vectors), its IMAGE message encoded (header, CRC-64 of the 60 kB body) and its two
//! TRANSFORMs; against the copy of the envelope the tracking stage makes to hand it over (the
//! frame path's share), as baseline.
//!
//! Run: `taskset -c 1 cargo bench --bench igtl`. Results: BENCHMARKS.md.

use criterion::{criterion_group, criterion_main, Criterion};
use freehand::igtl::{Image, MessageWriter};
use freehand::signal::{EnvelopeFrame, EnvelopeGeometry};
use freehand_clock::HostTime;
use nalgebra::Matrix4;
use std::hint::black_box;

const VECTORS: u32 = 127;
const SAMPLES: u32 = 477;

fn envelope() -> EnvelopeFrame {
    let geometry = EnvelopeGeometry {
        vectors: VECTORS,
        samples: SAMPLES,
        vector_pitch_mm: 0.3,
        axial_spacing_mm: 0.0924,
        decimation: 8,
        log_compressed: false,
        full_scale: 8192.0,
    };
    let mut x = 0x2545_f491_4f6c_dd1du64;
    let n = (VECTORS * SAMPLES) as usize;
    let data = (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x % 4000) as f32
        })
        .collect();
    EnvelopeFrame {
        geometry,
        ring_index: 0,
        frame_number: 0,
        digitiser_ticks: 0,
        committed: HostTime::from_nanos(0),
        data,
        noise: vec![0.0; n],
    }
}

fn bench(c: &mut Criterion) {
    let frame = envelope();
    let mut copy = frame.clone();
    c.bench_function("hand over: copy the envelope (baseline)", |b| {
        b.iter(|| copy.data.copy_from_slice(black_box(&frame.data)))
    });
    let mut pixels = vec![0u8; (VECTORS * SAMPLES) as usize];
    c.bench_function("B-mode image of the envelope", |b| {
        b.iter(|| frame.bmode_rows(60.0, black_box(&mut pixels)))
    });
    let mut writer = MessageWriter::default();
    let mut out = Vec::with_capacity(pixels.len() + 256);
    let m = frame.geometry.image_to_probe();
    c.bench_function("IMAGE and two TRANSFORM messages", |b| {
        b.iter(|| {
            writer.image(
                &mut out,
                "Image_Reference",
                0,
                &Image {
                    width: VECTORS as u16,
                    height: SAMPLES as u16,
                    pixels: black_box(&pixels),
                    ijk_to_world: &m,
                },
            );
            let n = out.len();
            for _ in 0..2 {
                writer.transform(
                    &mut out,
                    "ImageToReference",
                    0,
                    black_box(&Matrix4::identity()),
                );
            }
            n
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
