//! The `freehand` command line: the daemon, the demo on simulated hardware, and the tools around
//! the hardware interfaces (emulate, probe, stream, record, replay, decode).

use clap::{Args, Parser, Subcommand};
use freehand::acquire::{run_rf_stage, RfStageStats};
use freehand::capture::rf::{RfCaptureSource, RfRecorder};
use freehand::capture::serial::{self, SerialRecorder};
use freehand::config::Config;
use freehand::digitiser::emulator::{self as digitiser_emulator, FrameSource, TestPattern};
use freehand::digitiser::{Geometry, ReadEvent, RfFrame, RingReader, RingWriter};
use freehand::xbus::emulator::{self, EmulatorOptions, SensorErrors, StoredSettings};
use freehand::xbus::inspect::Inspector;
use freehand::xbus::message::baud_code;
use freehand::xbus::{Driver, DriverStats, Event, LinkObserver, Sample, Session};
use std::error::Error;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, watch};

mod cli {
    pub mod calibrate;
}

type CliResult = Result<(), Box<dyn Error>>;

#[derive(Parser)]
#[command(
    name = "freehand",
    version,
    about = "Acquisition daemon for hybrid freehand 3D ultrasound"
)]
struct Cli {
    /// Configuration file (TOML); built-in defaults (config/freehand.toml) when absent.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the daemon: stream the orientation sensor named in the configuration.
    Run,
    /// Run the whole chain on simulated hardware and print what it does.
    Demo {
        /// How long to run.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
    },
    /// The MT9-B orientation sensor.
    #[command(subcommand)]
    Sensor(SensorCommand),
    /// Xbus protocol tools.
    #[command(subcommand)]
    Xbus(XbusCommand),
    /// The digitiser's shared-memory RF ring.
    #[command(subcommand)]
    Digitiser(DigitiserCommand),
    /// The acquisition simulator.
    #[command(subcommand)]
    Sim(SimCommand),
    /// Sensorless tracking tools.
    #[command(subcommand)]
    Sensorless(SensorlessCommand),
    /// Calibration of the orientation sensor: spatial (R_SB) and temporal (lag).
    #[command(subcommand)]
    Calibrate(cli::calibrate::CalibrateCommand),
    /// Export a session (images and poses) as sequence files for 3D Slicer / PLUS.
    Export {
        /// A session directory (rf.cap; truth and tracker.cap when present).
        session: PathBuf,
        /// The video sequence to write (.igs.mha, .mhd, .seq.nrrd, .igs.nrrd).
        #[arg(long)]
        out: PathBuf,
        /// Also write the tracker's own stream as a tracker-only sequence.
        #[arg(long)]
        tracker_out: Option<PathBuf>,
        /// Compress the pixel data (zlib; gzip in NRRD).
        #[arg(long)]
        compress: bool,
    },
    /// Evaluations against ground truth.
    #[command(subcommand)]
    Evaluate(EvaluateCommand),
}

#[derive(Subcommand)]
enum SensorlessCommand {
    /// Calibrate decorrelation curves from a session of pure elevational steps
    /// (config/scenarios/decorrelation-steps.toml).
    Calibrate {
        session: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Subcommand)]
enum EvaluateCommand {
    /// Track a simulated session from its images and compare with the truth (length and tilt,
    /// forward and reverse parts).
    Sensorless {
        session: PathBuf,
        /// Decorrelation curves (from `freehand sensorless calibrate`).
        #[arg(long)]
        curves: PathBuf,
        #[arg(long)]
        json: bool,
        /// Write the plot of elevational offset and tilt against frame number (SVG).
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Compensate the decorrelation caused by rotation (tilt) between frames.
        #[arg(long)]
        rotation_compensation: bool,
        /// Leave out patches that are not fully developed speckle (intensity contrast > 1.5).
        #[arg(long)]
        speckle_selection: bool,
        /// Compensate the correlation lost to electronic noise (per-patch SNR from the RF above
        /// the band).
        #[arg(long)]
        noise_compensation: bool,
    },
    /// Repeated spatial calibrations: spread of roll, yaw and tilt about the mean (Table 1).
    CalibrationPrecision(cli::calibrate::PrecisionArgs),
    /// The mechanism experiment: errors of the rotations between all pairs of held
    /// orientations, with each calibration (Table 2).
    OrientationAccuracy(cli::calibrate::AccuracyArgs),
}

#[derive(Subcommand)]
enum SimCommand {
    /// Render a scenario into a session directory (captures, ground truth, metadata).
    Run {
        scenario: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Subcommand)]
