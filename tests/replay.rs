//! Record and replay: `freehand run --record DIR` on the emulated hardware — with the MT9-B
//! unplugged twice and the digitiser's producer killed and restarted inside the recording — and
//! `freehand replay DIR`, whose published poses must equal the live ones bit for bit (every
//! field but the publication time), revisions and flags included.

mod common;
use common::{freehand, json_lines, run_ok, toml_with, truth_calibration};
use freehand::capture::rf::{RfReader, RfRecord};
use freehand::daemon::record::RecordingMetadata;
use freehand::session_dir::SessionDir;
use serde_json::Value;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

fn spawn(cmd: &mut Command) -> Child {
    cmd.stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn output(child: Child, what: &str) -> (Vec<Value>, String) {
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{what} failed: {stderr}");
    (json_lines(&out.stdout), stderr)
}

/// The pose samples as comparable text, sorted (the finish thread's final revisions and the
/// first poses interleave as the threads run): every field but `published_ns`.
fn published(samples: &[Value]) -> Vec<String> {
    let mut v: Vec<String> = samples
        .iter()
        .map(|s| {
            let mut s = s.clone();
            s.as_object_mut().unwrap().remove("published_ns");
            s.to_string()
        })
        .collect();
    v.sort();
    v
}

fn subscribe(prefix: &str, seconds: f64) -> Child {
    spawn(freehand().args([
        "subscribe",
        "pose",
        "--prefix",
        prefix,
        "--seconds",
        &seconds.to_string(),
    ]))
}

fn signal(child: &Child, name: &str) {
    let ok = Command::new("kill")
        .args([&format!("-{name}"), &child.id().to_string()])
        .status()
        .unwrap();
    assert!(ok.success());
}

/// What both tests run on: a sweep out and back (4.7 s at 30 frames/s) for the emulators to
/// play, curves, the true calibration, and the daemon's configuration (plus `extra` TOML).
struct Rig {
    sweep: std::path::PathBuf,
    prefix: String,
    link: std::path::PathBuf,
    ring: std::path::PathBuf,
    config: std::path::PathBuf,
}

fn rig(work: &Path, extra: &str) -> Rig {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let scenario = work.join("sweep.toml");
    let base = root.join("config/scenarios/speckle-rotation.toml");
    std::fs::write(
        &scenario,
        toml_with(&base, "trajectory.legs_mm", vec![8.0, -6.0]),
    )
    .unwrap();
    std::fs::write(
        &scenario,
        toml_with(&scenario, "trajectory.speed_mm_s", 3.0),
    )
    .unwrap();
    let sweep = work.join("sweep");
    run_ok(
        freehand()
            .args(["sim", "run"])
            .arg(&scenario)
            .arg("--out")
            .arg(&sweep),
    );
    let steps = work.join("steps");
    run_ok(
        freehand()
            .args(["sim", "run"])
            .arg(root.join("config/scenarios/decorrelation-steps.toml"))
            .arg("--out")
            .arg(&steps),
    );
    let curves = work.join("curves.json");
    common::calibrate_curves(&steps, &curves);
    let calibration = work.join("calibration.toml");
    truth_calibration(&SessionDir::new(&sweep), &calibration, false);
    let prefix = format!("freehand-replay-{}-{}", std::process::id(), extra.len());
    let (link, ring) = (work.join("mt9b"), work.join("ring"));
    let config = work.join("freehand.toml");
    std::fs::write(
        &config,
        format!(
            "[sensor]\nport = {link:?}\ncalibration = {calibration:?}\n[digitiser]\nring = {ring:?}\n[tracking]\ncurves = {curves:?}\n[publish]\nprefix = {prefix:?}\n{extra}"
        ),
    )
    .unwrap();

    Rig {
        sweep,
        prefix,
        link,
        ring,
        config,
    }
}

#[test]
fn a_replayed_recording_publishes_the_live_poses_bit_for_bit_through_an_unplug_and_a_ring_restart()
{
    let dir = tempfile::tempdir().unwrap();
    let work = dir.path();
    let Rig {
        sweep,
        prefix,
        link,
        ring,
        config,
    } = rig(work, "");
    let recording = work.join("rec");
    let daemon = spawn(
        freehand()
            .arg("--config")
            .arg(&config)
            .arg("run")
            .arg("--record")
            .arg(&recording),
    );
    let live = subscribe(&prefix, 16.0);
    let sensor = common::emulate_with(
        &link,
        &[
            "--source".as_ref(),
            sweep.as_os_str(),
            "--unplug-every".as_ref(),
            "3".as_ref(),
            "--unplug-for".as_ref(),
            "0.7".as_ref(),
        ],
    );
    std::thread::sleep(Duration::from_secs(2));
    let digitiser = |frames: &str| {
        freehand()
            .args(["digitiser", "emulate", "--ring"])
            .arg(&ring)
            .arg("--source")
            .arg(&sweep)
            .args(["--frames", frames])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap()
    };
    let mut first = digitiser("1000");
    std::thread::sleep(Duration::from_millis(2500));
    signal(&first, "KILL");
    first.wait().unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let second = digitiser("120").wait().unwrap();
    assert!(second.success());
    std::thread::sleep(Duration::from_secs(1));
    run_ok(freehand().args(["control", "end-sweep", "--prefix", &prefix]));
    std::thread::sleep(Duration::from_millis(1500));
    signal(&daemon, "TERM");
    let (_, log) = output(daemon, "the daemon");
    drop(sensor);
    let (live, _) = output(live, "the live subscriber");

    // The faults are inside the recording.
    assert!(log.contains("RF producer restarted"), "{log}");
    assert!(log.matches("sensor connection lost").count() >= 2, "{log}");
    let meta = RecordingMetadata::read(&recording).unwrap();
    assert!(meta.complete && meta.exact(), "{meta:?}");
    let mut rf = RfReader::open(&recording.join("rf.cap")).unwrap();
    let mut frame = freehand_digitiser::RfFrame::new(*rf.geometry());
    let (mut frames, mut restarts) = (0, 0);
    while let Some(r) = rf.next(&mut frame) {
        match r.unwrap() {
            RfRecord::Frame => frames += 1,
            RfRecord::Reattached(_) => restarts += 1,
            _ => {}
        }
    }
    assert_eq!(frames, meta.rf_frames);
    assert_eq!(restarts, 1);
    let flag = |samples: &[Value], bit: u64| {
        samples
            .iter()
            .filter(|s| s["flags"].as_u64().unwrap() & bit != 0)
            .count()
    };
    let revisions = live
        .iter()
        .filter(|s| s["revision"].as_u64().unwrap() > 0)
        .count();
    eprintln!(
        "live: {} pose samples ({revisions} revisions, {} extrapolated, {} orientation missing) of {frames} frames recorded",
        live.len(),
        flag(&live, freehand::publish::flags::ORIENTATION_EXTRAPOLATED as u64),
        flag(&live, freehand::publish::flags::ORIENTATION_MISSING as u64),
    );
    assert!(live.len() as u64 > frames, "every frame and its revisions");
    assert!(revisions > 0);

    // The replay publishes as its own configuration says (another prefix, the OpenIGTLink
    // server on), with the recording's for the poses.
    let replay_prefix = format!("{prefix}-replay");
    let replay_config = work.join("replay.toml");
    std::fs::write(
        &replay_config,
        format!(
            "[publish]\nprefix = {replay_prefix:?}\n[igtl]\nenabled = true\naddress = \"127.0.0.1:{}\"\n",
            20000 + (std::process::id() + 7) % 20000
        ),
    )
    .unwrap();
    let replayed = subscribe(&replay_prefix, 8.0);
    let out = run_ok(
        freehand()
            .arg("--config")
            .arg(&replay_config)
            .arg("replay")
            .arg(&recording)
            .args(["--start-in", "1"]),
    );
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(said.contains("OpenIGTLink server listening"), "{said}");
    eprintln!(
        "{}",
        said.lines().rev().take(2).collect::<Vec<_>>().join("\n")
    );
    assert!(said.contains("exact: "), "{said}");
    let (replayed, _) = output(replayed, "the replay's subscriber");
    let (live, replayed) = (published(&live), published(&replayed));
    assert_eq!(live.len(), replayed.len(), "pose samples live and replayed");
    for (l, r) in live.iter().zip(&replayed) {
        assert_eq!(l, r);
    }

    // A recording cut short (a crash: its journal ends inside a record, recording.json was never
    // completed) replays up to its last whole record and says it is not exact.
    let cut = work.join("cut");
    std::fs::create_dir(&cut).unwrap();
    for entry in std::fs::read_dir(&recording).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, cut.join(path.file_name().unwrap())).unwrap();
    }
    let journal = std::fs::read(cut.join("journal.cap")).unwrap();
    std::fs::write(cut.join("journal.cap"), &journal[..journal.len() * 2 / 3]).unwrap();
    let mut meta = meta.clone();
    meta.complete = false;
    std::fs::write(
        cut.join("recording.json"),
        serde_json::to_string(&meta).unwrap(),
    )
    .unwrap();
    let out = run_ok(
        freehand()
            .arg("--config")
            .arg(&replay_config)
            .arg("replay")
            .arg(&cut),
    );
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(
        said.contains("not exact: the recording did not end cleanly")
            && said.contains("not exact: the journal ends inside a record at offset"),
        "{said}"
    );
    let frames_replayed: u64 = said
        .lines()
        .find_map(|l| {
            l.split(" frames, ")
                .next()?
                .rsplit(' ')
                .next()?
                .parse()
                .ok()
        })
        .unwrap_or_else(|| panic!("{said}"));
    assert!(
        frames_replayed > 0 && frames_replayed < frames,
        "{frames_replayed} of {frames}"
    );
}

