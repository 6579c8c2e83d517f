//! The envelope detector. See the module documentation of `signal`.

use freehand_clock::HostTime;
use freehand_digitiser::{Geometry, RfFrame};
use realfft::num_complex::Complex32;
use realfft::{RealFftPlanner, RealToComplex};
use rustfft::{Fft, FftPlanner};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// How the envelope is made (config section `[envelope]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvelopeConfig {
    /// Passband edges, MHz (flat between them).
    pub band_mhz: [f64; 2],
    /// Width of the raised-cosine roll-off outside each edge, MHz; zero response beyond it.
    pub transition_mhz: f64,
    /// Keep one envelope sample in this many RF samples.
    pub decimation: usize,
    /// Log-compress to `dynamic_range_db` below full scale, mapped to 0..1.
    pub log_compression: bool,
    pub dynamic_range_db: f64,
}

impl Default for EnvelopeConfig {
    fn default() -> Self {
        EnvelopeConfig {
            band_mhz: [5.0, 10.0],
            transition_mhz: 1.0,
            decimation: 8,
            log_compression: false,
            dynamic_range_db: 60.0,
        }
    }
}

/// Why a detector cannot be made for a geometry and configuration.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum EnvelopeError {
    #[error("band {lo}–{hi} MHz does not fit below the Nyquist frequency {nyquist} MHz")]
    Band { lo: f64, hi: f64, nyquist: f64 },
    #[error("decimation {decimation} leaves {rate:.2} MHz, less than the band's {needed:.2} MHz (band plus transitions)")]
    Decimation {
        decimation: usize,
        rate: f64,
        needed: f64,
    },
    #[error("dynamic range {0} dB is not positive")]
    DynamicRange(f64),
}

/// The sampling of an envelope frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvelopeGeometry {
    pub vectors: u32,
    /// Samples per vector.
    pub samples: u32,
    pub vector_pitch_mm: f64,
    /// Axial distance between envelope samples (RF spacing × decimation).
    pub axial_spacing_mm: f64,
    pub decimation: u32,
    /// True when values are log-compressed to 0..1.
    pub log_compressed: bool,
    /// The envelope of a full-scale RF sample (2^(bits − 1)): 0 dB of the log compression.
    pub full_scale: f32,
}

/// An envelope frame: `vectors × samples` values, vector after vector, with the RF frame's
/// identity and times.
#[derive(Clone, Debug, PartialEq)]
pub struct EnvelopeFrame {
    pub geometry: EnvelopeGeometry,
    pub ring_index: u64,
    pub frame_number: u64,
    pub digitiser_ticks: u64,
    pub committed: HostTime,
    pub data: Vec<f32>,
    /// Electronic-noise intensity in the band, per envelope sample (same layout as `data`, in
    /// linear intensity even when `data` is log-compressed): estimated from the RF above the
    /// band, where there is no echo and white noise has the same density. NaN where the
    /// sampling rate leaves no room above the band.
    pub noise: Vec<f32>,
}

/// A magnitude log-compressed to `range_db` below `full_scale`, mapped to 0..1.
pub fn log_level(magnitude: f32, full_scale: f32, range_db: f32) -> f32 {
    let db = 20.0 * (magnitude / full_scale).max(1e-12).log10();
    ((db + range_db) / range_db).clamp(0.0, 1.0)
}

impl EnvelopeGeometry {
    /// `ImageToProbe`: the B-mode image's pixel (column = vector, row = sample) to B-scan
    /// millimetres (the frame the poses place).
    pub fn image_to_probe(&self) -> nalgebra::Matrix4<f64> {
        let mut m = nalgebra::Matrix4::identity();
        m[(0, 0)] = self.vector_pitch_mm;
        m[(1, 1)] = self.axial_spacing_mm;
        m
    }
}

impl EnvelopeFrame {
    /// The frame as an 8-bit B-mode image, row after row (a row is one depth across the
    /// vectors): log-compressed to `dynamic_range_db` below full scale (values already
    /// log-compressed are only scaled), rounded to 0–255. `out` holds vectors × samples pixels.
    pub fn bmode_rows(&self, dynamic_range_db: f32, out: &mut [u8]) {
        let g = &self.geometry;
        let (vectors, samples) = (g.vectors as usize, g.samples as usize);
        let level = |v: f32| -> f32 {
            if g.log_compressed {
                v
            } else {
                log_level(v, g.full_scale, dynamic_range_db)
            }
        };
        for (s, row) in out.chunks_exact_mut(vectors).take(samples).enumerate() {
            for (v, px) in row.iter_mut().enumerate() {
                *px = (level(self.data[v * samples + s]) * 255.0)
                    .round()
                    .clamp(0.0, 255.0) as u8;
            }
        }
    }
}

impl EnvelopeFrame {
    pub fn vector(&self, v: usize) -> &[f32] {
        let n = self.geometry.samples as usize;
        &self.data[v * n..(v + 1) * n]
    }
}

