//! `freehand xbus decode`: raw Xbus bytes as one JSON object per message.

use anyhow::Context;
use clap::Subcommand;
use freehand::xbus::inspect::Inspector;
use std::io::Write;
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum XbusCommand {
    /// Decode a file of raw Xbus bytes (as read from a port): one JSON object per message.
    Decode { file: PathBuf },
}

pub fn run(command: XbusCommand) -> anyhow::Result<()> {
    match command {
        XbusCommand::Decode { file } => decode(&file),
    }
}

fn decode(file: &std::path::Path) -> anyhow::Result<()> {
    let bytes = std::fs::read(file).with_context(|| file.display().to_string())?;
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    let mut inspector = Inspector::default();
    let mut result = Ok(());
    inspector.feed(&bytes, |message| {
        if result.is_ok() {
            result = serde_json::to_writer(&mut out, &message)
                .map_err(std::io::Error::from)
                .and_then(|_| out.write_all(b"\n"));
        }
    });
    result.and_then(|_| out.flush()).context("stdout")?;
    let s = inspector.summary();
    eprintln!(
        "{}: {} frames, {} checksum failures, {} garbage bytes, {} oversize frames, {} unknown items, {} malformed items",
        file.display(),
        s.decoder.frames,
        s.decoder.checksum_errors,
        s.decoder.garbage_bytes,
        s.decoder.oversize_frames,
        s.unknown_items,
        s.malformed_items
    );
    Ok(())
}
