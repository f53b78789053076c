//! Training for skelgs: parameter groups and Adam ([`optim`]), the trainable Gaussian
//! cloud ([`model`]), adaptive density control ([`densify`]), configuration
//! ([`config`]), the stages (the static one in [`stage_static`]), checkpoints and the
//! asset folder ([`asset`]), and evaluation ([`eval`]).

pub mod asset;
pub mod asset_check;
pub mod checkpoint;
pub mod config;
pub mod deformation;
pub mod densify;
pub mod eval;
pub mod model;
pub mod optim;
pub mod rigging;
pub mod sds;
pub mod stage_nonrigid;
pub mod stage_rigid;
pub mod stage_static;
pub mod targets;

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
