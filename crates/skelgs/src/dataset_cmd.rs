//! `skelgs dataset`: validate a dataset and look at it.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::{Args, Subcommand};
use rayon::prelude::*;
use skelgs_core::canvas::{Canvas, GLYPH};
use skelgs_core::dataset::{self, Dataset, Role};
use skelgs_core::image_io::to_u8;

#[derive(Subcommand, Debug)]
pub enum DatasetCommand {
    /// Validate a dataset (manifest, cameras, every frame, ground truth) and report every
    /// problem; exits non-zero when any is an error.
    Check {
        /// The dataset folder (the one holding dataset.json).
        dir: PathBuf,
    },
    /// Write a contact sheet: one row per view, K evenly sampled frames as columns.
    Show(ShowArgs),
}

#[derive(Args, Debug)]
pub struct ShowArgs {
    /// The dataset folder.
    pub dir: PathBuf,
    /// Output PNG.
    #[arg(long, value_name = "SHEET.png")]
    pub out: PathBuf,
    /// Number of frames (columns), evenly sampled with both ends included.
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub frames: u32,
    /// Only these views (comma-separated names), in this order; all views by default.
    #[arg(long, value_name = "NAMES", value_delimiter = ',')]
    pub views: Vec<String>,
    /// Height of each thumbnail in pixels.
    #[arg(long, default_value_t = 128, value_parser = clap::value_parser!(u32).range(16..=1024))]
    pub thumb: u32,
}

pub fn run(cmd: &DatasetCommand) -> Result<()> {
    match cmd {
        DatasetCommand::Check { dir } => check(dir),
        DatasetCommand::Show(args) => show(args),
    }
}

fn check(dir: &std::path::Path) -> Result<()> {
    let report = dataset::check(dir);
    if let Some(info) = &report.info {
        let count = |r| info.views_with_role(r).len();
        let cam = &info.views[info.reference()].camera;
        println!(
            "dataset \"{}\" at {}: {} frames at {} fps, {} views ({} reference, {} anchor, {} eval), reference {}x{}",
            info.name,
            dir.display(),
            info.frames,
            info.fps,
            info.views.len(),
            count(Role::Reference),
            count(Role::Anchor),
            count(Role::Eval),
            cam.width,
            cam.height
        );
        println!("{} frame files decoded", report.frames_checked);
        if let Some(j) = report.ground_truth_joints {
            println!("ground_truth.json: {j} joints");
        }
    }
    for p in &report.problems {
        println!("{p}");
    }
    let (errors, warnings) = (report.error_count(), report.warning_count());
    if errors > 0 {
        bail!(
            "{} is not a valid dataset: {errors} error{}, {warnings} warning{}",
            dir.display(),
            plural(errors),
            plural(warnings)
        );
    }
    println!(
        "valid{}",
        if warnings > 0 {
            format!(" ({warnings} warning{})", plural(warnings))
        } else {
            String::new()
        }
    );
    Ok(())
}

fn plural(n: usize) -> &'static str {
    if n == 1 {
        ""
    } else {
        "s"
    }
}

/// `count` frame indices spread evenly over `0..frames`, both ends included.
fn sample_frames(frames: usize, count: usize) -> Vec<usize> {
    let count = count.min(frames).max(1);
    if count == 1 {
        return vec![frames / 2];
    }
    (0..count)
        .map(|k| (k * (frames - 1) + (count - 1) / 2) / (count - 1))
        .collect()
}

const PAPER: [u8; 3] = [214, 214, 214];
const INK: [u8; 3] = [30, 30, 30];
const FAINT: [u8; 3] = [90, 90, 90];

