//! Capture files: append-only, checksummed records (format: docs/capture-format.md).
//!
//! Owns the container shared by every recorded stream — serial bytes from the MT9-B now, RF
//! frames and tracker poses later: a header (magic, version, stream kind, JSON metadata, CRC) and
//! framed records (marker, kind, length, host time, payload, CRC). A crash leaves at most one
//! incomplete record at the end; the reader stops cleanly before it and says so. A damaged
//! record is reported with its offset and the reader resynchronises on the next record marker.

pub mod journal;
pub mod rf;
pub mod sequence;
pub mod serial;
pub mod tracker;

use std::fs::File;
use std::io::{self, BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

const MAGIC: [u8; 8] = *b"FHCAP\0\r\n";
const VERSION: u16 = 1;
const MARKER: [u8; 2] = [0xB5, 0x52];
/// marker 2 + kind 1 + reserved 1 + length 4 + host time 8.
const RECORD_HEADER: usize = 16;
/// Largest record payload: a full RF frame is under 1 MiB; anything far larger is damage.
pub const MAX_RECORD: u32 = 64 << 20;
/// How often a writer forces its data to disk.
const SYNC_EVERY: Duration = Duration::from_secs(1);

/// What a capture holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StreamKind {
    /// Raw serial bytes of an Xbus device, with link events.
    Serial = 1,
    /// RF frames from the digitiser.
    Rf = 2,
    /// Poses from a 6-DOF tracker.
    Tracker = 3,
    /// The daemon's tracking stage's steps (a recording's journal).
    Journal = 4,
}

impl StreamKind {
    fn from_code(code: u16) -> Option<StreamKind> {
        match code {
            1 => Some(StreamKind::Serial),
            2 => Some(StreamKind::Rf),
            3 => Some(StreamKind::Tracker),
            4 => Some(StreamKind::Journal),
            _ => None,
        }
    }
}

/// Why a capture could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    #[error("{file}: {source}")]
    Io { file: PathBuf, source: io::Error },
    #[error("{file}: not a freehand capture (bad magic at offset 0)")]
    NotACapture { file: PathBuf },
    #[error("{file}: capture format version {found}, this build reads version {VERSION}")]
    Version { file: PathBuf, found: u16 },
    #[error("{file}: header damaged (checksum mismatch at offset {offset})")]
    Header { file: PathBuf, offset: u64 },
    #[error("{file}: holds a {found:?} stream, expected {expected:?}")]
    WrongStream {
        file: PathBuf,
        found: Option<StreamKind>,
        expected: StreamKind,
    },
    #[error("{file}: damaged record at offset {offset}: {reason}")]
    Corrupt {
        file: PathBuf,
        offset: u64,
        reason: &'static str,
    },
}

/// One record.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Record {
    /// Byte offset of the record in the file.
    pub offset: u64,
    pub kind: u8,
    /// Host `CLOCK_MONOTONIC` nanoseconds.
    pub host_ns: u64,
    pub payload: Vec<u8>,
}

/// Appends records to a new capture file.
pub struct CaptureWriter {
    file: PathBuf,
    out: BufWriter<File>,
    scratch: Vec<u8>,
    last_sync: Instant,
}

impl CaptureWriter {
    /// Creates `file` (never overwrites one) with the header.
    pub fn create(
        file: &Path,
        stream: StreamKind,
        meta: &serde_json::Value,
    ) -> Result<CaptureWriter, CaptureError> {
        let io_err = |source| CaptureError::Io {
            file: file.into(),
            source,
        };
        let f = File::options()
            .write(true)
            .create_new(true)
            .open(file)
            .map_err(io_err)?;
        let meta = serde_json::to_vec(meta).expect("JSON values serialise");
        let mut header = Vec::with_capacity(20 + meta.len());
        header.extend_from_slice(&MAGIC);
        header.extend_from_slice(&VERSION.to_le_bytes());
        header.extend_from_slice(&(stream as u16).to_le_bytes());
        header.extend_from_slice(&(meta.len() as u32).to_le_bytes());
        header.extend_from_slice(&meta);
        header.extend_from_slice(&crc32fast::hash(&header).to_le_bytes());
        let mut w = CaptureWriter {
            file: file.into(),
            out: BufWriter::new(f),
            scratch: Vec::with_capacity(4096),
            last_sync: Instant::now(),
        };
        w.out
            .write_all(&header)
            .and_then(|_| w.out.flush())
            .map_err(io_err)?;
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.file
    }

