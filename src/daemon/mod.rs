//! The daemon: the composition of the MT9-B driver and the RF stage that `freehand run` runs on
//! the cart, and that the demo and the tests build the same way.
//!
//! - [`rf_stage`]: the RF stage (ring → envelope, frame clock);
//! - [`pipeline`]: the stages on their threads, joined by lock-free queues, publishing over
//!   iceoryx2;
//! - [`SensorDriver`]: the MT9-B driver started on the tokio runtime, with its event stream and
//!   counters;
//! - [`track`]: the tracking stage's logic, I/O-free (the live stage and a replay drive it);
//! - [`record`] and [`replay`]: what the daemon receives, recorded; a recording replayed
//!   through the same stages to the same output;
//! - [`igtl_server`]: the OpenIGTLink server (3D Slicer, PLUS), when configured;
//! - [`service`]: readiness, status and the watchdog for systemd;
//! - [`run`]: the daemon itself, until its [`Shutdown`] is triggered.

pub mod igtl_server;
mod instrument;
pub mod pipeline;
pub mod record;
pub mod replay;
pub mod rf_stage;
pub mod service;
pub mod track;

use crate::align::AlignConfig;
use crate::calibrate::file::CalibrationFile;
use crate::config::Config;
use crate::publish::{state, ServiceNames};
use crate::sensorless::DecorrelationCurves;
use crate::shutdown::Shutdown;
use crate::toml_file::TomlFileError;
use freehand_xbus::{Driver, DriverStats, Event, LinkObserver, Session};
use pipeline::{OrientationSample, Pipeline, PipelineConfig, StageError};
use std::path::{Path, PathBuf};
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
    #[error("{file}: decorrelation curves: {reason}")]
    Curves { file: PathBuf, reason: String },
    #[error(transparent)]
    Stage(#[from] StageError),
    #[error(transparent)]
    Record(#[from] record::RecordError),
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
    ) -> std::io::Result<SensorDriver> {
        let mut driver = Driver::new(
            config.sensor.port_settings(),
            Session::new(config.sensor.session_config()),
        );
        if let Some(o) = observer {
            driver = driver.with_observer(o)?;
        }
        let stats = driver.stats();
        let (tx, events) = mpsc::channel(1024);
        let task = tokio::spawn(driver.run(tx, shutdown.receiver()));
        Ok(SensorDriver {
            events,
            stats,
            task,
        })
    }
}

/// The pipeline's settings from the configuration, with the calibration file and the curves it
/// names loaded.
pub fn pipeline_config(config: &Config) -> Result<PipelineConfig, DaemonError> {
    let calibration = load_sensor_calibration(config)?;
    match &calibration {
        Some(c) => {
            let spatial = c.spatial.as_ref().map(|s| s.tilt_yaw_roll_deg);
            tracing::info!(file = %config.sensor.calibration.as_ref().expect("named").display(), tilt_yaw_roll_deg = ?spatial, sensor_offset_s = ?c.sensor_offset_s(), "sensor calibration loaded");
        }
        None => tracing::warn!("no sensor calibration configured ([sensor] calibration): poses are not drift-corrected"),
    }
    let curves = match &config.tracking.curves {
        Some(file) => Some(
            DecorrelationCurves::load(file).map_err(|e| DaemonError::Curves {
                file: file.clone(),
                reason: e.to_string(),
            })?,
        ),
        None => {
            tracing::warn!("no decorrelation curves configured ([tracking] curves): the images are not tracked");
            None
        }
    };
    let sensor_offset_s = calibration
        .as_ref()
        .and_then(|c| c.sensor_offset_s())
        .unwrap_or(0.0);
    let mut align = AlignConfig::new(
        sensor_offset_s,
        Duration::from_secs_f64(config.align.max_wait_ms * 1e-3),
        Duration::from_secs_f64(config.align.missing_after_ms * 1e-3),
    );
    align.smoothing = Duration::from_secs_f64(config.align.smoothing_ms * 1e-3);
    Ok(PipelineConfig {
        ring: config.digitiser.ring.clone(),
        envelope: config.envelope.clone(),
        curves,
        r_sb: calibration.as_ref().and_then(|c| c.r_sb()),
        sensor_offset_s,
        align,
        tracking: config.tracking.clone(),
        names: ServiceNames::new(&config.publish.prefix),
        publish_envelopes: config.publish.envelopes,
        realtime_priority: (config.realtime.priority > 0).then_some(config.realtime.priority),
        instrument: None,
        igtl: config.igtl.enabled.then(|| config.igtl.clone()),
    })
}

/// The state names of the status line.
fn state_name(s: u32) -> &'static str {
    match s {
        state::RUNNING => "running",
        state::LOST => "lost",
        state::STALLED => "stalled",
        _ => "waiting",
    }
}

