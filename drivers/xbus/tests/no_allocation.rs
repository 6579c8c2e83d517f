//! The Xbus decoder allocates nothing while decoding (the codec's real-time claim): frames,
//! garbage, false preambles and checksum errors, in chunks of any size.

use freehand_xbus::frame::{encode, Decoder};

#[test]
fn decoding_allocates_nothing() {
    let mut stream = Vec::new();
    let mut frame = Vec::new();
    for k in 0..2000u32 {
        frame.clear();
        let payload: Vec<u8> = (0..(k % 40) as u8).collect();
        encode(0xFF, 0x32, &payload, &mut frame).unwrap();
        if k % 7 == 0 {
            // A flipped bit: a checksum error.
            let last = frame.len() - 2;
            frame[last] ^= 0x10;
        }
        stream.extend_from_slice(&frame);
        if k % 5 == 0 {
            // Garbage with a false preamble in it.
            stream.extend_from_slice(&[0x13, 0xFA, 0xFF, 0x40, 0x07, 0x99]);
        }
    }
    let mut decoder = Decoder::default();
    let mut frames = 0usize;
    let info = allocation_counter::measure(|| {
        for chunk in stream.chunks(61) {
            decoder.decode(chunk, |_| frames += 1);
        }
    });
    assert_eq!(info.count_total, 0, "decoding allocated");
    let s = decoder.stats();
    assert!(
        frames > 1500 && s.checksum_errors > 200 && s.garbage_bytes > 0,
        "{frames} {s:?}"
    );
}
