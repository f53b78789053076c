//! Stage 1 (paper §3.1): a canonical 3D Gaussian model fitted to one frame's reference
//! view and anchor views, with densification, checkpoints and exact resume.

use std::collections::HashMap;
use std::ops::ControlFlow;
use std::path::Path;
use std::time::Instant;

use glam::Vec3;
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use skelgs_core::dataset::{Dataset, Target};
use skelgs_core::tensors::NamedTensor;
use skelgs_core::{ply, Camera, Gaussians, Role};
use skelgs_render::loss::{dssim, l1, mse, psnr};
use skelgs_render::{Gradients, Rasterizer};

use crate::asset::{HistoryEntry, StageStatistics};
use crate::checkpoint::{self, value, Checkpoint};
use crate::config::{FitConfig, Losses, RgbLoss};
use crate::densify::{densify_and_prune, reset_opacity, DensifyReport, DensifyStats};
use crate::model::GaussianModel;
use crate::optim::Adam;
use crate::FitError;

/// The checkpoint file of the static stage inside the asset folder.
pub const CHECKPOINT: &str = "checkpoint_static.safetensors";

/// A view with its camera and target image for the fitted frame.
pub struct TrainView {
    /// The dataset's view index.
    pub view: usize,
    pub name: String,
    pub camera: Camera,
    pub target: Target,
}

/// Progress of one step, for the caller's progress bar.
#[derive(Clone, Copy, Debug)]
pub struct StepReport {
    pub step: u32,
    pub steps: u32,
    pub loss: f64,
    pub psnr_reference: f64,
    pub gaussians: usize,
}

/// The result of the stage.
pub struct StaticResult {
    pub model: GaussianModel,
    pub history: Vec<HistoryEntry>,
    pub statistics: StageStatistics,
}

/// Everything that evolves during the stage: what a checkpoint holds.
struct State {
    model: GaussianModel,
    stats: DensifyStats,
    /// The next step to run.
    step: u32,
    history: Vec<HistoryEntry>,
    totals: DensifyReport,
    seconds: f64,
    init_radius: f32,
}

/// A fresh random stream for `(seed, purpose, step)`, so that a resumed run draws the
/// same numbers as an uninterrupted one without saving generator state.
pub(crate) fn stream(seed: u64, purpose: u64, step: u32) -> Pcg64Mcg {
    let mixed = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(purpose.wrapping_mul(0xC2B2_AE3D_27D4_EB4F))
        .wrapping_add(step as u64);
    Pcg64Mcg::seed_from_u64(mixed)
}

const PURPOSE_INIT: u64 = 1;
const PURPOSE_VIEWS: u64 = 2;
const PURPOSE_DENSIFY: u64 = 3;
const PURPOSE_SDS: u64 = 4;

/// The reference view and the anchors of `frame`.
pub fn training_views(dataset: &Dataset, frame: usize) -> Result<Vec<TrainView>, FitError> {
    let info = &dataset.info;
    let mut order = vec![info.reference()];
    order.extend(info.views_with_role(Role::Anchor));
    order
        .into_iter()
        .map(|v| {
            Ok(TrainView {
                view: v,
                name: info.views[v].name.clone(),
                camera: info.views[v].camera.clone(),
                target: dataset.load(v, frame)?,
            })
        })
        .collect()
}

/// The object's radius from its masks: the largest angle between a camera's view of the
/// world origin and a mask pixel, turned into a distance at that camera's range.
pub fn object_radius_from_masks(views: &[TrainView]) -> f32 {
    let mut radius = 0.0f32;
    for v in views {
        let cam = &v.camera;
        let centre = cam.to_camera(Vec3::ZERO);
        let dist = centre.length();
        let axis = centre / dist;
        let (w, h) = (cam.width as usize, cam.height as usize);
        let mut min_cos = 1.0f32;
        for y in 0..h {
            for x in 0..w {
                if v.target.alpha[y * w + x] > 0.5 {
                    let ray = Vec3::new(
                        (x as f32 + 0.5 - cam.cx) / cam.fx,
                        (y as f32 + 0.5 - cam.cy) / cam.fy,
                        1.0,
                    )
                    .normalize();
                    min_cos = min_cos.min(ray.dot(axis));
                }
            }
        }
        // A sphere of radius r at distance d subtends sin θ = r / d.
        let sin = (1.0 - min_cos * min_cos).max(0.0).sqrt();
        radius = radius.max(dist * sin);
    }
    radius
}

/// Per-view loss value and its gradient buffers (reused across steps).
pub(crate) struct LossBuffers {
    pub(crate) d_image: Vec<f32>,
    pub(crate) d_alpha: Vec<f32>,
}