/// The status line (systemd's STATUS=): the devices' states, frames tracked and lost, the sweep.
fn status_line(pipeline: &Pipeline) -> String {
    use std::sync::atomic::Ordering::Relaxed;
    let c = &pipeline.counters;
    let sweep = match (c.sweep.load(Relaxed), c.in_sweep.load(Relaxed)) {
        (0, _) => "no sweep yet".to_string(),
        (n, 1) => format!("sweep {n} on"),
        (n, _) => format!("sweep {n} ended"),
    };
    format!(
        "sensor {}, digitiser {}; {} frames tracked, {} lost, {} dropped; {sweep}",
        state_name(c.sensor_state.load(Relaxed)),
        state_name(c.digitiser_state.load(Relaxed)),
        c.tracked.load(Relaxed),
        c.rf_lost.load(Relaxed),
        c.rf_dropped.load(Relaxed),
    )
}

/// `[realtime] lock_memory`: every page of the process resident, now and later (`mlockall`); a
/// refusal (no `CAP_IPC_LOCK`, or `LimitMEMLOCK` too low) is a warning.
fn lock_memory() {
    use nix::sys::mman::{mlockall, MlockAllFlags};
    match mlockall(MlockAllFlags::MCL_CURRENT | MlockAllFlags::MCL_FUTURE) {
        Ok(()) => tracing::info!("memory locked (mlockall)"),
        Err(e) => {
            tracing::warn!(error = %e, "realtime.lock_memory: mlockall refused (needs CAP_IPC_LOCK or LimitMEMLOCK=infinity); memory not locked")
        }
    }
}

