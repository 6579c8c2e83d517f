//! Orientation-only correction during the sweep: every new frame gets a corrected pose at once,
//! and the earlier frames get revisions as the fit moves them. At the sweep's end
//! ([`IncrementalOrientation::finish`]) the fit is run to convergence over the whole sweep: the
//! final revision is the batch result ([`super::correct_orientation`]).
//!
//! Once the sweep is longer than [`LIVE_WINDOW`] frames, the live fit spans only the last
//! window (its first frame keeping the pose the last fit gave it), so a push costs the same
//! however long the sweep; the final revision is still the fit over all of it.
//!
//! Each push re-normalises the cubics to the grown sweep (t = f / (F − 1): a coefficient of tᵏ
//! scales by ((F' − 1) / (F − 1))ᵏ, so the curves keep their shape in frames) and warm-starts a
//! few Levenberg–Marquardt steps from the previous solution.
//!
//! Real-time clean: built [`IncrementalOrientation::with_capacity`] for the longest sweep, a
//! push and the final fit allocate nothing, and [`IncrementalOrientation::restart`] makes it
//! ready for the next sweep with its buffers kept.

use super::correction::{
    keep_cubics_in_frames, orientation_start, CorrectionError, OrientationParameters,
    OrientationProblem,
};
use crate::optimize::{levenberg_marquardt_in, Workspace};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// Fewer frames than this: no fit yet (the poses are the sensorless ones in G).
pub const MIN_FRAMES: usize = 4;
/// Levenberg–Marquardt steps per pushed frame (warm start). Three leave the newest frame within
/// 0.05° of the converged fit of the sweep so far (20 frames in; ≤ 0.01° later), and that
/// damping helps: converged (6–10 steps), the newest frame follows the sensor's noise more —
/// the constructed sweep of the tests is 0.101° off live in its second half, past the 0.1°
/// that three steps keep — and the paper's data sets give the same table to the digit (the
/// 6-DOF fit, whose newest frame three steps left 0.04 mm short, takes ten:
/// [`super::incremental_six_dof`]).
const STEPS_PER_FRAME: usize = 3;
/// Frames the live fit spans once the sweep is longer (5 s at 30 frames/s): the cost of a push
/// stays bounded however long the sweep.
pub const LIVE_WINDOW: usize = 150;

/// The live fit over the last [`LIVE_WINDOW`] frames: where it starts, its parameters, its poses.
struct Window {
    start: usize,
    parameters: OrientationParameters,
    poses: Vec<Isometry3<f64>>,
}

/// The incremental corrector of one sweep. See the module documentation.
pub struct IncrementalOrientation {
    centre: Vector3<f64>,
    /// The last sensorless pose pushed (the next relative motion starts from it).
    last: Option<Isometry3<f64>>,
    /// R_f = S_{f−1}⁻¹ S_f of every frame (R_0 = identity).
    relative: Vec<Isometry3<f64>>,
    measured: Vec<Option<UnitQuaternion<f64>>>,
    /// The sweep's first sensorless pose.
    first: Option<Isometry3<f64>>,
    parameters: OrientationParameters,
    /// Once the sweep is longer than the live window.
    window: Option<Window>,
    /// The window's buffers while no window is live.
    spare_poses: Vec<Isometry3<f64>>,
    /// The final revision, once finished.
    finished: Vec<Isometry3<f64>>,
    workspace: Workspace,
}

impl IncrementalOrientation {
    /// A new sweep of frames whose centre is `centre` (B-scan mm).
    pub fn new(centre: Vector3<f64>) -> IncrementalOrientation {
        IncrementalOrientation::with_capacity(centre, 0)
    }

