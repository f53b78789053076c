//! The rigid stage (paper §3.2): the skeleton drives the frozen canonical Gaussians
//! through every frame; per-frame joint rotations `θ [T, B, 4]` and a root translation
//! `t_o [T, 3]` are fitted to each frame's reference and anchor views.

use std::collections::BTreeMap;

use skelgs_core::dataset::Dataset;
use skelgs_core::{Gaussians, Role};
use skelgs_prior::{Guidance, ViewAngles};
use skelgs_render::{Gradients, Rasterizer};
use skelgs_rig::kinematics::{self, identity_poses};
use skelgs_rig::skeleton::Skeleton;
use skelgs_rig::skinning::SkinWeights;

use crate::asset::{remove_stale, Asset, HistoryEntry, StageId, StageStatistics};
use crate::checkpoint::Checkpoint;
use crate::config::FitConfig;
use crate::loss::LossBuffers;
use crate::optim::{Adam, ParamGroup, Schedule};
use crate::rng::{step_rng, Purpose};
use crate::sds::SdsStep;
use crate::shape_prior::ShapePrior;
use crate::targets::{TargetCache, DEFAULT_BUDGET};
use crate::trainer::{self, restore_groups, RunOptions, Stage, StepLoss};
use crate::views::{draw_step, render_views};
use crate::FitError;

pub use skelgs_rig::motion::{frame_kinematics, Motion};

/// The fitted motion and its history.
pub struct RigidResult {
    pub motion: Motion,
    pub history: Vec<HistoryEntry>,
    pub seconds: f64,
    /// The step the run continued from, when it was resumed.
    pub resumed_from: Option<u32>,
}

/// Fits the poses of every frame of `dataset` for `canonical`, skinned to `skeleton` by
/// `skin`, guided by `prior` when given.
pub fn fit(
    dataset: &Dataset,
    canonical: &Gaussians,
    skeleton: &Skeleton,
    skin: &SkinWeights,
    prior: Option<&mut dyn Guidance>,
    options: RunOptions,
) -> Result<RigidResult, FitError> {
    fit_with_shape(dataset, canonical, skeleton, skin, prior, None, options)
}

/// [`fit`], with the shape prior's per-frame pseudo masks as weak targets when given.
pub fn fit_with_shape(
    dataset: &Dataset,
    canonical: &Gaussians,
    skeleton: &Skeleton,
    skin: &SkinWeights,
    prior: Option<&mut dyn Guidance>,
    shape: Option<&ShapePrior>,
    options: RunOptions,
) -> Result<RigidResult, FitError> {
    let prior = prior.map(|g| g as &mut dyn Guidance);
    let mut stage = RigidStage::new(
        dataset,
        canonical,
        skeleton,
        skin,
        options.config,
        prior,
        shape,
    );
    let trained = trainer::run(&mut stage, options)?;
    Ok(RigidResult {
        motion: Motion {
            frames: dataset.info.frames,
            theta: stage.theta.values,
            root: stage.root.values,
            window: stage.config.rigid.window as usize,
        },
        history: trained.history,
        seconds: trained.seconds,
        resumed_from: trained.resumed_from,
    })
}

/// The poses and root translations being fitted, with the step's scratch buffers.
struct RigidStage<'a> {
    dataset: &'a Dataset,
    canonical: &'a Gaussians,
    skeleton: &'a Skeleton,
    skin: &'a SkinWeights,
    config: &'a FitConfig,
    prior: Option<&'a mut dyn Guidance>,
    /// The shape prior's per-frame pseudo masks, when the fit uses it.
    shape: Option<&'a ShapePrior>,
    inputs: Vec<(usize, ViewAngles)>,
    theta: ParamGroup,
    root: ParamGroup,
    targets: TargetCache<'a>,
    raster: Rasterizer,
    deformed: Gaussians,
    grads: Gradients,
    buf: LossBuffers,
    /// Gradients of the canonical model, which is frozen: computed by LBS's backward
    /// and not used.
    scratch_means: Vec<f32>,
    scratch_quats: Vec<f32>,
}

impl<'a> RigidStage<'a> {
    fn new(
        dataset: &'a Dataset,
        canonical: &'a Gaussians,
        skeleton: &'a Skeleton,
        skin: &'a SkinWeights,
        config: &'a FitConfig,
        prior: Option<&'a mut dyn Guidance>,
        shape: Option<&'a ShapePrior>,
    ) -> RigidStage<'a> {
        let cfg = &config.rigid;
        let (theta0, root0) = identity_poses(dataset.info.frames, skeleton.len());
        let n = canonical.len();
        RigidStage {
            dataset,
            canonical,
            skeleton,
            skin,
            config,
            prior,
            shape,
            inputs: crate::sds::dataset_inputs(&dataset.info),
            theta: ParamGroup::new(
                "poses",
                4,
                theta0.iter().map(|&v| v as f32).collect(),
                Schedule::exponential(cfg.lr_pose_init, cfg.lr_pose_final, cfg.steps),
            ),
            root: ParamGroup::new(
                "root_translation",
                3,
                root0.iter().map(|&v| v as f32).collect(),
                Schedule::exponential(cfg.lr_root_init, cfg.lr_root_final, cfg.steps),
            ),
            targets: TargetCache::new(dataset, DEFAULT_BUDGET),
            raster: Rasterizer::new(),
            deformed: canonical.clone(),
            grads: Gradients::default(),
            buf: LossBuffers::default(),
            scratch_means: vec![0.0; 3 * n],
            scratch_quats: vec![0.0; 4 * n],
        }
    }
}

