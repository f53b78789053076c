//! The static stage (paper §3.1): a canonical 3D Gaussian model fitted to one frame's
//! reference view and anchor views, with densification.

use std::collections::BTreeMap;
use std::path::Path;

use glam::Vec3;
use rand::seq::index::sample;
use skelgs_core::dataset::{Dataset, Target};
use skelgs_core::tensors::NamedTensor;
use skelgs_core::{ply, Camera, Gaussians, Role};
use skelgs_prior::{Guidance, ViewAngles};
use skelgs_render::{Gradients, Rasterizer};

use crate::asset::{HistoryEntry, StageStatistics};
use crate::checkpoint::{value, Checkpoint};
use crate::config::FitConfig;
use crate::densify::{
    densify_and_prune, prune_floaters, reset_opacity, DensifyReport, DensifyStats,
};
use crate::loss::{view_loss, LossBuffers};
use crate::model::GaussianModel;
use crate::optim::{Adam, ParamGroup};
use crate::rng::{step_rng, Purpose};
use crate::sds::SdsStep;
use crate::shape_prior::ShapePrior;
use crate::trainer::{self, restore_groups, RunOptions, Stage, StepLoss};
use crate::FitError;

/// A view with its camera and target image for the fitted frame.
pub struct TrainView {
    /// The dataset's view index.
    pub view: usize,
    pub name: String,
    pub camera: Camera,
    pub target: Target,
}

/// The result of the stage.
pub struct StaticResult {
    pub model: GaussianModel,
    pub history: Vec<HistoryEntry>,
    pub statistics: StageStatistics,
    /// The step the run continued from, when it was resumed.
    pub resumed_from: Option<u32>,
}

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

/// Fits (or, with `options.resume`, continues fitting) the canonical model of `frame` to
/// `views` (the reference first, then the anchors), guided by `prior` when given.
pub fn fit(
    views: &[TrainView],
    background: Vec3,
    frame: usize,
    prior: Option<&mut dyn Guidance>,
    options: RunOptions,
) -> Result<StaticResult, FitError> {
    fit_with_shape(views, background, frame, prior, None, options)
}

/// [`fit`], starting inside the shape prior's inflated volume and training on its
/// pseudo views too when it is given.
pub fn fit_with_shape(
    views: &[TrainView],
    background: Vec3,
    frame: usize,
    prior: Option<&mut dyn Guidance>,
    shape: Option<&ShapePrior>,
    options: RunOptions,
) -> Result<StaticResult, FitError> {
    let prior = prior.map(|g| g as &mut dyn Guidance);
    let mut stage = StaticStage::new(views, background, frame, options.config, prior, shape);
    let trained = trainer::run(&mut stage, options)?;
    // After the checkpoint, so that a resumed stage prunes the same model again.
    let cfg = &stage.config.static_stage;
    let mut cameras: Vec<&Camera> = views.iter().map(|v| &v.camera).collect();
    // The shape prior's pseudo views are the sides the training views do not see.
    cameras.extend(shape.iter().flat_map(|s| &s.cameras));
    let pruned_floaters = prune_floaters(
        &mut stage.model,
        &cameras,
        background,
        cfg.prune_opacity,
        cfg.prune_weight,
    );
    let last = trained.history.last().copied();
    let statistics = StageStatistics {
        steps: stage.config.static_stage.steps,
        seconds: trained.seconds,
        gaussians: stage.model.len(),
        final_loss: last.map_or(f64::NAN, |h| h.loss),
        final_psnr_reference: last.map_or(f64::NAN, |h| h.psnr),
        init_radius: stage.init_radius,
        cloned: stage.totals.cloned,
        split: stage.totals.split,
        pruned: stage.totals.pruned,
        pruned_floaters,
    };
    Ok(StaticResult {
        model: stage.model,
        history: trained.history,
        statistics,
        resumed_from: trained.resumed_from,
    })
}

/// The static stage's state: the model and its densification statistics, with the
/// step's scratch buffers.
struct StaticStage<'a> {
    views: &'a [TrainView],
    background: Vec3,
    frame: usize,
    config: &'a FitConfig,
    prior: Option<&'a mut dyn Guidance>,
    shape: Option<&'a ShapePrior>,
    /// The prior's input views: the ones fitted here.
    inputs: Vec<(usize, ViewAngles)>,
    model: GaussianModel,
    stats: DensifyStats,
    totals: DensifyReport,
    init_radius: f32,
    raster: Rasterizer,
    gaussians: Gaussians,
    grads: Gradients,
    buf: LossBuffers,
}

