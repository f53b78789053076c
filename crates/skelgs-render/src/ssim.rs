//! SSIM with the standard 11×11 Gaussian window (σ = 1.5), as 3DGS uses it for its D-SSIM
//! loss and for evaluation: local statistics by a separable "same" convolution with zero
//! padding, `C1 = 0.01²`, `C2 = 0.03²` for data in [0, 1], averaged over pixels and
//! channels. The backward is written by hand (and checked by finite differences). The
//! arithmetic is float64: it costs little next to rendering, and the mean of many
//! nearly-equal terms keeps its precision.

use rayon::prelude::*;

/// Window radius: 11 taps.
const RADIUS: usize = 5;
const SIGMA: f64 = 1.5;
const C1: f64 = 0.01 * 0.01;
const C2: f64 = 0.03 * 0.03;

fn window() -> [f64; 2 * RADIUS + 1] {
    let mut g = [0.0f64; 2 * RADIUS + 1];
    for (i, v) in g.iter_mut().enumerate() {
        let d = i as f64 - RADIUS as f64;
        *v = (-d * d / (2.0 * SIGMA * SIGMA)).exp();
    }
    let sum: f64 = g.iter().sum();
    g.map(|v| v / sum)
}

/// Separable Gaussian blur with zero padding ("same" size). The window is symmetric, so
/// this operator is its own transpose, which the backward relies on.
///
/// Each pass adds one tap at a time over a whole row, so its loops vectorise; every
/// output still sums its taps in order, from the first it reaches, as a loop per pixel
/// would (the same bits).
fn blur(plane: &[f64], w: usize, h: usize, tmp: &mut Vec<f64>, out: &mut Vec<f64>) {
    let g = window();
    tmp.clear();
    tmp.resize(w * h, 0.0);
    out.clear();
    out.resize(w * h, 0.0);
    if w == 0 || h == 0 {
        return;
    }
    skelgs_core::simd!({
        for (src, dst) in plane.chunks_exact(w).zip(tmp.chunks_exact_mut(w)) {
            for (k, &gk) in g.iter().enumerate() {
                // Output x reads input x + k − RADIUS, inside the row for x in x0..x1.
                let x0 = RADIUS.saturating_sub(k);
                let x1 = (w + RADIUS).saturating_sub(k).min(w);
                if x0 < x1 {
                    let from = x0 + k - RADIUS;
                    let taps = src[from..from + (x1 - x0)].iter();
                    for (d, &v) in dst[x0..x1].iter_mut().zip(taps) {
                        *d += gk * v;
                    }
                }
            }
        }
        for (y, dst) in out.chunks_exact_mut(w).enumerate() {
            for yy in y.saturating_sub(RADIUS)..=(y + RADIUS).min(h - 1) {
                let gk = g[yy + RADIUS - y];
                for (d, &v) in dst.iter_mut().zip(&tmp[yy * w..(yy + 1) * w]) {
                    *d += gk * v;
                }
            }
        }
    })
}

