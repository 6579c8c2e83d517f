//! Envelope detection against signals whose envelope is known.

use freehand::digitiser::{Geometry, RfFrame};
use freehand::signal::{EnvelopeConfig, EnvelopeDetector};
use std::f64::consts::TAU;

fn geometry() -> Geometry {
    Geometry::linear_probe()
}

fn detector(decimation: usize) -> EnvelopeDetector {
    EnvelopeDetector::new(
        geometry(),
        &EnvelopeConfig {
            decimation,
            ..EnvelopeConfig::default()
        },
    )
    .unwrap()
}

fn signal(f: impl Fn(f64) -> f64) -> Vec<f32> {
    let g = geometry();
    (0..g.samples)
        .map(|i| f(i as f64 / g.sample_rate_hz) as f32)
        .collect()
}

fn envelope(d: &mut EnvelopeDetector, x: &[f32]) -> Vec<f32> {
    let mut out = vec![0.0; d.output_geometry().samples as usize];
    d.vector_envelope_f32(x, &mut out);
    out
}

/// Indices away from the edges (10% each side).
fn interior(n: usize) -> std::ops::Range<usize> {
    n / 10..n - n / 10
}

#[test]
fn am_tone_envelope_matches_the_analytic_envelope_within_one_percent() {
    let (a, m, fm, fc) = (3000.0, 0.5, 0.3e6, 7.5e6);
    let truth = |t: f64| a * (1.0 + m * (TAU * fm * t).cos());
    let x = signal(|t| truth(t) * (TAU * fc * t).cos());
    for decimation in [1, 4, 8] {
        let mut d = detector(decimation);
        let env = envelope(&mut d, &x);
        let dt = decimation as f64 / geometry().sample_rate_hz;
        let mut worst = 0.0f64;
        for j in interior(env.len()) {
            let expect = truth(j as f64 * dt);
            worst = worst.max(((env[j] as f64 - expect) / expect).abs());
        }
        assert!(
            worst < 0.01,
            "decimation {decimation}: {:.3}% off",
            worst * 100.0
        );
    }
}

#[test]
fn gaussian_pulse_envelope_peaks_within_one_output_sample() {
    let g = geometry();
    let sigma_t = 0.06 / g.axial_spacing_mm / g.sample_rate_hz; // σ 0.06 mm in depth
    for (at, decimation) in [(1234.3, 8), (2000.75, 8), (2999.5, 4), (1500.2, 1)] {
        let t0 = at / g.sample_rate_hz;
        let x = signal(|t| {
            5000.0
                * (-(t - t0).powi(2) / (2.0 * sigma_t * sigma_t)).exp()
                * (TAU * 7.5e6 * (t - t0)).cos()
        });
        let mut d = detector(decimation);
        let env = envelope(&mut d, &x);
        let peak = env
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .unwrap()
            .0;
        let expected = at / decimation as f64;
        assert!(
            (peak as f64 - expected).abs() <= 1.0,
            "peak at {peak}, pulse at {expected}"
        );
    }
}

#[test]
fn out_of_band_tones_are_attenuated_by_at_least_40_db() {
    let mut d = detector(8);
    let reference = envelope(&mut d, &signal(|t| 1000.0 * (TAU * 7.5e6 * t).cos()));
    let in_band = interior(reference.len())
        .map(|j| reference[j])
        .fold(0.0f32, f32::max);
    assert!((in_band - 1000.0).abs() < 10.0, "{in_band}");
    for f in [0.5e6, 2.0e6, 3.5e6, 11.5e6, 14.0e6, 20.0e6, 30.0e6] {
        let env = envelope(&mut d, &signal(|t| 1000.0 * (TAU * f * t).cos()));
        let leak = interior(env.len()).map(|j| env[j]).fold(0.0f32, f32::max);
        let db = 20.0 * (leak / in_band).log10();
        assert!(db <= -40.0, "{} MHz: {db:.1} dB", f / 1e6);
    }
}

#[test]
fn decimated_and_full_rate_envelopes_agree() {
    let g = geometry();
    let t0 = 1800.0 / g.sample_rate_hz;
    let x = signal(|t| {
        3000.0 * (-(t - t0).powi(2) / 2e-13).exp() * (TAU * 6.0e6 * t).cos()
            + 800.0 * (TAU * 8.2e6 * t + 0.3).sin()
    });
    let full = envelope(&mut detector(1), &x);
    let decimated = envelope(&mut detector(8), &x);
    let scale = full.iter().copied().fold(0.0f32, f32::max);
    for j in interior(decimated.len()) {
        let diff = (decimated[j] - full[8 * j]).abs() / scale;
        assert!(
            diff < 1e-3,
            "sample {j}: {} vs {}",
            decimated[j],
            full[8 * j]
        );
    }
}

