//! The rigid stage (paper §3.2): the skeleton drives the canonical Gaussians through
//! every frame; per-frame joint rotations `θ [T, B, 4]` and a root translation
//! `t_o [T, 3]` are fitted to each frame's reference and anchor views. The Gaussians stay
//! frozen (the paper), except in `rigid` mode, where no non-rigid stage follows to train
//! them: there they train afterwards under the fitted motion, alternating with a short
//! re-fit of the motion to them (`rigid.refine_gaussians`, [`finish`]).

use std::collections::BTreeMap;

use rand::Rng;
use skelgs_core::dataset::Dataset;
use skelgs_core::{Gaussians, Role};
use skelgs_prior::{Guidance, ViewAngles};
use skelgs_render::{Gradients, Rasterizer};
use skelgs_rig::kinematics::{self, identity_poses};
use skelgs_rig::skeleton::Skeleton;
use skelgs_rig::skinning::{SkinWeights, SkinningMode};

use crate::asset::{
    remove_stale, Asset, HistoryEntry, SimplifiedInfo, SkinningInfo, StageId, StageStatistics,
    CANONICAL, CANONICAL_RIGID,
};
use crate::checkpoint::Checkpoint;
use crate::config::{FitConfig, Losses};
use crate::eval::evaluate_training_views;
use crate::loss::LossBuffers;
use crate::model::GaussianModel;
use crate::optim::{Adam, ParamGroup, Schedule};
use crate::rng::{step_rng, Purpose};
use crate::sds::SdsStep;
use crate::shape_prior::ShapePrior;
use crate::skin_refine::{mean_change, SkinRefiner};
use crate::stage_id::{RIGID_FINISH, RIGID_REFITS};
use crate::targets::{TargetCache, DEFAULT_BUDGET};
use crate::trainer::{self, restore_groups, RunOptions, Stage, StepLoss};
use crate::views::{draw_views, render_views};
use crate::FitError;

pub use skelgs_rig::motion::{frame_kinematics, Motion};

/// The fitted motion and its history.
pub struct RigidResult {
    pub motion: Motion,
    /// The skinning weights refined with the motion (`rigid.refine_skin`).
    pub refined_skin: Option<RefinedSkin>,
    pub history: Vec<HistoryEntry>,
    pub seconds: f64,
    /// The step the run continued from, when it was resumed.
    pub resumed_from: Option<u32>,
}

/// Skinning weights that the rigid stage refined.
#[derive(Clone, Debug)]
pub struct RefinedSkin {
    pub weights: SkinWeights,
    /// Mean over Gaussians of `Σ_k |w_k − w⁰_k|` against the rig's weights (0 to 2).
    pub mean_change: f64,
}

/// Fits the poses of every frame of `dataset` for `canonical` (the model of frame
/// `canonical_frame`), skinned to `skeleton` by `skin`, guided by `prior` when given.
pub fn fit(
    dataset: &Dataset,
    canonical: &Gaussians,
    canonical_frame: usize,
    skeleton: &Skeleton,
    skin: &SkinWeights,
    prior: Option<&mut dyn Guidance>,
    options: RunOptions,
) -> Result<RigidResult, FitError> {
    fit_with_shape(
        dataset,
        canonical,
        canonical_frame,
        skeleton,
        skin,
        prior,
        None,
        options,
    )
}

