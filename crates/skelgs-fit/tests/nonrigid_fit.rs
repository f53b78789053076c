//! The non-rigid stage on a small synthetic clip: a fresh field is exactly the rigid
//! result, training it improves on the rigid motion, the field alone (no skeleton) beats
//! holding the model still, and a resumed run equals an uninterrupted one.

use std::ops::ControlFlow;

mod common;
use common::{fit_asset, Darken, StopAt};

use skelgs_core::dataset::Dataset;
use skelgs_core::Gaussians;
use skelgs_fit::config::{FitConfig, Preset};
use skelgs_fit::eval::evaluate;
use skelgs_fit::pipeline::Mode;
use skelgs_fit::stage_nonrigid::{self, Rig};
use skelgs_fit::stage_rigid::{self, Motion};
use skelgs_fit::trainer::RunOptions;
use skelgs_rig::skeleton::Skeleton;
use skelgs_rig::skinning::SkinWeights;
use skelgs_synth::dataset::{synthesize, SynthOptions};
use skelgs_synth::subjects::Subject;

struct Fitted {
    ds: Dataset,
    canonical: Gaussians,
    skeleton: Skeleton,
    weights: SkinWeights,
    motion: Motion,
}

/// Static, rig and rigid stages (the pipeline in `rigid` mode) on `subject` at `size`² over `frames` frames.
fn rigid_fit(
    dir: &std::path::Path,
    subject: &str,
    frames: usize,
    size: u32,
    config: &FitConfig,
) -> Fitted {
    let options = SynthOptions {
        frames,
        size,
        ..SynthOptions::default()
    };
    let ds = synthesize(
        &Subject::build(subject, 0).unwrap(),
        &options,
        &dir.join("d"),
        &|| {},
    )
    .unwrap();
    let asset = fit_asset(
        &dir.join("d"),
        &ds,
        &dir.join("a"),
        config,
        Mode::Rigid,
        frames / 2,
        false,
        &mut StopAt::new(None, 0),
    )
    .unwrap();
    let canonical = asset.canonical.clone();
    let skeleton = asset.skeleton().unwrap().unwrap();
    let weights = asset.skin().unwrap().unwrap();
    let motion = asset.motion().unwrap().unwrap();
    Fitted {
        ds,
        canonical,
        skeleton,
        weights,
        motion,
    }
}

fn nonrigid(
    f: &Fitted,
    with_rig: bool,
    config: &FitConfig,
    dir: &std::path::Path,
    resume: bool,
    stop: Option<u32>,
) -> Result<stage_nonrigid::NonrigidResult, skelgs_fit::FitError> {
    std::fs::create_dir_all(dir).unwrap();
    let rig = with_rig.then_some(Rig {
        skeleton: &f.skeleton,
        skin: &f.weights,
        motion: &f.motion,
    });
    stage_nonrigid::fit(
        &f.ds,
        &f.canonical,
        0.5,
        rig,
        None,
        RunOptions {
            dir,
            resume,
            config,
            progress: &mut |r| {
                if Some(r.step) == stop {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            },
        },
    )
}

#[test]
fn the_field_refines_the_rigid_motion() {
    let tmp = tempfile::tempdir().unwrap();
    let mut config = Preset::Quick.config();
    let f = rigid_fit(tmp.path(), "worm", 8, 64, &config);
    let frames: Vec<usize> = (0..8).collect();
    let posed =
        |canonical: &Gaussians, t: usize| f.motion.posed(canonical, &f.skeleton, &f.weights, t);
    let rigid = evaluate(&f.ds, &frames, |t| posed(&f.canonical, t)).unwrap();
    let still = evaluate(&f.ds, &frames, |_| f.canonical.clone()).unwrap();

    // No step: the canonical model comes back bitwise and the fresh field is the identity.
    config.nonrigid.steps = 0;
    let untrained = nonrigid(&f, true, &config, &tmp.path().join("n0"), false, None).unwrap();
    assert_eq!(untrained.canonical, f.canonical);
    for t in [0, 5] {
        let mut g = posed(&untrained.canonical, t);
        untrained.deformation.apply(&mut g, t);
        assert_eq!(g, posed(&f.canonical, t), "frame {t}");
    }

    config.nonrigid = Preset::Quick.config().nonrigid;
    let full = nonrigid(&f, true, &config, &tmp.path().join("n1"), false, None).unwrap();
    let full_eval = evaluate(&f.ds, &frames, |t| {
        let mut g = posed(&full.canonical, t);
        full.deformation.apply(&mut g, t);
        g
    })
    .unwrap();
    let alone = nonrigid(&f, false, &config, &tmp.path().join("n2"), false, None).unwrap();
    let alone_eval = evaluate(&f.ds, &frames, |t| {
        let mut g = alone.canonical.clone();
        alone.deformation.apply(&mut g, t);
        g
    })
    .unwrap();
    eprintln!(
        "worm@64, 8 frames: still {:.2} dB, rigid {:.2} dB, non-rigid only {:.2} dB, full {:.2} dB ({:.1} s)",
        still.psnr, rigid.psnr, alone_eval.psnr, full_eval.psnr, full.seconds
    );
    // Stated margins over all frames and eval views: the field adds at least 0.3 dB to
    // the rigid motion, and alone it moves the model better than holding it still.
    assert!(
        full_eval.psnr > rigid.psnr + 0.3,
        "full {:.2} vs rigid {:.2}",
        full_eval.psnr,
        rigid.psnr
    );
    assert!(
        alone_eval.psnr > still.psnr + 0.3,
        "non-rigid only {:.2} vs still {:.2}",
        alone_eval.psnr,
        still.psnr
    );
}

#[test]
fn nonrigid_resume_equals_an_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let mut config = Preset::Quick.config();
    config.static_stage.steps = 60;
    config.rigid.steps = Some(20);
    config.nonrigid.steps = 30;
    config.nonrigid.checkpoint_every = 10;
    let f = rigid_fit(tmp.path(), "biped", 4, 48, &config);
    let whole = nonrigid(&f, true, &config, &tmp.path().join("w"), false, None).unwrap();
    let err = nonrigid(&f, true, &config, &tmp.path().join("r"), false, Some(25))
        .err()
        .unwrap();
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
    let resumed = nonrigid(&f, true, &config, &tmp.path().join("r"), true, None).unwrap();
    assert_eq!(resumed.canonical, whole.canonical, "bitwise equal");
    assert_eq!(resumed.deformation, whole.deformation);
    assert_eq!(resumed.history, whole.history);

    // Another configuration cannot resume that checkpoint.
    config.nonrigid.lambda_plane_tv *= 2.0;
    let err = nonrigid(&f, true, &config, &tmp.path().join("r"), true, None)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("another configuration"), "{err}");
}

