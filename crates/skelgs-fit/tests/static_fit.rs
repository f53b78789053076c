//! The static stage end to end on a small synthetic dataset: quality, exact resume, and
//! the non-finite guard.

use std::ops::ControlFlow;
use std::path::Path;

mod common;
use common::Darken;

use skelgs_core::dataset::Dataset;
use skelgs_fit::checkpoint::checkpoint_file;
use skelgs_fit::config::{FitConfig, Preset};
use skelgs_fit::eval::evaluate;
use skelgs_fit::sds::view_angles;
use skelgs_fit::stage_static::{self, training_views, StaticResult};
use skelgs_fit::trainer::RunOptions;
use skelgs_fit::FitError;

fn dataset(dir: &Path) -> Dataset {
    common::synth("quadruped", 0, 4, 64, dir)
}

fn fit(
    ds: &Dataset,
    config: &FitConfig,
    out: &Path,
    resume: bool,
    stop_at: Option<u32>,
) -> Result<StaticResult, FitError> {
    std::fs::create_dir_all(out).unwrap();
    let views = training_views(ds, 2)?;
    stage_static::fit(
        &views,
        ds.info.background,
        2,
        None,
        RunOptions {
            dir: out,
            resume,
            config,
            progress: &mut |r| {
                if Some(r.step) == stop_at {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            },
        },
    )
}

#[test]
fn quick_static_fit_reaches_the_stated_quality_on_eval_views() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(&tmp.path().join("data"));
    let config = Preset::Quick.config();
    let result = fit(&ds, &config, &tmp.path().join("asset"), false, None).unwrap();
    let g = result.model.gaussians();
    let report = evaluate(&ds, &[2], |_| g.clone()).unwrap();
    eprintln!(
        "quick fit of quadruped@64: eval PSNR {:.2} dB, SSIM {:.4}, mask IoU {:.4}, {} Gaussians",
        report.psnr,
        report.ssim,
        report.mask_iou,
        g.len()
    );
    // Stated target: 28 dB and IoU 0.85 on the four held-out views (measured: ≈ 32 dB, 0.94).
    assert!(report.psnr >= 28.0, "eval PSNR {:.2}", report.psnr);
    assert!(
        report.mask_iou >= 0.85,
        "eval mask IoU {:.3}",
        report.mask_iou
    );
    assert_eq!(report.views.len(), 4);
    // Training improved the reference view a lot.
    let h = &result.history;
    assert!(h.last().unwrap().psnr > h[0].psnr + 10.0);
}

#[test]
fn resume_equals_an_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(&tmp.path().join("data"));
    let mut config = Preset::Quick.config();
    let s = &mut config.static_stage;
    s.steps = 60;
    s.num_points = 800;
    s.checkpoint_every = 20;
    s.densify.from = 10;
    s.densify.until = 50;
    s.densify.every = 10;
    s.densify.opacity_reset_every = 30;

    let whole = fit(&ds, &config, &tmp.path().join("a"), false, None).unwrap();
    let err = fit(&ds, &config, &tmp.path().join("b"), false, Some(50))
        .err()
        .unwrap();
    assert!(
        matches!(
            err,
            FitError::Interrupted {
                step: 50,
                checkpoint: Some(40)
            }
        ),
        "{err}"
    );
    let resumed = fit(&ds, &config, &tmp.path().join("b"), true, None).unwrap();

    assert_eq!(
        resumed.model, whole.model,
        "parameters and Adam moments are bitwise equal"
    );
    assert_eq!(resumed.history, whole.history);
    let (mut a, mut b) = (whole.statistics.clone(), resumed.statistics.clone());
    a.seconds = 0.0;
    b.seconds = 0.0;
    assert_eq!(a, b);
    assert!(
        whole.statistics.split + whole.statistics.cloned > 0,
        "the test crosses densification"
    );

    // A checkpoint of another configuration is refused, naming the file.
    let mut other = config.clone();
    other.seed = 9;
    let e = fit(&ds, &other, &tmp.path().join("b"), true, None)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("checkpoint_static.safetensors") && e.contains("another configuration"),
        "{e}"
    );
}

