//! Drift correction, the paper's core (DESIGN.md): the orientation sensor removes the angular
//! drift of the sensorless reconstruction and filters its biased distance estimates; a 6-DOF
//! tracker removes the drift in all six degrees of freedom. Plain, deterministic, I/O-free
//! components that the daemon, the evaluation and the tests share.
//!
//! - [`ransac`]: the RANSAC filter of a frame pair's distance estimates, the measured relative
//!   orientation fixing the plane's slopes;
//! - [`correction`]: batch correction of a finished sweep — orientation-only (MT9-B) and 6-DOF
//!   (tracker), cubic correction curves fitted by Levenberg–Marquardt;
//! - [`incremental`]: the orientation-only correction during the sweep, with revisions, whose
//!   final revision is the batch result;
//! - [`incremental_six_dof`]: the 6-DOF correction during the sweep, the same way (for the
//!   evaluation: the daemon has no tracker stream yet);
//! - [`fusion`]: the tracker's orientation turned halfway to the MT9-B's inclination (tilt and
//!   roll from gravity, the heading the tracker's), for a session with both;
//! - [`magnetic`]: magnetic disturbance of the sensor's heading, seen against the images' own
//!   yaw; the disturbed measurements repaired (heading from the images, tilt and roll kept);
//! - [`sweep`]: sweep boundaries — motion starts a sweep, stillness ends it, requests override.
//!
//! The tracker feeds the filter itself (`SensorlessTracker::push_oriented`); the evaluation is
//! `crate::evaluate::drift`.

pub mod correction;
pub mod fusion;
pub mod incremental;
pub mod incremental_six_dof;
pub mod magnetic;
pub mod ransac;
pub mod sweep;

pub use correction::{
    correct_orientation, correct_six_dof, correct_six_dof_weighted, CorrectedSweep,
    CorrectionError, SixDofCurves,
};
pub use fusion::{fuse_orientations, OrientationFusion};
pub use incremental::IncrementalOrientation;
pub use incremental_six_dof::IncrementalSixDof;
pub use ransac::{filter, DistanceEstimate, FilteredPlane};
