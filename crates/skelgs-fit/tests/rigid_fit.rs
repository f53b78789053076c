//! The rigid stage on a small synthetic clip, through the pipeline: posing the skeleton
//! beats holding the static model still, and a stopped fit resumes to the same asset,
//! keeping its finished stages.

mod common;
use common::{fit_asset, synth, StopAt};

use std::path::Path;

use skelgs_core::dataset::Dataset;
use skelgs_fit::asset::{Asset, StageId};
use skelgs_fit::config::{FitConfig, Preset};
use skelgs_fit::eval::evaluate;
use skelgs_fit::pipeline::{Mode, Pipeline};

#[test]
fn rigid_fit_beats_the_static_model_held_still() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = synth("worm", 0, 8, 64, &tmp.path().join("d"));
    let config = Preset::Quick.config();
    let asset = fit_asset(
        &tmp.path().join("d"),
        &ds,
        &tmp.path().join("a"),
        &config,
        Mode::Rigid,
        4,
        false,
        &mut StopAt::new(None, 0),
    )
    .unwrap();
    let canonical = asset.canonical.clone();
    let skeleton = asset.skeleton().unwrap().unwrap();
    let weights = asset.skin().unwrap().unwrap();
    let motion = asset.motion().unwrap().unwrap();
    let seconds = asset.manifest.statistics.rigid.as_ref().unwrap().seconds;

    let frames: Vec<usize> = (0..8).collect();
    let still = evaluate(&ds, &frames, |_| canonical.clone()).unwrap();
    let rigid = evaluate(&ds, &frames, |t| {
        motion.posed(&canonical, &skeleton, &weights, t)
    })
    .unwrap();
    eprintln!(
        "worm@64, 8 frames: static held still {:.2} dB / IoU {:.3}; rigid {:.2} dB / IoU {:.3} ({} joints, {:.1} s)",
        still.psnr, still.mask_iou, rigid.psnr, rigid.mask_iou, skeleton.len(), seconds
    );
    // Stated margin: at least 2 dB over all frames and eval views.
    assert!(
        rigid.psnr > still.psnr + 2.0,
        "rigid {:.2} vs still {:.2}",
        rigid.psnr,
        still.psnr
    );
    assert!(rigid.mask_iou > still.mask_iou);
}

#[test]
fn rigid_resume_equals_an_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = synth("biped", 1, 4, 48, &tmp.path().join("d"));
    let mut config = Preset::Quick.config();
    config.static_stage.steps = 60;
    config.rigid.steps = Some(30);
    // The whole stage sweeps outward (radius 2 from step 15), and the resumed run
    // (from the checkpoint at step 14) crosses that change.
    config.rigid.sweep = 1.0;
    config.rigid.checkpoint_every = 7;
    // The skinning weights start moving at step 12, so the resumed run restores them.
    config.rigid.refine_skin.enabled = true;
    config.rigid.refine_skin.from = 0.4;
    let fit = |dir: &str, resume: bool, stop: Option<u32>| {
        fit_asset(
            &tmp.path().join("d"),
            &ds,
            &tmp.path().join(dir),
            &config,
            Mode::Rigid,
            2,
            resume,
            &mut StopAt::new(Some(StageId::Rigid), stop.unwrap_or(0)),
        )
    };
    let whole = fit("a", false, None).unwrap();
    let err = fit("b", false, Some(17)).err().unwrap();
    assert!(
        matches!(
            err,
            skelgs_fit::FitError::Interrupted {
                step: 17,
                checkpoint: Some(14)
            }
        ),
        "{err}"
    );
    // The finished static stage and rig are kept byte for byte; the rigid stage
    // continues from its checkpoint.
    let kept = |f: &str| std::fs::read(tmp.path().join("b").join(f)).unwrap();
    let before = [kept("canonical.ply"), kept("surface.ply")];
    let resumed = fit("b", true, None).unwrap();
    assert_eq!(before, [kept("canonical.ply"), kept("surface.ply")]);
    let stats = resumed.manifest.statistics.rigid.as_ref().unwrap();
    assert_eq!(stats.steps, 30);
    assert_eq!(
        resumed.motion().unwrap(),
        whole.motion().unwrap(),
        "poses are bitwise equal"
    );
    assert_eq!(resumed.manifest.loss_history, whole.manifest.loss_history);
    for f in [
        "canonical.ply",
        "rig.safetensors",
        "surface.ply",
        "canonical_rigid.ply",
    ] {
        let read = |d: &str| std::fs::read(tmp.path().join(d).join(f)).unwrap();
        assert_eq!(read("a"), read("b"), "{f}");
    }
}

