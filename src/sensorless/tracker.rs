//! The streaming sensorless tracker: push envelope frames, get S_f (recon_from_bscan).
//!
//! Per new frame f and each reference r = f − k (k in `references`):
//! 1. a grid of intensity patches of f is matched against r over small integer shifts (axial
//!    and lateral); the correlation peak, refined by parabolas, is the patch's correlation after
//!    in-plane alignment, and its position the patch's in-plane displacement;
//! 2. each correlation becomes an (unsigned) elevational distance through the depth's
//!    decorrelation curve, with an uncertainty σ_d = σ_ρ / |dρ/dd|;
//! 3. the weighted least-squares plane d = a + b·x + c·y (x, y from the frame centre) gives the
//!    elevational offset a, yaw −atan(b) and tilt atan(c) of f relative to r.
//!
//! With an orientation sensor ([`SensorlessTracker::push_oriented`]) the measured relative tilt
//! and yaw replace the plane's slopes and the distance estimates go through the RANSAC filter of
//! `crate::drift::ransac` before the offset is fitted; the frame's orientation against such a
//! pair is the reference's composed with the measured rotation (so with exact measurements the
//! track's tilt and yaw are the sensor's). A measured orientation may come late and
//! better (extrapolated first, interpolated once the sensor's samples after the frame came):
//! the tracker keeps what its last [`HISTORY`] frames were made of (each pair's patches and the
//! images' own plane), and [`SensorlessTracker::refine`] + [`SensorlessTracker::reintegrate`]
//! redo the filter of every pair the frame is in and re-integrate the states from it on, the
//! direction decided anew: the track is the one the refined orientations would have given.
//!
//! A relative tilt shifts what the speckle reads beyond the plane's geometry (off the
//! elevational focus the wavefront is curved): with curves that carry the calibrated shift
//! ([`DecorrelationCurves::tilt_shift_mm`]) every patch enters the plane at its lever
//! ([`PatchEstimate::tilt_lever_mm`]), so the images' own tilt is not read about twice too
//! large, and a measured tilt's shift is taken out of the distances before the RANSAC filter.
//!
//! Bias reductions, each off by default: speckle selection (patches that are not fully
//! developed speckle left out) and noise compensation (per-patch S / (S + N) from the
//! envelope's noise estimate); see their `with_…` constructors.
//!
//! Where a frame is along the elevation comes from its pair distances: for every reference
//! tried (used for the plane or not) the median of all its patches' curve distances, which reads
//! from the floor two images of one place give (~0.07 mm) to where the curves end; the frame is
//! placed where they fit best on the believed side of the frame before (small steps back cost
//! as tremor does); with measured orientations at both frames a pair reads the RANSAC filter's
//! offset instead. Tilt and yaw are the references' plane slopes combined by their variances;
//! each plane's tilt is fitted to the patches' correlations against the curves' (every usable
//! patch, none selected on its measured value), its offset, yaw and uncertainties to their
//! distances.
//! The direction of motion turns only through `search_turn`, over the last frames: the frames
//! since a candidate turn placed anew the other way must explain their pair distances clearly
//! better, or the track must have come back from its furthest point by more than tremor does;
//! either way the frames since are re-integrated the other way (a revision the hybrid tracker
//! takes through [`SensorlessTracker::take_revision`]). Pair distances near the floor are
//! censored ("near"), so a trembling, held probe neither creeps nor turns. A hold that would
//! outlast the ring keeps one frame from before it (the anchor, beyond the ring): once the probe
//! moves again, its pair with each new frame tells a turn from going on, which the held frames,
//! all at one place, cannot.
//! A frame whose every pair was censored is placed at the smallest step they allow (none); while
//! it is among the last few, it is placed again in hindsight by the later frames' pairs with it
//! too (a probe moving off from rest is seen a few frames on), a revision of its reported state
//! only: later frames stay placed against its first place.
//! In-plane motion (lateral, axial, roll) comes from the displacements against f − 1.
//!
//! Real-time: after the first frame (which sizes the buffers), [`SensorlessTracker::push`] and
//! re-integration allocate nothing — frames live in a ring of preallocated slots with their summed-area
//! tables, and the last frame's diagnostics in reused buffers (tested with a counting allocator).

use super::curves::DecorrelationCurves;
use crate::drift::ransac::{filter, DistanceEstimate, MeasuredSlopes};
use crate::orientation::{rotation, tilt_yaw_roll};
use crate::signal::EnvelopeFrame;
use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};
use serde::Serialize;

/// Where patches are and how big.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PatchGrid {
    pub patch_vectors: usize,
    pub patch_samples: usize,
    pub step_vectors: usize,
    pub step_samples: usize,
    pub min_depth_mm: f64,
    pub max_depth_mm: f64,
    /// Search range of the in-plane alignment: ± vectors, ± samples.
    pub search_vectors: usize,
    pub search_samples: usize,
}

impl Default for PatchGrid {
    fn default() -> Self {
        PatchGrid {
            patch_vectors: 9,
            patch_samples: 24,
            step_vectors: 8,
            step_samples: 20,
            min_depth_mm: 4.0,
            max_depth_mm: 38.0,
            search_vectors: 1,
            search_samples: 2,
        }
    }
}

/// One patch's measurement against one reference.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PatchEstimate {
    /// Patch centre relative to the frame centre, mm.
    pub x_mm: f64,
    pub y_mm: f64,
    /// What the plane's depth slope c moves the patch's reading by, per unit: its depth from
    /// the centre plus its band's tilt shift ([`DecorrelationCurves::tilt_shift`]: off the
    /// elevational focus a tilt shifts the speckle beyond the geometry), so a patch reads
    /// d = a + b x + c · lever. `y_mm` with curves that carry no shift.
    pub tilt_lever_mm: f64,
    pub correlation: f64,
    pub distance_mm: f64,
    pub sigma_mm: f64,
    /// In-plane displacement found by the alignment, mm.
    pub dx_mm: f64,
    pub dy_mm: f64,
    /// Not mostly noise (see `with_noise_compensation`): the correlation fit of the plane's
    /// tilt uses it.
    #[serde(skip)]
    pub usable: bool,
}

/// The plane fit against one reference.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ReferenceFit {
    pub back: usize,
    pub offset_mm: f64,
    pub offset_sigma_mm: f64,
    pub yaw: f64,
    pub tilt: f64,
    /// Standard deviations of the plane's slopes (≈ of yaw and tilt, rad).
    pub yaw_sigma: f64,
    pub tilt_sigma: f64,
    /// The measured rotation from the reference's B-scan to this frame's, where both frames
    /// have a measured orientation and the filter resolved the pair: the frame's tilt and yaw
    /// against this reference are then the reference's orientation composed with it, not the
    /// small angles added (they differ by the product of the angles: ~0.05° over a sweep that
    /// tilts, yaws and rolls by a degree or two).
    #[serde(skip)]
    pub measured_relative: Option<UnitQuaternion<f64>>,
    /// Distance estimates the RANSAC filter left out (with a measured orientation only).
    pub outliers: usize,
    /// Patches whose correlation was above [`RHO_CEIL`] (the separation below the curves'
    /// range) and below [`RHO_FLOOR`] (beyond it): left out of the plane.
    pub below_range: usize,
    pub beyond_range: usize,
    pub patches: Vec<PatchEstimate>,
}

/// What the tracker reports for each frame (diagnostics: [`SensorlessTracker::references`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct TrackedFrame {
    pub index: usize,
    /// Accumulated elevational offset (mm), tilt and yaw (rad), in-plane x, y (mm) and roll.
    pub elevation_mm: f64,
    pub tilt: f64,
    pub yaw: f64,
    pub lateral_mm: f64,
    pub axial_mm: f64,
    pub roll: f64,
    /// +1 or −1: the direction of elevational motion believed.
    pub direction: f64,
    /// Whether the frame is seen to move: the other direction explains its recent frames
    /// clearly worse (|`direction_evidence`| ≥ [`REVERSAL_EVIDENCE`]). Held still, both
    /// explain them alike.
    pub moving: bool,
    /// The direction's confidence when the frame was pushed: how much worse (χ², in units of
    /// the pair distances' variances) the nearest other history — a turn at one of the last
    /// [`TURN_SEARCH`] frames — explains them; 0 without one. A turn is believed only beyond
    /// [`TURN_EVIDENCE`].
    pub direction_evidence: f64,
    /// The elevational speed its references measured (mm per frame, unsigned): what the next
    /// frame's adaptive references are chosen by.
    pub speed_mm_per_frame: f64,
    /// Whether that speed lets the references' separations reach the curves' informative
    /// window: below it even [`MAX_LAG`] frames back (held, or creeping), above it already one
    /// frame back (faster than the curves can follow: the length comes out short).
    pub step_range: StepRange,
    /// Accumulated variances of elevation (mm²), tilt and yaw (rad²).
    pub elevation_var: f64,
    pub tilt_var: f64,
    pub yaw_var: f64,
    /// The yaw the images say on their own (rad), accumulated as `yaw` is but from each pair's
    /// own plane: `yaw` itself when the frames come without an orientation
    /// ([`SensorlessTracker::push`]); with one ([`SensorlessTracker::push_oriented`]), where
    /// `yaw` takes the sensor's, what the images saw independently of it — the check of the
    /// sensor's magnetic heading ([`crate::drift::magnetic`]).
    pub image_yaw: f64,
    /// Its accumulated variance (rad²): `yaw_var` without an orientation; with one, the
    /// images' own, which weighs their references as the images alone would (`yaw_var` is then
    /// the sensor's, the same through every reference, and would favour the short baselines
    /// whose errors add up frame after frame).
    pub image_yaw_var: f64,
}

/// Where a frame's elevational speed stands against what the references can read.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum StepRange {
    Below,
    #[default]
    Within,
    Above,
}

/// What a reference proposes for a quantity of the frame (value and variance) from its base's
/// state, its fit, its own plane and the side of it the frame is on (`combine`).
type Proposal = dyn Fn(&TrackedFrame, &ReferenceFit, &OwnPlane, f64) -> (f64, f64);

/// A frame's image kept for use as a reference.
struct Slot {
    index: usize,
    intensity: Vec<f32>,
    sums: PrefixSums,
    /// Summed-area tables of the frame's noise estimate (noise compensation only).
    noise: PrefixSums,
}

impl Slot {
    fn new(vectors: usize, samples: usize, noise: bool) -> Slot {
        Slot {
            index: usize::MAX,
            intensity: vec![0.0; vectors * samples],
            sums: PrefixSums::zeroed(vectors, samples),
            // Noise tables only for noise compensation (they are the size of the frame).
            noise: if noise {
                PrefixSums::zeroed(vectors, samples)
            } else {
                PrefixSums::zeroed(0, 0)
            },
        }
    }

    /// `other`'s frame into this slot, sized alike (no allocation).
    fn copy_from(&mut self, other: &Slot) {
        self.index = other.index;
        self.intensity.copy_from_slice(&other.intensity);
        self.sums.copy_from(&other.sums);
        self.noise.copy_from(&other.noise);
    }
}

/// Frames whose making is kept (see [`SensorlessTracker::refine`]): a refined orientation
/// re-integrates from its frame on, if it comes within this many frames.
pub const HISTORY: usize = 64;

