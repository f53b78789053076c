//! Image losses with their gradients, and the metrics that evaluation reports. Each loss
//! returns its value and adds `weight · dloss/dpred` into a gradient buffer, so a stage
//! sums weighted terms into one `d_image` / `d_alpha` per view.

pub use crate::ssim::ssim;
use rayon::prelude::*;

/// Mean squared error `mean((p − t)²)`; adds `weight · 2 (p − t) / n` into `grad`.
pub fn mse(pred: &[f32], target: &[f32], weight: f32, grad: Option<&mut [f32]>) -> f64 {
    assert_eq!(pred.len(), target.len(), "mse: sizes differ");
    let n = pred.len().max(1) as f64;
    let k = (2.0 * weight as f64 / n) as f32;
    let sum = sum_and_grad(
        pred,
        target,
        grad,
        |p, t| ((p - t) as f64).powi(2),
        |g, p, t| *g += k * (p - t),
    );
    sum / n
}

/// Elements per task of the losses' parallel passes: fixed, never the thread count, so
/// their sums do not depend on it.
const LOSS_CHUNK: usize = 16384;

/// `Σ term(p_i, t_i)`, and `update(g_i, p_i, t_i)` on every gradient element when there
/// is a gradient, in one parallel pass: chunks of [`LOSS_CHUNK`] elements, each summed
/// in eight f64 partial sums (which vectorise), the chunks' sums added in order. The
/// losses run between the rasterizer's parallel passes, where one thread alone would
/// leave the other cores idle.
fn sum_and_grad(
    pred: &[f32],
    target: &[f32],
    grad: Option<&mut [f32]>,
    term: impl Fn(f32, f32) -> f64 + Sync,
    update: impl Fn(&mut f32, f32, f32) + Sync,
) -> f64 {
    let chunks = pred
        .par_chunks(LOSS_CHUNK)
        .zip(target.par_chunks(LOSS_CHUNK));
    let sums: Vec<f64> = match grad {
        Some(grad) => {
            assert_eq!(grad.len(), pred.len(), "loss gradient: sizes differ");
            chunks
                .zip(grad.par_chunks_mut(LOSS_CHUNK))
                .map(|((p, t), g)| {
                    skelgs_core::simd!({
                        for ((g, &p), &t) in g.iter_mut().zip(p).zip(t) {
                            update(g, p, t);
                        }
                        sum_pairs(p, t, &term)
                    })
                })
                .collect()
        }
        None => chunks
            .map(|(p, t)| skelgs_core::simd!(sum_pairs(p, t, &term)))
            .collect(),
    };
    sums.iter().sum()
}

