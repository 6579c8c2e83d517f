//! The emulated digitiser: frames from a source, committed into a ring at a frame rate.
//!
//! A [`FrameSource`] makes or loads frames: the synthetic [`TestPattern`] here, an RF capture
//! (the `freehand` crate's capture reader), later the simulator's sessions. [`run`] paces them
//! into a [`RingWriter`] on the host clock, as the acquisition process would.

use crate::{Geometry, RfFrame, RingWriter};
use freehand_clock::HostTime;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Where emulated frames come from.
pub trait FrameSource {
    fn geometry(&self) -> Geometry;
    /// Fills `out` with the next frame (`frame_number`, `digitiser_ticks`, samples; `committed`
    /// holds the recorded commit time when the source has one). False when the source is done.
    fn next_frame(&mut self, out: &mut RfFrame) -> bool;
    /// True when the source carries recorded commit times to pace by.
    fn has_times(&self) -> bool {
        false
    }
}

/// A synthetic RF frame sequence: point targets (7.5 MHz Gaussian echoes) in a grid, bobbing
/// slowly in depth, over weak noise — recognisable in an envelope image, different every frame.
pub struct TestPattern {
    geometry: Geometry,
    frame: u64,
    ticks_per_frame: u64,
    pulse: Vec<f32>,
    noise: u64,
}

impl TestPattern {
    pub fn new(geometry: Geometry, fps: f64) -> TestPattern {
        let sigma = 0.08e-6; // 0.08 µs: about a 5 MHz band
        let half = (4.0 * sigma * geometry.sample_rate_hz).ceil() as i32;
        let pulse = (-half..=half)
            .map(|i| {
                let t = i as f64 / geometry.sample_rate_hz;
                ((-(t * t) / (2.0 * sigma * sigma)).exp()
                    * (std::f64::consts::TAU * 7.5e6 * t).cos()) as f32
            })
            .collect();
        TestPattern {
            geometry,
            frame: 0,
            ticks_per_frame: (geometry.sample_rate_hz / fps.max(1e-3)).round() as u64,
            pulse,
            noise: 0x2545_F491_4F6C_DD1D,
        }
    }
}

impl FrameSource for TestPattern {
    fn geometry(&self) -> Geometry {
        self.geometry
    }

    fn next_frame(&mut self, out: &mut RfFrame) -> bool {
        let g = self.geometry;
        let n = g.samples as usize;
        let full = ((1i32 << (g.sample_bits - 1)) - 1) as f32;
        let bob = (self.frame as f64 * 0.05).sin() * 40.0;
        let half = self.pulse.len() / 2;
        let samples = out.samples_mut();
        for (v, line) in samples.chunks_exact_mut(n).enumerate() {
            for s in line.iter_mut() {
                // xorshift noise, a few LSBs.
                self.noise ^= self.noise << 13;
                self.noise ^= self.noise >> 7;
                self.noise ^= self.noise << 17;
                *s = ((self.noise >> 60) as i16) - 8;
            }
            // Targets every 16 vectors, every 8 mm in depth.
            if v % 16 != 8 {
                continue;
            }
            let step = (8.0 / g.axial_spacing_mm) as usize;
            let mut depth = step / 2;
            while depth + half + 41 < n {
                let at = (depth as f64 + bob) as usize;
                for (k, p) in self.pulse.iter().enumerate() {
                    if let Some(s) = line.get_mut(at + k) {
                        *s = s.saturating_add((p * full * 0.6) as i16);
                    }
                }
                depth += step;
            }
        }
        out.frame_number = self.frame;
        out.digitiser_ticks = self.frame * self.ticks_per_frame;
        self.frame += 1;
        true
    }
}

/// Counters of an emulation run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EmulationStats {
    pub frames: u64,
    /// Commits later than their due time by more than one frame period.
    pub late: u64,
}

/// Commits frames from `source` into `writer` until the source ends, `limit` frames were sent,
/// or `stop` is set: at `fps`, or — when `fps` is `None` and the source has recorded times — at
/// the recorded pace.
pub fn run(
    writer: &mut RingWriter,
    source: &mut dyn FrameSource,
    fps: Option<f64>,
    limit: Option<u64>,
    stop: &AtomicBool,
) -> EmulationStats {
    run_from(writer, source, fps, limit, stop, HostTime::now())
}

/// As [`run`], the first frame due at `start` (a time shared with another emulator, so that
/// both play one session on one timeline).
pub fn run_from(
    writer: &mut RingWriter,
    source: &mut dyn FrameSource,
    fps: Option<f64>,
    limit: Option<u64>,
    stop: &AtomicBool,
    start: HostTime,
) -> EmulationStats {
    let mut frame = RfFrame::new(source.geometry());
    let mut stats = EmulationStats::default();
    let mut first_recorded: Option<HostTime> = None;
    let period = fps.map(|f| Duration::from_secs_f64(1.0 / f.max(1e-3)));
    while !stop.load(Ordering::Relaxed) && limit.is_none_or(|l| stats.frames < l) {
        if !source.next_frame(&mut frame) {
            break;
        }
        let due = match period {
            Some(p) => p * stats.frames as u32,
            None if source.has_times() => {
                let first = *first_recorded.get_or_insert(frame.committed);
                frame.committed.saturating_duration_since(first)
            }
            None => Duration::ZERO,
        };
        // Sleep to the frame's due time on the host clock (`start` may still be ahead).
        let now = HostTime::now();
        let at = start + due;
        if at > now {
            std::thread::sleep(at.saturating_duration_since(now));
        } else if period.is_some_and(|p| now.saturating_duration_since(at) > p) {
            stats.late += 1;
        }
        writer.commit_words(frame.frame_number, frame.digitiser_ticks, frame.words());
        stats.frames += 1;
    }
    stats
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ReadEvent, RingReader};
    use std::time::Instant;

    #[test]
    fn test_pattern_is_paced_into_the_ring() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ring");
        let g = Geometry::new(32, 1000, 14, 66.67e6, 0.3);
        let mut writer = RingWriter::create(&path, g, 8).unwrap();
        let mut reader = RingReader::open(&path).unwrap();
        let stop = AtomicBool::new(false);
        let start = Instant::now();
        let t = std::thread::spawn(move || {
            let mut source = TestPattern::new(g, 100.0);
            run(&mut writer, &mut source, Some(100.0), Some(20), &stop)
        });
        let mut frame = RfFrame::new(g);
        let mut numbers = Vec::new();
        while numbers.len() < 20 {
            if let ReadEvent::Frame { lost } =
                reader.read(&mut frame, Duration::from_secs(2)).unwrap()
            {
                assert_eq!(lost, None);
                numbers.push(frame.frame_number);
                assert_eq!(frame.digitiser_ticks, frame.frame_number * 666_700);
            }
        }
        let stats = t.join().unwrap();
        assert_eq!(stats.frames, 20);
        assert_eq!(numbers, (0..20).collect::<Vec<_>>());
        // 20 frames at 100 fps: at least 190 ms.
        assert!(
            start.elapsed() >= Duration::from_millis(185),
            "{:?}",
            start.elapsed()
        );
        // The target vector has echoes far above the noise.
        let peak = frame
            .vector(8)
            .iter()
            .map(|s| s.unsigned_abs())
            .max()
            .unwrap();
        let noise = frame
            .vector(0)
            .iter()
            .map(|s| s.unsigned_abs())
            .max()
            .unwrap();
        assert!(peak > 3000 && noise < 16, "{peak} {noise}");
    }
}