#[test]
fn skin_refinement_moves_the_weights_keeps_their_joints_and_reruns_from_the_rig() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("d");
    let ds = synth("worm", 0, 8, 64, &data);
    let mut off = Preset::Quick.config();
    off.rigid.steps_per_frame = 30;
    off.rigid.simplify.enabled = false;
    off.rigid.refine_skin.enabled = false;
    let mut on = off.clone();
    on.rigid.refine_skin.enabled = true;
    let fit =
        |dir: &str, config: &FitConfig| fit_rigid(&data, &ds, &tmp.path().join(dir), config, 4);
    let (plain, refined) = (fit("off", &off), fit("on", &on));
    let (w0, w) = (
        plain.skin().unwrap().unwrap(),
        refined.skin().unwrap().unwrap(),
    );
    let change = refined.manifest.skinning.as_ref().unwrap().refined;
    assert!(plain.manifest.skinning.as_ref().unwrap().refined.is_none());
    // Each Gaussian keeps the rig's joints; its weights are a distribution over them.
    assert_eq!(w.indices, w0.indices);
    for row in w.weights.chunks(w.k) {
        let total: f32 = row.iter().sum();
        assert!((total - 1.0).abs() < 1e-5 && row.iter().all(|&v| v >= 0.0));
    }
    let moved: f64 = w
        .weights
        .iter()
        .zip(&w0.weights)
        .map(|(a, b)| (a - b).abs() as f64)
        .sum::<f64>()
        / (w.weights.len() / w.k) as f64;
    eprintln!("skinning weights moved by {moved:.4} per Gaussian (recorded {change:?})");
    let change = change.expect("the refinement is recorded");
    assert!(change > 1e-3, "the weights did not move ({change})");
    // Recorded against the rig's normalised weights, which IDW's are to rounding.
    assert!((change - moved).abs() < 1e-4, "{change} vs {moved}");
    let frames: Vec<usize> = (0..8).collect();
    let training = |a: &Asset| {
        let (s, w, m) = (
            a.skeleton().unwrap().unwrap(),
            a.skin().unwrap().unwrap(),
            a.motion().unwrap().unwrap(),
        );
        skelgs_fit::eval::evaluate_training_views(&ds, &frames, |t| {
            m.posed(&a.canonical, &s, &w, t)
        })
        .unwrap()
    };
    let (a, b) = (training(&plain), training(&refined));
    eprintln!(
        "training views: {:.2} dB / IoU {:.3} with the rig's weights, {:.2} dB / IoU {:.3} refined",
        a.psnr, a.mask_iou, b.psnr, b.mask_iou
    );
    // A rerun of the rigid stage without the refinement starts from the rig's weights,
    // remade from the skeleton: the unrefined asset comes out, byte for byte.
    let rerun = rerun_rigid(&data, &ds, &tmp.path().join("on"), &off, 4);
    let read = |d: &str| std::fs::read(tmp.path().join(d).join("rig.safetensors")).unwrap();
    assert_eq!(read("on"), read("off"));
    assert!(rerun.manifest.skinning.unwrap().refined.is_none());
}

/// A rigid-mode fit of `ds` (stored at `data`) into `dir`, run to the end.
fn fit_rigid(data: &Path, ds: &Dataset, dir: &Path, config: &FitConfig, frame: usize) -> Asset {
    fit_asset(
        data,
        ds,
        dir,
        config,
        Mode::Rigid,
        frame,
        false,
        &mut StopAt::new(None, 0),
    )
    .unwrap()
}

