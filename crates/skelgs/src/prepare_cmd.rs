//! `skelgs prepare`: the clip a user has (a folder of PNG/JPEG frames, a GIF or a
//! video) into a dataset. Frames are selected by time, rate and count; each gets a mask
//! (its alpha, a mask file, ISNet segmentation or the plain-background estimate); one
//! square crop around the object over the whole clip (so the motion is kept) is resized
//! and written as the reference view, with Zero-1-to-3's field of view. Anchor views
//! come from Zero123++ (`--anchors-zero123pp`, the paper's generator, one grid per
//! frame, resumable), from Zero123++ grids made elsewhere (`--anchors-grid`), or from
//! Zero-1-to-3 (`--anchors-zero123`).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use glam::Vec3;
use skelgs_core::camera::Orbit;
use skelgs_core::dataset::{DatasetInfo, DatasetWriter, View};
use skelgs_core::{Camera, Role};
use skelgs_input::clip::{self, Clip, Selection};
use skelgs_input::crop::{self, Crop, DEFAULT_BORDER};
use skelgs_input::grid;
use skelgs_input::mask::Mask;
use skelgs_input::masking::{self, Method, Sources};

#[derive(Args, Debug)]
pub struct PrepareArgs {
    /// The clip: a folder of PNG/JPEG frames (natural order: f2 before f10), an animated
    /// GIF, or a video file (MP4, MOV, WebM, MKV, AVI, …; needs ffmpeg).
    pub input: PathBuf,
    /// The dataset to write.
    #[arg(long, value_name = "DATASET")]
    pub out: PathBuf,
    /// Output size (square), 1 to 5792 (a dataset image holds at most 2²⁵ pixels).
    #[arg(long, default_value_t = 256)]
    pub size: u32,
    /// Share of the image the object's box leaves free on each side, 0 to 0.45 (0.2, as
    /// the single-image-to-3D peers prepare inputs, so generated side views stay inside).
    // Negative numbers are taken as values (and refused by the range check), so that
    // `--border -1` is not read as an unknown flag.
    #[arg(long, default_value_t = DEFAULT_BORDER, allow_negative_numbers = true)]
    pub border: f32,
    /// Sample the clip at this rate (frames per second, 0.001 to 10000); default: the
    /// clip's own.
    #[arg(long, allow_negative_numbers = true)]
    pub fps: Option<f32>,
    /// The rate of a folder of frames (a folder does not say), 0.001 to 10000.
    #[arg(long, default_value_t = clip::FOLDER_FPS, allow_negative_numbers = true)]
    pub folder_fps: f32,
    /// Keep frames from this time (seconds).
    #[arg(long, allow_negative_numbers = true)]
    pub start: Option<f32>,
    /// Keep frames before this time (seconds).
    #[arg(long, allow_negative_numbers = true)]
    pub end: Option<f32>,
    /// Keep this many frames, spread evenly over the selection.
    #[arg(long)]
    pub frames: Option<usize>,
    /// Where the object masks come from.
    #[arg(long, value_enum, default_value = "auto")]
    pub segment: Method,
    /// A folder of masks (white = object): for a folder of frames, one per frame with
    /// the same name; for a GIF or video, one per selected frame in order.
    #[arg(long, value_name = "DIR")]
    pub masks: Option<PathBuf>,
    /// ISNet for --segment isnet: the folder of the npm package
    /// @imgly/background-removal-data (AGPL-3.0, installed by you:
    /// `npm install @imgly/background-removal-data`), its dist/, or an assembled .onnx.
    #[arg(long, value_name = "PATH", env = "SKELGS_ISNET")]
    pub segment_model: Option<PathBuf>,
    /// Make six anchor views per frame with Zero-1-to-3 from this diffusers-layout folder
    /// (needs the `zero123` feature). Each frame's views are kept in <DATASET>.zero123/
    /// as they are made, so an interrupted run goes on at the next frame.
    #[arg(long, value_name = "WEIGHTS", conflicts_with_all = ["anchors_grid", "anchors_zero123pp"])]
    pub anchors_zero123: Option<PathBuf>,
    /// Make six anchor views per frame with Zero123++ from this diffusers-layout folder
    /// (sudo-ai/zero123plus-v1.1 or -v1.2, with --version; needs the `zero123`
    /// feature). Each frame's grid is kept in <DATASET>.zero123pp/ as it is made, so an
    /// interrupted run goes on at the next frame.
    #[arg(long, value_name = "WEIGHTS", conflicts_with = "anchors_grid")]
    pub anchors_zero123pp: Option<PathBuf>,
    /// Six anchor views per frame from Zero123++ grids made elsewhere (one 640x960 image
    /// per frame: for a folder of frames, named as the frame; otherwise in order).
    #[arg(long, value_name = "DIR")]
    pub anchors_grid: Option<PathBuf>,
    /// The Zero123++ version that made the grids (its elevations and field of view).
    #[arg(long, default_value = "1.2", value_parser = ["1.1", "1.2"])]
    pub version: String,
    /// Denoising steps of the generated anchor views (default: 50 DDIM steps for
    /// Zero-1-to-3, 75 Euler-ancestral steps for Zero123++).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Classifier-free guidance scale (default: 3 for Zero-1-to-3, 4 for Zero123++).
    #[arg(long)]
    pub guidance: Option<f64>,
    /// Where the prior runs: cpu, or cuda (a build with the `cuda` feature).
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: crate::fit_cmd::Device,
}

