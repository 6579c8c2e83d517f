//! Calibration of the orientation sensor on the shipped simulated sessions, against their truth:
//! temporal (the MT9-B's and the tracker's lag), spatial (R_SB from the water-bath floor), the
//! orientation accuracy of the mechanism experiment, and the refusals (no line, too little
//! motion). The sessions are simulated once per test run.

use freehand::calibrate::inputs::{session_sensor, session_tracker};
use freehand::calibrate::line::LineResult;
use freehand::calibrate::{self as cal, ImageSignal};
use freehand::evaluate::calibration::{
    calibration_precision, held_orientations, orientation_accuracy,
};
use freehand::session_dir::SessionDir;
use freehand::sim::session::{self, COMMIT_DELAY_NS};
use freehand::sim::Scenario;
use std::path::Path;
use std::sync::{Mutex, OnceLock};

/// The shipped scenario `config/scenarios/<name>.toml` (changed by `edit`), simulated once into
/// a directory shared by the tests of this run.
fn simulated(name: &str, edit: impl FnOnce(&mut Scenario)) -> SessionDir {
    // One directory under the target's scratch space, emptied when this run first uses it: no
    // directory left behind per run. A test that panics while simulating does not poison the
    // others (the lock's data is only the directory, which stays consistent).
    static ROOT: OnceLock<std::path::PathBuf> = OnceLock::new();
    static LOCK: Mutex<()> = Mutex::new(());
    let _guard = LOCK.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    let root = ROOT.get_or_init(|| {
        let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("calibration-sessions");
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        root
    });
    let mut s = Scenario::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("config/scenarios/{name}.toml")),
    )
    .unwrap();
    edit(&mut s);
    let dir = SessionDir::new(root.join(&s.name));
    if !dir.exists() {
        // Rendered aside and renamed: a render that panics leaves no half-made session.
        let partial = root.join(format!("{}.partial", s.name));
        let _ = std::fs::remove_dir_all(&partial);
        session::run(&s, &partial).unwrap();
        std::fs::rename(&partial, dir.root()).unwrap();
    }
    dir
}

fn commit_delay_s() -> f64 {
    COMMIT_DELAY_NS as f64 * 1e-9
}

#[test]
fn temporal_calibration_finds_both_lags_within_a_millisecond() {
    let dir = simulated("temporal-calibration", |_| {});
    let s = Scenario::of_session(&dir).unwrap();
    let lines = cal::session_lines(&dir).unwrap();
    assert!(lines.iter().all(|l| l.line.line().is_some()));
    let sensor =
        cal::sensor_lag(&lines, &session_sensor(&dir).unwrap(), ImageSignal::Height).unwrap();
    let tracker = cal::tracker_lag(&lines, &session_tracker(&dir).unwrap()).unwrap();
    // Frames are stamped at commit, 1 ms after acquisition: each stream lags the stamps by its
    // latency less that.
    let true_sensor = s.sensor.latency_ms * 1e-3 - commit_delay_s();
    let true_tracker = s.tracker.latency_ms * 1e-3 - commit_delay_s();
    assert!(
        (sensor.lag_s - true_sensor).abs() < 1e-3,
        "{sensor:?} vs {true_sensor}"
    );
    assert!(
        (tracker.lag_s - true_tracker).abs() < 1e-3,
        "{tracker:?} vs {true_tracker}"
    );
    assert!(sensor.quality > 0.95 && tracker.quality > 0.95);
}

#[test]
fn spatial_calibration_recovers_r_sb_and_orientation_accuracy_meets_the_goals() {
    let plane = simulated("plane-calibration", |_| {});
    let s = Scenario::of_session(&plane).unwrap();
    let offset = -(s.sensor.latency_ms * 1e-3 - commit_delay_s());
    let lines = cal::session_lines(&plane).unwrap();
    let track = session_sensor(&plane).unwrap();
    let c = cal::spatial_calibration(&lines, &track, offset).unwrap();
    let truth = s.sensor.r_sb();
    // The error about each B-scan axis, and the precision the fit reports, against the goals
    // (docs/calibration.md: sd tilt ≤ 0.5°, yaw ≤ 0.5°, roll ≤ 0.08°), not against the fit's
    // own uncertainty: one calibration errs by at most twice the precision goal.
    let e = (truth.inverse() * c.r_sb).scaled_axis();
    let goal_sd = [0.5, 0.5, 0.08];
    eprintln!(
        "calibration error tilt/yaw/roll {:.3}° {:.3}° {:.3}°, reported sd {:?}",
        e[0].to_degrees(),
        e[1].to_degrees(),
        e[2].to_degrees(),
        c.sd_tilt_yaw_roll_deg
    );
    for k in 0..3 {
        assert!(
            e[k].to_degrees().abs() <= 2.0 * goal_sd[k],
            "axis {k}: {:.3}° off (goal sd {}°): {c:?}",
            e[k].to_degrees(),
            goal_sd[k]
        );
        assert!(
            c.sd_tilt_yaw_roll_deg[k] <= goal_sd[k],
            "axis {k}: reported sd {:.3}° above the goal {}°",
            c.sd_tilt_yaw_roll_deg[k],
            goal_sd[k]
        );
    }
    assert!(c.warnings.is_empty(), "{:?}", c.warnings);
    assert!(c.images_used > 550, "{c:?}");

    // The mechanism experiment with this calibration and with the true one.
    let mechanism = simulated("mechanism", |_| {});
    let track = session_sensor(&mechanism).unwrap();
    let held = held_orientations(&mechanism, &track, offset).unwrap();
    assert_eq!(held.len(), 77);
    // Asserted on the estimated calibration alone; the true one is the control (what the
    // simulator's noise alone gives).
    let a = orientation_accuracy(&held, &[c.r_sb]);
    let control = orientation_accuracy(&held, &[truth]);
    assert_eq!(a.pairs, 77 * 76 / 2);
    eprintln!("orientation accuracy {a:?}\ncontrol (true calibration) {control:?}");
    for (axis, spread) in [
        ("tilt", a.tilt_deg),
        ("yaw", a.yaw_deg),
        ("roll", a.roll_deg),
    ] {
        assert!(
            spread.mean.abs() <= 0.1 && spread.sd <= 0.3,
            "{axis}: {spread:?}"
        );
    }
    // Near a ferromagnetic part the yaw degrades, the tilt does not.
    let magnetic = simulated("mechanism-magnetic", |_| {});
    let track = session_sensor(&magnetic).unwrap();
    let held = held_orientations(&magnetic, &track, offset).unwrap();
    let m = orientation_accuracy(&held, &[c.r_sb]);
    assert!(m.yaw_deg.sd > 4.0 * a.yaw_deg.sd, "{m:?} vs {a:?}");
    assert!(m.tilt_deg.sd <= 0.3, "{m:?}");
}

