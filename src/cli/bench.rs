//! `freehand bench pipeline`: the latency harness. The real daemon (`freehand run`, a child
//! process) reads full-geometry RF frames that an emulated digitiser commits at 30 frames/s and
//! an emulated MT9-B; a subscriber in another process (`freehand subscribe pose --timing`) receives
//! the poses. Reported: frame acquisition → pose received (p50 / p99 / max), the daemon's
//! publication → receipt (the publishing stage alone), in the same run
//! iceoryx2's bare publish → receive latency to a subscriber of the same kind (the baseline), the
//! daemon's CPU and RSS each second, and an overload phase (200 frames/s) with the drops of every
//! stage, followed by a recovery phase at 30 frames/s.

use super::demo::{calibrate, default_work_dir};
use anyhow::{anyhow, bail, Context};
use clap::{Args, Subcommand};
use freehand::clock::HostTime;
use freehand::digitiser::emulator::{self as digitiser_emulator, TestPattern};
use freehand::digitiser::{Geometry, RingWriter};
use freehand::publish::{self, PosePublisher, PoseSample, ServiceNames};
use freehand::xbus::emulator::{self, EmulatorOptions};
use serde_json::{json, Value};
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Ring commit → pose at a subscriber in another process, with the iceoryx2 baseline.
    Pipeline(PipelineArgs),
}

#[derive(Args)]
pub struct PipelineArgs {
    /// The steady phase at 30 frames/s (s).
    #[arg(long, default_value_t = 600.0)]
    seconds: f64,
    #[arg(long, default_value_t = 30.0)]
    fps: f64,
    /// The overload phase: this frame rate for --overload-seconds, then --seconds / 10 (at
    /// least 10 s) at --fps again.
    #[arg(long, default_value_t = 200.0)]
    overload_fps: f64,
    #[arg(long, default_value_t = 30.0)]
    overload_seconds: f64,
    /// The MT9-B's USB-serial latency timer (FTDI: 16 ms by default, 1 ms with low_latency).
    #[arg(long, default_value_t = 16.0)]
    usb_latency_ms: f64,
    /// The daemon's align.smoothing_ms and align.max_wait_ms (default: the configuration's).
    #[arg(long)]
    smoothing_ms: Option<f64>,
    #[arg(long)]
    max_wait_ms: Option<f64>,
    /// The daemon's realtime.priority (SCHED_FIFO for the frame path; 0: off, the default).
    #[arg(long, default_value_t = 0)]
    realtime_priority: u8,
    /// Where the curves and the calibration are (made as the demo makes them when missing).
    #[arg(long)]
    work: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

pub fn run(command: BenchCommand) -> anyhow::Result<()> {
    match command {
        BenchCommand::Pipeline(a) => pipeline(a),
    }
}

/// A child's stdout lines, parsed, collected on a thread.
struct Lines {
    lines: Arc<Mutex<Vec<Value>>>,
    child: Child,
}

impl Lines {
    fn spawn(cmd: &mut Command) -> anyhow::Result<Lines> {
        let mut child = cmd.stdout(Stdio::piped()).stderr(Stdio::null()).spawn()?;
        let stdout = child.stdout.take().expect("piped");
        let lines = Arc::new(Mutex::new(Vec::new()));
        let sink = lines.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if let Ok(v) = serde_json::from_str::<Value>(&line) {
                    sink.lock().expect("not poisoned").push(v);
                }
            }
        });
        Ok(Lines { lines, child })
    }

    fn take(&self) -> Vec<Value> {
        std::mem::take(&mut *self.lines.lock().expect("not poisoned"))
    }
}

impl Drop for Lines {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Latencies (ms) of first publications of frames acquired from `since` on: received − the
/// sample's `from` time (`acquired_ns`: the whole path; `published_ns`: the publishing alone).
fn latencies(samples: &[Value], since: HostTime, from: &str) -> Vec<f64> {
    samples
        .iter()
        .filter(|s| s["revision"].as_u64() == Some(0))
        .filter(|s| s["acquired_ns"].as_u64() >= Some(since.as_nanos()))
        .filter_map(|s| {
            let r = s["received_ns"].as_u64()?;
            let t = s[from].as_u64()?;
            Some((r as i64 - t as i64) as f64 * 1e-6)
        })
        .collect()
}

fn quantiles(mut v: Vec<f64>) -> Value {
    if v.is_empty() {
        return json!(null);
    }
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    json!({"n": v.len(), "p50_ms": q(0.5), "p99_ms": q(0.99), "max_ms": v[v.len() - 1]})
}

/// The daemon's CPU time (s) and resident memory from /proc.
#[derive(Clone, Copy)]
struct Usage {
    cpu_s: f64,
    /// VmRSS (KiB): the three below together.
    rss_kib: u64,
    /// RssAnon: the daemon's own heap and stacks.
    anon_kib: u64,
    /// RssFile: file-backed mappings — the binary, its libraries, and the RF ring when its file
    /// is on a disk (the bench's is in the temporary directory).
    file_kib: u64,
    /// RssShmem: shared memory — iceoryx2's pools and queues (/dev/shm), and the RF ring when
    /// its file is on a tmpfs.
    shmem_kib: u64,
}

fn usage(pid: u32) -> Option<Usage> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let fields: Vec<&str> = stat.rsplit(')').next()?.split_whitespace().collect();
    let ticks: u64 = fields.get(11)?.parse::<u64>().ok()? + fields.get(12)?.parse::<u64>().ok()?;
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kib = |key: &str| -> Option<u64> {
        status
            .lines()
            .find(|l| l.starts_with(key))?
            .split_whitespace()
            .nth(1)?
            .parse()
            .ok()
    };
    Some(Usage {
        cpu_s: ticks as f64 / 100.0,
        rss_kib: kib("VmRSS:")?,
        anon_kib: kib("RssAnon:").unwrap_or(0),
        file_kib: kib("RssFile:").unwrap_or(0),
        shmem_kib: kib("RssShmem:").unwrap_or(0),
    })
}

