//! Line detection: the straight echo of the water-bath floor in a B-scan.
//!
//! Per vector, candidate peaks (local maxima well above the image's background level) are refined
//! to sub-sample depth; a candidate at twice the depth of another one on the same vector is the
//! floor's reverberation (probe face → floor → probe face → floor) and is dropped. A line is then
//! fitted robustly in millimetre coordinates (vectors are 0.3 mm apart, samples ~0.01 mm: pixel
//! coordinates would weigh depth 25× too little): every pair of candidates proposes a line
//! (exhaustive RANSAC, so the result is deterministic), the one with most candidates within the
//! tolerance wins, and an orthogonal least-squares fit on its inliers gives angle and height with
//! their uncertainties. Too few inliers is a [`LineResult::NoLine`] with the reason, never a
//! guess.

use crate::signal::EnvelopeFrame;
use serde::Serialize;

/// A B-scan image to search: `vectors × samples` amplitudes, vector after vector (envelope or
/// B-mode; only the ordering of values matters).
#[derive(Clone, Copy, Debug)]
pub struct ImageView<'a> {
    pub values: &'a [f32],
    pub vectors: usize,
    pub samples: usize,
    pub vector_pitch_mm: f64,
    pub axial_spacing_mm: f64,
}

impl<'a> From<&'a EnvelopeFrame> for ImageView<'a> {
    fn from(e: &'a EnvelopeFrame) -> ImageView<'a> {
        ImageView {
            values: &e.data,
            vectors: e.geometry.vectors as usize,
            samples: e.geometry.samples as usize,
            vector_pitch_mm: e.geometry.vector_pitch_mm,
            axial_spacing_mm: e.geometry.axial_spacing_mm,
        }
    }
}

/// Tuning of the detector.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LineDetectorConfig {
    /// A candidate peak must exceed this multiple of the image's median amplitude.
    pub contrast: f32,
    /// A candidate is the largest value within ± this depth.
    pub peak_window_mm: f64,
    /// Candidates kept per vector (strongest first).
    pub candidates_per_vector: usize,
    /// Perpendicular distance within which a candidate supports a line.
    pub tolerance_mm: f64,
    /// A reverberation lies at twice the floor's depth within this.
    pub reverberation_tolerance_mm: f64,
    /// Fewest inliers, as a fraction of the vectors and absolutely.
    pub min_inlier_fraction: f64,
    pub min_inliers: usize,
    /// Ignore the first millimetres (the probe face's ring-down).
    pub skip_mm: f64,
}

impl Default for LineDetectorConfig {
    fn default() -> Self {
        LineDetectorConfig {
            contrast: 5.0,
            peak_window_mm: 0.6,
            candidates_per_vector: 3,
            tolerance_mm: 0.25,
            reverberation_tolerance_mm: 0.6,
            min_inlier_fraction: 0.5,
            min_inliers: 6,
            skip_mm: 1.0,
        }
    }
}

/// A detected line in B-scan millimetres (x lateral, y depth).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Line {
    /// Angle of the direction (cos α, sin α) to the x axis, radians in (−π/2, π/2]: positive
    /// when the line gets deeper with increasing x.
    pub angle: f64,
    pub angle_sd: f64,
    /// Depth of the line at mid-width (halfway between the first and last vector).
    pub height_mm: f64,
    pub height_sd_mm: f64,
    /// RMS perpendicular distance of the inliers from the line.
    pub residual_rms_mm: f64,
    pub inliers: usize,
    /// Vectors that had at least one candidate.
    pub vectors_with_echo: usize,
    /// Candidates dropped as reverberations.
    pub reverberations: usize,
}

impl Line {
    /// The unit direction (x, y) in millimetre coordinates.
    pub fn direction(&self) -> [f64; 2] {
        [self.angle.cos(), self.angle.sin()]
    }
}

/// What the detector found.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "result", rename_all = "kebab-case")]
pub enum LineResult {
    Line(Line),
    NoLine { reason: String },
}

impl LineResult {
    pub fn line(&self) -> Option<&Line> {
        match self {
            LineResult::Line(l) => Some(l),
            LineResult::NoLine { .. } => None,
        }
    }
}

/// The detector, with buffers reused from image to image.
pub struct LineDetector {
    config: LineDetectorConfig,
    scratch: Vec<f32>,
    points: Vec<[f64; 2]>,
}

impl LineDetector {
    pub fn new(config: LineDetectorConfig) -> LineDetector {
        LineDetector {
            config,
            scratch: Vec::new(),
            points: Vec::new(),
        }
    }

