//! Serial captures: every link event of an MT9-B session, recorded as it happened, and replayed
//! through the same session code.
//!
//! Records (kind, payload): 1 opened (baud, u32 LE), 2 received bytes, 3 sent bytes, 4 timer fired
//! (empty), 5 closed (reason, UTF-8). The header's metadata holds the session configuration, so
//! a replay decodes with what was configured when it was recorded. Timers are recorded too: a
//! replay takes exactly the decisions the live session took, and a capture always gives the same
//! samples.

use super::{CaptureError, CaptureReader, CaptureWriter, StreamKind};
use freehand_clock::HostTime;
use freehand_xbus::{Event, LinkEvent, LinkObserver, Session, SessionConfig, SessionStats};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

const OPENED: u8 = 1;
const RECEIVED: u8 = 2;
const SENT: u8 = 3;
const TIMER: u8 = 4;
const CLOSED: u8 = 5;

/// Records link events into a capture file. Write errors are logged and counted: the live
/// session must go on even when the disk fills up.
pub struct SerialRecorder {
    writer: CaptureWriter,
    pub records: u64,
    pub write_errors: u64,
    /// The first write error, as said.
    pub first_error: Option<String>,
}

impl SerialRecorder {
    /// Creates the capture; `port` and `config` go into its metadata.
    pub fn create(
        file: &Path,
        port: &Path,
        config: &SessionConfig,
    ) -> Result<SerialRecorder, CaptureError> {
        let meta = serde_json::json!({
            "format": "freehand serial capture",
            "port": port,
            "session": config,
        });
        Ok(SerialRecorder {
            writer: CaptureWriter::create(file, StreamKind::Serial, &meta)?,
            records: 0,
            write_errors: 0,
            first_error: None,
        })
    }

    pub fn finish(self) -> Result<(), CaptureError> {
        self.writer.finish()
    }
}

impl LinkObserver for SerialRecorder {
    fn observe(&mut self, event: &LinkEvent<'_>) {
        let baud;
        let (kind, payload): (u8, &[u8]) = match event {
            LinkEvent::Opened { baud: b, .. } => {
                baud = b.to_le_bytes();
                (OPENED, &baud)
            }
            LinkEvent::Received { bytes, .. } => (RECEIVED, bytes),
            LinkEvent::Sent { bytes, .. } => (SENT, bytes),
            LinkEvent::Timer { .. } => (TIMER, &[]),
            LinkEvent::Closed { reason, .. } => (CLOSED, reason.as_bytes()),
        };
        match self.writer.append(kind, event.at().as_nanos(), payload) {
            Ok(()) => self.records += 1,
            Err(e) => {
                if self.write_errors == 0 {
                    tracing::error!(%e, "cannot record the serial capture; the session goes on");
                    self.first_error = Some(e.to_string());
                }
                self.write_errors += 1;
            }
        }
    }
}

/// A recorder the driver's observer thread writes and its owner finishes once the driver ends.
#[derive(Clone)]
pub struct SharedRecorder(pub std::sync::Arc<std::sync::Mutex<SerialRecorder>>);

impl LinkObserver for SharedRecorder {
    fn observe(&mut self, event: &LinkEvent<'_>) {
        self.0
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
            .observe(event);
    }
}

/// How a replay ended.
#[derive(Debug)]
pub struct ReplaySummary {
    pub records: u64,
    pub corrupt_records: u64,
    /// Where an incomplete last record starts (the recording was cut short).
    pub truncated_at: Option<u64>,
    /// Sent records whose bytes differ from what the replayed session sent.
    pub diverged: u64,
    pub stats: SessionStats,
}

/// Replays a serial capture through a fresh [`Session`] configured as when it was recorded,
/// calling `on_event` for each session event, as fast as possible or at the recorded pace.
/// A damaged record is reported through `on_damage` (with its offset) and skipped.
pub fn replay(
    file: &Path,
    realtime: bool,
    mut on_event: impl FnMut(Event),
    mut on_damage: impl FnMut(&CaptureError),
) -> Result<ReplaySummary, CaptureError> {
    let mut reader = CaptureReader::open_stream(file, StreamKind::Serial)?;
    let config: SessionConfig =
        serde_json::from_value(reader.meta()["session"].clone()).map_err(|_| {
            CaptureError::Header {
                file: PathBuf::from(file),
                offset: 16,
            }
        })?;
    let mut session = Session::new(config);
    let mut replayed = Vec::new();
    let mut diverged = 0;
    let mut records = 0;
    let started = Instant::now();
    let mut first_ns = None;
    while let Some(record) = reader.next_record() {
        let record = match record {
            Ok(r) => r,
            Err(e) => {
                on_damage(&e);
                continue;
            }
        };
        records += 1;
        if realtime {
            let first = *first_ns.get_or_insert(record.host_ns);
            let due = Duration::from_nanos(record.host_ns.saturating_sub(first));
            if let Some(wait) = due.checked_sub(started.elapsed()) {
                std::thread::sleep(wait);
            }
        }
        let at = HostTime::from_nanos(record.host_ns);
        let reason;
        let event = match record.kind {
            OPENED if record.payload.len() == 4 => {
                let baud = u32::from_le_bytes(record.payload[..4].try_into().expect("4 bytes"));
                LinkEvent::Opened { at, baud }
            }
            RECEIVED => LinkEvent::Received {
                at,
                bytes: &record.payload,
            },
            SENT => {
                // What the replayed session would have sent must be what was recorded.
                replayed.clear();
                session.poll_transmit(&mut replayed);
                if !replayed.starts_with(&record.payload) {
                    diverged += 1;
                }
                continue;
            }
            TIMER => LinkEvent::Timer { at },
            CLOSED => {
                reason = String::from_utf8_lossy(&record.payload).into_owned();
                LinkEvent::Closed {
                    at,
                    reason: &reason,
                }
            }
            other => {
                tracing::debug!(
                    kind = other,
                    offset = record.offset,
                    "unknown serial capture record skipped"
                );
                continue;
            }
        };
        session.handle(&event);
        while let Some(e) = session.poll_event() {
            on_event(e);
        }
    }
    Ok(ReplaySummary {
        records,
        corrupt_records: reader.corrupt_records(),
        truncated_at: reader.truncated_at(),
        diverged,
        stats: session.stats(),
    })
}
