//! freehand: the acquisition daemon of a hybrid freehand 3D ultrasound cart.
//!
//! This library holds everything the `freehand` binary runs, so that the daemon, the replay of
//! recorded captures, the calibration tools and the tests share one code path. Layers point one
//! way (docs/architecture.md):
//! - algorithms, plain inputs, no files: [`signal`] (bandpass and envelope of RF frames),
//!   [`sensorless`] (tracking by speckle decorrelation), [`calibrate`] (line detection, spatial
//!   and temporal calibration of the orientation sensor, and the calibration inputs read from
//!   recordings), [`orientation`] (tilt, yaw and roll about B-scan axes), [`reconstruct`]
//!   (volume reconstruction, its files and its inputs from sessions and sequence files);
//! - formats: [`capture`] (append-only capture files, sequence files), [`session_dir`] (the
//!   session-directory format and its export to sequence files), [`toml_file`] (the TOML files'
//!   reader), [`config`] (the typed configuration), [`igtl`] (OpenIGTLink messages), [`glyphs`]
//!   (the bitmap font of burnt-in annotations and figures);
//! - [`daemon`]: the composition of the drivers and the stages; [`shutdown`]: the one
//!   cancellation token of every long-running command; [`logging`]: tracing set-up;
//! - [`sim`]: the acquisition simulator, standing in for the hardware; [`evaluate`]: algorithms
//!   against a session's truth (the only product module that uses [`sim`]).
//!
//! The hardware interfaces are crates of their own under `drivers/`: `freehand-xbus` (the MT9-B
//! orientation sensor: protocol, session, connection policy, serial transport, emulator),
//! `freehand-digitiser` (the RF ring) and `freehand-clock` (host time and device-clock models).

pub mod align;
pub mod calibrate;
pub mod capture;
pub mod config;
pub mod daemon;
pub mod drift;
pub mod evaluate;
pub mod glyphs;
pub mod hybrid;
pub mod igtl;
pub mod logging;
pub mod memory;
pub mod optimize;
pub mod orientation;
pub mod publish;
pub mod reconstruct;
pub mod sensorless;
pub mod session_dir;
pub mod shutdown;
pub mod signal;
pub mod sim;
pub mod toml_file;

pub use freehand_clock as clock;
pub use freehand_digitiser as digitiser;
pub use freehand_xbus as xbus;
