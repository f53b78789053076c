//! `skelgs bench`: speed measurements (never asserted in tests).

use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use glam::Vec3;
use rayon::prelude::*;
use skelgs_render::{Gradients, Rasterizer};

use crate::scene_args::SceneArgs;
use crate::values;

/// Most timed iterations (or steps) a benchmark takes: more only overflows its loops.
const MAX_ITERS: usize = 1_000_000;

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Forward and backward time of the rasterizer: V views per step, rendered in parallel.
    Render(BenchRenderArgs),
    /// Latency of a motion edit: set a joint's rotation at a frame (with its falloff),
    /// pose the asset with the edited motion (LBS and the field) and render that frame.
    Edit(BenchEditArgs),
    /// Time of one SDS step of Zero-1-to-3 (UNet with guidance, VAE encoder forward and
    /// backward to the image): a model folder, or zero123-xl's full shapes with zero
    /// weights (no download needed). Needs the `zero123` feature.
    Sds(BenchSdsArgs),
    /// Time of our CPU convolution (im2col + GEMM) on the shapes of one SDS step: the
    /// VAE encoder's at 256² (one image; forward and input gradient) and the zero123
    /// UNet's at the 32² latent (the batch [cond, uncond]). Needs the `zero123` feature.
    Conv(BenchConvArgs),
    /// The studio as the page sees it: a studio on loopback driven over its WebSocket;
    /// latency from an orbit or a joint rotation to its frame, playback rate, bytes.
    Studio(BenchStudioArgs),
    /// Time of the paper's metrics on an eval's worth of images: LPIPS (AlexNet and
    /// VGG16) and CLIP ViT-B/32 of F frames × V views, and one 16-frame I3D window, at
    /// full size with random weights (no download). Needs the `metrics` feature.
    Metrics(BenchMetricsArgs),
    /// Time of ISNet segmentation per frame (`skelgs prepare --segment isnet`): the
    /// model of your @imgly/background-removal-data install on generated frames, with
    /// the time per operator type.
    Segment(BenchSegmentArgs),
    /// Time of Zero123++ denoising steps (reference pass + guided main pass) and of the
    /// rest of a generation (conditioning, decoding): a model folder, or v1.2's full
    /// shapes with random weights (no download). Needs the `zero123` feature.
    Zero123pp(BenchZero123ppArgs),
}

#[derive(Args, Debug)]
pub struct BenchZero123ppArgs {
    /// A Zero123++ folder; without it, v1.2's shapes with random weights.
    #[arg(long, value_name = "FOLDER")]
    pub model: Option<std::path::PathBuf>,
    /// Timed denoising steps (one generation of this many steps).
    #[arg(long, default_value_t = 2, value_parser = values::count(1, MAX_ITERS))]
    pub steps: usize,
    /// The grid's size.
    #[arg(long, value_name = "WxH", default_value = "640x960", value_parser = crate::scene_args::parse_size)]
    pub size: (u32, u32),
    /// Where to run: cpu, or cuda (a build with the `cuda` feature).
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: crate::fit_cmd::Device,
}

#[derive(Args, Debug)]
pub struct BenchSegmentArgs {
    /// The @imgly/background-removal-data folder, its dist/, or an assembled .onnx.
    #[arg(long, value_name = "PATH", env = "SKELGS_ISNET")]
    pub segment_model: std::path::PathBuf,
    /// Timed frames (after one warm-up).
    #[arg(long, default_value_t = 3, value_parser = values::count(1, MAX_ITERS))]
    pub iters: usize,
    /// Frame side, 16 to 4096 (the model itself always runs at its own input size).
    #[arg(long, default_value_t = 720, value_parser = clap::value_parser!(u32).range(16..=4096))]
    pub size: u32,
}

#[derive(Args, Debug)]
pub struct BenchMetricsArgs {
    /// Frames per view.
    #[arg(long, default_value_t = 32, value_parser = values::count(1, skelgs_core::limits::MAX_FRAMES))]
    pub frames: usize,
    /// Views.
    #[arg(long, default_value_t = 4, value_parser = values::count(1, skelgs_core::limits::MAX_VIEWS))]
    pub views: usize,
    /// Image side, 64 to 2048.
    #[arg(long, default_value_t = 256, value_parser = values::count(64, 2048))]
    pub size: usize,
}

#[derive(Args, Debug)]
pub struct BenchStudioArgs {
    /// An asset (with a skeletal motion, for the rotation figures).
    pub asset: std::path::PathBuf,
    /// Frame size.
    #[arg(long, value_name = "WxH", default_value = "512x512", value_parser = crate::scene_args::parse_size)]
    pub size: (u32, u32),
    /// Timed messages of each kind (after two warm-up ones).
    #[arg(long, default_value_t = 40, value_parser = values::count(1, MAX_ITERS))]
    pub iters: usize,
}