impl<'a> StaticStage<'a> {
    /// A fresh model: random Gaussians in a sphere of the configured radius, or of the
    /// object's radius estimated from the masks.
    fn new(
        views: &'a [TrainView],
        background: Vec3,
        frame: usize,
        config: &'a FitConfig,
        prior: Option<&'a mut dyn Guidance>,
        shape: Option<&'a ShapePrior>,
    ) -> StaticStage<'a> {
        let cfg = &config.static_stage;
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
        let model = match shape {
            // Inside the inflated silhouette rather than a ball.
            Some(shape) => shape.initial_model(
                cfg.num_points as usize,
                cfg.sh_degree,
                init_radius,
                &cfg.lr,
                cfg.steps,
                &mut step_rng(config.seed, Purpose::ShapePriorInit, 0),
            ),
            None => GaussianModel::in_sphere(
                cfg.num_points as usize,
                init_radius,
                cfg.sh_degree,
                &mut step_rng(config.seed, Purpose::StaticInit, 0),
                &cfg.lr,
                cfg.steps,
            ),
        };
        StaticStage {
            views,
            background,
            frame,
            config,
            prior,
            shape,
            inputs: views
                .iter()
                .map(|v| (v.view, crate::sds::view_angles(&v.camera)))
                .collect(),
            stats: DensifyStats::new(model.len()),
            model,
            totals: DensifyReport::default(),
            init_radius,
            raster: Rasterizer::new(),
            gaussians: Gaussians::new(cfg.sh_degree),
            grads: Gradients::default(),
            buf: LossBuffers::default(),
        }
    }
}

impl StaticStage<'_> {
    /// The step's pseudo views of the shape prior: masks and colours of the canonical
    /// frame's inflated silhouette, together weighted by the configured fractions of the
    /// reference view's `weight`; returns their weighted loss.
    fn pseudo_views(&mut self, shape: &ShapePrior, step: u32, weight: f32) -> f64 {
        let cfg = &self.config.static_stage;
        let losses = shape.losses(&cfg.loss, true);
        let total = losses.lambda_rgb + losses.lambda_mask;
        if total <= 0.0 {
            return 0.0;
        }
        let mut rng = step_rng(self.config.seed, Purpose::ShapePriorStatic, step);
        let chosen = shape.draw(&mut rng);
        let w = weight / chosen.len() as f32;
        let mut loss = 0.0;
        for v in chosen {
            let (camera, target) = (&shape.cameras[v], &shape.canonical_views()[v]);
            let out = self
                .raster
                .forward(&self.gaussians, camera, self.background);
            let (l, _) = view_loss(&losses, &out.image, &out.alpha, target, w, &mut self.buf);
            loss += w as f64 * l;
            self.raster.backward(
                &self.gaussians,
                &self.buf.d_image,
                &self.buf.d_alpha,
                &mut self.grads,
            );
            // The back needs Gaussians too: its views count towards densification, with
            // their gradient normalised by their own weights.
            self.stats.observe(
                &self.raster.projected,
                self.raster.screen_gradients(),
                camera.width,
                1.0 / (w * total),
            );
        }
        loss
    }
}

