//! Replaying what the daemon received (`freehand replay DIR`): the same tracking stage
//! ([`TrackCore`]), the same finishing and publishing stages, fed from files instead of the
//! devices, publishing the same services.
//!
//! A daemon's recording ([`super::record`]) is replayed step by step from its journal: every
//! request, every run of samples, every look at the clock and every frame at the time the live
//! stage took it, the samples decoded from `sensor.cap` by the same session code and the frames'
//! envelopes and acquisition times made from `rf.cap` by the same envelope and frame clock. The
//! output is then the live output bit for bit (poses, revisions, flags; only `published_ns`
//! differs). Where the recording lost something (a frame or a step not recorded), the replay
//! says so and goes on; from there it is no longer exact.
//!
//! A simulator's session (no journal) is replayed as if each frame were tracked the moment it
//! was committed, with every MT9-B sample acquired by then already there.
//!
//! `Pace::Fast` runs as fast as the pipeline allows (the frame path waits for the publisher
//! rather than dropping a pose); `Pace::Realtime` keeps the recorded times.

use super::igtl_server::ImageTap;
use super::pipeline::{
    BackQueues, Counters, FrameSlot, OrientationSample, Pipeline, PipelineConfig, StageError,
};
use super::record::{self, RecordError, RecordingMetadata};
use super::rf_stage::frame_clock;
use super::track::{Step, TrackCore, TrackSink};
use super::{pipeline_config, DaemonError};
use crate::align::Decision;
use crate::capture::journal::{Entry, JournalReader};
use crate::capture::rf::{RfReader, RfRecord};
use crate::capture::CaptureError;
use crate::config::Config;
use crate::hybrid::{ClosedSweep, PoseUpdate};
use crate::session_dir::SessionDir;
use crate::shutdown::Shutdown;
use crate::signal::{EnvelopeConfig, EnvelopeDetector};
use freehand_clock::{ClockModel, HostTime};
use freehand_digitiser::RfFrame;
use freehand_xbus::{DriverStats, Event};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How fast a replay goes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pace {
    /// As fast as the pipeline allows.
    Fast,
    /// At the recorded times.
    Realtime,
}

