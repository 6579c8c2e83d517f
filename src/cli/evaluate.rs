//! `freehand evaluate …`: algorithms against a session's truth — sensorless tracking (the
//! paper's Tables 3–4), calibration precision (Table 1) and orientation accuracy (Table 2).

use anyhow::{anyhow, bail, Context};
use clap::{Args, Subcommand};
use freehand::calibrate::file::CalibrationFile;
use freehand::calibrate::{self as cal, inputs};
use freehand::evaluate::calibration::{
    calibration_precision, held_orientations, orientation_accuracy,
};
use freehand::evaluate::sensorless::{self, BiasReduction};
use freehand::sensorless::{DecorrelationCurves, PatchGrid};
use freehand::session_dir::SessionDir;
use freehand::sim::Scenario;
use std::path::{Path, PathBuf};

#[derive(Subcommand)]
pub enum EvaluateCommand {
    /// Track a simulated session from its images and compare with the truth (length and tilt,
    /// forward and reverse parts).
    Sensorless(SensorlessArgs),
    /// The robustness study: every sweep of a grid (config/studies/sensorless.toml) rendered,
    /// tracked from its images and compared with its truth; medians, 90th percentiles and
    /// reversals per cell, per axis value and overall.
    SensorlessStudy(StudyArgs),
    /// Repeated spatial calibrations: spread of roll, yaw and tilt about the mean (Table 1).
    CalibrationPrecision(PrecisionArgs),
    /// The mechanism experiment: errors of the rotations between all pairs of held
    /// orientations, with each calibration (Table 2).
    OrientationAccuracy(AccuracyArgs),
    /// Drift correction with the MT9-B against the truth: sensorless and orientation-corrected
    /// length and tilt per part of the sweep (Tables 3 and 4).
    Drift(DriftArgs),
    /// Drift correction over many sessions (or scenarios): every part, then the median and worst
    /// error of every method.
    DriftTable(DriftTableArgs),
    /// The magnetic disturbance study: a scenario's sweep with the MT9-B's heading bumped by
    /// every peak, centre and width of a grid (and each seed undisturbed), against issue 13's
    /// goal (the filtered correction's tilt within 0.1°, its yaw no worse than the images').
    MagneticStudy(MagneticStudyArgs),
    /// Volume reconstruction against the truth: each method's volume of a session on the
    /// truth's grid, its normalised cross-correlation with the truth's volume.
    Reconstruction(ReconstructionArgs),
}

pub fn run(command: EvaluateCommand) -> anyhow::Result<()> {
    match command {
        EvaluateCommand::Sensorless(a) => sensorless(a),
        EvaluateCommand::SensorlessStudy(a) => study(a),
        EvaluateCommand::CalibrationPrecision(a) => precision(a),
        EvaluateCommand::OrientationAccuracy(a) => accuracy(a),
        EvaluateCommand::Drift(a) => drift(a),
        EvaluateCommand::DriftTable(a) => drift_table(a),
        EvaluateCommand::MagneticStudy(a) => magnetic_study(a),
        EvaluateCommand::Reconstruction(a) => reconstruction(a),
    }
}

/// What a drift evaluation is run with: curves, calibration, bias reductions.
#[derive(Args)]
pub struct DriftOptions {
    /// Decorrelation curves (from `freehand sensorless calibrate`).
    #[arg(long)]
    curves: PathBuf,
    /// The calibration file: R_SB and the sensor offset (from `freehand calibrate`); the
    /// tracker's offset too, for the 6-DOF method.
    #[arg(long, required_unless_present = "true_calibration")]
    calibration: Option<PathBuf>,
    /// Use the simulator's true R_SB and offsets instead (ablations only).
    #[arg(long, conflicts_with = "calibration")]
    true_calibration: bool,
    #[arg(long)]
    json: bool,
    /// Leave out patches that are not fully developed speckle.
    #[arg(long)]
    speckle_selection: bool,
    /// Compensate the correlation lost to electronic noise.
    #[arg(long)]
    noise_compensation: bool,
}

impl DriftOptions {
    /// The options another command needs to compute the drift methods (no bias reductions).
    pub fn new(curves: PathBuf, calibration: Option<PathBuf>, true_calibration: bool) -> Self {
        DriftOptions {
            curves,
            calibration,
            true_calibration,
            json: false,
            speckle_selection: false,
            noise_compensation: false,
        }
    }
}