/// Which generator makes the anchor views, and its steps and guidance.
fn generator_settings(args: &PrepareArgs) -> (usize, f64) {
    let (steps, guidance) = if args.anchors_zero123pp.is_some() {
        (75, 4.0)
    } else {
        (50, 3.0)
    };
    (
        args.steps.unwrap_or(steps),
        args.guidance.unwrap_or(guidance),
    )
}

/// Zero-1-to-3's field of view (degrees) and camera distance.
pub const ZERO123_FOV: f32 = 49.1;
pub const ZERO123_RADIUS: f32 = 2.0;

fn camera(azimuth_deg: f32, elevation_deg: f32, size: u32, fov_deg: f32, radius: f32) -> Camera {
    Camera::orbit(
        Orbit {
            azimuth_deg,
            elevation_deg,
            radius,
        },
        size,
        size,
        fov_deg,
    )
}

/// The masks of the clip, with a progress bar for segmentation and a warning for the
/// plain-background estimate.
fn clip_masks(args: &PrepareArgs, clip: &Clip) -> Result<(Vec<Mask>, Method)> {
    let sources = Sources {
        folder: args.masks.clone(),
        isnet: args.segment_model.clone(),
    };
    let chosen = masking::resolve(args.segment, clip, &sources);
    if chosen == Method::Plain {
        eprintln!(
            "warning: no alpha channel, --masks or --segment-model: masks come from the border colour of a plain, \
             static background. Check the contact sheet (skelgs dataset show); for other footage install ISNet \
             (npm install @imgly/background-removal-data) and give --segment-model"
        );
    }
    let bar = (chosen == Method::Isnet)
        .then(|| crate::progress::bar(clip.frames.len() as u64, "segmenting (ISNet)", "frames"));
    let masks = masking::masks(clip, chosen, &sources, &args.input, || {
        if let Some(b) = &bar {
            b.inc(1)
        }
    })?;
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    Ok((masks, chosen))
}

/// The largest `--size`: the square output is the reference camera's image, which a
/// dataset holds to `MAX_IMAGE_PIXELS` (and the frames are cropped to it before the
/// dataset is written, so a larger one would size those allocations unchecked).
fn max_size() -> u32 {
    (skelgs_core::limits::MAX_IMAGE_PIXELS as f64).sqrt() as u32
}

fn check_size(size: u32) -> Result<()> {
    let max = max_size();
    anyhow::ensure!(
        (1..=max).contains(&size),
        "--size {size} is outside [1, {max}]: the output is size x size pixels, at most \
         MAX_IMAGE_PIXELS = {} (skelgs_core::limits)",
        skelgs_core::limits::MAX_IMAGE_PIXELS
    );
    Ok(())
}

