//! The paper's Figure 6 for one sweep: the elevational offset at the frame centre (top) and the
//! tilt (bottom) accumulated over the frames, one trace per reconstruction (the truth first),
//! with a legend. One layout of marks (lines and text), drawn two ways: as SVG text, and as an
//! RGB raster for PNG with the 8 × 8 bitmap font of [`crate::glyphs`] (no font file, no graphics
//! library).

/// One reconstruction's per-frame series.
pub struct Trace<'a> {
    pub name: &'a str,
    pub elevation_mm: &'a [f64],
    pub tilt_deg: &'a [f64],
}

/// Trace colours, in order (the truth black).
const COLOURS: [[u8; 3]; 8] = [
    [0, 0, 0],
    [0xd6, 0x27, 0x28],
    [0x1f, 0x77, 0xb4],
    [0x2c, 0xa0, 0x2c],
    [0xff, 0x7f, 0x0e],
    [0x94, 0x67, 0xbd],
    [0x8c, 0x56, 0x4b],
    [0xe3, 0x77, 0xc2],
];

const GREY: [u8; 3] = [128, 128, 128];

/// The raster's pixels per layout unit (the SVG's pixel).
const RASTER_SCALE: f64 = 2.0;

/// What the figure is made of, in layout units (y down).
enum Mark {
    Line {
        points: Vec<(f64, f64)>,
        colour: [u8; 3],
        width: f64,
    },
    /// Text whose baseline starts (or, `end`, ends) at (x, y).
    Text {
        x: f64,
        y: f64,
        text: String,
        size: f64,
        end: bool,
    },
}

/// A laid-out figure: its size and marks, drawn on white.
struct Figure {
    width: f64,
    height: f64,
    marks: Vec<Mark>,
}

/// The figure as SVG.
pub fn elevation_tilt_svg(title: &str, traces: &[Trace<'_>]) -> String {
    layout(title, traces).svg()
}

/// The figure as an RGB raster (row after row, 3 bytes a pixel): width, height, pixels.
pub fn elevation_tilt_rgb(title: &str, traces: &[Trace<'_>]) -> (usize, usize, Vec<u8>) {
    layout(title, traces).raster(RASTER_SCALE)
}

/// The two panels of `traces` under `title`.
fn layout(title: &str, traces: &[Trace<'_>]) -> Figure {
    let (w, h, pad, legend) = (760.0, 260.0, 44.0, 220.0);
    let text = |x: f64, y: f64, text: &str, end: bool| Mark::Text {
        x,
        y,
        text: text.to_string(),
        size: 12.0,
        end,
    };
    let mut marks = vec![Mark::Text {
        x: pad,
        y: 16.0,
        text: title.to_string(),
        size: 14.0,
        end: false,
    }];
    let frames = traces
        .iter()
        .map(|t| t.elevation_mm.len())
        .max()
        .unwrap_or(0);
    for (panel, label) in [
        "elevational offset at the frame centre (mm)",
        "tilt (degrees)",
    ]
    .into_iter()
    .enumerate()
    {
        let top = 24.0 + panel as f64 * h;
        let (lo, hi) = traces
            .iter()
            .flat_map(|t| series(t, panel).iter().copied())
            .filter(|v| v.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, u), v| {
                (l.min(v), u.max(v))
            });
        // No finite value, or all equal: a unit range about it.
        let (lo, hi) = if lo.is_finite() && hi - lo > 1e-9 {
            (lo, hi)
        } else {
            let c = if lo.is_finite() { lo } else { 0.0 };
            (c - 1.0, c + 1.0)
        };
        let n = frames.max(2) as f64 - 1.0;
        let xy = |i: usize, v: f64| {
            (
                pad + (w - 2.0 * pad) * i as f64 / n,
                top + h - pad - (h - 2.0 * pad) * (v - lo) / (hi - lo),
            )
        };
        // Axes, the range and the labels.
        let (x0, y0) = xy(0, lo);
        let (x1, y1) = xy(frames.max(2) - 1, hi);
        marks.push(Mark::Line {
            points: vec![(x0, y1), (x0, y0), (x1, y0)],
            colour: GREY,
            width: 1.0,
        });
        marks.push(text(pad, top + 14.0, label, false));
        marks.push(text(2.0, y1 + 4.0, &format!("{hi:.2}"), false));
        marks.push(text(2.0, y0 + 4.0, &format!("{lo:.2}"), false));
        marks.push(text(w / 2.0, top + h - 10.0, "frame", false));
        marks.push(text(
            x1,
            top + h - 10.0,
            &frames.saturating_sub(1).to_string(),
            true,
        ));
        for (k, t) in traces.iter().enumerate() {
            marks.push(Mark::Line {
                points: series(t, panel)
                    .iter()
                    .enumerate()
                    .filter(|(_, v)| v.is_finite())
                    .map(|(i, &v)| xy(i, v))
                    .collect(),
                colour: COLOURS[k % COLOURS.len()],
                width: 1.5,
            });
        }
    }
    for (k, t) in traces.iter().enumerate() {
        let y = 44.0 + 18.0 * k as f64;
        marks.push(Mark::Line {
            points: vec![(w, y), (w + 20.0, y)],
            colour: COLOURS[k % COLOURS.len()],
            width: 2.0,
        });
        marks.push(text(w + 26.0, y + 4.0, t.name, false));
    }
    Figure {
        width: w + legend,
        height: 2.0 * h + 24.0,
        marks,
    }
}

fn series<'a>(t: &Trace<'a>, panel: usize) -> &'a [f64] {
    if panel == 0 {
        t.elevation_mm
    } else {
        t.tilt_deg
    }
}

