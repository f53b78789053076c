//! `skelgs fit`: fit an asset to a dataset, stage by stage.

use std::cell::RefCell;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use skelgs_core::dataset::{self, Dataset};
use skelgs_fit::asset::Asset;
use skelgs_fit::asset::{self, AssetManifest, DatasetRef, PerStage};
use skelgs_fit::config::{FitConfig, Preset};
use skelgs_fit::rigging::{rig_asset, RigSource};
use skelgs_fit::stage_static::StepReport;
use skelgs_fit::{stage_nonrigid, stage_rigid, stage_static};
use skelgs_rig::extract::RigOptions;
use skelgs_rig::skinning::SkinningMode;

/// The stages of the pipeline, in order.
pub const STAGES: [&str; 4] = ["static", "rig", "rigid", "nonrigid"];

/// The motion model of a fit (paper Table 3's rows).
/// The discriminants index per-mode arrays.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Mode {
    /// Skeleton (LBS of fitted joint rotations) plus the non-rigid field on top.
    Full,
    /// Skeleton only.
    Rigid,
    /// The field alone deforms the canonical Gaussians; no skeleton.
    Nonrigid,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Mode::Full => "full",
            Mode::Rigid => "rigid",
            Mode::Nonrigid => "nonrigid",
        }
    }

    /// The stages this mode runs.
    pub fn stages(self) -> &'static [&'static str] {
        match self {
            Mode::Full => &STAGES,
            Mode::Rigid => &STAGES[..3],
            Mode::Nonrigid => &["static", "nonrigid"],
        }
    }
}

#[derive(Args, Debug)]
pub struct FitArgs {
    /// The dataset folder.
    pub dataset: PathBuf,
    /// The asset folder to write.
    #[arg(long, value_name = "ASSET")]
    pub out: PathBuf,
    /// The motion model: `full` (skeleton + non-rigid field: static, rig, rigid,
    /// nonrigid), `rigid` (skeleton only: static, rig, rigid) or `nonrigid` (field only:
    /// static, nonrigid).
    #[arg(long, value_enum, default_value = "full")]
    pub mode: Mode,
    /// Run only these of the mode's stages, comma-separated (e.g. `rigid,nonrigid` to
    /// redo the motion of an asset). Later stages use the asset's earlier ones.
    #[arg(long, value_delimiter = ',',
          value_parser = clap::builder::PossibleValuesParser::new(STAGES))]
    pub stages: Vec<String>,
    /// The frame of the canonical model (default: the middle frame).
    #[arg(long, value_name = "K")]
    pub frame: Option<usize>,
    /// Starting configuration: `paper` (the paper's step counts) or `quick` (demos, tests).
    #[arg(long, default_value = "paper", value_parser = clap::builder::PossibleValuesParser::new(["paper", "quick"]))]
    pub preset: String,
    /// A TOML file whose keys override the preset (unknown keys are refused).
    #[arg(long, value_name = "FILE.toml")]
    pub config: Option<PathBuf>,
    /// Override the configuration's seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Continue each stage from its checkpoint in the asset (same configuration required).
    #[arg(long)]
    pub resume: bool,
    /// Guide every stage with a diffusion prior's score distillation (for real videos
    /// without true side views): `zero123`, with --zero123 naming the weights.
    #[arg(long, value_parser = ["zero123"], requires = "zero123")]
    pub prior: Option<String>,
    /// A diffusers-layout zero123 folder (e.g. zero123-xl), for --prior zero123.
    #[arg(long, value_name = "WEIGHTS")]
    pub zero123: Option<PathBuf>,
    /// Where the prior runs: cpu, or cuda (a build with the `cuda` feature).
    #[arg(long, default_value = "cpu", value_parser = ["cpu", "cuda"])]
    pub device: String,
}

/// The prior a fit is guided by.
#[derive(Clone, Debug)]
pub struct PriorChoice {
    pub weights: PathBuf,
    pub device: String,
}

/// A preset with an optional TOML file and seed laid over it.
pub fn load_config(preset: &str, file: Option<&Path>, seed: Option<u64>) -> Result<FitConfig> {
    let preset = Preset::parse(preset).expect("clap checked the preset");
    let mut config = match file {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            FitConfig::from_toml(preset, &text, &path.display().to_string())?
        }
        None => preset.config(),
    };
    if let Some(seed) = seed {
        config.seed = seed;
    }
    Ok(config)
}