pub fn run(args: &PrepareArgs) -> Result<()> {
    // Options are checked before the clip is read (the clip's own, in `clip::open`).
    crop::check_border(args.border).map_err(anyhow::Error::msg)?;
    check_size(args.size)?;
    let selection = Selection {
        start: args.start,
        end: args.end,
        fps: args.fps,
        frames: args.frames,
        folder_fps: Some(args.folder_fps),
    };
    let clip = clip::open(&args.input, &selection)?;
    let (masks, chosen) = clip_masks(args, &clip)?;
    let crop = Crop::around(&masks, args.border).with_context(|| {
        format!(
            "{}: the masks are empty in every frame",
            args.input.display()
        )
    })?;
    let size = args.size;
    // The clip's frames cut by the one crop, at `side`².
    let crop_at = |side: u32| -> Vec<image::RgbaImage> {
        clip.frames
            .iter()
            .zip(&masks)
            .map(|(f, m)| crop.apply(&f.image, m, side))
            .collect()
    };
    let cropped = crop_at(size);

    let mut views = vec![View {
        name: "ref".into(),
        role: Role::Reference,
        camera: camera(0.0, 0.0, size, ZERO123_FOV, ZERO123_RADIUS),
    }];
    let (steps, guidance) = generator_settings(args);
    let grids = match (&args.anchors_grid, &args.anchors_zero123pp) {
        (Some(dir), _) => {
            let files = clip::companions(&clip, dir, "Zero123++ grids")?;
            let images = files
                .iter()
                .map(|p| Ok((read_image(p)?, p.clone())))
                .collect::<Result<Vec<_>>>()?;
            Some(grid_anchors(args, &images, &cropped)?)
        }
        (None, Some(weights)) => {
            // Zero123++ is conditioned at 320² (its VAE processor's size).
            let inputs = crop_at(ZERO123PP_INPUT);
            let images = zero123pp_grids(args, weights, &inputs, steps, guidance)?;
            Some(grid_anchors(args, &images, &cropped)?)
        }
        (None, None) => None,
    };
    let anchor_views: Option<Vec<(f32, f32, f32, f32)>> = match (&grids, &args.anchors_zero123) {
        (Some((_, cameras)), _) => Some(cameras.clone()),
        (None, Some(_)) => Some(
            skelgs_core::dataset::ANCHOR_VIEWS
                .iter()
                .map(|&(az, el)| (az, el, ZERO123_FOV, ZERO123_RADIUS))
                .collect(),
        ),
        (None, None) => None,
    };
    for (i, &(az, el, fov, radius)) in anchor_views.iter().flatten().enumerate() {
        views.push(View {
            name: format!("anchor_{i}"),
            role: Role::Anchor,
            camera: camera(az, el, size, fov, radius),
        });
    }
    let anchors_text = match (
        &args.anchors_grid,
        &args.anchors_zero123,
        &args.anchors_zero123pp,
    ) {
        (Some(dir), _, _) => format!(
            "; anchors from Zero123++ v{} grids in {}",
            args.version,
            dir.display()
        ),
        (None, Some(w), _) => format!(
            "; anchors sampled from Zero-1-to-3 ({}), {steps} DDIM steps, guidance {guidance}",
            w.display(),
        ),
        (None, None, Some(w)) => format!(
            "; anchors from Zero123++ v{} ({}), {steps} Euler-ancestral steps, guidance {guidance}",
            args.version,
            w.display(),
        ),
        (None, None, None) => String::new(),
    };
    let info = DatasetInfo {
        name: args
            .out
            .file_name()
            .map_or("video".into(), |n| n.to_string_lossy().to_string()),
        frames: cropped.len(),
        fps: clip.fps,
        background: Vec3::ONE,
        views,
        source: format!(
            "skelgs prepare {}: {} frames, masks from {}{anchors_text}",
            clip.source,
            cropped.len(),
            chosen.describe()
        ),
    };
    let writer = DatasetWriter::create(&args.out, info)?;
    for (k, f) in cropped.iter().enumerate() {
        writer.write_frame(0, k, f.as_raw())?;
    }
    if let Some((tiles, _)) = &grids {
        for (k, frame_tiles) in tiles.iter().enumerate() {
            for (i, t) in frame_tiles.iter().enumerate() {
                writer.write_frame(i + 1, k, t.as_raw())?;
            }
        }
    } else if let Some(weights) = &args.anchors_zero123 {
        anchors(args, weights, &cropped, &writer, steps, guidance)?;
    }
    writer.finish()?;
    println!(
        "wrote {}: {} frames at {size}x{size} ({:.2} fps), masks from {}, reference view{}",
        args.out.display(),
        cropped.len(),
        clip.fps,
        chosen.describe(),
        if grids.is_some() {
            " and 6 Zero123++ anchor views"
        } else if args.anchors_zero123.is_some() {
            " and 6 Zero-1-to-3 anchor views"
        } else {
            " only"
        }
    );
    Ok(())
}

