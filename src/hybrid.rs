//! Hybrid tracking, frame by frame: the composition that the daemon's tracking stage runs and
//! that a replay or a test can drive the same way (sans-IO, deterministic).
//!
//! For each envelope frame with the MT9-B's orientation at its time (from [`crate::align`]):
//!
//! 1. the sensorless tracker, given the measured B-scan orientation M_f = R_GS · R_SB so that
//!    the RANSAC filter leaves out distance estimates inconsistent with it;
//! 2. sweep boundaries ([`crate::drift::sweep`]) from the tracked elevation, or requests;
//! 3. the incremental orientation-only correction ([`crate::drift::IncrementalOrientation`]) over
//!    the current *segment*: a sweep, with the frames of the speed window that started it, or the
//!    frames between sweeps;
//! 4. the MT9-B's heading checked against the images' own yaw ([`crate::drift::magnetic`]):
//!    while a magnetic disturbance lasts, the frames are flagged (`MAGNETIC_DISTURBANCE`) and
//!    their measured orientation goes into the correction with its heading repaired from the
//!    images (the frames since the disturbance began too, once it is seen: their final revision
//!    has the repair, their first pose had not);
//! 5. a [`PoseUpdate`] at once (revision 0), and when the segment ends, a [`ClosedSweep`] whose
//!    [`ClosedSweep::finish`] gives the final correction (revision 1) of every frame of it — on
//!    the caller's thread or another (the daemon's finishing thread), so that the fit over a long
//!    sweep never holds up the next frame.
//!
//! A frame's orientation may be refined after its first pose ([`HybridTracker::refine`]): when
//! the daemon publishes a frame with the orientation extrapolated (the sensor's samples after
//! it not come yet: `align.max_wait_ms = 0`, or late), the interpolated value, once they have
//! come, re-integrates the images' track from that frame on (the sensorless tracker filters its
//! pairs anew: [`SensorlessTracker::refine`]), and goes into the fit and the final revision.
//!
//! Poses are `recon_from_bscan`: the reconstruction frame has the MT9-B's global axes; each
//! segment's corrected poses start where the live path (revision 0) was when it began. Without a
//! measured orientation (sensor silent, no calibration) a frame adds nothing to the correction's
//! fit (flagged): its pose follows its neighbours' correction and the images' motion.
//!
//! Real-time clean: the segments' buffers are made at construction for the longest sweep and
//! go round (a closed sweep comes back by [`HybridTracker::recycle`]); after warm-up a push
//! allocates nothing (tested over the daemon's pipeline, `tests/no_allocation.rs`).

use crate::align::Aligned;
use crate::drift::magnetic::{repaired, HeadingConfig, HeadingMonitor};
use crate::drift::sweep::{SweepBoundaries, SweepConfig, SweepEvent};
use crate::drift::IncrementalOrientation;
use crate::publish::flags;
use crate::sensorless::{DecorrelationCurves, PatchGrid, SensorlessTracker};
use crate::signal::EnvelopeFrame;
use freehand_clock::HostTime;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use std::collections::VecDeque;

/// The tracking stage's settings.
#[derive(Clone, Debug)]
pub struct HybridConfig {
    /// The frame centre c (B-scan mm).
    pub centre: Vector3<f64>,
    /// The calibration's R_SB (B-scan → sensor), when there is a calibration.
    pub r_sb: Option<UnitQuaternion<f64>>,
    pub sweep: SweepConfig,
    /// A segment longer than this ends (a sweep ends with it).
    pub max_segment_frames: usize,
    /// The tracker's references (frames back).
    pub references: Vec<usize>,
    pub grid: PatchGrid,
    /// The elevational speeds the tracker is trusted at (mm/s), for the speed flags.
    pub speed_range_mm_s: [f64; 2],
    /// Closed sweeps the caller may hold at once before it gives them back by
    /// [`HybridTracker::recycle`] (waiting for refinements, being finished): the tracker makes
    /// that many segments besides the live one and a spare, so that no sweep's buffers are made
    /// after construction.
    pub closed_sweeps_held: usize,
}

/// One frame's input.
#[derive(Clone, Copy)]
pub struct FrameInput<'a> {
    pub envelope: &'a EnvelopeFrame,
    /// The frame's acquisition time on the host clock.
    pub acquired: HostTime,
    /// The MT9-B's q_GS at that time.
    pub orientation: Aligned<UnitQuaternion<f64>>,
    /// Frames were dropped before this one.
    pub dropped_before: bool,
}

