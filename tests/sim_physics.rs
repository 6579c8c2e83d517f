//! Validation of the simulator's physics on reduced geometries (docs/simulator.md): speckle
//! statistics, the beam and the speckle decorrelation against an independent reference field
//! (config/beam/pymust-reference.json), and the position and angle of the water-bath plane echo.

use freehand::digitiser::RfFrame;
use freehand::signal::{EnvelopeConfig, EnvelopeDetector, EnvelopeFrame};
use freehand::sim::{PhantomSpec, ProbeModel, Renderer};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

fn probe(vectors: u32) -> ProbeModel {
    ProbeModel {
        vectors,
        ..ProbeModel::default()
    }
}

fn envelope_of(
    renderer: &mut Renderer,
    pose: &Isometry3<f64>,
    seed: u64,
    decimation: usize,
) -> EnvelopeFrame {
    let g = renderer.geometry();
    let mut rf = RfFrame::new(g);
    renderer.render(pose, seed, &mut rf);
    let mut d = EnvelopeDetector::new(
        g,
        &EnvelopeConfig {
            decimation,
            ..EnvelopeConfig::default()
        },
    )
    .unwrap();
    let mut out = d.new_frame();
    d.process(&rf, &mut out);
    out
}

fn at(x: f64, y: f64, z: f64) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::identity())
}

/// Envelope samples of vectors `vs`, depths `mm` (exclusive end).
fn patch(e: &EnvelopeFrame, vs: std::ops::Range<usize>, mm: (f64, f64)) -> Vec<f64> {
    let dy = e.geometry.axial_spacing_mm;
    let (a, b) = ((mm.0 / dy) as usize, (mm.1 / dy) as usize);
    vs.flat_map(|v| {
        e.vector(v)[a..b]
            .iter()
            .map(|&x| x as f64)
            .collect::<Vec<_>>()
    })
    .collect()
}

fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let cov: f64 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = a.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = b.iter().map(|y| (y - mb).powi(2)).sum();
    cov / (va * vb).sqrt()
}

#[test]
fn speckle_envelope_is_rayleigh() {
    let mut r = Renderer::new(probe(24), PhantomSpec::speckle(150.0), 3);
    r.add_noise = false;
    let mut all = Vec::new();
    for k in 0..4 {
        let e = envelope_of(&mut r, &at(0.0, 0.0, 10.0 * k as f64), k, 8);
        all.extend(patch(&e, 4..20, (8.0, 32.0)));
    }
    let n = all.len() as f64;
    let mean = all.iter().sum::<f64>() / n;
    let sd = (all.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
    let ratio = mean / sd;
    // Rayleigh: mean / σ = √(π / (4 − π)) = 1.913.
    assert!(
        (ratio - 1.913).abs() < 0.1,
        "mean/sd {ratio:.3} over {} samples",
        all.len()
    );
}

/// The reference beam (config/beam/pymust-reference.json, made by bench/beam/reference.py):
/// per depth the two-way FWHMs and the phase-aware speckle decorrelation ρ_I(d).
struct Reference {
    shifts_mm: Vec<f64>,
    depths: Vec<(f64, f64, f64, Vec<f64>)>,
}

fn reference() -> Reference {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/beam/pymust-reference.json");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let floats = |v: &serde_json::Value| -> Vec<f64> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    Reference {
        shifts_mm: floats(&v["shifts_mm"]),
        depths: v["depths"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| {
                (
                    d["depth_mm"].as_f64().unwrap(),
                    d["elevational_fwhm_mm"].as_f64().unwrap(),
                    d["lateral_fwhm_mm"].as_f64().unwrap(),
                    floats(&d["rho_i"]),
                )
            })
            .collect(),
    }
}

#[test]
fn beam_widths_and_decorrelation_formula_match_the_reference_field() {
    let beam = ProbeModel::default().beam();
    let r = reference();
    for (depth, el, lat, rho) in &r.depths {
        let (got_el, got_lat) = (
            beam.elevational_fwhm_mm(*depth),
            beam.lateral_fwhm_mm(*depth),
        );
        assert!(
            (got_el / el - 1.0).abs() <= 0.15,
            "{depth} mm: elevational FWHM {got_el:.3} mm, reference {el:.3}"
        );
        assert!(
            (got_lat / lat - 1.0).abs() <= 0.15,
            "{depth} mm: lateral FWHM {got_lat:.3} mm, reference {lat:.3}"
        );
        for (d, want) in r.shifts_mm.iter().zip(rho) {
            let got = beam.intensity_correlation(*d, *depth);
            assert!(
                (got - want).abs() <= 0.05,
                "{depth} mm, d {d} mm: rho_I {got:.3}, reference {want:.3}"
            );
        }
    }
}

