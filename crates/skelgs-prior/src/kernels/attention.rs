//! Multi-head attention `softmax(q kᵀ · scale) v` without the logits matrix: queries in
//! blocks of [`QUERY_BLOCK`] rows against keys in blocks of [`KEY_BLOCK`], with the
//! running row maximum and sum of the online softmax (the flash-attention recurrence),
//! the two products on the gemm crate's kernels. Memory is a few blocks per thread
//! instead of `heads · n · m` logits (Zero123++'s first level has 9,600 queries against
//! 11,200 keys per head), and every block stays in cache.

use gemm::Parallelism;
use rayon::prelude::*;

use super::exp_nonpositive;

pub const QUERY_BLOCK: usize = 64;
pub const KEY_BLOCK: usize = 256;

/// `q` `[heads, n, d]`, `k` and `v` `[heads, m, d]` (row-major); returns `[heads, n, d]`.
pub fn attention(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    heads: usize,
    (n, m, d): (usize, usize, usize),
    scale: f32,
) -> Vec<f32> {
    assert_eq!(q.len(), heads * n * d, "q's size");
    assert_eq!(k.len(), heads * m * d, "k's size");
    assert_eq!(v.len(), heads * m * d, "v's size");
    let mut out = vec![0f32; heads * n * d];
    if n == 0 || d == 0 {
        return out;
    }
    out.par_chunks_mut(n * d)
        .enumerate()
        .for_each(|(h, out_h)| {
            let (qh, kh, vh) = (
                &q[h * n * d..(h + 1) * n * d],
                &k[h * m * d..(h + 1) * m * d],
                &v[h * m * d..(h + 1) * m * d],
            );
            out_h
                .par_chunks_mut(QUERY_BLOCK * d)
                .enumerate()
                .for_each(|(b, out_b)| {
                    let rows = out_b.len() / d;
                    let qb = &qh[b * QUERY_BLOCK * d..][..rows * d];
                    skelgs_core::simd!(query_block(qb, kh, vh, (rows, m, d), scale, out_b));
                });
        });
    out
}

/// One block of `rows` queries against every key; `out` `[rows, d]`.
#[inline(always)]
fn query_block(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    (rows, m, d): (usize, usize, usize),
    scale: f32,
    out: &mut [f32],
) {
    let mut s = vec![0f32; rows * KEY_BLOCK];
    let mut max = vec![f32::NEG_INFINITY; rows];
    let mut sum = vec![0f32; rows];
    out.fill(0.0);
    for k0 in (0..m).step_by(KEY_BLOCK) {
        let keys = KEY_BLOCK.min(m - k0);
        // s = scale · q kᵀ over this key block ([rows, keys], row stride KEY_BLOCK).
        // SAFETY: every pointer and stride describes a block inside its slice.
        unsafe {
            gemm::gemm(
                rows,
                keys,
                d,
                s.as_mut_ptr(),
                1,
                KEY_BLOCK as isize,
                false,
                q.as_ptr(),
                1,
                d as isize,
                k[k0 * d..].as_ptr(),
                d as isize,
                1,
                0.0,
                scale,
                false,
                false,
                false,
                Parallelism::None,
            );
        }
        for r in 0..rows {
            let row = &mut s[r * KEY_BLOCK..r * KEY_BLOCK + keys];
            let block_max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let new_max = max[r].max(block_max);
            // Rescale what was summed under the old maximum.
            let correction = (max[r] - new_max).exp();
            if correction != 1.0 {
                sum[r] *= correction;
                out[r * d..(r + 1) * d]
                    .iter_mut()
                    .for_each(|o| *o *= correction);
            }
            sum[r] += exp_shifted(row, new_max);
            max[r] = new_max;
        }
        // out += p v over this key block.
        // SAFETY: as above.
        unsafe {
            gemm::gemm(
                rows,
                d,
                keys,
                out.as_mut_ptr(),
                1,
                d as isize,
                true,
                s.as_ptr(),
                1,
                KEY_BLOCK as isize,
                v[k0 * d..].as_ptr(),
                1,
                d as isize,
                1.0,
                1.0,
                false,
                false,
                false,
                Parallelism::None,
            );
        }
    }
    for r in 0..rows {
        let inv = 1.0 / sum[r];
        out[r * d..(r + 1) * d].iter_mut().for_each(|o| *o *= inv);
    }
}

