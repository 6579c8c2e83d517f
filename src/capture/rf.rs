//! RF captures: frames as the ring delivered them, with both timestamps.
//!
//! Metadata: `{"format": "freehand RF capture", "geometry": {…}}`. One record per frame (kind 1):
//! ring index, digitiser frame number and digitiser ticks (u64 LE each), then the samples (int16
//! LE, vector after vector); the record's host time is the frame's commit time. Kind 2 records a
//! loss: first ring index and count (u64 LE each), so a replay knows what the recording missed.
//! A daemon's recording adds kind 3, the producer restarted (its epoch, u64 LE: the frame clock
//! starts afresh), kind 4, frames the daemon read but could not record (count, u64 LE), and
//! kind 5, the first recorded frame's number among those the daemon read (u64 LE: a recording
//! started on request begins mid-run).

use super::{CaptureError, CaptureReader, CaptureWriter, StreamKind};
use freehand_clock::HostTime;
use freehand_digitiser::{Geometry, Lost, RfFrame};
use std::path::{Path, PathBuf};

const FRAME: u8 = 1;
const LOSS: u8 = 2;
const REATTACHED: u8 = 3;
const UNRECORDED: u8 = 4;
const FIRST: u8 = 5;
const FRAME_HEADER: usize = 24;

/// Writes RF frames to a capture.
pub struct RfRecorder {
    writer: CaptureWriter,
    geometry: Geometry,
    scratch: Vec<u8>,
}

impl RfRecorder {
    pub fn create(file: &Path, geometry: Geometry) -> Result<RfRecorder, CaptureError> {
        let meta = serde_json::json!({ "format": "freehand RF capture", "geometry": geometry });
        Ok(RfRecorder {
            writer: CaptureWriter::create(file, StreamKind::Rf, &meta)?,
            geometry,
            scratch: Vec::with_capacity(FRAME_HEADER + geometry.payload_bytes() as usize),
        })
    }

    pub fn append(&mut self, frame: &RfFrame) -> Result<(), CaptureError> {
        let s = &mut self.scratch;
        s.clear();
        s.extend_from_slice(&frame.ring_index.to_le_bytes());
        s.extend_from_slice(&frame.frame_number.to_le_bytes());
        s.extend_from_slice(&frame.digitiser_ticks.to_le_bytes());
        for v in frame.samples() {
            s.extend_from_slice(&v.to_le_bytes());
        }
        self.writer.append(FRAME, frame.committed.as_nanos(), s)
    }

    pub fn append_loss(&mut self, at: HostTime, lost: Lost) -> Result<(), CaptureError> {
        let mut p = [0u8; 16];
        p[..8].copy_from_slice(&lost.first.to_le_bytes());
        p[8..].copy_from_slice(&lost.count.to_le_bytes());
        self.writer.append(LOSS, at.as_nanos(), &p)
    }

    /// The producer restarted (a new ring epoch) at `at`.
    pub fn append_reattached(&mut self, at: HostTime, epoch: u64) -> Result<(), CaptureError> {
        self.writer
            .append(REATTACHED, at.as_nanos(), &epoch.to_le_bytes())
    }

    /// The next frame is the `seq`-th the daemon read (a recording's first record).
    pub fn append_first(&mut self, at: HostTime, seq: u64) -> Result<(), CaptureError> {
        self.writer.append(FIRST, at.as_nanos(), &seq.to_le_bytes())
    }

    /// `count` frames were read but not recorded, before the next one.
    pub fn append_unrecorded(&mut self, at: HostTime, count: u64) -> Result<(), CaptureError> {
        self.writer
            .append(UNRECORDED, at.as_nanos(), &count.to_le_bytes())
    }

    pub fn geometry(&self) -> &Geometry {
        &self.geometry
    }

    pub fn finish(self) -> Result<(), CaptureError> {
        self.writer.finish()
    }
}

/// What an RF capture holds next.
#[derive(Debug, PartialEq)]
pub enum RfRecord {
    Frame,
    Loss(Lost),
    /// The producer restarted with this epoch.
    Reattached(u64),
    /// Frames read but not recorded.
    Unrecorded(u64),
    /// The next frame is the n-th the daemon read.
    First(u64),
}

/// Reads RF frames from a capture.
pub struct RfReader {
    reader: CaptureReader,
    geometry: Geometry,
}

impl RfReader {
    pub fn open(file: &Path) -> Result<RfReader, CaptureError> {
        let reader = CaptureReader::open_stream(file, StreamKind::Rf)?;
        let geometry: Geometry = serde_json::from_value(reader.meta()["geometry"].clone())
            .map_err(|_| CaptureError::Header {
                file: PathBuf::from(file),
                offset: 16,
            })?;
        Ok(RfReader { reader, geometry })
    }

