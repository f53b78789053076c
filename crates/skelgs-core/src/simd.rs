//! Which instruction set the hot loops run with, chosen when the program runs.
//!
//! The build targets plain x86-64 (or whatever the target's baseline is), so the binary
//! runs on any CPU of its architecture. The loops that dominate a fit (compositing,
//! projection, the deformation field, the optimiser) are compiled a second time for
//! x86-64-v3 (AVX2 + FMA, every x86 server CPU since 2015) with [`simd!`], and that copy
//! runs where the CPU has those features. Both copies give the same bits: Rust never
//! fuses `a * b + c` by itself, and an explicit `mul_add` is one rounding on either
//! (a library call without FMA hardware, slow but exact).
//!
//! `SKELGS_SIMD=portable` in the environment, or [`force_portable`], makes the baseline
//! copy run everywhere: for comparing the two, and as a way out should the fast copy
//! ever misbehave on some CPU.

use std::sync::atomic::{AtomicU8, Ordering};

/// The kernels a CPU runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernels {
    /// Compiled for x86-64-v3: AVX2 and FMA.
    Avx2Fma,
    /// Compiled for the build's baseline target.
    Portable,
}

impl Kernels {
    pub fn name(self) -> &'static str {
        match self {
            Kernels::Avx2Fma => "avx2+fma",
            Kernels::Portable => "portable",
        }
    }
}

/// 0: not decided yet, 1: AVX2 + FMA, 2: portable.
static CHOICE: AtomicU8 = AtomicU8::new(0);

/// The kernels this process runs: AVX2 + FMA where the CPU has both, unless
/// `SKELGS_SIMD=portable` or [`force_portable`] says otherwise.
#[inline]
pub fn kernels() -> Kernels {
    match CHOICE.load(Ordering::Relaxed) {
        1 => Kernels::Avx2Fma,
        2 => Kernels::Portable,
        _ => decide(),
    }
}

#[cold]
fn decide() -> Kernels {
    choose(std::env::var("SKELGS_SIMD").is_ok_and(|v| v == "portable"))
}

/// Records the portable kernels (`portable`) or the best the CPU has, and returns them.
fn choose(portable: bool) -> Kernels {
    let (kernels, code) = if !portable && cpu_has_avx2_fma() {
        (Kernels::Avx2Fma, 1)
    } else {
        (Kernels::Portable, 2)
    };
    CHOICE.store(code, Ordering::Relaxed);
    kernels
}

/// Whether this CPU has AVX2 and FMA (false off x86-64).
pub fn cpu_has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// From now on, run the portable kernels (`true`) or the best the CPU has (`false`).
/// Both give the same bits, so a run that switches loses nothing but speed.
pub fn force_portable(portable: bool) {
    choose(portable);
}

/// Calls `f` inside a function compiled for AVX2 and FMA. `f` must be an
/// `#[inline(always)]` closure, so that its body (and the `#[inline(always)]` or
/// `#[inline]` functions it calls) is compiled into this copy with these features.
///
/// # Safety
/// The CPU must have AVX2 and FMA ([`kernels`] says [`Kernels::Avx2Fma`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub unsafe fn run_avx2_fma<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// Evaluates `body` compiled twice, for AVX2 + FMA and for the baseline, running the
/// copy [`kernels`] picks. Only what is inlined into `body` gets the features: call
/// `#[inline(always)]` functions from it, and dispatch inside a rayon closure, not
/// around it (the closure is a function of its own).
///
/// `simd!(L, [F8 for AVX2], [F8 for the baseline] => body)` also names, as `L`, a type
/// that differs between the copies (the render crate's explicit 8-lane vectors).
#[macro_export]
macro_rules! simd {
    ($lanes:ident, $fast:ty, $portable:ty => $body:expr) => {{
        #[cfg(target_arch = "x86_64")]
        {
            if $crate::simd::kernels() == $crate::simd::Kernels::Avx2Fma {
                // SAFETY: `kernels` says that this CPU has AVX2 and FMA.
                unsafe {
                    $crate::simd::run_avx2_fma(
                        #[inline(always)]
                        || {
                            type $lanes = $fast;
                            $body
                        },
                    )
                }
            } else {
                type $lanes = $portable;
                $body
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            type $lanes = $portable;
            $body
        }
    }};
    ($body:expr) => {{
        #[cfg(target_arch = "x86_64")]
        {
            if $crate::simd::kernels() == $crate::simd::Kernels::Avx2Fma {
                // SAFETY: `kernels` says that this CPU has AVX2 and FMA.
                unsafe {
                    $crate::simd::run_avx2_fma(
                        #[inline(always)]
                        || $body,
                    )
                }
            } else {
                $body
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            $body
        }
    }};
}
