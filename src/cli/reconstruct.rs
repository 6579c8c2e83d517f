//! `freehand reconstruct`: a session or a sequence file as a volume (docs/reconstruction.md).

use anyhow::{anyhow, Context};
use clap::Args;
use freehand::capture::sequence::Sequence;
use freehand::reconstruct::file::write_volume;
use freehand::reconstruct::inputs::{reconstruct_sequence, reconstruct_session, Reconstruction};
use freehand::reconstruct::{ClipRect, Compounding, Interpolation, ReconstructOptions};
use freehand::session_dir::SessionDir;
use nalgebra::Matrix4;
use std::path::PathBuf;

#[derive(Args)]
pub struct ReconstructArgs {
    /// A session directory, or a sequence file (.igs.mha, .mhd, .seq.nrrd) with images.
    pub input: PathBuf,
    /// The volume to write (.mha or .nrrd).
    #[arg(long)]
    pub out: PathBuf,
    /// A session's poses: truth, or a drift-correction method (sensorless, orientation,
    /// orientation_filtered, orientation_incremental, six_dof, six_dof_filtered,
    /// six_dof_incremental), computed as `freehand evaluate drift` computes it.
    #[arg(long)]
    pub method: Option<String>,
    /// A sequence's transform from image pixels to the volume's frame, composed over the
    /// file's transforms [default: ImageToReference].
    #[arg(long)]
    pub transform: Option<String>,
    /// A sequence's probe calibration, the ImageToProbe transform as 16 numbers, row-major
    /// (as PLUS keeps it in its configuration): added to every frame.
    #[arg(long, value_name = "m00 … m33")]
    pub image_to_probe: Option<String>,
    /// The voxels' edge, mm.
    #[arg(long, default_value_t = 0.2)]
    pub spacing: f64,
    /// nearest or linear (into the eight voxels around a pixel).
    #[arg(long, default_value = "linear")]
    pub interpolation: Interpolation,
    /// mean, max or latest.
    #[arg(long, default_value = "mean")]
    pub compounding: Compounding,
    /// Fill the voxels between B-scans that no pixel reached.
    #[arg(long)]
    pub fill_holes: bool,
    /// Paste only these pixels of each image: its corner column and row, width and height.
    #[arg(long, num_args = 4, value_names = ["X", "Y", "W", "H"])]
    pub clip: Option<Vec<usize>>,
    #[command(flatten)]
    pub source: super::evaluate::MethodSource,
    /// Print what was reconstructed as JSON.
    #[arg(long)]
    pub json: bool,
}

/// The 16 numbers of `--image-to-probe`, row-major.
fn matrix(text: &str) -> anyhow::Result<Matrix4<f64>> {
    let numbers: Vec<f64> = text
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<f64>()
                .map_err(|_| anyhow!("--image-to-probe: \"{s}\" is not a number"))
        })
        .collect::<anyhow::Result<_>>()?;
    if numbers.len() != 16 || numbers.iter().any(|v| !v.is_finite()) {
        return Err(anyhow!(
            "--image-to-probe: expected 16 finite numbers (row-major), found {}",
            numbers.len()
        ));
    }
    Ok(Matrix4::from_row_slice(&numbers))
}

pub fn run(a: ReconstructArgs) -> anyhow::Result<()> {
    let options = ReconstructOptions {
        spacing_mm: a.spacing,
        interpolation: a.interpolation,
        compounding: a.compounding,
        fill_holes: a.fill_holes,
    };
    let clip = a.clip.as_ref().map(|c| ClipRect {
        x: c[0],
        y: c[1],
        width: c[2],
        height: c[3],
    });
    let input = a.input.display().to_string();
    let (r, placed_by): (Reconstruction, String) = if a.input.is_dir() {
        if a.transform.is_some() || a.image_to_probe.is_some() {
            return Err(anyhow!(
                "{input}: a session directory: --transform and --image-to-probe are for \
                 sequence files (a session's frames are placed by --method)"
            ));
        }
        let method = a.method.as_deref().ok_or_else(|| {
            anyhow!("{input}: a session directory: --method (truth or a drift-correction method) places its frames")
        })?;
        let dir = SessionDir::new(&a.input);
        let poses = a.source.poses(&dir, method, "--method")?;
        let r = reconstruct_session(&dir, &poses, &options, clip, None)?;
        (r, method.to_string())
    } else {
        if let Some(m) = &a.method {
            return Err(anyhow!(
                "{input}: a sequence file: its transforms place its frames (--transform), \
                 not --method {m}"
            ));
        }
        let mut seq = Sequence::read(&a.input)?;
        if let Some(text) = &a.image_to_probe {
            let m = matrix(text)?;
            for f in &mut seq.frames {
                f.set_transform("ImageToProbe", Some(&m));
            }
        }
        let transform = a.transform.as_deref().unwrap_or("ImageToReference");
        let r = reconstruct_sequence(&seq, transform, &options, clip)?;
        (r, transform.to_string())
    };
    write_volume(&a.out, &r.volume, r.element)
        .with_context(|| format!("writing the volume of {input}"))?;
    let g = &r.volume.grid;
    let s = &r.summary;
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "input": input,
                "out": a.out.display().to_string(),
                "placed_by": placed_by,
                "dims": g.dims,
                "spacing_mm": g.spacing_mm,
                "origin_mm": [g.origin.x, g.origin.y, g.origin.z],
                "frames_left_out": r.frames_left_out,
                "summary": s,
            })
        );
    } else {
        println!(
            "{} frames ({placed_by}) into {} x {} x {} voxels of {} mm at ({:.3}, {:.3}, {:.3}) mm: \
             {:.1} % reached, {} holes filled, {} frames left out; {}",
            s.frames,
            g.dims[0],
            g.dims[1],
            g.dims[2],
            g.spacing_mm,
            g.origin.x,
            g.origin.y,
            g.origin.z,
            100.0 * s.voxels_reached as f64 / s.voxels as f64,
            s.holes_filled,
            r.frames_left_out,
            a.out.display()
        );
    }
    Ok(())
}
