//! The `freehand` binary as its users run it: decode a raw byte file, emulate a sensor in one
//! process and stream / record / replay / probe it from others, refuse a bad configuration.

use std::path::Path;
use std::process::Stdio;

mod common;
use common::{emulate, emulate_with, freehand, json_lines, run_ok};

#[test]
fn xbus_decode_prints_one_object_per_message_and_a_summary() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("raw.bin");
    let mut bytes = vec![0x13, 0x37]; // garbage
    bytes.extend_from_slice(&[0xFA, 0xFF, 0x30, 0x00, 0xD1]); // GoToConfig
    bytes.extend_from_slice(&[0xFA, 0xFF, 0x42, 0x01, 0x04, 0xBA]); // Error 0x04
                                                                    // MTData2: PacketCounter 7, SampleTimeFine 1000, Quaternion (1, 0, 0, 0), StatusWord 3.
    let mut payload = vec![
        0x10, 0x20, 0x02, 0x00, 0x07, 0x10, 0x60, 0x04, 0x00, 0x00, 0x03, 0xE8, 0x20, 0x10, 0x10,
    ];
    payload.extend_from_slice(&[0x3F, 0x80, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]);
    payload.extend_from_slice(&[0xE0, 0x20, 0x04, 0, 0, 0, 3]);
    let mut frame = vec![0xFA, 0xFF, 0x36, payload.len() as u8];
    frame.extend_from_slice(&payload);
    let sum = frame[1..].iter().fold(0u8, |s, &b| s.wrapping_add(b));
    frame.push(sum.wrapping_neg());
    bytes.extend_from_slice(&frame);
    bytes.extend_from_slice(&[0xFA, 0xFF, 0x30, 0x00, 0xD2]); // bad checksum
    std::fs::write(&file, &bytes).unwrap();

    let out = freehand()
        .args(["xbus", "decode"])
        .arg(&file)
        .output()
        .unwrap();
    assert!(out.status.success());
    let lines: Vec<serde_json::Value> = json_lines(&out.stdout);
    assert_eq!(lines.len(), 3);
    assert_eq!(lines[0]["name"], "GoToConfig");
    assert_eq!(lines[1]["name"], "Error");
    assert_eq!(lines[1]["error"], "0x04 (invalid message)");
    assert_eq!(lines[2]["mid"], 0x36);
    assert_eq!(lines[2]["packet_counter"], 7);
    assert_eq!(lines[2]["sample_time_fine"], 1000);
    assert_eq!(
        lines[2]["quaternion"],
        serde_json::json!([1.0, 0.0, 0.0, 0.0])
    );
    assert_eq!(lines[2]["status_word"], 3);
    let summary = String::from_utf8(out.stderr).unwrap();
    assert!(
        summary.contains("3 frames, 1 checksum failures"),
        "{summary}"
    );
    assert!(summary.contains("unknown items"), "{summary}");

    let missing = freehand()
        .args(["xbus", "decode", "/nonexistent/raw.bin"])
        .output()
        .unwrap();
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("/nonexistent/raw.bin"));
}

