//! Stage 3 (paper §3.3): a HexPlane + MLP field adds the motion a few joints cannot
//! (cloth, tails, skin) on top of the skeletal motion, which stays frozen. The field and
//! the canonical Gaussians are trained together:
//!
//! canonical → LBS (frozen poses) → field at (posed position, t) → render,
//!
//! and the gradient runs back through the rasterizer, the field (to its planes, its MLP
//! and the posed positions) and LBS to the canonical Gaussians. Without a rig (`nonrigid`
//! mode, the motion model of 4DGaussians-style methods) the field deforms the canonical
//! Gaussians directly.

use std::collections::HashMap;
use std::ops::ControlFlow;
use std::time::Instant;

use skelgs_core::dataset::Dataset;
use skelgs_core::{Gaussians, Role};
use skelgs_deform::apply::{self, time_coordinate, Bounds};
use skelgs_deform::field::Field;
use skelgs_deform::regularise;
use skelgs_render::loss::psnr;
use skelgs_render::{Gradients, Rasterizer};
use skelgs_rig::kinematics::{self, FrameKinematics};
use skelgs_rig::skeleton::Skeleton;
use skelgs_rig::skinning::SkinWeights;

use crate::asset::{Asset, DeformationInfo, HistoryEntry, StageStatistics, CANONICAL, DEFORM};
use crate::checkpoint::{self, value, Checkpoint};
use crate::config::FitConfig;
use crate::deformation::{Deformation, FieldInput};
use crate::model::GaussianModel;
use crate::optim::{Adam, ParamGroup, Schedule};
use crate::sds::SdsStep;
use crate::stage_rigid::{Checkpointing, Motion};
use crate::stage_static::{stream, LossBuffers, StepReport};
use crate::targets::{draw_step, render_views, TargetCache, DEFAULT_BUDGET};
use crate::FitError;

const PURPOSE_NONRIGID: u64 = 21;
const PURPOSE_FIELD_INIT: u64 = 22;
const PURPOSE_NONRIGID_SDS: u64 = 23;

/// The checkpoint file of the non-rigid stage inside the asset folder.
pub const CHECKPOINT: &str = "checkpoint_nonrigid.safetensors";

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

/// The stage's trainable state: the canonical model and the field's two groups.
struct State {
    model: GaussianModel,
    planes: ParamGroup,
    mlp: ParamGroup,
    field: Field,
}

impl State {
    fn groups(&self) -> Vec<&ParamGroup> {
        let mut g = self.model.groups();
        g.extend([&self.planes, &self.mlp]);
        g
    }

    fn groups_mut(&mut self) -> Vec<&mut ParamGroup> {
        let mut g = self.model.groups_mut();
        g.extend([&mut self.planes, &mut self.mlp]);
        g
    }
}

fn save_checkpoint(
    path: &std::path::Path,
    state: &State,
    step: u32,
    history: &[HistoryEntry],
    seconds: f64,
    bounds: &Bounds,
    config: &FitConfig,
) -> Result<(), FitError> {
    let groups = state.groups();
    let tensors: Vec<_> = groups.iter().flat_map(|g| g.to_tensors()).collect();
    let steps: HashMap<&str, u32> = groups.iter().map(|g| (g.name.as_str(), g.steps)).collect();
    checkpoint::save(
        path,
        "nonrigid",
        config,
        &tensors,
        &[
            ("step", value(step)),
            ("group_steps", value(steps)),
            ("seconds", value(seconds)),
            ("history", value(history)),
            ("bounds", value(bounds)),
        ],
    )
}

/// Restores the groups and returns (next step, history, seconds so far).
fn load_checkpoint(
    path: &std::path::Path,
    state: &mut State,
    bounds: &Bounds,
    config: &FitConfig,
) -> Result<(u32, Vec<HistoryEntry>, f64), FitError> {
    let c = Checkpoint::open(path, "nonrigid", config)?;
    let saved: Bounds = c.field("bounds")?;
    if &saved != bounds {
        return Err(c.error(
            "was fitted in another box: the canonical model or the motion changed since; start afresh without --resume".into(),
        ));
    }
    let steps: HashMap<String, u32> = c.field("group_steps")?;
    for g in state.groups_mut() {
        let s = *steps
            .get(&g.name)
            .ok_or_else(|| c.error(format!("no step count for {}", g.name)))?;
        let rows = g.rows();
        g.restore(&c.file, rows, s)?;
    }
    state.field.set_flat_planes(&state.planes.values);
    state.field.set_flat_mlp(&state.mlp.values);
    Ok((c.field("step")?, c.field("history")?, c.field("seconds")?))
}

