//! Journal captures: every step the daemon's tracking stage took, in order — what a replay of
//! a recording makes the same stage do again (docs/capture-format.md, "Journal stream").
//!
//! Records (kind, payload; host time): 1 control request (code u8: 1 start sweep, 2 end
//! sweep, 3 reset); 2 an MT9-B sample (sequence number u64, acquisition time ns u64, q_GS w x y z
//! f64; LE); 3 settle (empty; at `now`); 4 frame skipped (sequence number u64); 5 frame tracked
//! (sequence number u64, acquisition time ns u64, frames dropped before it u8; at `now`);
//! 6 steps lost (count u64: the recorder could not take them); 7 the stage restarted (its
//! first sweep number u32: a recording's first record).

use super::{CaptureError, CaptureReader, CaptureWriter, StreamKind};
use crate::daemon::pipeline::{OrientationSample, Request};
use crate::daemon::track::Step;
use freehand_clock::HostTime;
use nalgebra::{Quaternion, UnitQuaternion};
use std::path::Path;

const REQUEST: u8 = 1;
const SAMPLE: u8 = 2;
const SETTLE: u8 = 3;
const SKIP: u8 = 4;
const FRAME: u8 = 5;
const LOST: u8 = 6;
const BEGIN: u8 = 7;

/// A journal record.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Entry {
    Step(Step),
    /// Steps the recording lost here.
    Lost(u64),
}

fn request_code(r: Request) -> u8 {
    match r {
        Request::StartSweep => 1,
        Request::EndSweep => 2,
        Request::Reset => 3,
    }
}

/// Writes a journal capture.
pub struct JournalWriter {
    writer: CaptureWriter,
}

impl JournalWriter {
    pub fn create(file: &Path) -> Result<JournalWriter, CaptureError> {
        let meta = serde_json::json!({ "format": "freehand tracking journal" });
        Ok(JournalWriter {
            writer: CaptureWriter::create(file, StreamKind::Journal, &meta)?,
        })
    }

    pub fn append(&mut self, entry: &Entry) -> Result<(), CaptureError> {
        let mut p = [0u8; 48];
        let u64s = |p: &mut [u8; 48], a: u64, b: u64| {
            p[..8].copy_from_slice(&a.to_le_bytes());
            p[8..16].copy_from_slice(&b.to_le_bytes());
        };
        let (kind, at, len) = match *entry {
            Entry::Step(Step::Request(r)) => {
                p[0] = request_code(r);
                (REQUEST, 0, 1)
            }
            Entry::Step(Step::Sample { seq, sample }) => {
                u64s(&mut p, seq, sample.acquired.as_nanos());
                let q = sample.q_gs.quaternion();
                for (k, v) in [q.w, q.i, q.j, q.k].into_iter().enumerate() {
                    p[16 + 8 * k..24 + 8 * k].copy_from_slice(&v.to_le_bytes());
                }
                (SAMPLE, 0, 48)
            }
            Entry::Step(Step::Settle { now }) => (SETTLE, now.as_nanos(), 0),
            Entry::Step(Step::Skip { seq }) => {
                u64s(&mut p, seq, 0);
                (SKIP, 0, 8)
            }
            Entry::Step(Step::Frame {
                seq,
                acquired,
                now,
                dropped_before,
            }) => {
                u64s(&mut p, seq, acquired.as_nanos());
                p[16] = dropped_before as u8;
                (FRAME, now.as_nanos(), 17)
            }
            Entry::Lost(count) => {
                u64s(&mut p, count, 0);
                (LOST, 0, 8)
            }
            Entry::Step(Step::Begin { first_sweep }) => {
                p[..4].copy_from_slice(&first_sweep.to_le_bytes());
                (BEGIN, 0, 4)
            }
        };
        self.writer.append(kind, at, &p[..len])
    }

    pub fn finish(self) -> Result<(), CaptureError> {
        self.writer.finish()
    }
}

/// Reads a journal capture entry by entry.
pub struct JournalReader {
    reader: CaptureReader,
}

impl JournalReader {
    pub fn open(file: &Path) -> Result<JournalReader, CaptureError> {
        Ok(JournalReader {
            reader: CaptureReader::open_stream(file, StreamKind::Journal)?,
        })
    }

