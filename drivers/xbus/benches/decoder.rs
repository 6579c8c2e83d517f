//! Decoder throughput on a 10 MB stream of realistic MT data messages with 1% garbage, and, side
//! by side on the same MTData2 bytes, the `xsens-mti` crate's decoder.
//!
//! Run: `cargo bench -p freehand-xbus --bench decoder`. Results: BENCHMARKS.md.

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use freehand_xbus::data::{CoordinateFrame, DataPacket};
use freehand_xbus::frame::{encode, Decoder};
use freehand_xbus::message::{DataFormat, Message, OutputMode, OutputSettings};
use freehand_xbus::mtdata::MtDataLayout;
use freehand_xbus::mtdata2::{self, id, Mtdata2Writer};
use rand::{Rng, SeedableRng};
use xsens_mti::prelude::{MTData2 as XsMtData2, MessageDecode};

const STREAM_BYTES: usize = 10 << 20;

/// An MTData2 message as an MTi sends it at 100 Hz: counter, fine time, quaternion, acceleration,
/// rate of turn, magnetic field, status word.
fn mtdata2_frame(k: u32, out: &mut Vec<u8>) {
    let mut w = Mtdata2Writer::default();
    let t = k as f64 * 0.01;
    w.raw(id::PACKET_COUNTER, &(k as u16).to_be_bytes())
        .raw(id::SAMPLE_TIME_FINE, &(k * 100).to_be_bytes())
        .values(
            id::QUATERNION,
            CoordinateFrame::Enu,
            DataFormat::Float32,
            &[t.cos(), 0.0, 0.0, t.sin()],
        )
        .values(
            id::ACCELERATION,
            CoordinateFrame::Enu,
            DataFormat::Float32,
            &[0.1, -0.2, 9.81],
        )
        .values(
            id::RATE_OF_TURN,
            CoordinateFrame::Enu,
            DataFormat::Float32,
            &[0.01, 0.02, 0.03],
        )
        .values(
            id::MAGNETIC_FIELD,
            CoordinateFrame::Enu,
            DataFormat::Float32,
            &[0.4, 0.1, -0.8],
        )
        .raw(id::STATUS_WORD, &3u32.to_be_bytes());
    encode(0xFF, 0x36, &w.payload, out).unwrap();
}

/// The MT9-B's MTData: calibrated data and quaternion with the sample counter.
fn mtdata_layout() -> MtDataLayout {
    MtDataLayout::new(
        OutputMode(OutputMode::CALIBRATED | OutputMode::ORIENTATION),
        OutputSettings(OutputSettings::SAMPLE_COUNTER),
    )
}

fn mtdata_frame(k: u32, layout: &MtDataLayout, out: &mut Vec<u8>) {
    let t = k as f64 * 0.01;
    let p = DataPacket {
        packet_counter: Some(k as u16),
        quaternion: Some([t.cos(), 0.0, t.sin(), 0.0]),
        acceleration: Some([0.1, -0.2, 9.81]),
        rate_of_turn: Some([0.01, 0.02, 0.03]),
        magnetic_field: Some([0.4, 0.1, -0.8]),
        ..Default::default()
    };
    let mut payload = Vec::new();
    layout.encode(&p, &mut payload);
    Message::MtData(&payload).encode(out).unwrap();
}

/// 10 MB of frames from `make`, with 1% of the bytes garbage between frames.
fn stream(mut make: impl FnMut(u32, &mut Vec<u8>)) -> (Vec<u8>, u64) {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(42);
    let mut out = Vec::with_capacity(STREAM_BYTES + 1024);
    let mut frames = 0;
    let mut k = 0;
    while out.len() < STREAM_BYTES {
        let start = out.len();
        make(k, &mut out);
        k += 1;
        frames += 1;
        let frame_len = out.len() - start;
        // About one garbage byte per 99 frame bytes, never a preamble.
        let junk = (frame_len as f64 / 99.0 * rng.gen_range(0.0..2.0)).round() as usize;
        for _ in 0..junk {
            out.push(rng.gen_range(0..0xFA));
        }
    }
    (out, frames)
}