#[test]
fn a_non_finite_loss_stops_the_run_and_keeps_the_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(&tmp.path().join("data"));
    let mut config = Preset::Quick.config();
    config.static_stage.steps = 30;
    config.static_stage.checkpoint_every = 10;
    config.static_stage.num_points = 300;
    let out = tmp.path().join("asset");
    std::fs::create_dir_all(&out).unwrap();
    let mut views = training_views(&ds, 2).unwrap();
    let ok = stage_static::fit(
        &views,
        ds.info.background,
        2,
        None,
        RunOptions {
            dir: &out,
            resume: false,
            config: &config,
            progress: &mut |r| {
                if r.step == 15 {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            },
        },
    );
    assert!(ok.is_err());
    // Poison the reference target: the resumed run meets a NaN loss at step 10.
    views[0].target.rgb[5] = f32::NAN;
    let e = stage_static::fit(
        &views,
        ds.info.background,
        2,
        None,
        RunOptions {
            dir: &out,
            resume: true,
            config: &config,
            progress: &mut |_| ControlFlow::Continue(()),
        },
    )
    .err()
    .unwrap();
    let text = e.to_string();
    assert!(matches!(e, FitError::NonFinite { step: 10, .. }), "{text}");
    assert!(
        text.contains("the loss (NaN)") && text.contains("last good checkpoint (step 10)"),
        "{text}"
    );
    assert!(out.join(checkpoint_file("static")).exists());
}

#[test]
fn the_prior_sees_its_views_and_moves_the_fit() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(&tmp.path().join("data"));
    let mut config = Preset::Quick.config();
    config.static_stage.steps = 30;
    config.prior.views_per_step = 2;
    let views = training_views(&ds, 2).unwrap();
    let run = |dir: &str, prior: Option<&mut dyn skelgs_prior::Guidance>| {
        let out = tmp.path().join(dir);
        std::fs::create_dir_all(&out).unwrap();
        stage_static::fit(
            &views,
            ds.info.background,
            2,
            prior,
            RunOptions {
                dir: &out,
                resume: false,
                config: &config,
                progress: &mut |_| ControlFlow::Continue(()),
            },
        )
    };
    let plain = run("plain", None).unwrap();
    let mut darken = Darken::new(32);
    let guided = run("guided", Some(&mut darken)).unwrap();
    assert_eq!(darken.calls.len(), 60, "2 SDS views per step");
    // The reference camera of the synthetic data is at elevation 0, azimuth 0.
    for (c, input) in &darken.calls {
        assert!(c.elevation_deg.abs() <= 30.0 + 1e-3, "{c:?}");
        assert!(c.azimuth_deg.abs() <= 180.0 + 1e-3, "{c:?}");
        assert_eq!(c.radius, 2.0);
        // Judged relative to the nearest of the fitted views, of the fitted frame.
        assert_eq!(input.frame, 2);
        let nearest = views
            .iter()
            .min_by(|a, b| {
                let (a, b) = (view_angles(&a.camera), view_angles(&b.camera));
                c.angle_to(&a).total_cmp(&c.angle_to(&b))
            })
            .unwrap();
        assert_eq!(input.view, nearest.view, "{c:?}");
    }
    // Each input view is conditioned on once, with its own image and angles.
    for (i, (key, angles, width)) in darken.conditioned.iter().enumerate() {
        assert!(
            darken.conditioned[..i].iter().all(|c| c.0 != *key),
            "{key:?} twice"
        );
        let v = views.iter().find(|v| v.view == key.view).unwrap();
        assert_eq!(*angles, view_angles(&v.camera));
        assert_eq!(*width, v.target.width as usize);
    }
    assert!(!darken.conditioned.is_empty());
    // The pull towards black darkens the model.
    let mean_dc = |r: &StaticResult| {
        let v = &r.model.sh_dc.values;
        v.iter().sum::<f32>() / v.len() as f32
    };
    assert!(
        mean_dc(&guided) < mean_dc(&plain) - 0.01,
        "{} vs {}",
        mean_dc(&guided),
        mean_dc(&plain)
    );
    // A failing prior stops the fit with its message.
    let mut failing = Darken {
        fail_at: Some(5),
        ..Darken::new(32)
    };
    let e = run("failing", Some(&mut failing))
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("diffusion prior") && e.contains("out of memory"),
        "{e}"
    );
}

