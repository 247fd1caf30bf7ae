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

/// Training curves from the trainer's `log.csv` text: loss, and the two validation columns
/// (4th and 5th, named by the header: precision and recall, or teacher agreement and
/// precision) in the right panel, against the step.
pub fn plot_training(csv: &str, path: &Path) -> Result<()> {
    register_font();
    let header: Vec<String> = csv
        .lines()
        .next()
        .unwrap_or("")
        .split(',')
        .map(|h| h.trim_start_matches("val_").to_string())
        .collect();
    let name = |i: usize, default: &str| header.get(i).cloned().unwrap_or(default.into());
    let (name3, name4) = (name(3, "precision"), name(4, "recall"));
    let mut loss = Vec::new();
    let mut prec = Vec::new();
    let mut rec = Vec::new();
    for line in csv.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let Some(step) = f.first().and_then(|s| s.parse::<f64>().ok()) else {
            continue;
        };
        if let Some(l) = f.get(1).and_then(|s| s.parse::<f64>().ok()) {
            loss.push((step, l));
        }
        if let (Some(p), Some(r)) = (
            f.get(3).and_then(|s| s.parse::<f64>().ok()),
            f.get(4).and_then(|s| s.parse::<f64>().ok()),
        ) {
            prec.push((step, p));
            rec.push((step, r));
        }
    }
    if loss.is_empty() {
        return Err(Error::InvalidInput("the training log has no rows".into()));
    }
    let tmp = path.with_extension("tmp.png");
    {
        let root = BitMapBackend::new(&tmp, (1200, 450)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let panels = root.split_evenly((1, 2));
        let xmax = loss.last().map_or(1.0, |p| p.0).max(1.0);
        let ymax = loss.iter().map(|p| p.1).fold(0.0, f64::max).max(1e-3);
        let mut c = ChartBuilder::on(&panels[0])
            .caption("Training loss", ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..xmax, 0.0..ymax * 1.05)
            .map_err(plot_err)?;
        c.configure_mesh()
            .x_desc("step")
            .y_desc("loss")
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(plot_err)?;
        c.draw_series(LineSeries::new(loss, BLUE.stroke_width(2)))
            .map_err(plot_err)?;
        let mut c = ChartBuilder::on(&panels[1])
            .caption("Validation", ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..xmax, 0.0..1.0)
            .map_err(plot_err)?;
        c.configure_mesh()
            .x_desc("step")
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(plot_err)?;
        c.draw_series(LineSeries::new(prec, RED.stroke_width(2)))
            .map_err(plot_err)?
            .label(name3)
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED.stroke_width(2)));
        c.draw_series(LineSeries::new(rec, GREEN.stroke_width(2)))
            .map_err(plot_err)?
            .label(name4)
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], GREEN.stroke_width(2)));
        c.configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 13))
            .draw()
            .map_err(plot_err)?;
        root.present().map_err(plot_err)?;
    }
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}
