//! The 6-DOF correction during the sweep: every new frame gets a corrected pose at once from a
//! warm-started refit over the sweep so far, and [`IncrementalSixDof::finish`] is the batch
//! result ([`super::correct_six_dof`]) — the fit run to convergence from the batch's start.
//!
//! As the orientation-only corrector does ([`super::incremental`]), each push re-normalises the
//! cubics to the grown sweep (t = f / (F − 1): a coefficient of tᵏ scales by
//! ((F' − 1) / (F − 1))ᵏ) and takes a few Levenberg–Marquardt steps. The fit grows with the sweep
//! (no live window) and allocates: it serves the evaluation (`six_dof_incremental`); the daemon
//! has no 6-DOF tracker stream yet.

use super::correction::{
    corners, keep_cubics_in_frames, six_dof_start, CorrectionError, SixDofCurves, SixDofProblem,
    SIX_DOF_ITERATIONS, SIX_DOF_MIN_FRAMES,
};
use crate::optimize::{levenberg_marquardt_in, Workspace};
use nalgebra::{Isometry3, Point3};

/// Levenberg–Marquardt steps per pushed frame (warm start). Three left the fit short of
/// converged at the newest frame, the one published: on the paper's data sets the first
/// published tilt was 0.055° / 0.208° off (median / worst) against 0.028° / 0.105° with ten,
/// and 25 gave the same as ten (docs/drift-correction.md).
const STEPS_PER_FRAME: usize = 10;

/// The incremental 6-DOF corrector of one sweep. See the module documentation.
pub struct IncrementalSixDof {
    corners: [Point3<f64>; 4],
    curves: SixDofCurves,
    /// The first sensorless pose and the last.
    first: Option<Isometry3<f64>>,
    last: Option<Isometry3<f64>>,
    /// R_f = S_{f−1}⁻¹ S_f (R_0 = identity).
    relative: Vec<Isometry3<f64>>,
    /// P_f, the tracker's poses.
    tracker: Vec<Isometry3<f64>>,
    parameters: Vec<f64>,
    workspace: Workspace,
}

impl IncrementalSixDof {
    /// A new sweep of `width_mm` × `depth_mm` images, its track's `curves` corrected.
    pub fn new(width_mm: f64, depth_mm: f64, curves: SixDofCurves) -> IncrementalSixDof {
        IncrementalSixDof {
            corners: corners(width_mm, depth_mm),
            curves,
            first: None,
            last: None,
            relative: Vec::new(),
            tracker: Vec::new(),
            parameters: vec![0.0; curves.parameters()],
            workspace: Workspace::default(),
        }
    }

