//! Sequence metafiles as PLUS writes them and 3D Slicer's Sequences module reads them: MetaIO
//! (`.mha` with the pixels inline, `.mhd` with a separate `.raw`/`.zraw`) and NRRD (`.nrrd`,
//! inline), as `.igs.mha`, `.seq.nrrd`, `.igs.nrrd`. Format notes: docs/sequence-files.md.
//!
//! A sequence is a stack of N frames of W × H pixels (8- or 16-bit; `DimSize = 0 0 N` for a
//! tracker-only file) plus per-frame fields `Seq_FrameNNNN_<name>`: FrameNumber, Timestamp
//! (filtered), UnfilteredTimestamp, ImageStatus, and `<From>To<To>Transform` (16 numbers, a
//! row-major 4×4 mapping From coordinates into To) with its `…TransformStatus`. Compressed pixel
//! data is one zlib stream for all frames (gzip in NRRD). Transforms are asked for by name and
//! composed from the ones the file holds (ProbeToReference from ProbeToTracker and
//! ReferenceToTracker). Images are handed out in the B-scan layout (vector after vector, vector
//! 0 on the marked side, sample 0 nearest the probe), whatever `UltrasoundImageOrientation` the
//! file declares.

use flate2::read::{GzDecoder, ZlibDecoder};
use flate2::write::{GzEncoder, ZlibEncoder};
use nalgebra::Matrix4;
use std::collections::{BTreeMap, VecDeque};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// The dynamic range the project's own 8-bit B-mode exports are log-compressed over.
pub const BMODE_DYNAMIC_RANGE_DB: f32 = 50.0;

#[derive(Debug, thiserror::Error)]
pub enum SequenceError {
    #[error("{file}: {source}")]
    Io {
        file: PathBuf,
        source: std::io::Error,
    },
    #[error("{file}: field `{field}`: {reason}")]
    Field {
        file: PathBuf,
        field: String,
        reason: String,
    },
    #[error("{file}: pixel data truncated: {found} bytes, {expected} expected")]
    Truncated {
        file: PathBuf,
        expected: usize,
        found: usize,
    },
    #[error("{file}: cannot provide transform `{name}`: the file has {available}")]
    TransformUnavailable {
        file: PathBuf,
        name: String,
        available: String,
    },
    #[error("{file}: not a sequence file (expected .mha, .mhd or .nrrd)")]
    Kind { file: PathBuf },
}

/// Pixel type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Element {
    U8,
    U16,
}

impl Element {
    /// MetaIO's `ElementType`.
    pub fn metaio_name(self) -> &'static str {
        match self {
            Element::U8 => "MET_UCHAR",
            Element::U16 => "MET_USHORT",
        }
    }

    pub fn bytes(self) -> usize {
        match self {
            Element::U8 => 1,
            Element::U16 => 2,
        }
    }
}

/// Where image axes point (PLUS's `UltrasoundImageOrientation`): the first letter says whether
/// the first image axis (column index) increases towards the Marked or the Unmarked side of the
/// transducer, the second whether the second axis (row index) increases towards the Far end
/// (depth) or the Near one. A third letter (A/D, for volumes) is kept but does not matter for
/// 2-D frames. The B-scan layout is MF: vector index towards the marked side, sample index
/// with depth.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ImageOrientation {
    pub code: String,
    pub x_toward_marked: bool,
    pub y_toward_far: bool,
}

impl ImageOrientation {
    pub fn parse(code: &str) -> Option<ImageOrientation> {
        let c = code.trim().to_ascii_uppercase();
        let b = c.as_bytes();
        if !(2..=3).contains(&b.len()) || (b.len() == 3 && !matches!(b[2], b'A' | b'D')) {
            return None;
        }
        let x_toward_marked = match b[0] {
            b'M' => true,
            b'U' => false,
            _ => return None,
        };
        let y_toward_far = match b[1] {
            b'F' => true,
            b'N' => false,
            _ => return None,
        };
        Some(ImageOrientation {
            code: c,
            x_toward_marked,
            y_toward_far,
        })
    }
}

/// Image geometry of a sequence with pixels.
#[derive(Clone, Debug, PartialEq)]
pub struct ImageGeometry {
    /// Columns (x, fastest in the file) and rows.
    pub width: usize,
    pub height: usize,
    pub element: Element,
    pub spacing: [f64; 3],
    pub orientation: ImageOrientation,
}

impl ImageGeometry {
    /// The image column and row of B-scan vector `v`, sample `s` (the file's orientation).
    fn pixel_of(&self, v: usize, s: usize) -> (usize, usize) {
        let x = if self.orientation.x_toward_marked {
            v
        } else {
            self.width - 1 - v
        };
        let y = if self.orientation.y_toward_far {
            s
        } else {
            self.height - 1 - s
        };
        (x, y)
    }
}

/// One frame's fields, without the `Seq_FrameNNNN_` prefix.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SequenceFrame {
    pub fields: BTreeMap<String, String>,
}

impl SequenceFrame {
    pub fn get(&self, name: &str) -> Option<&str> {
        self.fields.get(name).map(String::as_str)
    }

    pub fn set(&mut self, name: &str, value: impl Into<String>) {
        self.fields.insert(name.into(), value.into());
    }

    /// `<name>Transform` and its status: the matrix and OK, or (`None`) the identity and INVALID
    /// — PLUS's way of saying a tool was not seen at this frame.
    pub fn set_transform(&mut self, name: &str, m: Option<&Matrix4<f64>>) {
        let (matrix, status) = match m {
            Some(m) => (transform_field(m), "OK"),
            None => (transform_field(&Matrix4::identity()), "INVALID"),
        };
        self.set(&format!("{name}Transform"), matrix);
        self.set(&format!("{name}TransformStatus"), status);
    }
}

/// What `freehand seq info` says of a sequence file (docs/sequence-files.md).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SequenceInfo {
    pub file: PathBuf,
    pub frames: usize,
    /// Columns, rows, frames (0 0 N: tracker only).
    pub dim_size: [usize; 3],
    /// MetaIO's name: `MET_UCHAR` or `MET_USHORT`; `None` without pixels.
    pub element_type: Option<&'static str>,
    pub channels: usize,
    /// `UltrasoundImageOrientation` (e.g. `MF`).
    pub orientation: Option<String>,
    pub spacing: Option<[f64; 3]>,
    /// Newest minus oldest filtered timestamp, and the frames per second over it.
    pub time_span_s: Option<f64>,
    pub mean_rate_hz: Option<f64>,
    /// Each transform the file holds, with the frames whose status is OK and those where it is
    /// not (a matrix with no status counts as OK).
    pub transforms: BTreeMap<String, TransformStatusCount>,
    /// The per-frame fields other than transforms and their statuses.
    pub fields: Vec<String>,
}

/// Frames of a transform by status.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct TransformStatusCount {
    pub ok: usize,
    pub invalid: usize,
}

/// A whole sequence file in memory.
#[derive(Clone, Debug, PartialEq)]
pub struct Sequence {
    /// Where it was read from (for messages).
    pub file: PathBuf,
    pub image: Option<ImageGeometry>,
    /// W · H · N pixels, little-endian.
    pub pixels: Vec<u8>,
    pub frames: Vec<SequenceFrame>,
    /// Other header fields, in file order (kept when writing back).
    pub extra: Vec<(String, String)>,
    /// Channels per pixel in the file read (3 or 4: RGB(A) video, held here as its luma, one
    /// channel, and written back so); 1 otherwise.
    pub channels: usize,
}

/// The header fields this module writes itself (others are carried in `extra`).
const OWN_FIELDS: &[&str] = &[
    "ObjectType",
    "NDims",
    "BinaryData",
    "BinaryDataByteOrderMSB",
    "CompressedData",
    "CompressedDataSize",
    "DimSize",
    "ElementNumberOfChannels",
    "ElementSpacing",
    "ElementType",
    "ElementDataFile",
    "UltrasoundImageOrientation",
    "ultrasound image orientation",
];

