//! `skelgs fit`: fit an asset to a dataset, stage by stage.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use skelgs_core::dataset::{self, Dataset};
use skelgs_fit::asset::Asset;
use skelgs_fit::asset::{self, AssetManifest, DatasetRef, PerStage};
use skelgs_fit::config::{FitConfig, Preset};
use skelgs_fit::rigging::{rig_asset, RigSource};
use skelgs_fit::{stage_rigid, stage_static};
use skelgs_rig::extract::RigOptions;
use skelgs_rig::skinning::SkinningMode;

#[derive(Args, Debug)]
pub struct FitArgs {
    /// The dataset folder.
    pub dataset: PathBuf,
    /// The asset folder to write.
    #[arg(long, value_name = "ASSET")]
    pub out: PathBuf,
    /// Stages to run, comma-separated, in pipeline order: `static` (canonical model),
    /// `rig` (skeleton and weights), `rigid` (per-frame poses). Later stages use the
    /// asset's earlier ones.
    #[arg(long, value_delimiter = ',', default_value = "static,rig,rigid",
          value_parser = clap::builder::PossibleValuesParser::new(["static", "rig", "rigid"]))]
    pub stages: Vec<String>,
    /// The motion model: `rigid` (skeleton only; the non-rigid field comes with its issue).
    #[arg(long, default_value = "rigid", value_parser = clap::builder::PossibleValuesParser::new(["rigid"]))]
    pub mode: String,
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
}

/// The configuration the arguments describe.
fn config(args: &FitArgs) -> Result<FitConfig> {
    let preset = Preset::parse(&args.preset).expect("clap checked the preset");
    let mut config = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            FitConfig::from_toml(preset, &text, &path.display().to_string())?
        }
        None => preset.config(),
    };
    if let Some(seed) = args.seed {
        config.seed = seed;
    }
    Ok(config)
}

