//! The per-frame pipeline: stages on their own threads joined by bounded lock-free queues.
//!
//! ```text
//! ring ──rf thread: read, envelope, frame clock──► frames (pool of slots) ──► track thread
//! MT9-B driver (tokio) ──samples──────────────────────────────────────────►   aligner,
//!                                                                             hybrid tracker
//! publish thread ◄──poses (revision 0, frames between sweeps)───────────────┤
//!   pose + status publishers,                                                │ closed sweeps
//!   control listener ──requests──► track thread                              ▼   ▲ recycled
//!                  ◄──poses (a sweep's final revision)────────────────── finish thread
//! ```
//!
//! A frame waits for the sensor's samples after it at most `align.max_wait_ms` (0, the default:
//! not at all); then its orientation is extrapolated, and when the samples have come, the
//! interpolated value refines it ([`HybridTracker::refine`]: the images' track re-integrated
//! from it, the correction's next fits) before its sweep's final revision. The final fit over a
//! finished sweep runs on the finish thread, never on the frame path; the sweep's buffers come
//! back to the tracking stage for the next one.
//!
//! Queues are `rtrb` single-producer single-consumer rings (wait-free push and pop). Envelope
//! frames travel in boxed slots that go round a pool: the RF stage swaps its freshly made envelope
//! into a free slot (no copy) and the tracking stage sends the slot back when done. Nothing waits
//! on a consumer: a full queue drops the newest sample or pose and counts it; a tracking stage that
//! falls behind skips to the newest frames, returning the oldest to the pool, counted. Threads
//! sleep by parking and are woken by their producers. A stage that fails or panics triggers the
//! shutdown, and the daemon ends with its error. After warm-up no stage allocates (tested with
//! an [`Instrument`] over the running pipeline, `tests/no_allocation.rs`) — while the finish
//! thread gets CPU time: starved (it runs at `SCHED_IDLE`), its closed sweeps keep their buffers
//! and the tracking stage makes new ones (docs/architecture.md).

use super::igtl_server::{self, ImageTap, PoseTap};
use super::instrument::instrumented;
pub use super::instrument::Instrument;
use super::record::{JournalTap, RfTap};
use super::rf_stage::{run_rf_stage, RfEvent, RfStageError};
use super::track::{Step, TrackCore, TrackSink};
use crate::align::Decision;
use crate::hybrid::{ClosedSweep, PoseUpdate};
use crate::publish::payload::to_wire;
use crate::publish::{
    self, control, ControlListener, EnvelopeHeader, EnvelopePublisher, PosePublisher, PoseSample,
    PublishError, ServiceNames, Status, StatusPublisher,
};
use crate::sensorless::DecorrelationCurves;
use crate::shutdown::Shutdown;
use crate::signal::{EnvelopeConfig, EnvelopeFrame, EnvelopeGeometry};
use freehand_clock::HostTime;
use freehand_xbus::DriverStats;
use nalgebra::UnitQuaternion;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::{JoinHandle, Thread};
use std::time::Duration;
use tokio::sync::watch;

/// Slots in the frame pool (frames in flight between the RF and the tracking stage): a frame
/// waits for the MT9-B's samples after it (up to ~70 ms with the defaults: 14 frames at
/// 200 frames/s), and the frames behind it queue meanwhile.
const FRAME_SLOTS: usize = 32;
/// Frames waiting beyond this are skipped by the tracking stage (oldest first): it lags.
const MAX_FRAME_BACKLOG: usize = 24;
/// MT9-B samples the queue to the tracking stage holds (2.5 s at 100 Hz).
const SAMPLE_QUEUE: usize = 256;
/// Pose samples the queue to the publisher holds (a sweep's final revisions come at once).
const POSE_QUEUE: usize = 4096;
/// How long an idle thread sleeps before it looks at its stop flag again.
const IDLE: Duration = Duration::from_millis(20);
/// Closed sweeps queued for the finish thread (a sweep is seconds long, its fit a fraction of
/// a second: more means the finish thread cannot keep up, and the tracking stage finishes it).
const CLOSED_QUEUE: usize = super::track::WITH_FINISHER;
/// Final revisions the publisher sends between two looks at the first poses' queue (a send
/// takes tens of microseconds; a sweep's final revisions come 1800 at once).
const FINALS_PER_TURN: usize = 16;