/// The eval views' scores over `frames` of `a` posed by its skeleton, weights and motion.
fn eval_posed(ds: &Dataset, a: &Asset, frames: &[usize]) -> skelgs_fit::eval::EvalReport {
    let (s, w, m) = (
        a.skeleton().unwrap().unwrap(),
        a.skin().unwrap().unwrap(),
        a.motion().unwrap().unwrap(),
    );
    evaluate(ds, frames, |t| m.posed(&a.canonical, &s, &w, t)).unwrap()
}

/// Reruns only the rigid stage of the asset in `dir`, with `config`.
fn rerun_rigid(data: &Path, ds: &Dataset, dir: &Path, config: &FitConfig, frame: usize) -> Asset {
    Pipeline::new(data, ds, dir, config, Mode::Rigid, Some(frame), false)
        .unwrap()
        .run(&[StageId::Rigid], &mut StopAt::new(None, 0))
        .unwrap();
    Asset::load(dir).unwrap()
}

/// A quadruped clip whose fitted skeleton has joints that never bend.
fn quadruped(dir: &Path) -> Dataset {
    synth("quadruped", 0, 6, 64, dir)
}

fn simplify_config() -> FitConfig {
    let mut config = Preset::Quick.config();
    config.static_stage.steps = 150;
    config.rigid.steps_per_frame = 40;
    config.rigid.simplify.refit_steps_per_frame = 10;
    config.rigid.checkpoint_every = 25;
    config
}

#[test]
fn simplification_merges_still_joints_keeps_quality_and_reruns_from_the_rig() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("d");
    let ds = quadruped(&data);
    let config = simplify_config();
    let fit =
        |dir: &str, config: &FitConfig| fit_rigid(&data, &ds, &tmp.path().join(dir), config, 3);
    let asset = fit("a", &config);
    let info = asset
        .manifest
        .simplified
        .clone()
        .expect("simplification ran");
    let skeleton = asset.skeleton().unwrap().unwrap();
    let rig = skelgs_rig::skeleton::Skeleton::from_json(&info.rig_skeleton, "rig").unwrap();
    eprintln!(
        "simplified {} -> {} joints at {:.1}°: {} merged, {} dropped; training views {:.2} -> {:.2} dB",
        info.joints_before,
        info.joints_after,
        info.merge_degrees,
        info.merged.len(),
        info.dropped.len(),
        info.psnr_before,
        info.psnr_after
    );
    assert!(info.kept, "{info:?}");
    assert_eq!(info.joints_before, rig.len());
    assert_eq!(info.joints_after, skeleton.len());
    assert!(skeleton.len() < rig.len(), "nothing was simplified");
    assert_eq!(
        info.merged.len() + info.dropped.len(),
        rig.len() - skeleton.len()
    );
    assert!(info.psnr_after >= info.psnr_before - 0.3);
    // The kept joints are the rig's, where they were; the gone ones are gone.
    for (j, name) in skeleton.names.iter().enumerate() {
        let r = rig.names.iter().position(|n| n == name).unwrap();
        assert_eq!(skeleton.positions[j], rig.positions[r]);
    }
    for gone in info.merged.iter().chain(&info.dropped) {
        assert!(!skeleton.names.contains(gone));
    }
    // The stored asset poses with the simplified skeleton and weights: it scores on
    // the eval views within the same budget of the unsimplified fit.
    let motion = asset.motion().unwrap().unwrap();
    let weights = asset.skin().unwrap().unwrap();
    assert_eq!(motion.joints(), skeleton.len());
    assert!(weights
        .indices
        .iter()
        .all(|&i| (i as usize) < skeleton.len()));
    // The weights went on moving in the finish's re-fit; what is recorded is their
    // change against the simplified skeleton's own rig weights (0 to 2).
    let info_skin = asset.manifest.skinning.clone().unwrap();
    let points = asset.static_canonical().unwrap().centres();
    let rig_weights = skelgs_rig::skinning::skin(&points, &skeleton, info_skin.k, info_skin.mode);
    assert_eq!(weights.indices, rig_weights.indices, "the rig's joints");
    let moved: f64 = weights
        .weights
        .iter()
        .zip(&rig_weights.weights)
        .map(|(a, b)| (a - b).abs() as f64)
        .sum::<f64>()
        / (weights.weights.len() / weights.k) as f64;
    let recorded = info_skin.refined.expect("the weights are refined");
    eprintln!("weights moved by {moved:.4} per Gaussian from the simplified rig's (recorded {recorded:.4})");
    assert!(
        moved > 1e-3 && (recorded - moved).abs() < 1e-6,
        "{recorded} vs {moved}"
    );
    let frames: Vec<usize> = (0..6).collect();
    let score = |a: &Asset| eval_posed(&ds, a, &frames);
    let mut off = config.clone();
    off.rigid.simplify.enabled = false;
    let full = fit("off", &off);
    assert!(full.manifest.simplified.is_none());
    assert_eq!(full.skeleton().unwrap().unwrap(), rig);
    let (simple, whole) = (score(&asset), score(&full));
    eprintln!(
        "eval views: {:.2} dB / IoU {:.3} simplified, {:.2} dB / IoU {:.3} not",
        simple.psnr, simple.mask_iou, whole.psnr, whole.mask_iou
    );
    assert!(simple.psnr > whole.psnr - 0.5);
    // Rerunning the rigid stage starts from the rig's skeleton again, not the
    // simplified one: the same asset comes out.
    let before = std::fs::read(tmp.path().join("a/rig.safetensors")).unwrap();
    let rerun = rerun_rigid(&data, &ds, &tmp.path().join("a"), &config, 3);
    assert_eq!(
        rerun.manifest.simplified,
        asset.manifest.simplified.map(|mut i| {
            i.seconds = rerun.manifest.simplified.as_ref().unwrap().seconds;
            i
        })
    );
    assert_eq!(
        std::fs::read(tmp.path().join("a/rig.safetensors")).unwrap(),
        before
    );
}

