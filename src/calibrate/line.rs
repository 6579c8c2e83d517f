//! Line detection: the straight echo of the water-bath floor in a B-scan — an envelope frame of
//! the digitiser or a B-mode video frame of a commercial scanner, by one path.
//!
//! The search is confined to the [`ScanArea`]: the whole image for envelope frames; for a video,
//! the region whose pixels change over the recording (the black canvas around the scan, burnt-in
//! annotations and depth markers do not), found once per recording. Thresholds are ranks of the
//! area's own values (a quantile), so they mean the same in a linear envelope and in a
//! log-compressed, gain-adjusted B-mode image whose water is black. Per scan line the profile is
//! smoothed over a fraction of a millimetre (laterally and in depth: speckle on the floor) and its
//! strongest local maxima above the threshold are candidates, refined to sub-pixel depth (the
//! vertex of a parabola through the log-amplitude; the middle of a saturated plateau). A line is
//! fitted robustly in millimetre coordinates (pixel coordinates would weigh depth and width
//! unequally when they are not square): a sampled RANSAC with a fixed budget of candidate pairs
//! and a fixed seed (deterministic, O(iterations · points)), then an orthogonal least-squares refit
//! on the inliers gives angle and height with their uncertainties. The floor's reverberations
//! (probe face → floor → probe face → floor …) are lines too, and may be brighter: lines are
//! found one after the other on the candidates left, and the shallowest one well apart from the
//! others is the floor. Too few inliers, or no more than candidates scattered at random would
//! line up (by four standard deviations), is a [`LineResult::NoLine`] with the reason, never a
//! guess.

use crate::signal::EnvelopeFrame;
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::ops::Range;

/// How an image's values relate to the echo's amplitude (for the sub-pixel peak fit, a parabola
/// through the log-amplitude).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Amplitude {
    /// Envelope amplitudes (16-bit sequences, digitiser envelope frames).
    Linear,
    /// Log-compressed (B-mode video): the value is already a log-amplitude.
    Log,
}

/// A B-scan image to search: `vectors × samples` values, vector after vector (scan line after
/// scan line), sample 0 nearest the probe.
#[derive(Clone, Copy, Debug)]
pub struct ImageView<'a> {
    pub values: &'a [f32],
    pub vectors: usize,
    pub samples: usize,
    pub vector_pitch_mm: f64,
    pub axial_spacing_mm: f64,
    pub amplitude: Amplitude,
}

impl<'a> From<&'a EnvelopeFrame> for ImageView<'a> {
    fn from(e: &'a EnvelopeFrame) -> ImageView<'a> {
        ImageView {
            values: &e.data,
            vectors: e.geometry.vectors as usize,
            samples: e.geometry.samples as usize,
            vector_pitch_mm: e.geometry.vector_pitch_mm,
            axial_spacing_mm: e.geometry.axial_spacing_mm,
            amplitude: if e.geometry.log_compressed {
                Amplitude::Log
            } else {
                Amplitude::Linear
            },
        }
    }
}

/// Where the scan is in the image: a box of scan lines and samples (its first sample is taken as
/// the probe face) and, inside it, the pixels that never changed over the frames looked at (an
/// overlay burnt into the scan).
#[derive(Clone, Debug, PartialEq)]
pub struct ScanArea {
    pub vectors: Range<usize>,
    pub samples: Range<usize>,
    /// Per pixel of the image (vector-major), true where it stayed still; empty: none did.
    still: Vec<bool>,
    image_samples: usize,
}

/// A pixel is live when its range over the frames exceeds this fraction of the image's range.
const LIVE_RANGE: f32 = 0.02;

impl ScanArea {
    /// The whole image.
    pub fn whole(vectors: usize, samples: usize) -> ScanArea {
        ScanArea {
            vectors: 0..vectors,
            samples: 0..samples,
            still: Vec::new(),
            image_samples: samples,
        }
    }