/// Why a stage stopped.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    #[error("RF stage: {0}")]
    Rf(#[from] RfStageError),
    #[error("publishing: {0}")]
    Publish(#[from] PublishError),
    #[error("the {0} thread panicked")]
    Panicked(&'static str),
}

/// The counters every stage keeps, shared (relaxed atomics: each has one writer).
#[derive(Debug, Default)]
pub struct Counters {
    pub rf_frames: AtomicU64,
    pub rf_lost: AtomicU64,
    pub rf_torn: AtomicU64,
    pub rf_reattached: AtomicU64,
    pub rf_dropped: AtomicU64,
    pub sensor_queue_dropped: AtomicU64,
    pub tracked: AtomicU64,
    pub orientation_interpolated: AtomicU64,
    pub orientation_extrapolated: AtomicU64,
    pub orientation_missing: AtomicU64,
    pub sensorless_lost: AtomicU64,
    pub poses_published: AtomicU64,
    pub poses_dropped: AtomicU64,
    pub envelopes_published: AtomicU64,
    pub statuses_published: AtomicU64,
    /// Frames whose orientation was refined after their first pose.
    pub orientation_refined: AtomicU64,
    /// Sweeps the finish thread could not take (finished on the tracking stage).
    pub sweeps_finished_inline: AtomicU64,
    pub digitiser_state: AtomicU32,
    pub sensor_state: AtomicU32,
    pub sweep: AtomicU32,
    pub in_sweep: AtomicU32,
    /// Set when the tracking stage has ended (its last poses and sweeps are queued).
    pub tracking_finished: std::sync::atomic::AtomicBool,
    /// Set when the finish thread has ended too (every pose is queued).
    pub finishing_finished: std::sync::atomic::AtomicBool,
    /// Set when the publishing stage's services are up.
    pub publishing: std::sync::atomic::AtomicBool,
    /// Set when the publishing stage has ended (every pose is sent).
    pub publishing_finished: std::sync::atomic::AtomicBool,
    /// A recording request from the control service, for the daemon ([`RECORD_START`] or
    /// [`RECORD_STOP`]; 0: none).
    pub record_request: AtomicU32,
    /// Turns of the frame-path stages' loops (rf, track, publish; each turns at least every
    /// 100 ms): the daemon's liveness for the watchdog ([`Pipeline::turns`]).
    pub turns: [AtomicU64; 3],
}

fn add(counter: &AtomicU64) {
    counter.fetch_add(1, Ordering::Relaxed);
}

fn get(counter: &AtomicU64) -> u64 {
    counter.load(Ordering::Relaxed)
}

/// An envelope frame in flight with its acquisition time.
pub struct FrameSlot {
    pub(super) envelope: EnvelopeFrame,
    pub(super) acquired: HostTime,
    pub(super) dropped_before: bool,
    /// The n-th frame the RF stage read (its place in a recording's RF capture).
    pub(super) seq: u64,
}

/// [`Counters::record_request`]'s values.
pub const RECORD_START: u32 = 1;
pub const RECORD_STOP: u32 = 2;

/// What a recording taps: the frames the RF stage reads and the steps the tracking stage takes.
pub struct RecordTaps {
    pub rf: RfTap,
    pub journal: JournalTap,
}

/// A request to the tracking stage.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Request {
    StartSweep,
    EndSweep,
    Reset,
}

impl Request {
    pub fn from_event_id(id: usize) -> Option<Request> {
        match id {
            control::START_SWEEP => Some(Request::StartSweep),
            control::END_SWEEP => Some(Request::EndSweep),
            control::RESET => Some(Request::Reset),
            _ => None,
        }
    }
}

/// What the pipeline needs to know, from the configuration and the calibration file.
#[derive(Clone, Debug)]
pub struct PipelineConfig {
    pub ring: PathBuf,
    pub envelope: EnvelopeConfig,
    pub curves: Option<DecorrelationCurves>,
    pub r_sb: Option<UnitQuaternion<f64>>,
    pub sensor_offset_s: f64,
    pub align: crate::align::AlignConfig,
    pub tracking: crate::config::TrackingConfig,
    pub names: ServiceNames,
    pub publish_envelopes: bool,
    /// `SCHED_FIFO` priority of the frame path's threads (rf, track, publish); `None`: the
    /// normal policy. The finish thread stays at `SCHED_IDLE`.
    pub realtime_priority: Option<u8>,
    /// A test's probe around each stage's work (`None` in the daemon).
    pub instrument: Option<Instrument>,
    /// The OpenIGTLink server's settings, when it is on.
    pub igtl: Option<crate::config::IgtlConfig>,
}

/// An MT9-B sample for the aligner.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OrientationSample {
    pub acquired: HostTime,
    pub q_gs: UnitQuaternion<f64>,
}

/// The sensor side's handle: push samples from the driver's task; never blocks. Each sample is
/// numbered in the order the driver gave them (the n-th sample of a recording's serial capture).
pub struct SampleSink {
    queue: rtrb::Producer<(u64, OrientationSample)>,
    next: u64,
    consumer: Thread,
    counters: Arc<Counters>,
}

impl SampleSink {
    pub fn push(&mut self, sample: OrientationSample) {
        if self.queue.push((self.next, sample)).is_err() {
            add(&self.counters.sensor_queue_dropped);
        }
        self.next += 1;
        self.consumer.unpark();
    }

    /// The MT9-B's state for the status stream ([`state`]).
    pub fn set_state(&self, s: u32) {
        self.counters.sensor_state.store(s, Ordering::Relaxed);
    }
}

/// The running stages.
pub struct Pipeline {
    pub counters: Arc<Counters>,
    threads: Vec<(&'static str, JoinHandle<Result<(), StageError>>)>,
    /// The OpenIGTLink server's thread (it ends after the publishing stage).
    igtl: Option<JoinHandle<()>>,
    /// Where a recording's taps go to the RF and tracking stages (`None` to take them back);
    /// absent in a replay.
    inboxes: Option<TapInboxes>,
}

/// One-slot queues to the RF and tracking stages for a recording's taps.
struct TapInboxes {
    rf: rtrb::Producer<Option<RfTap>>,
    journal: rtrb::Producer<Option<JournalTap>>,
    /// The journal's tap has been asked back, the RF stage's not yet.
    stopping: bool,
}

impl Pipeline {
    /// The frame-path stages' turn counts (rf, track, publish): a stage whose count stops is
    /// stuck.
    pub fn turns(&self) -> [u64; 3] {
        self.counters.turns.each_ref().map(get)
    }

