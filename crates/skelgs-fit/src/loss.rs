//! The loss of a view: its weighted photometric and mask terms and their gradient.

use skelgs_core::dataset::Target;
use skelgs_render::loss::{coarse_mse, dssim, l1, mse};

use crate::config::{Losses, RgbLoss};

/// A view's image and mask gradients, reused across views and steps.
#[derive(Default)]
pub struct LossBuffers {
    pub d_image: Vec<f32>,
    pub d_alpha: Vec<f32>,
    /// The coarse mask term's alphas above the floor (rendered, target) and its
    /// gradient on the rendered one, kept between calls.
    lifted: Vec<f32>,
    lifted_target: Vec<f32>,
    d_lifted: Vec<f32>,
}

/// The coarse mask term sees alpha above this only (measured: without it the haze
/// of the quick preset's static model cost `cesium_man` 0.05 IoU; docs/design.md).
pub const COARSE_ALPHA_FLOOR: f32 = 0.2;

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
    let coarse_term = if cfg.lambda_mask_coarse > 0.0 {
        // Cells of about σ/2 pixels keep the blur short (about 13 taps) at any size.
        let sigma = cfg.mask_coarse_blur * h as f32;
        let cell = ((sigma / 2.0) as usize).max(1);
        // Alpha above the floor only, rescaled to [0, 1]: a faint haze of low-opacity
        // Gaussians, which the per-pixel terms tolerate, would add up under the blur
        // to mass the target lacks, and the term would pull the limbs carrying it.
        let lift = |a: &f32| ((a - COARSE_ALPHA_FLOOR) / (1.0 - COARSE_ALPHA_FLOOR)).max(0.0);
        buf.lifted.clear();
        buf.lifted.extend(alpha.iter().map(lift));
        buf.lifted_target.clear();
        buf.lifted_target.extend(target.alpha.iter().map(lift));
        buf.d_lifted.clear();
        buf.d_lifted.resize(alpha.len(), 0.0);
        let term = coarse_mse(
            &buf.lifted,
            &buf.lifted_target,
            w,
            h,
            cell,
            sigma / cell as f32,
            weight * cfg.lambda_mask_coarse,
            Some(&mut buf.d_lifted),
        );
        for ((d, g), a) in buf.d_alpha.iter_mut().zip(&buf.d_lifted).zip(alpha) {
            if *a > COARSE_ALPHA_FLOOR {
                *d += g / (1.0 - COARSE_ALPHA_FLOOR);
            }
        }
        term
    } else {
        0.0
    };
    (
        cfg.lambda_rgb as f64 * rgb_term
            + cfg.lambda_mask as f64 * mask_term
            + cfg.lambda_mask_coarse as f64 * coarse_term,
        rgb_mse,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The view loss with every mask term on: its gradient on the mask is the finite
    /// difference of `weight ×` its value (float32 render, float64 sums; tolerance 2e-3
    /// of the largest gradient).
    #[test]
    fn the_mask_gradient_of_a_view_loss_matches_finite_differences() {
        let (w, h) = (9usize, 7usize);
        let target = Target {
            width: w as u32,
            height: h as u32,
            rgb: (0..3 * w * h).map(|i| (i % 5) as f32 / 4.0).collect(),
            alpha: (0..w * h).map(|i| ((i % w) > 5) as u32 as f32).collect(),
        };
        let image: Vec<f32> = (0..3 * w * h).map(|i| (i % 7) as f32 / 6.0).collect();
        let alpha: Vec<f32> = (0..w * h).map(|i| ((i * 29) % 13) as f32 / 12.0).collect();
        let cfg = Losses {
            lambda_mask_coarse: 2e3,
            mask_coarse_blur: 0.3,
            ..Losses::PAPER
        };
        let weight = 0.5;
        let mut buf = LossBuffers::default();
        view_loss(&cfg, &image, &alpha, &target, weight, &mut buf);
        let analytic = buf.d_alpha.clone();
        let largest = analytic.iter().fold(0.0f32, |m, g| m.max(g.abs()));
        let eps = 1e-3f32;
        for i in 0..alpha.len() {
            let mut a = alpha.clone();
            a[i] += eps;
            let up = view_loss(&cfg, &image, &a, &target, weight, &mut buf).0;
            a[i] -= 2.0 * eps;
            let down = view_loss(&cfg, &image, &a, &target, weight, &mut buf).0;
            let numeric = weight as f64 * (up - down) / (2.0 * eps as f64);
            assert!(
                (numeric - analytic[i] as f64).abs() < 2e-3 * largest as f64,
                "pixel {i}: {} vs {numeric}",
                analytic[i]
            );
        }
        // The coarse term is there: without it the gradient differs.
        let plain = Losses {
            lambda_mask_coarse: 0.0,
            ..cfg
        };
        view_loss(&plain, &image, &alpha, &target, weight, &mut buf);
        assert!(buf
            .d_alpha
            .iter()
            .zip(&analytic)
            .any(|(a, b)| (a - b).abs() > 1e-2 * largest));
    }
}
