//! Training for skelgs, in the order a fit uses it:
//!
//! - [`config`]: what a fit is configured by (presets, TOML, validation);
//! - [`pipeline`]: the stages of each motion model, run in order on an asset folder,
//!   with which stage makes which later ones stale; [`stage_id`] names them;
//! - [`trainer`]: the one loop every training stage runs in (resume, the non-finite
//!   guard, history, checkpoints, progress, interruption), over a [`trainer::Stage`];
//! - the stages: [`stage_static`] (the canonical Gaussians of one frame, with
//!   [`densify`]), [`rigging`] (skeleton and skinning weights), [`stage_rigid`] (the
//!   joint poses of every frame) and [`stage_nonrigid`] (the HexPlane field on top);
//! - what the stages share: [`model`] (the trainable Gaussians), [`optim`] (parameter
//!   groups, Adam, schedules), [`rng`] (the random streams), [`loss`] (a view's loss),
//!   [`views`] (a dynamic step's views and their loss), [`targets`] (decoded frames),
//!   [`sds`] (score distillation from a prior), [`shape_prior`] (the inflated
//!   silhouette's pseudo views, for a reference view alone), [`checkpoint`] (the file
//!   format);
//! - the result: [`asset`] (the asset folder, its manifest and its animator),
//!   [`asset_check`], [`deformation`] (the stored field), [`plot`] (loss curves) and
//!   [`eval`] (scores on held-out views).

pub mod asset;
pub mod asset_check;
pub mod checkpoint;
pub mod config;
pub mod deformation;
pub mod densify;
pub mod edited;
pub mod eval;
pub mod export;
pub mod loss;
pub mod model;
pub mod motion_accuracy;
pub mod optim;
pub mod pipeline;
pub mod plot;
pub mod rigging;
pub mod rng;
pub mod sds;
pub mod shape_prior;
pub mod skin_refine;
pub mod stage_id;
pub mod stage_nonrigid;
pub mod stage_rigid;
pub mod stage_static;
pub mod targets;
pub mod trainer;
pub mod views;

use std::path::PathBuf;

/// Errors of a fit, each naming what is wrong.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    #[error(transparent)]
    Core(#[from] skelgs_core::CoreError),
    #[error(transparent)]
    Rig(#[from] skelgs_rig::RigError),
    #[error("the diffusion prior: {0}")]
    Prior(String),
    #[error("config {key}: {message}")]
    Config { key: String, message: String },
    #[error("{path}: {message}")]
    Asset { path: PathBuf, message: String },
    #[error("{dir} is not a valid dataset:\n{report}")]
    InvalidDataset { dir: PathBuf, report: String },
    #[error("stopped after step {step}; {}", match checkpoint {
        Some(s) => format!("--resume continues from the checkpoint of step {s}"),
        None => "no checkpoint was written yet".to_string(),
    })]
    Interrupted { step: u32, checkpoint: Option<u32> },
    #[error("step {step}: {what} is not finite; stopped. {checkpoint}")]
    NonFinite {
        step: u32,
        what: String,
        checkpoint: String,
    },
}
