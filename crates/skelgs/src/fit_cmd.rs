//! `skelgs fit`: fit an asset to a dataset, stage by stage (the pipeline is
//! `skelgs_fit::pipeline`; this is its command line, progress bars and messages).

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use skelgs_core::dataset::{self, Dataset};
use skelgs_fit::asset::Constraints;
use skelgs_fit::asset::StageId;
use skelgs_fit::config::{AnchorViews, FitConfig, Preset, ShapePriorKind};
use skelgs_fit::pipeline::{Mode, Observer, Pipeline};
use skelgs_fit::trainer::StepReport;

use crate::values::{self, Interval};

/// The diffusion prior that guides a fit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum PriorKind {
    /// Zero-1-to-3 score distillation (weights from --zero123).
    Zero123,
}

/// Where the prior runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Device {
    Cpu,
    /// An NVIDIA GPU (a build with the `cuda` feature).
    Cuda,
}

impl Device {
    pub fn name(self) -> &'static str {
        match self {
            Device::Cpu => "cpu",
            Device::Cuda => "cuda",
        }
    }
}

#[derive(Args, Debug)]
pub struct FitArgs {
    /// The dataset folder.
    #[arg(required_unless_present = "print_config")]
    pub dataset: Option<PathBuf>,
    /// The asset folder to write.
    #[arg(long, value_name = "ASSET", required_unless_present = "print_config")]
    pub out: Option<PathBuf>,
    /// The motion model: `full` (skeleton + non-rigid field: static, rig, rigid,
    /// nonrigid), `rigid` (skeleton only: static, rig, rigid) or `nonrigid` (field only:
    /// static, nonrigid).
    #[arg(long, value_enum, default_value = "full")]
    pub mode: Mode,
    /// Run only these of the mode's stages, comma-separated (e.g. `rigid,nonrigid` to
    /// redo the motion of an asset). Later stages use the asset's earlier ones.
    #[arg(long, value_enum, value_delimiter = ',')]
    pub stages: Vec<StageId>,
    /// The frame of the canonical model (default: the middle frame). Only the static
    /// stage fits it: with `--stages` that leave static out, the asset's own is kept.
    #[arg(long, value_name = "K")]
    pub frame: Option<usize>,
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Print the effective configuration as TOML (which --config reads back) and exit.
    #[arg(long)]
    pub print_config: bool,
    /// Continue: keep the stages the asset already has from this configuration, and
    /// continue a stopped stage from its checkpoint (same configuration required).
    #[arg(long)]
    pub resume: bool,
    /// Guide every stage with a diffusion prior's score distillation (for real videos
    /// without true side views), with --zero123 naming the weights.
    #[arg(long, value_enum, requires = "zero123")]
    pub prior: Option<PriorKind>,
    /// A diffusers-layout zero123 folder (e.g. zero123-xl), for --prior zero123.
    #[arg(long, value_name = "WEIGHTS", requires = "prior")]
    pub zero123: Option<PathBuf>,
    /// Where the prior runs.
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: Device,
    /// Seconds one SDS step takes here (`skelgs bench sds` prints it), in (0, 1e6], for
    /// the expected wall time printed before a fit with a prior; by default a stated CPU
    /// estimate.
    #[arg(long, value_name = "S", requires = "prior", allow_negative_numbers = true,
          value_parser = values::number::<f64>(Interval::above(0.0, 1e6)))]
    pub sds_seconds: Option<f64>,
}

/// The per-step estimate of one SDS step on a CPU when --sds-seconds is not given:
/// `skelgs bench sds` (zero123-xl shapes, 2 threads) on a shared 2-core AMD EPYC
/// (Zen 2, AVX2), 6.70, 6.77 and 6.82 s in three rounds (give your own with
/// --sds-seconds).
pub const CPU_SDS_STEP_SECONDS: f64 = 6.8;

/// The line printed before a fit with a prior: how many SDS evaluations the stages to run
/// make and what they cost at `per_step` seconds each (None: no estimate, e.g. CUDA).
pub fn expected_time_line(
    config: &FitConfig,
    stages: &[StageId],
    frames: usize,
    per_step: Option<(f64, &str)>,
) -> String {
    let n = config.sds_evaluations(stages, frames);
    match per_step {
        Some((s, source)) => {
            let total = n as f64 * s;
            format!(
                "expected wall time of the prior: {n} SDS evaluations × {s:.1} s ({source}) ≈ {:.0} min ({:.1} h); rendering and the rest of the fit come on top",
                total / 60.0,
                total / 3600.0
            )
        }
        None => format!(
            "the prior makes {n} SDS evaluations; time one with `skelgs bench sds` and pass --sds-seconds for the expected wall time"
        ),
    }
}

