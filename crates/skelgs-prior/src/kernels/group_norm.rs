//! GroupNorm followed by SiLU, as every norm of the VAE encoder is used:
//! `z = silu(γ_c (x − μ_g) / √(σ²_g + ε) + β_c)`, with the mean and (biased) variance
//! over each image's group of channels, and its input gradient (γ and β are frozen).
//! Fused, the backward is two passes over each group instead of a dozen tensor ops.
//! Sums are taken in f64; the per-element arithmetic in the element's precision (as
//! PyTorch's f32 kernels do), so that its loops vectorise.

use rayon::prelude::*;

use super::Element;

/// NCHW data seen as `[images · groups, channels_per_group · pixels]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NormShape {
    pub channels: usize,
    pub groups: usize,
    /// H · W.
    pub pixels: usize,
    pub eps: f64,
}

impl NormShape {
    fn group_len(&self) -> usize {
        self.channels / self.groups * self.pixels
    }

    /// The channel of element `i` of group chunk `chunk`.
    fn channel(&self, chunk: usize, i: usize) -> usize {
        (chunk % self.groups) * (self.channels / self.groups) + i / self.pixels
    }
}

/// Partial sums per lane: f64 adds in one chain each wait for the one before, eight
/// independent chains pipeline and vectorise (the order stays fixed).
const LANES: usize = 8;

/// `(Σ u, Σ v)` over `(u, v) = f(a_i, b_i)`, in f64.
#[inline(always)]
fn pair_sums<T: Element>(a: &[T], b: &[T], f: impl Fn(f64, f64) -> (f64, f64)) -> (f64, f64) {
    let (mut su, mut sv) = ([0.0; LANES], [0.0; LANES]);
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let rest = ca.remainder().iter().zip(cb.remainder());
    for (a, b) in ca.zip(cb) {
        for j in 0..LANES {
            let (u, v) = f(a[j].to_f64(), b[j].to_f64());
            su[j] += u;
            sv[j] += v;
        }
    }
    let (mut u_sum, mut v_sum) = (su.iter().sum::<f64>(), sv.iter().sum::<f64>());
    for (a, b) in rest {
        let (u, v) = f(a.to_f64(), b.to_f64());
        u_sum += u;
        v_sum += v;
    }
    (u_sum, v_sum)
}

/// The group's mean and `1 / √(σ² + ε)`, in one pass: the sums are of `x − x₀` so that
/// `Σd² / n − (Σd / n)²` does not cancel where the mean is far from zero.
#[inline(always)]
fn stats<T: Element>(x: &[T], eps: f64) -> (f64, f64) {
    let shift = x.first().map_or(0.0, |v| v.to_f64());
    let (s1, s2) = pair_sums(x, x, |v, _| {
        let d = v - shift;
        (d, d * d)
    });
    let n = x.len().max(1) as f64;
    let m = s1 / n;
    let var = (s2 / n - m * m).max(0.0);
    (shift + m, 1.0 / (var + eps).sqrt())
}

/// `z` for a batch `x` (any number of images, NCHW, contiguous).
pub fn forward<T: Element>(x: &[T], gamma: &[T], beta: &[T], s: &NormShape) -> Vec<T> {
    assert_eq!(s.channels % s.groups, 0, "channels divisible by groups");
    assert_eq!(x.len() % (s.channels * s.pixels), 0, "whole images");
    let len = s.group_len();
    let mut out = vec![T::ZERO; x.len()];
    out.par_chunks_mut(len)
        .zip(x.par_chunks(len))
        .enumerate()
        .for_each(|(chunk, (z, x))| {
            skelgs_core::simd!({
                let (mean, r) = stats(x, s.eps);
                let channels = z.chunks_mut(s.pixels).zip(x.chunks(s.pixels));
                for (c_local, (z, x)) in channels.enumerate() {
                    let c = s.channel(chunk, c_local * s.pixels);
                    let a = gamma[c].to_f64() * r;
                    let (a, b) = (T::from_f64(a), T::from_f64(beta[c].to_f64() - a * mean));
                    for (z, &x) in z.iter_mut().zip(x) {
                        let y = a * x + b;
                        *z = y * y.sigmoid();
                    }
                }
            })
        });
    out
}