impl Stage for RigidStage<'_> {
    const NAME: &'static str = "rigid";

    fn steps(&self) -> u32 {
        self.config.rigid.steps
    }

    fn checkpoint_every(&self) -> u32 {
        self.config.rigid.checkpoint_every
    }

    fn groups(&self) -> Vec<&ParamGroup> {
        vec![&self.theta, &self.root]
    }

    fn step(&mut self, step: u32) -> Result<StepLoss, FitError> {
        let cfg = &self.config.rigid;
        let info = &self.dataset.info;
        let frames = info.frames;
        let window = cfg.window as usize;
        let anchors = info.views_with_role(Role::Anchor);
        let per_step = (cfg.anchors_per_step as usize).min(anchors.len());
        let weight = 1.0 / (1 + per_step) as f32;
        let mut rng = step_rng(self.config.seed, Purpose::RigidViews, step);
        let (frame, views) = draw_step(&mut rng, frames, info.reference(), &anchors, per_step);

        let (canonical, skin) = (self.canonical, self.skin);
        let k = frame_kinematics(
            self.skeleton,
            &self.theta.values,
            &self.root.values,
            frames,
            frame,
            window,
        );
        kinematics::deform(
            &k,
            &canonical.means,
            &canonical.quats,
            skin,
            &mut self.deformed.means,
            &mut self.deformed.quats,
        );
        self.grads.reset(&self.deformed);
        let sds = self.prior.as_deref_mut().and_then(|guidance| {
            SdsStep::dynamic(
                guidance,
                &self.config.prior,
                info,
                &self.inputs,
                frame,
                (step, cfg.steps),
                step_rng(self.config.seed, Purpose::RigidSds, step),
            )
        });
        let (mut loss, reference_mse) = render_views(
            &mut self.raster,
            &self.deformed,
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
            let mut rng = step_rng(self.config.seed, Purpose::ShapePriorRigid, step);
            loss += shape.add_frame_views(
                &mut rng,
                frame,
                &mut self.raster,
                &self.deformed,
                &cfg.loss,
                weight,
                &mut self.buf,
                &mut self.grads,
            );
        }
        self.scratch_means.iter_mut().for_each(|v| *v = 0.0);
        self.scratch_quats.iter_mut().for_each(|v| *v = 0.0);
        let joint_grads = kinematics::deform_backward(
            &k,
            &canonical.means,
            &canonical.quats,
            skin,
            &self.grads.means,
            &self.grads.quats,
            &mut self.scratch_means,
            &mut self.scratch_quats,
        );
        let mut d_theta = vec![0.0f64; self.theta.values.len()];
        let mut d_root = vec![0.0f64; self.root.values.len()];
        kinematics::fk_backward(
            self.skeleton,
            &k,
            &joint_grads,
            frames,
            window,
            &mut d_theta,
            &mut d_root,
        );
        self.theta
            .grad
            .iter_mut()
            .zip(&d_theta)
            .for_each(|(g, d)| *g = *d as f32);
        self.root
            .grad
            .iter_mut()
            .zip(&d_root)
            .for_each(|(g, d)| *g = *d as f32);
        Ok(StepLoss {
            loss,
            reference_mse,
        })
    }

    fn first_non_finite_grad(&self) -> Option<String> {
        let joints = self.skeleton.len();
        if let Some(i) = self.theta.first_non_finite_grad() {
            return Some(format!(
                "the gradient of the pose of joint {} at frame {}",
                (i / 4) % joints,
                i / 4 / joints
            ));
        }
        self.root
            .first_non_finite_grad()
            .map(|i| format!("the gradient of the root translation at frame {}", i / 3))
    }

    fn update(&mut self, step: u32, adam: &Adam) {
        self.theta.adam_step(adam, step);
        self.root.adam_step(adam, step);
    }

    fn gaussians(&self) -> usize {
        self.canonical.len()
    }

    fn restore(
        &mut self,
        c: &Checkpoint,
        group_steps: &BTreeMap<String, u32>,
    ) -> Result<(), FitError> {
        restore_groups(c, vec![&mut self.theta, &mut self.root], group_steps)
    }
}

/// Stores the motion in the asset: `poses [T, B, 4]` and `root_translation [T, 3]` join
/// the skinning weights in `rig.safetensors`; `asset.json` records the stage.
pub fn store(asset: &mut Asset, result: &RigidResult) -> Result<(), FitError> {
    asset.write_motion(&result.motion)?;
    asset.manifest.motion = None;
    let n = asset.canonical.len();
    let man = &mut asset.manifest;
    man.statistics.rigid = Some(StageStatistics::of_history(
        &result.history,
        result.seconds,
        n,
    ));
    man.loss_history.rigid = Some(result.history.clone());
    man.push_stage(StageId::Rigid);
    // A field fitted on top of another motion no longer applies.
    let stale = asset.forget_later(StageId::Rigid);
    asset.manifest.save(&asset.dir)?;
    remove_stale(&stale)
}
