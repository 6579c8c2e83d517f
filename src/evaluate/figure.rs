//! The paper's Figure 6 for one sweep, as SVG: the elevational offset at the frame centre (top)
//! and the tilt (bottom) accumulated over the frames, one trace per reconstruction (the truth
//! first), with a legend. Plain SVG text, written by hand: no font or graphics library.

/// One reconstruction's per-frame series.
pub struct Trace<'a> {
    pub name: &'a str,
    pub elevation_mm: &'a [f64],
    pub tilt_deg: &'a [f64],
}

/// Trace colours, in order (the truth black).
const COLOURS: [&str; 6] = [
    "black", "#d62728", "#1f77b4", "#2ca02c", "#ff7f0e", "#9467bd",
];

/// The two panels of `traces` under `title`.
pub fn elevation_tilt_svg(title: &str, traces: &[Trace<'_>]) -> String {
    let (w, h, pad, legend) = (760.0, 260.0, 44.0, 150.0);
    let mut svg = format!(
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{}" height="{}" font-family="sans-serif" font-size="12">"#,
        w + legend,
        2.0 * h + 24.0
    );
    svg += r#"<rect width="100%" height="100%" fill="white"/>"#;
    svg += &format!(
        r#"<text x="{pad}" y="16" font-size="14">{}</text>"#,
        escape(title)
    );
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
        svg += &format!(
            r#"<polyline fill="none" stroke="gray" points="{x0:.1},{y1:.1} {x0:.1},{y0:.1} {x1:.1},{y0:.1}"/>"#
        );
        svg += &format!(
            r#"<text x="{pad}" y="{:.1}">{label}</text><text x="2" y="{:.1}">{hi:.2}</text><text x="2" y="{:.1}">{lo:.2}</text>"#,
            top + 14.0,
            y1 + 4.0,
            y0 + 4.0
        );
        svg += &format!(
            r#"<text x="{:.1}" y="{:.1}">frame</text><text x="{x1:.1}" y="{:.1}" text-anchor="end">{}</text>"#,
            w / 2.0,
            top + h - 10.0,
            top + h - 10.0,
            frames.saturating_sub(1)
        );
        for (k, t) in traces.iter().enumerate() {
            let points: Vec<String> = series(t, panel)
                .iter()
                .enumerate()
                .filter(|(_, v)| v.is_finite())
                .map(|(i, &v)| {
                    let (x, y) = xy(i, v);
                    format!("{x:.1},{y:.1}")
                })
                .collect();
            svg += &format!(
                r#"<polyline fill="none" stroke="{}" stroke-width="1.5" points="{}"/>"#,
                COLOURS[k % COLOURS.len()],
                points.join(" ")
            );
        }
    }
    for (k, t) in traces.iter().enumerate() {
        let y = 44.0 + 18.0 * k as f64;
        let colour = COLOURS[k % COLOURS.len()];
        svg += &format!(
            r#"<line x1="{w}" y1="{y}" x2="{}" y2="{y}" stroke="{colour}" stroke-width="2"/><text x="{}" y="{}">{}</text>"#,
            w + 20.0,
            w + 26.0,
            y + 4.0,
            escape(t.name)
        );
    }
    svg += "</svg>\n";
    svg
}

fn series<'a>(t: &Trace<'a>, panel: usize) -> &'a [f64] {
    if panel == 0 {
        t.elevation_mm
    } else {
        t.tilt_deg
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

    #[test]
    fn every_trace_is_drawn_in_both_panels_with_its_legend() {
        let e = [0.0, 0.5, 1.0];
        let t = [0.0, 0.1, 0.3];
        let svg = elevation_tilt_svg(
            "a <sweep>",
            &[
                Trace {
                    name: "truth",
                    elevation_mm: &e,
                    tilt_deg: &t,
                },
                Trace {
                    name: "corrected",
                    elevation_mm: &e,
                    tilt_deg: &[0.0, f64::NAN, 0.2],
                },
            ],
        );
        assert_eq!(svg.matches("stroke-width=\"1.5\"").count(), 4);
        assert!(svg.contains(">truth</text>") && svg.contains(">corrected</text>"));
        assert!(svg.contains("a &lt;sweep&gt;"));
        assert!(svg.starts_with("<svg") && svg.ends_with("</svg>\n"));
    }
}
