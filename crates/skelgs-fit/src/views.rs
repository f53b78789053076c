//! The views of a dynamic stage's step: which frame and views it draws, and their loss
//! summed over the views (and the step's SDS views, with a prior).

use skelgs_core::Gaussians;
use skelgs_render::{Gradients, Rasterizer};

use crate::config::Losses;
use crate::loss::{view_loss, LossBuffers};
use crate::sds::SdsStep;
use crate::targets::TargetCache;
use crate::FitError;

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
    (frame, draw_views(rng, reference, anchors, per_step))
}

/// The reference view and `per_step` distinct random anchors.
pub(crate) fn draw_views(
    rng: &mut impl rand::Rng,
    reference: usize,
    anchors: &[usize],
    per_step: usize,
) -> Vec<usize> {
    let mut views = vec![reference];
    views.extend(
        rand::seq::index::sample(rng, anchors.len(), per_step.min(anchors.len()))
            .into_iter()
            .map(|i| anchors[i]),
    );
    views
}

/// Renders `g` from `views` (the reference first, as [`draw_step`] gives
/// them) at `frame`, adding each view's loss gradient into `grads`, then, with a prior,
/// the step's SDS views; returns the weighted loss and the reference view's RGB MSE.
#[allow(clippy::too_many_arguments)]
pub(crate) fn render_views(
    raster: &mut Rasterizer,
    g: &Gaussians,
    views: &[usize],
    frame: usize,
    targets: &mut TargetCache,
    losses: &Losses,
    weight: f32,
    sds: Option<SdsStep>,
    buf: &mut LossBuffers,
    grads: &mut Gradients,
) -> Result<(f64, f64), FitError> {
    let info = &targets.dataset.info;
    let (mut loss, mut ref_mse) = (0.0f64, 0.0f64);
    for (i, &v) in views.iter().enumerate() {
        let target = targets.get(v, frame)?;
        let out = raster.forward(g, &info.views[v].camera, info.background);
        let (l, rgb_mse) = view_loss(losses, &out.image, &out.alpha, &target, weight, buf);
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
