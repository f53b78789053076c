//! `skelgs prepare`: a monocular video (a folder of RGBA frames, alpha = mask) into a
//! dataset: the frames cropped around the object's mask over the whole clip (the same
//! crop for every frame, so the motion is kept) with a margin, resized, composited for
//! a reference camera with Zero-1-to-3's field of view; optionally six anchor views per
//! frame sampled from Zero-1-to-3 (Zero123++ v1.2's azimuths and elevations).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use glam::Vec3;
use skelgs_core::camera::Orbit;
use skelgs_core::dataset::{DatasetInfo, DatasetWriter, View};
use skelgs_core::{Camera, Role};

#[derive(Args, Debug)]
pub struct PrepareArgs {
    /// A folder of RGBA frames named by number (`0.png`, `1.png`, … or `0000.png`, …);
    /// the alpha channel is the object mask.
    pub frames: PathBuf,
    /// The dataset to write.
    #[arg(long, value_name = "DATASET")]
    pub out: PathBuf,
    /// Output size (square).
    #[arg(long, default_value_t = 256)]
    pub size: u32,
    /// Share of the image the object's box leaves free on each side.
    #[arg(long, default_value_t = 0.1)]
    pub border: f32,
    /// Frames per second of the video.
    #[arg(long, default_value_t = 16.0)]
    pub fps: f32,
    /// Make six anchor views per frame with Zero-1-to-3 from this diffusers-layout folder
    /// (needs the `zero123` feature).
    #[arg(long, value_name = "WEIGHTS")]
    pub anchors_zero123: Option<PathBuf>,
    /// DDIM steps and guidance scale of the anchor views.
    #[arg(long, default_value_t = 50)]
    pub steps: usize,
    #[arg(long, default_value_t = 3.0)]
    pub guidance: f64,
    /// Where the prior runs: cpu, or cuda (a build with the `cuda` feature).
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: crate::fit_cmd::Device,
}

/// Zero-1-to-3's field of view (degrees) and camera distance.
pub const ZERO123_FOV: f32 = 49.1;
pub const ZERO123_RADIUS: f32 = 2.0;

/// The numbered frame files of `dir`, in order.
fn frame_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut files: Vec<(usize, PathBuf)> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let p = e.path();
            let stem = p.file_stem()?.to_str()?.parse::<usize>().ok()?;
            (p.extension()?.to_str()? == "png").then_some((stem, p))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        bail!(
            "{}: no numbered PNG frames (0.png, 1.png, …)",
            dir.display()
        );
    }
    for (i, (n, p)) in files.iter().enumerate() {
        if *n != files[0].0 + i {
            bail!(
                "{}: frame {} is missing (found {} next)",
                dir.display(),
                files[0].0 + i,
                p.display()
            );
        }
    }
    Ok(files.into_iter().map(|f| f.1).collect())
}

fn camera(azimuth_deg: f32, elevation_deg: f32, size: u32) -> Camera {
    Camera::orbit(
        Orbit {
            azimuth_deg,
            elevation_deg,
            radius: ZERO123_RADIUS,
        },
        size,
        size,
        ZERO123_FOV,
    )
}