    /// The scan area of a recording from some of its frames (vector-major, `vectors × samples`
    /// each): the pixels whose value changes between frames by more than 2 % of the image's
    /// range are live; the scan lines are the run of columns around the liveliest one that are
    /// at least half as live, the samples the run of rows (gaps up to 5 % of the height
    /// bridged) at least a tenth as live over those columns. Fewer than two frames, or nothing
    /// live: the whole image.
    pub fn of_frames<'f>(
        frames: impl IntoIterator<Item = &'f [f32]>,
        vectors: usize,
        samples: usize,
    ) -> ScanArea {
        let n = vectors * samples;
        let (mut lo, mut hi) = (vec![f32::INFINITY; n], vec![f32::NEG_INFINITY; n]);
        let mut count = 0;
        for f in frames {
            if f.len() < n {
                continue;
            }
            for ((l, h), &v) in lo.iter_mut().zip(hi.iter_mut()).zip(&f[..n]) {
                *l = l.min(v);
                *h = h.max(v);
            }
            count += 1;
        }
        let whole = ScanArea::whole(vectors, samples);
        if count < 2 || n == 0 {
            return whole;
        }
        let range = hi.iter().copied().fold(f32::NEG_INFINITY, f32::max)
            - lo.iter().copied().fold(f32::INFINITY, f32::min);
        if range.is_nan() || range <= 0.0 {
            return whole;
        }
        let live: Vec<bool> = lo
            .iter()
            .zip(&hi)
            .map(|(l, h)| h - l > LIVE_RANGE * range)
            .collect();
        let column = |v: usize| {
            live[v * samples..(v + 1) * samples]
                .iter()
                .filter(|&&x| x)
                .count()
        };
        let columns: Vec<usize> = (0..vectors).map(column).collect();
        let best = (0..vectors).max_by_key(|&v| columns[v]).expect("vectors");
        if columns[best] == 0 {
            return whole;
        }
        let v_range = run_around(&columns, best, columns[best].div_ceil(2), 0);
        let rows: Vec<usize> = (0..samples)
            .map(|s| v_range.clone().filter(|&v| live[v * samples + s]).count())
            .collect();
        let best_row = (0..samples).max_by_key(|&s| rows[s]).expect("samples");
        let s_range = run_around(&rows, best_row, rows[best_row].div_ceil(10), samples / 20);
        ScanArea {
            vectors: v_range,
            samples: s_range,
            still: live.iter().map(|&l| !l).collect(),
            image_samples: samples,
        }
    }

    fn is_still(&self, v: usize, s: usize) -> bool {
        !self.still.is_empty() && self.still[v * self.image_samples + s]
    }
}

/// The run of indices around `at` whose counts reach `least`, bridging up to `gap` below it.
fn run_around(counts: &[usize], at: usize, least: usize, gap: usize) -> Range<usize> {
    let ok = |i: usize| counts[i] >= least.max(1);
    let mut start = at;
    let mut i = at;
    while i > 0 {
        let next = (0..i).rev().take(gap + 1).find(|&j| ok(j));
        match next {
            Some(j) => {
                start = j;
                i = j;
            }
            None => break,
        }
    }
    let mut end = at;
    let mut i = at;
    loop {
        let next = (i + 1..counts.len()).take(gap + 1).find(|&j| ok(j));
        match next {
            Some(j) => {
                end = j;
                i = j;
            }
            None => break,
        }
    }
    start..end + 1
}

/// Tuning of the detector.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LineDetectorConfig {
    /// A candidate must exceed this quantile of the scan area's (smoothed) values.
    pub threshold_quantile: f64,
    /// Half-widths of the smoothing box: across scan lines and in depth.
    pub lateral_smoothing_mm: f64,
    pub axial_smoothing_mm: f64,
    /// A candidate is the largest value within ± this depth.
    pub peak_window_mm: f64,
    /// Candidates kept per scan line (strongest first).
    pub candidates_per_vector: usize,
    /// Perpendicular distance within which a candidate supports a line.
    pub tolerance_mm: f64,
    /// Candidate pairs a line search tries.
    pub ransac_iterations: usize,
    /// A second line is another echo (a reverberation, or the floor above it) when it is this
    /// far from the first at mid-width; nearer, it is the same echo's thickness.
    pub line_separation_mm: f64,
    /// Fewest inliers, as a fraction of the scan lines and absolutely.
    pub min_inlier_fraction: f64,
    pub min_inliers: usize,
    /// Ignore the first millimetres of the scan area (the probe face's ring-down).
    pub skip_mm: f64,
}

impl Default for LineDetectorConfig {
    fn default() -> Self {
        LineDetectorConfig {
            threshold_quantile: 0.9,
            lateral_smoothing_mm: 0.12,
            axial_smoothing_mm: 0.125,
            peak_window_mm: 0.6,
            candidates_per_vector: 3,
            tolerance_mm: 0.25,
            ransac_iterations: 300,
            line_separation_mm: 2.0,
            min_inlier_fraction: 0.5,
            min_inliers: 6,
            skip_mm: 1.0,
        }
    }
}

