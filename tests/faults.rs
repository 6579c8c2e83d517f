//! The fault matrix (docs/reliability.md): the daemon on an emulated digitiser, one fault
//! injected per run, and what it did — the state it published, the frames lost against the
//! frames committed, the time to recover, its exit. Every figure of the table comes from here
//! (`cargo test --test faults -- --nocapture` prints them).

mod common;

use common::{freehand, json_lines};
use freehand_clock::HostTime;
use freehand_digitiser::ring::SharedMap;
use freehand_digitiser::{Geometry, RingWriter};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

/// The daemon with no sensor (it waits for one) and the ring at `work/ring`, its log in a file.
struct Daemon {
    child: Child,
    prefix: String,
    log: PathBuf,
}

impl Daemon {
    fn start(work: &Path, name: &str) -> Daemon {
        Daemon::start_with(work, name, &work.join("no-sensor"), "")
    }

    /// With the MT9-B at `sensor` and `extra` appended to the configuration.
    fn start_with(work: &Path, name: &str, sensor: &Path, extra: &str) -> Daemon {
        let prefix = format!("freehand-faults-{name}-{}", std::process::id());
        let config = work.join("freehand.toml");
        std::fs::write(
            &config,
            format!(
                "[sensor]\nport = {sensor:?}\n[digitiser]\nring = {:?}\n[publish]\nprefix = {prefix:?}\n{extra}",
                work.join("ring"),
            ),
        )
        .unwrap();
        let log = work.join("daemon.log");
        let child = freehand()
            .arg("--config")
            .arg(&config)
            .arg("run")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap();
        Daemon { child, prefix, log }
    }

    /// `freehand subscribe <stream>` for `seconds`, its NDJSON collected by [`finish`].
    fn subscribe(&self, stream: &str, seconds: f64) -> Child {
        freehand()
            .args(["subscribe", stream, "--prefix", &self.prefix, "--seconds"])
            .arg(seconds.to_string())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap()
    }

    /// SIGTERM; the exit status and the log.
    fn stop(mut self) -> (std::process::ExitStatus, String) {
        signal(&self.child, "TERM");
        let status = self.child.wait().unwrap();
        (status, std::fs::read_to_string(&self.log).unwrap())
    }

    /// Waits up to `limit` for the daemon to end on its own.
    fn wait_for_exit(mut self, limit: Duration) -> (Option<std::process::ExitStatus>, String) {
        let start = Instant::now();
        let status = loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                break Some(s);
            }
            if start.elapsed() > limit {
                signal(&self.child, "KILL");
                let _ = self.child.wait();
                break None;
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        (status, std::fs::read_to_string(&self.log).unwrap())
    }
}

fn signal(child: &Child, name: &str) {
    let ok = Command::new("kill")
        .arg(format!("-{name}"))
        .arg(child.id().to_string())
        .status()
        .unwrap();
    assert!(ok.success());
}

fn finish(child: Child) -> Vec<Value> {
    let out = child.wait_with_output().unwrap();
    json_lines(&out.stdout)
}