/// Bytes of `sizes` pixels of `channels` × `element`, or an error naming `field` when the
/// sizes overflow.
fn pixel_bytes(
    file: &Path,
    field: &str,
    sizes: [usize; 3],
    element: Element,
    channels: usize,
) -> Result<usize, SequenceError> {
    sizes
        .iter()
        .try_fold(element.bytes() * channels, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| SequenceError::Field {
            file: file.into(),
            field: field.into(),
            reason: format!("sizes {sizes:?} are more pixels than any file holds"),
        })
}

fn io(file: &Path) -> impl Fn(std::io::Error) -> SequenceError + '_ {
    move |source| SequenceError::Io {
        file: file.into(),
        source,
    }
}

/// Splits `Seq_Frame0012_Timestamp` into (12, "Timestamp").
fn frame_field(key: &str) -> Option<(usize, &str)> {
    let rest = key.strip_prefix("Seq_Frame")?;
    let underscore = rest.find('_')?;
    let index = rest[..underscore].parse().ok()?;
    Some((index, &rest[underscore + 1..]))
}

/// Splits a transform name `ProbeToReference` into ("Probe", "Reference"): at the first "To"
/// after the start that is followed by a capital letter (so `ToolToTracker` is Tool → Tracker).
pub fn split_transform_name(name: &str) -> Option<(&str, &str)> {
    let b = name.as_bytes();
    (1..b.len().saturating_sub(2))
        .find(|&i| &b[i..i + 2] == b"To" && b[i + 2].is_ascii_uppercase())
        .map(|i| (&name[..i], &name[i + 2..]))
}

impl Sequence {
    /// An empty sequence of `image` frames (or tracker-only with `None`).
    pub fn new(file: &Path, image: Option<ImageGeometry>) -> Sequence {
        Sequence {
            file: file.into(),
            image,
            pixels: Vec::new(),
            frames: Vec::new(),
            extra: Vec::new(),
            channels: 1,
        }
    }

    /// Reads a `.mha`, `.mhd` or `.nrrd` file.
    pub fn read(file: &Path) -> Result<Sequence, SequenceError> {
        let name = file.to_string_lossy().to_ascii_lowercase();
        let bytes = std::fs::read(file).map_err(io(file))?;
        if name.ends_with(".mha") || name.ends_with(".mhd") {
            read_metaio(file, &bytes)
        } else if name.ends_with(".nrrd") {
            read_nrrd(file, &bytes)
        } else {
            Err(SequenceError::Kind { file: file.into() })
        }
    }

    /// Writes the sequence as `.mha` / `.mhd` (+ `.raw` or `.zraw`) / `.nrrd` by the name's
    /// extension, zlib- (NRRD: gzip-) compressed or not.
    pub fn write(&self, file: &Path, compress: bool) -> Result<(), SequenceError> {
        let name = file.to_string_lossy().to_ascii_lowercase();
        if name.ends_with(".mha") || name.ends_with(".mhd") {
            write_metaio(self, file, compress, name.ends_with(".mhd"))
        } else if name.ends_with(".nrrd") {
            write_nrrd(self, file, compress)
        } else {
            Err(SequenceError::Kind { file: file.into() })
        }
    }

    fn field_error(&self, field: &str, reason: String) -> SequenceError {
        SequenceError::Field {
            file: self.file.clone(),
            field: field.into(),
            reason,
        }
    }

    /// The frame's filtered timestamp (seconds).
    pub fn timestamp(&self, k: usize) -> Result<f64, SequenceError> {
        let f = format!("Seq_Frame{k:04}_Timestamp");
        let v = self.frames[k]
            .get("Timestamp")
            .ok_or_else(|| self.field_error(&f, "missing".into()))?;
        v.trim()
            .parse()
            .map_err(|_| self.field_error(&f, format!("expected a number, found \"{v}\"")))
    }

    /// Every frame's time as PLUS defines it (seconds): the filtered `Timestamp` when every
    /// frame has one; otherwise `UnfilteredTimestamp` filtered here as PLUS filters it
    /// ([`plus_filtered_timestamps`], over `FrameNumber` when every frame has one, else the
    /// frame's index). An error names the first frame that has neither.
    pub fn frame_times(&self) -> Result<(Vec<f64>, FrameTimeSource), SequenceError> {
        let number = |k: usize, name: &str| -> Result<Option<f64>, SequenceError> {
            let Some(v) = self.frames[k].get(name) else {
                return Ok(None);
            };
            let f = format!("Seq_Frame{k:04}_{name}");
            match v.trim().parse::<f64>() {
                Ok(x) if x.is_finite() => Ok(Some(x)),
                _ => Err(self.field_error(&f, format!("expected a number, found \"{v}\""))),
            }
        };
        let n = self.frames.len();
        let filtered: Vec<Option<f64>> = (0..n)
            .map(|k| number(k, "Timestamp"))
            .collect::<Result<_, _>>()?;
        if filtered.iter().all(Option::is_some) {
            return Ok((
                filtered.into_iter().flatten().collect(),
                FrameTimeSource::Timestamp,
            ));
        }
        let mut unfiltered = Vec::with_capacity(n);
        for k in 0..n {
            match number(k, "UnfilteredTimestamp")? {
                Some(t) => unfiltered.push(t),
                None => {
                    return Err(self.field_error(
                        &format!("Seq_Frame{k:04}_Timestamp"),
                        "missing, and no UnfilteredTimestamp to filter".into(),
                    ))
                }
            }
        }
        let numbers: Vec<Option<f64>> = (0..n)
            .map(|k| number(k, "FrameNumber"))
            .collect::<Result<_, _>>()?;
        let index: Vec<f64> = if numbers.iter().all(Option::is_some) {
            numbers.into_iter().flatten().collect()
        } else {
            (0..n).map(|k| k as f64).collect()
        };
        Ok((
            plus_filtered_timestamps(&index, &unfiltered),
            FrameTimeSource::FilteredHere,
        ))
    }

    /// Whether frame `k`'s image is valid (`ImageStatus` absent or OK).
    pub fn image_ok(&self, k: usize) -> bool {
        self.image.is_some()
            && self.frames[k]
                .get("ImageStatus")
                .is_none_or(|s| s.trim().eq_ignore_ascii_case("OK"))
    }