/// A detected line in B-scan millimetres (x lateral from the scan area's first scan line, y depth
/// from its first sample).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Line {
    /// Angle of the direction (cos α, sin α) to the x axis, radians in (−π/2, π/2]: positive
    /// when the line gets deeper with increasing x.
    pub angle: f64,
    pub angle_sd: f64,
    /// Depth of the line at mid-width (halfway between the scan area's first and last line).
    pub height_mm: f64,
    pub height_sd_mm: f64,
    /// RMS perpendicular distance of the inliers from the line.
    pub residual_rms_mm: f64,
    pub inliers: usize,
    /// Scan lines that had at least one candidate.
    pub vectors_with_echo: usize,
    /// Candidates on deeper lines (the floor's reverberations), not used.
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

/// Values the threshold's quantile is taken from (a regular subsample of the area).
const QUANTILE_SAMPLE: usize = 20_000;
/// The seed of the RANSAC's pair draws: the same image gives the same line.
const RANSAC_SEED: u64 = 0x5eed_f100;
/// Standard deviations above chance a line's support must be.
const CHANCE_SDS: f64 = 4.0;
/// Lines looked for one after another (the floor and two reverberations).
const MAX_LINES: usize = 3;

/// The detector, with buffers reused from image to image.
pub struct LineDetector {
    config: LineDetectorConfig,
    scratch: Vec<f32>,
    lateral: Vec<f32>,
    profile: Vec<f32>,
    /// Candidates: x and depth (mm), grouped by scan line.
    points: Vec<[f64; 2]>,
    remaining: Vec<[f64; 2]>,
    candidates: Vec<(f32, f64)>,
}

impl LineDetector {
    pub fn new(config: LineDetectorConfig) -> LineDetector {
        LineDetector {
            config,
            scratch: Vec::new(),
            lateral: Vec::new(),
            profile: Vec::new(),
            points: Vec::new(),
            remaining: Vec::new(),
            candidates: Vec::new(),
        }
    }

    pub fn config(&self) -> &LineDetectorConfig {
        &self.config
    }

    /// The line in the whole image (an envelope frame).
    pub fn detect(&mut self, image: ImageView<'_>) -> LineResult {
        self.detect_in(image, &ScanArea::whole(image.vectors, image.samples))
    }