    /// As [`IncrementalOrientation::new`], with room for `frames` frames: up to that, nothing
    /// allocates.
    pub fn with_capacity(centre: Vector3<f64>, frames: usize) -> IncrementalOrientation {
        let mut corrector = IncrementalOrientation {
            centre,
            last: None,
            relative: Vec::with_capacity(frames),
            measured: Vec::with_capacity(frames),
            first: None,
            parameters: [0.0; 15],
            window: None,
            spare_poses: Vec::with_capacity(LIVE_WINDOW),
            finished: Vec::with_capacity(frames),
            workspace: Workspace::with_capacity(3 * frames.max(LIVE_WINDOW), 15),
        };
        // Resident from the start: a long sweep touches no new page.
        use crate::memory::prefault;
        prefault(&mut corrector.relative, Isometry3::identity());
        prefault(&mut corrector.measured, None);
        prefault(&mut corrector.spare_poses, Isometry3::identity());
        prefault(&mut corrector.finished, Isometry3::identity());
        corrector
    }

    /// Ready for a new sweep, its buffers kept.
    pub fn restart(&mut self) {
        self.last = None;
        self.relative.clear();
        self.measured.clear();
        self.first = None;
        self.parameters = [0.0; 15];
        if let Some(w) = self.window.take() {
            self.spare_poses = w.poses;
        }
        self.finished.clear();
    }

    /// Frames so far.
    pub fn len(&self) -> usize {
        self.relative.len()
    }

    pub fn is_empty(&self) -> bool {
        self.relative.is_empty()
    }

    /// Adds frame f (its sensorless pose S_f and measured orientation M_f); returns its corrected
    /// pose as first published (`global_from_bscan`).
    pub fn push(
        &mut self,
        sensorless: Isometry3<f64>,
        measured: UnitQuaternion<f64>,
    ) -> Isometry3<f64> {
        self.push_frame(sensorless, Some(measured))
    }

    /// As [`IncrementalOrientation::push`], with or without a measurement: a frame the sensor did
    /// not measure follows its neighbours' correction and the images' motion. Until the first
    /// measurement the poses are the sensorless ones.
    pub fn push_frame(
        &mut self,
        sensorless: Isometry3<f64>,
        measured: Option<UnitQuaternion<f64>>,
    ) -> Isometry3<f64> {
        let n = self.relative.len();
        self.relative.push(match self.last {
            Some(previous) => previous.inverse() * sensorless,
            None => Isometry3::identity(),
        });
        self.last = Some(sensorless);
        self.measured.push(measured);
        let first = *self.first.get_or_insert(sensorless);
        if n == 0 {
            self.parameters = orientation_start(&first, &first, &UnitQuaternion::identity());
        }
        if let Some(m) = measured {
            if self.measured[..n].iter().all(Option::is_none) {
                self.parameters = orientation_start(&first, &sensorless, &m);
            }
        }
        if n + 1 > LIVE_WINDOW {
            return self.push_windowed(n + 1);
        }
        if n + 1 >= MIN_FRAMES {
            if n >= MIN_FRAMES {
                keep_cubics_in_frames(&mut self.parameters[..12], n);
            }
            let problem = OrientationProblem {
                relative: &self.relative,
                measured: &self.measured,
                centre: self.centre,
            };
            let (p, _) = levenberg_marquardt_in(
                &problem,
                self.parameters,
                STEPS_PER_FRAME,
                &mut self.workspace,
            );
            self.parameters = p;
        }
        self.full_fit_pose(n)
    }

    /// Frame f's pose in the fit over all frames with the current parameters.
    fn full_fit_pose(&self, f: usize) -> Isometry3<f64> {
        let mut pose = Isometry3::identity();
        self.problem().each_pose(&self.parameters, |k, q| {
            if k == f {
                pose = *q;
            }
        });
        pose
    }