#[test]
fn bad_configuration_is_refused_naming_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("cart.toml");
    std::fs::write(&file, "[sensor]\nrate_hz = 2000\n").unwrap();
    let out = freehand()
        .arg("--config")
        .arg(&file)
        .args(["sensor", "probe"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(
        err.contains("cart.toml: key `sensor.rate_hz`: 2000 Hz is outside"),
        "{err}"
    );
}

/// Attaches to the ring at `path` once its producer has created it (10 s at most).
fn wait_for_ring(path: &Path) -> freehand::digitiser::RingReader {
    let start = std::time::Instant::now();
    loop {
        match freehand::digitiser::RingReader::open(path) {
            Ok(r) => return r,
            Err(_) if start.elapsed() < std::time::Duration::from_secs(10) => {
                std::thread::sleep(std::time::Duration::from_millis(2))
            }
            Err(e) => panic!("{e}"),
        }
    }
}

#[test]
fn emulate_then_probe_stream_record_and_replay() {
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("mt9b");
    let _emulator = emulate(&link);

    let probe = run_ok(freehand().args(["sensor", "probe", "--port"]).arg(&link));
    let report: serde_json::Value = serde_json::from_slice(&probe.stdout).unwrap();
    assert_eq!(report["device"]["product_code"], "MT9-B");
    assert_eq!(report["configuration"]["period"], 1152);
    assert_eq!(
        report["baud"], 115_200,
        "the rate found, not the closed link's 0"
    );

    let stream = freehand()
        .args(["sensor", "stream", "--seconds", "1.5", "--port"])
        .arg(&link)
        .output()
        .unwrap();
    assert!(stream.status.success());
    let samples: Vec<serde_json::Value> = json_lines(&stream.stdout);
    assert!(samples.len() > 80, "{} samples", samples.len());
    let q = samples[0]["q_gs"].as_array().unwrap();
    let norm: f64 = q.iter().map(|v| v.as_f64().unwrap().powi(2)).sum();
    assert!((norm - 1.0).abs() < 1e-9);
    assert!(samples[0]["acquired"].as_u64().unwrap() <= samples[0]["arrival"].as_u64().unwrap());

    let capture = dir.path().join("mt9b.cap");
    run_ok(
        freehand()
            .args(["sensor", "record", "--seconds", "1.5", "--port"])
            .arg(&link)
            .arg("--out")
            .arg(&capture),
    );
    let again = freehand()
        .args(["sensor", "record", "--seconds", "0.1", "--port"])
        .arg(&link)
        .arg("--out")
        .arg(&capture)
        .output()
        .unwrap();
    assert!(
        !again.status.success(),
        "an existing capture is never overwritten"
    );

    let replays: Vec<String> = (0..2)
        .map(|_| {
            let out = freehand()
                .args(["sensor", "replay"])
                .arg(&capture)
                .output()
                .unwrap();
            assert!(out.status.success());
            String::from_utf8(out.stdout).unwrap()
        })
        .collect();
    assert!(replays[0].lines().count() > 80);
    assert_eq!(
        replays[0], replays[1],
        "the same capture gives the same samples"
    );
}

#[test]
fn digitiser_emulate_record_and_replay() {
    use freehand::capture::rf::{RfReader, RfRecord};
    use freehand::digitiser::{ReadEvent, RfFrame};
    use std::time::{Duration, Instant};

    let dir = tempfile::tempdir().unwrap();
    let ring = dir.path().join("rf-ring");
    let mut emulator = freehand()
        .args([
            "digitiser",
            "emulate",
            "--fps",
            "200",
            "--frames",
            "600",
            "--vectors",
            "16",
            "--samples",
            "500",
            "--ring",
        ])
        .arg(&ring)
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let capture = dir.path().join("rf.cap");
    run_ok(
        freehand()
            .args(["digitiser", "record", "--frames", "100", "--ring"])
            .arg(&ring)
            .arg("--out")
            .arg(&capture),
    );
    let _ = emulator.kill();
    let _ = emulator.wait();

    let mut reader = RfReader::open(&capture).unwrap();
    let g = *reader.geometry();
    assert_eq!((g.vectors, g.samples), (16, 500));
    let mut frame = RfFrame::new(g);
    let mut recorded = Vec::new();
    while let Some(r) = reader.next(&mut frame) {
        if r.unwrap() == RfRecord::Frame {
            recorded.push(frame.clone());
        }
    }
    assert_eq!(recorded.len(), 100);
    assert!(
        recorded
            .windows(2)
            .all(|w| w[1].frame_number == w[0].frame_number + 1),
        "a reader keeping up at 200 fps loses nothing"
    );

    // Replay into a second ring and read it back: the same frames.
    let ring2 = dir.path().join("rf-ring-2");
    let mut replay = freehand()
        .args(["digitiser", "replay", "--fps", "100", "--ring"])
        .arg(&ring2)
        .arg(&capture)
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    let mut rr = wait_for_ring(&ring2);
    let mut got = RfFrame::new(g);
    let mut matched = 0;
    while start.elapsed() < Duration::from_secs(10) && matched < 50 {
        if let ReadEvent::Frame { .. } = rr.read(&mut got, Duration::from_millis(200)).unwrap() {
            let original = recorded
                .iter()
                .find(|f| f.frame_number == got.frame_number)
                .expect("a recorded frame");
            assert_eq!(got.samples(), original.samples());
            assert_eq!(got.digitiser_ticks, original.digitiser_ticks);
            matched += 1;
        }
    }
    assert_eq!(matched, 50);
    assert!(replay.wait().unwrap().success());
}

#[test]
fn sim_run_then_both_emulators_play_the_session() {
    use freehand::digitiser::{ReadEvent, RfFrame};
    use std::time::{Duration, Instant};

    let dir = tempfile::tempdir().unwrap();
    let scenario = dir.path().join("tiny.toml");
    std::fs::write(
        &scenario,
        "name = \"tiny\"\nseed = 3\n[probe]\nvectors = 12\nsamples = 800\n[phantom]\ndensity_per_mm3 = 60\n\
         [trajectory]\nkind = \"periodic\"\nduration_s = 1.0\nfrequency_hz = 1.0\naxial_mm = 1.0\ntilt_deg = 5.0\n",
    )
    .unwrap();
    let session = dir.path().join("session");
    let run = run_ok(
        freehand()
            .args(["sim", "run"])
            .arg(&scenario)
            .arg("--out")
            .arg(&session),
    );
    assert!(String::from_utf8_lossy(&run.stderr).contains("31 frames"));
    for f in [
        "session.json",
        "rf.cap",
        "sensor.cap",
        "tracker.cap",
        "truth/frames.csv",
    ] {
        assert!(session.join(f).exists(), "{f}");
    }
    let replay = freehand()
        .args(["sensor", "replay", "--quiet"])
        .arg(session.join("sensor.cap"))
        .output()
        .unwrap();
    assert!(replay.status.success());
    assert!(String::from_utf8_lossy(&replay.stderr).contains("0 damaged records"));

    // The digitiser emulator plays the session's frames into a ring. A reader attached to a
    // ring already there follows the emulator's ring when it replaces it, from its first
    // frame: every one of the 31 frames is read, however long the attach takes.
    let ring = dir.path().join("ring");
    let placeholder = freehand::digitiser::RingWriter::create(
        &ring,
        freehand::digitiser::Geometry::new(2, 2, 14, 66.67e6, 0.3),
        2,
    )
    .unwrap();
    let mut reader = freehand::digitiser::RingReader::open(&ring).unwrap();
    drop(placeholder);
    let mut digitiser = freehand()
        .args(["digitiser", "emulate", "--fps", "100", "--ring"])
        .arg(&ring)
        .arg("--source")
        .arg(&session)
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    let mut frame = RfFrame::new(*reader.geometry());
    let (mut got, mut lost) = (0, 0);
    while got + lost < 31 && start.elapsed() < Duration::from_secs(20) {
        match reader.read(&mut frame, Duration::from_millis(200)).unwrap() {
            ReadEvent::Frame { lost: l } => {
                got += 1;
                lost += l.map_or(0, |l| l.count);
            }
            ReadEvent::Reattached { .. } => frame = RfFrame::new(*reader.geometry()),
            ReadEvent::TimedOut => {}
        }
    }
    assert_eq!(
        (reader.geometry().vectors, reader.geometry().samples),
        (12, 800)
    );
    assert_eq!((got, lost), (31, 0));
    assert!(digitiser.wait().unwrap().success());

    // The MT9-B emulator follows the session's trajectory: probe it.
    let link = dir.path().join("mt9b");
    let _emulator = emulate_with(&link, &["--source".as_ref(), session.as_os_str()]);
    let stream = freehand()
        .args(["sensor", "stream", "--seconds", "1", "--port"])
        .arg(&link)
        .output()
        .unwrap();
    // Samples of one connection, counter after counter, unit quaternions that move as the
    // session's probe does (5° of tilt at 1 Hz), not just lines.
    let samples = json_lines(&stream.stdout);
    assert!(samples.len() > 40, "{} samples", samples.len());
    let q = |v: &serde_json::Value| -> nalgebra::UnitQuaternion<f64> {
        let c: Vec<f64> = v["q_gs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        let raw = nalgebra::Quaternion::new(c[0], c[1], c[2], c[3]);
        assert!((raw.norm() - 1.0).abs() < 1e-6, "{v}");
        nalgebra::UnitQuaternion::from_quaternion(raw)
    };
    assert!(samples
        .windows(2)
        .all(|w| w[1]["counter"].as_u64().unwrap() == w[0]["counter"].as_u64().unwrap() + 1));
    let first = q(&samples[0]);
    let turned = samples
        .iter()
        .map(|s| q(s).angle_to(&first).to_degrees())
        .fold(0.0, f64::max);
    assert!(
        turned > 1.0,
        "the emulated sensor did not follow the trajectory: {turned:.2}°"
    );
}

#[test]
fn smoke_sensorless_calibrate_and_evaluate_a_simulated_sweep() {
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, trajectory: &str| {
        let path = dir.path().join(format!("{name}.toml"));
        std::fs::write(
            &path,
            format!("name = \"{name}\"\nseed = 5\n[probe]\nvectors = 40\nsamples = 2600\n[phantom]\ndensity_per_mm3 = 120\n[sensor]\nenabled = false\n[tracker]\nenabled = false\n[trajectory]\n{trajectory}"),
        )
        .unwrap();
        let out = dir.path().join(name);
        let run = freehand()
            .args(["sim", "run"])
            .arg(&path)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            run.status.success(),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
        out
    };
    let steps = write(
        "steps",
        "kind = \"sweep\"\nlegs_mm = [1.5]\nspeed_mm_s = 1.5\n",
    );
    let sweep = write(
        "sweep",
        "kind = \"sweep\"\nlegs_mm = [3.0, -1.5]\nspeed_mm_s = 4.5\n",
    );
    let curves = dir.path().join("curves.json");
    common::calibrate_curves(&steps, &curves);
    // A session that does not turn cannot give the tilt shift: the command says which and why.
    let refused = freehand()
        .args(["sensorless", "calibrate"])
        .arg(&steps)
        .arg("--tilt-steps")
        .arg(&steps)
        .arg("--out")
        .arg(dir.path().join("shifted.json"))
        .output()
        .unwrap();
    let message = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success()
            && message.contains(&steps.display().to_string())
            && message.contains("turning as it moves"),
        "{message}"
    );
    let plot = dir.path().join("plot.svg");
    let eval = run_ok(
        freehand()
            .args(["evaluate", "sensorless", "--json"])
            .arg(&sweep)
            .arg("--curves")
            .arg(&curves)
            .arg("--plot")
            .arg(&plot),
    );
    let report: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
    let parts = report["parts"].as_array().unwrap();
    assert_eq!(parts.len(), 2, "forward and reverse parts: {report}");
    assert_eq!(parts[1]["part"], "reverse");
    // A smoke test of the command (its JSON, its parts, its plot): the ±25 % only says the
    // tracking ran; the length goals are not asserted on one small session.
    for p in parts {
        let err = p["length_error_percent"].as_f64().unwrap();
        assert!(err.abs() < 25.0, "{p}");
    }
    // The bias-reduction flags reach the tracker: with them the figures change.
    let with_flags = run_ok(
        freehand()
            .args(["evaluate", "sensorless", "--json"])
            .args(["--speckle-selection", "--noise-compensation"])
            .arg(&sweep)
            .arg("--curves")
            .arg(&curves),
    );
    let flagged: serde_json::Value = serde_json::from_slice(&with_flags.stdout).unwrap();
    let figures = |r: &serde_json::Value| -> Vec<(f64, f64)> {
        r["parts"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| {
                (
                    p["length_error_percent"].as_f64().unwrap(),
                    p["tilt_error_deg"].as_f64().unwrap(),
                )
            })
            .collect()
    };
    eprintln!(
        "plain {:?}, with the flags {:?}",
        figures(&report),
        figures(&flagged)
    );
    assert_ne!(
        figures(&report),
        figures(&flagged),
        "the flags changed nothing"
    );
    assert!(std::fs::read_to_string(&plot).unwrap().starts_with("<svg"));
}

#[test]
fn sim_beam_prints_the_probes_beam_from_its_physical_parameters() {
    let out = run_ok(freehand().args(["sim", "beam", "--json"]));
    let rows: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(rows.len(), 8);
    let get = |depth: f64, key: &str| {
        rows.iter()
            .find(|r| r["depth_mm"].as_f64() == Some(depth))
            .and_then(|r| r[key].as_f64())
            .unwrap()
    };
    // The weak lens's waist is nearer than its 20 mm focus; speckle decorrelates fastest near
    // the probe (docs/simulator.md).
    assert!(get(15.0, "elevational_fwhm_mm") < get(20.0, "elevational_fwhm_mm"));
    assert!(get(5.0, "half_correlation_mm") < 0.6 * get(20.0, "half_correlation_mm"));
    // A scenario's [probe] changes it: a taller element focuses more tightly at depth.
    let dir = tempfile::tempdir().unwrap();
    let scenario = dir.path().join("tall.toml");
    std::fs::write(
        &scenario,
        "name = \"tall\"\nseed = 1\n[probe]\nelement_height_mm = 6.0\n[phantom]\n[trajectory]\nkind = \"sweep\"\nlegs_mm = [1]\nspeed_mm_s = 5\n",
    )
    .unwrap();
    let out = run_ok(freehand().args(["sim", "beam", "--json"]).arg(&scenario));
    let tall: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout).unwrap();
    let tall_20 = tall[3]["elevational_fwhm_mm"].as_f64().unwrap();
    assert!(tall_20 < get(20.0, "elevational_fwhm_mm"), "{tall_20}");
}