/// Bandpass + analytic signal + decimation + magnitude, per vector. See the module documentation.
pub struct EnvelopeDetector {
    rf: Geometry,
    out: EnvelopeGeometry,
    forward: Arc<dyn RealToComplex<f32>>,
    inverse: Arc<dyn Fft<f32>>,
    /// First band bin, its weights (bandpass × analytic 2 × FFT normalisation), and where bin
    /// `first` lands in the baseband buffer.
    first: usize,
    weights: Vec<f32>,
    base_offset: usize,
    log: Option<(f32, f32)>,
    time: Vec<f32>,
    spectrum: Vec<Complex32>,
    base: Vec<Complex32>,
    forward_scratch: Vec<Complex32>,
    inverse_scratch: Vec<Complex32>,
    /// The noise estimate: first bin and bin count of the noise band above the echo band,
    /// the factor from its power to the in-band noise intensity, and its baseband buffer.
    noise_first: usize,
    noise_bins: usize,
    noise_scale: f32,
    noise_base: Vec<Complex32>,
}

/// The noise band starts this far above the echo band's last weighted bin (the pulse spectrum is
/// below −60 dB there) and ends short of the Nyquist frequency (anti-aliasing roll-off).
const NOISE_GUARD_HZ: f64 = 3e6;
const NOISE_TOP_FRACTION: f64 = 0.95;

impl EnvelopeDetector {
    pub fn new(rf: Geometry, config: &EnvelopeConfig) -> Result<EnvelopeDetector, EnvelopeError> {
        let fs = rf.sample_rate_hz;
        let nyquist = fs / 2.0;
        let [lo, hi] = config.band_mhz.map(|f| f * 1e6);
        let t = config.transition_mhz.max(0.0) * 1e6;
        if !(lo > 0.0 && hi > lo && hi + t < nyquist && lo - t >= 0.0) {
            return Err(EnvelopeError::Band {
                lo: lo / 1e6,
                hi: hi / 1e6,
                nyquist: nyquist / 1e6,
            });
        }
        let range_ok = config.dynamic_range_db.is_finite() && config.dynamic_range_db > 0.0;
        if config.log_compression && !range_ok {
            return Err(EnvelopeError::DynamicRange(config.dynamic_range_db));
        }
        let d = config.decimation.max(1);
        // FFT length: the vector zero-padded to a power of two (fast transforms, and room so the
        // circular response does not wrap the end onto the start).
        let n_fft = (rf.samples as usize).next_power_of_two().max(16);
        let m = n_fft.div_ceil(d);
        let df = fs / n_fft as f64;
        let first = ((lo - t) / df).floor().max(1.0) as usize;
        let last = (((hi + t) / df).ceil() as usize).min(n_fft / 2);
        let bins = last - first + 1;
        if bins > m || n_fft % d != 0 {
            return Err(EnvelopeError::Decimation {
                decimation: d,
                rate: fs / d as f64 / 1e6,
                needed: (hi - lo + 2.0 * t) / 1e6,
            });
        }
        let weights: Vec<f32> = (first..=last)
            .map(|k| {
                let f = k as f64 * df;
                // Flat in the band; raised cosine from 1 at an edge to 0 a transition beyond it.
                let roll_off =
                    |beyond: f64| 0.5 * (1.0 + (std::f64::consts::PI * beyond / t).cos());
                let h = if (lo..=hi).contains(&f) {
                    1.0
                } else if t > 0.0 && f < lo && f > lo - t {
                    roll_off(lo - f)
                } else if t > 0.0 && f > hi && f < hi + t {
                    roll_off(f - hi)
                } else {
                    0.0
                };
                // Twice the positive frequencies make the analytic signal; the inverse FFT is
                // unnormalised.
                (2.0 * h / n_fft as f64) as f32
            })
            .collect();
        // Noise band: above the echo band, at most as wide as the baseband buffer. White noise has
        // the same density there; its power times Σ w² (band) / Σ w² (noise band) is the noise
        // the envelope sees.
        let w0 = 2.0 / n_fft as f64;
        let noise_first = last + (NOISE_GUARD_HZ / df).ceil() as usize;
        let noise_last = ((NOISE_TOP_FRACTION * nyquist / df) as usize).min(n_fft / 2);
        let noise_bins = noise_last.saturating_sub(noise_first).min(m);
        let band_power: f64 = weights.iter().map(|&w: &f32| (w as f64).powi(2)).sum();
        let noise_scale = if noise_bins >= 16 {
            (band_power / (noise_bins as f64 * w0 * w0)) as f32
        } else {
            f32::NAN
        };
        // Centre the band on DC in the baseband buffer (the shift only changes the phase).
        let centre = (first + last) / 2;
        let base_offset = (m + (first % m) - (centre % m)) % m;
        let full_scale = (1u32 << (rf.sample_bits.max(1) - 1)) as f32;
        let log = config
            .log_compression
            .then_some((full_scale, config.dynamic_range_db as f32));
        let mut real_planner = RealFftPlanner::<f32>::new();
        let forward = real_planner.plan_fft_forward(n_fft);
        let inverse = FftPlanner::<f32>::new().plan_fft_inverse(m);
        let out = EnvelopeGeometry {
            vectors: rf.vectors,
            samples: (rf.samples as usize).div_ceil(d) as u32,
            vector_pitch_mm: rf.vector_pitch_mm,
            axial_spacing_mm: rf.axial_spacing_mm * d as f64,
            decimation: d as u32,
            log_compressed: config.log_compression,
            full_scale,
        };
        Ok(EnvelopeDetector {
            spectrum: forward.make_output_vec(),
            forward_scratch: forward.make_scratch_vec(),
            inverse_scratch: vec![Complex32::default(); inverse.get_inplace_scratch_len()],
            time: forward.make_input_vec(),
            base: vec![Complex32::default(); m],
            noise_first,
            noise_bins,
            noise_scale,
            noise_base: vec![Complex32::default(); m],
            rf,
            out,
            forward,
            inverse,
            first,
            weights,
            base_offset,
            log,
        })
    }