/// The speckle the renderer makes decorrelates as its beam says (and so, by the test above, as
/// the reference field): envelope-intensity correlation of frame pairs d apart in elevation,
/// measured in 2 mm bands around each depth, averaged over eight phantom positions; within 0.05
/// plus two standard errors of that mean. The density is 600 /mm³ (some 50 scatterers per
/// resolution cell): at the default 120–150 the intensity correlation keeps a non-Gaussian term
/// of about 1/(scatterers per cell) times the overlap of the *amplitude* profiles, which near
/// the probe (a wide profile whose phase decorrelates fast) is 0.05–0.08 at d ≥ 0.4 mm.
#[test]
fn rendered_speckle_decorrelates_as_the_reference_field() {
    let p = probe(40);
    let mut r = Renderer::new(p.clone(), PhantomSpec::speckle(600.0), 5);
    r.add_noise = false;
    let reference = reference();
    let steps: Vec<usize> = (0..=24).step_by(2).collect(); // 0 to 1.2 mm by 0.1
    let origins: Vec<f64> = (0..8).map(|k| 15.0 * k as f64).collect();
    // Per depth and shift, one correlation per phantom position.
    let mut measured = vec![vec![Vec::new(); steps.len()]; reference.depths.len()];
    for (o, &z0) in origins.iter().enumerate() {
        let frames: Vec<EnvelopeFrame> = steps
            .iter()
            .map(|&s| {
                envelope_of(
                    &mut r,
                    &at(0.0, 0.0, z0 + reference.shifts_mm[s]),
                    o as u64,
                    8,
                )
            })
            .collect();
        for (b, (depth, ..)) in reference.depths.iter().enumerate() {
            let band = (depth - 1.0, depth + 1.0);
            let intensities: Vec<Vec<f64>> = frames
                .iter()
                .map(|e| patch(e, 2..38, band).iter().map(|x| x * x).collect())
                .collect();
            for (k, f) in intensities.iter().enumerate() {
                measured[b][k].push(correlation(&intensities[0], f));
            }
        }
    }
    // The pooled correlation of a band is the mean of the correlations at its depths (TGC makes
    // the speckle power the same at every depth): the model's over the band, which the formula
    // test above holds to the reference at the band's centre.
    let beam = p.beam();
    // The decorrelation distance, measured: where each band's mean correlation falls to 0.5,
    // against the model's over the band, within 10 % (a correlation check alone passes a 20 %
    // error in the elevational beam width).
    let half_at = |curve: &[f64]| -> Option<f64> {
        curve.windows(2).enumerate().find_map(|(k, w)| {
            (w[0] >= 0.5 && w[1] < 0.5).then(|| {
                let (d0, d1) = (
                    reference.shifts_mm[steps[k]],
                    reference.shifts_mm[steps[k + 1]],
                );
                d0 + (w[0] - 0.5) / (w[0] - w[1]) * (d1 - d0)
            })
        })
    };
    let mut compared = 0;
    for (b, (depth, ..)) in reference.depths.iter().enumerate() {
        let got: Vec<f64> = measured[b]
            .iter()
            .map(|v| v.iter().sum::<f64>() / v.len() as f64)
            .collect();
        let model: Vec<f64> = steps
            .iter()
            .map(|&s| {
                let d = reference.shifts_mm[s];
                (0..=20)
                    .map(|i| beam.intensity_correlation(d, depth - 1.0 + 0.1 * i as f64))
                    .sum::<f64>()
                    / 21.0
            })
            .collect();
        if let (Some(g), Some(m)) = (half_at(&got), half_at(&model)) {
            eprintln!("{depth} mm: decorrelation distance {g:.3} mm measured, {m:.3} mm model");
            assert!(
                (g - m).abs() <= 0.1 * m,
                "{depth} mm: ρ = 0.5 at {g:.3} mm, the model's at {m:.3} mm"
            );
            compared += 1;
        }
    }
    assert!(
        compared >= 2,
        "{compared} depth bands decorrelate below 0.5 within 1.2 mm"
    );
    for (b, (depth, _, _, rho)) in reference.depths.iter().enumerate() {
        for (k, &s) in steps.iter().enumerate() {
            let d = reference.shifts_mm[s];
            let model = (0..=20)
                .map(|i| beam.intensity_correlation(d, depth - 1.0 + 0.1 * i as f64))
                .sum::<f64>()
                / 21.0;
            let v = &measured[b][k];
            let n = v.len() as f64;
            let got = v.iter().sum::<f64>() / n;
            // The standard error of the mean over the positions: speckle estimates scatter.
            let se = (v.iter().map(|x| (x - got).powi(2)).sum::<f64>() / (n - 1.0) / n).sqrt();
            assert!(
                (got - model).abs() <= 0.05 + 2.0 * se,
                "{depth} mm, d {d} mm: measured {got:.3} ± {se:.3}, model over the band {model:.3}, reference at {depth} mm {:.3}",
                rho[s]
            );
        }
    }
}