enum DigitiserCommand {
    /// Create a ring and commit frames into it at a frame rate, as the digitiser does.
    Emulate {
        /// The ring file (e.g. /dev/shm/freehand-rf).
        #[arg(long)]
        ring: PathBuf,
        #[arg(long, default_value_t = 30.0)]
        fps: f64,
        /// "pattern" (synthetic point targets), an RF capture file, or a simulator session
        /// directory (its rf.cap), played at --fps.
        #[arg(long, default_value = "pattern")]
        source: String,
        /// Slots in the ring.
        #[arg(long, default_value_t = 32)]
        slots: u32,
        /// Stop after this many frames.
        #[arg(long)]
        frames: Option<u64>,
        /// Geometry of the test pattern (defaults: the cart's 127 × 3818).
        #[arg(long, default_value_t = 127)]
        vectors: u32,
        #[arg(long, default_value_t = 3818)]
        samples: u32,
    },
    /// Record the frames of a ring to an RF capture (losses included).
    Record {
        #[arg(long)]
        ring: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        seconds: Option<f64>,
        #[arg(long)]
        frames: Option<u64>,
    },
    /// Commit the frames of an RF capture into a ring, at the recorded pace or at --fps.
    Replay {
        file: PathBuf,
        #[arg(long)]
        ring: PathBuf,
        #[arg(long)]
        fps: Option<f64>,
        #[arg(long, default_value_t = 32)]
        slots: u32,
    },
}

#[derive(Args, Clone)]
struct PortArgs {
    /// Serial port (overrides sensor.port).
    #[arg(long)]
    port: Option<PathBuf>,
    /// Baud rate, or "auto" (overrides sensor.baud).
    #[arg(long)]
    baud: Option<String>,
}

#[derive(Subcommand)]
enum SensorCommand {
    /// Run an emulated MT9-B on a pseudo-terminal and print its path.
    Emulate(EmulateArgs),
    /// Connect, identify and configure the sensor, print what it is, and exit.
    Probe(PortArgs),
    /// Stream samples as NDJSON on stdout.
    Stream {
        #[command(flatten)]
        port: PortArgs,
        /// Stop after this long (default: until interrupted).
        #[arg(long)]
        seconds: Option<f64>,
    },
    /// Record the raw serial stream (with every link event) to a capture file.
    Record {
        #[command(flatten)]
        port: PortArgs,
        /// The capture to write (never overwritten).
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        seconds: Option<f64>,
    },
    /// Replay a serial capture through the same session code; samples as NDJSON on stdout.
    Replay {
        file: PathBuf,
        /// At the recorded pace instead of as fast as possible.
        #[arg(long)]
        realtime: bool,
        /// Print only the summary.
        #[arg(long)]
        quiet: bool,
    },
}

#[derive(Args)]
struct EmulateArgs {
    /// A simulator session directory: the device follows its trajectory, with its calibration,
    /// latency and sensor errors (time 0 = when the emulator starts).
    #[arg(long)]
    source: Option<PathBuf>,
    /// Stable path of the emulated port (a symlink to the current pty).
    #[arg(long, default_value = "/tmp/freehand-mt9b")]
    link: PathBuf,
    /// The device's baud rate.
    #[arg(long, default_value_t = 115_200)]
    baud: u32,
    /// Probability that a byte sent to the host has a bit flipped.
    #[arg(long, default_value_t = 0.0)]
    corrupt_rate: f64,
    /// Probability that a byte sent to the host is lost.
    #[arg(long, default_value_t = 0.0)]
    drop_rate: f64,
    /// Seed of the line faults and the sensor noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// USB-serial latency timer in ms (bytes arrive in bursts this far apart).
    #[arg(long, default_value_t = 16.0)]
    usb_latency_ms: f64,
    /// Device clock error in ppm (positive: slow).
    #[arg(long, default_value_t = 300.0)]
    clock_drift_ppm: f64,
    /// Orientation noise, degrees per axis.
    #[arg(long, default_value_t = 0.3)]
    noise_deg: f64,
    /// Magnetic disturbance: peak heading error (degrees) at --magnetic-at seconds.
    #[arg(long, default_value_t = 0.0)]
    magnetic_peak_deg: f64,
    #[arg(long, default_value_t = 30.0)]
    magnetic_at: f64,
    /// Stall (send nothing) every N seconds, for --stall-for seconds.
    #[arg(long)]
    stall_every: Option<f64>,
    #[arg(long, default_value_t = 0.5)]
    stall_for: f64,
    /// Unplug every N seconds, for --unplug-for seconds.
    #[arg(long)]
    unplug_every: Option<f64>,
    #[arg(long, default_value_t = 1.0)]
    unplug_for: f64,
}

#[derive(Subcommand)]
enum XbusCommand {
    /// Decode a file of raw Xbus bytes (as read from a port): one JSON object per message.
    Decode { file: PathBuf },
}

