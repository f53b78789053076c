//! `skelgs eval`: novel-view quality of an asset on a dataset's eval views.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::{Args, ValueEnum};
use skelgs_core::canvas::{Canvas, GLYPH};
use skelgs_core::dataset::Dataset;
use skelgs_core::image_io::to_u8;
use skelgs_core::io;
use skelgs_core::Role;
use skelgs_fit::asset::{Asset, Constraints};
use skelgs_fit::eval::EvalReport;
use skelgs_fit::motion_accuracy::{self, MotionAccuracy};
use skelgs_render::Rasterizer;

use crate::consistent4d;
use crate::perceptual::{self, LpipsNetArg, MetricArgs, Metrics};
use crate::values::{self, Interval};

/// What the asset is scored against.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum)]
pub enum Protocol {
    /// A skelgs dataset's eval views.
    #[default]
    Dataset,
    /// The Consistent4D benchmark's ground truth of one object (docs/metrics.md).
    Consistent4d,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// The asset folder.
    pub asset: PathBuf,
    /// The dataset whose eval views to score against; with `--protocol consistent4d`,
    /// the benchmark's ground-truth folder of one object (eval_0/ … eval_3/ of 0.png,
    /// 1.png, …).
    #[arg(value_name = "DATASET|GT_DIR")]
    pub dataset: PathBuf,
    #[arg(long, value_enum, default_value = "dataset")]
    pub protocol: Protocol,
    /// Consistent4D cameras: distance from the object, in (0, 1e6] (default: the fitted
    /// dataset's reference camera's).
    #[arg(long, allow_negative_numbers = true,
          value_parser = values::number::<f32>(Interval::above(0.0, values::MAX_WORLD)))]
    pub c4d_radius: Option<f32>,
    /// Consistent4D cameras: vertical field of view, degrees in (0, 180) (default: the
    /// reference camera's).
    #[arg(long, allow_negative_numbers = true,
          value_parser = values::number::<f32>(Interval::open(0.0, 180.0)))]
    pub c4d_fov: Option<f32>,
    /// Consistent4D cameras: the azimuths of eval_0/, eval_1/, … relative to the input
    /// view, degrees (the benchmark's four by default).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, default_value = consistent4d::AZIMUTHS,
          value_parser = values::number::<f32>(Interval::symmetric(values::MAX_DEGREES)))]
    pub c4d_azimuths: Vec<f32>,
    #[command(flatten)]
    pub metrics: MetricArgs,
    /// Also write the report as JSON.
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
    /// Also write a picture: per eval view, the ground truth, the render and their
    /// difference (×4).
    #[arg(long, value_name = "SHEET.png")]
    pub sheet: Option<PathBuf>,
    /// Also write a picture of the joints' motion against the truth (a dataset with
    /// `ground_truth.json`, an asset with a skeletal motion): for the six paired joints
    /// that move most, each one's distance from its canonical position per frame,
    /// fitted and true.
    #[arg(long, value_name = "TRACKS.png")]
    pub tracks: Option<PathBuf>,
}

/// How many joints the tracks picture shows.
const TRACKED_JOINTS: usize = 6;

/// The tracks picture (see [`EvalArgs::tracks`]).
fn tracks_picture(
    asset: &Asset,
    animator: &skelgs_fit::asset::Animator,
    ds: &Dataset,
    frames: &[usize],
    motion: &MotionAccuracy,
    path: &std::path::Path,
) -> Result<()> {
    let mut tracks = motion_accuracy::tracks(asset, animator, ds, frames, motion)?;
    tracks.sort_by(|a, b| b.true_range().total_cmp(&a.true_range()));
    tracks.truncate(TRACKED_JOINTS);
    let panels: Vec<skelgs_fit::plot::Panel> = tracks
        .iter()
        .map(|t| skelgs_fit::plot::Panel {
            title: format!("{} / {}", t.joint, t.true_joint),
            series: [(&t.truth, [40, 40, 40]), (&t.fitted, [200, 60, 30])]
                .into_iter()
                .map(|(points, colour)| skelgs_fit::plot::Series {
                    label: "",
                    colour,
                    points: points.iter().map(|&(f, d)| (f as f64, d)).collect(),
                    log: false,
                })
                .collect(),
        })
        .collect();
    let title = format!(
        "fitted (red) / true (grey) joints: distance from frame {}, object radii",
        asset.manifest.canonical_frame
    );
    skelgs_fit::plot::plot_panels(path, &title, &panels)?;
    Ok(())
}