/// An existing output folder is reused only when it is empty or an asset.
pub fn prepare_out(dir: &Path) -> Result<()> {
    if dir.exists() {
        let empty = std::fs::read_dir(dir)
            .with_context(|| format!("reading {}", dir.display()))?
            .next()
            .is_none();
        let is_asset =
            dir.join(asset::MANIFEST).is_file() || dir.join(stage_static::CHECKPOINT).is_file();
        if !empty && !is_asset {
            bail!(
                "{}: refusing to write an asset into a folder that is neither empty nor an asset",
                dir.display()
            );
        }
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(())
}

pub fn run(args: &FitArgs) -> Result<()> {
    let mode_stages = args.mode.stages();
    if let Some(s) = args
        .stages
        .iter()
        .find(|s| !mode_stages.contains(&s.as_str()))
    {
        bail!(
            "--stages {s} is not a stage of --mode {} (its stages: {})",
            args.mode.name(),
            mode_stages.join(",")
        );
    }
    let ds = open_dataset(&args.dataset)?;
    let frame = args.frame.unwrap_or(ds.info.frames / 2);
    if frame >= ds.info.frames {
        bail!(
            "--frame {frame} is out of range: {} has frames 0..{}",
            args.dataset.display(),
            ds.info.frames - 1
        );
    }
    let config = load_config(&args.preset, args.config.as_deref(), args.seed)?;
    prepare_out(&args.out)?;
    let pipeline = Pipeline {
        dataset_path: &args.dataset,
        ds: &ds,
        out: &args.out,
        config: &config,
        resume: args.resume,
        prior: args.zero123.as_ref().map(|w| PriorChoice {
            weights: w.clone(),
            device: args.device.clone(),
        }),
        guidance: Default::default(),
    };
    for &stage in mode_stages {
        if args.stages.is_empty() || args.stages.iter().any(|s| s == stage) {
            pipeline.run_stage(stage, frame, args.mode)?;
        }
    }
    Ok(())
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

fn progress_bar(stage: &str, steps: u32) -> ProgressBar {
    ProgressBar::new(steps as u64).with_style(
        ProgressStyle::with_template(&format!(
            "{stage} [{{bar:25}}] {{pos}}/{{len}} {{msg}} {{elapsed}} (eta {{eta}})"
        ))
        .expect("valid template")
        .progress_chars("=> "),
    )
}

/// A progress callback for a stage's step reports.
fn report_to(bar: &ProgressBar) -> impl FnMut(&StepReport) -> ControlFlow<()> + '_ {
    move |r| {
        bar.set_position(r.step as u64);
        if r.step % 10 == 0 || r.step == r.steps {
            bar.set_message(format!(
                "loss {:.3} psnr {:.2} dB {} Gaussians",
                r.loss, r.psnr_reference, r.gaussians
            ));
        }
        ControlFlow::Continue(())
    }
}

/// One fit: a dataset, an asset folder and a configuration.
pub struct Pipeline<'a> {
    pub dataset_path: &'a Path,
    pub ds: &'a Dataset,
    pub out: &'a Path,
    pub config: &'a FitConfig,
    pub resume: bool,
    pub prior: Option<PriorChoice>,
    /// The prior, loaded by the first stage that needs it and kept (with what it has been
    /// conditioned on) for the later ones.
    pub guidance: RefCell<Option<Box<dyn skelgs_prior::Guidance>>>,
}

/// Zero-1-to-3 from `choice`'s folder; the stages condition it on the input views they
/// need.
#[cfg(feature = "zero123")]
fn make_guidance(choice: &PriorChoice) -> Result<Box<dyn skelgs_prior::Guidance>> {
    use skelgs_prior::zero123::{device, Zero123, Zero123Guidance};
    let model = Zero123::load(&choice.weights, &device(&choice.device)?)?;
    tracing::info!(
        "zero123 prior from {} ({:?} layout) on {}",
        choice.weights.display(),
        model.layout,
        choice.device
    );
    Ok(Box::new(Zero123Guidance::new(model)))
}

