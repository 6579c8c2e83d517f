//! Properties of the Xbus codec: any chunking of the input, and garbage between frames, leave the
//! decoded frames unchanged; random bytes never panic it; nor do frames of every message the
//! session knows, with random and mutated payloads, panic the message parser, the two data
//! decoders (under any output mode and settings) or the session (the fuzz target's property, in
//! CI).

use freehand_clock::HostTime;
use freehand_xbus::frame::{encode, Decoder, MAX_PAYLOAD};
use freehand_xbus::message::{mid, Message, OutputMode, OutputSettings};
use freehand_xbus::mtdata::MtDataLayout;
use freehand_xbus::session::{LinkEvent, Session, SessionConfig};
use proptest::prelude::*;

/// A session the emulated MT9-B has brought to measurement, and the time it is at.
fn measuring_session() -> (Session, u64) {
    use freehand_xbus::emulator::{
        DeviceSpec, LineFaults, LinkTiming, NoObserver, ProbeWobble, VirtualLink, VirtualMt9b,
    };
    let at = HostTime::from_nanos(1_000_000_000);
    let mut device = VirtualMt9b::new(DeviceSpec::default(), Box::new(ProbeWobble::default()), at);
    device.power_on(at);
    let mut link = VirtualLink::open(
        device,
        Session::new(SessionConfig::default()),
        LineFaults::new(0.0, 0.0, 1),
        LinkTiming::coarse(),
        at,
        1,
        &mut NoObserver,
    );
    let until = at + std::time::Duration::from_secs(2);
    link.run_until(until, &mut NoObserver, |_| {});
    assert!(link.session.is_measuring());
    (link.session, until.as_nanos())
}

/// The message ids the parser and the session know, and their replies (id + 1).
fn message_id() -> impl Strategy<Value = u8> {
    let known = vec![
        mid::REQ_DID,
        mid::DEVICE_ID,
        mid::SET_PERIOD,
        mid::REQ_DATA_LENGTH,
        mid::DATA_LENGTH,
        mid::REQ_CONFIGURATION,
        mid::CONFIGURATION,
        mid::GO_TO_MEASUREMENT,
        mid::REQ_FW_REV,
        mid::FIRMWARE_REV,
        mid::SET_BAUDRATE,
        mid::REQ_PRODUCT_CODE,
        mid::PRODUCT_CODE,
        mid::GO_TO_CONFIG,
        mid::MT_DATA,
        mid::REQ_DATA,
        mid::WAKE_UP,
        mid::WAKE_UP_ACK,
        mid::RESET,
        mid::ERROR,
        mid::WARNING,
        mid::SET_OUTPUT_CONFIGURATION,
        mid::SET_OUTPUT_MODE,
        mid::SET_OUTPUT_SETTINGS,
        mid::SET_OUTPUT_SKIP_FACTOR,
        mid::SET_ERROR_MODE,
        mid::SET_OBJECT_ALIGNMENT,
        0x36,
    ];
    let replies: Vec<u8> = known.iter().map(|m| m.wrapping_add(1)).collect();
    prop_oneof![
        3 => proptest::sample::select(known),
        2 => proptest::sample::select(replies),
        1 => any::<u8>(),
    ]
}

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

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn the_parser_data_decoders_and_session_never_panic(
        frames in proptest::collection::vec(
            (message_id(), proptest::collection::vec(any::<u8>(), 0..96)),
            1..24,
        ),
        flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..6),
        cuts in proptest::collection::vec(1usize..64, 0..24),
        mode in any::<u16>(),
        settings in any::<u32>(),
    ) {
        let mut bytes = Vec::new();
        for (id, payload) in &frames {
            encode(0xFF, *id, payload, &mut bytes).unwrap();
        }
        // Mutations of the valid frames: bit flips anywhere, checksums included.
        let len = bytes.len();
        for (at, mask) in &flips {
            bytes[at % len] ^= mask;
        }
        let layout = MtDataLayout::new(OutputMode(mode), OutputSettings(settings));
        let mut decoder = Decoder::new(MAX_PAYLOAD);
        decoder.decode(&bytes, |frame| match Message::parse(&frame) {
            Message::MtData(p) => {
                let _ = layout.decode(p).map(|packet| packet.orientation());
            }
            Message::MtData2(p) => {
                let _ = freehand_xbus::mtdata2::decode(p).orientation();
            }
            _ => {}
        });
        // The session, fed the same bytes in pieces with its timers firing in between: in the
        // handshake (just opened) and while measuring (brought there by the emulated device).
        let (mut session, mut t) = if flips.len() % 2 == 0 {
            let mut s = Session::new(SessionConfig::default());
            s.handle(&LinkEvent::Opened { at: HostTime::from_nanos(1_000_000_000), baud: 115_200 });
            (s, 1_000_000_000u64)
        } else {
            measuring_session()
        };
        let mut at = 0;
        for &c in cuts.iter().chain(std::iter::once(&usize::MAX)) {
            let end = at + c.min(bytes.len() - at);
            t += 7_000_000;
            session.handle(&LinkEvent::Received { at: HostTime::from_nanos(t), bytes: &bytes[at..end] });
            let mut out = Vec::new();
            session.poll_transmit(&mut out);
            if let Some(deadline) = session.poll_timeout() {
                t = t.max(deadline.as_nanos());
                session.handle(&LinkEvent::Timer { at: HostTime::from_nanos(t) });
            }
            while session.poll_event().is_some() {}
            at = end;
            if at == bytes.len() {
                break;
            }
        }
    }
}
