//! The imaging model: the linear array's pulse and beam, time-gain compensation, electronic
//! noise and quantisation — how a set of point scatterers becomes an RF frame.
//!
//! Model (docs/simulator.md). The probe is described by its physical parameters (pitch, element
//! height, elevation lens, active elements, transmit focus, receive F-number, centre frequency,
//! bandwidth); the beam is computed from them, once per probe ([`ProbeModel::beam`]). A
//! scatterer of amplitude a at B-scan coordinates (x, y, z) adds to vector v (lateral position
//! x_v) the two-way response
//!
//!   a · h_lat(x − x_v; y) · h_el(z; y) · env(r − y) · e^{i 4π (r − y) / λ}
//!
//! at depth r, where h_el and h_lat are *complex*: the elevational response is the square of the
//! one-way field of the element height behind its lens (a Rayleigh–Sommerfeld integral with exact
//! distances), the lateral one the transmit field of the active aperture focused at the transmit
//! focus times the receive field focused at the depth (dynamic receive, aperture at a fixed
//! F-number). Their phases carry the curved wavefront off focus, so two frames d apart in
//! elevation decorrelate with the overlap of the complex response,
//! ρ(d) = ∫ h_el(z) h_el*(z − d) dz / ∫ |h_el|² dz, and the envelope intensity with |ρ|² — not
//! with the amplitude profile alone. The beam is computed at the band's effective frequency
//! (1/f² averaged over the pulse-echo power spectrum: beam widths scale with 1/f), which matches
//! the broadband decorrelation within 0.03 (bench/beam/reference.py).
//!
//! TGC makes the expected speckle RMS the same at every depth; noise is then added at the
//! configured SNR profile (falling with depth), and samples are rounded to the converter's bits.

use freehand_digitiser::Geometry;
use realfft::num_complex::Complex32;
use serde::{Deserialize, Serialize};
use std::sync::{Arc, Mutex};

/// The probe and the imaging chain, by their physical parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProbeModel {
    pub vectors: u32,
    pub samples: u32,
    pub sample_bits: u32,
    pub sample_rate_mhz: f64,
    /// Element pitch = distance between vectors.
    pub vector_pitch_mm: f64,
    pub kerf_mm: f64,
    pub centre_frequency_mhz: f64,
    /// Pulse-echo −6 dB fractional bandwidth.
    pub bandwidth_percent: f64,
    /// Element height (the elevational aperture) and the elevation lens's focal depth.
    pub element_height_mm: f64,
    pub elevation_focus_mm: f64,
    /// Elements of the active aperture, and the depth the transmit is focused at.
    pub active_elements: u32,
    pub transmit_focus_mm: f64,
    /// Receive: focused at every depth, with an aperture of depth / F-number (at most the
    /// active elements).
    pub receive_f_number: f64,
    /// Expected speckle RMS after TGC, in converter counts.
    pub speckle_rms_counts: f64,
    /// Electronic noise: SNR after TGC at 1 cm and 4 cm depth, linear in dB between and beyond.
    pub snr_db_at_10mm: f64,
    pub snr_db_at_40mm: f64,
}

impl Default for ProbeModel {
    fn default() -> Self {
        ProbeModel {
            vectors: 127,
            samples: 3818,
            sample_bits: 14,
            sample_rate_mhz: 66.67,
            vector_pitch_mm: 0.3,
            kerf_mm: 0.05,
            centre_frequency_mhz: 7.5,
            bandwidth_percent: 65.0,
            element_height_mm: 4.0,
            elevation_focus_mm: 20.0,
            active_elements: 27,
            transmit_focus_mm: 20.0,
            receive_f_number: 2.0,
            speckle_rms_counts: 1200.0,
            snr_db_at_10mm: 30.0,
            snr_db_at_40mm: 10.0,
        }
    }
}

/// The −6 dB half width of a Gaussian = this × σ.
const HALF_WIDTH_PER_SIGMA: f64 = 1.177_410_023; // √(2 ln 2)