#[test]
fn a_fit_stopped_in_the_simplifying_refit_resumes_to_the_same_asset() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("d");
    let ds = quadruped(&data);
    let config = simplify_config();
    let fit = |dir: &str, resume: bool, stop: &mut StopAt| {
        fit_asset(
            &data,
            &ds,
            &tmp.path().join(dir),
            &config,
            Mode::Rigid,
            3,
            resume,
            stop,
        )
    };
    let whole = fit("a", false, &mut StopAt::new(None, 0)).unwrap();
    // Step 30 of the rigid stage passes once (the fit), then stops the re-fit.
    let err = fit("b", false, &mut StopAt::nth(Some(StageId::Rigid), 30, 1))
        .err()
        .unwrap();
    assert!(
        matches!(
            err,
            skelgs_fit::FitError::Interrupted {
                step: 30,
                checkpoint: Some(25)
            }
        ),
        "{err}"
    );
    assert!(!Asset::load(&tmp.path().join("b"))
        .unwrap()
        .manifest
        .has(StageId::Rigid));
    let resumed = fit("b", true, &mut StopAt::new(None, 0)).unwrap();
    assert_eq!(resumed.motion().unwrap(), whole.motion().unwrap());
    assert_eq!(resumed.skeleton().unwrap(), whole.skeleton().unwrap());
    let info = |a: &Asset| {
        let mut i = a.manifest.simplified.clone().unwrap();
        i.seconds = 0.0;
        i
    };
    assert_eq!(info(&resumed), info(&whole));
    for f in ["canonical.ply", "rig.safetensors", "canonical_rigid.ply"] {
        let read = |d: &str| std::fs::read(tmp.path().join(d).join(f)).unwrap();
        assert_eq!(read("a"), read("b"), "{f}");
    }
    // Stopped again while the Gaussians train under the final motion: the third time
    // the stage reaches step 30 (the fit, the simplifying re-fit, then their first
    // training), and the fifth (after the motion's re-fit to them, their second).
    for (dir, pass, part) in [
        ("c", 2, "rigid_gaussians"),
        ("e", 4, "rigid_gaussians_again"),
    ] {
        let err = fit(dir, false, &mut StopAt::nth(Some(StageId::Rigid), 30, pass))
            .err()
            .unwrap();
        assert!(
            matches!(
                err,
                skelgs_fit::FitError::Interrupted {
                    step: 30,
                    checkpoint: Some(25)
                }
            ),
            "{err}"
        );
        let checkpoint = tmp
            .path()
            .join(dir)
            .join(format!("checkpoint_{part}.safetensors"));
        assert!(checkpoint.exists(), "{}", checkpoint.display());
        fit(dir, true, &mut StopAt::new(None, 0)).unwrap();
        for f in ["canonical.ply", "rig.safetensors", "canonical_rigid.ply"] {
            let read = |d: &str| std::fs::read(tmp.path().join(d).join(f)).unwrap();
            assert_eq!(read("a"), read(dir), "{dir}: {f}");
        }
    }
}

