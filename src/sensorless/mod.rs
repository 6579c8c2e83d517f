//! Sensorless tracking: probe motion from the images (in-plane registration, out-of-plane
//! speckle decorrelation), with its bias reductions (rotation compensation, speckle selection,
//! noise compensation); docs/sensorless.md.
//!
//! - [`curves`]: decorrelation curves per depth band, calibration file, monotone look-up;
//! - [`tracker`]: the streaming tracker (patch matching, distances, plane fits, references,
//!   direction of motion);
//! - [`calibrate`]: curves from frames at known elevational positions.
//!
//! The evaluation against a simulated session's truth is [`crate::evaluate::sensorless`].

pub mod calibrate;
pub mod curves;
pub mod tracker;

pub use curves::DecorrelationCurves;
pub use tracker::{PatchGrid, SensorlessTracker, StepRange, TrackedFrame};