impl ProbeModel {
    pub fn geometry(&self) -> Geometry {
        Geometry::new(
            self.vectors,
            self.samples,
            self.sample_bits,
            self.sample_rate_mhz * 1e6,
            self.vector_pitch_mm,
        )
    }

    /// Wavelength at the centre frequency, mm.
    pub fn wavelength_mm(&self) -> f64 {
        freehand_digitiser::layout::SPEED_OF_SOUND / (self.centre_frequency_mhz * 1e6) * 1e3
    }

    /// σ of the pulse-echo amplitude spectrum, as a fraction of the centre frequency.
    fn spectrum_sigma(&self) -> f64 {
        self.bandwidth_percent / 200.0 / HALF_WIDTH_PER_SIGMA
    }

    /// The axial envelope's σ in depth: the Gaussian pulse of the configured bandwidth
    /// (λ / 4πσ_f, with σ_f the spectrum's σ as a fraction of the centre frequency).
    pub fn axial_sigma_mm(&self) -> f64 {
        self.wavelength_mm() / (4.0 * std::f64::consts::PI * self.spectrum_sigma())
    }

    /// The frequency the beam is computed at, as a fraction of the centre frequency:
    /// 1/f² averaged over the pulse-echo power spectrum.
    pub fn beam_frequency_ratio(&self) -> f64 {
        let s = self.spectrum_sigma();
        let (mut w_sum, mut inv_f2) = (0.0, 0.0);
        for i in 0..=400 {
            let f = 0.2 + 1.6 * i as f64 / 400.0;
            let w = (-(f - 1.0) * (f - 1.0) / (s * s)).exp();
            w_sum += w;
            inv_f2 += w / (f * f);
        }
        (w_sum / inv_f2).sqrt()
    }

    /// SNR after TGC at a depth, dB.
    pub fn snr_db(&self, depth_mm: f64) -> f64 {
        let slope = (self.snr_db_at_40mm - self.snr_db_at_10mm) / 30.0;
        self.snr_db_at_10mm + slope * (depth_mm - 10.0)
    }

    /// The probe's beam, computed once per probe and shared.
    pub fn beam(&self) -> Arc<Beam> {
        static CACHE: Mutex<Vec<(ProbeModel, Arc<Beam>)>> = Mutex::new(Vec::new());
        let key = ProbeModel {
            // The beam does not depend on these.
            vectors: 0,
            samples: 0,
            sample_bits: 0,
            sample_rate_mhz: 0.0,
            speckle_rms_counts: 0.0,
            snr_db_at_10mm: 0.0,
            snr_db_at_40mm: 0.0,
            ..self.clone()
        };
        let mut cache = CACHE.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, b)) = cache.iter().find(|(p, _)| *p == key) {
            return b.clone();
        }
        let depth_mm = self.geometry().samples as f64 * self.geometry().axial_spacing_mm + 2.0;
        let beam = Arc::new(Beam::compute(self, depth_mm.max(45.0)));
        cache.push((key, beam.clone()));
        beam
    }

    /// Checks the physical parameters; the reason names the key.
    pub fn check(&self) -> Result<(), String> {
        let positive = [
            ("vector_pitch_mm", self.vector_pitch_mm),
            ("centre_frequency_mhz", self.centre_frequency_mhz),
            ("bandwidth_percent", self.bandwidth_percent),
            ("element_height_mm", self.element_height_mm),
            ("elevation_focus_mm", self.elevation_focus_mm),
            ("transmit_focus_mm", self.transmit_focus_mm),
            ("receive_f_number", self.receive_f_number),
        ];
        for (key, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{key}: {v} must be positive"));
            }
        }
        if !(0.0..self.vector_pitch_mm).contains(&self.kerf_mm) {
            return Err(format!(
                "kerf_mm: {} must be at least 0 and below the pitch",
                self.kerf_mm
            ));
        }
        if self.bandwidth_percent >= 200.0 {
            return Err("bandwidth_percent: must be below 200".into());
        }
        if self.active_elements == 0 {
            return Err("active_elements: at least one".into());
        }
        self.geometry().check().map_err(str::to_string)
    }
}