/// The configuration flags `fit` and `ablate` share.
#[derive(Args, Debug)]
pub struct ConfigArgs {
    /// Starting configuration: `paper` (the paper's step counts), `quick` (demos, tests)
    /// or `cpu-prior` (with --prior on a CPU: 500 static steps with SDS, the dynamic
    /// stages' SDS on every 10th step).
    #[arg(long, value_enum, default_value = "paper")]
    pub preset: Preset,
    /// A TOML file whose keys override the preset (unknown keys are refused; see
    /// `skelgs fit --print-config` for every key).
    #[arg(long = "config", value_name = "FILE.toml")]
    pub file: Option<PathBuf>,
    /// Override the configuration's seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// The single-view shape prior (the reference silhouette inflated into a closed
    /// volume, seen from six anchor cameras as weak pseudo views): `inflate`, `none`, or
    /// `auto` (the configuration's `shape_prior.kind`, auto by default: inflate when the
    /// dataset has no anchor views, or they are held out with --anchors ignore, and no
    /// --prior is given).
    #[arg(long, value_enum, value_name = "KIND")]
    pub shape_prior: Option<ShapePriorKind>,
    /// `ignore`: hold out the dataset's anchor views and fit the reference view alone, as
    /// from one video (to measure what a single video gives; without --prior, the shape
    /// prior then applies by default). The configuration's `anchor_views`, `use` by
    /// default.
    #[arg(long, value_enum, value_name = "use|ignore")]
    pub anchors: Option<AnchorViews>,
    /// After the rigid stage, simplify an extracted skeleton: merge the joints that never
    /// bend into their parents, drop the leaves that carry almost nothing, re-skin and
    /// briefly re-fit, keeping the result only if the training views lose at most
    /// `rigid.simplify.max_loss_db` (on by default; `rigid.simplify.*` in the config).
    #[arg(
        long,
        value_name = "on|off",
        hide_possible_values = true,
        value_parser = clap::builder::BoolishValueParser::new()
    )]
    pub simplify: Option<bool>,
    /// Refine the skinning weights with the poses in the rigid stage (each Gaussian's
    /// weights over the joints the rig gave it; on by default; `rigid.refine_skin.*` in
    /// the config).
    #[arg(
        long,
        value_name = "on|off",
        hide_possible_values = true,
        value_parser = clap::builder::BoolishValueParser::new()
    )]
    pub refine_skin: Option<bool>,
}

impl ConfigArgs {
    /// The preset with the TOML file and the seed laid over it.
    pub fn load(&self) -> Result<FitConfig> {
        let mut config = match &self.file {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("reading {}", path.display()))?;
                FitConfig::from_toml(self.preset, &text, &path.display().to_string())?
            }
            None => self.preset.config(),
        };
        if let Some(seed) = self.seed {
            config.seed = seed;
        }
        if let Some(kind) = self.shape_prior {
            config.shape_prior.kind = kind;
        }
        if let Some(anchors) = self.anchors {
            config.anchor_views = anchors;
        }
        if let Some(on) = self.simplify {
            config.rigid.simplify.enabled = on;
        }
        if let Some(on) = self.refine_skin {
            config.rigid.refine_skin.enabled = on;
        }
        Ok(config)
    }
}

pub fn run(args: &FitArgs) -> Result<()> {
    let config = args.config.load()?;
    if args.print_config {
        print!("{}", config.to_toml());
        return Ok(());
    }
    let (Some(dataset), Some(out)) = (&args.dataset, &args.out) else {
        bail!("give the dataset folder and --out ASSET");
    };
    check_frame(args, out)?;
    let ds = open_dataset(dataset)?;
    let mut pipeline = Pipeline::new(
        dataset,
        &ds,
        out,
        &config,
        args.mode,
        args.frame,
        args.resume,
    )?;
    if let (Some(PriorKind::Zero123), Some(weights)) = (args.prior, &args.zero123) {
        let stages: Vec<StageId> = (args.mode.stages().iter().copied())
            .filter(|s| args.stages.is_empty() || args.stages.contains(s))
            .collect();
        let per_step = match (args.sds_seconds, args.device) {
            (Some(s), _) => Some((s, "--sds-seconds, as measured")),
            (None, Device::Cpu) => Some((
                CPU_SDS_STEP_SECONDS,
                "a stated per-step estimate from `skelgs bench sds` on a 2-core CPU",
            )),
            (None, Device::Cuda) => None,
        };
        println!(
            "{}",
            expected_time_line(&config, &stages, ds.info.frames, per_step)
        );
        let (weights, device) = (weights.clone(), args.device);
        pipeline = pipeline.with_prior(Box::new(move || {
            make_guidance(&weights, device)
                .map_err(|e| skelgs_fit::FitError::Prior(format!("{e:#}")))
        }));
    }
    pipeline.run(&args.stages, &mut Bars::default())?;
    let constraints = pipeline.constraints();
    match constraints {
        Constraints::ReferenceOnly | Constraints::ShapePrior => println!(
            "warning: {} and no prior was given; constraints: {}",
            pipeline.no_anchors_reason(),
            Constraints::describe(Some(constraints))
        ),
        Constraints::Anchors | Constraints::Prior => {
            println!("constraints: {}", Constraints::describe(Some(constraints)))
        }
    }
    Ok(())
}

