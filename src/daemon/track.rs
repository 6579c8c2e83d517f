//! The tracking stage's logic without its I/O: what it does with each of its inputs — a control
//! request, an MT9-B sample, a look at the clock, a frame skipped or tracked — with the time
//! given as an argument, never read. The live stage ([`super::pipeline`]) calls it from its
//! queues and the clock; a replay ([`super::replay`]) makes the same calls from a recording's
//! journal, so that it takes exactly the live decisions and publishes the same poses.
//!
//! Every call that changes the stage's state is a [`Step`]; the live stage hands each one to
//! the recorder when it records ([`super::record`]).

use super::pipeline::{Counters, FrameSlot, OrientationSample, PipelineConfig, Request};
use crate::align::{Aligned, Aligner, Decision};
use crate::hybrid::{ClosedSweep, FrameInput, HybridConfig, HybridTracker, Output, PoseUpdate};
use crate::publish::flags;
use crate::signal::EnvelopeGeometry;
use freehand_clock::HostTime;
use nalgebra::{UnitQuaternion, Vector3};
use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// Closed sweeps held until their frames' orientations are refined (a sweep ends by a held
/// probe, a length or a request: two within the refinement window are already a flood of
/// requests; a third finishes the oldest here).
pub const CLOSING: usize = 2;
/// Closed sweeps with the finish thread at most: queued, being finished, or finished and on
/// their way back. More, and the tracking stage finishes the sweep itself.
pub const WITH_FINISHER: usize = 3;
/// Frames whose orientation waits for its refinement (2 s at 30 frames/s).
const REFINE_QUEUE: usize = 64;

/// One call into the tracking stage, as the journal records it: with its values, but for a
/// frame's pixels, which the recording's RF capture holds (the frame is named by its sequence
/// number: the n-th frame the RF stage read).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Step {
    /// A control request.
    Request(Request),
    /// The stage (re)started: a fresh core, its sweeps numbered on from `first_sweep` (a
    /// recording's first step).
    Begin { first_sweep: u32 },
    /// An MT9-B sample went to the aligner (`seq`: the n-th the driver gave).
    Sample { seq: u64, sample: OrientationSample },
    /// At `now`, frames' refinements fell due (or were given up).
    Settle { now: HostTime },
    /// Frame `seq` was skipped: the stage was behind.
    Skip { seq: u64 },
    /// Frame `seq`, acquired at `acquired`, was tracked at `now`; frames were dropped before it
    /// reached the stage.
    Frame {
        seq: u64,
        acquired: HostTime,
        now: HostTime,
        dropped_before: bool,
    },
}

/// Where the stage's output goes.
pub trait TrackSink {
    /// A pose to publish (a first pose or a revision).
    fn pose(&mut self, update: &PoseUpdate);
    /// A closed sweep whose frames are all refined, for the finish thread; given back when
    /// that cannot take it now (it is then finished here).
    fn finish(&mut self, closed: ClosedSweep) -> Result<(), ClosedSweep>;
}

fn add(counter: &AtomicU64) {
    counter.fetch_add(1, Ordering::Relaxed);
}

/// The tracking stage's state: the aligner, the hybrid tracker, the frames waiting for their
/// orientation's refinement and the sweeps waiting to be finished.
pub struct TrackCore {
    config: PipelineConfig,
    aligner: Aligner<UnitQuaternion<f64>>,
    hybrid: Option<HybridTracker>,
    /// The envelope geometry `hybrid` tracks: another (a restarted producer with another probe
    /// or depth) ends the sweep and starts tracking afresh.
    tracked_geometry: Option<EnvelopeGeometry>,
    /// Frames published with an extrapolated orientation: (frame number, acquisition time).
    to_refine: VecDeque<(u64, HostTime)>,
    /// A frame's refinement is given up when the sensor has said nothing about it by then.
    give_up: Duration,
    closing: VecDeque<ClosedSweep>,
    /// Closed sweeps finished here because `closing` was full, their buffers to go back to the
    /// tracker once the call that ended them returns.
    finished_here: Vec<ClosedSweep>,
    /// Closed sweeps handed to the finish thread and not yet back.
    with_finisher: usize,
    skipped: bool,
    early_start: bool,
    /// Sweeps before this core's (a core restarted for a recording numbers on).
    first_sweep: u32,
}

