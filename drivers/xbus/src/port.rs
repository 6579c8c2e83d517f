//! The serial transport: a thin tokio adapter between a serial port and a [`Session`].
//!
//! A reader thread per open port does the blocking reads (serialport has no async API) and stamps
//! each chunk with the host time at which the read returned; the async driver feeds the chunks,
//! and the timers the session asks for, to the session as [`LinkEvent`]s, writes what the session
//! sends, and passes the session's events on. Every link event also goes to an optional
//! [`LinkObserver`] — the capture recorder — so that a recorded session replays exactly.
//!
//! Never blocking on a consumer: events go out with `try_send`; when the consumer's queue is full
//! the event is dropped and counted. Which rate to try, when a rate is wrong and how long to wait
//! before reopening are the sans-IO [`ConnectionPolicy`]'s decisions; this loop carries them out.

use crate::connection::{Attempt, ConnectionPolicy, Ended, Next, PortSettings, StopBits};
use crate::session::{Event, LinkEvent, LinkObserver, Session, SessionStats};
use freehand_clock::HostTime;
use serde::Serialize;
use serialport::SerialPort;
use std::io::{ErrorKind, Read};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, watch};

/// Counters of the transport, with the session's.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct DriverStats {
    #[serde(flatten)]
    pub session: SessionStats,
    /// Events dropped because the consumer's queue was full.
    pub dropped_events: u64,
    pub open_failures: u64,
    pub link_losses: u64,
    /// Baud rate of the current connection (0 while closed).
    pub baud: u32,
    pub clock_rate_error_ppm: Option<f64>,
}

const CHUNK: usize = 512;
/// How often the counters are published while connected.
const STATS_EVERY: Duration = Duration::from_millis(100);

// Chunks carry their bytes inline: the reader thread allocates nothing per read.
#[allow(clippy::large_enum_variant)]
enum Chunk {
    Data {
        at: HostTime,
        len: usize,
        bytes: [u8; CHUNK],
    },
    Closed {
        at: HostTime,
        reason: String,
    },
}

/// The serial driver: owns the session and the port.
pub struct Driver {
    settings: PortSettings,
    session: Session,
    observer: Option<Box<dyn LinkObserver>>,
    stats: watch::Sender<DriverStats>,
    counters: DriverStats,
    policy: ConnectionPolicy,
}

impl Driver {
    pub fn new(settings: PortSettings, session: Session) -> Driver {
        Driver {
            policy: ConnectionPolicy::new(&settings),
            settings,
            session,
            observer: None,
            stats: watch::channel(DriverStats::default()).0,
            counters: DriverStats::default(),
        }
    }

    /// Sends every link event to `observer` too.
    pub fn with_observer(mut self, observer: Box<dyn LinkObserver>) -> Driver {
        self.observer = Some(observer);
        self
    }

    /// The driver's counters, updated as they change.
    pub fn stats(&self) -> watch::Receiver<DriverStats> {
        self.stats.subscribe()
    }