/// A daemon configuration with no sensor and `ring`, its services under a prefix of its own.
fn daemon_config(dir: &Path, ring: &Path, tag: &str) -> std::path::PathBuf {
    let config = dir.join("cart.toml");
    std::fs::write(
        &config,
        format!(
            "[sensor]\nport = \"{}\"\n[digitiser]\nring = \"{}\"\n[publish]\nprefix = \"freehand-test-{tag}-{}\"\n",
            dir.join("no-port").display(),
            ring.display(),
            std::process::id()
        ),
    )
    .unwrap();
    config
}

/// Waits for `child` to exit, failing the test after 10 s with `what`.
fn exit_within_10_s(child: &mut std::process::Child, what: &str) -> std::process::ExitStatus {
    let start = std::time::Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        assert!(
            start.elapsed() < std::time::Duration::from_secs(10),
            "{what}"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}

#[test]
fn the_daemon_stops_cleanly_on_sigterm() {
    // No sensor and no ring: the daemon retries both and must still stop on the signal.
    let dir = tempfile::tempdir().unwrap();
    let config = daemon_config(dir.path(), &dir.path().join("no-ring"), "sigterm");
    let mut child = freehand()
        .arg("run")
        .arg("--config")
        .arg(&config)
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(800));
    let killed = std::process::Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let status = exit_within_10_s(&mut child, "still running 10 s after SIGTERM");
    assert!(status.success(), "{status:?}");
}

#[test]
fn a_stage_that_fails_ends_the_daemon_with_its_error() {
    // A ring whose sampling rate (10 MHz) leaves no room for the envelope's 5–10 MHz band: the RF
    // stage cannot run. The daemon must not keep running with frozen counters (systemd restarts
    // a daemon that exits with an error).
    let dir = tempfile::tempdir().unwrap();
    let ring = dir.path().join("ring");
    let _writer = freehand::digitiser::RingWriter::create(
        &ring,
        freehand::digitiser::Geometry::new(8, 200, 14, 10e6, 0.3),
        4,
    )
    .unwrap();
    let config = daemon_config(dir.path(), &ring, "failing");
    let mut child = freehand()
        .arg("run")
        .arg("--config")
        .arg(&config)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let status = exit_within_10_s(
        &mut child,
        "the daemon kept running 10 s with a failed RF stage",
    );
    let mut stderr = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut stderr).unwrap();
    assert!(!status.success(), "exit {status:?}");
    assert!(
        stderr.contains(&ring.display().to_string()) && stderr.contains("envelope"),
        "{stderr}"
    );
}
