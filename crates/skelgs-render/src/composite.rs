//! Rasterizer pass 3 of 3: per tile, front-to-back alpha compositing with exactly the
//! rule of `docs/formats.md` ("Rasterization rule"), and its backward, which replays
//! each pixel back to front.
//!
//! Within a tile the loop runs Gaussian by Gaussian over the rows its footprint reaches,
//! each row two 8-lane halves (a half that the footprint misses is skipped), four rows of
//! a half at a time ([`Block`]), so the per-pixel arithmetic vectorises in both passes
//! and keeps the core busy; each pixel still sees its Gaussians in depth order, so the
//! result is the per-pixel rule.
//!
//! Both passes are generic over the 8-lane vector ([`F32x8`]) and run per tile row in
//! `skelgs_core::simd!`: with [`Avx2`](crate::f32x8) where the CPU has AVX2 and FMA,
//! with [`Portable`] elsewhere, the same bits either way.

use glam::Vec3;
use rayon::prelude::*;

use crate::ellipse::Chord;
#[cfg(target_arch = "x86_64")]
use crate::f32x8::Avx2;
use crate::f32x8::{each, F32x8, Portable};
use crate::project::{Projected, ScreenGrad, ALPHA_MIN, PREFETCH};
use crate::tiles::{split_by_offsets, TileBins, TILE};

/// Alpha is clamped to this before compositing.
pub const ALPHA_MAX: f32 = 0.99;
/// A pixel stops before the Gaussian that would take its transmittance to this or below.
pub const T_STOP: f32 = 1e-4;

/// The arithmetic of the per-pixel alpha, on eight pixels ([`F32x8`], both compositing
/// passes) or on one (`f32`, the scalar form the lanes are tested against bit for bit).
/// [`exp_nonpositive_lanes`] and [`pixel_alpha`] are written once over it, so every user
/// runs the same IEEE operations in the same order (a fused multiply-add is one rounded
/// operation on one lane as on eight, so it keeps the bits; Rust never contracts
/// `a * b + c` by itself) and the backward sees bit for bit the alphas, and the set of
/// contributing Gaussians, that the forward composited.
pub trait Lanes:
    Copy + std::ops::Add<Output = Self> + std::ops::Sub<Output = Self> + std::ops::Mul<Output = Self>
{
    /// Per-lane truth values.
    type Mask: Copy + std::ops::BitAnd<Output = Self::Mask>;
    fn splat(v: f32) -> Self;
    /// The larger of `self` and `bound`, and `bound` where `self` is NaN (`bound` never is).
    fn max_bound(self, bound: Self) -> Self;
    /// The smaller of `self` and `bound`, and `bound` where `self` is NaN (`bound` never is).
    fn min_bound(self, bound: Self) -> Self;
    fn ge(self, rhs: Self) -> Self::Mask;
    /// `self · a + b`, rounded once (one instruction with FMA, a library call without).
    fn mul_add(self, a: Self, b: Self) -> Self;
    /// `2^n` from `shifted = x log2(e) + 1.5·2^23`, whose low mantissa bits hold the
    /// integer n in two's complement, with integer arithmetic only (no float-to-int
    /// conversion, which would not vectorise).
    fn pow2_from_shifted(shifted: Self) -> Self;
}

/// 1.5 · 2^23: adding it rounds an f32 of magnitude below 2^22 to an integer.
const EXP_MAGIC: f32 = 12_582_912.0;

impl Lanes for f32 {
    type Mask = bool;
    #[inline(always)]
    fn splat(v: f32) -> f32 {
        v
    }
    // Written as selects, which compile to one `maxss` / `minss` (whose NaN rule is
    // `maxps`' / `minps`'); `f32::max` / `f32::min` agree on every value but cost a NaN
    // fix-up each.
    #[inline(always)]
    fn max_bound(self, bound: f32) -> f32 {
        if self > bound {
            self
        } else {
            bound
        }
    }
    #[inline(always)]
    fn min_bound(self, bound: f32) -> f32 {
        if self < bound {
            self
        } else {
            bound
        }
    }
    #[inline(always)]
    fn ge(self, rhs: f32) -> bool {
        self >= rhs
    }
    #[inline(always)]
    fn mul_add(self, a: f32, b: f32) -> f32 {
        f32::mul_add(self, a, b)
    }
    #[inline(always)]
    fn pow2_from_shifted(shifted: f32) -> f32 {
        f32::from_bits(
            (shifted
                .to_bits()
                .wrapping_sub(EXP_MAGIC.to_bits())
                .wrapping_add(127))
                << 23,
        )
    }
}

impl<V: F32x8> Lanes for V {
    type Mask = V;
    #[inline(always)]
    fn splat(v: f32) -> V {
        F32x8::splat(v)
    }
    #[inline(always)]
    fn max_bound(self, bound: V) -> V {
        // `maxps`: `self > bound ? self : bound`, so `bound` in NaN lanes of `self`.
        self.max(bound)
    }
    #[inline(always)]
    fn min_bound(self, bound: V) -> V {
        self.min(bound)
    }
    #[inline(always)]
    fn ge(self, rhs: V) -> V {
        F32x8::ge(self, rhs)
    }
    #[inline(always)]
    fn mul_add(self, a: V, b: V) -> V {
        F32x8::mul_add(self, a, b)
    }
    #[inline(always)]
    fn pow2_from_shifted(shifted: V) -> V {
        // (bits − magic + 127) << 23, the subtraction and addition as one wrapping add.
        shifted
            .add_bits(127u32.wrapping_sub(EXP_MAGIC.to_bits()))
            .shl_bits_23()
    }
}