    pub fn config(&self) -> &LineDetectorConfig {
        &self.config
    }

    pub fn detect(&mut self, image: ImageView<'_>) -> LineResult {
        let c = &self.config;
        let (nv, ns) = (image.vectors, image.samples);
        if nv < 2 || ns < 3 || image.values.len() < nv * ns {
            return no_line(format!(
                "image of {nv} × {ns} with {} values is too small",
                image.values.len()
            ));
        }
        self.scratch.clear();
        self.scratch
            .extend(image.values[..nv * ns].iter().map(|v| v.abs()));
        let mid = self.scratch.len() / 2;
        let median = *self.scratch.select_nth_unstable_by(mid, f32::total_cmp).1;
        let threshold = (c.contrast * median).max(f32::MIN_POSITIVE);

        let dy = image.axial_spacing_mm;
        let window = ((c.peak_window_mm / dy).round() as usize).max(1);
        let skip = ((c.skip_mm / dy).ceil() as usize).min(ns);
        self.points.clear();
        let mut vectors_with_echo = 0;
        let mut reverberations = 0;
        let mut candidates: Vec<(f32, f64)> = Vec::with_capacity(c.candidates_per_vector + 1);
        for v in 0..nv {
            let line = &image.values[v * ns..(v + 1) * ns];
            candidates.clear();
            let mut i = skip.max(1);
            while i + 1 < ns {
                let a = line[i].abs();
                if a > threshold && is_window_max(line, i, window) {
                    candidates.push((a, refine(line, i) * dy));
                    i += window;
                } else {
                    i += 1;
                }
            }
            if candidates.is_empty() {
                continue;
            }
            vectors_with_echo += 1;
            candidates.sort_by(|a, b| b.0.total_cmp(&a.0));
            candidates.truncate(c.candidates_per_vector);
            let x = v as f64 * image.vector_pitch_mm;
            let depths: Vec<f64> = candidates.iter().map(|c| c.1).collect();
            for &(_, y) in &candidates {
                let echo_of = depths
                    .iter()
                    .any(|&y1| y1 < y && (y - 2.0 * y1).abs() < c.reverberation_tolerance_mm);
                if echo_of {
                    reverberations += 1;
                } else {
                    self.points.push([x, y]);
                }
            }
        }
        let needed = c
            .min_inliers
            .max((c.min_inlier_fraction * nv as f64).ceil() as usize);
        if self.points.len() < needed {
            return no_line(format!(
                "{} candidate echoes on {vectors_with_echo} of {nv} vectors, {needed} needed",
                self.points.len()
            ));
        }
        // Exhaustive RANSAC: every pair of points on different vectors proposes a line.
        let pts = &self.points;
        let mut best = (0usize, 0usize, 0usize);
        for i in 0..pts.len() {
            for j in i + 1..pts.len() {
                if pts[i][0] == pts[j][0] {
                    continue;
                }
                let (n, d) = line_through(pts[i], pts[j]);
                let support = count_vectors(pts, n, d, c.tolerance_mm);
                if support > best.0 {
                    best = (support, i, j);
                }
            }
        }
        if best.0 < needed {
            return no_line(format!(
                "no straight echo: the best line has {} inlier vectors of {nv}, {needed} needed",
                best.0
            ));
        }
        let (mut n, mut d) = line_through(pts[best.1], pts[best.2]);
        let mut fit = None;
        for _ in 0..3 {
            let inliers: Vec<[f64; 2]> = pts
                .iter()
                .copied()
                .filter(|p| (n[0] * p[0] + n[1] * p[1] - d).abs() <= c.tolerance_mm)
                .collect();
            if inliers.len() < 2 {
                break;
            }
            let f = orthogonal_fit(&inliers);
            n = f.normal;
            d = f.offset;
            fit = Some(f);
        }
        let Some(f) = fit else {
            return no_line("the line's inliers do not determine it".into());
        };
        if f.inliers < needed {
            return no_line(format!(
                "the refined line has {} inliers, {needed} needed",
                f.inliers
            ));
        }
        // Direction (−n_y, n_x) with a positive x component.
        let (mut ux, mut uy) = (n[1], -n[0]);
        if ux < 0.0 || (ux == 0.0 && uy < 0.0) {
            ux = -ux;
            uy = -uy;
        }
        if ux.abs() < 1e-6 {
            return no_line("the echo is parallel to the beam".into());
        }
        let angle = uy.atan2(ux);
        let x_mid = (nv - 1) as f64 * image.vector_pitch_mm / 2.0;
        let slope = uy / ux;
        let height = f.centroid[1] + slope * (x_mid - f.centroid[0]);
        let sigma = f.residual_rms * (f.inliers as f64 / (f.inliers as f64 - 2.0).max(1.0)).sqrt();
        let angle_sd = sigma / f.spread_along.sqrt().max(1e-12);
        let slope_sd = angle_sd / angle.cos().powi(2);
        let height_sd = (sigma.powi(2) / f.inliers as f64
            + (x_mid - f.centroid[0]).powi(2) * slope_sd.powi(2))
        .sqrt()
            / angle.cos();
        LineResult::Line(Line {
            angle,
            angle_sd,
            height_mm: height,
            height_sd_mm: height_sd,
            residual_rms_mm: f.residual_rms,
            inliers: f.inliers,
            vectors_with_echo,
            reverberations,
        })
    }
}