#[derive(Args, Debug)]
pub struct BenchSdsArgs {
    /// A zero123 folder; without it, zero123-xl's shapes with random weights.
    #[arg(long, value_name = "FOLDER")]
    pub model: Option<std::path::PathBuf>,
    /// Timed steps (after one warm-up).
    #[arg(long, default_value_t = 3, value_parser = values::count(1, MAX_ITERS))]
    pub iters: usize,
    /// Also time the step with candle-transformers' UNet (the before of ours), and with
    /// it and candle's autograd through the VAE encoder (which computes every frozen
    /// kernel's gradient too): the before of the input-only backward.
    #[arg(long)]
    pub baseline: bool,
    /// Where to run: cpu, or cuda (a build with the `cuda` feature; there the UNet is
    /// candle's, as a fit uses it, and `--baseline` adds only the autograd encoder).
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: crate::fit_cmd::Device,
}

#[derive(Args, Debug)]
pub struct BenchConvArgs {
    /// Timed calls per shape (after one warm-up); the minimum is reported.
    #[arg(long, default_value_t = 5, value_parser = values::count(1, MAX_ITERS))]
    pub iters: usize,
}

#[derive(Args, Debug)]
pub struct BenchEditArgs {
    /// An asset with a skeletal motion.
    pub asset: std::path::PathBuf,
    /// Render size (square), 16 to 4096.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u32).range(16..=4096))]
    pub size: u32,
    /// Timed edits (after two warm-up ones).
    #[arg(long, default_value_t = 50, value_parser = values::count(1, MAX_ITERS))]
    pub iters: usize,
}

#[derive(Args, Debug)]
pub struct BenchRenderArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    /// Views per step, on an orbit evenly spaced in azimuth (a training step of a later
    /// stage renders the reference and anchor views together).
    #[arg(long, default_value_t = 1, value_parser = values::count(1, skelgs_core::limits::MAX_VIEWS))]
    pub views: usize,
    /// Timed steps (after two warm-up steps).
    #[arg(long, default_value_t = 20, value_parser = values::count(1, MAX_ITERS))]
    pub iters: usize,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    /// Also time each pass of the first view on its own (projection, binning,
    /// compositing, compositing backward, per-Gaussian reduction, projection backward).
    #[arg(long)]
    pub passes: bool,
    /// Also write the benchmark's scene to FOLDER, so that another renderer can be timed
    /// on exactly it: `gaussians.ply` (3DGS PLY), `camera_VV.json` (docs/formats.md) and
    /// `render_VV.png` (this rasterizer's image of view VV, white background).
    #[arg(long, value_name = "FOLDER")]
    pub save_scene: Option<std::path::PathBuf>,
}

pub fn run(cmd: &BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Render(args) => bench_render(args),
        BenchCommand::Edit(args) => bench_edit(args),
        BenchCommand::Sds(args) => bench_sds(args),
        BenchCommand::Conv(args) => bench_conv(args),
        BenchCommand::Studio(args) => bench_studio(args),
        BenchCommand::Metrics(args) => bench_metrics(args),
        BenchCommand::Segment(args) => bench_segment(args),
        BenchCommand::Zero123pp(args) => bench_zero123pp(args),
    }
}

/// The process's resident-memory high-water mark in GB (Linux: `VmHWM`).
fn peak_resident_gb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb * 1024.0 / 1e9)
}

fn bench_segment(args: &BenchSegmentArgs) -> Result<()> {
    anyhow::ensure!(args.iters >= 1, "--iters must be at least 1");
    anyhow::ensure!(
        (16..=4096).contains(&args.size),
        "--size must be 16 to 4096"
    );
    let t = std::time::Instant::now();
    let net = skelgs_input::isnet::Isnet::load(&args.segment_model)?;
    println!(
        "ISNet from {} loaded in {:.2} s; input {}², {} threads",
        args.segment_model.display(),
        t.elapsed().as_secs_f64(),
        net.input_side(),
        rayon::current_num_threads()
    );
    let s = args.size;
    let frame = image::RgbaImage::from_fn(s, s, |x, y| {
        let inside = (x as i64 - s as i64 / 2).pow(2) + (y as i64 - s as i64 / 2).pow(2)
            < (s as i64 / 4).pow(2);
        if inside {
            image::Rgba([200, 60, 40, 255])
        } else {
            image::Rgba([(x * 255 / s) as u8, (y * 255 / s) as u8, 120, 255])
        }
    });
    net.probability(&frame)?;
    let mut times = Vec::new();
    for _ in 0..args.iters {
        let t = std::time::Instant::now();
        net.probability(&frame)?;
        times.push(t.elapsed().as_secs_f64());
    }
    let mean = times.iter().sum::<f64>() / times.len() as f64;
    let min = times.iter().cloned().fold(f64::INFINITY, f64::min);
    println!(
        "per frame ({s}x{s}): mean {mean:.2} s, min {min:.2} s over {} frames; peak memory {:.2} GB",
        args.iters,
        peak_resident_gb().unwrap_or(f64::NAN)
    );
    Ok(())
}