/// [`fit`], with the shape prior's per-frame pseudo masks as weak targets when given.
#[allow(clippy::too_many_arguments)]
pub fn fit_with_shape(
    dataset: &Dataset,
    canonical: &Gaussians,
    canonical_frame: usize,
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
        canonical_frame,
        skeleton,
        skin,
        options.config,
        prior,
        shape,
    );
    let trained = trainer::run(&mut stage, options)?;
    Ok(RigidResult {
        refined_skin: stage.refined_skin(),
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
    /// `rigid`, or [`REFIT`] for the re-fit on a simplified skeleton.
    name: &'static str,
    dataset: &'a Dataset,
    skeleton: &'a Skeleton,
    skin: &'a SkinWeights,
    config: &'a FitConfig,
    prior: Option<&'a mut dyn Guidance>,
    /// The shape prior's per-frame pseudo masks, when the fit uses it.
    shape: Option<&'a ShapePrior>,
    inputs: Vec<(usize, ViewAngles)>,
    /// Steps of the stage on this clip.
    steps: u32,
    sweep: Sweep,
    /// The coarse mask term's weight at the first step (it fades to 0 by the last).
    coarse: f32,
    theta: ParamGroup,
    root: ParamGroup,
    /// The skinning weights' refinement, when on, and the step it starts at.
    refine: Option<SkinRefiner>,
    refine_from: u32,
    /// The canonical Gaussians' training ([`train_gaussians`]).
    model: Option<GaussianModel>,
    /// The canonical Gaussians of this step: the given ones, or the model's values.
    current: Gaussians,
    targets: TargetCache<'a>,
    raster: Rasterizer,
    deformed: Gaussians,
    grads: Gradients,
    buf: LossBuffers,
    /// Gradients of the canonical model, computed by LBS's backward (and used only
    /// while the model trains).
    scratch_means: Vec<f32>,
    scratch_quats: Vec<f32>,
}

impl<'a> RigidStage<'a> {
    #[allow(clippy::too_many_arguments)]
    fn new(
        dataset: &'a Dataset,
        canonical: &'a Gaussians,
        canonical_frame: usize,
        skeleton: &'a Skeleton,
        skin: &'a SkinWeights,
        config: &'a FitConfig,
        prior: Option<&'a mut dyn Guidance>,
        shape: Option<&'a ShapePrior>,
    ) -> RigidStage<'a> {
        let cfg = &config.rigid;
        let steps = cfg.steps(dataset.info.frames);
        let (theta0, root0) = identity_poses(dataset.info.frames, skeleton.len());
        let n = canonical.len();
        RigidStage {
            name: "rigid",
            dataset,
            skeleton,
            skin,
            config,
            prior,
            shape,
            inputs: crate::sds::dataset_inputs(&dataset.info),
            steps,
            sweep: Sweep {
                centre: canonical_frame.min(dataset.info.frames.saturating_sub(1)),
                frames: dataset.info.frames,
                steps: (cfg.sweep as f64 * steps as f64).round() as u32,
            },
            coarse: cfg.loss.lambda_mask_coarse,
            theta: ParamGroup::new(
                "poses",
                4,
                theta0.iter().map(|&v| v as f32).collect(),
                Schedule::exponential(cfg.lr_pose_init, cfg.lr_pose_final, steps),
            ),
            root: ParamGroup::new(
                "root_translation",
                3,
                root0.iter().map(|&v| v as f32).collect(),
                Schedule::exponential(cfg.lr_root_init, cfg.lr_root_final, steps),
            ),
            refine: cfg
                .refine_skin
                .enabled
                .then(|| SkinRefiner::new(&canonical.centres(), skin, &cfg.refine_skin)),
            refine_from: (cfg.refine_skin.from as f64 * steps as f64).round() as u32,
            model: None,
            current: canonical.clone(),
            targets: TargetCache::new(dataset, DEFAULT_BUDGET),
            raster: Rasterizer::new(),
            deformed: canonical.clone(),
            grads: Gradients::default(),
            buf: LossBuffers::default(),
            scratch_means: vec![0.0; 3 * n],
            scratch_quats: vec![0.0; 4 * n],
        }
    }

    /// The refined weights after the last step, if the refinement ran.
    fn refined_skin(&mut self) -> Option<RefinedSkin> {
        let started = self.steps > self.refine_from;
        let r = self.refine.as_mut().filter(|_| started)?;
        r.refresh();
        Some(RefinedSkin {
            weights: r.skin.clone(),
            mean_change: r.mean_change(),
        })
    }
}

