//! Simulated sessions: a scenario rendered into a session directory (format: docs/simulator.md)
//! — an RF capture, an MT9-B serial capture, a tracker capture, ground truth and metadata.
//!
//! Everything runs on a virtual host clock starting at [`SESSION_T0_NS`], so the same scenario and
//! seed give the same bytes. The MT9-B stream is made by the real thing: the emulated device and
//! the driver's session exchange bytes in virtual time (USB bursts about every 4 ms), and every link event is
//! recorded, exactly as `freehand sensor record` does on a live port.

use super::render::Renderer;
use super::scenario::Scenario;
use super::tracker_error::TrackerError;
use crate::capture::rf::RfRecorder;
use crate::capture::serial::SerialRecorder;
use crate::capture::tracker::{TrackerRecorder, TrackerSample};
use crate::capture::CaptureError;
use crate::session_dir::{
    self, SessionDir, SessionDirError, SessionFiles, SessionMetadata, SessionSummary, SessionTruth,
    TruthFrame, TruthSensorSample, TruthTrackerSample, TruthWriter,
};
use freehand_clock::HostTime;
use freehand_digitiser::RfFrame;
use freehand_xbus::emulator::{
    DeviceSpec, EmittedSample, LineFaults, LinkTiming, StoredSettings, VirtualLink, VirtualMt9b,
};
use freehand_xbus::message::{DataFormat, OrientationMode};
use freehand_xbus::{Session, SessionConfig};
use nalgebra::Isometry3;
use rand::SeedableRng;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Virtual host time of the session's first frame.
pub const SESSION_T0_NS: u64 = 10_000_000_000;
/// A frame is committed this long after it was acquired.
pub const COMMIT_DELAY_NS: u64 = 1_000_000;
/// The MT9-B is powered and the tracker streams from this long before the first frame, and both
/// run this long past the sweep's end: a real cart's sensors are running before the operator
/// starts recording, so the first and last frames have samples on both sides, as every other
/// frame has.
const LEAD_IN: Duration = Duration::from_millis(700);
const RUN_OUT: Duration = Duration::from_millis(300);

