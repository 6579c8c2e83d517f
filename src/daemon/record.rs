//! Recording what the daemon receives (`freehand run --record DIR`): a directory a replay
//! ([`super::replay`]) drives the same pipeline from, to the same output bit for bit.
//!
//! ```text
//! DIR/recording.json   what the recording holds (RecordingMetadata), rewritten at its end
//! DIR/config.toml      the configuration in use, its file names made relative to DIR
//! DIR/calibration.toml the sensor calibration in use (when configured), copied
//! DIR/curves.json      the decorrelation curves in use (when configured), copied
//! DIR/sensor.cap       the MT9-B's serial link, every event (the simulator's format)
//! DIR/rf.cap           every RF frame the RF stage read (the simulator's format)
//! DIR/journal.cap      every step the tracking stage took, in order, with its values (the
//!                      samples, the frames' times; docs/capture-format.md): the replay's input
//!                      with rf.cap's pixels
//! ```
//!
//! The frame path never waits for the disk: the RF stage copies each frame into a buffer from a
//! pool made at the first frame, the tracking stage hands its steps over a wait-free queue, and
//! the `record` thread writes them. A pool or queue that runs dry loses records, counted and
//! written into the captures (a replay says from where it is no longer exact). Each capture
//! is append-only and whole up to its last record after a crash or a full disk; a write error
//! stops that capture, is logged once naming the file, and the daemon goes on.

use super::track::Step;
use crate::capture::journal::{Entry, JournalWriter};
use crate::capture::rf::RfRecorder;
use crate::capture::serial::SerialRecorder;
use crate::capture::CaptureError;
use crate::config::Config;
use freehand_clock::HostTime;
use freehand_digitiser::{Geometry, RfFrame};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// What `recording.json`'s `format` says.
pub const FORMAT: &str = "freehand daemon recording";

pub const METADATA: &str = "recording.json";
pub const CONFIG: &str = "config.toml";
pub const CALIBRATION: &str = "calibration.toml";
pub const CURVES: &str = "curves.json";
pub const SENSOR: &str = "sensor.cap";
pub const RF: &str = "rf.cap";
pub const JOURNAL: &str = "journal.cap";

/// RF frames buffered between the RF stage and the disk (half a second at 30 frames/s).
const RF_BUFFERS: usize = 16;
/// Steps buffered between the tracking stage and the disk.
const STEP_QUEUE: usize = 4096;

/// Why a recording could not start or finish; every error names the file.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {reason}")]
    Invalid { path: PathBuf, reason: String },
    #[error(transparent)]
    Capture(#[from] CaptureError),
}

/// `recording.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RecordingMetadata {
    /// [`FORMAT`].
    pub format: String,
    pub version: u32,
    /// Host time the recording started (ns).
    pub started_ns: u64,
    /// The RF frames' geometry (from the first frame).
    pub geometry: Option<Geometry>,
    /// The recording has ended (false after a crash: the captures are whole up to their last
    /// record, the counts below are not filled in).
    pub complete: bool,
    pub rf_frames: u64,
    /// Frames the RF stage read that are not in `rf.cap` (no buffer free, or the geometry
    /// changed: one RF capture holds one geometry).
    pub rf_unrecorded: u64,
    pub steps: u64,
    /// Steps the journal lost (its queue was full).
    pub steps_lost: u64,
    pub serial_records: u64,
    pub serial_unrecorded: u64,
    /// Write errors, first one said (the capture it names stopped there).
    pub write_error: Option<String>,
}

impl RecordingMetadata {
    /// Reads `DIR/recording.json`.
    pub fn read(dir: &Path) -> Result<RecordingMetadata, RecordError> {
        let path = dir.join(METADATA);
        let text = std::fs::read_to_string(&path).map_err(|source| RecordError::Io {
            path: path.clone(),
            source,
        })?;
        let meta: RecordingMetadata =
            serde_json::from_str(&text).map_err(|e| RecordError::Invalid {
                path: path.clone(),
                reason: e.to_string(),
            })?;
        if meta.format != FORMAT {
            return Err(RecordError::Invalid {
                path,
                reason: format!("format: expected \"{FORMAT}\", found \"{}\"", meta.format),
            });
        }
        Ok(meta)
    }

