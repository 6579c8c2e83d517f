//! The truth files of a session directory: CSV with a header row, one record per frame or
//! sample, poses as translation (mm) and unit quaternion (scalar first).

use super::SessionDirError;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// One frame's truth (`truth/frames.csv`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TruthFrame {
    pub frame: u64,
    pub acquired_ns: u64,
    /// `phantom_from_bscan`.
    pub pose: Isometry3<f64>,
}

/// One MT9-B sample's truth (`truth/sensor.csv`): the orientation the device was at and the one
/// it reported (with its errors).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TruthSensorSample {
    pub counter: u64,
    pub acquired_ns: u64,
    pub truth: UnitQuaternion<f64>,
    pub measured: UnitQuaternion<f64>,
}

/// One tracker sample's truth (`truth/tracker.csv`): when the pose was true, when the tracker
/// stamped it, and the true `phantom_from_bscan`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TruthTrackerSample {
    pub counter: u64,
    pub true_ns: u64,
    pub stamped_ns: u64,
    pub pose: Isometry3<f64>,
}

/// A record type of a truth file, converted to and from its CSV row.
pub trait TruthRecord: Sized {
    type Row: Serialize + DeserializeOwned;
    fn to_row(&self) -> Self::Row;
    fn from_row(row: Self::Row) -> Result<Self, String>;
}

fn quaternion(w: f64, x: f64, y: f64, z: f64) -> Result<UnitQuaternion<f64>, String> {
    let q = Quaternion::new(w, x, y, z);
    let n = q.norm();
    if !n.is_finite() || (n - 1.0).abs() > 1e-6 {
        return Err(format!("({w}, {x}, {y}, {z}) is not a unit quaternion"));
    }
    Ok(UnitQuaternion::from_quaternion(q))
}

fn pose(t: [f64; 3], q: [f64; 4]) -> Result<Isometry3<f64>, String> {
    if t.iter().any(|v| !v.is_finite()) {
        return Err(format!("translation {t:?} is not finite"));
    }
    Ok(Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        quaternion(q[0], q[1], q[2], q[3])?,
    ))
}

#[derive(Serialize, Deserialize)]
pub struct FrameRow {
    frame: u64,
    acquired_ns: u64,
    tx_mm: f64,
    ty_mm: f64,
    tz_mm: f64,
    qw: f64,
    qx: f64,
    qy: f64,
    qz: f64,
}

impl TruthRecord for TruthFrame {
    type Row = FrameRow;
    fn to_row(&self) -> FrameRow {
        let (t, q) = (self.pose.translation.vector, self.pose.rotation);
        FrameRow {
            frame: self.frame,
            acquired_ns: self.acquired_ns,
            tx_mm: t.x,
            ty_mm: t.y,
            tz_mm: t.z,
            qw: q.w,
            qx: q.i,
            qy: q.j,
            qz: q.k,
        }
    }
    fn from_row(r: FrameRow) -> Result<Self, String> {
        Ok(TruthFrame {
            frame: r.frame,
            acquired_ns: r.acquired_ns,
            pose: pose([r.tx_mm, r.ty_mm, r.tz_mm], [r.qw, r.qx, r.qy, r.qz])?,
        })
    }
}

#[derive(Serialize, Deserialize)]
pub struct SensorRow {
    counter: u64,
    acquired_ns: u64,
    true_qw: f64,
    true_qx: f64,
    true_qy: f64,
    true_qz: f64,
    measured_qw: f64,
    measured_qx: f64,
    measured_qy: f64,
    measured_qz: f64,
}

impl TruthRecord for TruthSensorSample {
    type Row = SensorRow;
    fn to_row(&self) -> SensorRow {
        let (t, m) = (self.truth, self.measured);
        SensorRow {
            counter: self.counter,
            acquired_ns: self.acquired_ns,
            true_qw: t.w,
            true_qx: t.i,
            true_qy: t.j,
            true_qz: t.k,
            measured_qw: m.w,
            measured_qx: m.i,
            measured_qy: m.j,
            measured_qz: m.k,
        }
    }
    fn from_row(r: SensorRow) -> Result<Self, String> {
        Ok(TruthSensorSample {
            counter: r.counter,
            acquired_ns: r.acquired_ns,
            truth: quaternion(r.true_qw, r.true_qx, r.true_qy, r.true_qz)?,
            measured: quaternion(r.measured_qw, r.measured_qx, r.measured_qy, r.measured_qz)?,
        })
    }
}

#[derive(Serialize, Deserialize)]
pub struct TrackerRow {
    counter: u64,
    true_ns: u64,
    stamped_ns: u64,
    tx_mm: f64,
    ty_mm: f64,
    tz_mm: f64,
    qw: f64,
    qx: f64,
    qy: f64,
    qz: f64,
}