/// Per frame, the six anchor tiles of its Zero123++ grid at the dataset's size, and the
/// six cameras `(azimuth, elevation, fov, radius)`. The grids' camera distance is not
/// stated by Zero123++, so it is chosen to make the object as tall in the tiles as in
/// the reference view: the median mask height of the lower-elevation tiles against the
/// reference frames', through both fields of view.
type GridAnchors = (Vec<[image::RgbaImage; 6]>, Vec<(f32, f32, f32, f32)>);

/// An image file as RGBA, with the file named when it is not one (read as the clip's
/// frames are: size checked first, palette indices checked).
fn read_image(p: &Path) -> Result<image::RgbaImage> {
    Ok(clip::decode_image(p)?.to_rgba8())
}

/// `grids`: per frame its grid image and the file it came from (named in errors).
fn grid_anchors(
    args: &PrepareArgs,
    grids: &[(image::RgbaImage, PathBuf)],
    cropped: &[image::RgbaImage],
) -> Result<GridAnchors> {
    let version = grid::Version::parse(&args.version).expect("clap checks the version");
    let mut tiles = Vec::with_capacity(grids.len());
    for (img, p) in grids {
        let split = grid::split(img, p)?;
        tiles.push(split.map(|t| {
            image::imageops::resize(
                &t,
                args.size,
                args.size,
                image::imageops::FilterType::CatmullRom,
            )
        }));
    }
    let height_share = |img: &image::RgbaImage| -> Option<f32> {
        let (lo, hi) = img.enumerate_pixels().filter(|p| p.2[3] > 127).fold(
            None,
            |range: Option<(u32, u32)>, p| {
                Some(range.map_or((p.1, p.1), |(lo, hi)| (lo.min(p.1), hi.max(p.1))))
            },
        )?;
        Some((hi - lo + 1) as f32 / img.height() as f32)
    };
    let median = |mut v: Vec<f32>| -> Option<f32> {
        v.sort_by(f32::total_cmp);
        v.get(v.len() / 2).copied()
    };
    let reference = median(cropped.iter().filter_map(height_share).collect());
    let generated = median(
        tiles
            .iter()
            .flat_map(|t| [1usize, 3, 5].map(|i| height_share(&t[i])))
            .flatten()
            .collect(),
    );
    let half = |fov: f32| (fov.to_radians() / 2.0).tan();
    let radius = match (reference, generated) {
        (Some(r), Some(g)) if g > 0.0 => (ZERO123_RADIUS * half(ZERO123_FOV) * r
            / (half(version.fov_deg()) * g))
            .clamp(0.25 * ZERO123_RADIUS, 8.0 * ZERO123_RADIUS),
        _ => ZERO123_RADIUS,
    };
    let cameras = version
        .views()
        .iter()
        .map(|&(az, el)| (az, el, version.fov_deg(), radius))
        .collect();
    Ok((tiles, cameras))
}

/// Side of the frames Zero123++ is conditioned on.
const ZERO123PP_INPUT: u32 = 320;

/// Generated images kept per frame beside the dataset, in `<DATASET>.<kind>/`: each is
/// written through a temporary file renamed into place as soon as it is made, so an
/// interrupted run goes on at the next frame, and is named by a fingerprint of its
/// input and settings, so a changed input or setting makes a new image rather than
/// reusing an old one. The folder stays, to look at (and, for Zero123++, to give to
/// `--anchors-grid`).
#[cfg(feature = "zero123")]
struct FrameCache {
    dir: PathBuf,
    paths: Vec<PathBuf>,
    /// The size every image has.
    size: (u32, u32),
}