/// `λ_rgb · L_rgb + λ_mask · L_mask` of one view, each term averaged over its pixels, with
/// `weight` on the gradient. Returns (weighted loss, RGB MSE).
pub(crate) fn view_loss(
    cfg: &Losses,
    image: &[f32],
    alpha: &[f32],
    target: &Target,
    weight: f32,
    buf: &mut LossBuffers,
) -> (f64, f64) {
    let (w, h) = (target.width as usize, target.height as usize);
    buf.d_image.clear();
    buf.d_image.resize(image.len(), 0.0);
    buf.d_alpha.clear();
    buf.d_alpha.resize(alpha.len(), 0.0);
    let rgb_mse;
    let rgb_term = match cfg.rgb_loss {
        RgbLoss::L2 => {
            rgb_mse = mse(
                image,
                &target.rgb,
                weight * cfg.lambda_rgb,
                Some(&mut buf.d_image),
            );
            rgb_mse
        }
        RgbLoss::L1Dssim => {
            let k = cfg.lambda_dssim;
            rgb_mse = mse(image, &target.rgb, 0.0, None);
            (1.0 - k as f64)
                * l1(
                    image,
                    &target.rgb,
                    weight * cfg.lambda_rgb * (1.0 - k),
                    Some(&mut buf.d_image),
                )
                + k as f64
                    * dssim(
                        image,
                        &target.rgb,
                        w,
                        h,
                        3,
                        weight * cfg.lambda_rgb * k,
                        Some(&mut buf.d_image),
                    )
        }
    };
    let mask_term = mse(
        alpha,
        &target.alpha,
        weight * cfg.lambda_mask,
        Some(&mut buf.d_alpha),
    );
    (
        cfg.lambda_rgb as f64 * rgb_term + cfg.lambda_mask as f64 * mask_term,
        rgb_mse,
    )
}

/// Runs (or resumes) the static stage, checkpointing into `asset_dir`. `progress` sees
/// every step; returning `ControlFlow::Break` stops the run (the last checkpoint stays
/// valid for `--resume`).
pub fn run(
    views: &[TrainView],
    background: Vec3,
    frame: usize,
    config: &FitConfig,
    asset_dir: &Path,
    resume: bool,
    progress: &mut dyn FnMut(&StepReport) -> ControlFlow<()>,
) -> Result<StaticResult, FitError> {
    run_with_prior(
        views, background, frame, config, asset_dir, resume, None, progress,
    )
}

