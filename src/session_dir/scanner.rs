//! A session as a commercial scanner's recording looks through PLUS (docs/sequence-files.md,
//! "B-mode video as a scanner records it"): the envelope scan-converted into a larger black
//! canvas at the scanner's square pixels, log-compressed with gain, burnt-in annotations (a
//! header, a frame clock that changes every frame, a depth ruler, an orientation marker), at a
//! lower frame rate, each frame stamped when the host "received" it (zero-mean jitter) and
//! filtered as PLUS filters (`Timestamp` against `UnfilteredTimestamp`); and the tracker as
//! PLUS's separate tracker buffer: a tracker-only sequence with `ProbeToTracker`,
//! `ReferenceToTracker` (a reference marker 1.3 m from the camera, itself tracked with noise)
//! and a `StylusToTracker` never seen, occlusions marked INVALID, stamps jittered and
//! filtered. What a user tests freehand's line detection and temporal calibration on before a
//! real recording.

use super::bmode::SessionEnvelopes;
use super::export::ExportError;
use super::SessionDir;
use crate::capture::sequence::{
    plus_filtered_timestamps, Element, ImageGeometry, ImageOrientation, Sequence, SequenceFrame,
};
use crate::capture::tracker;
use crate::signal::{log_level, EnvelopeConfig, EnvelopeGeometry};
use nalgebra::{Isometry3, Matrix4, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use std::path::Path;

/// How the simulated scanner records.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ScannerSettings {
    /// Canvas columns and rows (the grabbed video's size).
    pub canvas: [usize; 2],
    pub gain_db: f64,
    pub dynamic_range_db: f64,
    /// Frames per second; the session's rate divided by a whole number. `None`: the session's.
    pub frame_rate_hz: Option<f64>,
    /// Standard deviation of the host's receive stamps about the frames' true times, ms.
    pub jitter_ms: f64,
    pub tracker_jitter_ms: f64,
    /// Burn the annotations in.
    pub overlay: bool,
    /// The seed of the jitter and the occlusions.
    pub seed: u64,
}

impl Default for ScannerSettings {
    fn default() -> Self {
        ScannerSettings {
            canvas: [820, 616],
            gain_db: 0.0,
            dynamic_range_db: 60.0,
            frame_rate_hz: None,
            jitter_ms: 3.0,
            tracker_jitter_ms: 1.0,
            overlay: true,
            seed: 1,
        }
    }
}

/// What the export wrote.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ScannerSummary {
    pub frames: usize,
    pub session_frames: usize,
    pub frame_rate_hz: f64,
    /// The canvas's square pixel, mm.
    pub pixel_mm: f64,
    /// Where the scan is on the canvas: first column, first row, columns, rows.
    pub scan_area: [usize; 4],
    pub tracker_samples: usize,
}

/// Rows above the scan (the header's annotations) and below it (the clock).
const HEADER_ROWS: usize = 56;
const FOOTER_ROWS: usize = 28;
/// Columns either side of the scan at least (the ruler and the marker).
const SIDE_COLUMNS: usize = 48;
/// Where the reference marker is in the optical tracker's frame.
fn reference_to_tracker() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(-85.0, 42.0, -1320.0),
        UnitQuaternion::from_scaled_axis(
            Vector3::new(0.3, 1.0, 0.2).normalize() * 25f64.to_radians(),
        ),
    )
}
/// The reference marker's own tracking noise (per axis, mm).
const REFERENCE_NOISE_MM: f64 = 0.05;
/// A tracker sample starts an occlusion of the probe (2–6 samples) with this probability.
const OCCLUSION_PROBABILITY: f64 = 0.01;

/// The scan conversion of one envelope geometry onto the canvas: per canvas column of the scan
/// the two envelope vectors and the weight of the second, per row the two samples likewise.
struct ScanConversion {
    canvas: [usize; 2],
    x0: usize,
    y0: usize,
    columns: Vec<(usize, usize, f32)>,
    rows: Vec<(usize, usize, f32)>,
    pixel_mm: f64,
}