#[cfg(feature = "zero123")]
impl FrameCache {
    fn new(
        out: &Path,
        kind: &str,
        inputs: &[image::RgbaImage],
        settings: &str,
        size: (u32, u32),
    ) -> Result<FrameCache> {
        let mut name = out.file_name().unwrap_or_default().to_os_string();
        name.push(format!(".{kind}"));
        let dir = out.with_file_name(name);
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("{}: cannot create the folder", dir.display()))?;
        let paths = inputs
            .iter()
            .enumerate()
            .map(|(k, f)| {
                let key = fingerprint(&[f.as_raw(), settings.as_bytes(), &k.to_le_bytes()]);
                dir.join(format!("frame_{k:04}_{key:016x}.png"))
            })
            .collect();
        Ok(FrameCache { dir, paths, size })
    }

    fn done(&self, k: usize) -> bool {
        image::image_dimensions(&self.paths[k]).ok() == Some(self.size)
    }

    /// The frames still to make; says how many are made already.
    fn todo(&self, what: &str) -> usize {
        let todo = (0..self.paths.len()).filter(|&k| !self.done(k)).count();
        if todo < self.paths.len() {
            eprintln!(
                "{}: {} of {} {what} already made, going on with the rest",
                self.dir.display(),
                self.paths.len() - todo,
                self.paths.len()
            );
        }
        todo
    }

    fn store(&self, k: usize, img: &image::RgbaImage) -> Result<()> {
        let path = &self.paths[k];
        let tmp = path.with_extension("png.partial");
        img.save_with_format(&tmp, image::ImageFormat::Png)
            .and_then(|_| std::fs::rename(&tmp, path).map_err(image::ImageError::IoError))
            .with_context(|| format!("{}: cannot write", path.display()))
    }

    fn load(&self) -> Result<Vec<(image::RgbaImage, PathBuf)>> {
        self.paths
            .iter()
            .map(|p| Ok((read_image(p)?, p.clone())))
            .collect()
    }
}

