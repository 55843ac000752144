//! Latency CDFs from HDR histograms as one SVG (plotters, SVG backend only: no system fonts needed).

use anyhow::{Result, anyhow};
use hdrhistogram::Histogram;
use plotters::prelude::*;
use std::path::Path;

/// One curve: label, histogram (ns), colour index, dashed.
pub struct Curve<'a> {
    pub label: String,
    pub hist: &'a Histogram<u64>,
    pub colour: usize,
    pub dashed: bool,
}

/// A panel: title and its curves.
pub struct Panel<'a> {
    pub title: String,
    pub curves: Vec<Curve<'a>>,
}

/// Distinct, print-safe colours (Okabe–Ito).
const COLOURS: [RGBColor; 8] = [
    RGBColor(213, 94, 0),
    RGBColor(0, 0, 0),
    RGBColor(0, 114, 178),
    RGBColor(0, 158, 115),
    RGBColor(230, 159, 0),
    RGBColor(204, 121, 167),
    RGBColor(86, 180, 233),
    RGBColor(120, 120, 120),
];

/// The CDF's points: latency (ms) at quantiles 0 … 0.999 in 0.5 % steps, then the maximum.
fn points(h: &Histogram<u64>) -> Vec<(f64, f64)> {
    let mut p: Vec<(f64, f64)> = (0..=199)
        .map(|i| {
            let q = f64::from(i) / 200.0;
            (h.value_at_quantile(q) as f64 / 1e6, q)
        })
        .collect();
    p.push((h.value_at_quantile(0.999) as f64 / 1e6, 0.999));
    p.push((h.max() as f64 / 1e6, 1.0));
    p
}

/// Writes the panels side by side to `path` (SVG), x = latency in ms up to `x_max_ms`.
pub fn cdf_svg(path: &Path, panels: &[Panel<'_>], x_max_ms: f64) -> Result<()> {
    let tmp = path.with_extension("svg.partial");
    {
        let width = 620 * panels.len().max(1) as u32;
        let root = SVGBackend::new(&tmp, (width, 460)).into_drawing_area();
        let e = |e: DrawingAreaErrorKind<_>| anyhow!("drawing {}: {e:?}", path.display());
        root.fill(&WHITE).map_err(e)?;
        let areas = root.split_evenly((1, panels.len().max(1)));
        for (area, panel) in areas.iter().zip(panels) {
            let mut chart = ChartBuilder::on(area)
                .caption(&panel.title, ("sans-serif", 18))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(48)
                .build_cartesian_2d(0.0..x_max_ms, 0.0..1.0)
                .map_err(e)?;
            chart
                .configure_mesh()
                .x_desc("observation-encoder latency, capture → fused embedding (ms)")
                .y_desc("fraction of frames")
                .light_line_style(RGBColor(235, 235, 235))
                .draw()
                .map_err(e)?;
            for c in &panel.curves {
                let colour = COLOURS[c.colour % COLOURS.len()];
                let style = colour.stroke_width(2);
                let pts = points(c.hist);
                if c.dashed {
                    chart
                        .draw_series(DashedLineSeries::new(pts, 6, 4, style))
                        .map_err(e)?
                        .label(&c.label)
                        .legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                        });
                } else {
                    chart
                        .draw_series(LineSeries::new(pts, style))
                        .map_err(e)?
                        .label(&c.label)
                        .legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                        });
                }
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::LowerRight)
                .background_style(WHITE.mix(0.9))
                .border_style(BLACK)
                .draw()
                .map_err(e)?;
        }
        root.present().map_err(e)?;
    }
    std::fs::rename(&tmp, path).map_err(|err| anyhow!("renaming to {}: {err}", path.display()))?;
    Ok(())
}