/// The plane a frame pair's distances give on their own (the images' slopes).
#[derive(Clone, Copy, Debug, Default)]
struct OwnPlane {
    offset_mm: f64,
    offset_sigma_mm: f64,
    yaw: f64,
    tilt: f64,
    yaw_sigma: f64,
    tilt_sigma: f64,
}

/// What a frame's state was made of: its fits against its references (patches, the images' own
/// planes, the planes resolved with the measured orientations), its measured orientation, the
/// state. Kept for [`HISTORY`] frames, so that the state of recent frames can be re-integrated.
struct Made {
    index: usize,
    /// The B-scan's orientation the sensor measured at this frame, when there is one.
    measured: Option<UnitQuaternion<f64>>,
    /// One per reference; the first `used` are valid.
    fits: Vec<ReferenceFit>,
    own: Vec<OwnPlane>,
    used: usize,
    /// Every reference tried, used or not: the distance its patches read as a whole (what
    /// the search for turns weighs, `search_turn`).
    pairs: Vec<PairDistance>,
    /// Whether the direction of motion turns at this frame (against the frame before).
    turn: bool,
    /// The state as placed when the frame came (what later frames are placed against).
    state: TrackedFrame,
    /// A frame placed unseen, placed anew once later frames saw it (`replace_unseen`): its
    /// elevation as reported. The track is not re-placed from it, so that every revision is a
    /// function of the frames' own placements, the same however they were reached.
    hindsight_mm: Option<f64>,
}

/// A frame pair's distance read from all its patches: the median of their curve distances
/// (each capped at the curves' reach), with its standard error from their spread. Unlike the
/// plane fit it leaves no patch out, so it reads over the whole of the curves' range: from
/// the floor two images of one place read ([`PAIR_FLOOR_MM`]) to where the curves end.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct PairDistance {
    back: usize,
    distance_mm: f64,
    sigma_mm: f64,
}

/// Largest alignment search (the correlation grid is a fixed array).
const MAX_SEARCH_VECTORS: usize = 3;
/// The standard deviation given to a relative tilt or yaw an orientation sensor measured (rad):
/// 0.42°, well above the MT9-B's white noise over a pair (0.07°): a live orientation extrapolated
/// past its newest sample errs by the hand's motion since, and with this much room the images
/// correct the slopes on the inliers (`drift::ransac`). At 0.07° the paper data sets' tilt was
/// the same and the magnetic sweep's yaw worse (1.04° → 1.13°, docs/drift-correction.md).
const MEASURED_ANGLE_SIGMA: f64 = 0.0074;
const MAX_SEARCH_SAMPLES: usize = 4;
const SEARCH_CELLS: usize = (2 * MAX_SEARCH_VECTORS + 1) * (2 * MAX_SEARCH_SAMPLES + 1);

/// The tracker. See the module documentation.
pub struct SensorlessTracker {
    curves: DecorrelationCurves,
    grid: PatchGrid,
    /// The references always used (frames back), and this frame's: those and the adaptive ones.
    short: Vec<usize>,
    lags: Vec<usize>,
    /// Separations (mm) the curves read well at every depth of the patch grid: above the
    /// distances of [`RHO_CEIL`], below those of [`RHO_FLOOR`].
    window: (f64, f64),
    /// Ring of the last [`MAX_LAG`] + 1 frames' images.
    slots: Vec<Slot>,
    /// A frame from before a hold, kept beyond the ring (`pin_anchor`): once the probe moves
    /// again every frame of the ring is a held one, at one place, and only a pair reaching
    /// across the hold tells a turn from going on.
    anchor: Slot,
    /// Frames in a row held, up to the newest, and the place of the hold the anchor was kept
    /// for.
    held_frames: usize,
    hold_mm: f64,
    /// Ring of the last [`HISTORY`] frames' making (buffers reused).
    made: Vec<Made>,
    /// The earliest frame whose orientation was refined since the last re-integration.
    refined_from: Option<usize>,
    /// The earliest frame re-integrated because a turn was found or withdrawn, or placed anew
    /// in hindsight (`replace_unseen`), since the last [`SensorlessTracker::take_revision`].
    revised_from: Option<usize>,
    /// The distance where pair distances stop growing.
    pair_reach_mm: f64,
    frames: usize,
    /// The elevational speed (mm per frame, unsigned) the last frame's references measured:
    /// what the adaptive references are chosen by.
    speed: f64,
    vectors: usize,
    samples: usize,
    pitch_mm: f64,
    spacing_mm: f64,
    matches: Vec<PatchMatch>,
    scratch: (Vec<f64>, Vec<f64>),
    /// Per depth row of the patch grid: patches, and those out of the curves' range.
    rows: Vec<(usize, usize)>,
    /// The RANSAC filter's inputs and inlier flags (reused: no allocation per frame).
    estimates: Vec<DistanceEstimate>,
    inliers: Vec<bool>,
    /// Speckle selection: patches of a higher intensity contrast are left out (off: `None`).
    max_contrast: Option<f64>,
    /// Compensate the correlation lost to electronic noise (see `with_noise_compensation`).
    noise_compensation: bool,
}

/// The oldest reference, frames back (the slot ring holds this many frames and the current).
pub const MAX_LAG: usize = 24;

/// References chosen per frame beyond the fixed ones: lags whose separation, at the recent
/// speed, falls inside the curves' informative window (slow motion: far back, keeping the older
/// reference while the probe creeps; fast: the nearest frames).
pub const ADAPTIVE_REFERENCES: usize = 2;

/// A patch correlation above this sits on the flat top of the curve, where the calibration's
/// noise and the alignment search's maximum bias the distance; below [`RHO_FLOOR`] it is at the
/// curve's floor (the search's maximum over uncorrelated speckle). Either way it is left out
/// of the plane fit: the distance is known only to be below, or beyond, the curve's range.
pub const RHO_CEIL: f64 = 0.85;
pub const RHO_FLOOR: f64 = 0.3;

/// A reference whose patches are beyond the curves' range for more than one in this many is
/// not used.
const BEYOND_RANGE_DENOMINATOR: usize = 4;

/// A reference is used only when at least this many of its patches are inside the curves' range.
const MIN_READ_PATCHES: usize = 3;

/// A reference's offset is read well (it says how fast the probe moves) below this uncertainty.
const WELL_READ_SIGMA_MM: f64 = 0.1;

/// How much worse (in χ², units of the pair distances' variances) the other direction must
/// explain a frame's recent history for it to count as seen moving.
pub const REVERSAL_EVIDENCE: f64 = 4.0;

/// Turns are looked for this many frames back: the frames since a candidate turn are placed
/// anew the other way and their pair distances weighed against the track believed.
pub const TURN_SEARCH: usize = 12;

/// How much better (χ²) the track placed the other way must explain the frames' pair
/// distances before a turn is believed (or an earlier one withdrawn).
pub const TURN_EVIDENCE: f64 = 24.0;

/// What a pair distance reads for two images of one place (measured on the robustness
/// study's sweeps: the median of the patches' curve distances is 0.07 mm there, in-plane
/// jitter, tremor and noise decorrelating what the calibration's pure translation did not), and
/// the error model beyond its standard error: a floor and a part of the distance.
const PAIR_FLOOR_MM: f64 = 0.07;
const PAIR_SIGMA_MM: f64 = 0.015;
const PAIR_RELATIVE_SIGMA: f64 = 0.05;
/// Pair distances below this many floors are censored: they say only that the two frames are
/// near (tremor between two frames of a held probe reads as up to twice the floor), and weigh
/// only against a track that has them further apart than that.
const PAIR_CENSOR: f64 = 2.5;

/// Frames placed with every pair censored ([`SensorlessTracker::placed_unseen`]) are placed
/// anew while they are among this many before the newest: a probe moving off at 1 mm/s is
/// 0.2 mm from them by then, beyond the censoring level.
const UNSEEN_LOOKBACK: usize = 6;
/// A hindsight re-placement smaller than this is not a revision.
const UNSEEN_MOVE_MM: f64 = 1e-6;

/// A frame may be placed behind the one before it (against the believed direction) by about
/// this much at no great cost: tremor while the probe is held.
const BACK_STEP_SIGMA_MM: f64 = 0.02;

/// The track having come back this far from its furthest point (within the last
/// [`RETREAT_FRAMES`] frames) is a turn there (a held probe's track may drift as far, slower:
/// at 0.06 mm holds and the first frames of slow sweeps made false turns on the development
/// grids; 0.085 before the step into the furthest point was capped, which found 1 mm/s turns a
/// frame or two later).
const RETREAT_MM: f64 = 0.07;
const RETREAT_FRAMES: usize = 8;
/// The step into the furthest point counts for the retreat up to this many times the speed
/// before it, plus [`RETREAT_STEP_MM`].
const RETREAT_STEP_SPEEDS: f64 = 2.0;
const RETREAT_STEP_MM: f64 = 0.02;
/// The anchor of a hold lies at least this far from the held frame (mm): beyond what two
/// images of one place read when censored ([`PAIR_CENSOR`] × [`PAIR_FLOOR_MM`]) and tremor.
const ANCHOR_SEPARATION_MM: f64 = 0.25;
/// A hold is anchored once this many frames in a row are held: early, while the frames before
/// it are still in the ring (the speed its references measure lags the probe by several frames).
const ANCHOR_AFTER_HELD: usize = 4;
/// A frame is held when its references measured less than this step (mm per frame; 0.6 mm/s
/// at 30 frames/s). The direction evidence (`moving`) is no guide: during a hold it swings with
/// half-believed turns, and at 1 mm/s a moving frame's direction is often not seen.
const HELD_MM_PER_FRAME: f64 = 0.02;
/// Or when its track moved less than this a frame over the last [`ANCHOR_AFTER_HELD`] frames
/// (0.3 mm/s): half the references' limit, as a slow hand's track (1 mm/s less half) must not
/// count as held — at 0.02 it did, and the anchor's pair across a second or more made false
/// flips and moved lengths by up to 3 % on 1 mm/s sweeps.
const HELD_TRACK_MM_PER_FRAME: f64 = 0.01;

/// Noise compensation: below this correlation factor η₁η₂ a patch pair is mostly noise — its
/// correlation, inflated by the alignment search's maximum, cannot be scaled back — and is left
/// out of the plane fit.
const MIN_NOISE_FACTOR: f64 = 0.5;

/// The uncertainty given to a distance that carries no information (beyond the curve, or left
/// out): it then weighs nothing in the plane fit.
const EXCLUDED_SIGMA_MM: f64 = 10.0;
/// Independent speckle cells in a patch: σ_ρ = (1 − ρ²) / √cells.
const PATCH_SPECKLE_CELLS: f64 = 20.0;
/// The curve's own uncertainty in correlation (calibration noise, a sweep's conditions not the
/// calibration's), added to a patch's σ_ρ in the correlation fit.
const CURVE_RHO_SIGMA: f64 = 0.01;
/// Gauss–Newton steps of the correlation fit at most (it starts at the distance fit).
const CORRELATION_FIT_ITERATIONS: usize = 5;

