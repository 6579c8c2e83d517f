//! Volume reconstruction against the truth (docs/reconstruction.md): each method's
//! reconstruction of a session, on the grid of the truth's, and its normalised
//! cross-correlation with the truth's reconstruction over the voxels both reached.

use super::drift::MethodPoses;
use crate::drift::correction::corners;
use crate::reconstruct::inputs::{reconstruct_session, InputError};
use crate::reconstruct::{normalised_cross_correlation, ReconstructOptions, Volume};
use crate::session_dir::SessionDir;
use nalgebra::{Isometry3, Matrix3, Point3, Translation3, UnitQuaternion, Vector3};
use serde::Serialize;

/// One method's reconstruction against the truth's.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MethodVolume {
    pub method: &'static str,
    /// Normalised cross-correlation with the truth's volume over the voxels both reached
    /// (`None` when they share fewer than two).
    pub ncc: Option<f64>,
    /// The voxels both reached, and the method's pixels that fell outside the truth's box.
    pub shared_voxels: usize,
    pub pixels_outside: u64,
}

/// Every method's reconstruction of a session against the truth's.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ReconstructionEvaluation {
    pub session: String,
    pub dims: [usize; 3],
    pub spacing_mm: f64,
    pub truth_voxels: usize,
    pub methods: Vec<MethodVolume>,
}

/// A method's poses moved rigidly onto the truth: the rigid motion that best carries the
/// corners of its frames onto the truth's corners (least squares, Kabsch). Each method
/// reconstructs in a frame of its own (the images' from their first frame, the tracker's); the
/// volume is compared for its shape, not for where that frame happens to be.
pub fn aligned(
    truth: &[Isometry3<f64>],
    poses: &[Isometry3<f64>],
    corners: &[Point3<f64>; 4],
) -> Vec<Isometry3<f64>> {
    let pairs: Vec<(Point3<f64>, Point3<f64>)> = truth
        .iter()
        .zip(poses)
        .flat_map(|(t, p)| corners.iter().map(move |c| (p * c, t * c)))
        .collect();
    if pairs.is_empty() {
        return poses.to_vec();
    }
    let n = pairs.len() as f64;
    let mp = pairs.iter().map(|(p, _)| p.coords).sum::<Vector3<f64>>() / n;
    let mq = pairs.iter().map(|(_, q)| q.coords).sum::<Vector3<f64>>() / n;
    let covariance: Matrix3<f64> = pairs
        .iter()
        .map(|(p, q)| (q.coords - mq) * (p.coords - mp).transpose())
        .sum();
    let svd = covariance.svd(true, true);
    let (u, v_t) = (svd.u.expect("asked for"), svd.v_t.expect("asked for"));
    let d = (u * v_t).determinant().signum();
    let r = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * v_t;
    let rotation = UnitQuaternion::from_matrix(&r);
    let carry = Isometry3::from_parts(Translation3::from(mq - rotation * mp), rotation);
    poses.iter().map(|p| carry * p).collect()
}

/// Reconstructs the session by its truth (`phantom_from_bscan` of every frame) and by each
/// method, [`aligned`] on the truth (by the image's corners, `centre` being the frame centre
/// in B-scan millimetres), on the truth's grid, and compares them. Each volume (`truth`, then each method's) is shown
/// to `each_volume` as it is made, to be kept (the evaluation keeps none).
pub fn evaluate_reconstruction(
    dir: &SessionDir,
    truth: &[Isometry3<f64>],
    methods: &[MethodPoses],
    centre: Vector3<f64>,
    options: &ReconstructOptions,
    each_volume: &mut dyn FnMut(&str, &Volume),
) -> Result<ReconstructionEvaluation, InputError> {
    let corners = corners(2.0 * centre.x, 2.0 * centre.y);
    let reference = reconstruct_session(dir, truth, options, None, None)?;
    each_volume("truth", &reference.volume);
    let grid = reference.volume.grid;
    let mut out = Vec::new();
    for (method, poses) in methods {
        let placed = aligned(truth, poses, &corners);
        let r = reconstruct_session(dir, &placed, options, None, Some(grid))?;
        each_volume(method, &r.volume);
        let ncc = normalised_cross_correlation(&reference.volume, &r.volume);
        let shared = reference
            .volume
            .filled
            .iter()
            .zip(&r.volume.filled)
            .filter(|(&a, &b)| a && b)
            .count();
        out.push(MethodVolume {
            method,
            ncc: ncc.map(|(c, _)| c),
            shared_voxels: shared,
            pixels_outside: r.summary.pixels_outside,
        });
    }
    Ok(ReconstructionEvaluation {
        session: dir.root().display().to_string(),
        dims: grid.dims,
        spacing_mm: grid.spacing_mm,
        truth_voxels: reference.summary.voxels_reached + reference.summary.holes_filled,
        methods: out,
    })
}

/// One method's NCC over many sessions.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MethodSummary {
    pub method: &'static str,
    pub sessions: usize,
    pub median_ncc: f64,
    /// The lowest (NaN when a session's volumes shared too few voxels).
    pub worst_ncc: f64,
}

/// The median and worst NCC of every method, in the order of [`super::drift::METHODS`].
pub fn summary(evaluations: &[ReconstructionEvaluation]) -> Vec<MethodSummary> {
    super::drift::METHODS
        .iter()
        .filter_map(|&method| {
            let mut v: Vec<f64> = evaluations
                .iter()
                .flat_map(|e| &e.methods)
                .filter(|m| m.method == method)
                .map(|m| m.ncc.unwrap_or(f64::NAN))
                .collect();
            v.sort_by(|a, b| a.total_cmp(b));
            // NaN sorts last by total_cmp; a missing comparison is the worst case.
            let worst = if v.iter().any(|x| x.is_nan()) {
                f64::NAN
            } else {
                *v.first()?
            };
            Some(MethodSummary {
                method,
                sessions: v.len(),
                median_ncc: v[(v.len() - 1) / 2],
                worst_ncc: worst,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sweep_moved_rigidly_is_aligned_back_onto_the_truth() {
        let truth: Vec<Isometry3<f64>> = (0..20)
            .map(|f| {
                Isometry3::new(
                    Vector3::new(0.1 * f as f64, 0.0, 0.5 * f as f64),
                    Vector3::new(0.01 * f as f64, -0.02 * f as f64, 0.0),
                )
            })
            .collect();
        let elsewhere = Isometry3::new(Vector3::new(5.0, -3.0, 2.0), Vector3::new(0.3, 0.2, -0.4));
        let moved: Vec<Isometry3<f64>> = truth.iter().map(|t| elsewhere * t).collect();
        let corners = [
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(10.0, 0.0, 0.0),
            Point3::new(0.0, 20.0, 0.0),
            Point3::new(10.0, 20.0, 0.0),
        ];
        for (a, t) in aligned(&truth, &moved, &corners).iter().zip(&truth) {
            assert!(
                (a.to_homogeneous() - t.to_homogeneous()).norm() < 1e-9,
                "{a} vs {t}"
            );
        }
    }
}
