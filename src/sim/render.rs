//! Rendering RF frames: the phantom's scatterers near a frame's plane, through the imaging model
//! of `beam`, into an [`RfFrame`] — at any 6-DOF pose, frame by frame, with bounded memory (only
//! the 2 mm cubes near the current frame are kept).

use super::beam::ProbeModel;
use super::phantom::{PhantomSpec, Scatterer, BLOCK_MM};
use freehand_digitiser::{Geometry, RfFrame};
use nalgebra::{Isometry3, Point3, Vector3};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use std::collections::HashMap;

/// Sub-sample steps of the pulse table.
const FRACTIONS: usize = 64;
/// Beam responses are cut at this many σ.
const CUT_SIGMAS: f64 = 3.0;
/// exp(−u) tabulated for u in [0, U_MAX) (the beam weights; u = d²/2σ² ≤ CUT_SIGMAS²/2).
const U_MAX: f64 = 4.6;
const U_STEPS: usize = 4096;

/// Renders frames of one phantom with one probe.
pub struct Renderer {
    probe: ProbeModel,
    geometry: Geometry,
    phantom: PhantomSpec,
    seed: u64,
    taps: usize,
    pulse: Vec<f32>,
    /// Per sample: TGC gain and noise σ (counts).
    gain: Vec<f32>,
    noise: Vec<f32>,
    /// Per sample: elevational and lateral σ (mm).
    sigma_el: Vec<f64>,
    sigma_lat: Vec<f64>,
    reach: f64,
    blocks: HashMap<(i64, i64, i64), Vec<Scatterer>>,
    sheet: Vec<Scatterer>,
    acc: Vec<f32>,
    gauss: Vec<f32>,
    pub add_noise: bool,
}

impl Renderer {
    pub fn new(probe: ProbeModel, phantom: PhantomSpec, seed: u64) -> Renderer {
        let geometry = probe.geometry();
        let dy = geometry.axial_spacing_mm;
        let taps = (CUT_SIGMAS * probe.axial_sigma_mm / dy).ceil() as usize;
        let k = 4.0 * std::f64::consts::PI / probe.wavelength_mm();
        let mut pulse = Vec::with_capacity(FRACTIONS * (2 * taps + 1));
        for f in 0..FRACTIONS {
            for t in 0..=2 * taps {
                let d = (t as f64 - taps as f64 - f as f64 / FRACTIONS as f64) * dy;
                pulse.push(
                    ((-d * d / (2.0 * probe.axial_sigma_mm.powi(2))).exp() * (k * d).cos()) as f32,
                );
            }
        }
        let n = geometry.samples as usize;
        let depth = |i: usize| i as f64 * dy;
        let reference = phantom.reference_density();
        let gain = (0..n)
            .map(|i| {
                (probe.speckle_rms_counts / probe.speckle_power(depth(i), reference).sqrt()) as f32
            })
            .collect();
        let noise = (0..n)
            .map(|i| (probe.speckle_rms_counts * 10f64.powf(-probe.snr_db(depth(i)) / 20.0)) as f32)
            .collect();
        let sigma_el: Vec<f64> = (0..n)
            .map(|i| probe.elevational_sigma_mm(depth(i)))
            .collect();
        let sigma_lat = (0..n).map(|i| probe.lateral_sigma_mm(depth(i))).collect();
        let reach = CUT_SIGMAS * sigma_el.iter().copied().fold(0.0, f64::max);
        Renderer {
            acc: vec![0.0; geometry.len()],
            probe,
            geometry,
            phantom,
            seed,
            taps,
            pulse,
            gain,
            noise,
            sigma_el,
            sigma_lat,
            reach,
            blocks: HashMap::new(),
            sheet: Vec::new(),
            gauss: (0..=U_STEPS)
                .map(|i| (-(i as f64) * U_MAX / U_STEPS as f64).exp() as f32)
                .collect(),
            add_noise: true,
        }
    }

    pub fn geometry(&self) -> Geometry {
        self.geometry
    }

    pub fn probe(&self) -> &ProbeModel {
        &self.probe
    }