/// Speckle selection's default limit on a patch's intensity contrast (sd / mean): fully developed
/// speckle has 1 (exponential intensity); 1.5 passes its estimation spread over a patch of ~20
/// cells and stops patches dominated by a few strong scatterers.
pub const MAX_SPECKLE_CONTRAST: f64 = 1.5;

impl SensorlessTracker {
    /// Turns on speckle selection for patches that are not fully developed speckle: a patch
    /// whose intensity contrast (sd / mean, 1 for fully developed speckle) exceeds `max_contrast`
    /// is dominated by a few strong scatterers or by structure. Its correlation stays high while
    /// the probe moves (a bright point correlates with itself, only scaled by the beam profile),
    /// so the curve would read too short a distance; it is left out of the plane fit.
    pub fn with_speckle_selection(mut self, max_contrast: f64) -> SensorlessTracker {
        self.max_contrast = Some(max_contrast);
        self
    }

    /// Turns on the compensation of correlation lost to electronic noise. With independent noise
    /// of intensity N on echoes of intensity S, the intensity correlation of two patches is
    /// scaled by η₁η₂, η = S / (S + N); each patch's η comes from its mean intensity and the
    /// envelope's noise estimate ([`EnvelopeFrame::noise`], measured above the band), and the
    /// correlation is scaled by η_cal² / (η₁η₂), η_cal the calibration's own (the curves'
    /// `signal_fraction`), so that a scan noisier or cleaner than the calibration phantom reads
    /// the same distances. Without a `signal_fraction` in the curves it does nothing.
    pub fn with_noise_compensation(mut self) -> SensorlessTracker {
        self.noise_compensation = true;
        self
    }

    /// `references`: how many frames back each reference that is always used is (e.g. 1, 2; at
    /// most [`MAX_LAG`]); each frame adds [`ADAPTIVE_REFERENCES`] more, chosen by the recent
    /// speed. The alignment search is capped at ±3 vectors and ±4 samples.
    pub fn new(
        curves: DecorrelationCurves,
        mut grid: PatchGrid,
        references: Vec<usize>,
    ) -> SensorlessTracker {
        grid.search_vectors = grid.search_vectors.min(MAX_SEARCH_VECTORS);
        grid.search_samples = grid.search_samples.min(MAX_SEARCH_SAMPLES);
        // The window every depth reads well: from the deepest depth's top (the curves fall
        // slowest there) to the shallowest depth's floor (fastest).
        let depths = (0..=8)
            .map(|i| grid.min_depth_mm + (grid.max_depth_mm - grid.min_depth_mm) * i as f64 / 8.0);
        let (lo, hi) = depths.fold((0.0f64, f64::INFINITY), |(lo, hi), y| {
            (
                lo.max(curves.distance(RHO_CEIL, y).0),
                hi.min(curves.distance(RHO_FLOOR, y).0),
            )
        });
        let (lo, hi) = if lo < hi { (lo, hi) } else { (hi, lo) };
        // Pair distances (medians over every depth) grow until the deepest depth's curve ends.
        let reach = curves.distance(RHO_FLOOR, grid.max_depth_mm).0;
        SensorlessTracker {
            curves,
            grid,
            lags: Vec::with_capacity(references.len() + ADAPTIVE_REFERENCES),
            short: references,
            window: (lo, hi),
            slots: Vec::new(),
            anchor: Slot::new(0, 0, false),
            held_frames: 0,
            hold_mm: 0.0,
            made: Vec::new(),
            refined_from: None,
            revised_from: None,
            pair_reach_mm: reach,
            frames: 0,
            speed: 0.0,
            vectors: 0,
            samples: 0,
            pitch_mm: 0.3,
            spacing_mm: 0.1,
            matches: Vec::new(),
            scratch: (Vec::new(), Vec::new()),
            rows: Vec::new(),
            estimates: Vec::new(),
            inliers: Vec::new(),
            max_contrast: None,
            noise_compensation: false,
        }
    }

    /// The fits of the last frame pushed, one per reference that was available.
    pub fn references(&self) -> &[ReferenceFit] {
        match self.frames.checked_sub(1) {
            Some(last) => {
                let m = &self.made[last % HISTORY];
                &m.fits[..m.used]
            }
            None => &[],
        }
    }

    /// Forgets every frame (the next one starts a new track), the buffers kept.
    pub fn restart(&mut self) {
        self.frames = 0;
        self.speed = 0.0;
        self.refined_from = None;
        self.revised_from = None;
        for s in &mut self.slots {
            s.index = usize::MAX;
        }
        self.anchor.index = usize::MAX;
        self.held_frames = 0;
        for m in &mut self.made {
            m.index = usize::MAX;
        }
    }

    /// Frames pushed so far (the next frame's index).
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Frame `index`'s state as it stands now (revised by re-integration), while it is among
    /// the last [`HISTORY`] frames.
    pub fn state(&self, index: usize) -> Option<TrackedFrame> {
        let m = self.made.get(index % HISTORY)?;
        (m.index == index && index < self.frames).then(|| {
            let mut state = m.state;
            if let Some(z) = m.hindsight_mm {
                state.elevation_mm = z;
            }
            state
        })
    }

    /// Frame `index`'s measured orientation as it will stay (its first was extrapolated past
    /// the sensor's newest sample): the filter of its pairs is redone and the states from it on
    /// re-integrated by the next [`SensorlessTracker::reintegrate`]. False when the frame is no
    /// longer among the last [`HISTORY`].
    pub fn refine(&mut self, index: usize, measured: UnitQuaternion<f64>) -> bool {
        if self.state(index).is_none() {
            return false;
        }
        self.made[index % HISTORY].measured = Some(measured);
        self.refined_from = Some(self.refined_from.map_or(index, |f| f.min(index)));
        true
    }

    /// Re-integrates the states from the earliest refined frame on (see
    /// [`SensorlessTracker::refine`]): each frame's pairs filtered anew, its direction decided
    /// anew, its state re-accumulated. Returns that frame's index; `None` when nothing was
    /// refined. Allocation-free.
    pub fn reintegrate(&mut self) -> Option<usize> {
        let from = self.refined_from.take()?;
        self.reintegrate_from(from);
        Some(from)
    }

    /// Each frame from `from` on resolved and combined anew (its references as chosen).
    fn reintegrate_from(&mut self, from: usize) {
        for index in from..self.frames {
            self.resolve(index);
            let mut state = self.combine(index);
            // What the frame's references were chosen by stays what it was.
            let was = self.made[index % HISTORY].state;
            (state.speed_mm_per_frame, state.step_range) = (was.speed_mm_per_frame, was.step_range);
            (state.direction_evidence, state.moving) = (was.direction_evidence, was.moving);
            self.made[index % HISTORY].state = state;
        }
        // The hindsight of every frame that saw a re-integrated one, as its pushes gave it.
        let newest = self.frames - 1;
        for j in from.saturating_sub(UNSEEN_LOOKBACK).max(1)..newest {
            self.place_unseen_again(j, (j + UNSEEN_LOOKBACK).min(newest));
        }
    }

    /// The earliest frame whose state a push since the last call revised — a turn found (or an
    /// earlier one withdrawn), or a frame placed unseen placed anew once later frames saw it:
    /// the states from it on, as [`SensorlessTracker::state`] gives them, replace what was
    /// reported. `None` when no push revised anything.
    pub fn take_revision(&mut self) -> Option<usize> {
        self.revised_from.take()
    }

    /// Every frame's state as it stands now, `states` being what was reported so far (frame 0
    /// first, one per push): the states revised since the last call
    /// ([`SensorlessTracker::take_revision`]) replaced. A finished sweep's batch uses its
    /// frames' final states this way.
    pub fn apply_revision(&mut self, states: &mut [TrackedFrame]) {
        if let Some(from) = self.take_revision() {
            for (i, state) in states.iter_mut().enumerate().skip(from) {
                if let Some(now) = self.state(i) {
                    *state = now;
                }
            }
        }
    }

    /// Looks for a turn among the last [`TURN_SEARCH`] frames before `f` (the newest): for
    /// each candidate t the frames after it are placed anew the other way, each from the one
    /// before it by its own pair distances (`place`), and that track's χ² weighed against the
    /// believed one's; the best candidate, when it explains the frames better by
    /// [`TURN_EVIDENCE`], toggles the turn at t + 1 (a turn believed, or an earlier one
    /// withdrawn) and re-integrates from there. Failing that, a track that has come back from
    /// its furthest point within the last [`RETREAT_FRAMES`] frames by more than [`RETREAT_MM`]
    /// turned there. A hold is not taken for a turn: the pair distances among held frames sit
    /// below the censoring level, where they say only "near" and weigh nothing either way, and
    /// a candidate whose track placed the other way stops moving is not taken.
    fn search_turn(&mut self, f: usize) {
        let earliest = f.saturating_sub(TURN_SEARCH).max(1);
        let mut best: (f64, Option<usize>) = (-TURN_EVIDENCE, None);
        let mut closest = f64::INFINITY;
        for t in earliest..f {
            // The frames after t placed anew the other way, each from the one before: the
            // χ² of that track against the one believed.
            let mut z = [0.0f64; TURN_SEARCH + 1];
            let (mut turned, mut believed) = (0.0, 0.0);
            let zt = self.state_of(t).elevation_mm;
            let mut from = zt;
            // Whether a pair reaches across t to a frame beyond "near" it: without one the
            // frames before t cannot tell the two histories apart (at the start of a track,
            // nothing can).
            let mut anchored = false;
            for i in t + 1..=f {
                anchored |= self.made[i % HISTORY].pairs.iter().any(|p| {
                    p.back >= i - t
                        && (self.state_of(i - p.back).elevation_mm - zt).abs()
                            >= PAIR_CENSOR * PAIR_FLOOR_MM
                });
                let s = self.state_of(i);
                let prev = self.state_of(i - 1).elevation_mm;
                let actual = &|j: usize| self.state_of(j).elevation_mm;
                believed += self.placement_cost(i, s.direction, prev, s.elevation_mm, actual);
                let at = |j: usize| {
                    if j > t {
                        z[j - t - 1]
                    } else {
                        self.state_of(j).elevation_mm
                    }
                };
                match self.place(i, -s.direction, from, &at) {
                    Some((zi, _, c)) => {
                        z[i - t - 1] = zi;
                        turned += c;
                    }
                    None => z[i - t - 1] = from,
                }
                from = z[i - t - 1];
            }
            let change = turned - believed;
            if anchored {
                closest = closest.min(change);
            }
            // The track placed the other way must go on moving that way (over the last
            // ANCHOR_AFTER_HELD frames, faster than a held track creeps): one that came back a
            // step and stays is a hold whose place was misread, not a turn (in a 1 s hold the
            // far references, read long at the curves' top, and the near ones placed the held
            // frames 0.1 mm apart, and a turn at one of them fitted better by 24.4).
            let start = t.max(f.saturating_sub(ANCHOR_AFTER_HELD));
            let at_start = if start > t { z[start - t - 1] } else { zt };
            let moving = (at_start - z[f - t - 1]) * self.state_of(f).direction
                >= HELD_TRACK_MM_PER_FRAME * (f - start) as f64;
            if moving && change < best.0 {
                best = (change, Some(t));
            }
        }
        if best.1.is_none() {
            // The track itself may have come back: the frames' own distances placed them
            // behind the furthest point since the last turn, by more than tremor does.
            let dir = self.state_of(f).direction;
            let z = |j: usize| self.state_of(j).elevation_mm * dir;
            let mut e = f;
            let mut i = f;
            while i > 0 && f - i < RETREAT_FRAMES {
                if z(i) > z(e) {
                    e = i;
                }
                if self.made[i % HISTORY].turn {
                    break;
                }
                i -= 1;
            }
            // How far the track reached: a step into the furthest frame far beyond the speed
            // before it (one pair misread while held) counts only up to RETREAT_STEP_SPEEDS
            // times that speed, plus RETREAT_STEP_MM.
            let mut reached = z(e);
            if e > 0 && !self.made[e % HISTORY].turn {
                let speed = self.state_of(e - 1).speed_mm_per_frame;
                reached = reached.min(z(e - 1) + RETREAT_STEP_SPEEDS * speed + RETREAT_STEP_MM);
            }
            if e < f && reached - z(f) > RETREAT_MM {
                best.1 = Some(e);
            }
        }
        if let Some(t) = best.1 {
            let m = &mut self.made[(t + 1) % HISTORY];
            m.turn = !m.turn;
            self.reintegrate_from(t + 1);
            self.revised_from = Some(self.revised_from.map_or(t + 1, |r| r.min(t + 1)));
            closest = -closest;
        }
        // The direction's confidence: how much worse the nearest other history explains the
        // frames (0 with no candidate, as at the start).
        let state = &mut self.made[f % HISTORY].state;
        state.direction_evidence = if closest.is_finite() { closest } else { 0.0 };
        state.moving = state.direction_evidence.abs() >= REVERSAL_EVIDENCE;
    }