/// `∂L/∂x` from `∂L/∂z`: with `g = γ · ∂L/∂y` and `x̂` the normalised input,
/// `∂L/∂x = r (g − mean(g) − x̂ · mean(g x̂))` over each group, where
/// `∂L/∂y = ∂L/∂z · s (1 + y (1 − s))`, `s = σ(y)`.
pub fn input_grad<T: Element>(
    x: &[T],
    gamma: &[T],
    beta: &[T],
    grad: &[T],
    s: &NormShape,
) -> Vec<T> {
    assert_eq!(x.len(), grad.len(), "gradient size");
    let len = s.group_len();
    let mut out = vec![T::ZERO; x.len()];
    out.par_chunks_mut(len)
        .zip(x.par_chunks(len).zip(grad.par_chunks(len)))
        .enumerate()
        .for_each(|(chunk, (dx, (x, dz)))| {
            skelgs_core::simd!({
                let (mean, r) = stats(x, s.eps);
                let (mean_t, r_t) = (T::from_f64(mean), T::from_f64(r));
                // Pass 1: g into dx (a loop that vectorises), then the two group sums while
                // the channel is in cache.
                let (mut sum_g, mut sum_gx) = (0.0, 0.0);
                for (c_local, ((dx, x), dz)) in dx
                    .chunks_mut(s.pixels)
                    .zip(x.chunks(s.pixels))
                    .zip(dz.chunks(s.pixels))
                    .enumerate()
                {
                    let c = s.channel(chunk, c_local * s.pixels);
                    let (gm, bt) = (gamma[c], beta[c]);
                    for ((dx, &x), &dz) in dx.iter_mut().zip(x).zip(dz) {
                        let y = gm * ((x - mean_t) * r_t) + bt;
                        let sg = y.sigmoid();
                        *dx = gm * dz * sg * (T::ONE + y * (T::ONE - sg));
                    }
                    let (g, gx) = pair_sums(dx, x, |g, x| (g, g * (x - mean) * r));
                    sum_g += g;
                    sum_gx += gx;
                }
                // Pass 2: dx = r (g − mean(g) − x̂ mean(g x̂)).
                let n = len as f64;
                let (mean_g, mean_gx) = (T::from_f64(sum_g / n), T::from_f64(sum_gx / n));
                for (dx, &x) in dx.iter_mut().zip(x) {
                    let xh = (x - mean_t) * r_t;
                    *dx = r_t * (*dx - mean_g - xh * mean_gx);
                }
            })
        });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::test_values as values;

    const SHAPE: NormShape = NormShape {
        channels: 6,
        groups: 3,
        pixels: 5,
        eps: 1e-6,
    };

    /// Two images, written out from the definition.
    #[test]
    fn forward_matches_the_definition() {
        let s = SHAPE;
        let x: Vec<f64> = values(2 * s.channels * s.pixels, 1)
            .iter()
            .map(|v| 3.0 * v + 0.5)
            .collect();
        let (gamma, beta) = (values(s.channels, 2), values(s.channels, 3));
        let z = forward(&x, &gamma, &beta, &s);
        let cpg = s.channels / s.groups;
        for img in 0..2 {
            for g in 0..s.groups {
                let idx: Vec<usize> = (0..cpg * s.pixels)
                    .map(|i| (img * s.channels + g * cpg) * s.pixels + i)
                    .collect();
                let n = idx.len() as f64;
                let mean = idx.iter().map(|&i| x[i]).sum::<f64>() / n;
                let var = idx.iter().map(|&i| (x[i] - mean).powi(2)).sum::<f64>() / n;
                for &i in &idx {
                    let c = (i / s.pixels) % s.channels;
                    let y = gamma[c] * (x[i] - mean) / (var + s.eps).sqrt() + beta[c];
                    let want = y / (1.0 + (-y).exp());
                    assert!((z[i] - want).abs() < 1e-14, "{i}: {} vs {want}", z[i]);
                }
            }
        }
    }

    /// In f32 (the per-element arithmetic in single precision, the exp a polynomial),
    /// forward and input gradient stay within single precision of the f64 results, on a
    /// group of realistic size with inputs far into both tails of the sigmoid.
    #[test]
    fn single_precision_matches_double() {
        let s = NormShape {
            channels: 8,
            groups: 2,
            pixels: 300,
            eps: 1e-6,
        };
        let x: Vec<f64> = values(s.channels * s.pixels, 8)
            .iter()
            .map(|v| 4.0 * v + 0.3)
            .collect();
        let gamma: Vec<f64> = values(s.channels, 9).iter().map(|v| 6.0 * v).collect();
        let beta = values(s.channels, 10);
        let r = values(x.len(), 11);
        // The f64 reference reads the same (rounded) inputs.
        let single = |v: &[f64]| v.iter().map(|&v| v as f32).collect::<Vec<f32>>();
        let (x32, g32, b32, r32) = (single(&x), single(&gamma), single(&beta), single(&r));
        let double = |v: &[f32]| v.iter().map(|&v| v as f64).collect::<Vec<f64>>();
        let (x, gamma, beta, r) = (double(&x32), double(&g32), double(&b32), double(&r32));
        let check = |got: &[f32], want: &[f64], what: &str| {
            let scale = want.iter().fold(0f64, |m, v| m.max(v.abs()));
            for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
                assert!(
                    (g as f64 - w).abs() <= 2e-6 * scale,
                    "{what} {i}: {g} vs {w}"
                );
            }
        };
        check(
            &forward(&x32, &g32, &b32, &s),
            &forward(&x, &gamma, &beta, &s),
            "z",
        );
        check(
            &input_grad(&x32, &g32, &b32, &r32, &s),
            &input_grad(&x, &gamma, &beta, &r, &s),
            "dx",
        );
    }

    /// The input gradient against central finite differences of `Σ r ⊙ z`, float64.
    #[test]
    fn input_gradient_matches_finite_differences() {
        let s = SHAPE;
        let x: Vec<f64> = values(2 * s.channels * s.pixels, 4)
            .iter()
            .map(|v| 2.0 * v)
            .collect();
        let (gamma, beta) = (values(s.channels, 5), values(s.channels, 6));
        let r = values(x.len(), 7);
        let loss = |x: &[f64]| -> f64 {
            forward(x, &gamma, &beta, &s)
                .iter()
                .zip(&r)
                .map(|(a, b)| a * b)
                .sum()
        };
        let grad = input_grad(&x, &gamma, &beta, &r, &s);
        let scale = grad.iter().fold(0f64, |m, v| m.max(v.abs()));
        let eps = 1e-6;
        for i in 0..x.len() {
            let (mut up, mut down) = (x.clone(), x.clone());
            up[i] += eps;
            down[i] -= eps;
            let fd = (loss(&up) - loss(&down)) / (2.0 * eps);
            assert!(
                (fd - grad[i]).abs() <= 1e-7 * scale,
                "{i}: fd {fd} vs {}",
                grad[i]
            );
        }
    }
}
