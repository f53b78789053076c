//! The prior's CPU kernels run their element-wise loops in `skelgs_core::simd!`, compiled
//! for AVX2 + FMA and for the baseline; both copies must give the same bits. This runs
//! the convolution (stride 1 and 2, padded), its input gradient, GroupNorm + SiLU forward
//! and input gradient and the attention with each copy, on sizes with partial vectors,
//! tiles and blocks, and compares every output bit for bit.
//!
//! One test in its own binary: it switches the process-wide kernel choice.
#![cfg(feature = "kernels")]

use skelgs_core::simd;
use skelgs_prior::kernels::attention::attention;
use skelgs_prior::kernels::conv::{
    backward_kernel, conv2d_input_grad_into, conv2d_into, ConvShape,
};
use skelgs_prior::kernels::group_norm::{forward, input_grad, NormShape};

/// Reproducible values in [−scale, scale) (xorshift).
fn values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            ((state >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
        })
        .collect()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// Every kernel's outputs, with the copy `kernels` says.
fn outputs() -> Vec<(String, Vec<u32>)> {
    let mut out = Vec::new();
    for (name, stride) in [("conv stride 1", 1), ("conv stride 2", 2)] {
        let s = ConvShape {
            c_in: 5,
            h: 23,
            w: 37,
            c_out: 6,
            k: 3,
            padding: 1,
            pad_end: 0,
            stride,
            dilation: 1,
        };
        let batch = 2;
        let input = values(batch * s.c_in * s.h * s.w, 1, 1.0);
        let kernel = values(s.c_out * s.c_in * s.k * s.k, 2, 0.5);
        let bias = values(s.c_out, 3, 0.5);
        let mut y = vec![0.0; batch * s.c_out * s.out_h() * s.out_w()];
        conv2d_into(&input, batch, &kernel, Some(&bias), &s, &mut y);
        out.push((name.to_string(), bits(&y)));
        let grad = values(y.len(), 4, 1.0);
        let mut dx = vec![0.0; input.len()];
        conv2d_input_grad_into(&grad, batch, &backward_kernel(&kernel, &s), &s, &mut dx);
        out.push((format!("{name}, input gradient"), bits(&dx)));
    }
    // 37 pixels: groups of 4 channels × 37 values, not a whole number of vectors.
    let s = NormShape {
        channels: 16,
        groups: 4,
        pixels: 37,
        eps: 1e-6,
    };
    let x = values(2 * s.channels * s.pixels, 5, 3.0);
    let gamma = values(s.channels, 6, 1.5);
    let beta = values(s.channels, 7, 1.0);
    out.push((
        "group norm forward".into(),
        bits(&forward(&x, &gamma, &beta, &s)),
    ));
    let dz = values(x.len(), 8, 1.0);
    out.push((
        "group norm input gradient".into(),
        bits(&input_grad(&x, &gamma, &beta, &dz, &s)),
    ));
    // Two query blocks (one partial) against two key blocks (one partial).
    let (heads, n, m, d) = (2, 70, 300, 24);
    let q = values(heads * n * d, 9, 1.0);
    let k = values(heads * m * d, 10, 1.0);
    let v = values(heads * m * d, 11, 1.0);
    out.push((
        "attention".into(),
        bits(&attention(&q, &k, &v, heads, (n, m, d), 0.3)),
    ));
    out
}

#[test]
fn avx2_and_portable_copies_give_the_same_bits() {
    assert!(
        simd::cpu_has_avx2_fma(),
        "this CPU lacks AVX2 or FMA, so the two kernel copies cannot be compared"
    );
    simd::force_portable(false);
    assert_eq!(simd::kernels(), simd::Kernels::Avx2Fma);
    let fast = outputs();
    simd::force_portable(true);
    assert_eq!(simd::kernels(), simd::Kernels::Portable);
    let portable = outputs();
    simd::force_portable(false);
    for ((name, a), (_, b)) in fast.iter().zip(&portable) {
        assert!(a == b, "{name}: the two copies differ");
    }
}
