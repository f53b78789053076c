//! Stage 2 (paper §3.2): the skeleton drives the frozen canonical Gaussians through every
//! frame; per-frame joint rotations `θ [T, B, 4]` and a root translation `t_o [T, 3]` are
//! fitted to each frame's reference and anchor views.

use std::ops::ControlFlow;
use std::path::Path;
use std::time::Instant;

use skelgs_core::dataset::Dataset;
use skelgs_core::tensors::NamedTensor;
use skelgs_core::{Gaussians, Role};
use skelgs_render::loss::psnr;
use skelgs_render::{Gradients, Rasterizer};
use skelgs_rig::kinematics::{self, identity_poses};
use skelgs_rig::skeleton::Skeleton;
use skelgs_rig::skinning::SkinWeights;

use crate::asset::HistoryEntry;
use crate::checkpoint::{self, value, Checkpoint};
use crate::config::FitConfig;
use crate::optim::{Adam, ParamGroup, Schedule};
use crate::sds::SdsStep;
use crate::stage_static::{stream, LossBuffers, StepReport};
use crate::targets::{draw_step, render_views, TargetCache, DEFAULT_BUDGET};
use crate::FitError;

const PURPOSE_RIGID: u64 = 11;
const PURPOSE_RIGID_SDS: u64 = 12;

pub use skelgs_rig::motion::{frame_kinematics, Motion};

/// The fitted motion and its history.
pub struct RigidResult {
    pub motion: Motion,
    pub history: Vec<HistoryEntry>,
    pub seconds: f64,
}

/// The checkpoint file of the rigid stage inside the asset folder.
pub const CHECKPOINT: &str = "checkpoint_rigid.safetensors";

/// Where the stage checkpoints, and whether it continues from the checkpoint there.
pub struct Checkpointing<'a> {
    pub dir: &'a Path,
    pub resume: bool,
}

fn save_checkpoint(
    path: &Path,
    groups: [&ParamGroup; 2],
    step: u32,
    history: &[HistoryEntry],
    seconds: f64,
    config: &FitConfig,
) -> Result<(), FitError> {
    let tensors: Vec<NamedTensor> = groups.iter().flat_map(|g| g.to_tensors()).collect();
    checkpoint::save(
        path,
        "rigid",
        config,
        &tensors,
        &[
            ("step", value(step)),
            ("group_steps", value([groups[0].steps, groups[1].steps])),
            ("seconds", value(seconds)),
            ("history", value(history)),
        ],
    )
}

/// Restores the groups and returns (next step, history, seconds so far).
fn load_checkpoint(
    path: &Path,
    groups: [&mut ParamGroup; 2],
    config: &FitConfig,
) -> Result<(u32, Vec<HistoryEntry>, f64), FitError> {
    let c = Checkpoint::open(path, "rigid", config)?;
    let steps: [u32; 2] = c.field("group_steps")?;
    for (g, s) in groups.into_iter().zip(steps) {
        let rows = g.rows();
        g.restore(&c.file, rows, s)?;
    }
    Ok((c.field("step")?, c.field("history")?, c.field("seconds")?))
}