/// An existing output folder is reused only when it is empty or an asset.
fn prepare_out(dir: &Path) -> Result<()> {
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
    let report = dataset::check(&args.dataset);
    if !report.is_valid() {
        let lines: Vec<String> = report.problems.iter().map(|p| p.to_string()).collect();
        bail!(
            "{} is not a valid dataset (see `skelgs dataset check`):\n{}",
            args.dataset.display(),
            lines.join("\n")
        );
    }
    let ds = Dataset::open(&args.dataset)?;
    let frame = args.frame.unwrap_or(ds.info.frames / 2);
    if frame >= ds.info.frames {
        bail!(
            "--frame {frame} is out of range: {} has frames 0..{}",
            args.dataset.display(),
            ds.info.frames - 1
        );
    }
    let config = config(args)?;
    prepare_out(&args.out)?;

    let run_stage = |name: &str| args.stages.iter().any(|s| s == name);
    if run_stage("static") {
        run_static(args, &ds, frame, config.clone())?;
    }
    if run_stage("rig") {
        let mut asset =
            Asset::load(&args.out).context("the rig stage needs the static stage's asset")?;
        let rigged = rig_asset(
            &mut asset,
            RigSource::Extract(&RigOptions::default()),
            4,
            SkinningMode::Idw,
        )?;
        println!("rigged: {} joints", rigged.skeleton.len());
    }
    if run_stage("rigid") {
        run_rigid(args, &ds, &config)?;
    }
    Ok(())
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

fn run_rigid(args: &FitArgs, ds: &Dataset, config: &FitConfig) -> Result<()> {
    let mut asset = Asset::load(&args.out).context("the rigid stage needs a rigged asset")?;
    let skeleton = asset.skeleton()?.ok_or_else(|| {
        anyhow::anyhow!(
            "{} has no skeleton: run the rig stage first",
            args.out.display()
        )
    })?;
    let skin = asset.skin()?.expect("a skeleton comes with weights");
    // The rigid stage runs with the configuration of this call.
    asset.manifest.config.rigid = config.rigid.clone();
    let bar = progress_bar("rigid", config.rigid.steps);
    let checkpoints = stage_rigid::Checkpointing {
        dir: &args.out,
        resume: args.resume,
    };
    let result = stage_rigid::run(
        ds,
        &asset.canonical,
        &skeleton,
        &skin,
        &asset.manifest.config,
        &checkpoints,
        &mut |r| {
            bar.set_position(r.step as u64);
            if r.step % 10 == 0 || r.step == r.steps {
                bar.set_message(format!(
                    "loss {:.3} psnr {:.2} dB",
                    r.loss, r.psnr_reference
                ));
            }
            std::ops::ControlFlow::Continue(())
        },
    )?;
    bar.finish_and_clear();
    stage_rigid::store(&mut asset, &result)?;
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

fn run_static(args: &FitArgs, ds: &Dataset, frame: usize, config: FitConfig) -> Result<()> {
    let views = stage_static::training_views(ds, frame)?;
    let steps = config.static_stage.steps;
    let bar = progress_bar("static", steps);
    tracing::info!(
        "static stage: frame {frame}, {} training views, {} steps, preset {}",
        views.len(),
        steps,
        args.preset
    );
    let result = stage_static::run(
        &views,
        ds.info.background,
        frame,
        &config,
        &args.out,
        args.resume,
        &mut |r| {
            bar.set_position(r.step as u64);
            if r.step % 10 == 0 || r.step == r.steps {
                bar.set_message(format!(
                    "loss {:.3} psnr {:.2} dB {} Gaussians",
                    r.loss, r.psnr_reference, r.gaussians
                ));
            }
            std::ops::ControlFlow::Continue(())
        },
    )?;
    bar.finish_and_clear();

    stage_static::write_canonical(&result.model, &args.out.join(asset::CANONICAL))?;
    let manifest = AssetManifest {
        format: asset::ASSET_FORMAT.into(),
        dataset: DatasetRef {
            path: args.dataset.display().to_string(),
            name: ds.info.name.clone(),
        },
        frames: ds.info.frames,
        fps: ds.info.fps,
        canonical_frame: frame,
        stages: vec!["static".into()],
        canonical: asset::CANONICAL.into(),
        config,
        statistics: PerStage {
            static_stage: Some(result.statistics.clone()),
            rigid: None,
        },
        loss_history: PerStage {
            static_stage: Some(result.history),
            rigid: None,
        },
        // A new canonical model invalidates any earlier rig: `skelgs rig` makes it anew.
        skeleton: None,
        skinning: None,
        rig: None,
    };
    manifest.save(&args.out)?;
    for stale in [asset::RIG_TENSORS, asset::SURFACE, stage_rigid::CHECKPOINT] {
        let _ = std::fs::remove_file(args.out.join(stale));
    }
    if let Some(history) = &manifest.loss_history.static_stage {
        let curve = args.out.join("loss_static.png");
        crate::plot::plot(
            &curve,
            &format!("static stage: {}", ds.info.name),
            &[
                crate::plot::Series {
                    label: "loss (log)",
                    colour: [200, 60, 30],
                    points: history.iter().map(|h| (h.step as f64, h.loss)).collect(),
                    log: true,
                },
                crate::plot::Series {
                    label: "reference PSNR dB",
                    colour: [30, 90, 200],
                    points: history.iter().map(|h| (h.step as f64, h.psnr)).collect(),
                    log: false,
                },
                crate::plot::Series {
                    label: "Gaussians",
                    colour: [40, 140, 60],
                    points: history
                        .iter()
                        .map(|h| (h.step as f64, h.gaussians as f64))
                        .collect(),
                    log: false,
                },
            ],
        )?;
    }
    let s = &result.statistics;
    println!(
        "wrote {}: {} Gaussians (cloned {}, split {}, pruned {}), reference-view PSNR {:.2} dB, {} steps in {:.1} s",
        args.out.display(),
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
