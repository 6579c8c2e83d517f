//! Line detection in a commercial scanner's B-mode video, one frame of 820 × 616 pixels on one
//! core: the scan (458 × 532 pixels at 0.083 mm, the cart's full geometry as `freehand export
//! --bmode` converts it) in a black canvas with annotations, log-compressed speckle, the floor
//! and its reverberation; against the frame's copy out of the sequence into the B-scan layout
//! (`Sequence::bscan_into`, which every frame costs before detection), as baseline.
//!
//! Run: `taskset -c 1 cargo bench --bench line`. Results: BENCHMARKS.md.

use criterion::{criterion_group, criterion_main, Criterion};
use freehand::calibrate::line::{Amplitude, ImageView, LineDetector, LineDetectorConfig, ScanArea};
use freehand::capture::sequence::{
    Element, ImageGeometry, ImageOrientation, Sequence, SequenceFrame,
};
use std::hint::black_box;
use std::path::Path;

const WIDTH: usize = 820;
const HEIGHT: usize = 616;
const PIXEL_MM: f64 = 0.083;
const SCAN: [usize; 4] = [181, 56, 458, 532];

/// Frame `k`, vector-major: the floor at 15 + 0.5·k mm tilted by 4°.
fn frame(k: usize) -> Vec<f32> {
    let [x0, y0, w, h] = SCAN;
    let mut x = 0x2545_f491_4f6c_dd1du64 ^ (k as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    let mut uniform = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut v = vec![0.0f32; WIDTH * HEIGHT];
    let height = 15.0 + 0.5 * k as f64;
    for c in 0..w {
        let floor = height + 4f64.to_radians().tan() * (c as f64 - w as f64 / 2.0) * PIXEL_MM;
        for r in 0..h {
            let y = r as f64 * PIXEL_MM;
            // Rayleigh speckle in dB, the floor 30 dB above it, the reverberation 20.
            let speckle = 10.0 * (-(1.0 - uniform()).ln()).max(1e-6).log10();
            let echo = |at: f64, db: f64| db * (-((y - at) / 0.15).powi(2) / 2.0).exp();
            let db = speckle + echo(floor, 30.0) + echo(2.0 * floor, 20.0);
            v[(x0 + c) * HEIGHT + y0 + r] = (120.0 + 4.25 * db).clamp(0.0, 255.0).round() as f32;
        }
    }
    for c in 12..300 {
        for r in 10..18 {
            v[c * HEIGHT + r] = if (c + r) % 3 == 0 { 0.0 } else { 255.0 };
        }
    }
    v
}

fn bench(c: &mut Criterion) {
    let image = ImageGeometry {
        width: WIDTH,
        height: HEIGHT,
        element: Element::U8,
        spacing: [PIXEL_MM, PIXEL_MM, 1.0],
        orientation: ImageOrientation::parse("MFA").expect("MFA"),
    };
    let mut seq = Sequence::new(Path::new("bench.igs.mha"), Some(image));
    let frames: Vec<Vec<f32>> = (0..16).map(frame).collect();
    for f in &frames {
        seq.push_frame(SequenceFrame::default(), Some(f));
    }
    let area = ScanArea::of_frames(frames.iter().map(Vec::as_slice), WIDTH, HEIGHT);
    let (mut stored, mut values) = (Vec::new(), Vec::new());
    let mut detector = LineDetector::new(LineDetectorConfig::default());
    let mut group = c.benchmark_group("line_820x616");
    group.bench_function("baseline_bscan_copy", |b| {
        let mut k = 0;
        b.iter(|| {
            k = (k + 1) % 16;
            black_box(seq.bscan_into(k, &mut stored, &mut values));
        })
    });
    group.bench_function("detect_in_scan_area", |b| {
        let mut k = 0;
        b.iter(|| {
            k = (k + 1) % 16;
            let view = ImageView {
                values: &frames[k],
                vectors: WIDTH,
                samples: HEIGHT,
                vector_pitch_mm: PIXEL_MM,
                axial_spacing_mm: PIXEL_MM,
                amplitude: Amplitude::Log,
            };
            let line = detector.detect_in(view, &area);
            assert!(line.line().is_some(), "{line:?}");
            black_box(line);
        })
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
