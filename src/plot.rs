//! Figures: the efficiency plot of `clustergnn bench` (time and memory against keypoints).

use std::path::Path;

use plotters::prelude::*;

use crate::bench::BenchRow;
use crate::error::{Error, Result};

static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

/// Registers the bundled font under the name "sans-serif" (once per process).
pub fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

fn plot_err(e: impl std::fmt::Display) -> Error {
    Error::InvalidInput(format!("cannot draw the plot: {e}"))
}

/// Two panels, median time and peak memory against keypoints per image (log-log), one line per
/// (preset, head, chunks).
pub fn plot_bench(rows: &[BenchRow], path: &Path) -> Result<()> {
    register_font();
    let mut series: Vec<(String, Vec<&BenchRow>)> = Vec::new();
    for r in rows {
        let label = format!("{} ({}, chunks {})", r.preset, r.head, r.query_chunks);
        match series.iter_mut().find(|(l, _)| *l == label) {
            Some((_, v)) => v.push(r),
            None => series.push((label, vec![r])),
        }
    }
    let tmp = path.with_extension("tmp.png");
    {
        let root = BitMapBackend::new(&tmp, (1400, 560)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let panels = root.split_evenly((1, 2));
        let xs = rows.iter().map(|r| r.keypoints as f64);
        let (xmin, xmax) = (
            xs.clone().fold(f64::INFINITY, f64::min),
            xs.fold(0.0, f64::max),
        );
        for (panel, (title, unit, get)) in panels.iter().zip([
            (
                "Forward time",
                "median time (ms)",
                (|r: &BenchRow| r.median_ms) as fn(&BenchRow) -> f64,
            ),
            ("Peak memory", "peak memory (MB)", |r: &BenchRow| r.peak_mb),
        ]) {
            let ys = rows.iter().map(get).filter(|v| *v > 0.0);
            let ymin = ys.clone().fold(f64::INFINITY, f64::min).max(1e-3);
            let ymax = ys.fold(0.0, f64::max).max(ymin * 10.0);
            let mut chart = ChartBuilder::on(panel)
                .caption(title, ("sans-serif", 24))
                .margin(15)
                .x_label_area_size(45)
                .y_label_area_size(70)
                .build_cartesian_2d(
                    (xmin * 0.9..xmax * 1.1).log_scale(),
                    (ymin * 0.8..ymax * 1.25).log_scale(),
                )
                .map_err(plot_err)?;
            chart
                .configure_mesh()
                .x_desc("keypoints per image")
                .y_desc(unit)
                .x_labels(6)
                .x_label_formatter(&|v| format!("{v:.0}"))
                .y_label_formatter(&|v| format!("{v:.0}"))
                .label_style(("sans-serif", 14))
                .draw()
                .map_err(plot_err)?;
            for (i, (label, pts)) in series.iter().enumerate() {
                let color = Palette99::pick(i).to_rgba();
                let data: Vec<(f64, f64)> = pts
                    .iter()
                    .map(|r| (r.keypoints as f64, get(r).max(ymin)))
                    .collect();
                chart
                    .draw_series(LineSeries::new(data.clone(), color.stroke_width(2)))
                    .map_err(plot_err)?
                    .label(label.clone())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                    });
                chart
                    .draw_series(data.into_iter().map(|p| Circle::new(p, 4, color.filled())))
                    .map_err(plot_err)?;
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperLeft)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font(("sans-serif", 14))
                .draw()
                .map_err(plot_err)?;
        }
        root.present().map_err(plot_err)?;
    }
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}
