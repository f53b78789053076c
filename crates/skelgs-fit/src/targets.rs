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

/// The views of one training step of a dynamic stage: a random frame, its reference view
/// and `per_step` distinct random anchors.
pub(crate) fn draw_step(
    rng: &mut impl rand::Rng,
    frames: usize,
    reference: usize,
    anchors: &[usize],
    per_step: usize,
) -> (usize, Vec<usize>) {
    let frame = rng.random_range(0..frames);
    let mut views = vec![reference];
    views.extend(
        rand::seq::index::sample(rng, anchors.len(), per_step.min(anchors.len()))
            .into_iter()
            .map(|i| anchors[i]),
    );
    (frame, views)
}

/// Renders `g` from `views` (the reference first, as [`draw_step`] gives them) at
/// `frame`, adding each view's loss gradient into `grads`, then, with a prior, the
/// step's SDS views; returns the weighted loss and the reference view's RGB MSE.
#[allow(clippy::too_many_arguments)]
pub(crate) fn render_views(
    raster: &mut skelgs_render::Rasterizer,
    g: &skelgs_core::Gaussians,
    views: &[usize],
    frame: usize,
    targets: &mut TargetCache,
    losses: &crate::config::Losses,
    weight: f32,
    sds: Option<crate::sds::SdsStep>,
    buf: &mut crate::stage_static::LossBuffers,
    grads: &mut skelgs_render::Gradients,
) -> Result<(f64, f64), FitError> {
    let info = &targets.dataset.info;
    let (mut loss, mut ref_mse) = (0.0f64, 0.0f64);
    for (i, &v) in views.iter().enumerate() {
        let target = targets.get(v, frame)?;
        let out = raster.forward(g, &info.views[v].camera, info.background);
        let (l, rgb_mse) =
            crate::stage_static::view_loss(losses, &out.image, &out.alpha, &target, weight, buf);
        loss += weight as f64 * l;
        if i == 0 {
            ref_mse = rgb_mse;
        }
        raster.backward(g, &buf.d_image, &buf.d_alpha, grads);
    }
    if let Some(mut sds) = sds {
        loss += sds.add_dataset_views(targets, raster, g, buf, grads)?;
    }
    Ok((loss, ref_mse))
}

/// Decoded frames by (view, frame), up to a byte budget.
pub struct TargetCache<'a> {
    dataset: &'a Dataset,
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
