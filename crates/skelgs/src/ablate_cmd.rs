//! `skelgs ablate`: the paper's Table 3 on one dataset. The three motion models are fitted
//! from one shared static stage (so they differ only in how they move it), evaluated on
//! the eval views over all frames, and tabulated with the size of their deformation
//! module and the time of each stage.

use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::Args;
use serde::Serialize;
use skelgs_core::io;
use skelgs_fit::asset::Asset;
use skelgs_fit::eval::evaluate;

use crate::fit_cmd::{self, Mode, Pipeline};

#[derive(Args, Debug)]
pub struct AblateArgs {
    /// The dataset folder.
    pub dataset: PathBuf,
    /// Where the three assets (`full/`, `rigid/`, `nonrigid/`) and the tables
    /// (`ablation.md`, `ablation.json`) go.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Starting configuration: `paper` or `quick`.
    #[arg(long, default_value = "paper", value_parser = clap::builder::PossibleValuesParser::new(["paper", "quick"]))]
    pub preset: String,
    /// A TOML file whose keys override the preset.
    #[arg(long, value_name = "FILE.toml")]
    pub config: Option<PathBuf>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// The frame of the canonical model (default: the middle frame).
    #[arg(long, value_name = "K")]
    pub frame: Option<usize>,
    /// Keep the stages that finished in an earlier run and continue the others from
    /// their checkpoints.
    #[arg(long)]
    pub resume: bool,
}

/// One row of the table.
#[derive(Debug, Serialize)]
pub struct Row {
    pub mode: &'static str,
    pub psnr: f64,
    pub ssim: f64,
    pub mask_iou: f64,
    /// Parameters of the deformation module: poses and root translations, skinning
    /// weights (with their indices), and the field.
    pub motion_parameters: usize,
    pub skin_parameters: usize,
    pub field_parameters: usize,
    /// Their memory as stored (4 bytes each), MiB.
    pub deformation_mib: f64,
    pub gaussians: usize,
    /// Seconds per stage (the static stage is shared).
    pub seconds: Vec<(String, f64)>,
    pub total_seconds: f64,
}

#[derive(Debug, Serialize)]
pub struct Ablation {
    pub dataset: String,
    pub frames: usize,
    pub preset: String,
    pub rows: Vec<Row>,
}

fn has_stage(dir: &Path, stage: &str) -> bool {
    Asset::load(dir).is_ok_and(|a| a.manifest.stages.iter().any(|s| s == stage))
}

pub fn run(args: &AblateArgs) -> Result<()> {
    let ds = fit_cmd::open_dataset(&args.dataset)?;
    let frame = args.frame.unwrap_or(ds.info.frames / 2);
    anyhow::ensure!(
        frame < ds.info.frames,
        "--frame {frame} is out of range: {} has frames 0..{}",
        args.dataset.display(),
        ds.info.frames - 1
    );
    let config = fit_cmd::load_config(&args.preset, args.config.as_deref(), args.seed)?;
    // Indexed by `Mode as usize`.
    let dirs = [Mode::Full, Mode::Rigid, Mode::Nonrigid].map(|m| args.out.join(m.name()));
    let dir = |mode: Mode| -> &Path { &dirs[mode as usize] };
    for d in &dirs {
        fit_cmd::prepare_out(d)?;
    }
    let pipeline = |mode: Mode| Pipeline {
        dataset_path: &args.dataset,
        ds: &ds,
        out: dir(mode),
        config: &config,
        resume: args.resume,
        prior: None,
        guidance: Default::default(),
    };
    let done = |mode: Mode, stage: &str| args.resume && has_stage(dir(mode), stage);

    // The shared static stage, then each mode's own stages.
    if !done(Mode::Rigid, "static") {
        println!("== static (shared)");
        pipeline(Mode::Rigid).run_stage("static", frame, Mode::Rigid)?;
    }
    if !done(Mode::Nonrigid, "static") {
        crate::edit_cmd::copy_asset(dir(Mode::Rigid), dir(Mode::Nonrigid))?;
    }
    for stage in ["rig", "rigid"] {
        if !done(Mode::Rigid, stage) {
            println!("== rigid: {stage}");
            pipeline(Mode::Rigid).run_stage(stage, frame, Mode::Rigid)?;
        }
    }
    if !done(Mode::Full, "rigid") {
        crate::edit_cmd::copy_asset(dir(Mode::Rigid), dir(Mode::Full))?;
    }
    for mode in [Mode::Full, Mode::Nonrigid] {
        if !done(mode, "nonrigid") {
            println!("== {}: nonrigid", mode.name());
            pipeline(mode).run_stage("nonrigid", frame, mode)?;
        }
    }

    let mut rows = Vec::new();
    for mode in [Mode::Rigid, Mode::Nonrigid, Mode::Full] {
        println!("== evaluating {}", mode.name());
        rows.push(row(mode, dir(mode), &ds)?);
    }
    let table = Ablation {
        dataset: ds.info.name.clone(),
        frames: ds.info.frames,
        preset: args.preset.clone(),
        rows,
    };
    let md = markdown(&table);
    print!("{md}");
    io::write_atomic(&args.out.join("ablation.md"), md.as_bytes())?;
    io::write_atomic(
        &args.out.join("ablation.json"),
        serde_json::to_string_pretty(&table)?.as_bytes(),
    )?;
    println!("wrote {}", args.out.join("ablation.md").display());
    Ok(())
}