    /// A summary: sizes, pixel type, orientation, spacing, time span, transforms by status and
    /// the per-frame fields.
    pub fn info(&self) -> SequenceInfo {
        let mut transforms = BTreeMap::new();
        for name in self.transform_names() {
            let (matrix, status) = (format!("{name}Transform"), format!("{name}TransformStatus"));
            let mut count = TransformStatusCount::default();
            for f in &self.frames {
                match (f.get(&matrix), f.get(&status)) {
                    (_, Some(st)) if st.trim().eq_ignore_ascii_case("OK") => count.ok += 1,
                    (_, Some(_)) => count.invalid += 1,
                    (Some(_), None) => count.ok += 1,
                    (None, None) => {}
                }
            }
            transforms.insert(name, count);
        }
        let mut fields: Vec<String> = self
            .frames
            .iter()
            .flat_map(|f| f.fields.keys())
            .filter(|k| !k.ends_with("Transform") && !k.ends_with("TransformStatus"))
            .cloned()
            .collect();
        fields.sort();
        fields.dedup();
        let times: Vec<f64> = (0..self.frames.len())
            .filter_map(|k| self.timestamp(k).ok())
            .filter(|t| t.is_finite())
            .collect();
        let span = (times.len() >= 2).then(|| {
            let (lo, hi) = times
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &t| {
                    (lo.min(t), hi.max(t))
                });
            hi - lo
        });
        let g = self.image.as_ref();
        SequenceInfo {
            file: self.file.clone(),
            frames: self.frames.len(),
            dim_size: sizes_of(self),
            element_type: g.map(|g| g.element.metaio_name()),
            channels: self.channels,
            orientation: g.map(|g| g.orientation.code.clone()),
            spacing: g.map(|g| g.spacing),
            time_span_s: span,
            mean_rate_hz: span
                .filter(|&s| s > 0.0)
                .map(|s| (times.len() - 1) as f64 / s),
            transforms,
            fields,
        }
    }

    /// The transform names (without `Transform`) the file holds, e.g. `ProbeToTracker`.
    pub fn transform_names(&self) -> Vec<String> {
        let mut names: Vec<String> = self
            .frames
            .iter()
            .flat_map(|f| f.fields.keys())
            .filter_map(|k| k.strip_suffix("Transform"))
            .filter(|n| split_transform_name(n).is_some())
            .map(String::from)
            .collect();
        names.sort();
        names.dedup();
        names
    }

    /// Transform `name` (e.g. `ProbeToReference`, mapping Probe coordinates into Reference) at
    /// frame `k`, composed from the file's transforms when it does not hold it directly.
    /// `Ok(None)` when a transform on the way is not valid at that frame (its status is not OK);
    /// an error when the file cannot provide it at all, or a matrix is malformed.
    pub fn transform(&self, k: usize, name: &str) -> Result<Option<Matrix4<f64>>, SequenceError> {
        let path = self.transform_path(name)?;
        self.transform_along(k, &path)
    }

    /// The stored transforms that make `name`, in the order they apply (the first maps the
    /// `From` coordinates): the shortest path through the file's graph of coordinate frames,
    /// each stored transform an edge both ways.
    pub fn transform_path(&self, name: &str) -> Result<Vec<TransformStep>, SequenceError> {
        let names = self.transform_names();
        let unavailable = || SequenceError::TransformUnavailable {
            file: self.file.clone(),
            name: name.into(),
            available: if names.is_empty() {
                "no transforms".into()
            } else {
                names.join(", ")
            },
        };
        let (from, to) = split_transform_name(name).ok_or_else(unavailable)?;
        // Breadth-first over coordinate frames.
        let edges: Vec<(&str, &str, &str)> = names
            .iter()
            .filter_map(|n| split_transform_name(n).map(|(a, b)| (n.as_str(), a, b)))
            .collect();
        let mut previous: BTreeMap<&str, (&str, &str, bool)> = BTreeMap::new();
        let mut queue = VecDeque::from([from]);
        let mut seen = vec![from];
        while let Some(at) = queue.pop_front() {
            if at == to {
                break;
            }
            for &(n, a, b) in &edges {
                let (next, forward) = if a == at {
                    (b, true)
                } else if b == at {
                    (a, false)
                } else {
                    continue;
                };
                if !seen.contains(&next) {
                    seen.push(next);
                    previous.insert(next, (at, n, forward));
                    queue.push_back(next);
                }
            }
        }
        if from != to && !previous.contains_key(to) {
            return Err(unavailable());
        }
        let mut path = Vec::new();
        let mut at = to;
        while at != from {
            let (prev, n, forward) = previous[at];
            path.push(TransformStep {
                name: n.to_string(),
                inverse: !forward,
            });
            at = prev;
        }
        path.reverse();
        Ok(path)
    }

    /// The transform made by `path` at frame `k`; `Ok(None)` when a step is not valid there.
    pub fn transform_along(
        &self,
        k: usize,
        path: &[TransformStep],
    ) -> Result<Option<Matrix4<f64>>, SequenceError> {
        let mut m = Matrix4::identity();
        for step in path {
            let Some(t) = self.stored_transform(k, &step.name)? else {
                return Ok(None);
            };
            let t = if step.inverse {
                t.try_inverse().ok_or_else(|| {
                    self.field_error(
                        &format!("Seq_Frame{k:04}_{}Transform", step.name),
                        "singular".into(),
                    )
                })?
            } else {
                t
            };
            m = t * m;
        }
        Ok(Some(m))
    }

    fn stored_transform(
        &self,
        k: usize,
        name: &str,
    ) -> Result<Option<Matrix4<f64>>, SequenceError> {
        let f = &self.frames[k];
        let key = format!("{name}Transform");
        let status = f.get(&format!("{key}Status")).map(str::trim);
        if status.is_some_and(|s| !s.eq_ignore_ascii_case("OK")) {
            return Ok(None);
        }
        let Some(v) = f.get(&key) else {
            return Ok(None);
        };
        let field = format!("Seq_Frame{k:04}_{key}");
        let numbers: Vec<f64> = v
            .split_whitespace()
            .map(|x| x.parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|_| self.field_error(&field, format!("expected 16 numbers, found \"{v}\"")))?;
        if numbers.len() != 16 || numbers.iter().any(|x| !x.is_finite()) {
            return Err(self.field_error(
                &field,
                format!("expected 16 numbers, found {}", numbers.len()),
            ));
        }
        Ok(Some(Matrix4::from_row_slice(&numbers)))
    }

    /// Frame `k`'s pixel values as stored, row after row (x fastest), into `out`; false (and
    /// `out` empty) when the file holds no image `k`.
    pub fn frame_pixels(&self, k: usize, out: &mut Vec<f32>) -> bool {
        out.clear();
        let Some(g) = self.image.as_ref() else {
            return false;
        };
        let n = g.width * g.height * g.element.bytes();
        let Some(bytes) = self.pixels.get(k * n..(k + 1) * n) else {
            return false;
        };
        match g.element {
            Element::U8 => out.extend(bytes.iter().map(|&b| b as f32)),
            Element::U16 => out.extend(
                bytes
                    .chunks_exact(2)
                    .map(|b| u16::from_le_bytes([b[0], b[1]]) as f32),
            ),
        }
        true
    }

    /// Frame `k`'s image in the B-scan layout: `(values, vectors, samples)`, vector after
    /// vector (columns of the image in MF order).
    pub fn bscan(&self, k: usize) -> Option<(Vec<f32>, usize, usize)> {
        let (mut stored, mut out) = (Vec::new(), Vec::new());
        let (w, h) = self.bscan_into(k, &mut stored, &mut out)?;
        Some((out, w, h))
    }

    /// [`Sequence::bscan`] into buffers kept from frame to frame (`stored` holds the pixels as
    /// the file has them): `(vectors, samples)`.
    pub fn bscan_into(
        &self,
        k: usize,
        stored: &mut Vec<f32>,
        out: &mut Vec<f32>,
    ) -> Option<(usize, usize)> {
        let g = self.image.as_ref()?;
        let (w, h) = (g.width, g.height);
        if !self.frame_pixels(k, stored) {
            return None;
        }
        out.clear();
        out.reserve(w * h);
        for v in 0..w {
            for s in 0..h {
                let (x, y) = g.pixel_of(v, s);
                out.push(stored[y * w + x]);
            }
        }
        Some((w, h))
    }

    /// Appends a frame: its fields and, for image sequences, a B-scan (vector after vector,
    /// `vectors × samples` = width × height) written in the file's orientation.
    pub fn push_frame(&mut self, frame: SequenceFrame, bscan: Option<&[f32]>) {
        if let (Some(g), Some(b)) = (&self.image, bscan) {
            let (w, h) = (g.width, g.height);
            let start = self.pixels.len();
            self.pixels.resize(start + w * h * g.element.bytes(), 0);
            for v in 0..w {
                for s in 0..h {
                    let (x, y) = g.pixel_of(v, s);
                    let i = y * w + x;
                    let value = b[v * h + s];
                    match g.element {
                        Element::U8 => {
                            self.pixels[start + i] = value.round().clamp(0.0, 255.0) as u8
                        }
                        Element::U16 => {
                            let q = value.round().clamp(0.0, 65535.0) as u16;
                            self.pixels[start + 2 * i..start + 2 * i + 2]
                                .copy_from_slice(&q.to_le_bytes());
                        }
                    }
                }
            }
        }
        self.frames.push(frame);
    }
}

