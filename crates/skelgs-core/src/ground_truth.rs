//! `ground_truth.json` (`docs/formats.md`, "Ground truth"): the true skeleton
//! and its per-frame joint positions, for measuring how well a fit recovers them.

use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::error::{CoreError, Result};
use crate::io;

/// The `format` string of the ground-truth file.
pub const GROUND_TRUTH_FORMAT: &str = "skelgs-groundtruth/1";
/// Its file name, beside `dataset.json`.
pub const GROUND_TRUTH: &str = "ground_truth.json";

/// The true skeleton in its bind pose.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GroundTruthJoints {
    pub names: Vec<String>,
    /// Parent index per joint, −1 for a root; parents come before their children.
    pub parents: Vec<i32>,
    pub rest_positions: Vec<[f32; 3]>,
}

/// The ground truth of a dataset whose motion is known.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GroundTruth {
    pub format: String,
    pub frames: usize,
    pub joints: GroundTruthJoints,
    /// `positions[frame][joint]`: world position of the joint's pivot.
    pub positions: Vec<Vec<[f32; 3]>>,
    /// Informative keys (source asset, sampling, normalisation, render checks).
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

impl GroundTruth {
    /// Checks the format string and that every array agrees with the joint and frame counts.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.format != GROUND_TRUTH_FORMAT {
            return Err(format!(
                "format is \"{}\", expected \"{GROUND_TRUTH_FORMAT}\"",
                self.format
            ));
        }
        use crate::limits::{MAX_FRAMES, MAX_JOINTS};
        if self.frames > MAX_FRAMES {
            return Err(format!(
                "frames = {} is above {}",
                self.frames,
                crate::limit_text!(MAX_FRAMES)
            ));
        }
        let j = &self.joints;
        let n = j.names.len();
        if n == 0 {
            return Err("joints.names is empty".into());
        }
        if n > MAX_JOINTS {
            return Err(format!(
                "joints.names has {n} joints, more than {}",
                crate::limit_text!(MAX_JOINTS)
            ));
        }
        if j.parents.len() != n || j.rest_positions.len() != n {
            return Err(format!(
                "joints has {n} names, {} parents and {} rest positions",
                j.parents.len(),
                j.rest_positions.len()
            ));
        }
        for (i, &p) in j.parents.iter().enumerate() {
            if p < -1 || p >= i as i32 {
                return Err(format!(
                    "joint {i} (\"{}\") has parent {p}: parents must be −1 or an earlier joint",
                    j.names[i]
                ));
            }
        }
        if self.positions.len() != self.frames {
            return Err(format!(
                "positions has {} frames, but frames = {}",
                self.positions.len(),
                self.frames
            ));
        }
        if let Some((k, row)) = self
            .positions
            .iter()
            .enumerate()
            .find(|(_, row)| row.len() != n)
        {
            return Err(format!(
                "positions[{k}] has {} joints, expected {n}",
                row.len()
            ));
        }
        let finite = |p: &[f32; 3]| p.iter().all(|v| v.is_finite());
        if !j.rest_positions.iter().all(finite) || !self.positions.iter().flatten().all(finite) {
            return Err("a joint position is not finite".into());
        }
        Ok(())
    }

    /// Reads and validates a ground-truth file.
    pub fn load(path: &Path) -> Result<GroundTruth> {
        let bytes = io::read_file_limited(path, crate::limits::MAX_JSON_BYTES)?;
        let json = |error| CoreError::Json {
            path: path.into(),
            error,
        };
        let value = crate::json::parse(&bytes).map_err(json)?;
        let gt: GroundTruth = serde_json::from_value(value).map_err(json)?;
        gt.validate().map_err(|message| CoreError::Dataset {
            path: path.into(),
            message,
        })?;
        Ok(gt)
    }

    /// The JSON text.
    pub fn to_json_string(&self) -> String {
        serde_json::to_string_pretty(self).expect("serialisable")
    }
}
