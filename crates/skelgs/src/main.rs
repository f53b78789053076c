//! `skelgs`: editable 4D generation with skeleton-driven 3D Gaussians.

mod ablate_cmd;
mod bench;
mod dataset_cmd;
mod eval_cmd;
mod fit_cmd;
mod overlay;
mod plot;
mod render;
mod rig_cmd;
mod scene_args;
mod synth_cmd;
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
    /// Fit an asset to a dataset: canonical Gaussians (static), skeleton and weights (rig),
    /// per-frame joint poses (rigid), and the non-rigid field on top (nonrigid).
    Fit(fit_cmd::FitArgs),
    /// Fit the three motion models (full, rigid only, non-rigid only) from one static
    /// stage and tabulate their quality, size and time (the paper's Table 3).
    Ablate(ablate_cmd::AblateArgs),
    /// Give an asset its skeleton (extracted or imported) and skinning weights.
    Rig(rig_cmd::RigArgs),
    /// Score an asset on a dataset's eval views: PSNR, SSIM, mask IoU.
    Eval(eval_cmd::EvalArgs),
    /// Render an asset (at any frame, optionally with its skeleton), a 3DGS PLY or a generated
    /// scene: a PNG (optionally with gradients), a turntable or the whole clip as GIF/MP4.
    Render(render::RenderArgs),
    /// Render a procedural rigged subject (worm, quadruped, biped) into a dataset with its
    /// ground-truth skeleton and motion.
    Synth(synth_cmd::SynthArgs),
    /// Check a dataset or look at it.
    #[command(subcommand)]
    Dataset(dataset_cmd::DatasetCommand),
    /// Measure the speed of the system's parts.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .with_target(false)
        .without_time()
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Fit(args) => fit_cmd::run(&args),
        Command::Ablate(args) => ablate_cmd::run(&args),
        Command::Eval(args) => eval_cmd::run(&args),
        Command::Rig(args) => rig_cmd::run(&args),
        Command::Render(args) => render::run(&args),
        Command::Synth(args) => synth_cmd::run(&args),
        Command::Dataset(cmd) => dataset_cmd::run(&cmd),
        Command::Bench(cmd) => bench::run(&cmd),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