    fn write(&self, dir: &Path) -> Result<(), RecordError> {
        let path = dir.join(METADATA);
        let text = serde_json::to_string_pretty(self).expect("metadata serialises") + "\n";
        std::fs::write(&path, text).map_err(|source| RecordError::Io { path, source })
    }

    /// True when a replay of it can be exact: nothing the pipeline took is missing.
    pub fn exact(&self) -> bool {
        self.rf_unrecorded == 0 && self.steps_lost == 0 && self.serial_unrecorded == 0
    }
}

/// The configuration a recording replays with: `DIR/config.toml`, its file names resolved
/// against DIR.
pub fn recorded_config(dir: &Path) -> Result<Config, RecordError> {
    let path = dir.join(CONFIG);
    let mut config = Config::load(&path).map_err(|e| RecordError::Invalid {
        path: path.clone(),
        reason: e.to_string(),
    })?;
    let resolve = |p: &mut Option<PathBuf>| {
        if let Some(p) = p.as_mut().filter(|p| p.is_relative()) {
            *p = dir.join(&*p);
        }
    };
    resolve(&mut config.sensor.calibration);
    resolve(&mut config.tracking.curves);
    Ok(config)
}

/// The RF stage's side of a recording: each frame copied into a free buffer (no allocation
/// after the first frame, no wait), a producer restart noted.
pub struct RfTap {
    queue: rtrb::Producer<RfItem>,
    free: rtrb::Consumer<RfFrame>,
    spare: Vec<RfFrame>,
    geometry: Option<Geometry>,
    /// Frames not recorded since the last one that was.
    unrecorded: u64,
    /// The geometry changed: the RF capture ended.
    ended: bool,
    counters: Arc<RecordCounters>,
}

pub enum RfItem {
    /// A frame and its number among those the RF stage read.
    Frame(RfFrame, u64),
    Reattached {
        at: HostTime,
        epoch: u64,
    },
    Unrecorded {
        at: HostTime,
        count: u64,
    },
}