impl Stage for RigidStage<'_> {
    fn name(&self) -> &'static str {
        self.name
    }

    fn steps(&self) -> u32 {
        self.steps
    }

    fn checkpoint_every(&self) -> u32 {
        self.config.rigid.checkpoint_every
    }

    fn groups(&self) -> Vec<&ParamGroup> {
        let mut groups = vec![&self.theta, &self.root];
        groups.extend(self.refine.as_ref().map(|r| &r.logits));
        groups.extend(self.model.iter().flat_map(|m| m.groups()));
        groups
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
        let frame = match self.sweep.radius(step) {
            Some(radius) => {
                if step == 0 || self.sweep.radius(step - 1) != Some(radius) {
                    self.sweep.carry_on(
                        radius,
                        self.skeleton.len(),
                        &mut self.theta,
                        &mut self.root,
                    );
                }
                self.sweep.frame(&mut rng, radius)
            }
            None => rng.random_range(0..frames),
        };
        let views = draw_views(&mut rng, info.reference(), &anchors, per_step);
        // Coarse to fine: the coarse mask term, which finds a limb far from its target,
        // fades out over the stage, leaving the per-pixel terms to settle the detail.
        let losses = Losses {
            lambda_mask_coarse: self.coarse * (1.0 - step as f32 / self.steps.max(1) as f32),
            ..cfg.loss
        };

        // The weights move once the refinement has started; until then they are the
        // rig's, exactly.
        let refining = self.refine.is_some() && step >= self.refine_from;
        if let Some(r) = self.refine.as_mut() {
            r.logits.frozen = !refining;
            if refining {
                r.refresh();
            }
        }
        if let Some(m) = &self.model {
            m.write_gaussians(&mut self.current);
            self.deformed.clone_from(&self.current);
        }
        let canonical = &self.current;
        let skin = self.refine.as_ref().map_or(self.skin, |r| &r.skin);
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
                (step, self.steps),
                step_rng(self.config.seed, Purpose::RigidSds, step),
            )
        });
        let (mut loss, reference_mse) = render_views(
            &mut self.raster,
            &self.deformed,
            &views,
            frame,
            &mut self.targets,
            &losses,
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
                &losses,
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
        if let Some(r) = self.refine.as_mut().filter(|_| refining) {
            kinematics::skin_weights_backward(
                &k,
                &canonical.means,
                &canonical.quats,
                &r.skin,
                &self.grads.means,
                &self.grads.quats,
                &mut r.d_weights,
            );
            loss += r.backward();
        }
        if let Some(m) = self.model.as_mut() {
            // The image gradient, in canonical space.
            self.grads.means.copy_from_slice(&self.scratch_means);
            self.grads.quats.copy_from_slice(&self.scratch_quats);
            m.zero_grad();
            m.accumulate(&self.grads);
        }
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
        if let Some(i) = self.root.first_non_finite_grad() {
            return Some(format!(
                "the gradient of the root translation at frame {}",
                i / 3
            ));
        }
        if let Some((name, i)) = self.model.as_ref().and_then(|m| m.first_non_finite_grad()) {
            return Some(format!("the gradient of {name} of Gaussian {i}"));
        }
        let r = self.refine.as_ref()?;
        r.logits.first_non_finite_grad().map(|i| {
            format!(
                "the gradient of the skinning weights of Gaussian {}",
                i / r.skin.k
            )
        })
    }

    fn update(&mut self, step: u32, adam: &Adam) {
        self.theta.adam_step(adam, step);
        self.root.adam_step(adam, step);
        if let Some(r) = self.refine.as_mut() {
            r.logits.adam_step(adam, step);
        }
        if let Some(m) = self.model.as_mut() {
            m.adam_step(adam, step);
        }
    }

    fn gaussians(&self) -> usize {
        self.current.len()
    }

    fn restore(
        &mut self,
        c: &Checkpoint,
        group_steps: &BTreeMap<String, u32>,
    ) -> Result<(), FitError> {
        let mut groups = vec![&mut self.theta, &mut self.root];
        groups.extend(self.refine.as_mut().map(|r| &mut r.logits));
        groups.extend(self.model.iter_mut().flat_map(|m| m.groups_mut()));
        restore_groups(c, groups, group_steps)
    }
}

/// The rigid stage's outward sweep (`rigid.sweep`): over its first steps the frames
/// within a growing distance of the canonical frame are trained, and each frame the
/// sweep reaches starts from the solved frame before it, so a large movement is found
/// a frame's change at a time instead of all at once from the rest pose.
struct Sweep {
    centre: usize,
    frames: usize,
    /// Steps of the sweep.
    steps: u32,
}

impl Sweep {
    /// The largest distance of a frame from the centre.
    fn reach(&self) -> usize {
        self.centre.max(self.frames.saturating_sub(1) - self.centre)
    }

    /// How far from the centre the frames reached at `step` lie (1..=reach, in equal
    /// shares of the sweep's steps); None once the sweep is over.
    fn radius(&self, step: u32) -> Option<usize> {
        let reach = self.reach();
        (step < self.steps && reach > 0)
            .then(|| 1 + (step as u64 * reach as u64 / self.steps as u64) as usize)
    }