/// Fits the poses of every frame of `dataset`, checkpointing into `checkpoints.dir`.
#[allow(clippy::too_many_arguments)]
pub fn run(
    dataset: &Dataset,
    canonical: &Gaussians,
    skeleton: &Skeleton,
    skin: &SkinWeights,
    config: &FitConfig,
    checkpoints: &Checkpointing,
    mut prior: Option<&mut (dyn skelgs_prior::Guidance + '_)>,
    progress: &mut dyn FnMut(&StepReport) -> ControlFlow<()>,
) -> Result<RigidResult, FitError> {
    let cfg = &config.rigid;
    let info = &dataset.info;
    let (frames, joints) = (info.frames, skeleton.len());
    let window = cfg.window as usize;
    let reference = info.reference();
    let anchors = info.views_with_role(Role::Anchor);
    let per_step = (cfg.anchors_per_step as usize).min(anchors.len());
    let weight = 1.0 / (1 + per_step) as f32;
    let losses = cfg.losses();
    let inputs = crate::sds::dataset_inputs(info);

    let (theta0, root0) = identity_poses(frames, joints);
    let mut theta = ParamGroup::new(
        "poses",
        4,
        theta0.iter().map(|&v| v as f32).collect(),
        Schedule::exponential(cfg.lr_pose_init, cfg.lr_pose_final, cfg.steps),
    );
    let mut root = ParamGroup::new(
        "root_translation",
        3,
        root0.iter().map(|&v| v as f32).collect(),
        Schedule::exponential(cfg.lr_root_init, cfg.lr_root_final, cfg.steps),
    );
    let adam = Adam::default();
    let mut raster = Rasterizer::new();
    let mut deformed = canonical.clone();
    let mut grads = Gradients::default();
    let mut buf = LossBuffers {
        d_image: Vec::new(),
        d_alpha: Vec::new(),
    };
    let n = canonical.len();
    let (mut scratch_means, mut scratch_quats) = (vec![0.0f32; 3 * n], vec![0.0f32; 4 * n]);
    let checkpoint_path = checkpoints.dir.join(CHECKPOINT);
    let resumed = checkpoints.resume && checkpoint_path.exists();
    let (first, mut history, seconds_before) = if resumed {
        load_checkpoint(&checkpoint_path, [&mut theta, &mut root], config)?
    } else {
        (0, Vec::with_capacity(cfg.steps as usize), 0.0)
    };
    let mut last_good = resumed.then_some(first);
    let mut targets = TargetCache::new(dataset, DEFAULT_BUDGET);
    let start = Instant::now();

    for step in first..cfg.steps {
        let mut rng = stream(config.seed, PURPOSE_RIGID, step);
        let (frame, views) = draw_step(&mut rng, frames, reference, &anchors, per_step);

        let k = frame_kinematics(skeleton, &theta.values, &root.values, frames, frame, window);
        kinematics::deform(
            &k,
            &canonical.means,
            &canonical.quats,
            skin,
            &mut deformed.means,
            &mut deformed.quats,
        );
        grads.reset(&deformed);
        let sds = prior.as_deref_mut().map(|guidance| {
            SdsStep::dynamic(
                guidance,
                &config.prior,
                info,
                &inputs,
                frame,
                (step, cfg.steps),
                stream(config.seed, PURPOSE_RIGID_SDS, step),
            )
        });
        let (loss, ref_mse) = render_views(
            &mut raster,
            &deformed,
            &views,
            frame,
            &mut targets,
            &losses,
            weight,
            sds,
            &mut buf,
            &mut grads,
        )?;
        let joint_grads = kinematics::deform_backward(
            &k,
            &canonical.means,
            &canonical.quats,
            skin,
            &grads.means,
            &grads.quats,
            &mut scratch_means,
            &mut scratch_quats,
        );
        let mut d_theta = vec![0.0f64; theta.values.len()];
        let mut d_root = vec![0.0f64; root.values.len()];
        kinematics::forward_backward(
            skeleton,
            &k,
            &joint_grads,
            frames,
            window,
            &mut d_theta,
            &mut d_root,
        );
        theta
            .grad
            .iter_mut()
            .zip(&d_theta)
            .for_each(|(g, d)| *g = *d as f32);
        root.grad
            .iter_mut()
            .zip(&d_root)
            .for_each(|(g, d)| *g = *d as f32);
        let bad = if !loss.is_finite() {
            Some(format!("the loss ({loss})"))
        } else if let Some(i) = theta.first_non_finite_grad() {
            Some(format!(
                "the gradient of the pose of joint {} at frame {}",
                (i / 4) % joints,
                i / 4 / joints
            ))
        } else {
            root.first_non_finite_grad()
                .map(|i| format!("the gradient of the root translation at frame {}", i / 3))
        };
        if let Some(what) = bad {
            return Err(FitError::NonFinite {
                step,
                what,
                checkpoint: checkpoint::left_behind(
                    last_good,
                    &checkpoint_path,
                    "No rigid checkpoint was written yet; the static model and rig are untouched.",
                ),
            });
        }
        theta.adam_step(&adam, step);
        root.adam_step(&adam, step);
        let entry = HistoryEntry {
            step,
            loss,
            psnr: psnr(ref_mse),
            gaussians: n,
        };
        history.push(entry);
        let done = step + 1;
        if done % cfg.checkpoint_every == 0 || done == cfg.steps {
            let seconds = seconds_before + start.elapsed().as_secs_f64();
            save_checkpoint(
                &checkpoint_path,
                [&theta, &root],
                done,
                &history,
                seconds,
                config,
            )?;
            last_good = Some(done);
        }
        let report = StepReport {
            step: step + 1,
            steps: cfg.steps,
            loss,
            psnr_reference: entry.psnr,
            gaussians: n,
        };
        if progress(&report).is_break() {
            return Err(FitError::Interrupted {
                step: step + 1,
                checkpoint: last_good,
            });
        }
        // Scratch gradients of the canonical model are not used: it is frozen.
        scratch_means.iter_mut().for_each(|v| *v = 0.0);
        scratch_quats.iter_mut().for_each(|v| *v = 0.0);
    }
    Ok(RigidResult {
        motion: Motion {
            frames,
            theta: theta.values,
            root: root.values,
            window,
        },
        history,
        seconds: seconds_before + start.elapsed().as_secs_f64(),
    })
}

/// Stores the motion in the asset: `poses [T, B, 4]` and `root_translation [T, 3]` join
/// the skinning weights in `rig.safetensors`; `asset.json` records the stage.
pub fn store(asset: &mut crate::asset::Asset, result: &RigidResult) -> Result<(), FitError> {
    asset.write_motion(&result.motion)?;
    asset.manifest.motion = None;
    let n = asset.canonical.len();
    let last = result.history.last().copied();
    let man = &mut asset.manifest;
    man.statistics.rigid = Some(crate::asset::StageStatistics {
        steps: result.history.len() as u32,
        seconds: result.seconds,
        gaussians: n,
        final_loss: last.map_or(f64::NAN, |h| h.loss),
        final_psnr_reference: last.map_or(f64::NAN, |h| h.psnr),
        init_radius: 0.0,
        cloned: 0,
        split: 0,
        pruned: 0,
    });
    man.loss_history.rigid = Some(result.history.clone());
    // A field fitted on top of another motion no longer applies.
    man.forget("nonrigid");
    man.stages.retain(|s| s != "rigid");
    man.stages.push("rigid".into());
    man.save(&asset.dir)
}
