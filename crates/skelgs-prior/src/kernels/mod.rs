//! The CPU kernels of the VAE encoder's SDS path, forward and input gradient, on plain
//! buffers: the convolution ([`conv`]) and GroupNorm fused with SiLU ([`group_norm`]);
//! and the UNets' attention without its logits matrix ([`attention`]). candle runs them
//! as custom ops or on copied buffers (`crate::zero123`); the ONNX graph runner of
//! skelgs-input runs the convolution directly.
//!
//! Their element-wise loops (GroupNorm's, the softmax's exponentials, the im2col fill and
//! its adjoint) run inside `skelgs_core::simd!`: an AVX2 + FMA copy where the CPU has it
//! (the baseline x86-64 copy has no vector `floor`, so the exponentials' loops would not
//! vectorise there), with the same bits. The products are the gemm crate's, which
//! chooses its kernels at run time itself.

pub mod attention;
pub mod conv;
pub mod group_norm;

/// The element types the kernels run on (f32, and f64 for the tests).
pub trait Element:
    Copy
    + Send
    + Sync
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + 'static
{
    const ZERO: Self;
    const ONE: Self;
    fn to_f64(self) -> f64;
    fn from_f64(v: f64) -> Self;
    /// `1 / (1 + e^−x)` in the element's own precision (f32: branch-free on
    /// [`exp_nonpositive`], so that loops over it vectorise).
    fn sigmoid(self) -> Self;
}

impl Element for f32 {
    const ZERO: f32 = 0.0;
    const ONE: f32 = 1.0;
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self as f64
    }
    #[inline(always)]
    fn from_f64(v: f64) -> f32 {
        v as f32
    }
    #[inline(always)]
    fn sigmoid(self) -> f32 {
        // With t = e^−|x| ≤ 1 nothing overflows: σ(x) = 1 / (1 + t) for x ≥ 0, and
        // t / (1 + t) below.
        let t = exp_nonpositive(-self.abs());
        let inv = 1.0 / (1.0 + t);
        if self >= 0.0 {
            inv
        } else {
            t * inv
        }
    }
}

impl Element for f64 {
    const ZERO: f64 = 0.0;
    const ONE: f64 = 1.0;
    fn to_f64(self) -> f64 {
        self
    }
    fn from_f64(v: f64) -> f64 {
        v
    }
    #[inline(always)]
    fn sigmoid(self) -> f64 {
        1.0 / (1.0 + (-self).exp())
    }
}

/// `e^x` for `x ≤ 0` in f32: Cephes' single-precision exp (2ⁿ times a degree-6
/// polynomial on [−ln2/2, ln2/2], about 1 ulp), branch-free so that loops over it
/// vectorise; 0 below −87.3, where e^x is under f32's smallest normal.
#[inline(always)]
pub(crate) fn exp_nonpositive(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // ln 2 split in two so n·C1 is exact.
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    const P: [f32; 6] = [
        1.987_569_2e-4,
        1.398_199_9e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        0.166_666_65,
        0.5,
    ];
    let a = x.max(-87.3);
    let n = (a * LOG2E + 0.5).floor();
    let r = a - n * C1 - n * C2;
    let poly = ((((P[0] * r + P[1]) * r + P[2]) * r + P[3]) * r + P[4]) * r + P[5];
    // SAFETY: n is in [−126, 0], inside i32.
    let bits = (unsafe { n.to_int_unchecked::<i32>() } + 127) << 23;
    let e = (poly * r * r + r + 1.0) * f32::from_bits(bits as u32);
    if a <= -87.3 {
        0.0
    } else {
        e
    }
}

/// Reproducible values in [−1, 1) for the kernels' tests (xorshift).
#[cfg(test)]
pub(crate) fn test_values(n: usize, seed: u64) -> Vec<f64> {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        })
        .collect()
}
