//! The CPU kernels of the VAE encoder's SDS path, forward and input gradient, on plain
//! buffers: the convolution ([`conv`]) and GroupNorm fused with SiLU ([`group_norm`]).
//! candle runs them as custom ops (`super::encoder`).

pub mod conv;
pub mod group_norm;

/// The element types the kernels run on (f32, and f64 for the tests).
pub trait Element: Copy + Send + Sync + 'static {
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