/// FNV-1a of the parts, each followed by a separator byte.
#[cfg(feature = "zero123")]
fn fingerprint(parts: &[&[u8]]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for part in parts {
        for &b in part.iter().chain(&[0xff]) {
            h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}

/// One Zero123++ grid per frame, kept in `<DATASET>.zero123pp/` ([`FrameCache`]).
#[cfg(feature = "zero123")]
fn zero123pp_grids(
    args: &PrepareArgs,
    weights: &Path,
    inputs: &[image::RgbaImage],
    steps: usize,
    guidance: f64,
) -> Result<Vec<(image::RgbaImage, PathBuf)>> {
    use skelgs_prior::zero123pp::{composite_on_grey, Generate, SeededNoise, Zero123pp};
    let settings = format!("{} v{} {steps} {guidance}", weights.display(), args.version);
    let size = (grid::GRID_WIDTH, grid::GRID_HEIGHT);
    let cache = FrameCache::new(&args.out, "zero123pp", inputs, &settings, size)?;
    let todo = cache.todo("grids");
    if todo > 0 {
        let device = skelgs_prior::zero123::device(args.device.name())?;
        let model = Zero123pp::load(weights, &device)?;
        let opts = Generate {
            steps,
            guidance,
            ..Generate::default()
        };
        let bar = crate::progress::bar((todo * steps) as u64, "Zero123++ anchors", "steps");
        for (k, frame) in inputs.iter().enumerate() {
            if cache.done(k) {
                continue;
            }
            let t0 = std::time::Instant::now();
            let (w, h) = (frame.width() as usize, frame.height() as usize);
            let rgb = composite_on_grey(frame.as_raw());
            let grid = model.generate(
                (&rgb, w, h),
                &opts,
                &mut SeededNoise::new(k as u64),
                None,
                &mut |_, _| bar.inc(1),
            )?;
            cache.store(k, &grid_image(&grid)?)?;
            bar.set_message(format!(
                "Zero123++ anchors ({:.0} s/frame)",
                t0.elapsed().as_secs_f64()
            ));
        }
        bar.finish_and_clear();
    }
    cache.load()
}

/// A grid `[3, H, W]` in [0, 1] as an opaque 8-bit image.
#[cfg(feature = "zero123")]
fn grid_image(grid: &skelgs_prior::zero123::Tensor) -> Result<image::RgbaImage> {
    let (_, h, w) = grid.dims3()?;
    let v: Vec<f32> = grid.flatten_all()?.to_vec1()?;
    let n = w * h;
    Ok(image::RgbaImage::from_fn(w as u32, h as u32, |x, y| {
        let i = y as usize * w + x as usize;
        let c = |k: usize| skelgs_core::image_io::to_u8(v[k * n + i]);
        image::Rgba([c(0), c(1), c(2), 255])
    }))
}

#[cfg(not(feature = "zero123"))]
fn zero123pp_grids(
    _: &PrepareArgs,
    weights: &Path,
    _: &[image::RgbaImage],
    _: usize,
    _: f64,
) -> Result<Vec<(image::RgbaImage, PathBuf)>> {
    anyhow::bail!(
        "--anchors-zero123pp {} needs a skelgs built with the zero123 feature: cargo build --release --features zero123",
        weights.display()
    )
}

/// Six anchor views per frame from Zero-1-to-3, conditioned on that frame; each frame's
/// six views (side by side) kept in `<DATASET>.zero123/` ([`FrameCache`]).
#[cfg(feature = "zero123")]
fn anchors(
    args: &PrepareArgs,
    weights: &Path,
    frames: &[image::RgbaImage],
    writer: &DatasetWriter,
    steps: usize,
    guidance: f64,
) -> Result<()> {
    use skelgs_prior::zero123::{device, Zero123};
    use skelgs_prior::RelativeCamera;
    let size = frames.first().map_or(args.size, |f| f.width());
    let settings = format!("{} {steps} {guidance}", weights.display());
    let cache = FrameCache::new(&args.out, "zero123", frames, &settings, (6 * size, size))?;
    let todo = cache.todo("frames' views");
    if todo > 0 {
        let model = Zero123::load(weights, &device(args.device.name())?)?;
        let bar = crate::progress::bar((6 * todo) as u64, "Zero-1-to-3 anchors", "views");
        for (k, f) in frames.iter().enumerate() {
            if cache.done(k) {
                continue;
            }
            // Zero-1-to-3 is conditioned on the view composited over white.
            let rgb: Vec<u8> = f
                .pixels()
                .flat_map(|p| {
                    let a = p[3] as f32 / 255.0;
                    (0..3).map(move |c| (p[c] as f32 * a + 255.0 * (1.0 - a)).round() as u8)
                })
                .collect();
            let cond = model.condition_rgb8(&rgb, size as usize, size as usize)?;
            let mut strip = image::RgbaImage::new(6 * size, size);
            for (i, &(az, el)) in skelgs_core::dataset::ANCHOR_VIEWS.iter().enumerate() {
                let camera = RelativeCamera {
                    d_polar_deg: -el,
                    d_azimuth_deg: az,
                    d_radius: 0.0,
                };
                let view = model.novel_view(&cond, camera, steps, guidance, (k * 6 + i) as u64)?;
                let tile =
                    image::RgbaImage::from_raw(size, size, anchor_rgba(&view, size as usize))
                        .expect("a view of the frame's size");
                image::imageops::replace(&mut strip, &tile, (i as u32 * size) as i64, 0);
                bar.inc(1);
            }
            cache.store(k, &strip)?;
        }
        bar.finish_and_clear();
    }
    for (k, (strip, _)) in cache.load()?.iter().enumerate() {
        for i in 0..6u32 {
            let tile = image::imageops::crop_imm(strip, i * size, 0, size, size).to_image();
            writer.write_frame(i as usize + 1, k, tile.as_raw())?;
        }
    }
    Ok(())
}

#[cfg(not(feature = "zero123"))]
fn anchors(
    _: &PrepareArgs,
    weights: &Path,
    _: &[image::RgbaImage],
    _: &DatasetWriter,
    _: usize,
    _: f64,
) -> Result<()> {
    anyhow::bail!(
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