    fn problem(&self) -> SixDofProblem<'_> {
        SixDofProblem {
            relative: &self.relative,
            tracker: &self.tracker,
            weights: &[],
            corners: self.corners,
            curves: self.curves,
        }
    }

    /// Adds frame f (its sensorless pose S_f, `recon_from_bscan`, and the tracker's P_f at its
    /// time); returns its corrected pose as first published (`tracker_from_bscan`). Before
    /// [`SIX_DOF_MIN_FRAMES`] frames: the sensorless motion from the tracker's first pose.
    pub fn push(&mut self, sensorless: Isometry3<f64>, tracker: Isometry3<f64>) -> Isometry3<f64> {
        let n = self.relative.len();
        self.relative.push(match self.last {
            Some(previous) => previous.inverse() * sensorless,
            None => Isometry3::identity(),
        });
        self.last = Some(sensorless);
        self.tracker.push(tracker);
        let first = *self.first.get_or_insert(sensorless);
        if n == 0 {
            self.parameters = six_dof_start(&first, &tracker, self.curves);
        }
        if n + 1 >= SIX_DOF_MIN_FRAMES {
            if n >= SIX_DOF_MIN_FRAMES {
                let coefficients = self.curves.coefficients();
                keep_cubics_in_frames(&mut self.parameters[..coefficients], n);
            }
            let problem = SixDofProblem {
                relative: &self.relative,
                tracker: &self.tracker,
                weights: &[],
                corners: self.corners,
                curves: self.curves,
            };
            let start = std::mem::take(&mut self.parameters);
            let (p, _) =
                levenberg_marquardt_in(&problem, start, STEPS_PER_FRAME, &mut self.workspace);
            self.parameters = p;
        }
        *self
            .problem()
            .poses(&self.parameters)
            .last()
            .expect("a frame")
    }

    /// Ends the sweep: the fit to convergence from the batch's start, the batch result; every
    /// frame's final revision.
    pub fn finish(&mut self) -> Result<Vec<Isometry3<f64>>, CorrectionError> {
        let (Some(first), Some(p0), true) = (
            self.first,
            self.tracker.first(),
            self.relative.len() >= SIX_DOF_MIN_FRAMES,
        ) else {
            return Err(CorrectionError::TooFewFrames {
                frames: self.relative.len(),
                needed: SIX_DOF_MIN_FRAMES,
            });
        };
        let start = six_dof_start(&first, p0, self.curves);
        let problem = SixDofProblem {
            relative: &self.relative,
            tracker: &self.tracker,
            weights: &[],
            corners: self.corners,
            curves: self.curves,
        };
        let (p, _) =
            levenberg_marquardt_in(&problem, start, SIX_DOF_ITERATIONS, &mut self.workspace);
        self.parameters = p;
        Ok(self.problem().poses(&self.parameters))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drift::correct_six_dof;
    use crate::drift::correction::tests::{drifted, tracked, truth, CENTRE};

    /// The constructed sweep's orientation drifts (the images' own track).
    const CURVES: SixDofCurves = SixDofCurves::PositionAndOrientation;

    #[test]
    fn each_frame_is_corrected_at_once_and_the_final_revision_is_the_batch_result() {
        // 15 mm over 120 frames, the sensorless track stretched by 12 % and tilting 0.03° a
        // frame too many; a tracker elsewhere with 0.25 mm of noise.
        let truth = truth();
        let sensorless = drifted(&truth);
        let (tracker, tracker_from_recon) = tracked(&truth);
        let half = truth.len() / 2;
        let mut inc = IncrementalSixDof::new(2.0 * CENTRE.x, 2.0 * CENTRE.y, CURVES);
        let published: Vec<Isometry3<f64>> = sensorless
            .iter()
            .zip(&tracker)
            .map(|(s, p)| inc.push(*s, *p))
            .collect();
        let batch = correct_six_dof(
            &sensorless,
            &tracker,
            2.0 * CENTRE.x,
            2.0 * CENTRE.y,
            CURVES,
        )
        .unwrap()
        .poses;
        let final_revision = inc.finish().unwrap();
        let c = nalgebra::Point3::from(CENTRE);
        let worst = final_revision
            .iter()
            .zip(&batch)
            .map(|(a, b)| (a * c - b * c).norm())
            .fold(0.0, f64::max);
        assert!(worst < 0.01, "final revision {worst} mm from the batch");
        // Position error of the frame centre against the truth in the tracker's frame, over
        // the second half (the early frames have only the tracker's noise to go on).
        let error = |poses: &[Isometry3<f64>]| {
            poses[half..]
                .iter()
                .zip(&truth[half..])
                .map(|(q, t)| (q * c - tracker_from_recon * t * c).norm())
                .fold(0.0, f64::max)
        };
        let sensorless_error = error(
            &sensorless
                .iter()
                .map(|s| tracker[0] * s)
                .collect::<Vec<_>>(),
        );
        let (live, batch_error) = (error(&published), error(&batch));
        assert!(sensorless_error > 1.0, "sensorless {sensorless_error} mm");
        assert!(
            live < (1.5 * batch_error).max(0.3),
            "first published {live} mm, batch {batch_error} mm"
        );
    }

    #[test]
    fn each_first_published_pose_is_the_converged_fit_of_the_sweep_so_far() {
        // The warm start with a few steps a frame must reach the fit a batch over the frames
        // so far converges to: the pose published is that fit's newest frame.
        let truth = truth();
        let sensorless = drifted(&truth);
        let (tracker, _) = tracked(&truth);
        let (width, depth) = (2.0 * CENTRE.x, 2.0 * CENTRE.y);
        let mut inc = IncrementalSixDof::new(width, depth, CURVES);
        let published: Vec<Isometry3<f64>> = sensorless
            .iter()
            .zip(&tracker)
            .map(|(s, p)| inc.push(*s, *p))
            .collect();
        let corners = corners(width, depth);
        for f in [20, 45, 80, 119] {
            let so_far = correct_six_dof(&sensorless[..=f], &tracker[..=f], width, depth, CURVES)
                .unwrap()
                .poses;
            let off = corners
                .iter()
                .map(|w| (published[f] * w - so_far[f] * w).norm())
                .fold(0.0, f64::max);
            assert!(
                off < 0.01,
                "frame {f}: first published {off} mm from the fit so far"
            );
        }
    }

    #[test]
    fn too_short_a_sweep_is_refused() {
        let mut inc = IncrementalSixDof::new(10.0, 10.0, CURVES);
        assert!(inc.finish().is_err());
        for _ in 0..SIX_DOF_MIN_FRAMES - 1 {
            inc.push(Isometry3::identity(), Isometry3::identity());
        }
        assert!(inc.finish().is_err());
    }
}