/// `Σ f(p_i, t_i)` in eight f64 partial sums, which vectorise (one running sum is a
/// chain of dependent adds).
#[inline(always)]
fn sum_pairs(pred: &[f32], target: &[f32], f: impl Fn(f32, f32) -> f64) -> f64 {
    let (p8, t8) = (pred.chunks_exact(8), target.chunks_exact(8));
    let tail: f64 = (p8.remainder().iter().zip(t8.remainder()))
        .map(|(&a, &b)| f(a, b))
        .sum();
    let mut acc = [0.0f64; 8];
    for (a, b) in p8.zip(t8) {
        for l in 0..8 {
            acc[l] += f(a[l], b[l]);
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// Mean absolute error `mean|p − t|`; adds `weight · sign(p − t) / n` (0 at equality).
pub fn l1(pred: &[f32], target: &[f32], weight: f32, grad: Option<&mut [f32]>) -> f64 {
    assert_eq!(pred.len(), target.len(), "l1: sizes differ");
    let n = pred.len().max(1) as f64;
    let k = (weight as f64 / n) as f32;
    let sum = sum_and_grad(
        pred,
        target,
        grad,
        |p, t| (p - t).abs() as f64,
        |g, p, t| {
            let d = p - t;
            if d != 0.0 {
                *g += k * d.signum();
            }
        },
    );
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

/// Mean squared error of two `[H, W]` masks seen coarsely: each is averaged over cells of
/// `cell × cell` pixels (smaller at the right and bottom edges) and blurred by a Gaussian
/// of `sigma` cells, zero outside the image. A shape some way from its target still
/// overlaps it there, so this gradient pulls it across distances the per-pixel error
/// cannot see, and it vanishes where the masks agree. Adds `weight · dloss/dpred`.
#[allow(clippy::too_many_arguments)]
pub fn coarse_mse(
    pred: &[f32],
    target: &[f32],
    width: usize,
    height: usize,
    cell: usize,
    sigma: f32,
    weight: f32,
    grad: Option<&mut [f32]>,
) -> f64 {
    assert_eq!(pred.len(), width * height, "coarse_mse: pred is not [H, W]");
    assert_eq!(target.len(), width * height, "coarse_mse: sizes differ");
    if width == 0 || height == 0 {
        return 0.0;
    }
    let cell = cell.max(1);
    let (cw, ch) = (width.div_ceil(cell), height.div_ceil(cell));
    let kernel = gaussian_kernel(sigma);
    // 1 / pixels of each cell: `cell²` inside, fewer along the right and bottom edges.
    let span = |c: usize, len: usize| (len - c * cell).min(cell);
    let inv_pixels: Vec<f32> = (0..cw * ch)
        .map(|i| 1.0 / (span(i % cw, width) * span(i / cw, height)) as f32)
        .collect();
    let coarse = |x: &[f32]| {
        let mut c = vec![0.0f32; cw * ch];
        for (y, row) in x.chunks_exact(width).enumerate() {
            let cells = &mut c[(y / cell) * cw..][..cw];
            for (sum, px) in cells.iter_mut().zip(row.chunks(cell)) {
                *sum += px.iter().sum::<f32>();
            }
        }
        c.iter_mut().zip(&inv_pixels).for_each(|(v, k)| *v *= k);
        blur(&c, cw, ch, &kernel)
    };
    let residual: Vec<f32> = coarse(pred)
        .iter()
        .zip(coarse(target))
        .map(|(p, t)| p - t)
        .collect();
    let n = residual.len().max(1) as f64;
    let loss = residual.iter().map(|r| (*r as f64).powi(2)).sum::<f64>() / n;
    if let Some(g) = grad {
        // The blur is symmetric, so its adjoint is itself; the cell mean spreads each
        // cell's gradient evenly over its pixels.
        let k = (2.0 * weight as f64 / n) as f32;
        let scaled: Vec<f32> = residual.iter().map(|r| k * r).collect();
        let mut back = blur(&scaled, cw, ch, &kernel);
        back.iter_mut()
            .zip(&inv_pixels)
            .for_each(|(v, inv)| *v *= inv);
        for (y, row) in g.chunks_exact_mut(width).enumerate() {
            let cells = &back[(y / cell) * cw..][..cw];
            for (v, px) in cells.iter().zip(row.chunks_mut(cell)) {
                px.iter_mut().for_each(|g| *g += v);
            }
        }
    }
    loss
}

/// A normalised Gaussian kernel of `sigma` taps, cut at 3σ (`[1]` for σ ≤ 0).
fn gaussian_kernel(sigma: f32) -> Vec<f32> {
    if !(sigma > 0.0) {
        return vec![1.0];
    }
    let r = (3.0 * sigma).ceil() as i32;
    let mut k: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp())
        .collect();
    let total: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= total);
    k
}

/// Separable blur of a `[h, w]` image by a symmetric `kernel`, zero outside.
fn blur(x: &[f32], w: usize, h: usize, kernel: &[f32]) -> Vec<f32> {
    let r = kernel.len() / 2;
    let pass = |src: &[f32], stride: usize, len: usize, lines: usize, step: usize| {
        let mut out = vec![0.0f32; src.len()];
        for line in 0..lines {
            let base = line * step;
            for i in 0..len {
                let lo = i.saturating_sub(r);
                let hi = (i + r).min(len - 1);
                out[base + i * stride] = (lo..=hi)
                    .map(|j| kernel[j + r - i] * src[base + j * stride])
                    .sum();
            }
        }
        out
    };
    let rows = pass(x, 1, w, h, w);
    pass(&rows, w, h, w, 1)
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
    fn coarse_mse_backward_matches_finite_differences() {
        // 7 × 5 pixels in cells of 2 (edge cells of 1 pixel), blurred by 0.8 cells.
        let (w, h) = (7, 5);
        let pred: Vec<f32> = (0..w * h).map(|i| ((i * 37) % 11) as f32 / 10.0).collect();
        let target: Vec<f32> = (0..w * h).map(|i| ((i * 13) % 7) as f32 / 6.0).collect();
        fd_check(
            |p, g| coarse_mse(p, &target, w, h, 2, 0.8, 2.0, g) * 2.0,
            &pred,
        );
        // No blur and cells of one pixel: the plain mean squared error.
        let plain = coarse_mse(&pred, &target, w, h, 1, 0.0, 1.0, None);
        assert!((plain - mse(&pred, &target, 1.0, None)).abs() < 1e-9);
        // Two single-pixel dots three pixels apart: no per-pixel gradient on the dot's
        // neighbours, but coarsely the gradient lowers the loss by moving mass toward the
        // target (the pixel nearer it gets the more negative gradient).
        let (w, h) = (16, 1);
        let mut dot = vec![0.0f32; w];
        let mut goal = vec![0.0f32; w];
        dot[4] = 1.0;
        goal[7] = 1.0;
        let mut g = vec![0.0f32; w];
        coarse_mse(&dot, &goal, w, h, 1, 2.0, 1.0, Some(&mut g));
        assert!(g[5] < g[3], "{} {}", g[5], g[3]);
        assert!(coarse_mse(&goal, &goal, w, h, 1, 2.0, 1.0, None) == 0.0);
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
