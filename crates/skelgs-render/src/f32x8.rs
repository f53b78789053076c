//! Eight f32 lanes, the vector that both compositing passes and the chord test compute
//! on, in two implementations with the same bits: AVX2 + FMA registers ([`Avx2`]), and
//! arrays for the baseline build ([`Portable`], which LLVM compiles to SSE2 on plain
//! x86-64). The kernels are generic over [`F32x8`] and `skelgs_core::simd!` runs the
//! copy the CPU can: the AVX2 one where it has AVX2 and FMA.
//!
//! Every operation is IEEE-exact per lane (a fused multiply-add is one rounding on both),
//! comparisons are ordered and quiet (false where a lane is NaN), `max` / `min` are
//! `maxps` / `minps` (the right operand where either is NaN), and [`F32x8::reduce_add`]
//! sums in one fixed order, so the two give the same bits on every input.

use std::fmt::Debug;
use std::ops::{Add, AddAssign, BitAnd, BitXor, Div, Mul, Neg, Sub};

/// Eight f32 lanes. A mask is the same type, with every bit of a lane set (true) or
/// clear (false).
pub trait F32x8:
    Copy
    + Debug
    + Add<Output = Self>
    + AddAssign
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + BitAnd<Output = Self>
    + BitXor<Output = Self>
{
    fn splat(v: f32) -> Self;
    fn from_array(lanes: [f32; 8]) -> Self;
    fn to_array(self) -> [f32; 8];
    /// Eight interleaved triples `[x0, y0, z0, x1, y1, z1, …]` (an RGB image's eight
    /// pixels) as the vectors of their x, y and z.
    fn deinterleave3(v: &[f32; 24]) -> [Self; 3];
    /// The inverse of [`F32x8::deinterleave3`].
    fn interleave3(xyz: [Self; 3], out: &mut [f32; 24]);
    /// `self · a + b`, rounded once.
    fn mul_add(self, a: Self, b: Self) -> Self;
    /// `self · a − b`, rounded once.
    fn mul_sub(self, a: Self, b: Self) -> Self;
    /// `b − self · a`, rounded once.
    fn mul_neg_add(self, a: Self, b: Self) -> Self;
    /// `self > rhs ? self : rhs` per lane (`rhs` where either is NaN).
    fn max(self, rhs: Self) -> Self;
    /// `self < rhs ? self : rhs` per lane (`rhs` where either is NaN).
    fn min(self, rhs: Self) -> Self;
    fn floor(self) -> Self;
    fn ceil(self) -> Self;
    fn sqrt(self) -> Self;
    fn ge(self, rhs: Self) -> Self;
    fn gt(self, rhs: Self) -> Self;
    fn le(self, rhs: Self) -> Self;
    fn lt(self, rhs: Self) -> Self;
    /// Lanes of `on_true` where the mask `self` is set, else of `on_false`.
    fn select(self, on_true: Self, on_false: Self) -> Self;
    /// Bit l set where lane l of the mask is.
    fn bitmask(self) -> u32;
    /// The lanes' sum as `((l0 + l4) + (l2 + l6)) + ((l1 + l5) + (l3 + l7))`.
    fn reduce_add(self) -> f32;
    /// Lane i is `v[i].reduce_add()`, the same bits: eight sums for the shuffles of
    /// about three.
    fn reduce_add_each(v: [Self; 8]) -> Self;
    /// Adds `k` to each lane's bit pattern as an integer (wrapping).
    fn add_bits(self, k: u32) -> Self;
    /// Shifts each lane's bit pattern left by 23 (an integer into an f32's exponent).
    fn shl_bits_23(self) -> Self;
}

/// The baseline implementation: eight floats that LLVM keeps in vector registers of
/// whatever width the build has.
#[derive(Clone, Copy, Debug)]
#[repr(C, align(32))]
pub struct Portable([f32; 8]);

/// `[f(0), f(1), …]`, as a loop into an array, for the kernels' small arrays of lanes
/// and vectors. `array::from_fn`'s closure was left a call per element in the portable
/// copy (two thirds of its samples under `perf`); with this loop the time went to the
/// per-lane `fmaf` calls instead, so that copy's speed barely changed.
#[inline(always)]
pub(crate) fn each<T: Copy, const N: usize>(f: impl Fn(usize) -> T) -> [T; N] {
    let mut out = [f(0); N];
    for (i, o) in out.iter_mut().enumerate().skip(1) {
        *o = f(i);
    }
    out
}

