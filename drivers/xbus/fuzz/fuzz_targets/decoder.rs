//! Feeds arbitrary bytes, in arbitrary chunks, through the frame decoder, the message parser,
//! both data decoders and the session: none may panic.
#![no_main]

use freehand_xbus::frame::Decoder;
use freehand_xbus::message::{Message, OutputMode, OutputSettings};
use freehand_xbus::mtdata::MtDataLayout;
use freehand_xbus::session::{LinkEvent, Session, SessionConfig};
use freehand_clock::HostTime;
use freehand_xbus::mtdata2;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if data.is_empty() {
        return;
    }
    // The first byte chooses the chunk size, the second the MTData layout.
    let chunk = 1 + data[0] as usize;
    let layout = MtDataLayout::new(OutputMode(data.get(1).copied().unwrap_or(0) as u16 * 0x41), OutputSettings(data[0] as u32 * 0x0101));
    let mut decoder = Decoder::default();
    let mut session = Session::new(SessionConfig::default());
    session.handle(&LinkEvent::Opened { at: HostTime::from_nanos(0), baud: 115_200 });
    for (i, piece) in data.chunks(chunk).enumerate() {
        decoder.decode(piece, |frame| {
            assert!(frame.payload.len() <= freehand_xbus::frame::MAX_PAYLOAD);
            match Message::parse(&frame) {
                Message::MtData(p) => {
                    let _ = layout.decode(p).map(|packet| packet.orientation());
                }
                Message::MtData2(p) => {
                    let _ = mtdata2::decode(p).orientation();
                }
                _ => {}
            }
        });
        session.handle(&LinkEvent::Received { at: HostTime::from_nanos(i as u64 * 1_000_000), bytes: piece });
        while session.poll_event().is_some() {}
    }
});
