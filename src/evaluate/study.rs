//! The sensorless robustness study: a grid of generated sweeps (hand speed, speed variation,
//! pauses, length, direction changes, phantom; several seeds per cell), each rendered in memory,
//! tracked from its images alone and compared with its truth — the tracker judged on sweeps
//! nobody tuned to instead of on single sessions. Grid file format: docs/sensorless.md.
//!
//! Every sweep has a seed of its own (`first_seed` + its place in the grid), which draws its
//! phantom's structure, hand rotation, pause positions and return lengths; the same grid file
//! gives the same sweeps.

use super::sensorless::{
    elevation_and_tilt, part_error, sweep_parts, turn_hold_end, turns, PartError,
};
use crate::sensorless::tracker::{PatchGrid, SensorlessTracker, TrackedFrame};
use crate::sensorless::DecorrelationCurves;
use crate::signal::{EnvelopeConfig, EnvelopeDetector, EnvelopeError, EnvelopeFrame};
use crate::sim::phantom::{Inclusion, Plane, PointTarget};
use crate::sim::trajectory::{Pause, TrajectorySpec};
use crate::sim::{PhantomSpec, ProbeModel, Scenario};
use nalgebra::Isometry3;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The phantoms of the study.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PhantomKind {
    /// Fully developed speckle, nothing else.
    Speckle,
    /// Speckle with structure drawn per sweep: a bright inclusion, a cyst, a region of sparse
    /// scatterers, a weak specular layer and a strong point.
    Tissue,
}

impl PhantomKind {
    pub fn name(self) -> &'static str {
        match self {
            PhantomKind::Speckle => "speckle",
            PhantomKind::Tissue => "tissue",
        }
    }
}

/// The grid's axes: every combination is a cell.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Axes {
    /// Mean hand speed, mm/s.
    pub speed_mm_s: Vec<f64>,
    /// Fractional speed variation (0.3: ±30 % at 0.4 Hz).
    pub speed_variation: Vec<f64>,
    /// How many holds mid-sweep.
    pub pauses: Vec<usize>,
    /// Length of the first leg, mm.
    pub length_mm: Vec<f64>,
    /// How many times the sweep turns back (0, 1 or 2).
    pub direction_changes: Vec<usize>,
    pub phantom: Vec<PhantomKind>,
}

/// What every sweep's hand does besides the cell's motion; ranges are drawn per sweep.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Hand {
    pub tremor_mm: f64,
    pub tremor_deg: f64,
    pub pressure_mm: f64,
    /// The largest total tilt, yaw and roll over a sweep (degrees); each drawn in ±.
    pub rotation_deg: [f64; 3],
    /// A hold lasts between these (s).
    pub pause_s: [f64; 2],
    /// A leg back (or forward again) is this fraction of the first leg, drawn.
    pub return_fraction: [f64; 2],
}

impl Default for Hand {
    fn default() -> Self {
        Hand {
            tremor_mm: 0.02,
            tremor_deg: 0.1,
            pressure_mm: 0.05,
            rotation_deg: [2.0, 2.0, 1.0],
            pause_s: [0.3, 1.0],
            return_fraction: [0.4, 0.7],
        }
    }
}

/// A study grid file (TOML).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StudyGrid {
    pub name: String,
    /// Sweeps per cell, each with its own seed.
    pub seeds: usize,
    pub first_seed: u64,
    #[serde(default = "default_fps")]
    pub fps: f64,
    pub probe: ProbeModel,
    pub axes: Axes,
    #[serde(default)]
    pub hand: Hand,
}

fn default_fps() -> f64 {
    30.0
}

/// One cell of the grid.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Cell {
    pub speed_mm_s: f64,
    pub speed_variation: f64,
    pub pauses: usize,
    pub length_mm: f64,
    pub direction_changes: usize,
    pub phantom: PhantomKind,
}

impl Cell {
    /// A short label, e.g. "tissue 3 mm/s ±30% 1 pause 12 mm 1 turn".
    pub fn label(&self) -> String {
        format!(
            "{} {} mm/s ±{:.0}% {} pause{} {} mm {} turn{}",
            self.phantom.name(),
            self.speed_mm_s,
            self.speed_variation * 100.0,
            self.pauses,
            if self.pauses == 1 { "" } else { "s" },
            self.length_mm,
            self.direction_changes,
            if self.direction_changes == 1 { "" } else { "s" },
        )
    }
}