#[cfg(not(feature = "metrics"))]
fn bench_metrics(_: &BenchMetricsArgs) -> Result<()> {
    anyhow::bail!("this skelgs was built without the metrics feature: cargo build --release --features skelgs/metrics")
}

#[cfg(feature = "metrics")]
fn bench_metrics(args: &BenchMetricsArgs) -> Result<()> {
    use skelgs_metrics::{ClipSimilarity, I3d, Lpips, LpipsNet, RgbU8};
    anyhow::ensure!(
        args.frames >= 1 && args.views >= 1,
        "--frames and --views must be at least 1"
    );
    anyhow::ensure!(
        (64..=2048).contains(&args.size),
        "--size must be 64 to 2048"
    );
    let n = args.frames * args.views;
    let s = args.size;
    // Smooth images that differ pair by pair.
    let image = |k: usize, shift: f32| {
        let data = (0..s * s * 3)
            .map(|i| {
                let (x, y, c) = ((i / 3) % s, i / 3 / s, i % 3);
                let v = ((x as f32 * 0.05 + k as f32 + shift).sin()
                    * (y as f32 * 0.04 + c as f32).cos()
                    + 1.0)
                    * 127.5;
                v as u8
            })
            .collect();
        RgbU8::new(s, s, data).expect("sized")
    };
    let pairs: Vec<(RgbU8, RgbU8)> = (0..n).map(|k| (image(k, 0.0), image(k, 0.3))).collect();
    println!(
        "{} pairs at {s}x{s} ({} frames x {} views), {} threads",
        n,
        args.frames,
        args.views,
        rayon::current_num_threads()
    );
    for net in [LpipsNet::Alex, LpipsNet::Vgg] {
        let m = Lpips::random(net)?;
        let t = std::time::Instant::now();
        for (a, b) in &pairs {
            m.distance(a, b)?;
        }
        let secs = t.elapsed().as_secs_f64();
        println!(
            "LPIPS {:<5}  {:8.2} s  ({:6.1} ms per pair)",
            net.name(),
            secs,
            1e3 * secs / n as f64
        );
    }
    let clip = ClipSimilarity::random(false)?;
    let t = std::time::Instant::now();
    for (a, b) in &pairs {
        clip.similarity(a, b)?;
    }
    let secs = t.elapsed().as_secs_f64();
    println!(
        "CLIP B/32    {:8.2} s  ({:6.1} ms per pair)",
        secs,
        1e3 * secs / n as f64
    );
    let i3d = I3d::random()?;
    let clip16: Vec<RgbU8> = (0..16).map(|k| image(k, 0.0)).collect();
    let t = std::time::Instant::now();
    i3d.logits(&clip16)?;
    println!(
        "I3D window   {:8.2} s  (16 frames at 224², one clip)",
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

fn bench_studio(args: &BenchStudioArgs) -> Result<()> {
    anyhow::ensure!(args.iters >= 1, "--iters must be at least 1");
    let r = skelgs_studio::bench::run(&args.asset, args.size.0, args.size.1, args.iters)?;
    let pct = |v: &[f64], p: usize| v.get(v.len() * p / 100).copied().unwrap_or(f64::NAN);
    println!(
        "studio: {} Gaussians at {}x{}",
        r.gaussians, r.width, r.height
    );
    println!(
        "orbit  → frame: median {:7.1} ms, p90 {:7.1} ms",
        skelgs_studio::bench::median(&r.orbit_ms),
        pct(&r.orbit_ms, 90)
    );
    if r.rotate_ms.is_empty() {
        println!("rotate → frame: (the asset has no skeletal motion)");
    } else {
        println!(
            "rotate → frame: median {:7.1} ms, p90 {:7.1} ms",
            skelgs_studio::bench::median(&r.rotate_ms),
            pct(&r.rotate_ms, 90)
        );
    }
    println!(
        "playback: {:.1} frames/s received (clip {:.0} fps); scrubbing {:.1} frames/s (a new frame per message)",
        r.playback_fps, r.clip_fps, r.scrub_fps
    );
    println!(
        "per frame: {:.0} bytes of JPEG; server pose {:.1} + render {:.1} + encode {:.1} ms (medians)",
        r.mean_bytes, r.server_ms[0], r.server_ms[1], r.server_ms[2]
    );
    Ok(())
}

/// Writes the scene, its cameras and this rasterizer's images of it (`--save-scene`).
fn save_scene(
    dir: &std::path::Path,
    g: &skelgs_core::Gaussians,
    cameras: &[skelgs_core::Camera],
    bg: Vec3,
) -> Result<()> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("cannot create the folder {}", dir.display()))?;
    skelgs_core::ply::write_ply(&dir.join("gaussians.ply"), g)?;
    let mut r = Rasterizer::new();
    for (v, cam) in cameras.iter().enumerate() {
        cam.save(&dir.join(format!("camera_{v:02}.json")))?;
        r.forward(g, cam, bg);
        skelgs_core::image_io::save_png(
            &dir.join(format!("render_{v:02}.png")),
            cam.width,
            cam.height,
            &r.rendered.image,
            None,
        )?;
    }
    tracing::info!(
        "wrote the scene and {} view(s) to {}",
        cameras.len(),
        dir.display()
    );
    Ok(())
}