impl Portable {
    #[inline(always)]
    fn map(self, f: impl Fn(f32) -> f32) -> Portable {
        Portable(each(|l| f(self.0[l])))
    }
    #[inline(always)]
    fn zip(self, rhs: Portable, f: impl Fn(f32, f32) -> f32) -> Portable {
        Portable(each(|l| f(self.0[l], rhs.0[l])))
    }
    #[inline(always)]
    fn zip3(self, a: Portable, b: Portable, f: impl Fn(f32, f32, f32) -> f32) -> Portable {
        Portable(each(|l| f(self.0[l], a.0[l], b.0[l])))
    }
    #[inline(always)]
    fn mask(self, rhs: Portable, f: impl Fn(f32, f32) -> bool) -> Portable {
        self.zip(rhs, |a, b| {
            f32::from_bits(if f(a, b) { u32::MAX } else { 0 })
        })
    }
}

macro_rules! portable_op {
    ($trait:ident, $method:ident, $f:expr) => {
        impl $trait for Portable {
            type Output = Portable;
            #[inline(always)]
            fn $method(self, rhs: Portable) -> Portable {
                self.zip(rhs, $f)
            }
        }
    };
}
portable_op!(Add, add, |a, b| a + b);
portable_op!(Sub, sub, |a, b| a - b);
portable_op!(Mul, mul, |a, b| a * b);
portable_op!(Div, div, |a, b| a / b);
portable_op!(BitAnd, bitand, |a: f32, b: f32| f32::from_bits(
    a.to_bits() & b.to_bits()
));
portable_op!(BitXor, bitxor, |a: f32, b: f32| f32::from_bits(
    a.to_bits() ^ b.to_bits()
));

impl AddAssign for Portable {
    #[inline(always)]
    fn add_assign(&mut self, rhs: Portable) {
        *self = *self + rhs;
    }
}

impl Neg for Portable {
    type Output = Portable;
    #[inline(always)]
    fn neg(self) -> Portable {
        self.map(|a| -a)
    }
}

impl F32x8 for Portable {
    #[inline(always)]
    fn splat(v: f32) -> Portable {
        Portable([v; 8])
    }
    #[inline(always)]
    fn from_array(lanes: [f32; 8]) -> Portable {
        Portable(lanes)
    }
    #[inline(always)]
    fn to_array(self) -> [f32; 8] {
        self.0
    }
    #[inline(always)]
    fn deinterleave3(v: &[f32; 24]) -> [Portable; 3] {
        each(|c| Portable(each(|l| v[3 * l + c])))
    }
    #[inline(always)]
    fn interleave3(xyz: [Portable; 3], out: &mut [f32; 24]) {
        for (l, triple) in out.chunks_exact_mut(3).enumerate() {
            for c in 0..3 {
                triple[c] = xyz[c].0[l];
            }
        }
    }
    #[inline(always)]
    fn mul_add(self, a: Portable, b: Portable) -> Portable {
        self.zip3(a, b, f32::mul_add)
    }
    #[inline(always)]
    fn mul_sub(self, a: Portable, b: Portable) -> Portable {
        self.zip3(a, b, |x, a, b| x.mul_add(a, -b))
    }
    #[inline(always)]
    fn mul_neg_add(self, a: Portable, b: Portable) -> Portable {
        self.zip3(a, b, |x, a, b| (-x).mul_add(a, b))
    }
    #[inline(always)]
    fn max(self, rhs: Portable) -> Portable {
        self.zip(rhs, |a, b| if a > b { a } else { b })
    }
    #[inline(always)]
    fn min(self, rhs: Portable) -> Portable {
        self.zip(rhs, |a, b| if a < b { a } else { b })
    }
    #[inline(always)]
    fn floor(self) -> Portable {
        self.map(f32::floor)
    }
    #[inline(always)]
    fn ceil(self) -> Portable {
        self.map(f32::ceil)
    }
    #[inline(always)]
    fn sqrt(self) -> Portable {
        self.map(f32::sqrt)
    }
    #[inline(always)]
    fn ge(self, rhs: Portable) -> Portable {
        self.mask(rhs, |a, b| a >= b)
    }
    #[inline(always)]
    fn gt(self, rhs: Portable) -> Portable {
        self.mask(rhs, |a, b| a > b)
    }
    #[inline(always)]
    fn le(self, rhs: Portable) -> Portable {
        self.mask(rhs, |a, b| a <= b)
    }
    #[inline(always)]
    fn lt(self, rhs: Portable) -> Portable {
        self.mask(rhs, |a, b| a < b)
    }
    #[inline(always)]
    fn select(self, on_true: Portable, on_false: Portable) -> Portable {
        // As `blendvps`: the sign bit of each mask lane decides.
        self.zip3(
            on_true,
            on_false,
            |m, t, f| {
                if m.is_sign_negative() {
                    t
                } else {
                    f
                }
            },
        )
    }
    #[inline(always)]
    fn bitmask(self) -> u32 {
        (0..8).fold(0, |bits, l| bits | ((self.0[l].to_bits() >> 31) << l))
    }
    #[inline(always)]
    fn reduce_add(self) -> f32 {
        let l = self.0;
        let q = [l[0] + l[4], l[1] + l[5], l[2] + l[6], l[3] + l[7]];
        (q[0] + q[2]) + (q[1] + q[3])
    }
    #[inline(always)]
    fn reduce_add_each(v: [Portable; 8]) -> Portable {
        Portable(each(|i| v[i].reduce_add()))
    }
    #[inline(always)]
    fn add_bits(self, k: u32) -> Portable {
        self.map(|a| f32::from_bits(a.to_bits().wrapping_add(k)))
    }
    #[inline(always)]
    fn shl_bits_23(self) -> Portable {
        self.map(|a| f32::from_bits(a.to_bits() << 23))
    }
}

