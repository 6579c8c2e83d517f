//! `freehand calibrate spatial | temporal`: the orientation sensor's R_SB and the streams' lags,
//! written to the calibration file (docs/calibration-file.md). The work is done by
//! `freehand::calibrate`; this file parses, prints and writes files.

use anyhow::bail;
use clap::{Subcommand, ValueEnum};
use freehand::calibrate::file::{CalibrationFile, TemporalSection};
use freehand::calibrate::inputs;
use freehand::calibrate::spatial::SpatialCalibration;
use freehand::calibrate::streams::OrientationTrack;
use freehand::calibrate::{self as cal, ImageSignal};
use freehand::capture::sequence::{describe_transform_path, FrameTimeSource, Sequence};
use freehand::session_dir::SessionDir;
use std::path::{Path, PathBuf};

/// Which property of the floor's line is the image signal.
#[derive(Clone, Copy, ValueEnum)]
pub enum ImageSignalArg {
    /// Depth of the line at mid-width: follows the probe's height over the floor.
    Height,
    /// Angle of the line: follows in-plane rotation.
    Angle,
}

impl From<ImageSignalArg> for ImageSignal {
    fn from(a: ImageSignalArg) -> ImageSignal {
        match a {
            ImageSignalArg::Height => ImageSignal::Height,
            ImageSignalArg::Angle => ImageSignal::Angle,
        }
    }
}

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
        image_signal: ImageSignalArg,
        /// Write the MT9-B's offset into this calibration file (its spatial section is kept).
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
}

pub fn run(command: CalibrateCommand) -> anyhow::Result<()> {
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
                (Some(dir), _, _) => {
                    let dir = SessionDir::new(dir);
                    (cal::session_lines(&dir)?, inputs::session_sensor(&dir)?)
                }
                (None, Some(images), Some(sensor)) => (
                    inputs::lines_of_sequence(&Sequence::read(&images)?)?.lines,
                    OrientationTrack::of_serial_capture(&sensor)?,
                ),
                _ => bail!("give --session, or --images with --sensor"),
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
            (Some(dir), ..) => temporal_session(
                &SessionDir::new(dir),
                image_signal.into(),
                out.as_deref(),
                json,
            ),
            (None, Some(fixed), Some(moving), Some(name)) => {
                let video = Sequence::read(&fixed)?;
                let tracker = Sequence::read(&moving)?;
                let lines = inputs::lines_of_sequence(&video)?;
                let (positions, path) = inputs::positions_of_sequence(&tracker, &name)?;
                let path = describe_transform_path(&path);
                let lag = cal::tracker_lag(&lines.lines, &positions)?;
                if json {
                    let mut v = serde_json::to_value(&lag)?;
                    v["tracker_lag_s"] = lag.lag_s.into();
                    v["transform_path"] = path.clone().into();
                    v["time_source"] = serde_json::to_value(lines.time_source)?;
                    v["scan_area"] = serde_json::to_value(lines.scan_area)?;
                    println!("{v}");
                } else {
                    let f = lag.image_frames.unwrap_or_default();
                    let [x, y, w, h] = lines.scan_area;
                    println!(
                        "{name} of {} lags the video {}: {:+.2} ms (quality {:.4}, {} samples)\n\
                         {name} = {path}; video times: {}; scan area {w} × {h} at ({x}, {y})\n\
                         frames: {} of {} used ({} without a line, {} outliers, {} out of order)",
                        moving.display(),
                        fixed.display(),
                        lag.lag_s * 1e3,
                        lag.quality,
                        lag.samples,
                        match lines.time_source {
                            FrameTimeSource::Timestamp => "Timestamp (filtered by PLUS)",
                            FrameTimeSource::FilteredHere =>
                                "UnfilteredTimestamp, filtered here as PLUS does",
                        },
                        f.used,
                        f.frames,
                        f.without_line,
                        f.outliers,
                        f.out_of_order,
                    );
                }
                Ok(())
            }
            _ => bail!("give --session, or --fixed-seq with --moving-seq and --moving-transform"),
        },
    }
}

fn temporal_session(
    dir: &SessionDir,
    kind: ImageSignal,
    out: Option<&Path>,
    json: bool,
) -> anyhow::Result<()> {
    let lines = cal::session_lines(dir)?;
    let sensor = if dir.sensor_capture().exists() {
        Some(cal::sensor_lag(
            &lines,
            &inputs::session_sensor(dir)?,
            kind,
        )?)
    } else {
        None
    };
    let tracker = if dir.tracker_capture().exists() {
        Some(cal::tracker_lag(&lines, &inputs::session_tracker(dir)?)?)
    } else {
        None
    };
    if sensor.is_none() && tracker.is_none() {
        bail!(
            "{}: neither {} nor {}",
            dir.root().display(),
            dir.sensor_capture().display(),
            dir.tracker_capture().display()
        );
    }
    if let (Some(path), Some(s)) = (out, &sensor) {
        let mut file = CalibrationFile::load_or_default(path)?;
        file.temporal = Some(TemporalSection {
            sensor_offset_s: -s.lag_s,
            quality: s.quality,
            tracker_offset_s: tracker.as_ref().map(|t| -t.lag_s),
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
