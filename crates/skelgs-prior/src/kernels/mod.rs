//! The CPU kernels of the VAE encoder's SDS path, forward and input gradient, on plain
//! buffers: the convolution ([`conv`]) and GroupNorm fused with SiLU ([`group_norm`]);
//! and the UNets' attention without its logits matrix ([`attention`]). candle runs them
//! as custom ops or on copied buffers (`crate::zero123`); the ONNX graph runner of
//! skelgs-input runs the convolution directly.

pub mod attention;
pub mod conv;
pub mod group_norm;

/// The element types the kernels run on (f32, and f64 for the tests).
pub trait Element: Copy + Send + Sync + std::ops::Add<Output = Self> + 'static {
    const ZERO: Self;
    const ONE: Self;
    fn to_f64(self) -> f64;
    fn from_f64(v: f64) -> Self;
}

impl Element for f32 {
    const ZERO: f32 = 0.0;
    const ONE: f32 = 1.0;
    fn to_f64(self) -> f64 {
        self as f64
    }
    fn from_f64(v: f64) -> f32 {
        v as f32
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
