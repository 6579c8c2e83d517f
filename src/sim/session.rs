//! Simulated sessions: a scenario rendered into a session directory (format: docs/simulator.md)
//! — an RF capture, an MT9-B serial capture, a tracker capture, ground truth and metadata.
//!
//! Everything runs on a virtual host clock starting at [`SESSION_T0_NS`], so the same scenario and
//! seed give the same bytes. The MT9-B stream is made by the real thing: the emulated device and
//! the driver's session exchange bytes in virtual time (USB bursts about every 4 ms), and every link event is
//! recorded, exactly as `freehand sensor record` does on a live port.

use super::render::Renderer;
use super::scenario::Scenario;
use crate::capture::rf::RfRecorder;
use crate::capture::serial::SerialRecorder;
use crate::capture::tracker::{TrackerRecorder, TrackerSample};
use crate::capture::CaptureError;
use freehand_clock::HostTime;
use freehand_digitiser::RfFrame;
use freehand_xbus::emulator::{
    DeviceSpec, EmittedSample, LineFaults, LinkTiming, StoredSettings, VirtualLink, VirtualMt9b,
};
use freehand_xbus::message::{DataFormat, OrientationMode};
use freehand_xbus::{Session, SessionConfig};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Virtual host time of the session's first frame.
pub const SESSION_T0_NS: u64 = 10_000_000_000;
/// A frame is committed this long after it was acquired.
pub const COMMIT_DELAY_NS: u64 = 1_000_000;

#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error(transparent)]
    Capture(#[from] CaptureError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: line {line}: expected frame, acquired_ns and 7 pose numbers")]
    Truth { path: PathBuf, line: usize },
}

/// What a run wrote.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SessionSummary {
    pub frames: usize,
    pub sensor_samples: usize,
    pub tracker_samples: usize,
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> SessionError + '_ {
    move |source| SessionError::Io {
        path: path.into(),
        source,
    }
}

fn pose_fields(p: &Isometry3<f64>) -> String {
    let (t, q) = (p.translation.vector, p.rotation);
    format!(
        "{:.9},{:.9},{:.9},{:.12},{:.12},{:.12},{:.12}",
        t.x, t.y, t.z, q.w, q.i, q.j, q.k
    )
}

fn quat_fields(q: &UnitQuaternion<f64>) -> String {
    format!("{:.12},{:.12},{:.12},{:.12}", q.w, q.i, q.j, q.k)
}

/// One frame's truth (`truth/frames.csv`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TruthFrame {
    pub frame: u64,
    pub acquired_ns: u64,
    /// `phantom_from_bscan`.
    pub pose: Isometry3<f64>,
}

/// Reads a session's `truth/frames.csv`; errors name the file and line.
pub fn read_truth_frames(dir: &Path) -> Result<Vec<TruthFrame>, SessionError> {
    let path = dir.join("truth/frames.csv");
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate().skip(1) {
        let fields: Vec<&str> = line.split(',').collect();
        let v: Vec<f64> = fields
            .iter()
            .skip(2)
            .map(|x| x.trim().parse().unwrap_or(f64::NAN))
            .collect();
        let ids = (
            fields[0].trim().parse::<u64>(),
            fields.get(1).map(|x| x.trim().parse::<u64>()),
        );
        let (Ok(frame), Some(Ok(acquired_ns))) = ids else {
            return Err(SessionError::Truth { path, line: n + 1 });
        };
        if v.len() != 7 || v.iter().any(|x| !x.is_finite()) {
            return Err(SessionError::Truth { path, line: n + 1 });
        }
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(v[3], v[4], v[5], v[6]));
        out.push(TruthFrame {
            frame,
            acquired_ns,
            pose: Isometry3::from_parts(Translation3::new(v[0], v[1], v[2]), q),
        });
    }
    Ok(out)
}

