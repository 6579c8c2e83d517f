//! The RF acquisition stage: frames from the digitiser's ring, their envelopes, and counters.
//!
//! Owns the loop that the daemon runs on a thread of its own: attach to the ring
//! (waiting for the producer), read every frame into a preallocated buffer, make its envelope,
//! hand it on, and count what went wrong (lost and torn frames, producer restarts). Buffers are
//! remade only when a restarted producer changes the geometry.

use super::instrument::{instrumented, Instrument};
use crate::signal::{EnvelopeConfig, EnvelopeDetector, EnvelopeError, EnvelopeFrame};
use freehand_clock::{ClockModel, HostTime};
use freehand_digitiser::{ReadEvent, RfFrame, RingError, RingReader};
use serde::Serialize;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// Why the stage stopped.
#[derive(Debug, thiserror::Error)]
pub enum RfStageError {
    #[error(transparent)]
    Ring(#[from] RingError),
    #[error("{ring}: envelope for this ring's geometry: {source}")]
    Envelope { ring: String, source: EnvelopeError },
    #[error("the RF stage panicked")]
    Panicked,
}

/// Counters of the RF stage.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct RfStageStats {
    pub frames: u64,
    pub lost: u64,
    pub torn: u64,
    pub reattached: u64,
    /// Commit → envelope ready, of the last frame and the worst so far, µs.
    pub latency_us: f64,
    pub latency_max_us: f64,
    /// Mean envelope time per frame, ms.
    pub envelope_ms: f64,
}

/// Digitiser-tick pairs the frame clock is fitted over (10 s at 30 frames/s).
const FRAME_CLOCK_WINDOW: usize = 300;

/// Runs until `stop` is set; `on_frame` gets each envelope frame (it may swap the buffer out for
/// one of the same geometry), its acquisition time on the host clock — the digitiser's ticks
/// through a clock model fitted to the commit times — and the counters. `turns` counts the
/// loop's turns (at least one per 100 ms, waiting for a producer included): its liveness.
pub fn run_rf_stage(
    ring: &Path,
    config: &EnvelopeConfig,
    stop: &AtomicBool,
    turns: &AtomicU64,
    instrument: Option<Instrument>,
    mut on_frame: impl FnMut(&mut EnvelopeFrame, HostTime, &RfStageStats),
) -> Result<RfStageStats, RfStageError> {
    let mut stats = RfStageStats::default();
    let turn = || turns.fetch_add(1, Ordering::Relaxed);
    let mut reader = loop {
        turn();
        match RingReader::open(ring) {
            Ok(r) => break r,
            // No producer yet: wait for one (stopping while waiting is not an error).
            Err(RingError::Io { .. }) | Err(RingError::NotReady { .. }) => {
                if stop.load(Ordering::Relaxed) {
                    return Ok(stats);
                }
                std::thread::sleep(Duration::from_millis(20))
            }
            Err(e) => return Err(e.into()),
        }
    };
    let make =
        |reader: &RingReader| -> Result<(EnvelopeDetector, RfFrame, EnvelopeFrame), RfStageError> {
            let detector = EnvelopeDetector::new(*reader.geometry(), config).map_err(|source| {
                RfStageError::Envelope {
                    ring: ring.display().to_string(),
                    source,
                }
            })?;
            let envelope = detector.new_frame();
            Ok((detector, RfFrame::new(*reader.geometry()), envelope))
        };
    let (mut detector, mut rf, mut envelope) = make(&reader)?;
    let frame_clock = |reader: &RingReader| {
        ClockModel::new(1e9 / reader.geometry().sample_rate_hz, FRAME_CLOCK_WINDOW)
    };
    let mut clock = frame_clock(&reader);
    let mut envelope_time = Duration::ZERO;
    while !stop.load(Ordering::Relaxed) {
        turn();
        instrumented(instrument, "rf", || -> Result<(), RfStageError> {
            match reader.read(&mut rf, Duration::from_millis(100))? {
                ReadEvent::Frame { lost } => {
                    if let Some(lost) = lost {
                        tracing::warn!(first = lost.first, count = lost.count, "RF frames lost");
                    }
                    let t = Instant::now();
                    detector.process(&rf, &mut envelope);
                    envelope_time += t.elapsed();
                    let r = reader.stats();
                    stats.frames += 1;
                    stats.lost = r.lost;
                    stats.torn = r.torn;
                    stats.latency_us =
                        HostTime::now().signed_nanos_since(rf.committed) as f64 / 1e3;
                    stats.latency_max_us = stats.latency_max_us.max(stats.latency_us);
                    stats.envelope_ms = envelope_time.as_secs_f64() * 1e3 / stats.frames as f64;
                    let acquired = clock.push(rf.digitiser_ticks, rf.committed);
                    on_frame(&mut envelope, acquired, &stats);
                }
                ReadEvent::TimedOut => {}
                ReadEvent::Reattached { epoch } => {
                    stats.reattached += 1;
                    tracing::info!(epoch, "RF producer restarted");
                    clock = frame_clock(&reader);
                    if detector.rf_geometry() != reader.geometry() {
                        (detector, rf, envelope) = make(&reader)?;
                    }
                }
            }
            Ok(())
        })?;
    }
    Ok(stats)
}
