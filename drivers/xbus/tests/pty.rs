//! End to end over a pseudo-terminal: the serial driver against the emulated MT9-B, with the
//! faults a cart sees — corrupted bytes, the wrong baud rate, an unplugged cable.
//!
//! The runs end on what they wait for (a count of samples, samples after a fault), not after a
//! time, and the faults are put in on a count too: a loaded machine makes them slower, not
//! different. `DEADLINE` only stops a run that would otherwise never end. The one wall-clock
//! claim left is the driver's own: streaming resumes within 2 s of a replug, timed from the
//! replug itself.

use freehand_clock::HostTime;
use freehand_xbus::emulator::{
    self, DeviceSpec, EmittedSample, EmulatorOptions, SensorErrors, StoredSettings,
};
use freehand_xbus::{
    Baud, Driver, DriverStats, Event, PortSettings, Sample, Session, SessionConfig,
};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, watch};

/// Longer than any run takes on a loaded machine; reached only when the awaited never comes.
const DEADLINE: Duration = Duration::from_secs(90);

struct Run {
    /// Each event with the host time it reached the consumer.
    events: Vec<(HostTime, Event)>,
    session: Session,
}

impl Run {
    fn samples(&self) -> Vec<Sample> {
        samples_in(&self.events)
    }
}

fn samples_in(events: &[(HostTime, Event)]) -> Vec<Sample> {
    events
        .iter()
        .filter_map(|(_, e)| match e {
            Event::Sample(s) => Some(*s),
            _ => None,
        })
        .collect()
}

/// Samples of connection `epoch` or later.
fn samples_from_epoch(events: &[(HostTime, Event)], epoch: u32) -> usize {
    events
        .iter()
        .filter(|(_, e)| matches!(e, Event::Sample(s) if s.epoch >= epoch))
        .count()
}

/// A condition on the events so far, each with the time it reached the consumer.
type Condition<'a> = &'a dyn Fn(&[(HostTime, Event)]) -> bool;

/// Something to do to the emulator once the events so far satisfy a condition.
struct Intervention<'a> {
    when: Condition<'a>,
    then: &'a dyn Fn(&emulator::EmulatorHandle),
}

/// Runs the driver against `emulator` until the events satisfy `until`, doing `during` once
/// on the way.
fn drive(
    emulator: &emulator::EmulatorHandle,
    port: PortSettings,
    config: SessionConfig,
    until: Condition<'_>,
    during: Option<Intervention<'_>>,
) -> Run {
    let _ = tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_test_writer()
        .try_init();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let (tx, mut rx) = mpsc::channel(4096);
        let (stop_tx, stop_rx) = watch::channel(false);
        let driver = Driver::new(port, Session::new(config));
        let task = tokio::spawn(driver.run(tx, stop_rx));
        let start = Instant::now();
        let mut events = Vec::new();
        let mut pending = during;
        while !until(&events) {
            assert!(
                start.elapsed() < DEADLINE,
                "not there after {DEADLINE:?}: {} events, {} samples",
                events.len(),
                samples_in(&events).len()
            );
            if let Some(i) = &pending {
                if (i.when)(&events) {
                    (i.then)(emulator);
                    pending = None;
                }
            }
            if let Ok(Some(e)) = tokio::time::timeout(Duration::from_millis(20), rx.recv()).await {
                events.push((HostTime::now(), e));
            }
        }
        assert!(pending.is_none(), "the intervention was never made");
        stop_tx.send(true).unwrap();
        let session = task.await.unwrap();
        while let Ok(e) = rx.try_recv() {
            events.push((HostTime::now(), e));
        }
        Run { events, session }
    })
}

fn link(name: &str) -> std::path::PathBuf {
    std::env::temp_dir().join(format!("freehand-test-{}-{name}", std::process::id()))
}

/// True once `n` samples have come.
fn samples_at_least(n: usize) -> impl Fn(&[(HostTime, Event)]) -> bool {
    move |events| samples_in(events).len() >= n
}