fn bench_render(args: &BenchRenderArgs) -> Result<()> {
    anyhow::ensure!(
        args.views >= 1 && args.iters >= 1,
        "--views and --iters must be at least 1"
    );
    let g = args.scene.gaussians()?;
    let cameras = (0..args.views)
        .map(|v| {
            args.scene
                .camera
                .camera(360.0 * v as f32 / args.views as f32)
        })
        .collect::<Result<Vec<_>>>()?;
    let mut views: Vec<(Rasterizer, Gradients)> = cameras
        .iter()
        .map(|_| (Rasterizer::new(), Gradients::zeros_like(&g)))
        .collect();
    // A dense upstream gradient, like an L2 loss's.
    let d: Vec<(Vec<f32>, Vec<f32>)> = cameras
        .iter()
        .map(|c| {
            let n = c.pixel_count();
            (
                (0..3 * n).map(|i| ((i % 7) as f32 - 3.0) * 0.1).collect(),
                (0..n).map(|i| ((i % 5) as f32 - 2.0) * 0.1).collect(),
            )
        })
        .collect();
    let bg = Vec3::ONE;
    if let Some(dir) = &args.save_scene {
        save_scene(dir, &g, &cameras, bg)?;
    }
    let mut total = Gradients::zeros_like(&g);
    let (mut fwd, mut bwd, mut intersections) = (0.0f64, 0.0f64, 0usize);
    // The fastest single step too: on a shared machine a slow spell inflates the mean
    // of a run, and the fastest step of each build is the steadier comparison.
    let (mut fwd_min, mut bwd_min) = (f64::INFINITY, f64::INFINITY);
    for iter in 0..args.iters + 2 {
        let t0 = Instant::now();
        views
            .par_iter_mut()
            .zip(&cameras)
            .for_each(|((r, _), cam)| {
                r.forward(&g, cam, bg);
            });
        let t1 = Instant::now();
        views
            .par_iter_mut()
            .zip(&d)
            .for_each(|((r, grads), (di, da))| {
                grads.reset(&g);
                r.backward(&g, di, da, grads);
            });
        total.reset(&g);
        for (_, grads) in &views {
            total.add(grads);
        }
        let t2 = Instant::now();
        if iter >= 2 {
            let (f, b) = ((t1 - t0).as_secs_f64() * 1e3, (t2 - t1).as_secs_f64() * 1e3);
            (fwd, bwd) = (fwd + f, bwd + b);
            (fwd_min, bwd_min) = (fwd_min.min(f), bwd_min.min(b));
            intersections += views
                .iter()
                .map(|(r, _)| r.bins.intersections())
                .sum::<usize>();
        }
    }
    let iters = args.iters as f64;
    let (forward_ms, backward_ms) = (fwd / iters, bwd / iters);
    let fps = 1e3 * args.views as f64 / forward_ms;
    let per_frame = intersections as f64 / (iters * args.views as f64);
    let (w, h) = (cameras[0].width, cameras[0].height);
    let passes = args.passes.then(|| {
        let (di, da) = &d[0];
        pass_times(&g, &cameras[0], bg, di, da, args.iters)
    });
    if args.json {
        let mut report = serde_json::json!({
            "forward_ms": forward_ms, "backward_ms": backward_ms, "fps": fps,
            "forward_fastest_ms": fwd_min, "backward_fastest_ms": bwd_min,
            "gaussians": g.len(), "intersections": per_frame.round() as u64,
            "views": args.views, "width": w, "height": h, "iters": args.iters,
            "threads": rayon::current_num_threads(),
            "kernels": skelgs_core::simd::kernels().name(),
        });
        if let Some(passes) = &passes {
            let passes: serde_json::Map<String, serde_json::Value> = passes
                .iter()
                .map(|&(name, ms)| (name.into(), ms.into()))
                .collect();
            report["passes_ms"] = passes.into();
        }
        println!("{report}");
    } else {
        println!(
            "{} Gaussians, {w}x{h}, {} view(s) per step, {} threads, {} kernels, {} steps",
            g.len(),
            args.views,
            rayon::current_num_threads(),
            skelgs_core::simd::kernels().name(),
            args.iters
        );
        println!("forward   {forward_ms:9.2} ms per step  ({fps:.1} frames/s)");
        println!("backward  {backward_ms:9.2} ms per step");
        println!("total     {:9.2} ms per step", forward_ms + backward_ms);
        println!("fastest step: forward {fwd_min:.2} ms, backward {bwd_min:.2} ms");
        println!("tile intersections per frame: {}", per_frame.round());
        for (name, ms) in passes.iter().flatten() {
            println!("  {name:<22} {ms:8.2} ms");
        }
    }
    Ok(())
}