    /// Appends one record and hands it to the OS, so a crash of this process loses nothing;
    /// data reaches the disk at least every second.
    pub fn append(&mut self, kind: u8, host_ns: u64, payload: &[u8]) -> Result<(), CaptureError> {
        let s = &mut self.scratch;
        s.clear();
        s.extend_from_slice(&MARKER);
        s.push(kind);
        s.push(0);
        s.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        s.extend_from_slice(&host_ns.to_le_bytes());
        s.extend_from_slice(payload);
        let crc = crc32fast::hash(&s[2..]);
        s.extend_from_slice(&crc.to_le_bytes());
        let io_err = |source| CaptureError::Io {
            file: self.file.clone(),
            source,
        };
        self.out
            .write_all(s)
            .and_then(|_| self.out.flush())
            .map_err(io_err)?;
        if self.last_sync.elapsed() >= SYNC_EVERY {
            self.last_sync = Instant::now();
            self.out.get_ref().sync_data().map_err(io_err)?;
        }
        Ok(())
    }

    /// Flushes and syncs everything written.
    pub fn finish(mut self) -> Result<(), CaptureError> {
        let io_err = |source| CaptureError::Io {
            file: self.file.clone(),
            source,
        };
        self.out.flush().map_err(io_err)?;
        self.out.get_ref().sync_all().map_err(io_err)
    }
}

/// Reads a capture record by record.
pub struct CaptureReader {
    file: PathBuf,
    input: BufReader<File>,
    len: u64,
    offset: u64,
    stream: Option<StreamKind>,
    meta: serde_json::Value,
    truncated_at: Option<u64>,
    corrupt: u64,
}

impl CaptureReader {
    pub fn open(file: &Path) -> Result<CaptureReader, CaptureError> {
        let io_err = |source| CaptureError::Io {
            file: file.into(),
            source,
        };
        let f = File::open(file).map_err(io_err)?;
        let len = f.metadata().map_err(io_err)?.len();
        let mut input = BufReader::with_capacity(1 << 16, f);
        let mut fixed = [0u8; 16];
        if input.read_exact(&mut fixed).is_err() || fixed[..8] != MAGIC {
            return Err(CaptureError::NotACapture { file: file.into() });
        }
        let version = u16::from_le_bytes([fixed[8], fixed[9]]);
        if version != VERSION {
            return Err(CaptureError::Version {
                file: file.into(),
                found: version,
            });
        }
        let meta_len = u32::from_le_bytes([fixed[12], fixed[13], fixed[14], fixed[15]]) as u64;
        if 16 + meta_len + 4 > len {
            return Err(CaptureError::Header {
                file: file.into(),
                offset: 12,
            });
        }
        let mut rest = vec![0u8; meta_len as usize + 4];
        input.read_exact(&mut rest).map_err(io_err)?;
        let (meta_bytes, crc) = rest.split_at(meta_len as usize);
        let mut hasher = crc32fast::Hasher::new();
        hasher.update(&fixed);
        hasher.update(meta_bytes);
        if hasher.finalize().to_le_bytes() != crc {
            return Err(CaptureError::Header {
                file: file.into(),
                offset: 16 + meta_len,
            });
        }
        let meta = serde_json::from_slice(meta_bytes).map_err(|_| CaptureError::Header {
            file: file.into(),
            offset: 16,
        })?;
        Ok(CaptureReader {
            file: file.into(),
            input,
            len,
            offset: 16 + meta_len + 4,
            stream: StreamKind::from_code(u16::from_le_bytes([fixed[10], fixed[11]])),
            meta,
            truncated_at: None,
            corrupt: 0,
        })
    }