/// One stored transform on a composed transform's path, applied as stored or inverted.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct TransformStep {
    pub name: String,
    pub inverse: bool,
}

/// A path as a user reads it, last step leftmost (the matrix product):
/// `ReferenceToTracker⁻¹ · ProbeToTracker`.
pub fn describe_transform_path(path: &[TransformStep]) -> String {
    if path.is_empty() {
        return "identity".into();
    }
    path.iter()
        .rev()
        .map(|s| format!("{}{}", s.name, if s.inverse { "⁻¹" } else { "" }))
        .collect::<Vec<_>>()
        .join(" · ")
}

/// Where a sequence's frame times come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum FrameTimeSource {
    /// The file's `Timestamp` fields (PLUS's filtered times).
    Timestamp,
    /// The file's `UnfilteredTimestamp` fields, filtered here as PLUS does.
    FilteredHere,
}

/// Items PLUS fits its timestamp line to (`AveragedItemsForFiltering`, PLUS's default).
pub const PLUS_AVERAGED_ITEMS: usize = 20;
/// A filtered time further than this from the unfiltered one is not trusted (PLUS then drops the
/// item; here the unfiltered time is kept).
pub const PLUS_MAX_FILTERING_DIFFERENCE_S: f64 = 0.5;

/// PLUS's filtered timestamps: for each item, the least-squares line of the unfiltered
/// timestamps against the frame numbers of the last [`PLUS_AVERAGED_ITEMS`] items (itself
/// included), evaluated at its frame number. A device stamps frames when the host receives
/// them (transfer jitter); its frame counter is regular, so the line takes the jitter out.
/// Fewer than three items so far, or a fit too far from the item: its unfiltered time.
pub fn plus_filtered_timestamps(frame_numbers: &[f64], unfiltered: &[f64]) -> Vec<f64> {
    let n = frame_numbers.len().min(unfiltered.len());
    (0..n)
        .map(|i| {
            let lo = (i + 1).saturating_sub(PLUS_AVERAGED_ITEMS);
            let (x, y) = (&frame_numbers[lo..=i], &unfiltered[lo..=i]);
            if x.len() < 3 {
                return unfiltered[i];
            }
            let m = x.len() as f64;
            let (mx, my) = (x.iter().sum::<f64>() / m, y.iter().sum::<f64>() / m);
            let (mut sxy, mut sxx) = (0.0, 0.0);
            for (a, b) in x.iter().zip(y) {
                sxy += (a - mx) * (b - my);
                sxx += (a - mx) * (a - mx);
            }
            if sxx <= 0.0 {
                return unfiltered[i];
            }
            let t = my + sxy / sxx * (frame_numbers[i] - mx);
            if (t - unfiltered[i]).abs() > PLUS_MAX_FILTERING_DIFFERENCE_S {
                unfiltered[i]
            } else {
                t
            }
        })
        .collect()
}

/// A 4×4 matrix as the 16 row-major numbers of a transform field.
pub fn transform_field(m: &Matrix4<f64>) -> String {
    let mut s = String::new();
    for r in 0..4 {
        for c in 0..4 {
            if !s.is_empty() {
                s.push(' ');
            }
            s += &format!("{}", m[(r, c)]);
        }
    }
    s
}

/// The header's fields, shared by both formats once split into key/value pairs.
struct Header {
    file: PathBuf,
    global: Vec<(String, String)>,
    frames: BTreeMap<usize, SequenceFrame>,
}

impl Header {
    fn new(file: &Path) -> Header {
        Header {
            file: file.into(),
            global: Vec::new(),
            frames: BTreeMap::new(),
        }
    }

    fn add(&mut self, key: &str, value: &str) {
        let (key, value) = (key.trim(), value.trim());
        match frame_field(key) {
            Some((k, name)) => self.frames.entry(k).or_default().set(name, value),
            None => self.global.push((key.into(), value.into())),
        }
    }

    fn get(&self, key: &str) -> Option<&str> {
        self.global
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(key))
            .map(|(_, v)| v.as_str())
    }

    fn error(&self, field: &str, reason: impl Into<String>) -> SequenceError {
        SequenceError::Field {
            file: self.file.clone(),
            field: field.into(),
            reason: reason.into(),
        }
    }

    fn require(&self, key: &str) -> Result<&str, SequenceError> {
        self.get(key).ok_or_else(|| self.error(key, "missing"))
    }

    fn numbers<T: std::str::FromStr>(&self, key: &str, n: usize) -> Result<Vec<T>, SequenceError> {
        let v = self.require(key)?;
        let parsed: Option<Vec<T>> = v
            .split(|c: char| c.is_whitespace() || c == ',')
            .filter(|s| !s.is_empty())
            .map(|x| x.parse().ok())
            .collect();
        match parsed {
            Some(p) if p.len() == n => Ok(p),
            _ => Err(self.error(key, format!("expected {n} numbers, found \"{v}\""))),
        }
    }

    fn orientation(&self) -> Result<ImageOrientation, SequenceError> {
        let code = self
            .get("UltrasoundImageOrientation")
            .or(self.get("ultrasound image orientation"))
            .unwrap_or("MF");
        ImageOrientation::parse(code).ok_or_else(|| {
            self.error(
                "UltrasoundImageOrientation",
                format!("expected an orientation code such as MF, UN or MFA, found \"{code}\""),
            )
        })
    }

    /// The sequence from the header and the (decompressed) pixel bytes.
    fn into_sequence(
        self,
        sizes: [usize; 3],
        element: Element,
        spacing: [f64; 3],
        pixels: Vec<u8>,
    ) -> Result<Sequence, SequenceError> {
        let [w, h, n] = sizes;
        let expected = pixel_bytes(&self.file, "DimSize", sizes, element, 1)?;
        let image = if w > 0 && h > 0 {
            Some(ImageGeometry {
                width: w,
                height: h,
                element,
                spacing,
                orientation: self.orientation()?,
            })
        } else {
            None
        };
        if pixels.len() < expected {
            return Err(SequenceError::Truncated {
                file: self.file.clone(),
                expected,
                found: pixels.len(),
            });
        }
        let listed = self.frames.keys().next_back().map_or(0, |k| k + 1);
        if image.is_none() && n > listed {
            // Without pixels a frame is its fields: a size beyond them is no frame at all (and
            // would only allocate).
            return Err(self.error(
                "DimSize",
                format!("{n} frames without pixels, fields for {listed}"),
            ));
        }
        let count = n.max(listed);
        if let Some(&k) = self.frames.keys().find(|&&k| k >= n) {
            return Err(self.error(
                &format!("Seq_Frame{k:04}"),
                format!("frame {k} beyond the {n} frames of DimSize"),
            ));
        }
        let mut frames = vec![SequenceFrame::default(); count];
        for (k, f) in self.frames {
            frames[k] = f;
        }
        // Fields this module writes itself are left out, and so is Slicer's list-axis index
        // (`axis N index …`, made again from the timestamps).
        let extra = self
            .global
            .into_iter()
            .filter(|(k, _)| {
                !OWN_FIELDS.iter().any(|o| o.eq_ignore_ascii_case(k))
                    && !k.to_ascii_lowercase().starts_with("axis ")
            })
            .collect();
        let mut pixels = pixels;
        pixels.truncate(expected);
        Ok(Sequence {
            file: self.file,
            image,
            pixels,
            frames,
            extra,
            channels: 1,
        })
    }
}