/// Rows of a tile processed together, one 8-lane vector each. The per-pixel arithmetic is
/// one long chain of dependent operations (the exponential's polynomial above all), so a
/// loop over one vector at a time waits on latency; four independent rows in flight keep
/// the core busy (the forward 1.4× faster than one row at a time on a 2-core Zen 1, 10k
/// Gaussians at 512²; two rows measured in between).
const BLOCK: usize = 4;

/// A tile's rows, padded so that a block starting at any row of the tile stays in bounds.
const PADDED: usize = TILE + BLOCK - 1;

/// `BLOCK` rows of eight pixels: the [`Lanes`] of both compositing loops.
#[derive(Clone, Copy, Debug)]
pub struct Block<V>(pub [V; BLOCK]);

macro_rules! block_op {
    ($trait:ident, $method:ident) => {
        impl<V: F32x8> std::ops::$trait for Block<V> {
            type Output = Block<V>;
            #[inline(always)]
            fn $method(self, rhs: Block<V>) -> Block<V> {
                Block(each(|i| self.0[i].$method(rhs.0[i])))
            }
        }
    };
}
block_op!(Add, add);
block_op!(Sub, sub);
block_op!(Mul, mul);
block_op!(Div, div);
block_op!(BitAnd, bitand);
block_op!(BitXor, bitxor);

impl<V: F32x8> Block<V> {
    #[inline(always)]
    fn map(self, f: impl Fn(V) -> V) -> Block<V> {
        Block(each(|i| f(self.0[i])))
    }
    #[inline(always)]
    fn zip(self, other: Block<V>, f: impl Fn(V, V) -> V) -> Block<V> {
        Block(each(|i| f(self.0[i], other.0[i])))
    }
    /// Lanes of `on_true` where `self` (a mask) is set, else of `on_false`.
    #[inline(always)]
    fn select(self, on_true: Block<V>, on_false: Block<V>) -> Block<V> {
        Block(each(|i| self.0[i].select(on_true.0[i], on_false.0[i])))
    }
    /// `select` written as `on_false ^ (mask & (on_true ^ on_false))`, the same bits: LLVM
    /// turns a select whose result is stored back where `on_false` was loaded from into a
    /// masked store (`vmaskmovps`), which is microcoded on AMD's Zen; with them the
    /// forward took 1.5× as long there.
    #[inline(always)]
    fn merge(self, on_true: Block<V>, on_false: Block<V>) -> Block<V> {
        Block(each(|i| {
            on_false.0[i] ^ (self.0[i] & (on_true.0[i] ^ on_false.0[i]))
        }))
    }
    /// `self · a − b`, rounded once.
    #[inline(always)]
    fn mul_sub(self, a: Block<V>, b: Block<V>) -> Block<V> {
        Block(each(|i| self.0[i].mul_sub(a.0[i], b.0[i])))
    }
    /// `b − self · a`, rounded once.
    #[inline(always)]
    fn mul_neg_add(self, a: Block<V>, b: Block<V>) -> Block<V> {
        Block(each(|i| self.0[i].mul_neg_add(a.0[i], b.0[i])))
    }
    #[inline(always)]
    fn lt(self, rhs: Block<V>) -> Block<V> {
        self.zip(rhs, V::lt)
    }
    #[inline(always)]
    fn le(self, rhs: Block<V>) -> Block<V> {
        self.zip(rhs, V::le)
    }
    /// Number of set lanes of a mask.
    #[inline(always)]
    fn count(self) -> usize {
        self.0
            .iter()
            .map(|m| m.bitmask().count_ones() as usize)
            .sum()
    }
    /// Whether no lane of a mask is set.
    #[inline(always)]
    fn none(self) -> bool {
        self.0.iter().fold(0, |bits, m| bits | m.bitmask()) == 0
    }
    /// Rows `r..r + BLOCK` of one half of a tile's state.
    #[inline(always)]
    fn load(rows: &[V; PADDED], r: usize) -> Block<V> {
        Block(each(|i| rows[r + i]))
    }
    #[inline(always)]
    fn store(self, rows: &mut [V; PADDED], r: usize) {
        rows[r..r + BLOCK].copy_from_slice(&self.0);
    }
}

impl<V: F32x8> Lanes for Block<V> {
    type Mask = Block<V>;
    #[inline(always)]
    fn splat(v: f32) -> Block<V> {
        Block([V::splat(v); BLOCK])
    }
    #[inline(always)]
    fn max_bound(self, bound: Block<V>) -> Block<V> {
        self.zip(bound, V::max_bound)
    }
    #[inline(always)]
    fn min_bound(self, bound: Block<V>) -> Block<V> {
        self.zip(bound, V::min_bound)
    }
    #[inline(always)]
    fn ge(self, rhs: Block<V>) -> Block<V> {
        self.zip(rhs, <V as Lanes>::ge)
    }
    #[inline(always)]
    fn mul_add(self, a: Block<V>, b: Block<V>) -> Block<V> {
        Block(each(|i| Lanes::mul_add(self.0[i], a.0[i], b.0[i])))
    }
    #[inline(always)]
    fn pow2_from_shifted(shifted: Block<V>) -> Block<V> {
        shifted.map(V::pow2_from_shifted)
    }
}

/// The mask of rows `r..r + BLOCK` of a tile: the rows whose bit is set in `rows`.
#[inline(always)]
fn rows_in<V: F32x8>(rows: u32, r: usize) -> Block<V> {
    Block(each(|i| {
        if rows >> (r + i) & 1 == 1 {
            V::splat(f32::from_bits(u32::MAX))
        } else {
            V::splat(0.0)
        }
    }))
}