#[test]
fn configures_and_streams_over_a_pty() {
    let mut options = EmulatorOptions::new(link("stream"));
    options.spec = DeviceSpec {
        errors: SensorErrors::none(),
        ..DeviceSpec::default()
    };
    let emulator = emulator::spawn(options).unwrap();
    let run = drive(
        &emulator,
        PortSettings::new(emulator.link()),
        SessionConfig::default(),
        &samples_at_least(250),
        None,
    );
    assert!(
        run.events
            .iter()
            .any(|(_, e)| matches!(e, Event::Identified(d) if d.product_code == "MT9-B")),
        "{:?}",
        run.events.first()
    );
    let s = run.samples();
    assert!(s.windows(2).all(|w| w[1].time.counter > w[0].time.counter));
    assert!(s.iter().all(|x| x.time.acquired <= x.time.arrival));
    assert_eq!(run.session.stats().decoder.checksum_errors, 0);
}

#[test]
fn corrupted_bytes_never_make_a_corrupt_sample() {
    let truth: Arc<Mutex<Vec<EmittedSample>>> = Arc::default();
    let log = truth.clone();
    let mut options = EmulatorOptions::new(link("corrupt"));
    options.corrupt_rate = 1e-3;
    options.fault_seed = 5;
    options.on_sample = Some(Box::new(move |s| log.lock().unwrap().push(*s)));
    let emulator = emulator::spawn(options).unwrap();
    let run = drive(
        &emulator,
        PortSettings::new(emulator.link()),
        SessionConfig::default(),
        &samples_at_least(400),
        None,
    );
    let s = run.samples();
    let truth = truth.lock().unwrap();
    for x in &s {
        // The device's counter restarts when measurement starts; match on the raw counter and
        // the nearest send time.
        let sent = truth
            .iter()
            .filter(|t| Some(t.counter) == x.packet.packet_counter)
            .min_by_key(|t| t.acquired.signed_nanos_since(x.time.arrival).unsigned_abs())
            .expect("the device sent this counter");
        assert!(sent.acquired <= x.time.arrival);
        assert!(
            x.q_gs.angle_to(&sent.measured).to_degrees() < 0.01,
            "{x:?} vs {sent:?}"
        );
    }
    let stats = run.session.stats();
    assert!(stats.decoder.checksum_errors > 0, "{stats:?}");
}

#[test]
fn unplug_and_replug_resumes_within_two_seconds_and_reports_the_gap() {
    let emulator = emulator::spawn(EmulatorOptions::new(link("unplug"))).unwrap();
    let unplug_for = Duration::from_millis(1500);
    let unplugged_at = Mutex::new(None);
    let run = drive(
        &emulator,
        PortSettings::new(emulator.link()),
        SessionConfig::default(),
        &|events| samples_from_epoch(events, 2) >= 100,
        Some(Intervention {
            when: &samples_at_least(150),
            then: &|e| {
                *unplugged_at.lock().unwrap() = Some(HostTime::now());
                e.unplug(unplug_for)
            },
        }),
    );
    let gap = run
        .events
        .iter()
        .find_map(|(_, e)| match e {
            Event::Gap(g) => Some(*g),
            _ => None,
        })
        .expect("the gap is reported");
    assert!(gap.duration() >= unplug_for, "{gap:?}");
    assert!(gap.missed_samples >= 140, "{gap:?}");
    // Streaming resumed within 2 s of the replug (the emulator replugs `unplug_for` after the
    // call, which it returns from at once).
    let replugged = unplugged_at.lock().unwrap().expect("unplugged") + unplug_for;
    let resumed = run
        .events
        .iter()
        .find(|(_, e)| matches!(e, Event::Sample(s) if s.epoch >= 2))
        .expect("samples after the replug")
        .0;
    let after = resumed.saturating_duration_since(replugged);
    assert!(
        after < Duration::from_secs(2),
        "resumed {after:?} after the replug"
    );
}

