//! Simulator cost: one full-geometry RF frame (127 × 3818 speckle) on one core, at 150 and 120
//! scatterers/mm³ (12.7 and 10.2 per resolution cell at the focus). Goal: at most 100 ms.
//! Baseline in the same run: the same frame with 15 /mm³ (the fixed per-frame cost: envelope
//! convolution, TGC, noise, quantisation).
//!
//! Run: `taskset -c 1 cargo bench --bench simulator`. Results: BENCHMARKS.md.

use criterion::{criterion_group, criterion_main, Criterion};
use freehand::digitiser::RfFrame;
use freehand::sim::{PhantomSpec, ProbeModel, Renderer};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("simulator-full-frame");
    g.sample_size(10);
    for density in [150.0, 120.0, 15.0] {
        let mut r = Renderer::new(ProbeModel::default(), PhantomSpec::speckle(density), 1);
        let mut rf = RfFrame::new(r.geometry());
        // A sweep: each frame 0.2 mm further, so cubes are made as a sweep makes them.
        let mut z = 0.0;
        g.bench_function(format!("speckle-{density}-per-mm3"), |b| {
            b.iter(|| {
                z += 0.2;
                let pose = Isometry3::from_parts(
                    Translation3::new(0.0, 0.0, z),
                    UnitQuaternion::identity(),
                );
                r.render(&pose, 1, &mut rf);
                black_box(&rf);
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
