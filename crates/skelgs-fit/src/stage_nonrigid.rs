//! The non-rigid stage (paper §3.3): a HexPlane + MLP field adds the motion a few joints cannot
//! (cloth, tails, skin) on top of the skeletal motion, which stays frozen. The field and
//! the canonical Gaussians are trained together:
//!
//! canonical → LBS (frozen poses) → field at (posed position, t) → render,
//!
//! and the gradient runs back through the rasterizer, the field (to its planes, its MLP
//! and the posed positions) and LBS to the canonical Gaussians. Without a rig (`nonrigid`
//! mode, the motion model of 4DGaussians-style methods) the field deforms the canonical
//! Gaussians directly.

use std::collections::BTreeMap;

use skelgs_core::dataset::Dataset;
use skelgs_core::{Gaussians, Role};
use skelgs_deform::apply::{self, time_coordinate, Bounds};
use skelgs_deform::field::{Field, FieldGrad};
use skelgs_deform::regularise;
use skelgs_prior::{Guidance, ViewAngles};
use skelgs_render::{Gradients, Rasterizer};
use skelgs_rig::kinematics::{self, FrameKinematics};
use skelgs_rig::motion::Motion;
use skelgs_rig::skeleton::Skeleton;
use skelgs_rig::skinning::SkinWeights;

use crate::asset::{
    Asset, DeformationInfo, HistoryEntry, StageId, StageStatistics, CANONICAL_REFINED, DEFORM,
};
use crate::checkpoint::{value, Checkpoint};
use crate::config::FitConfig;
use crate::deformation::{Deformation, FieldInput};
use crate::densify::{floaters, max_view_weights};
use crate::loss::LossBuffers;
use crate::model::GaussianModel;
use crate::optim::{Adam, ParamGroup, Schedule};
use crate::rng::{step_rng, Purpose};
use crate::sds::SdsStep;
use crate::shape_prior::ShapePrior;
use crate::targets::{TargetCache, DEFAULT_BUDGET};
use crate::trainer::{self, restore_groups, RunOptions, Stage, StepLoss};
use crate::views::{draw_step, render_views};
use crate::FitError;

/// The frozen skeletal motion the field refines.
pub struct Rig<'a> {
    pub skeleton: &'a Skeleton,
    pub skin: &'a SkinWeights,
    pub motion: &'a Motion,
}

/// The refined canonical model and the field.
pub struct NonrigidResult {
    pub canonical: Gaussians,
    pub deformation: Deformation,
    pub history: Vec<HistoryEntry>,
    pub seconds: f64,
    /// The step the run continued from, when it was resumed.
    pub resumed_from: Option<u32>,
    /// Floaters removed from `canonical` (`nonrigid.prune_opacity`).
    pub pruned_floaters: usize,
}

/// The field's box: the posed Gaussians of every frame (or the canonical ones without a
/// rig), padded by `padding` of its size on each side.
fn field_bounds(
    canonical: &Gaussians,
    rig: Option<(&Rig, &[FrameKinematics])>,
    padding: f32,
) -> Bounds {
    let Some((rig, kin)) = rig else {
        return Bounds::of(&canonical.means, padding);
    };
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    let mut means = canonical.means.clone();
    let mut quats = canonical.quats.clone();
    for k in kin {
        kinematics::deform(
            k,
            &canonical.means,
            &canonical.quats,
            rig.skin,
            &mut means,
            &mut quats,
        );
        let b = Bounds::of(&means, 0.0);
        for a in 0..3 {
            lo[a] = lo[a].min(b.lo[a]);
            hi[a] = hi[a].max(b.hi[a]);
        }
    }
    Bounds::of(&[lo, hi].concat(), padding)
}

/// Trains the field (and the canonical Gaussians) on every frame of `dataset`. With
/// `rig` the field refines the skeletal motion (`full` mode); without, it is the whole
/// motion (`nonrigid` mode). `object_radius` scales the position learning rate.
pub fn fit(
    dataset: &Dataset,
    canonical: &Gaussians,
    object_radius: f32,
    rig: Option<Rig>,
    prior: Option<&mut dyn Guidance>,
    options: RunOptions,
) -> Result<NonrigidResult, FitError> {
    fit_with_shape(dataset, canonical, object_radius, rig, prior, None, options)
}