/// One sweep to run: its cell and its scenario.
#[derive(Clone, Debug)]
pub struct StudySweep {
    pub cell: usize,
    pub scenario: Scenario,
}

impl StudyGrid {
    pub fn load(file: &Path) -> Result<StudyGrid, crate::toml_file::TomlFileError> {
        let text = crate::toml_file::read_text(file)?;
        let grid: StudyGrid = crate::toml_file::parse_toml(&text, file)?;
        let invalid = |key: &str, reason: String| crate::toml_file::TomlFileError::Invalid {
            file: file.into(),
            key: key.into(),
            reason,
        };
        let a = &grid.axes;
        let empty = [
            ("axes.speed_mm_s", a.speed_mm_s.is_empty()),
            ("axes.speed_variation", a.speed_variation.is_empty()),
            ("axes.pauses", a.pauses.is_empty()),
            ("axes.length_mm", a.length_mm.is_empty()),
            ("axes.direction_changes", a.direction_changes.is_empty()),
            ("axes.phantom", a.phantom.is_empty()),
        ];
        if let Some((key, _)) = empty.iter().find(|(_, e)| *e) {
            return Err(invalid(key, "needs at least one value".into()));
        }
        if grid.seeds == 0 {
            return Err(invalid("seeds", "needs at least one sweep per cell".into()));
        }
        if let Some(c) = a.direction_changes.iter().find(|&&c| c > 2) {
            return Err(invalid(
                "axes.direction_changes",
                format!("{c}: a sweep turns back at most twice"),
            ));
        }
        let h = &grid.hand;
        if !(h.pause_s[0] > 0.0 && h.pause_s[0] <= h.pause_s[1]) {
            return Err(invalid(
                "hand.pause_s",
                "needs 0 < shortest ≤ longest".into(),
            ));
        }
        if !(h.return_fraction[0] > 0.0 && h.return_fraction[1] < 1.0)
            || h.return_fraction[0] > h.return_fraction[1]
        {
            return Err(invalid(
                "hand.return_fraction",
                "needs 0 < smallest ≤ largest < 1".into(),
            ));
        }
        // Every sweep's scenario must be valid (speeds, variations, lengths, the probe).
        for sweep in grid.sweeps() {
            let text = toml::to_string(&sweep.scenario).expect("a scenario serialises");
            Scenario::parse(&text, file)?;
        }
        Ok(grid)
    }

    /// Every cell, in the order of the axes (phantom slowest, speed fastest).
    pub fn cells(&self) -> Vec<Cell> {
        let a = &self.axes;
        let mut cells = Vec::new();
        for &phantom in &a.phantom {
            for &direction_changes in &a.direction_changes {
                for &length_mm in &a.length_mm {
                    for &pauses in &a.pauses {
                        for &speed_variation in &a.speed_variation {
                            for &speed_mm_s in &a.speed_mm_s {
                                cells.push(Cell {
                                    speed_mm_s,
                                    speed_variation,
                                    pauses,
                                    length_mm,
                                    direction_changes,
                                    phantom,
                                });
                            }
                        }
                    }
                }
            }
        }
        cells
    }

    /// Every sweep: `seeds` per cell, seeds counted up from `first_seed`.
    pub fn sweeps(&self) -> Vec<StudySweep> {
        self.cells()
            .iter()
            .enumerate()
            .flat_map(|(i, cell)| {
                (0..self.seeds).map(move |k| (i, cell, (i * self.seeds + k) as u64))
            })
            .map(|(i, cell, n)| StudySweep {
                cell: i,
                scenario: self.scenario(cell, self.first_seed + n),
            })
            .collect()
    }

