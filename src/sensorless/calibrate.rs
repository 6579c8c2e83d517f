//! Calibrating decorrelation curves from envelope frames at known elevational positions, and
//! their tilt shift from frames at known poses that also turn.

use super::curves::{BandCurve, CurveError, DecorrelationCurves};
use super::tracker::{match_patches, median_in_place, PatchGrid, RHO_CEIL, RHO_FLOOR};
use crate::signal::EnvelopeFrame;
use nalgebra::{Isometry3, Point3, Vector3};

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

/// Each band's tilt shift ([`super::curves::BandCurve::tilt_shift_mm`]) from `frames` (with
/// `poses`, each B-scan's pose in the phantom) of speckle that turns about the lateral axis as it moves
/// in elevation, out and back (config/scenarios/decorrelation-tilt-steps.toml; the way back turns
/// the tilt's sign against the motion's). Every pair whose centres lie up to `max_distance_mm`
/// apart: a patch reads its distance as the tracker does (the curve, the contrast factor); its
/// true distance and the plane's depth slope come from the poses, both signed by the motion.
/// Pairs turned by more than 0.2° are left out (there the tilt decorrelates the speckle outright
/// and the shift is no longer linear in it). Per band and pair the median of (read − true) over
/// the patches whose true distance the curves read well; per band the slope of the line through
/// them against the pair's slope (least squares, with an intercept); then one line in depth
/// through the bands' slopes, weighted by their standard errors, gives every band its shift.
/// Returns `curves` with the shifts; when a band has too few pairs no band gets one (and the
/// tracker corrects nothing, see [`DecorrelationCurves::tilt_shift_mm`]).
pub fn calibrate_tilt_shift(
    curves: &DecorrelationCurves,
    poses: &[Isometry3<f64>],
    frames: &[EnvelopeFrame],
    grid: &PatchGrid,
    max_distance_mm: f64,
) -> DecorrelationCurves {
    use std::collections::BTreeMap;
    let band_of = |depth: f64| {
        curves
            .bands
            .iter()
            .enumerate()
            .min_by(|a, b| {
                (a.1.depth_mm - depth)
                    .abs()
                    .total_cmp(&(b.1.depth_mm - depth).abs())
            })
            .map(|(i, _)| i)
            .unwrap_or(0)
    };
    let intensity: Vec<Vec<f32>> = frames
        .iter()
        .map(|f| f.data.iter().map(|e| e * e).collect())
        .collect();
    // Per band: (the pair's slope, the median of its patches' residuals, weight 1), over the
    // pairs.
    let mut pairs: BTreeMap<usize, Vec<(f64, f64, f64)>> = BTreeMap::new();
    for i in 0..frames.len() {
        for j in i + 1..frames.len() {
            let g = frames[j].geometry;
            let (nv, ns) = (g.vectors as usize, g.samples as usize);
            let pitch = g.vector_pitch_mm;
            let centre = Point3::new(
                (nv - 1) as f64 * pitch / 2.0,
                (ns - 1) as f64 * g.axial_spacing_mm / 2.0,
                0.0,
            );
            // Frame j's B-scan in frame i's.
            let relative = poses[i].inverse() * poses[j];
            let motion = (relative * centre).z;
            if motion.abs() > max_distance_mm || motion.abs() < 1e-6 {
                continue;
            }
            let s = motion.signum();
            let slope = s * (relative.rotation * Vector3::y()).z;
            // The shift is linear in the tilt over a pair as the hand turns the probe (a few
            // hundredths of a degree a frame); beyond, the tilt decorrelates the speckle outright.
            if slope.abs() > MAX_CALIBRATED_TILT {
                continue;
            }
            let mut residuals: BTreeMap<usize, Vec<f64>> = BTreeMap::new();
            for m in match_patches(
                grid,
                &intensity[j],
                &intensity[i],
                nv,
                ns,
                g.axial_spacing_mm,
            ) {
                let x = (m.vector as f64 + (grid.patch_vectors - 1) as f64 / 2.0) * pitch;
                let truth = s * (relative * Point3::new(x, m.depth_mm, 0.0)).z;
                if !(RHO_FLOOR..=RHO_CEIL).contains(&curves.correlation(truth, m.depth_mm).0) {
                    continue;
                }
                let read = curves.distance(m.correlation, m.depth_mm).0
                    / curves.contrast_factor(m.contrast);
                residuals
                    .entry(band_of(m.depth_mm))
                    .or_default()
                    .push(read - truth);
            }
            for (band, mut r) in residuals {
                if r.len() >= 3 {
                    pairs
                        .entry(band)
                        .or_default()
                        .push((slope, median_in_place(&mut r), 1.0));
                }
            }
        }
    }
    // Each band's shift and its standard error, then one line in depth through them, weighted
    // by their errors: the wavefront's curvature changes smoothly through the elevational waist
    // (the simulated beam's shift is within 1 mm per rad of a line from 6 to 26 mm deep), and a
    // band the curves read over only a few frames (the shallow ones, which decorrelate fastest)
    // measures its own shift poorly.
    let shifts: Vec<(f64, f64, f64)> = pairs
        .iter()
        .filter(|(_, p)| p.len() >= MIN_TILT_PAIRS)
        .filter_map(|(&i, p)| {
            let line = Line::fit(p)?;
            let weight = 1.0 / (line.slope_se * line.slope_se).max(1e-12);
            Some((curves.bands[i].depth_mm, line.slope, weight))
        })
        .collect();
    let mut out = curves.clone();
    if shifts.len() >= 2 && shifts.len() == curves.bands.len() {
        if let Some(line) = Line::fit(&shifts) {
            for band in &mut out.bands {
                band.tilt_shift_mm = Some(line.at(band.depth_mm));
            }
        }
    }
    out
}

