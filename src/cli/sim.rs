//! `freehand sim run`: a scenario rendered into a session directory; `freehand sim play`: a
//! session played live by both emulators; `freehand sim beam`: the probe's beam.

use super::secs;
use super::sensor::follow_session;
use anyhow::{anyhow, bail};
use clap::Subcommand;
use freehand::capture::rf::RfCaptureSource;
use freehand::clock::HostTime;
use freehand::digitiser::emulator::{self as digitiser_emulator, EmulationStats, FrameSource as _};
use freehand::digitiser::RingWriter;
use freehand::session_dir::SessionDir;
use freehand::shutdown::Shutdown;
use freehand::xbus::emulator::{self, EmulatorHandle, EmulatorOptions};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Subcommand)]
pub enum SimCommand {
    /// Render a scenario into a session directory (captures, ground truth, metadata).
    Run {
        scenario: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Play a session live: its MT9-B on an emulated serial port and its RF frames into a ring,
    /// both from one start time, as the cart's hardware would deliver them.
    Play {
        session: PathBuf,
        /// The ring file to create (e.g. /dev/shm/freehand-rf).
        #[arg(long)]
        ring: PathBuf,
        /// Stable path of the emulated MT9-B's port.
        #[arg(long, default_value = "/tmp/freehand-mt9b")]
        link: PathBuf,
        /// Seconds from now to the session's time 0 (the driver connects in the meantime).
        #[arg(long, default_value_t = 1.0)]
        start_in: f64,
        /// Keep the MT9-B running this long after the last frame (s).
        #[arg(long, default_value_t = 2.0)]
        linger: f64,
    },
    /// The probe's beam (from a scenario's [probe], or the cart's): two-way FWHMs and the speckle
    /// decorrelation distance at ρ_I = 0.5, per depth.
    Beam {
        scenario: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
}

pub fn run(command: SimCommand) -> anyhow::Result<()> {
    match command {
        SimCommand::Play {
            session,
            ring,
            link,
            start_in,
            linger,
        } => {
            let shutdown = Shutdown::on_signals()?;
            let player =
                SessionPlayer::start(&SessionDir::new(&session), &ring, &link, secs(start_in))?;
            eprintln!(
                "playing {}: MT9-B on {} ({}), RF frames into {}",
                session.display(),
                player.sensor.pty_path(),
                link.display(),
                ring.display()
            );
            let stats = player.finish(secs(linger), shutdown.flag())?;
            eprintln!("{} frames committed, {} late", stats.frames, stats.late);
            Ok(())
        }
        SimCommand::Run { scenario, out } => {
            let s = freehand::sim::Scenario::load(&scenario)?;
            let t = Instant::now();
            let summary = super::render_session(&s, &out)?;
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
        SimCommand::Beam { scenario, json } => {
            let probe = match scenario {
                Some(path) => freehand::sim::Scenario::load(&path)?.probe,
                None => freehand::sim::ProbeModel::default(),
            };
            let beam = probe.beam();
            let rows: Vec<serde_json::Value> = [5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0]
                .into_iter()
                .map(|depth| {
                    // The first shift where ρ_I falls to 0.5, interpolated (0.001 mm steps).
                    let half = (1..=3000)
                        .map(|i| i as f64 * 1e-3)
                        .find(|&d| beam.intensity_correlation(d, depth) <= 0.5);
                    serde_json::json!({
                        "depth_mm": depth,
                        "elevational_fwhm_mm": beam.elevational_fwhm_mm(depth),
                        "lateral_fwhm_mm": beam.lateral_fwhm_mm(depth),
                        "half_correlation_mm": half,
                    })
                })
                .collect();
            if json {
                println!("{}", serde_json::Value::from(rows));
            } else {
                println!(
                    "depth (mm)  elevational FWHM (mm)  lateral FWHM (mm)  d at rho_I = 0.5 (mm)"
                );
                for r in &rows {
                    println!(
                        "{:>10.0}  {:>21.3}  {:>17.3}  {:>21.3}",
                        r["depth_mm"].as_f64().unwrap_or(0.0),
                        r["elevational_fwhm_mm"].as_f64().unwrap_or(0.0),
                        r["lateral_fwhm_mm"].as_f64().unwrap_or(0.0),
                        r["half_correlation_mm"].as_f64().unwrap_or(f64::NAN)
                    );
                }
            }
            Ok(())
        }
    }
}

/// A session played live: the emulated MT9-B follows its trajectory and the emulated digitiser
/// commits its RF frames at their recorded pace, both from one start time.
pub(super) struct SessionPlayer {
    pub sensor: EmulatorHandle,
    digitiser: std::thread::JoinHandle<EmulationStats>,
    stop: Arc<AtomicBool>,
}

impl SessionPlayer {
    pub fn start(
        dir: &SessionDir,
        ring: &Path,
        link: &Path,
        start_in: Duration,
    ) -> anyhow::Result<SessionPlayer> {
        if !dir.exists() {
            bail!(
                "{}: not a session directory (no session.json)",
                dir.root().display()
            );
        }
        let start = HostTime::now() + start_in;
        let mut options = EmulatorOptions::new(link);
        follow_session(&mut options, dir)?;
        options.origin = Some(start);
        let sensor = emulator::spawn(options)?;
        let mut source = RfCaptureSource::open(&dir.rf_capture())?;
        let mut writer = RingWriter::create(ring, source.geometry(), 32)?;
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let digitiser = std::thread::Builder::new()
            .name("digitiser-emulator".into())
            .spawn(move || {
                digitiser_emulator::run_from(&mut writer, &mut source, None, None, &flag, start)
            })?;
        Ok(SessionPlayer {
            sensor,
            digitiser,
            stop,
        })
    }

    /// Waits for the last frame (or `stop`), keeps the MT9-B on for `linger`, and stops both.
    pub fn finish(self, linger: Duration, stop: &AtomicBool) -> anyhow::Result<EmulationStats> {
        use std::sync::atomic::Ordering;
        while !self.digitiser.is_finished() {
            if stop.load(Ordering::Relaxed) {
                self.stop.store(true, Ordering::SeqCst);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let stats = self
            .digitiser
            .join()
            .map_err(|_| anyhow!("the digitiser emulator panicked"))?;
        let until = Instant::now() + linger;
        while Instant::now() < until && !stop.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(20));
        }
        drop(self.sensor);
        Ok(stats)
    }
}