fn ours_frames(bytes: &[u8]) -> u64 {
    let mut d = Decoder::default();
    let mut n = 0u64;
    for chunk in bytes.chunks(4096) {
        d.decode(chunk, |f| {
            black_box(f.payload);
            n += 1;
        });
    }
    n
}

fn ours_mtdata2_items(bytes: &[u8]) -> u64 {
    let mut d = Decoder::default();
    let mut n = 0u64;
    for chunk in bytes.chunks(4096) {
        d.decode(chunk, |f| {
            let p = mtdata2::decode(f.payload);
            n += p.packet_counter.is_some() as u64;
            black_box(p);
        });
    }
    n
}

fn ours_mtdata_items(bytes: &[u8], layout: &MtDataLayout) -> u64 {
    let mut d = Decoder::default();
    let mut n = 0u64;
    for chunk in bytes.chunks(4096) {
        d.decode(chunk, |f| {
            if let Ok(p) = layout.decode(f.payload) {
                n += p.packet_counter.is_some() as u64;
                black_box(p);
            }
        });
    }
    n
}

fn xsens_frames(bytes: &[u8], items: bool) -> u64 {
    let mut buf = vec![0u8; 4096];
    let mut d = xsens_mti::decoder::Decoder::new(&mut buf[..]).unwrap();
    let mut n = 0u64;
    for &b in bytes {
        if let Ok(Some(frame)) = d.decode(b) {
            if items {
                if let Ok(msg) = XsMtData2::decode(&frame) {
                    for item in msg.into_iter().map_while(Result::ok) {
                        black_box((item.data_id(), item.payload()));
                        n += 1;
                    }
                }
            } else {
                n += 1;
            }
        }
    }
    n
}

fn bench(c: &mut Criterion) {
    let (mt2, mt2_frames) = stream(mtdata2_frame);
    let layout = mtdata_layout();
    let (mt1, mt1_frames) = stream(|k, out| mtdata_frame(k, &layout, out));
    // Sanity: every frame is found (garbage has no preamble).
    assert_eq!(ours_mtdata2_items(&mt2), mt2_frames);
    assert_eq!(ours_mtdata_items(&mt1, &layout), mt1_frames);
    eprintln!(
        "MTData2 stream: {} bytes, {} frames; xsens-mti finds {} frames",
        mt2.len(),
        mt2_frames,
        xsens_frames(&mt2, false)
    );

    let mut g = c.benchmark_group("decode-10MB");
    g.sample_size(20);
    g.throughput(Throughput::Bytes(mt2.len() as u64));
    g.bench_function(BenchmarkId::new("freehand", "mtdata2-frames"), |b| {
        b.iter(|| ours_frames(black_box(&mt2)))
    });
    g.bench_function(BenchmarkId::new("freehand", "mtdata2-frames+items"), |b| {
        b.iter(|| ours_mtdata2_items(black_box(&mt2)))
    });
    g.bench_function(BenchmarkId::new("xsens-mti", "mtdata2-frames"), |b| {
        b.iter(|| xsens_frames(black_box(&mt2), false))
    });
    g.bench_function(BenchmarkId::new("xsens-mti", "mtdata2-frames+items"), |b| {
        b.iter(|| xsens_frames(black_box(&mt2), true))
    });
    g.throughput(Throughput::Bytes(mt1.len() as u64));
    g.bench_function(BenchmarkId::new("freehand", "mtdata-frames+items"), |b| {
        b.iter(|| ours_mtdata_items(black_box(&mt1), &layout))
    });
    g.finish();
    eprintln!("frames per stream: MTData2 {mt2_frames}, MTData {mt1_frames} (divide by the time for samples/s)");
}

criterion_group!(benches, bench);
criterion_main!(benches);
