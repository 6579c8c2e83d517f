//! Calibration on a commercial scanner's recording as PLUS writes it — here made from simulated
//! sessions by `freehand export --bmode` (a black 820 × 616 canvas, log compression with gain,
//! burnt-in annotations, a lower frame rate with jittered, PLUS-filtered stamps, and PLUS's
//! separate tracker buffer with a reference marker, occlusions and a stylus never seen): the
//! temporal calibration on unseen seeds and frame rates from 8.6 to 30 frames/s, with and
//! without annotations, within 2 ms of the truth (and in the median 1 ms of the session's own);
//! the spatial calibration from the video within 0.3° of the session's; `seq info` reads both
//! files.

use std::path::{Path, PathBuf};

mod common;
use common::{freehand, run_ok, toml_with_all};

fn scenario(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("config/scenarios/{name}.toml"))
}

/// `freehand sim run` of a scenario with some keys set.
fn simulate(dir: &Path, name: &str, keys: Vec<(&str, toml::Value)>) -> PathBuf {
    let file = dir.join(format!("{name}.toml"));
    std::fs::write(&file, toml_with_all(&scenario(name), keys)).unwrap();
    let session = dir.join(name);
    run_ok(
        freehand()
            .args(["sim", "run"])
            .arg(&file)
            .arg("--out")
            .arg(&session),
    );
    session
}

fn json(out: &std::process::Output) -> serde_json::Value {
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn scanner_videos_calibrate_within_two_milliseconds_of_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    // (scenario seed, export frame rate, annotations, gain dB): seeds none of the shipped
    // sessions use, each at two rates of a 60 frames/s session.
    let cases = [
        (101, [(30.0, true, 0.0), (10.0, false, 12.0)]),
        (202, [(20.0, true, 12.0), (60.0 / 7.0, true, 0.0)]),
        (303, [(15.0, false, 0.0), (12.0, true, 6.0)]),
    ];
    let (mut errors, mut apart) = (Vec::new(), Vec::new());
    for (seed, exports) in cases {
        let work = dir.path().join(format!("seed-{seed}"));
        std::fs::create_dir_all(&work).unwrap();
        let session = simulate(
            &work,
            "temporal-calibration",
            vec![
                ("seed", seed.into()),
                ("fps", 60.0.into()),
                ("trajectory.duration_s", 6.0.into()),
            ],
        );
        let meta = freehand::session_dir::SessionDir::new(&session)
            .read_metadata()
            .unwrap();
        let truth = (meta.truth.tracker_latency_ms - meta.truth.frame_commit_delay_ms) * 1e-3;
        let own = json(&run_ok(
            freehand()
                .args(["calibrate", "temporal", "--json", "--session"])
                .arg(&session),
        ))["tracker_lag_s"]
            .as_f64()
            .unwrap();
        for (rate, overlay, gain) in exports {
            let (video, tracker) = (work.join("video.igs.mha"), work.join("tracker.igs.mha"));
            let mut export = freehand();
            export
                .arg("export")
                .arg(&session)
                .args(["--bmode", "--compress", "--out"])
                .arg(&video)
                .arg("--tracker-out")
                .arg(&tracker)
                .arg(format!("--frame-rate={rate}"))
                .arg(format!("--gain-db={gain}"))
                .arg(format!("--seed={seed}"));
            if !overlay {
                export.arg("--no-overlay");
            }
            run_ok(&mut export);
            let v = json(&run_ok(
                freehand()
                    .args(["calibrate", "temporal", "--json", "--fixed-seq"])
                    .arg(&video)
                    .arg("--moving-seq")
                    .arg(&tracker)
                    .args(["--moving-transform", "ProbeToReference"]),
            ));
            let lag = v["tracker_lag_s"].as_f64().unwrap();
            eprintln!(
                "seed {seed}, {rate:.2} frames/s, overlay {overlay}, gain {gain:+} dB: \
                 {:+.2} ms from the truth, {:+.2} ms from the session's ({} frames used)",
                (lag - truth) * 1e3,
                (lag - own) * 1e3,
                v["image_frames"]["used"]
            );
            assert_eq!(
                v["transform_path"], "ReferenceToTracker⁻¹ · ProbeToTracker",
                "{v}"
            );
            assert_eq!(v["time_source"], "timestamp", "{v}");
            let frames = v["image_frames"]["frames"].as_u64().unwrap();
            assert!(
                v["image_frames"]["used"].as_u64().unwrap() >= frames * 95 / 100,
                "{v}"
            );
            errors.push((lag - truth).abs());
            apart.push((lag - own).abs());
        }
    }
    // Every video within the goal of the truth; in the median within 1 ms of the session's own
    // calibration (at 8.6 frames/s a 6 s video has 52 frames, and what PLUS's filter leaves of
    // 3 ms of stamp jitter moves the lag by up to 1.6 ms on other seeds: docs/calibration.md).
    let worst = errors.iter().copied().fold(0.0, f64::max);
    apart.sort_by(f64::total_cmp);
    let median = apart[apart.len() / 2];
    eprintln!(
        "worst |error| {:.2} ms over {} videos; median {:.2} ms from the session's",
        worst * 1e3,
        errors.len(),
        median * 1e3
    );
    assert!(worst < 2e-3, "{errors:?}");
    assert!(median < 1e-3, "{apart:?}");
}

