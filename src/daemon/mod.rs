//! The daemon: the composition of the MT9-B driver and the RF stage that `freehand run` runs on
//! the cart, and that the demo and the tests build the same way.
//!
//! - [`rf_stage`]: the RF stage (ring → envelope) and the thread it runs on;
//! - [`SensorDriver`]: the MT9-B driver started on the tokio runtime, with its event stream and
//!   counters;
//! - [`run`]: the daemon itself, until its [`Shutdown`] is triggered.

pub mod rf_stage;

use crate::calibrate::file::CalibrationFile;
use crate::config::Config;
use crate::shutdown::Shutdown;
use crate::toml_file::TomlFileError;
use freehand_xbus::{Driver, DriverStats, Event, LinkObserver, Session};
use rf_stage::{RfStageError, RfStageThread};
use std::time::Duration;
use tokio::sync::{mpsc, watch};

/// Why the daemon could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    #[error(transparent)]
    Calibration(#[from] TomlFileError),
    #[error("cannot start: {0}")]
    Start(#[from] std::io::Error),
    #[error("the MT9-B driver task failed: {0}")]
    Driver(#[from] tokio::task::JoinError),
    #[error(transparent)]
    RfStage(#[from] RfStageError),
}

/// Loads the calibration file that `[sensor] calibration` names, if any; errors name the file
/// and the key.
pub fn load_sensor_calibration(config: &Config) -> Result<Option<CalibrationFile>, TomlFileError> {
    config
        .sensor
        .calibration
        .as_deref()
        .map(CalibrationFile::load)
        .transpose()
}

/// The runtime the daemon's async parts (the MT9-B driver) run on.
pub fn runtime() -> std::io::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
}

/// The MT9-B driver running as a task: its events, its counters and its handle.
pub struct SensorDriver {
    pub events: mpsc::Receiver<Event>,
    pub stats: watch::Receiver<DriverStats>,
    /// Ends when the shutdown is triggered, with the session (and its final counters).
    pub task: tokio::task::JoinHandle<Session>,
}

impl SensorDriver {
    /// Starts the driver for the configured port on the current tokio runtime; every link event
    /// also goes to `observer` (a capture recorder) when given.
    pub fn start(
        config: &Config,
        observer: Option<Box<dyn LinkObserver>>,
        shutdown: &Shutdown,
    ) -> SensorDriver {
        let mut driver = Driver::new(
            config.sensor.port_settings(),
            Session::new(config.sensor.session_config()),
        );
        if let Some(o) = observer {
            driver = driver.with_observer(o);
        }
        let stats = driver.stats();
        let (tx, events) = mpsc::channel(1024);
        let task = tokio::spawn(driver.run(tx, shutdown.receiver()));
        SensorDriver {
            events,
            stats,
            task,
        }
    }
}

/// Runs the daemon until `shutdown` is triggered: the MT9-B driver and the RF stage, with their
/// counters logged every 10 s.
pub fn run(config: &Config, shutdown: &Shutdown) -> Result<(), DaemonError> {
    match load_sensor_calibration(config)? {
        Some(c) => {
            let spatial = c.spatial.as_ref().map(|s| s.tilt_yaw_roll_deg);
            tracing::info!(file = %config.sensor.calibration.as_ref().expect("named").display(), tilt_yaw_roll_deg = ?spatial, sensor_offset_s = ?c.sensor_offset_s(), "sensor calibration loaded");
        }
        None => tracing::warn!("no sensor calibration configured ([sensor] calibration): B-scan orientations are not available"),
    }
    let rt = runtime()?;
    rt.block_on(async {
        tracing::info!(port = %config.sensor.port.display(), ring = %config.digitiser.ring.display(), "freehand daemon starting");
        let rf_stage = RfStageThread::spawn(&config.digitiser.ring, &config.envelope)?;
        let mut sensor = SensorDriver::start(config, None, shutdown);
        let mut report = tokio::time::interval(Duration::from_secs(10));
        loop {
            tokio::select! {
                e = sensor.events.recv() => match e {
                    Some(Event::Sample(_)) => {}
                    Some(Event::Identified(d)) => tracing::info!(device = format_args!("{:08X}", d.device_id), product = %d.product_code, "sensor identified"),
                    Some(other) => tracing::info!(event = ?other, "sensor"),
                    None => break,
                },
                _ = report.tick() => {
                    let s = *sensor.stats.borrow();
                    let rf = rf_stage.latest();
                    tracing::info!(samples = s.session.samples, dropped = s.session.dropped_samples,
                        checksum_errors = s.session.decoder.checksum_errors, gaps = s.session.gaps,
                        link_losses = s.link_losses, dropped_events = s.dropped_events,
                        rf_frames = rf.frames, rf_lost = rf.lost, rf_torn = rf.torn, envelope_ms = rf.envelope_ms,
                        rf_latency_us = rf.latency_us, "status");
                }
            }
        }
        sensor.task.await?;
        if let Err(e) = rf_stage.finish() {
            tracing::error!(%e, "RF stage stopped");
        }
        tracing::info!("freehand daemon stopped");
        Ok(())
    })
}
