//! Volume reconstruction from posed B-scans, as PLUS's volume reconstructor does it
//! (docs/reconstruction.md): the output box bounds every frame's (clipped) pixels in the
//! reference frame, origin at its minimum corner; each pixel is pasted into the voxel grid (into
//! the nearest voxel, or spread over the eight around it); a voxel hit more than once is
//! compounded (mean, maximum or the latest frame's); holes between the B-scans are filled from
//! their neighbours on request. Frames go in one at a time: memory is the volume's, not the
//! sweep's. Plain inputs, no files ([`file`] writes volumes).

pub mod file;
pub mod inputs;

use nalgebra::{Matrix4, Vector3};
use std::str::FromStr;

/// Why a reconstruction could not be set up.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ReconstructError {
    #[error("no frame to reconstruct")]
    NoFrames,
    #[error("spacing {0} mm: expected a positive number")]
    Spacing(f64),
    #[error(
        "clip rectangle at ({x}, {y}), {width} x {height} pixels, is not inside the \
         {image_width} x {image_height} image"
    )]
    Clip {
        x: usize,
        y: usize,
        width: usize,
        height: usize,
        image_width: usize,
        image_height: usize,
    },
    #[error("frame {frame}: its ImageToReference transform is not a finite affine matrix")]
    Transform { frame: usize },
    #[error(
        "{nx} x {ny} x {nz} voxels at {spacing_mm} mm is more than {MAX_VOXELS} voxels: use a \
         larger spacing or a clip rectangle"
    )]
    TooLarge {
        nx: usize,
        ny: usize,
        nz: usize,
        spacing_mm: f64,
    },
}

/// The most voxels a volume may have (three 4-byte accumulators each: 3 GiB).
pub const MAX_VOXELS: usize = 1 << 28;

/// How a pixel is pasted into the grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Interpolation {
    /// Into the voxel whose centre is nearest.
    Nearest,
    /// Into the eight voxels around it, with trilinear weights.
    Linear,
}

/// How the pixels that land in one voxel are combined.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Compounding {
    /// Their weighted mean.
    Mean,
    /// The largest.
    Maximum,
    /// The latest frame's (its weighted mean, when it put several pixels there).
    Latest,
}

impl FromStr for Interpolation {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "nearest" => Ok(Interpolation::Nearest),
            "linear" => Ok(Interpolation::Linear),
            _ => Err(format!("\"{s}\": expected nearest or linear")),
        }
    }
}

impl FromStr for Compounding {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "mean" => Ok(Compounding::Mean),
            "max" => Ok(Compounding::Maximum),
            "latest" => Ok(Compounding::Latest),
            _ => Err(format!("\"{s}\": expected mean, max or latest")),
        }
    }
}

/// The pixels of each image that are pasted: columns `x .. x + width`, rows `y .. y + height`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ClipRect {
    pub x: usize,
    pub y: usize,
    pub width: usize,
    pub height: usize,
}

impl ClipRect {
    /// The whole of a `width` × `height` image.
    pub fn whole(width: usize, height: usize) -> ClipRect {
        ClipRect {
            x: 0,
            y: 0,
            width,
            height,
        }
    }

    /// `clip` checked against a `width` × `height` image, or the whole image without one.
    pub fn of_image(
        clip: Option<ClipRect>,
        width: usize,
        height: usize,
    ) -> Result<ClipRect, ReconstructError> {
        clip.unwrap_or(ClipRect::whole(width, height))
            .inside(width, height)
    }

    /// This rectangle, checked to lie inside a `width` × `height` image and to hold a pixel.
    pub fn inside(self, width: usize, height: usize) -> Result<ClipRect, ReconstructError> {
        let fits = |start: usize, len: usize, size: usize| {
            len > 0 && start.checked_add(len).is_some_and(|end| end <= size)
        };
        if fits(self.x, self.width, width) && fits(self.y, self.height, height) {
            Ok(self)
        } else {
            Err(ReconstructError::Clip {
                x: self.x,
                y: self.y,
                width: self.width,
                height: self.height,
                image_width: width,
                image_height: height,
            })
        }
    }

