//! The daemon's pipeline allocates nothing after warm-up: every stage (RF, tracking, finishing,
//! publishing) runs each turn of its loop through a probe that counts the allocations made on its
//! thread, over a few hundred frames that include sweeps ending (their final fit on the finish
//! thread, their buffers recycled), the orientations refined after the first pose (the images'
//! track re-integrated), and control requests: a reset and a sweep started on request.
//!
//! The frames are the digitiser emulator's test pattern committed into a real ring, the MT9-B's
//! samples are pushed as the sensor driver pushes them, and the poses, the status and the envelopes
//! go out over iceoryx2.
//!
//! One allocation is not ours: iceoryx2 0.10 allocates the 48-byte shared state of each sample it
//! loans (`ChunkMutSharedState`, an `Arc`) and frees it when the sample is sent. The publishing
//! stages may therefore allocate exactly one 48-byte block per sample sent, and must hold none of
//! them after a turn; everything else — the ring, the envelope, the aligner, the tracker, the
//! drift correction, the queues — allocates nothing.

use freehand::config::TrackingConfig;
use freehand::daemon::pipeline::{OrientationSample, Pipeline, PipelineConfig};
use freehand::publish::ServiceNames;
use freehand::sensorless::curves::{BandCurve, DecorrelationCurves};
use freehand::shutdown::Shutdown;
use freehand::signal::EnvelopeConfig;
use freehand_clock::HostTime;
use freehand_digitiser::emulator::{run_from, TestPattern};
use freehand_digitiser::{Geometry, RingWriter};
use freehand_xbus::DriverStats;
use nalgebra::{UnitQuaternion, Vector3};
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

const STAGES: [&str; 4] = ["rf", "track", "finish", "publish"];
static MEASURING: AtomicBool = AtomicBool::new(false);
static ALLOCATIONS: [AtomicU64; 4] = [const { AtomicU64::new(0) }; 4];
static BYTES: [AtomicU64; 4] = [const { AtomicU64::new(0) }; 4];
static TURNS: [AtomicU64; 4] = [const { AtomicU64::new(0) }; 4];
static HELD: [AtomicI64; 4] = [const { AtomicI64::new(0) }; 4];
/// The block iceoryx2 0.10 allocates per loaned sample.
const ICEORYX2_LOAN_BYTES: u64 = 48;

fn probe(stage: &'static str, work: &mut dyn FnMut()) {
    if !MEASURING.load(Ordering::Acquire) {
        return work();
    }
    let info = allocation_counter::measure(work);
    let i = STAGES
        .iter()
        .position(|s| *s == stage)
        .expect("a known stage");
    ALLOCATIONS[i].fetch_add(info.count_total, Ordering::Relaxed);
    BYTES[i].fetch_add(info.bytes_total, Ordering::Relaxed);
    TURNS[i].fetch_add(1, Ordering::Relaxed);
    HELD[i].fetch_add(info.count_current, Ordering::Relaxed);
}

/// Gaussian decorrelation curves, 0.25 mm wide, at every depth of the frame.
fn curves() -> DecorrelationCurves {
    let bands = (0..8)
        .map(|k| {
            let points = (0..=40)
                .map(|i| {
                    let d = i as f64 * 0.025;
                    (d, (-(d * d) / (2.0 * 0.25f64.powi(2))).exp())
                })
                .collect();
            BandCurve::new(4.0 + 5.0 * k as f64, points)
        })
        .collect();
    DecorrelationCurves::new(bands).unwrap()
}

