//! `freehand demo`: the product on simulated hardware. A simulated sweep with drift (one of the
//! paper's data sets) is played live by the emulated MT9-B and digitiser into the real daemon,
//! which a subscriber reads over iceoryx2 like any cart service; per frame it prints the tracked
//! and the corrected length and tilt against the truth, and at the end the paper's table form.
//!
//! The probe's decorrelation curves and the sensor's calibration come from simulated
//! calibration sessions, made the way a user makes them (`sensorless calibrate`, `calibrate
//! temporal`, `calibrate spatial`), and are kept in the work directory for the next run.

use super::sim::SessionPlayer;
use anyhow::{anyhow, Context};
use clap::Args;
use freehand::calibrate::file::{CalibrationFile, TemporalSection};
use freehand::calibrate::{self as cal, inputs, ImageSignal};
use freehand::config::Config;
use freehand::evaluate::drift::compare;
use freehand::evaluate::sensorless::{
    calibrate_session, calibrate_tilt_session, elevation_and_tilt, load_session,
};
use freehand::publish::{self, control, flags, FixedSubscriber, PoseSample, ServiceNames};
use freehand::sensorless::PatchGrid;
use freehand::session_dir::SessionDir;
use freehand::shutdown::Shutdown;
use freehand::sim::Scenario;
use nalgebra::Isometry3;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

#[derive(Args)]
pub struct DemoArgs {
    /// Where the simulated sessions, curves and calibration are kept (reused when present).
    #[arg(long)]
    work: Option<PathBuf>,
    /// The sweep to play: a scenario file (default: the paper's data set direction-change-3).
    #[arg(long)]
    scenario: Option<PathBuf>,
}

/// The built-in scenarios: the calibration sessions and the default sweep.
const CURVES_SESSION: &str = include_str!("../../config/scenarios/decorrelation-steps.toml");
const TILT_SESSION: &str = include_str!("../../config/scenarios/decorrelation-tilt-steps.toml");
const TEMPORAL_SESSION: &str = include_str!("../../config/scenarios/temporal-calibration.toml");
const PLANE_SESSION: &str = include_str!("../../config/scenarios/plane-calibration.toml");
const SWEEP: &str = include_str!("../../config/scenarios/paper/direction-change-3.toml");

/// Renders a scenario into `work/<name>` unless it is there already.
fn session_of(work: &Path, name: &str, scenario: &Scenario) -> anyhow::Result<SessionDir> {
    let dir = SessionDir::new(work.join(name));
    if !dir.exists() {
        let t = Instant::now();
        let _ = std::fs::remove_dir_all(dir.root());
        super::render_session(scenario, dir.root())?;
        println!(
            "  rendered {name} ({:.1} s) into {}",
            t.elapsed().as_secs_f64(),
            dir.root().display()
        );
    }
    Ok(dir)
}

fn built_in(name: &str, text: &str) -> anyhow::Result<Scenario> {
    Ok(Scenario::parse(text, Path::new(name))?)
}

/// The curves and the calibration file, made from the calibration sessions when missing.
pub(super) fn calibrate(work: &Path) -> anyhow::Result<(PathBuf, PathBuf)> {
    let curves = work.join("curves.json");
    if !curves.exists() {
        let dir = session_of(
            work,
            "decorrelation-steps",
            &built_in("decorrelation-steps", CURVES_SESSION)?,
        )?;
        let turning = session_of(
            work,
            "decorrelation-tilt-steps",
            &built_in("decorrelation-tilt-steps", TILT_SESSION)?,
        )?;
        let steps = calibrate_session(&load_session(&dir)?, &PatchGrid::default())?;
        calibrate_tilt_session(&steps, &load_session(&turning)?, &PatchGrid::default())
            .save(&curves)?;
        println!("  decorrelation curves: {}", curves.display());
    }
    let calibration = work.join("calibration.toml");
    if !calibration.exists() {
        let temporal = session_of(
            work,
            "temporal-calibration",
            &built_in("temporal-calibration", TEMPORAL_SESSION)?,
        )?;
        let lag = cal::sensor_lag(
            &cal::session_lines(&temporal)?,
            &inputs::session_sensor(&temporal)?,
            ImageSignal::Height,
        )?;
        let plane = session_of(
            work,
            "plane-calibration",
            &built_in("plane-calibration", PLANE_SESSION)?,
        )?;
        let spatial = cal::spatial_calibration(
            &cal::session_lines(&plane)?,
            &inputs::session_sensor(&plane)?,
            -lag.lag_s,
        )?;
        CalibrationFile {
            spatial: Some((&spatial).into()),
            temporal: Some(TemporalSection {
                sensor_offset_s: -lag.lag_s,
                quality: lag.quality,
                tracker_offset_s: None,
            }),
            ..CalibrationFile::default()
        }
        .save(&calibration)?;
        println!(
            "  MT9-B calibration: lag {:+.1} ms, R_SB tilt/yaw/roll {:.2}°/{:.2}°/{:.2}° → {}",
            lag.lag_s * 1e3,
            spatial.tilt_yaw_roll_deg[0],
            spatial.tilt_yaw_roll_deg[1],
            spatial.tilt_yaw_roll_deg[2],
            calibration.display()
        );
    }
    Ok((curves, calibration))
}

