//! End to end over a pseudo-terminal: the serial driver against the emulated MT9-B, with the
//! faults a cart sees — corrupted bytes, the wrong baud rate, an unplugged cable.

use freehand_xbus::emulator::{
    self, DeviceSpec, EmittedSample, EmulatorOptions, SensorErrors, StoredSettings,
};
use freehand_xbus::{Baud, Driver, Event, PortSettings, Session, SessionConfig};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, watch};

struct Run {
    events: Vec<(Instant, Event)>,
    session: Session,
}

/// Something to do to the emulator part way through a run.
type Intervention<'a> = (Duration, &'a dyn Fn(&emulator::EmulatorHandle));

/// Runs the driver against `emulator` for `duration`, calling `during` once after its time.
fn drive(
    emulator: &emulator::EmulatorHandle,
    port: PortSettings,
    config: SessionConfig,
    duration: Duration,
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
        while start.elapsed() < duration {
            if let Some((at, f)) = pending {
                if start.elapsed() >= at {
                    f(emulator);
                    pending = None;
                }
            }
            if let Ok(Some(e)) = tokio::time::timeout(Duration::from_millis(20), rx.recv()).await {
                events.push((Instant::now(), e));
            }
        }
        stop_tx.send(true).unwrap();
        let session = task.await.unwrap();
        while let Ok(e) = rx.try_recv() {
            events.push((Instant::now(), e));
        }
        Run { events, session }
    })
}

fn samples(run: &Run) -> Vec<freehand_xbus::Sample> {
    run.events
        .iter()
        .filter_map(|(_, e)| match e {
            Event::Sample(s) => Some(*s),
            _ => None,
        })
        .collect()
}

fn link(name: &str) -> std::path::PathBuf {
    std::env::temp_dir().join(format!("freehand-test-{}-{name}", std::process::id()))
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
        Duration::from_secs(3),
        None,
    );
    assert!(
        run.events
            .iter()
            .any(|(_, e)| matches!(e, Event::Identified(d) if d.product_code == "MT9-B")),
        "{:?}",
        run.events.first()
    );
    let s = samples(&run);
    assert!(s.len() > 200, "{} samples in 3 s", s.len());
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
        Duration::from_secs(5),
        None,
    );
    let s = samples(&run);
    assert!(s.len() > 300, "{}", s.len());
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
    let unplugged_at = Duration::from_secs(2);
    let run = drive(
        &emulator,
        PortSettings::new(emulator.link()),
        SessionConfig::default(),
        Duration::from_secs(7),
        Some((unplugged_at, &move |e: &emulator::EmulatorHandle| {
            e.unplug(unplug_for)
        })),
    );
    let start = run.events[0].0;
    let gap = run
        .events
        .iter()
        .find_map(|(at, e)| match e {
            Event::Gap(g) => Some((*at, *g)),
            _ => None,
        })
        .expect("the gap is reported");
    assert!(gap.1.duration() >= unplug_for, "{:?}", gap.1);
    assert!(gap.1.missed_samples >= 140, "{:?}", gap.1);
    // Streaming resumed within 2 s of the replug.
    let replugged = start + unplugged_at + unplug_for;
    let resumed = run
        .events
        .iter()
        .find(|(at, e)| *at > replugged && matches!(e, Event::Sample(_)))
        .expect("samples after the replug")
        .0;
    assert!(
        resumed - replugged < Duration::from_secs(2),
        "resumed {:?} after the replug",
        resumed - replugged
    );
    let s = samples(&run);
    assert!(s.last().unwrap().epoch >= 2);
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
        Duration::from_secs(6),
        None,
    );
    let s = samples(&run);
    assert!(
        s.len() > 100,
        "{} samples; events {:?}",
        s.len(),
        run.events.iter().take(5).collect::<Vec<_>>()
    );
}

#[test]
fn a_stalled_device_is_reopened_and_the_gap_reported() {
    let emulator = emulator::spawn(EmulatorOptions::new(link("stall"))).unwrap();
    let run = drive(
        &emulator,
        PortSettings::new(emulator.link()),
        SessionConfig::default(),
        Duration::from_secs(6),
        Some((
            Duration::from_millis(1500),
            &|e: &emulator::EmulatorHandle| e.stall(Duration::from_millis(1500)),
        )),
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
    let s = samples(&run);
    let after = s.iter().filter(|x| x.epoch >= 2).count();
    assert!(after > 150, "{after} samples after the stall");
}

#[test]
fn a_consumer_that_stops_reading_loses_old_samples_never_a_control_event() {
    let emulator = emulator::spawn(EmulatorOptions::new(link("backlog"))).unwrap();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let events = rt.block_on(async {
        // A consumer with room for 8 events that reads nothing for 6 s, while the device is
        // unplugged (1.5 s) and comes back.
        let (tx, mut rx) = mpsc::channel(8);
        let (stop_tx, stop_rx) = watch::channel(false);
        let driver = Driver::new(
            PortSettings::new(emulator.link()),
            Session::new(SessionConfig::default()),
        );
        let task = tokio::spawn(driver.run(tx, stop_rx));
        tokio::time::sleep(Duration::from_secs(2)).await;
        emulator.unplug(Duration::from_millis(1500));
        tokio::time::sleep(Duration::from_secs(4)).await;
        let mut events = Vec::new();
        let until = Instant::now() + Duration::from_millis(500);
        while Instant::now() < until {
            if let Ok(Some(e)) = tokio::time::timeout(Duration::from_millis(20), rx.recv()).await {
                events.push(e);
            }
        }
        stop_tx.send(true).unwrap();
        task.await.unwrap();
        events
    });
    let count = |f: fn(&Event) -> bool| events.iter().filter(|e| f(e)).count();
    let identified = count(|e| matches!(e, Event::Identified(_)));
    let measuring = count(|e| matches!(e, Event::Measuring(_)));
    let gaps = count(|e| matches!(e, Event::Gap(_)));
    assert_eq!(
        (identified, measuring, gaps),
        (2, 2, 1),
        "every control event kept: identified and measuring before and after the unplug, the gap"
    );
    // The samples kept are the newest: the last ones come from after the replug.
    let s: Vec<_> = events
        .iter()
        .filter_map(|e| match e {
            Event::Sample(s) => Some(*s),
            _ => None,
        })
        .collect();
    assert!(s.last().is_some_and(|x| x.epoch >= 2), "{:?}", s.last());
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
    let (samples, after_stop) = rt.block_on(async {
        let (tx, mut rx) = mpsc::channel(4096);
        let (stop_tx, stop_rx) = watch::channel(false);
        let driver = Driver::new(
            PortSettings::new(emulator.link()),
            Session::new(SessionConfig::default()),
        )
        .with_observer(Box::new(SlowObserver(observed.clone())))
        .unwrap();
        let task = tokio::spawn(driver.run(tx, stop_rx));
        let start = Instant::now();
        let mut samples = 0;
        while start.elapsed() < Duration::from_secs(4) {
            if let Ok(Some(Event::Sample(_))) =
                tokio::time::timeout(Duration::from_millis(20), rx.recv()).await
            {
                samples += 1;
            }
        }
        stop_tx.send(true).unwrap();
        task.await.unwrap();
        (samples, *observed.lock().unwrap())
    });
    // 100 Hz after a handshake of well under a second: nearly 400 samples, in time, whatever
    // the observer does; it catches up by the driver's end (every event observed).
    assert!(samples > 280, "{samples} samples in 4 s");
    assert!(after_stop > 10, "{after_stop} events observed");
}
