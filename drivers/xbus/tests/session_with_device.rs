//! The session against the virtual MT9-B, both sans-IO, in virtual time: configuration,
//! streaming, corrupted lines, device errors and power cycles, deterministically and fast.

use freehand_clock::HostTime;
use freehand_xbus::emulator::{
    DeviceSpec, EmittedSample, LineFaults, LinkTiming, NoObserver, ProbeWobble, SensorErrors,
    VirtualLink, VirtualMt9b,
};
use freehand_xbus::message::{DataFormat, ErrorCode, OrientationMode};
use freehand_xbus::session::{Event, Session, SessionConfig, SessionError, Step};
use std::sync::{Arc, Mutex};
use std::time::Duration;

struct Bench {
    link: VirtualLink,
    emitted: Arc<Mutex<Vec<EmittedSample>>>,
    events: Vec<Event>,
}

impl Bench {
    fn new(spec: DeviceSpec, config: SessionConfig, corrupt_rate: f64) -> Bench {
        Bench::with_faults(spec, config, LineFaults::new(corrupt_rate, 0.0, 11))
    }

    fn with_faults(spec: DeviceSpec, config: SessionConfig, faults: LineFaults) -> Bench {
        let now = HostTime::from_nanos(10_000_000_000);
        let mut device = VirtualMt9b::new(spec, Box::new(ProbeWobble::default()), now);
        let emitted = Arc::new(Mutex::new(Vec::new()));
        let log = emitted.clone();
        device.on_sample(move |s| log.lock().unwrap().push(*s));
        device.power_on(now);
        let link = VirtualLink::open(
            device,
            Session::new(config),
            faults,
            LinkTiming::coarse(),
            now,
            1,
            &mut NoObserver,
        );
        Bench {
            link,
            emitted,
            events: Vec::new(),
        }
    }

    /// Advances virtual time in 1 ms steps, the USB adapter delivering every 4 ms.
    fn run_for(&mut self, duration: Duration) {
        let end = self.link.now() + duration;
        let events = &mut self.events;
        self.link
            .run_until(end, &mut NoObserver, |e| events.push(e));
    }

    fn samples(&self) -> Vec<freehand_xbus::Sample> {
        self.events
            .iter()
            .filter_map(|e| match e {
                Event::Sample(s) => Some(*s),
                _ => None,
            })
            .collect()
    }
}

fn quiet_spec() -> DeviceSpec {
    DeviceSpec {
        errors: SensorErrors::none(),
        ..DeviceSpec::default()
    }
}

#[test]
fn configures_and_streams_every_representation_and_format() {
    for orientation in [
        OrientationMode::Quaternion,
        OrientationMode::Euler,
        OrientationMode::Matrix,
    ] {
        for format in [
            DataFormat::Float32,
            DataFormat::Fixed1220,
            DataFormat::Fixed1632,
            DataFormat::Float64,
        ] {
            // 6- and 8-byte values with calibrated data do not fit 100 Hz at 115200 baud: the
            // device would answer GoToMeasurement with a timer overflow.
            let rate = if format.size() > 4 { 50.0 } else { 100.0 };
            let config = SessionConfig::orientation(rate, orientation, format, true, true);
            let mut bench = Bench::new(quiet_spec(), config, 0.0);
            bench.run_for(Duration::from_secs(3));
            assert!(
                matches!(&bench.events[0], Event::Identified(d) if d.product_code == "MT9-B" && d.device_id == 0x0050_0123),
                "{:?}",
                bench.events.first()
            );
            assert!(bench
                .events
                .iter()
                .any(|e| matches!(e, Event::Measuring(_))));
            let samples = bench.samples();
            assert!(
                samples.len() as f64 > 2.8 * rate,
                "{orientation:?} {format:?}: {} samples",
                samples.len()
            );
            let emitted = bench.emitted.lock().unwrap();
            for s in &samples {
                let sent = emitted
                    .iter()
                    .rev()
                    .find(|e| e.counter as u64 == s.time.counter % 65536)
                    .unwrap();
                let err = s.q_gs.angle_to(&sent.measured).to_degrees();
                assert!(err < 1e-3, "{orientation:?} {format:?}: {err}°");
                assert!(s.packet.acceleration.is_some() && s.packet.temperature.is_some());
            }
            // Consecutive counters, no drops on a clean line.
            assert!(samples
                .windows(2)
                .all(|w| w[1].time.counter == w[0].time.counter + 1));
            assert_eq!(bench.link.session.stats().dropped_samples, 0);
        }
    }
}