#[test]
fn spatial_calibration_from_the_scanner_video_matches_the_sessions() {
    let dir = tempfile::tempdir().unwrap();
    let session = simulate(
        dir.path(),
        "plane-calibration",
        vec![("trajectory.duration_s", 8.0.into())],
    );
    let meta = freehand::session_dir::SessionDir::new(&session)
        .read_metadata()
        .unwrap();
    let offset = format!(
        "--sensor-offset-ms={}",
        meta.truth.frame_commit_delay_ms - meta.truth.sensor_latency_ms
    );
    let (from_session, from_video) = (dir.path().join("s.toml"), dir.path().join("v.toml"));
    run_ok(
        freehand()
            .args(["calibrate", "spatial", "--session"])
            .arg(&session)
            .arg("--out")
            .arg(&from_session)
            .arg(&offset),
    );
    let (video, tracker) = (
        dir.path().join("plane.seq.nrrd"),
        dir.path().join("t.seq.nrrd"),
    );
    run_ok(
        freehand()
            .arg("export")
            .arg(&session)
            .args(["--bmode", "--out"])
            .arg(&video)
            .arg("--tracker-out")
            .arg(&tracker),
    );
    run_ok(
        freehand()
            .args(["calibrate", "spatial", "--images"])
            .arg(&video)
            .arg("--sensor")
            .arg(session.join("sensor.cap"))
            .arg("--out")
            .arg(&from_video)
            .arg(&offset),
    );
    let load = |p: &Path| {
        freehand::calibrate::file::CalibrationFile::load(p)
            .unwrap()
            .r_sb()
            .unwrap()
    };
    let apart = load(&from_session)
        .angle_to(&load(&from_video))
        .to_degrees();
    eprintln!("R_SB from the video is {apart:.3}° from the session's");
    assert!(apart <= 0.3, "{apart}°");

    // `seq info` reads what a PLUS user would open.
    let v = json(&run_ok(
        freehand().args(["seq", "info", "--json"]).arg(&video),
    ));
    assert_eq!(v["dim_size"], serde_json::json!([820, 616, 241]), "{v}");
    assert_eq!(v["element_type"], "MET_UCHAR");
    assert_eq!(v["orientation"], "MFA");
    assert!(v["transforms"].as_object().unwrap().is_empty(), "{v}");
    let t = json(&run_ok(
        freehand().args(["seq", "info", "--json"]).arg(&tracker),
    ));
    // Every tracker sample: 0.7 s before the first frame to 0.3 s past the 8 s session, at 60 Hz.
    assert_eq!(t["dim_size"], serde_json::json!([0, 0, 541]), "{t}");
    assert_eq!(t["transforms"]["StylusToTracker"]["ok"], 0, "{t}");
    assert!(
        t["transforms"]["ProbeToTracker"]["invalid"]
            .as_u64()
            .unwrap()
            > 0,
        "{t}"
    );
    assert_eq!(t["transforms"]["ReferenceToTracker"]["invalid"], 0, "{t}");
}