/// Runs the daemon until `shutdown` is triggered or a stage fails: the MT9-B driver feeding the
/// pipeline, counters logged every 10 s; under systemd, READY=1 once the publishers are up, a
/// STATUS= line every 10 s and on the devices' changes, and the watchdog fed from the
/// pipeline's liveness ([`service`]).
///
/// With `record`, everything the daemon receives is recorded into that directory from the
/// start ([`record::Recording`]); a start-recording request on the control service records
/// into a new directory under `[record] dir` until a stop-recording request or the end.
/// `freehand replay` drives the same stages from a recording.
pub fn run(config: &Config, record: Option<&Path>, shutdown: &Shutdown) -> Result<(), DaemonError> {
    let pipeline_config = pipeline_config(config)?;
    let serial = record::SerialSwitch::default();
    let mut recording = record
        .map(|dir| record::Recording::start(dir, config, &serial))
        .transpose()?;
    if config.realtime.lock_memory {
        lock_memory();
    }
    let rt = runtime()?;
    rt.block_on(async {
        tracing::info!(port = %config.sensor.port.display(), ring = %config.digitiser.ring.display(), services = %config.publish.prefix, "freehand daemon starting");
        let mut service = service::Service::from_environment();
        let mut sensor = SensorDriver::start(config, Some(Box::new(serial.clone())), shutdown)?;
        let (mut pipeline, mut sink) = Pipeline::start(pipeline_config, sensor.stats.clone(), shutdown)?;
        if let Some(taps) = recording.as_mut().and_then(|r| r.taps()) {
            // A new pipeline's inboxes are empty.
            let _ = pipeline.record(taps);
        }
        let mut requests = tokio::time::interval(Duration::from_millis(100));
        let mut report = tokio::time::interval(Duration::from_secs(10));
        let mut watchdog = tokio::time::interval(service.ping_interval().unwrap_or(Duration::from_secs(1)));
        let mut ready = false;
        let mut stopping = shutdown.receiver();
        loop {
            tokio::select! {
                e = sensor.events.recv() => match e {
                    Some(Event::Sample(s)) => sink.push(OrientationSample { acquired: s.time.acquired, q_gs: s.q_gs }),
                    Some(Event::Identified(d)) => tracing::info!(device = format_args!("{:08X}", d.device_id), product = %d.product_code, "sensor identified"),
                    Some(Event::Measuring(c)) => {
                        sink.set_state(state::RUNNING);
                        tracing::info!(period = c.period, "sensor measuring");
                        service.status(&status_line(&pipeline));
                    }
                    // The driver closing the line as the daemon stops is no loss.
                    Some(Event::Failed(_)) if shutdown.is_triggered() => {}
                    Some(Event::Failed(f)) => {
                        sink.set_state(state::LOST);
                        tracing::warn!(%f, "sensor connection lost");
                        service.status(&status_line(&pipeline));
                    }
                    Some(Event::Gap(g)) => tracing::warn!(
                        missed_samples = g.missed_samples,
                        duration_ms = format_args!("{:.0}", g.duration().as_secs_f64() * 1e3),
                        "sensor gap: samples missed"
                    ),
                    Some(other) => tracing::info!(event = ?other, "sensor"),
                    None => break,
                },
                // A signal, or a stage that ended (it triggers the shutdown; its error comes
                // from `finish`); the driver then ends and closes its events.
                _ = stopping.changed() => {}
                _ = requests.tick() => {
                    use std::sync::atomic::Ordering::Relaxed;
                    match pipeline.counters.record_request.swap(0, Relaxed) {
                        pipeline::RECORD_START if recording.is_none() && !shutdown.is_triggered() => {
                            let seconds = std::time::SystemTime::now()
                                .duration_since(std::time::UNIX_EPOCH)
                                .map_or(0, |d| d.as_secs());
                            let dir = config.record.dir.join(format!("recording-{seconds}"));
                            match record::Recording::start(&dir, config, &serial) {
                                Ok(mut r) => {
                                    let mut taps = r.taps();
                                    while let Some(t) = taps.take() {
                                        if let Err(back) = pipeline.record(t) {
                                            taps = Some(back);
                                            tokio::time::sleep(Duration::from_millis(5)).await;
                                        }
                                    }
                                    recording = Some(r);
                                }
                                Err(e) => tracing::error!(%e, "start-recording refused"),
                            }
                        }
                        pipeline::RECORD_START => tracing::warn!("start-recording: a recording is on already"),
                        pipeline::RECORD_STOP => match recording.take() {
                            Some(r) => {
                                // The stages give their taps back (tracking restarts), then the
                                // recording ends.
                                while !pipeline.stop_recording() && !shutdown.is_triggered() {
                                    tokio::time::sleep(Duration::from_millis(5)).await;
                                }
                                while !pipeline.taps_taken() && !shutdown.is_triggered() {
                                    tokio::time::sleep(Duration::from_millis(5)).await;
                                }
                                finish_recording(r)?;
                            }
                            None => tracing::warn!("stop-recording: no recording is on"),
                        },
                        _ => {}
                    }
                }
                _ = watchdog.tick() => {
                    use std::sync::atomic::Ordering::Acquire;
                    if !ready && pipeline.counters.publishing.load(Acquire) {
                        ready = true;
                        service.ready(&status_line(&pipeline));
                        tracing::info!("ready: publishers up");
                    }
                    if ready && !shutdown.is_triggered() {
                        let stuck = service.check(pipeline.turns());
                        if !stuck.is_empty() {
                            tracing::error!(?stuck, "pipeline stages stuck: no watchdog ping");
                        }
                    }
                }
                _ = report.tick() => {
                    if ready {
                        service.status(&status_line(&pipeline));
                    }
                    let s = *sensor.stats.borrow();
                    let c = &pipeline.counters;
                    let n = |a: &std::sync::atomic::AtomicU64| a.load(std::sync::atomic::Ordering::Relaxed);
                    tracing::info!(samples = s.session.samples, dropped = s.session.dropped_samples,
                        checksum_errors = s.session.decoder.checksum_errors, gaps = s.session.gaps,
                        link_losses = s.link_losses, rf_frames = n(&c.rf_frames), rf_lost = n(&c.rf_lost),
                        rf_dropped = n(&c.rf_dropped), tracked = n(&c.tracked),
                        orientation_extrapolated = n(&c.orientation_extrapolated),
                        orientation_refined = n(&c.orientation_refined),
                        orientation_missing = n(&c.orientation_missing),
                        poses = n(&c.poses_published), "status");
                }
            }
            if shutdown.is_triggered() && sensor.task.is_finished() {
                break;
            }
        }
        service.stopping();
        sensor.task.await?;
        let c = &pipeline.counters;
        let n = |a: &std::sync::atomic::AtomicU64| a.load(std::sync::atomic::Ordering::Relaxed);
        tracing::info!(tracked = n(&c.tracked), extrapolated = n(&c.orientation_extrapolated),
            refined = n(&c.orientation_refined), sweeps_finished_inline = n(&c.sweeps_finished_inline),
            poses = n(&c.poses_published), "pipeline counters");
        let result = pipeline.finish();
        if let Some(r) = recording {
            finish_recording(r)?;
        }
        tracing::info!("freehand daemon stopped");
        Ok(result?)
    })
}

/// Ends a recording (its stages' taps given back or the stages ended) and says what it holds.
fn finish_recording(r: record::Recording) -> Result<(), DaemonError> {
    let dir = r.dir().to_path_buf();
    let meta = r.finish()?;
    tracing::info!(dir = %dir.display(), rf_frames = meta.rf_frames, steps = meta.steps,
        serial_records = meta.serial_records, exact = meta.exact(),
        write_error = meta.write_error.as_deref().unwrap_or("none"), "recording finished");
    Ok(())
}