    /// The centres of the corner pixels, (column, row).
    fn corners(&self) -> [(f64, f64); 4] {
        let (x0, y0) = (self.x as f64, self.y as f64);
        let (x1, y1) = (x0 + (self.width - 1) as f64, y0 + (self.height - 1) as f64);
        [(x0, y0), (x1, y0), (x0, y1), (x1, y1)]
    }
}

/// What a reconstruction does.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReconstructOptions {
    /// The voxels' edge, mm (cubic voxels).
    pub spacing_mm: f64,
    pub interpolation: Interpolation,
    pub compounding: Compounding,
    /// Fill the voxels no pixel reached from the reached voxels around them.
    pub fill_holes: bool,
}

/// A voxel grid in the reference frame: voxel (i, j, k)'s centre is `origin + spacing·(i, j, k)`;
/// axes along the reference frame's (the direction matrix is the identity).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Grid {
    pub origin: Vector3<f64>,
    pub spacing_mm: f64,
    /// Voxels along x, y, z.
    pub dims: [usize; 3],
}

impl Grid {
    /// The box around the clipped pixels of every frame (`image_to_reference`, pixel column and
    /// row to reference millimetres), at `spacing_mm`: origin at its minimum corner, the last
    /// voxel at or beyond its maximum.
    pub fn bounding(
        image_to_reference: impl IntoIterator<Item = Matrix4<f64>>,
        clip: ClipRect,
        spacing_mm: f64,
    ) -> Result<Grid, ReconstructError> {
        if !(spacing_mm.is_finite() && spacing_mm > 0.0) {
            return Err(ReconstructError::Spacing(spacing_mm));
        }
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        for (frame, m) in image_to_reference.into_iter().enumerate() {
            if !affine(&m) {
                return Err(ReconstructError::Transform { frame });
            }
            for (x, y) in clip.corners() {
                let p = (m * nalgebra::Vector4::new(x, y, 0.0, 1.0)).xyz();
                lo = lo.inf(&p);
                hi = hi.sup(&p);
            }
        }
        if !lo.x.is_finite() {
            return Err(ReconstructError::NoFrames);
        }
        // A relative tolerance so that an extent of exactly n voxels is n + 1 voxels, not n + 2.
        let count = |extent: f64| (extent / spacing_mm * (1.0 - 1e-12)).ceil() as usize + 1;
        let dims = [count(hi.x - lo.x), count(hi.y - lo.y), count(hi.z - lo.z)];
        let grid = Grid {
            origin: lo,
            spacing_mm,
            dims,
        };
        if dims
            .iter()
            .try_fold(1usize, |acc, &d| acc.checked_mul(d))
            .is_none_or(|n| n > MAX_VOXELS)
        {
            return Err(ReconstructError::TooLarge {
                nx: dims[0],
                ny: dims[1],
                nz: dims[2],
                spacing_mm,
            });
        }
        Ok(grid)
    }

    pub fn voxels(&self) -> usize {
        self.dims.iter().product()
    }

    /// The index of voxel (i, j, k): x fastest, then y, then z (the files' order).
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (k * self.dims[1] + j) * self.dims[0] + i
    }
}

fn affine(m: &Matrix4<f64>) -> bool {
    m.iter().all(|v| v.is_finite())
        && m.fixed_view::<1, 4>(3, 0) == nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0)
}

/// One B-scan: `width` × `height` values, pixel (x, y) at `pixels[x·x_stride + y·y_stride]`.
#[derive(Clone, Copy, Debug)]
pub struct Image<'a> {
    pixels: &'a [f32],
    width: usize,
    height: usize,
    x_stride: usize,
    y_stride: usize,
}