impl Figure {
    fn svg(&self) -> String {
        let mut svg = format!(
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{}" height="{}" font-family="sans-serif" font-size="12">"#,
            self.width, self.height
        );
        svg += r#"<rect width="100%" height="100%" fill="white"/>"#;
        for mark in &self.marks {
            match mark {
                Mark::Line {
                    points,
                    colour: [r, g, b],
                    width,
                } => {
                    let points: Vec<String> = points
                        .iter()
                        .map(|(x, y)| format!("{x:.1},{y:.1}"))
                        .collect();
                    svg += &format!(
                        r##"<polyline fill="none" stroke="#{r:02x}{g:02x}{b:02x}" stroke-width="{width}" points="{}"/>"##,
                        points.join(" ")
                    );
                }
                Mark::Text {
                    x,
                    y,
                    text,
                    size,
                    end,
                } => {
                    let anchor = if *end { r#" text-anchor="end""# } else { "" };
                    svg += &format!(
                        r#"<text x="{x:.1}" y="{y:.1}" font-size="{size}"{anchor}>{}</text>"#,
                        escape(text)
                    );
                }
            }
        }
        svg += "</svg>\n";
        svg
    }

    /// Drawn at `scale` pixels per layout unit: lines as round-ended strokes, text in the
    /// 8 × 8 font at the nearest whole magnification of its size.
    fn raster(&self, scale: f64) -> (usize, usize, Vec<u8>) {
        let (width, height) = (
            (self.width * scale).ceil() as usize,
            (self.height * scale).ceil() as usize,
        );
        let mut canvas = Canvas {
            width,
            height,
            pixels: vec![255; 3 * width * height],
        };
        for mark in &self.marks {
            match mark {
                Mark::Line {
                    points,
                    colour,
                    width,
                } => {
                    let radius = 0.5 * width * scale;
                    for pair in points.windows(2) {
                        let (a, b) = (pair[0], pair[1]);
                        canvas.stroke(
                            (a.0 * scale, a.1 * scale),
                            (b.0 * scale, b.1 * scale),
                            radius,
                            *colour,
                        );
                    }
                }
                Mark::Text {
                    x,
                    y,
                    text,
                    size,
                    end,
                } => {
                    // The 8 × 8 glyphs are about as wide as a proportional font's at 1.5×
                    // their height: 12 units of text → 8 units of glyph.
                    let magnification = (size / 12.0 * scale).round().max(1.0) as usize;
                    let advance = 8 * magnification;
                    let left = x * scale
                        - if *end {
                            (advance * text.chars().count()) as f64
                        } else {
                            0.0
                        };
                    // The glyphs' baseline is their seventh row.
                    let top = y * scale - (7 * magnification) as f64;
                    canvas.text(left.round() as i64, top.round() as i64, text, magnification);
                }
            }
        }
        (width, height, canvas.pixels)
    }
}

/// An RGB raster, white where nothing is drawn.
struct Canvas {
    width: usize,
    height: usize,
    pixels: Vec<u8>,
}

impl Canvas {
    fn set(&mut self, x: i64, y: i64, colour: [u8; 3]) {
        if (0..self.width as i64).contains(&x) && (0..self.height as i64).contains(&y) {
            let i = 3 * (y as usize * self.width + x as usize);
            self.pixels[i..i + 3].copy_from_slice(&colour);
        }
    }

