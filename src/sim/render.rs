//! Rendering RF frames: the phantom's scatterers near a frame's plane, through the imaging model
//! of `beam`, into an [`RfFrame`] — at any 6-DOF pose, frame by frame, with bounded memory (only
//! the 2 mm cubes near the current frame are kept).
//!
//! The pulse is separable into its carrier and its envelope: a scatterer at depth y adds
//! Re{e^{ikr} · a h e^{−iky} · env(r − y)}, h the complex two-way beam response at its lateral
//! and elevational offsets (`beam`). So each scatterer deposits one complex amplitude
//! a·h·e^{−iky} (exact phase) at its sub-sample depth (linear weights onto two samples) in a
//! per-vector baseband line; once per frame each line is convolved with the envelope and
//! remodulated. That is four times fewer operations than splatting the whole pulse per
//! scatterer, for the same echo (the two-sample deposit widens the 5-sample envelope by 0.3%).

use super::beam::{Beam, ProbeModel};
use super::phantom::{PhantomSpec, Scatterer, BLOCK_MM};
use freehand_digitiser::{Geometry, RfFrame};
use nalgebra::{Isometry3, Point3, Vector3};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use realfft::num_complex::Complex32;
use std::collections::HashMap;

/// The axial envelope is cut at this many σ.
const CUT_SIGMAS: f64 = 3.0;
/// e^{−iφ} tabulated over a turn (phase resolution 2π/8192: λ/16000 in depth).
const PHASE_STEPS: usize = 8192;

/// The beam at one depth sample: its row of the beam tables and their cut-offs.
#[derive(Clone, Copy, Debug)]
struct BeamAt {
    row: usize,
    cut_z: f64,
    cut_x: f64,
}

/// floor() by casts (see `splat`): exact for |x| < 2^52.
trait FloorFast {
    fn floor_fast(self) -> f64;
}

impl FloorFast for f64 {
    fn floor_fast(self) -> f64 {
        let t = self as i64 as f64;
        if t > self {
            t - 1.0
        } else {
            t
        }
    }
}

/// Renders frames of one phantom with one probe.
pub struct Renderer {
    probe: ProbeModel,
    geometry: Geometry,
    phantom: PhantomSpec,
    seed: u64,
    taps: usize,
    /// The axial envelope, 2·taps + 1 samples.
    envelope: Vec<f32>,
    /// e^{ikr} per sample, and k (rad/mm).
    carrier: Vec<Complex32>,
    /// k / 2π: turns of the echo phase per mm of depth.
    k_turns: f64,
    per_sample: f64,
    per_vector: f64,
    beam: std::sync::Arc<Beam>,
    beam_at: Vec<BeamAt>,
    phasor: Vec<Complex32>,
    /// Per sample: TGC gain and noise σ (counts).
    gain: Vec<f32>,
    noise: Vec<f32>,
    reach: f64,
    blocks: HashMap<(i64, i64, i64), Vec<Scatterer>>,
    sheet: Vec<Scatterer>,
    /// Per vector: deposited complex amplitudes (baseband).
    acc: Vec<Complex32>,
    /// Scratch: one line with `taps` of zero padding at each end, and its convolution.
    line: Vec<Complex32>,
    conv: Vec<Complex32>,
    pub add_noise: bool,
}