/// [`fit`], with the shape prior's per-frame pseudo masks as weak targets when given.
pub fn fit_with_shape(
    dataset: &Dataset,
    canonical: &Gaussians,
    object_radius: f32,
    rig: Option<Rig>,
    prior: Option<&mut dyn Guidance>,
    shape: Option<&ShapePrior>,
    options: RunOptions,
) -> Result<NonrigidResult, FitError> {
    let prior = prior.map(|g| g as &mut dyn Guidance);
    let mut stage = NonrigidStage::new(
        dataset,
        canonical,
        object_radius,
        rig,
        options.config,
        prior,
        shape,
    );
    let trained = trainer::run(&mut stage, options)?;
    let posed = stage.rig.is_some();
    // With a rig, the skinning weights in rig.safetensors share the static model's rows,
    // which a rerun of this stage starts from again: only the rigless model is pruned.
    let pruned_floaters = if posed {
        0
    } else {
        stage.prune_floaters(shape)
    };
    Ok(NonrigidResult {
        pruned_floaters,
        canonical: stage.model.gaussians(),
        deformation: Deformation {
            config: stage.config.nonrigid.field(dataset.info.frames),
            bounds: stage.bounds,
            frames: dataset.info.frames,
            input: if posed {
                FieldInput::Posed
            } else {
                FieldInput::Canonical
            },
            field: stage.field,
        },
        history: trained.history,
        seconds: trained.seconds,
        resumed_from: trained.resumed_from,
    })
}

/// The stage's trainable state (the canonical model and the field's two groups), the
/// frozen motion, and the step's scratch buffers.
struct NonrigidStage<'a> {
    dataset: &'a Dataset,
    config: &'a FitConfig,
    prior: Option<&'a mut dyn Guidance>,
    /// The shape prior's per-frame pseudo masks, when the fit uses it.
    shape: Option<&'a ShapePrior>,
    inputs: Vec<(usize, ViewAngles)>,
    rig: Option<Rig<'a>>,
    /// Every frame's kinematics of the frozen poses (empty without a rig).
    kinematics: Vec<FrameKinematics>,
    bounds: Bounds,
    model: GaussianModel,
    planes: ParamGroup,
    mlp: ParamGroup,
    field: Field,
    targets: TargetCache<'a>,
    raster: Rasterizer,
    /// The canonical Gaussians, then the posed and offset ones that are rendered.
    canon: Gaussians,
    work: Gaussians,
    /// Posed positions before the field's offset (the field's input).
    before_field: Vec<f32>,
    grads: Gradients,
    buf: LossBuffers,
    d_canon_means: Vec<f32>,
    d_canon_quats: Vec<f32>,
    field_grad: FieldGrad,
}

impl<'a> NonrigidStage<'a> {
    fn new(
        dataset: &'a Dataset,
        canonical: &Gaussians,
        object_radius: f32,
        rig: Option<Rig<'a>>,
        config: &'a FitConfig,
        prior: Option<&'a mut dyn Guidance>,
        shape: Option<&'a ShapePrior>,
    ) -> NonrigidStage<'a> {
        let cfg = &config.nonrigid;
        let frames = dataset.info.frames;
        let n = canonical.len();
        // The poses are frozen: every frame's kinematics once.
        let kinematics: Vec<FrameKinematics> = match &rig {
            Some(r) => (0..frames)
                .map(|f| r.motion.kinematics(r.skeleton, f))
                .collect(),
            None => Vec::new(),
        };
        let rig_kin = rig.as_ref().map(|r| (r, kinematics.as_slice()));
        let bounds = field_bounds(canonical, rig_kin, cfg.bounds_padding);
        let field_seed = rand::RngCore::next_u64(&mut step_rng(config.seed, Purpose::FieldInit, 0));
        let field = Field::new(&cfg.field(frames), field_seed);
        NonrigidStage {
            dataset,
            config,
            prior,
            shape,
            inputs: crate::sds::dataset_inputs(&dataset.info),
            rig,
            kinematics,
            bounds,
            model: GaussianModel::from_gaussians(canonical, &cfg.lr, cfg.steps, object_radius),
            planes: ParamGroup::new(
                "field.planes",
                1,
                field.flat_planes(),
                Schedule::exponential(cfg.lr_planes_init, cfg.lr_planes_final, cfg.steps),
            ),
            mlp: ParamGroup::new(
                "field.mlp",
                1,
                field.flat_mlp(),
                Schedule::exponential(cfg.lr_mlp_init, cfg.lr_mlp_final, cfg.steps),
            ),
            field_grad: field.zero_grad(),
            field,
            targets: TargetCache::new(dataset, DEFAULT_BUDGET),
            raster: Rasterizer::new(),
            canon: Gaussians::new(canonical.sh_degree),
            work: Gaussians::new(canonical.sh_degree),
            before_field: Vec::with_capacity(3 * n),
            grads: Gradients::default(),
            buf: LossBuffers::default(),
            d_canon_means: vec![0.0; 3 * n],
            d_canon_quats: vec![0.0; 4 * n],
        }
    }

    /// Removes the floaters of the trained model (`nonrigid.prune_opacity`): their
    /// largest weight over the training views (and the shape prior's) of every frame,
    /// offset by the field; returns how many went.
    fn prune_floaters(&mut self, shape: Option<&ShapePrior>) -> usize {
        let cfg = &self.config.nonrigid;
        if cfg.prune_opacity <= 0.0 || self.model.is_empty() {
            return 0;
        }
        let info = &self.dataset.info;
        let mut views = vec![info.reference()];
        views.extend(info.views_with_role(Role::Anchor));
        let mut cameras: Vec<&skelgs_core::Camera> =
            views.iter().map(|&v| &info.views[v].camera).collect();
        cameras.extend(shape.iter().flat_map(|s| &s.cameras));
        let canon = self.model.gaussians();
        let mut weights = vec![0.0f32; canon.len()];
        for frame in 0..info.frames {
            let mut g = canon.clone();
            apply::apply(
                &self.field,
                &self.bounds,
                time_coordinate(frame, info.frames),
                &mut g.means,
                &mut g.quats,
                &mut g.log_scales,
            );
            let w = max_view_weights(&g, &cameras, info.background, &mut self.raster);
            weights.iter_mut().zip(w).for_each(|(a, b)| *a = a.max(b));
        }
        let gone = floaters(&self.model, &weights, cfg.prune_opacity, cfg.prune_weight);
        let keep: Vec<bool> = gone.iter().map(|&f| !f).collect();
        self.model.retain(&keep);
        gone.iter().filter(|&&f| f).count()
    }

    fn groups_mut(&mut self) -> Vec<&mut ParamGroup> {
        let mut g = self.model.groups_mut();
        g.extend([&mut self.planes, &mut self.mlp]);
        g
    }
}

