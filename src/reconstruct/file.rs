//! Volumes as files 3D Slicer, ITK and PLUS open (docs/reconstruction.md): MetaImage (`.mha`,
//! header and voxels in one file) and NRRD (`.nrrd`, raw encoding), 8- or 16-bit, x fastest;
//! the origin is voxel (0, 0, 0)'s centre, the direction the identity, in the reference
//! frame's millimetres — as ITK reads both (NRRD's `space` is left-posterior-superior, ITK's
//! physical space, so the two files place the volume alike). Slices and figures as 8-bit PNG
//! (grey reslices, RGB plots).

use super::Volume;
use crate::capture::sequence::Element;
use std::path::{Path, PathBuf};

/// Why a volume could not be written; every error names the file.
#[derive(Debug, thiserror::Error)]
pub enum VolumeFileError {
    #[error("{file}: expected a .mha or .nrrd file name")]
    Kind { file: PathBuf },
    #[error("{file}: {source}")]
    Io {
        file: PathBuf,
        source: std::io::Error,
    },
    #[error("{file}: {source}")]
    Png {
        file: PathBuf,
        source: png::EncodingError,
    },
}

/// Writes a `width` × `height` slice (row after row, 0–255) as an 8-bit grey PNG.
pub fn write_png(
    file: &Path,
    width: usize,
    height: usize,
    values: &[f32],
) -> Result<(), VolumeFileError> {
    let bytes: Vec<u8> = values
        .iter()
        .map(|v| v.round().clamp(0.0, 255.0) as u8)
        .collect();
    encode_png(file, width, height, png::ColorType::Grayscale, &bytes)
}

/// Writes a `width` × `height` RGB image (row after row, 3 bytes a pixel) as a PNG.
pub fn write_rgb_png(
    file: &Path,
    width: usize,
    height: usize,
    rgb: &[u8],
) -> Result<(), VolumeFileError> {
    encode_png(file, width, height, png::ColorType::Rgb, rgb)
}

fn encode_png(
    file: &Path,
    width: usize,
    height: usize,
    colour: png::ColorType,
    bytes: &[u8],
) -> Result<(), VolumeFileError> {
    let failed = |source| VolumeFileError::Png {
        file: file.into(),
        source,
    };
    let out = std::fs::File::create(file).map_err(|source| VolumeFileError::Io {
        file: file.into(),
        source,
    })?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(out), width as u32, height as u32);
    encoder.set_color(colour);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(failed)?;
    writer.write_image_data(bytes).map_err(failed)?;
    writer.finish().map_err(failed)
}

/// Images side by side, left to right, top-aligned, `gap` white columns between them (a
/// composed figure): its width, height and values.
pub fn side_by_side(panels: &[(usize, usize, &[f32])], gap: usize) -> (usize, usize, Vec<f32>) {
    let height = panels.iter().map(|p| p.1).max().unwrap_or(0);
    let width = panels.iter().map(|p| p.0).sum::<usize>() + gap * panels.len().saturating_sub(1);
    let mut out = vec![255.0; width * height];
    let mut x0 = 0;
    for &(w, h, values) in panels {
        for y in 0..h {
            out[y * width + x0..y * width + x0 + w].copy_from_slice(&values[y * w..(y + 1) * w]);
        }
        x0 += w + gap;
    }
    (width, height, out)
}

/// Writes `volume` as `.mha` or `.nrrd` (by the name), its values rounded and clamped to
/// `element`'s range (voxels nothing reached are 0).
pub fn write_volume(file: &Path, volume: &Volume, element: Element) -> Result<(), VolumeFileError> {
    let name = file.to_string_lossy().to_ascii_lowercase();
    let g = &volume.grid;
    let [nx, ny, nz] = g.dims;
    let (o, s) = (g.origin, g.spacing_mm);
    let mut bytes = if name.ends_with(".mha") {
        format!(
            "ObjectType = Image\nNDims = 3\nBinaryData = True\nBinaryDataByteOrderMSB = False\n\
             CompressedData = False\nTransformMatrix = 1 0 0 0 1 0 0 0 1\nOffset = {} {} {}\n\
             CenterOfRotation = 0 0 0\nAnatomicalOrientation = RAI\nElementSpacing = {s} {s} {s}\n\
             DimSize = {nx} {ny} {nz}\nElementNumberOfChannels = 1\nElementType = {}\n\
             ElementDataFile = LOCAL\n",
            o.x,
            o.y,
            o.z,
            element.metaio_name()
        )
    } else if name.ends_with(".nrrd") {
        format!(
            "NRRD0004\n# Complete NRRD file format specification at:\n\
             # http://teem.sourceforge.net/nrrd/format.html\ntype: {}\ndimension: 3\n\
             space: left-posterior-superior\nsizes: {nx} {ny} {nz}\n\
             space directions: ({s},0,0) (0,{s},0) (0,0,{s})\nkinds: domain domain domain\n\
             endian: little\nencoding: raw\nspace origin: ({},{},{})\n\n",
            match element {
                Element::U8 => "unsigned char",
                Element::U16 => "unsigned short",
            },
            o.x,
            o.y,
            o.z
        )
    } else {
        return Err(VolumeFileError::Kind { file: file.into() });
    }
    .into_bytes();
    bytes.reserve(volume.values.len() * element.bytes());
    for &v in &volume.values {
        match element {
            Element::U8 => bytes.push(v.round().clamp(0.0, 255.0) as u8),
            Element::U16 => {
                bytes.extend_from_slice(&(v.round().clamp(0.0, 65535.0) as u16).to_le_bytes())
            }
        }
    }
    std::fs::write(file, bytes).map_err(|source| VolumeFileError::Io {
        file: file.into(),
        source,
    })
}