    /// The frames at `radius` from the centre (one or two).
    fn front(&self, radius: usize) -> impl Iterator<Item = (usize, isize)> + '_ {
        [-1isize, 1]
            .into_iter()
            .map(move |side| (self.centre as isize + side * radius as isize, side))
            .filter(|&(f, _)| f >= 0 && (f as usize) < self.frames)
            .map(|(f, side)| (f as usize, side))
    }

    /// The frame of a sweep step: half the time one on the front, otherwise any frame
    /// reached so far (so the solved ones keep their fit).
    fn frame(&self, rng: &mut impl Rng, radius: usize) -> usize {
        if rng.random_bool(0.5) {
            let front: Vec<usize> = self.front(radius).map(|(f, _)| f).collect();
            front[rng.random_range(0..front.len())]
        } else {
            let lo = self.centre.saturating_sub(radius);
            let hi = (self.centre + radius).min(self.frames - 1);
            rng.random_range(lo..=hi)
        }
    }

    /// Starts the front at `radius`, and every frame beyond it, from the pose and root
    /// of the solved frame before it (held, not extrapolated: carrying the last change
    /// on measured worse, as it amplifies a frame's error into the next). Adam's moments
    /// of those rows restart.
    fn carry_on(
        &self,
        radius: usize,
        joints: usize,
        theta: &mut ParamGroup,
        root: &mut ParamGroup,
    ) {
        for (front, side) in self.front(radius).collect::<Vec<_>>() {
            let last = (front as isize - side) as usize;
            let beyond = if side < 0 {
                0..front + 1
            } else {
                front..self.frames
            };
            for (group, row) in [(&mut *theta, 4 * joints), (&mut *root, 3)] {
                let solved = group.values[row * last..][..row].to_vec();
                for t in beyond.clone() {
                    let rows = row * t..row * (t + 1);
                    group.values[rows.clone()].copy_from_slice(&solved);
                    group.m[rows.clone()].fill(0.0);
                    group.v[rows].fill(0.0);
                }
            }
        }
    }
}

/// A fit's skeleton simplified (`rigid.simplify`), with the motion re-fitted on it.
pub struct Simplification {
    pub skeleton: Skeleton,
    pub skin: SkinWeights,
    /// The re-fit's refinement of `skin`, when it ran: the mean change per Gaussian.
    pub skin_change: Option<f64>,
    pub motion: Motion,
    pub info: SimplifiedInfo,
}