    /// The scenario of `cell` with `seed`.
    pub fn scenario(&self, cell: &Cell, seed: u64) -> Scenario {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed ^ 0x005E_ED0F_57D1);
        let h = &self.hand;
        let mut draw = |[lo, hi]: [f64; 2]| lo + (hi - lo) * rng.gen::<f64>();
        let l = cell.length_mm;
        let mut legs = vec![l];
        for k in 0..cell.direction_changes {
            let sign = if k % 2 == 0 { -1.0 } else { 1.0 };
            legs.push(sign * l * draw(h.return_fraction));
        }
        let path: f64 = legs.iter().map(|x| x.abs()).sum();
        // Holds spread over the middle of the path, each in its own stretch.
        let pauses = (0..cell.pauses)
            .map(|k| {
                let stretch = 0.6 / cell.pauses as f64;
                let at = path * (0.2 + stretch * (k as f64 + draw([0.2, 0.8])));
                Pause {
                    at_mm: at,
                    hold_s: draw(h.pause_s),
                }
            })
            .collect();
        let rotation_deg = [0, 1, 2].map(|i| h.rotation_deg[i] * draw([-1.0, 1.0]));
        let g = self.probe.geometry();
        let width = (g.vectors - 1) as f64 * g.vector_pitch_mm;
        let depth = (g.samples - 1) as f64 * g.axial_spacing_mm;
        let phantom = match cell.phantom {
            PhantomKind::Speckle => PhantomSpec::speckle(150.0),
            PhantomKind::Tissue => {
                let mut at = |radius: f64, top: f64| {
                    [
                        draw([radius.min(width / 2.0), (width - radius).max(width / 2.0)]),
                        draw([top, (depth - 4.0).max(top)]),
                        draw([0.0, l]),
                    ]
                };
                let inclusions = vec![
                    Inclusion {
                        centre_mm: at(2.5, 8.0),
                        radius_mm: 2.5,
                        echogenicity: 2.0,
                        density_factor: 1.0,
                    },
                    Inclusion {
                        centre_mm: at(2.0, 8.0),
                        radius_mm: 2.0,
                        echogenicity: 0.0,
                        density_factor: 1.0,
                    },
                    Inclusion {
                        centre_mm: at(3.0, 8.0),
                        radius_mm: 3.0,
                        echogenicity: 1.0,
                        density_factor: 0.05,
                    },
                ];
                let layer = at(0.0, depth * 0.75)[1];
                let point = at(0.5, 5.0);
                PhantomSpec {
                    density_per_mm3: 150.0,
                    inclusions,
                    planes: vec![Plane {
                        point_mm: [0.0, layer, 0.0],
                        normal: [draw([-0.06, 0.06]), 1.0, draw([-0.03, 0.03])],
                        reflectivity: 0.05,
                    }],
                    points: vec![PointTarget {
                        position_mm: point,
                        amplitude: 40.0,
                    }],
                    reference_density_per_mm3: None,
                }
            }
        };
        Scenario {
            name: format!("{} seed {seed}", cell.label()),
            seed,
            fps: self.fps,
            start_mm: [0.0, 0.0, 0.0],
            probe: self.probe.clone(),
            phantom,
            trajectory: TrajectorySpec::Sweep {
                legs_mm: legs,
                speed_mm_s: cell.speed_mm_s,
                speed_variation: cell.speed_variation,
                rotation_deg,
                tremor_mm: h.tremor_mm,
                tremor_deg: h.tremor_deg,
                pressure_mm: h.pressure_mm,
                pauses,
            },
            sensor: Default::default(),
            tracker: Default::default(),
            electronic_noise: true,
        }
    }
}

/// A tracked frame's direction may still be revised this many frames after it was pushed: the
/// study reads each frame's direction and place as they stand then.
pub const DECISION_FRAMES: usize = 3;

/// How one sweep went.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SweepResult {
    pub cell: usize,
    pub seed: u64,
    pub frames: usize,
    pub parts: Vec<PartError>,
    /// Frames where the true motion turns back (the furthest points), the last frame of the
    /// hold at each (the turn itself when the probe goes straight back), and where the
    /// tracker's believed direction flipped.
    pub true_turns: Vec<usize>,
    pub turn_hold_ends: Vec<usize>,
    pub believed_flips: Vec<usize>,
    /// Flips matching no true turn within [`DECISION_FRAMES`] frames, and turns with no flip.
    pub false_reversals: usize,
    pub missed_reversals: usize,
}