/// A weighted least-squares line y = ȳ + slope (x − x̄) (with its intercept: per band, the
/// curve's own bias at the pairs' distances, which the tilt does not cause).
struct Line {
    mean_x: f64,
    mean_y: f64,
    slope: f64,
    /// The slope's standard error, from the weighted residuals.
    slope_se: f64,
}

impl Line {
    /// Through `points` (x, y, weight); `None` with fewer than two or no spread in x (through
    /// two the slope's error is unknown: infinite).
    fn fit(points: &[(f64, f64, f64)]) -> Option<Line> {
        let w: f64 = points.iter().map(|p| p.2).sum();
        if points.len() < 2 || w <= 0.0 {
            return None;
        }
        let mean_x = points.iter().map(|p| p.2 * p.0).sum::<f64>() / w;
        let mean_y = points.iter().map(|p| p.2 * p.1).sum::<f64>() / w;
        let sxx: f64 = points.iter().map(|p| p.2 * (p.0 - mean_x).powi(2)).sum();
        let sxy: f64 = points
            .iter()
            .map(|p| p.2 * (p.0 - mean_x) * (p.1 - mean_y))
            .sum();
        if sxx <= 0.0 {
            return None;
        }
        let slope = sxy / sxx;
        let rss: f64 = points
            .iter()
            .map(|p| p.2 * (p.1 - mean_y - slope * (p.0 - mean_x)).powi(2))
            .sum();
        Some(Line {
            mean_x,
            mean_y,
            slope,
            slope_se: if points.len() > 2 {
                (rss / (points.len() as f64 - 2.0) / sxx).sqrt()
            } else {
                f64::INFINITY
            },
        })
    }

    fn at(&self, x: f64) -> f64 {
        self.mean_y + self.slope * (x - self.mean_x)
    }
}

/// Pairs a band needs for its tilt shift.
const MIN_TILT_PAIRS: usize = 20;
/// The largest relative tilt of a pair the tilt shift is measured on (rad): 0.2°.
const MAX_CALIBRATED_TILT: f64 = 0.0035;