/// Trains the field (and the canonical Gaussians) on every frame of `dataset`. With
/// `rig` the field refines the skeletal motion (`full` mode); without, it is the whole
/// motion (`nonrigid` mode). `object_radius` scales the position learning rate.
#[allow(clippy::too_many_arguments)]
pub fn run(
    dataset: &Dataset,
    canonical: &Gaussians,
    object_radius: f32,
    rig: Option<Rig>,
    config: &FitConfig,
    checkpoints: &Checkpointing,
    mut prior: Option<&mut (dyn skelgs_prior::Guidance + '_)>,
    progress: &mut dyn FnMut(&StepReport) -> ControlFlow<()>,
) -> Result<NonrigidResult, FitError> {
    let cfg = &config.nonrigid;
    let info = &dataset.info;
    let frames = info.frames;
    let reference = info.reference();
    let anchors = info.views_with_role(Role::Anchor);
    let per_step = (cfg.anchors_per_step as usize).min(anchors.len());
    let weight = 1.0 / (1 + per_step) as f32;
    let losses = cfg.losses();
    let inputs = crate::sds::dataset_inputs(info);
    let n = canonical.len();

    // The poses are frozen: every frame's kinematics once.
    let kin: Vec<FrameKinematics> = match &rig {
        Some(r) => (0..frames)
            .map(|f| r.motion.kinematics(r.skeleton, f))
            .collect(),
        None => Vec::new(),
    };
    let rig_kin = rig.as_ref().map(|r| (r, kin.as_slice()));
    let bounds = field_bounds(canonical, rig_kin, cfg.bounds_padding);
    let field_config = cfg.field(frames);
    let field_seed = rand::RngCore::next_u64(&mut stream(config.seed, PURPOSE_FIELD_INIT, 0));
    let field = Field::new(&field_config, field_seed);
    let mut state = State {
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
        field,
    };
    let checkpoint_path = checkpoints.dir.join(CHECKPOINT);
    let resumed = checkpoints.resume && checkpoint_path.exists();
    let (first, mut history, seconds_before) = if resumed {
        let r = load_checkpoint(&checkpoint_path, &mut state, &bounds, config)?;
        tracing::info!("resuming the non-rigid stage at step {}", r.0);
        r
    } else {
        (0, Vec::with_capacity(cfg.steps as usize), 0.0)
    };
    let mut last_good = resumed.then_some(first);

    let adam = Adam::default();
    let mut raster = Rasterizer::new();
    let mut targets = TargetCache::new(dataset, DEFAULT_BUDGET);
    let mut canon = Gaussians::new(canonical.sh_degree);
    let mut work = Gaussians::new(canonical.sh_degree);
    let mut before_field = Vec::with_capacity(3 * n);
    let mut grads = Gradients::default();
    let mut buf = LossBuffers {
        d_image: Vec::new(),
        d_alpha: Vec::new(),
    };
    let (mut d_canon_means, mut d_canon_quats) = (vec![0.0f32; 3 * n], vec![0.0f32; 4 * n]);
    // Gradients of the field, reused step after step.
    let mut field_grad = state.field.zero_grad();
    let start = Instant::now();

    for step in first..cfg.steps {
        let mut rng = stream(config.seed, PURPOSE_NONRIGID, step);
        let (frame, views) = draw_step(&mut rng, frames, reference, &anchors, per_step);
        let t = time_coordinate(frame, frames);

        // Forward: canonical → posed → offset by the field.
        state.model.write_gaussians(&mut canon);
        work.clone_from(&canon);
        if let Some(r) = &rig {
            kinematics::deform(
                &kin[frame],
                &canon.means,
                &canon.quats,
                r.skin,
                &mut work.means,
                &mut work.quats,
            );
        }
        before_field.clone_from(&work.means);
        let caches = apply::apply(
            &state.field,
            &bounds,
            t,
            &mut work.means,
            &mut work.quats,
            &mut work.log_scales,
        );

        grads.reset(&work);
        let sds = prior.as_deref_mut().map(|guidance| {
            SdsStep::dynamic(
                guidance,
                &config.prior,
                info,
                &inputs,
                frame,
                (step, cfg.steps),
                stream(config.seed, PURPOSE_NONRIGID_SDS, step),
            )
        });
        let (mut loss, ref_mse) = render_views(
            &mut raster,
            &work,
            &views,
            frame,
            &mut targets,
            &losses,
            weight,
            sds,
            &mut buf,
            &mut grads,
        )?;

        // Backward: field (planes, MLP, posed positions), then LBS to the canonical model.
        field_grad.clear();
        apply::apply_backward(
            &state.field,
            &bounds,
            t,
            &before_field,
            &caches,
            &mut grads.means,
            &grads.quats,
            &grads.log_scales,
            &mut field_grad,
        );
        if let Some(r) = &rig {
            d_canon_means.iter_mut().for_each(|v| *v = 0.0);
            d_canon_quats.iter_mut().for_each(|v| *v = 0.0);
            kinematics::deform_backward(
                &kin[frame],
                &canon.means,
                &canon.quats,
                r.skin,
                &grads.means,
                &grads.quats,
                &mut d_canon_means,
                &mut d_canon_quats,
            );
            grads.means.copy_from_slice(&d_canon_means);
            grads.quats.copy_from_slice(&d_canon_quats);
        }
        let hp = &state.field.planes;
        let reg = regularise::plane_tv(hp, cfg.lambda_plane_tv, &mut field_grad.planes)
            * cfg.lambda_plane_tv as f64
            + regularise::time_smoothness(hp, cfg.lambda_time_smoothness, &mut field_grad.planes)
                * cfg.lambda_time_smoothness as f64
            + regularise::time_l1(hp, cfg.lambda_time_l1, &mut field_grad.planes)
                * cfg.lambda_time_l1 as f64;
        loss += reg;

        state.model.zero_grad();
        state.model.accumulate(&grads);
        field_grad.write_flat_planes(&mut state.planes.grad);
        field_grad.write_flat_mlp(&mut state.mlp.grad);
        let bad = if !loss.is_finite() {
            Some(format!("the loss ({loss})"))
        } else if let Some((name, i)) = state.model.first_non_finite_grad() {
            Some(format!("the gradient of {name} of Gaussian {i}"))
        } else {
            [&state.planes, &state.mlp].into_iter().find_map(|g| {
                g.first_non_finite_grad()
                    .map(|i| format!("the gradient of {}[{i}]", g.name))
            })
        };
        if let Some(what) = bad {
            return Err(FitError::NonFinite {
                step,
                what,
                checkpoint: checkpoint::left_behind(
                    last_good,
                    &checkpoint_path,
                    "No non-rigid checkpoint was written yet; the rigid asset is untouched.",
                ),
            });
        }
        for g in state.groups_mut() {
            g.adam_step(&adam, step);
        }
        state.field.set_flat_planes(&state.planes.values);
        state.field.set_flat_mlp(&state.mlp.values);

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
                &state,
                done,
                &history,
                seconds,
                &bounds,
                config,
            )?;
            last_good = Some(done);
        }
        let report = StepReport {
            step: done,
            steps: cfg.steps,
            loss,
            psnr_reference: entry.psnr,
            gaussians: n,
        };
        if progress(&report).is_break() {
            return Err(FitError::Interrupted {
                step: done,
                checkpoint: last_good,
            });
        }
    }
    Ok(NonrigidResult {
        canonical: state.model.gaussians(),
        deformation: Deformation {
            config: field_config,
            bounds,
            frames,
            input: if rig.is_some() {
                FieldInput::Posed
            } else {
                FieldInput::Canonical
            },
            field: state.field,
        },
        history,
        seconds: seconds_before + start.elapsed().as_secs_f64(),
    })
}

/// Stores the stage: the refined canonical model, `deform.safetensors`, and the stage in
/// `asset.json`.
pub fn store(asset: &mut Asset, result: &NonrigidResult) -> Result<(), FitError> {
    let d = &result.deformation;
    skelgs_core::ply::write_ply(&asset.dir.join(CANONICAL), &result.canonical)?;
    d.save(&asset.dir.join(DEFORM))?;
    asset.canonical = result.canonical.clone();
    let n = result.canonical.len();
    let last = result.history.last().copied();
    let man = &mut asset.manifest;
    man.statistics.nonrigid = Some(StageStatistics {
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
    man.loss_history.nonrigid = Some(result.history.clone());
    man.deformation = Some(DeformationInfo {
        file: DEFORM.into(),
        input: d.input,
        parameters: d.field.parameter_count(),
        memory_mib: d.field.memory_mib(),
        time_resolution: d.config.hexplane.time_resolution,
    });
    man.stages.retain(|s| s != "nonrigid");
    man.stages.push("nonrigid".into());
    man.save(&asset.dir)
}
