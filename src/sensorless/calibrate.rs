//! Calibrating decorrelation curves from envelope frames at known elevational positions.

use super::curves::{BandCurve, CurveError, DecorrelationCurves};
use super::tracker::{match_patches, median_in_place, PatchGrid, RHO_CEIL, RHO_FLOOR};
use crate::signal::EnvelopeFrame;

/// Curves from `frames` (elevational position in mm, frame) of speckle moved only in elevation:
/// every pair up to `max_distance_mm` apart, patch correlations averaged per depth band of
/// `band_mm` and per distance (rounded to `step_mm`). Then, from the same patches, how a patch's
/// distance goes with its intensity contrast (`contrast_slope`, see [`DecorrelationCurves`]).
pub fn calibrate(
    frames: &[(f64, EnvelopeFrame)],
    grid: &PatchGrid,
    band_mm: f64,
    step_mm: f64,
    max_distance_mm: f64,
) -> Result<DecorrelationCurves, CurveError> {
    use std::collections::BTreeMap;
    let mut sums: BTreeMap<(i64, i64), (f64, f64)> = BTreeMap::new();
    // Every patch: (band, true distance, depth, correlation, contrast).
    let mut patches: Vec<(i64, f64, f64, f64, f64)> = Vec::new();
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
                patches.push((key.0, d, m.depth_mm, m.correlation, m.contrast));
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
    let curves = DecorrelationCurves::new(
        bands
            .into_iter()
            .map(|(b, points)| BandCurve {
                signal_fraction: fractions.get(&b).map(|(sum, n)| sum / n),
                ..BandCurve::new((b as f64 + 0.5) * band_mm, points)
            })
            .collect(),
    )?;
    // The curves stay the mean patch's: a per-band rescaling to a patch of contrast 1 moved the
    // bands by −4.5 to +7.5 % on the shipped calibration session, noise that tilted the
    // reconstructions (tissue tilt median 1.08° → 1.82° on the development grid).
    Ok(DecorrelationCurves {
        contrast_slope: contrast_slope(&curves, &patches),
        ..curves
    })
}

/// How the patches' curve distances go with their contrast, per band through the patches of the
/// pairs whose true distance lies in the curves' informative range: ratio = curve distance /
/// true distance against x = contrast − 1, a line through the medians (x̃, ỹ) of the band's
/// lower and upper halves in contrast — robust,
/// where a least-squares line follows the ratios' long upper tail (a patch near the window's
/// floor reads far) — ratio = a + s x; k = −s / a pooled over the bands, weighted by their
/// patches.
fn contrast_slope(
    curves: &DecorrelationCurves,
    patches: &[(i64, f64, f64, f64, f64)],
) -> Option<f64> {
    use std::collections::BTreeMap;
    let mut by_band: BTreeMap<i64, Vec<(f64, f64)>> = BTreeMap::new();
    for &(band, d, depth, rho, contrast) in patches {
        // Chosen on the true distance, not on the patch's correlation: a window on the
        // correlation would keep, near its edges, the patches that read short or long.
        if d > 0.0 && (RHO_FLOOR..=RHO_CEIL).contains(&curves.correlation(d, depth).0) {
            let ratio = curves.distance(rho, depth).0 / d;
            by_band
                .entry(band)
                .or_default()
                .push((contrast - 1.0, ratio));
        }
    }
    let (mut k_sum, mut n_sum) = (0.0, 0.0);
    for mut points in by_band.into_values() {
        // Too few patches to split.
        if points.len() < 50 {
            continue;
        }
        points.sort_by(|p, q| p.0.total_cmp(&q.0));
        let (lower, upper) = points.split_at(points.len() / 2);
        let half = |h: &[(f64, f64)]| {
            (
                median_in_place(&mut h.iter().map(|p| p.0).collect::<Vec<_>>()),
                median_in_place(&mut h.iter().map(|p| p.1).collect::<Vec<_>>()),
            )
        };
        let ((x0, y0), (x1, y1)) = (half(lower), half(upper));
        if x1 - x0 < 1e-6 {
            continue;
        }
        let s = (y1 - y0) / (x1 - x0);
        let a = y0 - s * x0;
        if a > 0.0 {
            let n = points.len() as f64;
            k_sum += -s / a * n;
            n_sum += n;
        }
    }
    (n_sum > 0.0).then(|| k_sum / n_sum)
}