/// `freehand digitiser emulate`: the test pattern of `vectors × samples` at 30 frames/s.
fn emulate(ring: &Path, vectors: u32, samples: u32, frames: Option<u64>) -> Child {
    let mut cmd = freehand();
    cmd.args(["digitiser", "emulate", "--ring"])
        .arg(ring)
        .args(["--vectors", &vectors.to_string()])
        .args(["--samples", &samples.to_string()]);
    if let Some(n) = frames {
        cmd.args(["--frames", &n.to_string()]);
    }
    cmd.stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

/// The ring file at `path` once a producer has made it (another inode than `not`, if given),
/// opened as the producer's memory: what it committed stays readable after it is gone.
fn ring_of(path: &Path, not: Option<u64>) -> (std::fs::File, SharedMap) {
    use std::os::unix::fs::MetadataExt;
    let start = Instant::now();
    loop {
        if let Ok(f) = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(path)
        {
            let ino = f.metadata().unwrap().ino();
            if Some(ino) != not && f.metadata().unwrap().len() > 4096 {
                let map = SharedMap::map(&f).unwrap();
                if map.header().state.load(Ordering::Acquire) != 0 {
                    return (f, map);
                }
            }
        }
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "no ring at {path:?}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn inode(f: &std::fs::File) -> u64 {
    use std::os::unix::fs::MetadataExt;
    f.metadata().unwrap().ino()
}

/// Decorrelation curves from the shipped decorrelation-steps scenario, made in `work`; the
/// `[tracking]` table that uses them.
fn tracking_with_curves(work: &Path) -> String {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let steps = work.join("steps");
    let curves = work.join("curves.json");
    common::run_ok(
        freehand()
            .args(["sim", "run"])
            .arg(root.join("config/scenarios/decorrelation-steps.toml"))
            .arg("--out")
            .arg(&steps),
    );
    common::calibrate_curves(&steps, &curves);
    format!("[tracking]\ncurves = {curves:?}\n")
}

fn u(v: &Value, key: &str) -> u64 {
    v[key].as_u64().unwrap_or_else(|| panic!("no {key} in {v}"))
}

/// First poses (revision 0) published at or after `since`, in order.
fn first_poses_since(poses: &[Value], since: HostTime) -> Vec<&Value> {
    poses
        .iter()
        .filter(|p| u(p, "revision") == 0 && u(p, "published_ns") >= since.as_nanos())
        .collect()
}

#[test]
fn rf_producer_killed_mid_commit_and_restarted() {
    let dir = tempfile::tempdir().unwrap();
    let ring = dir.path().join("ring");
    let daemon = Daemon::start(dir.path(), "kill");
    let status = daemon.subscribe("status", 13.0);
    let poses = daemon.subscribe("pose", 13.0);
    std::thread::sleep(Duration::from_secs(1));
    let mut first = emulate(&ring, 32, 1024, None);
    let (old_file, old) = ring_of(&ring, None);
    std::thread::sleep(Duration::from_secs(3));
    signal(&first, "KILL");
    first.wait().unwrap();
    let killed_at = HostTime::now();
    // What a kill in the middle of a commit leaves: the next slot's sequence odd, the write
    // sequence not advanced.
    let h = old.header();
    let committed_first = h.write_seq.load(Ordering::SeqCst);
    let slots = h.slot_count.load(Ordering::SeqCst) as u64;
    let stride = h.slot_stride.load(Ordering::SeqCst);
    let (slot, _) = old
        .slot(4096 + (committed_first % slots) * stride, 0)
        .unwrap();
    slot.seq.store(2 * committed_first + 1, Ordering::SeqCst);
    std::thread::sleep(Duration::from_millis(2500));
    let restarted_at = HostTime::now();
    let second = emulate(&ring, 32, 1024, Some(90));
    let (_new_file, _new) = ring_of(&ring, Some(inode(&old_file)));
    assert!(second.wait_with_output().unwrap().status.success());
    std::thread::sleep(Duration::from_millis(1500));
    let (exit, log) = daemon.stop();
    let statuses = finish(status);
    let poses = finish(poses);
    assert!(exit.success(), "{log}");

    let gone = statuses.iter().find(|s| {
        u(s, "published_ns") > killed_at.as_nanos()
            && u(s, "published_ns") < restarted_at.as_nanos()
            && u(s, "digitiser_state") == 2
    });
    let gone =
        gone.unwrap_or_else(|| panic!("no 'lost' state published after the kill:\n{statuses:?}"));
    assert!(log.contains("digitiser gone"), "{log}");
    // The second of waiting for the first ring (some fifty attempts) is said once.
    assert_eq!(
        log.matches("waiting for the digitiser's ring").count(),
        1,
        "{log}"
    );
    let last = statuses.last().unwrap();
    let committed = committed_first + 90;
    let (frames, lost) = (u(last, "rf_frames"), u(last, "rf_lost"));
    let recovered = first_poses_since(&poses, restarted_at)
        .first()
        .map(|p| (u(p, "published_ns") - restarted_at.as_nanos()) as f64 / 1e6)
        .expect("no pose after the restart");
    eprintln!(
        "FAULT producer SIGKILL mid-commit: committed {committed}, delivered {frames}, lost {lost} (reported), torn {}; 'lost' published {:.2} s after the kill; first pose {recovered:.0} ms after the restart; reattached {}",
        u(last, "rf_torn"),
        (u(gone, "published_ns") - killed_at.as_nanos()) as f64 / 1e9,
        u(last, "rf_reattached"),
    );
    assert_eq!(u(last, "rf_reattached"), 1);
    assert_eq!(
        frames + lost,
        committed,
        "every frame delivered or reported"
    );
    assert_eq!(
        lost, 0,
        "the reader drained the old ring and read the new from its start"
    );
    assert_eq!(u(last, "rf_torn"), 0);
    assert_eq!(
        u(last, "digitiser_state"),
        2,
        "the second producer closed its ring"
    );
    assert!(recovered < 1500.0, "{recovered} ms");
    // A first pose for every frame delivered, none for the half-written one.
    assert_eq!(
        poses.iter().filter(|p| u(p, "revision") == 0).count() as u64,
        frames
    );
}

#[test]
fn rf_ring_replaced_under_a_running_producer_with_another_geometry() {
    let dir = tempfile::tempdir().unwrap();
    let ring = dir.path().join("ring");
    let tracking = tracking_with_curves(dir.path());
    let daemon = Daemon::start_with(
        dir.path(),
        "replace",
        &dir.path().join("no-sensor"),
        &tracking,
    );
    let status = daemon.subscribe("status", 11.0);
    let envelopes = daemon.subscribe("envelope", 11.0);
    let poses = daemon.subscribe("pose", 11.0);
    std::thread::sleep(Duration::from_secs(1));
    let mut first = emulate(&ring, 32, 1024, None);
    let (old_file, old) = ring_of(&ring, None);
    std::thread::sleep(Duration::from_secs(2));
    // Another producer makes a ring of another geometry at the same path; the first goes on
    // committing into its (now nameless) ring for two more seconds.
    let replaced_at = HostTime::now();
    let second = emulate(&ring, 16, 2048, Some(150));
    let _ = ring_of(&ring, Some(inode(&old_file)));
    let committed_before = old.header().write_seq.load(Ordering::SeqCst);
    std::thread::sleep(Duration::from_secs(2));
    signal(&first, "TERM");
    first.wait().unwrap();
    assert!(second.wait_with_output().unwrap().status.success());
    std::thread::sleep(Duration::from_millis(1000));
    let (exit, log) = daemon.stop();
    let statuses = finish(status);
    let envelopes: Vec<Value> = finish(envelopes)
        .into_iter()
        .map(|e| e["header"].clone())
        .collect();
    assert!(exit.success(), "{log}");
    let last = statuses.last().unwrap();
    // The new ring numbers its frames from 0: the first pose whose frame number falls back is
    // the new ring's first, published when the daemon switched.
    let firsts = first_poses_since(&finish(poses), HostTime::from_nanos(0))
        .into_iter()
        .cloned()
        .collect::<Vec<_>>();
    let switched = firsts
        .windows(2)
        .find(|w| u(&w[1], "frame") < u(&w[0], "frame"))
        .map(|w| (u(&w[1], "published_ns") as f64 - replaced_at.as_nanos() as f64) / 1e6);
    eprintln!(
        "FAULT ring replaced (32×1024 → 16×2048) under a running producer: delivered {}, lost {}, reattached {}; the new ring's first frame published {:.0} ms after the ring was made (old ring had {committed_before} frames then)",
        u(last, "rf_frames"),
        u(last, "rf_lost"),
        u(last, "rf_reattached"),
        switched.unwrap_or(f64::NAN)
    );
    assert_eq!(u(last, "rf_reattached"), 1);
    assert_eq!(
        u(last, "rf_lost"),
        0,
        "the new ring is read from its first frame"
    );
    assert_eq!(
        u(last, "tracked"),
        u(last, "rf_frames") - u(last, "rf_dropped")
    );
    assert!(
        log.contains("the frames' geometry changed: the sweep ends"),
        "{log}"
    );
    assert!(u(last, "rf_frames") >= 150 + committed_before.min(60));
    let switched = switched.expect("no pose of the new ring");
    assert!(switched < 1500.0, "{switched} ms");
    // The geometry followed: no envelope of the old geometry after the first of the new.
    let at = envelopes
        .iter()
        .position(|e| u(e, "vectors") == 16)
        .unwrap();
    let seq: Vec<(u64, u64)> = envelopes
        .iter()
        .map(|e| (u(e, "vectors"), u(e, "frame")))
        .collect();
    assert!(
        envelopes[at..].iter().all(|e| u(e, "vectors") == 16),
        "{seq:?}"
    );
}

#[test]
fn rf_geometry_the_envelope_cannot_take_ends_the_daemon_with_an_error_naming_the_ring() {
    let dir = tempfile::tempdir().unwrap();
    let ring = dir.path().join("ring");
    let daemon = Daemon::start(dir.path(), "geometry");
    let good = Geometry::new(16, 512, 14, 66.67e6, 0.3);
    let mut w = RingWriter::create(&ring, good, 8).unwrap();
    for k in 0..10 {
        w.commit(k, k * 2_222_333, &vec![0i16; good.len()]);
        std::thread::sleep(Duration::from_millis(33));
    }
    // The producer restarts at 10 MHz: the configured band does not fit below Nyquist.
    drop(w);
    let bad = Geometry::new(16, 512, 14, 10e6, 0.3);
    let mut w = RingWriter::create(&ring, bad, 8).unwrap();
    w.commit(0, 0, &vec![0i16; bad.len()]);
    let (exit, log) = daemon.wait_for_exit(Duration::from_secs(10));
    let exit = exit.expect("the daemon went on with an RF stage that had failed");
    eprintln!("FAULT geometry the envelope cannot take: daemon exited with {exit}");
    assert!(
        !exit.success(),
        "exit 0 after a failed stage: systemd would not restart it"
    );
    assert!(
        log.contains(&ring.display().to_string()) && log.contains("Nyquist"),
        "{log}"
    );
}

/// The "sensor gap" lines of the daemon's log: (missed samples, gap duration in ms).
fn sensor_gaps(log: &str) -> Vec<(u64, f64)> {
    let field = |line: &str, key: &str| -> Option<f64> {
        let rest = line.split(&format!("{key}=")).nth(1)?;
        rest.split_whitespace().next()?.parse().ok()
    };
    log.lines()
        .filter(|l| l.contains("sensor gap"))
        .filter_map(|l| Some((field(l, "missed_samples")? as u64, field(l, "duration_ms")?)))
        .collect()
}

/// The daemon on an emulated MT9-B (`freehand sensor emulate` with `faults`) for `seconds`,
/// no digitiser: the statuses it published and its log.
fn sensor_run(name: &str, faults: &[&str], seconds: f64) -> (Vec<Value>, String) {
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("mt9b");
    let extra: Vec<&std::ffi::OsStr> = faults.iter().map(std::ffi::OsStr::new).collect();
    let _emulator = common::emulate_with(&link, &extra);
    let daemon = Daemon::start_with(dir.path(), name, &link, "");
    let status = daemon.subscribe("status", seconds);
    let statuses = finish(status);
    let (exit, log) = daemon.stop();
    assert!(exit.success(), "{log}");
    (statuses, log)
}

/// A sensor outage row: the daemon on an emulated MT9-B with `faults` for 11 s; every gap it
/// logged within `missed` samples and `gap_ms` long, at least two, and the sensor published lost
/// meanwhile. Returns the statuses.
fn sensor_outage(
    name: &str,
    faults: &[&str],
    what: &str,
    missed: std::ops::RangeInclusive<u64>,
    gap_ms: std::ops::Range<f64>,
) -> Vec<Value> {
    let (statuses, log) = sensor_run(name, faults, 11.0);
    let gaps = sensor_gaps(&log);
    let last = statuses.last().unwrap();
    eprintln!(
        "FAULT sensor {what}: gaps (missed samples, ms) {gaps:?}; link losses {}, samples {}",
        u(last, "sensor_link_losses"),
        u(last, "sensor_samples")
    );
    assert!(gaps.len() >= 2, "{log}");
    for &(m, ms) in &gaps {
        assert!(missed.contains(&m), "{gaps:?}");
        assert!(gap_ms.contains(&ms), "{gaps:?}: resumed in time");
    }
    assert!(
        statuses.iter().any(|s| u(s, "sensor_state") == 2),
        "the outage is published"
    );
    statuses
}

#[test]
fn sensor_unplugged_and_replugged() {
    let statuses = sensor_outage(
        "unplug",
        &["--unplug-every", "3", "--unplug-for", "1"],
        "unplug 1 s every 3 s (injected 100 samples, 1000 ms each)",
        100..=300,
        1000.0..3000.0,
    );
    assert!(u(statuses.last().unwrap(), "sensor_link_losses") >= 2);
}

#[test]
fn sensor_stalled() {
    let statuses = sensor_outage(
        "stall",
        &["--stall-every", "3", "--stall-for", "1.5"],
        "stall 1.5 s every 3 s (injected 150 samples, 1500 ms each)",
        150..=400,
        1500.0..4000.0,
    );
    assert_eq!(
        u(statuses.last().unwrap(), "sensor_state"),
        1,
        "measuring again"
    );
}

#[test]
fn sensor_line_corrupted_at_1e_3() {
    let seconds = 8.0;
    let (statuses, log) = sensor_run(
        "corrupt",
        &["--corrupt-rate", "0.001", "--seed", "7"],
        seconds,
    );
    let first = statuses
        .iter()
        .find(|s| u(s, "sensor_samples") > 0)
        .expect("samples");
    let last = statuses.last().unwrap();
    let span_s = (u(last, "published_ns") - u(first, "published_ns")) as f64 / 1e9;
    let received = u(last, "sensor_samples") - u(first, "sensor_samples");
    let expected = span_s * 100.0;
    eprintln!(
        "FAULT sensor line corrupted at 1e-3 per byte: {received} samples in {span_s:.1} s (100 Hz: {expected:.0}); checksum errors {}, dropped {}, gaps {}, link losses {}",
        u(last, "sensor_checksum_errors"),
        u(last, "sensor_dropped"),
        u(last, "sensor_gaps"),
        u(last, "sensor_link_losses"),
    );
    assert!(u(last, "sensor_checksum_errors") > 0, "{log}");
    // A flipped bit costs its message: a few percent of the samples, never the connection.
    assert!(
        received as f64 > 0.9 * expected,
        "{received} of {expected:.0}"
    );
    assert_eq!(u(last, "sensor_state"), 1);
}

#[test]
fn sensor_baud_rate_changed_at_the_device() {
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("mt9b");
    let first = common::emulate(&link);
    let daemon = Daemon::start_with(dir.path(), "baud", &link, "");
    let status = daemon.subscribe("status", 10.0);
    std::thread::sleep(Duration::from_secs(3));
    drop(first);
    let restarted_at = HostTime::now();
    let _second = common::emulate_with(&link, &["--baud".as_ref(), "460800".as_ref()]);
    let statuses = finish(status);
    let (exit, log) = daemon.stop();
    assert!(exit.success(), "{log}");
    let back = statuses
        .iter()
        .find(|s| {
            u(s, "published_ns") > restarted_at.as_nanos()
                && u(s, "sensor_state") == 1
                && u(s, "sensor_samples") > 0
        })
        .map(|s| (u(s, "published_ns") - restarted_at.as_nanos()) as f64 / 1e9);
    eprintln!("FAULT sensor baud rate changed 115200 → 460800 at the device: measuring again {back:?} s after the device restarted");
    let back = back.unwrap_or_else(|| panic!("not measuring again:\n{log}"));
    assert!(back < 5.0, "{back} s");
    assert!(log.contains("baud=460800"), "{log}");
}

/// The summary line of `freehand sensor replay --quiet`: (records, samples, damaged records).
fn replayed(capture: &Path) -> (u64, u64, u64) {
    let out = common::run_ok(
        freehand()
            .args(["sensor", "replay", "--quiet"])
            .arg(capture),
    );
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    let line = text
        .lines()
        .find(|l| l.contains(" damaged records"))
        .unwrap_or_else(|| panic!("no summary in {text}"));
    let number_before = |word: &str| -> u64 {
        let at = line.find(word).unwrap();
        line[..at]
            .split_whitespace()
            .last()
            .unwrap()
            .trim_start_matches(':')
            .parse()
            .unwrap()
    };
    (
        number_before(" records"),
        number_before(" samples"),
        number_before(" damaged records"),
    )
}

/// The frames of an RF capture, and whether it ends in an incomplete record; fails on a damaged one.
fn rf_capture_frames(capture: &Path) -> (u64, Option<u64>) {
    let mut reader = freehand::capture::rf::RfReader::open(capture).unwrap();
    let mut frame = freehand_digitiser::RfFrame::new(*reader.geometry());
    let mut frames = 0;
    while let Some(record) = reader.next(&mut frame) {
        if record.unwrap() == freehand::capture::rf::RfRecord::Frame {
            frames += 1;
        }
    }
    (frames, reader.truncated_at())
}

/// An emulated MT9-B and digitiser to record from.
struct RecordingRig {
    dir: tempfile::TempDir,
    link: PathBuf,
    ring: PathBuf,
    _sensor: common::Emulator,
    digitiser: Child,
}

impl RecordingRig {
    fn start() -> RecordingRig {
        let dir = tempfile::tempdir().unwrap();
        let (link, ring) = (dir.path().join("mt9b"), dir.path().join("ring"));
        let sensor = common::emulate(&link);
        let digitiser = emulate(&ring, 32, 1024, None);
        let _ = ring_of(&ring, None);
        RecordingRig {
            dir,
            link,
            ring,
            _sensor: sensor,
            digitiser,
        }
    }
}

#[test]
fn recording_stopped_by_sigterm_leaves_complete_captures() {
    let rig = RecordingRig::start();
    let (link, ring, mut digitiser) = (rig.link.clone(), rig.ring.clone(), rig.digitiser);
    let (serial_cap, rf_cap) = (rig.dir.path().join("s.cap"), rig.dir.path().join("r.cap"));
    let record = |args: &[&str], out: &Path| {
        freehand()
            .args(args)
            .arg("--out")
            .arg(out)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let port = link.to_str().unwrap();
    let serial = record(&["sensor", "record", "--port", port], &serial_cap);
    let rf = record(
        &["digitiser", "record", "--ring", ring.to_str().unwrap()],
        &rf_cap,
    );
    std::thread::sleep(Duration::from_secs(3));
    signal(&serial, "TERM");
    signal(&rf, "TERM");
    let (serial, rf) = (
        serial.wait_with_output().unwrap(),
        rf.wait_with_output().unwrap(),
    );
    signal(&digitiser, "TERM");
    digitiser.wait().unwrap();
    let said = |o: &std::process::Output| String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(serial.status.success(), "{}", said(&serial));
    assert!(rf.status.success(), "{}", said(&rf));
    let (records, samples, damaged) = replayed(&serial_cap);
    let (frames, truncated) = rf_capture_frames(&rf_cap);
    let recorded_frames: u64 = said(&rf)
        .lines()
        .find_map(|l| {
            l.split(" frames recorded")
                .next()
                .filter(|_| l.contains(" frames recorded"))
                .and_then(|n| n.trim().parse().ok())
        })
        .unwrap_or_else(|| panic!("{}", said(&rf)));
    eprintln!(
        "FAULT SIGTERM while recording: serial capture {records} records, {samples} samples replayed, {damaged} damaged; RF capture {frames} frames of {recorded_frames} recorded, truncated {truncated:?}"
    );
    assert_eq!(damaged, 0);
    assert!(samples > 200, "{samples} samples in 3 s");
    assert_eq!(truncated, None, "the RF capture ends on a whole record");
    assert_eq!(frames, recorded_frames);
    assert!(frames > 60, "{frames} frames in 3 s");
}

#[test]
fn recording_onto_a_full_disk_says_so_and_keeps_what_was_written() {
    let rig = RecordingRig::start();
    let (link, ring, mut digitiser) = (rig.link.clone(), rig.ring.clone(), rig.digitiser);
    let (serial_cap, rf_cap) = (rig.dir.path().join("s.cap"), rig.dir.path().join("r.cap"));
    // A file-size limit stands in for the full disk: writes past it fail (EFBIG, with SIGXFSZ
    // ignored), as they would with ENOSPC.
    let limited = |blocks: u32, args: &str| {
        Command::new("sh")
            .arg("-c")
            .arg(format!(
                "trap '' XFSZ; ulimit -f {blocks}; exec \"$0\" {args}"
            ))
            .arg(freehand().get_program())
            .output()
            .unwrap()
    };
    let rf = limited(
        1000,
        &format!("digitiser record --seconds 4 --ring {ring:?} --out {rf_cap:?}"),
    );
    // 3 s of the sensor's stream is about 10 kB (some 60 bytes a record); a limit of 4 kB
    // (dash's `ulimit -f` counts 512-byte blocks) is reached after about 1.2 s, even when a
    // loaded machine delivers fewer records. At 20 blocks, the stream fitted on a loaded CI run.
    let serial = limited(
        8,
        &format!("sensor record --seconds 3 --port {link:?} --out {serial_cap:?}"),
    );
    signal(&digitiser, "TERM");
    digitiser.wait().unwrap();
    let said = |o: &std::process::Output| String::from_utf8_lossy(&o.stderr).into_owned();
    let (frames, truncated) = rf_capture_frames(&rf_cap);
    let (records, samples, damaged) = replayed(&serial_cap);
    eprintln!(
        "FAULT capture disk full: digitiser record exits {} ({}); {frames} whole frames kept, truncated at {truncated:?}; sensor record exits {} ({}); {records} records, {samples} samples kept, {damaged} damaged",
        rf.status,
        said(&rf).lines().last().unwrap_or(""),
        serial.status,
        said(&serial).lines().last().unwrap_or(""),
    );
    assert!(!rf.status.success());
    assert!(
        said(&rf).contains(&rf_cap.display().to_string()) && said(&rf).contains("File too large"),
        "{}",
        said(&rf)
    );
    assert!(frames > 0);
    assert!(
        !serial.status.success(),
        "a recording that lost events is not a success"
    );
    let last = said(&serial).lines().last().unwrap_or("").to_string();
    assert!(
        last.contains(&serial_cap.display().to_string())
            && last.contains("File too large")
            && last.contains("link events not recorded"),
        "{last}"
    );
    assert_eq!(damaged, 0, "what was written replays");
    assert!(samples > 0);
}

#[test]
fn subscribers_killed_or_stopped_do_not_hold_up_the_others() {
    let dir = tempfile::tempdir().unwrap();
    let ring = dir.path().join("ring");
    let daemon = Daemon::start(dir.path(), "subscribers");
    let steady = daemon.subscribe("pose", 10.0);
    let status = daemon.subscribe("status", 10.0);
    let killed = daemon.subscribe("pose", 10.0);
    let stopped = daemon.subscribe("pose", 10.0);
    std::thread::sleep(Duration::from_secs(1));
    let digitiser = emulate(&ring, 32, 1024, Some(180));
    std::thread::sleep(Duration::from_secs(2));
    // One subscriber killed mid-stream, one that stops reading (SIGSTOP) for 4 s.
    signal(&killed, "KILL");
    signal(&stopped, "STOP");
    // A subscriber that comes after the kill.
    let late = daemon.subscribe("pose", 5.0);
    std::thread::sleep(Duration::from_secs(4));
    signal(&stopped, "CONT");
    assert!(digitiser.wait_with_output().unwrap().status.success());
    let steady = finish(steady);
    let statuses = finish(status);
    let late = finish(late);
    let stopped = finish(stopped);
    let _ = finish(killed);
    let (exit, log) = daemon.stop();
    assert!(exit.success(), "{log}");
    let last = statuses.last().unwrap();
    let firsts = |poses: &[Value]| poses.iter().filter(|p| u(p, "revision") == 0).count() as u64;
    eprintln!(
        "FAULT subscribers: one SIGKILLed, one SIGSTOPped 4 s: steady subscriber {} first poses of {} frames; late subscriber {}; stopped one {} in all; daemon poses dropped {}, RF frames dropped {}",
        firsts(&steady),
        u(last, "rf_frames"),
        firsts(&late),
        firsts(&stopped),
        u(last, "poses_dropped"),
        u(last, "rf_dropped"),
    );
    assert_eq!(u(last, "rf_frames"), 180);
    assert_eq!(firsts(&steady), 180, "the steady subscriber missed nothing");
    assert_eq!(u(last, "rf_dropped"), 0, "the frame path was not held up");
    assert!(firsts(&late) > 60, "a subscriber after the kill is served");
    assert!(firsts(&stopped) > 0, "the stopped subscriber reads again");
}

#[test]
fn rf_producer_that_runs_but_commits_nothing_is_published_stalled() {
    let dir = tempfile::tempdir().unwrap();
    let ring = dir.path().join("ring");
    let daemon = Daemon::start(dir.path(), "stalled");
    let status = daemon.subscribe("status", 8.0);
    std::thread::sleep(Duration::from_secs(1));
    let g = Geometry::new(16, 512, 14, 66.67e6, 0.3);
    let mut w = RingWriter::create(&ring, g, 8).unwrap();
    let commit = |w: &mut RingWriter, n: u64| {
        for _ in 0..n {
            let k = w.committed();
            w.commit(k, k * 2_222_333, &vec![0i16; g.len()]);
            std::thread::sleep(Duration::from_millis(33));
        }
    };
    commit(&mut w, 30);
    // The producer's process (this one) goes on, its frames stop for 3 s, then come again.
    let stalled_at = HostTime::now();
    std::thread::sleep(Duration::from_secs(3));
    let resumed_at = HostTime::now();
    commit(&mut w, 30);
    let statuses = finish(status);
    drop(w);
    let (exit, log) = daemon.stop();
    assert!(exit.success(), "{log}");
    let state_between = |from: HostTime, to: HostTime| -> Vec<u64> {
        statuses
            .iter()
            .filter(|s| (from.as_nanos()..to.as_nanos()).contains(&u(s, "published_ns")))
            .map(|s| u(s, "digitiser_state"))
            .collect()
    };
    let during = state_between(stalled_at, resumed_at);
    let after = state_between(resumed_at, HostTime::now());
    eprintln!(
        "FAULT producer alive, no frame for 3 s: digitiser states {during:?}, then {after:?}"
    );
    assert!(during.contains(&3), "stalled (3) published: {during:?}");
    assert!(after.contains(&1), "running (1) again: {after:?}");
    assert!(log.contains("digitiser stalled"), "{log}");
}
