//! Envelope detection of full 127 × 3818 int16 frames on one core, and in the same run the SciPy
//! baseline (bench/envelope_scipy.py) on the same frame.
//!
//! Run: `cargo bench --bench envelope`. Results: BENCHMARKS.md.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use freehand::digitiser::{Geometry, RfFrame};
use freehand::signal::{EnvelopeConfig, EnvelopeDetector};
use rand::{Rng, SeedableRng};
use std::hint::black_box;
use std::process::Command;

/// A speckle-like RF frame: random scatterer echoes (7.5 MHz Gaussian pulses) and noise.
fn frame() -> RfFrame {
    let g = Geometry::linear_probe();
    let mut rf = RfFrame::new(g);
    let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
    let n = g.samples as usize;
    let pulse: Vec<f64> = (-40..=40)
        .map(|i| {
            let t = i as f64 / g.sample_rate_hz;
            (-(t * t) / (2.0 * (0.08e-6f64).powi(2))).exp()
                * (std::f64::consts::TAU * 7.5e6 * t).cos()
        })
        .collect();
    for v in 0..g.vectors as usize {
        let mut line = vec![0.0f64; n];
        for _ in 0..600 {
            let at = rng.gen_range(40..n - 41);
            let a: f64 = rng.gen_range(-1.0..1.0);
            for (k, p) in pulse.iter().enumerate() {
                line[at + k - 40] += a * p;
            }
        }
        for (s, x) in rf.samples_mut()[v * n..(v + 1) * n].iter_mut().zip(&line) {
            *s = (x * 1500.0 + rng.gen_range(-30.0..30.0)).clamp(-8191.0, 8191.0) as i16;
        }
    }
    rf
}

fn bench(c: &mut Criterion) {
    let rf = frame();
    let mut g = c.benchmark_group("envelope");
    g.throughput(Throughput::Elements(1));
    for decimation in [8usize, 1] {
        let mut d = EnvelopeDetector::new(
            *rf.geometry(),
            &EnvelopeConfig {
                decimation,
                ..EnvelopeConfig::default()
            },
        )
        .unwrap();
        let mut out = d.new_frame();
        g.bench_function(format!("freehand-127x3818-decimation-{decimation}"), |b| {
            b.iter(|| {
                d.process(black_box(&rf), &mut out);
                black_box(&out);
            })
        });
    }
    g.finish();

    // The baseline, on the same frame, in the same run.
    let path = std::env::temp_dir().join("freehand-envelope-bench-frame.i16");
    let bytes: Vec<u8> = rf.samples().iter().flat_map(|s| s.to_le_bytes()).collect();
    std::fs::write(&path, bytes).unwrap();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/bench/envelope_scipy.py");
    let python = match bench_python() {
        Ok(p) => p,
        Err(e) => {
            println!("SciPy baseline not run: {e}");
            return;
        }
    };
    match Command::new(&python).arg(script).arg(&path).output() {
        Ok(out) if out.status.success() => println!(
            "SciPy baseline: {}",
            String::from_utf8_lossy(&out.stdout).trim()
        ),
        Ok(out) => println!(
            "SciPy baseline failed: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        ),
        Err(e) => println!("SciPy baseline not run: {}: {e}", python.display()),
    }
}

/// The baselines' own Python: target/bench-venv with bench/requirements.txt, made when missing.
fn bench_python() -> Result<std::path::PathBuf, String> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let venv = root.join("target/bench-venv");
    let python = venv.join("bin/python");
    let ready = || {
        Command::new(&python)
            .args(["-c", "import numpy, scipy"])
            .output()
            .is_ok_and(|o| o.status.success())
    };
    if ready() {
        return Ok(python);
    }
    let run = |cmd: &mut Command| match cmd.status() {
        Ok(s) if s.success() => Ok(()),
        Ok(s) => Err(format!("{cmd:?}: {s}")),
        Err(e) => Err(format!("{cmd:?}: {e}")),
    };
    run(Command::new("python3").args(["-m", "venv"]).arg(&venv))?;
    run(Command::new(&python)
        .args(["-m", "pip", "install", "-q", "-r"])
        .arg(root.join("bench/requirements.txt")))?;
    if ready() {
        Ok(python)
    } else {
        Err(format!(
            "{}: numpy and scipy did not install",
            venv.display()
        ))
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
