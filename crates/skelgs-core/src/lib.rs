//! Core types shared by every stage of skelgs: cameras (`docs/formats.md`, "Cameras"),
//! the Gaussian cloud as a structure of arrays, standard 3DGS PLY files, images and
//! atomic file output; datasets and their ground truth.

pub mod camera;
pub mod canvas;
pub mod dataset;
pub mod error;
pub mod gaussians;
pub mod ground_truth;
pub mod image_io;
pub mod io;
pub mod json;
pub mod limits;
pub mod linalg;
pub mod ply;
pub mod scene;
pub mod simd;
pub mod tensors;

pub use camera::{Camera, Orbit};
pub use dataset::{Dataset, DatasetInfo, Role, View};
pub use error::{CoreError, Result};
pub use gaussians::Gaussians;