/// `e^x` for `x ≤ 0`, to 1.8e-7 relative (Cody–Waite range reduction and a cubic
/// polynomial), branch-free so that it vectorises; on one or eight lanes with the
/// same bits. Arguments above 0 give 1, below −87 (and NaN) give `e^−87`.
#[inline(always)]
pub fn exp_nonpositive_lanes<T: Lanes>(x: T) -> T {
    let (poly, power) = exp_neg_parts(T::splat(0.0) - x);
    poly * power
}

/// `e^{−σ}` as the factors `(p, 2^n)` of [`exp_nonpositive_lanes`]`(−σ) = p · 2^n`, the
/// same bits, with σ clamped to `[0, 87]` (NaN to 87). The compositing loops scale
/// `2^n` by the opacity while `p` is evaluated, and clamp σ rather than `−σ`: two
/// operations fewer on the longest chain of the per-pixel arithmetic. (`p · 2^n` is
/// exact: `p` is within a factor of √2 of 1 and `2^n ≥ 2^−126`.)
#[inline(always)]
fn exp_neg_parts<T: Lanes>(sigma: T) -> (T, T) {
    let s = T::splat;
    let sigma = sigma.min_bound(s(87.0)).max_bound(s(0.0));
    // `x = −σ` is needed only by the reduction below, so it is off the chain.
    let x = s(0.0) - sigma;
    let shifted = sigma.mul_add(s(-std::f32::consts::LOG2_E), s(EXP_MAGIC));
    let n = shifted - s(EXP_MAGIC);
    let r = n.mul_add(s(2.121_944_4e-4), n.mul_add(s(-0.693_359_4), x));
    // e^r ≈ 1 + r + r² P(r) on |r| ≤ ln2/2, P cubic, its coefficients fitted here for the
    // least maximum relative error (1.0e-7 in exact arithmetic, 1.8e-7 evaluated in f32;
    // Cephes' quintic P is far closer than f32 resolves, for two more operations).
    let mut p = s(0.008_312_523);
    for c in [0.041_890_115, 0.166_671_14, 0.499_992_3] {
        p = p.mul_add(r, s(c));
    }
    (p.mul_add(r * r, r) + s(1.0), T::pow2_from_shifted(shifted))
}

/// [`exp_nonpositive_lanes`] on one float.
#[inline(always)]
pub fn exp_nonpositive(x: f32) -> f32 {
    exp_nonpositive_lanes(x)
}

/// One Gaussian at one pixel (or eight): the alpha of the rule of `docs/formats.md`.
#[derive(Clone, Copy, Debug)]
pub struct PixelAlpha<T: Lanes> {
    /// Falloff `σ = ½ (a dx² + c dy²) + b dx dy`.
    pub sigma: T,
    /// `e^{−σ}`.
    pub falloff: T,
    /// `o e^{−σ}`, before the clamp.
    pub raw: T,
    /// `min(raw, ALPHA_MAX)`, the alpha composited.
    pub alpha: T,
    /// Whether the Gaussian is composited here: `σ ≥ 0` and `alpha ≥ ALPHA_MIN` (false
    /// for a NaN σ). Whether the pixel's transmittance has already stopped is the
    /// caller's part (the forward's `T_STOP` test, the backward's `Rendered::last`).
    pub passes: T::Mask,
}

/// The alpha of a Gaussian with `conic` `(a, b, c)` and `opacity` at offset `(dx, dy)`
/// from its mean, the one implementation both compositing passes use.
#[inline(always)]
pub fn pixel_alpha<T: Lanes>(dx: T, dy: T, conic: [T; 3], opacity: T) -> PixelAlpha<T> {
    let sigma = sigma_of(dx, dy, conic);
    let (poly, power) = exp_neg_parts(sigma);
    let falloff = poly * power;
    // `o (p 2^n)` with `o 2^n` formed beside the polynomial: the same bits as
    // `o · falloff` wherever `o 2^n` is a normal float, which it is wherever `raw` can
    // reach ALPHA_MIN (there `o 2^n > 1/(255 √2)`).
    let raw = poly * (opacity * power);
    let alpha = raw.min_bound(T::splat(ALPHA_MAX));
    let passes = sigma.ge(T::splat(0.0)) & alpha.ge(T::splat(ALPHA_MIN));
    PixelAlpha {
        sigma,
        falloff,
        raw,
        alpha,
        passes,
    }
}

/// The falloff exponent `σ = ½ (a dx² + c dy²) + b dx dy` of [`pixel_alpha`], as
/// `(b dx) dy + (½a dx² + ½c dy²)`: the compositing loops keep `dx` across a Gaussian's
/// rows, so its terms are computed once per half-row.
#[inline(always)]
pub fn sigma_of<T: Lanes>(dx: T, dy: T, conic: [T; 3]) -> T {
    let [ca, cb, cc] = conic;
    let half = T::splat(0.5);
    (cb * dx).mul_add(dy, half * ca * dx * dx + half * cc * dy * dy)
}

/// One Gaussian as seen from one tile, set up once per (tile, Gaussian) pair.
struct TileSplat {
    mean: [f32; 2],
    conic: [f32; 3],
    opacity: f32,
    colour: Vec3,
    sigma_limit: f32,
    /// Tile rows its bounding box reaches (inclusive).
    rows: (usize, usize),
    /// Pixel columns of the tile its bounding box reaches (inclusive).
    columns: (usize, usize),
}

impl TileSplat {
    /// The Gaussian `id` as seen from the tile whose first pixel is `(x0, y0)`, with
    /// `rows_in_tile` pixel rows.
    #[inline(always)]
    fn new(proj: &Projected, id: usize, x0: usize, y0: usize, rows_in_tile: usize) -> TileSplat {
        let s = &proj.splats[id];
        let b = s.bounds;
        let r0 = (b[1] as usize).max(y0) - y0;
        let r1 = (b[3] as usize).min(y0 + rows_in_tile - 1) - y0;
        let c0 = (b[0] as usize).max(x0) - x0;
        let c1 = (b[2] as usize).min(x0 + TILE - 1) - x0;
        TileSplat {
            mean: s.mean,
            conic: s.conic,
            opacity: s.opacity,
            colour: Vec3::from_array(s.colour),
            sigma_limit: s.sigma_limit,
            rows: (r0, r1),
            columns: (c0, c1),
        }
    }