/// Depth rows of the beam tables, and the step of their lateral and elevational samples.
const DEPTH_STEP_MM: f64 = 0.5;
const OFFSET_STEP_MM: f64 = 0.005;
/// The elevational integral is evaluated every this many table samples and interpolated
/// between (its phase changes by less than 0.06 rad over 0.01 mm).
const ELEVATION_EVERY: usize = 2;
/// The tables reach this far off-axis; each is then cut where it holds this fraction of its
/// energy (the elevational one more, for the decorrelation's tails).
const ELEVATION_MAX_MM: f64 = 5.0;
const LATERAL_MAX_MM: f64 = 4.0;
const ELEVATION_ENERGY: f64 = 0.995;
const LATERAL_ENERGY: f64 = 0.98;

/// One depth of the beam: the two-way responses over |offset| from 0 to their cut.
#[derive(Clone, Debug)]
struct BeamRow {
    elevation: Vec<Complex32>,
    lateral: Vec<Complex32>,
    /// Two-way FWHMs: the elevational one of the broadband profile, the lateral one of the table.
    elevation_fwhm_mm: f64,
    lateral_fwhm_mm: f64,
    /// ∫ |h|² over the whole (two-sided) offset axis, mm.
    elevation_energy: f64,
    lateral_energy: f64,
}

/// The probe's two-way lateral and elevational responses, tabulated per depth. See the module
/// documentation.
#[derive(Clone, Debug)]
pub struct Beam {
    rows: Vec<BeamRow>,
}

fn sinc(x: f64) -> f64 {
    if x.abs() < 1e-9 {
        1.0
    } else {
        x.sin() / x
    }
}

/// Complex number of an f64 phase and amplitude.
fn polar(amplitude: f64, phase: f64) -> (f64, f64) {
    let (s, c) = phase.sin_cos();
    (amplitude * c, amplitude * s)
}

impl Beam {
    fn compute(p: &ProbeModel, max_depth_mm: f64) -> Beam {
        let k0 = 2.0 * std::f64::consts::PI / p.wavelength_mm();
        let rows_n = (max_depth_mm / DEPTH_STEP_MM).ceil() as usize + 1;
        let mut rows = Vec::with_capacity(rows_n);
        for r in 0..rows_n {
            // The first row stands for the depths nearer than half a step.
            let y = (r as f64 * DEPTH_STEP_MM).max(DEPTH_STEP_MM / 2.0);
            rows.push(BeamRow::compute(p, k0, y));
        }
        Beam { rows }
    }

    fn row(&self, depth_mm: f64) -> &BeamRow {
        let i = (depth_mm.max(0.0) / DEPTH_STEP_MM + 0.5) as usize;
        &self.rows[i.min(self.rows.len() - 1)]
    }

    /// The row index for a depth (for the renderer's per-sample lookups).
    pub fn row_index(&self, depth_mm: f64) -> usize {
        ((depth_mm.max(0.0) / DEPTH_STEP_MM + 0.5) as usize).min(self.rows.len() - 1)
    }

    /// The two-way elevational response at `z` mm off the plane, at a row.
    #[inline]
    pub fn elevation_at(&self, row: usize, z_mm: f64) -> Option<Complex32> {
        let i = (z_mm.abs() * (1.0 / OFFSET_STEP_MM) + 0.5) as usize;
        self.rows[row].elevation.get(i).copied()
    }

    /// The two-way lateral response at `x` mm from the beam's axis, at a row.
    #[inline]
    pub fn lateral_at(&self, row: usize, x_mm: f64) -> Option<Complex32> {
        let i = (x_mm.abs() * (1.0 / OFFSET_STEP_MM) + 0.5) as usize;
        self.rows[row].lateral.get(i).copied()
    }