/// A frame's pose as published.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseUpdate {
    pub frame: u64,
    pub acquired: HostTime,
    pub revision: u32,
    pub sweep: u32,
    pub flags: u32,
    pub sensorless: Isometry3<f64>,
    pub corrected: Isometry3<f64>,
    pub elevation_sd_mm: f64,
    pub tilt_sd_rad: f64,
    pub yaw_sd_rad: f64,
    pub quality: f64,
}

/// What the tracker gives out.
pub enum Output<'a> {
    Pose(&'a PoseUpdate),
    /// A sweep ended: its final revision comes from [`ClosedSweep::finish`], then its buffers
    /// go back by [`HybridTracker::recycle`].
    SweepEnded(ClosedSweep),
}

/// A frame not yet final: its first update, its measured (or predicted) orientation, its time,
/// its index in the sensorless tracker (when the images are tracked).
#[derive(Clone, Copy)]
struct Record {
    update: PoseUpdate,
    measured: Option<UnitQuaternion<f64>>,
    /// The heading error taken out of `measured` (a magnetic disturbance), rad.
    heading_error_rad: Option<f64>,
    time_s: f64,
    tracked: Option<usize>,
}

impl Record {
    /// The interpolated q_GS of the frame has come: M = q_GS · R_SB.
    /// A frame found magnetically disturbed keeps its repair.
    fn refine(&mut self, q_gs: UnitQuaternion<f64>, r_sb: UnitQuaternion<f64>) {
        let m = q_gs * r_sb;
        self.measured = Some(self.heading_error_rad.map_or(m, |e| repaired(m, e)));
        let f = &mut self.update.flags;
        *f &= !(flags::ORIENTATION_EXTRAPOLATED | flags::ORIENTATION_MISSING);
        *f |= flags::ORIENTATION_INTERPOLATED;
    }

    /// A magnetic disturbance seen after the frame's first pose, or its heading error revised
    /// (a frame's is revised over the two frames after it, `HeadingMonitor::heading_error`):
    /// flagged, and its measurement with the heading error `error_rad` taken out in place of
    /// the one taken out before — the repaired one, when it changed.
    fn repair_heading(&mut self, error_rad: f64) -> Option<UnitQuaternion<f64>> {
        self.update.flags |= flags::MAGNETIC_DISTURBANCE;
        let before = self.heading_error_rad.replace(error_rad);
        if before == Some(error_rad) {
            return None;
        }
        // Both are yaw about the B-scan's y: the new repair is the old one's difference on top.
        let change = error_rad - before.unwrap_or(0.0);
        self.measured = self.measured.map(|m| repaired(m, change));
        self.measured
    }
}

/// A sweep being corrected: its corrector, where it starts, its frames.
struct Segment {
    corrector: IncrementalOrientation,
    origin: Translation3<f64>,
    records: Vec<Record>,
    /// The frame flagged as the sweep's last.
    sweep_end: Option<usize>,
}

impl Segment {
    fn new(config: &HybridConfig) -> Box<Segment> {
        let mut records = Vec::with_capacity(config.max_segment_frames);
        let blank = PoseUpdate {
            frame: 0,
            acquired: HostTime::from_nanos(0),
            revision: 0,
            sweep: 0,
            flags: 0,
            sensorless: Isometry3::identity(),
            corrected: Isometry3::identity(),
            elevation_sd_mm: 0.0,
            tilt_sd_rad: 0.0,
            yaw_sd_rad: 0.0,
            quality: 0.0,
        };
        crate::memory::prefault(
            &mut records,
            Record {
                update: blank,
                measured: None,
                heading_error_rad: None,
                time_s: 0.0,
                tracked: None,
            },
        );
        Box::new(Segment {
            corrector: IncrementalOrientation::with_capacity(
                config.centre,
                config.max_segment_frames,
            ),
            origin: Translation3::identity(),
            records,
            sweep_end: None,
        })
    }

    /// Frame `frame`'s refined orientation: its tracker index and its measurement as it now
    /// stands (repaired, if it was), or `None` when the frame is not here.
    fn refine(
        &mut self,
        frame: u64,
        q_gs: UnitQuaternion<f64>,
        r_sb: UnitQuaternion<f64>,
    ) -> Option<(Option<usize>, UnitQuaternion<f64>)> {
        let k = self.records.iter().rposition(|r| r.update.frame == frame)?;
        self.records[k].refine(q_gs, r_sb);
        let measured = self.records[k].measured.expect("refined");
        self.corrector.set_measured(k, measured);
        Some((self.records[k].tracked, measured))
    }