/// The hybrid tracker's output: poses to the sink, closed sweeps to `closing`; `lost` set by a
/// first pose the images lost.
fn emitter<'a, S: TrackSink>(
    sink: &'a mut S,
    closing: &'a mut VecDeque<ClosedSweep>,
    finished_here: &'a mut Vec<ClosedSweep>,
    lost: &'a mut bool,
) -> impl FnMut(Output<'_>) + 'a {
    move |o| match o {
        Output::Pose(u) => {
            *lost |= u.revision == 0 && u.flags & flags::SENSORLESS_LOST != 0;
            sink.pose(u);
        }
        Output::SweepEnded(closed) => {
            if closing.len() == closing.capacity() {
                // Sweeps ending faster than their frames are refined (requests): the oldest is
                // final as it is, and its buffers go back to the tracker after this call.
                let mut oldest = closing.pop_front().expect("full");
                oldest.finish(&mut |u| sink.pose(u));
                // One call ends one sweep (room for a second: a new geometry's reset).
                if finished_here.len() < finished_here.capacity() {
                    finished_here.push(oldest);
                }
            }
            closing.push_back(closed);
        }
    }
}

impl TrackCore {
    pub fn new(config: &PipelineConfig) -> TrackCore {
        let a = config.align;
        TrackCore {
            config: config.clone(),
            aligner: Aligner::new(config.align),
            hybrid: None,
            tracked_geometry: None,
            to_refine: VecDeque::with_capacity(REFINE_QUEUE),
            give_up: a.missing_after + a.smoothing + a.offset,
            closing: VecDeque::with_capacity(CLOSING),
            finished_here: Vec::with_capacity(2),
            with_finisher: 0,
            skipped: false,
            early_start: false,
            first_sweep: 0,
        }
    }

    /// Numbers this core's sweeps on from `first_sweep` (before its first frame).
    pub fn number_sweeps_from(&mut self, first_sweep: u32) {
        self.first_sweep = first_sweep;
    }

    /// The current sweep's number (0 before the first) and whether it is on.
    pub fn sweep(&self) -> (u32, bool) {
        self.hybrid
            .as_ref()
            .map_or((self.first_sweep, false), |h| h.sweep())
    }

    pub fn request(&mut self, request: Request, sink: &mut impl TrackSink) {
        tracing::info!(?request, "control request");
        let mut lost = false;
        let mut out = emitter(sink, &mut self.closing, &mut self.finished_here, &mut lost);
        match self.hybrid.as_mut() {
            Some(h) => match request {
                Request::StartSweep => h.request_start(&mut out),
                Request::EndSweep => h.request_end(&mut out),
                Request::Reset => h.reset(&mut out),
            },
            // Before the first frame: a start waits for it; an end or a reset undoes it.
            None => self.early_start = request == Request::StartSweep,
        }
        drop(out);
        self.keep_finished_here();
        if request == Request::Reset {
            self.aligner.clear();
            self.to_refine.clear();
        }
    }

    pub fn sample(&mut self, s: OrientationSample) {
        self.aligner.push(s.acquired, s.q_gs);
    }

    /// At `now`: the frames whose samples have come get their refined orientation (those the
    /// sensor said nothing about in time are given up), and the closed sweeps whose frames are
    /// all refined go to the finish thread. True when the state changed (a frame's refinement
    /// taken or given up, a sweep gone to be finished): the journal records the call.
    pub fn settle(
        &mut self,
        now: HostTime,
        sink: &mut impl TrackSink,
        counters: &Counters,
    ) -> bool {
        let mut changed = false;
        while let Some(&(frame, acquired)) = self.to_refine.front() {
            match self.aligner.refined(acquired) {
                Some(q_gs) => {
                    let closing = self.closing.make_contiguous();
                    let refined = self
                        .hybrid
                        .as_mut()
                        .is_some_and(|h| h.refine(frame, q_gs, closing));
                    if refined {
                        add(&counters.orientation_refined);
                    }
                }
                None if now.saturating_duration_since(acquired) > self.give_up => {}
                None => break,
            }
            self.to_refine.pop_front();
            changed = true;
        }
        // A closed sweep whose frames are all refined goes to the finish thread.
        while let Some(c) = self.closing.front() {
            let waiting = self
                .to_refine
                .front()
                .is_some_and(|&(f, _)| c.last_frame().is_some_and(|last| f <= last));
            if waiting {
                break;
            }
            let c = self.closing.pop_front().expect("a front");
            changed = true;
            // The finish thread takes at most `WITH_FINISHER` (a starved one — it runs at idle
            // priority — would otherwise hold every sweep's buffers, and the next sweeps' would
            // be made on the frame path); where the sweep is finished changes no pose.
            let handed = if self.with_finisher < WITH_FINISHER {
                sink.finish(c)
            } else {
                Err(c)
            };
            match handed {
                Ok(()) => self.with_finisher += 1,
                Err(mut c) => {
                    add(&counters.sweeps_finished_inline);
                    c.finish(&mut |u| sink.pose(u));
                    self.keep(c);
                }
            }
        }
        changed
    }

    /// A sweep the finish thread has finished, back: its buffers for a next sweep.
    pub fn recycle(&mut self, closed: ClosedSweep) {
        self.with_finisher = self.with_finisher.saturating_sub(1);
        self.keep(closed);
    }

    /// A finished sweep's buffers to the tracker, for a next sweep.
    fn keep(&mut self, closed: ClosedSweep) {
        if let Some(h) = self.hybrid.as_mut() {
            h.recycle(closed);
        }
    }

    /// The sweeps the last call's emitter finished, back to the tracker.
    fn keep_finished_here(&mut self) {
        while let Some(c) = self.finished_here.pop() {
            self.keep(c);
        }
    }

    /// A frame skipped because the stage is behind: the next one tracked says frames were
    /// dropped before it.
    pub fn skip(&mut self, counters: &Counters) {
        add(&counters.rf_dropped);
        self.skipped = true;
    }

    /// What to do with the frame acquired at `acquired`, at `now`: track it with its aligned
    /// orientation, or wait for the sensor's next sample.
    pub fn decide(&self, acquired: HostTime, now: HostTime) -> Decision<UnitQuaternion<f64>> {
        self.aligner.align(acquired, now)
    }

    /// Tracks a frame with the orientation [`TrackCore::decide`] gave it.
    pub fn frame(
        &mut self,
        slot: &FrameSlot,
        aligned: Aligned<UnitQuaternion<f64>>,
        sink: &mut impl TrackSink,
        counters: &Counters,
    ) {
        match aligned {
            Aligned::Interpolated(_) => add(&counters.orientation_interpolated),
            Aligned::Extrapolated(_) => add(&counters.orientation_extrapolated),
            Aligned::Missing => add(&counters.orientation_missing),
        }
        let envelope = &slot.envelope;
        let mut lost = false;
        let mut out = emitter(sink, &mut self.closing, &mut self.finished_here, &mut lost);
        if self
            .tracked_geometry
            .is_some_and(|g| g != envelope.geometry)
        {
            if let Some(mut h) = self.hybrid.take() {
                tracing::info!(geometry = ?envelope.geometry, "the frames' geometry changed: the sweep ends, tracking starts afresh");
                h.reset(&mut out);
            }
        }
        self.tracked_geometry = Some(envelope.geometry);
        let config = &self.config;
        let h = self.hybrid.get_or_insert_with(|| {
            let g = envelope.geometry;
            let centre = Vector3::new(
                (g.vectors - 1) as f64 * g.vector_pitch_mm / 2.0,
                (g.samples - 1) as f64 * g.axial_spacing_mm / 2.0,
                0.0,
            );
            HybridTracker::new(
                HybridConfig {
                    centre,
                    r_sb: config.r_sb,
                    sweep: config.tracking.sweep(),
                    max_segment_frames: config.tracking.max_sweep_frames,
                    references: config.tracking.references.clone(),
                    grid: Default::default(),
                    speed_range_mm_s: config.tracking.speed_range_mm_s,
                    // Closing, with the finish thread, or finished here and not yet back (one
                    // call ends one sweep: a frame's, a request's).
                    closed_sweeps_held: CLOSING + WITH_FINISHER + 1,
                },
                config.curves.clone(),
            )
            .numbering_sweeps_from(self.first_sweep)
        });
        if std::mem::take(&mut self.early_start) {
            h.request_start(&mut out);
        }
        h.push(
            FrameInput {
                envelope,
                acquired: slot.acquired,
                orientation: aligned,
                dropped_before: slot.dropped_before || std::mem::take(&mut self.skipped),
            },
            &mut out,
        );
        drop(out);
        if matches!(aligned, Aligned::Extrapolated(_)) {
            if self.to_refine.len() == self.to_refine.capacity() {
                self.to_refine.pop_front();
            }
            self.to_refine
                .push_back((envelope.frame_number, slot.acquired));
        }
        if lost {
            add(&counters.sensorless_lost);
        }
        let (sweep, on) = h.sweep();
        counters.sweep.store(sweep, Ordering::Relaxed);
        counters.in_sweep.store(on as u32, Ordering::Relaxed);
        add(&counters.tracked);
        self.keep_finished_here();
    }

    /// The stage stops: the frames not yet final get their final revision, here.
    pub fn finish(&mut self, sink: &mut impl TrackSink) {
        let mut lost = false;
        if let Some(h) = self.hybrid.as_mut() {
            h.reset(&mut emitter(
                sink,
                &mut self.closing,
                &mut self.finished_here,
                &mut lost,
            ));
        }
        while let Some(mut c) = self.closing.pop_front() {
            c.finish(&mut |u| sink.pose(u));
        }
    }
}
