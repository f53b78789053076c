//! `skelgs`: editable 4D generation with skeleton-driven 3D Gaussians.

mod ablate_cmd;
mod asset_cmd;
mod bench_cmd;
mod consistent4d;
mod dataset_cmd;
mod demo_cmd;
mod edit_cmd;
mod eval_cmd;
mod export_cmd;
mod fit_cmd;
mod metrics_cmd;
mod overlay;
mod perceptual;
mod prepare_cmd;
mod prior_cmd;
mod progress;
mod render_cmd;
mod rig_cmd;
mod scene_args;
mod studio_cmd;
mod synth_cmd;
mod values;
mod video;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "skelgs",
    version,
    about = "Editable 4D generation with skeleton-driven 3D Gaussians"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The whole job on a built-in example: synthesise a subject, fit it, evaluate it,
    /// export GLB and BVH, render a turntable and an edited motion; prints where
    /// everything is.
    Demo(demo_cmd::DemoArgs),
    /// Fit an asset to a dataset: canonical Gaussians (static), skeleton and weights (rig),
    /// per-frame joint poses (rigid), and the non-rigid field on top (nonrigid).
    Fit(fit_cmd::FitArgs),
    /// Fit the three motion models (full, rigid only, non-rigid only) from one static
    /// stage and tabulate their quality, size and time (the paper's Table 3).
    Ablate(ablate_cmd::AblateArgs),
    /// Edit an asset's motion: pose joints at key frames (with a smooth falloff), move
    /// the root, retime; no optimisation.
    Edit(edit_cmd::EditArgs),
    /// Edit an asset's motion in the browser: pose joints with a gizmo or sliders, retime,
    /// undo, save and export; rendered live on this machine (open it over SSH with -L).
    Studio(studio_cmd::StudioArgs),
    /// Export an asset: GLB (armature, skin, animation, proxy mesh, Gaussians), BVH, or
    /// the deformed Gaussians of every frame as PLY.
    Export(export_cmd::ExportArgs),
    /// Put a motion from a GLB or BVH (e.g. edited in Blender) onto an asset's skeleton.
    ImportMotion(export_cmd::ImportMotionArgs),
    /// Turn a monocular video (RGBA frames, alpha = mask) into a dataset, optionally with
    /// six Zero-1-to-3 anchor views per frame.
    Prepare(prepare_cmd::PrepareArgs),
    /// The diffusion prior (Zero-1-to-3): verify a model folder against reference outputs.
    #[command(subcommand)]
    Prior(prior_cmd::PriorCommand),
    /// Check an asset folder.
    #[command(subcommand)]
    Asset(asset_cmd::AssetCommand),
    /// Give an asset its skeleton (extracted or imported) and skinning weights.
    Rig(rig_cmd::RigArgs),
    /// Score an asset on a dataset's eval views (PSNR, SSIM, mask IoU, and LPIPS, CLIP
    /// similarity and FVD from their weights), or by the Consistent4D test protocol.
    Eval(eval_cmd::EvalArgs),
    /// The paper's metrics (LPIPS, CLIP, FVD): verify them against reference outputs.
    #[command(subcommand)]
    Metrics(metrics_cmd::MetricsCommand),
    /// Render an asset (at any frame, optionally with its skeleton), a 3DGS PLY or a generated
    /// scene: a PNG (optionally with gradients), a turntable or the whole clip as GIF/MP4.
    Render(render_cmd::RenderArgs),
    /// Render a procedural rigged subject (worm, quadruped, biped) into a dataset with its
    /// ground-truth skeleton and motion.
    Synth(synth_cmd::SynthArgs),
    /// Check a dataset or look at it.
    #[command(subcommand)]
    Dataset(dataset_cmd::DatasetCommand),
    /// Measure the speed of the system's parts.
    #[command(subcommand)]
    Bench(bench_cmd::BenchCommand),
}

fn main() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    keep_freed_memory();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        // Colour codes only for a person at a terminal, not in a redirected log.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false)
        .without_time()
        .init();
    tracing::debug!(kernels = skelgs_core::simd::kernels().name(), "CPU kernels");
    let cli = Cli::parse();
    if let Err(e) = dispatch(cli.command) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

/// Keeps freed memory in the process for reuse. glibc hands every block above its
/// mmap threshold (at most 32 MiB; the VAE encoder's 128-channel 256² activations are
/// 32 MiB each) straight back to the kernel, which zeroes the pages again at the next
/// allocation: `/usr/bin/time -f "%S s, %R faults" skelgs bench sds --iters 3` gave
/// 7.5 s of system time and 4.0 M page faults before, 4.5 s and 1.6 M with this
/// (docs/performance.md). The heap then stays at its high-water mark, which a fit
/// reaches anyway.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn keep_freed_memory() {
    // SAFETY: mallopt only sets the allocator's parameters, before any thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

/// Runs one command.
fn dispatch(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Demo(args) => demo_cmd::run(&args, &|argv: &[String]| {
            let mut full = vec!["skelgs".to_string()];
            full.extend_from_slice(argv);
            dispatch(Cli::try_parse_from(full)?.command)
        }),
        Command::Fit(args) => fit_cmd::run(&args),
        Command::Ablate(args) => ablate_cmd::run(&args),
        Command::Edit(args) => edit_cmd::run(&args),
        Command::Studio(args) => studio_cmd::run(&args),
        Command::Export(args) => export_cmd::run(&args),
        Command::ImportMotion(args) => export_cmd::import_motion(&args),
        Command::Asset(cmd) => asset_cmd::run(&cmd),
        Command::Prior(cmd) => prior_cmd::run(&cmd),
        Command::Prepare(args) => prepare_cmd::run(&args),
        Command::Eval(args) => eval_cmd::run(&args),
        Command::Metrics(cmd) => metrics_cmd::run(&cmd),
        Command::Rig(args) => rig_cmd::run(&args),
        Command::Render(args) => render_cmd::run(&args),
        Command::Synth(args) => synth_cmd::run(&args),
        Command::Dataset(cmd) => dataset_cmd::run(&cmd),
        Command::Bench(cmd) => bench_cmd::run(&cmd),
    }
}