#[test]
fn plane_echo_lies_where_the_plane_cuts_the_frame() {
    // Floor 20 mm below the probe, tilted 6° in-plane and 4° out of plane.
    let normal =
        UnitQuaternion::from_euler_angles(4f64.to_radians(), 0.0, 6f64.to_radians()) * Vector3::y();
    let p = probe(48);
    let centre_x = 47.0 * 0.3 / 2.0;
    let phantom = PhantomSpec::water_bath([centre_x, 20.0, 0.0], normal.into());
    let mut r = Renderer::new(p.clone(), phantom, 11);
    let pose = at(0.0, 0.0, 0.0);
    let e = envelope_of(&mut r, &pose, 1, 1);
    let dy = e.geometry.axial_spacing_mm;
    // Per vector: the envelope peak, refined by a parabola.
    let mut pts = Vec::new();
    for v in 4..44 {
        let line = e.vector(v);
        let (i, _) = line
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .unwrap();
        let (a, b, c) = (line[i - 1] as f64, line[i] as f64, line[i + 1] as f64);
        let offset = 0.5 * (a - c) / (a - 2.0 * b + c);
        pts.push((v as f64 * 0.3, (i as f64 + offset) * dy));
    }
    // The echo is diffuse (Rayleigh-distributed along the line): in a few vectors a background
    // scatterer is brighter. Theil–Sen (median of pairwise slopes) for a robust start, then least
    // squares on the points within 0.3 mm of it.
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let mut slopes = Vec::new();
    for (i, a) in pts.iter().enumerate() {
        for b in &pts[i + 1..] {
            slopes.push((b.1 - a.1) / (b.0 - a.0));
        }
    }
    let robust_slope = median(slopes);
    let robust_y0 = median(pts.iter().map(|p| p.1 - robust_slope * p.0).collect());
    let inliers: Vec<_> = pts
        .iter()
        .copied()
        .filter(|p| (p.1 - robust_y0 - robust_slope * p.0).abs() < 0.3)
        .collect();
    assert!(
        inliers.len() >= pts.len() * 3 / 4,
        "{} of {} vectors show the line",
        inliers.len(),
        pts.len()
    );
    let n = inliers.len() as f64;
    let (mx, my) = (
        inliers.iter().map(|p| p.0).sum::<f64>() / n,
        inliers.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let slope = inliers.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum::<f64>()
        / inliers.iter().map(|p| (p.0 - mx).powi(2)).sum::<f64>();
    // The plane n·(p − p0) = 0 cut by z = 0: y(x) = y0 − (n_x / n_y)(x − x0).
    let expected_slope = -normal.x / normal.y;
    let expected_y = 20.0 - normal.x / normal.y * (mx - centre_x);
    let angle_error = (slope.atan() - expected_slope.atan()).to_degrees();
    assert!(angle_error.abs() < 0.2, "angle off by {angle_error:.3}°");
    assert!(
        (my - expected_y).abs() < 0.05,
        "height {my:.3} mm, expected {expected_y:.3} mm"
    );
}