/// Simplifies `skeleton` (skinned by `skin`, made as `skinning` says) after the fit
/// `fitted`: merges the joints that never turn more than `merge_degrees` and drops the
/// leaves that carry almost nothing, re-skins, and re-fits the motion from the fitted
/// one. The training views' PSNR over the clip is measured before and after; a result
/// more than `max_loss_db` below is refused and the merge angle tried again at 0.7× and
/// 0.49× of it (each attempt with its own checkpoint, so a resumed run retraces them).
/// When all three lose too much the rig's skeleton stays (`info.kept` false).
#[allow(clippy::too_many_arguments)]
pub fn simplify(
    dataset: &Dataset,
    canonical: &Gaussians,
    skeleton: &Skeleton,
    skin: &SkinWeights,
    skinning: &SkinningInfo,
    fitted: &Motion,
    mut prior: Option<&mut dyn Guidance>,
    shape: Option<&ShapePrior>,
    mut run: RunOptions,
) -> Result<Simplification, FitError> {
    let start = std::time::Instant::now();
    let config = run.config;
    let cfg = &config.rigid.simplify;
    let points = canonical.centres();
    let frames: Vec<usize> = (0..dataset.info.frames).collect();
    let psnr = |s: &Skeleton, w: &SkinWeights, m: &Motion| {
        evaluate_training_views(dataset, &frames, |t| m.posed(canonical, s, w, t)).map(|r| r.psnr)
    };
    let psnr_before = psnr(skeleton, skin, fitted)?;
    // The record of a simplification that changed nothing; each attempt's is this with
    // its own outcome.
    let nothing = SimplifiedInfo {
        kept: true,
        merge_degrees: cfg.merge_degrees,
        joints_before: skeleton.len(),
        joints_after: skeleton.len(),
        merged: Vec::new(),
        dropped: Vec::new(),
        psnr_before,
        psnr_after: psnr_before,
        refit_steps: 0,
        seconds: 0.0,
        rig_skeleton: skeleton.to_json(),
        rig_skinning: skinning.clone(),
    };
    let mut rejected: Option<SimplifiedInfo> = None;
    let mut options = cfg.options();
    for name in RIGID_REFITS {
        let plan = skelgs_rig::simplify::simplify(
            skeleton,
            fitted,
            &points,
            skinning.k,
            skinning.mode,
            &options,
        );
        if plan.kept.len() == skeleton.len() {
            // Nothing to simplify at this angle, nor at any smaller one.
            break;
        }
        let steps = cfg.refit_steps_per_frame * dataset.info.frames as u32;
        let (motion, refined) = refit(
            dataset,
            canonical,
            &plan.skeleton,
            &plan.weights,
            &plan.motion(fitted),
            steps,
            name,
            true,
            prior.as_mut().map(|g| &mut **g as &mut dyn Guidance),
            shape,
            run.reborrow(),
        )?;
        let skin_change = refined.as_ref().map(|r| r.mean_change);
        let weights = refined.map_or(plan.weights, |r| r.weights);
        let psnr_after = psnr(&plan.skeleton, &weights, &motion)?;
        let info = SimplifiedInfo {
            kept: psnr_after >= psnr_before - cfg.max_loss_db as f64,
            merge_degrees: options.merge_degrees,
            joints_after: plan.skeleton.len(),
            merged: plan.merged,
            dropped: plan.dropped,
            psnr_after,
            refit_steps: rejected.as_ref().map_or(0, |r| r.refit_steps) + steps,
            seconds: start.elapsed().as_secs_f64(),
            ..nothing.clone()
        };
        tracing::info!(
            "simplify at {:.1}°: {} -> {} joints, training-view PSNR {:.2} -> {:.2} dB{}",
            info.merge_degrees,
            info.joints_before,
            info.joints_after,
            psnr_before,
            psnr_after,
            if info.kept { "" } else { ": too much lost" }
        );
        if info.kept {
            return Ok(Simplification {
                skeleton: plan.skeleton,
                skin: weights,
                skin_change,
                motion,
                info,
            });
        }
        rejected = Some(info);
        options.merge_degrees *= 0.7;
    }
    // The rig's skeleton stays: nothing to simplify, or every attempt lost too much
    // (the last one is recorded).
    let info = SimplifiedInfo {
        seconds: start.elapsed().as_secs_f64(),
        ..rejected.unwrap_or(nothing)
    };
    Ok(Simplification {
        skeleton: skeleton.clone(),
        skin: skin.clone(),
        skin_change: None,
        motion: fitted.clone(),
        info,
    })
}

/// Re-fits `start` (a motion that is nearly right) on `skeleton` for `steps` steps,
/// checkpointing under `name`: no sweep, and rates starting between the stage's first
/// and last, so the first steps do not undo the fit. With `refine_skin` and
/// `rigid.refine_skin` on, the weights are refined from the first step and returned too.
#[allow(clippy::too_many_arguments)]
fn refit(
    dataset: &Dataset,
    canonical: &Gaussians,
    skeleton: &Skeleton,
    skin: &SkinWeights,
    start: &Motion,
    steps: u32,
    name: &'static str,
    refine_skin: bool,
    prior: Option<&mut dyn Guidance>,
    shape: Option<&ShapePrior>,
    options: RunOptions,
) -> Result<(Motion, Option<RefinedSkin>), FitError> {
    let config = options.config;
    let r = &config.rigid;
    let prior = prior.map(|g| g as &mut dyn Guidance);
    let mut stage = RigidStage::new(dataset, canonical, 0, skeleton, skin, config, prior, shape);
    stage.name = name;
    stage.steps = steps;
    stage.sweep.steps = 0;
    // The re-fit starts from the fitted motion, so no limb is far from its target; the
    // coarse term would only unsettle the detail in its few steps.
    stage.coarse = 0.0;
    // The poses start right, so the weights may move from the first step. The Gaussians
    // (`canonical`, already trained with the fitted motion when they were) stay.
    stage.refine_from = 0;
    if !refine_skin {
        stage.refine = None;
    }
    stage.theta.values.copy_from_slice(&start.theta);
    stage.root.values.copy_from_slice(&start.root);
    let between = |a: f32, b: f32| (a * b).sqrt();
    stage.theta.schedule = Schedule::exponential(
        between(r.lr_pose_init, r.lr_pose_final),
        r.lr_pose_final,
        steps,
    );
    stage.root.schedule = Schedule::exponential(
        between(r.lr_root_init, r.lr_root_final),
        r.lr_root_final,
        steps,
    );
    trainer::run(&mut stage, options)?;
    let refined = stage.refined_skin();
    let motion = Motion {
        frames: dataset.info.frames,
        theta: stage.theta.values,
        root: stage.root.values,
        window: r.window as usize,
    };
    Ok((motion, refined))
}