fn inflate(
    file: &Path,
    data: &[u8],
    gzip: bool,
    expected: usize,
) -> Result<Vec<u8>, SequenceError> {
    // The header's size is only a claim: reserve at most what a stream of this length could
    // plausibly hold (deflate rarely exceeds 1:1000), the rest grows as it comes.
    let mut out = Vec::with_capacity(expected.min(data.len().saturating_mul(1024)));
    let r = if gzip {
        GzDecoder::new(data).read_to_end(&mut out)
    } else {
        ZlibDecoder::new(data).read_to_end(&mut out)
    };
    match r {
        Ok(_) => Ok(out),
        // A cut-short stream: report what was recovered as truncated.
        Err(_) if out.len() < expected => Err(SequenceError::Truncated {
            file: file.into(),
            expected,
            found: out.len(),
        }),
        Err(e) => Err(SequenceError::Io {
            file: file.into(),
            source: e,
        }),
    }
}

fn read_metaio(file: &Path, bytes: &[u8]) -> Result<Sequence, SequenceError> {
    let mut header = Header::new(file);
    let mut pos = 0;
    let mut data_file = None;
    while pos < bytes.len() {
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map_or(bytes.len(), |e| pos + e);
        let line = String::from_utf8_lossy(&bytes[pos..end]);
        let line = line.trim_end_matches('\r');
        pos = (end + 1).min(bytes.len());
        if line.trim().is_empty() {
            continue;
        }
        let Some((k, v)) = line.split_once('=') else {
            return Err(header.error(line.trim(), "expected `key = value`"));
        };
        header.add(k, v);
        if k.trim().eq_ignore_ascii_case("ElementDataFile") {
            data_file = Some(v.trim().to_string());
            break;
        }
    }
    let data_file = data_file.ok_or_else(|| header.error("ElementDataFile", "missing"))?;
    let sizes = header.numbers::<usize>("DimSize", 3)?;
    let ndims = header.numbers::<usize>("NDims", 1)?[0];
    if ndims != 3 {
        return Err(header.error("NDims", format!("expected 3, found {ndims}")));
    }
    let element = match header.require("ElementType")? {
        "MET_UCHAR" | "MET_CHAR" => Element::U8,
        "MET_USHORT" | "MET_SHORT" => Element::U16,
        other => {
            return Err(header.error(
                "ElementType",
                format!("expected MET_UCHAR or MET_USHORT, found {other}"),
            ))
        }
    };
    if header
        .get("BinaryDataByteOrderMSB")
        .is_some_and(|v| v.eq_ignore_ascii_case("true"))
        && element == Element::U16
    {
        return Err(header.error(
            "BinaryDataByteOrderMSB",
            "big-endian pixels are not supported",
        ));
    }
    let channels = header.get("ElementNumberOfChannels").map_or(Ok(1), |_| {
        header
            .numbers::<usize>("ElementNumberOfChannels", 1)
            .map(|v| v[0])
    })?;
    if !(channels == 1 || (element == Element::U8 && matches!(channels, 3 | 4))) {
        return Err(header.error(
            "ElementNumberOfChannels",
            format!("expected 1, or 3 or 4 (RGB, RGBA) for 8-bit pixels, found {channels}"),
        ));
    }
    let spacing = match header.get("ElementSpacing") {
        Some(_) => {
            let s = header.numbers::<f64>("ElementSpacing", 3)?;
            [s[0], s[1], s[2]]
        }
        None => [1.0; 3],
    };
    let compressed = header
        .get("CompressedData")
        .is_some_and(|v| v.eq_ignore_ascii_case("true"));
    let raw_owned;
    let raw: &[u8] = if data_file.eq_ignore_ascii_case("LOCAL") {
        &bytes[pos..]
    } else {
        let path = file.with_file_name(&data_file);
        raw_owned = std::fs::read(&path).map_err(io(&path))?;
        &raw_owned
    };
    let expected = pixel_bytes(
        file,
        "DimSize",
        [sizes[0], sizes[1], sizes[2]],
        element,
        channels,
    )?;
    let pixels = if compressed {
        let size = header
            .get("CompressedDataSize")
            .map(|_| {
                header
                    .numbers::<usize>("CompressedDataSize", 1)
                    .map(|v| v[0])
            })
            .transpose()?;
        let data = match size {
            Some(s) if s > raw.len() => {
                return Err(SequenceError::Truncated {
                    file: file.into(),
                    expected: s,
                    found: raw.len(),
                })
            }
            Some(s) => &raw[..s],
            None => raw,
        };
        inflate(file, data, false, expected)?
    } else {
        raw.to_vec()
    };
    let pixels = if channels > 1 {
        luma(&pixels, channels)
    } else {
        pixels
    };
    let mut seq = header.into_sequence([sizes[0], sizes[1], sizes[2]], element, spacing, pixels)?;
    seq.channels = channels;
    Ok(seq)
}

/// Colour pixels (`channels` bytes each, RGB first) as their luma (ITU-R BT.601), one byte each:
/// B-mode video recorded in colour is grey in its scan area, and overlays are not the image.
fn luma(pixels: &[u8], channels: usize) -> Vec<u8> {
    pixels
        .chunks_exact(channels)
        .map(|p| (0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64).round() as u8)
        .collect()
}

/// The key/value lines: extra header fields, the image orientation (under `orientation_key`)
/// and every frame's fields.
fn header_lines(seq: &Sequence, sep: &str, orientation_key: &str) -> String {
    let mut s = String::new();
    for (k, v) in &seq.extra {
        s += &format!("{k}{sep}{v}\n");
    }
    if let Some(g) = &seq.image {
        s += &format!("{orientation_key}{sep}{}\n", g.orientation.code);
    }
    for (k, f) in seq.frames.iter().enumerate() {
        for (name, v) in &f.fields {
            s += &format!("Seq_Frame{k:04}_{name}{sep}{v}\n");
        }
    }
    s
}

fn deflate(data: &[u8], gzip: bool) -> Vec<u8> {
    if gzip {
        let mut e = GzEncoder::new(Vec::new(), flate2::Compression::default());
        e.write_all(data).expect("in memory");
        e.finish().expect("in memory")
    } else {
        let mut e = ZlibEncoder::new(Vec::new(), flate2::Compression::default());
        e.write_all(data).expect("in memory");
        e.finish().expect("in memory")
    }
}

fn sizes_of(seq: &Sequence) -> [usize; 3] {
    let (w, h) = seq.image.as_ref().map_or((0, 0), |g| (g.width, g.height));
    [w, h, seq.frames.len()]
}

fn write_metaio(
    seq: &Sequence,
    file: &Path,
    compress: bool,
    detached: bool,
) -> Result<(), SequenceError> {
    let [w, h, n] = sizes_of(seq);
    let element = seq.image.as_ref().map_or(Element::U8, |g| g.element);
    let spacing = seq.image.as_ref().map_or([1.0; 3], |g| g.spacing);
    let data = if compress {
        deflate(&seq.pixels, false)
    } else {
        seq.pixels.clone()
    };
    let mut s = String::from(
        "ObjectType = Image\nNDims = 3\nBinaryData = True\nBinaryDataByteOrderMSB = False\n",
    );
    s += &format!(
        "CompressedData = {}\n",
        if compress { "True" } else { "False" }
    );
    if compress {
        s += &format!("CompressedDataSize = {}\n", data.len());
    }
    s += &format!("DimSize = {w} {h} {n}\nElementNumberOfChannels = 1\n");
    s += &format!(
        "ElementSpacing = {} {} {}\n",
        spacing[0], spacing[1], spacing[2]
    );
    s += &header_lines(seq, " = ", "UltrasoundImageOrientation");
    s += &format!("ElementType = {}\n", element.metaio_name());
    if detached {
        let raw = file.with_extension(if compress { "zraw" } else { "raw" });
        let name = raw
            .file_name()
            .expect("file name")
            .to_string_lossy()
            .into_owned();
        s += &format!("ElementDataFile = {name}\n");
        std::fs::write(&raw, &data).map_err(io(&raw))?;
        std::fs::write(file, s).map_err(io(file))
    } else {
        s += "ElementDataFile = LOCAL\n";
        let mut bytes = s.into_bytes();
        bytes.extend_from_slice(&data);
        std::fs::write(file, bytes).map_err(io(file))
    }
}

