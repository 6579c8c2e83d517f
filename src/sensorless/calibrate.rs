//! Calibrating decorrelation curves from envelope frames at known elevational positions.

use super::curves::{BandCurve, CurveError, DecorrelationCurves};
use super::tracker::{match_patches, PatchGrid};
use crate::signal::EnvelopeFrame;

/// Curves from `frames` (elevational position in mm, frame) of speckle moved only in elevation:
/// every pair up to `max_distance_mm` apart, patch correlations averaged per depth band of
/// `band_mm` and per distance (rounded to `step_mm`).
pub fn calibrate(
    frames: &[(f64, EnvelopeFrame)],
    grid: &PatchGrid,
    band_mm: f64,
    step_mm: f64,
    max_distance_mm: f64,
) -> Result<DecorrelationCurves, CurveError> {
    use std::collections::BTreeMap;
    let mut sums: BTreeMap<(i64, i64), (f64, f64)> = BTreeMap::new();
    let intensity: Vec<Vec<f32>> = frames
        .iter()
        .map(|(_, f)| f.data.iter().map(|e| e * e).collect())
        .collect();
    for i in 0..frames.len() {
        for j in i + 1..frames.len() {
            let d = (frames[j].0 - frames[i].0).abs();
            if d > max_distance_mm + 1e-9 {
                continue;
            }
            let g = frames[j].1.geometry;
            for m in match_patches(
                grid,
                &intensity[j],
                &intensity[i],
                g.vectors as usize,
                g.samples as usize,
                g.axial_spacing_mm,
            ) {
                let key = ((m.depth_mm / band_mm) as i64, (d / step_mm).round() as i64);
                let e = sums.entry(key).or_insert((0.0, 0.0));
                e.0 += m.correlation;
                e.1 += 1.0;
            }
        }
    }
    // The signal fraction S / (S + N) of every patch of every frame, per band, from the
    // envelope's noise estimate (patch positions are the grid's, the same in every frame).
    let mut fractions: BTreeMap<i64, (f64, f64)> = BTreeMap::new();
    if frames.len() >= 2 {
        let g0 = frames[0].1.geometry;
        let (nv, ns) = (g0.vectors as usize, g0.samples as usize);
        let positions = match_patches(
            grid,
            &intensity[1],
            &intensity[0],
            nv,
            ns,
            g0.axial_spacing_mm,
        );
        for ((_, f), i) in frames.iter().zip(&intensity) {
            for m in &positions {
                let (mut s_i, mut s_n) = (0.0f64, 0.0f64);
                for v in m.vector..m.vector + grid.patch_vectors {
                    let row = v * ns + m.sample..v * ns + m.sample + grid.patch_samples;
                    s_i += i[row.clone()].iter().map(|&x| x as f64).sum::<f64>();
                    s_n += f.noise[row].iter().map(|&x| x as f64).sum::<f64>();
                }
                if s_i > 0.0 && s_n.is_finite() {
                    let e = fractions
                        .entry((m.depth_mm / band_mm) as i64)
                        .or_insert((0.0, 0.0));
                    e.0 += (1.0 - s_n / s_i).clamp(0.05, 1.0);
                    e.1 += 1.0;
                }
            }
        }
    }
    let mut bands: BTreeMap<i64, Vec<(f64, f64)>> = BTreeMap::new();
    for ((band, step), (sum, n)) in sums {
        bands
            .entry(band)
            .or_default()
            .push((step as f64 * step_mm, sum / n));
    }
    DecorrelationCurves::new(
        bands
            .into_iter()
            .map(|(b, points)| BandCurve {
                signal_fraction: fractions.get(&b).map(|(sum, n)| sum / n),
                ..BandCurve::new((b as f64 + 0.5) * band_mm, points)
            })
            .collect(),
    )
}
