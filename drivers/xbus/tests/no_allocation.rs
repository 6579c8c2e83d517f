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

/// Link events as recorded, to be replayed.
#[derive(Default)]
struct Recorded(Vec<(u8, u64, Vec<u8>, u32)>);

impl freehand_xbus::LinkObserver for Recorded {
    fn observe(&mut self, event: &freehand_xbus::LinkEvent<'_>) {
        use freehand_xbus::LinkEvent::*;
        let at = event.at().as_nanos();
        self.0.push(match *event {
            Opened { baud, .. } => (0, at, Vec::new(), baud),
            Received { bytes, .. } => (1, at, bytes.to_vec(), 0),
            Sent { .. } => (2, at, Vec::new(), 0),
            Timer { .. } => (3, at, Vec::new(), 0),
            Closed { .. } => (4, at, Vec::new(), 0),
        });
    }
}

#[test]
fn a_measuring_session_allocates_nothing() {
    use freehand_clock::HostTime;
    use freehand_xbus::emulator::{
        DeviceSpec, LineFaults, LinkTiming, ProbeWobble, VirtualLink, VirtualMt9b,
    };
    use freehand_xbus::{Event, LinkEvent, Session, SessionConfig};
    // The emulated MT9-B's link, recorded over 8 s (a line fault now and then: checksum errors
    // and lost bytes on the measured path too).
    let at = HostTime::from_nanos(1_000_000_000);
    let mut device = VirtualMt9b::new(DeviceSpec::default(), Box::new(ProbeWobble::default()), at);
    device.power_on(at);
    let mut recorded = Recorded::default();
    let mut link = VirtualLink::open(
        device,
        Session::new(SessionConfig::default()),
        LineFaults::new(2e-4, 2e-4, 3),
        LinkTiming::coarse(),
        at,
        1,
        &mut recorded,
    );
    link.run_until(
        at + std::time::Duration::from_secs(8),
        &mut recorded,
        |_| {},
    );
    // Replayed into a fresh session: the handshake and the first 2 s warm it up, the rest is
    // counted.
    let mut session = Session::new(SessionConfig::default());
    let warm = at.as_nanos() + 2_000_000_000;
    let samples = std::cell::Cell::new(0u64);
    let mut out = Vec::with_capacity(256);
    let mut apply = |session: &mut Session,
                     &(kind, t, ref bytes, baud): &(u8, u64, Vec<u8>, u32)| {
        let at = HostTime::from_nanos(t);
        match kind {
            0 => session.handle(&LinkEvent::Opened { at, baud }),
            1 => session.handle(&LinkEvent::Received { at, bytes }),
            3 => session.handle(&LinkEvent::Timer { at }),
            4 => session.handle(&LinkEvent::Closed {
                at,
                reason: "closed",
            }),
            _ => {}
        }
        out.clear();
        session.poll_transmit(&mut out);
        while let Some(e) = session.poll_event() {
            if let Event::Sample(_) = e {
                samples.set(samples.get() + 1);
            }
        }
    };
    let split = recorded.0.iter().position(|e| e.1 >= warm).unwrap();
    for e in &recorded.0[..split] {
        apply(&mut session, e);
    }
    assert!(session.is_measuring());
    let before = samples.get();
    let info = allocation_counter::measure(|| {
        for e in &recorded.0[split..] {
            apply(&mut session, e);
        }
    });
    let s = session.stats();
    let measured = samples.get() - before;
    assert!(measured > 500, "{measured} samples measured");
    assert!(
        s.decoder.checksum_errors > 0,
        "the faults reached the measured path: {s:?}"
    );
    assert_eq!(
        info.count_total, 0,
        "the measuring session allocated: {info:?}"
    );
}