    /// Where frame `index` is, from its pair distances: the place on the believed side of the
    /// frame before (`direction`; a turn is the business of `search_turn`) that explains them
    /// best, and the variance of the step there (from the χ²'s curvature). `None` without a
    /// pair read.
    fn place_from_pairs(&self, index: usize, direction: f64) -> Option<(f64, f64)> {
        let from = self.state_of(index - 1).elevation_mm;
        self.place(index, direction, from, &|j| self.state_of(j).elevation_mm)
            .map(|(z, var, _)| (z, var))
    }

    /// [`Self::place_from_pairs`] for a track whose frames are at `at(j)` and frame `index − 1`
    /// at `from`: the place, its step's variance and the χ² there.
    fn place(
        &self,
        index: usize,
        direction: f64,
        from: f64,
        at: &dyn Fn(usize) -> f64,
    ) -> Option<(f64, f64, f64)> {
        let made = &self.made[index % HISTORY];
        if made.pairs.iter().all(|p| !p.sigma_mm.is_finite()) {
            return None;
        }
        let (step, var, c) = self.best_step(&|step: f64| {
            self.placement_cost(index, direction, from, from + direction * step, at)
        });
        Some((from + direction * step, var, c))
    }

    /// The step (mm, on the believed side) that minimises `cost`, its variance (from the
    /// cost's curvature) and the cost there: a coarse scan of the steps the curves can tell,
    /// then a parabola through the best. Steps back as far as the floor are allowed: a held
    /// probe trembles both ways, and a track made to step only forward would creep.
    fn best_step(&self, cost: &dyn Fn(f64) -> f64) -> (f64, f64, f64) {
        const STEP: f64 = 0.005;
        let back = (PAIR_FLOOR_MM / STEP).round() as i64;
        let steps = (self.pair_reach_mm / STEP).ceil() as i64;
        let (mut k, mut c) = (0, f64::INFINITY);
        for i in -back..=steps {
            let ci = cost(i as f64 * STEP);
            if ci < c {
                (k, c) = (i, ci);
            }
        }
        let (lo, hi) = (cost((k as f64 - 1.0) * STEP), cost((k as f64 + 1.0) * STEP));
        let curvature = (lo + hi - 2.0 * c) / (STEP * STEP);
        let mut step = k as f64 * STEP;
        if curvature > 0.0 {
            step += (STEP * (lo - hi) / (2.0 * (lo + hi - 2.0 * c))).clamp(-STEP, STEP);
        }
        let var = if curvature > 0.0 {
            2.0 / curvature
        } else {
            STEP * STEP
        };
        (step, var.max(STEP * STEP / 12.0), c)
    }

    /// Whether frame `index` was placed with no pair distance beyond the censoring level: every
    /// reference it had said only "near" (or none read), so its place is the step the censored
    /// readings allow that is smallest — a held probe's, right for a hold, short for a probe
    /// starting to move below what the references can tell.
    fn placed_unseen(&self, index: usize) -> bool {
        let censor = PAIR_CENSOR * PAIR_FLOOR_MM;
        self.made[index % HISTORY]
            .pairs
            .iter()
            .filter(|p| p.sigma_mm.is_finite())
            .all(|p| p.distance_mm < censor)
    }

    /// Hindsight for the frames placed unseen among the last [`UNSEEN_LOOKBACK`] before `f`
    /// (the newest): see [`Self::place_unseen_again`].
    fn replace_unseen(&mut self, f: usize) {
        for j in f.saturating_sub(UNSEEN_LOOKBACK).max(1)..f {
            self.place_unseen_again(j, f);
        }
    }

    /// Frame `j`, if placed unseen, placed anew by its pairs with the frames before it and
    /// with the later frames up to `f` that took it as a reference — a probe moving off from
    /// rest is seen by those a few frames on — on the side of motion its state has, the steps
    /// into it and out of it back costing as tremor does. A hold's frames stay where they are
    /// (every pair among them is censored: the smallest step is still none). A place that
    /// changes is a revision (see [`SensorlessTracker::take_revision`]).
    fn place_unseen_again(&mut self, j: usize, f: usize) {
        let valid = |i: usize| self.made[i % HISTORY].index == i;
        if !(valid(j) && valid(j - 1) && valid(j + 1)) {
            return;
        }
        let was = self.made[j % HISTORY].hindsight_mm;
        let now = self.placed_unseen(j).then(|| {
            let direction = self.state_of(j).direction;
            let from = self.state_of(j - 1).elevation_mm;
            let at = |i: usize| self.state_of(i).elevation_mm;
            let next = self.state_of(j + 1);
            let cost = |step: f64| {
                let z = from + direction * step;
                let later: f64 = (j + 1..=f)
                    .flat_map(|k| {
                        self.made[k % HISTORY]
                            .pairs
                            .iter()
                            .filter(move |p| p.back == k - j && p.sigma_mm.is_finite())
                            .map(move |p| (k, p))
                    })
                    .map(|(k, p)| self.pair_misfit(p, (at(k) - z).abs()))
                    .sum();
                let out = ((next.elevation_mm - z) * next.direction).min(0.0) / BACK_STEP_SIGMA_MM;
                self.placement_cost(j, direction, from, z, &at) + later + out * out
            };
            from + direction * self.best_step(&cost).0
        });
        // Within a micrometre of where it was placed: no revision.
        let now = now.filter(|z| (z - self.state_of(j).elevation_mm).abs() > UNSEEN_MOVE_MM);
        if now != was {
            self.made[j % HISTORY].hindsight_mm = now;
            self.revised_from = Some(self.revised_from.map_or(j, |r| r.min(j)));
        }
    }

    /// The χ² of frame `index` at `z` (the frame before at `from`, the others at `at(j)`): its
    /// pair distances' misfits and the cost of a step back.
    fn placement_cost(
        &self,
        index: usize,
        direction: f64,
        from: f64,
        z: f64,
        at: &dyn Fn(usize) -> f64,
    ) -> f64 {
        let step = (z - from) * direction;
        // A step back (trembling while held) costs as a tremor's worth of misfit would:
        // the distances alone cannot tell a small step back from one on.
        (step.min(0.0) / BACK_STEP_SIGMA_MM).powi(2)
            + self.made[index % HISTORY]
                .pairs
                .iter()
                .filter(|p| p.sigma_mm.is_finite())
                .map(|p| self.pair_misfit(p, (z - at(index - p.back)).abs()))
                .sum::<f64>()
    }

    /// χ² of pair distance `p` for frames `separation` apart: what the pair would read there
    /// (the floor of two images of one place added in quadrature, capped at the curves' reach)
    /// against what it read.
    fn pair_misfit(&self, p: &PairDistance, separation: f64) -> f64 {
        let expected = separation.hypot(PAIR_FLOOR_MM).min(self.pair_reach_mm);
        let sigma2 = p.sigma_mm.powi(2) + (PAIR_SIGMA_MM + PAIR_RELATIVE_SIGMA * expected).powi(2);
        let censor = PAIR_CENSOR * PAIR_FLOOR_MM;
        if p.distance_mm < censor {
            // Near the floor a reading says only "near": tremor between the two frames reads
            // as a distance that is not the probe's motion.
            return (expected - censor).max(0.0).powi(2) / sigma2;
        }
        (p.distance_mm - expected).powi(2) / sigma2
    }

    /// The pose S_f of a tracked frame: translation and rotation about the frame centre `c`.
    pub fn pose(t: &TrackedFrame, centre: Vector3<f64>) -> Isometry3<f64> {
        let r = rotation(t.tilt, t.yaw, t.roll);
        Isometry3::from_parts(
            Translation3::new(t.lateral_mm, t.axial_mm, t.elevation_mm),
            UnitQuaternion::identity(),
        ) * Isometry3::from_parts(Translation3::from(centre), r)
            * Isometry3::translation(-centre.x, -centre.y, -centre.z)
    }

    /// Pushes a frame; returns its tracked state.
    pub fn push(&mut self, frame: &EnvelopeFrame) -> TrackedFrame {
        self.push_measured(frame, None)
    }

    /// Pushes a frame with the B-scan orientation an orientation sensor measured at its time
    /// (M_f = R_GS · R_SB). Against every reference that has one too, the measured relative
    /// orientation fixes the tilt and yaw, and the distance estimates go through the RANSAC
    /// filter ([`crate::drift::ransac`]): the patches inconsistent with the measured plane
    /// (correlation lost to structure, noise or rotation, read as extra distance) are left out,
    /// and the plane's offset is refitted on the rest. The frame is still placed by its pair
    /// distances (all patches' median), which read better than the filtered offset.
    pub fn push_oriented(
        &mut self,
        frame: &EnvelopeFrame,
        measured: UnitQuaternion<f64>,
    ) -> TrackedFrame {
        self.push_measured(frame, Some(measured))
    }