fn read_nrrd(file: &Path, bytes: &[u8]) -> Result<Sequence, SequenceError> {
    let mut header = Header::new(file);
    if !bytes.starts_with(b"NRRD000") {
        return Err(header.error("magic", "expected NRRD000x on the first line"));
    }
    let mut pos = bytes
        .iter()
        .position(|&b| b == b'\n')
        .map_or(bytes.len(), |e| e + 1);
    let mut fields: BTreeMap<String, String> = BTreeMap::new();
    let mut ended = false;
    while pos < bytes.len() {
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map_or(bytes.len(), |e| pos + e);
        let line = String::from_utf8_lossy(&bytes[pos..end])
            .trim_end_matches('\r')
            .to_string();
        pos = (end + 1).min(bytes.len());
        if line.is_empty() {
            ended = true;
            break;
        }
        if line.starts_with('#') {
            continue;
        }
        if let Some((k, v)) = line.split_once(":=") {
            header.add(k, v);
        } else if let Some((k, v)) = line.split_once(':') {
            fields.insert(k.trim().to_ascii_lowercase(), v.trim().to_string());
        } else {
            return Err(header.error(line.trim(), "expected `field: value` or `key:=value`"));
        }
    }
    let field = |k: &str| {
        fields
            .get(k)
            .map(String::as_str)
            .ok_or_else(|| header.error(k, "missing"))
    };
    let element = match field("type")? {
        "uchar" | "unsigned char" | "uint8" | "uint8_t" => Element::U8,
        "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => Element::U16,
        other => {
            return Err(header.error(
                "type",
                format!("expected unsigned char or unsigned short, found {other}"),
            ))
        }
    };
    let dimension: usize = field("dimension")?
        .parse()
        .map_err(|_| header.error("dimension", "expected a number"))?;
    if !(3..=4).contains(&dimension) {
        return Err(header.error("dimension", format!("expected 3 or 4, found {dimension}")));
    }
    let sizes: Vec<usize> = field("sizes")?
        .split_whitespace()
        .map(|x| x.parse())
        .collect::<Result<_, _>>()
        .map_err(|_| header.error("sizes", format!("expected {dimension} numbers")))?;
    if sizes.len() != dimension {
        return Err(header.error(
            "sizes",
            format!("expected {dimension} numbers, found {}", sizes.len()),
        ));
    }
    // Which axis is which: `kinds` (domain … list/time), else the last axis is the frames.
    let kinds: Vec<String> = match fields.get("kinds") {
        Some(k) => k
            .split_whitespace()
            .map(|x| x.to_ascii_lowercase())
            .collect(),
        None => (0..dimension)
            .map(|i| if i + 1 == dimension { "list" } else { "domain" }.into())
            .collect(),
    };
    if kinds.len() != dimension {
        return Err(header.error(
            "kinds",
            format!("expected {dimension} kinds, found {}", kinds.len()),
        ));
    }
    let (mut domain, mut frames, mut channels) = (Vec::new(), None, 1);
    for (axis, (k, &size)) in kinds.iter().zip(&sizes).enumerate() {
        match k.as_str() {
            "domain" | "space" => domain.push(size),
            "list" | "time" => frames = Some(size),
            _ if size == 1 => {}
            // Colour, as the fastest axis of 8-bit pixels (RGB(A) interleaved per pixel).
            "rgb-color" | "rgba-color" | "3-color" | "4-color" | "vector"
                if axis == 0 && matches!(size, 3 | 4) && element == Element::U8 =>
            {
                channels = size
            }
            other => {
                return Err(header.error(
                    "kinds",
                    format!("a `{other}` axis of {size} (one scalar per pixel, or 8-bit RGB/RGBA as the first axis, is supported)"),
                ))
            }
        }
    }
    let n = frames.ok_or_else(|| header.error("kinds", "no list or time axis"))?;
    let (w, h) = (
        domain.first().copied().unwrap_or(0),
        domain.get(1).copied().unwrap_or(0),
    );
    if domain.iter().skip(2).any(|&d| d > 1) {
        return Err(header.error("sizes", "a volume per frame (2-D frames are supported)"));
    }
    if element == Element::U16 && fields.get("endian").is_some_and(|e| e == "big") {
        return Err(header.error("endian", "big-endian pixels are not supported"));
    }
    // Spacing from `space directions` (the vectors' lengths) or `spacings`.
    let numbers = |s: &str| -> Vec<f64> {
        s.split(|c: char| c.is_whitespace() || c == ',' || c == '(' || c == ')')
            .filter_map(|x| x.parse().ok())
            .collect()
    };
    let spacing = if let Some(d) = fields.get("space directions") {
        let v = numbers(d);
        let len = |i: usize| {
            v.get(3 * i..3 * i + 3)
                .map(|c| (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt())
                .filter(|x| x.is_finite() && *x > 0.0)
                .unwrap_or(1.0)
        };
        [len(0), len(1), len(2)]
    } else if let Some(s) = fields.get("spacings") {
        let v = numbers(s);
        let at = |i: usize| v.get(i).copied().filter(|x| x.is_finite()).unwrap_or(1.0);
        [at(0), at(1), at(2)]
    } else {
        [1.0; 3]
    };
    let sizes = [w, h, n];
    let raw_owned;
    let raw: &[u8] = match fields.get("data file").or(fields.get("datafile")) {
        Some(name) => {
            let path = file.with_file_name(name);
            raw_owned = std::fs::read(&path).map_err(io(&path))?;
            &raw_owned
        }
        None if ended => &bytes[pos..],
        None => return Err(header.error("header", "no blank line before the data")),
    };
    let expected = pixel_bytes(file, "sizes", sizes, element, channels)?;
    let pixels = match field("encoding")? {
        "raw" => raw.to_vec(),
        "gzip" | "gz" => inflate(file, raw, true, expected)?,
        other => {
            return Err(header.error("encoding", format!("expected raw or gzip, found {other}")))
        }
    };
    let pixels = if channels > 1 {
        luma(&pixels, channels)
    } else {
        pixels
    };
    let mut seq = header.into_sequence(sizes, element, spacing, pixels)?;
    seq.channels = channels;
    Ok(seq)
}

fn write_nrrd(seq: &Sequence, file: &Path, compress: bool) -> Result<(), SequenceError> {
    let [w, h, n] = sizes_of(seq);
    let element = seq.image.as_ref().map_or(Element::U8, |g| g.element);
    let spacing = seq.image.as_ref().map_or([1.0; 3], |g| g.spacing);
    let mut s = String::from(
        "NRRD0004\n# Complete NRRD file format specification at:\n# http://teem.sourceforge.net/nrrd/format.html\n",
    );
    // As Slicer writes volume sequences: three spatial axes (one slice) and a list axis indexed
    // by time; PLUS reads the same layout.
    s += &format!(
        "type: {}\ndimension: 4\nspace: left-posterior-superior\nsizes: {w} {h} 1 {n}\n",
        match element {
            Element::U8 => "unsigned char",
            Element::U16 => "unsigned short",
        }
    );
    s += &format!(
        "space directions: ({},0,0) (0,{},0) (0,0,{}) none\n",
        spacing[0], spacing[1], spacing[2]
    );
    s += "kinds: domain domain domain list\nlabels: \"\" \"\" \"\" \"time\"\nendian: little\n";
    s += &format!("encoding: {}\n", if compress { "gzip" } else { "raw" });
    s += "space origin: (0,0,0)\n";
    let index: Vec<String> = (0..n)
        .map(|k| {
            seq.frames[k]
                .get("Timestamp")
                .map_or_else(|| k.to_string(), |t| t.trim().to_string())
        })
        .collect();
    s += &format!(
        "axis 3 index type:=numeric\naxis 3 index values:={}\n",
        index.join(" ")
    );
    s += &header_lines(seq, ":=", "ultrasound image orientation");
    s += "\n";
    let mut bytes = s.into_bytes();
    if compress {
        bytes.extend_from_slice(&deflate(&seq.pixels, true));
    } else {
        bytes.extend_from_slice(&seq.pixels);
    }
    std::fs::write(file, bytes).map_err(io(file))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(element: Element, code: &str) -> Sequence {
        let image = ImageGeometry {
            width: 5,
            height: 7,
            element,
            spacing: [0.3, 0.0924, 1.0],
            orientation: ImageOrientation::parse(code).unwrap(),
        };
        let mut s = Sequence::new(Path::new("x.mha"), Some(image));
        for k in 0..3 {
            let mut f = SequenceFrame::default();
            f.set("FrameNumber", k.to_string());
            f.set("Timestamp", format!("{}", 10.0 + k as f64 / 30.0));
            f.set(
                "UnfilteredTimestamp",
                format!("{}", 10.001 + k as f64 / 30.0),
            );
            f.set("ImageStatus", "OK");
            let mut probe = Matrix4::identity();
            probe[(0, 3)] = k as f64;
            f.set("ProbeToTrackerTransform", transform_field(&probe));
            f.set(
                "ProbeToTrackerTransformStatus",
                if k == 2 { "INVALID" } else { "OK" },
            );
            let mut reference = Matrix4::identity();
            reference[(1, 3)] = 5.0;
            f.set("ReferenceToTrackerTransform", transform_field(&reference));
            f.set("ReferenceToTrackerTransformStatus", "OK");
            let b: Vec<f32> = (0..35).map(|i| (i * 7 + k * 50) as f32).collect();
            s.push_frame(f, Some(&b));
        }
        s
    }

    #[test]
    fn round_trips_every_container_compressed_or_not() {
        let dir = tempfile::tempdir().unwrap();
        for element in [Element::U8, Element::U16] {
            for code in ["MF", "UN", "MFA"] {
                let s = sample(element, code);
                for name in ["a.igs.mha", "b.mhd", "c.seq.nrrd", "d.igs.nrrd"] {
                    for compress in [false, true] {
                        let path = dir.path().join(name);
                        s.write(&path, compress).unwrap();
                        let back = Sequence::read(&path).unwrap();
                        assert_eq!(back.frames, s.frames, "{name}");
                        assert_eq!(back.image, s.image, "{name}");
                        for k in 0..3 {
                            assert_eq!(back.bscan(k), s.bscan(k), "{name} {code}");
                        }
                        let (b, v, n) = back.bscan(1).unwrap();
                        assert_eq!((v, n), (5, 7));
                        assert_eq!(b[3 * 7 + 2], (23 * 7 + 50) as f32, "{name} {code}");
                    }
                }
            }
        }
    }

    #[test]
    fn transforms_are_composed_and_refused_by_name() {
        let s = sample(Element::U8, "MF");
        let m = s.transform(1, "ProbeToReference").unwrap().unwrap();
        // Probe at x = 1 in the tracker, the reference at y = 5: the probe is at (1, −5) in it.
        assert_eq!((m[(0, 3)], m[(1, 3)]), (1.0, -5.0));
        let direct = s.transform(0, "ProbeToTracker").unwrap().unwrap();
        assert_eq!(direct, Matrix4::identity());
        let inverse = s.transform(1, "TrackerToProbe").unwrap().unwrap();
        assert_eq!(inverse[(0, 3)], -1.0);
        assert_eq!(
            s.transform(2, "ProbeToReference").unwrap(),
            None,
            "INVALID status"
        );
        let e = s.transform(0, "StylusToReference").unwrap_err().to_string();
        assert!(
            e.contains("StylusToReference") && e.contains("ProbeToTracker, ReferenceToTracker"),
            "{e}"
        );
        assert_eq!(
            split_transform_name("ToolToTracker"),
            Some(("Tool", "Tracker"))
        );
        // The path composed, as the user is told it.
        let path = s.transform_path("ProbeToReference").unwrap();
        assert_eq!(
            describe_transform_path(&path),
            "ReferenceToTracker⁻¹ · ProbeToTracker"
        );
        assert_eq!(
            describe_transform_path(&s.transform_path("ProbeToProbe").unwrap()),
            "identity"
        );
    }

    #[test]
    fn timestamps_are_filtered_as_plus_filters_them() {
        // A 10 frames/s device stamped with ±5 ms of transfer jitter, two frames lost
        // (the frame counter jumps).
        let numbers: Vec<f64> = (0..60)
            .filter(|k| *k != 17 && *k != 40)
            .map(f64::from)
            .collect();
        let truth: Vec<f64> = numbers.iter().map(|k| 3.0 + k * 0.1).collect();
        let jitter = |i: usize| 0.005 * ((i * 7919 % 13) as f64 / 6.0 - 1.0);
        let stamped: Vec<f64> = truth
            .iter()
            .enumerate()
            .map(|(i, t)| t + jitter(i))
            .collect();
        let filtered = plus_filtered_timestamps(&numbers, &stamped);
        // The first two: the stamps themselves; later ones within a fraction of the jitter.
        assert_eq!(filtered[..2], stamped[..2]);
        let worst = |a: &[f64]| {
            a.iter()
                .zip(&truth)
                .skip(20)
                .map(|(x, t)| (x - t).abs())
                .fold(0.0, f64::max)
        };
        assert!(
            worst(&filtered) < 0.4 * worst(&stamped),
            "{} {}",
            worst(&filtered),
            worst(&stamped)
        );
        // A regular clock is left as it is; a stamp half a second off is kept, not filtered.
        let exact = plus_filtered_timestamps(&numbers, &truth);
        assert!(exact.iter().zip(&truth).all(|(a, b)| (a - b).abs() < 1e-9));
        let mut jumped = truth.clone();
        jumped[30] += 0.8;
        assert_eq!(plus_filtered_timestamps(&numbers, &jumped)[30], jumped[30]);

        // A file with only unfiltered stamps is filtered here; one with neither is refused by
        // frame and field.
        let mut s = sample(Element::U8, "MF");
        let (t, source) = s.frame_times().unwrap();
        assert_eq!(
            (t[1], source),
            (10.0 + 1.0 / 30.0, FrameTimeSource::Timestamp)
        );
        for f in &mut s.frames {
            f.fields.remove("Timestamp");
        }
        let (t, source) = s.frame_times().unwrap();
        assert_eq!(source, FrameTimeSource::FilteredHere);
        assert!((t[2] - (10.001 + 2.0 / 30.0)).abs() < 1e-9, "{t:?}");
        s.frames[1].fields.remove("UnfilteredTimestamp");
        let e = s.frame_times().unwrap_err().to_string();
        assert!(
            e.contains("Seq_Frame0001_Timestamp") && e.contains("missing"),
            "{e}"
        );
    }

    #[test]
    fn reads_plus_style_headers_and_tracker_only_files() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tracker.igs.mha");
        let text =
            "ObjectType = Image\nNDims = 3\nAnatomicalOrientation = RAI\nBinaryData = True\n\
            CompressedData = False\nDimSize = 0 0 2\nElementSpacing = 1 1 1\nOffset = 0 0 0\n\
            TransformMatrix = 1 0 0 0 1 0 0 0 1\nElementType = MET_UCHAR\n\
            Seq_Frame0000_FrameNumber = 0\nSeq_Frame0000_Timestamp    =   1.25\n\
            Seq_Frame0000_ImageStatus = INVALID\n\
            Seq_Frame0000_ProbeToTrackerTransform = 1 0 0 3 0 1 0 0 0 0 1 0 0 0 0 1\n\
            Seq_Frame0001_Timestamp = 1.30\nSeq_Frame0001_ImageStatus = INVALID\n\
            Seq_Frame0001_ProbeToTrackerTransform = 1 0 0 4 0 1 0 0 0 0 1 0 0 0 0 1\n\
            ElementDataFile = LOCAL\n";
        std::fs::write(&path, text).unwrap();
        let s = Sequence::read(&path).unwrap();
        assert!(s.image.is_none() && s.frames.len() == 2 && !s.image_ok(0));
        assert_eq!(s.timestamp(0).unwrap(), 1.25);
        assert_eq!(
            s.transform(1, "ProbeToTracker").unwrap().unwrap()[(0, 3)],
            4.0
        );
        assert!(s.extra.iter().any(|(k, _)| k == "AnatomicalOrientation"));

        // NRRD as PLUS writes it: four axes, padded keys, the orientation under its NRRD name.
        let path = dir.path().join("video.seq.nrrd");
        let mut bytes = b"NRRD0005\n# comment\ntype: uint8\ndimension: 4\nsizes: 3 2 1 2\n\
            kinds: domain domain domain list\nspace directions: (0.5,0,0) (0,0.1,0) (0,0,1) none\n\
            endian: little\nencoding: raw\nultrasound image orientation:=UF\n\
            Seq_Frame0000_Timestamp      :=0.5\nSeq_Frame0001_Timestamp:=0.6\n\n"
            .to_vec();
        bytes.extend(0u8..12);
        std::fs::write(&path, bytes).unwrap();
        let s = Sequence::read(&path).unwrap();
        let g = s.image.as_ref().unwrap();
        assert_eq!(
            (g.width, g.height, g.spacing[0], g.spacing[1]),
            (3, 2, 0.5, 0.1)
        );
        assert_eq!(g.orientation.code, "UF");
        assert_eq!(s.timestamp(1).unwrap(), 0.6);
        // UF: the first column is on the unmarked side, so vector 0 is the last column.
        let (b, vectors, samples) = s.bscan(1).unwrap();
        assert_eq!((vectors, samples), (3, 2));
        assert_eq!(&b[..2], &[8.0, 11.0]);
    }

    #[test]
    fn truncated_and_malformed_files_name_the_file_and_field() {
        let dir = tempfile::tempdir().unwrap();
        let s = sample(Element::U16, "MF");
        for (name, compress) in [
            ("t.mha", false),
            ("z.mha", true),
            ("g.nrrd", true),
            ("r.nrrd", false),
        ] {
            let path = dir.path().join(name);
            s.write(&path, compress).unwrap();
            let bytes = std::fs::read(&path).unwrap();
            std::fs::write(&path, &bytes[..bytes.len() - 40]).unwrap();
            let e = Sequence::read(&path).unwrap_err().to_string();
            assert!(e.contains(name) && e.contains("truncated"), "{name}: {e}");
        }
        let path = dir.path().join("bad.mha");
        s.write(&path, false).unwrap();
        let text = String::from_utf8_lossy(&std::fs::read(&path).unwrap()).into_owned();
        for (from, to, field) in [
            ("DimSize = 5 7 3", "DimSize = 5 7", "DimSize"),
            (
                "ElementType = MET_USHORT",
                "ElementType = MET_FLOAT",
                "ElementType",
            ),
            (
                "UltrasoundImageOrientation = MF",
                "UltrasoundImageOrientation = XY",
                "UltrasoundImageOrientation",
            ),
        ] {
            std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
            let e = Sequence::read(&path).unwrap_err().to_string();
            assert!(e.contains("bad.mha") && e.contains(field), "{e}");
        }
        let broken = text.replacen(
            "Seq_Frame0001_ProbeToTrackerTransform = 1 0 0 1",
            "Seq_Frame0001_ProbeToTrackerTransform = 1 0 x 1",
            1,
        );
        std::fs::write(&path, broken).unwrap();
        let s = Sequence::read(&path).unwrap();
        let e = s.transform(1, "ProbeToReference").unwrap_err().to_string();
        assert!(e.contains("Seq_Frame0001_ProbeToTrackerTransform"), "{e}");
        assert!(Sequence::read(&dir.path().join("x.png")).is_err());
    }
}

