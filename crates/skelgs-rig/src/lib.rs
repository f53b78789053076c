//! From canonical Gaussians to a rig (paper §3.1 "Skeleton Generation", §3.2 "Skeletal
//! Skinning Weights"): the density [`grid`] and the solid it encloses, the [`surface`]
//! mesh, [`joints`] on the medial axis, the kinematic [`tree`], [`skinning`] weights,
//! and [`skeleton`] import and export; then [`kinematics`] (FK + LBS) and the
//! [`motion`] it plays, with its edits.

pub mod align;
pub mod bvh;
pub mod extract;
pub mod gltf_export;
pub mod gltf_io;
pub mod grid;
pub mod joints;
pub mod kinematics;
pub mod motion;
pub mod motion_import;
pub mod skeleton;
pub mod skinning;
pub mod surface;
pub mod tree;

/// Errors of building or importing a rig, naming the source.
#[derive(Debug, thiserror::Error)]
pub enum RigError {
    #[error(transparent)]
    Core(#[from] skelgs_core::CoreError),
    #[error("{origin}: {message}")]
    Invalid { origin: String, message: String },
}
