//! The session-directory format (docs/simulator.md, "Session directories"): which file holds
//! what, the metadata in `session.json`, and the truth files. The simulator writes session
//! directories; calibration, evaluation, export and the emulators read them — all through this
//! module, so a file name is spelled once.
//!
//! ```text
//! DIR/session.json        metadata (SessionMetadata)
//! DIR/rf.cap              RF frames (docs/capture-format.md)
//! DIR/sensor.cap          the MT9-B's serial link, every event (when the session has a sensor)
//! DIR/tracker.cap         the 6-DOF tracker's poses (when the session has a tracker)
//! DIR/truth/frames.csv    each frame's true pose
//! DIR/truth/sensor.csv    each MT9-B sample's true and measured orientation
//! DIR/truth/tracker.csv   each tracker sample's true pose and times
//! ```

pub mod bmode;
pub mod export;
pub mod scanner;
mod truth;

pub use truth::{TruthFrame, TruthSensorSample, TruthTrackerSample, TruthWriter};

use freehand_digitiser::Geometry;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// What the metadata's `format` says.
pub const FORMAT: &str = "freehand simulator session";

const METADATA: &str = "session.json";
const RF_CAPTURE: &str = "rf.cap";
const SENSOR_CAPTURE: &str = "sensor.cap";
const TRACKER_CAPTURE: &str = "tracker.cap";
const TRUTH_DIR: &str = "truth";
const TRUTH_FRAMES: &str = "truth/frames.csv";
const TRUTH_SENSOR: &str = "truth/sensor.csv";
const TRUTH_TRACKER: &str = "truth/tracker.csv";

/// Why a session directory could not be read or written; every error names the file.
#[derive(Debug, thiserror::Error)]
pub enum SessionDirError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: line {line}: {reason}")]
    Record {
        path: PathBuf,
        line: u64,
        reason: String,
    },
    #[error("{path}: {reason}")]
    Metadata { path: PathBuf, reason: String },
}

/// A session directory: the paths of its files.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SessionDir {
    root: PathBuf,
}

impl SessionDir {
    pub fn new(root: impl Into<PathBuf>) -> SessionDir {
        SessionDir { root: root.into() }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// True when `dir` holds a session's metadata.
    pub fn exists(&self) -> bool {
        self.metadata_file().exists()
    }

    pub fn metadata_file(&self) -> PathBuf {
        self.root.join(METADATA)
    }

    pub fn rf_capture(&self) -> PathBuf {
        self.root.join(RF_CAPTURE)
    }

    pub fn sensor_capture(&self) -> PathBuf {
        self.root.join(SENSOR_CAPTURE)
    }

    pub fn tracker_capture(&self) -> PathBuf {
        self.root.join(TRACKER_CAPTURE)
    }

    pub fn truth_dir(&self) -> PathBuf {
        self.root.join(TRUTH_DIR)
    }

    pub fn truth_frames(&self) -> PathBuf {
        self.root.join(TRUTH_FRAMES)
    }

    pub fn truth_sensor(&self) -> PathBuf {
        self.root.join(TRUTH_SENSOR)
    }

    pub fn truth_tracker(&self) -> PathBuf {
        self.root.join(TRUTH_TRACKER)
    }

    /// Creates the directory and its `truth/` folder.
    pub fn create(&self) -> Result<(), SessionDirError> {
        let truth = self.truth_dir();
        std::fs::create_dir_all(&truth).map_err(|source| SessionDirError::Io {
            path: truth,
            source,
        })
    }

    /// Reads `session.json`.
    pub fn read_metadata(&self) -> Result<SessionMetadata, SessionDirError> {
        let path = self.metadata_file();
        let text = std::fs::read_to_string(&path).map_err(|source| SessionDirError::Io {
            path: path.clone(),
            source,
        })?;
        serde_json::from_str(&text).map_err(|e| SessionDirError::Metadata {
            path,
            reason: e.to_string(),
        })
    }

    /// Writes `session.json`.
    pub fn write_metadata(&self, meta: &SessionMetadata) -> Result<(), SessionDirError> {
        let path = self.metadata_file();
        let text = serde_json::to_string_pretty(meta).expect("metadata serialises") + "\n";
        std::fs::write(&path, text).map_err(|source| SessionDirError::Io { path, source })
    }

    /// Every frame's true pose (`truth/frames.csv`), in order.
    pub fn read_truth_frames(&self) -> Result<Vec<TruthFrame>, SessionDirError> {
        truth::read_all(&self.truth_frames())
    }

    /// Every MT9-B sample's truth (`truth/sensor.csv`), in order.
    pub fn read_truth_sensor(&self) -> Result<Vec<TruthSensorSample>, SessionDirError> {
        truth::read_all(&self.truth_sensor())
    }

    /// Every tracker sample's truth (`truth/tracker.csv`), in order.
    pub fn read_truth_tracker(&self) -> Result<Vec<TruthTrackerSample>, SessionDirError> {
        truth::read_all(&self.truth_tracker())
    }
}

/// `session.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SessionMetadata {
    /// [`FORMAT`].
    pub format: String,
    pub version: u32,
    /// The scenario the session was made from, as the simulator wrote it (its own format).
    pub scenario: serde_json::Value,
    pub geometry: Geometry,
    /// Host time of the first frame (ns).
    pub t0_ns: u64,
    /// The files present, relative to the directory.
    pub files: SessionFiles,
    pub truth: SessionTruth,
    pub summary: SessionSummary,
}

/// The files of a session, relative to its directory.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SessionFiles {
    pub rf: String,
    pub sensor: Option<String>,
    pub tracker: Option<String>,
    pub frames: String,
    pub sensor_truth: String,
    pub tracker_truth: String,
}

impl SessionFiles {
    /// The names this module uses, with the sensor's and the tracker's only when present.
    pub fn standard(sensor: bool, tracker: bool) -> SessionFiles {
        SessionFiles {
            rf: RF_CAPTURE.into(),
            sensor: sensor.then(|| SENSOR_CAPTURE.into()),
            tracker: tracker.then(|| TRACKER_CAPTURE.into()),
            frames: TRUTH_FRAMES.into(),
            sensor_truth: TRUTH_SENSOR.into(),
            tracker_truth: TRUTH_TRACKER.into(),
        }
    }
}

/// The true values behind a session's streams.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SessionTruth {
    /// R_SB (B-scan → sensor), scalar first.
    pub r_sb: [f64; 4],
    /// The reconstruction (phantom) frame's orientation in G, scalar first.
    pub global_from_phantom: [f64; 4],
    pub frame_commit_delay_ms: f64,
    pub sensor_latency_ms: f64,
    pub tracker_latency_ms: f64,
    pub sensor_clock_drift_ppm: f64,
}

/// What a session holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SessionSummary {
    pub frames: usize,
    pub sensor_samples: usize,
    pub tracker_samples: usize,
}
