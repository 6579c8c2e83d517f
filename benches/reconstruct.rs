//! Volume reconstruction on one core, at the cart's full geometry: one B-mode frame (127 vectors
//! × 477 envelope samples, 0.3 × 0.0924 mm pixels) pasted into a 0.2 mm volume with linear
//! interpolation and mean compounding (eight voxels a pixel), against the nearest-voxel paste as
//! baseline; and the whole 200-frame, 25 mm sweep (box, paste, holes filled). The issue's
//! measure: 200 frames into a 0.2 mm volume in a few seconds.
//!
//! Run: `taskset -c 1 cargo bench --bench reconstruct`. Results: BENCHMARKS.md.

use criterion::{criterion_group, criterion_main, Criterion};
use freehand::reconstruct::{
    ClipRect, Compounding, Grid, Image, Interpolation, ReconstructOptions, Reconstructor,
};
use nalgebra::{Matrix4, Rotation3, Vector3};
use std::hint::black_box;

const VECTORS: usize = 127;
const SAMPLES: usize = 477;
const PITCH_MM: f64 = 0.3;
const AXIAL_MM: f64 = 0.0924;
const FRAMES: usize = 200;

/// Frame f's ImageToReference: 25 mm in elevation over the sweep, with a slow 4° tilt and 2° yaw.
fn image_to_reference(f: usize) -> Matrix4<f64> {
    let t = f as f64 / (FRAMES - 1) as f64;
    let r = Rotation3::from_euler_angles((4.0 * t).to_radians(), (2.0 * t).to_radians(), 0.0);
    let mut m = r.to_homogeneous();
    m.fixed_view_mut::<3, 1>(0, 3)
        .copy_from(&Vector3::new(0.5 * t, 0.2 * t, 25.0 * t));
    let mut scale = Matrix4::identity();
    scale[(0, 0)] = PITCH_MM;
    scale[(1, 1)] = AXIAL_MM;
    m * scale
}

/// A speckle-like B-mode frame, vector after vector.
fn frame() -> Vec<f32> {
    let mut x = 0x2545_f491_4f6c_dd1du64;
    (0..VECTORS * SAMPLES)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x % 256) as f32
        })
        .collect()
}

fn options(interpolation: Interpolation, fill_holes: bool) -> ReconstructOptions {
    ReconstructOptions {
        spacing_mm: 0.2,
        interpolation,
        compounding: Compounding::Mean,
        fill_holes,
    }
}

fn bench(c: &mut Criterion) {
    let pixels = frame();
    let image = Image::columns(&pixels, VECTORS, SAMPLES);
    let grid = Grid::bounding(
        (0..FRAMES).map(image_to_reference),
        ClipRect::whole(VECTORS, SAMPLES),
        0.2,
    )
    .unwrap();
    eprintln!(
        "volume {:?} voxels ({:.1} M)",
        grid.dims,
        grid.voxels() as f64 * 1e-6
    );
    let middle = image_to_reference(FRAMES / 2);
    for (name, interpolation) in [
        ("paste frame, nearest (baseline)", Interpolation::Nearest),
        ("paste frame, linear", Interpolation::Linear),
    ] {
        let mut r = Reconstructor::new(grid, options(interpolation, false), None);
        c.bench_function(name, |b| {
            b.iter(|| r.insert(black_box(&middle), black_box(&image)).unwrap())
        });
    }
    let mut g = c.benchmark_group("sweep");
    g.sample_size(10);
    g.bench_function("200 frames, linear, holes filled", |b| {
        b.iter(|| {
            let grid = Grid::bounding(
                (0..FRAMES).map(image_to_reference),
                ClipRect::whole(VECTORS, SAMPLES),
                0.2,
            )
            .unwrap();
            let mut r = Reconstructor::new(grid, options(Interpolation::Linear, true), None);
            for f in 0..FRAMES {
                r.insert(&image_to_reference(f), &image).unwrap();
            }
            black_box(r.finish())
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
