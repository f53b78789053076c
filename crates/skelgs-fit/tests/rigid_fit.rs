//! The rigid stage on a small synthetic clip: posing the skeleton beats holding the
//! static model still.

use std::ops::ControlFlow;

use glam::Vec3;
use skelgs_fit::config::Preset;
use skelgs_fit::eval::evaluate;
use skelgs_fit::stage_rigid::{self, Checkpointing};
use skelgs_fit::stage_static::{self, training_views};
use skelgs_rig::extract::{extract, RigOptions};
use skelgs_rig::skinning::{skin, SkinningMode};
use skelgs_synth::dataset::{synthesize, SynthOptions};
use skelgs_synth::subjects::Subject;

#[test]
fn rigid_fit_beats_the_static_model_held_still() {
    let tmp = tempfile::tempdir().unwrap();
    let options = SynthOptions {
        frames: 8,
        size: 64,
        ..SynthOptions::default()
    };
    let ds = synthesize(
        &Subject::build("worm", 0).unwrap(),
        &options,
        &tmp.path().join("d"),
        &|| {},
    )
    .unwrap();
    let config = Preset::Quick.config();
    let frame = 4;
    let views = training_views(&ds, frame).unwrap();
    std::fs::create_dir_all(tmp.path().join("a")).unwrap();
    let static_fit = stage_static::run(
        &views,
        ds.info.background,
        frame,
        &config,
        &tmp.path().join("a"),
        false,
        &mut |_| ControlFlow::Continue(()),
    )
    .unwrap();
    let canonical = static_fit.model.gaussians();
    let rig = extract(&canonical, &RigOptions::default()).unwrap();
    let points: Vec<Vec3> = (0..canonical.len()).map(|i| canonical.mean(i)).collect();
    let weights = skin(&points, &rig.skeleton, 4, SkinningMode::Idw);

    let frames: Vec<usize> = (0..8).collect();
    let still = evaluate(&ds, &frames, |_| canonical.clone()).unwrap();
    let checkpoints = Checkpointing {
        dir: &tmp.path().join("a"),
        resume: false,
    };
    let motion = stage_rigid::run(
        &ds,
        &canonical,
        &rig.skeleton,
        &weights,
        &config,
        &checkpoints,
        None,
        &mut |_| ControlFlow::Continue(()),
    )
    .unwrap();
    let rigid = evaluate(&ds, &frames, |t| {
        motion.motion.posed(&canonical, &rig.skeleton, &weights, t)
    })
    .unwrap();
    eprintln!(
        "worm@64, 8 frames: static held still {:.2} dB / IoU {:.3}; rigid {:.2} dB / IoU {:.3} ({} joints, {:.1} s)",
        still.psnr, still.mask_iou, rigid.psnr, rigid.mask_iou, rig.skeleton.len(), motion.seconds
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
    let options = SynthOptions {
        frames: 4,
        size: 48,
        ..SynthOptions::default()
    };
    let ds = synthesize(
        &Subject::build("biped", 1).unwrap(),
        &options,
        &tmp.path().join("d"),
        &|| {},
    )
    .unwrap();
    let mut config = Preset::Quick.config();
    config.static_stage.steps = 60;
    config.rigid.steps = 30;
    config.rigid.checkpoint_every = 10;
    let views = training_views(&ds, 2).unwrap();
    for d in ["s", "a", "b"] {
        std::fs::create_dir_all(tmp.path().join(d)).unwrap();
    }
    let canonical = stage_static::run(
        &views,
        ds.info.background,
        2,
        &config,
        &tmp.path().join("s"),
        false,
        &mut |_| ControlFlow::Continue(()),
    )
    .unwrap()
    .model
    .gaussians();
    let rig = extract(&canonical, &RigOptions::default()).unwrap();
    let points: Vec<Vec3> = (0..canonical.len()).map(|i| canonical.mean(i)).collect();
    let weights = skin(&points, &rig.skeleton, 4, SkinningMode::Idw);
    let fit = |dir: &str, resume: bool, stop: Option<u32>| {
        let c = Checkpointing {
            dir: &tmp.path().join(dir),
            resume,
        };
        stage_rigid::run(
            &ds,
            &canonical,
            &rig.skeleton,
            &weights,
            &config,
            &c,
            None,
            &mut |r| {
                if Some(r.step) == stop {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            },
        )
    };
    let whole = fit("a", false, None).unwrap();
    let err = fit("b", false, Some(25)).err().unwrap();
    assert!(
        matches!(
            err,
            skelgs_fit::FitError::Interrupted {
                step: 25,
                checkpoint: Some(20)
            }
        ),
        "{err}"
    );
    let resumed = fit("b", true, None).unwrap();
    assert_eq!(resumed.motion, whole.motion, "poses are bitwise equal");
    assert_eq!(resumed.history, whole.history);
}