pub fn run(args: &PrepareArgs) -> Result<()> {
    let files = frame_files(&args.frames)?;
    let frames: Vec<image::RgbaImage> = files
        .iter()
        .map(|p| {
            image::open(p)
                .with_context(|| format!("{}: not a readable image", p.display()))
                .map(|i| i.to_rgba8())
        })
        .collect::<Result<_>>()?;
    let (w, h) = frames[0].dimensions();
    if let Some((p, f)) = files
        .iter()
        .zip(&frames)
        .find(|(_, f)| f.dimensions() != (w, h))
    {
        bail!(
            "{}: {}x{}, but the first frame is {w}x{h}",
            p.display(),
            f.width(),
            f.height()
        );
    }
    // The mask's box over the whole clip, squared, with the border.
    let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0u32, 0u32);
    for f in &frames {
        for (x, y, px) in f.enumerate_pixels() {
            if px[3] > 127 {
                (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
            }
        }
    }
    if x0 > x1 {
        bail!(
            "{}: the alpha masks are empty in every frame",
            args.frames.display()
        );
    }
    let side = ((x1 - x0 + 1).max(y1 - y0 + 1) as f32 / (1.0 - 2.0 * args.border)).ceil() as i64;
    let (cx, cy) = ((x0 + x1) as i64 / 2, (y0 + y1) as i64 / 2);
    let (left, top) = (cx - side / 2, cy - side / 2);
    let size = args.size;
    let crop = |f: &image::RgbaImage| -> image::RgbaImage {
        // Outside the frame is transparent.
        let mut square = image::RgbaImage::new(side as u32, side as u32);
        for (x, y, px) in square.enumerate_pixels_mut() {
            let (sx, sy) = (left + x as i64, top + y as i64);
            if sx >= 0 && sy >= 0 && (sx as u32) < w && (sy as u32) < h {
                *px = *f.get_pixel(sx as u32, sy as u32);
            }
        }
        image::imageops::resize(&square, size, size, image::imageops::FilterType::CatmullRom)
    };
    let cropped: Vec<image::RgbaImage> = frames.iter().map(crop).collect();

    let mut views = vec![View {
        name: "ref".into(),
        role: Role::Reference,
        camera: camera(0.0, 0.0, size),
    }];
    if args.anchors_zero123.is_some() {
        for (i, &(az, el)) in skelgs_core::dataset::ANCHOR_VIEWS.iter().enumerate() {
            views.push(View {
                name: format!("anchor_{i}"),
                role: Role::Anchor,
                camera: camera(az, el, size),
            });
        }
    }
    let info = DatasetInfo {
        name: args
            .out
            .file_name()
            .map_or("video".into(), |n| n.to_string_lossy().to_string()),
        frames: cropped.len(),
        fps: args.fps,
        background: Vec3::ONE,
        views,
        source: format!(
            "skelgs prepare {}{}",
            args.frames.display(),
            args.anchors_zero123
                .as_ref()
                .map_or(String::new(), |w| format!(
                    "; anchors sampled from Zero-1-to-3 ({}), {} DDIM steps, guidance {}",
                    w.display(),
                    args.steps,
                    args.guidance
                ))
        ),
    };
    let writer = DatasetWriter::create(&args.out, info)?;
    let bar = indicatif::ProgressBar::new(cropped.len() as u64);
    for (k, f) in cropped.iter().enumerate() {
        writer.write_frame(0, k, f.as_raw())?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    if let Some(weights) = &args.anchors_zero123 {
        anchors(args, weights, &cropped, &writer)?;
    }
    writer.finish()?;
    println!(
        "wrote {}: {} frames at {size}x{size}, reference view{}",
        args.out.display(),
        cropped.len(),
        if args.anchors_zero123.is_some() {
            " and 6 Zero-1-to-3 anchor views"
        } else {
            " only"
        }
    );
    Ok(())
}

/// Six anchor views per frame from Zero-1-to-3, conditioned on that frame.
#[cfg(feature = "zero123")]
fn anchors(
    args: &PrepareArgs,
    weights: &Path,
    frames: &[image::RgbaImage],
    writer: &DatasetWriter,
) -> Result<()> {
    use skelgs_prior::zero123::{device, Zero123};
    use skelgs_prior::RelativeCamera;
    let model = Zero123::load(weights, &device(args.device.name())?)?;
    let bar = indicatif::ProgressBar::new((6 * frames.len()) as u64);
    for (k, f) in frames.iter().enumerate() {
        // Zero-1-to-3 is conditioned on the view composited over white.
        let rgb: Vec<u8> = f
            .pixels()
            .flat_map(|p| {
                let a = p[3] as f32 / 255.0;
                (0..3).map(move |c| (p[c] as f32 * a + 255.0 * (1.0 - a)).round() as u8)
            })
            .collect();
        let size = f.width() as usize;
        let cond = model.condition_rgb8(&rgb, size, size)?;
        for (i, &(az, el)) in skelgs_core::dataset::ANCHOR_VIEWS.iter().enumerate() {
            let camera = RelativeCamera {
                d_polar_deg: -el,
                d_azimuth_deg: az,
                d_radius: 0.0,
            };
            let view =
                model.novel_view(&cond, camera, args.steps, args.guidance, (k * 6 + i) as u64)?;
            writer.write_frame(i + 1, k, &anchor_rgba(&view, size))?;
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    Ok(())
}

#[cfg(not(feature = "zero123"))]
fn anchors(
    _: &PrepareArgs,
    weights: &Path,
    _: &[image::RgbaImage],
    _: &DatasetWriter,
) -> Result<()> {
    bail!(
        "--anchors-zero123 {} needs a skelgs built with the zero123 feature: cargo build --release --features zero123",
        weights.display()
    )
}

/// A generated view (over white) as RGBA at `size`: the mask is where the colour differs
/// from white (Zero-1-to-3 paints no alpha).
#[cfg(feature = "zero123")]
fn anchor_rgba(view: &skelgs_prior::Image, size: usize) -> Vec<u8> {
    let (w, h) = (view.width, view.height);
    let n = w * h;
    let mut rgba = image::RgbaImage::new(w as u32, h as u32);
    for (i, px) in rgba.pixels_mut().enumerate() {
        let c: [f32; 3] = std::array::from_fn(|k| view.data[k * n + i]);
        let foreground = c.iter().any(|&v| v < 0.92);
        *px = image::Rgba([
            skelgs_core::image_io::to_u8(c[0]),
            skelgs_core::image_io::to_u8(c[1]),
            skelgs_core::image_io::to_u8(c[2]),
            if foreground { 255 } else { 0 },
        ]);
    }
    if (w, h) != (size, size) {
        rgba = image::imageops::resize(
            &rgba,
            size as u32,
            size as u32,
            image::imageops::FilterType::CatmullRom,
        );
    }
    rgba.into_raw()
}