    /// Opens a capture and checks that it holds `expected`.
    pub fn open_stream(file: &Path, expected: StreamKind) -> Result<CaptureReader, CaptureError> {
        let r = CaptureReader::open(file)?;
        if r.stream != Some(expected) {
            return Err(CaptureError::WrongStream {
                file: file.into(),
                found: r.stream,
                expected,
            });
        }
        Ok(r)
    }

    pub fn path(&self) -> &Path {
        &self.file
    }

    pub fn meta(&self) -> &serde_json::Value {
        &self.meta
    }

    pub fn stream(&self) -> Option<StreamKind> {
        self.stream
    }

    /// Where an incomplete last record starts, once the reader reached it.
    pub fn truncated_at(&self) -> Option<u64> {
        self.truncated_at
    }

    /// Damaged records met so far.
    pub fn corrupt_records(&self) -> u64 {
        self.corrupt
    }

    /// The next record; `None` at the end (or before an incomplete last record); an error for a
    /// damaged record, after which reading goes on at the next intact one.
    pub fn next_record(&mut self) -> Option<Result<Record, CaptureError>> {
        if self.offset >= self.len || self.truncated_at.is_some() {
            return None;
        }
        let start = self.offset;
        match self.read_at(start) {
            Ok(Some(record)) => {
                self.offset = start + RECORD_HEADER as u64 + record.payload.len() as u64 + 4;
                Some(Ok(record))
            }
            Ok(None) => {
                self.truncated_at = Some(start);
                None
            }
            Err(Damage::Io(source)) => {
                self.offset = self.len;
                Some(Err(CaptureError::Io {
                    file: self.file.clone(),
                    source,
                }))
            }
            Err(Damage::Corrupt(reason)) => {
                self.corrupt += 1;
                self.offset = self.resync(start + 1);
                Some(Err(CaptureError::Corrupt {
                    file: self.file.clone(),
                    offset: start,
                    reason,
                }))
            }
        }
    }

    /// The offset of the next intact record after `from` (or the end).
    fn resync(&mut self, from: u64) -> u64 {
        let mut at = from;
        while at + RECORD_HEADER as u64 + 4 <= self.len {
            let mut pair = [0u8; 2];
            if self.input.seek(SeekFrom::Start(at)).is_err()
                || self.input.read_exact(&mut pair).is_err()
            {
                break;
            }
            if pair == MARKER && matches!(self.read_at(at), Ok(Some(_))) {
                return at;
            }
            at += 1;
        }
        // Nothing intact follows: what remains is one damaged or incomplete tail.
        self.len
    }

    /// Reads the record at `at`: `Ok(None)` when the file ends inside it.
    fn read_at(&mut self, at: u64) -> Result<Option<Record>, Damage> {
        self.input.seek(SeekFrom::Start(at)).map_err(Damage::Io)?;
        let remaining = self.len - at;
        if remaining < RECORD_HEADER as u64 {
            return if remaining >= 2 && !self.marker_here()? {
                Err(Damage::Corrupt("no record marker"))
            } else {
                Ok(None)
            };
        }
        let mut h = [0u8; RECORD_HEADER];
        self.input.read_exact(&mut h).map_err(Damage::Io)?;
        if h[..2] != MARKER {
            return Err(Damage::Corrupt("no record marker"));
        }
        let len = u32::from_le_bytes([h[4], h[5], h[6], h[7]]);
        if len > MAX_RECORD {
            return Err(Damage::Corrupt("record length out of bounds"));
        }
        if remaining < RECORD_HEADER as u64 + len as u64 + 4 {
            return Ok(None);
        }
        let mut payload = vec![0u8; len as usize];
        let mut crc = [0u8; 4];
        self.input.read_exact(&mut payload).map_err(Damage::Io)?;
        self.input.read_exact(&mut crc).map_err(Damage::Io)?;
        let mut hasher = crc32fast::Hasher::new();
        hasher.update(&h[2..]);
        hasher.update(&payload);
        if hasher.finalize().to_le_bytes() != crc {
            return Err(Damage::Corrupt("checksum mismatch"));
        }
        Ok(Some(Record {
            offset: at,
            kind: h[2],
            host_ns: u64::from_le_bytes(h[8..16].try_into().expect("8 bytes")),
            payload,
        }))
    }