/// Renders `sweep` in memory and tracks it with `tracker` (restarted first).
pub fn run_sweep(
    sweep: &StudySweep,
    tracker: &mut SensorlessTracker,
) -> Result<SweepResult, EnvelopeError> {
    let s = &sweep.scenario;
    let mut detector = EnvelopeDetector::new(s.probe.geometry(), &EnvelopeConfig::default())?;
    let mut envelope = detector.new_frame();
    let mut scoring = SweepScoring::new(sweep, tracker);
    crate::sim::session::render_frames(s, |_, _, pose, rf| -> Result<(), EnvelopeError> {
        detector.process(rf, &mut envelope);
        scoring.push(&envelope, pose);
        Ok(())
    })?;
    Ok(scoring.finish())
}

/// One sweep's frames tracked and compared with their truth as they come (what
/// [`run_sweep`] does with the frames it renders; a stored sweep's frames can be fed the same).
pub struct SweepScoring<'a> {
    sweep: &'a StudySweep,
    tracker: &'a mut SensorlessTracker,
    truth: Vec<Isometry3<f64>>,
    states: Vec<TrackedFrame>,
}

impl<'a> SweepScoring<'a> {
    /// Restarts `tracker` for `sweep`.
    pub fn new(sweep: &'a StudySweep, tracker: &'a mut SensorlessTracker) -> SweepScoring<'a> {
        tracker.restart();
        let n = sweep.scenario.frames();
        SweepScoring {
            sweep,
            tracker,
            truth: Vec::with_capacity(n),
            states: Vec::with_capacity(n),
        }
    }

    /// The next frame's envelope and its true pose.
    pub fn push(&mut self, envelope: &EnvelopeFrame, pose: &Isometry3<f64>) {
        let f = self.states.len();
        self.tracker.push(envelope);
        self.truth.push(*pose);
        self.states.push(TrackedFrame::default());
        // The frames whose decisions are now settled, as they stand.
        let first = f.saturating_sub(DECISION_FRAMES);
        for (i, state) in self.states.iter_mut().enumerate().skip(first) {
            if let Some(now) = self.tracker.state(i) {
                *state = now;
            }
        }
    }

    pub fn finish(self) -> SweepResult {
        let (states, s) = (self.states, &self.sweep.scenario);
        let (true_elevation, true_tilt) = elevation_and_tilt(&self.truth, s.centre());
        let elevation: Vec<f64> = states.iter().map(|t| t.elevation_mm).collect();
        let tilt: Vec<f64> = states.iter().map(|t| t.tilt.to_degrees()).collect();
        let parts = sweep_parts(&true_elevation)
            .into_iter()
            .map(|span| part_error(span, (&true_elevation, &true_tilt), (&elevation, &tilt)))
            .collect();
        let spans: Vec<(usize, usize)> = turns(&true_elevation)
            .into_iter()
            .map(|t| (t, turn_hold_end(&true_elevation, t)))
            .collect();
        let (true_turns, turn_hold_ends) = spans.iter().copied().unzip();
        let believed_flips: Vec<usize> = (1..states.len())
            .filter(|&i| states[i].direction != states[i - 1].direction)
            .collect();
        let (false_reversals, missed_reversals) = score_reversals(&spans, &believed_flips);
        SweepResult {
            cell: self.sweep.cell,
            seed: s.seed,
            frames: states.len(),
            parts,
            true_turns,
            turn_hold_ends,
            believed_flips,
            false_reversals,
            missed_reversals,
        }
    }
}