    /// Starts the stage threads; `sensor_stats` are the driver's counters for the status
    /// stream. Returns the pipeline and the sink for the MT9-B's samples.
    pub fn start(
        config: PipelineConfig,
        sensor_stats: watch::Receiver<DriverStats>,
        shutdown: &Shutdown,
    ) -> std::io::Result<(Pipeline, SampleSink)> {
        let counters = Arc::new(Counters::default());
        let (frames_tx, frames_rx) = rtrb::RingBuffer::<Box<FrameSlot>>::new(FRAME_SLOTS);
        let (free_tx, free_rx) = rtrb::RingBuffer::<Box<FrameSlot>>::new(FRAME_SLOTS);
        let (samples_tx, samples_rx) = resident_queue(
            SAMPLE_QUEUE,
            (
                0,
                OrientationSample {
                    acquired: HostTime::from_nanos(0),
                    q_gs: UnitQuaternion::identity(),
                },
            ),
        );
        let (mut threads, back, igtl) = start_back(&config, &counters, sensor_stats, shutdown)?;
        let (images, igtl) = igtl.map_or((None, None), |f| (Some(f.images), Some(f.thread)));
        let (rf_inbox_tx, rf_inbox) = rtrb::RingBuffer::new(1);
        let (journal_inbox_tx, journal_inbox) = rtrb::RingBuffer::new(1);
        let track = {
            let (config, counters, shutdown) = (config.clone(), counters.clone(), shutdown.clone());
            stage(
                "track",
                config.realtime_priority,
                shutdown.clone(),
                move || {
                    let _finished = SetOnDrop(&counters.tracking_finished);
                    track_stage(
                        &config,
                        TrackQueues {
                            frames: frames_rx,
                            free: free_tx,
                            samples: samples_rx,
                            back,
                        },
                        journal_inbox,
                        images,
                        &counters,
                        &shutdown,
                    );
                    Ok(())
                },
            )?
        };
        let rf = {
            let (config, counters, shutdown) = (config.clone(), counters.clone(), shutdown.clone());
            let consumer = track.thread().clone();
            stage(
                "rf",
                config.realtime_priority,
                shutdown.clone(),
                move || {
                    rf_stage_thread(
                        &config, frames_tx, free_rx, consumer, rf_inbox, &counters, &shutdown,
                    )
                },
            )?
        };
        let sink = SampleSink {
            queue: samples_tx,
            next: 0,
            consumer: track.thread().clone(),
            counters: counters.clone(),
        };
        threads.insert(0, ("track", track));
        threads.insert(0, ("rf", rf));
        Ok((
            Pipeline {
                counters,
                threads,
                igtl,
                inboxes: Some(TapInboxes {
                    rf: rf_inbox_tx,
                    journal: journal_inbox_tx,
                    stopping: false,
                }),
            },
            sink,
        ))
    }

    /// Starts the publishing and finishing stages with `front` on a thread of its own in place
    /// of the RF and tracking stages (a replay: [`super::replay`]). `front` ends the pipeline by
    /// returning: the shutdown is triggered then, and the other stages drain what it queued.
    pub(super) fn start_with_front(
        config: PipelineConfig,
        sensor_stats: watch::Receiver<DriverStats>,
        shutdown: &Shutdown,
        front: impl FnOnce(BackQueues, Option<ImageTap>, &Counters) -> Result<(), StageError>
            + Send
            + 'static,
    ) -> std::io::Result<Pipeline> {
        let counters = Arc::new(Counters::default());
        let (mut threads, back, igtl) = start_back(&config, &counters, sensor_stats, shutdown)?;
        let (images, igtl) = igtl.map_or((None, None), |f| (Some(f.images), Some(f.thread)));
        let replay = {
            let counters = counters.clone();
            stage("replay", None, shutdown.clone(), move || {
                let _finished = SetOnDrop(&counters.tracking_finished);
                front(back, images, &counters)
            })?
        };
        threads.insert(0, ("replay", replay));
        Ok(Pipeline {
            counters,
            threads,
            igtl,
            inboxes: None,
        })
    }

    /// Hands a recording's taps to the RF and tracking stages; the tracking stage restarts
    /// and begins its journal at the first frame the RF capture holds (docs/recording.md).
    /// Given back when the stages have not yet taken the last ones handed to them.
    pub fn record(&mut self, taps: Box<RecordTaps>) -> Result<(), Box<RecordTaps>> {
        let Some(inboxes) = self.inboxes.as_mut() else {
            return Err(taps);
        };
        if inboxes.rf.slots() == 0 || inboxes.journal.slots() == 0 || inboxes.stopping {
            return Err(taps);
        }
        let RecordTaps { rf, journal } = *taps;
        let _ = inboxes.rf.push(Some(rf));
        let _ = inboxes.journal.push(Some(journal));
        Ok(())
    }