fn main() {
    let cli = Cli::parse();
    let config = match &cli.config {
        Some(path) => Config::load(path),
        None => Ok(Config::default()),
    };
    let config = match config {
        Ok(c) => c,
        Err(e) => {
            eprintln!("freehand: {e}");
            std::process::exit(2);
        }
    };
    // The demo narrates for a person: only warnings from the log unless asked otherwise.
    let level = match (&cli.command, &cli.config) {
        (Command::Demo { .. }, None) => "warn",
        _ => config.log.level.as_str(),
    };
    freehand::logging::init(level);
    let result = match cli.command {
        Command::Run => run_daemon(&config),
        Command::Demo { seconds } => demo(&config, secs(seconds)),
        Command::Sensor(SensorCommand::Emulate(args)) => emulate(args),
        Command::Sensor(SensorCommand::Probe(port)) => probe(&config, &port),
        Command::Sensor(SensorCommand::Stream { port, seconds }) => {
            stream(&config, &port, seconds.map(secs), None)
        }
        Command::Sensor(SensorCommand::Record { port, out, seconds }) => {
            stream(&config, &port, seconds.map(secs), Some(out))
        }
        Command::Sensor(SensorCommand::Replay {
            file,
            realtime,
            quiet,
        }) => replay(&file, realtime, quiet),
        Command::Xbus(XbusCommand::Decode { file }) => decode(&file),
        Command::Digitiser(DigitiserCommand::Emulate {
            ring,
            fps,
            source,
            slots,
            frames,
            vectors,
            samples,
        }) => digitiser_emulate(&ring, fps, &source, slots, frames, vectors, samples),
        Command::Digitiser(DigitiserCommand::Record {
            ring,
            out,
            seconds,
            frames,
        }) => digitiser_record(&ring, &out, seconds.map(secs), frames),
        Command::Digitiser(DigitiserCommand::Replay {
            file,
            ring,
            fps,
            slots,
        }) => digitiser_replay(&file, &ring, fps, slots),
        Command::Sim(SimCommand::Run { scenario, out }) => sim_run(&scenario, &out),
        Command::Sensorless(SensorlessCommand::Calibrate { session, out }) => {
            sensorless_calibrate(&session, &out)
        }
        Command::Evaluate(EvaluateCommand::Sensorless {
            session,
            curves,
            json,
            plot,
            rotation_compensation,
            speckle_selection,
            noise_compensation,
        }) => evaluate_sensorless(
            &session,
            &curves,
            json,
            plot.as_deref(),
            freehand::sensorless::evaluate::BiasReduction {
                rotation: rotation_compensation,
                speckle_selection,
                noise: noise_compensation,
            },
        ),
        Command::Evaluate(EvaluateCommand::CalibrationPrecision(args)) => {
            cli::calibrate::evaluate_precision(args)
        }
        Command::Evaluate(EvaluateCommand::OrientationAccuracy(args)) => {
            cli::calibrate::evaluate_accuracy(args)
        }
        Command::Calibrate(c) => cli::calibrate::calibrate(c),
        Command::Export {
            session,
            out,
            tracker_out,
            compress,
        } => cli::calibrate::export(&session, &out, tracker_out.as_deref(), compress),
    };
    if let Err(e) = result {
        eprintln!("freehand: {e}");
        std::process::exit(1);
    }
}

fn secs(s: f64) -> Duration {
    Duration::from_secs_f64(s.max(0.0))
}

fn runtime() -> Result<tokio::runtime::Runtime, Box<dyn Error>> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?)
}

/// The configuration with the command line's port and baud applied.
fn with_port(config: &Config, port: &PortArgs) -> Result<Config, Box<dyn Error>> {
    let mut c = config.clone();
    if let Some(p) = &port.port {
        c.sensor.port = p.clone();
    }
    if let Some(b) = &port.baud {
        c.sensor.baud = match b.parse::<u32>() {
            Ok(rate) => freehand::config::BaudValue::Rate(rate),
            Err(_) => freehand::config::BaudValue::Word(b.clone()),
        };
    }
    c.validate(Path::new("the command line"))?;
    Ok(c)
}

