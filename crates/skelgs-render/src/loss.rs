//! Image losses with their gradients, and the metrics that evaluation reports. Each loss
//! returns its value and adds `weight · dloss/dpred` into a gradient buffer, so a stage
//! sums weighted terms into one `d_image` / `d_alpha` per view.

pub use crate::ssim::ssim;

/// Mean squared error `mean((p − t)²)`; adds `weight · 2 (p − t) / n` into `grad`.
pub fn mse(pred: &[f32], target: &[f32], weight: f32, grad: Option<&mut [f32]>) -> f64 {
    assert_eq!(pred.len(), target.len(), "mse: sizes differ");
    let n = pred.len().max(1) as f64;
    let sum: f64 = pred
        .iter()
        .zip(target)
        .map(|(p, t)| ((p - t) as f64).powi(2))
        .sum();
    if let Some(g) = grad {
        let k = (2.0 * weight as f64 / n) as f32;
        for ((g, p), t) in g.iter_mut().zip(pred).zip(target) {
            *g += k * (p - t);
        }
    }
    sum / n
}

/// Mean absolute error `mean|p − t|`; adds `weight · sign(p − t) / n` (0 at equality).
pub fn l1(pred: &[f32], target: &[f32], weight: f32, grad: Option<&mut [f32]>) -> f64 {
    assert_eq!(pred.len(), target.len(), "l1: sizes differ");
    let n = pred.len().max(1) as f64;
    let sum: f64 = pred
        .iter()
        .zip(target)
        .map(|(p, t)| (p - t).abs() as f64)
        .sum();
    if let Some(g) = grad {
        let k = (weight as f64 / n) as f32;
        for ((g, p), t) in g.iter_mut().zip(pred).zip(target) {
            let d = p - t;
            if d != 0.0 {
                *g += k * d.signum();
            }
        }
    }
    sum / n
}

/// `1 − SSIM` of `[H, W, C]` images; adds `weight · d(1 − SSIM)/dpred`.
pub fn dssim(
    pred: &[f32],
    target: &[f32],
    width: usize,
    height: usize,
    channels: usize,
    weight: f32,
    grad: Option<&mut [f32]>,
) -> f64 {
    1.0 - ssim(
        pred,
        target,
        width,
        height,
        channels,
        grad.map(|g| (g, weight)),
    )
}

/// Peak signal-to-noise ratio in dB for data in [0, 1], from a mean squared error.
pub fn psnr(mse: f64) -> f64 {
    -10.0 * mse.max(1e-12).log10()
}

/// Intersection over union of two masks thresholded at 0.5 (1 when both are empty).
pub fn mask_iou(pred: &[f32], target: &[f32]) -> f64 {
    assert_eq!(pred.len(), target.len(), "mask_iou: sizes differ");
    let (mut inter, mut union) = (0usize, 0usize);
    for (p, t) in pred.iter().zip(target) {
        let (a, b) = (*p > 0.5, *t > 0.5);
        inter += (a && b) as usize;
        union += (a || b) as usize;
    }
    if union == 0 {
        1.0
    } else {
        inter as f64 / union as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fd_check(f: impl Fn(&[f32], Option<&mut [f32]>) -> f64, pred: &[f32]) {
        let mut g = vec![0.0; pred.len()];
        f(pred, Some(&mut g));
        for i in 0..pred.len() {
            let mut p = pred.to_vec();
            p[i] = pred[i] + 1e-3;
            let (hi, up) = (p[i], f(&p, None));
            p[i] = pred[i] - 1e-3;
            let (lo, down) = (p[i], f(&p, None));
            let numeric = (up - down) / (hi - lo) as f64;
            assert!(
                (numeric - g[i] as f64).abs() < 1e-5,
                "{i}: {} vs {numeric}",
                g[i]
            );
        }
    }

    #[test]
    fn mse_and_l1_backward_match_finite_differences() {
        let pred = [0.1f32, 0.7, 0.35, 0.9, 0.2];
        let target = [0.3f32, 0.2, 0.3, 0.95, 0.6];
        fd_check(|p, g| mse(p, &target, 3.0, g) * 3.0, &pred);
        fd_check(|p, g| l1(p, &target, 0.5, g) * 0.5, &pred);
        assert!((mse(&pred, &target, 1.0, None) - 0.091).abs() < 1e-6);
        assert!((l1(&pred, &target, 1.0, None) - 0.24).abs() < 1e-6);
    }

    #[test]
    fn metrics() {
        assert!((psnr(0.01) - 20.0).abs() < 1e-12);
        assert_eq!(
            mask_iou(&[0.9, 0.9, 0.1, 0.0], &[0.9, 0.1, 0.9, 0.0]),
            1.0 / 3.0
        );
        assert_eq!(mask_iou(&[0.0], &[0.2]), 1.0);
    }
}