    /// Where an incomplete last record starts, once reached.
    pub fn truncated_at(&self) -> Option<u64> {
        self.reader.truncated_at()
    }

    /// The next entry with its offset; `None` at the end. A damaged record is an error, after
    /// which reading goes on.
    pub fn next_entry(&mut self) -> Option<Result<(u64, Entry), CaptureError>> {
        let record = match self.reader.next_record()? {
            Ok(r) => r,
            Err(e) => return Some(Err(e)),
        };
        let p = &record.payload;
        let u64_at = |i: usize| u64::from_le_bytes(p[i..i + 8].try_into().expect("8 bytes"));
        let now = HostTime::from_nanos(record.host_ns);
        let step = match (record.kind, p.len()) {
            (REQUEST, 1) => match p[0] {
                1 => Some(Entry::Step(Step::Request(Request::StartSweep))),
                2 => Some(Entry::Step(Step::Request(Request::EndSweep))),
                3 => Some(Entry::Step(Step::Request(Request::Reset))),
                _ => None,
            },
            (SAMPLE, 48) => {
                let f = |i: usize| f64::from_le_bytes(p[i..i + 8].try_into().expect("8 bytes"));
                // Unit when recorded: the same bits back, not renormalised.
                let q_gs =
                    UnitQuaternion::new_unchecked(Quaternion::new(f(16), f(24), f(32), f(40)));
                Some(Entry::Step(Step::Sample {
                    seq: u64_at(0),
                    sample: OrientationSample {
                        acquired: HostTime::from_nanos(u64_at(8)),
                        q_gs,
                    },
                }))
            }
            (SETTLE, 0) => Some(Entry::Step(Step::Settle { now })),
            (SKIP, 8) => Some(Entry::Step(Step::Skip { seq: u64_at(0) })),
            (FRAME, 17) => Some(Entry::Step(Step::Frame {
                seq: u64_at(0),
                acquired: HostTime::from_nanos(u64_at(8)),
                now,
                dropped_before: p[16] != 0,
            })),
            (LOST, 8) => Some(Entry::Lost(u64_at(0))),
            (BEGIN, 4) => Some(Entry::Step(Step::Begin {
                first_sweep: u32::from_le_bytes(p[..4].try_into().expect("4 bytes")),
            })),
            _ => None,
        };
        Some(
            step.map(|s| (record.offset, s))
                .ok_or(CaptureError::Corrupt {
                    file: self.reader.path().to_path_buf(),
                    offset: record.offset,
                    reason: "not a journal record (unknown kind or length)",
                }),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_entry_round_trips_in_order_and_a_cut_journal_reads_to_its_last_record() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("journal.cap");
        let t = HostTime::from_nanos;
        let entries = [
            Entry::Step(Step::Begin { first_sweep: 7 }),
            Entry::Step(Step::Request(Request::StartSweep)),
            Entry::Step(Step::Sample {
                seq: 3,
                sample: OrientationSample {
                    acquired: t(123_456_789),
                    q_gs: UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3),
                },
            }),
            Entry::Step(Step::Settle { now: t(77) }),
            Entry::Step(Step::Skip { seq: 41 }),
            Entry::Step(Step::Frame {
                seq: 42,
                acquired: t(999_000_001),
                now: t(1_000_000_007),
                dropped_before: true,
            }),
            Entry::Lost(5),
            Entry::Step(Step::Request(Request::Reset)),
            Entry::Step(Step::Request(Request::EndSweep)),
        ];
        let mut w = JournalWriter::create(&path).unwrap();
        for e in &entries {
            w.append(e).unwrap();
        }
        w.finish().unwrap();
        let read = |path: &Path| {
            let mut r = JournalReader::open(path).unwrap();
            let mut got = Vec::new();
            while let Some(e) = r.next_entry() {
                got.push(e.unwrap().1);
            }
            (got, r.truncated_at())
        };
        assert_eq!(read(&path), (entries.to_vec(), None));
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 3]).unwrap();
        let (got, truncated) = read(&path);
        assert_eq!(got, entries[..entries.len() - 1].to_vec());
        assert!(truncated.is_some());
    }
}
