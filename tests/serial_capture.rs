//! Recording a live MT9-B session (emulated, over a pty) and replaying the capture through the
//! same session code: the replay gives the live samples, every time; a capture cut short by a
//! crash replays up to its last complete record.

use freehand::capture::serial::{replay, SerialRecorder};
use freehand::xbus::emulator::{self, EmulatorOptions};
use freehand::xbus::{
    Driver, Event, LinkEvent, LinkObserver, PortSettings, Sample, Session, SessionConfig,
};
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::{mpsc, watch};

/// Shares the recorder with the test, to finish it after the run.
struct Shared(Arc<Mutex<Option<SerialRecorder>>>);

impl LinkObserver for Shared {
    fn observe(&mut self, event: &LinkEvent<'_>) {
        if let Some(r) = self.0.lock().unwrap().as_mut() {
            r.observe(event);
        }
    }
}

/// Longer than any recording here takes on a loaded machine: reached only when the samples
/// awaited never come.
const DEADLINE: Duration = Duration::from_secs(90);

/// Records a live session: unplugged for 0.4 s after 80 samples, stopped once `after_replug`
/// samples have come since (counts, not times: a loaded machine makes the run slower, not
/// different).
fn record_live(capture: &Path, link: &Path, after_replug: usize) -> Vec<Sample> {
    let mut options = EmulatorOptions::new(link);
    options.corrupt_rate = 1e-3;
    let emulator = emulator::spawn(options).unwrap();
    let config = SessionConfig::default();
    let recorder = Arc::new(Mutex::new(Some(
        SerialRecorder::create(capture, link, &config).unwrap(),
    )));
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let samples = rt.block_on(async {
        let (tx, mut rx) = mpsc::channel(100_000);
        let (stop_tx, stop_rx) = watch::channel(false);
        let driver = Driver::new(PortSettings::new(link), Session::new(config))
            .with_observer(Box::new(Shared(recorder.clone())))
            .unwrap();
        let task = tokio::spawn(driver.run(tx, stop_rx));
        let start = std::time::Instant::now();
        let mut samples: Vec<Sample> = Vec::new();
        let mut unplugged = false;
        while samples.iter().filter(|s| s.epoch >= 2).count() < after_replug {
            assert!(start.elapsed() < DEADLINE, "{} samples", samples.len());
            if let Ok(Some(Event::Sample(s))) =
                tokio::time::timeout(Duration::from_millis(20), rx.recv()).await
            {
                samples.push(s);
            }
            if !unplugged && samples.len() >= 80 {
                emulator.unplug(Duration::from_millis(400));
                unplugged = true;
            }
        }
        stop_tx.send(true).unwrap();
        task.await.unwrap();
        while let Ok(e) = rx.try_recv() {
            if let Event::Sample(s) = e {
                samples.push(s);
            }
        }
        samples
    });
    recorder.lock().unwrap().take().unwrap().finish().unwrap();
    samples
}

fn replayed(capture: &Path) -> (Vec<Sample>, freehand::capture::serial::ReplaySummary) {
    let mut samples = Vec::new();
    let summary = replay(
        capture,
        false,
        |e| {
            if let Event::Sample(s) = e {
                samples.push(s)
            }
        },
        |damage| panic!("{damage}"),
    )
    .unwrap();
    (samples, summary)
}

#[test]
fn replay_gives_the_live_samples_and_the_same_every_time() {
    let dir = tempfile::tempdir().unwrap();
    let capture = dir.path().join("mt9b.cap");
    let live = record_live(&capture, &dir.path().join("mt9b"), 150);

    let (first, summary) = replayed(&capture);
    let (second, _) = replayed(&capture);
    assert_eq!(first, live, "replay differs from the live session");
    assert_eq!(first, second);
    assert_eq!(summary.diverged, 0);
    assert_eq!(summary.truncated_at, None);
    assert!(summary.stats.gaps >= 1);
}

#[test]
fn truncated_capture_replays_up_to_its_last_complete_record() {
    let dir = tempfile::tempdir().unwrap();
    let capture = dir.path().join("cut.cap");
    record_live(&capture, &dir.path().join("mt9b-cut"), 60);
    let (full, _) = replayed(&capture);
    let bytes = std::fs::read(&capture).unwrap();
    // Cut inside the record that spans two thirds of the file (docs/capture-format.md: a
    // header of 20 + M bytes, records of 20 + L), not at a record boundary, where the file
    // would simply be shorter.
    let u32_at = |k: usize| u32::from_le_bytes(bytes[k..k + 4].try_into().unwrap()) as usize;
    let mut record = 20 + u32_at(12);
    while record + 20 + u32_at(record + 4) < bytes.len() * 2 / 3 {
        record += 20 + u32_at(record + 4);
    }
    assert_eq!(bytes[record..record + 2], [0xB5, 0x52], "a record's marker");
    let cut = dir.path().join("cut-short.cap");
    std::fs::write(&cut, &bytes[..record + (20 + u32_at(record + 4)) / 2]).unwrap();
    let (partial, summary) = replayed(&cut);
    assert_eq!(summary.truncated_at, Some(record as u64));
    assert!(
        partial.len() > 10 && partial.len() < full.len(),
        "{} of {}",
        partial.len(),
        full.len()
    );
    // What was read is exactly what the whole capture gives up to there.
    assert_eq!(partial[..], full[..partial.len()]);
}