/// A shutdown signal that turns true on Ctrl-C, SIGTERM, or after `limit`.
fn shutdown_on_signal(limit: Option<Duration>) -> watch::Receiver<bool> {
    let (tx, rx) = watch::channel(false);
    tokio::spawn(async move {
        let mut term =
            tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
        let sigterm = async {
            match term.as_mut() {
                Some(t) => {
                    t.recv().await;
                }
                None => std::future::pending().await,
            }
        };
        let deadline = async {
            match limit {
                Some(d) => tokio::time::sleep(d).await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = sigterm => {}
            _ = deadline => {}
        }
        let _ = tx.send(true);
    });
    rx
}

/// Starts the sensor driver; returns its event stream, its counters and its task.
fn start_driver(
    config: &Config,
    observer: Option<Box<dyn LinkObserver>>,
    shutdown: watch::Receiver<bool>,
) -> (
    mpsc::Receiver<Event>,
    watch::Receiver<DriverStats>,
    tokio::task::JoinHandle<Session>,
) {
    let mut driver = Driver::new(
        config.sensor.port_settings(),
        Session::new(config.sensor.session_config()),
    );
    if let Some(o) = observer {
        driver = driver.with_observer(o);
    }
    let stats = driver.stats();
    let (tx, rx) = mpsc::channel(1024);
    let task = tokio::spawn(driver.run(tx, shutdown));
    (rx, stats, task)
}

/// The RF stage (ring → envelope) on a thread of its own, its latest counters shared.
struct RfStageThread {
    stop: Arc<AtomicBool>,
    stats: Arc<std::sync::Mutex<RfStageStats>>,
    handle: std::thread::JoinHandle<Result<RfStageStats, freehand::acquire::AcquireError>>,
}

impl RfStageThread {
    /// Starts reading `ring`; it runs until `stop` is set (or [`RfStageThread::finish`]).
    fn spawn(
        ring: &Path,
        envelope: &freehand::signal::EnvelopeConfig,
        stop: Arc<AtomicBool>,
    ) -> std::io::Result<RfStageThread> {
        let stats = Arc::new(std::sync::Mutex::new(RfStageStats::default()));
        let (ring, envelope, flag, shared) = (
            ring.to_path_buf(),
            envelope.clone(),
            stop.clone(),
            stats.clone(),
        );
        let handle = std::thread::Builder::new()
            .name("rf-stage".into())
            .spawn(move || {
                run_rf_stage(&ring, &envelope, &flag, |_, s| {
                    if let Ok(mut latest) = shared.lock() {
                        *latest = *s;
                    }
                })
            })?;
        Ok(RfStageThread {
            stop,
            stats,
            handle,
        })
    }

    fn latest(&self) -> RfStageStats {
        self.stats.lock().map(|s| *s).unwrap_or_default()
    }

    /// Stops the stage and returns its final counters.
    fn finish(self) -> Result<RfStageStats, Box<dyn Error>> {
        self.stop.store(true, Ordering::SeqCst);
        Ok(self.handle.join().map_err(|_| "the RF stage panicked")??)
    }
}

fn run_daemon(config: &Config) -> CliResult {
    match config.sensor.load_calibration()? {
        Some(c) => {
            let spatial = c.spatial.as_ref().map(|s| s.tilt_yaw_roll_deg);
            tracing::info!(file = %config.sensor.calibration.as_ref().expect("named").display(), tilt_yaw_roll_deg = ?spatial, sensor_offset_s = ?c.sensor_offset_s(), "sensor calibration loaded");
        }
        None => tracing::warn!("no sensor calibration configured ([sensor] calibration): B-scan orientations are not available"),
    }
    let rt = runtime()?;
    rt.block_on(async {
        let shutdown = shutdown_on_signal(None);
        tracing::info!(port = %config.sensor.port.display(), ring = %config.digitiser.ring.display(), "freehand daemon starting");
        let rf_stage = RfStageThread::spawn(&config.digitiser.ring, &config.envelope, Arc::new(AtomicBool::new(false)))?;
        let (mut events, stats, task) = start_driver(config, None, shutdown);
        let mut report = tokio::time::interval(Duration::from_secs(10));
        loop {
            tokio::select! {
                e = events.recv() => match e {
                    Some(Event::Sample(_)) => {}
                    Some(Event::Identified(d)) => tracing::info!(device = format_args!("{:08X}", d.device_id), product = %d.product_code, "sensor identified"),
                    Some(other) => tracing::info!(event = ?other, "sensor"),
                    None => break,
                },
                _ = report.tick() => {
                    let s = *stats.borrow();
                    let rf = rf_stage.latest();
                    tracing::info!(samples = s.session.samples, dropped = s.session.dropped_samples,
                        checksum_errors = s.session.decoder.checksum_errors, gaps = s.session.gaps,
                        link_losses = s.link_losses, dropped_events = s.dropped_events,
                        rf_frames = rf.frames, rf_lost = rf.lost, rf_torn = rf.torn, envelope_ms = rf.envelope_ms,
                        rf_latency_us = rf.latency_us, "status");
                }
            }
        }
        task.await?;
        if let Err(e) = rf_stage.finish() {
            tracing::error!(%e, "RF stage stopped");
        }
        tracing::info!("freehand daemon stopped");
        Ok(())
    })
}

fn demo(config: &Config, seconds: Duration) -> CliResult {
    let link = std::env::temp_dir().join(format!("freehand-demo-mt9b-{}", std::process::id()));
    let mut options = EmulatorOptions::new(&link);
    options.corrupt_rate = 1e-4;
    options.spec.errors = SensorErrors {
        magnetic_peak_deg: 8.0,
        magnetic_at_s: 7.0,
        magnetic_width_s: 1.0,
        ..SensorErrors::default()
    };
    let emulator = emulator::spawn(options)?;
    let unplug_at = Duration::from_secs(4);
    println!(
        "freehand demo: emulated MT9-B on {} (link {})",
        emulator.pty_path(),
        link.display()
    );
    println!(
        "  unplug at {:.0} s for 1 s, 1e-4 of the bytes corrupted, magnetic disturbance near 7 s",
        unplug_at.as_secs_f64()
    );
    let mut c = config.clone();
    c.sensor.port = link.clone();
    // The digitiser: the synthetic pattern at 30 frames/s into a ring, read by the RF stage.
    let ring = std::env::temp_dir().join(format!("freehand-demo-rf-{}", std::process::id()));
    let stop_rf = Arc::new(AtomicBool::new(false));
    let geometry = Geometry::linear_probe();
    let mut writer = RingWriter::create(&ring, geometry, 32)?;
    println!(
        "  digitiser: {} × {} RF frames at 30 frames/s into {}",
        geometry.vectors,
        geometry.samples,
        ring.display()
    );
    let digitiser = {
        let stop = stop_rf.clone();
        std::thread::spawn(move || {
            digitiser_emulator::run(
                &mut writer,
                &mut TestPattern::new(geometry, 30.0),
                Some(30.0),
                None,
                &stop,
            )
        })
    };
    let rf_stage = RfStageThread::spawn(&ring, &c.envelope, stop_rf.clone())?;
    let rt = runtime()?;
    rt.block_on(async {
        let shutdown = shutdown_on_signal(Some(seconds));
        let (mut events, stats, task) = start_driver(&c, None, shutdown);
        let start = Instant::now();
        let mut last_print = Instant::now() - Duration::from_secs(1);
        let mut unplugged = false;
        let mut latest: Option<Sample> = None;
        while let Some(e) = events.recv().await {
            if !unplugged && start.elapsed() >= unplug_at {
                emulator.unplug(Duration::from_secs(1));
                unplugged = true;
            }
            match e {
                Event::Sample(s) => latest = Some(s),
                Event::Identified(d) => println!("  identified {} {:08X}, firmware {}.{}.{}", d.product_code, d.device_id, d.firmware.0, d.firmware.1, d.firmware.2),
                Event::Measuring(c) => println!("  measuring: period {} (1/115200 s), output mode 0x{:04X}, settings 0x{:08X}", c.period, c.output_mode.0, c.output_settings.0),
                Event::Gap(g) => println!("  gap of {:.2} s in the stream, {} samples missed", g.duration().as_secs_f64(), g.missed_samples),
                Event::Failed(f) => println!("  session: {f}; reconnecting"),
                Event::DeviceError(code) => println!("  device error {code}"),
            }
            if last_print.elapsed() >= Duration::from_millis(500) {
                last_print = Instant::now();
                if let Some(s) = latest {
                    let (roll, pitch, yaw) = s.q_gs.euler_angles();
                    let st = *stats.borrow();
                    let rf = rf_stage.latest();
                    println!(
                        "  t {:5.1} s  #{:<5} roll {:6.1}°  pitch {:6.1}°  yaw {:6.1}°  | samples {} dropped {} checksum errors {} gaps {} clock {:+.0} ppm | RF frames {} lost {} envelope {:.2} ms latency {:.0} µs",
                        start.elapsed().as_secs_f64(),
                        s.time.counter,
                        roll.to_degrees(),
                        pitch.to_degrees(),
                        yaw.to_degrees(),
                        st.session.samples,
                        st.session.dropped_samples,
                        st.session.decoder.checksum_errors,
                        st.session.gaps,
                        st.clock_rate_error_ppm.unwrap_or(0.0),
                        rf.frames,
                        rf.lost,
                        rf.envelope_ms,
                        rf.latency_us,
                    );
                }
            }
        }
        let session = task.await?;
        stop_rf.store(true, Ordering::SeqCst);
        let committed = digitiser.join().map_err(|_| "the digitiser emulator panicked")?;
        let rf = rf_stage.finish()?;
        let _ = std::fs::remove_file(&ring);
        let s = session.stats();
        println!(
            "done: MT9-B {} samples, {} dropped, {} rejected by the neighbour check, {} checksum errors, {} garbage bytes, {} gaps, {} connections",
            s.samples, s.dropped_samples, s.rejected_counters, s.decoder.checksum_errors, s.decoder.garbage_bytes, s.gaps, s.connections
        );
        println!(
            "      RF {} frames committed, {} enveloped, {} lost, envelope {:.2} ms/frame, commit → envelope {:.0} µs (worst {:.0} µs)",
            committed.frames, rf.frames, rf.lost, rf.envelope_ms, rf.latency_us, rf.latency_max_us
        );
        Ok(())
    })
}

fn emulate(a: EmulateArgs) -> CliResult {
    let baud_code = baud_code(a.baud)
        .ok_or_else(|| format!("--baud {}: not a rate the MT9-B supports", a.baud))?;
    let mut options = EmulatorOptions::new(&a.link);
    options.spec.settings = StoredSettings {
        baud_code,
        ..StoredSettings::default()
    };
    options.spec.clock_drift_ppm = a.clock_drift_ppm;
    options.spec.errors = SensorErrors {
        noise_deg: a.noise_deg,
        magnetic_peak_deg: a.magnetic_peak_deg,
        magnetic_at_s: a.magnetic_at,
        seed: a.seed,
        ..SensorErrors::default()
    };
    options.corrupt_rate = a.corrupt_rate;
    options.drop_rate = a.drop_rate;
    options.fault_seed = a.seed;
    options.usb_latency = secs(a.usb_latency_ms / 1000.0);
    if let Some(dir) = &a.source {
        let scenario = freehand::sim::Scenario::of_session(dir)?;
        let sensor = scenario.sensor.clone();
        options.spec.clock_drift_ppm = sensor.clock_drift_ppm;
        options.spec.errors = sensor.errors(scenario.seed);
        let latency = sensor.latency_ms * 1e-3;
        options.script = Box::new(move |t: f64| scenario.true_q_gs(t - latency));
    }
    options.stall_every = a.stall_every.map(secs);
    options.stall_for = secs(a.stall_for);
    options.unplug_every = a.unplug_every.map(secs);
    options.unplug_for = secs(a.unplug_for);
    let emulator = emulator::spawn(options)?;
    println!("{}", emulator.pty_path());
    eprintln!(
        "emulated MT9-B on {} (stable link {}); Ctrl-C stops it",
        emulator.pty_path(),
        a.link.display()
    );
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let mut stop = shutdown_on_signal(None);
        let _ = stop.changed().await;
    });
    drop(emulator);
    Ok(())
}