impl RfTap {
    /// A frame the RF stage read, the `seq`-th (every one from the recording's start, in order).
    pub fn frame(&mut self, rf: &RfFrame, seq: u64) {
        if self.ended {
            self.counters.rf_unrecorded.fetch_add(1, Ordering::Relaxed);
            return;
        }
        match self.geometry {
            None => {
                self.geometry = Some(*rf.geometry());
                self.spare.extend((0..RF_BUFFERS).map(|_| rf.clone()));
            }
            Some(g) if g != *rf.geometry() => {
                tracing::warn!(from = ?g, to = ?rf.geometry(), "recording: the RF geometry changed; the RF capture ends here (one capture holds one geometry)");
                self.ended = true;
                self.counters.rf_unrecorded.fetch_add(1, Ordering::Relaxed);
                return;
            }
            Some(_) => {}
        }
        let buffer = self.spare.pop().or_else(|| self.free.pop().ok());
        // Room for the frame and the count of those before it that were not recorded.
        let room = self.queue.slots() > (self.unrecorded > 0) as usize;
        match buffer {
            Some(mut b) if room => {
                if self.unrecorded > 0 {
                    let count = std::mem::take(&mut self.unrecorded);
                    let _ = self.queue.push(RfItem::Unrecorded {
                        at: rf.committed,
                        count,
                    });
                }
                b.ring_index = rf.ring_index;
                b.frame_number = rf.frame_number;
                b.digitiser_ticks = rf.digitiser_ticks;
                b.committed = rf.committed;
                b.samples_mut().copy_from_slice(rf.samples());
                match self.queue.push(RfItem::Frame(b, seq)) {
                    Ok(()) => {
                        if self.counters.first_frame.load(Ordering::Relaxed) == u64::MAX {
                            self.counters.first_frame.store(seq, Ordering::Release);
                        }
                    }
                    Err(rtrb::PushError::Full(RfItem::Frame(b, _))) => self.spare.push(b),
                    Err(_) => {}
                }
            }
            other => {
                if let Some(b) = other {
                    self.spare.push(b);
                }
                if self.unrecorded == 0 {
                    tracing::warn!("recording: the disk falls behind; RF frames go unrecorded");
                }
                self.unrecorded += 1;
                self.counters.rf_unrecorded.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// The producer restarted (the frame clock starts afresh).
    pub fn reattached(&mut self, at: HostTime, epoch: u64) {
        if !self.ended && self.queue.push(RfItem::Reattached { at, epoch }).is_err() {
            self.counters.rf_unrecorded.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// The tracking stage's side of a recording: its steps, over a wait-free queue; steps lost to
/// a full queue are counted, and their count goes into the journal where they were.
pub struct JournalTap {
    queue: rtrb::Producer<Entry>,
    lost: u64,
    counters: Arc<RecordCounters>,
}

impl JournalTap {
    /// The sequence number of the first frame the RF capture holds, once there is one.
    pub fn first_frame(&self) -> Option<u64> {
        let seq = self.counters.first_frame.load(Ordering::Acquire);
        (seq != u64::MAX).then_some(seq)
    }

    pub fn push(&mut self, step: Step) {
        let needed = 1 + (self.lost > 0) as usize;
        if self.queue.slots() < needed {
            if self.lost == 0 {
                tracing::warn!("recording: the disk falls behind; the tracking stage's steps go unrecorded (a replay is not exact from here)");
            }
            self.lost += 1;
            self.counters.steps_lost.fetch_add(1, Ordering::Relaxed);
            return;
        }
        if self.lost > 0 {
            let _ = self.queue.push(Entry::Lost(std::mem::take(&mut self.lost)));
        }
        let _ = self.queue.push(Entry::Step(step));
    }
}

#[derive(Debug)]
struct RecordCounters {
    rf_unrecorded: AtomicU64,
    steps_lost: AtomicU64,
    /// The sequence number of the first frame recorded (`u64::MAX` before).
    first_frame: AtomicU64,
}

impl Default for RecordCounters {
    fn default() -> Self {
        RecordCounters {
            rf_unrecorded: AtomicU64::new(0),
            steps_lost: AtomicU64::new(0),
            first_frame: AtomicU64::new(u64::MAX),
        }
    }
}

/// The MT9-B driver's observer: every link event to the recording's serial recorder while
/// there is one (a recording may start and stop while the driver runs).
#[derive(Clone, Default)]
pub struct SerialSwitch(Arc<Mutex<Option<SerialRecorder>>>);

impl SerialSwitch {
    fn lock(&self) -> std::sync::MutexGuard<'_, Option<SerialRecorder>> {
        self.0
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

impl freehand_xbus::LinkObserver for SerialSwitch {
    fn observe(&mut self, event: &freehand_xbus::LinkEvent<'_>) {
        if let Some(r) = self.lock().as_mut() {
            r.observe(event);
        }
    }
}

/// A recording in progress: the taps for the stages, the serial recorder for the MT9-B driver,
/// and the thread writing the captures.
pub struct Recording {
    dir: PathBuf,
    meta: RecordingMetadata,
    pub rf: Option<RfTap>,
    pub journal: Option<JournalTap>,
    serial: SerialSwitch,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<WriterReport>>,
    counters: Arc<RecordCounters>,
}

/// What the `record` thread wrote.
#[derive(Debug, Default)]
struct WriterReport {
    rf_frames: u64,
    geometry: Option<Geometry>,
    steps: u64,
    error: Option<String>,
}

impl Recording {
    /// Creates DIR (it must not hold a recording already) with the configuration, the
    /// calibration and the curves in use, starts the `record` thread, and sends the MT9-B's link
    /// events through `serial` into its `sensor.cap`.
    pub fn start(
        dir: &Path,
        config: &Config,
        serial: &SerialSwitch,
    ) -> Result<Recording, RecordError> {
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| RecordError::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        if dir.join(METADATA).exists() {
            return Err(RecordError::Invalid {
                path: dir.join(METADATA),
                reason: "a recording is already there; record into a new directory".into(),
            });
        }
        let mut recorded = config.clone();
        if let Some(c) = &config.sensor.calibration {
            std::fs::copy(c, dir.join(CALIBRATION)).map_err(io(c))?;
            recorded.sensor.calibration = Some(CALIBRATION.into());
        }
        if let Some(c) = &config.tracking.curves {
            std::fs::copy(c, dir.join(CURVES)).map_err(io(c))?;
            recorded.tracking.curves = Some(CURVES.into());
        }
        let text = toml::to_string(&recorded).map_err(|e| RecordError::Invalid {
            path: dir.join(CONFIG),
            reason: e.to_string(),
        })?;
        std::fs::write(dir.join(CONFIG), text).map_err(io(&dir.join(CONFIG)))?;
        let meta = RecordingMetadata {
            format: FORMAT.into(),
            version: 1,
            started_ns: HostTime::now().as_nanos(),
            ..Default::default()
        };
        meta.write(dir)?;
        let serial_recorder = SerialRecorder::create(
            &dir.join(SENSOR),
            &config.sensor.port,
            &config.sensor.session_config(),
        )?;
        let journal = JournalWriter::create(&dir.join(JOURNAL))?;
        let counters = Arc::new(RecordCounters::default());
        let (rf_tx, rf_rx) = rtrb::RingBuffer::new(RF_BUFFERS + 2);
        let (free_tx, free_rx) = rtrb::RingBuffer::new(RF_BUFFERS);
        let (steps_tx, steps_rx) = rtrb::RingBuffer::new(STEP_QUEUE);
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (root, stop) = (dir.to_path_buf(), stop.clone());
            std::thread::Builder::new()
                .name("record".into())
                .spawn(move || write_captures(&root, rf_rx, free_tx, steps_rx, journal, &stop))
                .map_err(io(dir))?
        };
        tracing::info!(dir = %dir.display(), "recording what the daemon receives");
        Ok(Recording {
            dir: dir.to_path_buf(),
            meta,
            rf: Some(RfTap {
                queue: rf_tx,
                free: free_rx,
                spare: Vec::with_capacity(RF_BUFFERS),
                geometry: None,
                unrecorded: 0,
                ended: false,
                counters: counters.clone(),
            }),
            journal: Some(JournalTap {
                queue: steps_tx,
                lost: 0,
                counters: counters.clone(),
            }),
            serial: {
                *serial.lock() = Some(serial_recorder);
                serial.clone()
            },
            stop,
            thread: Some(thread),
            counters,
        })
    }

    /// The taps for the RF and tracking stages ([`super::pipeline::Pipeline::record`]).
    pub fn taps(&mut self) -> Option<Box<super::pipeline::RecordTaps>> {
        Some(Box::new(super::pipeline::RecordTaps {
            rf: self.rf.take()?,
            journal: self.journal.take()?,
        }))
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Ends the recording once the stages and the driver have stopped (their taps and the
    /// observer dropped): the last records written and synced, `recording.json` completed.
    pub fn finish(mut self) -> Result<RecordingMetadata, RecordError> {
        drop(self.rf.take());
        drop(self.journal.take());
        self.stop.store(true, Ordering::Release);
        let report = self
            .thread
            .take()
            .expect("running")
            .join()
            .unwrap_or_else(|_| WriterReport {
                error: Some("the record thread panicked".into()),
                ..Default::default()
            });
        let mut meta = self.meta.clone();
        meta.complete = true;
        meta.geometry = report.geometry;
        meta.rf_frames = report.rf_frames;
        meta.steps = report.steps;
        meta.rf_unrecorded = self.counters.rf_unrecorded.load(Ordering::Relaxed);
        meta.steps_lost = self.counters.steps_lost.load(Ordering::Relaxed);
        meta.write_error = report.error;
        // The serial recorder out of the driver's observer (the driver may run on).
        match self.serial.lock().take() {
            Some(serial) => {
                meta.serial_records = serial.records;
                meta.serial_unrecorded = serial.write_errors;
                if let Some(e) = &serial.first_error {
                    meta.write_error.get_or_insert(e.clone());
                }
                if let Err(e) = serial.finish() {
                    meta.write_error.get_or_insert(e.to_string());
                }
            }
            None => {
                meta.write_error
                    .get_or_insert("the serial recorder was gone".into());
            }
        }
        meta.write(&self.dir)?;
        Ok(meta)
    }
}

/// The `record` thread: frames and steps to their captures until stopped and drained.
fn write_captures(
    dir: &Path,
    mut frames: rtrb::Consumer<RfItem>,
    mut free: rtrb::Producer<RfFrame>,
    mut steps: rtrb::Consumer<Entry>,
    mut journal: JournalWriter,
    stop: &AtomicBool,
) -> WriterReport {
    let mut report = WriterReport::default();
    let mut rf: Option<RfRecorder> = None;
    let mut rf_failed = false;
    let mut journal_failed = false;
    let said = |e: &CaptureError, report: &mut WriterReport| {
        tracing::error!(%e, "recording: cannot write; this capture stops here, the daemon goes on");
        report.error.get_or_insert(e.to_string());
    };
    loop {
        let stopping = stop.load(Ordering::Acquire);
        while let Ok(item) = frames.pop() {
            if rf_failed {
                if let RfItem::Frame(b, _) = item {
                    let _ = free.push(b);
                }
                continue;
            }
            let written = match &item {
                RfItem::Frame(b, seq) => {
                    if rf.is_none() {
                        report.geometry = Some(*b.geometry());
                        let created = RfRecorder::create(&dir.join(RF), *b.geometry())
                            .and_then(|mut r| r.append_first(b.committed, *seq).map(|()| r));
                        match created {
                            Ok(r) => rf = Some(r),
                            Err(e) => {
                                said(&e, &mut report);
                                rf_failed = true;
                                continue;
                            }
                        }
                    }
                    let r = rf.as_mut().expect("created");
                    r.append(b).map(|()| report.rf_frames += 1)
                }
                RfItem::Reattached { at, epoch } => match rf.as_mut() {
                    Some(r) => r.append_reattached(*at, *epoch),
                    None => Ok(()),
                },
                RfItem::Unrecorded { at, count } => match rf.as_mut() {
                    Some(r) => r.append_unrecorded(*at, *count),
                    None => Ok(()),
                },
            };
            if let Err(e) = written {
                said(&e, &mut report);
                rf_failed = true;
            }
            if let RfItem::Frame(b, _) = item {
                let _ = free.push(b);
            }
        }
        while let Ok(step) = steps.pop() {
            if journal_failed {
                continue;
            }
            match journal.append(&step) {
                Ok(()) => report.steps += matches!(step, Entry::Step(_)) as u64,
                Err(e) => {
                    said(&e, &mut report);
                    journal_failed = true;
                }
            }
        }
        if stopping && frames.is_empty() && steps.is_empty() {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    if let Some(r) = rf {
        if let Err(e) = r.finish() {
            said(&e, &mut report);
        }
    }
    if let Err(e) = journal.finish() {
        said(&e, &mut report);
    }
    report
}