impl Stage for NonrigidStage<'_> {
    fn name(&self) -> &'static str {
        "nonrigid"
    }

    fn steps(&self) -> u32 {
        self.config.nonrigid.steps
    }

    fn checkpoint_every(&self) -> u32 {
        self.config.nonrigid.checkpoint_every
    }

    fn groups(&self) -> Vec<&ParamGroup> {
        let mut g = self.model.groups();
        g.extend([&self.planes, &self.mlp]);
        g
    }

    fn step(&mut self, step: u32) -> Result<StepLoss, FitError> {
        let cfg = &self.config.nonrigid;
        let info = &self.dataset.info;
        let frames = info.frames;
        let anchors = info.views_with_role(Role::Anchor);
        let per_step = (cfg.anchors_per_step as usize).min(anchors.len());
        let weight = 1.0 / (1 + per_step) as f32;
        let mut rng = step_rng(self.config.seed, Purpose::NonrigidViews, step);
        let (frame, views) = draw_step(&mut rng, frames, info.reference(), &anchors, per_step);
        let t = time_coordinate(frame, frames);
        let (canon, work) = (&mut self.canon, &mut self.work);

        // Forward: canonical → posed → offset by the field.
        self.model.write_gaussians(canon);
        work.clone_from(canon);
        if let Some(r) = &self.rig {
            kinematics::deform(
                &self.kinematics[frame],
                &canon.means,
                &canon.quats,
                r.skin,
                &mut work.means,
                &mut work.quats,
            );
        }
        self.before_field.clone_from(&work.means);
        let cache = apply::apply(
            &self.field,
            &self.bounds,
            t,
            &mut work.means,
            &mut work.quats,
            &mut work.log_scales,
        );

        self.grads.reset(work);
        let sds = self.prior.as_deref_mut().and_then(|guidance| {
            SdsStep::dynamic(
                guidance,
                &self.config.prior,
                info,
                &self.inputs,
                frame,
                (step, cfg.steps),
                step_rng(self.config.seed, Purpose::NonrigidSds, step),
            )
        });
        let (mut loss, reference_mse) = render_views(
            &mut self.raster,
            work,
            &views,
            frame,
            &mut self.targets,
            &cfg.loss,
            weight,
            sds,
            &mut self.buf,
            &mut self.grads,
        )?;
        if let Some(shape) = self.shape {
            let mut rng = step_rng(self.config.seed, Purpose::ShapePriorNonrigid, step);
            loss += shape.add_frame_views(
                &mut rng,
                frame,
                &mut self.raster,
                work,
                &cfg.loss,
                weight,
                &mut self.buf,
                &mut self.grads,
            );
        }

        // Backward: field (planes, MLP, posed positions), then LBS to the canonical model.
        let (grads, field_grad) = (&mut self.grads, &mut self.field_grad);
        field_grad.clear();
        apply::apply_backward(
            &self.field,
            &self.bounds,
            t,
            &self.before_field,
            &cache,
            &mut grads.means,
            &grads.quats,
            &grads.log_scales,
            field_grad,
        );
        if let Some(r) = &self.rig {
            self.d_canon_means.iter_mut().for_each(|v| *v = 0.0);
            self.d_canon_quats.iter_mut().for_each(|v| *v = 0.0);
            kinematics::deform_backward(
                &self.kinematics[frame],
                &canon.means,
                &canon.quats,
                r.skin,
                &grads.means,
                &grads.quats,
                &mut self.d_canon_means,
                &mut self.d_canon_quats,
            );
            grads.means.copy_from_slice(&self.d_canon_means);
            grads.quats.copy_from_slice(&self.d_canon_quats);
        }
        let hp = &self.field.planes;
        let reg = regularise::plane_tv(hp, cfg.lambda_plane_tv, &mut field_grad.planes)
            * cfg.lambda_plane_tv as f64
            + regularise::time_smoothness(hp, cfg.lambda_time_smoothness, &mut field_grad.planes)
                * cfg.lambda_time_smoothness as f64
            + regularise::time_l1(hp, cfg.lambda_time_l1, &mut field_grad.planes)
                * cfg.lambda_time_l1 as f64;
        loss += reg;

        self.model.zero_grad();
        self.model.accumulate(grads);
        field_grad.write_flat_planes(&mut self.planes.grad);
        field_grad.write_flat_mlp(&mut self.mlp.grad);
        Ok(StepLoss {
            loss,
            reference_mse,
        })
    }

    fn first_non_finite_grad(&self) -> Option<String> {
        if let Some((name, i)) = self.model.first_non_finite_grad() {
            return Some(format!("the gradient of {name} of Gaussian {i}"));
        }
        [&self.planes, &self.mlp].into_iter().find_map(|g| {
            g.first_non_finite_grad()
                .map(|i| format!("the gradient of {}[{i}]", g.name))
        })
    }

    fn update(&mut self, step: u32, adam: &Adam) {
        for g in self.groups_mut() {
            g.adam_step(adam, step);
        }
        self.field.set_flat_planes(&self.planes.values);
        self.field.set_flat_mlp(&self.mlp.values);
    }

    fn gaussians(&self) -> usize {
        self.model.len()
    }

    fn extra_state(
        &self,
    ) -> (
        Vec<skelgs_core::tensors::NamedTensor>,
        Vec<(&'static str, serde_json::Value)>,
    ) {
        (Vec::new(), vec![("bounds", value(&self.bounds))])
    }

    fn restore(
        &mut self,
        c: &Checkpoint,
        group_steps: &BTreeMap<String, u32>,
    ) -> Result<(), FitError> {
        let saved: Bounds = c.field("bounds")?;
        if saved != self.bounds {
            return Err(c.error(
                "was fitted in another box: the canonical model or the motion changed since; start afresh without --resume".into(),
            ));
        }
        restore_groups(c, self.groups_mut(), group_steps)?;
        self.field.set_flat_planes(&self.planes.values);
        self.field.set_flat_mlp(&self.mlp.values);
        Ok(())
    }
}

/// Stores the stage: the refined canonical model, `deform.safetensors`, and the stage in
/// `asset.json`.
pub fn store(asset: &mut Asset, result: &NonrigidResult) -> Result<(), FitError> {
    let d = &result.deformation;
    skelgs_core::ply::write_ply(&asset.dir.join(CANONICAL_REFINED), &result.canonical)?;
    d.save(&asset.dir.join(DEFORM))?;
    asset.canonical = result.canonical.clone();
    let n = result.canonical.len();
    let man = &mut asset.manifest;
    man.statistics.nonrigid = Some(StageStatistics {
        pruned_floaters: result.pruned_floaters,
        ..StageStatistics::of_history(&result.history, result.seconds, n)
    });
    man.loss_history.nonrigid = Some(result.history.clone());
    man.deformation = Some(DeformationInfo {
        file: DEFORM.into(),
        input: d.input,
        parameters: d.field.parameter_count(),
        memory_mib: d.field.memory_mib(),
        time_resolution: d.config.hexplane.time_resolution,
    });
    man.canonical = CANONICAL_REFINED.into();
    man.push_stage(StageId::Nonrigid);
    man.save(&asset.dir)
}