fn no_line(reason: String) -> LineResult {
    LineResult::NoLine { reason }
}

fn is_window_max(line: &[f32], i: usize, window: usize) -> bool {
    let a = line[i].abs();
    let lo = i.saturating_sub(window);
    let hi = (i + window + 1).min(line.len());
    line[lo..hi]
        .iter()
        .enumerate()
        .all(|(k, v)| v.abs() < a || (v.abs() == a && lo + k >= i))
}

/// Sub-sample peak position: the vertex of the parabola through the logarithms of the three
/// values about the peak (exact for a Gaussian pulse envelope).
fn refine(line: &[f32], i: usize) -> f64 {
    let ln = |k: usize| (line[k].abs() as f64).max(1e-30).ln();
    let (a, b, c) = (ln(i - 1), ln(i), ln(i + 1));
    let den = a - 2.0 * b + c;
    let off = if den < 0.0 { 0.5 * (a - c) / den } else { 0.0 };
    i as f64 + off.clamp(-0.5, 0.5)
}

/// The line n·p = d through two points (n unit).
fn line_through(p: [f64; 2], q: [f64; 2]) -> ([f64; 2], f64) {
    let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
    let len = dx.hypot(dy);
    let n = [-dy / len, dx / len];
    (n, n[0] * p[0] + n[1] * p[1])
}

/// Distinct vectors (x positions) with a point within `tol` of the line; points are grouped by
/// vector, so equal x values are adjacent.
fn count_vectors(pts: &[[f64; 2]], n: [f64; 2], d: f64, tol: f64) -> usize {
    let mut count = 0;
    let mut last_x = f64::NAN;
    for p in pts {
        if (n[0] * p[0] + n[1] * p[1] - d).abs() <= tol && p[0] != last_x {
            count += 1;
            last_x = p[0];
        }
    }
    count
}

struct OrthogonalFit {
    normal: [f64; 2],
    offset: f64,
    centroid: [f64; 2],
    residual_rms: f64,
    /// Σ (position along the line − mean)².
    spread_along: f64,
    inliers: usize,
}

