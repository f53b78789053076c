//! The non-rigid deformation field of skelgs (paper §3.3): [`hexplane`] features of a
//! space-time point and the [`field`] that decodes them into small offsets of position,
//! rotation and scale, each with its hand-written backward, and the [`regularise`]rs.

// Dense-layer and plane indices read best as in the formulas.
#![allow(clippy::needless_range_loop)]

pub mod apply;
pub mod field;
pub mod hexplane;
pub mod regularise;