/// Each frame's poses as received: sensorless, corrected as first published, corrected final.
#[derive(Default)]
struct Received {
    first: BTreeMap<u64, PoseSample>,
    last: BTreeMap<u64, PoseSample>,
}

/// Where the demo (and the pipeline bench) keep their simulated sessions unless told.
pub(super) fn default_work_dir() -> PathBuf {
    std::env::temp_dir().join("freehand-demo")
}

pub fn run(config: &Config, args: DemoArgs) -> anyhow::Result<()> {
    let interrupt = Shutdown::on_signals()?;
    let work = args.work.unwrap_or_else(default_work_dir);
    std::fs::create_dir_all(&work).with_context(|| format!("{}", work.display()))?;
    println!(
        "freehand demo: sessions and calibrations in {}",
        work.display()
    );
    let (curves, calibration) = calibrate(&work)?;
    let scenario = match &args.scenario {
        Some(file) => Scenario::load(file)?,
        None => built_in("paper/direction-change-3", SWEEP)?,
    };
    let sweep = session_of(&work, &scenario.name, &scenario)?;
    let truth = load_session(&sweep)?;
    let centre = truth.scenario.centre();

    let id = std::process::id();
    let link = std::env::temp_dir().join(format!("freehand-demo-mt9b-{id}"));
    let ring = std::env::temp_dir().join(format!("freehand-demo-rf-{id}"));
    let mut c = config.clone();
    c.sensor.port = link.clone();
    c.sensor.calibration = Some(calibration);
    c.digitiser.ring = ring.clone();
    c.tracking.curves = Some(curves);
    c.publish.prefix = format!("freehand-demo-{id}");
    let names = ServiceNames::new(&c.publish.prefix);

    // The daemon, as `freehand run` runs it, on a thread of its own.
    let daemon_shutdown = Shutdown::new();
    let daemon = {
        let (c, s) = (c.clone(), daemon_shutdown.clone());
        std::thread::spawn(move || freehand::daemon::run(&c, None, &s))
    };
    let player = SessionPlayer::start(&sweep, &ring, &link, Duration::from_secs(3))?;
    println!(
        "  playing {} ({} frames at {} frames/s) through the emulated MT9-B ({}) and digitiser ({})",
        scenario.name,
        truth.envelopes.len(),
        scenario.fps,
        player.sensor.pty_path(),
        ring.display()
    );
    let player =
        std::thread::spawn(move || player.finish(Duration::from_secs(1), &AtomicBool::new(false)));

    let node = publish::node(&format!("freehand-demo-subscriber-{id}"))?;
    let subscriber = {
        let until = Instant::now() + Duration::from_secs(10);
        loop {
            match FixedSubscriber::<PoseSample>::open(&node, names.pose()) {
                Ok(s) => break s,
                Err(e) if Instant::now() > until => return Err(e.into()),
                Err(_) => std::thread::sleep(Duration::from_millis(50)),
            }
        }
    };
    println!("  subscribed to {} over iceoryx2\n", names.pose());
    println!("  frame    truth: length  tilt |    tracked: length  tilt | corrected: length  tilt | orientation");
    let mut received = Received::default();
    let relative = |first: &Isometry3<f64>, pose: &Isometry3<f64>| {
        let (e, t) = elevation_and_tilt(&[*first, *pose], centre);
        (e[1], t[1])
    };
    let mut end_requested: Option<Instant> = None;
    let mut last_final = Instant::now();
    loop {
        subscriber.receive(Duration::from_millis(50), |p| {
            let frame = p.frame;
            if p.revision == 0 {
                received.first.insert(frame, *p);
                let Some(f0) = received.first.values().next().copied() else {
                    return;
                };
                if frame % 3 == 0 {
                    let t0 = truth.truth.get(f0.frame as usize);
                    let t = truth.truth.get(frame as usize);
                    if let (Some(t0), Some(t)) = (t0, t) {
                        let (te, tt) = relative(t0, t);
                        let (se, st) = relative(&f0.sensorless(), &p.sensorless());
                        let (ce, ct) = relative(&f0.corrected(), &p.corrected());
                        let how = if p.flags & flags::ORIENTATION_INTERPOLATED != 0 {
                            "interpolated"
                        } else if p.flags & flags::ORIENTATION_EXTRAPOLATED != 0 {
                            "extrapolated"
                        } else {
                            "missing"
                        };
                        println!(
                            "  {frame:5}   {te:+8.2} mm {tt:+6.2}° |   {se:+8.2} mm {st:+6.2}° | {ce:+8.2} mm {ct:+6.2}° | {how}"
                        );
                    }
                }
            } else {
                received.last.insert(frame, *p);
                last_final = Instant::now();
            }
        })?;
        if end_requested.is_none() && player.is_finished() {
            // The sweep is over: ask for its final correction.
            publish::send_control(&names, control::END_SWEEP)?;
            end_requested = Some(Instant::now());
        }
        if let Some(at) = end_requested {
            let all_final = !received.first.is_empty()
                && received.first.keys().all(|f| received.last.contains_key(f));
            let quiet = last_final.elapsed() > Duration::from_millis(500);
            if (all_final && quiet) || at.elapsed() > Duration::from_secs(5) {
                break;
            }
        }
        if interrupt.is_triggered() {
            break;
        }
    }
    daemon_shutdown.trigger();
    let stats = player
        .join()
        .map_err(|_| anyhow!("the session player panicked"))??;
    daemon
        .join()
        .map_err(|_| anyhow!("the daemon panicked"))??;
    let _ = std::fs::remove_file(&ring);

    let frames: Vec<u64> = received
        .first
        .keys()
        .filter(|f| received.last.contains_key(f) && (**f as usize) < truth.truth.len())
        .copied()
        .collect();
    println!(
        "\n  {} frames committed, {} poses as first published, {} final revisions",
        stats.frames,
        received.first.len(),
        received.last.len()
    );
    if frames.len() < 8 {
        anyhow::bail!(
            "too few frames came back from the daemon ({})",
            frames.len()
        );
    }
    let pick = |f: &dyn Fn(&PoseSample) -> Isometry3<f64>, m: &BTreeMap<u64, PoseSample>| {
        frames.iter().map(|k| f(&m[k])).collect::<Vec<_>>()
    };
    let evaluation = compare(
        &scenario.name,
        &frames
            .iter()
            .map(|&k| truth.truth[k as usize])
            .collect::<Vec<_>>(),
        centre,
        &[
            ("tracked", pick(&|p| p.sensorless(), &received.last)),
            (
                "orientation_incremental",
                pick(&|p| p.corrected(), &received.first),
            ),
            ("orientation", pick(&|p| p.corrected(), &received.last)),
        ],
    );
    println!("\n{}", evaluation.table());
    println!("  tracked: the images' track (the MT9-B fixing the plane fits' tilt and yaw, the RANSAC filter);");
    println!("  orientation_incremental: the corrected poses as first published, live; orientation: the sweep's final revision");
    let figure = work.join(format!("figure6-{}.svg", scenario.name));
    std::fs::write(&figure, evaluation.figure_svg())
        .with_context(|| format!("writing the figure {}", figure.display()))?;
    println!(
        "\n  Figure 6 (accumulated elevation and tilt, each method against the truth): {}",
        figure.display()
    );
    Ok(())
}