    /// How far off the plane the elevational response reaches at a row, mm.
    pub fn elevation_cut_mm(&self, row: usize) -> f64 {
        self.rows[row].elevation.len() as f64 * OFFSET_STEP_MM
    }

    /// How far off the axis the lateral response reaches at a row, mm.
    pub fn lateral_cut_mm(&self, row: usize) -> f64 {
        self.rows[row].lateral.len() as f64 * OFFSET_STEP_MM
    }

    /// The largest elevational reach between two depths, mm.
    pub fn elevation_cut_between(&self, y0_mm: f64, y1_mm: f64) -> f64 {
        let (a, b) = (self.row_index(y0_mm), self.row_index(y1_mm));
        (a.min(b)..=a.max(b))
            .map(|r| self.elevation_cut_mm(r))
            .fold(0.0, f64::max)
    }

    /// Two-way FWHM of the broadband elevational profile at a depth, mm.
    pub fn elevational_fwhm_mm(&self, depth_mm: f64) -> f64 {
        self.row(depth_mm).elevation_fwhm_mm
    }

    /// Two-way FWHM of the lateral amplitude profile at a depth, mm.
    pub fn lateral_fwhm_mm(&self, depth_mm: f64) -> f64 {
        self.row(depth_mm).lateral_fwhm_mm
    }

    /// The envelope-intensity correlation of fully developed speckle between two frames `d` mm
    /// apart in elevation, at a depth: |∫ h(z) h*(z − d) dz|² / (∫ |h|² dz)².
    pub fn intensity_correlation(&self, d_mm: f64, depth_mm: f64) -> f64 {
        let row = self.row(depth_mm);
        let half = row.elevation.len() as isize;
        let at = |i: isize| -> (f64, f64) {
            match row.elevation.get(i.unsigned_abs()) {
                Some(c) => (c.re as f64, c.im as f64),
                None => (0.0, 0.0),
            }
        };
        let shift = (d_mm / OFFSET_STEP_MM).round() as isize;
        let (mut re, mut im, mut energy) = (0.0, 0.0, 0.0);
        for i in -half - shift.abs()..=half + shift.abs() {
            let (a, b) = at(i);
            let (c, d) = at(i - shift);
            // (a + ib)(c − id)
            re += a * c + b * d;
            im += b * c - a * d;
            energy += a * a + b * b;
        }
        (re * re + im * im) / (energy * energy)
    }

    /// Expected speckle power before TGC at a depth for scatterers of density ρ (per mm³) with
    /// unit mean-square amplitude: ρ · ∫|h_lat|² dx · ∫|h_el|² dz · ∫ env² dr · ½ (the carrier).
    pub fn speckle_power(&self, depth_mm: f64, density_per_mm3: f64, axial_sigma_mm: f64) -> f64 {
        let row = self.row(depth_mm);
        let axial = axial_sigma_mm * std::f64::consts::PI.sqrt();
        density_per_mm3 * row.lateral_energy * row.elevation_energy * axial * 0.5
    }
}

/// FWHM of a one-sided profile of a symmetric response sampled every `step` mm: twice the
/// outermost half-maximum crossing (near the probe the peak need not be on the axis).
fn fwhm_of(profile: &[f64], step: f64) -> f64 {
    let peak = profile.iter().copied().fold(0.0, f64::max);
    let Some(i) = profile.iter().rposition(|&v| v >= 0.5 * peak) else {
        return 0.0;
    };
    let a = profile[i] / peak;
    let b = profile.get(i + 1).map_or(0.0, |v| v / peak);
    2.0 * (i as f64 + (a - 0.5) / (a - b)) * step
}

/// Cuts a one-sided table where it holds `fraction` of its energy: the far side lobes cost a
/// scatterer's deposit as much as the main lobe and carry almost nothing.
fn cut(mut table: Vec<Complex32>, fraction: f64) -> Vec<Complex32> {
    let total = energy(&table);
    let mut acc = 0.0;
    let mut keep = table.len();
    for (i, c) in table.iter().enumerate() {
        acc += c.norm_sqr() as f64 * if i == 0 { 1.0 } else { 2.0 } * OFFSET_STEP_MM;
        if acc >= fraction * total {
            keep = i + 1;
            break;
        }
    }
    table.truncate(keep);
    table
}

