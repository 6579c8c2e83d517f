//! Drift-correction cost on one core: the RANSAC filter of one frame pair's distance estimates
//! (the full geometry's ~100 patches), and the batch corrections of a 300-frame sweep
//! (orientation-only, 15 parameters; 6-DOF, 30 parameters), and the incremental corrections of
//! the same sweep (every frame pushed, then the final revision) against the batch as baseline.
//! The per-frame budget: RANSAC filter plus incremental correction ≤ 0.5 ms.
//!
//! Run: `taskset -c 1 cargo bench --bench drift`. Results: BENCHMARKS.md.

use criterion::{criterion_group, criterion_main, Criterion};
use freehand::drift::ransac::{filter, slopes, DistanceEstimate, MeasuredSlopes};
use freehand::drift::{
    correct_orientation, correct_six_dof, IncrementalOrientation, IncrementalSixDof, SixDofCurves,
};
use freehand::orientation::rotation;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use std::hint::black_box;

const FRAMES: usize = 300;
const CENTRE: Vector3<f64> = Vector3::new(18.9, 22.0, 0.0);

/// Sensorless poses, measured orientations, tracker poses.
type Sweep = (
    Vec<Isometry3<f64>>,
    Vec<UnitQuaternion<f64>>,
    Vec<Isometry3<f64>>,
);

/// A 15 mm sweep with a slow tilt and yaw, its sensorless reconstruction stretched by 12 % and
/// turned by a biased tilt, the measured orientations and the tracker's poses.
fn sweep() -> Sweep {
    let truth: Vec<Isometry3<f64>> = (0..FRAMES)
        .map(|f| {
            let t = f as f64 / (FRAMES - 1) as f64;
            let r = rotation((4.0 * t).to_radians(), (-2.0 * t).to_radians(), 0.0);
            Isometry3::translation(0.5 * t, 0.2 * t, 15.0 * t)
                * Isometry3::from_parts(Translation3::from(CENTRE), r)
                * Isometry3::translation(-CENTRE.x, -CENTRE.y, 0.0)
        })
        .collect();
    let mut sensorless = vec![Isometry3::identity()];
    for (f, w) in truth.windows(2).enumerate() {
        let r = w[0].inverse() * w[1];
        let mut v = r.translation.vector;
        v.z *= 1.12;
        let bias = rotation(0.01f64.to_radians(), 0.0, 0.0);
        sensorless.push(sensorless[f] * Isometry3::from_parts(v.into(), r.rotation * bias));
    }
    let measured = truth.iter().map(|p| p.rotation).collect();
    (sensorless, measured, truth)
}

fn bench(c: &mut Criterion) {
    let (b, cc) = slopes(0.002, -0.001);
    let estimates: Vec<DistanceEstimate> = (0..104)
        .map(|k| {
            let (x, y) = ((k % 13) as f64 * 2.4 - 15.0, (k / 13) as f64 * 3.6 - 14.0);
            DistanceEstimate {
                x_mm: x,
                y_mm: y,
                distance_mm: 0.15 + b * x + cc * y + if k % 7 == 0 { 0.3 } else { 0.0 },
                sd_mm: 0.02,
            }
        })
        .collect();
    let mut flags = Vec::with_capacity(estimates.len());
    c.bench_function("ransac-filter-104-estimates", |bench| {
        bench.iter(|| {
            black_box(filter(
                black_box(&estimates),
                MeasuredSlopes::exact(b, cc),
                &mut flags,
            ))
        })
    });
    let (sensorless, measured, tracker) = sweep();
    let mut g = c.benchmark_group("batch-correction-300-frames");
    g.sample_size(10);
    g.bench_function("orientation", |bench| {
        bench.iter(|| black_box(correct_orientation(&sensorless, &measured, CENTRE).unwrap()))
    });
    g.bench_function("six-dof", |bench| {
        bench.iter(|| {
            black_box(
                correct_six_dof(
                    &sensorless,
                    &tracker,
                    37.8,
                    44.0,
                    SixDofCurves::PositionAndOrientation,
                )
                .unwrap(),
            )
        })
    });
    // The incremental correction of the same sweep: every frame pushed (a corrected pose at
    // once), then the final revision.
    g.bench_function("orientation-incremental", |bench| {
        bench.iter(|| {
            let mut inc = IncrementalOrientation::new(CENTRE);
            for (s, m) in sensorless.iter().zip(&measured) {
                black_box(inc.push(*s, *m));
            }
            black_box(inc.finish().unwrap().len())
        })
    });
    // The 6-DOF one (the evaluation's `six_dof_incremental`; the daemon has no tracker stream).
    g.bench_function("six-dof-incremental", |bench| {
        bench.iter(|| {
            let mut inc = IncrementalSixDof::new(37.8, 44.0, SixDofCurves::PositionAndOrientation);
            for (s, p) in sensorless.iter().zip(&tracker) {
                black_box(inc.push(*s, *p));
            }
            black_box(inc.finish().unwrap().len())
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
