//! `freehand digitiser …`: the shared-memory RF ring — an emulated digitiser writing it, and
//! recording and replaying RF captures.

use super::secs;
use anyhow::{bail, Context};
use clap::Subcommand;
use freehand::capture::rf::{RfCaptureSource, RfRecorder};
use freehand::digitiser::emulator::{self as digitiser_emulator, FrameSource, TestPattern};
use freehand::digitiser::{Geometry, ReadEvent, RfFrame, RingReader, RingWriter};
use freehand::session_dir::SessionDir;
use freehand::shutdown::Shutdown;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

#[derive(Subcommand)]
pub enum DigitiserCommand {
    /// Create a ring and commit frames into it at a frame rate, as the digitiser does.
    Emulate {
        /// The ring file (e.g. /dev/shm/freehand-rf).
        #[arg(long)]
        ring: PathBuf,
        #[arg(long, default_value_t = 30.0)]
        fps: f64,
        /// "pattern" (synthetic point targets), an RF capture file, or a simulator session
        /// directory (its rf.cap), played at --fps.
        #[arg(long, default_value = "pattern")]
        source: String,
        /// Slots in the ring.
        #[arg(long, default_value_t = 32)]
        slots: u32,
        /// Stop after this many frames.
        #[arg(long)]
        frames: Option<u64>,
        /// Geometry of the test pattern (defaults: the cart's 127 × 3818).
        #[arg(long, default_value_t = 127)]
        vectors: u32,
        #[arg(long, default_value_t = 3818)]
        samples: u32,
    },
    /// Record the frames of a ring to an RF capture (losses included).
    Record {
        #[arg(long)]
        ring: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        seconds: Option<f64>,
        #[arg(long)]
        frames: Option<u64>,
    },
    /// Commit the frames of an RF capture into a ring, at the recorded pace or at --fps.
    Replay {
        file: PathBuf,
        #[arg(long)]
        ring: PathBuf,
        #[arg(long)]
        fps: Option<f64>,
        #[arg(long, default_value_t = 32)]
        slots: u32,
    },
}

pub fn run(command: DigitiserCommand) -> anyhow::Result<()> {
    let shutdown = Shutdown::on_signals()?;
    match command {
        DigitiserCommand::Emulate {
            ring,
            fps,
            source,
            slots,
            frames,
            vectors,
            samples,
        } => {
            if !(fps > 0.0 && fps <= 10_000.0) {
                bail!("--fps {fps}: expected a rate in (0, 10000] frames/s");
            }
            let pattern = Geometry {
                vectors,
                samples,
                ..Geometry::linear_probe()
            };
            let mut source = frame_source(&source, pattern, fps)?;
            let g = source.geometry();
            let mut writer = RingWriter::create(&ring, g, slots)?;
            eprintln!("emulated digitiser: {} × {} frames at {fps} frames/s into {} ({slots} slots); Ctrl-C stops it", g.vectors, g.samples, ring.display());
            let stats = digitiser_emulator::run(
                &mut writer,
                source.as_mut(),
                Some(fps),
                frames,
                shutdown.flag(),
            );
            eprintln!("{} frames committed, {} late", stats.frames, stats.late);
            Ok(())
        }
        DigitiserCommand::Record {
            ring,
            out,
            seconds,
            frames,
        } => record(&ring, &out, seconds.map(secs), frames, &shutdown),
        DigitiserCommand::Replay {
            file,
            ring,
            fps,
            slots,
        } => {
            let mut source = RfCaptureSource::open(&file)?;
            let mut writer = RingWriter::create(&ring, source.geometry(), slots)?;
            let stats =
                digitiser_emulator::run(&mut writer, &mut source, fps, None, shutdown.flag());
            eprintln!(
                "{}: {} frames committed into {}",
                file.display(),
                stats.frames,
                ring.display()
            );
            Ok(())
        }
    }
}

/// "pattern", an RF capture, or a session directory's RF capture.
fn frame_source(source: &str, pattern: Geometry, fps: f64) -> anyhow::Result<Box<dyn FrameSource>> {
    if source == "pattern" {
        return Ok(Box::new(TestPattern::new(pattern, fps)));
    }
    let path = Path::new(source);
    let capture = if path.is_dir() {
        SessionDir::new(path).rf_capture()
    } else {
        path.to_path_buf()
    };
    Ok(Box::new(RfCaptureSource::open(&capture)?))
}

fn record(
    ring: &Path,
    out: &Path,
    limit: Option<Duration>,
    frames: Option<u64>,
    shutdown: &Shutdown,
) -> anyhow::Result<()> {
    let start = Instant::now();
    let mut reader = loop {
        match RingReader::open(ring) {
            Ok(r) => break r,
            Err(e) if start.elapsed() < Duration::from_secs(10) && !shutdown.is_triggered() => {
                tracing::debug!(%e, "waiting for the ring");
                std::thread::sleep(Duration::from_millis(50));
            }
            Err(e) => return Err(e.into()),
        }
    };
    let geometry = *reader.geometry();
    let mut recorder = RfRecorder::create(out, geometry)?;
    let mut frame = RfFrame::new(geometry);
    let mut recorded = 0u64;
    while !shutdown.is_triggered()
        && limit.is_none_or(|l| start.elapsed() < l)
        && frames.is_none_or(|f| recorded < f)
    {
        match reader.read(&mut frame, Duration::from_millis(200))? {
            ReadEvent::Frame { lost } => {
                if let Some(lost) = lost {
                    tracing::warn!(first = lost.first, count = lost.count, "frames lost");
                    recorder.append_loss(frame.committed, lost)?;
                }
                recorder.append(&frame)?;
                recorded += 1;
            }
            ReadEvent::TimedOut => {}
            ReadEvent::Reattached { epoch, lost } => {
                if let Some(lost) = lost {
                    tracing::warn!(
                        first = lost.first,
                        count = lost.count,
                        "frames of the old ring lost"
                    );
                    recorder.append_loss(frame.committed, lost)?;
                }
                if *reader.geometry() != geometry {
                    bail!(
                        "{}: the producer restarted with another geometry; recording stops",
                        ring.display()
                    );
                }
                tracing::info!(epoch, "producer restarted; recording goes on");
            }
        }
    }
    recorder
        .finish()
        .with_context(|| format!("finishing {}", out.display()))?;
    let s = reader.stats();
    eprintln!(
        "{recorded} frames recorded to {}; {} lost, {} torn copies discarded",
        out.display(),
        s.lost,
        s.torn
    );
    Ok(())
}