fn probe(config: &Config, port: &PortArgs) -> CliResult {
    let config = with_port(config, port)?;
    let rt = runtime()?;
    rt.block_on(async {
        let (stop_tx, stop_rx) = watch::channel(false);
        let (mut events, stats, task) = start_driver(&config, None, stop_rx);
        let mut device = None;
        let outcome = tokio::time::timeout(Duration::from_secs(15), async {
            while let Some(e) = events.recv().await {
                match e {
                    Event::Identified(d) => device = Some(d),
                    Event::Measuring(c) => return Ok(c),
                    Event::Failed(f) => tracing::warn!("{f}"),
                    _ => {}
                }
            }
            Err("the driver stopped".to_string())
        })
        .await;
        let _ = stop_tx.send(true);
        task.await?;
        let configuration = match outcome {
            Ok(Ok(c)) => c,
            Ok(Err(e)) => return Err(format!("{}: {e}", config.sensor.port.display()).into()),
            Err(_) => {
                return Err(format!(
                    "{}: no MT9-B answered within 15 s (baud {:?})",
                    config.sensor.port.display(),
                    config.sensor.baud
                )
                .into())
            }
        };
        let report = serde_json::json!({
            "port": config.sensor.port,
            "baud": stats.borrow().baud,
            "device": device,
            "configuration": configuration,
        });
        println!("{}", serde_json::to_string_pretty(&report)?);
        Ok(())
    })
}