    fn push_measured(
        &mut self,
        frame: &EnvelopeFrame,
        measured: Option<UnitQuaternion<f64>>,
    ) -> TrackedFrame {
        let g = frame.geometry;
        let (nv, ns) = (g.vectors as usize, g.samples as usize);
        let depth = self.short.iter().copied().max().unwrap_or(1).max(MAX_LAG) + 1;
        if (nv, ns) != (self.vectors, self.samples) || self.slots.len() != depth {
            // The first frame, or a new geometry: size everything (the only allocations).
            self.vectors = nv;
            self.samples = ns;
            self.slots = (0..depth)
                .map(|_| Slot::new(nv, ns, self.noise_compensation))
                .collect();
            self.anchor = Slot::new(nv, ns, self.noise_compensation);
            let patches = patch_count(&self.grid, nv, ns, g.axial_spacing_mm);
            self.matches = Vec::with_capacity(patches);
            let references = self.short.len() + ADAPTIVE_REFERENCES;
            self.made = (0..HISTORY)
                .map(|_| Made {
                    index: usize::MAX,
                    measured: None,
                    fits: (0..references)
                        .map(|_| ReferenceFit {
                            back: 0,
                            offset_mm: 0.0,
                            offset_sigma_mm: 0.0,
                            yaw: 0.0,
                            tilt: 0.0,
                            yaw_sigma: 0.0,
                            tilt_sigma: 0.0,
                            measured_relative: None,
                            outliers: 0,
                            below_range: 0,
                            beyond_range: 0,
                            patches: Vec::with_capacity(patches),
                        })
                        .collect(),
                    own: vec![OwnPlane::default(); references],
                    used: 0,
                    // One more: the anchor's.
                    pairs: Vec::with_capacity(references + 1),
                    turn: false,
                    state: TrackedFrame::default(),
                    hindsight_mm: None,
                })
                .collect();
            self.refined_from = None;
            self.scratch = (Vec::with_capacity(patches), Vec::with_capacity(patches));
            self.rows = vec![(0, 0); patches];
            self.estimates = Vec::with_capacity(patches);
            self.inliers = Vec::with_capacity(patches);
        }
        self.pitch_mm = g.vector_pitch_mm;
        self.spacing_mm = g.axial_spacing_mm;
        let index = self.frames;
        let slot = index % depth;
        {
            let s = &mut self.slots[slot];
            for (i, e) in s.intensity.iter_mut().zip(&frame.data) {
                *i = e * e;
            }
            s.sums.fill(&s.intensity, nv, ns);
            if self.noise_compensation {
                s.noise.fill(&frame.noise, nv, ns);
            }
            s.index = index;
        }
        let h = index % HISTORY;
        self.made[h].index = index;
        self.made[h].measured = measured;
        self.made[h].used = 0;
        self.made[h].pairs.clear();
        self.made[h].turn = false;
        self.made[h].hindsight_mm = None;
        self.choose_lags(index);
        // The adaptive references left out of the plane still say which way they missed the
        // curves' range (held still, every patch reads above it and none is read).
        let mut missed = (0, 0);
        for r in 0..self.lags.len() {
            let k = self.lags[r];
            let u = self.made[h].used;
            if self.slots[(index - k) % depth].index != index - k {
                continue;
            }
            let used = self.fit(slot, (index - k) % depth, h, u, k);
            // From the patches `fit` just matched.
            let pair = self.pair_distance(k);
            self.made[h].pairs.push(pair);
            if used {
                self.made[h].used += 1;
            } else if !self.short.contains(&k) {
                let f = &self.made[h].fits[u];
                missed = (missed.0 + f.below_range, missed.1 + f.beyond_range);
            }
        }
        if let Some(back) = self.anchor_back(index) {
            match_slots(
                &self.grid,
                (&self.slots[slot], &self.anchor),
                (nv, ns, self.spacing_mm),
                &mut self.matches,
            );
            let pair = self.pair_distance(back);
            self.made[h].pairs.push(pair);
        }
        self.frames += 1;
        self.resolve(index);
        self.measure_speed(h, missed);
        let mut tracked = self.combine(index);
        tracked.speed_mm_per_frame = self.speed;
        let (lo, hi) = self.window;
        tracked.step_range = if self.speed * (MAX_LAG as f64) < lo {
            StepRange::Below
        } else if self.speed > hi {
            StepRange::Above
        } else {
            StepRange::Within
        };
        self.made[h].state = tracked;
        self.search_turn(index);
        self.replace_unseen(index);
        self.pin_anchor(index);
        self.made[h].state
    }

    /// How far back the anchor is from frame `index`, when the frame needs it — every one of
    /// its references lies at the hold's place, where none can tell a turn from going on (a
    /// slow turn is told by the ring's frames before it; a pair across a second or more reads
    /// the hand's in-plane motion as distance) — and it is beyond the ring, its place still
    /// among the kept states (for [`TURN_SEARCH`] frames more: the search re-places them
    /// against it).
    fn anchor_back(&self, index: usize) -> Option<usize> {
        let a = self.anchor.index;
        (a != usize::MAX && index > a)
            .then(|| index - a)
            .filter(|&back| back > MAX_LAG && back < HISTORY - TURN_SEARCH)
            .filter(|_| {
                self.lags.iter().all(|&k| {
                    (self.state_of(index - k).elevation_mm - self.hold_mm).abs()
                        < ANCHOR_SEPARATION_MM
                })
            })
    }

    /// After [`ANCHOR_AFTER_HELD`] frames in a row held ([`HELD_MM_PER_FRAME`]), keeps the
    /// newest frame of the ring at least [`ANCHOR_SEPARATION_MM`] from the held one as the
    /// anchor, unless the anchor kept is still usable and within the
    /// curves' window of it. Copies one frame per hold.
    fn pin_anchor(&mut self, index: usize) {
        let s = self.state_of(index);
        // Held: its references measure less than HELD_MM_PER_FRAME a frame, or the track moved
        // less than HELD_TRACK_MM_PER_FRAME a frame over the last ANCHOR_AFTER_HELD frames — a
        // hold's references read the floor's tremor as motion for as long as the ring holds
        // frames from before it, and an anchor pinned only after those are gone finds none.
        let track_held = index >= ANCHOR_AFTER_HELD
            && (s.elevation_mm - self.state_of(index - ANCHOR_AFTER_HELD).elevation_mm).abs()
                < HELD_TRACK_MM_PER_FRAME * ANCHOR_AFTER_HELD as f64;
        if s.speed_mm_per_frame >= HELD_MM_PER_FRAME && !track_held {
            self.held_frames = 0;
            return;
        }
        self.held_frames += 1;
        if self.held_frames < ANCHOR_AFTER_HELD {
            return;
        }
        let a = self.anchor.index;
        let kept = a != usize::MAX
            && index - a < HISTORY - TURN_SEARCH
            && (self.state_of(a).elevation_mm - s.elevation_mm).abs() <= self.window.1;
        if kept {
            return;
        }
        let depth = self.slots.len();
        let found = (1..depth.min(index + 1)).map(|k| index - k).find(|&j| {
            self.slots[j % depth].index == j
                && (self.state_of(j).elevation_mm - s.elevation_mm).abs() >= ANCHOR_SEPARATION_MM
        });
        if let Some(j) = found {
            self.anchor.copy_from(&self.slots[j % depth]);
            self.hold_mm = s.elevation_mm;
        }
    }

    /// Frame `index`'s references into `lags`: the fixed ones, then [`ADAPTIVE_REFERENCES`]
    /// lags whose believed separation from it (the last frame's place plus the speed it
    /// measured, `measure_speed`) reaches the thirds of the curves' informative window — the
    /// first frame of the current leg when none does (held, at the start, or just turned) —
    /// each distinct and at most [`MAX_LAG`] back. A leg begins at the furthest point of the
    /// last turn believed within reach, else [`MAX_LAG`] back.
    fn choose_lags(&mut self, index: usize) {
        self.lags.clear();
        self.lags
            .extend(self.short.iter().copied().filter(|&k| k >= 1 && k <= index));
        let oldest = index.min(MAX_LAG);
        // Only the current leg's frames: a probe coming back passes again the places it went
        // through before the turn, so a frame from then believed far may be where the probe is
        // now (read "near", it stalls the track there; on 1 mm/s sweeps held before the turn
        // the stalled return was then taken for going on, −200 %). From the furthest point
        // the distance only grows while the leg lasts.
        let leg = (1..oldest)
            .find(|&k| self.made[(index - k) % HISTORY].turn)
            .map_or(oldest, |k| k + 1);
        let speed = self.speed;
        let (lo, hi) = self.window;
        for j in 0..ADAPTIVE_REFERENCES {
            let target = lo + (hi - lo) * (j + 1) as f64 / (ADAPTIVE_REFERENCES + 1) as f64;
            // By place, not by lag: the newest frame believed at least `target` from where this
            // one is expected (a step on from the last). Held or creeping, that reaches back to
            // before the hold, so the first frames moving again are read against frames that
            // tell on from back; from the speed alone (target / speed frames back) a hold's
            // decaying speed sent them to frames beyond the curves' reach, or to held ones. So
            // does the leg's first frame when no frame is far enough.
            let wanted = index
                .checked_sub(1)
                .map(|last| {
                    let from = self.state_of(last).elevation_mm;
                    let apart = |k: usize| (from - self.state_of(index - k).elevation_mm).abs();
                    (2..=leg)
                        .find(|&k| apart(k) + speed >= target)
                        .unwrap_or(leg)
                })
                .unwrap_or(oldest);
            // The nearest lag not taken yet, older first.
            let free = (wanted..=oldest)
                .chain((1..wanted).rev())
                .find(|k| !self.lags.contains(k));
            if let Some(k) = free {
                self.lags.push(k);
            }
        }
    }

    /// The speed for the next frame's references from frame `h`'s fits: the median of
    /// distance / frames back over the references the curves read well; with none, faster
    /// when most patches were beyond the range (the references were too far back), slower
    /// when below it (too near) down to a standstill, unchanged otherwise — counted over the
    /// adaptive references whether or not they were used (`missed`: those left out).
    fn measure_speed(&mut self, h: usize, missed: (usize, usize)) {
        let m = &self.made[h];
        let fits = &m.fits[..m.used];
        self.scratch.0.clear();
        self.scratch.0.extend(
            fits.iter()
                .filter(|f| f.offset_sigma_mm < WELL_READ_SIGMA_MM)
                .map(|f| f.offset_mm / f.back as f64),
        );
        let (lo, hi) = self.window;
        let slowest = lo / (2 * MAX_LAG) as f64;
        if !self.scratch.0.is_empty() {
            self.speed = median_in_place(&mut self.scratch.0);
        } else {
            // The adaptive references say which way they missed (the fixed ones are where
            // they are, whatever the speed).
            let (below, beyond) = fits
                .iter()
                .filter(|f| !self.short.contains(&f.back))
                .fold(missed, |(a, b), f| (a + f.below_range, b + f.beyond_range));
            if beyond > below {
                self.speed = (self.speed * 2.0).max(slowest);
            } else if below > beyond {
                // Below the range even this far back: held (or creeping slower than the
                // oldest reference can tell), so the track holds too.
                self.speed = if self.speed / 2.0 < slowest {
                    0.0
                } else {
                    self.speed / 2.0
                };
            }
        }
        self.speed = self.speed.min(2.0 * hi);
    }

    /// The elevational speed (mm per frame, unsigned) over the 8 frames before `index`.
    fn recent_speed(&self, index: usize) -> f64 {
        match index.checked_sub(1) {
            Some(prev) if prev >= 1 => {
                let m = prev.min(8);
                (self.state_of(prev).elevation_mm - self.state_of(prev - m).elevation_mm).abs()
                    / m as f64
            }
            _ => 0.0,
        }
    }