#[test]
fn a_recording_started_and_stopped_on_request_replays_as_the_live_daemon_published_it() {
    let dir = tempfile::tempdir().unwrap();
    let work = dir.path();
    let recordings = work.join("recordings");
    let r = rig(work, &format!("[record]\ndir = {recordings:?}\n"));
    let (sweep, prefix, link, ring, config) = (r.sweep, r.prefix, r.link, r.ring, r.config);
    let daemon = spawn(freehand().arg("--config").arg(&config).arg("run"));
    let live = subscribe(&prefix, 14.0);
    let _sensor = common::emulate_with(&link, &["--source".as_ref(), sweep.as_os_str()]);
    std::thread::sleep(Duration::from_secs(2));
    let mut digitiser = freehand()
        .args(["digitiser", "emulate", "--ring"])
        .arg(&ring)
        .arg("--source")
        .arg(&sweep)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Mid-sweep: record 2 s of it.
    std::thread::sleep(Duration::from_millis(1500));
    run_ok(freehand().args(["control", "start-recording", "--prefix", &prefix]));
    std::thread::sleep(Duration::from_secs(2));
    run_ok(freehand().args(["control", "stop-recording", "--prefix", &prefix]));
    assert!(digitiser.wait().unwrap().success());
    std::thread::sleep(Duration::from_secs(1));
    signal(&daemon, "TERM");
    let (_, log) = output(daemon, "the daemon");
    let (live, _) = output(live, "the live subscriber");
    let made: Vec<_> = std::fs::read_dir(&recordings)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(made.len(), 1, "{made:?}\n{log}");
    let recording = &made[0];
    let meta = RecordingMetadata::read(recording).unwrap();
    assert!(meta.complete && meta.exact(), "{meta:?}");
    assert!(meta.rf_frames > 30 && meta.rf_frames < 100, "{meta:?}");

    let replay_prefix = format!("{prefix}-replay");
    let replayed = subscribe(&replay_prefix, 6.0);
    let out = run_ok(freehand().arg("replay").arg(recording).args([
        "--prefix",
        &replay_prefix,
        "--start-in",
        "1",
    ]));
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(said.contains("exact: "), "{said}");
    let (replayed, _) = output(replayed, "the replay's subscriber");
    // The replay is what the live daemon published for the recorded frames: the recording
    // began with tracking restarted and ended with every frame final.
    let span = |samples: &[Value]| {
        let t = samples.iter().map(|s| s["acquired_ns"].as_u64().unwrap());
        (t.clone().min().unwrap(), t.max().unwrap())
    };
    let (first, last) = span(&replayed);
    let live_recorded: Vec<Value> = live
        .iter()
        .filter(|s| (first..=last).contains(&s["acquired_ns"].as_u64().unwrap()))
        .cloned()
        .collect();
    let frames = replayed
        .iter()
        .filter(|s| s["revision"].as_u64() == Some(0))
        .count();
    eprintln!(
        "recorded on request: {} frames in rf.cap, {frames} tracked; {} pose samples replayed, {} live in their span",
        meta.rf_frames,
        replayed.len(),
        live_recorded.len()
    );
    assert!(frames as u64 > meta.rf_frames / 2);
    assert_eq!(published(&live_recorded), published(&replayed));
    // Sweep numbers go on across the recording's restarts.
    let sweeps = |samples: &[Value]| {
        samples
            .iter()
            .map(|s| s["sweep"].as_u64().unwrap())
            .max()
            .unwrap()
    };
    assert!(sweeps(&live) >= sweeps(&replayed));
}