    /// Takes a recording's taps back: the journal's first (the tracking stage restarts as it
    /// lets go), then, once it has, the RF stage's — so that every frame journaled is in the
    /// RF capture. Call until it returns true.
    pub fn stop_recording(&mut self) -> bool {
        let Some(inboxes) = self.inboxes.as_mut() else {
            return true;
        };
        if inboxes.journal.slots() == 0 || inboxes.rf.slots() == 0 {
            return false;
        }
        match inboxes.stopping {
            false => {
                let _ = inboxes.journal.push(None);
                inboxes.stopping = true;
                false
            }
            true => {
                let _ = inboxes.rf.push(None);
                inboxes.stopping = false;
                true
            }
        }
    }

    /// True when the stages have taken the taps last handed to them.
    pub fn taps_taken(&self) -> bool {
        self.inboxes
            .as_ref()
            .is_none_or(|i| i.rf.slots() == 1 && i.journal.slots() == 1)
    }

    /// Joins every stage (the shutdown must be triggered); the first error, if any.
    pub fn finish(self) -> Result<(), StageError> {
        let mut result = Ok(());
        if let Some(igtl) = self.igtl {
            if igtl.join().is_err() {
                tracing::error!("the OpenIGTLink server's thread panicked");
            }
        }
        for (name, handle) in self.threads {
            let r = handle.join().unwrap_or(Err(StageError::Panicked(name)));
            if let Err(e) = r {
                tracing::error!(stage = name, %e, "stage failed");
                if result.is_ok() {
                    result = Err(e);
                }
            }
        }
        result
    }
}

type StageThreads = Vec<(&'static str, JoinHandle<Result<(), StageError>>)>;

/// The publishing and finishing stages, and the tracking stage's queues to them.
fn start_back(
    config: &PipelineConfig,
    counters: &Arc<Counters>,
    sensor_stats: watch::Receiver<DriverStats>,
    shutdown: &Shutdown,
) -> std::io::Result<(StageThreads, BackQueues, Option<IgtlFront>)> {
    let igtl = config
        .igtl
        .as_ref()
        .map(|c| igtl_server::start(c, counters.clone(), shutdown))
        .transpose()?;
    let (pose_tap, igtl) = match igtl {
        Some(s) => (
            Some(s.poses),
            Some(IgtlFront {
                images: s.images,
                thread: s.thread,
            }),
        ),
        None => (None, None),
    };
    let (poses_tx, poses_rx) = resident_queue(POSE_QUEUE, PoseSample::default());
    let (requests_tx, requests_rx) = rtrb::RingBuffer::new(16);
    let (finals_tx, finals_rx) = resident_queue(POSE_QUEUE, PoseSample::default());
    let (closed_tx, closed_rx) = rtrb::RingBuffer::new(CLOSED_QUEUE);
    let (recycled_tx, recycled_rx) = rtrb::RingBuffer::new(CLOSED_QUEUE + 2);
    let publish = {
        let (config, counters, shutdown) = (config.clone(), counters.clone(), shutdown.clone());
        stage(
            "publish",
            config.realtime_priority,
            shutdown.clone(),
            move || {
                let _finished = SetOnDrop(&counters.publishing_finished);
                publish_stage(
                    &config,
                    [poses_rx, finals_rx],
                    pose_tap,
                    requests_tx,
                    sensor_stats,
                    &counters,
                    &shutdown,
                )
            },
        )?
    };
    let finish = {
        let (counters, shutdown) = (counters.clone(), shutdown.clone());
        let publisher = publish.thread().clone();
        let instrument = config.instrument;
        stage("finish", None, shutdown.clone(), move || {
            let _finished = SetOnDrop(&counters.finishing_finished);
            finish_stage(
                closed_rx,
                recycled_tx,
                finals_tx,
                publisher,
                instrument,
                &counters,
                &shutdown,
            );
            Ok(())
        })?
    };
    let back = BackQueues {
        poses: poses_tx,
        requests: requests_rx,
        closed: closed_tx,
        recycled: recycled_rx,
        publisher: publish.thread().clone(),
        finisher: finish.thread().clone(),
    };
    Ok((vec![("finish", finish), ("publish", publish)], back, igtl))
}

/// The OpenIGTLink server as the front of the pipeline sees it: the tap for each tracked
/// frame's envelope, and the server's thread.
pub(super) struct IgtlFront {
    pub(super) images: ImageTap,
    thread: JoinHandle<()>,
}

/// A queue of `capacity` whose every slot has been written once (a burst that fills it further
/// than before touches no new page: the pose queues are 750 kB each, and a sweep's final
/// revisions come at once).
fn resident_queue<T: Copy>(capacity: usize, fill: T) -> (rtrb::Producer<T>, rtrb::Consumer<T>) {
    let (mut tx, mut rx) = rtrb::RingBuffer::new(capacity);
    while tx.push(fill).is_ok() {}
    while rx.pop().is_ok() {}
    (tx, rx)
}

/// Sets its flag when dropped (a stage's end, however it ends).
struct SetOnDrop<'a>(&'a std::sync::atomic::AtomicBool);

impl Drop for SetOnDrop<'_> {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Release);
    }
}