    /// The tile rows of the bounding box, bit r for row r.
    fn box_rows(&self) -> u32 {
        (u32::MAX >> (31 - self.rows.1)) & (u32::MAX << self.rows.0)
    }

    /// The offset from the mean of lane 0's pixel centre in the tile starting at `x0`.
    #[inline(always)]
    fn dx0(&self, x0: usize) -> f32 {
        x0 as f32 + 0.5 - self.mean[0]
    }

    /// The pixel offsets `dx` of half `h` of the tile starting at `x0` (every row alike).
    #[inline(always)]
    fn dx<V: F32x8>(&self, x0: usize, h: usize) -> Block<V> {
        Block([V::splat(self.dx0(x0)) + lanes(h); BLOCK])
    }

    /// The pixel offsets `dy` of rows `r..r + BLOCK`, for the forward, from the tile's
    /// row centres: a broadcast and a subtraction per row, where converting the row
    /// number (with a branch on its sign, as a `usize`) was 7 % of an evaluated block's
    /// instructions (`tools/count_instructions.py`). The same bits: `y + 0.5` is exact.
    #[inline(always)]
    fn dy<V: F32x8>(&self, centres: &RowCentres, r: usize) -> Block<V> {
        let mean = V::splat(self.mean[1]);
        Block(each(|i| V::splat(centres[r + i]) - mean))
    }

    /// The same offsets for every row of the tile (and the padding rows after it), for
    /// the backward: a vector's worth at a time, once per pair, where converting each
    /// block's row numbers was a sixth of its instructions. The same bits, since the
    /// row's centre `y + 0.5` is exact either way. In the forward, this and
    /// [`blocks`] together were slower (8.04 against 7.45 ms at 10k and 512²,
    /// nine interleaved rounds). Their squares come with them.
    #[inline(always)]
    fn dy_rows<V: F32x8>(&self, y0: usize) -> (RowOffsets, RowOffsets) {
        let (centre, mean) = (V::splat(y0 as f32 + 0.5), V::splat(self.mean[1]));
        let (mut dys, mut squares) = ([0.0; 3 * HALF], [0.0; 3 * HALF]);
        for v in 0..3 {
            let dy = (centre + V::from_array(ROWS[v])) - mean;
            dys[HALF * v..HALF * (v + 1)].copy_from_slice(&dy.to_array());
            squares[HALF * v..HALF * (v + 1)].copy_from_slice(&(dy * dy).to_array());
        }
        (dys, squares)
    }

    /// Per 8-lane half of the tile starting at `(x0, y0)`, the rows (bit r for tile row
    /// r) whose pixels can pass the rule: those where the ellipse's chord meets the half
    /// within the bounding box (all rows at once, eight per vector). A pixel outside cannot pass, so skipping it changes nothing. Only
    /// the backward asks: its per-pixel work is several times the forward's, so the test
    /// pays there (measured on the donut at 512²), while in the forward it cost as much as
    /// it saved; the forward skips only the halves that the bounding box misses.
    #[inline(always)]
    fn reached_rows<V: F32x8>(&self, chord: &Chord, x0: usize, y0: usize) -> [u32; 2] {
        let (dx0, mean_y) = (self.dx0(x0), self.mean[1]);
        let (c0, c1) = (self.columns.0 as f32, self.columns.1 as f32);
        let mut halves = [0u32; 2];
        for v in 0..2 {
            let dy = (V::splat(y0 as f32) + lanes(v)) + V::splat(0.5 - mean_y);
            let (lo, hi, reached) = chord.spans(dy);
            // A thousandth of a pixel covers the rounding of `dx0 + l` and of the span.
            let first = (lo - V::splat(dx0 + 1e-3)).ceil().max(V::splat(c0));
            let last = (hi - V::splat(dx0 - 1e-3)).floor().min(V::splat(c1));
            let meets = reached & first.le(last);
            let bits = [
                meets & first.lt(V::splat(HALF as f32)),
                meets & F32x8::ge(last, V::splat(HALF as f32)),
            ];
            for h in 0..2 {
                halves[h] |= bits[h].bitmask() << (HALF * v);
            }
        }
        halves.map(|rows| rows & self.box_rows())
    }
}

/// Lanes of one vector: a tile row is two of them.
const HALF: usize = 8;

/// Row numbers 0..24 as floats, a vector each: a tile's rows and its padding.
const ROWS: [[f32; HALF]; 3] = {
    let mut rows = [[0.0; HALF]; 3];
    let mut r = 0;
    while r < 3 * HALF {
        rows[r / HALF][r % HALF] = r as f32;
        r += 1;
    }
    rows
};

/// The `dy` of each row of a tile and its padding ([`TileSplat::dy_rows`]).
type RowOffsets = [f32; 3 * HALF];

/// The pixel centre `y + 0.5` of each row of a tile and its padding.
type RowCentres = [f32; PADDED];

/// The first row of each block of rows from the lowest to the highest row set in
/// `rows` (bit r for tile row r, not 0): a plain range, where `step_by`'s loop kept
/// extra counters. Rows between set ones are the mask's to skip.
#[inline(always)]
fn blocks(rows: u32) -> impl Iterator<Item = usize> {
    debug_assert_ne!(rows, 0);
    let first = rows.trailing_zeros() as usize;
    let last = 31 - rows.leading_zeros() as usize;
    (0..(last - first) / BLOCK + 1).map(move |b| first + BLOCK * b)
}

