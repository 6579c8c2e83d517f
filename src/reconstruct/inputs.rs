//! The frames a reconstruction pastes, from the files users have: a session directory (its RF
//! frames as 8-bit B-mode, placed by poses the caller chooses) or a sequence file (its pixels,
//! placed by a transform composed over the file's graph, as the calibration commands do).

use super::{ClipRect, Grid, Image, ReconstructError, ReconstructOptions, ReconstructSummary};
use super::{Reconstructor, Volume};
use crate::capture::sequence::{Element, Sequence, SequenceError};
use crate::session_dir::bmode::BModeFrames;
use crate::session_dir::export::ExportError;
use crate::session_dir::SessionDir;
use nalgebra::{Isometry3, Matrix4};
use std::path::PathBuf;

/// Why the frames could not be reconstructed; every error names the file.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    #[error(transparent)]
    Session(#[from] ExportError),
    #[error(transparent)]
    Sequence(#[from] SequenceError),
    #[error("{file}: {source}")]
    Reconstruct {
        file: PathBuf,
        source: ReconstructError,
    },
    #[error("{file}: {frames} frames or more, but poses for {poses}")]
    Poses {
        file: PathBuf,
        frames: usize,
        poses: usize,
    },
    #[error("{file}: a tracker-only sequence: no images to reconstruct")]
    NoImages { file: PathBuf },
}

/// A reconstructed volume, what reached it, and the frames left out (a sequence's frames whose
/// image or transform is not valid).
#[derive(Clone, Debug)]
pub struct Reconstruction {
    pub volume: Volume,
    pub summary: ReconstructSummary,
    pub element: Element,
    pub frames_left_out: usize,
}

/// Reconstructs a session's frames placed by `poses` (one per frame: the B-scan's pose in the
/// reference frame, e.g. `phantom_from_bscan` or a method's `recon_from_bscan`), on `grid` or,
/// without one, on the frames' own box. Two passes: the box from the poses, then the frames
/// streamed from the RF capture one at a time.
pub fn reconstruct_session(
    dir: &SessionDir,
    poses: &[Isometry3<f64>],
    options: &ReconstructOptions,
    clip: Option<ClipRect>,
    grid: Option<Grid>,
) -> Result<Reconstruction, InputError> {
    let file = dir.rf_capture();
    let failed = |source| InputError::Reconstruct {
        file: file.clone(),
        source,
    };
    let mut frames = BModeFrames::open(dir)?;
    let image = frames.image().clone();
    let image_to_probe = frames.image_to_probe();
    let region = ClipRect::of_image(clip, image.width, image.height).map_err(failed)?;
    let place = |p: &Isometry3<f64>| p.to_homogeneous() * image_to_probe;
    let grid = match grid {
        Some(g) => g,
        None => {
            Grid::bounding(poses.iter().map(place), region, options.spacing_mm).map_err(failed)?
        }
    };
    let mut r = Reconstructor::new(grid, *options, Some(region));
    let mut k = 0;
    while let Some(frame) = frames.next() {
        let (_, pixels) = frame?;
        let pose = poses.get(k).ok_or(InputError::Poses {
            file: file.clone(),
            frames: k + 1,
            poses: poses.len(),
        })?;
        let bscan = Image::columns(pixels, image.width, image.height);
        r.insert(&place(pose), &bscan).map_err(failed)?;
        k += 1;
    }
    let (volume, summary) = r.finish();
    Ok(Reconstruction {
        volume,
        summary,
        element: Element::U8,
        frames_left_out: 0,
    })
}

/// Reconstructs a sequence's images placed by `transform` (e.g. `ImageToReference`: pixel
/// column and row to reference millimetres, composed over the file's transforms), on the
/// frames' own box. Frames whose image status or transform is not OK are left out and counted.
pub fn reconstruct_sequence(
    seq: &Sequence,
    transform: &str,
    options: &ReconstructOptions,
    clip: Option<ClipRect>,
) -> Result<Reconstruction, InputError> {
    let failed = |source| InputError::Reconstruct {
        file: seq.file.clone(),
        source,
    };
    let g = seq.image.as_ref().ok_or_else(|| InputError::NoImages {
        file: seq.file.clone(),
    })?;
    let region = ClipRect::of_image(clip, g.width, g.height).map_err(failed)?;
    let mut placed: Vec<(usize, Matrix4<f64>)> = Vec::new();
    for k in 0..seq.frames.len() {
        if !seq.image_ok(k) {
            continue;
        }
        if let Some(m) = seq.transform(k, transform)? {
            placed.push((k, m));
        }
    }
    let grid = Grid::bounding(placed.iter().map(|(_, m)| *m), region, options.spacing_mm)
        .map_err(failed)?;
    let mut r = Reconstructor::new(grid, *options, Some(region));
    let mut pixels = Vec::with_capacity(g.width * g.height);
    for &(k, m) in &placed {
        seq.frame_pixels(k, &mut pixels);
        r.insert(&m, &Image::rows(&pixels, g.width, g.height))
            .map_err(failed)?;
    }
    let (volume, summary) = r.finish();
    Ok(Reconstruction {
        volume,
        summary,
        element: g.element,
        frames_left_out: seq.frames.len() - placed.len(),
    })
}