    fn marker_here(&mut self) -> Result<bool, Damage> {
        let mut pair = [0u8; 2];
        self.input.read_exact(&mut pair).map_err(Damage::Io)?;
        Ok(pair == MARKER)
    }
}

enum Damage {
    Io(io::Error),
    Corrupt(&'static str),
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_sample(path: &Path, n: u64) -> Vec<u64> {
        let mut w =
            CaptureWriter::create(path, StreamKind::Serial, &serde_json::json!({"k": 1})).unwrap();
        let mut offsets = Vec::new();
        for i in 0..n {
            offsets.push(std::fs::metadata(path).unwrap().len());
            w.append(2, 1000 + i, &vec![i as u8; (i % 7) as usize * 10])
                .unwrap();
        }
        w.finish().unwrap();
        offsets
    }

    fn read_all(path: &Path) -> (Vec<Record>, Vec<String>, CaptureReader) {
        let mut r = CaptureReader::open(path).unwrap();
        let (mut ok, mut errs) = (Vec::new(), Vec::new());
        while let Some(rec) = r.next_record() {
            match rec {
                Ok(rec) => ok.push(rec),
                Err(e) => errs.push(e.to_string()),
            }
        }
        (ok, errs, r)
    }

    #[test]
    fn records_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.cap");
        write_sample(&path, 20);
        let (records, errs, r) = read_all(&path);
        assert!(errs.is_empty());
        assert_eq!(records.len(), 20);
        assert_eq!(records[13].host_ns, 1013);
        assert_eq!(records[13].payload, vec![13u8; 60]);
        assert_eq!(r.meta()["k"], 1);
        assert_eq!(r.truncated_at(), None);
        assert!(
            CaptureWriter::create(&path, StreamKind::Serial, &serde_json::json!({})).is_err(),
            "never overwrites"
        );
    }

    #[test]
    fn truncated_file_reads_up_to_its_last_complete_record() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.cap");
        let offsets = write_sample(&path, 10);
        let full = std::fs::read(&path).unwrap();
        for cut in [offsets[7] + 1, offsets[7] + 17, full.len() as u64 - 1] {
            std::fs::write(&path, &full[..cut as usize]).unwrap();
            let (records, errs, r) = read_all(&path);
            let expect = if cut == full.len() as u64 - 1 { 9 } else { 7 };
            assert_eq!(records.len(), expect, "cut at {cut}");
            assert!(errs.is_empty(), "{errs:?}");
            assert!(r.truncated_at().is_some());
        }
    }

    #[test]
    fn damaged_record_is_reported_with_its_offset_and_reading_goes_on() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.cap");
        let offsets = write_sample(&path, 10);
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[offsets[4] as usize + 20] ^= 0xFF;
        std::fs::write(&path, &bytes).unwrap();
        let (records, errs, r) = read_all(&path);
        assert_eq!(records.len(), 9);
        assert_eq!(
            errs,
            vec![format!(
                "{}: damaged record at offset {}: checksum mismatch",
                path.display(),
                offsets[4]
            )]
        );
        assert_eq!(r.corrupt_records(), 1);
        assert_eq!(records[4].host_ns, 1005);
    }

    #[test]
    fn header_problems_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("h.cap");
        std::fs::write(&path, b"not a capture at all").unwrap();
        assert!(matches!(
            CaptureReader::open(&path),
            Err(CaptureError::NotACapture { .. })
        ));
        let path = dir.path().join("s.cap");
        write_sample(&path, 1);
        assert!(matches!(
            CaptureReader::open_stream(&path, StreamKind::Rf),
            Err(CaptureError::WrongStream { .. })
        ));
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[17] ^= 1;
        std::fs::write(&path, &bytes).unwrap();
        assert!(matches!(
            CaptureReader::open(&path),
            Err(CaptureError::Header { .. })
        ));
    }
}