/// The `dy` of rows `r..r + BLOCK`, broadcast.
#[inline(always)]
fn dy_block<V: F32x8>(rows: &RowOffsets, r: usize) -> Block<V> {
    Block(each(|i| V::splat(rows[r + i])))
}

/// The pixel offsets of half `h` of a tile row: a load from a table. Built by eight
/// conversions per call, they cost the forward's per-pair set-up a tenth of its time on
/// the donut fixture.
#[inline(always)]
fn lanes<V: F32x8>(h: usize) -> V {
    const OFFSETS: [[f32; HALF]; 2] = [
        [0., 1., 2., 3., 4., 5., 6., 7.],
        [8., 9., 10., 11., 12., 13., 14., 15.],
    ];
    V::from_array(OFFSETS[h])
}

/// A whole half's run of a row slice (N values per pixel, eight pixels), as an array.
#[inline(always)]
fn whole<T, const N: usize>(run: &mut [T]) -> &mut [T; N] {
    run.try_into().expect("a whole half")
}

/// A half's run of a row slice (N values per pixel, eight pixels) as an array, zero past
/// its end where the image's edge cuts the half (there a zero transmittance and gradient
/// change nothing). A whole half is one copy of known length.
#[inline(always)]
fn padded_half<T: Copy + Default, const N: usize>(run: &[T]) -> [T; N] {
    if let Ok(whole) = <&[T; N]>::try_from(run) {
        *whole
    } else {
        let mut padded = [T::default(); N];
        padded[..run.len()].copy_from_slice(run);
        padded
    }
}

/// Output buffers of one forward pass and the state its backward needs.
#[derive(Clone, Debug, Default)]
pub struct Rendered {
    /// `[H,W,3]` colour composited over the background.
    pub image: Vec<f32>,
    /// `[H,W]` `1 − T`.
    pub alpha: Vec<f32>,
    /// `[H,W]` final transmittance T.
    pub transmittance: Vec<f32>,
    /// `[H,W]` the tile-list position of the Gaussian before which the pixel stopped, or
    /// the list's length where it did not: the backward replays the Gaussians before it.
    /// (Those after the last one composited, up to there, do not pass the rule at the
    /// pixel, so the backward finds them no gradient, and the forward keeps no per-pixel
    /// record of the last one composited: updating it was a tenth of its operations.)
    pub last: Vec<u32>,
}

/// Composites every tile (parallel over tile rows).
pub fn forward(
    bins: &TileBins,
    proj: &Projected,
    width: usize,
    height: usize,
    background: Vec3,
    rendered: &mut Rendered,
) {
    let n = width * height;
    rendered.image.resize(3 * n, 0.0);
    rendered.alpha.resize(n, 0.0);
    rendered.transmittance.resize(n, 0.0);
    rendered.last.resize(n, 0);
    let band = TILE * width;
    rendered
        .image
        .par_chunks_mut(3 * band)
        .zip(rendered.alpha.par_chunks_mut(band))
        .zip(rendered.transmittance.par_chunks_mut(band))
        .zip(rendered.last.par_chunks_mut(band))
        .enumerate()
        .for_each(|(row, (((image, alpha), trans), last))| {
            let out = RowOut {
                image,
                alpha,
                trans,
                last,
            };
            skelgs_core::simd!(V, Avx2, Portable => {
                forward_row::<V>(bins, proj, row, (width, height), background, out)
            })
        });
}

/// One band of tile rows of the forward's outputs.
struct RowOut<'a> {
    image: &'a mut [f32],
    alpha: &'a mut [f32],
    trans: &'a mut [f32],
    last: &'a mut [u32],
}

/// The forward of tile row `row` into its band of the outputs.
#[inline(always)]
fn forward_row<V: F32x8>(
    bins: &TileBins,
    proj: &Projected,
    row: usize,
    (width, height): (usize, usize),
    background: Vec3,
    out: RowOut,
) {
    let y0 = row * TILE;
    let rows = TILE.min(height - y0);
    // One tile's state, reused by the row's tiles (returning it would copy 6 KiB).
    let mut state: TileState<V> = (
        [[V::splat(0.0); PADDED]; 2],
        [[[V::splat(0.0); PADDED]; 2]; 3],
        [[V::splat(0.0); PADDED]; 2],
    );
    for tx in 0..bins.tiles_x {
        let x0 = tx * TILE;
        let cols = TILE.min(width - x0);
        composite_tile(
            bins.tile(row * bins.tiles_x + tx),
            proj,
            (x0, y0),
            (cols, rows),
            &mut state,
        );
        let (trans, colour, last) = &state;
        // Straight from the halves' vectors into the row slices.
        for r in 0..rows {
            let q0 = r * width + x0;
            let image = &mut out.image[3 * q0..3 * (q0 + cols)];
            let alpha = &mut out.alpha[q0..q0 + cols];
            let trans_out = &mut out.trans[q0..q0 + cols];
            let last_out = &mut out.last[q0..q0 + cols];
            for h in 0..cols.div_ceil(HALF) {
                let lanes = HALF * h..(HALF * h + HALF).min(cols);
                let t = trans[h][r];
                let rgb: [V; 3] = each(|c| colour[c][h][r] + t * V::splat(background[c]));
                let pixels = &mut image[3 * lanes.start..3 * lanes.end];
                let (alpha, trans_out) = (&mut alpha[lanes.clone()], &mut trans_out[lanes.clone()]);
                let last_out = &mut last_out[lanes];
                let k = last[h][r].to_array();
                if last_out.len() == HALF {
                    // A whole half as arrays of known length, which vectorise.
                    V::interleave3(rgb, whole(pixels));
                    *whole(alpha) = (V::splat(1.0) - t).to_array();
                    *whole(trans_out) = t.to_array();
                    *whole(last_out) = k.map(|k| k as u32);
                } else {
                    // Element loops, not `copy_from_slice`: a copy of a run this
                    // short whose length is not a constant is a call to memmove.
                    let (rgb, t) = (rgb.map(V::to_array), t.to_array());
                    let outs = pixels
                        .chunks_exact_mut(3)
                        .zip(alpha)
                        .zip(trans_out)
                        .zip(last_out);
                    for (l, (((px, a), t_out), k_out)) in outs.enumerate() {
                        for c in 0..3 {
                            px[c] = rgb[c][l];
                        }
                        *a = 1.0 - t[l];
                        *t_out = t[l];
                        *k_out = k[l] as u32;
                    }
                }
            }
        }
    }
}

