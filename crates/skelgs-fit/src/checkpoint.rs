//! Stage checkpoints: tensors plus a JSON-valued metadata header in one safetensors
//! file, written atomically. Opening one checks the format, the stage and that the
//! configuration is the one the run was started with.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::Serialize;
use skelgs_core::tensors::{self, NamedTensor, TensorFile};

use crate::config::FitConfig;
use crate::FitError;

const FORMAT: &str = "skelgs-checkpoint/1";

/// Writes `tensors` and the metadata `fields` (each serialised as JSON) for `stage`.
pub fn save(
    path: &Path,
    stage: &str,
    config: &FitConfig,
    tensors: &[NamedTensor],
    fields: &[(&str, serde_json::Value)],
) -> Result<(), FitError> {
    let mut meta: HashMap<String, String> = fields
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    meta.insert("format".into(), FORMAT.into());
    meta.insert("stage".into(), stage.into());
    meta.insert(
        "config".into(),
        serde_json::to_string(config).expect("serialisable"),
    );
    tensors::write_with_metadata(path, tensors, Some(meta))?;
    Ok(())
}

/// An opened checkpoint.
pub struct Checkpoint {
    pub file: TensorFile,
    path: PathBuf,
    meta: HashMap<String, String>,
}

impl Checkpoint {
    /// Opens the checkpoint of `stage`, refusing another stage, version or configuration.
    pub fn open(path: &Path, stage: &str, config: &FitConfig) -> Result<Checkpoint, FitError> {
        let file = TensorFile::open(path)?;
        let meta = file.metadata();
        let c = Checkpoint {
            file,
            path: path.to_path_buf(),
            meta,
        };
        if c.raw("format")? != FORMAT || c.raw("stage")? != stage {
            return Err(c.error(format!("not a {stage}-stage checkpoint of this version")));
        }
        let saved: FitConfig =
            serde_json::from_str(&c.raw("config")?).map_err(|e| c.error(format!("config: {e}")))?;
        if &saved != config {
            return Err(c.error(
                "was written with another configuration; resume with the same --preset/--config, or start afresh without --resume".into(),
            ));
        }
        Ok(c)
    }

    /// An error about this checkpoint.
    pub fn error(&self, message: String) -> FitError {
        FitError::Asset {
            path: self.path.clone(),
            message,
        }
    }

    fn raw(&self, key: &str) -> Result<String, FitError> {
        self.meta
            .get(key)
            .cloned()
            .ok_or_else(|| self.error(format!("checkpoint metadata has no \"{key}\"")))
    }

    /// The metadata field `key`, parsed from its JSON.
    pub fn field<T: DeserializeOwned>(&self, key: &str) -> Result<T, FitError> {
        serde_json::from_str(&self.raw(key)?).map_err(|e| self.error(format!("{key}: {e}")))
    }
}

/// What a stopped stage leaves: its last good checkpoint, or `none` when it has written
/// none yet (for the message of a stop).
pub fn left_behind(last_good: Option<u32>, path: &Path, none: &str) -> String {
    match last_good {
        Some(s) => format!(
            "The last good checkpoint (step {s}) is kept at {}.",
            path.display()
        ),
        None => none.to_string(),
    }
}

/// A metadata value.
pub fn value(v: impl Serialize) -> serde_json::Value {
    serde_json::to_value(v).expect("serialisable")
}