#[test]
fn frames_are_processed_vector_by_vector_without_allocating() {
    let g = Geometry::new(16, 3818, 14, 66.67e6, 0.3);
    let mut rf = RfFrame::new(g);
    for (i, s) in rf.samples_mut().iter_mut().enumerate() {
        let v = i / 3818;
        let t = (i % 3818) as f64 / g.sample_rate_hz;
        *s = ((100 * (v + 1)) as f64 * (TAU * 7.5e6 * t).cos()) as i16;
    }
    rf.frame_number = 77;
    let mut d = EnvelopeDetector::new(g, &EnvelopeConfig::default()).unwrap();
    let mut out = d.new_frame();
    d.process(&rf, &mut out); // warm-up
    let info = allocation_counter::measure(|| d.process(&rf, &mut out));
    assert_eq!(info.count_total, 0, "the per-frame path allocated");
    assert_eq!(out.frame_number, 77);
    assert_eq!(out.geometry.samples, 478);
    assert!((out.geometry.axial_spacing_mm - 8.0 * g.axial_spacing_mm).abs() < 1e-12);
    for v in 0..16 {
        let mid = out.vector(v)[239];
        assert!(
            (mid - (100 * (v + 1)) as f32).abs() < 2.0,
            "vector {v}: {mid}"
        );
    }
}

#[test]
fn log_compression_maps_the_dynamic_range_to_zero_one() {
    let g = geometry();
    let config = EnvelopeConfig {
        log_compression: true,
        dynamic_range_db: 60.0,
        ..EnvelopeConfig::default()
    };
    let mut d = EnvelopeDetector::new(g, &config).unwrap();
    // Full scale for 14 bits is 8192: a tone at 8192 maps to 1, at 8.192 (−60 dB) to 0.
    for (amplitude, expected) in [
        (8192.0, 1.0),
        (819.2, 2.0 / 3.0),
        (81.92, 1.0 / 3.0),
        (1.0, 0.0),
    ] {
        let env = envelope(&mut d, &signal(|t| amplitude * (TAU * 7.5e6 * t).cos()));
        let mid = env[env.len() / 2];
        assert!((mid - expected).abs() < 0.01, "{amplitude}: {mid}");
    }
}

#[test]
fn impossible_configurations_are_refused() {
    let g = geometry();
    let e = EnvelopeDetector::new(
        g,
        &EnvelopeConfig {
            decimation: 16,
            ..EnvelopeConfig::default()
        },
    )
    .err()
    .unwrap();
    assert!(
        e.to_string().contains("decimation 16 leaves 4.17 MHz"),
        "{e}"
    );
    let e = EnvelopeDetector::new(
        g,
        &EnvelopeConfig {
            band_mhz: [5.0, 40.0],
            ..EnvelopeConfig::default()
        },
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("Nyquist"), "{e}");
}

/// The noise estimate from the RF above the band: for white noise it equals the noise the
/// envelope itself sees; an echo in the band does not change it.
#[test]
fn noise_estimate_from_above_the_band_matches_the_in_band_noise() {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let g = Geometry::new(32, 3818, 14, 66.67e6, 0.3);
    let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
    let noise = Normal::new(0.0, 200.0).unwrap();
    let mut d = EnvelopeDetector::new(g, &EnvelopeConfig::default()).unwrap();
    let mut out = d.new_frame();
    let mut without_echo = f64::NAN;
    for echo in [0.0, 2000.0] {
        let mut rf = RfFrame::new(g);
        for (i, s) in rf.samples_mut().iter_mut().enumerate() {
            let t = (i % 3818) as f64 / g.sample_rate_hz;
            *s = (noise.sample(&mut rng) + echo * (TAU * 7.5e6 * t).cos()).round() as i16;
        }
        d.process(&rf, &mut out);
        let n = out.geometry.samples as usize;
        let inner = |v: &[f32]| -> f64 {
            let mut s = 0.0;
            let mut c = 0.0;
            for k in 0..32 {
                for x in &v[k * n + n / 10..(k + 1) * n - n / 10] {
                    s += *x as f64;
                    c += 1.0;
                }
            }
            s / c
        };
        let estimated = inner(&out.noise);
        if echo == 0.0 {
            let intensity: Vec<f32> = out.data.iter().map(|e| e * e).collect();
            let seen = inner(&intensity);
            assert!(
                (estimated / seen - 1.0).abs() < 0.05,
                "estimated {estimated}, the envelope sees {seen}"
            );
            without_echo = estimated;
        } else {
            // A tone 20 dB above the noise, in the band: the estimate does not move.
            assert!(
                (estimated / without_echo - 1.0).abs() < 0.05,
                "{estimated} with the echo, {without_echo} without"
            );
        }
    }
}