    /// Renders the frame at `phantom_from_bscan` into `out`; `frame_seed` draws its noise.
    pub fn render(
        &mut self,
        phantom_from_bscan: &Isometry3<f64>,
        frame_seed: u64,
        out: &mut RfFrame,
    ) {
        self.acc.fill(0.0);
        let g = self.geometry;
        let (width, depth) = (
            (g.vectors - 1) as f64 * g.vector_pitch_mm,
            (g.samples - 1) as f64 * g.axial_spacing_mm,
        );
        let margin = 1.0;
        let bscan_from_phantom = phantom_from_bscan.inverse();

        // Cubes whose box meets the frame's slab.
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for x in [-margin, width + margin] {
            for y in [-margin, depth + margin] {
                for z in [-self.reach, self.reach] {
                    let p = phantom_from_bscan * Point3::new(x, y, z);
                    for a in 0..3 {
                        lo[a] = lo[a].min(p[a]);
                        hi[a] = hi[a].max(p[a]);
                    }
                }
            }
        }
        let range =
            |a: usize| ((lo[a] / BLOCK_MM).floor() as i64)..=((hi[a] / BLOCK_MM).floor() as i64);
        let mut wanted = Vec::new();
        for i in range(0) {
            for j in range(1) {
                for k in range(2) {
                    wanted.push((i, j, k));
                }
            }
        }
        // Keep only this frame's cubes: memory stays bounded over a sweep.
        let keep: std::collections::HashSet<_> = wanted.iter().copied().collect();
        self.blocks.retain(|key, _| keep.contains(key));
        for key in &wanted {
            if !self.blocks.contains_key(key) {
                let mut v = Vec::new();
                self.phantom.block(self.seed, *key, &mut v);
                self.blocks.insert(*key, v);
            }
        }
        let blocks = std::mem::take(&mut self.blocks);
        let rot = bscan_from_phantom.rotation.to_rotation_matrix();
        let shift = bscan_from_phantom.translation.vector;
        let radius = 3f64.sqrt() * BLOCK_MM / 2.0;
        // In a fixed order: float sums depend on it, and the same seed must give the same bytes.
        for key in &wanted {
            let scatterers = &blocks[key];
            // Skip cubes whose bounding sphere misses the slab at their depth.
            let c =
                Vector3::new(key.0 as f64 + 0.5, key.1 as f64 + 0.5, key.2 as f64 + 0.5) * BLOCK_MM;
            let q = rot * c + shift;
            if q.y < -radius - margin || q.y > depth + radius + margin {
                continue;
            }
            let reach = CUT_SIGMAS
                * self
                    .probe
                    .elevational_sigma_mm(q.y - radius)
                    .max(self.probe.elevational_sigma_mm(q.y + radius));
            if q.z.abs() - radius > reach {
                continue;
            }
            for s in scatterers {
                let q = Point3::from(rot * s.position.coords + shift);
                self.splat(q, s.amplitude);
            }
        }
        self.blocks = blocks;
        let axes = [
            phantom_from_bscan * Vector3::x(),
            phantom_from_bscan * Vector3::y(),
            phantom_from_bscan * Vector3::z(),
        ];
        let mut sheet = std::mem::take(&mut self.sheet);
        self.phantom.sheets(
            phantom_from_bscan * Point3::origin(),
            axes,
            [width, depth],
            self.reach,
            &mut sheet,
        );
        for s in &sheet {
            self.splat(bscan_from_phantom * s.position, s.amplitude);
        }
        self.sheet = sheet;
        self.finish(frame_seed, out);
    }

    /// exp(−u) from the table (u ≥ 0; beyond the table: 0).
    fn gauss(&self, u: f64) -> f32 {
        self.gauss
            .get((u * (U_STEPS as f64 / U_MAX)) as usize)
            .copied()
            .unwrap_or(0.0)
    }

    /// Adds one scatterer's response.
    fn splat(&mut self, q: Point3<f64>, amplitude: f64) {
        let g = &self.geometry;
        let dy = g.axial_spacing_mm;
        let r = q.y / dy;
        let n = g.samples as usize;
        if r < -(self.taps as f64) || r >= (n + self.taps) as f64 {
            return;
        }
        let at = (r.round() as isize).clamp(0, n as isize - 1) as usize;
        let se = self.sigma_el[at];
        if q.z.abs() > CUT_SIGMAS * se {
            return;
        }
        let we = amplitude as f32 * self.gauss(q.z * q.z / (2.0 * se * se));
        let sl = self.sigma_lat[at];
        let pitch = g.vector_pitch_mm;
        let v0 = ((q.x - CUT_SIGMAS * sl) / pitch).ceil().max(0.0) as usize;
        let v1 = ((q.x + CUT_SIGMAS * sl) / pitch)
            .floor()
            .min((g.vectors - 1) as f64);
        if v1 < v0 as f64 {
            return;
        }
        let base = r.floor();
        let frac = ((r - base) * FRACTIONS as f64) as usize % FRACTIONS;
        let width = 2 * self.taps + 1;
        let first = base as isize - self.taps as isize;
        // The taps that land inside the vector.
        let (t0, t1) = (
            (-first).max(0) as usize,
            (n as isize - first).clamp(0, width as isize) as usize,
        );
        if t0 >= t1 {
            return;
        }
        let start = (first + t0 as isize) as usize;
        let inv = 1.0 / (2.0 * sl * sl);
        for v in v0..=v1 as usize {
            let dx = q.x - v as f64 * pitch;
            let a = we * self.gauss(dx * dx * inv);
            let table = &self.pulse[frac * width + t0..frac * width + t1];
            let line = &mut self.acc[v * n + start..v * n + start + (t1 - t0)];
            for (l, p) in line.iter_mut().zip(table) {
                *l += a * p;
            }
        }
    }

    /// TGC, noise, quantisation.
    fn finish(&mut self, frame_seed: u64, out: &mut RfFrame) {
        let n = self.geometry.samples as usize;
        let full = ((1i32 << (self.geometry.sample_bits - 1)) - 1) as f32;
        let mut rng = rand_pcg::Pcg64::seed_from_u64(frame_seed);
        let samples = out.samples_mut();
        for (line_out, line) in samples.chunks_exact_mut(n).zip(self.acc.chunks_exact(n)) {
            for i in 0..n {
                let mut x = line[i] * self.gain[i];
                if self.add_noise {
                    let z: f32 = StandardNormal.sample(&mut rng);
                    x += z * self.noise[i];
                }
                line_out[i] = x.round().clamp(-full, full) as i16;
            }
        }
    }
}