/// Writes the session of `scenario` into `dir` (created; existing capture files are never
/// overwritten).
pub fn run(scenario: &Scenario, dir: &Path) -> Result<SessionSummary, SessionError> {
    std::fs::create_dir_all(dir.join("truth")).map_err(io(dir))?;
    let frames = write_rf(scenario, dir)?;
    let sensor_samples = if scenario.sensor.enabled {
        write_sensor(scenario, dir)?
    } else {
        0
    };
    let tracker_samples = if scenario.tracker.enabled {
        write_tracker(scenario, dir)?
    } else {
        0
    };
    let summary = SessionSummary {
        frames,
        sensor_samples,
        tracker_samples,
    };
    let r_sb = scenario.sensor.r_sb();
    let o = scenario.sensor.global_from_phantom();
    let meta = serde_json::json!({
        "format": "freehand simulator session",
        "version": 1,
        "scenario": scenario,
        "geometry": scenario.probe.geometry(),
        "t0_ns": SESSION_T0_NS,
        "files": {
            "rf": "rf.cap", "sensor": if scenario.sensor.enabled { Some("sensor.cap") } else { None },
            "tracker": if scenario.tracker.enabled { Some("tracker.cap") } else { None },
            "frames": "truth/frames.csv", "sensor_truth": "truth/sensor.csv", "tracker_truth": "truth/tracker.csv",
        },
        "truth": {
            "r_sb": [r_sb.w, r_sb.i, r_sb.j, r_sb.k],
            "global_from_phantom": [o.w, o.i, o.j, o.k],
            "frame_commit_delay_ms": COMMIT_DELAY_NS as f64 * 1e-6,
            "sensor_latency_ms": scenario.sensor.latency_ms,
            "tracker_latency_ms": scenario.tracker.latency_ms,
            "sensor_clock_drift_ppm": scenario.sensor.clock_drift_ppm,
        },
        "summary": summary,
    });
    let path = dir.join("session.json");
    std::fs::write(
        &path,
        serde_json::to_string_pretty(&meta).expect("JSON") + "\n",
    )
    .map_err(io(&path))?;
    Ok(summary)
}

/// The frames: rendered one by one (bounded memory) into `rf.cap`, truth in `truth/frames.csv`.
fn write_rf(s: &Scenario, dir: &Path) -> Result<usize, SessionError> {
    let mut renderer = Renderer::new(s.probe.clone(), s.phantom.clone(), s.seed);
    renderer.add_noise = s.electronic_noise;
    let g = renderer.geometry();
    let mut recorder = RfRecorder::create(&dir.join("rf.cap"), g)?;
    let truth_path = dir.join("truth/frames.csv");
    let mut truth =
        std::io::BufWriter::new(std::fs::File::create(&truth_path).map_err(io(&truth_path))?);
    writeln!(truth, "frame,acquired_ns,tx_mm,ty_mm,tz_mm,qw,qx,qy,qz").map_err(io(&truth_path))?;
    let mut rf = RfFrame::new(g);
    let n = s.frames();
    for f in 0..n {
        let t = f as f64 / s.fps;
        let pose = s.pose(t);
        renderer.render(
            &pose,
            s.seed.wrapping_mul(0x9E37_79B9).wrapping_add(f as u64),
            &mut rf,
        );
        let acquired = SESSION_T0_NS + (t * 1e9).round() as u64;
        rf.ring_index = f as u64;
        rf.frame_number = f as u64;
        rf.digitiser_ticks = (t * g.sample_rate_hz).round() as u64;
        rf.committed = HostTime::from_nanos(acquired + COMMIT_DELAY_NS);
        recorder.append(&rf)?;
        writeln!(truth, "{f},{acquired},{}", pose_fields(&pose)).map_err(io(&truth_path))?;
    }
    recorder.finish()?;
    truth.flush().map_err(io(&truth_path))?;
    Ok(n)
}