    /// The live fit once the sweep is longer than the window: the window moves on by one frame,
    /// its new first frame keeps the pose the last fit gave it (translation and, through O,
    /// rotation), the curves are warm-started.
    fn push_windowed(&mut self, frames: usize) -> Isometry3<f64> {
        let start = frames - LIVE_WINDOW;
        let (anchor, mut parameters, mut poses) = match self.window.take() {
            Some(w) => (w.poses[start - w.start], w.parameters, w.poses),
            // Leaving the growing fit: its pose of the new first frame.
            None => (
                self.full_fit_pose(start),
                self.parameters,
                std::mem::take(&mut self.spare_poses),
            ),
        };
        parameters[12..15].copy_from_slice(anchor.rotation.scaled_axis().as_slice());
        let problem = OrientationProblem {
            relative: &self.relative[start..],
            measured: &self.measured[start..],
            centre: self.centre,
        };
        let (p, _) =
            levenberg_marquardt_in(&problem, parameters, STEPS_PER_FRAME, &mut self.workspace);
        let shift = Translation3::from(anchor.translation.vector);
        poses.clear();
        problem.each_pose(&p, |_, q| poses.push(shift * q));
        let last = *poses.last().expect("a window");
        self.window = Some(Window {
            start,
            parameters: p,
            poses,
        });
        last
    }