fn row(mode: Mode, dir: &Path, ds: &skelgs_core::dataset::Dataset) -> Result<Row> {
    let asset = Asset::load(dir)?;
    let frames: Vec<usize> = (0..ds.info.frames).collect();
    let animator = asset.animator()?;
    let report = evaluate(ds, &frames, |t| animator.gaussians_at(t))?;
    let m = &asset.manifest;
    let motion_parameters = animator
        .motion
        .as_ref()
        .map_or(0, |mo| mo.theta.len() + mo.root.len());
    let skin_parameters = match (&animator.motion, &m.skinning) {
        (Some(_), Some(s)) => 2 * s.k * asset.canonical.len(),
        _ => 0,
    };
    let field_parameters = m.deformation.as_ref().map_or(0, |d| d.parameters);
    let mut seconds = Vec::new();
    let s = &m.statistics;
    if let Some(st) = &s.static_stage {
        seconds.push(("static".to_string(), st.seconds));
    }
    if let (Some(rig), true) = (&m.rig, motion_parameters > 0) {
        seconds.push(("rig".into(), rig.timings.iter().map(|t| t.1).sum()));
    }
    if let Some(st) = &s.rigid {
        seconds.push(("rigid".into(), st.seconds));
    }
    if let Some(st) = &s.nonrigid {
        seconds.push(("nonrigid".into(), st.seconds));
    }
    Ok(Row {
        mode: mode.name(),
        psnr: report.psnr,
        ssim: report.ssim,
        mask_iou: report.mask_iou,
        motion_parameters,
        skin_parameters,
        field_parameters,
        deformation_mib: 4.0 * (motion_parameters + skin_parameters + field_parameters) as f64
            / (1024.0 * 1024.0),
        gaussians: asset.canonical.len(),
        total_seconds: seconds.iter().map(|s| s.1).sum(),
        seconds,
    })
}

fn markdown(t: &Ablation) -> String {
    let mut s = format!(
        "# Ablation on {} ({} frames, preset {})\n\nEval views, all frames. Deformation module: poses + root translations, skinning weights and indices, field; 4 bytes per parameter.\n\n",
        t.dataset, t.frames, t.preset
    );
    s += "| mode | PSNR (dB) | SSIM | mask IoU | deformation (MiB) | motion params | skin params | field params | Gaussians | seconds per stage | total (s) |\n";
    s += "|---|---|---|---|---|---|---|---|---|---|---|\n";
    for r in &t.rows {
        let stages: Vec<String> = r
            .seconds
            .iter()
            .map(|(k, v)| format!("{k} {v:.1}"))
            .collect();
        s += &format!(
            "| {} | {:.2} | {:.4} | {:.4} | {:.2} | {} | {} | {} | {} | {} | {:.1} |\n",
            r.mode,
            r.psnr,
            r.ssim,
            r.mask_iou,
            r.deformation_mib,
            r.motion_parameters,
            r.skin_parameters,
            r.field_parameters,
            r.gaussians,
            stages.join(", "),
            r.total_seconds
        );
    }
    s
}