impl<'a> Image<'a> {
    /// Row after row (a file's layout).
    pub fn rows(pixels: &'a [f32], width: usize, height: usize) -> Image<'a> {
        assert_eq!(pixels.len(), width * height, "a {width} x {height} image");
        Image {
            pixels,
            width,
            height,
            x_stride: 1,
            y_stride: width,
        }
    }

    /// Column after column (a B-scan's layout: vector after vector, x the vector).
    pub fn columns(pixels: &'a [f32], width: usize, height: usize) -> Image<'a> {
        assert_eq!(pixels.len(), width * height, "a {width} x {height} image");
        Image {
            pixels,
            width,
            height,
            x_stride: height,
            y_stride: 1,
        }
    }
}

/// A reconstruction under way: frames are inserted one by one, then [`Reconstructor::finish`].
pub struct Reconstructor {
    grid: Grid,
    options: ReconstructOptions,
    clip: Option<ClipRect>,
    /// Mean, latest: Σ w·v (latest: of the frame that wrote last); maximum: the largest v.
    sum: Vec<f32>,
    /// Σ w; a voxel with weight > 0 was reached.
    weight: Vec<f32>,
    /// Latest only: the number (from 1) of the frame that wrote each voxel last; 0 never.
    stamp: Vec<u32>,
    frames: u32,
    pasted: u64,
    outside: u64,
}

/// What a reconstruction reached.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct ReconstructSummary {
    pub frames: u32,
    /// Pixels pasted into the grid, and pixels that fell outside it (none when the grid is the
    /// frames' own box).
    pub pixels_pasted: u64,
    pub pixels_outside: u64,
    /// Voxels reached by a pixel, and holes filled from their neighbours.
    pub voxels_reached: usize,
    pub holes_filled: usize,
    pub voxels: usize,
}

/// A reconstructed volume: a value per voxel (0 where nothing reached it), and which voxels
/// hold one.
#[derive(Clone, Debug, PartialEq)]
pub struct Volume {
    pub grid: Grid,
    pub values: Vec<f32>,
    pub filled: Vec<bool>,
}

impl Volume {
    /// The reslice through lateral column `i` (x): depth (y) down the rows, elevation (z) along
    /// the columns — the plane the paper's Figure 7 shows. `(width = nz, height = ny, values)`,
    /// row after row; voxels nothing reached are 0.
    pub fn elevation_reslice(&self, i: usize) -> (usize, usize, Vec<f32>) {
        let [_, ny, nz] = self.grid.dims;
        let mut out = Vec::with_capacity(ny * nz);
        for j in 0..ny {
            for k in 0..nz {
                out.push(self.values[self.grid.index(i, j, k)]);
            }
        }
        (nz, ny, out)
    }
}

impl Reconstructor {
    /// An empty volume on `grid`; `clip` (checked against each image) limits the pixels pasted.
    pub fn new(grid: Grid, options: ReconstructOptions, clip: Option<ClipRect>) -> Reconstructor {
        let n = grid.voxels();
        Reconstructor {
            grid,
            options,
            clip,
            sum: vec![0.0; n],
            weight: vec![0.0; n],
            stamp: if options.compounding == Compounding::Latest {
                vec![0; n]
            } else {
                Vec::new()
            },
            frames: 0,
            pasted: 0,
            outside: 0,
        }
    }

    /// Pastes one frame: its image and `image_to_reference` (pixel column and row to reference
    /// millimetres). Pixels outside the grid are counted and left out.
    pub fn insert(
        &mut self,
        image_to_reference: &Matrix4<f64>,
        image: &Image<'_>,
    ) -> Result<(), ReconstructError> {
        let frame = self.frames as usize;
        if !affine(image_to_reference) {
            return Err(ReconstructError::Transform { frame });
        }
        let clip = ClipRect::of_image(self.clip, image.width, image.height)?;
        self.frames += 1;
        // Pixel (x, y) in voxel coordinates: o + x·a + y·b.
        let s = self.grid.spacing_mm;
        let m = image_to_reference;
        let a = m.fixed_view::<3, 1>(0, 0) / s;
        let b = m.fixed_view::<3, 1>(0, 1) / s;
        let o = (m.fixed_view::<3, 1>(0, 3) - self.grid.origin) / s;
        for y in clip.y..clip.y + clip.height {
            let row = o + b * y as f64;
            for x in clip.x..clip.x + clip.width {
                let p = row + a * x as f64;
                let v = image.pixels[x * image.x_stride + y * image.y_stride];
                let inside = match self.options.interpolation {
                    Interpolation::Nearest => self.paste_nearest(p.x, p.y, p.z, v),
                    Interpolation::Linear => self.paste_linear(p.x, p.y, p.z, v),
                };
                if inside {
                    self.pasted += 1;
                } else {
                    self.outside += 1;
                }
            }
        }
        Ok(())
    }