/// A stage on a named thread: its end — an error or a panic — triggers the shutdown. With a
/// `realtime` priority the thread runs at `SCHED_FIFO` (a frame-path stage; see
/// [`PipelineConfig::realtime_priority`]).
fn stage(
    name: &'static str,
    realtime: Option<u8>,
    shutdown: Shutdown,
    body: impl FnOnce() -> Result<(), StageError> + Send + 'static,
) -> std::io::Result<JoinHandle<Result<(), StageError>>> {
    std::thread::Builder::new()
        .name(name.into())
        .spawn(move || {
            struct OnExit(Shutdown);
            impl Drop for OnExit {
                fn drop(&mut self) {
                    self.0.trigger();
                }
            }
            let _on_exit = OnExit(shutdown);
            if let Some(priority) = realtime {
                run_at_fifo(name, priority);
            }
            body()
        })
}

/// This thread to `SCHED_FIFO` at `priority`; when the process may not (no `CAP_SYS_NICE`), a
/// warning and the normal policy: the daemon works, with a longer latency tail.
fn run_at_fifo(name: &str, priority: u8) {
    use thread_priority::unix::{
        set_thread_priority_and_policy, thread_native_id, RealtimeThreadSchedulePolicy,
        ThreadSchedulePolicy,
    };
    use thread_priority::{ThreadPriority, ThreadPriorityValue};
    let result = ThreadPriorityValue::try_from(priority)
        .map_err(|e| e.to_string())
        .and_then(|value| {
            set_thread_priority_and_policy(
                thread_native_id(),
                ThreadPriority::Crossplatform(value),
                ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
            )
            .map_err(|e| format!("{e:?}"))
        });
    match result {
        Ok(()) => tracing::info!(thread = name, priority, "SCHED_FIFO"),
        Err(error) => tracing::warn!(
            thread = name,
            priority,
            error,
            "realtime.priority: SCHED_FIFO refused (needs CAP_SYS_NICE); the normal policy kept"
        ),
    }
}

/// The RF stage: ring → envelope → a free slot → the tracking stage; envelopes published too.
fn rf_stage_thread(
    config: &PipelineConfig,
    mut frames: rtrb::Producer<Box<FrameSlot>>,
    mut free: rtrb::Consumer<Box<FrameSlot>>,
    consumer: Thread,
    mut inbox: rtrb::Consumer<Option<RfTap>>,
    counters: &Counters,
    shutdown: &Shutdown,
) -> Result<(), StageError> {
    let node = publish::node("freehand-rf")?;
    let mut envelope_publisher: Option<EnvelopePublisher> = None;
    // The envelope geometry the pool was made for, and its slots not in the queues.
    let mut pool_for: Option<EnvelopeGeometry> = None;
    let mut spare: Vec<Box<FrameSlot>> = Vec::with_capacity(FRAME_SLOTS);
    let mut dropped_before = false;
    let mut publish_error = None;
    let mut tap: Option<RfTap> = None;
    let stats = run_rf_stage(
        &config.ring,
        &config.envelope,
        shutdown.flag(),
        &counters.turns[0],
        &counters.digitiser_state,
        config.instrument,
        |event| {
            // A recording's tap comes or goes.
            if let Ok(t) = inbox.pop() {
                tap = t;
            }
            let (rf, envelope, acquired, stats) = match event {
                RfEvent::Idle => return,
                RfEvent::Reattached { at, epoch } => {
                    if let Some(t) = tap.as_mut() {
                        t.reattached(at, epoch);
                    }
                    return;
                }
                RfEvent::Frame {
                    rf,
                    envelope,
                    acquired,
                    stats,
                } => (rf, envelope, acquired, stats),
            };
            if let Some(t) = tap.as_mut() {
                t.frame(rf, stats.frames - 1);
            }
            counters.rf_frames.store(stats.frames, Ordering::Relaxed);
            counters.rf_lost.store(stats.lost, Ordering::Relaxed);
            counters.rf_torn.store(stats.torn, Ordering::Relaxed);
            counters
                .rf_reattached
                .store(stats.reattached, Ordering::Relaxed);
            if config.publish_envelopes && publish_error.is_none() {
                let len = envelope.data.len();
                if envelope_publisher.as_ref().is_none_or(|p| p.len() != len) {
                    envelope_publisher = None;
                    match EnvelopePublisher::create(&node, &config.names, len) {
                        Ok(p) => envelope_publisher = Some(p),
                        Err(e) => publish_error = Some(e),
                    }
                }
                if let Some(p) = &envelope_publisher {
                    let g = envelope.geometry;
                    let header = EnvelopeHeader {
                        frame: envelope.frame_number,
                        acquired_ns: acquired.as_nanos(),
                        vectors: g.vectors,
                        samples: g.samples,
                        vector_pitch_mm: g.vector_pitch_mm,
                        sample_spacing_mm: g.axial_spacing_mm,
                    };
                    match p.send(header, &envelope.data) {
                        Ok(()) => add(&counters.envelopes_published),
                        Err(e) => publish_error = Some(e),
                    }
                }
            }
            // The pool is made whole at the first frame of a geometry (resident from then on:
            // a backlog later touches no new memory).
            if pool_for != Some(envelope.geometry) {
                spare.clear();
                spare.extend((0..FRAME_SLOTS).map(|_| new_slot(envelope)));
                pool_for = Some(envelope.geometry);
            }
            // A free slot of this geometry (one of another comes back after a geometry change:
            // it is replaced).
            let slot = match free.pop() {
                Ok(slot) if slot.envelope.geometry == envelope.geometry => Some(slot),
                Ok(_) => Some(new_slot(envelope)),
                Err(_) => spare.pop(),
            };
            match slot {
                Some(mut slot) => {
                    std::mem::swap(&mut slot.envelope, envelope);
                    slot.acquired = acquired;
                    slot.dropped_before = std::mem::take(&mut dropped_before);
                    slot.seq = stats.frames - 1;
                    if let Err(rtrb::PushError::Full(slot)) = frames.push(slot) {
                        // Cannot happen (the pool is the queue's size), but never block.
                        spare.push(slot);
                        add(&counters.rf_dropped);
                        dropped_before = true;
                    }
                    consumer.unpark();
                }
                None => {
                    add(&counters.rf_dropped);
                    dropped_before = true;
                }
            }
        },
    )?;
    tracing::info!(
        frames = stats.frames,
        lost = stats.lost,
        torn = stats.torn,
        "RF stage stopped"
    );
    match publish_error {
        Some(e) => Err(e.into()),
        None => Ok(()),
    }
}