    /// The images' track re-integrated from tracker index `from` on: the frames' sensorless
    /// poses as they now stand, into the records and the corrector's relative motions.
    fn revise(&mut self, from: usize, tracker: &SensorlessTracker, centre: Vector3<f64>) {
        let Some(first) = self
            .records
            .iter()
            .position(|r| r.tracked.is_some_and(|i| i >= from))
        else {
            return;
        };
        for k in first..self.records.len() {
            let Some(state) = self.records[k].tracked.and_then(|i| tracker.state(i)) else {
                continue;
            };
            let pose = SensorlessTracker::pose(&state, centre);
            self.records[k].update.sensorless = pose;
            let previous = k.checked_sub(1).map(|j| self.records[j].update.sensorless);
            self.corrector.revise_sensorless(k, previous, pose);
        }
    }
}

/// A sweep that has ended, its final revision still to compute. See [`Output::SweepEnded`].
pub struct ClosedSweep {
    segment: Box<Segment>,
}

impl ClosedSweep {
    /// The frame number of its last frame.
    pub fn last_frame(&self) -> Option<u64> {
        self.segment.records.last().map(|r| r.update.frame)
    }

    /// The final correction of the sweep (the fit to convergence over all of it): revision 1 of
    /// every frame to `out`.
    pub fn finish(&mut self, out: &mut impl FnMut(&PoseUpdate)) {
        let s = &mut *self.segment;
        let poses = s.corrector.final_revision();
        for (k, (r, pose)) in s.records.iter().zip(poses).enumerate() {
            let mut update = r.update;
            update.revision = 1;
            update.corrected = s.origin * pose;
            if Some(k) == s.sweep_end {
                update.flags |= flags::SWEEP_END;
            }
            out(&update);
        }
    }
}

/// The tracking stage's state. See the module documentation.
pub struct HybridTracker {
    config: HybridConfig,
    tracker: Option<SensorlessTracker>,
    boundaries: SweepBoundaries,
    /// The MT9-B's heading against the images' (with the images tracked): one push per frame.
    heading: HeadingMonitor,
    /// The sweep being corrected, if one is on.
    segment: Option<Box<Segment>>,
    /// Segments ready for the next sweep (boxed: they travel as closed sweeps, through the
    /// daemon's queues).
    #[allow(clippy::vec_box)]
    spare: Vec<Box<Segment>>,
    /// Between sweeps: the frames of the last speed window (a sweep that starts takes them).
    pending: VecDeque<Record>,
    sweeps: u32,
    first_time: Option<HostTime>,
    last_sensorless: Isometry3<f64>,
    last_corrected: Isometry3<f64>,
}

impl HybridTracker {
    /// `curves`: the probe's decorrelation curves; without them the images are not tracked
    /// (every frame flagged [`flags::SENSORLESS_LOST`]; the poses carry the orientation only).
    pub fn new(config: HybridConfig, curves: Option<DecorrelationCurves>) -> HybridTracker {
        let tracker = curves
            .map(|c| SensorlessTracker::new(c, config.grid.clone(), config.references.clone()));
        let segments = config.closed_sweeps_held + 2;
        let mut spare = Vec::with_capacity(segments);
        spare.extend((0..segments).map(|_| Segment::new(&config)));
        HybridTracker {
            boundaries: SweepBoundaries::new(config.sweep),
            heading: HeadingMonitor::new(HeadingConfig::default()),
            segment: None,
            spare,
            pending: VecDeque::with_capacity(1024),
            config,
            tracker,
            sweeps: 0,
            first_time: None,
            last_sensorless: Isometry3::identity(),
            last_corrected: Isometry3::identity(),
        }
    }

    /// The tracker with its sweeps numbered on from `first_sweep` (the next is `first_sweep + 1`).
    pub fn numbering_sweeps_from(mut self, first_sweep: u32) -> HybridTracker {
        self.sweeps = first_sweep;
        self
    }

    /// The current sweep's number (0 before the first) and whether it is on.
    pub fn sweep(&self) -> (u32, bool) {
        (self.sweeps, self.segment.is_some())
    }

