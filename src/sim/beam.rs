//! The imaging model: the linear array's pulse and beam, time-gain compensation, electronic
//! noise and quantisation — how a set of point scatterers becomes an RF frame.
//!
//! Model (docs/simulator.md). A scatterer of amplitude a at B-scan coordinates (x, y, z) adds to
//! vector v (lateral position x_v) the two-way response
//!
//!   a · exp(−(x − x_v)² / 2σ_lat(y)²) · exp(−z² / 2σ_el(y)²) · exp(−(r − y)² / 2σ_ax²) · cos(4π (r − y) / λ)
//!
//! at depth r (sub-sample accurate). σ_el(y) = σ_el,focus · √(1 + ((y − y_focus) / z_R)²) is the
//! two-way elevational profile: with it the RF correlation of two frames d apart in elevation is
//! exp(−d² / 4σ_el²) and the envelope-intensity correlation exp(−d² / 2σ_el²), the curves the
//! sensorless tracker inverts. The lateral profile widens the same way. TGC makes the expected
//! speckle RMS the same at every depth; noise is then added at the configured SNR profile
//! (falling with depth), and samples are rounded to the converter's bits.

use freehand_digitiser::Geometry;
use serde::{Deserialize, Serialize};

/// FWHM of a Gaussian = this × σ.
pub const FWHM_PER_SIGMA: f64 = 2.354_820_045;

/// The probe and the imaging chain.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProbeModel {
    pub vectors: u32,
    pub samples: u32,
    pub sample_bits: u32,
    pub sample_rate_mhz: f64,
    pub vector_pitch_mm: f64,
    pub centre_frequency_mhz: f64,
    /// Axial pulse envelope σ (in depth).
    pub axial_sigma_mm: f64,
    /// Two-way lateral FWHM at the focus.
    pub lateral_fwhm_mm: f64,
    /// Two-way elevational FWHM at the focus.
    pub elevational_fwhm_mm: f64,
    pub focus_depth_mm: f64,
    /// Depth over which the beams widen by √2 from the focus (Rayleigh-like range).
    pub beam_widening_range_mm: f64,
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
            centre_frequency_mhz: 7.5,
            axial_sigma_mm: 0.06,
            lateral_fwhm_mm: 0.6,
            elevational_fwhm_mm: 1.0,
            focus_depth_mm: 20.0,
            beam_widening_range_mm: 7.5,
            speckle_rms_counts: 1200.0,
            snr_db_at_10mm: 30.0,
            snr_db_at_40mm: 10.0,
        }
    }
}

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

    /// Wavelength, mm.
    pub fn wavelength_mm(&self) -> f64 {
        freehand_digitiser::layout::SPEED_OF_SOUND / (self.centre_frequency_mhz * 1e6) * 1e3
    }

    fn widening(&self, depth_mm: f64) -> f64 {
        let u = (depth_mm - self.focus_depth_mm) / self.beam_widening_range_mm;
        (1.0 + u * u).sqrt()
    }

    /// Two-way elevational σ at a depth (the decorrelation curve's σ).
    pub fn elevational_sigma_mm(&self, depth_mm: f64) -> f64 {
        self.elevational_fwhm_mm / FWHM_PER_SIGMA * self.widening(depth_mm)
    }

    pub fn lateral_sigma_mm(&self, depth_mm: f64) -> f64 {
        self.lateral_fwhm_mm / FWHM_PER_SIGMA * self.widening(depth_mm)
    }

    /// The envelope-intensity correlation of fully developed speckle between two frames `d` mm
    /// apart in elevation, at a depth: exp(−d² / 2σ_el²).
    pub fn intensity_correlation(&self, d_mm: f64, depth_mm: f64) -> f64 {
        let s = self.elevational_sigma_mm(depth_mm);
        (-d_mm * d_mm / (2.0 * s * s)).exp()
    }

    /// SNR after TGC at a depth, dB.
    pub fn snr_db(&self, depth_mm: f64) -> f64 {
        let slope = (self.snr_db_at_40mm - self.snr_db_at_10mm) / 30.0;
        self.snr_db_at_10mm + slope * (depth_mm - 10.0)
    }

    /// Expected speckle power before TGC at a depth for scatterers of density ρ (per mm³) with
    /// unit mean-square amplitude: ρ · ∫ (lateral · elevational · axial response)² dV.
    pub fn speckle_power(&self, depth_mm: f64, density_per_mm3: f64) -> f64 {
        let pi = std::f64::consts::PI;
        let (sl, se, sa) = (
            self.lateral_sigma_mm(depth_mm),
            self.elevational_sigma_mm(depth_mm),
            self.axial_sigma_mm,
        );
        // ∫exp(−u²/σ²)du = σ√π for each Gaussian squared; the carrier's cos² averages ½.
        density_per_mm3 * (sl * pi.sqrt()) * (se * pi.sqrt()) * (sa * pi.sqrt()) * 0.5
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn beam_widths_match_the_design_starting_values() {
        let p = ProbeModel::default();
        let fwhm = |d: f64| p.elevational_sigma_mm(d) * FWHM_PER_SIGMA;
        assert!((fwhm(20.0) - 1.0).abs() < 1e-9);
        assert!((2.0..=3.0).contains(&fwhm(5.0)), "{}", fwhm(5.0));
        assert!((2.0..=3.0).contains(&fwhm(40.0)), "{}", fwhm(40.0));
        assert!((p.lateral_sigma_mm(20.0) * FWHM_PER_SIGMA - 0.6).abs() < 1e-9);
        assert!((p.wavelength_mm() - 0.2053).abs() < 1e-3);
        assert!((p.snr_db(10.0) - 30.0).abs() < 1e-9 && (p.snr_db(40.0) - 10.0).abs() < 1e-9);
        assert!((p.intensity_correlation(0.0, 20.0) - 1.0).abs() < 1e-12);
    }
}
