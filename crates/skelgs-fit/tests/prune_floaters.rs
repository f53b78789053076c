//! Floaters (nearly transparent Gaussians that no training view draws with a pixel's
//! worth of colour) are pruned before a stage writes its model: the count is in
//! `asset.json`, what is left has none, and the eval PSNR stays within 0.05 dB of the
//! same fit with pruning off.

use std::path::Path;

mod common;

use skelgs_core::dataset::Dataset;
use skelgs_core::{Camera, Role};
use skelgs_fit::asset::{Asset, StageId};
use skelgs_fit::config::{FitConfig, Preset};
use skelgs_fit::densify::{floaters, max_view_weights};
use skelgs_fit::eval::evaluate;
use skelgs_fit::model::GaussianModel;
use skelgs_fit::pipeline::{Mode, Pipeline, Quiet};
use skelgs_render::Rasterizer;

/// The eval views' PSNR may fall by this much (dB) with pruning. It may rise more: a
/// floater no training view needs is haze in a view none trained on (measured: +0.12 dB
/// for the static model here).
const PSNR_TOLERANCE: f64 = 0.05;

fn fit(data: &Path, ds: &Dataset, out: &Path, config: &FitConfig, mode: Mode, stages: &[StageId]) {
    let mut p = Pipeline::new(data, ds, out, config, mode, Some(2), false).unwrap();
    p.run(stages, &mut Quiet).unwrap();
}

/// The reference and anchor cameras, which the stages train on.
fn training_cameras(ds: &Dataset) -> Vec<Camera> {
    let info = &ds.info;
    let mut views = vec![info.reference()];
    views.extend(info.views_with_role(Role::Anchor));
    views
        .into_iter()
        .map(|v| info.views[v].camera.clone())
        .collect()
}