/// Tile state per 8-lane half, as padded columns of rows (a block of rows is contiguous):
/// transmittance, colour, and [`Rendered::last`] (as floats, exact below 2^24).
type TileState<V> = ([[V; PADDED]; 2], [[[V; PADDED]; 2]; 3], [[V; PADDED]; 2]);

/// Composites the depth-sorted Gaussians `ids` over the tile whose first pixel is
/// `(x0, y0)` and which has `cols × rows` pixels in the image, into `state`.
#[inline(always)]
fn composite_tile<V: F32x8>(
    ids: &[u32],
    proj: &Projected,
    (x0, y0): (usize, usize),
    (cols, rows): (usize, usize),
    (trans, colour, last): &mut TileState<V>,
) {
    // `alive` is a lane mask; padding rows are never alive.
    let zero = V::splat(0.0);
    *trans = [[V::splat(1.0); PADDED]; 2];
    *colour = [[[zero; PADDED]; 2]; 3];
    *last = [[zero; PADDED]; 2];
    let mut alive = [[zero; PADDED]; 2];
    for (h, half) in alive.iter_mut().enumerate() {
        let mask = V::splat(cols as f32).gt(lanes(h));
        half[..rows].fill(mask);
    }
    let mut remaining = rows * cols;
    let t_stop = Block::splat(T_STOP);
    let centres: RowCentres = each(|j| (y0 + j) as f32 + 0.5);
    for (k, &id) in ids.iter().enumerate() {
        if remaining == 0 {
            break;
        }
        if let Some(&ahead) = ids.get(k + PREFETCH) {
            proj.prefetch(ahead as usize);
        }
        let s = TileSplat::new(proj, id as usize, x0, y0, rows);
        let limit = Block::splat(s.sigma_limit);
        let conic: [Block<V>; 3] = each(|i| Block::splat(s.conic[i]));
        let opacity = Block::splat(s.opacity);
        let col: [Block<V>; 3] = each(|c| Block::splat(s.colour[c]));
        let (h0, h1) = (s.columns.0 / HALF, s.columns.1 / HALF);
        // The last block can reach past the box's rows. No mask is needed there: the
        // box holds every pixel that can pass the rule (docs/formats.md), so the rule
        // rejects the pixels outside it, and padding rows are never alive.
        for h in h0..=h1 {
            let dx = s.dx(x0, h);
            for r in (s.rows.0..=s.rows.1).step_by(BLOCK) {
                let live = Block::load(&alive[h], r);
                if live.none() {
                    continue;
                }
                let dy = s.dy(&centres, r);
                // Rows the ellipse misses cost only their σ.
                if (live & sigma_of(dx, dy, conic).le(limit)).none() {
                    continue;
                }
                let px = pixel_alpha(dx, dy, conic, opacity);
                let ok = live & px.passes;
                // The alpha where the Gaussian is composited unless the pixel
                // stops, 0 elsewhere: there `t · (1 − 0)` and `0 · t` leave the
                // pixel exactly as it was, so the common case needs no select.
                let a = ok & px.alpha;
                let t = Block::load(&trans[h], r);
                let t_next = a.mul_neg_add(t, t);
                // Live pixels have t above T_STOP, so only lanes of `ok` stop.
                let stop = t_next.le(t_stop);
                // The colour's weight: `a t` where nothing stops (`a` is already 0
                // outside `ok`), and 0 too where the pixel stops.
                let (w, t_kept) = if stop.none() {
                    (a * t, t_next)
                } else {
                    (Block::load(&alive[h], r) ^ stop).store(&mut alive[h], r);
                    stop.merge(Block::splat(k as f32), Block::load(&last[h], r))
                        .store(&mut last[h], r);
                    remaining -= stop.count();
                    ((ok ^ stop) & (a * t), stop.merge(t, t_next))
                };
                for c in 0..3 {
                    w.mul_add(col[c], Block::load(&colour[c][h], r))
                        .store(&mut colour[c][h], r);
                }
                t_kept.store(&mut trans[h], r);
            }
        }
    }
    // The pixels that did not stop replay the whole list.
    let end = V::splat(ids.len() as f32);
    for (last, alive) in last.iter_mut().zip(&alive) {
        for (k, alive) in last.iter_mut().zip(alive) {
            *k = alive.select(end, *k);
        }
    }
}

