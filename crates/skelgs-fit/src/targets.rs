//! Training targets decoded once and kept while they fit a memory budget, so stages that
//! revisit frames do not decode the same PNG every step; beyond the budget frames are
//! decoded on demand, so a long clip never has to fit in memory.

use std::collections::HashMap;
use std::sync::Arc;

use skelgs_core::dataset::{Dataset, Target};

use crate::FitError;

/// Decoded training frames a stage keeps in memory (bytes); a 32-frame, 7-view clip at
/// 256² fits.
pub const DEFAULT_BUDGET: usize = 512 << 20;

/// Decoded frames by (view, frame), up to a byte budget.
pub struct TargetCache<'a> {
    pub(crate) dataset: &'a Dataset,
    cached: HashMap<(usize, usize), Arc<Target>>,
    bytes: usize,
    budget: usize,
}

impl<'a> TargetCache<'a> {
    pub fn new(dataset: &'a Dataset, budget_bytes: usize) -> TargetCache<'a> {
        TargetCache {
            dataset,
            cached: HashMap::new(),
            bytes: 0,
            budget: budget_bytes,
        }
    }

    /// The target of `view` at `frame`.
    pub fn get(&mut self, view: usize, frame: usize) -> Result<Arc<Target>, FitError> {
        if let Some(t) = self.cached.get(&(view, frame)) {
            return Ok(t.clone());
        }
        let t = Arc::new(self.dataset.load(view, frame)?);
        let size = 4 * (t.rgb.len() + t.alpha.len());
        if self.bytes + size <= self.budget {
            self.bytes += size;
            self.cached.insert((view, frame), t.clone());
        }
        Ok(t)
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.bytes
    }
}