/// `statistics.STAGE.pruned_floaters` as `asset.json` holds it.
fn pruned_in_manifest(dir: &Path, stage: &str) -> u64 {
    let text = std::fs::read_to_string(dir.join("asset.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["statistics"][stage]["pruned_floaters"]
        .as_u64()
        .unwrap_or_else(|| panic!("statistics.{stage}.pruned_floaters missing"))
}

fn with_static_pruning(opacity: f32) -> FitConfig {
    let mut c = Preset::Quick.config();
    c.static_stage.prune_opacity = opacity;
    c.static_stage.prune_weight = 0.5;
    c
}

#[test]
fn the_static_stage_prunes_exactly_its_floaters_and_keeps_the_eval_psnr() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let ds = common::synth("quadruped", 0, 4, 64, &data);
    let (on, off) = (tmp.path().join("on"), tmp.path().join("off"));
    fit(
        &data,
        &ds,
        &on,
        &with_static_pruning(0.05),
        Mode::Full,
        &[StageId::Static],
    );
    fit(
        &data,
        &ds,
        &off,
        &with_static_pruning(0.0),
        Mode::Full,
        &[StageId::Static],
    );
    let (on_asset, off_asset) = (Asset::open(&on).unwrap(), Asset::open(&off).unwrap());
    let (kept, all) = (&on_asset.canonical, &off_asset.canonical);

    // Pruning runs after training: the unpruned model less its floaters, row for row.
    let cameras = training_cameras(&ds);
    let cams: Vec<&Camera> = cameras.iter().collect();
    let bg = ds.info.background;
    let lr = &Preset::Quick.config().static_stage.lr;
    let model = GaussianModel::from_gaussians(all, lr, 1, 0.5);
    let w = max_view_weights(all, &cams, bg, &mut Rasterizer::new());
    let gone = floaters(&model, &w, 0.05, 0.5);
    let removed = gone.iter().filter(|&&f| f).count();
    eprintln!(
        "static: {removed} of {} Gaussians pruned ({} below opacity 0.05)",
        all.len(),
        (0..all.len()).filter(|&i| all.opacity(i) < 0.05).count()
    );
    assert!(removed > 0, "the unpruned quick fit has floaters to prune");
    let mut expected = model.clone();
    expected.retain(&gone.iter().map(|&f| !f).collect::<Vec<_>>());
    assert_eq!(&expected.gaussians(), kept);
    assert_eq!(pruned_in_manifest(&on, "static"), removed as u64);
    assert_eq!(pruned_in_manifest(&off, "static"), 0);
    let stats = on_asset.manifest.statistics.static_stage.as_ref().unwrap();
    assert_eq!(stats.gaussians, kept.len());

    // What is left has no floater: removing a Gaussian only raises the others' weights.
    let left = GaussianModel::from_gaussians(kept, lr, 1, 0.5);
    let w = max_view_weights(kept, &cams, bg, &mut Rasterizer::new());
    assert!(!floaters(&left, &w, 0.05, 0.5).into_iter().any(|f| f));

    let frame = on_asset.manifest.canonical_frame;
    let psnr = |g: &skelgs_core::Gaussians| evaluate(&ds, &[frame], |_| g.clone()).unwrap().psnr;
    let (p_on, p_off) = (psnr(kept), psnr(all));
    eprintln!("static: eval PSNR {p_off:.3} dB unpruned, {p_on:.3} dB pruned");
    assert!(
        p_on >= p_off - PSNR_TOLERANCE,
        "eval PSNR {p_on:.3} pruned vs {p_off:.3} dB"
    );
}

#[test]
fn a_nonrigid_mode_fit_prunes_its_refined_model_and_a_rigged_one_keeps_its_rows() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let ds = common::synth("quadruped", 0, 4, 64, &data);
    let mut on = Preset::Quick.config();
    on.nonrigid.steps = 150;
    assert!(on.nonrigid.prune_opacity > 0.0, "on by default");
    let mut off = on.clone();
    off.nonrigid.prune_opacity = 0.0;
    let (dir_on, dir_off) = (tmp.path().join("on"), tmp.path().join("off"));
    fit(&data, &ds, &dir_on, &on, Mode::Nonrigid, &[]);
    fit(&data, &ds, &dir_off, &off, Mode::Nonrigid, &[]);
    let (a_on, a_off) = (
        Asset::open(&dir_on).unwrap(),
        Asset::open(&dir_off).unwrap(),
    );
    let (n_on, n_off) = (a_on.canonical.len(), a_off.canonical.len());
    let pruned = pruned_in_manifest(&dir_on, "nonrigid");
    eprintln!("nonrigid mode: {pruned} of {n_off} Gaussians pruned");
    assert!(pruned > 0);
    assert_eq!(n_off - n_on, pruned as usize);
    assert_eq!(pruned_in_manifest(&dir_off, "nonrigid"), 0);
    // The static model the stage started from is the same in both.
    assert_eq!(
        a_on.static_canonical().unwrap(),
        a_off.static_canonical().unwrap()
    );
    let psnr = |a: &Asset| {
        let anim = a.animator().unwrap();
        evaluate(&ds, &a.frames().unwrap(), |f| anim.gaussians_at(f))
            .unwrap()
            .psnr
    };
    let (p_on, p_off) = (psnr(&a_on), psnr(&a_off));
    eprintln!("nonrigid mode: eval PSNR {p_off:.3} dB unpruned, {p_on:.3} dB pruned");
    assert!(
        p_on >= p_off - PSNR_TOLERANCE,
        "eval PSNR {p_on:.3} pruned vs {p_off:.3} dB"
    );

    // Full mode: the rig's weights share the static model's rows, so the refined model
    // keeps them all.
    let mut full = on.clone();
    full.rigid.steps_per_frame = 10;
    full.rigid.simplify.enabled = false;
    full.nonrigid.steps = 20;
    let dir = tmp.path().join("full");
    fit(&data, &ds, &dir, &full, Mode::Full, &[]);
    let a = Asset::open(&dir).unwrap();
    assert_eq!(pruned_in_manifest(&dir, "nonrigid"), 0);
    let n = a.static_canonical().unwrap().len();
    assert_eq!(a.canonical.len(), n);
    assert_eq!(
        a.skin().unwrap().unwrap().weights.len(),
        n * a.manifest.skinning.as_ref().unwrap().k
    );
}