    pub fn rf_geometry(&self) -> &Geometry {
        &self.rf
    }

    pub fn output_geometry(&self) -> EnvelopeGeometry {
        self.out
    }

    /// A zeroed output frame of the right size (allocate once, reuse).
    pub fn new_frame(&self) -> EnvelopeFrame {
        EnvelopeFrame {
            geometry: self.out,
            ring_index: 0,
            frame_number: 0,
            digitiser_ticks: 0,
            committed: HostTime::from_nanos(0),
            data: vec![0.0; self.out.vectors as usize * self.out.samples as usize],
            noise: vec![0.0; self.out.vectors as usize * self.out.samples as usize],
        }
    }

    /// The envelope of every vector of `rf` into `out`. Allocates nothing.
    pub fn process(&mut self, rf: &RfFrame, out: &mut EnvelopeFrame) {
        assert_eq!(
            rf.geometry(),
            &self.rf,
            "RF frame geometry differs from the detector's"
        );
        out.ring_index = rf.ring_index;
        out.frame_number = rf.frame_number;
        out.digitiser_ticks = rf.digitiser_ticks;
        out.committed = rf.committed;
        let n_out = self.out.samples as usize;
        for v in 0..self.rf.vectors as usize {
            let samples = rf.vector(v);
            self.vector_envelope(samples, &mut out.data[v * n_out..(v + 1) * n_out]);
            self.vector_noise(&mut out.noise[v * n_out..(v + 1) * n_out]);
        }
    }

    /// The in-band noise intensity of the vector last transformed (see [`EnvelopeFrame::noise`]).
    fn vector_noise(&mut self, out: &mut [f32]) {
        if self.noise_scale.is_nan() {
            out.fill(f32::NAN);
            return;
        }
        // 2 / n_fft, as the band weights (the real FFT has n_fft / 2 + 1 bins).
        let w0 = 1.0 / (self.spectrum.len() - 1) as f32;
        let band = &self.spectrum[self.noise_first..self.noise_first + self.noise_bins];
        self.noise_base.fill(Complex32::default());
        for (b, x) in self.noise_base.iter_mut().zip(band) {
            *b = x * w0;
        }
        self.inverse
            .process_with_scratch(&mut self.noise_base, &mut self.inverse_scratch);
        let n = out.len().min(self.noise_base.len());
        for (o, z) in out[..n].iter_mut().zip(&self.noise_base) {
            *o = z.norm_sqr() * self.noise_scale;
        }
    }

    /// The envelope of one vector of int16 samples (the detector's samples per vector).
    pub fn vector_envelope(&mut self, samples: &[i16], out: &mut [f32]) {
        let n = samples.len();
        for (t, &s) in self.time.iter_mut().zip(samples) {
            *t = s as f32;
        }
        self.time[n..].fill(0.0);
        self.analytic_baseband();
        self.magnitudes(out);
    }

    /// The envelope of one vector of real samples (tests, tools).
    pub fn vector_envelope_f32(&mut self, samples: &[f32], out: &mut [f32]) {
        let n = samples.len();
        self.time[..n].copy_from_slice(samples);
        self.time[n..].fill(0.0);
        self.analytic_baseband();
        self.magnitudes(out);
    }

    fn analytic_baseband(&mut self) {
        // Lengths are the planner's own: the transforms cannot fail.
        let _ = self.forward.process_with_scratch(
            &mut self.time,
            &mut self.spectrum,
            &mut self.forward_scratch,
        );
        self.base.fill(Complex32::default());
        let m = self.base.len();
        let band = &self.spectrum[self.first..self.first + self.weights.len()];
        let mut j = self.base_offset;
        for (x, &w) in band.iter().zip(&self.weights) {
            self.base[j] = x * w;
            j += 1;
            if j == m {
                j = 0;
            }
        }
        self.inverse
            .process_with_scratch(&mut self.base, &mut self.inverse_scratch);
    }

    fn magnitudes(&self, out: &mut [f32]) {
        let n = out.len().min(self.base.len());
        match self.log {
            None => {
                for (o, z) in out[..n].iter_mut().zip(&self.base) {
                    *o = z.norm();
                }
            }
            Some((full_scale, range_db)) => {
                for (o, z) in out[..n].iter_mut().zip(&self.base) {
                    *o = log_level(z.norm(), full_scale, range_db);
                }
            }
        }
    }
}
