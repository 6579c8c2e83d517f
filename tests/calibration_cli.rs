//! The calibration commands as their users run them: a session's temporal and spatial
//! calibration into one calibration file, the export of a session as PLUS sequence files and
//! the temporal calibration on those files (with `--json`), and the refusals that name the file
//! and the field: a truncated or malformed sequence file, a transform the file cannot provide.

use std::path::{Path, PathBuf};
use std::process::Command;

mod common;
use common::{freehand, run_err, run_ok, toml_with};

/// `freehand calibrate temporal` on a video and a tracker sequence.
fn temporal_on_sequences(video: &Path, tracker: &Path, transform: &str) -> Command {
    let mut c = freehand();
    c.args(["calibrate", "temporal", "--json", "--fixed-seq"])
        .arg(video)
        .arg("--moving-seq")
        .arg(tracker)
        .args(["--moving-transform", transform]);
    c
}

fn scenario(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("config/scenarios/{name}.toml"))
}

/// The temporal-calibration scenario, shortened to 6 s, simulated with `freehand sim run`.
fn temporal_session(dir: &Path) -> PathBuf {
    let short = dir.join("temporal.toml");
    std::fs::write(
        &short,
        toml_with(
            &scenario("temporal-calibration"),
            "trajectory.duration_s",
            6.0,
        ),
    )
    .unwrap();
    let session = dir.join("temporal");
    run_ok(
        freehand()
            .args(["sim", "run"])
            .arg(&short)
            .arg("--out")
            .arg(&session),
    );
    session
}