impl TruthRecord for TruthTrackerSample {
    type Row = TrackerRow;
    fn to_row(&self) -> TrackerRow {
        let (t, q) = (self.pose.translation.vector, self.pose.rotation);
        TrackerRow {
            counter: self.counter,
            true_ns: self.true_ns,
            stamped_ns: self.stamped_ns,
            tx_mm: t.x,
            ty_mm: t.y,
            tz_mm: t.z,
            qw: q.w,
            qx: q.i,
            qy: q.j,
            qz: q.k,
        }
    }
    fn from_row(r: TrackerRow) -> Result<Self, String> {
        Ok(TruthTrackerSample {
            counter: r.counter,
            true_ns: r.true_ns,
            stamped_ns: r.stamped_ns,
            pose: pose([r.tx_mm, r.ty_mm, r.tz_mm], [r.qw, r.qx, r.qy, r.qz])?,
        })
    }
}

/// Reads every record of a truth file; errors name the file and the line.
pub(super) fn read_all<T: TruthRecord>(path: &Path) -> Result<Vec<T>, SessionDirError> {
    let mut reader = csv::Reader::from_path(path).map_err(|e| csv_error(path, e))?;
    let mut out = Vec::new();
    for row in reader.deserialize::<T::Row>() {
        let row = row.map_err(|e| csv_error(path, e))?;
        let line = out.len() as u64 + 2;
        out.push(T::from_row(row).map_err(|reason| SessionDirError::Record {
            path: path.into(),
            line,
            reason,
        })?);
    }
    Ok(out)
}

fn csv_error(path: &Path, e: csv::Error) -> SessionDirError {
    let line = e.position().map_or(0, |p| p.line());
    let reason = e.to_string();
    match e.into_kind() {
        csv::ErrorKind::Io(source) => SessionDirError::Io {
            path: path.into(),
            source,
        },
        _ => SessionDirError::Record {
            path: path.into(),
            line,
            reason,
        },
    }
}

/// Writes a truth file record by record (the header first).
pub struct TruthWriter<T: TruthRecord> {
    path: PathBuf,
    writer: csv::Writer<std::fs::File>,
    _record: std::marker::PhantomData<T>,
}

impl<T: TruthRecord> TruthWriter<T> {
    pub fn create(path: &Path) -> Result<TruthWriter<T>, SessionDirError> {
        Ok(TruthWriter {
            writer: csv::Writer::from_path(path).map_err(|e| csv_error(path, e))?,
            path: path.into(),
            _record: std::marker::PhantomData,
        })
    }

    pub fn append(&mut self, record: &T) -> Result<(), SessionDirError> {
        self.writer
            .serialize(record.to_row())
            .map_err(|e| csv_error(&self.path, e))
    }

    pub fn finish(mut self) -> Result<(), SessionDirError> {
        self.writer.flush().map_err(|source| SessionDirError::Io {
            path: self.path.clone(),
            source,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn frames_round_trip_exactly_and_errors_name_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("frames.csv");
        let frames: Vec<TruthFrame> = (0..3)
            .map(|k| TruthFrame {
                frame: k,
                acquired_ns: 10_000_000_000 + k * 33_333_333,
                pose: Isometry3::from_parts(
                    Translation3::new(1.0 / 3.0, k as f64, -2.5),
                    UnitQuaternion::from_scaled_axis(Vector3::new(0.1, -0.2, 0.3 * k as f64)),
                ),
            })
            .collect();
        let mut w = TruthWriter::create(&path).unwrap();
        for f in &frames {
            w.append(f).unwrap();
        }
        w.finish().unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.starts_with("frame,acquired_ns,tx_mm,ty_mm,tz_mm,qw,qx,qy,qz\n"));
        assert_eq!(read_all::<TruthFrame>(&path).unwrap(), frames);

        let mut lines: Vec<&str> = text.lines().collect();
        lines[2] = "1,10033333333,0.5,1,2,2,0,0,0";
        std::fs::write(&path, lines.join("\n")).unwrap();
        let e = read_all::<TruthFrame>(&path).unwrap_err().to_string();
        assert!(
            e.contains("frames.csv: line 3: ") && e.contains("unit quaternion"),
            "{e}"
        );
        lines[2] = "1,x,0.5,1,2,1,0,0,0";
        std::fs::write(&path, lines.join("\n")).unwrap();
        let e = read_all::<TruthFrame>(&path).unwrap_err().to_string();
        assert!(e.contains("frames.csv: line 3: "), "{e}");
    }
}