    /// Where frame `index` is expected (one frame on at the recent speed in the believed
    /// direction), and the place it moves away from: the frame far enough back that the motion
    /// since is above the curves' noise (the lower end of their window).
    fn expected(&self, index: usize, direction: f64) -> (f64, f64) {
        let Some(prev) = index.checked_sub(1) else {
            return (0.0, 0.0);
        };
        let speed = self.recent_speed(index);
        let oldest = index.min(MAX_LAG);
        let back = if speed > 1e-6 {
            ((self.window.0 / speed).ceil() as usize).clamp(1, oldest)
        } else {
            oldest
        };
        (
            self.state_of(prev).elevation_mm + direction * speed,
            self.state_of(index - back).elevation_mm,
        )
    }

    fn state_of(&self, index: usize) -> TrackedFrame {
        self.made[index % HISTORY].state
    }

    /// The direction of motion believed before frame `index` (forward at the start).
    fn direction_before(&self, index: usize) -> f64 {
        match index.checked_sub(1) {
            Some(prev) => self.state_of(prev).direction,
            None => 1.0,
        }
    }

    /// Frame `index`'s planes against its references: where both frames have a measured
    /// orientation, the sensor's relative tilt and yaw fix the slopes and the distances go
    /// through the RANSAC filter; elsewhere the images' own plane.
    fn resolve(&mut self, index: usize) {
        let h = index % HISTORY;
        let direction = self.direction_before(index);
        let current = self.made[h].measured;
        let (predicted, _) = self.expected(index, direction);
        for i in 0..self.made[h].used {
            let back = self.made[h].fits[i].back;
            // The side of the reference f is on: the relative slopes take its sign.
            let s = if back == 1 {
                direction
            } else {
                let own = self.made[h].own[i].offset_mm;
                side(
                    predicted,
                    self.state_of(index - back).elevation_mm,
                    own,
                    direction,
                )
            };
            let reference = &self.made[(index - back) % HISTORY];
            let relative = match (current, reference.measured) {
                (Some(c), Some(r)) if reference.index == index - back => Some(r.inverse() * c),
                _ => None,
            };
            let own = self.made[h].own[i];
            let fit = &mut self.made[h].fits[i];
            let plane = relative.and_then(|relative| {
                // The sensor's relative tilt and yaw fix the slopes; distances are magnitudes,
                // so the slopes take the current direction of motion's sign (see `combine`).
                let [tilt, yaw, _] = tilt_yaw_roll(&relative);
                let (b, c) = crate::drift::ransac::slopes(s * tilt, s * yaw);
                self.estimates.clear();
                // With the tilt measured, the shift it adds to each depth's reading (the curved
                // wavefront's, `PatchEstimate::tilt_lever_mm`) is known and taken out.
                self.estimates.extend(
                    fit.patches
                        .iter()
                        .filter(|p| p.sigma_mm < EXCLUDED_SIGMA_MM)
                        .map(|p| DistanceEstimate {
                            x_mm: p.x_mm,
                            y_mm: p.y_mm,
                            distance_mm: p.distance_mm - c * (p.tilt_lever_mm - p.y_mm),
                            sd_mm: p.sigma_mm,
                        }),
                );
                let slopes = MeasuredSlopes {
                    b,
                    c,
                    b_sd: MEASURED_ANGLE_SIGMA,
                    c_sd: MEASURED_ANGLE_SIGMA,
                };
                filter(&self.estimates, slopes, &mut self.inliers)
                    .map(|plane| (plane, s * tilt, s * yaw))
            });
            fit.measured_relative = plane.and(relative);
            match plane {
                Some((plane, tilt, yaw)) => {
                    fit.offset_mm = plane.a;
                    fit.offset_sigma_mm = plane.a_sd;
                    fit.tilt = tilt;
                    fit.yaw = yaw;
                    fit.tilt_sigma = MEASURED_ANGLE_SIGMA;
                    fit.yaw_sigma = MEASURED_ANGLE_SIGMA;
                    fit.outliers = plane.outliers;
                }
                // No estimate to filter (every patch left out): the images' plane, which
                // weighs as little.
                None => {
                    fit.offset_mm = own.offset_mm;
                    fit.offset_sigma_mm = own.offset_sigma_mm;
                    fit.tilt = own.tilt;
                    fit.yaw = own.yaw;
                    fit.tilt_sigma = own.tilt_sigma;
                    fit.yaw_sigma = own.yaw_sigma;
                    fit.outliers = 0;
                }
            }
            // The frame is placed by its pair distances, not by the filter's offset: the offset
            // is censored to the curves' window and, with the contrast factor, read 3 % longer
            // than the pairs and missed a turn on the paper's data sets (docs/drift-correction.md).
        }
    }

    fn combine(&mut self, index: usize) -> TrackedFrame {
        let turn = if self.made[index % HISTORY].turn {
            -1.0
        } else {
            1.0
        };
        let direction = turn * self.direction_before(index);
        let mut t = TrackedFrame {
            index,
            direction,
            ..TrackedFrame::default()
        };
        if index == 0 {
            return t;
        }
        let made = &self.made[index % HISTORY];
        let fits = &made.fits[..made.used];
        let prev = self.state_of(index - 1);
        // Where f is: placed by its pair distances on the believed side (`place_from_pairs`);
        // the direction turns only in `search_turn`.
        let placed = self.place_from_pairs(index, direction);
        let predicted = match placed {
            Some((z, _)) => z,
            None => self.expected(index, direction).0,
        };
        // Each reference proposes base ± step on the side of it f is predicted on, with the
        // base's accumulated variance plus the step's; inverse-variance fusion then favours long
        // baselines for slowly changing quantities (tilt and yaw), where short ones add up their
        // errors frame after frame.
        let owns = &made.own[..made.used];
        let fuse = |pick: &Proposal| {
            let (mut w_sum, mut v_sum) = (0.0, 0.0);
            for (f, own) in fits.iter().zip(owns) {
                let b = self.state_of(index - f.back);
                let s = if f.back == 1 {
                    direction
                } else {
                    side(predicted, b.elevation_mm, f.offset_mm, direction)
                };
                let (value, var) = pick(&b, f, own, s);
                let w = 1.0 / var.max(1e-12);
                w_sum += w;
                v_sum += w * value;
            }
            (w_sum > 0.0).then(|| (v_sum / w_sum, 1.0 / w_sum))
        };
        let z = match placed {
            Some((z, step_var)) => Some((z, prev.elevation_var + step_var)),
            None => fuse(&|b, f, _, s| {
                (
                    b.elevation_mm + s * f.offset_mm,
                    b.elevation_var + f.offset_sigma_mm.powi(2),
                )
            }),
        };
        let tilt = fuse(&|b, f, _, s| (proposed(b, f, s).0, b.tilt_var + f.tilt_sigma.powi(2)));
        let yaw = fuse(&|b, f, _, s| (proposed(b, f, s).1, b.yaw_var + f.yaw_sigma.powi(2)));
        // The images' own yaw, each reference weighted by the images' own accumulated
        // variance of it, as the images alone would fuse it.
        let image_yaw = fuse(&|b, _, own, s| {
            (
                b.image_yaw + s * own.yaw,
                b.image_yaw_var + own.yaw_sigma.powi(2),
            )
        });
        match (z, tilt, yaw, image_yaw) {
            (Some(z), Some(tilt), Some(yaw), Some(image_yaw)) => {
                (t.elevation_mm, t.elevation_var) = z;
                (t.tilt, t.tilt_var) = tilt;
                (t.yaw, t.yaw_var) = yaw;
                (t.image_yaw, t.image_yaw_var) = image_yaw;
            }
            // No reference read well (the probe faster than the curves can follow, or held
            // longer than the references reach back): on at the recent speed, the orientation
            // held, the elevation as uncertain as a step.
            _ => {
                // With both orientations measured the orientation is not held but turned as
                // the sensor saw it (a sweep starting from rest has frames no reference reads;
                // the hand's tilt over them would be lost to every frame after).
                let previous = &self.made[(index - 1) % HISTORY];
                let (tilt, yaw) = match (made.measured, previous.measured) {
                    (Some(m), Some(p)) if previous.index == index - 1 => {
                        let [tilt, yaw, _] = composed(&prev, p.inverse() * m);
                        (tilt, yaw)
                    }
                    _ => (prev.tilt, prev.yaw),
                };
                (t.elevation_mm, t.tilt, t.yaw) = (predicted, tilt, yaw);
                (t.image_yaw, t.image_yaw_var) = (prev.image_yaw, prev.image_yaw_var);
                let step = predicted - prev.elevation_mm;
                (t.elevation_var, t.tilt_var, t.yaw_var) = (
                    prev.elevation_var + step * step,
                    prev.tilt_var,
                    prev.yaw_var,
                );
            }
        }
        // In-plane motion against the previous frame: median displacement, roll by least squares.
        (t.lateral_mm, t.axial_mm, t.roll) = (prev.lateral_mm, prev.axial_mm, prev.roll);
        if let Some(f1) = fits.iter().find(|f| f.back == 1) {
            let (dx, dy) = &mut self.scratch;
            dx.clear();
            dy.clear();
            dx.extend(f1.patches.iter().map(|p| p.dx_mm));
            dy.extend(f1.patches.iter().map(|p| p.dy_mm));
            let median = |v: &mut Vec<f64>| {
                v.sort_unstable_by(f64::total_cmp);
                v.get(v.len() / 2).copied().unwrap_or(0.0)
            };
            let (mx, my) = (median(dx), median(dy));
            let (num, den) = f1.patches.iter().fold((0.0, 0.0), |(n, d), p| {
                (
                    n + p.x_mm * (p.dy_mm - my) - p.y_mm * (p.dx_mm - mx),
                    d + p.x_mm * p.x_mm + p.y_mm * p.y_mm,
                )
            });
            t.lateral_mm -= mx;
            t.axial_mm -= my;
            t.roll -= if den > 0.0 { num / den } else { 0.0 };
        }
        t
    }

    /// The pair distance of the patches just matched (`matches`) against the frame `back`.
    fn pair_distance(&mut self, back: usize) -> PairDistance {
        let (curves, reach) = (&self.curves, self.pair_reach_mm);
        let (d, dev) = &mut self.scratch;
        d.clear();
        d.extend(self.matches.iter().map(|m| {
            let d = curves.distance(m.correlation, m.depth_mm).0;
            (d / curves.contrast_factor(m.contrast)).min(reach)
        }));
        if d.is_empty() {
            return PairDistance {
                back,
                distance_mm: reach,
                sigma_mm: f64::INFINITY,
            };
        }
        let n = d.len() as f64;
        let median = median_in_place(d);
        dev.clear();
        dev.extend(d.iter().map(|x| (x - median).abs()));
        // The median's standard error: 1.25 σ/√n, σ ≈ 1.4826 MAD.
        let sigma = 1.2533 * 1.4826 * median_in_place(dev) / n.sqrt();
        PairDistance {
            back,
            distance_mm: median,
            sigma_mm: sigma,
        }
    }

