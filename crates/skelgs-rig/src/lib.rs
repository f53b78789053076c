//! From canonical Gaussians to a rig (paper §3.1 "Skeleton Generation", §3.2 "Skeletal
//! Skinning Weights"): the density [`grid`] and the solid it encloses, the [`surface`]
//! mesh, [`joints`] on the medial axis, the kinematic [`tree`], [`skinning`] weights,
//! and [`skeleton`] import and export.

pub mod grid;
pub mod surface;