#[test]
fn estimated_acquisition_times_track_the_device_clock() {
    let spec = DeviceSpec {
        clock_drift_ppm: 1000.0,
        ..quiet_spec()
    };
    let mut bench = Bench::new(spec, SessionConfig::default(), 0.0);
    bench.run_for(Duration::from_secs(20));
    let samples = bench.samples();
    let emitted = bench.emitted.lock().unwrap();
    let errors: Vec<f64> = samples[500..]
        .iter()
        .map(|s| {
            let sent = emitted
                .iter()
                .rev()
                .find(|e| e.counter as u64 == s.time.counter % 65536)
                .unwrap();
            s.time.acquired.signed_nanos_since(sent.acquired) as f64 * 1e-6
        })
        .collect();
    let mean = errors.iter().sum::<f64>() / errors.len() as f64;
    let spread = errors.iter().map(|e| (e - mean).abs()).fold(0.0, f64::max);
    // Arrival jitter is 0–4 ms from the adapter's bursts; the estimate is within ±0.5 ms of a
    // constant offset, and the offset is below one burst.
    assert!(spread < 0.5, "max deviation {spread} ms");
    assert!(mean.abs() < 4.0, "offset {mean} ms");
    let ppm = bench.link.session.clock_rate_error_ppm().unwrap();
    assert!((ppm - 1000.0).abs() < 30.0, "{ppm} ppm");
}

#[test]
fn corrupted_line_never_yields_a_corrupt_sample() {
    // 1e-3 of the bytes corrupted, for 20 minutes (120 000 frames, past a counter wrap).
    let (rate, seconds) = (1e-3, 1200);
    let mut bench = Bench::new(DeviceSpec::default(), SessionConfig::default(), rate);
    bench.run_for(Duration::from_secs(seconds));
    let samples = bench.samples();
    let emitted = bench.emitted.lock().unwrap();
    assert!(samples.len() as u64 > seconds * 70, "{}", samples.len());
    // What the device sent, to a fifth of its angular resolution (0.05°): flips of the lowest
    // mantissa bits that cancel in the checksum are below anything a receiver could tell.
    // One measurement epoch: the unwrapped counter indexes what the device sent.
    for s in &samples {
        let sent = &emitted[s.time.counter as usize];
        assert_eq!(s.packet.packet_counter, Some(sent.counter));
        assert!(
            s.q_gs.angle_to(&sent.measured).to_degrees() < 0.01,
            "corrupt sample {s:?} sent {sent:?} err {}",
            s.q_gs.angle_to(&sent.measured).to_degrees()
        );
    }
    let stats = bench.link.session.stats();
    assert!(stats.decoder.checksum_errors > 0);
    let span = samples.last().unwrap().time.counter - samples[0].time.counter + 1;
    assert_eq!(stats.dropped_samples + stats.samples, span);
    assert!(stats.dropped_samples > 0);
}

#[test]
fn dropped_bytes_lose_samples_but_never_corrupt_one() {
    let mut bench = Bench::with_faults(
        DeviceSpec::default(),
        SessionConfig::default(),
        LineFaults::new(0.0, 1e-3, 23),
    );
    bench.run_for(Duration::from_secs(300));
    let samples = bench.samples();
    let emitted = bench.emitted.lock().unwrap();
    for s in &samples {
        let sent = &emitted[s.time.counter as usize];
        assert_eq!(s.packet.packet_counter, Some(sent.counter));
        assert!(s.q_gs.angle_to(&sent.measured).to_degrees() < 0.01, "{s:?}");
    }
    let stats = bench.link.session.stats();
    // 23-byte frames: about 2.3% of them lose a byte.
    let lost = stats.dropped_samples as f64 / (stats.samples + stats.dropped_samples) as f64;
    assert!((0.01..0.05).contains(&lost), "{lost}");
}

#[test]
fn invalid_period_fails_at_the_set_period_step() {
    let config = SessionConfig {
        period: 100,
        ..Default::default()
    };
    let mut bench = Bench::new(quiet_spec(), config, 0.0);
    bench.run_for(Duration::from_secs(1));
    let failure = bench.events.iter().find_map(|e| match e {
        Event::Failed(f) => Some(f.clone()),
        _ => None,
    });
    assert_eq!(
        failure,
        Some(SessionError::Device {
            step: Step::SetPeriod,
            code: ErrorCode::InvalidPeriod
        })
    );
}

#[test]
fn power_cycle_while_measuring_reconfigures_and_reports_the_gap() {
    let mut bench = Bench::new(quiet_spec(), SessionConfig::default(), 0.0);
    bench.run_for(Duration::from_secs(2));
    let before = bench.samples().len();
    bench.link.device.power_off();
    bench.run_for(Duration::from_millis(300));
    bench.link.device.power_on(bench.link.now());
    bench.run_for(Duration::from_secs(2));
    let gap = bench.events.iter().find_map(|e| match e {
        Event::Gap(g) => Some(*g),
        _ => None,
    });
    let gap = gap.expect("a gap is reported");
    assert!(gap.duration() >= Duration::from_millis(300), "{gap:?}");
    assert!(gap.missed_samples >= 29, "{gap:?}");
    assert!(bench.samples().len() > before + 100);
    assert_eq!(bench.samples().last().unwrap().epoch, 2);
}