/// Score distillation guides the dynamic stages too: each step's SDS views are judged
/// relative to the nearest input view (reference or anchor) of the step's frame, each
/// input view is conditioned on once with its own image, and the gradient moves the fit.
#[test]
fn the_prior_guides_the_dynamic_stages() {
    let tmp = tempfile::tempdir().unwrap();
    let mut config = Preset::Quick.config();
    let f = rigid_fit(tmp.path(), "worm", 4, 32, &config);
    config.rigid.steps = Some(12);
    config.nonrigid.steps = 12;
    config.prior.views_per_step = 2;
    let inputs = skelgs_fit::sds::dataset_inputs(&f.ds.info);
    let check = |darken: &Darken, stage: &str| {
        assert_eq!(darken.calls.len(), 2 * 12, "{stage}: 2 SDS views per step");
        let mut frames = std::collections::BTreeSet::new();
        for (angles, input) in &darken.calls {
            let nearest = inputs
                .iter()
                .min_by(|a, b| angles.angle_to(&a.1).total_cmp(&angles.angle_to(&b.1)))
                .unwrap();
            assert_eq!(input.view, nearest.0, "{stage}: {angles:?}");
            assert!(input.frame < 4, "{stage}");
            frames.insert(input.frame);
        }
        assert!(
            frames.len() > 1,
            "{stage}: every step's own frame, not one frame"
        );
        for (i, (key, angles, width)) in darken.conditioned.iter().enumerate() {
            assert!(
                darken.conditioned[..i].iter().all(|c| c.0 != *key),
                "{key:?} twice"
            );
            let (_, want) = inputs.iter().find(|v| v.0 == key.view).unwrap();
            assert_eq!(angles, want, "{stage}");
            assert_eq!(*width, 32, "{stage}: the input view's own image");
        }
    };
    let dir = |name: &str| {
        let d = tmp.path().join(name);
        std::fs::create_dir_all(&d).unwrap();
        d
    };

    let rigid = |out: &std::path::Path, prior: Option<&mut dyn skelgs_prior::Guidance>| {
        stage_rigid::fit(
            &f.ds,
            &f.canonical,
            f.ds.info.frames / 2,
            &f.skeleton,
            &f.weights,
            prior,
            RunOptions {
                dir: out,
                resume: false,
                config: &config,
                progress: &mut |_| ControlFlow::Continue(()),
            },
        )
        .unwrap()
    };
    let mut darken = Darken::new(16);
    let guided = rigid(&dir("r1"), Some(&mut darken));
    let plain = rigid(&dir("r0"), None);
    check(&darken, "rigid");
    assert_ne!(
        guided.motion.theta, plain.motion.theta,
        "the prior moves the poses"
    );

    let mut darken = Darken::new(16);
    let rig = Rig {
        skeleton: &f.skeleton,
        skin: &f.weights,
        motion: &f.motion,
    };
    let guided = stage_nonrigid::fit(
        &f.ds,
        &f.canonical,
        0.5,
        Some(rig),
        Some(&mut darken),
        RunOptions {
            dir: &dir("n1"),
            resume: false,
            config: &config,
            progress: &mut |_| ControlFlow::Continue(()),
        },
    )
    .unwrap();
    let plain = nonrigid(&f, true, &config, &dir("n0"), false, None).unwrap();
    check(&darken, "nonrigid");
    assert_ne!(
        guided.canonical, plain.canonical,
        "the prior moves the model"
    );
}
