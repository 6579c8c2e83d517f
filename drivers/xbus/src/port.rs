//! The serial transport: a thin tokio adapter between a serial port and a [`Session`].
//!
//! A reader thread per open port does the blocking reads (serialport has no async API) and stamps
//! each chunk with the host time at which the read returned; the async driver feeds the chunks,
//! and the timers the session asks for, to the session as [`LinkEvent`]s, writes what the session
//! sends, and passes the session's events on. Every link event also goes to an optional
//! [`LinkObserver`] — the capture recorder — so that a recorded session replays exactly.
//!
//! Nothing blocking runs on the async runtime: the port is opened on a blocking thread, written by
//! a writer thread and read by a reader thread per connection, and the observer (which writes
//! and syncs a capture file) runs on a thread of its own, fed through a bounded queue of
//! [`OBSERVER_QUEUE`] events (past that, events are not recorded, and counted).
//!
//! Never blocking on a consumer either: events the consumer's queue has no room for wait in a
//! backlog of [`EVENT_BACKLOG`]; when it is full, the oldest *sample* in it is dropped and
//! counted, never a control event (identified, measuring, gap, device error, failed), and the
//! backlog is delivered while the driver waits to reconnect. Which rate to try, when a rate is
//! wrong and how long to wait before reopening are the sans-IO [`ConnectionPolicy`]'s
//! decisions; this loop carries them out.

use crate::connection::{Attempt, ConnectionPolicy, Ended, Next, PortSettings, StopBits};
use crate::session::{Event, LinkEvent, LinkObserver, Session, SessionStats};
use freehand_clock::HostTime;
use serde::Serialize;
use serialport::SerialPort;
use std::collections::VecDeque;
use std::io::{ErrorKind, Read};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, watch};

/// Events held for a consumer whose queue is full, before the oldest samples are dropped.
pub const EVENT_BACKLOG: usize = 1024;
/// Link events queued for the observer's thread, before they go unrecorded.
pub const OBSERVER_QUEUE: usize = 8192;

/// Counters of the transport, with the session's.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct DriverStats {
    #[serde(flatten)]
    pub session: SessionStats,
    /// Samples dropped because the consumer's queue and the backlog were full.
    pub dropped_events: u64,
    /// Link events the observer's thread could not take in time (not recorded).
    pub unobserved_events: u64,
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

/// A link event as the observer's thread gets it: owned (received bytes inline, as the reader
/// thread's chunks are, so that the frequent event allocates nothing; sent bytes and reasons are
/// rare and small).
#[allow(clippy::large_enum_variant)]
enum Observed {
    Opened {
        at: HostTime,
        baud: u32,
    },
    Received {
        at: HostTime,
        len: usize,
        bytes: [u8; CHUNK],
    },
    Sent {
        at: HostTime,
        bytes: Vec<u8>,
    },
    Timer {
        at: HostTime,
    },
    Closed {
        at: HostTime,
        reason: String,
    },
}

impl Observed {
    fn of(event: &LinkEvent<'_>) -> Observed {
        match *event {
            LinkEvent::Opened { at, baud } => Observed::Opened { at, baud },
            LinkEvent::Received { at, bytes } => {
                let mut inline = [0u8; CHUNK];
                let len = bytes.len().min(CHUNK);
                inline[..len].copy_from_slice(&bytes[..len]);
                Observed::Received {
                    at,
                    len,
                    bytes: inline,
                }
            }
            LinkEvent::Sent { at, bytes } => Observed::Sent {
                at,
                bytes: bytes.to_vec(),
            },
            LinkEvent::Timer { at } => Observed::Timer { at },
            LinkEvent::Closed { at, reason } => Observed::Closed {
                at,
                reason: reason.to_string(),
            },
        }
    }

    fn event(&self) -> LinkEvent<'_> {
        match self {
            Observed::Opened { at, baud } => LinkEvent::Opened {
                at: *at,
                baud: *baud,
            },
            Observed::Received { at, len, bytes } => LinkEvent::Received {
                at: *at,
                bytes: &bytes[..*len],
            },
            Observed::Sent { at, bytes } => LinkEvent::Sent { at: *at, bytes },
            Observed::Timer { at } => LinkEvent::Timer { at: *at },
            Observed::Closed { at, reason } => LinkEvent::Closed { at: *at, reason },
        }
    }
}

/// The observer on its own thread.
struct ObserverThread {
    tx: std::sync::mpsc::SyncSender<Observed>,
    thread: std::thread::JoinHandle<()>,
}

impl ObserverThread {
    fn spawn(mut observer: Box<dyn LinkObserver>) -> std::io::Result<ObserverThread> {
        let (tx, rx) = std::sync::mpsc::sync_channel::<Observed>(OBSERVER_QUEUE);
        let thread = std::thread::Builder::new()
            .name("mt-observer".into())
            .spawn(move || {
                for o in rx {
                    observer.observe(&o.event());
                }
                // The observer's drop (a recorder's last flush and sync) happens here too.
            })?;
        Ok(ObserverThread { tx, thread })
    }
}

