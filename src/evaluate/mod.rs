//! Evaluations against ground truth: algorithms joined with a session's truth (the simulator's
//! sessions, docs/simulator.md) — the only product module besides the CLI that may use
//! [`crate::sim`].
//!
//! - [`sensorless`]: sensorless tracking against the true poses (the paper's Tables 3 and 4);
//! - [`calibration`]: calibration precision and orientation accuracy (Tables 1 and 2), and the
//!   held orientations of a mechanism session;
//! - [`drift`]: the sweep corrected with the MT9-B against the truth (Tables 3 and 4).

pub mod calibration;
pub mod drift;
pub mod figure;
pub mod sensorless;
