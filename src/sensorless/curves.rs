//! Decorrelation curves: envelope-intensity correlation against elevational distance, one per
//! depth band, calibrated on speckle with known elevational steps, saved to and loaded from a
//! calibration file (JSON; format in docs/sensorless.md).
//!
//! Look-up inverts the curve: correlation → distance, by monotone piecewise-linear interpolation
//! between calibrated points (the measured points are first made non-increasing, so the inverse
//! is a function), and interpolated linearly in depth between band centres.
//!
//! A patch's correlation also depends on its intensity contrast (sd / mean, 1 for fully developed
//! speckle): a patch that happens to be dominated by a few bright scatterers stays correlated
//! longer and reads short. The curves describe a patch of contrast 1; a calibration measures how
//! a patch's distance goes with its contrast ([`DecorrelationCurves::contrast_slope`]) and the
//! tracker divides that out ([`DecorrelationCurves::contrast_factor`]).

use serde::{Deserialize, Serialize};
use std::path::Path;

/// One depth band's curve.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BandCurve {
    /// Band centre depth, mm.
    pub depth_mm: f64,
    /// (distance mm, correlation), distances increasing, correlations non-increasing.
    pub points: Vec<(f64, f64)>,
    /// Mean S / (S + N) of the calibration's patches in this band (echo over echo plus
    /// electronic noise, from the envelope's noise estimate): the correlation the calibration's
    /// noise cost is its square. Absent in curves calibrated without a noise estimate.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub signal_fraction: Option<f64>,
    /// How far (mm) a patch in this band reads beyond its true distance per unit of the pair's
    /// relative tilt (the plane's depth slope c, rad): off the elevational focus the beam's
    /// wavefront is curved, so a tilt adds a phase across the elevational beam that the speckle
    /// reads as an elevational shift, negative above the waist and positive below it. Measured
    /// on speckle that turns as it moves ([`crate::sensorless::calibrate::calibrate_tilt_shift`]). Absent
    /// in curves calibrated without such a session: no correction.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tilt_shift_mm: Option<f64>,
}

/// The set of curves.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DecorrelationCurves {
    pub format: String,
    pub bands: Vec<BandCurve>,
    /// k in a patch's (curve distance) / (true distance) = 1 − k (contrast − 1), measured on the
    /// calibration's speckle. Absent in curves calibrated before it was measured: no correction.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub contrast_slope: Option<f64>,
}

/// The contrast factor's bounds: beyond them a patch is not speckle the calibration saw (a layer,
/// a lone bright point), and its correction would be a guess.
const CONTRAST_FACTOR: (f64, f64) = (0.5, 1.3);

#[derive(Debug, thiserror::Error)]
pub enum CurveError {
    #[error("{file}: {reason}")]
    File { file: String, reason: String },
    #[error("curves need at least one band with two points")]
    Empty,
}

impl BandCurve {
    /// Makes the curve usable: points sorted by distance, correlation made non-increasing
    /// (running minimum), starting at (0, 1).
    pub fn new(depth_mm: f64, mut points: Vec<(f64, f64)>) -> BandCurve {
        points.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut low = 1.0f64;
        for p in &mut points {
            low = low.min(p.1);
            p.1 = low;
        }
        if points.first().is_none_or(|p| p.0 > 0.0) {
            points.insert(0, (0.0, 1.0));
        }
        BandCurve {
            depth_mm,
            points,
            signal_fraction: None,
            tilt_shift_mm: None,
        }
    }

    /// Correlation at distance `d`.
    pub fn correlation(&self, d: f64) -> f64 {
        self.correlation_and_slope(d).0
    }

    /// Correlation at distance `d` and the slope dρ/dd of the segment there (0 beyond the
    /// last point).
    pub fn correlation_and_slope(&self, d: f64) -> (f64, f64) {
        let p = &self.points;
        for w in p.windows(2) {
            if d <= w[1].0 {
                let slope = (w[1].1 - w[0].1) / (w[1].0 - w[0].0);
                let t = ((d - w[0].0) / (w[1].0 - w[0].0)).max(0.0);
                return (w[0].1 + t * (w[1].1 - w[0].1), slope);
            }
        }
        (p[p.len() - 1].1, 0.0)
    }