/// False and missed reversals: each true turn at frame t (the furthest point; the first frame
/// back is t + 1) held until frame h (`turns` are (t, h); h = t when it goes straight back)
/// takes the nearest believed flip within [`DECISION_FRAMES`] frames of t + 1 … h + 1 — a held
/// probe is neither going on nor back, so the turn may be decided anywhere in its hold, and
/// must be within the decision frames of its leaving it; flips left over are false, turns left
/// without one missed.
pub fn score_reversals(turns: &[(usize, usize)], flips: &[usize]) -> (usize, usize) {
    let mut taken = vec![false; flips.len()];
    let mut missed = 0;
    for &(t, h) in turns {
        // Frames from the span t + 1 ..= h + 1.
        let off = |f: usize| {
            (t + 1)
                .saturating_sub(f)
                .max(f.saturating_sub(h.max(t) + 1))
        };
        let nearest = flips
            .iter()
            .enumerate()
            .filter(|&(i, &f)| !taken[i] && off(f) <= DECISION_FRAMES)
            .min_by_key(|&(_, &f)| off(f));
        match nearest {
            Some((i, _)) => taken[i] = true,
            None => missed += 1,
        }
    }
    (taken.iter().filter(|t| !**t).count(), missed)
}

/// Runs every sweep of the grid on `workers` threads (each with its own default tracker),
/// calling `done(sweeps finished)` after each; results in the grid's order.
pub fn run_study(
    sweeps: &[StudySweep],
    curves: &DecorrelationCurves,
    grid: &PatchGrid,
    workers: usize,
    done: &(dyn Fn(usize) + Sync),
) -> Result<Vec<SweepResult>, EnvelopeError> {
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Mutex;
    let next = AtomicUsize::new(0);
    let finished = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<SweepResult, EnvelopeError>>>> =
        Mutex::new((0..sweeps.len()).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..workers.max(1) {
            scope.spawn(|| {
                let mut tracker = super::sensorless::default_tracker(curves, grid);
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(sweep) = sweeps.get(i) else { break };
                    let r = run_sweep(sweep, &mut tracker);
                    results.lock().expect("no worker panics holding it")[i] = Some(r);
                    done(finished.fetch_add(1, Ordering::Relaxed) + 1);
                }
            });
        }
    });
    results
        .into_inner()
        .expect("no worker panicked holding it")
        .into_iter()
        .map(|r| r.expect("every sweep was run"))
        .collect()
}

/// Medians, 90th percentiles and reversal counts over a set of sweeps.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Summary {
    pub sweeps: usize,
    pub parts: usize,
    pub median_length_error_percent: f64,
    pub p90_length_error_percent: f64,
    pub worst_length_error_percent: f64,
    pub median_tilt_error_deg: f64,
    pub p90_tilt_error_deg: f64,
    /// False reversals on monotonic sweeps (no true turn), and over every sweep.
    pub false_reversals_monotonic: usize,
    pub false_reversals: usize,
    pub missed_reversals: usize,
    pub true_turns: usize,
}

/// The summary of `results` (|errors| over every part).
pub fn summarise<'a>(results: impl IntoIterator<Item = &'a SweepResult>) -> Summary {
    let (mut length, mut tilt) = (Vec::new(), Vec::new());
    let mut s = Summary {
        sweeps: 0,
        parts: 0,
        median_length_error_percent: f64::NAN,
        p90_length_error_percent: f64::NAN,
        worst_length_error_percent: f64::NAN,
        median_tilt_error_deg: f64::NAN,
        p90_tilt_error_deg: f64::NAN,
        false_reversals_monotonic: 0,
        false_reversals: 0,
        missed_reversals: 0,
        true_turns: 0,
    };
    for r in results {
        s.sweeps += 1;
        for p in &r.parts {
            length.push(p.length_error_percent.abs());
            tilt.push(p.tilt_error_deg.abs());
        }
        if r.true_turns.is_empty() {
            s.false_reversals_monotonic += r.false_reversals;
        }
        s.false_reversals += r.false_reversals;
        s.missed_reversals += r.missed_reversals;
        s.true_turns += r.true_turns.len();
    }
    s.parts = length.len();
    if !length.is_empty() {
        s.median_length_error_percent = super::quantile(&length, 0.5);
        s.p90_length_error_percent = super::quantile(&length, 0.9);
        s.worst_length_error_percent = super::quantile(&length, 1.0);
        s.median_tilt_error_deg = super::quantile(&tilt, 0.5);
        s.p90_tilt_error_deg = super::quantile(&tilt, 0.9);
    }
    s
}