    /// The images' plane fit of slot `cur` against slot `reference` into the patches of
    /// `made[h].fits[r]` and `made[h].own[r]`; false when the patches do not determine a plane.
    fn fit(&mut self, cur: usize, reference: usize, h: usize, r: usize, back: usize) -> bool {
        let (nv, ns) = (self.vectors, self.samples);
        let (cx, cy) = (
            (nv - 1) as f64 * self.pitch_mm / 2.0,
            (ns - 1) as f64 * self.spacing_mm / 2.0,
        );
        match_slots(
            &self.grid,
            (&self.slots[cur], &self.slots[reference]),
            (nv, ns, self.spacing_mm),
            &mut self.matches,
        );
        let g = &self.grid;
        let fit = &mut self.made[h].fits[r];
        fit.back = back;
        fit.patches.clear();
        (fit.below_range, fit.beyond_range) = (0, 0);
        for m in &self.matches {
            let x = (m.vector as f64 + (g.patch_vectors - 1) as f64 / 2.0) * self.pitch_mm;
            let mut rho = m.correlation;
            let mut noisy = false;
            if self.noise_compensation {
                if let Some(cal) = self.curves.signal_fraction(m.depth_mm) {
                    let (pv, ps) = (g.patch_vectors, g.patch_samples);
                    let eta = |slot: &Slot| {
                        let i = slot.sums.stats(m.vector, m.sample, pv, ps).0;
                        let n = slot.noise.stats(m.vector, m.sample, pv, ps).0;
                        if i > 0.0 && n.is_finite() {
                            (1.0 - n / i).clamp(0.0, 1.0)
                        } else {
                            cal
                        }
                    };
                    let (c, rf) = (&self.slots[cur], &self.slots[reference]);
                    let loss = eta(c) * eta(rf);
                    noisy = loss < MIN_NOISE_FACTOR;
                    rho = (rho * cal * cal / loss.max(MIN_NOISE_FACTOR)).min(0.999);
                }
            }
            // The correlation a patch of contrast 1 would have read (the curves' own).
            let factor = self.curves.contrast_factor(m.contrast);
            if factor != 1.0 {
                let (read, _) = self.curves.distance(rho, m.depth_mm);
                rho = self
                    .curves
                    .correlation(read / factor, m.depth_mm)
                    .0
                    .min(0.999);
            }
            let (d, slope) = self.curves.distance(rho, m.depth_mm);

            let sigma_rho = (1.0 - rho * rho).max(0.01) / PATCH_SPECKLE_CELLS.sqrt();
            let mut sigma = if slope < -1e-6 {
                sigma_rho / -slope
            } else {
                EXCLUDED_SIGMA_MM
            };
            // Not fully developed speckle, or mostly noise: left out of the plane (see
            // `with_speckle_selection`, `with_noise_compensation`).
            fit.below_range += usize::from(rho > RHO_CEIL);
            fit.beyond_range += usize::from(rho < RHO_FLOOR);
            // The tilt's correlation fit (`correlation_tilt`) leaves out the patches that are
            // not speckle — once their contrast is divided out: without that, a patch's
            // contrast and its correlation go together, and leaving patches out on their
            // contrast tilted the plane (+1.8° on linear-sweep-tissue, every seed of six).
            let speckle =
                self.curves.contrast_slope.is_none() || m.contrast <= MAX_SPECKLE_CONTRAST;
            let usable = !noisy && speckle;
            if !usable
                || !(RHO_FLOOR..=RHO_CEIL).contains(&rho)
                || self.max_contrast.is_some_and(|limit| m.contrast > limit)
            {
                sigma = EXCLUDED_SIGMA_MM;
            }
            fit.patches.push(PatchEstimate {
                x_mm: x - cx,
                y_mm: m.depth_mm - cy,
                tilt_lever_mm: m.depth_mm - cy + self.curves.tilt_shift_mm(m.depth_mm),
                correlation: rho,
                distance_mm: d,
                sigma_mm: sigma.min(EXCLUDED_SIGMA_MM),
                dx_mm: m.dv * self.pitch_mm,
                dy_mm: m.ds * self.spacing_mm,
                usable,
            });
        }
        // A depth row with more than a third of its patches out of the curves' range is left
        // out whole: keeping the rest of it would keep only the patches that happened inside
        // (near the floor the better correlated ones, read too short; near the top the
        // worse, too long) and bias the row's distance.
        let first_s = depth_range(g, ns, self.spacing_mm).0;
        for r in self.rows.iter_mut() {
            *r = (0, 0);
        }
        let row_of = |m: &PatchMatch| (m.sample - first_s) / g.step_samples;
        for (m, p) in self.matches.iter().zip(&fit.patches) {
            let r = &mut self.rows[row_of(m)];
            r.0 += 1;
            r.1 += usize::from(!(RHO_FLOOR..=RHO_CEIL).contains(&p.correlation));
        }
        for (m, p) in self.matches.iter().zip(fit.patches.iter_mut()) {
            let (total, out) = self.rows[row_of(m)];
            if out * 3 > total {
                p.sigma_mm = EXCLUDED_SIGMA_MM;
            }
        }
        // Weighted least squares d = a + b x + c y.
        let mut ata = Matrix3::zeros();
        let mut atb = Vector3::zeros();
        for p in &fit.patches {
            let w = 1.0 / (p.sigma_mm * p.sigma_mm);
            let row = Vector3::new(1.0, p.x_mm, p.tilt_lever_mm);
            ata += row * row.transpose() * w;
            atb += row * (p.distance_mm * w);
        }
        let Some(inv) = ata.try_inverse() else {
            return false;
        };
        let mut sol = inv * atb;
        // The tilt from the correlations themselves; the offset, the yaw and the uncertainties
        // stay the distance fit's (see `correlation_tilt`).
        if let Some(c) = self.correlation_tilt(&self.made[h].fits[r].patches, sol) {
            sol[2] = c;
        }
        // Mostly beyond the curves' range: the few patches left in are the uncorrelated ones
        // that happened above the floor, read as too short a distance with too much confidence.
        // Not f − 1: faster than the curves can follow, its deep patches are all there is.
        // And a plane needs a few patches the curves read at all.
        let fit = &self.made[h].fits[r];
        let read = fit
            .patches
            .iter()
            .filter(|p| p.sigma_mm < EXCLUDED_SIGMA_MM)
            .count();
        if read < MIN_READ_PATCHES
            || back > 1 && fit.beyond_range * BEYOND_RANGE_DENOMINATOR > fit.patches.len()
        {
            return false;
        }
        self.made[h].own[r] = OwnPlane {
            offset_mm: sol[0],
            offset_sigma_mm: inv[(0, 0)].max(0.0).sqrt(),
            yaw_sigma: inv[(1, 1)].max(0.0).sqrt(),
            tilt_sigma: inv[(2, 2)].max(0.0).sqrt(),
            yaw: -sol[1].atan(),
            tilt: sol[2].atan(),
        };
        true
    }
}

impl SensorlessTracker {
    /// The plane's depth slope c (tilt = atan c) fitted in the correlation domain: every usable
    /// patch's correlation against the curve's at the plane's distance there, σ_ρ from the
    /// curve's correlation (Gauss–Newton on a, b, c from the distance fit `start`); `None` when
    /// it does not improve on the start.
    ///
    /// Why: the distance fit keeps only the patches whose correlation falls inside the curves'
    /// window, a selection on the measured value that biases each depth differently — near the
    /// window's top only the less correlated patches of a depth are in (read long), near its
    /// floor only the better correlated (read short) — and the deep rows sit near the top
    /// (their curves fall slowest), so every pair got the same spurious tilt, adding up along
    /// the sweep. In the correlation domain nothing is selected on the measurement: a patch on
    /// the curve's flat top weighs little because the curve's slope there is small, not because
    /// it was dropped. Across the image (yaw) the window selects alike at every column, so the
    /// distance fit's yaw has no such bias, and the correlation fit's was noisier (worst yaw
    /// error on the paper's data sets 4.2° against 2.8°). The offset and the uncertainties stay
    /// the distance fit's too: the direction logic, the speed and the fusion of references rest
    /// on them (the correlation fit's own covariance trusts the short references more, whose
    /// tilt errors add up more often).
    fn correlation_tilt(&self, patches: &[PatchEstimate], start: Vector3<f64>) -> Option<f64> {
        let cy = (self.samples - 1) as f64 * self.spacing_mm / 2.0;
        // χ², normal matrix and gradient of the correlation misfit at plane `p`.
        let misfit = |p: &Vector3<f64>| {
            let (mut chi2, mut ata, mut atb) = (0.0, Matrix3::zeros(), Vector3::zeros());
            for q in patches.iter().filter(|q| q.usable) {
                let row = Vector3::new(1.0, q.x_mm, q.tilt_lever_mm);
                let d = row.dot(p);
                let (model, slope) = self.curves.correlation(d.abs(), q.y_mm + cy);
                let sigma =
                    (1.0 - model * model).max(0.02) / PATCH_SPECKLE_CELLS.sqrt() + CURVE_RHO_SIGMA;
                let (res, w) = (q.correlation - model, 1.0 / (sigma * sigma));
                let j = row * (slope * d.signum());
                chi2 += res * res * w;
                ata += j * j.transpose() * w;
                atb += j * (res * w);
            }
            (chi2, ata, atb)
        };
        let (start_chi2, mut ata, mut atb) = misfit(&start);
        let (mut p, mut chi2) = (start, start_chi2);
        for _ in 0..CORRELATION_FIT_ITERATIONS {
            let step = ata.try_inverse()? * atb;
            p += step;
            (chi2, ata, atb) = misfit(&p);
            if step.norm() < 1e-5 {
                break;
            }
        }
        (chi2 < start_chi2 && p.iter().all(|v| v.is_finite())).then_some(p[2])
    }
}

/// The median of `v` (reordered; not empty), without allocating.
pub(super) fn median_in_place(v: &mut [f64]) -> f64 {
    let n = v.len();
    let (_, m, _) = v.select_nth_unstable_by(n / 2, f64::total_cmp);
    *m
}

/// The tilt, yaw and roll (rad) of a frame whose reference has state `base` and whose rotation
/// from the reference's B-scan was measured as `relative`: the two rotations composed, in the
/// angles [`SensorlessTracker::pose`] takes.
fn composed(base: &TrackedFrame, relative: UnitQuaternion<f64>) -> [f64; 3] {
    tilt_yaw_roll(&(rotation(base.tilt, base.yaw, base.roll) * relative))
}

/// The tilt and yaw (rad) a reference with state `base` proposes for the frame its fit `fit` is
/// against, on side `s` of it: the reference's orientation composed with the measured rotation
/// between them, or without one the reference's angles plus the pair's plane's.
fn proposed(base: &TrackedFrame, fit: &ReferenceFit, s: f64) -> (f64, f64) {
    match fit.measured_relative {
        Some(relative) => {
            let [tilt, yaw, _] = composed(base, relative);
            (tilt, yaw)
        }
        None => (base.tilt + s * fit.tilt, base.yaw + s * fit.yaw),
    }
}

/// The side (±1) of a reference at `base`, `distance` away, that a frame predicted at
/// `predicted` is on: the one of base ± distance nearer the prediction — unless the prediction
/// is too near the base to tell them apart (the probe leaving a place it was held at, where
/// the prediction is the hold), then the direction of motion.
fn side(predicted: f64, base: f64, distance: f64, direction: f64) -> f64 {
    let ahead = predicted - base;
    if ahead.abs() > 0.5 * distance {
        ahead.signum()
    } else {
        direction
    }
}