    fn paste_nearest(&mut self, u: f64, v: f64, w: f64, value: f32) -> bool {
        let [nx, ny, nz] = self.grid.dims;
        let (i, j, k) = (u.round(), v.round(), w.round());
        if !(i >= 0.0 && j >= 0.0 && k >= 0.0) {
            return false;
        }
        let (i, j, k) = (i as usize, j as usize, k as usize);
        if i >= nx || j >= ny || k >= nz {
            return false;
        }
        let n = self.grid.index(i, j, k);
        self.add(n, 1.0, value);
        true
    }

    fn paste_linear(&mut self, u: f64, v: f64, w: f64, value: f32) -> bool {
        let [nx, ny, nz] = self.grid.dims;
        let (fi, fj, fk) = (u.floor(), v.floor(), w.floor());
        // Inside when the pixel lies within the grid's centres (the box of the voxels).
        let within =
            |f: f64, n: usize, c: f64| f >= 0.0 && (f as usize) < n && (c <= (n - 1) as f64);
        if !(within(fi, nx, u) && within(fj, ny, v) && within(fk, nz, w)) {
            return false;
        }
        let (i, j, k) = (fi as usize, fj as usize, fk as usize);
        let (ti, tj, tk) = ((u - fi) as f32, (v - fj) as f32, (w - fk) as f32);
        for (dk, wk) in [(0, 1.0 - tk), (1, tk)] {
            if wk == 0.0 {
                continue;
            }
            for (dj, wj) in [(0, 1.0 - tj), (1, tj)] {
                if wj == 0.0 {
                    continue;
                }
                for (di, wi) in [(0, 1.0 - ti), (1, ti)] {
                    let weight = wi * wj * wk;
                    if weight == 0.0 {
                        continue;
                    }
                    let n = self.grid.index(i + di, j + dj, k + dk);
                    self.add(n, weight, value);
                }
            }
        }
        true
    }

    fn add(&mut self, n: usize, weight: f32, value: f32) {
        match self.options.compounding {
            Compounding::Mean => {
                self.sum[n] += weight * value;
                self.weight[n] += weight;
            }
            Compounding::Maximum => {
                if self.weight[n] == 0.0 || value > self.sum[n] {
                    self.sum[n] = value;
                }
                self.weight[n] += weight;
            }
            Compounding::Latest => {
                if self.stamp[n] != self.frames {
                    self.stamp[n] = self.frames;
                    self.sum[n] = 0.0;
                    self.weight[n] = 0.0;
                }
                self.sum[n] += weight * value;
                self.weight[n] += weight;
            }
        }
    }