#[test]
fn rigid_mode_trains_the_gaussians_under_the_motion_and_reruns_from_the_static_model() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("d");
    let ds = synth("worm", 0, 8, 64, &data);
    let mut off = Preset::Quick.config();
    off.rigid.steps_per_frame = 30;
    off.rigid.simplify.enabled = false;
    off.rigid.refine_skin.enabled = false;
    off.rigid.refine_gaussians.enabled = false;
    let mut on = off.clone();
    on.rigid.refine_gaussians.enabled = true;
    let fit =
        |dir: &str, config: &FitConfig| fit_rigid(&data, &ds, &tmp.path().join(dir), config, 4);
    let (plain, trained) = (fit("off", &off), fit("on", &on));
    let read = |d: &str, f: &str| std::fs::read(tmp.path().join(d).join(f)).unwrap();
    assert_eq!(plain.manifest.canonical, "canonical.ply");
    assert_eq!(trained.manifest.canonical, "canonical_rigid.ply");
    assert!(!tmp.path().join("off/canonical_rigid.ply").exists());
    // The motion was fitted first, then only re-fitted to the trained Gaussians with the
    // weights fixed: the weights and the static model are the plain fit's.
    assert_eq!(trained.skin().unwrap(), plain.skin().unwrap());
    assert_eq!(read("on", "canonical.ply"), read("off", "canonical.ply"));
    assert_ne!(trained.motion().unwrap(), plain.motion().unwrap());
    let (g0, g) = (&plain.canonical, &trained.canonical);
    assert_eq!(g.len(), g0.len(), "the count stays");
    assert_ne!(g.sh, g0.sh, "the colours trained");
    let frames: Vec<usize> = (0..8).collect();
    let score = |a: &Asset| eval_posed(&ds, a, &frames);
    let (a, b) = (score(&plain), score(&trained));
    eprintln!(
        "eval views, all frames: {:.2} dB / IoU {:.3} with the static model, {:.2} dB / IoU {:.3} trained under the motion",
        a.psnr, a.mask_iou, b.psnr, b.mask_iou
    );
    // Stated margin: the held-out views gain at least MARGIN dB.
    const MARGIN: f64 = 0.8;
    assert!(b.psnr > a.psnr + MARGIN, "{:.2} vs {:.2}", b.psnr, a.psnr);
    // A rerun without the training gives the plain asset back: the static model is the
    // canonical one again and the trained file is gone.
    let rerun = rerun_rigid(&data, &ds, &tmp.path().join("on"), &off, 4);
    assert_eq!(rerun.manifest.canonical, "canonical.ply");
    assert_eq!(rerun.canonical, plain.canonical);
    assert!(!tmp.path().join("on/canonical_rigid.ply").exists());
    assert_eq!(
        read("on", "rig.safetensors"),
        read("off", "rig.safetensors")
    );
}
