//! The RF acquisition stage: frames from the digitiser's ring, their envelopes, and counters.
//!
//! Owns the loop that the daemon runs on a thread of its own: attach to the ring
//! (waiting for the producer), read every frame into a preallocated buffer, make its envelope,
//! hand it on, and count what went wrong (lost and torn frames, producer restarts). Buffers are
//! remade only when a restarted producer changes the geometry.
//!
//! It says what it waits for: a ring that cannot be attached is logged with the path and the
//! reason (a refused permission with the mode needed) once, then once a minute while it lasts;
//! a producer that commits nothing for [`STALL`] is reported stalled while its process runs and
//! gone when it does not, in the log and in the digitiser's published state.

use super::instrument::{instrumented, Instrument};
use crate::publish::payload::state;
use crate::signal::{EnvelopeConfig, EnvelopeDetector, EnvelopeError, EnvelopeFrame};
use freehand_clock::{ClockModel, HostTime};
use freehand_digitiser::{Producer, ReadEvent, RfFrame, RingError, RingReader};
use serde::Serialize;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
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

/// No frame for this long: the digitiser is stalled (its producer runs) or gone (it does not).
pub const STALL: Duration = Duration::from_secs(1);

/// How often a lasting attach failure is logged again.
const ATTACH_REMINDER: Duration = Duration::from_secs(60);

/// The attach failures said so far: a new reason is logged at once, the same one once a minute.
struct AttachLog {
    said: Option<(String, Instant)>,
}

impl AttachLog {
    fn failed(&mut self, ring: &Path, e: &RingError) {
        let reason = e.to_string();
        let repeat =
            matches!(&self.said, Some((r, at)) if *r == reason && at.elapsed() < ATTACH_REMINDER);
        if repeat {
            return;
        }
        match e {
            RingError::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => {
                tracing::info!(ring = %ring.display(), "waiting for the digitiser's ring (no such file yet)")
            }
            RingError::NotReady { .. } => {
                tracing::info!(ring = %ring.display(), "waiting for the digitiser's producer to finish creating the ring")
            }
            _ => {
                tracing::warn!(ring = %ring.display(), error = %e, "cannot attach the digitiser's ring; retrying")
            }
        }
        self.said = Some((reason, Instant::now()));
    }
}

/// The digitiser's state from the reader: running while frames come; past [`STALL`] without
/// one, stalled or gone as its producer is.
fn digitiser_state(reader: &RingReader) -> u32 {
    if reader.idle() < STALL {
        return state::RUNNING;
    }
    match reader.producer() {
        Producer::Running { .. } | Producer::Unknown => state::STALLED,
        Producer::Gone { .. } | Producer::Closed => state::LOST,
    }
}

/// What the stage gives out.
pub enum RfEvent<'a> {
    /// A frame read: as read, its envelope (the receiver may swap the buffer out for one of the
    /// same geometry), its acquisition time on the host clock — the digitiser's ticks through a
    /// clock model fitted to the commit times — and the counters (`frames` counts this one).
    Frame {
        rf: &'a RfFrame,
        envelope: &'a mut EnvelopeFrame,
        acquired: HostTime,
        stats: &'a RfStageStats,
    },
    /// The producer restarted at `at` (a new ring epoch): the frame clock starts afresh.
    Reattached { at: HostTime, epoch: u64 },
    /// No frame came within the read's timeout (100 ms).
    Idle,
}

/// The frame clock: digitiser ticks to host time, fitted to the commit times (a replay makes
/// the same one).
pub fn frame_clock(geometry: &freehand_digitiser::Geometry) -> ClockModel {
    ClockModel::new(1e9 / geometry.sample_rate_hz, FRAME_CLOCK_WINDOW)
}

/// Runs until `stop` is set; `on_event` gets each frame read and each producer restart. `turns` counts the
/// loop's turns (at least one per 100 ms, waiting for a producer included): its liveness.
/// `digitiser` holds the digitiser's [`state`] as the stage sees it.
pub fn run_rf_stage(
    ring: &Path,
    config: &EnvelopeConfig,
    stop: &AtomicBool,
    turns: &AtomicU64,
    digitiser: &AtomicU32,
    instrument: Option<Instrument>,
    mut on_event: impl FnMut(RfEvent<'_>),
) -> Result<RfStageStats, RfStageError> {
    let mut stats = RfStageStats::default();
    let turn = || turns.fetch_add(1, Ordering::Relaxed);
    let mut attach_log = AttachLog { said: None };
    let mut reader = loop {
        turn();
        match RingReader::open(ring) {
            Ok(r) => break r,
            // No producer yet, or one the daemon may not read yet: wait, saying why (stopping
            // while waiting is not an error). A ring that is not one is.
            Err(
                e @ (RingError::Io { .. }
                | RingError::NotReady { .. }
                | RingError::Permission { .. }),
            ) => {
                attach_log.failed(ring, &e);
                if stop.load(Ordering::Relaxed) {
                    return Ok(stats);
                }
                std::thread::sleep(Duration::from_millis(20))
            }
            Err(e) => return Err(e.into()),
        }
    };
    tracing::info!(ring = %ring.display(), geometry = ?reader.geometry(), "digitiser's ring attached");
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
    let mut clock = frame_clock(reader.geometry());
    let mut envelope_time = Duration::ZERO;
    let mut said_state = state::WAITING;
    while !stop.load(Ordering::Relaxed) {
        turn();
        instrumented(instrument, "rf", || -> Result<(), RfStageError> {
            let event = reader.read(&mut rf, Duration::from_millis(100))?;
            let now = digitiser_state(&reader);
            if now != said_state {
                match (now, reader.producer()) {
                    (state::RUNNING, _) => {
                        tracing::info!(ring = %ring.display(), "digitiser running")
                    }
                    (state::STALLED, p) => {
                        tracing::warn!(ring = %ring.display(), producer = ?p, idle_s = reader.idle().as_secs_f64(), "digitiser stalled: its producer runs but commits no frame")
                    }
                    (_, Producer::Closed) => {
                        tracing::info!(ring = %ring.display(), "digitiser stopped: its producer closed the ring")
                    }
                    (_, p) => {
                        tracing::warn!(ring = %ring.display(), producer = ?p, "digitiser gone: its producer's process ended without closing the ring")
                    }
                }
                said_state = now;
                digitiser.store(now, Ordering::Relaxed);
            }
            match event {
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
                    on_event(RfEvent::Frame {
                        rf: &rf,
                        envelope: &mut envelope,
                        acquired,
                        stats: &stats,
                    });
                }
                ReadEvent::TimedOut => on_event(RfEvent::Idle),
                ReadEvent::Reattached { epoch, lost } => {
                    if let Some(lost) = lost {
                        tracing::warn!(
                            first = lost.first,
                            count = lost.count,
                            "RF frames of the old ring lost"
                        );
                    }
                    stats.lost = reader.stats().lost;
                    stats.reattached += 1;
                    tracing::info!(epoch, "RF producer restarted");
                    clock = frame_clock(reader.geometry());
                    if detector.rf_geometry() != reader.geometry() {
                        (detector, rf, envelope) = make(&reader)?;
                    }
                    on_event(RfEvent::Reattached {
                        at: HostTime::now(),
                        epoch,
                    });
                }
            }
            Ok(())
        })?;
    }
    Ok(stats)
}