impl ScanConversion {
    fn new(g: &EnvelopeGeometry, canvas: [usize; 2]) -> Result<ScanConversion, ExportError> {
        let (nv, ns) = (g.vectors as usize, g.samples as usize);
        let width_mm = nv as f64 * g.vector_pitch_mm;
        let depth_mm = ns as f64 * g.axial_spacing_mm;
        let [cw, ch] = canvas;
        if cw <= 2 * SIDE_COLUMNS + 8 || ch <= HEADER_ROWS + FOOTER_ROWS + 8 {
            return Err(ExportError::Settings(format!(
                "canvas {cw} × {ch} is too small: at least {} × {} (the annotations' margins)",
                2 * SIDE_COLUMNS + 9,
                HEADER_ROWS + FOOTER_ROWS + 9
            )));
        }
        let pixel_mm = (depth_mm / (ch - HEADER_ROWS - FOOTER_ROWS) as f64)
            .max(width_mm / (cw - 2 * SIDE_COLUMNS) as f64);
        let (w, h) = (
            (width_mm / pixel_mm).floor() as usize,
            (depth_mm / pixel_mm).floor() as usize,
        );
        let weights = |pos: f64, n: usize| {
            let p = pos.clamp(0.0, (n - 1) as f64);
            let a = (p.floor() as usize).min(n.saturating_sub(2));
            let b = (a + 1).min(n - 1);
            (a, b, (p - a as f64) as f32)
        };
        // Vector v is centred at (v + ½) pitches; sample s at s axial spacings.
        let columns = (0..w)
            .map(|c| weights((c as f64 + 0.5) * pixel_mm / g.vector_pitch_mm - 0.5, nv))
            .collect();
        let rows = (0..h)
            .map(|r| weights(r as f64 * pixel_mm / g.axial_spacing_mm, ns))
            .collect();
        Ok(ScanConversion {
            canvas,
            x0: (cw - w) / 2,
            y0: HEADER_ROWS,
            columns,
            rows,
            pixel_mm,
        })
    }

    /// The envelope `data` (vector after vector, `ns` samples each) into the canvas (column
    /// after column), log-compressed; the rest of the canvas black.
    fn convert(&self, data: &[f32], ns: usize, level: impl Fn(f32) -> f32, out: &mut [f32]) {
        let ch = self.canvas[1];
        out.fill(0.0);
        for (c, &(a, b, wv)) in self.columns.iter().enumerate() {
            let (va, vb) = (&data[a * ns..(a + 1) * ns], &data[b * ns..(b + 1) * ns]);
            let col = &mut out[(self.x0 + c) * ch + self.y0..];
            for (px, &(s, t, ws)) in col.iter_mut().zip(&self.rows) {
                let left = va[s] + (va[t] - va[s]) * ws;
                let right = vb[s] + (vb[t] - vb[s]) * ws;
                *px = level(left + (right - left) * wv);
            }
        }
    }

    fn scan_area(&self) -> [usize; 4] {
        [self.x0, self.y0, self.columns.len(), self.rows.len()]
    }
}

/// Text in the 8 × 8 font, top-left corner at (x, y), into a column-major canvas.
fn draw_text(out: &mut [f32], canvas: [usize; 2], x: usize, y: usize, text: &str, value: f32) {
    let [cw, ch] = canvas;
    for (px, py) in crate::glyphs::text_pixels(text).map(|(dx, dy)| (x + dx, y + dy)) {
        if px < cw && py < ch {
            out[px * ch + py] = value;
        }
    }
}

fn fill_box(out: &mut [f32], canvas: [usize; 2], x: usize, y: usize, w: usize, h: usize) {
    let [cw, ch] = canvas;
    for px in x..(x + w).min(cw) {
        for py in y..(y + h).min(ch) {
            out[px * ch + py] = 255.0;
        }
    }
}

/// The annotations that do not change: header, depth ruler (a tick every 5 mm, numbers every
/// 10), orientation marker.
fn draw_static(
    out: &mut [f32],
    sc: &ScanConversion,
    settings: &ScannerSettings,
    g: &EnvelopeGeometry,
    rate: f64,
) {
    let c = sc.canvas;
    let depth_mm = sc.rows.len() as f64 * sc.pixel_mm;
    draw_text(
        out,
        c,
        12,
        10,
        &format!("FREEHAND SCANNER SIM  L{}  D {:.0} MM", g.vectors, depth_mm),
        255.0,
    );
    draw_text(
        out,
        c,
        12,
        26,
        &format!(
            "GAIN {:+.0} DB  DR {:.0} DB  {:.1} FPS",
            settings.gain_db, settings.dynamic_range_db, rate
        ),
        200.0,
    );
    let ruler = sc.x0 + sc.columns.len() + 6;
    let mut mm = 0.0;
    while mm <= depth_mm {
        let y = sc.y0 + (mm / sc.pixel_mm).round() as usize;
        let long = (mm as usize) % 10 == 0;
        fill_box(out, c, ruler, y, if long { 8 } else { 4 }, 1);
        if long && mm > 0.0 {
            draw_text(
                out,
                c,
                ruler + 10,
                y.saturating_sub(4),
                &format!("{mm:.0}"),
                200.0,
            );
        }
        mm += 5.0;
    }
    fill_box(out, c, sc.x0.saturating_sub(16), sc.y0, 8, 8);
}