#[derive(Args)]
pub struct DriftArgs {
    /// A simulator session directory with an MT9-B (sensor.cap).
    session: PathBuf,
    #[command(flatten)]
    options: DriftOptions,
    /// Write the paper's Figure 6 for the sweep: accumulated elevation and tilt of every method
    /// against the truth, as SVG (F.svg) or PNG (F.png); may be given twice, once for each.
    #[arg(long)]
    plot: Vec<PathBuf>,
    /// Write the paper's Figure 7 for the sweep (PNG): the volume reconstructed by the truth and
    /// by each method (0.2 mm voxels, each method aligned on the truth by the image's corners),
    /// resliced through the lateral middle (depth down, elevation across), side by side, the
    /// truth's first; the order is printed.
    #[arg(long)]
    reslice: Option<PathBuf>,
}

#[derive(Args)]
pub struct DriftTableArgs {
    /// Session directories, or scenarios (.toml, e.g. config/scenarios/paper/*.toml) simulated
    /// into --work.
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Where simulated sessions go (kept, and reused when already there; default: a
    /// temporary directory).
    #[arg(long)]
    work: Option<PathBuf>,
    #[command(flatten)]
    options: DriftOptions,
}

#[derive(Args)]
pub struct MagneticStudyArgs {
    /// The sweep (a scenario with the MT9-B, e.g. config/scenarios/paper/magnetic.toml; its
    /// own disturbance replaced by the grid's).
    scenario: PathBuf,
    /// Seeds (each cell once per seed, and each seed once undisturbed).
    #[arg(long, value_delimiter = ',', default_values_t = [8101u64, 8202])]
    seeds: Vec<u64>,
    /// Peaks of the heading bump (degrees).
    #[arg(long, value_delimiter = ',', default_values_t = [3.0, 5.0, 8.0])]
    peaks: Vec<f64>,
    /// Its centres (s from the sweep's start).
    #[arg(long, value_delimiter = ',', default_values_t = [0.5, 0.8, 1.1])]
    centres: Vec<f64>,
    /// Its standard deviations (s).
    #[arg(long, value_delimiter = ',', default_values_t = [0.15, 0.3, 0.5])]
    widths: Vec<f64>,
    /// Where the sessions go (kept, and reused when already there; default: a temporary
    /// directory).
    #[arg(long)]
    work: Option<PathBuf>,
    #[command(flatten)]
    options: DriftOptions,
}

#[derive(Args)]
pub struct ReconstructionArgs {
    /// Session directories, or scenarios (.toml) simulated into --work.
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Where simulated sessions go (kept, and reused when already there; default: a
    /// temporary directory).
    #[arg(long)]
    work: Option<PathBuf>,
    /// The voxels' edge, mm.
    #[arg(long, default_value_t = FIGURE_SPACING_MM)]
    spacing: f64,
    /// Also write every volume compared, on the truth's grid: DIR/<session>/<method>.mha
    /// (truth.mha, sensorless.mha, …), and its reslice through the lateral middle (depth down,
    /// elevation across) as <method>-reslice.png; figure7.png puts them side by side, the
    /// truth's first (the paper's Figure 7).
    #[arg(long)]
    volumes: Option<PathBuf>,
    #[command(flatten)]
    options: DriftOptions,
}

/// The volumes' reslices through the lateral middle, in the order made (the truth's first):
/// the paper's Figure 7 once side by side.
#[derive(Default)]
struct Reslices(Vec<(String, usize, usize, Vec<f32>)>);

impl Reslices {
    fn add(
        &mut self,
        method: &str,
        v: &freehand::reconstruct::Volume,
    ) -> &(String, usize, usize, Vec<f32>) {
        let (w, h, reslice) = v.elevation_reslice(v.grid.dims[0] / 2);
        self.0.push((method.to_string(), w, h, reslice));
        self.0.last().expect("just pushed")
    }

