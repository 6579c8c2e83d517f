//! freehand: the acquisition daemon of a hybrid freehand 3D ultrasound cart.
//!
//! This library holds everything the `freehand` binary runs, so that the daemon, the replay of
//! recorded captures, the calibration tools and the tests share one code path:
//! - [`config`]: the typed, validated TOML configuration;
//! - [`acquire`]: the RF stage: ring → envelope, with counters;
//! - [`calibrate`]: line detection, spatial and temporal calibration of the orientation sensor;
//! - [`capture`]: append-only, checksummed capture files, and serial capture record/replay;
//! - [`logging`]: tracing set-up;
//! - [`orientation`]: tilt, yaw and roll about B-scan axes, rotations between frame pairs;
//! - [`signal`]: bandpass filtering and envelope detection of RF frames;
//! - [`sim`]: the acquisition simulator (RF, phantoms, trajectories, sensor streams).
//!
//! The hardware interfaces are crates of their own under `drivers/`: `freehand-xbus` (the MT9-B
//! orientation sensor: protocol, session, serial transport, emulator) and `freehand-clock` (host
//! time and device-clock models).

pub mod acquire;
pub mod calibrate;
pub mod capture;
pub mod config;
pub mod logging;
pub mod orientation;
pub mod sensorless;
pub mod signal;
pub mod sim;

pub use freehand_clock as clock;
pub use freehand_digitiser as digitiser;
pub use freehand_xbus as xbus;