#[cfg(not(feature = "zero123"))]
fn make_guidance(choice: &PriorChoice) -> Result<Box<dyn skelgs_prior::Guidance>> {
    bail!(
        "--prior zero123 --zero123 {} (on {}) needs a skelgs built with the zero123 feature: cargo build --release --features zero123",
        choice.weights.display(),
        choice.device
    )
}

impl Pipeline<'_> {
    /// Runs `f` with the prior (loading it on first use), or with none.
    fn with_guidance<R>(
        &self,
        f: impl FnOnce(Option<&mut (dyn skelgs_prior::Guidance + 'static)>) -> Result<R>,
    ) -> Result<R> {
        let Some(choice) = &self.prior else {
            return f(None);
        };
        let mut slot = self.guidance.borrow_mut();
        if slot.is_none() {
            *slot = Some(make_guidance(choice)?);
        }
        f(slot.as_deref_mut())
    }

    /// Runs `stage` of `mode` (`frame` is the canonical frame of the static stage).
    pub fn run_stage(&self, stage: &str, frame: usize, mode: Mode) -> Result<()> {
        match stage {
            "static" => self.static_stage(frame),
            "rig" => self.rig(),
            "rigid" => self.rigid(),
            "nonrigid" => self.nonrigid(mode),
            other => unreachable!("unknown stage {other}"),
        }
    }

    fn load(&self, what: &str) -> Result<Asset> {
        Asset::load(self.out)
            .with_context(|| format!("the {what} stage needs the asset of the earlier stages"))
    }

    fn rig(&self) -> Result<()> {
        let mut asset = self.load("rig")?;
        let rigged = rig_asset(
            &mut asset,
            RigSource::Extract(&RigOptions::default()),
            4,
            SkinningMode::Idw,
        )?;
        println!("rigged: {} joints", rigged.skeleton.len());
        Ok(())
    }

    fn rigid(&self) -> Result<()> {
        let mut asset = self.load("rigid")?;
        let skeleton = asset.skeleton()?.ok_or_else(|| {
            anyhow::anyhow!(
                "{} has no skeleton: run the rig stage first",
                self.out.display()
            )
        })?;
        let skin = asset.skin()?.expect("a skeleton comes with weights");
        // The stage runs with the configuration of this call.
        asset.manifest.config.rigid = self.config.rigid.clone();
        let bar = progress_bar("rigid", self.config.rigid.steps);
        let result = self.with_guidance(|prior| {
            Ok(stage_rigid::run(
                self.ds,
                &asset.canonical,
                &skeleton,
                &skin,
                &asset.manifest.config,
                &self.checkpointing(),
                prior,
                &mut report_to(&bar),
            )?)
        })?;
        bar.finish_and_clear();
        stage_rigid::store(&mut asset, &result)?;
        let _ = std::fs::remove_file(self.out.join(asset::DEFORM));
        crate::plot::history(
            &self.out.join("loss_rigid.png"),
            "rigid",
            &self.ds.info.name,
            &result.history,
        )?;
        let params = result.motion.theta.len() + result.motion.root.len();
        println!(
            "rigid: {} frames x {} joints ({} pose parameters), reference-view PSNR {:.2} dB at the last step, {} steps in {:.1} s",
            result.motion.frames,
            skeleton.len(),
            params,
            result.history.last().map_or(f64::NAN, |h| h.psnr),
            result.history.len(),
            result.seconds
        );
        Ok(())
    }

    fn checkpointing(&self) -> stage_rigid::Checkpointing<'_> {
        stage_rigid::Checkpointing {
            dir: self.out,
            resume: self.resume,
        }
    }

    fn nonrigid(&self, mode: Mode) -> Result<()> {
        let mut asset = self.load("nonrigid")?;
        asset.manifest.config.nonrigid = self.config.nonrigid.clone();
        let radius = asset
            .manifest
            .statistics
            .static_stage
            .as_ref()
            .map_or(0.5, |s| s.init_radius);
        let rigged = match mode {
            Mode::Full => {
                let motion = asset.motion()?.ok_or_else(|| {
                    anyhow::anyhow!(
                        "{} has no motion: run the rigid stage first (or use --mode nonrigid)",
                        self.out.display()
                    )
                })?;
                let skeleton = asset.skeleton()?.expect("a motion has a skeleton");
                let skin = asset.skin()?.expect("a motion has weights");
                Some((skeleton, skin, motion))
            }
            _ => {
                // The field is the whole motion: a skeleton would pose the Gaussians twice.
                if asset.manifest.skeleton.is_some() {
                    println!("nonrigid mode: dropping the asset's skeleton and motion");
                }
                let m = &mut asset.manifest;
                for stage in ["rig", "rigid"] {
                    m.forget(stage);
                }
                m.skeleton = None;
                m.skinning = None;
                m.rig = None;
                for stale in [asset::RIG_TENSORS, asset::SURFACE, stage_rigid::CHECKPOINT] {
                    let _ = std::fs::remove_file(self.out.join(stale));
                }
                None
            }
        };
        let rig = rigged
            .as_ref()
            .map(|(skeleton, skin, motion)| stage_nonrigid::Rig {
                skeleton,
                skin,
                motion,
            });
        let bar = progress_bar("nonrigid", self.config.nonrigid.steps);
        let result = self.with_guidance(|prior| {
            Ok(stage_nonrigid::run(
                self.ds,
                &asset.canonical,
                radius,
                rig,
                &asset.manifest.config,
                &self.checkpointing(),
                prior,
                &mut report_to(&bar),
            )?)
        })?;
        bar.finish_and_clear();
        stage_nonrigid::store(&mut asset, &result)?;
        crate::plot::history(
            &self.out.join("loss_nonrigid.png"),
            "nonrigid",
            &self.ds.info.name,
            &result.history,
        )?;
        let d = &result.deformation;
        println!(
            "nonrigid: field of {} parameters ({:.2} MiB, time resolution {}), reference-view PSNR {:.2} dB at the last step, {} steps in {:.1} s",
            d.field.parameter_count(),
            d.field.memory_mib(),
            d.config.hexplane.time_resolution,
            result.history.last().map_or(f64::NAN, |h| h.psnr),
            result.history.len(),
            result.seconds
        );
        Ok(())
    }

    fn static_stage(&self, frame: usize) -> Result<()> {
        let (ds, config) = (self.ds, self.config);
        let views = stage_static::training_views(ds, frame)?;
        let steps = config.static_stage.steps;
        let bar = progress_bar("static", steps);
        tracing::info!(
            "static stage: frame {frame}, {} training views, {} steps",
            views.len(),
            steps,
        );
        let result = self.with_guidance(|prior| {
            Ok(stage_static::run_with_prior(
                &views,
                ds.info.background,
                frame,
                config,
                self.out,
                self.resume,
                prior,
                &mut report_to(&bar),
            )?)
        })?;
        bar.finish_and_clear();

        stage_static::write_canonical(&result.model, &self.out.join(asset::CANONICAL))?;
        let manifest = AssetManifest {
            format: asset::ASSET_FORMAT.into(),
            dataset: DatasetRef {
                path: self.dataset_path.display().to_string(),
                name: ds.info.name.clone(),
            },
            frames: ds.info.frames,
            fps: ds.info.fps,
            canonical_frame: frame,
            stages: vec!["static".into()],
            canonical: asset::CANONICAL.into(),
            config: config.clone(),
            statistics: PerStage {
                static_stage: Some(result.statistics.clone()),
                rigid: None,
                nonrigid: None,
            },
            loss_history: PerStage {
                static_stage: Some(result.history.clone()),
                rigid: None,
                nonrigid: None,
            },
            // A new canonical model invalidates any later stage: they are made anew.
            skeleton: None,
            skinning: None,
            rig: None,
            deformation: None,
            motion: None,
        };
        manifest.save(self.out)?;
        for stale in [
            asset::RIG_TENSORS,
            asset::SURFACE,
            asset::DEFORM,
            stage_rigid::CHECKPOINT,
            stage_nonrigid::CHECKPOINT,
        ] {
            let _ = std::fs::remove_file(self.out.join(stale));
        }
        crate::plot::history(
            &self.out.join("loss_static.png"),
            "static",
            &ds.info.name,
            &result.history,
        )?;
        let s = &result.statistics;
        println!(
            "wrote {}: {} Gaussians (cloned {}, split {}, pruned {}), reference-view PSNR {:.2} dB, {} steps in {:.1} s",
            self.out.display(),
            s.gaussians,
            s.cloned,
            s.split,
            s.pruned,
            s.final_psnr_reference,
            s.steps,
            s.seconds
        );
        Ok(())
    }
}