/// The serial driver: owns the session and the port.
pub struct Driver {
    settings: PortSettings,
    session: Session,
    observer: Option<ObserverThread>,
    /// Events the consumer's queue had no room for yet.
    backlog: VecDeque<Event>,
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
            backlog: VecDeque::with_capacity(EVENT_BACKLOG + 1),
            stats: watch::channel(DriverStats::default()).0,
            counters: DriverStats::default(),
        }
    }

    /// Sends every link event to `observer` too, on a thread of its own (`mt-observer`), in
    /// order; the observer is dropped there when the driver ends.
    pub fn with_observer(mut self, observer: Box<dyn LinkObserver>) -> std::io::Result<Driver> {
        self.observer = Some(ObserverThread::spawn(observer)?);
        Ok(self)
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
                    Ok((ended, attempt)) => {
                        if ended == Ended::Lost {
                            self.counters.link_losses += 1;
                        }
                        self.policy.ended(ended, &attempt, &self.session)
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
            // While waiting to reconnect, the backlog (a loss's events among them) goes out as
            // the consumer makes room.
            let wait = self.policy.backoff();
            let backlog = &mut self.backlog;
            let deliver = async {
                while !backlog.is_empty() {
                    match events.reserve().await {
                        Ok(permit) => permit.send(backlog.pop_front().expect("not empty")),
                        Err(_) => backlog.clear(),
                    }
                }
                std::future::pending::<()>().await
            };
            tokio::select! {
                _ = tokio::time::sleep(wait) => {}
                _ = deliver => {}
                _ = shutdown.changed() => break,
            }
        }
        self.forward(&events);
        self.publish_stats();
        if let Some(o) = self.observer.take() {
            drop(o.tx);
            let _ = tokio::task::spawn_blocking(move || o.thread.join()).await;
        }
        self.session
    }

    fn observe(&mut self, event: &LinkEvent<'_>) {
        if let Some(o) = self.observer.as_mut() {
            if o.tx.try_send(Observed::of(event)).is_err() {
                if self.counters.unobserved_events == 0 {
                    tracing::warn!("the MT link's observer (the capture recorder) falls behind: link events go unrecorded");
                }
                self.counters.unobserved_events += 1;
            }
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
    ) -> Result<(Ended, Attempt), serialport::Error> {
        let stop_bits = match self.settings.stop_bits {
            StopBits::One => serialport::StopBits::One,
            StopBits::Two => serialport::StopBits::Two,
        };
        let path = self.settings.path.to_string_lossy().into_owned();
        // Opening sets the line up (termios, exclusive access): system calls that can block.
        let (port, reader) = {
            let path = path.clone();
            tokio::task::spawn_blocking(move || {
                let port = serialport::new(&path, baud)
                    .stop_bits(stop_bits)
                    .timeout(Duration::from_millis(50))
                    .open()?;
                let reader = port.try_clone()?;
                Ok::<_, serialport::Error>((port, reader))
            })
            .await
            .map_err(|e| serialport::Error::new(serialport::ErrorKind::Unknown, e.to_string()))??
        };
        let (write_tx, write_rx) = std::sync::mpsc::channel::<Vec<u8>>();
        let writer_thread = std::thread::Builder::new()
            .name("mt-serial-writer".into())
            .spawn(move || write_loop(port, write_rx))
            .map_err(|e| {
                serialport::Error::new(serialport::ErrorKind::Io(e.kind()), e.to_string())
            })?;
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
        self.publish_stats();
        self.observe(&LinkEvent::Opened {
            at: HostTime::now(),
            baud,
        });
        let mut attempt: Attempt = self.policy.attempt(baud, &self.session);
        let mut out = Vec::with_capacity(256);
        let mut link_closed = false;
        let mut last_publish = std::time::Instant::now();

        let ended = loop {
            self.flush(&write_tx, &mut out);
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
        drop(write_tx);
        let _ = tokio::task::spawn_blocking(move || {
            let _ = reader_thread.join();
            let _ = writer_thread.join();
        })
        .await;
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
        Ok((ended, attempt))
    }

    /// Hands what the session wants sent to the writer thread, and records it.
    fn flush(&mut self, writer: &std::sync::mpsc::Sender<Vec<u8>>, out: &mut Vec<u8>) {
        out.clear();
        if self.session.poll_transmit(out) {
            // The writer thread ends only when the connection does.
            let _ = writer.send(out.clone());
            let at = HostTime::now();
            if let Some(o) = self.observer.as_mut() {
                if o.tx
                    .try_send(Observed::of(&LinkEvent::Sent { at, bytes: out }))
                    .is_err()
                {
                    self.counters.unobserved_events += 1;
                }
            }
        }
    }

    /// The session's events to the consumer, through the backlog when its queue is full.
    fn forward(&mut self, events: &mpsc::Sender<Event>) {
        while let Some(event) = self.session.poll_event() {
            self.backlog.push_back(event);
            if self.backlog.len() > EVENT_BACKLOG {
                // Make room: the oldest sample goes; control events always stay.
                let oldest_sample = self
                    .backlog
                    .iter()
                    .position(|e| matches!(e, Event::Sample(_)));
                if let Some(i) = oldest_sample {
                    self.backlog.remove(i);
                    self.counters.dropped_events += 1;
                }
            }
        }
        while let Some(event) = self.backlog.pop_front() {
            match events.try_send(event) {
                Ok(()) => {}
                Err(mpsc::error::TrySendError::Full(event)) => {
                    self.backlog.push_front(event);
                    break;
                }
                Err(mpsc::error::TrySendError::Closed(_)) => self.backlog.clear(),
            }
        }
    }
}

/// Writes each message of the session to the port until the connection ends.
fn write_loop(mut port: Box<dyn SerialPort>, messages: std::sync::mpsc::Receiver<Vec<u8>>) {
    use std::io::Write;
    for bytes in messages {
        if let Err(e) = port.write_all(&bytes) {
            tracing::warn!(%e, "MT port write failed");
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