    /// Runs until `shutdown` turns true (or its sender is dropped); returns the session.
    pub async fn run(
        mut self,
        events: mpsc::Sender<Event>,
        mut shutdown: watch::Receiver<bool>,
    ) -> Session {
        'reconnect: loop {
            if *shutdown.borrow() {
                break;
            }
            for baud in self.policy.bauds() {
                let next = match self.connect(baud, &events, &mut shutdown).await {
                    Ok(ended) => {
                        if ended == Ended::Lost {
                            self.counters.link_losses += 1;
                        }
                        self.policy.ended(ended, &self.session)
                    }
                    Err(e) => {
                        self.counters.open_failures += 1;
                        tracing::debug!(port = %self.settings.path.display(), %e, "cannot open the MT port");
                        self.policy.open_failed()
                    }
                };
                match next {
                    Next::NextBaud => continue,
                    Next::Wait => break,
                    Next::Stop => break 'reconnect,
                }
            }
            self.publish_stats();
            tokio::select! {
                _ = tokio::time::sleep(self.policy.backoff()) => {}
                _ = shutdown.changed() => break,
            }
        }
        self.publish_stats();
        self.session
    }

    fn observe(&mut self, event: &LinkEvent<'_>) {
        if let Some(o) = self.observer.as_mut() {
            o.observe(event);
        }
        self.session.handle(event);
    }

    fn publish_stats(&mut self) {
        self.counters.session = self.session.stats();
        self.counters.clock_rate_error_ppm = self.session.clock_rate_error_ppm();
        self.stats.send_replace(self.counters);
    }

    async fn connect(
        &mut self,
        baud: u32,
        events: &mpsc::Sender<Event>,
        shutdown: &mut watch::Receiver<bool>,
    ) -> Result<Ended, serialport::Error> {
        let stop_bits = match self.settings.stop_bits {
            StopBits::One => serialport::StopBits::One,
            StopBits::Two => serialport::StopBits::Two,
        };
        let path = self.settings.path.to_string_lossy().into_owned();
        let mut port = serialport::new(&path, baud)
            .stop_bits(stop_bits)
            .timeout(Duration::from_millis(50))
            .open()?;
        let reader = port.try_clone()?;
        let (tx, mut rx) = mpsc::channel::<Chunk>(256);
        let stop = Arc::new(AtomicBool::new(false));
        let reader_thread = {
            let stop = stop.clone();
            std::thread::Builder::new()
                .name("mt-serial-reader".into())
                .spawn(move || read_loop(reader, tx, stop))
                .map_err(|e| {
                    serialport::Error::new(serialport::ErrorKind::Io(e.kind()), e.to_string())
                })?
        };
        tracing::info!(port = %path, baud, "MT port open");
        self.counters.baud = baud;
        self.observe(&LinkEvent::Opened {
            at: HostTime::now(),
            baud,
        });
        let mut attempt: Attempt = self.policy.attempt(baud, &self.session);
        let mut out = Vec::with_capacity(256);
        let mut link_closed = false;
        let mut last_publish = std::time::Instant::now();

        let ended = loop {
            self.flush(&mut *port, &mut out);
            self.forward(events);
            if let Some(ended) = self.policy.check(&attempt, &self.session) {
                if ended == Ended::WrongBaud {
                    tracing::debug!(baud, "nothing intelligible at this baud rate");
                }
                break ended;
            }
            let deadline = self.session.poll_timeout();
            let sleep = async {
                match deadline {
                    Some(d) => {
                        tokio::time::sleep(d.saturating_duration_since(HostTime::now())).await
                    }
                    None => std::future::pending().await,
                }
            };
            tokio::select! {
                biased;
                _ = shutdown.changed() => break Ended::Shutdown,
                chunk = rx.recv() => match chunk {
                    Some(Chunk::Data { at, len, bytes }) => {
                        attempt.received(len);
                        self.observe(&LinkEvent::Received { at, bytes: &bytes[..len] });
                    }
                    Some(Chunk::Closed { at, reason }) => {
                        tracing::warn!(port = %path, %reason, "MT link lost");
                        self.observe(&LinkEvent::Closed { at, reason: &reason });
                        self.forward(events);
                        link_closed = true;
                        break Ended::Lost;
                    }
                    None => break Ended::Lost,
                },
                _ = sleep => self.observe(&LinkEvent::Timer { at: HostTime::now() }),
            }
            if last_publish.elapsed() >= STATS_EVERY {
                last_publish = std::time::Instant::now();
                self.publish_stats();
            }
        };
        stop.store(true, Ordering::Relaxed);
        drop(rx);
        let _ = tokio::task::spawn_blocking(move || reader_thread.join()).await;
        if !link_closed {
            let reason = match ended {
                Ended::Shutdown => "shutdown",
                Ended::WrongBaud => "no reply at this baud rate",
                Ended::Lost => "session failed",
            };
            self.observe(&LinkEvent::Closed {
                at: HostTime::now(),
                reason,
            });
        }
        self.counters.baud = 0;
        self.publish_stats();
        Ok(ended)
    }

    /// Writes what the session wants sent, and records it.
    fn flush(&mut self, port: &mut dyn SerialPort, out: &mut Vec<u8>) {
        out.clear();
        if self.session.poll_transmit(out) {
            if let Err(e) = port.write_all(out) {
                tracing::warn!(%e, "MT port write failed");
            }
            let at = HostTime::now();
            if let Some(o) = self.observer.as_mut() {
                o.observe(&LinkEvent::Sent { at, bytes: out });
            }
        }
    }

    fn forward(&mut self, events: &mpsc::Sender<Event>) {
        while let Some(event) = self.session.poll_event() {
            if events.try_send(event).is_err() {
                self.counters.dropped_events += 1;
            }
        }
    }
}

fn read_loop(mut port: Box<dyn SerialPort>, tx: mpsc::Sender<Chunk>, stop: Arc<AtomicBool>) {
    let mut bytes = [0u8; CHUNK];
    while !stop.load(Ordering::Relaxed) {
        let closed = match port.read(&mut bytes) {
            Ok(0) => Some("end of file".to_string()),
            Ok(len) => {
                let at = HostTime::now();
                if tx.blocking_send(Chunk::Data { at, len, bytes }).is_err() {
                    return;
                }
                None
            }
            Err(e)
                if matches!(
                    e.kind(),
                    ErrorKind::TimedOut | ErrorKind::WouldBlock | ErrorKind::Interrupted
                ) =>
            {
                None
            }
            Err(e) => Some(e.to_string()),
        };
        if let Some(reason) = closed {
            let _ = tx.blocking_send(Chunk::Closed {
                at: HostTime::now(),
                reason,
            });
            return;
        }
    }
}