    /// Distance for correlation `rho`, and the curve's slope dρ/dd there (≤ 0). Beyond the
    /// last point the distance is the last one (the curve carries no information there).
    pub fn distance(&self, rho: f64) -> (f64, f64) {
        let p = &self.points;
        for w in p.windows(2) {
            if rho >= w[1].1 && w[0].1 > w[1].1 {
                let slope = (w[1].1 - w[0].1) / (w[1].0 - w[0].0);
                let t = ((w[0].1 - rho) / (w[0].1 - w[1].1)).clamp(0.0, 1.0);
                return (w[0].0 + t * (w[1].0 - w[0].0), slope);
            }
        }
        (p[p.len() - 1].0, 0.0)
    }
}

impl DecorrelationCurves {
    pub const FORMAT: &'static str = "freehand decorrelation curves v1";

    pub fn new(mut bands: Vec<BandCurve>) -> Result<DecorrelationCurves, CurveError> {
        bands.retain(|b| b.points.len() >= 2);
        if bands.is_empty() {
            return Err(CurveError::Empty);
        }
        bands.sort_by(|a, b| a.depth_mm.total_cmp(&b.depth_mm));
        Ok(DecorrelationCurves {
            format: Self::FORMAT.into(),
            bands,
            contrast_slope: None,
        })
    }

    /// What a patch of intensity contrast `contrast` reads of a distance, as a fraction of what a
    /// patch of contrast 1 reads: 1 − k (contrast − 1), bounded; 1 without a measured slope.
    /// A patch's curve distance divided by it is the distance.
    pub fn contrast_factor(&self, contrast: f64) -> f64 {
        self.contrast_slope.map_or(1.0, |k| {
            (1.0 - k * (contrast - 1.0)).clamp(CONTRAST_FACTOR.0, CONTRAST_FACTOR.1)
        })
    }

    /// The calibration's signal fraction S / (S + N) at `depth_mm` (interpolated between bands);
    /// `None` when the curves have none.
    pub fn signal_fraction(&self, depth_mm: f64) -> Option<f64> {
        let b = &self.bands;
        if depth_mm <= b[0].depth_mm || b.len() == 1 {
            return b[0].signal_fraction;
        }
        for w in b.windows(2) {
            if depth_mm <= w[1].depth_mm {
                let t = (depth_mm - w[0].depth_mm) / (w[1].depth_mm - w[0].depth_mm);
                return Some(w[0].signal_fraction? * (1.0 - t) + w[1].signal_fraction? * t);
            }
        }
        b[b.len() - 1].signal_fraction
    }

    /// The tilt shift at `depth_mm` (mm per unit of the pair's depth slope; see
    /// [`BandCurve::tilt_shift_mm`]), interpolated between bands; 0 unless every band has one.
    pub fn tilt_shift_mm(&self, depth_mm: f64) -> f64 {
        if !self.has_tilt_shift() {
            return 0.0;
        }
        self.between_bands(depth_mm, |b| (b.tilt_shift_mm.unwrap_or(0.0), 0.0))
            .0
    }

    /// Whether the curves carry a measured tilt shift for every band.
    pub fn has_tilt_shift(&self) -> bool {
        self.bands.iter().all(|b| b.tilt_shift_mm.is_some())
    }

    /// Correlation at distance `d` and `depth_mm`, and the curve's slope dρ/dd there
    /// (interpolating between bands).
    pub fn correlation(&self, d: f64, depth_mm: f64) -> (f64, f64) {
        self.between_bands(depth_mm, |band| band.correlation_and_slope(d))
    }

    /// Distance and slope for correlation `rho` at `depth_mm` (interpolating between bands).
    pub fn distance(&self, rho: f64, depth_mm: f64) -> (f64, f64) {
        self.between_bands(depth_mm, |band| band.distance(rho))
    }

    /// A band's look-up `at` at `depth_mm`: the nearest band's outside the bands, linear in
    /// depth between the two around it.
    fn between_bands(&self, depth_mm: f64, at: impl Fn(&BandCurve) -> (f64, f64)) -> (f64, f64) {
        let b = &self.bands;
        if depth_mm <= b[0].depth_mm || b.len() == 1 {
            return at(&b[0]);
        }
        for w in b.windows(2) {
            if depth_mm <= w[1].depth_mm {
                let t = (depth_mm - w[0].depth_mm) / (w[1].depth_mm - w[0].depth_mm);
                let ((v0, s0), (v1, s1)) = (at(&w[0]), at(&w[1]));
                return (v0 + t * (v1 - v0), s0 + t * (s1 - s0));
            }
        }
        at(&b[b.len() - 1])
    }

