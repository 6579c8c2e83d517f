//! Phantoms: where the scatterers are, deterministically from a seed.
//!
//! Random scatterers live in 2 mm cubes of phantom space; each cube's scatterers are drawn from a
//! generator seeded by (seed, cube), so any region can be made on demand, the same every time,
//! and a sweep needs only the cubes near the current frame. Specular surfaces (the water-bath
//! floor, tissue layers) are sheets of scatterers on a fixed grid in the plane (0.04 mm, λ/5),
//! each jittered within its grid cell and by a small roughness along the normal: a plane facing
//! the probe echoes coherently (bright, specular), a tilted one diffusely (still a clear line, as
//! a real floor is), and the beam-width blur and the tilt come out of the same imaging model as
//! the speckle.

use nalgebra::{Point3, Unit, Vector3};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

pub const BLOCK_MM: f64 = 2.0;
/// Grid spacing of specular sheets, mm (λ/5 at 7.5 MHz).
pub const SHEET_SPACING_MM: f64 = 0.04;
/// Amplitude per unit area of a reflectivity-1 sheet: tilted away from the beam (diffuse echo)
/// it echoes about five times the RMS of speckle of density 150 /mm³; facing it, some twenty
/// times more (docs/simulator.md).
pub const SHEET_GAIN: f64 = 480.0;
/// Roughness of sheets along their normal, σ in mm (λ/20).
pub const SHEET_ROUGHNESS_MM: f64 = 0.01;

/// A sphere whose scatterers are brighter, darker or sparser.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Inclusion {
    pub centre_mm: [f64; 3],
    pub radius_mm: f64,
    /// Amplitude factor inside (0: anechoic cyst).
    #[serde(default = "one")]
    pub echogenicity: f64,
    /// Fraction of the scatterers kept inside (below ~0.1: not fully developed speckle).
    #[serde(default = "one")]
    pub density_factor: f64,
}

fn one() -> f64 {
    1.0
}

/// An infinite specular plane.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plane {
    pub point_mm: [f64; 3],
    pub normal: [f64; 3],
    #[serde(default = "one")]
    pub reflectivity: f64,
}

/// A strong point scatterer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PointTarget {
    pub position_mm: [f64; 3],
    pub amplitude: f64,
}

/// What the probe images.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhantomSpec {
    /// Random scatterers per mm³ (≥ 10 per resolution cell: 120 for the default beam, whose
    /// cell at the focus is 0.141 × 0.6 × 1.0 mm³).
    #[serde(default = "default_density")]
    pub density_per_mm3: f64,
    #[serde(default)]
    pub inclusions: Vec<Inclusion>,
    #[serde(default)]
    pub planes: Vec<Plane>,
    #[serde(default)]
    pub points: Vec<PointTarget>,
    /// Density the TGC normalises to (the speckle a clinician sets the gain on); defaults to
    /// `density_per_mm3`, set it higher for a water bath with a weak background.
    #[serde(default)]
    pub reference_density_per_mm3: Option<f64>,
}

fn default_density() -> f64 {
    120.0
}

impl PhantomSpec {
    pub fn speckle(density_per_mm3: f64) -> PhantomSpec {
        PhantomSpec {
            density_per_mm3,
            inclusions: vec![],
            planes: vec![],
            points: vec![],
            reference_density_per_mm3: None,
        }
    }

    /// A water bath: weak background, one flat floor.
    pub fn water_bath(point_mm: [f64; 3], normal: [f64; 3]) -> PhantomSpec {
        PhantomSpec {
            density_per_mm3: 3.0,
            inclusions: vec![],
            planes: vec![Plane {
                point_mm,
                normal,
                reflectivity: 0.1,
            }],
            points: vec![],
            reference_density_per_mm3: Some(150.0),
        }
    }

    pub fn reference_density(&self) -> f64 {
        self.reference_density_per_mm3
            .unwrap_or(self.density_per_mm3)
            .max(1e-9)
    }
}

/// A scatterer: position (phantom mm) and amplitude.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Scatterer {
    pub position: Point3<f64>,
    pub amplitude: f64,
}

fn splitmix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

impl PhantomSpec {
    /// The random scatterers of cube (i, j, k), the same for the same seed.
    pub fn block(&self, seed: u64, (i, j, k): (i64, i64, i64), out: &mut Vec<Scatterer>) {
        out.clear();
        let key = splitmix(seed ^ splitmix(i as u64 ^ splitmix(j as u64 ^ splitmix(k as u64))));
        let mut rng = rand_pcg::Pcg64::seed_from_u64(key);
        let n = (self.density_per_mm3 * BLOCK_MM.powi(3)).round() as usize;
        let origin = Vector3::new(i as f64, j as f64, k as f64) * BLOCK_MM;
        for _ in 0..n {
            let p = Point3::from(
                origin
                    + Vector3::new(rng.gen::<f64>(), rng.gen::<f64>(), rng.gen::<f64>()) * BLOCK_MM,
            );
            let mut a: f64 = StandardNormal.sample(&mut rng);
            let keep: f64 = rng.gen();
            let mut kept = true;
            for inc in &self.inclusions {
                let c = Point3::from(inc.centre_mm);
                if (p - c).norm() <= inc.radius_mm {
                    a *= inc.echogenicity;
                    kept &= keep < inc.density_factor;
                }
            }
            if kept {
                out.push(Scatterer {
                    position: p,
                    amplitude: a,
                });
            }
        }
    }