    fn problem(&self) -> OrientationProblem<'_> {
        OrientationProblem {
            relative: &self.relative,
            measured: &self.measured,
            centre: self.centre,
        }
    }

    /// The current revision of every frame's corrected pose into `out` (before the live window:
    /// the last full fit's).
    pub fn poses_into(&self, out: &mut Vec<Isometry3<f64>>) {
        self.problem().poses_into(&self.parameters, out);
        if let Some(w) = &self.window {
            out.truncate(w.start);
            out.extend_from_slice(&w.poses);
        }
    }

    /// Frame f's measurement arrived late (or was refined): the next fits and the final revision
    /// use it. Frames before the live window are not refitted until the final revision.
    pub fn set_measured(&mut self, f: usize, measured: UnitQuaternion<f64>) {
        if let Some(m) = self.measured.get_mut(f) {
            *m = Some(measured);
        }
    }

    /// Frame f's sensorless pose revised (the images' track re-integrated from some frame on):
    /// its relative motion is recomputed from `previous`, frame f − 1's pose as it now stands
    /// (`None` for the first frame). Revise a run of frames in order, up to the last pushed,
    /// so that each relative motion is recomputed; the next fits and the final revision use them.
    pub fn revise_sensorless(
        &mut self,
        f: usize,
        previous: Option<Isometry3<f64>>,
        sensorless: Isometry3<f64>,
    ) {
        let Some(relative) = self.relative.get_mut(f) else {
            return;
        };
        match previous {
            Some(previous) if f > 0 => *relative = previous.inverse() * sensorless,
            _ => self.first = Some(sensorless),
        }
        if f + 1 == self.relative.len() {
            self.last = Some(sensorless);
        }
    }

    /// The final revision: [`IncrementalOrientation::finish`]'s, or for a sweep too short to
    /// fit, the poses as they are.
    pub fn final_revision(&mut self) -> &[Isometry3<f64>] {
        if self.finish().is_err() {
            let mut finished = std::mem::take(&mut self.finished);
            self.poses_into(&mut finished);
            self.finished = finished;
        }
        &self.finished
    }

    /// Ends the sweep: the fit to convergence over all of it (the batch result); the final
    /// revision of every frame.
    pub fn finish(&mut self) -> Result<&[Isometry3<f64>], CorrectionError> {
        if self.len() < MIN_FRAMES {
            return Err(CorrectionError::TooFewFrames {
                frames: self.len(),
                needed: MIN_FRAMES,
            });
        }
        // After a live window the full fit's parameters are stale: start as the batch does.
        let start = match (&self.window, self.first) {
            (Some(_), Some(first)) => match self.measured.iter().position(Option::is_some) {
                Some(k) => {
                    let sk = first
                        * self.relative[1..=k]
                            .iter()
                            .fold(Isometry3::identity(), |a, r| a * r);
                    orientation_start(&first, &sk, &self.measured[k].expect("measured"))
                }
                None => self.parameters,
            },
            _ => self.parameters,
        };
        let problem = OrientationProblem {
            relative: &self.relative,
            measured: &self.measured,
            centre: self.centre,
        };
        let (p, _) = levenberg_marquardt_in(&problem, start, 100, &mut self.workspace);
        if let Some(w) = self.window.take() {
            self.spare_poses = w.poses;
        }
        self.parameters = p;
        let mut finished = std::mem::take(&mut self.finished);
        self.poses_into(&mut finished);
        self.finished = finished;
        Ok(&self.finished)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drift::correct_orientation;
    use crate::orientation::rotation;
    use nalgebra::Translation3;

    /// The sensor's noise per axis, rad.
    const NOISE: f64 = 0.003;

    #[test]
    fn each_frame_is_corrected_at_once_and_the_final_revision_is_the_batch_result() {
        corrected_at_once_and_finally_as_the_batch(90);
    }

    /// Longer than the live window: the live fit slides, the final revision is still the batch.
    #[test]
    fn a_long_sweep_is_corrected_live_over_a_sliding_window() {
        corrected_at_once_and_finally_as_the_batch(3 * LIVE_WINDOW);
    }

    fn corrected_at_once_and_finally_as_the_batch(frames: usize) {
        let centre = Vector3::new(19.0, 22.0, 0.0);
        let o = rotation(-90f64.to_radians(), 0.0, 0.3);
        let (mut truth, mut sensorless) = (Vec::new(), vec![Isometry3::identity()]);
        for f in 0..frames {
            let t = f as f64 / (frames - 1) as f64;
            let r = rotation((3.0 * t).to_radians(), (-1.5 * t).to_radians(), 0.0);
            truth.push(
                Isometry3::translation(0.0, 0.0, 10.0 * t)
                    * Isometry3::from_parts(Translation3::from(centre), r)
                    * Isometry3::translation(-centre.x, -centre.y, 0.0),
            );
        }
        for (f, w) in truth.windows(2).enumerate() {
            let bias = rotation(0.04f64.to_radians(), 0.02f64.to_radians(), 0.0);
            let r = w[0].inverse() * w[1];
            sensorless
                .push(sensorless[f] * Isometry3::from_parts(r.translation, r.rotation * bias));
        }
        let measured: Vec<UnitQuaternion<f64>> = truth
            .iter()
            .enumerate()
            .map(|(f, p)| {
                o * p.rotation
                    * rotation(
                        0.003 * (f as f64 * 1.7).sin(),
                        0.003 * (f as f64).cos(),
                        0.0,
                    )
            })
            .collect();
        let mut inc = IncrementalOrientation::new(centre);
        let mut published = Vec::new();
        for (s, m) in sensorless.iter().zip(&measured) {
            published.push(inc.push(*s, *m));
        }
        let error = |poses: &[Isometry3<f64>]| {
            poses
                .iter()
                .zip(&truth)
                .map(|(q, t)| q.rotation.angle_to(&(o * t.rotation)).to_degrees())
                .fold(0.0, f64::max)
        };
        let sensorless_error = sensorless
            .iter()
            .zip(&truth)
            .map(|(s, t)| s.rotation.angle_to(&t.rotation).to_degrees())
            .fold(0.0, f64::max);
        let batch = correct_orientation(&sensorless, &measured, centre).unwrap();
        let final_revision = inc.finish().unwrap().to_vec();
        // As first published: early frames have only the measurements so far, so they carry the
        // sensor's noise (0.17° per axis here); once the sweep has grown, within 1.5× the
        // batch's error (or 0.1°).
        let (first, batch_error) = (error(&published), error(&batch.poses));
        let later = published[frames / 2..]
            .iter()
            .zip(&truth[frames / 2..])
            .map(|(q, t)| q.rotation.angle_to(&(o * t.rotation)).to_degrees())
            .fold(0.0, f64::max);
        assert!(sensorless_error > 3.0, "{sensorless_error}");
        assert!(
            first < 2.0 * NOISE.to_degrees() * 3f64.sqrt(),
            "first published {first}°"
        );
        assert!(
            later < (1.5 * batch_error).max(0.1),
            "first published, second half {later}°, batch {batch_error}°"
        );
        // The final revision equals the batch result.
        let worst = final_revision
            .iter()
            .zip(&batch.poses)
            .map(|(a, b)| a.rotation.angle_to(&b.rotation).to_degrees())
            .fold(0.0, f64::max);
        assert!(worst < 0.01, "final revision {worst}° from the batch");
    }
}