/// `--frame` is the canonical frame, which only the static stage fits (the later stages
/// build on the asset's canonical model): with `--stages` that leave static out, a frame
/// other than the asset's own would be silently ignored, so it is refused.
fn check_frame(args: &FitArgs, out: &Path) -> Result<()> {
    let Some(k) = args.frame else {
        return Ok(());
    };
    if args.stages.is_empty() || args.stages.contains(&StageId::Static) {
        return Ok(());
    }
    let own = skelgs_fit::asset::Asset::load(out)
        .ok()
        .map(|a| a.manifest.canonical_frame);
    if own == Some(k) {
        return Ok(());
    }
    let stages: Vec<&str> = args.stages.iter().map(|s| s.name()).collect();
    bail!(
        "--frame {k} sets the canonical frame, which only the static stage fits, and --stages {} leaves it out: the asset's {} would be kept; add static to --stages to refit at frame {k}, or drop --frame",
        stages.join(","),
        match own {
            Some(f) => format!("canonical frame {f}"),
            None => "canonical model".to_string(),
        }
    )
}

/// Opens a dataset after checking it, listing every problem.
pub fn open_dataset(path: &Path) -> Result<Dataset> {
    let report = dataset::check(path);
    if !report.is_valid() {
        let lines: Vec<String> = report.problems.iter().map(|p| p.to_string()).collect();
        bail!(
            "{} is not a valid dataset (see `skelgs dataset check`):\n{}",
            path.display(),
            lines.join("\n")
        );
    }
    Ok(Dataset::open(path)?)
}

/// Progress bars for the stages, and their summaries on standard output.
#[derive(Default)]
pub struct Bars {
    bar: Option<ProgressBar>,
}

impl Observer for Bars {
    fn stage_started(&mut self, stage: StageId, steps: u32) {
        let bar = ProgressBar::new(steps as u64).with_style(
            ProgressStyle::with_template(&format!(
                "{stage} [{{bar:25}}] {{pos}}/{{len}} {{msg}} {{elapsed}} (eta {{eta}})"
            ))
            .expect("a valid template")
            .progress_chars("=> "),
        );
        self.bar = Some(bar);
    }

    fn step(&mut self, r: &StepReport) -> ControlFlow<()> {
        if let Some(bar) = &self.bar {
            bar.set_position(r.step as u64);
            if r.step % 10 == 0 || r.step == r.steps {
                bar.set_message(format!(
                    "loss {:.3} psnr {:.2} dB {} Gaussians",
                    r.loss, r.psnr_reference, r.gaussians
                ));
            }
        }
        ControlFlow::Continue(())
    }

    fn stage_finished(&mut self, _stage: StageId, summary: &str) {
        if let Some(bar) = self.bar.take() {
            bar.finish_and_clear();
        }
        println!("{summary}");
    }
}

/// Zero-1-to-3 from the folder `weights`; the stages condition it on the input views
/// they need.
#[cfg(feature = "zero123")]
fn make_guidance(weights: &Path, device: Device) -> Result<Box<dyn skelgs_prior::Guidance>> {
    use skelgs_prior::zero123::{device as make_device, Zero123, Zero123Guidance};
    let model = Zero123::load(weights, &make_device(device.name())?)?;
    tracing::info!(
        "zero123 prior from {} ({:?} layout) on {}",
        weights.display(),
        model.layout,
        device.name()
    );
    Ok(Box::new(Zero123Guidance::new(model)))
}

#[cfg(not(feature = "zero123"))]
fn make_guidance(weights: &Path, device: Device) -> Result<Box<dyn skelgs_prior::Guidance>> {
    bail!(
        "--prior zero123 --zero123 {} (on {}) needs a skelgs built with the zero123 feature: cargo build --release --features zero123",
        weights.display(),
        device.name()
    )
}