/// Mean milliseconds of each rasterizer pass of one view, run one after another as
/// `Rasterizer::forward` and `backward` run them.
fn pass_times(
    g: &skelgs_core::Gaussians,
    camera: &skelgs_core::Camera,
    bg: Vec3,
    d_image: &[f32],
    d_alpha: &[f32],
    iters: usize,
) -> [(&'static str, f64); 6] {
    use skelgs_render::{composite, project};
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut r = Rasterizer::new();
    let (mut pairs, mut screen, mut grads) = (Vec::new(), Vec::new(), Gradients::zeros_like(g));
    let mut sums = [0.0f64; 6];
    for iter in 0..iters + 2 {
        let mut t = Instant::now();
        let mut lap = |i: usize| {
            let now = Instant::now();
            if iter >= 2 {
                sums[i] += (now - t).as_secs_f64() * 1e3;
            }
            t = now;
        };
        project::project(g, camera, &mut r.projected);
        lap(0);
        r.bins.build(&r.projected, camera.width, camera.height);
        lap(1);
        composite::forward(&r.bins, &r.projected, w, h, bg, &mut r.rendered);
        lap(2);
        composite::backward(
            &r.bins,
            &r.projected,
            w,
            h,
            bg,
            &r.rendered,
            d_image,
            d_alpha,
            &mut pairs,
        );
        lap(3);
        composite::reduce_pairs(&r.bins, &pairs, g.len(), &mut screen);
        lap(4);
        project::project_backward(g, camera, &r.projected, &screen, &mut grads);
        lap(5);
        grads.reset(g);
    }
    let names = [
        "projection",
        "binning",
        "compositing",
        "compositing backward",
        "reduction",
        "projection backward",
    ];
    std::array::from_fn(|i| (names[i], sums[i] / iters as f64))
}

fn bench_edit(args: &BenchEditArgs) -> Result<()> {
    let asset = skelgs_fit::asset::Asset::open(&args.asset)?;
    let (Some(skeleton), Some(motion)) = (asset.skeleton()?, asset.motion()?) else {
        anyhow::bail!("{} has no skeletal motion to edit", args.asset.display());
    };
    let animator = asset.animator()?;
    let baked = motion.baked(&skeleton);
    // The datasets' camera: radius 2, fx = 280 at 256².
    let cam = skelgs_synth::dataset::orbit_camera(0.0, 10.0, args.size);
    let frame = motion.frames / 2;
    let joint = skeleton.len() / 2;
    let mut r = Rasterizer::new();
    let (mut edit_ms, mut pose_ms, mut render_ms) = (Vec::new(), Vec::new(), Vec::new());
    for iter in 0..args.iters + 2 {
        let angle = 5.0 + iter as f32;
        let t0 = Instant::now();
        let mut m = baked.clone();
        m.set_rotation(
            joint,
            frame..=frame,
            glam::Quat::from_rotation_x(angle.to_radians()),
            4,
        )?;
        let t1 = Instant::now();
        let g = animator.gaussians_with(Some(&m), frame);
        let t2 = Instant::now();
        r.forward(&g, &cam, Vec3::ONE);
        let t3 = Instant::now();
        if iter >= 2 {
            edit_ms.push((t1 - t0).as_secs_f64() * 1e3);
            pose_ms.push((t2 - t1).as_secs_f64() * 1e3);
            render_ms.push((t3 - t2).as_secs_f64() * 1e3);
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (e, p, rr) = (
        median(&mut edit_ms),
        median(&mut pose_ms),
        median(&mut render_ms),
    );
    println!(
        "{} Gaussians, {} joints, {} frames, {}x{}, field {}; medians of {} edits:",
        asset.canonical.len(),
        skeleton.len(),
        motion.frames,
        args.size,
        args.size,
        if animator.deformation.is_some() {
            "on"
        } else {
            "off"
        },
        args.iters
    );
    println!("edit (set rotation, falloff window 4)  {e:8.3} ms");
    println!("pose (LBS + field)                     {p:8.3} ms");
    println!("render                                 {rr:8.3} ms");
    println!(
        "edit + re-render                       {:8.3} ms",
        e + p + rr
    );
    Ok(())
}

#[cfg(feature = "zero123")]
fn bench_sds(args: &BenchSdsArgs) -> Result<()> {
    use skelgs_prior::zero123::{EncoderBackward, LoadOptions, UnetKernels};
    anyhow::ensure!(args.iters >= 1, "--iters must be at least 1");
    let device = skelgs_prior::zero123::device(args.device.name())?;
    // The UNet a fit runs on this device first; the baselines use candle's.
    let unet = LoadOptions::for_device(&device).unet;
    let mut kinds = vec![(EncoderBackward::InputOnly, unet)];
    if args.baseline {
        if unet != UnetKernels::Candle {
            kinds.push((EncoderBackward::InputOnly, UnetKernels::Candle));
        }
        kinds.push((EncoderBackward::Autograd, UnetKernels::Candle));
    }
    println!(
        "{}, {}, {} threads",
        args.model
            .as_ref()
            .map_or("zero123-xl shapes, random weights".to_string(), |m| m
                .display()
                .to_string()),
        args.device.name(),
        rayon::current_num_threads()
    );
    for (backward, unet) in kinds {
        bench_sds_with(args, &device, backward, unet)?;
    }
    // The high-water mark of the process (every configuration above, loaded one at a
    // time).
    if let Some(gb) = peak_resident_gb() {
        println!("peak memory (resident)          {gb:8.2} GB");
    }
    Ok(())
}

/// One SDS configuration: load, condition, then the median step and its parts.
#[cfg(feature = "zero123")]
fn bench_sds_with(
    args: &BenchSdsArgs,
    device: &skelgs_prior::zero123::Device,
    encoder_backward: skelgs_prior::zero123::EncoderBackward,
    unet: skelgs_prior::zero123::UnetKernels,
) -> Result<()> {
    use skelgs_prior::zero123::{seeded_normal, LoadOptions, Zero123};
    use skelgs_prior::RelativeCamera;
    let t0 = Instant::now();
    let model = match &args.model {
        Some(f) => {
            let options = LoadOptions {
                encoder_backward,
                unet,
                ..LoadOptions::for_device(device)
            };
            Zero123::load_with(f, device, options)?
        }
        None => Zero123::full_size_random(device, encoder_backward, unet)?,
    };
    let load_s = t0.elapsed().as_secs_f64();
    let s = model.image_size;
    let image = seeded_normal(1, &[1, 3, s, s], device)?;
    let image = skelgs_prior::zero123::clamp01(&image)?;
    let pixels = model.clip_pixels(&vec![128u8; 3 * s * s], s, s)?;
    let t1 = Instant::now();
    let cond = model.condition(&pixels, &image)?;
    let cond_s = t1.elapsed().as_secs_f64();
    let camera = RelativeCamera {
        d_polar_deg: 10.0,
        d_azimuth_deg: 45.0,
        d_radius: 0.0,
    };
    let noise = seeded_normal(2, &[1, 4, model.latent_size, model.latent_size], device)?;
    // Each iteration times a whole step, then its UNet and its encoder forward apart;
    // the parts are reported as minima, the figure least disturbed by other work on
    // the machine.
    let projected = model.project(&cond.image_embeds, &[camera])?;
    let (mut steps, mut unets, mut encodes) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..args.iters + 1 {
        let t = Instant::now();
        let parts = model.sds_parts(&image, &cond, camera, 500, &noise, 5.0)?;
        let step_s = t.elapsed().as_secs_f64();
        anyhow::ensure!(parts.loss.is_finite(), "the SDS loss is not finite");
        // A GPU runs the kernels asynchronously: each timed part ends by waiting for
        // them (a no-op on the CPU).
        let t = Instant::now();
        model.eps(&noise, &cond, &projected, 500)?;
        device.synchronize()?;
        let unet_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        model.encode_mean(&image)?;
        device.synchronize()?;
        let encode_s = t.elapsed().as_secs_f64();
        if i > 0 {
            steps.push(step_s);
            unets.push(unet_s);
            encodes.push(encode_s);
        }
    }
    let min = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    let (step_s, unet_s, encode_s) = (min(&steps), min(&unets), min(&encodes));
    steps.sort_by(f64::total_cmp);
    println!(
        "UNet: {unet:?}; encoder backward: {encoder_backward:?}; image {s}², latent {}²",
        model.latent_size
    );
    println!("  load                          {load_s:8.2} s");
    println!("  conditioning (CLIP + VAE)     {cond_s:8.2} s");
    println!(
        "  SDS step, median of {}        {:8.2} s",
        steps.len(),
        steps[steps.len() / 2]
    );
    println!(
        "  SDS step, min of {}           {step_s:8.2} s",
        steps.len()
    );
    println!("    UNet, batch [cond, uncond]  {unet_s:8.2} s");
    println!("    VAE encoder forward         {encode_s:8.2} s");
    println!(
        "    encoder backward (rest)     {:8.2} s",
        step_s - unet_s - encode_s
    );
    Ok(())
}

/// Minimum time and GFLOP/s of each convolution shape of an SDS step.
#[cfg(feature = "zero123")]
fn bench_conv(args: &BenchConvArgs) -> Result<()> {
    use skelgs_prior::kernels::conv::{
        backward_kernel, conv2d_input_grad_into, conv2d_into, ConvShape,
    };
    anyhow::ensure!(args.iters >= 1, "--iters must be at least 1");
    // (what, c_in, c_out, side, k, padding, stride, batch, input gradient)
    let shapes = [
        ("VAE level 1", 128, 128, 256, 3, 1, 1, 1, false),
        (
            "VAE level 1, input gradient",
            128,
            128,
            256,
            3,
            1,
            1,
            1,
            true,
        ),
        ("VAE conv_in, input gradient", 3, 128, 256, 3, 1, 1, 1, true),
        ("VAE downsampler 1", 128, 128, 257, 3, 0, 2, 1, false),
        (
            "VAE downsampler 1, input gradient",
            128,
            128,
            257,
            3,
            0,
            2,
            1,
            true,
        ),
        ("VAE level 2", 256, 256, 128, 3, 1, 1, 1, false),
        (
            "VAE level 2, input gradient",
            256,
            256,
            128,
            3,
            1,
            1,
            1,
            true,
        ),
        ("VAE level 3", 512, 512, 64, 3, 1, 1, 1, false),
        ("VAE level 4", 512, 512, 32, 3, 1, 1, 1, false),
        ("UNet level 1 (32²)", 320, 320, 32, 3, 1, 1, 2, false),
        ("UNet level 2 (16²)", 640, 640, 16, 3, 1, 1, 2, false),
        ("UNet level 3 (8²)", 1280, 1280, 8, 3, 1, 1, 2, false),
        ("UNet level 4 (4²)", 1280, 1280, 4, 3, 1, 1, 2, false),
        (
            "UNet up, skip concatenated (4²)",
            2560,
            1280,
            4,
            3,
            1,
            1,
            2,
            false,
        ),
    ];
    println!(
        "our CPU convolution, {} threads, minimum of {} calls:",
        rayon::current_num_threads(),
        args.iters
    );
    for (what, c_in, c_out, side, k, padding, stride, batch, input_grad) in shapes {
        let s = ConvShape {
            c_in,
            h: side,
            w: side,
            c_out,
            k,
            padding,
            pad_end: 0,
            stride,
            dilation: 1,
        };
        let per_image = c_in * side * side;
        let input: Vec<f32> = (0..batch * per_image)
            .map(|i| (i % 7) as f32 * 0.1)
            .collect();
        let kernel: Vec<f32> = (0..c_out * c_in * k * k)
            .map(|i| (i % 5) as f32 * 0.01)
            .collect();
        let bias = vec![0.1f32; c_out];
        let backward = backward_kernel(&kernel, &s);
        let mut input_grad_out = vec![0f32; batch * per_image];
        let grad = vec![0.01f32; batch * c_out * s.out_h() * s.out_w()];
        let mut out = vec![0f32; batch * c_out * s.out_h() * s.out_w()];
        let mut best = f64::INFINITY;
        for i in 0..args.iters + 1 {
            let t = Instant::now();
            if input_grad {
                conv2d_input_grad_into(&grad, batch, &backward, &s, &mut input_grad_out);
            } else {
                conv2d_into(&input, batch, &kernel, Some(&bias), &s, &mut out);
            }
            if i > 0 {
                best = best.min(t.elapsed().as_secs_f64());
            }
        }
        let flops = 2.0 * (batch * c_out * c_in * k * k * s.out_h() * s.out_w()) as f64;
        println!(
            "  {what:<36} {c_in:>4} → {c_out:<4} {side:>3}² ×{batch}  {:8.2} ms  {:6.1} GFLOP/s",
            best * 1e3,
            flops / best / 1e9
        );
    }
    Ok(())
}

#[cfg(not(feature = "zero123"))]
fn bench_conv(_: &BenchConvArgs) -> Result<()> {
    anyhow::bail!("this skelgs was built without the zero123 feature: cargo build --release --features zero123")
}

#[cfg(feature = "zero123")]
fn bench_zero123pp(args: &BenchZero123ppArgs) -> Result<()> {
    use skelgs_prior::zero123pp::{Generate, SeededNoise, Zero123pp};
    let device = skelgs_prior::zero123::device(args.device.name())?;
    let t0 = Instant::now();
    let model = match &args.model {
        Some(f) => Zero123pp::load(f, &device)?,
        None => Zero123pp::full_size_random(&device)?,
    };
    let load_s = t0.elapsed().as_secs_f64();
    let opts = Generate {
        steps: args.steps.max(1),
        width: args.size.0 as usize,
        height: args.size.1 as usize,
        ..Generate::default()
    };
    // A grey disc on white, 320² (the input's size does not change the work).
    let side = 320usize;
    let rgb: Vec<u8> = (0..side * side)
        .flat_map(|i| {
            let (x, y) = ((i % side) as f64 - 160.0, (i / side) as f64 - 160.0);
            let v = if x * x + y * y < 100.0 * 100.0 {
                90
            } else {
                255
            };
            [v, v, v]
        })
        .collect();
    let mut marks = vec![];
    let t1 = Instant::now();
    let mut last = Instant::now();
    let grid = model.generate(
        (&rgb, side, side),
        &opts,
        &mut SeededNoise::new(1),
        None,
        &mut |_, _| {
            marks.push(last.elapsed().as_secs_f64());
            last = Instant::now();
        },
    )?;
    let total_s = t1.elapsed().as_secs_f64();
    anyhow::ensure!(
        grid.flatten_all()?
            .to_vec1::<f32>()?
            .iter()
            .all(|v| v.is_finite()),
        "the grid is not finite"
    );
    // The first mark also holds the conditioning (VAE encoder, CLIP, text).
    let steps: Vec<f64> = marks.iter().skip(1).copied().collect();
    let step_s = if steps.is_empty() {
        marks[0]
    } else {
        steps.iter().sum::<f64>() / steps.len() as f64
    };
    println!(
        "{}, {}×{} grid, latent {}×{}, {} on {}, {} threads",
        args.model
            .as_ref()
            .map_or("Zero123++ v1.2 shapes, random weights".to_string(), |m| m
                .display()
                .to_string()),
        opts.width,
        opts.height,
        opts.width / model.vae_factor,
        opts.height / model.vae_factor,
        format!("{:?}", model.dtype).to_lowercase(),
        args.device.name(),
        rayon::current_num_threads()
    );
    println!("  load                          {load_s:8.2} s");
    println!(
        "  denoising step (ref + guided) {step_s:8.2} s (mean of {})",
        steps.len().max(1)
    );
    println!(
        "  rest (conditioning, decode)   {:8.2} s",
        total_s - step_s * opts.steps as f64
    );
    println!(
        "  generation of {} steps        {total_s:8.2} s",
        opts.steps
    );
    if let Some(gb) = peak_resident_gb() {
        println!("  peak memory (resident)        {gb:8.2} GB");
    }
    Ok(())
}

#[cfg(not(feature = "zero123"))]
fn bench_zero123pp(_: &BenchZero123ppArgs) -> Result<()> {
    anyhow::bail!("this skelgs was built without the zero123 feature: cargo build --release --features zero123")
}

#[cfg(not(feature = "zero123"))]
fn bench_sds(_: &BenchSdsArgs) -> Result<()> {
    anyhow::bail!("this skelgs was built without the zero123 feature: cargo build --release --features zero123")
}