#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error(transparent)]
    Capture(#[from] CaptureError),
    #[error(transparent)]
    SessionDir(#[from] SessionDirError),
}

/// Writes the session of `scenario` into `dir` (created; existing capture files are never
/// overwritten).
pub fn run(scenario: &Scenario, dir: &Path) -> Result<SessionSummary, SessionError> {
    run_with_progress(scenario, dir, &mut |_, _| {})
}

/// As [`run`], calling `progress(frames rendered, frames)` after each frame (for a progress bar).
pub fn run_with_progress(
    scenario: &Scenario,
    dir: &Path,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<SessionSummary, SessionError> {
    let dir = &SessionDir::new(dir);
    dir.create()?;
    let frames = write_rf(scenario, dir, progress)?;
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
    let meta = SessionMetadata {
        format: session_dir::FORMAT.into(),
        version: 1,
        scenario: serde_json::to_value(scenario).expect("a scenario serialises"),
        geometry: scenario.probe.geometry(),
        t0_ns: SESSION_T0_NS,
        files: SessionFiles::standard(scenario.sensor.enabled, scenario.tracker.enabled),
        truth: SessionTruth {
            r_sb: [r_sb.w, r_sb.i, r_sb.j, r_sb.k],
            global_from_phantom: [o.w, o.i, o.j, o.k],
            frame_commit_delay_ms: COMMIT_DELAY_NS as f64 * 1e-6,
            sensor_latency_ms: scenario.sensor.latency_ms,
            tracker_latency_ms: scenario.tracker.latency_ms,
            sensor_clock_drift_ppm: scenario.sensor.clock_drift_ppm,
        },
        summary: summary.clone(),
    };
    dir.write_metadata(&meta)?;
    Ok(summary)
}

/// Renders the scenario's frames one by one (bounded memory): `each(frame, acquired, pose, rf)`
/// with the frame's virtual host time of acquisition and its true `phantom_from_bscan`. The
/// same scenario gives the same frames, whether written to a session or used in memory.
pub fn render_frames<E>(
    s: &Scenario,
    mut each: impl FnMut(usize, u64, &Isometry3<f64>, &RfFrame) -> Result<(), E>,
) -> Result<usize, E> {
    let mut renderer = Renderer::new(s.probe.clone(), s.phantom.clone(), s.seed);
    renderer.add_noise = s.electronic_noise;
    let g = renderer.geometry();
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
        each(f, acquired, &pose, &rf)?;
    }
    Ok(n)
}

/// The frames into `rf.cap`, truth in `truth/frames.csv`.
fn write_rf(
    s: &Scenario,
    dir: &SessionDir,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<usize, SessionError> {
    let mut recorder = RfRecorder::create(&dir.rf_capture(), s.probe.geometry())?;
    let mut truth = TruthWriter::create(&dir.truth_frames())?;
    let n = s.frames();
    render_frames(s, |f, acquired_ns, pose, rf| -> Result<(), SessionError> {
        recorder.append(rf)?;
        truth.append(&TruthFrame {
            frame: f as u64,
            acquired_ns,
            pose: *pose,
        })?;
        progress(f + 1, n);
        Ok(())
    })?;
    recorder.finish()?;
    truth.finish()?;
    Ok(n)
}

/// The MT9-B: emulated device ↔ driver session in virtual time, recorded into `sensor.cap`.
fn write_sensor(s: &Scenario, dir: &SessionDir) -> Result<usize, SessionError> {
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
    let start = origin - LEAD_IN;
    let mut mt9b = VirtualMt9b::new(device, Box::new(script), origin);
    let emitted: Arc<Mutex<Vec<EmittedSample>>> = Arc::default();
    let log = emitted.clone();
    mt9b.on_sample(move |e| log.lock().map(|mut v| v.push(*e)).unwrap_or(()));
    mt9b.power_on(start);

    let mut recorder =
        SerialRecorder::create(&dir.sensor_capture(), Path::new("simulated"), &config)?;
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
    let end = origin + Duration::from_secs_f64(s.duration_s() + RUN_OUT.as_secs_f64());
    link.run_until(end, &mut recorder, |_| {});
    link.close("end of simulation", &mut recorder);
    recorder.finish()?;

    let mut truth = TruthWriter::create(&dir.truth_sensor())?;
    let emitted = emitted.lock().map(|v| v.clone()).unwrap_or_default();
    for e in &emitted {
        truth.append(&TruthSensorSample {
            counter: e.counter as u64,
            acquired_ns: e.acquired.as_nanos(),
            truth: e.truth,
            measured: e.measured,
        })?;
    }
    truth.finish()?;
    Ok(emitted.len())
}

/// The optical tracker: poses of the B-scan at its rate with noise, stamped after its latency,
/// from [`LEAD_IN`] before the first frame to [`RUN_OUT`] after the sweep.
fn write_tracker(s: &Scenario, dir: &SessionDir) -> Result<usize, SessionError> {
    let spec = &s.tracker;
    let mut recorder = TrackerRecorder::create(
        &dir.tracker_capture(),
        spec.rate_hz,
        "probe (phantom_from_bscan)",
    )?;
    let mut truth = TruthWriter::create(&dir.truth_tracker())?;
    let mut rng = rand_pcg::Pcg64::seed_from_u64(s.seed ^ 0x7AC4_E400);
    let error = TrackerError::new(spec, &mut rng);
    let lead_in = LEAD_IN.as_secs_f64();
    let span = lead_in + s.duration_s() + RUN_OUT.as_secs_f64();
    let n = (span * spec.rate_hz).floor() as u64 + 1;
    for k in 0..n {
        let t = k as f64 / spec.rate_hz - lead_in;
        let pose = s.pose(t);
        let true_ns = (SESSION_T0_NS as f64 + t * 1e9).round() as u64;
        let stamped = true_ns + (spec.latency_ms * 1e6).round() as u64;
        recorder.append(&TrackerSample {
            counter: k,
            at: HostTime::from_nanos(stamped),
            pose: error.reported(&pose, &mut rng),
        })?;
        truth.append(&TruthTrackerSample {
            counter: k,
            true_ns,
            stamped_ns: stamped,
            pose,
        })?;
    }
    recorder.finish()?;
    truth.finish()?;
    Ok(n as usize)
}