pub fn run(args: &EvalArgs) -> Result<()> {
    let asset = Asset::open(&args.asset)?;
    let consistent4d = args.protocol == Protocol::Consistent4d;
    // The Consistent4D evaluation's LPIPS is VGG; LPIPS's own default is AlexNet.
    let default_net = if consistent4d {
        LpipsNetArg::Vgg
    } else {
        LpipsNetArg::Alex
    };
    let metrics = Metrics::load(&args.metrics, default_net)?;
    let frames = asset.frames()?;
    let animator = asset.animator()?;
    let (report, ds) = if consistent4d {
        if args.sheet.is_some() || args.tracks.is_some() {
            bail!(
                "--sheet and --tracks draw a dataset's eval views and true motion; they are not made for --protocol consistent4d"
            );
        }
        let setup = consistent4d::CameraSetup::of_asset(&asset, args.c4d_radius, args.c4d_fov)?;
        let (mut report, pairs) = consistent4d::evaluate(
            &animator,
            &frames,
            &args.dataset,
            &setup,
            &args.c4d_azimuths,
        )?;
        // The benchmark's script compares its images at 512².
        if let Some(m) = &metrics {
            m.score(&mut report, &pairs, Some(512))?;
        }
        (report, None)
    } else {
        let ds = Dataset::open(&args.dataset)?;
        if args.tracks.is_some() && ds.ground_truth()?.is_none() {
            bail!(
                "--tracks compares the joints with the true motion, and {} has no ground_truth.json",
                args.dataset.display()
            );
        }
        if asset.manifest.frames != ds.info.frames {
            bail!(
                "the asset covers {} frames but {} has {}: is it the dataset the asset was fitted to?",
                asset.manifest.frames,
                args.dataset.display(),
                ds.info.frames
            );
        }
        let mut report = perceptual::evaluate_dataset(
            &ds,
            &frames,
            |t| animator.gaussians_at(t),
            metrics.as_ref(),
        )?;
        report.motion = motion_accuracy::of_asset(&asset, &animator, &ds, &frames)?;
        (report, Some(ds))
    };
    println!(
        "constraints: {}",
        Constraints::describe(asset.manifest.constraints)
    );
    print_table(&report);
    if let Some(m) = &report.motion {
        println!("{}", motion_line(m));
    }
    if let Some(path) = &args.json {
        io::write_atomic(path, serde_json::to_string_pretty(&report)?.as_bytes())?;
    }
    if let (Some(path), Some(ds)) = (&args.tracks, &ds) {
        let Some(motion) = &report.motion else {
            bail!("--tracks needs an asset with a skeletal motion (this one has none)");
        };
        tracks_picture(&asset, &animator, ds, &frames, motion, path)?;
        println!("wrote {}", path.display());
    }
    if let (Some(path), Some(ds)) = (&args.sheet, &ds) {
        let frame = asset.manifest.canonical_frame;
        comparison_sheet(ds, &animator.gaussians_at(frame), frame, &report, path)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

/// The per-view table, with the paper's metrics where they were computed.
fn print_table(report: &EvalReport) {
    let p = &report.perceptual;
    let cols: [(&str, Option<f64>); 3] = [("LPIPS", p.lpips), ("CLIP", p.clip), ("FVD", p.fvd)];
    let mut head = format!(
        "{:<12} {:>8} {:>8} {:>9}",
        "view", "PSNR", "SSIM", "mask IoU"
    );
    for (name, v) in cols {
        if v.is_some() {
            head += &format!(" {name:>9}");
        }
    }
    println!("{head}");
    let extra = |q: &skelgs_fit::eval::Perceptual| {
        let mut s = String::new();
        for (v, shown) in [(q.lpips, p.lpips), (q.clip, p.clip), (q.fvd, p.fvd)] {
            if shown.is_some() {
                s += &v.map_or(format!(" {:>9}", "-"), |v| format!(" {v:>9.4}"));
            }
        }
        s
    };
    for v in &report.views {
        println!(
            "{:<12} {:>8.2} {:>8.4} {:>9.4}{}",
            v.view,
            v.psnr,
            v.ssim,
            v.mask_iou,
            extra(&v.perceptual)
        );
    }
    println!(
        "{:<12} {:>8.2} {:>8.4} {:>9.4}{}   (frames {:?})",
        "mean",
        report.psnr,
        report.ssim,
        report.mask_iou,
        extra(p),
        report.frames
    );
}

/// One line on the skeleton against the true motion.
fn motion_line(m: &MotionAccuracy) -> String {
    format!(
        "motion vs ground truth: {} of {} joints paired (by {}) with {} true joints; joint error mean {:.3}, max {:.3} object radii (radius {:.3})",
        m.matched, m.joints, m.matched_by, m.true_joints, m.mean_error, m.max_error, m.object_radius
    )
}

/// Ground truth | render | 4 × |difference| for every eval view at `frame`.
fn comparison_sheet(
    ds: &Dataset,
    g: &skelgs_core::Gaussians,
    frame: usize,
    report: &EvalReport,
    path: &std::path::Path,
) -> Result<()> {
    let eval = ds.info.views_with_role(Role::Eval);
    let cams: Vec<_> = eval
        .iter()
        .map(|&v| ds.info.views[v].camera.clone())
        .collect();
    let tw = cams.iter().map(|c| c.width).max().unwrap_or(0);
    let th = cams.iter().map(|c| c.height).max().unwrap_or(0);
    let (pad, line) = (6u32, GLYPH * 2);
    let label_w = 12 * GLYPH * 2;
    let motion_text = report.motion.as_ref().map(|m| {
        format!(
            "joints vs truth: {} paired, error mean {:.3} max {:.3} radii",
            m.matched, m.mean_error, m.max_error
        )
    });
    // The paper's metrics over all views and frames, where computed.
    let p = &report.perceptual;
    let metric_text = [("LPIPS", p.lpips), ("CLIP", p.clip), ("FVD", p.fvd)]
        .iter()
        .filter_map(|(n, v)| v.map(|v| format!("{n} {v:.4}")))
        .collect::<Vec<_>>()
        .join("   ");
    let metric_text = (!metric_text.is_empty()).then_some(metric_text);
    let footer: Vec<&String> = motion_text.iter().chain(metric_text.iter()).collect();
    let text_w = footer
        .iter()
        .map(|t| Canvas::text_width(t, 2) + 2 * pad)
        .max()
        .unwrap_or(0);
    let width = (label_w + 3 * (tw + pad) + pad).max(text_w);
    // Column titles at half size where the images are narrower than them.
    let title_scale = if tw > Canvas::text_width("ground truth", 2) {
        2
    } else {
        1
    };
    let rows_height = line + 2 * pad + eval.len() as u32 * (th + line + 2 * pad);
    let height = rows_height + pad + footer.len() as u32 * (line + pad);
    let mut sheet = Canvas::new(width, height, [214, 214, 214]);
    for (c, title) in ["ground truth", "render", "|diff| x4"].iter().enumerate() {
        sheet.text(
            (label_w + c as u32 * (tw + pad)) as i64,
            pad as i64,
            title,
            title_scale,
            [30, 30, 30],
        );
    }
    let mut raster = Rasterizer::new();
    for (row, (&v, cam)) in eval.iter().zip(&cams).enumerate() {
        let target = ds.load(v, frame)?;
        let out = raster.forward(g, cam, ds.info.background);
        let to8 = |x: &[f32]| x.iter().map(|&v| to_u8(v)).collect::<Vec<u8>>();
        let diff: Vec<f32> = out
            .image
            .iter()
            .zip(&target.rgb)
            .map(|(a, b)| 4.0 * (a - b).abs())
            .collect();
        let y = (line + 2 * pad + row as u32 * (th + line + 2 * pad)) as i64;
        for (c, img) in [to8(&target.rgb), to8(&out.image), to8(&diff)]
            .iter()
            .enumerate()
        {
            sheet.blit(
                (label_w + c as u32 * (tw + pad)) as i64,
                y,
                cam.width,
                cam.height,
                img,
            );
        }
        let scores = &report.views[row];
        sheet.text(
            pad as i64,
            y + th as i64 / 2 - line as i64,
            &scores.view,
            2,
            [30, 30, 30],
        );
        sheet.text(
            pad as i64,
            y + th as i64 / 2 + 4,
            &format!("{:.2} dB", scores.psnr),
            2,
            [90, 90, 90],
        );
        // Per-view LPIPS / CLIP in small print under the PSNR.
        let q = &scores.perceptual;
        for (i, text) in [("LPIPS", q.lpips), ("CLIP", q.clip)]
            .iter()
            .filter_map(|(n, v)| v.map(|v| format!("{n} {v:.4}")))
            .enumerate()
        {
            sheet.text(
                pad as i64,
                y + th as i64 / 2 + 4 + line as i64 + 2 + i as i64 * (GLYPH as i64 + 2),
                &text,
                1,
                [90, 90, 90],
            );
        }
    }
    for (i, text) in footer.iter().enumerate() {
        let y = rows_height as i64 + i as i64 * (line + pad) as i64;
        sheet.text(pad as i64, y, text, 2, [30, 30, 30]);
    }
    sheet.save_png(path)?;
    Ok(())
}