/// `x ← exp(x − shift)` over the row (every `x − shift` ≤ 0), returning the row's sum
/// ([`exp_nonpositive`], vectorised).
#[inline(always)]
fn exp_shifted(row: &mut [f32], shift: f32) -> f32 {
    for x in row.iter_mut() {
        *x = exp_nonpositive(*x - shift);
    }
    // Eight partial sums, so the sum vectorises too.
    let mut lanes = [0f32; 8];
    let mut chunks = row.chunks_exact(8);
    for c in &mut chunks {
        for (l, &v) in lanes.iter_mut().zip(c) {
            *l += v;
        }
    }
    lanes.iter().sum::<f32>() + chunks.remainder().iter().sum::<f32>()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::test_values;

    /// The logits, softmax and product in f64, directly.
    fn reference(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        h: usize,
        n: usize,
        m: usize,
        d: usize,
        scale: f64,
    ) -> Vec<f64> {
        let mut out = vec![0f64; h * n * d];
        for hh in 0..h {
            for i in 0..n {
                let logits: Vec<f64> = (0..m)
                    .map(|j| {
                        (0..d)
                            .map(|c| {
                                q[(hh * n + i) * d + c] as f64 * k[(hh * m + j) * d + c] as f64
                            })
                            .sum::<f64>()
                            * scale
                    })
                    .collect();
                let mx = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = logits.iter().map(|l| (l - mx).exp()).collect();
                let total: f64 = e.iter().sum();
                for c in 0..d {
                    out[(hh * n + i) * d + c] = (0..m)
                        .map(|j| e[j] * v[(hh * m + j) * d + c] as f64)
                        .sum::<f64>()
                        / total;
                }
            }
        }
        out
    }

    #[test]
    fn the_exponential_is_within_two_ulps() {
        let mut xs: Vec<f32> = (0..20_000).map(|i| -90.0 + i as f32 * 0.0046).collect();
        xs.extend([0.0, -1e-8, -0.5, -87.2, -87.4, -100.0]);
        let mut got = xs.clone();
        let sum = exp_shifted(&mut got, 0.0);
        let mut total = 0.0f64;
        for (&x, &g) in xs.iter().zip(&got) {
            let want = (x as f64).exp();
            total += g as f64;
            if x <= -87.3 {
                assert_eq!(g, 0.0, "exp({x})");
            } else {
                assert!(
                    (g as f64 - want).abs() <= 2.5e-7 * want,
                    "exp({x}) = {g}, want {want}"
                );
            }
        }
        assert!((sum as f64 - total).abs() <= 1e-5 * total);
    }

    #[test]
    fn matches_the_direct_softmax_on_ragged_blocks() {
        // Sizes that leave partial query and key blocks; logits large enough that the
        // running maximum moves between key blocks.
        for &(h, n, m, d) in &[(2, 70, 300, 8), (1, 5, 600, 16), (3, 129, 257, 4)] {
            let f = |len: usize, seed: u64| -> Vec<f32> {
                test_values(len, seed)
                    .iter()
                    .map(|&x| (3.0 * x) as f32)
                    .collect()
            };
            let (q, k, v) = (f(h * n * d, 1), f(h * m * d, 2), f(h * m * d, 3));
            let scale = 1.0 / (d as f64).sqrt();
            let got = attention(&q, &k, &v, h, (n, m, d), scale as f32);
            let want = reference(&q, &k, &v, h, n, m, d, scale);
            let err = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (*a as f64 - b).abs())
                .fold(0.0, f64::max);
            let top = want.iter().map(|x| x.abs()).fold(0.0, f64::max);
            assert!(
                err <= 2e-6 * top,
                "({h}, {n}, {m}, {d}): max error {err:.2e} of {top:.2}"
            );
        }
    }
}
