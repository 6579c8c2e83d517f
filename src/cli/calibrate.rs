//! Part of the `freehand` binary: the `calibrate` and `export` commands and the calibration
//! evaluations (`evaluate calibration-precision`, `evaluate orientation-accuracy`). The work is
//! done by `freehand::calibrate`; this file parses, prints and writes files.

use clap::{Args, Subcommand};
use freehand::calibrate::evaluate::{calibration_precision, orientation_accuracy};
use freehand::calibrate::file::{CalibrationFile, TemporalSection};
use freehand::calibrate::session::{self, export_session};
use freehand::calibrate::spatial::SpatialCalibration;
use freehand::calibrate::{self as cal, ImageSignal};
use freehand::capture::sequence::Sequence;
use freehand::sim::Scenario;
use std::error::Error;
use std::path::{Path, PathBuf};

type CliResult = Result<(), Box<dyn Error>>;

#[derive(Subcommand)]
pub enum CalibrateCommand {
    /// Plane-based calibration of the MT9-B's rotation R_SB from images of a water-bath floor.
    Spatial {
        /// A session directory (rf.cap and sensor.cap).
        #[arg(long, required_unless_present = "images", conflicts_with = "images")]
        session: Option<PathBuf>,
        /// A video sequence file (.igs.mha, .seq.nrrd, …) of the floor …
        #[arg(long, requires = "sensor")]
        images: Option<PathBuf>,
        /// … with the MT9-B's serial capture on the same clock.
        #[arg(long, requires = "images")]
        sensor: Option<PathBuf>,
        /// The calibration file to write (its temporal section, if any, is kept).
        #[arg(long)]
        out: PathBuf,
        /// Added to the sensor's timestamps; default: the temporal calibration in `--out`, or 0.
        #[arg(long, allow_negative_numbers = true)]
        sensor_offset_ms: Option<f64>,
        #[arg(long)]
        json: bool,
    },
    /// Lag between the images and the MT9-B / a tracker, from periodic motion over the floor.
    Temporal {
        /// A session directory: the MT9-B's and the tracker's lag behind the frames.
        #[arg(
            long,
            required_unless_present = "fixed_seq",
            conflicts_with = "fixed_seq"
        )]
        session: Option<PathBuf>,
        /// Video sequence: the line height is the fixed signal.
        #[arg(long, requires_all = ["moving_seq", "moving_transform"])]
        fixed_seq: Option<PathBuf>,
        /// Tracker sequence: the position along its principal axis is the moving signal.
        #[arg(long)]
        moving_seq: Option<PathBuf>,
        /// The transform of the moving sequence to use (composed from the file's transforms).
        #[arg(long)]
        moving_transform: Option<String>,
        /// The image signal compared with the MT9-B (sessions).
        #[arg(long, value_enum, default_value = "height")]
        image_signal: ImageSignal,
        /// Write the MT9-B's offset into this calibration file (its spatial section is kept).
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
}

pub fn calibrate(command: CalibrateCommand) -> CliResult {
    match command {
        CalibrateCommand::Spatial {
            session,
            images,
            sensor,
            out,
            sensor_offset_ms,
            json,
        } => {
            let existing = CalibrationFile::load_or_default(&out)?;
            let offset = sensor_offset_ms
                .map(|ms| ms * 1e-3)
                .or(existing.sensor_offset_s())
                .unwrap_or(0.0);
            let (lines, track) = match (session, images, sensor) {
                (Some(dir), _, _) => (cal::session_lines(&dir)?, session::session_sensor(&dir)?),
                (None, Some(images), Some(sensor)) => (
                    session::lines_of_sequence(&Sequence::read(&images)?)?,
                    freehand::calibrate::streams::OrientationTrack::of_serial_capture(&sensor)?,
                ),
                _ => return Err("give --session, or --images with --sensor".into()),
            };
            let c = cal::spatial_calibration(&lines, &track, offset)?;
            let mut file = existing;
            file.spatial = Some((&c).into());
            file.save(&out)?;
            if json {
                println!("{}", serde_json::to_string(&c)?);
            } else {
                print!("{}", spatial_report(&c, offset));
                println!("written to {}", out.display());
            }
            for w in &c.warnings {
                tracing::warn!("{w}");
            }
            Ok(())
        }
        CalibrateCommand::Temporal {
            session,
            fixed_seq,
            moving_seq,
            moving_transform,
            image_signal,
            out,
            json,
        } => match (session, fixed_seq, moving_seq, moving_transform) {
            (Some(dir), ..) => temporal_session(&dir, image_signal, out.as_deref(), json),
            (None, Some(fixed), Some(moving), Some(name)) => {
                let video = Sequence::read(&fixed)?;
                let tracker = Sequence::read(&moving)?;
                let lines = session::lines_of_sequence(&video)?;
                let positions = session::positions_of_sequence(&tracker, &name)?;
                let lag =
                    cal::position_lag(&cal::image_signal(&lines, ImageSignal::Height), &positions)?;
                if json {
                    let mut v = serde_json::to_value(&lag)?;
                    v["tracker_lag_s"] = lag.lag_s.into();
                    println!("{v}");
                } else {
                    println!(
                        "{name} of {} lags the video {}: {:+.2} ms (quality {:.4}, {} samples)",
                        moving.display(),
                        fixed.display(),
                        lag.lag_s * 1e3,
                        lag.quality,
                        lag.samples
                    );
                }
                Ok(())
            }
            _ => Err(
                "give --session, or --fixed-seq with --moving-seq and --moving-transform".into(),
            ),
        },
    }
}

