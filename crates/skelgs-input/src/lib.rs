//! What a user brings to skelgs, made ready for `skelgs prepare`:
//!
//! - [`clip`]: the frames of a folder (PNG/JPEG, natural order), an animated GIF or a
//!   video (through the `ffmpeg` program), selected by time, rate and count;
//! - [`mask`]: object masks cleaned over the whole clip, and the estimate for plain
//!   backgrounds;
//! - [`isnet`]: the ISNet segmentation network, read from the user's own copy of the
//!   `@imgly/background-removal-data` package and run by [`graph`] on an ONNX model
//!   read by [`onnx`];
//! - [`grid`]: Zero123++'s 3×2 grids of six views, split into anchor views;
//! - [`crop`]: one square crop around the object over the whole clip.

pub mod clip;
pub mod crop;
pub mod graph;
pub mod grid;
pub mod isnet;
pub mod mask;
pub mod masking;
pub mod onnx;

use std::path::{Path, PathBuf};

/// An input that cannot be used: the file (or folder) and what is wrong with it.
#[derive(Debug, thiserror::Error)]
#[error("{}: {message}", path.display())]
pub struct InputError {
    pub path: PathBuf,
    pub message: String,
}

impl InputError {
    pub fn new(path: &Path, message: impl Into<String>) -> InputError {
        InputError {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }

    pub fn io(path: &Path, e: std::io::Error) -> InputError {
        InputError::new(path, e.to_string())
    }
}

/// A number as a message shows it: `1e-30` rather than thirty decimals.
pub(crate) fn number_text(v: f32) -> String {
    if v != 0.0 && v.is_finite() && !(1e-4..1e7).contains(&v.abs()) {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}