/// Frames into the ring at `fps` for `seconds`, from a new test pattern (its ticks at that rate).
fn commit_phase(
    writer: &mut RingWriter,
    geometry: Geometry,
    fps: f64,
    seconds: f64,
    stop: &AtomicBool,
) -> u64 {
    let frames = (fps * seconds).round() as u64;
    let mut source = TestPattern::new(geometry, fps);
    digitiser_emulator::run(writer, &mut source, Some(fps), Some(frames), stop).frames
}

fn pipeline(a: PipelineArgs) -> anyhow::Result<()> {
    if !(a.fps > 0.0 && a.overload_fps > 0.0 && a.seconds > 0.0) {
        bail!("--fps, --overload-fps and --seconds: expected positive numbers");
    }
    let work = a.work.unwrap_or_else(default_work_dir);
    std::fs::create_dir_all(&work).with_context(|| format!("{}", work.display()))?;
    let (curves, calibration) = calibrate(&work)?;
    let id = std::process::id();
    let prefix = format!("freehand-bench-{id}");
    let baseline_prefix = format!("freehand-bench-baseline-{id}");
    let link = std::env::temp_dir().join(format!("freehand-bench-mt9b-{id}"));
    let ring = std::env::temp_dir().join(format!("freehand-bench-rf-{id}"));
    let config = std::env::temp_dir().join(format!("freehand-bench-{id}.toml"));
    std::fs::write(
        &config,
        format!(
            "[log]\nlevel = \"warn\"\n[sensor]\nport = {link:?}\ncalibration = {calibration:?}\n[digitiser]\nring = {ring:?}\n[tracking]\ncurves = {curves:?}\n[publish]\nprefix = {prefix:?}\n[realtime]\npriority = {}\n[align]\n{}{}",
            a.realtime_priority,
            a.smoothing_ms.map(|v| format!("smoothing_ms = {v:?}\n")).unwrap_or_default(),
            a.max_wait_ms.map(|v| format!("max_wait_ms = {v:?}\n")).unwrap_or_default(),
        ),
    )?;
    let exe = std::env::current_exe()?;
    let geometry = Geometry::linear_probe();
    let mut writer = RingWriter::create(&ring, geometry, 32)?;
    let mut options = EmulatorOptions::new(&link);
    options.usb_latency = Duration::from_secs_f64(a.usb_latency_ms.max(0.0) * 1e-3);
    let sensor = emulator::spawn(options)?;
    let mut daemon = Command::new(&exe)
        .arg("--config")
        .arg(&config)
        .arg("run")
        .stdout(Stdio::null())
        .spawn()?;
    let subscribe = |p: &str| {
        Lines::spawn(Command::new(&exe).args([
            "subscribe",
            "pose",
            "--timing",
            "--prefix",
            p,
            "--seconds",
            "100000",
        ]))
    };
    let poses = subscribe(&prefix)?;
    let status = Lines::spawn(Command::new(&exe).args([
        "subscribe",
        "status",
        "--prefix",
        &prefix,
        "--seconds",
        "100000",
    ]))?;
    // The baseline: bare iceoryx2 publish → receive, the same payload and subscriber kind, at the
    // same rate, from this process.
    let stop = Arc::new(AtomicBool::new(false));
    let baseline = {
        let (stop, names, fps) = (stop.clone(), ServiceNames::new(&baseline_prefix), a.fps);
        std::thread::spawn(move || -> anyhow::Result<()> {
            let node = publish::node("freehand-bench-baseline")?;
            let publisher = PosePublisher::create_pose(&node, &names)?;
            let period = Duration::from_secs_f64(1.0 / fps);
            let mut frame = 0;
            while !stop.load(Ordering::Relaxed) {
                let now = HostTime::now().as_nanos();
                publisher.send(&PoseSample {
                    frame,
                    acquired_ns: now,
                    published_ns: now,
                    ..PoseSample::default()
                })?;
                frame += 1;
                std::thread::sleep(period);
            }
            Ok(())
        })
    };
    let baseline_poses = subscribe(&baseline_prefix)?;
    eprintln!("bench pipeline: daemon pid {}, warming up", daemon.id());
    std::thread::sleep(Duration::from_secs(3));

    // Samples of CPU and RSS each second on a thread while the phases run.
    let pid = daemon.id();
    let samples = Arc::new(Mutex::new(Vec::<(f64, Usage)>::new()));
    let sampler = {
        let (stop, samples) = (stop.clone(), samples.clone());
        std::thread::spawn(move || {
            let t0 = Instant::now();
            while !stop.load(Ordering::Relaxed) {
                if let Some(u) = usage(pid) {
                    samples
                        .lock()
                        .expect("not poisoned")
                        .push((t0.elapsed().as_secs_f64(), u));
                }
                std::thread::sleep(Duration::from_secs(1));
            }
        })
    };
    let never = AtomicBool::new(false);
    let mut phases = Vec::new();
    let mut before: Option<Value> = status.take().last().cloned();
    let recovery = (a.seconds / 10.0).max(10.0);
    for (name, fps, seconds) in [
        ("steady", a.fps, a.seconds),
        ("overload", a.overload_fps, a.overload_seconds),
        ("recovery", a.fps, recovery),
    ] {
        eprintln!("  {name}: {fps} frames/s for {seconds} s");
        poses.take();
        baseline_poses.take();
        // Frames of the phase only (the last phase's backlog is still arriving).
        let began = HostTime::now();
        let committed = commit_phase(&mut writer, geometry, fps, seconds, &never);
        std::thread::sleep(Duration::from_secs(2));
        if daemon.try_wait()?.is_some() {
            bail!("the daemon stopped during the {name} phase");
        }
        let after = status
            .take()
            .last()
            .cloned()
            .ok_or_else(|| anyhow!("no status from the daemon"))?;
        let received = poses.take();
        let previous = before.replace(after.clone());
        let delta = |key: &str| {
            after[key].as_u64().unwrap_or(0)
                - previous.as_ref().and_then(|b| b[key].as_u64()).unwrap_or(0)
        };
        phases.push(json!({
            "phase": name,
            "fps": fps,
            "seconds": seconds,
            "committed": committed,
            "latency": quantiles(latencies(&received, began, "acquired_ns")),
            "publish_to_receive": quantiles(latencies(&received, began, "published_ns")),
            "baseline": quantiles(latencies(&baseline_poses.take(), began, "acquired_ns")),
            "tracked": delta("tracked"),
            "rf_lost": delta("rf_lost"),
            "rf_dropped": delta("rf_dropped"),
            "sensor_queue_dropped": delta("sensor_queue_dropped"),
            "poses_dropped": delta("poses_dropped"),
            "orientation_extrapolated": delta("orientation_extrapolated"),
            "orientation_missing": delta("orientation_missing"),
        }));
    }
    stop.store(true, Ordering::SeqCst);
    let _ = sampler.join();
    let _ = baseline.join();
    let _ = Command::new("kill")
        .args(["-TERM", &daemon.id().to_string()])
        .status();
    let ended = daemon.wait()?;
    drop(sensor);
    let _ = std::fs::remove_file(&ring);
    let _ = std::fs::remove_file(&config);
    let samples = samples.lock().expect("not poisoned").clone();
    // Growth after warm-up: RSS at the steady phase's end against 60 s into it (or its start).
    let steady_end = a.seconds;
    let warm = (60.0f64).min(a.seconds / 2.0);
    let at = |t: f64| samples.iter().filter(|s| s.0 <= t).map(|s| s.1).next_back();
    let rss_at = |t: f64| at(t).map(|u| u.rss_kib);
    let cpu = |t0: f64, t1: f64| Some((at(t1)?.cpu_s - at(t0)?.cpu_s) / (t1 - t0) * 100.0);
    let breakdown = at(steady_end)
        .map(|u| json!({"anon": u.anon_kib, "file": u.file_kib, "shmem": u.shmem_kib}));
    let report = json!({
        "usb_latency_ms": a.usb_latency_ms,
        "smoothing_ms": a.smoothing_ms,
        "max_wait_ms": a.max_wait_ms,
        "realtime_priority": a.realtime_priority,
        "geometry": {"vectors": geometry.vectors, "samples": geometry.samples},
        "phases": phases,
        "cpu_percent_steady": cpu(warm, steady_end),
        "rss_kib_after_warm_up": rss_at(warm),
        "rss_kib_end_of_steady": rss_at(steady_end),
        "rss_kib_max": samples.iter().map(|s| s.1.rss_kib).max(),
        "rss_kib_end_of_steady_by_kind": breakdown,
        "daemon_exit": ended.code(),
    });
    if a.json {
        println!("{report}");
    } else {
        println!("{}", serde_json::to_string_pretty(&report)?);
    }
    Ok(())
}