impl Renderer {
    pub fn new(probe: ProbeModel, phantom: PhantomSpec, seed: u64) -> Renderer {
        let geometry = probe.geometry();
        let dy = geometry.axial_spacing_mm;
        let axial_sigma = probe.axial_sigma_mm();
        let taps = (CUT_SIGMAS * axial_sigma / dy).ceil() as usize;
        let k = 4.0 * std::f64::consts::PI / probe.wavelength_mm();
        let envelope = (0..=2 * taps)
            .map(|t| {
                let d = (t as f64 - taps as f64) * dy;
                (-d * d / (2.0 * axial_sigma.powi(2))).exp() as f32
            })
            .collect();
        let beam = probe.beam();
        let carrier = (0..geometry.samples as usize)
            .map(|i| {
                let phase = k * i as f64 * dy;
                Complex32::new(phase.cos() as f32, phase.sin() as f32)
            })
            .collect();
        let n = geometry.samples as usize;
        let depth = |i: usize| i as f64 * dy;
        let reference = phantom.reference_density();
        let gain = (0..n)
            .map(|i| {
                let power = beam.speckle_power(depth(i), reference, axial_sigma);
                (probe.speckle_rms_counts / power.sqrt()) as f32
            })
            .collect();
        let noise = (0..n)
            .map(|i| (probe.speckle_rms_counts * 10f64.powf(-probe.snr_db(depth(i)) / 20.0)) as f32)
            .collect();
        let beam_at: Vec<BeamAt> = (0..n)
            .map(|i| {
                let row = beam.row_index(depth(i));
                BeamAt {
                    row,
                    cut_z: beam.elevation_cut_mm(row),
                    cut_x: beam.lateral_cut_mm(row),
                }
            })
            .collect();
        let reach = beam.elevation_cut_between(0.0, depth(n - 1));
        Renderer {
            acc: vec![Complex32::default(); geometry.len()],
            line: vec![Complex32::default(); geometry.samples as usize + 2 * taps],
            conv: vec![Complex32::default(); geometry.samples as usize],
            probe,
            geometry,
            phantom,
            seed,
            taps,
            envelope,
            carrier,
            k_turns: k / std::f64::consts::TAU,
            per_sample: 1.0 / dy,
            per_vector: 1.0 / geometry.vector_pitch_mm,
            beam,
            beam_at,
            phasor: (0..PHASE_STEPS)
                .map(|j| {
                    let phase = -std::f64::consts::TAU * j as f64 / PHASE_STEPS as f64;
                    Complex32::new(phase.cos() as f32, phase.sin() as f32)
                })
                .collect(),
            gain,
            noise,
            reach,
            blocks: HashMap::new(),
            sheet: Vec::new(),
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
        self.acc.fill(Complex32::default());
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
            let reach = self.beam.elevation_cut_between(q.y - radius, q.y + radius);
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

    /// Adds one scatterer's response.
    fn splat(&mut self, q: Point3<f64>, amplitude: f64) {
        let n = self.geometry.samples as usize;
        let r = q.y * self.per_sample;
        if r < -(self.taps as f64) || r >= (n + self.taps) as f64 {
            return;
        }
        // Casts instead of floor/round/ceil: without SSE4.1 those are library calls, and this is
        // the simulator's innermost loop. `r` is above −taps, so the shifted cast floors it.
        let shifted = r + self.taps as f64;
        let i0 = shifted as isize - self.taps as isize;
        let f = (shifted - shifted as isize as f64) as f32;
        let at = ((r + 0.5).max(0.0) as usize).min(n - 1);
        let at = self.beam_at[at];
        if q.z.abs() >= at.cut_z {
            return;
        }
        let Some(h_el) = self.beam.elevation_at(at.row, q.z) else {
            return;
        };
        let a_lo = (q.x - at.cut_x) * self.per_vector;
        let a_hi = (q.x + at.cut_x) * self.per_vector;
        if a_hi < 0.0 {
            return;
        }
        let v0 = if a_lo <= 0.0 {
            0
        } else {
            a_lo as usize + usize::from((a_lo as usize as f64) < a_lo)
        };
        let v1 = (a_hi as usize).min(self.geometry.vectors as usize - 1);
        if v1 < v0 {
            return;
        }
        // The exact phase of the scatterer's echo, deposited on its two neighbouring samples.
        let turns = self.k_turns * q.y;
        let frac_turns = turns - turns.floor_fast();
        let c = self.phasor[((frac_turns * PHASE_STEPS as f64) as usize).min(PHASE_STEPS - 1)]
            * h_el
            * amplitude as f32;
        let (lo, hi) = (c * (1.0 - f), c * f);
        let pitch = self.geometry.vector_pitch_mm;
        let (lo_ok, hi_ok) = (
            (0..n as isize).contains(&i0),
            (0..n as isize).contains(&(i0 + 1)),
        );
        for v in v0..=v1 {
            let dx = q.x - v as f64 * pitch;
            let Some(a) = self.beam.lateral_at(at.row, dx) else {
                continue;
            };
            let line = &mut self.acc[v * n..(v + 1) * n];
            if lo_ok {
                line[i0 as usize] += lo * a;
            }
            if hi_ok {
                line[(i0 + 1) as usize] += hi * a;
            }
        }
    }

    /// TGC, noise, quantisation.
    fn finish(&mut self, frame_seed: u64, out: &mut RfFrame) {
        let n = self.geometry.samples as usize;
        let full = ((1i32 << (self.geometry.sample_bits - 1)) - 1) as f32;
        let mut rng = rand_pcg::Pcg64::seed_from_u64(frame_seed);
        let samples = out.samples_mut();
        let taps = self.taps;
        for (line_out, deposits) in samples.chunks_exact_mut(n).zip(self.acc.chunks_exact(n)) {
            // The envelope convolution, on a zero-padded copy of the line, tap by tap: each pass
            // is an element-wise multiply-add the compiler vectorises.
            self.line[taps..taps + n].copy_from_slice(deposits);
            self.conv.fill(Complex32::default());
            for (t, &e) in self.envelope.iter().rev().enumerate() {
                for (o, x) in self.conv.iter_mut().zip(&self.line[t..t + n]) {
                    *o += x * e;
                }
            }
            let per_sample = self
                .conv
                .iter()
                .zip(&self.carrier)
                .zip(self.gain.iter().zip(&self.noise));
            for (out, ((z, carrier), (gain, noise))) in line_out.iter_mut().zip(per_sample) {
                let mut x = (z * carrier).re * gain;
                if self.add_noise {
                    let w: f32 = StandardNormal.sample(&mut rng);
                    x += w * noise;
                }
                *out = x.round().clamp(-full, full) as i16;
            }
        }
    }
}
