//! Sensorless tracking: probe motion from the images (in-plane registration, out-of-plane
//! speckle decorrelation). Work in progress (issue 5): curves and the streaming tracker are here;
//! the bias reduction (noise compensation, coherency) and the evaluation goals are not yet met.
//!
//! - [`curves`]: decorrelation curves per depth band, calibration file, monotone look-up;
//! - [`tracker`]: the streaming tracker (patch matching, distances, plane fits, references,
//!   direction of motion);
//! - [`calibrate`]: curves from frames at known elevational positions (the simulator's);
//! - [`evaluate`]: the tracker over a simulated session against its ground truth.

pub mod calibrate;
pub mod curves;
pub mod evaluate;
pub mod tracker;

pub use curves::DecorrelationCurves;
pub use tracker::{PatchGrid, SensorlessTracker, TrackedFrame};