#[cfg(target_arch = "x86_64")]
pub use avx2::Avx2;

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::*;
    use std::arch::x86_64::*;

    /// The AVX2 + FMA implementation: one `__m256` register.
    ///
    /// Only for code that `skelgs_core::simd!` runs in its AVX2 copy: every method
    /// executes AVX2 or FMA instructions, and is inlined into that copy (a CPU without
    /// them would stop at the first with an illegal instruction).
    #[derive(Clone, Copy, Debug)]
    #[repr(transparent)]
    pub struct Avx2(__m256);

    /// Where [`F32x8::deinterleave3`]'s blends leave element l of x, y and z; x's and
    /// z's orders are their own inverses, and y's inverse is where `interleave3` takes
    /// y's lanes from.
    const THREE_X: [i32; 8] = [0, 3, 6, 1, 4, 7, 2, 5];
    const THREE_Y: [i32; 8] = [1, 4, 7, 2, 5, 0, 3, 6];
    const THREE_Z: [i32; 8] = [2, 5, 0, 3, 6, 1, 4, 7];
    const THREE_Y_INVERSE: [i32; 8] = [5, 0, 3, 6, 1, 4, 7, 2];

    /// Lane i of the result is lane `order[i]` of `v`.
    #[inline(always)]
    unsafe fn permute(v: __m256, order: [i32; 8]) -> __m256 {
        _mm256_permutevar8x32_ps(v, _mm256_loadu_si256(order.as_ptr().cast()))
    }

    // SAFETY (every `unsafe` block below): the intrinsics need AVX, AVX2 or FMA, and an
    // `Avx2` is only operated on inside `simd!`'s AVX2 copy, which runs only where the
    // CPU has AVX2 and FMA (`skelgs_core::simd::kernels`). The loads and stores are of
    // `[f32; 8]` values, unaligned-safe.

    macro_rules! avx_op {
        ($trait:ident, $method:ident, $intrinsic:ident) => {
            impl $trait for Avx2 {
                type Output = Avx2;
                #[inline(always)]
                fn $method(self, rhs: Avx2) -> Avx2 {
                    Avx2(unsafe { $intrinsic(self.0, rhs.0) })
                }
            }
        };
    }
    avx_op!(Add, add, _mm256_add_ps);
    avx_op!(Sub, sub, _mm256_sub_ps);
    avx_op!(Mul, mul, _mm256_mul_ps);
    avx_op!(Div, div, _mm256_div_ps);
    avx_op!(BitAnd, bitand, _mm256_and_ps);
    avx_op!(BitXor, bitxor, _mm256_xor_ps);

    impl AddAssign for Avx2 {
        #[inline(always)]
        fn add_assign(&mut self, rhs: Avx2) {
            *self = *self + rhs;
        }
    }

    impl Neg for Avx2 {
        type Output = Avx2;
        /// Flips the sign bits, as `-x` does per lane.
        #[inline(always)]
        fn neg(self) -> Avx2 {
            self ^ Avx2::splat(-0.0)
        }
    }

    impl Avx2 {
        #[inline(always)]
        fn cmp<const OP: i32>(self, rhs: Avx2) -> Avx2 {
            Avx2(unsafe { _mm256_cmp_ps::<OP>(self.0, rhs.0) })
        }
    }

    impl F32x8 for Avx2 {
        #[inline(always)]
        fn splat(v: f32) -> Avx2 {
            Avx2(unsafe { _mm256_set1_ps(v) })
        }
        #[inline(always)]
        fn from_array(lanes: [f32; 8]) -> Avx2 {
            Avx2(unsafe { _mm256_loadu_ps(lanes.as_ptr()) })
        }
        #[inline(always)]
        fn to_array(self) -> [f32; 8] {
            let mut lanes = [0.0; 8];
            unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), self.0) };
            lanes
        }
        #[inline(always)]
        fn deinterleave3(v: &[f32; 24]) -> [Avx2; 3] {
            // In the three loaded vectors, element l of a channel sits at lane l mod 3
            // of one of them. Blending picks, per lane, the vector where that lane
            // holds x (then y, then z); a permutation puts the lanes in order.
            unsafe {
                let p = v.as_ptr();
                let (a, b, c) = (
                    _mm256_loadu_ps(p),
                    _mm256_loadu_ps(p.add(8)),
                    _mm256_loadu_ps(p.add(16)),
                );
                let x = _mm256_blend_ps::<0b0010_0100>(_mm256_blend_ps::<0b1001_0010>(a, b), c);
                let y = _mm256_blend_ps::<0b0100_1001>(_mm256_blend_ps::<0b0010_0100>(a, b), c);
                let z = _mm256_blend_ps::<0b1001_0010>(_mm256_blend_ps::<0b0100_1001>(a, b), c);
                [
                    Avx2(permute(x, THREE_X)),
                    Avx2(permute(y, THREE_Y)),
                    Avx2(permute(z, THREE_Z)),
                ]
            }
        }
        #[inline(always)]
        fn interleave3(xyz: [Avx2; 3], out: &mut [f32; 24]) {
            // `deinterleave3` backwards: each channel permuted to the lanes it takes in
            // the three output vectors, then blended into them.
            unsafe {
                let x = permute(xyz[0].0, THREE_X);
                let y = permute(xyz[1].0, THREE_Y_INVERSE);
                let z = permute(xyz[2].0, THREE_Z);
                let a = _mm256_blend_ps::<0b0010_0100>(_mm256_blend_ps::<0b1001_0010>(x, y), z);
                let b = _mm256_blend_ps::<0b0010_0100>(_mm256_blend_ps::<0b1001_0010>(z, x), y);
                let c = _mm256_blend_ps::<0b0010_0100>(_mm256_blend_ps::<0b1001_0010>(y, z), x);
                let p = out.as_mut_ptr();
                _mm256_storeu_ps(p, a);
                _mm256_storeu_ps(p.add(8), b);
                _mm256_storeu_ps(p.add(16), c);
            }
        }
        #[inline(always)]
        fn mul_add(self, a: Avx2, b: Avx2) -> Avx2 {
            Avx2(unsafe { _mm256_fmadd_ps(self.0, a.0, b.0) })
        }
        #[inline(always)]
        fn mul_sub(self, a: Avx2, b: Avx2) -> Avx2 {
            Avx2(unsafe { _mm256_fmsub_ps(self.0, a.0, b.0) })
        }
        #[inline(always)]
        fn mul_neg_add(self, a: Avx2, b: Avx2) -> Avx2 {
            Avx2(unsafe { _mm256_fnmadd_ps(self.0, a.0, b.0) })
        }
        #[inline(always)]
        fn max(self, rhs: Avx2) -> Avx2 {
            Avx2(unsafe { _mm256_max_ps(self.0, rhs.0) })
        }
        #[inline(always)]
        fn min(self, rhs: Avx2) -> Avx2 {
            Avx2(unsafe { _mm256_min_ps(self.0, rhs.0) })
        }
        #[inline(always)]
        fn floor(self) -> Avx2 {
            Avx2(unsafe {
                _mm256_round_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(self.0)
            })
        }
        #[inline(always)]
        fn ceil(self) -> Avx2 {
            Avx2(unsafe {
                _mm256_round_ps::<{ _MM_FROUND_TO_POS_INF | _MM_FROUND_NO_EXC }>(self.0)
            })
        }
        #[inline(always)]
        fn sqrt(self) -> Avx2 {
            Avx2(unsafe { _mm256_sqrt_ps(self.0) })
        }
        #[inline(always)]
        fn ge(self, rhs: Avx2) -> Avx2 {
            self.cmp::<_CMP_GE_OQ>(rhs)
        }
        #[inline(always)]
        fn gt(self, rhs: Avx2) -> Avx2 {
            self.cmp::<_CMP_GT_OQ>(rhs)
        }
        #[inline(always)]
        fn le(self, rhs: Avx2) -> Avx2 {
            self.cmp::<_CMP_LE_OQ>(rhs)
        }
        #[inline(always)]
        fn lt(self, rhs: Avx2) -> Avx2 {
            self.cmp::<_CMP_LT_OQ>(rhs)
        }
        #[inline(always)]
        fn select(self, on_true: Avx2, on_false: Avx2) -> Avx2 {
            Avx2(unsafe { _mm256_blendv_ps(on_false.0, on_true.0, self.0) })
        }
        #[inline(always)]
        fn bitmask(self) -> u32 {
            unsafe { _mm256_movemask_ps(self.0) as u32 }
        }
        #[inline(always)]
        fn reduce_add(self) -> f32 {
            unsafe {
                let quad = _mm_add_ps(
                    _mm256_castps256_ps128(self.0),
                    _mm256_extractf128_ps::<1>(self.0),
                );
                let dual = _mm_add_ps(quad, _mm_movehl_ps(quad, quad));
                _mm_cvtss_f32(_mm_add_ss(dual, _mm_shuffle_ps::<0b01>(dual, dual)))
            }
        }
        #[inline(always)]
        fn reduce_add_each(v: [Avx2; 8]) -> Avx2 {
            // `reduce_add`'s three steps on all eight at once, with q = lo + hi:
            // `q0 + q2`, `q1 + q3`, then their sum; a vector's lanes are named by it.
            // Helpers are functions, not closures: a closure can be left a call, its
            // intrinsics outside the AVX2 copy (`tools/check_simd_calls.sh`).
            // [v_j q | v_k q] for a pair (j, k).
            #[inline(always)]
            unsafe fn quads(a: __m256, b: __m256) -> __m256 {
                _mm256_add_ps(
                    _mm256_permute2f128_ps::<0x20>(a, b),
                    _mm256_permute2f128_ps::<0x31>(a, b),
                )
            }
            // [j q0+q2, j q1+q3, l q0+q2, l q1+q3 | the same of k and m].
            #[inline(always)]
            unsafe fn duals(jk: __m256, lm: __m256) -> __m256 {
                _mm256_add_ps(
                    _mm256_shuffle_ps::<0b01_00_01_00>(jk, lm),
                    _mm256_shuffle_ps::<0b11_10_11_10>(jk, lm),
                )
            }
            let v = v.map(|x| x.0);
            unsafe {
                let low = duals(quads(v[0], v[1]), quads(v[2], v[3]));
                let high = duals(quads(v[4], v[5]), quads(v[6], v[7]));
                // [0, 2, 4, 6 | 1, 3, 5, 7], then in order.
                let sums = _mm256_add_ps(
                    _mm256_shuffle_ps::<0b10_00_10_00>(low, high),
                    _mm256_shuffle_ps::<0b11_01_11_01>(low, high),
                );
                Avx2(_mm256_permutevar8x32_ps(
                    sums,
                    _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7),
                ))
            }
        }
        #[inline(always)]
        fn add_bits(self, k: u32) -> Avx2 {
            Avx2(unsafe {
                _mm256_castsi256_ps(_mm256_add_epi32(
                    _mm256_castps_si256(self.0),
                    _mm256_set1_epi32(k as i32),
                ))
            })
        }
        #[inline(always)]
        fn shl_bits_23(self) -> Avx2 {
            Avx2(unsafe {
                _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_castps_si256(self.0)))
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Inputs that reach every branch: signed zeros, NaN, infinities, subnormals,
    /// halfway cases of rounding, and ordinary values.
    fn awkward() -> Vec<f32> {
        let mut v = vec![
            0.0,
            -0.0,
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MIN_POSITIVE / 3.0,
            -1.5,
            2.5,
            0.999_999_9,
            1e30,
            -7.25,
            3.0,
        ];
        let mut state = 0x2545_f491u32;
        for _ in 0..500 {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            v.push(f32::from_bits(state));
            v.push((state % 20_000) as f32 / 97.0 - 100.0);
        }
        v
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx2_and_portable_agree_bit_for_bit() {
        assert!(
            skelgs_core::simd::cpu_has_avx2_fma(),
            "this CPU lacks AVX2 or FMA, so the two implementations cannot be compared"
        );
        let v = awkward();
        let lanes =
            |offset: usize| -> [f32; 8] { std::array::from_fn(|l| v[(offset + 3 * l) % v.len()]) };
        for i in 0..v.len() {
            let (a, b, c) = (lanes(i), lanes(i + 1), lanes(i + 7));
            let ours = skelgs_core::simd!(V, Avx2, Portable => all_ops::<V>(a, b, c));
            let portable = all_ops::<Portable>(a, b, c);
            assert_eq!(ours.len(), portable.len());
            for (k, (x, y)) in ours.iter().zip(&portable).enumerate() {
                // A NaN's sign and payload depend on operand order, which the compiler
                // may swap (and IEEE leaves open): any NaN matches any NaN.
                assert!(
                    x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()),
                    "operation {} lane {} on {a:?}, {b:?}, {c:?}: {x:e} vs {y:e}",
                    k / 8,
                    k % 8
                );
            }
        }
    }

    /// Every operation of the trait on `a`, `b`, `c`, as bit patterns in one list.
    #[inline(always)]
    fn all_ops<V: F32x8>(a: [f32; 8], b: [f32; 8], c: [f32; 8]) -> Vec<f32> {
        let (x, y, z) = (V::from_array(a), V::from_array(b), V::from_array(c));
        let mask = x.lt(y);
        let vectors = [
            x + y,
            x - y,
            x * y,
            x / y,
            x & y,
            x ^ y,
            x.mul_add(y, z),
            x.mul_sub(y, z),
            x.mul_neg_add(y, z),
            x.max(y),
            x.min(y),
            x.floor(),
            x.ceil(),
            x.sqrt(),
            -x,
            x.ge(y),
            x.gt(y),
            x.le(y),
            x.lt(y),
            mask.select(x, z),
            x.add_bits(0xb4c0_007f),
            x.shl_bits_23(),
            V::splat(a[3]),
        ];
        let mut out: Vec<f32> = vectors.iter().flat_map(|v| v.to_array()).collect();
        out.push(x.reduce_add());
        let mut triples = [0.0f32; 24];
        for (k, v) in triples.iter_mut().enumerate() {
            *v = [a, b, c][k % 3][k / 3];
        }
        let channels = V::deinterleave3(&triples);
        channels.iter().for_each(|v| out.extend(v.to_array()));
        let mut back = [0.0f32; 24];
        V::interleave3(channels, &mut back);
        assert_eq!(
            back.map(f32::to_bits),
            triples.map(f32::to_bits),
            "interleave3"
        );
        out.extend(back);
        let each8 = V::reduce_add_each([x, y, z, x * y, -x, mask, z - x, y.sqrt()]);
        out.extend(each8.to_array());
        out.push(f32::from_bits(mask.bitmask()));
        let mut sum = x;
        sum += y;
        out.extend(sum.to_array());
        out
    }
}
