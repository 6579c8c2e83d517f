//! The RF acquisition stage: frames from the digitiser's ring, their envelopes, and counters.
//!
//! Owns the loop that the daemon and the demo run on a thread of its own ([`RfStageThread`]): attach to the ring
//! (waiting for the producer), read every frame into a preallocated buffer, make its envelope,
//! hand it on, and count what went wrong (lost and torn frames, producer restarts). Buffers are
//! remade only when a restarted producer changes the geometry.

use crate::signal::{EnvelopeConfig, EnvelopeDetector, EnvelopeError, EnvelopeFrame};
use freehand_clock::HostTime;
use freehand_digitiser::{ReadEvent, RfFrame, RingError, RingReader};
use serde::Serialize;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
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

/// Runs until `stop` is set; `on_frame` gets each envelope frame with the counters.
pub fn run_rf_stage(
    ring: &Path,
    config: &EnvelopeConfig,
    stop: &AtomicBool,
    mut on_frame: impl FnMut(&EnvelopeFrame, &RfStageStats),
) -> Result<RfStageStats, RfStageError> {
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

/// The RF stage on a thread of its own, its latest counters shared.
pub struct RfStageThread {
    stop: Arc<AtomicBool>,
    stats: Arc<Mutex<RfStageStats>>,
    handle: std::thread::JoinHandle<Result<RfStageStats, RfStageError>>,
}

impl RfStageThread {
    /// Starts reading `ring`; it runs until [`RfStageThread::finish`].
    pub fn spawn(ring: &Path, envelope: &EnvelopeConfig) -> std::io::Result<RfStageThread> {
        let stop = Arc::new(AtomicBool::new(false));
        let stats = Arc::new(Mutex::new(RfStageStats::default()));
        let (ring, envelope, flag, shared) = (
            ring.to_path_buf(),
            envelope.clone(),
            stop.clone(),
            stats.clone(),
        );
        let handle = std::thread::Builder::new()
            .name("rf-stage".into())
            .spawn(move || {
                run_rf_stage(&ring, &envelope, &flag, |_, s| {
                    if let Ok(mut latest) = shared.lock() {
                        *latest = *s;
                    }
                })
            })?;
        Ok(RfStageThread {
            stop,
            stats,
            handle,
        })
    }

    /// The counters after the latest frame.
    pub fn latest(&self) -> RfStageStats {
        self.stats.lock().map(|s| *s).unwrap_or_default()
    }

    /// Stops the stage and returns its final counters.
    pub fn finish(self) -> Result<RfStageStats, RfStageError> {
        self.stop.store(true, Ordering::SeqCst);
        self.handle.join().map_err(|_| RfStageError::Panicked)?
    }
}
