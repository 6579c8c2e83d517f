//! Tracker captures: 6-DOF poses from an optical tracker (Polaris-like), with host timestamps.
//!
//! Metadata: `{"format": "freehand tracker capture", "rate_hz": …, "tool": "…"}`. One record per
//! measurement (kind 1): counter (u64), position x, y, z (mm), rotation w, x, y, z (unit
//! quaternion, scalar first) — all little-endian f64 after the counter; the record's host time is
//! when the measurement reached the host (the tracker's latency after the true time).

use super::{CaptureError, CaptureReader, CaptureWriter, StreamKind};
use freehand_clock::HostTime;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use std::path::Path;

const POSE: u8 = 1;
const POSE_LEN: usize = 8 + 7 * 8;

/// One tracker measurement: `tracker_from_tool`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackerSample {
    pub counter: u64,
    pub at: HostTime,
    pub pose: Isometry3<f64>,
}

pub struct TrackerRecorder {
    writer: CaptureWriter,
}

impl TrackerRecorder {
    pub fn create(file: &Path, rate_hz: f64, tool: &str) -> Result<TrackerRecorder, CaptureError> {
        let meta = serde_json::json!({ "format": "freehand tracker capture", "rate_hz": rate_hz, "tool": tool });
        Ok(TrackerRecorder {
            writer: CaptureWriter::create(file, StreamKind::Tracker, &meta)?,
        })
    }

    pub fn append(&mut self, s: &TrackerSample) -> Result<(), CaptureError> {
        let mut p = Vec::with_capacity(POSE_LEN);
        p.extend_from_slice(&s.counter.to_le_bytes());
        let t = s.pose.translation.vector;
        let q = s.pose.rotation;
        for v in [t.x, t.y, t.z, q.w, q.i, q.j, q.k] {
            p.extend_from_slice(&v.to_le_bytes());
        }
        self.writer.append(POSE, s.at.as_nanos(), &p)
    }

    pub fn finish(self) -> Result<(), CaptureError> {
        self.writer.finish()
    }
}

/// Reads every intact sample of a tracker capture (damaged records are skipped and returned).
pub fn read_all(file: &Path) -> Result<(Vec<TrackerSample>, Vec<CaptureError>), CaptureError> {
    let mut reader = CaptureReader::open_stream(file, StreamKind::Tracker)?;
    let (mut samples, mut damaged) = (Vec::new(), Vec::new());
    while let Some(r) = reader.next_record() {
        match r {
            Ok(r) if r.kind == POSE && r.payload.len() == POSE_LEN => {
                let f = |i: usize| {
                    f64::from_le_bytes(
                        r.payload[8 + 8 * i..16 + 8 * i]
                            .try_into()
                            .expect("8 bytes"),
                    )
                };
                let counter = u64::from_le_bytes(r.payload[..8].try_into().expect("8 bytes"));
                let rotation =
                    UnitQuaternion::from_quaternion(Quaternion::new(f(3), f(4), f(5), f(6)));
                samples.push(TrackerSample {
                    counter,
                    at: HostTime::from_nanos(r.host_ns),
                    pose: Isometry3::from_parts(Translation3::new(f(0), f(1), f(2)), rotation),
                });
            }
            Ok(r) => damaged.push(CaptureError::Corrupt {
                file: file.into(),
                offset: r.offset,
                reason: "not a tracker pose record",
            }),
            Err(e) => damaged.push(e),
        }
    }
    Ok((samples, damaged))
}