    /// Figure 7 into `file` (4 white columns between panels); says which panel is which.
    fn write_figure(&self, file: &Path) -> anyhow::Result<()> {
        let views: Vec<(usize, usize, &[f32])> = self
            .0
            .iter()
            .map(|(_, w, h, v)| (*w, *h, v.as_slice()))
            .collect();
        let (w, h, values) = freehand::reconstruct::file::side_by_side(&views, 4);
        freehand::reconstruct::file::write_png(file, w, h, &values)
            .with_context(|| format!("writing the figure {}", file.display()))?;
        let order: Vec<&str> = self.0.iter().map(|p| p.0.as_str()).collect();
        eprintln!("{}: {} (left to right)", file.display(), order.join(" | "));
        Ok(())
    }
}

/// The voxels' edge (mm) of the volumes compared: `evaluate reconstruction`'s default and
/// `evaluate drift --reslice`'s.
const FIGURE_SPACING_MM: f64 = 0.2;

/// How the evaluations reconstruct: linear interpolation, mean compounding, no hole filling.
fn reconstruct_options(spacing_mm: f64) -> freehand::reconstruct::ReconstructOptions {
    use freehand::reconstruct::{Compounding, Interpolation, ReconstructOptions};
    ReconstructOptions {
        spacing_mm,
        interpolation: Interpolation::Linear,
        compounding: Compounding::Mean,
        fill_holes: false,
    }
}

fn reconstruction(a: ReconstructionArgs) -> anyhow::Result<()> {
    use freehand::evaluate::reconstruction::evaluate_reconstruction;
    let (work, _keep) = work_dir(a.work)?;
    let dirs = sessions(&a.inputs, 1, &work)?;
    let options = reconstruct_options(a.spacing);
    let bar = super::progress(dirs.len(), "sessions", "reconstructing".into());
    let mut evaluations = Vec::new();
    for dir in &dirs {
        let (frames, methods) = drift_methods_of(dir, &a.options)?;
        let centre = frames.scenario.centre();
        let truth = frames.truth;
        drop(frames.envelopes);
        let keep = match &a.volumes {
            Some(root) => {
                let name = dir.root().file_name().unwrap_or_default();
                let d = root.join(name);
                std::fs::create_dir_all(&d).with_context(|| d.display().to_string())?;
                Some(d)
            }
            None => None,
        };
        let mut written: anyhow::Result<()> = Ok(());
        let mut reslices = Reslices::default();
        let mut write = |method: &str, v: &freehand::reconstruct::Volume| {
            if let (Some(d), Ok(())) = (&keep, &written) {
                use freehand::reconstruct::file::{write_png, write_volume};
                let (_, w, h, reslice) = reslices.add(method, v);
                written = write_volume(
                    &d.join(format!("{method}.mha")),
                    v,
                    freehand::capture::sequence::Element::U8,
                )
                .and_then(|()| write_png(&d.join(format!("{method}-reslice.png")), *w, *h, reslice))
                .map_err(anyhow::Error::from);
            }
        };
        let e = evaluate_reconstruction(dir, &truth, &methods.poses, centre, &options, &mut write)?;
        written?;
        if let Some(d) = &keep {
            reslices.write_figure(&d.join("figure7.png"))?;
        }
        evaluations.push(e);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let summary = freehand::evaluate::reconstruction::summary(&evaluations);
    if a.options.json {
        println!(
            "{}",
            serde_json::json!({ "sessions": evaluations, "summary": summary })
        );
    } else {
        println!(
            "normalised cross-correlation with the truth's volume ({} mm voxels)",
            a.spacing
        );
        for e in &evaluations {
            let cells: Vec<String> = e
                .methods
                .iter()
                .map(|m| format!("{} {:.3}", m.method, m.ncc.unwrap_or(f64::NAN)))
                .collect();
            println!("  {}: {}", e.session, cells.join(", "));
        }
        for s in &summary {
            println!(
                "  {:<24} median {:.3}  worst {:.3}  ({} sessions)",
                s.method, s.median_ncc, s.worst_ncc, s.sessions
            );
        }
    }
    Ok(())
}

/// One session's drift evaluation.
fn drift_of(
    dir: &SessionDir,
    o: &DriftOptions,
) -> anyhow::Result<freehand::evaluate::drift::DriftEvaluation> {
    let (frames, methods) = drift_methods_of(dir, o)?;
    Ok(methods.evaluation(&frames))
}

/// Where a command takes a session's poses from: its truth, or a drift-correction method
/// computed as `freehand evaluate drift` computes it (no bias reductions).
#[derive(Args)]
pub struct MethodSource {
    /// Decorrelation curves (from `freehand sensorless calibrate`), for a method's poses.
    #[arg(long)]
    pub curves: Option<PathBuf>,
    /// The calibration file (R_SB, the sensor offset; the tracker's offset for six_dof), for a
    /// method's poses.
    #[arg(long, conflicts_with = "true_calibration")]
    pub calibration: Option<PathBuf>,
    /// The simulator's true calibration instead (ablations only), for a method's poses.
    #[arg(long)]
    pub true_calibration: bool,
}

impl MethodSource {
    /// Every frame's pose by `method` (`truth`: `phantom_from_bscan`; a method: its
    /// `recon_from_bscan`); `flag` names the option that chose it, in messages.
    pub fn poses(
        &self,
        dir: &SessionDir,
        method: &str,
        flag: &str,
    ) -> anyhow::Result<Vec<nalgebra::Isometry3<f64>>> {
        if method == "truth" {
            return Ok(dir
                .read_truth_frames()?
                .into_iter()
                .map(|t| t.pose)
                .collect());
        }
        let curves = self
            .curves
            .clone()
            .ok_or_else(|| anyhow!("{flag} {method}: needs --curves"))?;
        if self.calibration.is_none() && !self.true_calibration {
            return Err(anyhow!(
                "{flag} {method}: needs --calibration (or --true-calibration)"
            ));
        }
        let o = DriftOptions::new(curves, self.calibration.clone(), self.true_calibration);
        let methods = drift_methods_of(dir, &o)?.1.poses;
        let known: Vec<&'static str> = methods.iter().map(|(n, _)| *n).collect();
        methods
            .into_iter()
            .find(|(n, _)| *n == method)
            .map(|(_, poses)| poses)
            .ok_or_else(|| {
                anyhow!(
                    "{flag} {method}: not a method of this session (it has truth, {})",
                    known.join(", ")
                )
            })
    }
}

/// The session's frames, every drift-correction method's poses of them and the frames whose
/// measured heading was found disturbed.
pub fn drift_methods_of(
    dir: &SessionDir,
    o: &DriftOptions,
) -> anyhow::Result<(
    sensorless::SessionFrames,
    freehand::evaluate::drift::DriftMethods,
)> {
    let curves = DecorrelationCurves::load(&o.curves)?;
    let frames = sensorless::load_session(dir)?;
    let track = inputs::session_sensor(dir)?;
    let (r_sb, offset_s, tracker_offset_s) = match &o.calibration {
        Some(file) => {
            let c = CalibrationFile::load(file)?;
            let r_sb = c
                .r_sb()
                .ok_or_else(|| anyhow!("{}: no [spatial] section (R_SB)", file.display()))?;
            let offset = c.sensor_offset_s().ok_or_else(|| {
                anyhow!(
                    "{}: no [temporal] section (the sensor offset)",
                    file.display()
                )
            })?;
            (r_sb, offset, c.tracker_offset_s())
        }
        None => {
            let truth = dir.read_metadata()?.truth;
            let [w, x, y, z] = truth.r_sb;
            let r_sb =
                nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
            let lag = |ms: f64| -(ms - truth.frame_commit_delay_ms) * 1e-3;
            (
                r_sb,
                lag(truth.sensor_latency_ms),
                Some(lag(truth.tracker_latency_ms)),
            )
        }
    };
    // The 6-DOF method when the session has a tracker and its offset is known.
    let has_tracker = dir.tracker_capture().exists();
    let samples = match tracker_offset_s {
        Some(_) if has_tracker => {
            Some(freehand::capture::tracker::read_all(&dir.tracker_capture())?.0)
        }
        _ => None,
    };
    if samples.is_none() && has_tracker {
        tracing::warn!(
            "the calibration has no temporal.tracker_offset_s: the six_dof method is left out"
        );
    }
    let reduction = BiasReduction {
        speckle_selection: o.speckle_selection,
        noise: o.noise_compensation,
    };
    let inputs = freehand::evaluate::drift::DriftInputs {
        sensor: &track,
        r_sb,
        sensor_offset_s: offset_s,
        tracker: samples.as_deref().zip(tracker_offset_s),
    };
    let methods = freehand::evaluate::drift::drift_methods(
        &frames,
        &inputs,
        &curves,
        &PatchGrid::default(),
        reduction,
    )
    .with_context(|| dir.root().display().to_string())?;
    Ok((frames, methods))
}

fn drift(a: DriftArgs) -> anyhow::Result<()> {
    // Each figure file and whether it is a PNG (else SVG), checked before the work.
    let plots = a
        .plot
        .iter()
        .map(|path| match path.extension().and_then(|x| x.to_str()) {
            Some("svg") => Ok((path, false)),
            Some("png") => Ok((path, true)),
            _ => Err(anyhow::anyhow!(
                "--plot {}: expected a file name ending in .svg or .png",
                path.display()
            )),
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let dir = SessionDir::new(&a.session);
    let (frames, methods) = drift_methods_of(&dir, &a.options)?;
    let e = methods.evaluation(&frames);
    if let Some(path) = &a.reslice {
        let mut reslices = Reslices::default();
        freehand::evaluate::reconstruction::evaluate_reconstruction(
            &dir,
            &frames.truth,
            &methods.poses,
            frames.scenario.centre(),
            &reconstruct_options(FIGURE_SPACING_MM),
            &mut |method, v| {
                reslices.add(method, v);
            },
        )
        .with_context(|| dir.root().display().to_string())?;
        reslices.write_figure(path)?;
    }
    for (path, png) in plots {
        if png {
            let (w, h, rgb) = e.figure_rgb();
            freehand::reconstruct::file::write_rgb_png(path, w, h, &rgb)?
        } else {
            std::fs::write(path, e.figure_svg())
                .with_context(|| format!("writing the figure {}", path.display()))?
        }
    }
    if a.options.json {
        println!("{}", serde_json::to_string(&e)?);
    } else {
        print!("{}", e.table());
    }
    Ok(())
}

fn drift_table(a: DriftTableArgs) -> anyhow::Result<()> {
    let (work, _keep) = work_dir(a.work)?;
    let dirs = sessions(&a.inputs, 1, &work)?;
    let bar = super::progress(dirs.len(), "sessions", "tracking and correcting".into());
    let evaluations = dirs
        .iter()
        .map(|dir| {
            let e = drift_of(dir, &a.options);
            bar.inc(1);
            e
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    bar.finish_and_clear();
    let summary = freehand::evaluate::drift::summary(&evaluations);
    if a.options.json {
        let v = serde_json::json!({ "sessions": evaluations, "summary": summary });
        println!("{v}");
    } else {
        for e in &evaluations {
            print!("{}", e.table());
        }
        print!("{}", freehand::evaluate::drift::summary_table(&summary));
    }
    Ok(())
}

fn magnetic_study(a: MagneticStudyArgs) -> anyhow::Result<()> {
    use freehand::evaluate::magnetic::{summary, table, MagneticCase, MagneticGrid};
    let base = Scenario::load(&a.scenario)?;
    let grid = MagneticGrid {
        seeds: a.seeds,
        peaks_deg: a.peaks,
        centres_s: a.centres,
        widths_s: a.widths,
    };
    let scenarios = grid.scenarios(&base);
    let (work, _keep) = work_dir(a.work)?;
    let bar = super::progress(scenarios.len(), "sweeps", "rendering and correcting".into());
    let mut cases = Vec::with_capacity(scenarios.len());
    for s in &scenarios {
        let dir = rendered(s, &work, &s.name)?;
        cases.push(MagneticCase::new(s, &drift_of(&dir, &a.options)?));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let summaries = summary(&cases);
    if a.options.json {
        let v = serde_json::json!({ "sweeps": cases, "summary": summaries });
        println!("{v}");
    } else {
        print!("{}", table(&cases, &summaries));
    }
    Ok(())
}

#[derive(Args)]
pub struct SensorlessArgs {
    session: PathBuf,
    /// Decorrelation curves (from `freehand sensorless calibrate`).
    #[arg(long)]
    curves: PathBuf,
    #[arg(long)]
    json: bool,
    /// Write the plot of elevational offset and tilt against frame number (SVG).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Leave out patches that are not fully developed speckle (intensity contrast > 1.5).
    #[arg(long)]
    speckle_selection: bool,
    /// Compensate the correlation lost to electronic noise (per-patch SNR from the RF above
    /// the band).
    #[arg(long)]
    noise_compensation: bool,
}

fn sensorless(a: SensorlessArgs) -> anyhow::Result<()> {
    let curves = DecorrelationCurves::load(&a.curves)?;
    let frames = sensorless::load_session(&SessionDir::new(&a.session))?;
    let reduction = BiasReduction {
        speckle_selection: a.speckle_selection,
        noise: a.noise_compensation,
    };
    let e = sensorless::evaluate(&frames, &curves, &PatchGrid::default(), reduction);
    if let Some(path) = &a.plot {
        std::fs::write(path, sensorless::plot_svg(&e))
            .with_context(|| path.display().to_string())?;
    }
    if a.json {
        println!(
            "{}",
            serde_json::to_string(
                &serde_json::json!({ "session": e.session, "frames": e.frames, "parts": e.parts })
            )?
        );
    } else {
        print!("{}", e.table());
    }
    Ok(())
}

#[derive(Args)]
pub struct StudyArgs {
    /// The grid file (TOML; docs/sensorless.md).
    grid: PathBuf,
    /// Decorrelation curves (from `freehand sensorless calibrate`), at the grid's probe geometry.
    #[arg(long)]
    curves: PathBuf,
    /// Print the report, every sweep included, as JSON.
    #[arg(long)]
    json: bool,
    /// Sweeps run at once (default: the machine's cores).
    #[arg(long)]
    workers: Option<usize>,
}

fn study(a: StudyArgs) -> anyhow::Result<()> {
    use freehand::evaluate::study::{run_study, Report, StudyGrid};
    let grid = StudyGrid::load(&a.grid)?;
    let curves = DecorrelationCurves::load(&a.curves)?;
    let sweeps = grid.sweeps();
    let workers = a.workers.unwrap_or_else(|| {
        std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
    });
    let bar = super::progress(
        sweeps.len(),
        "sweeps",
        format!("{} on {workers} workers", grid.name),
    );
    let results = run_study(&sweeps, &curves, &PatchGrid::default(), workers, &|done| {
        bar.set_position(done as u64)
    })
    .with_context(|| format!("{}: the grid's probe geometry", a.grid.display()))?;
    bar.finish_and_clear();
    let report = Report::new(&grid, results);
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print!("{}", report.table());
    }
    Ok(())
}

/// Session directories for an evaluation: given directories, or a scenario simulated `repeats`
/// times (seeds seed, seed + 1, …) under `work`.
fn sessions(inputs: &[PathBuf], repeats: usize, work: &Path) -> anyhow::Result<Vec<SessionDir>> {
    let mut dirs = Vec::new();
    for input in inputs {
        if input.extension().is_some_and(|e| e == "toml") {
            let scenario = Scenario::load(input)?;
            for k in 0..repeats {
                let mut s = scenario.clone();
                s.seed = scenario.seed + k as u64;
                dirs.push(rendered(&s, work, &format!("{}-{k:02}", s.name))?);
            }
        } else {
            dirs.push(SessionDir::new(input));
        }
    }
    if dirs.is_empty() {
        bail!("no sessions given");
    }
    Ok(dirs)
}

/// `scenario` rendered into `work/<name>`, unless a session is there already.
fn rendered(scenario: &Scenario, work: &Path, name: &str) -> anyhow::Result<SessionDir> {
    let dir = SessionDir::new(work.join(name));
    if !dir.exists() {
        super::render_session(scenario, dir.root())?;
    }
    Ok(dir)
}

fn work_dir(work: Option<PathBuf>) -> anyhow::Result<(PathBuf, Option<tempfile::TempDir>)> {
    match work {
        Some(w) => Ok((w, None)),
        None => {
            let t = tempfile::tempdir()?;
            Ok((t.path().into(), Some(t)))
        }
    }
}

/// The true R_SB of a simulator session, when it is one.
fn true_r_sb(dir: &SessionDir) -> Option<nalgebra::UnitQuaternion<f64>> {
    Scenario::of_session(dir).ok().map(|s| s.sensor.r_sb())
}

#[derive(Args)]
pub struct PrecisionArgs {
    /// Session directories, or a scenario (.toml) simulated `--repeats` times.
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    #[arg(long, default_value_t = 25)]
    pub repeats: usize,
    /// Where simulated sessions go (kept, and reused when already there; default: a
    /// temporary directory).
    #[arg(long)]
    pub work: Option<PathBuf>,
    /// Added to the sensor's timestamps (from `calibrate temporal`).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub sensor_offset_ms: f64,
    /// Write each calibration here (calibration-NN.toml).
    #[arg(long)]
    pub out_dir: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

fn precision(a: PrecisionArgs) -> anyhow::Result<()> {
    let (work, _keep) = work_dir(a.work)?;
    let dirs = sessions(&a.inputs, a.repeats, &work)?;
    let mut r_sb = Vec::new();
    let mut runs = Vec::new();
    let bar = super::progress(dirs.len(), "sessions", "calibrating".into());
    for (k, dir) in dirs.iter().enumerate() {
        bar.set_position(k as u64);
        let lines = cal::session_lines(dir)?;
        let track = inputs::session_sensor(dir)?;
        let c = cal::spatial_calibration(&lines, &track, a.sensor_offset_ms * 1e-3)
            .with_context(|| dir.root().display().to_string())?;
        tracing::info!(session = %dir.root().display(), tilt_yaw_roll = ?c.tilt_yaw_roll_deg, "calibrated");
        if let Some(out) = &a.out_dir {
            std::fs::create_dir_all(out).with_context(|| out.display().to_string())?;
            let file = CalibrationFile {
                spatial: Some((&c).into()),
                ..CalibrationFile::default()
            };
            file.save(&out.join(format!("calibration-{k:02}.toml")))?;
        }
        r_sb.push(c.r_sb);
        runs.push(c);
    }
    bar.finish_and_clear();
    let truth = true_r_sb(&dirs[0]);
    let report = calibration_precision(&r_sb, truth).ok_or_else(|| anyhow!("no calibrations"))?;
    if a.json {
        let v = serde_json::json!({
            "report": report,
            "residual_rms_deg": runs.iter().map(|c| c.residual_rms_deg).collect::<Vec<_>>(),
            "sessions": dirs.iter().map(|d| d.root()).collect::<Vec<_>>(),
        });
        println!("{v}");
    } else {
        print!("{}", report.table());
        if let Some(out) = &a.out_dir {
            println!("calibrations written to {}", out.display());
        }
    }
    Ok(())
}

#[derive(Args)]
pub struct AccuracyArgs {
    /// A mechanism session directory, or a scenario (.toml) to simulate.
    pub input: PathBuf,
    /// Calibration files, or directories of them.
    #[arg(long = "calibration")]
    pub calibrations: Vec<PathBuf>,
    /// Also (or only) use the simulator's true R_SB.
    #[arg(long)]
    pub true_calibration: bool,
    #[arg(long)]
    pub work: Option<PathBuf>,
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub sensor_offset_ms: f64,
    #[arg(long)]
    pub json: bool,
}

/// Calibration files given directly or as directories of `*.toml`.
fn calibration_files(paths: &[PathBuf]) -> anyhow::Result<Vec<nalgebra::UnitQuaternion<f64>>> {
    let mut out = Vec::new();
    for p in paths {
        let files: Vec<PathBuf> = if p.is_dir() {
            let mut v: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| p.display().to_string())?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.extension().is_some_and(|e| e == "toml"))
                .collect();
            v.sort();
            v
        } else {
            vec![p.clone()]
        };
        for f in files {
            let c = CalibrationFile::load(&f)?;
            out.push(
                c.r_sb()
                    .ok_or_else(|| anyhow!("{}: no [spatial] section", f.display()))?,
            );
        }
    }
    Ok(out)
}

fn accuracy(a: AccuracyArgs) -> anyhow::Result<()> {
    let (work, _keep) = work_dir(a.work)?;
    let dir = sessions(std::slice::from_ref(&a.input), 1, &work)?.remove(0);
    let mut r_sb = calibration_files(&a.calibrations)?;
    if a.true_calibration {
        r_sb.push(
            true_r_sb(&dir)
                .ok_or_else(|| anyhow!("{}: not a simulator session", dir.root().display()))?,
        );
    }
    if r_sb.is_empty() {
        bail!("give --calibration FILE|DIR (or --true-calibration)");
    }
    let track = inputs::session_sensor(&dir)?;
    let held = held_orientations(&dir, &track, a.sensor_offset_ms * 1e-3)?;
    let report = orientation_accuracy(&held, &r_sb);
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print!("{}", report.table());
    }
    Ok(())
}