/// Total least squares: the line through the centroid along the principal axis.
fn orthogonal_fit(pts: &[[f64; 2]]) -> OrthogonalFit {
    let n = pts.len() as f64;
    let cx = pts.iter().map(|p| p[0]).sum::<f64>() / n;
    let cy = pts.iter().map(|p| p[1]).sum::<f64>() / n;
    let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
    for p in pts {
        let (x, y) = (p[0] - cx, p[1] - cy);
        sxx += x * x;
        syy += y * y;
        sxy += x * y;
    }
    // Principal direction angle of the 2×2 scatter matrix.
    let theta = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let u = [theta.cos(), theta.sin()];
    let normal = [-u[1], u[0]];
    let offset = normal[0] * cx + normal[1] * cy;
    let (mut ss, mut along) = (0.0, 0.0);
    for p in pts {
        let (x, y) = (p[0] - cx, p[1] - cy);
        ss += (normal[0] * x + normal[1] * y).powi(2);
        along += (u[0] * x + u[1] * y).powi(2);
    }
    OrthogonalFit {
        normal,
        offset,
        centroid: [cx, cy],
        residual_rms: (ss / n).sqrt(),
        spread_along: along,
        inliers: pts.len(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};

    const PITCH: f64 = 0.3;
    const DY: f64 = 0.0924;

    /// A Rayleigh-like speckle background with a Gaussian echo along y = h + tan(a)·(x − mid).
    fn image(
        vectors: usize,
        samples: usize,
        angle_deg: f64,
        height: f64,
        echo: f32,
        seed: u64,
    ) -> Vec<f32> {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let n = Normal::new(0.0f32, 1.0).unwrap();
        let mid = (vectors - 1) as f64 * PITCH / 2.0;
        let mut v = vec![0.0f32; vectors * samples];
        for k in 0..vectors {
            let yl = height + angle_deg.to_radians().tan() * (k as f64 * PITCH - mid);
            for i in 0..samples {
                let (a, b) = (n.sample(&mut rng), n.sample(&mut rng));
                let y = i as f64 * DY;
                let pulse = echo * (-((y - yl) / 0.08).powi(2) / 2.0).exp() as f32;
                v[k * samples + i] = ((a + pulse).powi(2) + b * b).sqrt();
            }
        }
        v
    }

    fn view(values: &[f32], vectors: usize, samples: usize) -> ImageView<'_> {
        ImageView {
            values,
            vectors,
            samples,
            vector_pitch_mm: PITCH,
            axial_spacing_mm: DY,
        }
    }

    #[test]
    fn finds_the_floor_with_sub_sample_height_and_a_fair_uncertainty() {
        let mut det = LineDetector::new(LineDetectorConfig::default());
        for (angle, height) in [(0.0, 18.0), (7.5, 15.3), (-12.0, 21.77)] {
            let img = image(64, 400, angle, height, 30.0, 1);
            let LineResult::Line(l) = det.detect(view(&img, 64, 400)) else {
                panic!("no line at {angle}°")
            };
            assert!((l.angle.to_degrees() - angle).abs() < 0.1, "{l:?}");
            assert!((l.height_mm - height).abs() < 0.02, "{l:?}");
            assert!(l.inliers >= 60, "{l:?}");
            assert!(
                l.angle_sd.to_degrees() < 0.1 && l.height_sd_mm < 0.02,
                "{l:?}"
            );
            assert!(
                (l.height_mm - height).abs() < 4.0 * l.height_sd_mm + 0.002,
                "{l:?}"
            );
        }
    }

    #[test]
    fn rejects_reverberation_speckle_and_missing_vectors() {
        let (nv, ns) = (64, 500);
        let mut img = image(nv, ns, 4.0, 18.0, 30.0, 2);
        // The reverberation at twice the depth, stronger on some vectors than the floor itself
        // (as after saturation), bright speckle spots, and dead vectors.
        let mid = (nv - 1) as f64 * PITCH / 2.0;
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        for k in 0..nv {
            let y2 = 2.0 * (18.0 + 4f64.to_radians().tan() * (k as f64 * PITCH - mid));
            let strength = if k % 3 == 0 { 45.0 } else { 12.0 };
            for i in 0..ns {
                let y = i as f64 * DY;
                img[k * ns + i] += strength * (-((y - y2) / 0.1).powi(2) / 2.0).exp() as f32;
            }
            if rng.gen_bool(0.2) {
                let i = rng.gen_range(20..ns - 20);
                img[k * ns + i] = 60.0;
            }
        }
        for k in [5, 6, 7, 30, 50] {
            img[k * ns..(k + 1) * ns].fill(0.0);
        }
        let mut det = LineDetector::new(LineDetectorConfig::default());
        let LineResult::Line(l) = det.detect(view(&img, nv, ns)) else {
            panic!("no line")
        };
        assert!((l.angle.to_degrees() - 4.0).abs() < 0.15, "{l:?}");
        assert!((l.height_mm - 18.0).abs() < 0.03, "{l:?}");
        assert!(l.reverberations > 20, "{l:?}");
        assert!(l.vectors_with_echo <= nv - 5, "{l:?}");
    }

    #[test]
    fn says_no_line_when_there_is_none() {
        let mut det = LineDetector::new(LineDetectorConfig::default());
        // Speckle only.
        let img = image(64, 400, 0.0, 18.0, 0.0, 4);
        match det.detect(view(&img, 64, 400)) {
            LineResult::NoLine { reason } => assert!(reason.contains("needed"), "{reason}"),
            r => panic!("{r:?}"),
        }
        // Bright scattered points that do not line up.
        let mut img = image(64, 400, 0.0, 18.0, 0.0, 5);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(6);
        for k in 0..64 {
            let i = rng.gen_range(20..380);
            img[k * 400 + i] = 80.0;
        }
        assert!(det.detect(view(&img, 64, 400)).line().is_none());
        // An empty image.
        let img = vec![0.0; 64 * 400];
        assert!(det.detect(view(&img, 64, 400)).line().is_none());
    }
}
