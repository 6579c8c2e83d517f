//! Sensorless tracking of one new frame at full geometry (127 × 3818 RF → 127 × 478 envelope),
//! after envelope detection, on one core; references f−1 … f−4. Goal: at most 5 ms.
//! Baseline in the same run: one reference only. Beside: the daemon's path, every frame with a
//! measured orientation (`push_oriented`: the RANSAC filter per reference), and a held probe
//! (every frame placed unseen and placed again in hindsight).
//!
//! Run: `taskset -c 1 cargo bench --bench sensorless`. Results: BENCHMARKS.md.

use criterion::{criterion_group, criterion_main, Criterion};
use freehand::digitiser::RfFrame;
use freehand::sensorless::calibrate::calibrate;
use freehand::sensorless::{PatchGrid, SensorlessTracker};
use freehand::signal::{EnvelopeConfig, EnvelopeDetector, EnvelopeFrame};
use freehand::sim::{PhantomSpec, ProbeModel, Renderer};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use std::hint::black_box;

fn frames(n: usize, step: f64) -> Vec<(f64, EnvelopeFrame)> {
    let mut r = Renderer::new(ProbeModel::default(), PhantomSpec::speckle(120.0), 3);
    let g = r.geometry();
    let mut d = EnvelopeDetector::new(g, &EnvelopeConfig::default()).unwrap();
    let mut rf = RfFrame::new(g);
    (0..n)
        .map(|k| {
            let z = k as f64 * step;
            r.render(
                &Isometry3::from_parts(Translation3::new(0.0, 0.0, z), UnitQuaternion::identity()),
                k as u64,
                &mut rf,
            );
            let mut e = d.new_frame();
            d.process(&rf, &mut e);
            (z, e)
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let steps = frames(16, 0.1);
    let mut curves = calibrate(&steps, &PatchGrid::default(), 4.0, 0.1, 1.5).unwrap();
    // A tilt shift as the calibration measures one (its values do not change the cost).
    for b in &mut curves.bands {
        b.tilt_shift_mm = Some(0.7 * (b.depth_mm - 15.0));
    }
    let sweep = frames(12, 0.15);
    let mut g = c.benchmark_group("sensorless-frame");
    g.sample_size(20);
    for (refs, reductions) in [(vec![1, 2], true), (vec![1, 2], false), (vec![1], false)] {
        // Each frame adds the tracker's adaptive references to the fixed ones.
        let label = format!(
            "references-{}+{}{}",
            refs.len(),
            freehand::sensorless::tracker::ADAPTIVE_REFERENCES,
            if reductions { "-all-reductions" } else { "" }
        );
        let mut tracker = SensorlessTracker::new(curves.clone(), PatchGrid::default(), refs);
        if reductions {
            tracker = tracker
                .with_speckle_selection(freehand::sensorless::tracker::MAX_SPECKLE_CONTRAST)
                .with_noise_compensation();
        }
        for (_, e) in &sweep[..5] {
            tracker.push(e);
        }
        let mut k = 5;
        g.bench_function(label, |b| {
            b.iter(|| {
                k = if k + 1 < sweep.len() { k + 1 } else { 5 };
                black_box(tracker.push(&sweep[k].1));
            })
        });
    }
    // The daemon's path: every frame with the MT9-B's orientation (here the truth's, a slow
    // tilt), so each reference's distances go through the RANSAC filter and its orientation is
    // the measured one composed (`push_oriented`); the reductions on, as the bold row.
    let oriented: Vec<UnitQuaternion<f64>> = (0..sweep.len())
        .map(|k| freehand::orientation::rotation(2e-4 * k as f64, -1e-4 * k as f64, 0.0))
        .collect();
    let mut tracker = SensorlessTracker::new(curves.clone(), PatchGrid::default(), vec![1, 2])
        .with_speckle_selection(freehand::sensorless::tracker::MAX_SPECKLE_CONTRAST)
        .with_noise_compensation();
    for ((_, e), m) in sweep[..5].iter().zip(&oriented) {
        tracker.push_oriented(e, *m);
    }
    let mut k = 5;
    g.bench_function("references-2+2-all-reductions-oriented", |b| {
        b.iter(|| {
            k = if k + 1 < sweep.len() { k + 1 } else { 5 };
            black_box(tracker.push_oriented(&sweep[k].1, oriented[k]));
        })
    });
    // A held probe: every frame placed unseen, so each push also places the last 6 again
    // (hindsight, docs/sensorless.md Method 4).
    let held = frames(12, 0.0);
    let mut tracker = SensorlessTracker::new(curves.clone(), PatchGrid::default(), vec![1, 2]);
    for (_, e) in &held[..5] {
        tracker.push(e);
    }
    let mut k = 5;
    g.bench_function("references-2+2-held", |b| {
        b.iter(|| {
            k = if k + 1 < held.len() { k + 1 } else { 5 };
            black_box(tracker.push(&held[k].1));
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