/// `sensor stream` and `sensor record`.
fn stream(
    config: &Config,
    port: &PortArgs,
    limit: Option<Duration>,
    record: Option<PathBuf>,
) -> CliResult {
    let config = with_port(config, port)?;
    let observer: Option<Box<dyn LinkObserver>> = match &record {
        Some(out) => Some(Box::new(SerialRecorder::create(
            out,
            &config.sensor.port,
            &config.sensor.session_config(),
        )?)),
        None => None,
    };
    let rt = runtime()?;
    rt.block_on(async {
        let shutdown = shutdown_on_signal(limit);
        let (mut events, _stats, task) = start_driver(&config, observer, shutdown);
        let stdout = std::io::stdout();
        let mut out = std::io::BufWriter::new(stdout.lock());
        let mut samples = 0u64;
        while let Some(e) = events.recv().await {
            match e {
                Event::Sample(s) => {
                    samples += 1;
                    if record.is_none() {
                        serde_json::to_writer(&mut out, &s)?;
                        out.write_all(b"\n")?;
                        out.flush()?;
                    }
                }
                Event::Failed(f) => tracing::warn!("{f}"),
                other => tracing::info!(event = ?other, "sensor"),
            }
        }
        let session = task.await?;
        let s = session.stats();
        eprintln!(
            "{samples} samples; {} dropped, {} checksum errors, {} garbage bytes, {} gaps",
            s.dropped_samples, s.decoder.checksum_errors, s.decoder.garbage_bytes, s.gaps
        );
        if let Some(out) = record {
            eprintln!("recorded to {}", out.display());
        }
        Ok(())
    })
}