/// The study's report: per cell, per value of each axis, per phantom and overall.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub grid: String,
    pub cells: Vec<(Cell, Summary)>,
    /// (axis, value, summary) over every cell with that value.
    pub marginals: Vec<(String, String, Summary)>,
    pub overall: Summary,
    pub sweeps: Vec<SweepResult>,
}

impl Report {
    pub fn new(grid: &StudyGrid, results: Vec<SweepResult>) -> Report {
        let cells = grid.cells();
        let by_cell = cells
            .iter()
            .enumerate()
            .map(|(i, c)| (c.clone(), summarise(results.iter().filter(|r| r.cell == i))))
            .collect();
        type Axis = (&'static str, fn(&Cell) -> String);
        let axes: [Axis; 6] = [
            ("phantom", |c| c.phantom.name().into()),
            ("speed_mm_s", |c| c.speed_mm_s.to_string()),
            ("speed_variation", |c| c.speed_variation.to_string()),
            ("pauses", |c| c.pauses.to_string()),
            ("length_mm", |c| c.length_mm.to_string()),
            ("direction_changes", |c| c.direction_changes.to_string()),
        ];
        let mut marginals = Vec::new();
        for (axis, value_of) in axes {
            // The axis's values in the grid's order, each once.
            let mut values: Vec<String> = Vec::new();
            for v in cells.iter().map(value_of) {
                if !values.contains(&v) {
                    values.push(v);
                }
            }
            for v in values {
                let summary = summarise(results.iter().filter(|r| value_of(&cells[r.cell]) == v));
                marginals.push((axis.to_string(), v, summary));
            }
        }
        Report {
            grid: grid.name.clone(),
            cells: by_cell,
            marginals,
            overall: summarise(&results),
            sweeps: results,
        }
    }

    /// The text form: one row per cell, then the marginals and the overall line.
    pub fn table(&self) -> String {
        let head = format!(
            "{:<48} {:>6} {:>6} {:>7} {:>7} {:>7} {:>7} {:>6} {:>6}\n",
            "", "sweeps", "parts", "|len|50", "|len|90", "|tilt|50", "|tilt|90", "false", "missed"
        );
        let row = |name: &str, s: &Summary| {
            format!(
                "{:<48} {:>6} {:>6} {:>6.1}% {:>6.1}% {:>6.2}° {:>6.2}° {:>6} {:>6}\n",
                name,
                s.sweeps,
                s.parts,
                s.median_length_error_percent,
                s.p90_length_error_percent,
                s.median_tilt_error_deg,
                s.p90_tilt_error_deg,
                s.false_reversals,
                format!("{}/{}", s.missed_reversals, s.true_turns),
            )
        };
        let mut out = format!("{}: {} sweeps\n", self.grid, self.overall.sweeps);
        out += &head;
        for (cell, s) in &self.cells {
            out += &row(&cell.label(), s);
        }
        out += "\n";
        out += &head;
        for (axis, value, s) in &self.marginals {
            out += &row(&format!("{axis} = {value}"), s);
        }
        out += &row("all", &self.overall);
        out += &format!(
            "false reversals on monotonic sweeps: {}\n",
            self.overall.false_reversals_monotonic
        );
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reversal_is_found_within_the_decision_frames_and_extra_flips_are_false() {
        assert_eq!(score_reversals(&[(10, 10)], &[12]), (0, 0));
        assert_eq!(score_reversals(&[(10, 10)], &[15]), (1, 1));
        assert_eq!(score_reversals(&[(10, 10)], &[7]), (1, 1));
        assert_eq!(score_reversals(&[], &[5, 9]), (2, 0));
        assert_eq!(
            score_reversals(&[(10, 10), (30, 30)], &[11, 20, 31]),
            (1, 0)
        );
        assert_eq!(score_reversals(&[(10, 10)], &[]), (0, 1));
        // Held from 10 to 30: decided anywhere in the hold, or within 3 frames of leaving it.
        assert_eq!(score_reversals(&[(10, 30)], &[20]), (0, 0));
        assert_eq!(score_reversals(&[(10, 30)], &[34]), (0, 0));
        assert_eq!(score_reversals(&[(10, 30)], &[35]), (1, 1));
        assert_eq!(score_reversals(&[(10, 30)], &[8, 25]), (1, 0));
    }
}
