//! Drift correction end to end on a shipped small session (issue 13, in progress): the speckle
//! sweep with deliberate rotation is tracked from its images and corrected with the MT9-B and
//! with the tracker through a calibration file, and compared with the truth.

mod common;
use common::{freehand, run_ok, truth_calibration};
use freehand::session_dir::SessionDir;
use freehand::sim::{session, Scenario};
use std::path::Path;

#[test]
fn the_mt9b_removes_the_tilt_drift_of_a_sensorless_sweep() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/scenarios");
    let dir = tempfile::tempdir().unwrap();
    for name in ["decorrelation-steps", "speckle-rotation"] {
        let s = Scenario::load(&root.join(format!("{name}.toml"))).unwrap();
        session::run(&s, &dir.path().join(name)).unwrap();
    }
    let curves = dir.path().join("curves.json");
    run_ok(
        freehand()
            .args(["sensorless", "calibrate"])
            .arg(dir.path().join("decorrelation-steps"))
            .arg("--out")
            .arg(&curves),
    );
    // A calibration file with the session's R_SB and sensor offset (the calibration commands
    // that make one are tested in tests/calibration_cli.rs).
    let sweep = SessionDir::new(dir.path().join("speckle-rotation"));
    let cal = dir.path().join("cal.toml");
    truth_calibration(&sweep, &cal, true);
    let out = run_ok(
        freehand()
            .args(["evaluate", "drift"])
            .arg(sweep.root())
            .arg("--curves")
            .arg(&curves)
            .arg("--calibration")
            .arg(&cal)
            .arg("--json"),
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let part = &v["parts"][0];
    assert_eq!(part["part"], "forward");
    let error = |method: &str| part["methods"][method]["tilt_error_deg"].as_f64().unwrap();
    let (sensorless, corrected) = (error("sensorless"), error("orientation"));
    // The sensorless tilt drifts by degrees (docs/sensorless.md); the MT9-B's orientation fixes
    // it to within its noise.
    assert!(
        sensorless.abs() > 1.0,
        "sensorless tilt error {sensorless}°"
    );
    assert!(corrected.abs() < 0.3, "corrected tilt error {corrected}°");
    // Orientation-only correction does not change the length (the filter's job, not its).
    let length = |method: &str| part["methods"][method]["length_mm"].as_f64().unwrap();
    assert!((length("orientation") - length("sensorless")).abs() < 0.1);
    // Tracked with the measured orientation, the RANSAC filter leaves out the distance
    // estimates inconsistent with it: less stretch, the tilt still the sensor's.
    let percent_of = |method: &str| {
        part["methods"][method]["length_error_percent"]
            .as_f64()
            .unwrap()
    };
    assert!(
        percent_of("orientation_filtered").abs() < percent_of("orientation").abs(),
        "filtered {}%, unfiltered {}%",
        percent_of("orientation_filtered"),
        percent_of("orientation")
    );
    assert!(error("orientation_filtered").abs() < 0.3);
    // The 6-DOF tracker (its offset from the calibration file) removes the stretch too.
    assert!(
        percent_of("six_dof").abs() < 3.0
            && percent_of("six_dof").abs() < percent_of("sensorless").abs(),
        "six_dof {}%, sensorless {}%",
        percent_of("six_dof"),
        percent_of("sensorless")
    );
    assert!(
        error("six_dof").abs() < 0.3,
        "six_dof tilt error {}°",
        error("six_dof")
    );

    // Two of the paper's data sets, simulated by drift-table itself, with the same calibration.
    let paper = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/scenarios/paper");
    let out = run_ok(
        freehand()
            .args(["evaluate", "drift-table"])
            .arg(paper.join("linear-5.toml"))
            .arg(paper.join("direction-change-5.toml"))
            .arg("--work")
            .arg(dir.path().join("paper"))
            .arg("--curves")
            .arg(&curves)
            .arg("--calibration")
            .arg(&cal)
            .arg("--json"),
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["sessions"].as_array().unwrap().len(), 2);
    let summary = v["summary"].as_array().unwrap();
    let method = |name: &str| summary.iter().find(|m| m["method"] == name).unwrap();
    for name in [
        "sensorless",
        "orientation",
        "orientation_filtered",
        "six_dof",
    ] {
        // One linear part, a forward and a reverse part.
        assert_eq!(method(name)["parts"], 3, "{name}");
    }
    let tilt = |name: &str| method(name)["median_tilt_error_deg"].as_f64().unwrap();
    assert!(tilt("orientation") < tilt("sensorless"), "{v}");
}