    /// The volume, its holes filled when asked, and what was reached.
    pub fn finish(self) -> (Volume, ReconstructSummary) {
        let filled: Vec<bool> = self.weight.iter().map(|&w| w > 0.0).collect();
        let mut values: Vec<f32> = match self.options.compounding {
            // The largest value where reached; 0 (as it started) where not.
            Compounding::Maximum => self.sum,
            Compounding::Mean | Compounding::Latest => self
                .sum
                .iter()
                .zip(&self.weight)
                .map(|(&s, &w)| if w > 0.0 { s / w } else { 0.0 })
                .collect(),
        };
        let reached = filled.iter().filter(|&&f| f).count();
        let mut volume_filled = filled.clone();
        let holes_filled = if self.options.fill_holes {
            fill_holes(&self.grid, &filled, &mut values, &mut volume_filled)
        } else {
            0
        };
        let summary = ReconstructSummary {
            frames: self.frames,
            pixels_pasted: self.pasted,
            pixels_outside: self.outside,
            voxels_reached: reached,
            holes_filled,
            voxels: self.grid.voxels(),
        };
        (
            Volume {
                grid: self.grid,
                values,
                filled: volume_filled,
            },
            summary,
        )
    }
}

/// How far (voxels) a hole looks each way along a stick for a reached voxel: gaps of up to
/// `2·STICK_REACH − 1` voxels between B-scans are filled.
pub const STICK_REACH: usize = 3;

/// Fills each voxel no pixel reached that lies between reached voxels: along each of the 13
/// lines through it (to its 26 neighbours, both ways at once), the nearest reached voxel within
/// [`STICK_REACH`] on either side; where both sides have one, the value interpolated between
/// them by distance; the hole takes the mean over those lines, weighted by how short each is.
/// A voxel beside the outermost B-scan has a reached voxel on one side only and stays empty,
/// so the swept region does not grow; only reached voxels are sources, and only holes are
/// written (the result does not depend on the order). Returns the number filled.
fn fill_holes(grid: &Grid, reached: &[bool], values: &mut [f32], filled: &mut [bool]) -> usize {
    let [nx, ny, nz] = grid.dims;
    let directions: Vec<[isize; 3]> = (-1isize..=1)
        .flat_map(|k| (-1isize..=1).flat_map(move |j| (-1isize..=1).map(move |i| [i, j, k])))
        .filter(|d| *d > [0, 0, 0])
        .collect();
    let at = |p: [isize; 3]| -> Option<usize> {
        let inside = p
            .iter()
            .zip([nx, ny, nz])
            .all(|(&c, n)| c >= 0 && (c as usize) < n);
        inside.then(|| grid.index(p[0] as usize, p[1] as usize, p[2] as usize))
    };
    let mut count = 0;
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let n = grid.index(i, j, k);
                if reached[n] {
                    continue;
                }
                let centre = [i as isize, j as isize, k as isize];
                // The nearest reached voxel along d from the centre: its steps and value.
                let nearest = |d: [isize; 3], sign: isize| {
                    (1..=STICK_REACH as isize).find_map(|step| {
                        let p = [0, 1, 2].map(|c| centre[c] + sign * step * d[c]);
                        at(p)
                            .filter(|&m| reached[m])
                            .map(|m| (step as f64, values[m] as f64))
                    })
                };
                let (mut sum, mut weight) = (0.0f64, 0.0f64);
                for &d in &directions {
                    let (Some((a, va)), Some((b, vb))) = (nearest(d, 1), nearest(d, -1)) else {
                        continue;
                    };
                    let length = (a + b) * (d.iter().map(|&c| (c * c) as f64).sum::<f64>()).sqrt();
                    let w = 1.0 / length;
                    sum += w * (va * b + vb * a) / (a + b);
                    weight += w;
                }
                if weight > 0.0 {
                    values[n] = (sum / weight) as f32;
                    filled[n] = true;
                    count += 1;
                }
            }
        }
    }
    count
}

/// The normalised cross-correlation of two volumes on the same grid over the voxels both hold,
/// and how many those are; `None` when the grids differ or fewer than two voxels are shared or
/// either is constant there.
pub fn normalised_cross_correlation(a: &Volume, b: &Volume) -> Option<(f64, usize)> {
    if a.grid != b.grid {
        return None;
    }
    let both = || {
        a.values
            .iter()
            .zip(&b.values)
            .zip(a.filled.iter().zip(&b.filled))
            .filter(|(_, (&fa, &fb))| fa && fb)
            .map(|((&x, &y), _)| (x as f64, y as f64))
    };
    let n = both().count();
    if n < 2 {
        return None;
    }
    let (ma, mb) = both().fold((0.0, 0.0), |(sa, sb), (x, y)| (sa + x, sb + y));
    let (ma, mb) = (ma / n as f64, mb / n as f64);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in both() {
        sab += (x - ma) * (y - mb);
        saa += (x - ma) * (x - ma);
        sbb += (y - mb) * (y - mb);
    }
    (saa > 0.0 && sbb > 0.0).then(|| (sab / (saa * sbb).sqrt(), n))
}

#[cfg(test)]
mod tests;