impl Stage for StaticStage<'_> {
    fn name(&self) -> &'static str {
        "static"
    }

    fn steps(&self) -> u32 {
        self.config.static_stage.steps
    }

    fn checkpoint_every(&self) -> u32 {
        self.config.static_stage.checkpoint_every
    }

    fn groups(&self) -> Vec<&ParamGroup> {
        self.model.groups()
    }

    fn step(&mut self, step: u32) -> Result<StepLoss, FitError> {
        let cfg = &self.config.static_stage;
        let views = self.views;
        let anchors = views.len() - 1;
        let per_step = (cfg.anchors_per_step as usize).min(anchors);
        let weight = 1.0 / (1 + per_step) as f32;
        let mut rng = step_rng(self.config.seed, Purpose::StaticViews, step);
        let mut chosen = vec![0];
        chosen.extend(
            sample(&mut rng, anchors, per_step)
                .into_iter()
                .map(|i| i + 1),
        );

        self.model.write_gaussians(&mut self.gaussians);
        self.model.zero_grad();
        self.grads.reset(&self.gaussians);
        let (mut loss, mut ref_mse) = (0.0f64, 0.0f64);
        for &v in &chosen {
            let view = &views[v];
            let out = self
                .raster
                .forward(&self.gaussians, &view.camera, self.background);
            let (l, rgb_mse) = view_loss(
                &cfg.loss,
                &out.image,
                &out.alpha,
                &view.target,
                weight,
                &mut self.buf,
            );
            loss += weight as f64 * l;
            if v == 0 {
                ref_mse = rgb_mse;
            }
            self.raster.backward(
                &self.gaussians,
                &self.buf.d_image,
                &self.buf.d_alpha,
                &mut self.grads,
            );
            // Densification looks at the per-view gradient of the loss normalised by its
            // weights, so its threshold does not depend on them.
            let normalise = 1.0 / (weight * (cfg.loss.lambda_rgb + cfg.loss.lambda_mask));
            self.stats.observe(
                &self.raster.projected,
                self.raster.screen_gradients(),
                view.camera.width,
                normalise,
            );
        }
        if let Some(shape) = self.shape {
            loss += self.pseudo_views(shape, step, weight);
        }
        if let Some(guidance) = self.prior.as_deref_mut() {
            let mut sds = SdsStep {
                guidance,
                config: &self.config.prior,
                frame: self.frame,
                reference: &views[0].camera,
                inputs: &self.inputs,
                progress: step as f32 / cfg.steps.max(1) as f32,
                background: self.background,
                rng: step_rng(self.config.seed, Purpose::StaticSds, step),
            };
            let mut target_of = |view: usize| {
                views
                    .iter()
                    .find(|v| v.view == view)
                    .map(|v| std::sync::Arc::new(v.target.clone()))
                    .ok_or_else(|| FitError::Prior(format!("view {view} is not an input view")))
            };
            loss += sds.add_views(
                &mut target_of,
                &mut self.raster,
                &self.gaussians,
                &mut self.buf,
                &mut self.grads,
            )?;
        }
        self.model.accumulate(&self.grads);
        Ok(StepLoss {
            loss,
            reference_mse: ref_mse,
        })
    }

    fn first_non_finite_grad(&self) -> Option<String> {
        self.model
            .first_non_finite_grad()
            .map(|(name, i)| format!("the gradient of {name} of Gaussian {i}"))
    }

    fn update(&mut self, step: u32, adam: &Adam) {
        self.model.adam_step(adam, step);
        let d = &self.config.static_stage.densify;
        let done = step + 1;
        if done >= d.from && done <= d.until && done % d.every == 0 {
            let prune_large = d.opacity_reset_every > 0 && done > d.opacity_reset_every;
            let mut rng = step_rng(self.config.seed, Purpose::Densify, step);
            let extent = d.extent_radii * self.init_radius;
            let (fresh, report) = densify_and_prune(
                &mut self.model,
                &self.stats,
                d,
                extent,
                prune_large,
                &mut rng,
            );
            self.stats = fresh;
            self.totals.cloned += report.cloned;
            self.totals.split += report.split;
            self.totals.pruned += report.pruned;
            tracing::debug!(
                "step {done}: cloned {}, split {}, pruned {} → {}",
                report.cloned,
                report.split,
                report.pruned,
                self.model.len()
            );
        }
        if d.opacity_reset_every > 0 && done % d.opacity_reset_every == 0 && done <= d.until {
            reset_opacity(&mut self.model);
        }
    }

    fn gaussians(&self) -> usize {
        self.model.len()
    }

    fn extra_state(&self) -> (Vec<NamedTensor>, Vec<(&'static str, serde_json::Value)>) {
        let n = self.model.len();
        let s = &self.stats;
        let t = &self.totals;
        (
            vec![
                NamedTensor::f32("densify.grad_accum", &[n], &s.grad_accum),
                NamedTensor::f32("densify.visible", &[n], &s.visible),
                NamedTensor::f32("densify.max_radius", &[n], &s.max_radius),
            ],
            vec![
                ("frame", value(self.frame)),
                ("sh_degree", value(self.model.sh_degree)),
                ("init_radius", value(self.init_radius)),
                ("totals", value([t.cloned, t.split, t.pruned])),
            ],
        )
    }

    fn restore(
        &mut self,
        c: &Checkpoint,
        group_steps: &BTreeMap<String, u32>,
    ) -> Result<(), FitError> {
        let saved_frame: usize = c.field("frame")?;
        if saved_frame != self.frame {
            return Err(c.error(format!(
                "was fitted to frame {saved_frame}, not {}",
                self.frame
            )));
        }
        let sh_degree: u32 = c.field("sh_degree")?;
        if sh_degree > skelgs_core::gaussians::MAX_SH_DEGREE {
            return Err(c.error(format!("sh_degree {sh_degree} is above 3")));
        }
        let init_radius: f32 = c.field("init_radius")?;
        let totals: [usize; 3] = c.field("totals")?;
        let n = c
            .file
            .shape("opacity_logits.values")
            .ok_or_else(|| c.error("tensor opacity_logits.values is missing".into()))?[0];
        // Rebuild the groups (and so their schedules) from the configuration, then restore.
        let cfg = &self.config.static_stage;
        let mut model = GaussianModel::from_gaussians(
            &placeholder(n, sh_degree),
            &cfg.lr,
            cfg.steps,
            init_radius,
        );
        restore_groups(c, model.groups_mut(), group_steps)?;
        self.stats = DensifyStats {
            grad_accum: c.file.f32("densify.grad_accum", &[n])?,
            visible: c.file.f32("densify.visible", &[n])?,
            max_radius: c.file.f32("densify.max_radius", &[n])?,
        };
        self.model = model;
        self.init_radius = init_radius;
        self.totals = DensifyReport {
            cloned: totals[0],
            split: totals[1],
            pruned: totals[2],
        };
        self.gaussians = Gaussians::new(sh_degree);
        Ok(())
    }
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