#[test]
fn baud_rate_is_autodetected() {
    let mut options = EmulatorOptions::new(link("baud"));
    options.spec = DeviceSpec {
        settings: StoredSettings {
            baud_code: 0x00,
            ..StoredSettings::default()
        },
        ..DeviceSpec::default()
    };
    let emulator = emulator::spawn(options).unwrap();
    let mut port = PortSettings::new(emulator.link());
    port.baud = Baud::Auto;
    let run = drive(
        &emulator,
        port,
        SessionConfig::default(),
        &samples_at_least(100),
        None,
    );
    let s = run.samples();
    assert!(s.windows(2).all(|w| w[1].time.counter > w[0].time.counter));
}

#[test]
fn a_stalled_device_is_reopened_and_the_gap_reported() {
    let emulator = emulator::spawn(EmulatorOptions::new(link("stall"))).unwrap();
    let run = drive(
        &emulator,
        PortSettings::new(emulator.link()),
        SessionConfig::default(),
        &|events| samples_from_epoch(events, 2) >= 150,
        Some(Intervention {
            when: &samples_at_least(100),
            then: &|e| e.stall(Duration::from_millis(1500)),
        }),
    );
    assert!(
        run.events
            .iter()
            .any(|(_, e)| matches!(e, Event::Failed(freehand_xbus::SessionError::Stalled(_)))),
        "the stall is detected"
    );
    let gap = run.events.iter().find_map(|(_, e)| match e {
        Event::Gap(g) => Some(*g),
        _ => None,
    });
    assert!(
        gap.is_some_and(|g| g.duration() >= Duration::from_millis(1400)),
        "{gap:?}"
    );
}

/// The driver's statistics once they satisfy `f`.
async fn wait_for(
    stats: &watch::Receiver<DriverStats>,
    what: &str,
    f: impl Fn(&DriverStats) -> bool,
) -> DriverStats {
    let mut stats = stats.clone();
    let seen = tokio::time::timeout(DEADLINE, stats.wait_for(|s| f(s)))
        .await
        .unwrap_or_else(|_| panic!("never {what}"))
        .expect("the driver runs");
    *seen
}

#[test]
fn a_consumer_that_stops_reading_loses_old_samples_never_a_control_event() {
    let emulator = emulator::spawn(EmulatorOptions::new(link("backlog"))).unwrap();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let (events, dropped) = rt.block_on(async {
        // A consumer with room for 8 events that reads nothing while the device streams, is
        // unplugged (1.5 s), comes back and streams on until the driver's backlog has overflowed;
        // the driver's statistics say when each has happened.
        let (tx, mut rx) = mpsc::channel(8);
        let (stop_tx, stop_rx) = watch::channel(false);
        let driver = Driver::new(
            PortSettings::new(emulator.link()),
            Session::new(SessionConfig::default()),
        );
        let stats = driver.stats();
        let task = tokio::spawn(driver.run(tx, stop_rx));
        wait_for(&stats, "100 samples", |s| s.session.samples >= 100).await;
        emulator.unplug(Duration::from_millis(1500));
        wait_for(&stats, "the link lost", |s| s.link_losses >= 1).await;
        let now = wait_for(&stats, "the backlog overflowed after the replug", |s| {
            s.session.gaps >= 1 && s.dropped_events >= 150
        })
        .await;
        // Read what was kept: every sample made so far but those dropped (a few more may go
        // before the reading catches up), and every event before them.
        let kept = (now.session.samples - now.dropped_events) as usize - 16;
        let start = Instant::now();
        let mut events = Vec::new();
        while samples_in(&events).len() < kept {
            assert!(start.elapsed() < DEADLINE, "{} events read", events.len());
            if let Some(e) = rx.recv().await {
                events.push((HostTime::now(), e));
            }
        }
        stop_tx.send(true).unwrap();
        task.await.unwrap();
        (events, now.dropped_events)
    });
    let count = |f: fn(&Event) -> bool| events.iter().filter(|(_, e)| f(e)).count();
    let identified = count(|e| matches!(e, Event::Identified(_)));
    let measuring = count(|e| matches!(e, Event::Measuring(_)));
    let gaps = count(|e| matches!(e, Event::Gap(_)));
    assert_eq!(
        (identified, measuring, gaps),
        (2, 2, 1),
        "every control event kept: identified and measuring before and after the unplug, the gap"
    );
    // The samples dropped are the oldest: every one from before the unplug but those the
    // consumer's queue held, then the first since the replug (more than the backlog's room had
    // to go, so the control events were among the oldest held: checked, the test fails when the
    // backlog drops its oldest event whatever it is). Those kept run on to the newest, one
    // counter after another.
    assert!(dropped >= 150);
    let s = samples_in(&events);
    let after: Vec<_> = s.iter().filter(|x| x.epoch >= 2).collect();
    let before = s.len() - after.len();
    assert!(before <= 8, "{before} samples kept from before the unplug");
    assert!(
        after.len() > 900,
        "{} samples after the replug",
        after.len()
    );
    assert!(
        after
            .windows(2)
            .all(|w| w[1].time.counter == w[0].time.counter + 1),
        "a sample between the oldest and the newest kept was dropped"
    );
}

