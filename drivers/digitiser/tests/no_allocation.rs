//! Reading frames into a reused `RfFrame` allocates nothing (the reader's real-time claim): not
//! for frames, not for losses reported, not when the read times out.

use freehand_digitiser::{Geometry, ReadEvent, RfFrame, RingReader, RingWriter};
use std::time::Duration;

#[test]
fn reading_into_a_reused_frame_allocates_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ring");
    let g = Geometry::new(4, 256, 14, 66.67e6, 0.3);
    let mut writer = RingWriter::create(&path, g, 8).unwrap();
    let mut reader = RingReader::open(&path).unwrap();
    let mut frame = RfFrame::new(g);
    let samples: Vec<i16> = (0..1024).map(|i| i as i16).collect();
    let (mut frames, mut lost, mut timeouts) = (0u64, 0u64, 0u64);
    let info = allocation_counter::measure(|| {
        for round in 0..50u64 {
            // Every fifth round the writer laps the reader: frames are lost and reported.
            let burst = if round % 5 == 4 { 12 } else { 3 };
            for k in 0..burst {
                writer.commit(round * 100 + k, k, &samples);
            }
            loop {
                match reader.read(&mut frame, Duration::from_millis(1)).unwrap() {
                    ReadEvent::Frame { lost: l } => {
                        frames += 1;
                        lost += l.map_or(0, |l| l.count);
                    }
                    ReadEvent::TimedOut => {
                        timeouts += 1;
                        break;
                    }
                    ReadEvent::Reattached { .. } => unreachable!("one producer"),
                }
            }
        }
    });
    assert_eq!(info.count_total, 0, "reading allocated");
    assert!(
        frames > 120 && lost > 0 && timeouts == 50,
        "{frames} {lost} {timeouts}"
    );
    assert_eq!(frame.samples(), &samples[..]);
}
