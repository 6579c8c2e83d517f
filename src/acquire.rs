//! The RF acquisition stage: frames from the digitiser's ring, their envelopes, and counters.
//!
//! Owns the loop that the daemon and the demo run on a thread of its own: attach to the ring
//! (waiting for the producer), read every frame into a preallocated buffer, make its envelope,
//! hand it on, and count what went wrong (lost and torn frames, producer restarts). Buffers are
//! remade only when a restarted producer changes the geometry.

use crate::signal::{EnvelopeConfig, EnvelopeDetector, EnvelopeError, EnvelopeFrame};
use freehand_clock::HostTime;
use freehand_digitiser::{ReadEvent, RfFrame, RingError, RingReader};
use serde::Serialize;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Why the stage stopped.
#[derive(Debug, thiserror::Error)]
pub enum AcquireError {
    #[error(transparent)]
    Ring(#[from] RingError),
    #[error("{ring}: envelope for this ring's geometry: {source}")]
    Envelope { ring: String, source: EnvelopeError },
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

/// Runs until `stop` is set; `on_frame` gets each envelope frame with the counters.
pub fn run_rf_stage(
    ring: &Path,
    config: &EnvelopeConfig,
    stop: &AtomicBool,
    mut on_frame: impl FnMut(&EnvelopeFrame, &RfStageStats),
) -> Result<RfStageStats, AcquireError> {
    let mut stats = RfStageStats::default();
    let mut reader = loop {
        match RingReader::open(ring) {
            Ok(r) => break r,
            Err(RingError::Io { .. }) | Err(RingError::NotReady { .. })
                if !stop.load(Ordering::Relaxed) =>
            {
                std::thread::sleep(Duration::from_millis(20))
            }
            Err(e) => return Err(e.into()),
        }
    };
    let make =
        |reader: &RingReader| -> Result<(EnvelopeDetector, RfFrame, EnvelopeFrame), AcquireError> {
            let detector = EnvelopeDetector::new(*reader.geometry(), config).map_err(|source| {
                AcquireError::Envelope {
                    ring: ring.display().to_string(),
                    source,
                }
            })?;
            let envelope = detector.new_frame();
            Ok((detector, RfFrame::new(*reader.geometry()), envelope))
        };
    let (mut detector, mut rf, mut envelope) = make(&reader)?;
    let mut envelope_time = Duration::ZERO;
    while !stop.load(Ordering::Relaxed) {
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
                stats.latency_us = HostTime::now().signed_nanos_since(rf.committed) as f64 / 1e3;
                stats.latency_max_us = stats.latency_max_us.max(stats.latency_us);
                stats.envelope_ms = envelope_time.as_secs_f64() * 1e3 / stats.frames as f64;
                on_frame(&envelope, &stats);
            }
            ReadEvent::TimedOut => {}
            ReadEvent::Reattached { epoch } => {
                stats.reattached += 1;
                tracing::info!(epoch, "RF producer restarted");
                if detector.rf_geometry() != reader.geometry() {
                    (detector, rf, envelope) = make(&reader)?;
                }
            }
        }
    }
    Ok(stats)
}