#[test]
fn repeated_calibrations_are_precise() {
    // Four repeats of a shorter plane session (the CLI runs 25: BENCHMARKS.md).
    let mut r_sb = Vec::new();
    let mut truth = None;
    for k in 0..4 {
        let dir = simulated("plane-calibration", |s| {
            s.name = format!("plane-repeat-{k}");
            s.seed += 100 + k;
            if let freehand::sim::trajectory::TrajectorySpec::Wobble { duration_s, .. } =
                &mut s.trajectory
            {
                *duration_s = 12.0;
            }
        });
        let s = Scenario::of_session(&dir).unwrap();
        truth = Some(s.sensor.r_sb());
        let lines = cal::session_lines(&dir).unwrap();
        let c = cal::spatial_calibration(&lines, &session_sensor(&dir).unwrap(), -0.011).unwrap();
        r_sb.push(c.r_sb);
    }
    let p = calibration_precision(&r_sb, truth).unwrap();
    let [tilt, yaw, roll] = p.sd_tilt_yaw_roll_deg;
    // The precision goals as they are (docs/calibration.md), and the mean calibration within
    // the tilt goal of the truth.
    eprintln!("precision over 4 repeats: {p:?}");
    assert!(roll <= 0.08 && yaw <= 0.5 && tilt <= 0.5, "{p:?}");
    assert!(p.mean_error_deg.unwrap() <= 0.5, "{p:?}");
}

#[test]
fn refusals_no_line_and_too_little_motion() {
    // Speckle without a floor: every frame says so instead of guessing.
    let speckle = simulated("mechanism", |s| {
        s.name = "speckle-only".into();
        if let freehand::sim::trajectory::TrajectorySpec::Mechanism { hold_s, .. } =
            &mut s.trajectory
        {
            *hold_s = 0.02;
        }
    });
    let lines = cal::session_lines(&speckle).unwrap();
    assert!(lines.len() > 30);
    for l in &lines {
        match &l.line {
            LineResult::NoLine { reason } => assert!(reason.contains("needed"), "{reason}"),
            LineResult::Line(line) => panic!("frame {}: {line:?}", l.frame_number),
        }
    }
    // The floor, but the probe is only rocked in the image plane: no tilt and no turn about the
    // beam axis, which the calibration names.
    let dir = simulated("plane-calibration", |s| {
        s.name = "plane-roll-only".into();
        if let freehand::sim::trajectory::TrajectorySpec::Wobble {
            duration_s,
            amplitude_deg,
            ..
        } = &mut s.trajectory
        {
            *duration_s = 6.0;
            *amplitude_deg = [0.5, 0.5, 25.0];
        }
    });
    let lines = cal::session_lines(&dir).unwrap();
    match cal::spatial_calibration(&lines, &session_sensor(&dir).unwrap(), -0.011) {
        Ok(c) => {
            // Roll-only motion does not determine R_SB: the report says so, naming the missing
            // motion or the least-determined parameter (which of them depends on where the
            // undetermined solution lands: the motion ranges are measured about its axes).
            let w = c.warnings.join("; ");
            assert!(
                w.contains("tilt (rock")
                    || w.contains("yaw (turn")
                    || w.contains("poorly conditioned"),
                "{w}"
            );
        }
        Err(e) => {
            let e = e.to_string();
            assert!(e.contains("too little motion") && e.contains("yaw"), "{e}")
        }
    }
    // Held still over the floor: no temporal calibration either.
    let still = simulated("temporal-calibration", |s| {
        s.name = "temporal-still".into();
        if let freehand::sim::trajectory::TrajectorySpec::Periodic {
            duration_s,
            axial_mm,
            tilt_deg,
            ..
        } = &mut s.trajectory
        {
            *duration_s = 3.0;
            *axial_mm = 0.02;
            *tilt_deg = 0.05;
        }
    });
    let lines = cal::session_lines(&still).unwrap();
    let e = cal::tracker_lag(&lines, &session_tracker(&still).unwrap()).unwrap_err();
    assert!(e.to_string().contains("too little motion"), "{e}");
}
