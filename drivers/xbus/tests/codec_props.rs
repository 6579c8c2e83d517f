//! Properties of the Xbus codec: any chunking of the input, and garbage between frames, leave the
//! decoded frames unchanged; random bytes never panic it.

use freehand_xbus::frame::{encode, Decoder, MAX_PAYLOAD};
use proptest::prelude::*;

fn frame_strategy() -> impl Strategy<Value = (u8, u8, Vec<u8>)> {
    (
        any::<u8>(),
        any::<u8>(),
        prop_oneof![
            4 => proptest::collection::vec(any::<u8>(), 0..64),
            1 => proptest::collection::vec(any::<u8>(), 250..700),
        ],
    )
}

/// Garbage that cannot start a frame: the decoder may legitimately find a frame inside garbage
/// that happens to be one, so the property uses garbage without preamble bytes.
fn garbage() -> impl Strategy<Value = Vec<u8>> {
    proptest::collection::vec(
        any::<u8>().prop_filter("no preamble", |b| *b != 0xFA),
        0..40,
    )
}

fn decode_in_chunks(bytes: &[u8], cuts: &[usize]) -> Vec<(u8, u8, Vec<u8>)> {
    let mut d = Decoder::default();
    let mut out = Vec::new();
    let mut at = 0;
    for &c in cuts {
        let end = (at + c).min(bytes.len());
        d.decode(&bytes[at..end], |f| {
            out.push((f.bid, f.mid, f.payload.to_vec()))
        });
        at = end;
    }
    d.decode(&bytes[at..], |f| {
        out.push((f.bid, f.mid, f.payload.to_vec()))
    });
    out
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn any_chunking_and_garbage_give_the_same_frames(
        frames in proptest::collection::vec((garbage(), frame_strategy()), 1..12),
        tail in garbage(),
        cuts in proptest::collection::vec(1usize..300, 0..40),
    ) {
        let mut bytes = Vec::new();
        let mut expected = Vec::new();
        let mut garbage_len = tail.len();
        for (junk, (bid, mid, payload)) in &frames {
            bytes.extend_from_slice(junk);
            garbage_len += junk.len();
            encode(*bid, *mid, payload, &mut bytes).unwrap();
            expected.push((*bid, *mid, payload.clone()));
        }
        bytes.extend_from_slice(&tail);
        let got = decode_in_chunks(&bytes, &cuts);
        prop_assert_eq!(got, expected);

        let mut d = Decoder::default();
        d.decode(&bytes, |_| {});
        prop_assert_eq!(d.stats().frames, frames.len() as u64);
        prop_assert_eq!(d.stats().garbage_bytes, garbage_len as u64);
    }

    #[test]
    fn a_frame_after_any_garbage_is_found(junk in proptest::collection::vec(any::<u8>(), 0..300), payload in proptest::collection::vec(any::<u8>(), 0..40)) {
        // Garbage may hold false preambles with any "length"; each is ruled out by its checksum
        // and the decoder rescans from the byte after it, so the real frame behind is decoded.
        // The one way to lose it is a false candidate whose 8-bit checksum happens to match
        // (1 in 256): such a case decodes a frame that was never sent and is set aside here.
        let mut bytes = junk.clone();
        encode(0xFF, 0x32, &payload, &mut bytes).unwrap();
        bytes.extend(std::iter::repeat_n(0x55, 300));
        let mut d = Decoder::new(254);
        let mut frames = Vec::new();
        d.decode(&bytes, |f| frames.push((f.mid, f.payload.to_vec())));
        let real = (0x32, payload);
        prop_assume!(frames.iter().all(|f| *f == real));
        prop_assert_eq!(frames.last(), Some(&real));
    }

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..4096)) {
        let mut d = Decoder::new(MAX_PAYLOAD);
        let mut n = 0u64;
        d.decode(&bytes, |f| { n += 1; assert!(f.payload.len() <= MAX_PAYLOAD); });
        prop_assert_eq!(d.stats().frames, n);
        let _ = freehand_xbus::mtdata2::decode(&bytes);
    }
}