/// Gradients of the loss with respect to each (tile, Gaussian) pair's screen quantities,
/// written to `pair_grads` (`[intersections, 9]`, [`ScreenGrad`] layout), parallel over tile rows.
#[allow(clippy::too_many_arguments)]
pub fn backward(
    bins: &TileBins,
    proj: &Projected,
    width: usize,
    height: usize,
    background: Vec3,
    rendered: &Rendered,
    d_image: &[f32],
    d_alpha: &[f32],
    pair_grads: &mut Vec<f32>,
) {
    // Every slot is written below (those of Gaussians no pixel reached as zeros), so
    // the buffer is not cleared first (zeroing 2 MB, at 10k Gaussians and 512², was
    // 1.5 % of a step's samples).
    pair_grads.resize(ScreenGrad::FLOATS * bins.intersections(), 0.0);
    let row_offsets: Vec<usize> = (0..=bins.tiles_y)
        .map(|r| ScreenGrad::FLOATS * bins.offsets[r * bins.tiles_x])
        .collect();
    let pass = BackwardPass {
        bins,
        proj,
        width,
        height,
        background,
        rendered,
        d_image,
        d_alpha,
    };
    split_by_offsets(pair_grads, &row_offsets)
        .into_par_iter()
        .enumerate()
        .for_each(|(row, out)| {
            skelgs_core::simd!(V, Avx2, Portable => backward_row::<V>(&pass, row, out))
        });
}

/// What the backward of every tile row reads.
struct BackwardPass<'a> {
    bins: &'a TileBins,
    proj: &'a Projected,
    width: usize,
    height: usize,
    background: Vec3,
    rendered: &'a Rendered,
    d_image: &'a [f32],
    d_alpha: &'a [f32],
}

/// The backward of tile row `row`: its pairs' gradients into `out`.
#[inline(always)]
fn backward_row<V: F32x8>(pass: &BackwardPass, row: usize, out: &mut [f32]) {
    const F: usize = ScreenGrad::FLOATS;
    let BackwardPass {
        bins,
        proj,
        width,
        height,
        background,
        rendered,
        d_image,
        d_alpha,
    } = *pass;
    let zero = V::splat(0.0);
    let y0 = row * TILE;
    let rows = TILE.min(height - y0);
    let row_start = bins.offsets[row * bins.tiles_x];
    for tx in 0..bins.tiles_x {
        let x0 = tx * TILE;
        let cols = TILE.min(width - x0);
        let tile = row * bins.tiles_x + tx;
        // Per pixel, as the halves' padded columns of 8-lane vectors:
        // transmittance in front of the current Gaussian, dL/dC, dL/dT_final, and
        // the end of its replay, `Rendered::last` (as a float, exact below 2^24; 0
        // outside the image); then the colour composited behind it, as its
        // dot product with dL/dC: the gradient needs only that, and it is updated as
        // the colour is (`a c + (1 − a) b`), with a third of the operations.
        let mut trans = [[zero; PADDED]; 2];
        let mut d_col = [[[zero; PADDED]; 2]; 3];
        let mut d_trans_final = [[zero; PADDED]; 2];
        let mut last = [[zero; PADDED]; 2];
        for r in 0..rows {
            let q0 = (y0 + r) * width + x0;
            let t_row = &rendered.transmittance[q0..q0 + cols];
            let g_row = &d_image[3 * q0..3 * (q0 + cols)];
            let a_row = &d_alpha[q0..q0 + cols];
            let k_row = &rendered.last[q0..q0 + cols];
            for h in 0..cols.div_ceil(HALF) {
                let (q, len) = (HALF * h, HALF.min(cols - HALF * h));
                let (t_half, a_half) = (&t_row[q..q + len], &a_row[q..q + len]);
                let (g_half, k_half) = (&g_row[3 * q..3 * (q + len)], &k_row[q..q + len]);
                let t = V::from_array(padded_half(t_half));
                let g = V::deinterleave3(&padded_half(g_half));
                // image = C + T bg and alpha = 1 − T give dL/dT = g·bg − dL/dalpha
                // (the dot in `Vec3::dot`'s order, (x x' + y y') + z z').
                let bg: [V; 3] = each(|c| V::splat(background[c]));
                let dot = g[0] * bg[0] + g[1] * bg[1] + g[2] * bg[2];
                trans[h][r] = t;
                for c in 0..3 {
                    d_col[c][h][r] = g[c];
                }
                d_trans_final[h][r] = t * (dot - V::from_array(padded_half(a_half)));
                last[h][r] = V::from_array(padded_half::<u32, HALF>(k_half).map(|k| k as f32));
            }
        }
        let k_end = last
            .iter()
            .flatten()
            .fold(zero, |m, v| m.max(*v))
            .to_array()
            .into_iter()
            .fold(0.0, f32::max) as usize;
        let mut behind = [[zero; PADDED]; 2];
        let ids = bins.tile(tile);
        // Gaussians from every pixel's end on pass no gradient.
        let tile_start = bins.offsets[tile] - row_start;
        out[F * (tile_start + k_end)..F * (tile_start + ids.len())].fill(0.0);
        let zeros = Block::splat(0.0);
        for k in (0..k_end).rev() {
            if let Some(&ahead) = k.checked_sub(PREFETCH).map(|a| &ids[a]) {
                proj.prefetch(ahead as usize);
            }
            let s = TileSplat::new(proj, ids[k] as usize, x0, y0, rows);
            let chord = Chord::new(s.conic, s.sigma_limit);
            let reached = s.reached_rows::<V>(&chord, x0, y0);
            let (dys, dy2s) = s.dy_rows::<V>(y0);
            let conic: [Block<V>; 3] = each(|i| Block::splat(s.conic[i]));
            let opacity = Block::splat(s.opacity);
            let col: [Block<V>; 3] = each(|c| Block::splat(s.colour[c]));
            let k32 = Block::splat(k as f32);
            // The first eight sums as lanes, then the ninth.
            let (mut sums, mut sum_e) = (zero, 0.0f32);
            for h in 0..2 {
                // A half no row of which is reached adds nothing: +0 to sums that
                // start at +0 leaves every bit.
                if reached[h] == 0 {
                    continue;
                }
                // Per lane, summed over the rows: e, e dy, e dy² (e = −dσ), then
                // w dL/dC (three). `dx` is the same in every row of a half, so its
                // moments come from these at the end, and dL/dopacity is Σ e / o.
                let mut acc = [zero; 6];
                let dx = s.dx(x0, h);
                // From the first row the chord reaches to its last, which can be
                // fewer blocks than the box's rows take.
                for r in blocks(reached[h]) {
                    let in_chord = rows_in(reached[h], r);
                    let wanted = in_chord & k32.lt(Block::load(&last[h], r));
                    if wanted.none() {
                        continue;
                    }
                    let dy = dy_block(&dys, r);
                    let px = pixel_alpha(dx, dy, conic, opacity);
                    let (raw, a) = (px.raw, px.alpha);
                    let valid = wanted & px.passes;
                    // The alpha where this Gaussian was composited, 0 elsewhere,
                    // where the updates below then leave the pixel exactly as it
                    // was (`t · 1`, `0 · c + 1 · b`): no selects needed.
                    let a = valid & a;
                    let one_minus = Block::splat(1.0) - a;
                    let inv = Block::splat(1.0) / one_minus;
                    // Transmittance in front of this Gaussian.
                    let t_behind = Block::load(&trans[h], r);
                    let t = t_behind * inv;
                    let b = Block::load(&behind[h], r);
                    let gc: [Block<V>; 3] = each(|c| Block::load(&d_col[c][h], r));
                    let cg = col[2].mul_add(gc[2], col[1].mul_add(gc[1], col[0] * gc[0]));
                    let dot = cg - b;
                    let d_a = t.mul_sub(dot, Block::load(&d_trans_final[h], r) * inv);
                    let w = a * t;
                    // The clamp at 0.99 passes no gradient where it is active.
                    let d_raw = (valid & raw.lt(Block::splat(ALPHA_MAX))).select(d_a, zeros);
                    let e = raw * d_raw;
                    let dy2 = dy_block(&dy2s, r);
                    for i in 0..BLOCK {
                        acc[0] += e.0[i];
                        acc[1] = e.0[i].mul_add(dy.0[i], acc[1]);
                        acc[2] = e.0[i].mul_add(dy2.0[i], acc[2]);
                        for c in 0..3 {
                            acc[3 + c] = w.0[i].mul_add(gc[c].0[i], acc[3 + c]);
                        }
                    }
                    a.mul_add(cg, one_minus * b).store(&mut behind[h], r);
                    t.store(&mut trans[h], r);
                }
                // dσ/d(mean, conic) are linear in dσ·(dx, dy, dx², dx dy, dy²).
                let dx = dx.0[0];
                let moments = [
                    -(dx * acc[0]),
                    -acc[1],
                    -(dx * dx * acc[0]),
                    -(dx * acc[1]),
                    -acc[2],
                ];
                let [m0, m1, m2, m3, m4] = moments;
                sums += V::reduce_add_each([m0, m1, m2, m3, m4, acc[3], acc[4], acc[5]]);
                sum_e += acc[0].reduce_add();
            }
            // Sums in a fixed order, so the result does not depend on which halves
            // were skipped; then the moments to the mean and conic.
            let mut all = [0.0f32; F];
            all[..8].copy_from_slice(&sums.to_array());
            // raw = o e^{−σ}, so dL/do = Σ e^{−σ} d_raw = Σ e / o; with o = 0 no pixel
            // passes, and nothing is summed.
            all[8] = if s.opacity > 0.0 {
                sum_e / s.opacity
            } else {
                0.0
            };
            let [sx, sy, sxx, sxy, syy, ..] = all;
            let [ca, cb, cc] = s.conic;
            let slot = F * (tile_start + k);
            out[slot] = -(ca * sx + cb * sy);
            out[slot + 1] = -(cb * sx + cc * sy);
            out[slot + 2] = 0.5 * sxx;
            out[slot + 3] = sxy;
            out[slot + 4] = 0.5 * syy;
            out[slot + 5..slot + F].copy_from_slice(&all[5..]);
        }
    }
}

