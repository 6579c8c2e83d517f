//! The calibration file (TOML, format in docs/calibration-file.md): the orientation sensor's
//! spatial calibration R_SB and its temporal offset, each with the figures that say how good it
//! is. Written by `freehand calibrate`, loaded by the daemon (`[sensor] calibration = "…"`).

use crate::toml_file::{parse_toml, read_text, TomlFileError};
use nalgebra::{Quaternion, UnitQuaternion};
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const FORMAT: &str = "freehand sensor calibration";

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFile {
    pub format: String,
    pub version: u32,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spatial: Option<SpatialSection>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub temporal: Option<TemporalSection>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpatialSection {
    /// R_SB (B-scan → sensor) as a unit quaternion, scalar first.
    pub r_sb: [f64; 4],
    /// The same as tilt, yaw, roll (degrees, R = Rz(roll)·Ry(yaw)·Rx(tilt)); informative.
    pub tilt_yaw_roll_deg: [f64; 3],
    pub sd_tilt_yaw_roll_deg: [f64; 3],
    pub residual_rms_deg: f64,
    pub condition: f64,
    pub images_used: usize,
    pub images_rejected: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TemporalSection {
    /// Added to the sensor's timestamps to put them on the frames' timeline (the negative of
    /// the sensor's lag), seconds.
    pub sensor_offset_s: f64,
    pub quality: f64,
    /// The same for a 6-DOF tracker's timestamps, when one was calibrated with the sensor.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tracker_offset_s: Option<f64>,
}

impl Default for CalibrationFile {
    fn default() -> Self {
        CalibrationFile {
            format: FORMAT.into(),
            version: 1,
            spatial: None,
            temporal: None,
        }
    }
}

impl CalibrationFile {
    pub fn load(file: &Path) -> Result<CalibrationFile, TomlFileError> {
        let text = read_text(file)?;
        let c: CalibrationFile = parse_toml(&text, file)?;
        let bad = |key: &str, reason: String| TomlFileError::Invalid {
            file: file.into(),
            key: key.into(),
            reason,
        };
        if c.format != FORMAT {
            return Err(bad(
                "format",
                format!("expected \"{FORMAT}\", found \"{}\"", c.format),
            ));
        }
        if c.version != 1 {
            return Err(bad("version", format!("expected 1, found {}", c.version)));
        }
        if let Some(s) = &c.spatial {
            let n = s.r_sb.iter().map(|x| x * x).sum::<f64>().sqrt();
            if n.is_nan() || (n - 1.0).abs() >= 1e-6 {
                return Err(bad(
                    "spatial.r_sb",
                    format!("expected a unit quaternion, its norm is {n}"),
                ));
            }
        }
        if let Some(t) = &c.temporal {
            let offsets = [
                ("temporal.sensor_offset_s", Some(t.sensor_offset_s)),
                ("temporal.tracker_offset_s", t.tracker_offset_s),
            ];
            for (key, offset) in offsets {
                if let Some(o) = offset.filter(|o| o.is_nan() || o.abs() >= 10.0) {
                    return Err(bad(
                        key,
                        format!("expected a few milliseconds, found {o} s"),
                    ));
                }
            }
        }
        Ok(c)
    }

    /// Loads `file` if it exists, for updating one section and keeping the other.
    pub fn load_or_default(file: &Path) -> Result<CalibrationFile, TomlFileError> {
        if file.exists() {
            CalibrationFile::load(file)
        } else {
            Ok(CalibrationFile::default())
        }
    }

    /// Writes the file (through a temporary file and a rename, so a reader never sees half).
    pub fn save(&self, file: &Path) -> Result<(), TomlFileError> {
        let text = format!(
            "# freehand orientation-sensor calibration (docs/calibration-file.md)\n{}",
            toml::to_string(self).expect("serialisable")
        );
        let tmp = file.with_extension("toml.tmp");
        let io = |source| TomlFileError::Write {
            file: file.into(),
            source,
        };
        std::fs::write(&tmp, text).map_err(io)?;
        std::fs::rename(&tmp, file).map_err(io)
    }

    /// R_SB, when the spatial calibration is present.
    pub fn r_sb(&self) -> Option<UnitQuaternion<f64>> {
        self.spatial.as_ref().map(|s| {
            let [w, x, y, z] = s.r_sb;
            UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z))
        })
    }

    pub fn sensor_offset_s(&self) -> Option<f64> {
        self.temporal.as_ref().map(|t| t.sensor_offset_s)
    }

    pub fn tracker_offset_s(&self) -> Option<f64> {
        self.temporal.as_ref().and_then(|t| t.tracker_offset_s)
    }
}

impl From<&super::spatial::SpatialCalibration> for SpatialSection {
    fn from(c: &super::spatial::SpatialCalibration) -> SpatialSection {
        let q = c.r_sb;
        SpatialSection {
            r_sb: [q.w, q.i, q.j, q.k],
            tilt_yaw_roll_deg: c.tilt_yaw_roll_deg,
            sd_tilt_yaw_roll_deg: c.sd_tilt_yaw_roll_deg,
            residual_rms_deg: c.residual_rms_deg,
            condition: c.condition,
            images_used: c.images_used,
            images_rejected: c.images_rejected,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_refuses_what_is_wrong() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cal.toml");
        let q = crate::orientation::rotation(0.05, -0.14, 3.05);
        let c = CalibrationFile {
            spatial: Some(SpatialSection {
                r_sb: [q.w, q.i, q.j, q.k],
                tilt_yaw_roll_deg: [2.9, -8.0, 175.0],
                sd_tilt_yaw_roll_deg: [0.3, 0.05, 0.02],
                residual_rms_deg: 0.4,
                condition: 21.0,
                images_used: 590,
                images_rejected: 11,
            }),
            temporal: Some(TemporalSection {
                sensor_offset_s: -0.0112,
                quality: 0.995,
                tracker_offset_s: Some(-0.019),
            }),
            ..CalibrationFile::default()
        };
        c.save(&path).unwrap();
        let back = CalibrationFile::load(&path).unwrap();
        assert_eq!(back, c);
        assert!(back.r_sb().unwrap().angle_to(&q) < 1e-12);
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, text.replace("r_sb = [", "r_sb = [2.0, ")).unwrap();
        let e = CalibrationFile::load(&path).unwrap_err().to_string();
        assert!(e.contains("cal.toml") && e.contains("spatial.r_sb"), "{e}");
        std::fs::write(
            &path,
            text.replace("tracker_offset_s = -0.019", "tracker_offset_s = 12.0"),
        )
        .unwrap();
        let e = CalibrationFile::load(&path).unwrap_err().to_string();
        assert!(e.contains("temporal.tracker_offset_s"), "{e}");
        std::fs::write(&path, "format = \"x\"\nversion = 1\n").unwrap();
        let e = CalibrationFile::load(&path).unwrap_err().to_string();
        assert!(e.contains("key `format`"), "{e}");
        assert_eq!(
            CalibrationFile::load_or_default(&dir.path().join("none.toml")).unwrap(),
            CalibrationFile::default()
        );
    }
}