fn temporal_session(dir: &Path, kind: ImageSignal, out: Option<&Path>, json: bool) -> CliResult {
    let lines = cal::session_lines(dir)?;
    let sensor = if dir.join("sensor.cap").exists() {
        Some(cal::sensor_lag(
            &lines,
            &session::session_sensor(dir)?,
            kind,
        )?)
    } else {
        None
    };
    let tracker = if dir.join("tracker.cap").exists() {
        Some(cal::tracker_lag(&lines, &session::session_tracker(dir)?)?)
    } else {
        None
    };
    if sensor.is_none() && tracker.is_none() {
        return Err(format!("{}: neither sensor.cap nor tracker.cap", dir.display()).into());
    }
    if let (Some(path), Some(s)) = (out, &sensor) {
        let mut file = CalibrationFile::load_or_default(path)?;
        file.temporal = Some(TemporalSection {
            sensor_offset_s: -s.lag_s,
            quality: s.quality,
        });
        file.save(path)?;
    }
    if json {
        let v = serde_json::json!({
            "sensor_lag_s": sensor.as_ref().map(|s| s.lag_s),
            "sensor_quality": sensor.as_ref().map(|s| s.quality),
            "tracker_lag_s": tracker.as_ref().map(|s| s.lag_s),
            "tracker_quality": tracker.as_ref().map(|s| s.quality),
            "sensor": sensor,
            "tracker": tracker,
        });
        println!("{v}");
    } else {
        for (name, c) in [("MT9-B", &sensor), ("tracker", &tracker)] {
            if let Some(c) = c {
                println!(
                    "{name} lags the frames by {:+.2} ms (quality {:.4}, {} samples, motion sd {:.3})",
                    c.lag_s * 1e3,
                    c.quality,
                    c.samples,
                    c.moving_sd
                );
            }
        }
        if let Some(path) = out {
            println!("sensor offset written to {}", path.display());
        }
    }
    Ok(())
}

fn spatial_report(c: &SpatialCalibration, offset_s: f64) -> String {
    let q = c.r_sb;
    let [t, y, r] = c.tilt_yaw_roll_deg;
    let [st, sy, sr] = c.sd_tilt_yaw_roll_deg;
    let [mt, my, mr] = c.motion_range_deg;
    let mut s = format!(
        "R_SB (B-scan → sensor): q = [{:.6}, {:.6}, {:.6}, {:.6}] (w, x, y, z)\n\
         roll {r:.3}° ± {sr:.3}, yaw {y:.3}° ± {sy:.3}, tilt {t:.3}° ± {st:.3}\n\
         residual RMS {:.3}°, condition number {:.1}, {} images used, {} rejected{}\n\
         motion: tilt {mt:.1}°, yaw {my:.1}°, roll {mr:.1}° (5–95% range); sensor offset {:.1} ms\n",
        q.w,
        q.i,
        q.j,
        q.k,
        c.residual_rms_deg,
        c.condition,
        c.images_used,
        c.images_rejected,
        if c.mirrored { " (mirror solution turned by 180°)" } else { "" },
        offset_s * 1e3,
    );
    for w in &c.warnings {
        s += &format!("warning: {w}\n");
    }
    s
}