fn new_slot(like: &EnvelopeFrame) -> Box<FrameSlot> {
    Box::new(FrameSlot {
        envelope: like.clone(),
        acquired: HostTime::from_nanos(0),
        dropped_before: false,
        seq: 0,
    })
}

struct TrackQueues {
    frames: rtrb::Consumer<Box<FrameSlot>>,
    free: rtrb::Producer<Box<FrameSlot>>,
    samples: rtrb::Consumer<(u64, OrientationSample)>,
    back: BackQueues,
}

/// The tracking stage's side of the publishing and finishing stages: the queues its output goes
/// to, the threads it wakes, requests in and finished sweeps back.
pub(super) struct BackQueues {
    pub(super) poses: rtrb::Producer<PoseSample>,
    pub(super) requests: rtrb::Consumer<Request>,
    pub(super) closed: rtrb::Producer<ClosedSweep>,
    pub(super) recycled: rtrb::Consumer<ClosedSweep>,
    pub(super) publisher: Thread,
    pub(super) finisher: Thread,
}

/// The live tracking stage's output: a full pose queue drops the newest pose and counts it (the
/// frame path never waits); a closed sweep the finish thread cannot take is given back.
struct LiveSink<'a> {
    poses: &'a mut rtrb::Producer<PoseSample>,
    closed: &'a mut rtrb::Producer<ClosedSweep>,
    publisher: &'a Thread,
    finisher: &'a Thread,
    counters: &'a Counters,
}

impl TrackSink for LiveSink<'_> {
    fn pose(&mut self, update: &PoseUpdate) {
        if self.poses.push(pose_sample(update)).is_err() {
            add(&self.counters.poses_dropped);
        }
        self.publisher.unpark();
    }

    fn finish(&mut self, closed: ClosedSweep) -> Result<(), ClosedSweep> {
        let pushed = self
            .closed
            .push(closed)
            .map_err(|rtrb::PushError::Full(c)| c);
        self.finisher.unpark();
        pushed
    }
}