/// Sums the per-pair gradients into per-Gaussian screen gradients `[N, 9]`, in a fixed
/// order, so that results do not depend on the thread count.
pub fn reduce_pairs(bins: &TileBins, pair_grads: &[f32], n: usize, screen: &mut Vec<f32>) {
    const F: usize = ScreenGrad::FLOATS;
    screen.clear();
    screen.resize(F * n, 0.0);
    for (pair, &id) in pair_grads.chunks_exact(F).zip(&bins.ids) {
        let dst = &mut screen[F * id as usize..F * id as usize + F];
        for (d, s) in dst.iter_mut().zip(pair) {
            *d += s;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_exp_is_accurate() {
        let mut worst = 0.0f64;
        for i in 0..=200_000 {
            let x = -87.0 * i as f32 / 200_000.0;
            let rel = ((exp_nonpositive(x) as f64 - (x as f64).exp()) / (x as f64).exp()).abs();
            worst = worst.max(rel);
        }
        assert!(worst < 2e-7, "max relative error {worst}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert!(exp_nonpositive(-1000.0) < 1e-37);
    }

    #[test]
    fn vector_exp_is_bitwise_the_scalar_exp() {
        for i in 0..100_000 {
            let base = -90.0 * i as f32 / 100_000.0;
            let x: [f32; 8] = std::array::from_fn(|j| base - j as f32 * 1.7e-4);
            let v = exp_nonpositive_lanes(Portable::from_array(x)).to_array();
            for j in 0..8 {
                assert_eq!(
                    v[j].to_bits(),
                    exp_nonpositive(x[j]).to_bits(),
                    "x = {}",
                    x[j]
                );
            }
        }
    }
}