#[cfg(test)]
mod header_mutations {
    //! The reader never panics, whatever a header says (sizes that overflow, counts of frames
    //! no file holds, broken numbers): it reads the file or names the field.
    use super::*;
    use proptest::prelude::*;

    /// A small valid sequence written as `name`, its bytes.
    fn valid(dir: &Path, name: &str, compress: bool) -> Vec<u8> {
        let g = ImageGeometry {
            width: 3,
            height: 2,
            element: Element::U8,
            spacing: [0.3, 0.1, 1.0],
            orientation: ImageOrientation::parse("MF").unwrap(),
        };
        let file = dir.join(name);
        let mut s = Sequence::new(&file, Some(g));
        for k in 0..4 {
            let mut f = SequenceFrame::default();
            f.set("Timestamp", format!("{}", k as f64 * 0.1));
            f.set(
                "ProbeToReferenceTransform",
                "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1",
            );
            f.set("ProbeToReferenceTransformStatus", "OK");
            s.push_frame(f, Some(&[0.5; 6]));
        }
        s.write(&file, compress).unwrap();
        std::fs::read(&file).unwrap()
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(300))]

        #[test]
        fn mutated_headers_never_panic_the_reader(
            kind in 0usize..4,
            edits in proptest::collection::vec((any::<usize>(), prop_oneof![
                Just("99999999999999999999".to_string()),
                Just("4294967296 4294967296 4294967296".to_string()),
                Just("0 0 1000000000000".to_string()),
                Just("-1".to_string()),
                Just("nan".to_string()),
                Just("".to_string()),
                Just("Seq_Frame99999999_Timestamp = 1".to_string()),
                "[ -~]{0,12}".prop_map(|s| s),
            ]), 1..4),
        ) {
            let dir = tempfile::tempdir().unwrap();
            let (name, compress) = [("a.mha", false), ("b.mha", true), ("c.nrrd", false), ("d.nrrd", true)][kind];
            let bytes = valid(dir.path(), name, compress);
            // The header is the text before the pixels: replace what follows a separator on
            // some of its lines.
            let header_end = bytes.windows(2).position(|w| w == b"\n\n").unwrap_or(bytes.len()).min(
                bytes.windows(15).position(|w| w == b"ElementDataFile").unwrap_or(bytes.len()));
            let text = String::from_utf8_lossy(&bytes[..header_end]).into_owned();
            let mut lines: Vec<String> = text.lines().map(String::from).collect();
            for (at, value) in &edits {
                let i = at % lines.len();
                let line = &lines[i];
                let cut = line.find(['=', ':']).map_or(0, |c| c + 1);
                lines[i] = format!("{} {value}", &line[..cut]);
            }
            let mut mutated = lines.join("\n").into_bytes();
            mutated.extend_from_slice(&bytes[header_end..]);
            let file = dir.path().join(name);
            std::fs::write(&file, &mutated).unwrap();
            if let Ok(s) = Sequence::read(&file) {
                let _ = s.info();
                for k in 0..s.frames.len() {
                    let _ = s.timestamp(k);
                    let _ = s.bscan(k);
                }
            }
        }
    }
}