/// The tracking stage: align, track, correct ([`TrackCore`]); poses to the publisher, closed
/// sweeps to the finish thread once their frames' orientations are refined. With a journal,
/// every step that changed its state goes to the recorder.
fn track_stage(
    config: &PipelineConfig,
    mut q: TrackQueues,
    mut inbox: rtrb::Consumer<Option<JournalTap>>,
    mut images: Option<ImageTap>,
    counters: &Counters,
    shutdown: &Shutdown,
) {
    let mut core = TrackCore::new(config);
    let mut journal: Option<JournalTap> = None;
    // A recording's journal waiting for its first frame.
    let mut starting: Option<JournalTap> = None;
    /// Everything so far final, a fresh core numbering its sweeps on.
    fn restart(core: &mut TrackCore, config: &PipelineConfig, sink: &mut LiveSink<'_>) {
        let first_sweep = core.sweep().0;
        core.finish(sink);
        *core = TrackCore::new(config);
        core.number_sweeps_from(first_sweep);
    }
    let b = &mut q.back;
    let mut sink = LiveSink {
        poses: &mut b.poses,
        closed: &mut b.closed,
        publisher: &b.publisher,
        finisher: &b.finisher,
        counters,
    };
    fn note(journal: &mut Option<JournalTap>, step: Step) {
        if let Some(j) = journal.as_mut() {
            j.push(step);
        }
    }
    while !shutdown.is_triggered() {
        add(&counters.turns[1]);
        instrumented(config.instrument, "track", || {
            // A recording starts or stops: tracking restarts with it (everything so far gets
            // its final revision; a fresh core, numbering sweeps on), so that the recording is a
            // whole its replay begins and ends as this stage did. The one place this stage
            // allocates after warm-up: a new core, once per recording.
            // A recording's journal begins at the first frame its RF capture holds (frames read
            // before are in the queue still); it ends at once (the RF capture ends after it).
            match inbox.pop() {
                Ok(Some(tap)) => starting = Some(tap),
                Ok(None) => {
                    starting = None;
                    if journal.take().is_some() {
                        restart(&mut core, config, &mut sink);
                    }
                }
                Err(_) => {}
            }
            let first_recorded = starting.as_ref().and_then(|t| t.first_frame());
            let next = q.frames.peek().ok().map(|slot| slot.seq);
            if let (Some(first), Some(next)) = (first_recorded, next) {
                if next >= first {
                    restart(&mut core, config, &mut sink);
                    journal = starting.take();
                    let first_sweep = core.sweep().0;
                    note(&mut journal, Step::Begin { first_sweep });
                }
            }
            while let Ok(request) = b.requests.pop() {
                note(&mut journal, Step::Request(request));
                core.request(request, &mut sink);
            }
            while let Ok((seq, sample)) = q.samples.pop() {
                note(&mut journal, Step::Sample { seq, sample });
                core.sample(sample);
            }
            let now = HostTime::now();
            if core.settle(now, &mut sink, counters) {
                note(&mut journal, Step::Settle { now });
            }
            while let Ok(c) = b.recycled.pop() {
                core.recycle(c);
            }
            // Behind: the oldest frames go back to the pool.
            while q.frames.slots() > MAX_FRAME_BACKLOG {
                match q.frames.pop() {
                    Ok(slot) => {
                        note(&mut journal, Step::Skip { seq: slot.seq });
                        core.skip(counters);
                        let _ = q.free.push(slot);
                    }
                    Err(_) => break,
                }
            }
            let Ok(slot) = q.frames.peek() else {
                std::thread::park_timeout(IDLE);
                return;
            };
            let aligned = match core.decide(slot.acquired, now) {
                Decision::Ready(a) => a,
                Decision::WaitUntil(deadline) => {
                    let wait = deadline.saturating_duration_since(HostTime::now());
                    std::thread::park_timeout(wait.min(IDLE));
                    return;
                }
            };
            let slot = q.frames.pop().expect("peeked");
            note(
                &mut journal,
                Step::Frame {
                    seq: slot.seq,
                    acquired: slot.acquired,
                    now,
                    dropped_before: slot.dropped_before,
                },
            );
            // The OpenIGTLink server gets the envelope before the frame's pose exists.
            if let Some(t) = images.as_mut() {
                t.frame(&slot.envelope, slot.acquired);
            }
            core.frame(&slot, aligned, &mut sink, counters);
            let _ = q.free.push(slot);
        });
    }
    core.finish(&mut sink);
    b.publisher.unpark();
}

/// The finish thread: the final revision of each closed sweep (the fit over all of it) to the
/// publisher, waiting for room rather than dropping (it is off the frame path); the sweep's
/// buffers back to the tracking stage.
fn finish_stage(
    mut closed: rtrb::Consumer<ClosedSweep>,
    mut recycled: rtrb::Producer<ClosedSweep>,
    mut poses: rtrb::Producer<PoseSample>,
    publisher: Thread,
    instrument: Option<Instrument>,
    counters: &Counters,
    shutdown: &Shutdown,
) {
    // Background work: it runs only when no frame-path thread wants the CPU (SCHED_IDLE), so a
    // sweep's final fit never delays a frame on a busy machine.
    use thread_priority::unix::{
        set_thread_priority_and_policy, thread_native_id, NormalThreadSchedulePolicy,
        ThreadSchedulePolicy,
    };
    if let Err(e) = set_thread_priority_and_policy(
        thread_native_id(),
        thread_priority::ThreadPriority::Min,
        ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Idle),
    ) {
        tracing::warn!(error = ?e, "the finish thread keeps the normal scheduling policy");
    }
    loop {
        let done = shutdown.is_triggered() && counters.tracking_finished.load(Ordering::Acquire);
        instrumented(instrument, "finish", || {
            while let Ok(mut c) = closed.pop() {
                c.finish(&mut |u| {
                    let mut sample = pose_sample(u);
                    while let Err(rtrb::PushError::Full(back)) = poses.push(sample) {
                        sample = back;
                        publisher.unpark();
                        std::thread::park_timeout(Duration::from_millis(1));
                    }
                });
                publisher.unpark();
                let _ = recycled.push(c);
            }
        });
        if done && closed.is_empty() {
            break;
        }
        std::thread::park_timeout(IDLE);
    }
}

pub(super) fn pose_sample(u: &PoseUpdate) -> PoseSample {
    let (sensorless_translation_mm, sensorless_rotation_wxyz) = to_wire(&u.sensorless);
    let (corrected_translation_mm, corrected_rotation_wxyz) = to_wire(&u.corrected);
    PoseSample {
        frame: u.frame,
        acquired_ns: u.acquired.as_nanos(),
        published_ns: 0,
        revision: u.revision,
        sweep: u.sweep,
        flags: u.flags,
        reserved: 0,
        sensorless_translation_mm,
        sensorless_rotation_wxyz,
        corrected_translation_mm,
        corrected_rotation_wxyz,
        elevation_sd_mm: u.elevation_sd_mm,
        tilt_sd_rad: u.tilt_sd_rad,
        yaw_sd_rad: u.yaw_sd_rad,
        quality: u.quality,
    }
}