/// Session directories for an evaluation: given directories, or a scenario simulated `repeats`
/// times (seeds seed, seed + 1, …) under `work`.
fn sessions(
    inputs: &[PathBuf],
    repeats: usize,
    work: &Path,
) -> Result<Vec<PathBuf>, Box<dyn Error>> {
    let mut dirs = Vec::new();
    for input in inputs {
        if input.extension().is_some_and(|e| e == "toml") {
            let scenario = Scenario::load(input)?;
            for k in 0..repeats {
                let mut s = scenario.clone();
                s.seed = scenario.seed + k as u64;
                let dir = work.join(format!("{}-{k:02}", s.name));
                if !dir.join("session.json").exists() {
                    freehand::sim::session::run(&s, &dir)?;
                }
                dirs.push(dir);
            }
        } else {
            dirs.push(input.clone());
        }
    }
    if dirs.is_empty() {
        return Err("no sessions given".into());
    }
    Ok(dirs)
}

fn work_dir(work: Option<PathBuf>) -> Result<(PathBuf, Option<tempfile::TempDir>), Box<dyn Error>> {
    match work {
        Some(w) => Ok((w, None)),
        None => {
            let t = tempfile::tempdir()?;
            Ok((t.path().into(), Some(t)))
        }
    }
}

/// The true R_SB of a simulator session, when it is one.
fn true_r_sb(dir: &Path) -> Option<nalgebra::UnitQuaternion<f64>> {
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

pub fn evaluate_precision(a: PrecisionArgs) -> CliResult {
    let (work, _keep) = work_dir(a.work)?;
    let dirs = sessions(&a.inputs, a.repeats, &work)?;
    let mut r_sb = Vec::new();
    let mut runs = Vec::new();
    for (k, dir) in dirs.iter().enumerate() {
        let lines = cal::session_lines(dir)?;
        let track = session::session_sensor(dir)?;
        let c = cal::spatial_calibration(&lines, &track, a.sensor_offset_ms * 1e-3)
            .map_err(|e| format!("{}: {e}", dir.display()))?;
        tracing::info!(session = %dir.display(), tilt_yaw_roll = ?c.tilt_yaw_roll_deg, "calibrated");
        if let Some(out) = &a.out_dir {
            std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
            let file = CalibrationFile {
                spatial: Some((&c).into()),
                ..CalibrationFile::default()
            };
            file.save(&out.join(format!("calibration-{k:02}.toml")))?;
        }
        r_sb.push(c.r_sb);
        runs.push(c);
    }
    let truth = true_r_sb(&dirs[0]);
    let report = calibration_precision(&r_sb, truth).ok_or("no calibrations")?;
    if a.json {
        let v = serde_json::json!({
            "report": report,
            "residual_rms_deg": runs.iter().map(|c| c.residual_rms_deg).collect::<Vec<_>>(),
            "sessions": dirs,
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
fn calibration_files(
    paths: &[PathBuf],
) -> Result<Vec<nalgebra::UnitQuaternion<f64>>, Box<dyn Error>> {
    let mut out = Vec::new();
    for p in paths {
        let files: Vec<PathBuf> = if p.is_dir() {
            let mut v: Vec<PathBuf> = std::fs::read_dir(p)
                .map_err(|e| format!("{}: {e}", p.display()))?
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
                    .ok_or_else(|| format!("{}: no [spatial] section", f.display()))?,
            );
        }
    }
    Ok(out)
}

pub fn evaluate_accuracy(a: AccuracyArgs) -> CliResult {
    let (work, _keep) = work_dir(a.work)?;
    let dir = sessions(std::slice::from_ref(&a.input), 1, &work)?.remove(0);
    let mut r_sb = calibration_files(&a.calibrations)?;
    if a.true_calibration {
        r_sb.push(
            true_r_sb(&dir).ok_or_else(|| format!("{}: not a simulator session", dir.display()))?,
        );
    }
    if r_sb.is_empty() {
        return Err("give --calibration FILE|DIR (or --true-calibration)".into());
    }
    let track = session::session_sensor(&dir)?;
    let held = session::held_orientations(&dir, &track, a.sensor_offset_ms * 1e-3)?;
    let report = orientation_accuracy(&held, &r_sb);
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print!("{}", report.table());
    }
    Ok(())
}

pub fn export(dir: &Path, out: &Path, tracker_out: Option<&Path>, compress: bool) -> CliResult {
    let s = export_session(dir, out, tracker_out, compress)?;
    println!(
        "{} frames to {}{}",
        s.frames,
        out.display(),
        match tracker_out {
            Some(t) => format!(", {} tracker samples to {}", s.tracker_samples, t.display()),
            None => String::new(),
        }
    );
    Ok(())
}