/// [`run`] with score distillation from `prior` (its SDS views per step as
/// `config.prior` says).
#[allow(clippy::too_many_arguments)]
pub fn run_with_prior(
    views: &[TrainView],
    background: Vec3,
    frame: usize,
    config: &FitConfig,
    asset_dir: &Path,
    resume: bool,
    mut prior: Option<&mut (dyn skelgs_prior::Guidance + '_)>,
    progress: &mut dyn FnMut(&StepReport) -> ControlFlow<()>,
) -> Result<StaticResult, FitError> {
    let cfg = &config.static_stage;
    let checkpoint_path = asset_dir.join(CHECKPOINT);
    let resumed = resume && checkpoint_path.exists();
    let mut state = if resumed {
        let s = load_checkpoint(&checkpoint_path, config, frame)?;
        tracing::info!(
            "resuming the static stage at step {} from {}",
            s.step,
            checkpoint_path.display()
        );
        s
    } else {
        if resume {
            tracing::warn!(
                "--resume: no checkpoint at {}; starting afresh",
                checkpoint_path.display()
            );
        }
        let init_radius = if cfg.init_radius > 0.0 {
            cfg.init_radius
        } else {
            let r = object_radius_from_masks(views);
            if r > 0.0 {
                r
            } else {
                0.5
            }
        };
        let mut rng = stream(config.seed, PURPOSE_INIT, 0);
        let model = GaussianModel::in_sphere(
            cfg.num_points as usize,
            init_radius,
            cfg.sh_degree,
            &mut rng,
            &cfg.lr,
            cfg.steps,
        );
        State {
            stats: DensifyStats::new(model.len()),
            model,
            step: 0,
            history: Vec::new(),
            totals: DensifyReport::default(),
            seconds: 0.0,
            init_radius,
        }
    };

    let anchors = views.len() - 1;
    let per_step = (cfg.anchors_per_step as usize).min(anchors);
    let weight = 1.0 / (1 + per_step) as f32;
    let extent = cfg.densify.extent_radii * state.init_radius;
    let adam = Adam::default();
    let mut raster = Rasterizer::new();
    let mut gaussians = Gaussians::new(cfg.sh_degree);
    let mut grads = Gradients::default();
    let mut buf = LossBuffers {
        d_image: Vec::new(),
        d_alpha: Vec::new(),
    };
    let mut last_good = resumed.then_some(state.step);
    let start = Instant::now();
    let seconds_before = state.seconds;
    // The prior's input views: the ones fitted here.
    let inputs: Vec<(usize, skelgs_prior::ViewAngles)> = views
        .iter()
        .map(|v| (v.view, crate::sds::view_angles(&v.camera)))
        .collect();

    while state.step < cfg.steps {
        let step = state.step;
        let mut rng = stream(config.seed, PURPOSE_VIEWS, step);
        let mut chosen = vec![0];
        chosen.extend(
            sample(&mut rng, anchors, per_step)
                .into_iter()
                .map(|i| i + 1),
        );

        state.model.write_gaussians(&mut gaussians);
        state.model.zero_grad();
        grads.reset(&gaussians);
        let (mut loss, mut ref_mse) = (0.0f64, 0.0f64);
        for &v in &chosen {
            let view = &views[v];
            let frame_out = raster.forward(&gaussians, &view.camera, background);
            let (l, rgb_mse) = view_loss(
                &cfg.losses(),
                &frame_out.image,
                &frame_out.alpha,
                &view.target,
                weight,
                &mut buf,
            );
            loss += weight as f64 * l;
            if v == 0 {
                ref_mse = rgb_mse;
            }
            raster.backward(&gaussians, &buf.d_image, &buf.d_alpha, &mut grads);
            // Densification looks at the per-view gradient of the loss normalised by its
            // weights, so its threshold does not depend on them.
            let normalise = 1.0 / (weight * (cfg.lambda_rgb + cfg.lambda_mask));
            state.stats.observe(
                &raster.projected,
                raster.screen_gradients(),
                view.camera.width,
                normalise,
            );
        }
        if let Some(guidance) = prior.as_deref_mut() {
            let mut sds = crate::sds::SdsStep {
                guidance,
                config: &config.prior,
                frame,
                reference: &views[0].camera,
                inputs: &inputs,
                progress: step as f32 / cfg.steps.max(1) as f32,
                background,
                rng: stream(config.seed, PURPOSE_SDS, step),
            };
            let mut target_of = |view: usize| {
                let v = views
                    .iter()
                    .find(|v| v.view == view)
                    .expect("an input view");
                Ok(std::sync::Arc::new(v.target.clone()))
            };
            loss += sds.add_views(
                &mut target_of,
                &mut raster,
                &gaussians,
                &mut buf,
                &mut grads,
            )?;
        }
        state.model.accumulate(&grads);
        let bad = if !loss.is_finite() {
            Some(format!("the loss ({loss})"))
        } else {
            state
                .model
                .first_non_finite_grad()
                .map(|(name, i)| format!("the gradient of {name} of Gaussian {i}"))
        };
        if let Some(what) = bad {
            return Err(FitError::NonFinite {
                step,
                what,
                checkpoint: checkpoint::left_behind(
                    last_good,
                    &checkpoint_path,
                    "No checkpoint was written yet.",
                ),
            });
        }
        state.model.adam_step(&adam, step);

        let d = &cfg.densify;
        let done = step + 1;
        if done >= d.from && done <= d.until && done % d.every == 0 {
            let prune_large = d.opacity_reset_every > 0 && done > d.opacity_reset_every;
            let mut rng = stream(config.seed, PURPOSE_DENSIFY, step);
            let (fresh, report) = densify_and_prune(
                &mut state.model,
                &state.stats,
                d,
                extent,
                prune_large,
                &mut rng,
            );
            state.stats = fresh;
            state.totals.cloned += report.cloned;
            state.totals.split += report.split;
            state.totals.pruned += report.pruned;
            tracing::debug!(
                "step {done}: cloned {}, split {}, pruned {} → {}",
                report.cloned,
                report.split,
                report.pruned,
                state.model.len()
            );
        }
        if d.opacity_reset_every > 0 && done % d.opacity_reset_every == 0 && done <= d.until {
            reset_opacity(&mut state.model);
        }

        let entry = HistoryEntry {
            step,
            loss,
            psnr: psnr(ref_mse),
            gaussians: state.model.len(),
        };
        state.history.push(entry);
        state.step = done;
        if done % cfg.checkpoint_every == 0 || done == cfg.steps {
            state.seconds = seconds_before + start.elapsed().as_secs_f64();
            save_checkpoint(&checkpoint_path, &state, config, frame)?;
            last_good = Some(done);
        }
        let report = StepReport {
            step: done,
            steps: cfg.steps,
            loss,
            psnr_reference: entry.psnr,
            gaussians: entry.gaussians,
        };
        if progress(&report).is_break() {
            return Err(FitError::Interrupted {
                step: done,
                checkpoint: last_good,
            });
        }
    }
    state.seconds = seconds_before + start.elapsed().as_secs_f64();
    let last = state.history.last().copied().unwrap_or(HistoryEntry {
        step: 0,
        loss: f64::NAN,
        psnr: f64::NAN,
        gaussians: state.model.len(),
    });
    let statistics = StageStatistics {
        steps: cfg.steps,
        seconds: state.seconds,
        gaussians: state.model.len(),
        final_loss: last.loss,
        final_psnr_reference: last.psnr,
        init_radius: state.init_radius,
        cloned: state.totals.cloned,
        split: state.totals.split,
        pruned: state.totals.pruned,
    };
    Ok(StaticResult {
        model: state.model,
        history: state.history,
        statistics,
    })
}

fn save_checkpoint(
    path: &Path,
    s: &State,
    config: &FitConfig,
    frame: usize,
) -> Result<(), FitError> {
    let mut t = Vec::new();
    let mut group_steps = HashMap::new();
    for g in s.model.groups() {
        t.extend(g.to_tensors());
        group_steps.insert(g.name.clone(), g.steps);
    }
    let n = s.model.len();
    t.push(NamedTensor::f32(
        "densify.grad_accum",
        &[n],
        &s.stats.grad_accum,
    ));
    t.push(NamedTensor::f32("densify.visible", &[n], &s.stats.visible));
    t.push(NamedTensor::f32(
        "densify.max_radius",
        &[n],
        &s.stats.max_radius,
    ));
    checkpoint::save(
        path,
        "static",
        config,
        &t,
        &[
            ("step", value(s.step)),
            ("frame", value(frame)),
            ("sh_degree", value(s.model.sh_degree)),
            ("init_radius", value(s.init_radius)),
            ("seconds", value(s.seconds)),
            ("group_steps", value(&group_steps)),
            ("history", value(&s.history)),
            (
                "totals",
                value([s.totals.cloned, s.totals.split, s.totals.pruned]),
            ),
        ],
    )
}

fn load_checkpoint(path: &Path, config: &FitConfig, frame: usize) -> Result<State, FitError> {
    let c = Checkpoint::open(path, "static", config)?;
    let saved_frame: usize = c.field("frame")?;
    if saved_frame != frame {
        return Err(c.error(format!("was fitted to frame {saved_frame}, not {frame}")));
    }
    let step: u32 = c.field("step")?;
    let sh_degree: u32 = c.field("sh_degree")?;
    let init_radius: f32 = c.field("init_radius")?;
    let seconds: f64 = c.field("seconds")?;
    let group_steps: HashMap<String, u32> = c.field("group_steps")?;
    let history: Vec<HistoryEntry> = c.field("history")?;
    let totals: [usize; 3] = c.field("totals")?;
    let n = c
        .file
        .shape("opacity_logits.values")
        .ok_or_else(|| c.error("tensor opacity_logits.values is missing".into()))?[0];
    // Rebuild the groups (and so their schedules) from the configuration, then restore.
    let cfg = &config.static_stage;
    let mut model =
        GaussianModel::from_gaussians(&placeholder(n, sh_degree), &cfg.lr, cfg.steps, init_radius);
    for g in model.groups_mut() {
        let steps = *group_steps
            .get(&g.name)
            .ok_or_else(|| c.error(format!("no step count for {}", g.name)))?;
        g.restore(&c.file, n, steps)?;
    }
    let stats = DensifyStats {
        grad_accum: c.file.f32("densify.grad_accum", &[n])?,
        visible: c.file.f32("densify.visible", &[n])?,
        max_radius: c.file.f32("densify.max_radius", &[n])?,
    };
    Ok(State {
        model,
        stats,
        step,
        history,
        totals: DensifyReport {
            cloned: totals[0],
            split: totals[1],
            pruned: totals[2],
        },
        seconds,
        init_radius,
    })
}

/// `n` zero Gaussians of `degree`, only to shape the groups before restoring them.
fn placeholder(n: usize, degree: u32) -> Gaussians {
    let k = skelgs_core::gaussians::sh_coeffs(degree);
    Gaussians {
        sh_degree: degree,
        means: vec![0.0; 3 * n],
        quats: vec![0.0; 4 * n],
        log_scales: vec![0.0; 3 * n],
        opacity_logits: vec![0.0; n],
        sh: vec![0.0; 3 * k * n],
    }
}

/// Writes the canonical model as a standard 3DGS PLY.
pub fn write_canonical(model: &GaussianModel, path: &Path) -> Result<(), FitError> {
    ply::write_ply(path, &model.gaussians())?;
    Ok(())
}