    /// The line in `area` of the image.
    pub fn detect_in(&mut self, image: ImageView<'_>, area: &ScanArea) -> LineResult {
        let c = self.config.clone();
        let (nv, ns) = (image.vectors, image.samples);
        if image.values.len() < nv * ns
            || area.vectors.end > nv
            || area.samples.end > ns
            || (!area.still.is_empty() && area.still.len() != nv * ns)
        {
            return no_line(format!(
                "image of {nv} × {ns} with {} values does not hold scan area {:?} × {:?}",
                image.values.len(),
                area.vectors,
                area.samples
            ));
        }
        let dy = image.axial_spacing_mm;
        let dx = image.vector_pitch_mm;
        let s0 = (area.samples.start + (c.skip_mm / dy).ceil() as usize).min(area.samples.end);
        let s1 = area.samples.end;
        let (v0, v1) = (area.vectors.start, area.vectors.end);
        let width = v1.saturating_sub(v0);
        if width < 2 || s1 < s0 + 3 {
            return no_line(format!(
                "scan area of {width} scan lines × {} samples is too small",
                s1.saturating_sub(s0)
            ));
        }
        let values = image.values;
        let lateral = (c.lateral_smoothing_mm / dx).round() as usize;
        let axial = (c.axial_smoothing_mm / dy).round() as usize;
        let window = ((c.peak_window_mm / dy).round() as usize).max(1);
        let len = s1 - s0;
        // Every scan line's profile: the lateral mean over the lines within ± `lateral`, then a
        // running axial mean.
        self.profile.clear();
        for v in v0..v1 {
            let (a, b) = (v.saturating_sub(lateral).max(v0), (v + lateral + 1).min(v1));
            self.lateral.clear();
            self.lateral.resize(len, 0.0);
            for u in a..b {
                let line = &values[u * ns + s0..u * ns + s1];
                for (acc, &x) in self.lateral.iter_mut().zip(line) {
                    *acc += x;
                }
            }
            let inv = 1.0 / (b - a) as f32;
            let mut sum = 0.0f32;
            let (mut lo, mut hi) = (0usize, 0usize);
            for i in 0..len {
                let (want_lo, want_hi) = (i.saturating_sub(axial), (i + axial + 1).min(len));
                while hi < want_hi {
                    sum += self.lateral[hi];
                    hi += 1;
                }
                while lo < want_lo {
                    sum -= self.lateral[lo];
                    lo += 1;
                }
                self.profile.push(sum * inv / (hi - lo) as f32);
            }
        }
        // The threshold: a quantile of a regular subsample of the profiles (like with like: the
        // candidates are smoothed values).
        let quantile = |scratch: &mut Vec<f32>, q: f64| {
            let k = ((q * scratch.len() as f64) as usize).min(scratch.len() - 1);
            *scratch.select_nth_unstable_by(k, f32::total_cmp).1
        };
        self.scratch.clear();
        let step = self.profile.len().div_ceil(QUANTILE_SAMPLE).max(1);
        self.scratch
            .extend(self.profile.iter().step_by(step).copied());
        let threshold = quantile(&mut self.scratch, c.threshold_quantile);

        self.points.clear();
        let mut vectors_with_echo = 0;
        for v in v0..v1 {
            let p = &self.profile[(v - v0) * len..(v - v0 + 1) * len];
            self.candidates.clear();
            let mut i = 1;
            while i + 1 < len {
                let a = p[i];
                if a > threshold && !area.is_still(v, s0 + i) && is_window_max(p, i, window) {
                    // A plateau (saturation): its middle; a peak: the parabola's vertex.
                    let mut j = i;
                    while j + 1 < len && p[j + 1] == a {
                        j += 1;
                    }
                    let at = if j > i {
                        (i + j) as f64 / 2.0
                    } else {
                        refine(p, i, image.amplitude)
                    };
                    self.candidates
                        .push((a, (s0 - area.samples.start) as f64 * dy + at * dy));
                    i = j + window;
                } else {
                    i += 1;
                }
            }
            if self.candidates.is_empty() {
                continue;
            }
            vectors_with_echo += 1;
            self.candidates.sort_by(|a, b| b.0.total_cmp(&a.0));
            self.candidates.truncate(c.candidates_per_vector);
            let x = (v - v0) as f64 * dx;
            // Grouped by scan line, in depth order.
            self.candidates.sort_by(|a, b| a.1.total_cmp(&b.1));
            self.points
                .extend(self.candidates.iter().map(|&(_, y)| [x, y]));
        }
        let needed = c
            .min_inliers
            .max((c.min_inlier_fraction * width as f64).ceil() as usize);
        if self.points.len() < needed {
            return no_line(format!(
                "{} candidate echoes on {vectors_with_echo} of {width} scan lines, {needed} needed",
                self.points.len()
            ));
        }
        let x_mid = (width - 1) as f64 * dx / 2.0;
        // Lines one after the other, each on the candidates the earlier ones left.
        let mut rng = rand_pcg::Pcg32::seed_from_u64(RANSAC_SEED);
        self.remaining.clear();
        self.remaining.extend_from_slice(&self.points);
        let mut lines: Vec<(usize, [f64; 2], f64)> = Vec::with_capacity(MAX_LINES);
        let mut best_support = 0;
        while lines.len() < MAX_LINES {
            let Some((support, n, d)) = sample_line(
                &self.remaining,
                c.ransac_iterations,
                c.tolerance_mm,
                &mut rng,
            ) else {
                break;
            };
            best_support = best_support.max(support);
            if support < needed {
                break;
            }
            lines.push((support, n, d));
            self.remaining
                .retain(|p| (n[0] * p[0] + n[1] * p[1] - d).abs() > c.tolerance_mm);
        }
        if lines.is_empty() {
            return no_line(format!(
                "no straight echo: the best line has {best_support} inlier scan lines of {width}, {needed} needed"
            ));
        }
        let depth_at_mid = |n: [f64; 2], d: f64| (d - n[0] * x_mid) / n[1];
        // The floor: the shallowest line that is not the thickness of a brighter one.
        let mut floor = 0;
        for (k, &(_, n, d)) in lines.iter().enumerate().skip(1) {
            let y = depth_at_mid(n, d);
            let (_, nf, df) = lines[floor];
            if n[1].abs() > 1e-6
                && y < depth_at_mid(nf, df) - c.line_separation_mm
                && lines[..k]
                    .iter()
                    .all(|&(_, m, e)| (depth_at_mid(m, e) - y).abs() >= c.line_separation_mm)
            {
                floor = k;
            }
        }
        let reverberations = lines
            .iter()
            .enumerate()
            .filter(|&(k, &(_, n, d))| {
                k != floor && depth_at_mid(n, d) > depth_at_mid(lines[floor].1, lines[floor].2)
            })
            .map(|(_, &(s, ..))| s)
            .sum();
        let (_, mut n, mut d) = lines[floor];
        let mut fit = None;
        let mut inliers: Vec<[f64; 2]> = Vec::new();
        for _ in 0..3 {
            inliers.clear();
            inliers.extend(
                self.points
                    .iter()
                    .filter(|p| (n[0] * p[0] + n[1] * p[1] - d).abs() <= c.tolerance_mm),
            );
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
        // Chance: candidates scattered over the depths they occupy would put, on average,
        // (candidates × the line's band ÷ that depth span) scan lines within the tolerance of any
        // line; a line must beat that by four standard deviations (a speckle-only image whose
        // brightest speckle sits in the first millimetres lines up eight of sixteen scan lines
        // at times, a floor all of them).
        let support = count_vectors(&self.points, n, d, c.tolerance_mm);
        let mut depths: Vec<f64> = self.points.iter().map(|p| p[1]).collect();
        let (lo, hi) = (depths.len() / 20, depths.len() - 1 - depths.len() / 20);
        let d_lo = *depths.select_nth_unstable_by(lo, f64::total_cmp).1;
        let d_hi = *depths.select_nth_unstable_by(hi, f64::total_cmp).1;
        let band = 2.0 * c.tolerance_mm / n[1].abs().max(1e-6);
        let span = (d_hi - d_lo).max(band);
        let p_chance = (self.points.len() as f64 / width as f64 * band / span).min(1.0);
        let chance = width as f64 * p_chance;
        let beat = chance + CHANCE_SDS * (chance * (1.0 - p_chance)).sqrt();
        if (support as f64) < beat {
            return no_line(format!(
                "no straight echo: the best line has {support} inlier scan lines of {width}, \
                 no more than chance ({chance:.1}); {} needed",
                beat.ceil()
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

/// The best of `iterations` lines through two candidates on different scan lines: its support
/// (distinct scan lines within `tol`), normal and offset; `None` with fewer than two scan lines.
fn sample_line(
    pts: &[[f64; 2]],
    iterations: usize,
    tol: f64,
    rng: &mut rand_pcg::Pcg32,
) -> Option<(usize, [f64; 2], f64)> {
    if pts.len() < 2 || pts.first()?[0] == pts.last()?[0] {
        return None;
    }
    let mut best: Option<(usize, [f64; 2], f64)> = None;
    let mut tried = 0;
    let mut draws = 0;
    while tried < iterations && draws < 4 * iterations {
        draws += 1;
        let (i, j) = (rng.gen_range(0..pts.len()), rng.gen_range(0..pts.len()));
        if pts[i][0] == pts[j][0] {
            continue;
        }
        tried += 1;
        let (n, d) = line_through(pts[i], pts[j]);
        let support = count_vectors(pts, n, d, tol);
        if best.is_none_or(|b| support > b.0) {
            best = Some((support, n, d));
        }
    }
    best
}

fn no_line(reason: String) -> LineResult {
    LineResult::NoLine { reason }
}

/// Whether `line[i]` is the largest value within ± `window` (the first of equal values).
fn is_window_max(line: &[f32], i: usize, window: usize) -> bool {
    let a = line[i];
    let lo = i.saturating_sub(window);
    let hi = (i + window + 1).min(line.len());
    line[lo..i].iter().all(|&v| v < a) && line[i + 1..hi].iter().all(|&v| v <= a)
}

/// Sub-sample peak position: the vertex of the parabola through the log-amplitudes of the three
/// values about the peak (exact for a Gaussian pulse envelope).
fn refine(line: &[f32], i: usize, amplitude: Amplitude) -> f64 {
    let level = |k: usize| match amplitude {
        Amplitude::Linear => (line[k].abs() as f64).max(1e-30).ln(),
        Amplitude::Log => line[k] as f64,
    };
    let (a, b, c) = (level(i - 1), level(i), level(i + 1));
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

/// Distinct scan lines (x positions) with a point within `tol` of the line; points are grouped
/// by scan line, so equal x values are adjacent.
fn count_vectors(pts: &[[f64; 2]], n: [f64; 2], d: f64, tol: f64) -> usize {
    let mut count = 0;
    let mut last_x = f64::NAN;
    for p in pts {
        if p[0] != last_x && (n[0] * p[0] + n[1] * p[1] - d).abs() <= tol {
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
            amplitude: Amplitude::Linear,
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

    /// A scanner's B-mode video frame, vector-major (`width × height`, columns after
    /// columns): a black canvas, a scan of `scan` columns from column `x0`, row `y0` on, speckle
    /// in log units (gray levels), the floor 60 levels above it along y = h + tan(a)·(x − mid)
    /// and its reverberation at twice the depth; a static overlay: a bright text block inside
    /// the scan's top rows and a depth ruler beside it.
    fn bmode_frame(angle_deg: f64, height_mm: f64, seed: u64) -> Vec<f32> {
        let (w, h, x0, y0, scan, px) = (820usize, 616usize, 210usize, 50usize, 400usize, 0.1);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let n = Normal::new(0.0f32, 1.0).unwrap();
        let mut v = vec![0.0f32; w * h];
        let mid = (scan - 1) as f64 * px / 2.0;
        for c in 0..scan {
            let y_floor = height_mm + angle_deg.to_radians().tan() * (c as f64 * px - mid);
            for r in 0..h - y0 - 20 {
                let y = r as f64 * px;
                let (a, b) = (n.sample(&mut rng), n.sample(&mut rng));
                let speckle = 20.0 * ((a * a + b * b).sqrt() + 1e-3).log10();
                let echo =
                    |at: f64, level: f64| (level * (-((y - at) / 0.12).powi(2) / 2.0).exp()) as f32;
                let value =
                    110.0 + 8.0 * speckle + echo(y_floor, 160.0) + echo(2.0 * y_floor, 180.0);
                v[(x0 + c) * h + y0 + r] = value.clamp(0.0, 255.0).round();
            }
        }
        // Overlay: text inside the scan area's top rows and the ruler beside it, the same in
        // every frame.
        for c in 20..120 {
            for r in 60..68 {
                if (c + r) % 3 != 0 {
                    v[(x0 + c) * h + r] = 255.0;
                }
            }
        }
        for r in (y0..h - 20).step_by(50) {
            for c in x0 + scan + 4..x0 + scan + 12 {
                v[c * h + r] = 255.0;
            }
        }
        v
    }

    #[test]
    fn finds_the_floor_in_a_scanners_bmode_video_by_its_scan_area() {
        let frames: Vec<Vec<f32>> = (0..8)
            .map(|k| bmode_frame(3.0, 20.0 + 0.7 * k as f64, 10 + k))
            .collect();
        let area = ScanArea::of_frames(frames.iter().map(Vec::as_slice), 820, 616);
        assert!(
            (208..=212).contains(&area.vectors.start) && (398..=402).contains(&area.vectors.len()),
            "{:?}",
            area.vectors
        );
        assert!(area.samples.start.abs_diff(50) <= 2, "{:?}", area.samples);
        assert!(area.is_still(210 + 50, 62), "the overlay is left out");
        let mut det = LineDetector::new(LineDetectorConfig::default());
        for (k, f) in frames.iter().enumerate() {
            let image = ImageView {
                values: f,
                vectors: 820,
                samples: 616,
                vector_pitch_mm: 0.1,
                axial_spacing_mm: 0.1,
                amplitude: Amplitude::Log,
            };
            let LineResult::Line(l) = det.detect_in(image, &area) else {
                panic!("frame {k}: {:?}", det.detect_in(image, &area))
            };
            let height = 20.0 + 0.7 * k as f64 - (area.samples.start as f64 - 50.0) * 0.1;
            assert!((l.angle.to_degrees() - 3.0).abs() < 0.15, "{k}: {l:?}");
            assert!(
                (l.height_mm - height).abs() < 0.05,
                "{k}: {l:?} vs {height}"
            );
            // The brighter reverberation is a line of its own, not the floor.
            assert!(l.reverberations > 200, "{k}: {l:?}");
            // The whole canvas as the area instead: the overlay and the canvas confuse it.
            let whole = det.detect(image);
            assert!(
                whole
                    .line()
                    .is_none_or(|w| (w.height_mm - l.height_mm).abs() > 1.0),
                "{whole:?}"
            );
        }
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