/// Exports the session as the scanner's video (8-bit, `MFA`, square pixels; no transforms, as a
/// PLUS video buffer) and, with `tracker_out`, the tracker's buffer.
pub fn export_scanner(
    dir: &SessionDir,
    video_out: &Path,
    tracker_out: Option<&Path>,
    compress: bool,
    settings: &ScannerSettings,
) -> Result<ScannerSummary, ExportError> {
    let mut envelopes = SessionEnvelopes::open(dir, &EnvelopeConfig::default())?;
    let g = envelopes.geometry();
    let sc = ScanConversion::new(&g, settings.canvas)?;
    let [cw, ch] = settings.canvas;
    let image = ImageGeometry {
        width: cw,
        height: ch,
        element: Element::U8,
        spacing: [sc.pixel_mm, sc.pixel_mm, 1.0],
        orientation: ImageOrientation::parse("MFA").expect("MFA"),
    };
    let mut video = Sequence::new(video_out, Some(image));
    let mut rng = rand_pcg::Pcg64::seed_from_u64(settings.seed);
    let jitter = Normal::new(0.0, settings.jitter_ms.max(0.0) * 1e-3).expect("sd ≥ 0");
    let gain = 10f32.powf(settings.gain_db as f32 / 20.0);
    let (full_scale, range) = (g.full_scale, settings.dynamic_range_db as f32);
    let level = |a: f32| (log_level(a * gain, full_scale, range) * 255.0).round();
    let ns = g.samples as usize;

    let mut canvas = vec![0.0f32; cw * ch];
    let mut background = vec![f32::NAN; cw * ch];
    let (mut first_t, mut every) = (None::<f64>, None::<usize>);
    let mut rate = 0.0;
    let (mut times, mut numbers, mut kept) = (Vec::new(), Vec::new(), Vec::new());
    let mut j = 0usize;
    while let Some(frame) = envelopes.next() {
        let frame = frame?;
        let t = frame.committed.as_nanos() as f64 * 1e-9;
        if j == 1 {
            let session_rate = 1.0 / (t - first_t.expect("frame 0"));
            let n = match settings.frame_rate_hz {
                None => 1,
                Some(r) => {
                    let n = (session_rate / r).round().max(1.0) as usize;
                    if ((session_rate / n as f64) - r).abs() > 0.01 * r {
                        return Err(ExportError::Settings(format!(
                            "--frame-rate {r}: the session's {session_rate:.2} frames/s divide into {}, … frames/s",
                            (1..=6)
                                .map(|k| format!("{:.2}", session_rate / k as f64))
                                .collect::<Vec<_>>()
                                .join(", ")
                        )));
                    }
                    n
                }
            };
            every = Some(n);
            rate = session_rate / n as f64;
        }
        if j == 0 {
            first_t = Some(t);
        }
        // Frame 0 is always kept; the decimation is known from frame 1.
        let keep = j == 0 || every.is_some_and(|n| j % n == 0);
        if keep {
            sc.convert(&frame.data, ns, level, &mut canvas);
            kept.push(j);
            times.push(t + jitter.sample(&mut rng));
            numbers.push(kept.len() as f64 - 1.0);
            if settings.overlay {
                // The clock; the static annotations are drawn over every frame at the end,
                // once the rate they print is known.
                let k = kept.len() - 1;
                draw_text(
                    &mut canvas,
                    settings.canvas,
                    cw.saturating_sub(220),
                    ch - 18,
                    &format!("{k:05}  T {:08.3} S", t - first_t.unwrap_or(t)),
                    255.0,
                );
            }
            let mut f = SequenceFrame::default();
            f.set("FrameNumber", (kept.len() - 1).to_string());
            f.set("ImageStatus", "OK");
            video.push_frame(f, Some(&canvas));
        }
        j += 1;
    }
    if kept.is_empty() {
        return Err(ExportError::Settings(format!(
            "{}: the session has no frames",
            dir.rf_capture().display()
        )));
    }
    if every.is_none() {
        rate = settings.frame_rate_hz.unwrap_or(0.0);
    }
    if settings.overlay {
        // The static annotations, drawn over the frames already written.
        draw_static(&mut background, &sc, settings, &g, rate);
        let (w, h) = (cw, ch);
        for k in 0..kept.len() {
            let frame = &mut video.pixels[k * w * h..(k + 1) * w * h];
            for (col, pixels) in background.chunks_exact(h).enumerate() {
                for (row, &v) in pixels.iter().enumerate() {
                    if !v.is_nan() {
                        frame[row * w + col] = v as u8;
                    }
                }
            }
        }
    }
    stamp(&mut video, &numbers, &times);
    video.write(video_out, compress)?;

    let mut tracker_samples = 0;
    if let Some(out) = tracker_out {
        tracker_samples = export_tracker_buffer(dir, out, compress, settings, &mut rng)?;
    }
    Ok(ScannerSummary {
        frames: kept.len(),
        session_frames: j,
        frame_rate_hz: rate,
        pixel_mm: sc.pixel_mm,
        scan_area: sc.scan_area(),
        tracker_samples,
    })
}