    /// The pixels within `radius` of the segment from `a` to `b`.
    fn stroke(&mut self, a: (f64, f64), b: (f64, f64), radius: f64, colour: [u8; 3]) {
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let length_sq = dx * dx + dy * dy;
        let reach = radius.max(0.5);
        let (x0, x1) = (a.0.min(b.0) - reach, a.0.max(b.0) + reach);
        let (y0, y1) = (a.1.min(b.1) - reach, a.1.max(b.1) + reach);
        for y in y0.floor() as i64..=y1.ceil() as i64 {
            for x in x0.floor() as i64..=x1.ceil() as i64 {
                let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                let along = if length_sq > 0.0 {
                    (((px - a.0) * dx + (py - a.1) * dy) / length_sq).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let (cx, cy) = (a.0 + along * dx - px, a.1 + along * dy - py);
                if cx * cx + cy * cy <= reach * reach {
                    self.set(x, y, colour);
                }
            }
        }
    }

    /// `text` in the 8 × 8 font, each glyph pixel `magnification` pixels square, black, its
    /// top-left corner at (x, y).
    fn text(&mut self, x: i64, y: i64, text: &str, magnification: usize) {
        let m = magnification as i64;
        for (gx, gy) in crate::glyphs::text_pixels(text) {
            let (gx, gy) = (x + gx as i64 * m, y + gy as i64 * m);
            for k in 0..m * m {
                self.set(gx + k % m, gy + k / m, [0, 0, 0]);
            }
        }
    }
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn traces<'a>(e: &'a [f64], t: &'a [f64], t2: &'a [f64]) -> [Trace<'a>; 2] {
        [
            Trace {
                name: "truth",
                elevation_mm: e,
                tilt_deg: t,
            },
            Trace {
                name: "corrected",
                elevation_mm: e,
                tilt_deg: t2,
            },
        ]
    }

    #[test]
    fn every_trace_is_drawn_in_both_panels_with_its_legend() {
        let (e, t) = ([0.0, 0.5, 1.0], [0.0, 0.1, 0.3]);
        let svg = elevation_tilt_svg("a <sweep>", &traces(&e, &t, &[0.0, f64::NAN, 0.2]));
        assert_eq!(svg.matches("stroke-width=\"1.5\"").count(), 4);
        assert!(svg.contains(">truth</text>") && svg.contains(">corrected</text>"));
        assert!(svg.contains("a &lt;sweep&gt;"));
        assert!(svg.starts_with("<svg") && svg.ends_with("</svg>\n"));
    }

    #[test]
    fn the_raster_draws_each_trace_in_its_colour_where_the_layout_puts_it() {
        let (e, t) = ([0.0, 0.5, 1.0], [0.0, 0.1, 0.3]);
        // The second trace's tilt differs from the truth's: both colours in the lower panel.
        let (w, h, rgb) = elevation_tilt_rgb("sweep", &traces(&e, &t, &[0.3, 0.2, 0.0]));
        assert_eq!((w, h), (1960, 1088));
        assert_eq!(rgb.len(), 3 * w * h);
        let at = |x: f64, y: f64| {
            let i = 3 * ((y * RASTER_SCALE) as usize * w + (x * RASTER_SCALE) as usize);
            [rgb[i], rgb[i + 1], rgb[i + 2]]
        };
        // The lower panel (top 284, plot from y 284 + 44 to 284 + 216, x from 44 to 716):
        // the truth's tilt starts at its minimum (bottom left), the other trace at its maximum.
        assert_eq!(at(44.5, 284.0 + 216.0), COLOURS[0]);
        assert_eq!(at(44.5, 284.0 + 44.5), COLOURS[1]);
        // Midway along the second segment of the truth's tilt: (0.1 → 0.3) at 3/4 of the width.
        let y = 284.0 + 216.0 - 172.0 * 0.2 / 0.3;
        assert_eq!(at(44.0 + 672.0 * 0.75, y), COLOURS[0]);
        // The legend's text is drawn (black glyph pixels right of its line), white elsewhere.
        let legend = (0..16)
            .flat_map(|dy| (0..40).map(move |dx| (786.0 + dx as f64 / 2.0, 40.0 + dy as f64 / 2.0)))
            .filter(|&(x, y)| at(x, y) == [0, 0, 0])
            .count();
        assert!(
            legend > 20,
            "{legend} black pixels in the legend's first name"
        );
        assert_eq!(at(900.0, 400.0), [255, 255, 255]);
    }
}