    pub fn save(&self, file: &Path) -> Result<(), CurveError> {
        let text = serde_json::to_string_pretty(self).expect("JSON");
        std::fs::write(file, text + "\n").map_err(|e| CurveError::File {
            file: file.display().to_string(),
            reason: e.to_string(),
        })
    }

    pub fn load(file: &Path) -> Result<DecorrelationCurves, CurveError> {
        let err = |reason: String| CurveError::File {
            file: file.display().to_string(),
            reason,
        };
        let text = std::fs::read_to_string(file).map_err(|e| err(e.to_string()))?;
        let c: DecorrelationCurves = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
        if c.format != Self::FORMAT {
            return Err(err(format!(
                "format \"{}\", expected \"{}\"",
                c.format,
                Self::FORMAT
            )));
        }
        let curves = DecorrelationCurves::new(
            c.bands
                .into_iter()
                .map(|b| BandCurve {
                    signal_fraction: b.signal_fraction,
                    tilt_shift_mm: b.tilt_shift_mm,
                    ..BandCurve::new(b.depth_mm, b.points)
                })
                .collect(),
        )
        .map_err(|e| err(e.to_string()))?;
        Ok(DecorrelationCurves {
            contrast_slope: c.contrast_slope,
            ..curves
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_look_up_is_monotone_and_round_trips() {
        let gauss = |s: f64| {
            BandCurve::new(
                20.0,
                (0..=20)
                    .map(|k| {
                        (
                            k as f64 * 0.1,
                            (-(k as f64 * 0.1).powi(2) / (2.0 * s * s)).exp(),
                        )
                    })
                    .collect(),
            )
        };
        let c = DecorrelationCurves::new(vec![
            gauss(0.4),
            BandCurve {
                depth_mm: 30.0,
                ..gauss(0.8)
            },
        ])
        .unwrap();
        for d in [0.05, 0.3, 0.7] {
            let rho = c.bands[0].correlation(d);
            let (back, slope) = c.distance(rho, 20.0);
            assert!((back - d).abs() < 0.01, "{d} {back}");
            assert!(slope < 0.0);
        }
        // The forward look-up, with its slope: at a band's depth the inverse of `distance`,
        // between bands between the two bands' correlations (interpolated in correlation, where
        // `distance` interpolates in distance), the slope a finite difference's (off the knots).
        for d in [0.05, 0.33, 0.71] {
            let (at_band, _) = c.correlation(d, 20.0);
            assert!((c.distance(at_band, 20.0).0 - d).abs() < 1e-9, "{d}");
            let (rho, slope) = c.correlation(d, 25.0);
            let (lo, hi) = (c.correlation(d, 20.0).0, c.correlation(d, 30.0).0);
            assert!(lo < rho && rho < hi, "{d}: {lo} {rho} {hi}");
            let h = 1e-4;
            let fd = (c.correlation(d + h, 25.0).0 - c.correlation(d - h, 25.0).0) / (2.0 * h);
            assert!(
                (slope - fd).abs() < 1e-6 && slope < 0.0,
                "{d}: {slope} {fd}"
            );
        }
        assert_eq!(
            c.correlation(5.0, 25.0).1,
            0.0,
            "beyond the curves: no information"
        );
        // Between bands: between the two answers.
        let (mid, _) = c.distance(0.5, 25.0);
        let (a, _) = c.distance(0.5, 20.0);
        let (b, _) = c.distance(0.5, 30.0);
        assert!(a < mid && mid < b);
        // A noisy, non-monotone measurement is made monotone.
        let noisy = BandCurve::new(10.0, vec![(0.1, 0.9), (0.2, 0.92), (0.3, 0.5)]);
        assert_eq!(
            noisy.points,
            vec![(0.0, 1.0), (0.1, 0.9), (0.2, 0.9), (0.3, 0.5)]
        );
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("curves.json");
        c.save(&f).unwrap();
        assert_eq!(DecorrelationCurves::load(&f).unwrap(), c);
    }
}