fn replay(file: &Path, realtime: bool, quiet: bool) -> CliResult {
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    let mut write_error = None;
    let summary = serial::replay(
        file,
        realtime,
        |event| {
            if let (Event::Sample(s), false) = (&event, quiet) {
                if let Err(e) = serde_json::to_writer(&mut out, s)
                    .map_err(std::io::Error::from)
                    .and_then(|_| out.write_all(b"\n"))
                {
                    write_error.get_or_insert(e);
                }
            } else if !matches!(event, Event::Sample(_)) {
                tracing::info!(event = ?event, "replay");
            }
        },
        |damage| eprintln!("freehand: {damage}"),
    )?;
    out.flush()?;
    if let Some(e) = write_error {
        return Err(format!("stdout: {e}").into());
    }
    let s = summary.stats;
    eprintln!(
        "{}: {} records, {} samples, {} dropped, {} checksum errors, {} gaps, {} damaged records{}{}",
        file.display(),
        summary.records,
        s.samples,
        s.dropped_samples,
        s.decoder.checksum_errors,
        s.gaps,
        summary.corrupt_records,
        summary.truncated_at.map(|o| format!(", truncated at offset {o}")).unwrap_or_default(),
        if summary.diverged > 0 { format!(", {} sent records differ from the replay", summary.diverged) } else { String::new() },
    );
    Ok(())
}

fn decode(file: &Path) -> CliResult {
    let bytes = std::fs::read(file).map_err(|e| format!("{}: {e}", file.display()))?;
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    let mut inspector = Inspector::default();
    let mut result = Ok(());
    inspector.feed(&bytes, |message| {
        if result.is_ok() {
            result = serde_json::to_writer(&mut out, &message)
                .map_err(std::io::Error::from)
                .and_then(|_| out.write_all(b"\n"));
        }
    });
    result
        .and_then(|_| out.flush())
        .map_err(|e| format!("stdout: {e}"))?;
    let s = inspector.summary();
    eprintln!(
        "{}: {} frames, {} checksum failures, {} garbage bytes, {} oversize frames, {} unknown items, {} malformed items",
        file.display(),
        s.decoder.frames,
        s.decoder.checksum_errors,
        s.decoder.garbage_bytes,
        s.decoder.oversize_frames,
        s.unknown_items,
        s.malformed_items
    );
    Ok(())
}

/// A flag set on Ctrl-C or SIGTERM, for the commands that do not run on tokio.
fn stop_flag() -> Arc<AtomicBool> {
    let flag = Arc::new(AtomicBool::new(false));
    let set = flag.clone();
    std::thread::spawn(move || {
        if let Ok(rt) = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
        {
            rt.block_on(async {
                let mut stop = shutdown_on_signal(None);
                let _ = stop.changed().await;
            });
            set.store(true, Ordering::SeqCst);
        }
    });
    flag
}

fn digitiser_emulate(
    ring: &Path,
    fps: f64,
    source: &str,
    slots: u32,
    frames: Option<u64>,
    vectors: u32,
    samples: u32,
) -> CliResult {
    if !(fps > 0.0 && fps <= 10_000.0) {
        return Err(format!("--fps {fps}: expected a rate in (0, 10000] frames/s").into());
    }
    let mut source: Box<dyn FrameSource> = if source == "pattern" {
        Box::new(TestPattern::new(
            Geometry {
                vectors,
                samples,
                ..Geometry::linear_probe()
            },
            fps,
        ))
    } else {
        let path = Path::new(source);
        let capture = if path.is_dir() {
            path.join("rf.cap")
        } else {
            path.to_path_buf()
        };
        Box::new(RfCaptureSource::open(&capture)?)
    };
    let mut writer = RingWriter::create(ring, source.geometry(), slots)?;
    let g = source.geometry();
    eprintln!("emulated digitiser: {} × {} frames at {fps} frames/s into {} ({slots} slots); Ctrl-C stops it", g.vectors, g.samples, ring.display());
    let stop = stop_flag();
    let stats = digitiser_emulator::run(&mut writer, source.as_mut(), Some(fps), frames, &stop);
    eprintln!("{} frames committed, {} late", stats.frames, stats.late);
    Ok(())
}