/// The static stage through the pipeline (quick preset, `steps` steps) into `out`, with
/// the shape prior `kind` and the anchor views `anchors`; returns the asset's recorded
/// constraints and its eval mask IoU and PSNR at the canonical frame.
fn pipeline_static(
    data: &Path,
    ds: &Dataset,
    out: &Path,
    kind: skelgs_fit::config::ShapePriorKind,
    anchors: skelgs_fit::config::AnchorViews,
    steps: u32,
) -> (Option<skelgs_fit::asset::Constraints>, f64, f64) {
    use skelgs_fit::asset::{Asset, StageId};
    use skelgs_fit::pipeline::{Mode, Pipeline, Quiet};
    let mut config = Preset::Quick.config();
    config.shape_prior.kind = kind;
    config.anchor_views = anchors;
    config.static_stage.steps = steps;
    let mut p = Pipeline::new(data, ds, out, &config, Mode::Full, Some(2), false).unwrap();
    p.run(&[StageId::Static], &mut Quiet).unwrap();
    let asset = Asset::open(out).unwrap();
    let g = asset.canonical.clone();
    let report = evaluate(ds, &[2], |_| g.clone()).unwrap();
    (asset.manifest.constraints, report.mask_iou, report.psnr)
}

#[test]
fn the_shape_prior_fills_the_unseen_sides_of_a_reference_only_fit() {
    use skelgs_core::Role;
    use skelgs_fit::asset::Constraints;
    use skelgs_fit::config::AnchorViews::{Ignore, Use};
    use skelgs_fit::config::ShapePriorKind;
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let with_anchors = dataset(&data);

    // The same subject seen by its reference camera alone: its anchors held out.
    let (c0, iou0, psnr0) = pipeline_static(
        &data,
        &with_anchors,
        &tmp.path().join("none"),
        ShapePriorKind::None,
        Ignore,
        300,
    );
    let (c1, iou1, psnr1) = pipeline_static(
        &data,
        &with_anchors,
        &tmp.path().join("auto"),
        ShapePriorKind::Auto,
        Ignore,
        300,
    );
    eprintln!(
        "quadruped@64, reference view only: eval mask IoU {iou0:.4} → {iou1:.4}, PSNR {psnr0:.2} → {psnr1:.2} dB with the shape prior"
    );
    assert_eq!(c0, Some(Constraints::ReferenceOnly));
    assert_eq!(
        c1,
        Some(Constraints::ShapePrior),
        "auto inflates without anchors"
    );
    // Stated margin: at least 0.2 of mask IoU and 3 dB on the held-out views (seed 0).
    assert!(iou1 >= iou0 + 0.2, "IoU {iou0:.4} → {iou1:.4}");
    assert!(psnr1 >= psnr0 + 3.0, "PSNR {psnr0:.2} → {psnr1:.2}");
    let ply = |d: &str| std::fs::read(tmp.path().join(d).join("canonical.ply")).unwrap();

    // Holding the anchors out is the fit of a dataset that never had them (a short run,
    // through the first densification, is enough to see it).
    let mut reference_only = Dataset::open(&data).unwrap();
    reference_only.info.views.retain(|v| v.role != Role::Anchor);
    for (name, ds, anchors) in [
        ("held_out", &with_anchors, Ignore),
        ("never_had", &reference_only, Use),
    ] {
        let (c, _, _) = pipeline_static(
            &data,
            ds,
            &tmp.path().join(name),
            ShapePriorKind::Auto,
            anchors,
            60,
        );
        assert_eq!(c, Some(Constraints::ShapePrior), "{name}");
    }
    assert_eq!(ply("held_out"), ply("never_had"), "bit-identical");

    // With anchors, auto leaves the fit exactly as it was without the shape prior.
    let (c2, iou2, _) = pipeline_static(
        &data,
        &with_anchors,
        &tmp.path().join("anchors_auto"),
        ShapePriorKind::Auto,
        Use,
        60,
    );
    let (_, iou3, _) = pipeline_static(
        &data,
        &with_anchors,
        &tmp.path().join("anchors_none"),
        ShapePriorKind::None,
        Use,
        60,
    );
    assert_eq!(c2, Some(Constraints::Anchors));
    assert_eq!(iou2, iou3);
    assert_eq!(ply("anchors_auto"), ply("anchors_none"), "bit-identical");
}
