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

/// Version 2: every group's step count by name (`group_steps`), the loss weights in
/// their own table of the configuration.
const FORMAT: &str = "skelgs-checkpoint/2";

/// The checkpoint file of stage `name` inside the asset folder.
pub fn checkpoint_file(name: &str) -> String {
    format!("checkpoint_{name}.safetensors")
}

/// The checkpoint path of stage `name` in the asset folder `dir`.
pub fn checkpoint_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(checkpoint_file(name))
}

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
        let saved: FitConfig = serde_json::from_str::<serde_json::Value>(&c.raw("config")?)
            .map_err(|e| e.to_string())
            .and_then(|v| FitConfig::from_json(v).map_err(|e| e.to_string()))
            .map_err(|e| c.error(format!("config: {e}")))?;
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

/// A metadata value.
pub fn value(v: impl Serialize) -> serde_json::Value {
    serde_json::to_value(v).expect("serialisable")
}