/// Why a replay could not run.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error(transparent)]
    Capture(#[from] CaptureError),
    #[error(transparent)]
    Daemon(#[from] DaemonError),
    #[error(transparent)]
    Stage(#[from] StageError),
    #[error("cannot start the replay: {0}")]
    Start(#[from] std::io::Error),
    #[error("{dir}: neither a daemon's recording (recording.json) nor a simulator's session (session.json)")]
    NotASession { dir: PathBuf },
}

/// What a replay did.
#[derive(Clone, Debug, Default)]
pub struct ReplayReport {
    /// Frames tracked.
    pub frames: u64,
    /// Journal steps replayed (0 for a simulator's session: there is no live output to equal).
    pub steps: u64,
    /// Samples read from a simulator's session's serial capture (a recording's are journal
    /// steps).
    pub samples: u64,
    pub poses_published: u64,
    /// From the first frame to the last pose queued.
    pub elapsed: Duration,
    /// What keeps the replay from equalling the live output (empty: it does).
    pub inexact: Vec<String>,
}

impl ReplayReport {
    pub fn frames_per_second(&self) -> f64 {
        self.frames as f64 / self.elapsed.as_secs_f64().max(1e-9)
    }
}

/// The configuration a directory replays with. A recording's own for everything that makes
/// the poses (envelope, tracking, alignment, calibration, curves), the command line's
/// (`current`) for where they go and what is said (`[publish]`, `[igtl]`, `[log]`); for a
/// simulator's session, `current`.
pub fn replay_config(dir: &Path, current: &Config) -> Result<Config, ReplayError> {
    if dir.join(record::METADATA).exists() {
        RecordingMetadata::read(dir)?;
        let mut config = record::recorded_config(dir)?;
        config.publish = current.publish.clone();
        config.igtl = current.igtl.clone();
        config.log = current.log.clone();
        Ok(config)
    } else if SessionDir::new(dir).exists() {
        Ok(current.clone())
    } else {
        Err(ReplayError::NotASession { dir: dir.into() })
    }
}

/// Replays `dir` with `config` (from [`replay_config`], its publish prefix as wished) until
/// its end or `shutdown`; the first frame comes `start_in` after the services are up.
pub fn replay(
    dir: &Path,
    config: &Config,
    pace: Pace,
    start_in: Duration,
    shutdown: &Shutdown,
) -> Result<ReplayReport, ReplayError> {
    let pipeline_config = pipeline_config(config)?;
    let recording = dir
        .join(record::METADATA)
        .exists()
        .then(|| RecordingMetadata::read(dir))
        .transpose()?;
    let mut inexact = Vec::new();
    if let Some(meta) = &recording {
        if !meta.complete {
            inexact.push("the recording did not end cleanly (a crash or a full disk): replayed up to its last whole records".to_string());
        }
        if meta.rf_unrecorded > 0 {
            inexact.push(format!(
                "{} RF frames were not recorded",
                meta.rf_unrecorded
            ));
        }
        if meta.steps_lost > 0 {
            inexact.push(format!(
                "{} tracking steps were not recorded",
                meta.steps_lost
            ));
        }
        if meta.serial_unrecorded > 0 {
            inexact.push(format!(
                "{} serial link events were not recorded",
                meta.serial_unrecorded
            ));
        }
    }
    // A recording's samples are in its journal; a simulator's session's in its serial capture.
    let sensor = dir.join(record::SENSOR);
    let samples = if recording.is_none() && sensor.exists() {
        recorded_samples(&sensor, &mut inexact)?
    } else {
        Vec::new()
    };
    let frames = RecordedFrames::open(&dir.join(record::RF), &config.envelope)?;
    let journal = match recording {
        Some(_) => Some(JournalReader::open(&dir.join(record::JOURNAL))?),
        None => None,
    };
    let (_stats_tx, stats_rx) = tokio::sync::watch::channel(DriverStats::default());
    let report = Arc::new(Mutex::new(ReplayReport {
        samples: samples.len() as u64,
        inexact,
        ..Default::default()
    }));
    let pipeline = {
        let (config, report, stop) = (pipeline_config.clone(), report.clone(), shutdown.clone());
        Pipeline::start_with_front(
            pipeline_config,
            stats_rx,
            shutdown,
            move |back, images, counters| {
                while !counters.publishing.load(Ordering::Acquire) && !stop.is_triggered() {
                    std::thread::sleep(Duration::from_millis(5));
                }
                let until = Instant::now() + start_in;
                while Instant::now() < until && !stop.is_triggered() {
                    std::thread::sleep(Duration::from_millis(5));
                }
                let started = Instant::now();
                let mut replayer = Replayer {
                    core: TrackCore::new(&config),
                    config,
                    back,
                    images,
                    frames,
                    samples,
                    pace: Pacer::new(pace),
                    report: ReplayReport::default(),
                    stop,
                };
                let result = match journal {
                    Some(j) => replayer.journal(j, counters),
                    None => replayer.session(counters),
                };
                let Replayer {
                    mut core,
                    mut back,
                    report: mine,
                    ..
                } = replayer;
                core.finish(&mut ReplaySink { back: &mut back });
                back.publisher.unpark();
                let mut r = report.lock().unwrap_or_else(|p| p.into_inner());
                r.elapsed = started.elapsed();
                r.frames = mine.frames;
                r.steps = mine.steps;
                r.inexact.extend(mine.inexact);
                result
            },
        )?
    };
    let counters = pipeline.counters.clone();
    pipeline.finish()?;
    let mut report = Arc::try_unwrap(report)
        .map(|m| m.into_inner().unwrap_or_else(|p| p.into_inner()))
        .unwrap_or_else(|a| a.lock().expect("not poisoned").clone());
    report.poses_published = counters.poses_published.load(Ordering::Relaxed);
    Ok(report)
}

/// Every MT9-B sample a serial capture gives, in order (the n-th is the live daemon's n-th).
fn recorded_samples(
    file: &Path,
    inexact: &mut Vec<String>,
) -> Result<Vec<OrientationSample>, ReplayError> {
    let mut samples = Vec::new();
    let summary = crate::capture::serial::replay(
        file,
        false,
        |e| {
            if let Event::Sample(s) = e {
                samples.push(OrientationSample {
                    acquired: s.time.acquired,
                    q_gs: s.q_gs,
                });
            }
        },
        |e| tracing::warn!(%e, "serial capture record skipped"),
    )?;
    if summary.corrupt_records > 0 {
        inexact.push(format!(
            "{}: {} damaged records skipped",
            file.display(),
            summary.corrupt_records
        ));
    }
    Ok(samples)
}

/// An RF capture's frames in order, numbered as the live RF stage numbered them, each through
/// the same frame clock and envelope.
struct RecordedFrames {
    reader: RfReader,
    rf: RfFrame,
    detector: EnvelopeDetector,
    clock: ClockModel,
    slot: FrameSlot,
    /// The sequence number of the next frame in the capture.
    next: u64,
}

impl RecordedFrames {
    fn open(file: &Path, envelope: &EnvelopeConfig) -> Result<RecordedFrames, ReplayError> {
        let reader = RfReader::open(file)?;
        let geometry = *reader.geometry();
        let detector = EnvelopeDetector::new(geometry, envelope).map_err(|e| {
            ReplayError::Start(std::io::Error::other(format!(
                "{}: envelope for this capture's geometry: {e}",
                file.display()
            )))
        })?;
        Ok(RecordedFrames {
            rf: RfFrame::new(geometry),
            clock: frame_clock(&geometry),
            slot: FrameSlot {
                envelope: detector.new_frame(),
                acquired: HostTime::from_nanos(0),
                dropped_before: false,
                seq: 0,
            },
            detector,
            reader,
            next: 0,
        })
    }

    /// Reads on to frame `seq` (every frame before it through the frame clock, as live) and
    /// returns it, its envelope made when `envelope`; `None` when the capture ends first or does
    /// not hold it (it was not recorded).
    fn advance_to(
        &mut self,
        seq: u64,
        envelope: bool,
        inexact: &mut Vec<String>,
    ) -> Option<&FrameSlot> {
        while self.next <= seq {
            match self.reader.next(&mut self.rf)? {
                Ok(RfRecord::Frame) => {
                    let acquired = self.clock.push(self.rf.digitiser_ticks, self.rf.committed);
                    let this = self.next;
                    self.next += 1;
                    if this == seq {
                        if envelope {
                            self.detector.process(&self.rf, &mut self.slot.envelope);
                        }
                        self.slot.acquired = acquired;
                        self.slot.seq = seq;
                        return Some(&self.slot);
                    }
                }
                Ok(RfRecord::Reattached(_)) => self.clock = frame_clock(self.rf.geometry()),
                Ok(RfRecord::Unrecorded(n)) => {
                    inexact.push(format!(
                        "RF frames {}..{} were not recorded",
                        self.next,
                        self.next + n
                    ));
                    self.next += n;
                }
                Ok(RfRecord::First(n)) => self.next = n,
                Ok(RfRecord::Loss(_)) => {}
                Err(e) => inexact.push(format!("{e}")),
            }
        }
        None
    }

    /// The next frame, whatever its number (a session without a journal).
    fn next_frame(&mut self, inexact: &mut Vec<String>) -> Option<&FrameSlot> {
        let seq = self.next;
        self.advance_to(seq, true, inexact)
    }
}

/// The replay's output: the publisher is waited for, never outrun (no pose dropped).
struct ReplaySink<'a> {
    back: &'a mut BackQueues,
}

impl TrackSink for ReplaySink<'_> {
    fn pose(&mut self, update: &PoseUpdate) {
        let mut sample = super::pipeline::pose_sample(update);
        while let Err(rtrb::PushError::Full(back)) = self.back.poses.push(sample) {
            sample = back;
            self.back.publisher.unpark();
            std::thread::sleep(Duration::from_micros(200));
        }
        self.back.publisher.unpark();
    }

    fn finish(&mut self, closed: ClosedSweep) -> Result<(), ClosedSweep> {
        let pushed = self
            .back
            .closed
            .push(closed)
            .map_err(|rtrb::PushError::Full(c)| c);
        self.back.finisher.unpark();
        pushed
    }
}

/// Keeps the recorded times (realtime) or not.
struct Pacer {
    pace: Pace,
    first: Option<(HostTime, Instant)>,
}

impl Pacer {
    fn new(pace: Pace) -> Pacer {
        Pacer { pace, first: None }
    }

    fn at(&mut self, t: HostTime) {
        if self.pace == Pace::Fast {
            return;
        }
        let (t0, started) = *self.first.get_or_insert((t, Instant::now()));
        let due = Duration::from_nanos(t.saturating_duration_since(t0).as_nanos() as u64);
        if let Some(wait) = due.checked_sub(started.elapsed()) {
            std::thread::sleep(wait);
        }
    }
}

struct Replayer {
    config: PipelineConfig,
    core: TrackCore,
    back: BackQueues,
    /// The OpenIGTLink server's tap, when it is on: waited for (every frame's IMAGE goes).
    images: Option<ImageTap>,
    frames: RecordedFrames,
    samples: Vec<OrientationSample>,
    pace: Pacer,
    report: ReplayReport,
    stop: Shutdown,
}

/// The frame about to be tracked to the OpenIGTLink server (when on), waiting for a free
/// buffer: its pose, made next, finds it there.
fn image(tap: &mut Option<ImageTap>, slot: &FrameSlot, stop: &Shutdown) {
    if let Some(t) = tap.as_mut() {
        while !t.frame(&slot.envelope, slot.acquired) && !stop.is_triggered() {
            std::thread::sleep(Duration::from_micros(200));
        }
    }
}

impl Replayer {
    /// Housekeeping between steps: finished sweeps' buffers back; control requests to a replay
    /// are not taken (its requests are the recording's).
    fn between_steps(&mut self) {
        while let Ok(c) = self.back.recycled.pop() {
            self.core.recycle(c);
        }
        while let Ok(r) = self.back.requests.pop() {
            tracing::warn!(request = ?r, "control request ignored: a replay takes the recording's requests");
        }
    }

    /// A daemon's recording, step by step.
    fn journal(
        &mut self,
        mut journal: JournalReader,
        counters: &Counters,
    ) -> Result<(), StageError> {
        while let Some(entry) = journal.next_entry() {
            if self.stop.is_triggered() {
                break;
            }
            self.between_steps();
            let (offset, entry) = match entry {
                Ok(e) => e,
                Err(e) => {
                    self.report.inexact.push(e.to_string());
                    continue;
                }
            };
            let step = match entry {
                Entry::Step(s) => s,
                Entry::Lost(n) => {
                    self.report
                        .inexact
                        .push(format!("{n} steps not recorded at journal offset {offset}"));
                    continue;
                }
            };
            self.report.steps += 1;
            let mut sink = ReplaySink {
                back: &mut self.back,
            };
            match step {
                Step::Request(r) => self.core.request(r, &mut sink),
                Step::Begin { first_sweep } => {
                    self.core.finish(&mut sink);
                    self.core = TrackCore::new(&self.config);
                    self.core.number_sweeps_from(first_sweep);
                }
                Step::Sample { sample, .. } => self.core.sample(sample),
                Step::Settle { now } => {
                    self.pace.at(now);
                    self.core.settle(now, &mut sink, counters);
                }
                Step::Skip { seq } => {
                    self.frames.advance_to(seq, false, &mut self.report.inexact);
                    self.core.skip(counters);
                }
                Step::Frame {
                    seq,
                    acquired,
                    now,
                    dropped_before,
                } => {
                    self.pace.at(now);
                    if self
                        .frames
                        .advance_to(seq, true, &mut self.report.inexact)
                        .is_none()
                    {
                        self.report
                            .inexact
                            .push(format!("frame {seq} is not in the RF capture"));
                        continue;
                    }
                    match self.core.decide(acquired, now) {
                        Decision::Ready(aligned) => {
                            // The live frame clock's time (a recording may start mid-run,
                            // after the clock's history).
                            self.frames.slot.acquired = acquired;
                            self.frames.slot.dropped_before = dropped_before;
                            image(&mut self.images, &self.frames.slot, &self.stop);
                            self.core
                                .frame(&self.frames.slot, aligned, &mut sink, counters);
                            self.report.frames += 1;
                        }
                        Decision::WaitUntil(_) => self.report.inexact.push(format!(
                            "frame {seq}: the aligner waits where the live stage tracked it"
                        )),
                    }
                }
            }
        }
        if let Some(at) = journal.truncated_at() {
            self.report
                .inexact
                .push(format!("the journal ends inside a record at offset {at}"));
        }
        Ok(())
    }

    /// A simulator's session: each frame tracked when committed, the samples acquired by then
    /// there (a frame the aligner would wait for is tracked at its deadline).
    fn session(&mut self, counters: &Counters) -> Result<(), StageError> {
        let mut next_sample = 0;
        loop {
            if self.stop.is_triggered() {
                break;
            }
            self.between_steps();
            let Some(slot) = self.frames.next_frame(&mut self.report.inexact) else {
                break;
            };
            let (acquired, committed) = (slot.acquired, slot.envelope.committed);
            let mut now = committed.max(acquired);
            loop {
                while let Some(s) = self.samples.get(next_sample).filter(|s| s.acquired <= now) {
                    self.core.sample(*s);
                    next_sample += 1;
                }
                match self.core.decide(acquired, now) {
                    Decision::Ready(aligned) => {
                        self.pace.at(now);
                        image(&mut self.images, &self.frames.slot, &self.stop);
                        let mut sink = ReplaySink {
                            back: &mut self.back,
                        };
                        self.core.settle(now, &mut sink, counters);
                        self.core
                            .frame(&self.frames.slot, aligned, &mut sink, counters);
                        self.report.frames += 1;
                        break;
                    }
                    Decision::WaitUntil(deadline) => now = deadline.max(now.offset_nanos(1)),
                }
            }
        }
        Ok(())
    }
}