fn digitiser_record(
    ring: &Path,
    out: &Path,
    limit: Option<Duration>,
    frames: Option<u64>,
) -> CliResult {
    let stop = stop_flag();
    let start = Instant::now();
    let mut reader = loop {
        match RingReader::open(ring) {
            Ok(r) => break r,
            Err(e) if start.elapsed() < Duration::from_secs(10) && !stop.load(Ordering::SeqCst) => {
                tracing::debug!(%e, "waiting for the ring");
                std::thread::sleep(Duration::from_millis(50));
            }
            Err(e) => return Err(e.into()),
        }
    };
    let geometry = *reader.geometry();
    let mut recorder = RfRecorder::create(out, geometry)?;
    let mut frame = RfFrame::new(geometry);
    let mut recorded = 0u64;
    while !stop.load(Ordering::SeqCst)
        && limit.is_none_or(|l| start.elapsed() < l)
        && frames.is_none_or(|f| recorded < f)
    {
        match reader.read(&mut frame, Duration::from_millis(200))? {
            ReadEvent::Frame { lost } => {
                if let Some(lost) = lost {
                    tracing::warn!(first = lost.first, count = lost.count, "frames lost");
                    recorder.append_loss(frame.committed, lost)?;
                }
                recorder.append(&frame)?;
                recorded += 1;
            }
            ReadEvent::TimedOut => {}
            ReadEvent::Reattached { epoch } => {
                if *reader.geometry() != geometry {
                    return Err(format!(
                        "{}: the producer restarted with another geometry; recording stops",
                        ring.display()
                    )
                    .into());
                }
                tracing::info!(epoch, "producer restarted; recording goes on");
            }
        }
    }
    recorder.finish()?;
    let s = reader.stats();
    eprintln!(
        "{recorded} frames recorded to {}; {} lost, {} torn copies discarded",
        out.display(),
        s.lost,
        s.torn
    );
    Ok(())
}

fn digitiser_replay(file: &Path, ring: &Path, fps: Option<f64>, slots: u32) -> CliResult {
    let mut source = RfCaptureSource::open(file)?;
    let mut writer = RingWriter::create(ring, source.geometry(), slots)?;
    let stop = stop_flag();
    let stats = digitiser_emulator::run(&mut writer, &mut source, fps, None, &stop);
    eprintln!(
        "{}: {} frames committed into {}",
        file.display(),
        stats.frames,
        ring.display()
    );
    Ok(())
}

fn sim_run(scenario: &Path, out: &Path) -> CliResult {
    let s = freehand::sim::Scenario::load(scenario)?;
    let t = Instant::now();
    let summary = freehand::sim::session::run(&s, out)?;
    eprintln!(
        "{}: {} frames, {} MT9-B samples, {} tracker samples in {} ({:.1} s)",
        s.name,
        summary.frames,
        summary.sensor_samples,
        summary.tracker_samples,
        out.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

fn sensorless_calibrate(session: &Path, out: &Path) -> CliResult {
    use freehand::sensorless::evaluate;
    let frames = evaluate::load_session(session)?;
    let curves = evaluate::calibrate_session(&frames, &freehand::sensorless::PatchGrid::default())?;
    curves.save(out)?;
    eprintln!(
        "{} depth bands from {} frames written to {}",
        curves.bands.len(),
        frames.envelopes.len(),
        out.display()
    );
    Ok(())
}

fn evaluate_sensorless(
    session: &Path,
    curves: &Path,
    json: bool,
    plot: Option<&Path>,
    reduction: freehand::sensorless::evaluate::BiasReduction,
) -> CliResult {
    use freehand::sensorless::evaluate;
    let curves = freehand::sensorless::DecorrelationCurves::load(curves)?;
    let frames = evaluate::load_session(session)?;
    let e = evaluate::evaluate(
        &frames,
        &curves,
        &freehand::sensorless::PatchGrid::default(),
        reduction,
    );
    if let Some(path) = plot {
        std::fs::write(path, evaluate::plot_svg(&e))
            .map_err(|err| format!("{}: {err}", path.display()))?;
    }
    if json {
        println!(
            "{}",
            serde_json::to_string(
                &serde_json::json!({ "session": e.session, "frames": e.frames, "parts": e.parts })
            )?
        );
    } else {
        print!("{}", e.table());
    }
    Ok(())
}