#[test]
fn the_running_pipeline_allocates_nothing_after_warm_up() {
    // 60 frames/s: this build is unoptimised (opt-level 1) and the tracker, with its adaptive
    // references, no longer keeps up with 100 here every time (frames dropped, their
    // refinements with them); the allocations are what is tested.
    const FPS: f64 = 60.0;
    const FRAMES: u64 = 900;
    const WARM_UP: u64 = 420;
    let dir = tempfile::tempdir().unwrap();
    let ring = dir.path().join("ring");
    let geometry = Geometry::new(32, 2600, 14, 66.67e6, 0.3);
    let mut writer = RingWriter::create(&ring, geometry, 8).unwrap();
    // Sweeps of 200 frames at most: several end while the allocations are counted. Always
    // moving (any speed, 0 included, is above −1): the test pattern is no sweep, and the
    // tracker holds still on it where nothing is read, which would end sweeps by stillness.
    let tracking = TrackingConfig {
        max_sweep_frames: 200,
        moving_mm_s: -1.0,
        ..Default::default()
    };
    let mut align =
        freehand::align::AlignConfig::new(0.0, Duration::ZERO, Duration::from_millis(250));
    align.smoothing = Duration::from_millis(50);
    let names = ServiceNames::new(&format!("freehand-noalloc-{}", std::process::id()));
    let config = PipelineConfig {
        ring: ring.clone(),
        envelope: EnvelopeConfig::default(),
        curves: Some(curves()),
        r_sb: Some(UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 0.05)),
        sensor_offset_s: 0.0,
        align,
        tracking,
        names: names.clone(),
        publish_envelopes: true,
        realtime_priority: None,
        instrument: Some(probe),
        igtl: None,
    };
    let shutdown = Shutdown::new();
    let (_stats_tx, stats_rx) = tokio::sync::watch::channel(DriverStats::default());
    let (pipeline, mut sink) = Pipeline::start(config, stats_rx, &shutdown).unwrap();
    let counters = pipeline.counters.clone();

    let stop = Arc::new(AtomicBool::new(false));
    let start = HostTime::now() + Duration::from_millis(200);
    let digitiser = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let mut source = TestPattern::new(geometry, FPS);
            run_from(
                &mut writer,
                &mut source,
                Some(FPS),
                Some(FRAMES),
                &stop,
                start,
            )
        })
    };
    // Samples sent over iceoryx2: (envelopes, poses and statuses).
    let sent = |c: &freehand::daemon::pipeline::Counters| {
        let n = |a: &AtomicU64| a.load(Ordering::Relaxed);
        (
            n(&c.envelopes_published),
            n(&c.poses_published) + n(&c.statuses_published),
        )
    };
    let mut sent_before = (0, 0);
    let mut sweeps_before = 0;
    let mut tracked_at_warm_up = 0;
    // While measured: a reset, then a sweep started on request (the requests sent from this
    // thread, which the probe does not count).
    let mut requests = [
        (WARM_UP + 80, freehand::publish::control::RESET),
        (WARM_UP + 120, freehand::publish::control::START_SWEEP),
    ]
    .into_iter()
    .peekable();
    // The MT9-B at 100 Hz, a slow rotation, pushed as the driver does.
    let begun = Instant::now();
    let mut k = 0u64;
    let deadline = begun + Duration::from_secs(60);
    // Until every frame written is accounted for (tracked, or dropped or lost and counted so:
    // this unoptimised build may fall behind on a loaded machine, which is not what is tested).
    let n = |a: &AtomicU64| a.load(Ordering::Relaxed);
    let accounted = |c: &freehand::daemon::pipeline::Counters| {
        n(&c.rf_frames) + n(&c.rf_lost) >= FRAMES
            && n(&c.tracked) + n(&c.rf_dropped) >= n(&c.rf_frames)
    };
    while !accounted(&counters) {
        assert!(
            Instant::now() < deadline,
            "frames not accounted for after 60 s: read {}, lost {}, tracked {}, dropped {}",
            n(&counters.rf_frames),
            n(&counters.rf_lost),
            n(&counters.tracked),
            n(&counters.rf_dropped)
        );
        let due = begun + Duration::from_millis(10 * k);
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let angle = 0.02 * k as f64 / 100.0;
        sink.push(OrientationSample {
            acquired: HostTime::now(),
            q_gs: UnitQuaternion::from_axis_angle(&Vector3::x_axis(), angle),
        });
        k += 1;
        let tracked = counters.tracked.load(Ordering::Relaxed);
        if let Some(&(at, request)) = requests.peek() {
            if MEASURING.load(Ordering::Relaxed) && tracked >= at {
                freehand::publish::send_control(&names, request).unwrap();
                requests.next();
            }
        }
        if !MEASURING.load(Ordering::Relaxed) && counters.tracked.load(Ordering::Relaxed) >= WARM_UP
        {
            sent_before = sent(&counters);
            sweeps_before = counters.sweep.load(Ordering::Relaxed);
            tracked_at_warm_up = counters.tracked.load(Ordering::Relaxed);
            MEASURING.store(true, Ordering::Release);
        }
    }
    MEASURING.store(false, Ordering::Release);
    assert!(requests.peek().is_none(), "the requests were not all sent");
    let sent_after = sent(&counters);
    let sweeps_at_end = counters.sweep.load(Ordering::Relaxed);
    stop.store(true, Ordering::Relaxed);
    digitiser.join().unwrap();
    shutdown.trigger();
    pipeline.finish().unwrap();

    let tracked = counters.tracked.load(Ordering::Relaxed);
    let refined = counters.orientation_refined.load(Ordering::Relaxed);
    let extrapolated = counters.orientation_extrapolated.load(Ordering::Relaxed);
    let report: Vec<String> = STAGES
        .iter()
        .enumerate()
        .map(|(i, s)| {
            format!(
                "{s}: {} turns, {} allocations ({} bytes, {} held)",
                TURNS[i].load(Ordering::Relaxed),
                ALLOCATIONS[i].load(Ordering::Relaxed),
                BYTES[i].load(Ordering::Relaxed),
                HELD[i].load(Ordering::Relaxed)
            )
        })
        .collect();
    let envelopes = sent_after.0 - sent_before.0;
    let published = sent_after.1 - sent_before.1;
    eprintln!(
        "tracked {tracked}, extrapolated {extrapolated}, refined {refined}, sweeps {sweeps_at_end}; \
         sent while measured: {envelopes} envelopes, {published} poses and statuses; {}",
        report.join("; ")
    );
    let tracked_measured = tracked - tracked_at_warm_up;
    let dropped = counters.rf_dropped.load(Ordering::Relaxed);
    let lost = counters.rf_lost.load(Ordering::Relaxed);
    eprintln!("tracked while measured {tracked_measured}; dropped {dropped}, lost {lost}");
    // Enough frames measured for what is counted: at least half the frames after warm-up.
    assert!(
        tracked_measured >= (FRAMES - WARM_UP) / 2,
        "tracked {tracked_measured} of {} while measured",
        FRAMES - WARM_UP
    );
    // Every extrapolated orientation is refined, but for the last few frames before the stop
    // and before the reset (which makes the frames on final as they are).
    assert!(
        refined + 15 >= extrapolated && extrapolated > 0,
        "refined {refined} of {extrapolated} extrapolated"
    );
    assert!(
        sweeps_at_end >= sweeps_before + 2,
        "sweeps {sweeps_before} → {sweeps_at_end}: too few ended while measured"
    );
    let count = |i: usize| ALLOCATIONS[i].load(Ordering::Relaxed);
    for (i, stage) in STAGES.iter().enumerate() {
        assert!(
            TURNS[i].load(Ordering::Relaxed) > 0,
            "{stage}: never measured"
        );
        assert_eq!(
            HELD[i].load(Ordering::Relaxed),
            0,
            "{stage} holds memory: {report:?}"
        );
        assert_eq!(
            BYTES[i].load(Ordering::Relaxed),
            ICEORYX2_LOAN_BYTES * count(i),
            "{stage}: an allocation that is not iceoryx2's loan: {report:?}"
        );
    }
    // Our stages allocate nothing; the publishing ones one loan per sample sent (the counters
    // are read while the stages run: a turn or two either side).
    assert_eq!(count(1), 0, "track: {report:?}");
    assert_eq!(count(2), 0, "finish: {report:?}");
    assert!(count(0).abs_diff(envelopes) <= 2, "rf: {report:?}");
    assert!(count(3).abs_diff(published) <= 4, "publish: {report:?}");
}