#[test]
fn session_calibrations_go_into_one_file_the_daemon_can_load() {
    let dir = tempfile::tempdir().unwrap();
    let session = temporal_session(dir.path());
    let cal = dir.path().join("cal.toml");
    let out = run_ok(
        freehand()
            .args(["calibrate", "temporal", "--json", "--session"])
            .arg(&session)
            .arg("--out")
            .arg(&cal),
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // 12 ms sensor latency, 20 ms tracker latency, frames stamped 1 ms after acquisition.
    let sensor = v["sensor_lag_s"].as_f64().unwrap();
    let tracker = v["tracker_lag_s"].as_f64().unwrap();
    assert!((sensor - 0.011).abs() < 1e-3, "{v}");
    assert!((tracker - 0.019).abs() < 1e-3, "{v}");
    assert!(v["sensor_quality"].as_f64().unwrap() > 0.95);

    // The floor session, calibrated into the same file: the temporal section stays and is
    // used as the sensor offset.
    let plane = dir.path().join("plane");
    let short = dir.path().join("plane.toml");
    std::fs::write(
        &short,
        toml_with(&scenario("plane-calibration"), "trajectory.duration_s", 8.0),
    )
    .unwrap();
    run_ok(
        freehand()
            .args(["sim", "run"])
            .arg(&short)
            .arg("--out")
            .arg(&plane),
    );
    let out = run_ok(
        freehand()
            .args(["calibrate", "spatial", "--session"])
            .arg(&plane)
            .arg("--out")
            .arg(&cal),
    );
    let report = String::from_utf8_lossy(&out.stdout);
    assert!(
        report.contains("roll") && report.contains("condition number"),
        "{report}"
    );
    assert!(
        report.contains(&format!("sensor offset {:.1} ms", -sensor * 1e3)),
        "{report}"
    );
    let file = freehand::calibrate::file::CalibrationFile::load(&cal).unwrap();
    let truth = freehand::sim::Scenario::load(&short).unwrap().sensor.r_sb();
    // Twice the tilt precision goal (0.5°), as in tests/calibration.rs.
    assert!(file.r_sb().unwrap().angle_to(&truth).to_degrees() <= 1.0);
    assert!((file.sensor_offset_s().unwrap() + sensor).abs() < 1e-12);

    // The same from a B-mode video sequence and the serial capture.
    let video = dir.path().join("plane.igs.mha");
    run_ok(
        freehand()
            .arg("export")
            .arg(&plane)
            .arg("--out")
            .arg(&video),
    );
    let from_video = dir.path().join("from-video.toml");
    let out = run_ok(
        freehand()
            .args(["calibrate", "spatial", "--json", "--images"])
            .arg(&video)
            .arg("--sensor")
            .arg(plane.join("sensor.cap"))
            .arg("--out")
            .arg(&from_video)
            .arg(format!("--sensor-offset-ms={}", -sensor * 1e3)),
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["images_used"].as_u64().unwrap() > 200, "{v}");
    // Against the goals, not the fit's own uncertainty: the same bound as from the captures
    // (8 s of a small geometry), and the reported tilt sd capped at twice its goal (0.5°).
    let other = freehand::calibrate::file::CalibrationFile::load(&from_video).unwrap();
    let sd = v["sd_tilt_yaw_roll_deg"][0].as_f64().unwrap();
    let off = other.r_sb().unwrap().angle_to(&truth).to_degrees();
    eprintln!("from the video: {off:.3}° from the truth, tilt sd {sd:.3}°");
    assert!(off <= 1.0, "{off}°: {v}");
    assert!(sd <= 1.0, "reported tilt sd {sd}°: {v}");

    // The daemon's configuration names the file; a damaged one is refused naming it.
    let config = dir.path().join("cart.toml");
    std::fs::write(
        &config,
        format!("[sensor]\ncalibration = \"{}\"\n", cal.display()),
    )
    .unwrap();
    let c = freehand::config::Config::load(&config).unwrap();
    assert!(freehand::daemon::load_sensor_calibration(&c)
        .unwrap()
        .is_some());
    std::fs::write(
        &cal,
        "format = \"freehand sensor calibration\"\nversion = 7\n",
    )
    .unwrap();
    let e = freehand::daemon::load_sensor_calibration(&c)
        .unwrap_err()
        .to_string();
    assert!(e.contains("cal.toml") && e.contains("version"), "{e}");
}

#[test]
fn sequence_files_export_and_temporal_calibration() {
    let dir = tempfile::tempdir().unwrap();
    let session = temporal_session(dir.path());
    for (video, tracker, compress) in [
        ("video.igs.mha", "tracker.igs.mha", true),
        ("video.seq.nrrd", "tracker.igs.nrrd", false),
    ] {
        let video = dir.path().join(video);
        let tracker = dir.path().join(tracker);
        let mut export = freehand();
        export
            .arg("export")
            .arg(&session)
            .arg("--out")
            .arg(&video)
            .arg("--tracker-out")
            .arg(&tracker);
        if compress {
            export.arg("--compress");
        }
        run_ok(&mut export);
        let out = run_ok(&mut temporal_on_sequences(
            &video,
            &tracker,
            "ProbeToReference",
        ));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let lag = v["tracker_lag_s"].as_f64().unwrap();
        assert!((lag - 0.019).abs() < 1e-3, "{v}");
        assert!(v["quality"].as_f64().unwrap() > 0.95, "{v}");

        // A transform the file cannot provide.
        let e = run_err(&mut temporal_on_sequences(
            &video,
            &tracker,
            "StylusToReference",
        ));
        assert!(
            e.contains("StylusToReference") && e.contains("ProbeToTracker, ReferenceToTracker"),
            "{e}"
        );
    }
    // Truncated: the pixel data stops short.
    let video = dir.path().join("video.igs.mha");
    let bytes = std::fs::read(&video).unwrap();
    let cut = dir.path().join("cut.igs.mha");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = run_err(&mut temporal_on_sequences(
        &cut,
        &dir.path().join("tracker.igs.mha"),
        "ProbeToReference",
    ));
    assert!(e.contains("cut.igs.mha") && e.contains("truncated"), "{e}");
    // Malformed: a timestamp that is not a number.
    let tracker = dir.path().join("tracker.igs.mha");
    let mut bytes = std::fs::read(&tracker).unwrap();
    let key = b"Seq_Frame0003_Timestamp = ";
    let at = bytes.windows(key.len()).position(|w| w == key).unwrap() + key.len();
    bytes.insert(at, b'x');
    let bad = dir.path().join("bad.igs.mha");
    std::fs::write(&bad, bytes).unwrap();
    let e = run_err(&mut temporal_on_sequences(&video, &bad, "ProbeToReference"));
    assert!(
        e.contains("bad.igs.mha") && e.contains("Seq_Frame0003_Timestamp"),
        "{e}"
    );
}

/// The mechanism scenario with its orientations held 0.25 s (0.5 shipped), written into `dir`.
fn short_mechanism(dir: &Path) -> PathBuf {
    let path = dir.join("mechanism.toml");
    std::fs::write(
        &path,
        toml_with(&scenario("mechanism"), "trajectory.hold_s", 0.25),
    )
    .unwrap();
    path
}

#[test]
fn evaluations_print_the_papers_tables_and_json() {
    let dir = tempfile::tempdir().unwrap();
    let short = short_mechanism(dir.path());
    let out = run_ok(
        freehand()
            .args([
                "evaluate",
                "orientation-accuracy",
                "--true-calibration",
                "--json",
            ])
            .arg(&short)
            .arg("--work")
            .arg(dir.path()),
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["pairs"], 77 * 76 / 2);
    for axis in ["tilt_deg", "yaw_deg", "roll_deg"] {
        assert!(v[axis]["mean"].as_f64().unwrap().abs() < 0.1, "{v}");
        assert!(v[axis]["sd"].as_f64().unwrap() < 0.3, "{v}");
    }
    let e = run_err(
        freehand()
            .args(["evaluate", "orientation-accuracy"])
            .arg(&short)
            .arg("--work")
            .arg(dir.path()),
    );
    assert!(e.contains("--calibration"), "{e}");
}

#[test]
fn calibration_precision_then_orientation_accuracy_with_the_estimated_calibrations() {
    let dir = tempfile::tempdir().unwrap();
    // Three repeats of a 10 s plane session (the documented figures use 25 of 20 s).
    let plane = dir.path().join("plane.toml");
    std::fs::write(
        &plane,
        toml_with(
            &scenario("plane-calibration"),
            "trajectory.duration_s",
            10.0,
        ),
    )
    .unwrap();
    let calibrations = dir.path().join("calibrations");
    let out = run_ok(
        freehand()
            .args([
                "evaluate",
                "calibration-precision",
                "--repeats",
                "3",
                "--json",
            ])
            .args(["--sensor-offset-ms", "-11"])
            .arg(&plane)
            .arg("--work")
            .arg(dir.path().join("plane-sessions"))
            .arg("--out-dir")
            .arg(&calibrations),
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    eprintln!("precision: {v}");
    let p = &v["report"];
    assert_eq!(p["calibrations"], 3, "{p}");
    let sd = |k: usize| p["sd_tilt_yaw_roll_deg"][k].as_f64().unwrap();
    // The precision goals (roll ≤ 0.08°, yaw and tilt ≤ 0.5°), and the mean calibration within
    // the tilt goal of the truth.
    assert!(sd(0) <= 0.5 && sd(1) <= 0.5 && sd(2) <= 0.08, "{p}");
    assert!(p["mean_error_deg"].as_f64().unwrap() <= 0.5, "{p}");
    assert_eq!(std::fs::read_dir(&calibrations).unwrap().count(), 3);

    // The mechanism experiment with those three estimated calibrations, not the truth.
    let mechanism = short_mechanism(dir.path());
    let out = run_ok(
        freehand()
            .args(["evaluate", "orientation-accuracy", "--json"])
            .args(["--sensor-offset-ms", "-11"])
            .arg(&mechanism)
            .arg("--calibration")
            .arg(&calibrations)
            .arg("--work")
            .arg(dir.path()),
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    eprintln!("accuracy: {v}");
    assert_eq!(v["pairs"], 3 * 77 * 76 / 2);
    for axis in ["tilt_deg", "yaw_deg", "roll_deg"] {
        assert!(v[axis]["mean"].as_f64().unwrap().abs() <= 0.1, "{v}");
        assert!(v[axis]["sd"].as_f64().unwrap() <= 0.3, "{v}");
    }
}