fn show(args: &ShowArgs) -> Result<()> {
    let ds = Dataset::open(&args.dir)?;
    let info = &ds.info;
    let frames = sample_frames(info.frames, args.frames as usize);
    let rows: Vec<usize> = if args.views.is_empty() {
        (0..info.views.len()).collect()
    } else {
        args.views
            .iter()
            .map(|name| {
                info.view_index(name).ok_or_else(|| {
                    anyhow::anyhow!(
                        "{}: no view \"{name}\" (it has: {})",
                        args.dir.display(),
                        info.views
                            .iter()
                            .map(|v| v.name.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    )
                })
            })
            .collect::<Result<_>>()?
    };
    let scale = if args.thumb >= 96 { 2 } else { 1 };
    let line = GLYPH * scale;
    let pad = 4 * scale;
    let th = args.thumb;
    // Each view keeps its aspect ratio; the column is as wide as the widest thumbnail.
    let thumb_width = |v: usize| {
        let c = &info.views[v].camera;
        ((th as f32 * c.width as f32 / c.height as f32).round() as u32).max(1)
    };
    let tw = rows.iter().map(|&v| thumb_width(v)).max().unwrap_or(th);
    let labels: Vec<(String, String)> = rows
        .iter()
        .map(|&v| {
            let v = &info.views[v];
            (v.name.clone(), v.role.as_str().to_string())
        })
        .collect();
    let label_w = labels
        .iter()
        .map(|(a, b)| Canvas::text_width(a, scale).max(Canvas::text_width(b, scale)))
        .max()
        .unwrap_or(0)
        + 2 * pad;
    let title_h = line + 2 * pad;
    let header_h = line + pad;
    let width = label_w + frames.len() as u32 * (tw + pad) + pad;
    let height = title_h + header_h + rows.len() as u32 * (th + pad) + pad;
    let mut sheet = Canvas::new(width, height, PAPER);
    let title = format!(
        "{}  {} frames @ {} fps  {} views",
        if info.name.is_empty() {
            "dataset"
        } else {
            &info.name
        },
        info.frames,
        info.fps,
        info.views.len()
    );
    sheet.text(pad as i64, pad as i64, &title, scale, INK);
    for (c, &f) in frames.iter().enumerate() {
        let x = label_w + c as u32 * (tw + pad);
        // The longest header that fits over the column.
        let (text, s) = [
            (format!("frame {f}"), scale),
            (format!("frame {f}"), 1),
            (f.to_string(), 1),
        ]
        .into_iter()
        .find(|(t, s)| Canvas::text_width(t, *s) <= tw)
        .unwrap_or((f.to_string(), 1));
        let tx = x as i64 + (tw as i64 - Canvas::text_width(&text, s) as i64) / 2;
        sheet.text(tx, (title_h + line - GLYPH * s) as i64, &text, s, INK);
    }

    let cells: Vec<(usize, usize)> = (0..rows.len())
        .flat_map(|r| (0..frames.len()).map(move |c| (r, c)))
        .collect();
    let thumbs: Vec<Result<(u32, Vec<u8>), String>> = cells
        .par_iter()
        .map(|&(r, c)| {
            let v = rows[r];
            let target = ds.load(v, frames[c]).map_err(|e| e.to_string())?;
            let rgb: Vec<u8> = target.rgb.iter().map(|&x| to_u8(x)).collect();
            let img =
                image::RgbImage::from_raw(target.width, target.height, rgb).expect("size matches");
            let w = thumb_width(v);
            let small = image::imageops::resize(&img, w, th, image::imageops::FilterType::Triangle);
            Ok((w, small.into_raw()))
        })
        .collect();
    let mut failures = 0;
    for (&(r, c), thumb) in cells.iter().zip(thumbs) {
        let x = (label_w + c as u32 * (tw + pad)) as i64;
        let y = (title_h + header_h + r as u32 * (th + pad)) as i64;
        match thumb {
            Ok((w, rgb)) => sheet.blit(x + (tw - w) as i64 / 2, y, w, th, &rgb),
            Err(message) => {
                failures += 1;
                tracing::warn!("{message}");
                sheet.fill_rect(x, y, tw, th, [235, 200, 200]);
                sheet.text(
                    x + pad as i64,
                    y + pad as i64,
                    "unreadable",
                    scale,
                    [150, 20, 20],
                );
            }
        }
    }
    for (v, (name, role)) in labels.iter().enumerate() {
        let y = (title_h + header_h + v as u32 * (th + pad)) as i64;
        let mid = y + th as i64 / 2 - line as i64;
        sheet.text(pad as i64, mid, name, scale, INK);
        sheet.text(pad as i64, mid + line as i64 + 2, role, scale, FAINT);
    }
    sheet.save_png(&args.out)?;
    println!(
        "wrote {} ({}x{}: {} views x {} frames{})",
        args.out.display(),
        width,
        height,
        rows.len(),
        frames.len(),
        if failures > 0 {
            format!(", {failures} unreadable: run `skelgs dataset check`")
        } else {
            String::new()
        }
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::sample_frames;

    #[test]
    fn frames_are_spread_evenly_with_both_ends() {
        assert_eq!(sample_frames(32, 8), vec![0, 4, 9, 13, 18, 22, 27, 31]);
        assert_eq!(sample_frames(32, 2), vec![0, 31]);
        assert_eq!(sample_frames(3, 8), vec![0, 1, 2]);
        assert_eq!(sample_frames(10, 1), vec![5]);
    }
}
