//! Small line plots for the pictures the commands write (loss curves, joint tracks).

use std::path::Path;

use skelgs_core::canvas::{Canvas, GLYPH};

use crate::FitError;

type Result<T> = std::result::Result<T, FitError>;

/// One curve: a label, a colour and `(x, y)` points.
pub struct Series<'a> {
    pub label: &'a str,
    pub colour: [u8; 3],
    pub points: Vec<(f64, f64)>,
    /// Plot `log10 y` instead of `y`.
    pub log: bool,
}

/// One panel: a title and the series drawn in it over one shared range.
pub struct Panel<'a> {
    pub title: String,
    pub series: Vec<Series<'a>>,
}

/// Plots each series in its own panel, stacked, with its range printed, to a PNG.
pub fn plot(path: &Path, title: &str, series: &[Series]) -> Result<()> {
    let panels: Vec<Panel> = series
        .iter()
        .map(|s| Panel {
            title: s.label.to_string(),
            series: vec![Series {
                label: s.label,
                colour: s.colour,
                points: s.points.clone(),
                log: s.log,
            }],
        })
        .collect();
    plot_panels(path, title, &panels)
}

/// Plots the panels stacked, each with its series over their shared range (printed
/// after the title, in the first series' colour; a log panel if its first series is).
pub fn plot_panels(path: &Path, title: &str, panels: &[Panel]) -> Result<()> {
    let (panel_h, margin) = (200u32, 12u32);
    // Wide enough for the title and a panel's title with its range (two numbers).
    let chars = panels
        .iter()
        .map(|p| p.title.chars().count() + 22)
        .chain([title.chars().count()])
        .max()
        .unwrap_or(0) as u32;
    let w = (chars * 2 * GLYPH + 2 * margin).max(640);
    let top = 2 * GLYPH + 2 * margin;
    let h = top + panels.len() as u32 * (panel_h + margin) + margin;
    let mut c = Canvas::new(w, h, [250, 250, 250]);
    c.text(margin as i64, margin as i64, title, 2, [30, 30, 30]);
    for (k, panel) in panels.iter().enumerate() {
        let Some(first) = panel.series.first() else {
            continue;
        };
        let log = first.log;
        let y0 = (top + k as u32 * (panel_h + margin)) as i64;
        let (x_left, x_right) = (margin as i64, (w - margin) as i64);
        let (y_top, y_bottom) = (y0 + 2 * GLYPH as i64 + 4, y0 + panel_h as i64);
        c.fill_rect(
            x_left,
            y_top,
            (x_right - x_left) as u32,
            (y_bottom - y_top) as u32,
            [236, 236, 236],
        );
        let curves: Vec<Vec<(f64, f64)>> = panel
            .series
            .iter()
            .map(|s| {
                s.points
                    .iter()
                    .filter(|p| p.1.is_finite() && (!log || p.1 > 0.0))
                    .map(|&(x, y)| (x, if log { y.log10() } else { y }))
                    .collect()
            })
            .collect();
        let all = curves.iter().flatten();
        let (xmin, xmax) = all
            .clone()
            .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.0), b.max(p.0)));
        let (ymin, ymax) = all.fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
        if xmin > xmax {
            continue;
        }
        let shown = |v: f64| if log { 10f64.powf(v) } else { v };
        c.text(
            x_left,
            y0,
            &format!(
                "{}: {} .. {}",
                panel.title,
                number(shown(ymin)),
                number(shown(ymax))
            ),
            2,
            first.colour,
        );
        let to_px = |(x, y): (f64, f64)| {
            let fx = if xmax > xmin {
                (x - xmin) / (xmax - xmin)
            } else {
                0.5
            };
            let fy = if ymax > ymin {
                (y - ymin) / (ymax - ymin)
            } else {
                0.5
            };
            (
                x_left + (fx * (x_right - x_left - 1) as f64).round() as i64,
                y_bottom - 1 - (fy * (y_bottom - y_top - 1) as f64).round() as i64,
            )
        };
        for (s, pts) in panel.series.iter().zip(&curves) {
            for pair in pts.windows(2) {
                c.line(to_px(pair[0]), to_px(pair[1]), s.colour);
            }
        }
    }
    c.save_png(path)?;
    Ok(())
}

/// A number with as many decimals as its size deserves.
fn number(v: f64) -> String {
    match v.abs() {
        a if a >= 100.0 => format!("{v:.0}"),
        a if a >= 1.0 => format!("{v:.2}"),
        _ => format!("{v:.4}"),
    }
}

/// The loss curve of one stage: loss (log), reference-view PSNR, and the Gaussian count
/// when it changed.
pub fn history(
    path: &Path,
    stage: &str,
    dataset: &str,
    history: &[crate::asset::HistoryEntry],
) -> Result<()> {
    if history.is_empty() {
        return Ok(());
    }
    let mut series = vec![
        Series {
            label: "loss (log)",
            colour: [200, 60, 30],
            points: history.iter().map(|h| (h.step as f64, h.loss)).collect(),
            log: true,
        },
        Series {
            label: "reference PSNR dB",
            colour: [30, 90, 200],
            points: history.iter().map(|h| (h.step as f64, h.psnr)).collect(),
            log: false,
        },
    ];
    if history.iter().any(|h| h.gaussians != history[0].gaussians) {
        series.push(Series {
            label: "Gaussians",
            colour: [40, 140, 60],
            points: history
                .iter()
                .map(|h| (h.step as f64, h.gaussians as f64))
                .collect(),
            log: false,
        });
    }
    plot(path, &format!("{stage} stage: {dataset}"), &series)
}
