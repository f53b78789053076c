//! The error type of skelgs-core: every variant names the file or the field that is wrong.

use std::path::PathBuf;

/// Errors of reading, validating and writing the core types.
///
/// The messages of `Io` and `Json` hold the underlying error's text, so it is not also
/// their `source()`: an error chain printed whole (`{:#}`) would say it twice
/// ("Is a directory (os error 21): Is a directory (os error 21)").
#[derive(Debug, thiserror::Error)]
pub enum CoreError {
    #[error("{path}: {error}")]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{path}: invalid JSON: {error}")]
    Json {
        path: PathBuf,
        error: serde_json::Error,
    },
    #[error("{path}: {message}")]
    Ply { path: PathBuf, message: String },
    #[error("invalid camera{}: {message}", context_suffix(.context))]
    Camera { context: String, message: String },
    #[error("invalid Gaussians: {0}")]
    Gaussians(String),
    #[error("{path}: {message}")]
    Tensors { path: PathBuf, message: String },
    #[error("{path}: {message}")]
    Dataset { path: PathBuf, message: String },
    #[error("{path}: image error: {message}")]
    Image { path: PathBuf, message: String },
}

fn context_suffix(context: &str) -> String {
    if context.is_empty() {
        String::new()
    } else {
        format!(" ({context})")
    }
}

pub type Result<T, E = CoreError> = std::result::Result<T, E>;

impl CoreError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        CoreError::Io {
            path: path.into(),
            error: source,
        }
    }
}