/// Mean SSIM of `pred` against `target`, interleaved `[H, W, C]` images. When `grad` is
/// given, adds `weight · d(1 − SSIM)/d pred` into it. Returns the SSIM.
pub fn ssim(
    pred: &[f32],
    target: &[f32],
    width: usize,
    height: usize,
    channels: usize,
    grad: Option<(&mut [f32], f32)>,
) -> f64 {
    let n = width * height;
    assert_eq!(pred.len(), n * channels, "pred must be [H,W,C]");
    assert_eq!(target.len(), n * channels, "target must be [H,W,C]");
    let mut grad = grad;
    let total = (n * channels) as f64;
    // One set of planes for every channel (each is written whole before it is read).
    let plane = || vec![0.0f64; n];
    let (mut x, mut y) = (plane(), plane());
    let (mut xx, mut yy, mut xy) = (plane(), plane(), plane());
    let (mut d_mu, mut d_exx, mut d_exy) = (plane(), plane(), plane());
    let mut back: [Vec<f64>; 3] = Default::default();
    // The planes' blurs are independent: one task each, with its own buffers.
    let mut blurred: [Vec<f64>; 5] = Default::default();
    let mut tmp: [Vec<f64>; 5] = Default::default();
    let blur_all = |planes: &[&Vec<f64>], out: &mut [Vec<f64>], tmp: &mut [Vec<f64>]| {
        out.par_iter_mut()
            .zip(tmp.par_iter_mut())
            .zip(planes.par_iter())
            .for_each(|((out, tmp), plane)| blur(plane, width, height, tmp, out));
    };
    let mut sum = 0.0f64;
    for c in 0..channels {
        for i in 0..n {
            x[i] = pred[i * channels + c] as f64;
            y[i] = target[i * channels + c] as f64;
            xx[i] = x[i] * x[i];
            yy[i] = y[i] * y[i];
            xy[i] = x[i] * y[i];
        }
        blur_all(&[&x, &y, &xx, &yy, &xy], &mut blurred, &mut tmp);
        let [mx, my, exx, eyy, exy] = &blurred;
        // Per-pixel SSIM S = A1 A2 / (B1 B2) and, for the backward, dS/dμx, dS/dE[x²],
        // dS/dE[xy] (E[·] the windowed means; σ² = E[x²] − μ², σxy = E[xy] − μx μy).
        for i in 0..n {
            let (ux, uy) = (mx[i], my[i]);
            let a1 = 2.0 * ux * uy + C1;
            let a2 = 2.0 * (exy[i] - ux * uy) + C2;
            let b1 = ux * ux + uy * uy + C1;
            let b2 = (exx[i] - ux * ux) + (eyy[i] - uy * uy) + C2;
            let s = a1 * a2 / (b1 * b2);
            sum += s;
            d_mu[i] = s * (2.0 * uy / a1 - 2.0 * uy / a2 - 2.0 * ux / b1 + 2.0 * ux / b2);
            d_exx[i] = -s / b2;
            d_exy[i] = 2.0 * s / a2;
        }
        if let Some((g, weight)) = grad.as_mut() {
            // d(1 − mean S)/dx_q = −(1/N) [blur(dμ) + 2 x_q blur(dE[x²]) + y_q blur(dE[xy])].
            let scale = -(*weight as f64) / total;
            blur_all(&[&d_mu, &d_exx, &d_exy], &mut back, &mut tmp[..3]);
            let [b_mu, b_exx, b_exy] = &back;
            for i in 0..n {
                g[i * channels + c] +=
                    (scale * (b_mu[i] + 2.0 * x[i] * b_exx[i] + y[i] * b_exy[i])) as f32;
            }
        }
    }
    sum / total
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The blur, one output pixel at a time with its taps in order: the definition,
    /// whose bits the tap-by-tap passes must reproduce.
    fn blur_per_pixel(plane: &[f64], w: usize, h: usize) -> Vec<f64> {
        let g = window();
        let mut rows = vec![0.0; w * h];
        for y in 0..h {
            for x in 0..w {
                let (lo, hi) = (x.saturating_sub(RADIUS), (x + RADIUS).min(w - 1));
                let mut acc = 0.0;
                for xx in lo..=hi {
                    acc += g[xx + RADIUS - x] * plane[y * w + xx];
                }
                rows[y * w + x] = acc;
            }
        }
        let mut out = vec![0.0; w * h];
        for y in 0..h {
            for x in 0..w {
                let (lo, hi) = (y.saturating_sub(RADIUS), (y + RADIUS).min(h - 1));
                let mut acc = 0.0;
                for yy in lo..=hi {
                    acc += g[yy + RADIUS - y] * rows[yy * w + x];
                }
                out[y * w + x] = acc;
            }
        }
        out
    }

    #[test]
    fn the_blur_is_the_per_pixel_sum_bit_for_bit() {
        // Narrower and wider than the window, so both edges clip the taps.
        for (w, h) in [(1, 1), (3, 14), (9, 4), (37, 23)] {
            let plane: Vec<f64> = image(w, h, 1, 9).iter().map(|&v| v as f64 - 0.4).collect();
            let (mut tmp, mut out) = (Vec::new(), Vec::new());
            blur(&plane, w, h, &mut tmp, &mut out);
            let want = blur_per_pixel(&plane, w, h);
            let same = out
                .iter()
                .zip(&want)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(
                same,
                "{w}x{h}: the blur's bits differ from the per-pixel sum"
            );
        }
    }

    fn image(w: usize, h: usize, c: usize, seed: u32) -> Vec<f32> {
        (0..w * h * c)
            .map(|i| {
                let mut v = (i as u32 ^ seed << 20).wrapping_mul(0x9E37_79B1);
                v ^= v >> 15;
                v = v.wrapping_mul(0x85EB_CA77);
                v ^= v >> 13;
                (v >> 8) as f32 / (1u32 << 24) as f32
            })
            .collect()
    }

    #[test]
    fn identical_images_have_ssim_one() {
        let a = image(20, 14, 3, 1);
        assert!((ssim(&a, &a, 20, 14, 3, None) - 1.0).abs() < 1e-6);
        // Independent noise is structurally unrelated: SSIM near 0 away from the border
        // (the zero padding makes border windows look correlated, as in 3DGS).
        let (a, b) = (image(96, 96, 1, 1), image(96, 96, 1, 2));
        let s = ssim(&a, &b, 96, 96, 1, None);
        assert!(s.abs() < 0.15, "{s}");
    }

    #[test]
    fn window_is_normalised_and_symmetric() {
        let g = window();
        assert!((g.iter().sum::<f64>() - 1.0).abs() < 1e-6);
        for i in 0..=RADIUS {
            assert_eq!(g[i], g[2 * RADIUS - i]);
        }
    }

    #[test]
    fn backward_matches_finite_differences() {
        // Central differences of the float64 forward; the inputs are float32, so the
        // step is 1e-3: |analytic − numeric| ≤ 1e-3 · max|grad| + 1e-7.
        let (w, h, c) = (13, 12, 2);
        let target = image(w, h, c, 7);
        let pred: Vec<f32> = image(w, h, c, 3)
            .iter()
            .zip(&target)
            .map(|(p, t)| 0.6 * t + 0.4 * p)
            .collect();
        let mut g = vec![0.0; pred.len()];
        ssim(&pred, &target, w, h, c, Some((&mut g, 1.0)));
        let gmax = g.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let eps = 1e-3;
        for i in (0..pred.len()).step_by(7) {
            let mut p = pred.clone();
            p[i] = pred[i] + eps;
            let (hi, up) = (p[i], 1.0 - ssim(&p, &target, w, h, c, None));
            p[i] = pred[i] - eps;
            let (lo, down) = (p[i], 1.0 - ssim(&p, &target, w, h, c, None));
            let numeric = (up - down) / (hi - lo) as f64;
            let err = (numeric - g[i] as f64).abs();
            assert!(
                err <= 1e-3 * gmax as f64 + 1e-7,
                "pixel {i}: analytic {} numeric {numeric}",
                g[i]
            );
        }
    }
}