/// One patch matched against a reference.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PatchMatch {
    /// First vector and sample of the patch in the new frame.
    pub vector: usize,
    pub sample: usize,
    /// Patch centre depth, mm.
    pub depth_mm: f64,
    /// Correlation after in-plane alignment, and the alignment (vectors, samples).
    pub correlation: f64,
    pub dv: f64,
    pub ds: f64,
    /// Intensity contrast (sd / mean) of the patch in the new frame: 1 for fully developed
    /// speckle, above for a patch dominated by a few strong scatterers.
    pub contrast: f64,
}

/// Every patch of the grid of intensity frame `cur` matched against `reference` (both
/// `vectors × samples`, axial spacing `spacing_mm`). Allocates; the tracker uses
/// `match_patches_into` with its own buffers.
pub fn match_patches(
    g: &PatchGrid,
    cur: &[f32],
    reference: &[f32],
    vectors: usize,
    samples: usize,
    spacing_mm: f64,
) -> Vec<PatchMatch> {
    let mut g = g.clone();
    g.search_vectors = g.search_vectors.min(MAX_SEARCH_VECTORS);
    g.search_samples = g.search_samples.min(MAX_SEARCH_SAMPLES);
    let (mut a, mut b) = (
        PrefixSums::zeroed(vectors, samples),
        PrefixSums::zeroed(vectors, samples),
    );
    a.fill(cur, vectors, samples);
    b.fill(reference, vectors, samples);
    let mut out = Vec::new();
    match_patches_into(
        &g,
        (cur, &a),
        (reference, &b),
        vectors,
        samples,
        spacing_mm,
        &mut out,
    );
    out
}

/// The patches of the grid (how many `match_patches_into` can produce).
fn patch_count(g: &PatchGrid, vectors: usize, samples: usize, spacing_mm: f64) -> usize {
    let (first_s, last_s) = depth_range(g, samples, spacing_mm);
    let rows = if last_s >= first_s {
        (last_s - first_s) / g.step_samples + 1
    } else {
        0
    };
    let cols = vectors.saturating_sub(g.patch_vectors + 2 * g.search_vectors) / g.step_vectors + 1;
    rows * cols
}

fn depth_range(g: &PatchGrid, samples: usize, spacing_mm: f64) -> (usize, usize) {
    let first_s = ((g.min_depth_mm / spacing_mm) as usize).max(g.search_samples);
    let last_s = ((g.max_depth_mm / spacing_mm) as usize)
        .min(samples.saturating_sub(g.patch_samples + g.search_samples + 1));
    (first_s, last_s)
}

/// `match_patches` into `out` (cleared first), with the frames' summed-area tables.
#[allow(clippy::too_many_arguments)]
/// The patches of the first slot's frame matched against the second's into `out`
/// ([`match_patches_into`]; the frames `vectors × samples`, `spacing_mm` apart axially).
fn match_slots(
    g: &PatchGrid,
    (cur, reference): (&Slot, &Slot),
    (vectors, samples, spacing_mm): (usize, usize, f64),
    out: &mut Vec<PatchMatch>,
) {
    match_patches_into(
        g,
        (&cur.intensity, &cur.sums),
        (&reference.intensity, &reference.sums),
        vectors,
        samples,
        spacing_mm,
        out,
    );
}

fn match_patches_into(
    g: &PatchGrid,
    (cur, cur_sums): (&[f32], &PrefixSums),
    (reference, ref_sums): (&[f32], &PrefixSums),
    vectors: usize,
    samples: usize,
    spacing_mm: f64,
    out: &mut Vec<PatchMatch>,
) {
    let (first_s, last_s) = depth_range(g, samples, spacing_mm);
    out.clear();
    let mut v0 = g.search_vectors;
    while v0 + g.patch_vectors + g.search_vectors <= vectors {
        let mut s0 = first_s;
        while s0 <= last_s {
            if let Some((correlation, dv, ds, contrast)) =
                patch(g, samples, cur, reference, (cur_sums, ref_sums), v0, s0)
            {
                let depth_mm = (s0 as f64 + (g.patch_samples - 1) as f64 / 2.0) * spacing_mm;
                out.push(PatchMatch {
                    vector: v0,
                    sample: s0,
                    depth_mm,
                    correlation,
                    dv,
                    ds,
                    contrast,
                });
            }
            s0 += g.step_samples;
        }
        v0 += g.step_vectors;
    }
}

/// Sums and sums of squares over every rectangle of a frame in O(1) (summed-area tables), so
/// the statistics of each shifted patch cost four look-ups instead of a pass over the patch.
struct PrefixSums {
    samples: usize,
    sum: Vec<f64>,
    sq: Vec<f64>,
}

impl PrefixSums {
    fn zeroed(vectors: usize, samples: usize) -> PrefixSums {
        let w = samples + 1;
        PrefixSums {
            samples,
            sum: vec![0.0; (vectors + 1) * w],
            sq: vec![0.0; (vectors + 1) * w],
        }
    }

    /// `other`'s tables, sized alike.
    fn copy_from(&mut self, other: &PrefixSums) {
        self.samples = other.samples;
        self.sum.copy_from_slice(&other.sum);
        self.sq.copy_from_slice(&other.sq);
    }

    /// The tables of `data` (`vectors × samples`, as sized by `zeroed`).
    fn fill(&mut self, data: &[f32], vectors: usize, samples: usize) {
        let w = samples + 1;
        let (sum, sq) = (&mut self.sum, &mut self.sq);
        for v in 0..vectors {
            let (mut row, mut row_sq) = (0.0, 0.0);
            for s in 0..samples {
                let x = data[v * samples + s] as f64;
                row += x;
                row_sq += x * x;
                sum[(v + 1) * w + s + 1] = sum[v * w + s + 1] + row;
                sq[(v + 1) * w + s + 1] = sq[v * w + s + 1] + row_sq;
            }
        }
    }

    /// Mean and standard deviation of the `nv × ns` patch at (v, s).
    fn stats(&self, v: usize, s: usize, nv: usize, ns: usize) -> (f64, f64) {
        let w = self.samples + 1;
        let rect = |t: &[f64]| {
            t[(v + nv) * w + s + ns] - t[v * w + s + ns] - t[(v + nv) * w + s] + t[v * w + s]
        };
        let n = (nv * ns) as f64;
        let mean = rect(&self.sum) / n;
        (mean, (rect(&self.sq) / n - mean * mean).max(0.0).sqrt())
    }
}

/// Σ aᵢbᵢ in f64 over eight independent partial sums: the patch correlations' inner loop (most of
/// the tracker's time), which a single running sum would serialise on the adder's latency
/// (measured: the daemon's tracking step at full geometry, p50 7.7 ms with one sum).
fn dot(a: &[f32], b: &[f32]) -> f64 {
    const LANES: usize = 8;
    let mut partial = [0.0f64; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(&x, &y)| x as f64 * y as f64)
        .sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..LANES {
            partial[i] += x[i] as f64 * y[i] as f64;
        }
    }
    partial.iter().sum::<f64>() + tail
}

/// Correlation peak of the patch at (v0, s0) of `cur` against `reference` over the search
/// window, refined by parabolas; with the displacement (vectors, samples) of the peak.
fn patch(
    g: &PatchGrid,
    ns: usize,
    cur: &[f32],
    reference: &[f32],
    (cur_sums, ref_sums): (&PrefixSums, &PrefixSums),
    v0: usize,
    s0: usize,
) -> Option<(f64, f64, f64, f64)> {
    let (pv, ps) = (g.patch_vectors, g.patch_samples);
    let (m1, s1) = cur_sums.stats(v0, s0, pv, ps);
    if s1 <= 0.0 {
        return None;
    }
    let (sv, ss) = (g.search_vectors as isize, g.search_samples as isize);
    let width = (2 * ss + 1) as usize;
    let mut grid = [f64::NEG_INFINITY; SEARCH_CELLS];
    let mut best = (f64::NEG_INFINITY, 0isize, 0isize);
    for dv in -sv..=sv {
        for ds in -ss..=ss {
            let (rv, rs) = ((v0 as isize + dv) as usize, (s0 as isize + ds) as usize);
            let (m2, s2) = ref_sums.stats(rv, rs, pv, ps);
            if s2 <= 0.0 {
                continue;
            }
            // Σxy − n·m1·m2: the means come from the tables, one pass for the products.
            let mut cross = 0.0f64;
            for k in 0..pv {
                let a = &cur[(v0 + k) * ns + s0..(v0 + k) * ns + s0 + ps];
                let b = &reference[(rv + k) * ns + rs..(rv + k) * ns + rs + ps];
                cross += dot(a, b);
            }
            let n = (pv * ps) as f64;
            let rho = (cross / n - m1 * m2) / (s1 * s2);
            grid[((dv + sv) as usize) * width + (ds + ss) as usize] = rho;
            if rho > best.0 {
                best = (rho, dv, ds);
            }
        }
    }
    let (rho, dv, ds) = best;
    if !rho.is_finite() {
        return None;
    }
    let at = |dv: isize, ds: isize| -> Option<f64> {
        if dv.abs() > sv || ds.abs() > ss {
            return None;
        }
        let r = grid[((dv + sv) as usize) * width + (ds + ss) as usize];
        r.is_finite().then_some(r)
    };
    // Parabolic refinement along each axis: position and peak value.
    let refine = |lo: Option<f64>, hi: Option<f64>| match (lo, hi) {
        (Some(l), Some(h)) => {
            let den = l - 2.0 * rho + h;
            if den < 0.0 {
                let off = (0.5 * (l - h) / den).clamp(-0.5, 0.5);
                (off, rho - 0.25 * (l - h) * off)
            } else {
                (0.0, rho)
            }
        }
        _ => (0.0, rho),
    };
    // Axially, a parabola through the logarithms (a Gaussian peak): the envelope's axial
    // correlation is a narrow pulse, and a parabola through it understates the peak when the
    // shift falls between samples — axial motion (probe pressure) then read as elevational
    // distance (docs/sensorless.md).
    let gaussian = |lo: Option<f64>, hi: Option<f64>| match (lo, hi) {
        (Some(l), Some(h)) if l > 0.0 && h > 0.0 && rho > 0.0 => {
            let (l, c, h) = (l.ln(), rho.ln(), h.ln());
            let den = l - 2.0 * c + h;
            if den < 0.0 {
                let off = (0.5 * (l - h) / den).clamp(-0.5, 0.5);
                (off, (-0.25 * (l - h) * off).exp())
            } else {
                (0.0, 1.0)
            }
        }
        _ => (refine(lo, hi).0, 1.0),
    };
    let (ov, lateral) = refine(at(dv - 1, ds), at(dv + 1, ds));
    let (os, axial_gain) = gaussian(at(dv, ds - 1), at(dv, ds + 1));
    let peak = (lateral * axial_gain).clamp(-1.0, 1.0);
    Some((peak, dv as f64 + ov, ds as f64 + os, s1 / m1))
}