    /// The sheet scatterers of every plane (and the point targets) within `reach` of the plane
    /// of the frame with origin `frame_origin`, axes `axes` (phantom coordinates) and lateral ×
    /// axial `extent` (mm).
    pub fn sheets(
        &self,
        frame_origin: Point3<f64>,
        axes: [Vector3<f64>; 3],
        extent: [f64; 2],
        reach: f64,
        out: &mut Vec<Scatterer>,
    ) {
        out.clear();
        let s = SHEET_SPACING_MM;
        for plane in &self.planes {
            let n = Unit::new_normalize(Vector3::from(plane.normal));
            // In-plane axes: the frame's lateral and axial directions projected onto the plane.
            let e1 = Unit::try_new(axes[0] - n.into_inner() * axes[0].dot(&n), 1e-6)
                .unwrap_or_else(|| {
                    Unit::new_normalize(
                        n.cross(&Vector3::x())
                            .try_normalize(1e-6)
                            .unwrap_or(Vector3::y()),
                    )
                });
            let e2 = Unit::new_normalize(n.cross(&e1));
            let p0 = Point3::from(plane.point_mm);
            // The frame's slab, in plane coordinates: bounding box of its corners.
            let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
            for cx in [0.0, extent[0]] {
                for cy in [0.0, extent[1]] {
                    for cz in [-reach, reach] {
                        let p = frame_origin + axes[0] * cx + axes[1] * cy + axes[2] * cz;
                        let d = p - p0;
                        let uv = [d.dot(&e1), d.dot(&e2)];
                        for a in 0..2 {
                            lo[a] = lo[a].min(uv[a]);
                            hi[a] = hi[a].max(uv[a]);
                        }
                    }
                }
            }
            let (i0, i1) = ((lo[0] / s).floor() as i64, (hi[0] / s).ceil() as i64);
            let (j0, j1) = ((lo[1] / s).floor() as i64, (hi[1] / s).ceil() as i64);
            if (i1 - i0) * (j1 - j0) > 8_000_000 {
                tracing::warn!("plane nearly parallel to the frame: sheet clipped");
                continue;
            }
            let amplitude = plane.reflectivity * SHEET_GAIN * s * s;
            for i in i0..=i1 {
                for j in j0..=j1 {
                    // Jitter fixed to the grid point (the phantom does not change between frames).
                    let h = splitmix(splitmix(i as u64) ^ (j as u64).rotate_left(32));
                    let unit = |bits: u64| (bits >> 11) as f64 / (1u64 << 53) as f64;
                    let (du, dv) = (unit(h) - 0.5, unit(splitmix(h)) - 0.5);
                    // A cheap normal deviate: the sum of four uniforms, scaled to unit variance.
                    let g = (0..4).map(|k| unit(splitmix(h ^ (k + 7)))).sum::<f64>() - 2.0;
                    let dn = g * (3.0f64).sqrt() * SHEET_ROUGHNESS_MM;
                    let p = p0
                        + e1.into_inner() * ((i as f64 + du) * s)
                        + e2.into_inner() * ((j as f64 + dv) * s)
                        + n.into_inner() * dn;
                    if (p - frame_origin).dot(&axes[2]).abs() <= reach {
                        out.push(Scatterer {
                            position: p,
                            amplitude,
                        });
                    }
                }
            }
        }
        for t in &self.points {
            out.push(Scatterer {
                position: Point3::from(t.position_mm),
                amplitude: t.amplitude,
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocks_are_deterministic_and_dense() {
        let p = PhantomSpec::speckle(150.0);
        let (mut a, mut b) = (Vec::new(), Vec::new());
        p.block(7, (1, -2, 3), &mut a);
        p.block(7, (1, -2, 3), &mut b);
        assert_eq!(a, b);
        assert_eq!(a.len(), 1200);
        p.block(8, (1, -2, 3), &mut b);
        assert_ne!(a, b);
        assert!(a
            .iter()
            .all(|s| (2.0..4.0).contains(&s.position.x) && (-4.0..-2.0).contains(&s.position.y)));
    }

    #[test]
    fn inclusions_change_amplitude_and_density() {
        let mut p = PhantomSpec::speckle(150.0);
        p.inclusions.push(Inclusion {
            centre_mm: [1.0, 1.0, 1.0],
            radius_mm: 5.0,
            echogenicity: 0.0,
            density_factor: 0.5,
        });
        let mut a = Vec::new();
        p.block(1, (0, 0, 0), &mut a);
        assert!((500..700).contains(&a.len()), "{}", a.len());
        assert!(a.iter().all(|s| s.amplitude == 0.0));
    }
}
