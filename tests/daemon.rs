//! The daemon end to end, as on the cart: a simulated session played live by both emulators from
//! one start time (`freehand sim play`) into `freehand run`, whose iceoryx2 streams are read by
//! other processes — `freehand subscribe` (Rust) and a Python service using the Python package
//! iceoryx2 0.10.0 with python/freehand_pose.py — while a slow subscriber lags and another is
//! killed. Every frame's pose must arrive, drift-corrected against the session's truth.

mod common;
use common::{freehand, json_lines, python, run_ok, truth_calibration};
use freehand::evaluate::drift::compare;
use freehand::publish::payload::from_wire;
use freehand::session_dir::SessionDir;
use freehand::sim::{session, Scenario};
use nalgebra::Isometry3;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn spawn(cmd: &mut Command) -> Child {
    cmd.stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn finish(child: Child, what: &str) -> Vec<Value> {
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{what} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    json_lines(&out.stdout)
}

fn pose(v: &Value, which: &str) -> Isometry3<f64> {
    let array = |key: &str| -> Vec<f64> {
        v[key]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    let t = array(&format!("{which}_translation_mm"));
    let q = array(&format!("{which}_rotation_wxyz"));
    from_wire([t[0], t[1], t[2]], [q[0], q[1], q[2], q[3]])
}

/// Frame → (first publication, final revision) of one subscriber's pose samples.
fn by_frame(samples: &[Value]) -> BTreeMap<u64, (Option<Value>, Option<Value>)> {
    let mut frames: BTreeMap<u64, (Option<Value>, Option<Value>)> = BTreeMap::new();
    for s in samples.iter().filter(|s| s.get("frame").is_some()) {
        let entry = frames.entry(s["frame"].as_u64().unwrap()).or_default();
        match s["revision"].as_u64().unwrap() {
            0 => entry.0 = Some(s.clone()),
            _ => entry.1 = Some(s.clone()),
        }
    }
    frames
}

#[test]
fn the_daemon_publishes_drift_corrected_poses_of_every_frame_to_rust_and_python_subscribers() {
    let python = python();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();
    let work = dir.path();
    for (name, file) in [
        (
            "decorrelation-steps",
            "config/scenarios/decorrelation-steps.toml",
        ),
        ("sweep", "config/scenarios/speckle-rotation.toml"),
    ] {
        let s = Scenario::load(&root.join(file)).unwrap();
        session::run(&s, &work.join(name)).unwrap();
    }
    let curves = work.join("curves.json");
    run_ok(
        freehand()
            .args(["sensorless", "calibrate"])
            .arg(work.join("decorrelation-steps"))
            .arg("--out")
            .arg(&curves),
    );
    let sweep = SessionDir::new(work.join("sweep"));
    let calibration = work.join("calibration.toml");
    truth_calibration(&sweep, &calibration, false);
    let prefix = format!("freehand-test-{}", std::process::id());
    let (link, ring) = (work.join("mt9b"), work.join("ring"));
    let config = work.join("freehand.toml");
    std::fs::write(
        &config,
        format!(
            "[sensor]\nport = {:?}\ncalibration = {:?}\n[digitiser]\nring = {:?}\n[tracking]\ncurves = {:?}\n[publish]\nprefix = {prefix:?}\n",
            link, calibration, ring, curves
        ),
    )
    .unwrap();

    let mut daemon = spawn(freehand().arg("--config").arg(&config).arg("run"));
    let seconds = "16";
    let rust = spawn(freehand().args([
        "subscribe",
        "pose",
        "--prefix",
        &prefix,
        "--seconds",
        seconds,
    ]));
    let status = spawn(freehand().args([
        "subscribe",
        "status",
        "--prefix",
        &prefix,
        "--seconds",
        seconds,
    ]));
    let script = root.join("tests/python/subscribe.py");
    let py =
        spawn(
            Command::new(&python)
                .arg(&script)
                .args([&prefix, "pose", "--seconds", seconds]),
        );
    let slow = spawn(Command::new(&python).arg(&script).args([
        &prefix,
        "pose",
        "--seconds",
        seconds,
        "--sleep",
        "0.5",
    ]));
    let py_envelope =
        spawn(
            Command::new(&python)
                .arg(&script)
                .args([&prefix, "envelope", "--seconds", "8"]),
        );
    let mut killed = spawn(freehand().args(["subscribe", "pose", "--prefix", &prefix]));

    let start = Instant::now();
    let player = spawn(
        freehand()
            .args(["sim", "play"])
            .arg(sweep.root())
            .arg("--ring")
            .arg(&ring)
            .arg("--link")
            .arg(&link)
            .args(["--start-in", "4", "--linger", "1"]),
    );
    std::thread::sleep(Duration::from_secs(5));
    // A subscriber killed mid-stream.
    killed.kill().unwrap();
    let _ = killed.wait();
    let out = player.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The sweep is over: its final correction, on request.
    run_ok(freehand().args(["control", "end-sweep", "--prefix", &prefix]));
    std::thread::sleep(Duration::from_secs(2));
    assert!(
        daemon.try_wait().unwrap().is_none(),
        "the daemon stopped on its own"
    );
    let stop = Command::new("kill")
        .args(["-TERM", &daemon.id().to_string()])
        .status()
        .unwrap();
    assert!(stop.success());
    let out = daemon.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "the daemon failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!("daemon ran {:.1} s", start.elapsed().as_secs_f64());
    for line in String::from_utf8_lossy(&out.stderr).lines() {
        if line.contains("pipeline counters") {
            eprintln!("{line}");
        }
    }

    let truth: Vec<Isometry3<f64>> = sweep
        .read_truth_frames()
        .unwrap()
        .into_iter()
        .map(|t| t.pose)
        .collect();
    let scenario = Scenario::of_session(&sweep).unwrap();
    let centre = scenario.centre();
    let rust = by_frame(&finish(rust, "freehand subscribe pose"));
    let py = by_frame(&finish(py, "the Python subscriber"));
    for (who, frames) in [("Rust", &rust), ("Python", &py)] {
        assert_eq!(frames.len(), truth.len(), "{who}: frames received");
        assert!(
            frames.values().all(|(a, b)| a.is_some() && b.is_some()),
            "{who}: every frame first published and finally revised"
        );
    }
    // Both languages read the same samples.
    for (f, (a, b)) in &rust {
        let (pa, pb) = &py[f];
        assert_eq!(
            a.as_ref().unwrap()["corrected_translation_mm"],
            pa.as_ref().unwrap()["corrected_translation_mm"]
        );
        assert_eq!(b.as_ref().unwrap()["flags"], pb.as_ref().unwrap()["flags"]);
    }
    let select = |which: &str, final_revision: bool| -> Vec<Isometry3<f64>> {
        rust.values()
            .map(|(a, b)| pose(if final_revision { b } else { a }.as_ref().unwrap(), which))
            .collect()
    };
    let evaluation = compare(
        &scenario.name,
        &truth,
        centre,
        &[
            ("tracked", select("sensorless", true)),
            ("orientation_incremental", select("corrected", false)),
            ("orientation", select("corrected", true)),
        ],
    );
    eprintln!("{}", evaluation.table());
    let statuses = finish(status, "freehand subscribe status");
    eprintln!("status: {}", statuses.last().expect("status samples"));
    for part in &evaluation.parts {
        let batch = &part.methods["orientation"];
        let live = &part.methods["orientation_incremental"];
        // The sweep turns by 4°, which the images alone read with degrees of drift
        // (tests/drift.rs); the published poses are corrected to a tenth of a degree, live and
        // final. The length is a smoke bound, not issue 13's goal (a median over the paper's
        // data sets): this sweep also turns 3° in yaw and 2° in roll, whose decorrelation reads
        // as distance — +7.2 % with the contrast factor (2026-12-18), which took away the
        // short reading (−4.2 to −4.4 % before) that had hidden it.
        assert!(
            batch.tilt_error_deg.abs() < 0.2,
            "{}: final tilt error {}°",
            part.part,
            batch.tilt_error_deg
        );
        assert!(
            live.tilt_error_deg.abs() < 0.2,
            "{}: live tilt error {}°",
            part.part,
            live.tilt_error_deg
        );
        assert!(
            batch.length_error_percent.abs() < 10.0,
            "{}: length error {}%",
            part.part,
            batch.length_error_percent
        );
    }
    // The slow subscriber lost at most its own oldest samples; the daemon dropped nothing.
    let slow = finish(slow, "the slow Python subscriber");
    assert!(
        slow.iter().any(|s| s.get("frame").is_some()),
        "the slow subscriber received poses"
    );
    let last = statuses.last().expect("status samples");
    assert_eq!(last["rf_frames"].as_u64().unwrap(), truth.len() as u64);
    assert_eq!(last["tracked"].as_u64().unwrap(), truth.len() as u64);
    assert_eq!(last["poses_dropped"], 0);
    assert_eq!(last["rf_dropped"], 0);
    assert_eq!(last["calibrated"], 1);
    let envelopes = finish(py_envelope, "the Python envelope subscriber");
    let frames: Vec<&Value> = envelopes
        .iter()
        .filter(|e| e.get("header").is_some())
        .collect();
    assert!(!frames.is_empty(), "envelope frames");
    let h = &frames[0]["header"];
    assert_eq!(
        frames[0]["values"].as_u64().unwrap(),
        h["vectors"].as_u64().unwrap() * h["samples"].as_u64().unwrap()
    );
}
