//! `freehand seq`: sequence files (PLUS / 3D Slicer) as they are.

use anyhow::Context;
use clap::Subcommand;
use freehand::capture::sequence::Sequence;
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum SeqCommand {
    /// Summarise a sequence file (.igs.mha, .mha, .mhd + .raw/.zraw, .seq.nrrd, .igs.nrrd):
    /// frames, image size, pixel type, orientation, spacing, time span and rate, every transform
    /// with its frames by status, and the per-frame fields.
    Info {
        file: PathBuf,
        #[arg(long)]
        json: bool,
    },
}

pub fn run(command: SeqCommand) -> anyhow::Result<()> {
    match command {
        SeqCommand::Info { file, json } => {
            let info = Sequence::read(&file)?.info();
            if json {
                println!("{}", serde_json::to_string_pretty(&info).context("JSON")?);
                return Ok(());
            }
            let [w, h, n] = info.dim_size;
            println!("{}", file.display());
            println!("  frames         {}", info.frames);
            println!(
                "  image          {w} × {h} × {n}, {}, {} channel(s)",
                info.element_type.unwrap_or("no pixels"),
                info.channels
            );
            if let (Some(o), Some(s)) = (&info.orientation, info.spacing) {
                println!(
                    "  orientation    {o}, spacing {} × {} × {} mm",
                    s[0], s[1], s[2]
                );
            }
            match (info.time_span_s, info.mean_rate_hz) {
                (Some(span), Some(rate)) => {
                    println!("  time span      {span:.3} s, {rate:.2} frames/s")
                }
                (Some(span), None) => println!("  time span      {span:.3} s"),
                _ => println!("  time span      (no timestamps)"),
            }
            for (name, c) in &info.transforms {
                println!(
                    "  transform      {name}: {} OK, {} invalid",
                    c.ok, c.invalid
                );
            }
            println!("  fields         {}", info.fields.join(", "));
            Ok(())
        }
    }
}