    pub fn geometry(&self) -> &Geometry {
        &self.geometry
    }

    /// Where an incomplete last record starts, once reached.
    pub fn truncated_at(&self) -> Option<u64> {
        self.reader.truncated_at()
    }

    /// The next record: a frame (into `out`, which has the capture's geometry) or a loss;
    /// `None` at the end. A damaged record is an error, after which reading goes on.
    pub fn next(&mut self, out: &mut RfFrame) -> Option<Result<RfRecord, CaptureError>> {
        let record = match self.reader.next_record()? {
            Ok(r) => r,
            Err(e) => return Some(Err(e)),
        };
        let p = &record.payload;
        let u64_at = |i: usize| u64::from_le_bytes(p[i..i + 8].try_into().expect("8 bytes"));
        Some(match record.kind {
            FRAME if p.len() == FRAME_HEADER + self.geometry.payload_bytes() as usize => {
                out.ring_index = u64_at(0);
                out.frame_number = u64_at(8);
                out.digitiser_ticks = u64_at(16);
                out.committed = HostTime::from_nanos(record.host_ns);
                for (s, b) in out
                    .samples_mut()
                    .iter_mut()
                    .zip(p[FRAME_HEADER..].chunks_exact(2))
                {
                    *s = i16::from_le_bytes([b[0], b[1]]);
                }
                Ok(RfRecord::Frame)
            }
            LOSS if p.len() == 16 => Ok(RfRecord::Loss(Lost {
                first: u64_at(0),
                count: u64_at(8),
            })),
            REATTACHED if p.len() == 8 => Ok(RfRecord::Reattached(u64_at(0))),
            UNRECORDED if p.len() == 8 => Ok(RfRecord::Unrecorded(u64_at(0))),
            FIRST if p.len() == 8 => Ok(RfRecord::First(u64_at(0))),
            _ => Err(CaptureError::Corrupt {
                file: self.reader.path().to_path_buf(),
                offset: record.offset,
                reason: "record does not fit the RF capture's geometry",
            }),
        })
    }
}

/// An RF capture as a digitiser emulator source: its frames at their recorded times.
pub struct RfCaptureSource {
    reader: RfReader,
}

impl RfCaptureSource {
    pub fn open(file: &Path) -> Result<RfCaptureSource, CaptureError> {
        Ok(RfCaptureSource {
            reader: RfReader::open(file)?,
        })
    }
}

impl freehand_digitiser::emulator::FrameSource for RfCaptureSource {
    fn geometry(&self) -> Geometry {
        *self.reader.geometry()
    }

    fn next_frame(&mut self, out: &mut RfFrame) -> bool {
        loop {
            match self.reader.next(out) {
                None => return false,
                Some(Ok(RfRecord::Frame)) => return true,
                Some(Ok(_)) => {}
                Some(Err(e)) => tracing::warn!(%e, "RF capture record skipped"),
            }
        }
    }

    fn has_times(&self) -> bool {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_and_losses_round_trip_and_truncation_is_survived() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rf.cap");
        let g = Geometry::new(3, 7, 14, 66.67e6, 0.3);
        let mut rec = RfRecorder::create(&path, g).unwrap();
        let mut f = RfFrame::new(g);
        for k in 0..5u64 {
            f.ring_index = k;
            f.frame_number = 100 + k;
            f.digitiser_ticks = 1000 * k;
            f.committed = HostTime::from_nanos(5_000 + k);
            for (i, s) in f.samples_mut().iter_mut().enumerate() {
                *s = (k as i16) * 100 - i as i16;
            }
            rec.append(&f).unwrap();
            if k == 2 {
                rec.append_loss(HostTime::from_nanos(1), Lost { first: 3, count: 2 })
                    .unwrap();
            }
        }
        rec.finish().unwrap();

        let mut r = RfReader::open(&path).unwrap();
        assert_eq!(r.geometry(), &g);
        let mut out = RfFrame::new(g);
        let mut got = Vec::new();
        while let Some(rec) = r.next(&mut out) {
            match rec.unwrap() {
                RfRecord::Frame => {
                    got.push((out.frame_number, out.samples()[6], out.committed.as_nanos()))
                }
                RfRecord::Loss(l) => got.push((l.first, l.count as i16, 0)),
                other => panic!("{other:?}"),
            }
        }
        assert_eq!(got[3], (3, 2, 0));
        assert_eq!(got[5], (104, 394, 5004));

        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 10]).unwrap();
        let mut r = RfReader::open(&path).unwrap();
        let mut n = 0;
        while let Some(rec) = r.next(&mut out) {
            rec.unwrap();
            n += 1;
        }
        assert_eq!(n, 5);
        assert!(r.truncated_at().is_some());
    }
}