/// The publishing stage: poses as they come, the status once a second and on a change of state,
/// control requests to the tracking stage.
fn publish_stage(
    config: &PipelineConfig,
    mut poses: [rtrb::Consumer<PoseSample>; 2],
    mut igtl: Option<PoseTap>,
    mut requests: rtrb::Producer<Request>,
    sensor_stats: watch::Receiver<DriverStats>,
    counters: &Counters,
    shutdown: &Shutdown,
) -> Result<(), StageError> {
    let node = publish::node("freehand-publish")?;
    let pose_publisher = PosePublisher::create_pose(&node, &config.names)?;
    let status_publisher = StatusPublisher::create_status(&node, &config.names)?;
    let control = ControlListener::create(&node, &config.names)?;
    counters.publishing.store(true, Ordering::Release);
    let started = HostTime::now();
    let mut last_status: Option<(HostTime, (u32, u32, u32, u32))> = None;
    loop {
        add(&counters.turns[2]);
        // Stop once the tracking and finish stages have queued their last poses.
        let stopping =
            shutdown.is_triggered() && counters.finishing_finished.load(Ordering::Acquire);
        let result = instrumented(
            config.instrument,
            "publish",
            || -> Result<(), StageError> {
                // Every first pose at once; a sweep's final revisions (up to 1800 at a time) a
                // few between looks at them, so that no frame waits for the whole burst.
                let [live, finals] = &mut poses;
                let mut send = |mut p: PoseSample| -> Result<(), StageError> {
                    p.published_ns = HostTime::now().as_nanos();
                    pose_publisher.send(&p)?;
                    add(&counters.poses_published);
                    if let Some(t) = igtl.as_mut() {
                        t.sent(&p);
                    }
                    Ok(())
                };
                loop {
                    while let Ok(p) = live.pop() {
                        send(p)?;
                    }
                    for _ in 0..FINALS_PER_TURN {
                        match finals.pop() {
                            Ok(p) => send(p)?,
                            Err(_) => break,
                        }
                    }
                    if finals.is_empty() {
                        break;
                    }
                }
                if stopping {
                    return Ok(());
                }
                control.poll(|id| match Request::from_event_id(id) {
                    None if id == control::START_RECORDING => counters
                        .record_request
                        .store(RECORD_START, Ordering::Relaxed),
                    None if id == control::STOP_RECORDING => counters
                        .record_request
                        .store(RECORD_STOP, Ordering::Relaxed),
                    Some(r) => {
                        let _ = requests.push(r);
                    }
                    None => tracing::warn!(event_id = id, "unknown control request"),
                })?;
                let now = HostTime::now();
                let states = (
                    counters.digitiser_state.load(Ordering::Relaxed),
                    counters.sensor_state.load(Ordering::Relaxed),
                    counters.sweep.load(Ordering::Relaxed),
                    counters.in_sweep.load(Ordering::Relaxed),
                );
                let due = last_status.is_none_or(|(at, s)| {
                    s != states || now.saturating_duration_since(at) >= Duration::from_secs(1)
                });
                if due {
                    let s = *sensor_stats.borrow();
                    status_publisher.send(&status(config, counters, &s, started, now))?;
                    add(&counters.statuses_published);
                    last_status = Some((now, states));
                }
                Ok(())
            },
        );
        result?;
        if stopping {
            break;
        }
        std::thread::park_timeout(Duration::from_millis(5));
    }
    Ok(())
}

fn status(
    config: &PipelineConfig,
    c: &Counters,
    sensor: &DriverStats,
    started: HostTime,
    now: HostTime,
) -> Status {
    let r_sb = config.r_sb.map_or([0.0; 4], |q| {
        let q = q.quaternion();
        [q.w, q.i, q.j, q.k]
    });
    Status {
        published_ns: now.as_nanos(),
        uptime_ns: now.saturating_duration_since(started).as_nanos() as u64,
        rf_frames: get(&c.rf_frames),
        rf_lost: get(&c.rf_lost),
        rf_torn: get(&c.rf_torn),
        rf_reattached: get(&c.rf_reattached),
        rf_dropped: get(&c.rf_dropped),
        sensor_samples: sensor.session.samples,
        sensor_dropped: sensor.session.dropped_samples,
        sensor_checksum_errors: sensor.session.decoder.checksum_errors,
        sensor_gaps: sensor.session.gaps,
        sensor_link_losses: sensor.link_losses,
        sensor_queue_dropped: get(&c.sensor_queue_dropped),
        tracked: get(&c.tracked),
        orientation_interpolated: get(&c.orientation_interpolated),
        orientation_extrapolated: get(&c.orientation_extrapolated),
        orientation_missing: get(&c.orientation_missing),
        sensorless_lost: get(&c.sensorless_lost),
        poses_published: get(&c.poses_published),
        poses_dropped: get(&c.poses_dropped),
        envelopes_published: get(&c.envelopes_published),
        digitiser_state: c.digitiser_state.load(Ordering::Relaxed),
        sensor_state: c.sensor_state.load(Ordering::Relaxed),
        sweep: c.sweep.load(Ordering::Relaxed),
        in_sweep: c.in_sweep.load(Ordering::Relaxed),
        calibrated: config.r_sb.is_some() as u32,
        reserved: 0,
        r_sb_wxyz: r_sb,
        sensor_offset_s: config.sensor_offset_s,
        sensor_clock_ppm: sensor.clock_rate_error_ppm.unwrap_or(f64::NAN),
    }
}
