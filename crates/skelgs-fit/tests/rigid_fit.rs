//! The rigid stage on a small synthetic clip, through the pipeline: posing the skeleton
//! beats holding the static model still, and a stopped fit resumes to the same asset,
//! keeping its finished stages.

mod common;
use common::{fit_asset, StopAt};

use skelgs_fit::asset::StageId;
use skelgs_fit::config::Preset;
use skelgs_fit::eval::evaluate;
use skelgs_fit::pipeline::Mode;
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
    config.rigid.steps = Some(30);
    // The whole stage sweeps outward (radius 2 from step 15), and the resumed run
    // (from the checkpoint at step 14) crosses that change.
    config.rigid.sweep = 1.0;
    config.rigid.checkpoint_every = 7;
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
    for f in ["canonical.ply", "rig.safetensors", "surface.ply"] {
        let read = |d: &str| std::fs::read(tmp.path().join(d).join(f)).unwrap();
        assert_eq!(read("a"), read("b"), "{f}");
    }
}