/// An observer as slow as a capture disk that stalls: 30 ms per read chunk.
struct SlowObserver(Arc<Mutex<u64>>);

impl freehand_xbus::LinkObserver for SlowObserver {
    fn observe(&mut self, event: &freehand_xbus::LinkEvent<'_>) {
        if matches!(event, freehand_xbus::LinkEvent::Received { .. }) {
            std::thread::sleep(Duration::from_millis(30));
        }
        *self.0.lock().unwrap() += 1;
    }
}

#[test]
fn a_slow_observer_does_not_hold_up_the_samples() {
    let emulator = emulator::spawn(EmulatorOptions::new(link("slow-observer"))).unwrap();
    let observed = Arc::new(Mutex::new(0));
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let (mut delays, after_stop, unobserved) = rt.block_on(async {
        let (tx, mut rx) = mpsc::channel(4096);
        let (stop_tx, stop_rx) = watch::channel(false);
        let driver = Driver::new(
            PortSettings::new(emulator.link()),
            Session::new(SessionConfig::default()),
        )
        .with_observer(Box::new(SlowObserver(observed.clone())))
        .unwrap();
        let stats = driver.stats();
        let task = tokio::spawn(driver.run(tx, stop_rx));
        // How long each sample took from its last byte's arrival to the consumer.
        let mut delays = Vec::new();
        let start = Instant::now();
        while delays.len() < 300 {
            assert!(start.elapsed() < DEADLINE, "{} samples", delays.len());
            if let Some(Event::Sample(s)) = rx.recv().await {
                delays.push(HostTime::now().saturating_duration_since(s.time.arrival));
            }
        }
        stop_tx.send(true).unwrap();
        task.await.unwrap();
        let unobserved = stats.borrow().unobserved_events;
        (delays, *observed.lock().unwrap(), unobserved)
    });
    // A sample reaches the consumer 10-20 ms after its last byte (the session holds it until
    // its neighbour has confirmed its counter). Were the observer on the driver's path (checked:
    // a blocking hand-over to it), every chunk read would wait its 30 ms and the samples fall
    // seconds behind (median 5.4 s). The observer catches up by the driver's end (every event it
    // took observed) or counts what it could not take.
    delays.sort();
    let median = delays[delays.len() / 2];
    assert!(
        median < Duration::from_millis(100),
        "median delay {median:?}"
    );
    assert!(after_stop > 10, "{after_stop} events observed");
    eprintln!("median delay {median:?}, {after_stop} observed, {unobserved} unobserved");
}