/// The MT9-B: emulated device ↔ driver session in virtual time, recorded into `sensor.cap`.
fn write_sensor(s: &Scenario, dir: &Path) -> Result<usize, SessionError> {
    let spec = &s.sensor;
    let config = SessionConfig::orientation(
        spec.rate_hz,
        OrientationMode::Quaternion,
        DataFormat::Float32,
        false,
        false,
    );
    let period = config.period;
    let device = DeviceSpec {
        settings: StoredSettings {
            period,
            ..StoredSettings::default()
        },
        clock_drift_ppm: spec.clock_drift_ppm,
        errors: spec.errors(s.seed ^ 0x5EED_5E45),
        ..DeviceSpec::default()
    };
    let origin = HostTime::from_nanos(SESSION_T0_NS);
    let scenario = s.clone();
    let latency = spec.latency_ms * 1e-3;
    let script = move |t: f64| scenario.true_q_gs(t - latency);
    let start = origin - Duration::from_millis(700);
    let mut mt9b = VirtualMt9b::new(device, Box::new(script), origin);
    let emitted: Arc<Mutex<Vec<EmittedSample>>> = Arc::default();
    let log = emitted.clone();
    mt9b.on_sample(move |e| log.lock().map(|mut v| v.push(*e)).unwrap_or(()));
    mt9b.power_on(start);

    let mut recorder =
        SerialRecorder::create(&dir.join("sensor.cap"), Path::new("simulated"), &config)?;
    // The line paced at 115200 baud, USB bursts about every 4 ms: the driver removes a wire time
    // that is there, and its clock model sees the device's drift.
    let mut link = VirtualLink::open(
        mt9b,
        Session::new(config),
        LineFaults::new(0.0, 0.0, 0),
        LinkTiming::realistic(115_200),
        start,
        s.seed ^ 0x05B_05B,
        &mut recorder,
    );
    let end = origin + Duration::from_secs_f64(s.trajectory.duration_s() + 0.3);
    link.run_until(end, &mut recorder, |_| {});
    link.close("end of simulation", &mut recorder);
    recorder.finish()?;

    let truth_path = dir.join("truth/sensor.csv");
    let mut truth =
        std::io::BufWriter::new(std::fs::File::create(&truth_path).map_err(io(&truth_path))?);
    writeln!(truth, "counter,acquired_ns,true_qw,true_qx,true_qy,true_qz,measured_qw,measured_qx,measured_qy,measured_qz").map_err(io(&truth_path))?;
    let emitted = emitted.lock().map(|v| v.clone()).unwrap_or_default();
    for e in &emitted {
        writeln!(
            truth,
            "{},{},{},{}",
            e.counter,
            e.acquired.as_nanos(),
            quat_fields(&e.truth),
            quat_fields(&e.measured)
        )
        .map_err(io(&truth_path))?;
    }
    truth.flush().map_err(io(&truth_path))?;
    Ok(emitted.len())
}

/// The optical tracker: poses of the B-scan at its rate with noise, stamped after its latency.
fn write_tracker(s: &Scenario, dir: &Path) -> Result<usize, SessionError> {
    let spec = &s.tracker;
    let mut recorder = TrackerRecorder::create(
        &dir.join("tracker.cap"),
        spec.rate_hz,
        "probe (phantom_from_bscan)",
    )?;
    let truth_path = dir.join("truth/tracker.csv");
    let mut truth =
        std::io::BufWriter::new(std::fs::File::create(&truth_path).map_err(io(&truth_path))?);
    writeln!(
        truth,
        "counter,true_ns,stamped_ns,tx_mm,ty_mm,tz_mm,qw,qx,qy,qz"
    )
    .map_err(io(&truth_path))?;
    let mut rng = rand_pcg::Pcg64::seed_from_u64(s.seed ^ 0x7AC4_E400);
    // Per-axis σ giving the configured RMS (3D) error.
    let pos = Normal::new(0.0, spec.position_rms_mm / 3f64.sqrt()).expect("σ ≥ 0");
    let rot = Normal::new(0.0, spec.rotation_rms_deg.to_radians() / 3f64.sqrt()).expect("σ ≥ 0");
    let n = (s.trajectory.duration_s() * spec.rate_hz).floor() as u64 + 1;
    for k in 0..n {
        let t = k as f64 / spec.rate_hz;
        let pose = s.pose(t);
        let noise = Isometry3::from_parts(
            Translation3::new(
                pos.sample(&mut rng),
                pos.sample(&mut rng),
                pos.sample(&mut rng),
            ),
            UnitQuaternion::from_scaled_axis(Vector3::new(
                rot.sample(&mut rng),
                rot.sample(&mut rng),
                rot.sample(&mut rng),
            )),
        );
        let true_ns = SESSION_T0_NS + (t * 1e9).round() as u64;
        let stamped = true_ns + (spec.latency_ms * 1e6).round() as u64;
        recorder.append(&TrackerSample {
            counter: k,
            at: HostTime::from_nanos(stamped),
            pose: noise * pose,
        })?;
        writeln!(truth, "{k},{true_ns},{stamped},{}", pose_fields(&pose))
            .map_err(io(&truth_path))?;
    }
    recorder.finish()?;
    truth.flush().map_err(io(&truth_path))?;
    Ok(n as usize)
}