    /// A closed sweep's buffers, for a next sweep.
    pub fn recycle(&mut self, closed: ClosedSweep) {
        if self.spare.len() < self.spare.capacity() {
            self.spare.push(closed.segment);
        }
    }

    /// Forgets everything: the next frame starts a new track (the frames not yet final get
    /// their final revision first, the sweep on ends). The buffers are kept: nothing allocates.
    pub fn reset(&mut self, out: &mut impl FnMut(Output<'_>)) {
        self.end_sweep(None, out);
        self.flush_pending(f64::INFINITY, out);
        if let Some(tracker) = self.tracker.as_mut() {
            tracker.restart();
        }
        self.boundaries.restart();
        self.heading.restart();
        self.first_time = None;
        self.last_sensorless = Isometry3::identity();
        self.last_corrected = Isometry3::identity();
    }

    /// Starts a sweep at the next frame (ending the current one); only a request ends it.
    pub fn request_start(&mut self, out: &mut impl FnMut(Output<'_>)) {
        self.request_end(out);
        self.boundaries.request_start();
        self.flush_pending(f64::INFINITY, out);
        self.begin_sweep();
    }

    /// Ends the current sweep at the last frame.
    pub fn request_end(&mut self, out: &mut impl FnMut(Output<'_>)) {
        if self.boundaries.request_end().is_some() || self.segment.is_some() {
            let last = self
                .segment
                .as_ref()
                .map(|s| s.records.len().saturating_sub(1));
            self.end_sweep(last, out);
        }
    }

    /// Frame `frame`'s orientation (the MT9-B's q_GS) as it will stay, come after its first
    /// pose (it was extrapolated): the images' track is re-integrated from the frame on with it
    /// (its pairs filtered anew: [`SensorlessTracker::refine`]), and the correction's next fits
    /// and the final revision use both. The frame may be in the sweep on, between sweeps, or in
    /// one of the `closing` sweeps (ended, not yet finished); the frames after it are revised
    /// wherever they are. False when the frame is already final (or was never seen), or there
    /// is no calibration.
    pub fn refine(
        &mut self,
        frame: u64,
        q_gs: UnitQuaternion<f64>,
        closing: &mut [ClosedSweep],
    ) -> bool {
        let Some(r_sb) = self.config.r_sb else {
            return false;
        };
        let found = self
            .segment
            .as_mut()
            .and_then(|s| s.refine(frame, q_gs, r_sb))
            .or_else(|| {
                let r = self
                    .pending
                    .iter_mut()
                    .rev()
                    .find(|r| r.update.frame == frame)?;
                r.refine(q_gs, r_sb);
                // Between sweeps the corrected rotation is the measured one.
                let measured = r.measured.expect("refined");
                r.update.corrected.rotation = measured;
                Some((r.tracked, measured))
            })
            .or_else(|| {
                closing
                    .iter_mut()
                    .find_map(|c| c.segment.refine(frame, q_gs, r_sb))
            });
        let Some((tracked, measured)) = found else {
            return false;
        };
        // The images are tracked with the measurement as the record keeps it: a frame of a
        // magnetic disturbance with its heading repaired.
        if let (Some(index), Some(tracker)) = (tracked, self.tracker.as_mut()) {
            if tracker.refine(index, measured) {
                if let Some(from) = tracker.reintegrate() {
                    self.revise(from, closing);
                }
            }
        }
        true
    }

    /// The images' track was re-integrated from tracker index `from` on: every frame not yet
    /// final from there takes its revised sensorless pose, and the live path moves with the
    /// newest frame.
    fn revise(&mut self, from: usize, closing: &mut [ClosedSweep]) {
        let Some(tracker) = self.tracker.as_ref() else {
            return;
        };
        let centre = self.config.centre;
        for c in closing.iter_mut() {
            c.segment.revise(from, tracker, centre);
        }
        if let Some(segment) = self.segment.as_mut() {
            segment.revise(from, tracker, centre);
        }
        // Between sweeps the corrected translation follows the images' motion: it moves by
        // the revision.
        let moved = |old: &Isometry3<f64>, new: &Isometry3<f64>, corrected: &mut Isometry3<f64>| {
            corrected.translation = (*corrected * (old.inverse() * new)).translation;
        };
        for r in self.pending.iter_mut() {
            let Some(state) = r
                .tracked
                .filter(|&i| i >= from)
                .and_then(|i| tracker.state(i))
            else {
                continue;
            };
            let pose = SensorlessTracker::pose(&state, centre);
            moved(&r.update.sensorless, &pose, &mut r.update.corrected);
            r.update.sensorless = pose;
        }
        if let Some(state) = tracker
            .frames()
            .checked_sub(1)
            .and_then(|i| tracker.state(i))
        {
            let pose = SensorlessTracker::pose(&state, centre);
            moved(&self.last_sensorless, &pose, &mut self.last_corrected);
            self.last_sensorless = pose;
        }
    }

    /// Tracks one frame: its first pose goes to `out` at once, and the final revisions it causes.
    pub fn push(&mut self, input: FrameInput<'_>, out: &mut impl FnMut(Output<'_>)) {
        let first = *self.first_time.get_or_insert(input.acquired);
        let time_s = input.acquired.signed_nanos_since(first) as f64 * 1e-9;
        let mut measured = match (input.orientation.value(), self.config.r_sb) {
            (Some(q_gs), Some(r_sb)) => Some(q_gs * r_sb),
            _ => None,
        };
        let mut flag = match input.orientation {
            Aligned::Interpolated(_) => flags::ORIENTATION_INTERPOLATED,
            Aligned::Extrapolated(_) => flags::ORIENTATION_EXTRAPOLATED,
            Aligned::Missing => flags::ORIENTATION_MISSING,
        };
        if measured.is_none() {
            flag |= flags::ORIENTATION_MISSING;
        }
        if input.dropped_before {
            flag |= flags::FRAMES_DROPPED_BEFORE;
        }
        let index = self.tracker.as_ref().map(SensorlessTracker::frames);
        let (mut sensorless, mut tracked, quality) = match self.tracker.as_mut() {
            Some(tracker) => {
                let tracked = match measured {
                    Some(m) => tracker.push_oriented(input.envelope, m),
                    None => tracker.push(input.envelope),
                };
                let (kept, all) = tracker.references().iter().fold((0, 0), |(k, a), r| {
                    let n = r.patches.len();
                    (k + n - r.outliers.min(n), a + n)
                });
                let quality = if all > 0 {
                    kept as f64 / all as f64
                } else {
                    0.0
                };
                (
                    SensorlessTracker::pose(&tracked, self.config.centre),
                    Some(tracked),
                    quality,
                )
            }
            None => {
                flag |= flags::SENSORLESS_LOST;
                (self.last_sensorless, None, 0.0)
            }
        };
        // The tracker found (or withdrew) a turn among its last frames and re-integrated them,
        // or placed a frame placed unseen again: the frames not yet final take their revised
        // poses (a sweep already closing keeps its own: both look only a few frames back).
        if let Some(from) = self.tracker.as_mut().and_then(|t| t.take_revision()) {
            self.revise(from, &mut []);
        }
        let mut heading_error_rad = None;
        if let Some(t) = &tracked {
            let check = self.heading.push(t.image_yaw, measured);
            if check.disturbed() {
                flag |= flags::MAGNETIC_DISTURBANCE;
                heading_error_rad = self.heading.heading_error(self.heading.frames() - 1);
                if let Some(e) = heading_error_rad {
                    measured = measured.map(|m| repaired(m, e));
                }
            }
            // While a disturbance lasts, and once more when it ends (its errors bridged to the
            // sensor's then), its earlier frames are repaired again.
            if let Some(since) = check.since.or(check.ended) {
                self.repair_heading(since);
                // The images tracked again with the repaired headings (this frame's and those
                // `repair_heading` repaired): the frames not yet final take their revised poses,
                // this one its revised state.
                if let (true, Some(tracker), Some(i), Some(m)) =
                    (check.disturbed(), self.tracker.as_mut(), index, measured)
                {
                    tracker.refine(i, m);
                }
                if let Some(from) = self.tracker.as_mut().and_then(|t| t.reintegrate()) {
                    self.revise(from, &mut []);
                    let state = index.and_then(|i| self.tracker.as_ref()?.state(i));
                    if let Some(state) = state {
                        sensorless = SensorlessTracker::pose(&state, self.config.centre);
                        tracked = Some(state);
                    }
                }
            }
        }
        // The motion the images saw since the last frame, applied to the last corrected pose.
        let predicted = self.last_corrected * (self.last_sensorless.inverse() * sensorless);
        self.last_sensorless = sensorless;
        let event = self
            .boundaries
            .push(time_s, tracked.map_or(0.0, |t| t.elevation_mm));
        if event == Some(SweepEvent::Started) {
            // The frames of the speed window moved already: the sweep starts with them.
            self.flush_pending(time_s - self.config.sweep.window_s, out);
            self.begin_sweep();
            flag |= flags::SWEEP_START;
        }
        if let (Some(_), Some(speed)) = (&self.segment, self.boundaries.speed_mm_s()) {
            let [low, high] = self.config.speed_range_mm_s;
            if speed < low {
                flag |= flags::SPEED_BELOW_RANGE;
            } else if speed > high {
                flag |= flags::SPEED_ABOVE_RANGE;
            }
        }
        let mut update = PoseUpdate {
            frame: input.envelope.frame_number,
            acquired: input.acquired,
            revision: 0,
            sweep: 0,
            flags: flag,
            sensorless,
            corrected: Isometry3::from_parts(
                predicted.translation,
                measured.unwrap_or(predicted.rotation),
            ),
            elevation_sd_mm: tracked.map_or(0.0, |t| t.elevation_var.sqrt()),
            tilt_sd_rad: tracked.map_or(0.0, |t| t.tilt_var.sqrt()),
            yaw_sd_rad: tracked.map_or(0.0, |t| t.yaw_var.sqrt()),
            quality,
        };
        if let Some(segment) = self.segment.as_mut() {
            update.sweep = self.sweeps;
            update.corrected = segment.origin * segment.corrector.push_frame(sensorless, measured);
        }
        self.last_corrected = update.corrected;
        let record = Record {
            update,
            measured,
            heading_error_rad,
            time_s,
            tracked: index,
        };
        out(Output::Pose(&update));
        match self.segment.as_mut() {
            Some(segment) => {
                segment.records.push(record);
                let n = segment.records.len();
                if let Some(SweepEvent::Ended { last_frame }) = event {
                    // `last_frame` counts the detector's frames; this frame is its last.
                    let back = (self.boundaries.frames() - 1).saturating_sub(last_frame) as usize;
                    self.end_sweep(Some(n.saturating_sub(1 + back)), out);
                } else if n >= self.config.max_segment_frames {
                    self.boundaries.request_end();
                    self.end_sweep(Some(n - 1), out);
                }
            }
            None => {
                self.pending.push_back(record);
                self.flush_pending(time_s - self.config.sweep.window_s, out);
            }
        }
    }

    /// A magnetic disturbance since monitor frame `since` (the current frame, about to be pushed,
    /// is the monitor's last): the frames before this one from `since` on, where they are not
    /// final yet (in the sweep on, or between sweeps), are flagged and their measurements
    /// repaired for the correction and for the images' tracker (which `push` re-integrates).
    fn repair_heading(&mut self, since: usize) {
        let current = self.heading.frames() - 1;
        for back in 1..=current.saturating_sub(since) {
            let frame = current - back;
            let Some(error) = self.heading.heading_error(frame) else {
                continue;
            };
            let repaired = match self.segment.as_mut() {
                Some(segment) => {
                    let Some(k) = segment.records.len().checked_sub(back) else {
                        break;
                    };
                    let fixed = segment.records[k].repair_heading(error);
                    if let Some(fixed) = fixed {
                        segment.corrector.set_measured(k, fixed);
                    }
                    fixed.map(|m| (segment.records[k].tracked, m))
                }
                None => {
                    let Some(k) = self.pending.len().checked_sub(back) else {
                        break;
                    };
                    let r = &mut self.pending[k];
                    let fixed = r.repair_heading(error);
                    if let Some(fixed) = fixed {
                        // Between sweeps the corrected rotation is the measured one.
                        r.update.corrected.rotation = fixed;
                    }
                    fixed.map(|m| (r.tracked, m))
                }
            };
            // The images are to be tracked again with it (`push` re-integrates).
            if let (Some((Some(i), m)), Some(tracker)) = (repaired, self.tracker.as_mut()) {
                tracker.refine(i, m);
            }
        }
    }

    /// A new segment, taking the pending frames (the speed window's) as its lead-in.
    fn begin_sweep(&mut self) {
        self.sweeps += 1;
        let origin = self
            .pending
            .front()
            .map_or(self.last_corrected.translation, |r| {
                r.update.corrected.translation
            });
        let mut segment = self.spare.pop().unwrap_or_else(|| {
            tracing::warn!("no spare segment: a sweep's buffers are made anew");
            Segment::new(&self.config)
        });
        segment.corrector.restart();
        segment.records.clear();
        segment.origin = origin;
        segment.sweep_end = None;
        while let Some(mut r) = self.pending.pop_front() {
            r.update.sweep = self.sweeps;
            r.update.corrected = origin
                * segment
                    .corrector
                    .push_frame(r.update.sensorless, r.measured);
            segment.records.push(r);
        }
        self.segment = Some(segment);
    }

    /// Frames between sweeps older than `before_s` are final as they are.
    fn flush_pending(&mut self, before_s: f64, out: &mut impl FnMut(Output<'_>)) {
        while self.pending.front().is_some_and(|r| r.time_s < before_s) {
            let r = self.pending.pop_front().expect("a front");
            let mut update = r.update;
            update.revision = 1;
            out(Output::Pose(&update));
        }
    }

    /// Ends the sweep (the frame at `sweep_end` to be flagged as its last): out as closed.
    fn end_sweep(&mut self, sweep_end: Option<usize>, out: &mut impl FnMut(Output<'_>)) {
        let Some(mut segment) = self.segment.take() else {
            return;
        };
        segment.sweep_end = sweep_end;
        out(Output::SweepEnded(ClosedSweep { segment }));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::signal::EnvelopeGeometry;
    use std::collections::BTreeMap;

    /// A tracker without curves (the images are not tracked: sweeps come by request only), the
    /// sensor measuring a slow tilt; frames every 33 ms.
    fn tracker() -> HybridTracker {
        HybridTracker::new(
            HybridConfig {
                centre: Vector3::new(10.0, 20.0, 0.0),
                r_sb: Some(UnitQuaternion::identity()),
                sweep: SweepConfig::default(),
                max_segment_frames: 40,
                references: vec![1, 2],
                grid: PatchGrid::default(),
                speed_range_mm_s: [1.0, 10.0],
                closed_sweeps_held: 1,
            },
            None,
        )
    }

    fn q(f: u64) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 0.001 * f as f64)
    }

    /// Every frame's first pose and final revision, and the closed sweeps finished at once.
    #[derive(Default)]
    struct Seen {
        first: BTreeMap<u64, PoseUpdate>,
        last: BTreeMap<u64, PoseUpdate>,
        closed: Vec<ClosedSweep>,
    }

    impl Seen {
        fn take(&mut self, o: Output<'_>) {
            match o {
                Output::Pose(u) if u.revision == 0 => {
                    assert!(
                        self.first.insert(u.frame, *u).is_none(),
                        "frame {}",
                        u.frame
                    );
                }
                Output::Pose(u) => {
                    assert!(self.last.insert(u.frame, *u).is_none(), "frame {}", u.frame);
                }
                Output::SweepEnded(c) => self.closed.push(c),
            }
        }

        fn finish_closed(&mut self, h: &mut HybridTracker) {
            for mut c in std::mem::take(&mut self.closed) {
                let last = &mut self.last;
                c.finish(&mut |u| {
                    assert!(last.insert(u.frame, *u).is_none(), "frame {}", u.frame);
                });
                h.recycle(c);
            }
        }
    }

    /// A frame repaired for a magnetic disturbance, then its orientation refined (it had been
    /// extrapolated): a repair with the same error again is none, a revised error replaces the
    /// repair, and the refined measurement keeps it.
    #[test]
    fn a_heading_repair_is_revised_in_place_and_kept_by_a_refined_orientation() {
        let mut record = Record {
            update: PoseUpdate {
                frame: 7,
                acquired: HostTime::from_nanos(0),
                revision: 0,
                sweep: 1,
                flags: flags::ORIENTATION_EXTRAPOLATED,
                sensorless: Isometry3::identity(),
                corrected: Isometry3::identity(),
                elevation_sd_mm: 0.0,
                tilt_sd_rad: 0.0,
                yaw_sd_rad: 0.0,
                quality: 1.0,
            },
            measured: Some(q(7)),
            heading_error_rad: None,
            time_s: 0.2,
            tracked: Some(7),
        };
        let error = 0.05;
        assert_eq!(record.repair_heading(error), Some(repaired(q(7), error)));
        assert_ne!(record.update.flags & flags::MAGNETIC_DISTURBANCE, 0);
        assert_eq!(record.repair_heading(error), None, "repaired once");
        // The error revised (the frames after it came): the repair replaced, not added to.
        let revised = 0.08;
        let fixed = record.repair_heading(revised).expect("revised");
        assert!(fixed.angle_to(&repaired(q(7), revised)) < 1e-12);
        assert_eq!(record.repair_heading(revised), None, "revised once");
        let error = revised;
        let r_sb = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.3);
        record.refine(q(8), r_sb);
        let expected = repaired(q(8) * r_sb, error);
        assert!(record.measured.unwrap().angle_to(&expected) < 1e-12);
        assert_ne!(record.update.flags & flags::ORIENTATION_INTERPOLATED, 0);
    }

    #[test]
    fn every_frame_gets_one_first_pose_and_one_final_revision_with_refined_orientations() {
        let geometry = EnvelopeGeometry {
            vectors: 8,
            samples: 16,
            vector_pitch_mm: 0.3,
            axial_spacing_mm: 0.1,
            decimation: 1,
            log_compressed: false,
            full_scale: 8192.0,
        };
        let mut envelope = EnvelopeFrame {
            geometry,
            ring_index: 0,
            frame_number: 0,
            digitiser_ticks: 0,
            committed: HostTime::from_nanos(0),
            data: vec![1.0; 128],
            noise: vec![0.0; 128],
        };
        let mut h = tracker();
        let mut seen = Seen::default();
        let at = |f: u64| HostTime::from_nanos(1_000_000_000 + f * 33_000_000);
        // Frames 0–9 between sweeps; a sweep requested at 10, ended by its length (40 frames:
        // 10–49); frames between sweeps; one requested at 60 and ended by request at 100.
        for f in 0..110u64 {
            if f == 10 || f == 60 {
                h.request_start(&mut |o| seen.take(o));
            }
            if f == 100 {
                h.request_end(&mut |o| seen.take(o));
            }
            envelope.frame_number = f;
            // Every other frame's orientation extrapolated, refined two frames later.
            let orientation = if f % 2 == 0 {
                Aligned::Extrapolated(
                    q(f) * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.01),
                )
            } else {
                Aligned::Interpolated(q(f))
            };
            h.push(
                FrameInput {
                    envelope: &envelope,
                    acquired: at(f),
                    orientation,
                    dropped_before: false,
                },
                &mut |o| seen.take(o),
            );
            if f >= 2 && f % 2 == 0 {
                let refined = h.refine(f - 2, q(f - 2), &mut seen.closed);
                assert!(
                    refined || seen.last.contains_key(&(f - 2)),
                    "frame {}",
                    f - 2
                );
            }
            seen.finish_closed(&mut h);
        }
        h.reset(&mut |o| seen.take(o));
        seen.finish_closed(&mut h);
        assert_eq!(seen.first.len(), 110);
        assert_eq!(seen.last.len(), 110, "every frame finally revised, once");
        // Two sweeps, each flagged at its last frame.
        let ends: Vec<u64> = seen
            .last
            .values()
            .filter(|u| u.flags & flags::SWEEP_END != 0)
            .map(|u| u.frame)
            .collect();
        assert_eq!(ends, [49, 99]);
        assert_eq!(seen.last.values().filter(|u| u.sweep > 0).count(), 80);
        // A refined frame's final revision carries the interpolated flag and the refined
        // orientation (the extrapolation's 0.01 rad about y gone), in a sweep (30, 80: fitted)
        // and between sweeps (4, 54: the measured rotation itself).
        for (f, tolerance) in [(30, 2e-3), (80, 2e-3), (4, 1e-9), (54, 1e-9)] {
            let (first, last) = (&seen.first[&f], &seen.last[&f]);
            assert_ne!(
                first.flags & flags::ORIENTATION_EXTRAPOLATED,
                0,
                "frame {f}"
            );
            assert_eq!(last.flags & flags::ORIENTATION_EXTRAPOLATED, 0, "frame {f}");
            assert_ne!(last.flags & flags::ORIENTATION_INTERPOLATED, 0, "frame {f}");
            let error = last.corrected.rotation.angle_to(&q(f));
            assert!(
                error < tolerance,
                "frame {f}: {error} rad from the refined orientation"
            );
        }
        // Without images every frame is flagged lost; the tracker's segments were recycled.
        assert!(seen
            .first
            .values()
            .all(|u| u.flags & flags::SENSORLESS_LOST != 0));
        assert!(h.spare.len() > h.config.closed_sweeps_held);
    }
}
