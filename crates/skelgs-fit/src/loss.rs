//! The loss of a view: its weighted photometric and mask terms and their gradient.

use skelgs_core::dataset::Target;
use skelgs_render::loss::{dssim, l1, mse};

use crate::config::{Losses, RgbLoss};

/// A view's image and mask gradients, reused across views and steps.
#[derive(Default)]
pub struct LossBuffers {
    pub d_image: Vec<f32>,
    pub d_alpha: Vec<f32>,
}

/// `λ_rgb · L_rgb + λ_mask · L_mask` of one view, each term averaged over its pixels, with
/// `weight` on the gradient. Returns (weighted loss, RGB MSE).
pub fn view_loss(
    cfg: &Losses,
    image: &[f32],
    alpha: &[f32],
    target: &Target,
    weight: f32,
    buf: &mut LossBuffers,
) -> (f64, f64) {
    let (w, h) = (target.width as usize, target.height as usize);
    buf.d_image.clear();
    buf.d_image.resize(image.len(), 0.0);
    buf.d_alpha.clear();
    buf.d_alpha.resize(alpha.len(), 0.0);
    let rgb_mse;
    let rgb_term = match cfg.rgb_loss {
        RgbLoss::L2 => {
            rgb_mse = mse(
                image,
                &target.rgb,
                weight * cfg.lambda_rgb,
                Some(&mut buf.d_image),
            );
            rgb_mse
        }
        RgbLoss::L1Dssim => {
            let k = cfg.lambda_dssim;
            rgb_mse = mse(image, &target.rgb, 0.0, None);
            (1.0 - k as f64)
                * l1(
                    image,
                    &target.rgb,
                    weight * cfg.lambda_rgb * (1.0 - k),
                    Some(&mut buf.d_image),
                )
                + k as f64
                    * dssim(
                        image,
                        &target.rgb,
                        w,
                        h,
                        3,
                        weight * cfg.lambda_rgb * k,
                        Some(&mut buf.d_image),
                    )
        }
    };
    let mask_term = mse(
        alpha,
        &target.alpha,
        weight * cfg.lambda_mask,
        Some(&mut buf.d_alpha),
    );
    (
        cfg.lambda_rgb as f64 * rgb_term + cfg.lambda_mask as f64 * mask_term,
        rgb_mse,
    )
}