/// ∫ |h|² over the two-sided axis of a one-sided table.
fn energy(table: &[Complex32]) -> f64 {
    let s: f64 = table.iter().map(|c| c.norm_sqr() as f64).sum();
    (2.0 * s - table[0].norm_sqr() as f64) * OFFSET_STEP_MM
}

/// The one-way field across elevation at depth `y`: the element height behind its lens, a
/// Rayleigh–Sommerfeld integral with exact distances (phase relative to the on-axis path), at
/// every `ELEVATION_EVERY`-th table offset.
fn elevation_field(p: &ProbeModel, k: f64, y: f64, n_z: usize) -> Vec<(f64, f64)> {
    let n_zeta = 201;
    let h = p.element_height_mm;
    let f_el = p.elevation_focus_mm;
    let d_zeta = h / (n_zeta - 1) as f64;
    (0..n_z)
        .step_by(ELEVATION_EVERY)
        .map(|i| {
            let z = i as f64 * OFFSET_STEP_MM;
            let (mut re, mut im) = (0.0, 0.0);
            for j in 0..n_zeta {
                let zeta = -h / 2.0 + j as f64 * d_zeta;
                let r = (y * y + (z - zeta) * (z - zeta)).sqrt();
                let phase = k * (r - zeta * zeta / (2.0 * f_el) - y);
                let (a, b) = polar((y / r) / r * d_zeta, phase);
                re += a;
                im += b;
            }
            (re, im)
        })
        .collect()
}