/// What [`finish`] made: the Gaussians trained under the motion, the motion re-fitted to
/// them, and the seconds it took.
pub struct Finish {
    pub canonical: Gaussians,
    pub motion: Motion,
    /// The weights refined further in the re-fit (`rigid.refine_skin`).
    pub skin: Option<SkinWeights>,
    pub seconds: f64,
}

/// The rigid stage's end in `rigid` mode (`rigid.refine_gaussians`), where no non-rigid
/// stage follows: the canonical Gaussians train on every frame under `motion` on
/// `skeleton` with `skin` (all frozen) for `steps_per_frame × frames` steps, then the
/// motion is re-fitted to them, the weights refined further with `rigid.refine_skin`
/// (`refit_steps_per_frame`), then they train again under it (`again_steps_per_frame`);
/// each part checkpoints under its [`RIGID_FINISH`] name (a part of 0 steps is skipped).
/// `object_radius` scales the Gaussians' position rate. Training them with the poses
/// instead let them absorb the poses' errors: on `cesium_man` the eval views lost 1.5 dB
/// while the reference view gained 2.6 (docs/design.md, "rigid").
#[allow(clippy::too_many_arguments)]
pub fn finish(
    dataset: &Dataset,
    canonical: &Gaussians,
    skeleton: &Skeleton,
    skin: &SkinWeights,
    motion: &Motion,
    object_radius: f32,
    mut prior: Option<&mut dyn Guidance>,
    shape: Option<&ShapePrior>,
    mut run: RunOptions,
) -> Result<Finish, FitError> {
    let start = std::time::Instant::now();
    let g = &run.config.rigid.refine_gaussians;
    let frames = dataset.info.frames as u32;
    let mut trained = train_gaussians(
        dataset,
        canonical,
        skeleton,
        skin,
        motion,
        (g.steps_per_frame * frames, RIGID_FINISH[0]),
        object_radius,
        prior.as_mut().map(|g| &mut **g as &mut dyn Guidance),
        shape,
        run.reborrow(),
    )?;
    let (motion, refined) = match g.refit_steps_per_frame * frames {
        0 => (motion.clone(), None),
        steps => refit(
            dataset,
            &trained,
            skeleton,
            skin,
            motion,
            steps,
            RIGID_FINISH[1],
            true,
            prior.as_mut().map(|g| &mut **g as &mut dyn Guidance),
            shape,
            run.reborrow(),
        )?,
    };
    let refined = refined.map(|r| r.weights);
    trained = train_gaussians(
        dataset,
        &trained,
        skeleton,
        refined.as_ref().unwrap_or(skin),
        &motion,
        (g.again_steps_per_frame * frames, RIGID_FINISH[2]),
        object_radius,
        prior,
        shape,
        run,
    )?;
    Ok(Finish {
        canonical: trained,
        motion,
        skin: refined,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Trains `canonical` under the frozen `motion` for `steps` (none: it is returned as it
/// is), checkpointing as `name`.
#[allow(clippy::too_many_arguments)]
fn train_gaussians(
    dataset: &Dataset,
    canonical: &Gaussians,
    skeleton: &Skeleton,
    skin: &SkinWeights,
    motion: &Motion,
    (steps, name): (u32, &'static str),
    object_radius: f32,
    prior: Option<&mut dyn Guidance>,
    shape: Option<&ShapePrior>,
    options: RunOptions,
) -> Result<Gaussians, FitError> {
    if steps == 0 {
        return Ok(canonical.clone());
    }
    let config = options.config;
    let prior = prior.map(|g| g as &mut dyn Guidance);
    let mut stage = RigidStage::new(dataset, canonical, 0, skeleton, skin, config, prior, shape);
    stage.name = name;
    stage.steps = steps;
    stage.sweep.steps = 0;
    stage.coarse = 0.0;
    stage.refine = None;
    stage.theta.values.copy_from_slice(&motion.theta);
    stage.root.values.copy_from_slice(&motion.root);
    stage.theta.frozen = true;
    stage.root.frozen = true;
    stage.model = Some(GaussianModel::from_gaussians(
        canonical,
        &config.rigid.refine_gaussians.lr,
        steps,
        object_radius,
    ));
    trainer::run(&mut stage, options)?;
    Ok(stage.model.expect("the stage trains a model").gaussians())
}

/// Stores the motion in the asset: `poses [T, B, 4]` and `root_translation [T, 3]` join
/// the skinning weights it was fitted with in `rig.safetensors` (`skin`, the rig's, or
/// the refined ones); `asset.json` records the stage. With a kept simplification, its
/// skeleton, weights and re-fitted motion replace the rig's; with [`finish`]ed ones, its
/// Gaussians become the asset's canonical model (`canonical_rigid.ply`) and its motion
/// the stored one. The stage's recorded seconds are the whole stage's.
pub fn store(
    asset: &mut Asset,
    result: &RigidResult,
    skin: &SkinWeights,
    simplified: Option<&Simplification>,
    finished: Option<&Finish>,
) -> Result<(), FitError> {
    let finished_skin = finished.and_then(|f| f.skin.as_ref());
    let refined = match simplified.filter(|s| s.info.kept) {
        Some(s) => {
            asset.manifest.skeleton = Some(s.skeleton.to_json());
            if let Some(info) = asset.manifest.skinning.as_mut() {
                info.k = s.skin.k;
            }
            let motion = finished.map_or(&s.motion, |f| &f.motion);
            match finished_skin {
                Some(w) => {
                    asset.write_rig(w, motion)?;
                    // Against the reduced skeleton's own rig weights.
                    let info = asset.manifest.skinning.as_ref();
                    let (k, mode) = info.map_or((s.skin.k, SkinningMode::Idw), |i| (i.k, i.mode));
                    let points = asset.static_canonical()?.centres();
                    let rig = skelgs_rig::skinning::skin(&points, &s.skeleton, k, mode);
                    Some(mean_change(w, &rig))
                }
                None => {
                    asset.write_rig(&s.skin, motion)?;
                    s.skin_change
                }
            }
        }
        None => {
            let motion = finished.map_or(&result.motion, |f| &f.motion);
            let weights = finished_skin.or(result.refined_skin.as_ref().map(|r| &r.weights));
            asset.write_rig(weights.unwrap_or(skin), motion)?;
            weights.map(|w| mean_change(w, skin))
        }
    };
    // Refined weights are no longer the rig's to remake from the skeleton alone
    // (`Asset::rig_skeleton_and_skin` remakes them for a rerun).
    if let Some(info) = asset.manifest.skinning.as_mut() {
        info.refined = refined;
    }
    asset.manifest.motion = None;
    asset.manifest.simplified = simplified.map(|s| s.info.clone());
    // The Gaussians trained with the motion are the asset's canonical model now; without,
    // the static stage's is (a rerun may have dropped an earlier run's).
    let mut stale = Vec::new();
    match finished.map(|f| &f.canonical) {
        Some(g) => {
            skelgs_core::ply::write_ply(&asset.dir.join(CANONICAL_RIGID), g)?;
            asset.canonical = g.clone();
            asset.manifest.canonical = CANONICAL_RIGID.into();
        }
        None => {
            if asset.manifest.canonical != CANONICAL {
                asset.canonical = asset.static_canonical()?;
                asset.manifest.canonical = CANONICAL.into();
            }
            stale.push(asset.dir.join(CANONICAL_RIGID));
        }
    }
    let n = asset.canonical.len();
    let man = &mut asset.manifest;
    // The whole stage's time: the fit, the simplification and the Gaussians' training.
    let seconds = result.seconds
        + simplified.map_or(0.0, |s| s.info.seconds)
        + finished.map_or(0.0, |f| f.seconds);
    man.statistics.rigid = Some(StageStatistics::of_history(&result.history, seconds, n));
    man.loss_history.rigid = Some(result.history.clone());
    man.push_stage(StageId::Rigid);
    // A field fitted on top of another motion no longer applies.
    stale.extend(asset.forget_later(StageId::Rigid));
    asset.manifest.save(&asset.dir)?;
    remove_stale(&stale)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sweep_reaches_every_frame_outward_in_equal_shares() {
        // 10 frames, centre 3: distances up to 6 on the right, 3 on the left.
        let sweep = Sweep {
            centre: 3,
            frames: 10,
            steps: 60,
        };
        let radii: Vec<usize> = (0..60).map(|s| sweep.radius(s).unwrap()).collect();
        assert_eq!(radii[0], 1);
        assert_eq!(*radii.last().unwrap(), 6);
        assert!(radii.windows(2).all(|w| w[1] == w[0] || w[1] == w[0] + 1));
        for r in 1..=6 {
            assert_eq!(radii.iter().filter(|&&x| x == r).count(), 10, "radius {r}");
        }
        assert_eq!(sweep.radius(60), None);
        // Past the left end only the right front remains.
        assert_eq!(sweep.front(2).collect::<Vec<_>>(), vec![(1, -1), (5, 1)]);
        assert_eq!(sweep.front(5).collect::<Vec<_>>(), vec![(8, 1)]);
        let mut rng = step_rng(0, Purpose::RigidViews, 0);
        let drawn: Vec<usize> = (0..400).map(|_| sweep.frame(&mut rng, 2)).collect();
        assert!(drawn.iter().all(|f| (1..=5).contains(f)));
        let on_front = drawn.iter().filter(|&&f| f == 1 || f == 5).count();
        assert!(on_front > 200, "{on_front} of 400 on the front");
        for f in 1..=5 {
            assert!(drawn.contains(&f), "frame {f} never drawn");
        }
        // A centre at the clip's end, a one-frame clip, no sweep.
        let end = Sweep {
            centre: 9,
            frames: 10,
            steps: 9,
        };
        assert_eq!(
            (0..9).map(|s| end.radius(s).unwrap()).collect::<Vec<_>>(),
            (1..=9).collect::<Vec<_>>()
        );
        let one = Sweep {
            centre: 0,
            frames: 1,
            steps: 5,
        };
        assert_eq!(one.radius(0), None);
        let off = Sweep { steps: 0, ..end };
        assert_eq!(off.radius(0), None);
    }

    #[test]
    fn a_reached_frame_starts_from_its_solved_neighbour() {
        let (frames, joints) = (6, 2);
        let sweep = Sweep {
            centre: 2,
            frames,
            steps: 30,
        };
        let group = |name: &str, row: usize| {
            let values = (0..frames * row).map(|i| i as f32).collect();
            let mut g = ParamGroup::new(name, row, values, Schedule::constant(1e-3));
            g.m.iter_mut().for_each(|m| *m = 0.5);
            g.v.iter_mut().for_each(|v| *v = 0.25);
            g
        };
        let (mut theta, mut root) = (group("poses", 4 * joints), group("root", 3));
        let before = (theta.clone(), root.clone());
        sweep.carry_on(2, joints, &mut theta, &mut root);
        for (g, old, row) in [(&theta, &before.0, 4 * joints), (&root, &before.1, 3)] {
            let rows = |gr: &ParamGroup, t: usize| gr.values[row * t..row * (t + 1)].to_vec();
            // Frame 0 (the left front) takes frame 1's values; frames 4 and 5 (the right
            // front and beyond) take frame 3's; frames 1..=3 keep theirs.
            assert_eq!(rows(g, 0), rows(old, 1));
            assert_eq!(rows(g, 4), rows(old, 3));
            assert_eq!(rows(g, 5), rows(old, 3));
            for t in 1..=3 {
                assert_eq!(rows(g, t), rows(old, t));
                assert!(g.m[row * t..row * (t + 1)].iter().all(|&m| m == 0.5));
            }
            for t in [0, 4, 5] {
                let r = row * t..row * (t + 1);
                assert!(g.m[r.clone()].iter().chain(&g.v[r]).all(|&x| x == 0.0));
            }
        }
    }
}