/// Every frame's `UnfilteredTimestamp` (the host's receive stamp) and `Timestamp` filtered from
/// them over the frame numbers, as PLUS does.
fn stamp(seq: &mut Sequence, frame_numbers: &[f64], unfiltered: &[f64]) {
    let filtered = plus_filtered_timestamps(frame_numbers, unfiltered);
    for ((f, t), raw) in seq.frames.iter_mut().zip(&filtered).zip(unfiltered) {
        f.set("Timestamp", format!("{t:.6}"));
        f.set("UnfilteredTimestamp", format!("{raw:.6}"));
    }
}

/// The tracker's buffer as PLUS records it; returns the samples written.
fn export_tracker_buffer(
    dir: &SessionDir,
    out: &Path,
    compress: bool,
    settings: &ScannerSettings,
    rng: &mut rand_pcg::Pcg64,
) -> Result<usize, ExportError> {
    let (samples, _damaged) = tracker::read_all(&dir.tracker_capture())?;
    let jitter = Normal::new(0.0, settings.tracker_jitter_ms.max(0.0) * 1e-3).expect("sd ≥ 0");
    let noise = Normal::new(0.0, REFERENCE_NOISE_MM).expect("sd > 0");
    let reference = reference_to_tracker();
    let mut seq = Sequence::new(out, None);
    let (mut times, mut numbers) = (Vec::new(), Vec::new());
    let mut occluded = 0usize;
    for (i, s) in samples.iter().enumerate() {
        let reference_seen = Isometry3::from_parts(
            Translation3::from(
                reference.translation.vector + Vector3::from_fn(|_, _| noise.sample(rng)),
            ),
            reference.rotation,
        );
        if occluded == 0 && rng.gen_bool(OCCLUSION_PROBABILITY) {
            occluded = rng.gen_range(2..=6);
        }
        let probe = (occluded == 0).then(|| (reference_seen * s.pose).to_homogeneous());
        occluded = occluded.saturating_sub(1);
        let mut f = SequenceFrame::default();
        f.set("FrameNumber", i.to_string());
        f.set("ImageStatus", "INVALID");
        f.set_transform("ProbeToTracker", probe.as_ref());
        f.set_transform("ReferenceToTracker", Some(&reference_seen.to_homogeneous()));
        f.set_transform("StylusToTracker", None::<&Matrix4<f64>>);
        seq.push_frame(f, None);
        times.push(s.at.as_nanos() as f64 * 1e-9 + jitter.sample(rng));
        numbers.push(i as f64);
    }
    stamp(&mut seq, &numbers, &times);
    seq.write(out, compress)?;
    Ok(samples.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geometry() -> EnvelopeGeometry {
        EnvelopeGeometry {
            vectors: 32,
            samples: 325,
            vector_pitch_mm: 0.3,
            axial_spacing_mm: 0.0924,
            decimation: 8,
            log_compressed: false,
            full_scale: 1000.0,
        }
    }

    #[test]
    fn scan_conversion_places_the_scan_at_square_pixels_inside_the_canvas() {
        let g = geometry();
        let sc = ScanConversion::new(&g, [820, 616]).unwrap();
        let [x0, y0, w, h] = sc.scan_area();
        // 30 mm of depth into the rows between the header and the footer.
        assert!((sc.pixel_mm - 325.0 * 0.0924 / (616 - 84) as f64).abs() < 1e-12);
        assert_eq!(
            (y0, h),
            (HEADER_ROWS, (325.0 * 0.0924 / sc.pixel_mm) as usize)
        );
        assert_eq!(w, (9.6 / sc.pixel_mm) as usize);
        assert_eq!(x0, (820 - w) / 2);
        // A bright sample at 18 mm on every vector lands on the row 18 mm below the face.
        let mut data = vec![1.0f32; 32 * 325];
        let s = (18.0f64 / 0.0924).round() as usize;
        for v in 0..32 {
            data[v * 325 + s] = 1000.0;
        }
        let mut out = vec![0.0; 820 * 616];
        sc.convert(&data, 325, |a| a, &mut out);
        let column = &out[(x0 + w / 2) * 616..(x0 + w / 2 + 1) * 616];
        let brightest = (0..616)
            .max_by(|&a, &b| column[a].total_cmp(&column[b]))
            .unwrap();
        let depth = (brightest - y0) as f64 * sc.pixel_mm;
        assert!((depth - s as f64 * 0.0924).abs() <= sc.pixel_mm, "{depth}");
        // Outside the scan: black.
        assert_eq!(out[10 * 616 + 300], 0.0);
        assert!(ScanConversion::new(&g, [100, 616]).is_err());
    }
}