impl BeamRow {
    fn compute(p: &ProbeModel, k0: f64, y: f64) -> BeamRow {
        // Elevation: the one-way field squared (the same lens on transmit and receive), at the
        // band's effective frequency: its decorrelation is the broadband pulse's within 0.03.
        // The FWHM is the broadband profile's ((RMS one-way)² over a 3-point Gauss–Hermite of
        // the pulse-echo power spectrum), as a field simulator reports it: near the probe the
        // narrowband profile's lobes differ from the band's smoothed ones.
        let n_z = (ELEVATION_MAX_MM / OFFSET_STEP_MM) as usize + 1;
        let two_way = |k: f64| -> Vec<(f64, f64)> {
            elevation_field(p, k, y, n_z)
                .into_iter()
                .map(|(a, b)| (a * a - b * b, 2.0 * a * b))
                .collect()
        };
        let coarse = two_way(k0 * p.beam_frequency_ratio());
        let s = p.spectrum_sigma() / std::f64::consts::SQRT_2 * 3f64.sqrt();
        let bands = [(1.0 - s, 1.0 / 6.0), (1.0, 2.0 / 3.0), (1.0 + s, 1.0 / 6.0)];
        let mut one_way_power = vec![0.0; coarse.len()];
        for (f, w) in bands {
            for (acc, (a, b)) in one_way_power.iter_mut().zip(two_way(k0 * f)) {
                *acc += w * (a * a + b * b).sqrt();
            }
        }
        let elevation_fwhm_mm = fwhm_of(&one_way_power, OFFSET_STEP_MM * ELEVATION_EVERY as f64);
        let elevation: Vec<Complex32> = (0..n_z)
            .map(|i| {
                let (j, t) = (
                    i / ELEVATION_EVERY,
                    (i % ELEVATION_EVERY) as f64 / ELEVATION_EVERY as f64,
                );
                let (a0, b0) = coarse[j];
                let (a1, b1) = coarse.get(j + 1).copied().unwrap_or((a0, b0));
                Complex32::new((a0 + t * (a1 - a0)) as f32, (b0 + t * (b1 - b0)) as f32)
            })
            .collect();
        // Lateral: transmit focused at the transmit focus with the whole active aperture;
        // receive focused at this depth with the aperture the F-number allows; at the band's
        // effective frequency.
        let k = k0 * p.beam_frequency_ratio();
        let pitch = p.vector_pitch_mm;
        let width = pitch - p.kerf_mm;
        let n = p.active_elements as usize;
        let centre = (n as f64 - 1.0) / 2.0;
        let positions: Vec<f64> = (0..n).map(|e| (e as f64 - centre) * pitch).collect();
        let rx_half = (y / p.receive_f_number / 2.0).min(centre * pitch);
        let field = |x: f64, focus: f64, half_aperture: f64| -> (f64, f64) {
            let (mut re, mut im) = (0.0, 0.0);
            for &xe in positions
                .iter()
                .filter(|&&xe| xe.abs() <= half_aperture + 1e-9)
            {
                let dx = x - xe;
                let r = (y * y + dx * dx).sqrt();
                let delay = (focus * focus + xe * xe).sqrt() - focus;
                let directivity = sinc(k * width / 2.0 * dx / r) * (y / r);
                let (a, b) = polar(directivity / r.sqrt(), k * (r - delay - y));
                re += a;
                im += b;
            }
            (re, im)
        };
        let n_x = (LATERAL_MAX_MM / OFFSET_STEP_MM) as usize + 1;
        let lateral: Vec<Complex32> = (0..n_x)
            .map(|i| {
                let x = i as f64 * OFFSET_STEP_MM;
                let (a, b) = field(x, p.transmit_focus_mm, centre * pitch);
                let (c, d) = field(x, y, rx_half);
                Complex32::new((a * c - b * d) as f32, (a * d + b * c) as f32)
            })
            .collect();
        let lateral_fwhm_mm = fwhm_of(
            &lateral.iter().map(|c| c.norm() as f64).collect::<Vec<_>>(),
            OFFSET_STEP_MM,
        );
        let (elevation, lateral) = (
            cut(elevation, ELEVATION_ENERGY),
            cut(lateral, LATERAL_ENERGY),
        );
        BeamRow {
            elevation_fwhm_mm,
            lateral_fwhm_mm,
            elevation_energy: energy(&elevation),
            lateral_energy: energy(&lateral),
            elevation,
            lateral,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pulse_and_the_beam_follow_from_the_probe() {
        let p = ProbeModel::default();
        assert!((p.wavelength_mm() - 0.2053).abs() < 1e-3);
        // 65 % bandwidth: σ ≈ 0.06 mm in depth.
        assert!(
            (p.axial_sigma_mm() - 0.059).abs() < 0.002,
            "{}",
            p.axial_sigma_mm()
        );
        let f = p.beam_frequency_ratio();
        assert!((0.9..0.97).contains(&f), "{f}");
        assert!((p.snr_db(10.0) - 30.0).abs() < 1e-9 && (p.snr_db(40.0) - 10.0).abs() < 1e-9);
        let b = p.beam();
        assert!((b.intensity_correlation(0.0, 20.0) - 1.0).abs() < 1e-6);
        // A weak lens (Fresnel number ≈ 1): the elevational waist is nearer than the lens's
        // focus, and the beam widens on both sides.
        let waist = (20..=100)
            .map(|i| i as f64 * 0.25)
            .min_by(|a, c| {
                b.elevational_fwhm_mm(*a)
                    .total_cmp(&b.elevational_fwhm_mm(*c))
            })
            .unwrap();
        assert!((10.0..18.0).contains(&waist), "waist at {waist} mm");
        assert!(b.elevational_fwhm_mm(5.0) > 1.5 * b.elevational_fwhm_mm(waist));
        assert!(b.elevational_fwhm_mm(40.0) > 1.5 * b.elevational_fwhm_mm(waist));
        // Correlation falls with distance.
        let c: Vec<f64> = (0..6)
            .map(|i| b.intensity_correlation(0.1 * i as f64, 20.0))
            .collect();
        assert!(c.windows(2).all(|w| w[1] < w[0]), "{c:?}");
    }
}
