//! Procedural rigged subjects and an independent triangle renderer: skelgs's own test
//! data, with skeletons and motion known exactly.
//!
//! A subject is a [`Skeleton`], a [`SkinnedMesh`] of capsules and ellipsoids around its
//! bones with a colourful solid-texture pattern, and a procedural animation.
//! [`dataset::synthesize`] renders it with [`raster`] from the dataset views of
//! `docs/formats.md` ("Datasets") and writes the images and `ground_truth.json`.

pub mod dataset;
pub mod mesh;
pub mod pattern;
pub mod raster;
pub mod skeleton;
pub mod subjects;

pub use mesh::{Mesh, SkinnedMesh};
pub use skeleton::{Pose, Skeleton};
