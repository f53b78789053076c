//! Rasterizer pass 3 of 3: per tile, front-to-back alpha compositing with exactly the
//! rule of `docs/formats.md` ("Rasterization rule"), and its backward, which replays
//! each pixel back to front.
//!
//! Within a tile the loop runs Gaussian by Gaussian over the rows its footprint reaches,
//! each row two 8-lane vectors (a half that the footprint misses is skipped), so the
//! per-pixel arithmetic vectorises in both passes; each pixel still sees its Gaussians in
//! depth order, so the result is the per-pixel rule.

use glam::Vec3;
use rayon::prelude::*;
use wide::{f32x8, u32x8};

use crate::ellipse::Chord;
use crate::project::{Projected, ScreenGrad, ALPHA_MIN};
use crate::tiles::{split_by_offsets, TileBins, TILE};

/// Alpha is clamped to this before compositing.
pub const ALPHA_MAX: f32 = 0.99;
/// A pixel stops before the Gaussian that would take its transmittance to this or below.
pub const T_STOP: f32 = 1e-4;

/// The arithmetic of the per-pixel alpha, on eight pixels (`f32x8`, both compositing
/// passes) or on one (`f32`, the scalar form the lanes are tested against bit for bit).
/// [`exp_nonpositive_lanes`] and [`pixel_alpha`] are written once over it, so every user
/// runs the same IEEE operations in the same order (no fused multiply-adds: Rust never
/// contracts `a * b + c`) and the backward sees bit for bit the alphas, and the set of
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

impl Lanes for f32x8 {
    type Mask = f32x8;
    #[inline(always)]
    fn splat(v: f32) -> f32x8 {
        f32x8::splat(v)
    }
    #[inline(always)]
    fn max_bound(self, bound: f32x8) -> f32x8 {
        // `wide`'s max is `maxps`, `self > bound ? self : bound` (so `bound` in NaN lanes
        // of `self`), plus a NaN test of `bound` that folds away for constants.
        self.max(bound)
    }
    #[inline(always)]
    fn min_bound(self, bound: f32x8) -> f32x8 {
        self.min(bound)
    }
    #[inline(always)]
    fn ge(self, rhs: f32x8) -> f32x8 {
        self.simd_ge(rhs)
    }
    #[inline(always)]
    fn pow2_from_shifted(shifted: f32x8) -> f32x8 {
        let bits: u32x8 = bytemuck::cast(shifted);
        let two_n = (bits - u32x8::splat(EXP_MAGIC.to_bits()) + u32x8::splat(127)) << 23;
        bytemuck::cast(two_n)
    }
}

/// `e^x` for `x ≤ 0`, accurate to about 1 ulp (Cody–Waite range reduction and the Cephes
/// minimax polynomial), branch-free so that it vectorises; on one or eight lanes with the
/// same bits. Arguments above 0 give 1, below −87 (and NaN) give `e^−87`.
#[inline(always)]
pub fn exp_nonpositive_lanes<T: Lanes>(x: T) -> T {
    let s = T::splat;
    let x = x.max_bound(s(-87.0)).min_bound(s(0.0));
    let shifted = x * s(std::f32::consts::LOG2_E) + s(EXP_MAGIC);
    let n = shifted - s(EXP_MAGIC);
    let r = x - n * s(0.693_359_4) + n * s(2.121_944_4e-4);
    let mut p = s(1.987_569_1e-4);
    p = p * r + s(1.398_199_9e-3);
    p = p * r + s(8.333_452e-3);
    p = p * r + s(4.166_579_6e-2);
    p = p * r + s(1.666_666_5e-1);
    p = p * r + s(0.5);
    let e = p * r * r + r + s(1.0);
    e * T::pow2_from_shifted(shifted)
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
    let [ca, cb, cc] = conic;
    let sigma = T::splat(0.5) * (ca * dx * dx + cc * dy * dy) + cb * dx * dy;
    let falloff = exp_nonpositive_lanes(T::splat(0.0) - sigma);
    let raw = opacity * falloff;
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

/// What one Gaussian contributes, gathered once per tile.
struct Splat {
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

impl Splat {
    /// The Gaussian `id` as seen from the tile whose first pixel is `(x0, y0)`, with
    /// `rows_in_tile` pixel rows.
    fn new(proj: &Projected, id: usize, x0: usize, y0: usize, rows_in_tile: usize) -> Splat {
        let b = &proj.bounds[4 * id..4 * id + 4];
        let r0 = (b[1] as usize).max(y0) - y0;
        let r1 = (b[3] as usize).min(y0 + rows_in_tile - 1) - y0;
        let c0 = (b[0] as usize).max(x0) - x0;
        let c1 = (b[2] as usize).min(x0 + TILE - 1) - x0;
        Splat {
            mean: [proj.means2d[2 * id], proj.means2d[2 * id + 1]],
            conic: [
                proj.conics[3 * id],
                proj.conics[3 * id + 1],
                proj.conics[3 * id + 2],
            ],
            opacity: proj.opacities[id],
            colour: Vec3::from_slice(&proj.colours[3 * id..3 * id + 3]),
            sigma_limit: proj.sigma_limits[id],
            rows: (r0, r1),
            columns: (c0, c1),
        }
    }

    /// The 8-lane halves (inclusive) of the tile row at offset `dy` whose pixels can pass
    /// the rule, when lane `l`'s pixel centre is at offset `dx0 + l`: those of the
    /// ellipse's chord within the bounding box. A pixel outside cannot pass, so skipping
    /// it changes nothing. Only the backward tests each row: its per-pixel work is several
    /// times the forward's, so the test pays there (measured on the donut at 512²), while
    /// in the forward it cost as much as it saved; the forward skips only the halves that
    /// the bounding box misses.
    #[inline(always)]
    fn row_halves(&self, chord: &Chord, dx0: f32, dy: f32) -> Option<(usize, usize)> {
        let (lo, hi) = chord.span(dy)?;
        // A thousandth of a pixel covers the rounding of `dx0 + l` and of the span.
        let first = (lo - dx0 - 1e-3).ceil().max(self.columns.0 as f32);
        let last = (hi - dx0 + 1e-3).floor().min(self.columns.1 as f32);
        (first <= last).then(|| (first as usize / HALF, last as usize / HALF))
    }
}

/// Lanes of one vector: a tile row is two of them.
const HALF: usize = 8;

/// The pixel offsets of a tile row's two halves.
const LANES: [f32x8; 2] = [
    f32x8::new([0., 1., 2., 3., 4., 5., 6., 7.]),
    f32x8::new([8., 9., 10., 11., 12., 13., 14., 15.]),
];

/// 16 floats as a row of two 8-lane vectors.
fn join_lanes(row: &[f32; TILE]) -> [f32x8; 2] {
    [
        f32x8::from(<[f32; HALF]>::try_from(&row[..HALF]).unwrap()),
        f32x8::from(<[f32; HALF]>::try_from(&row[HALF..]).unwrap()),
    ]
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
    /// `[H,W]` one past the tile-list position of the last Gaussian composited.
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
        .for_each(|(row, (((image, alpha), trans_out), last_out))| {
            let y0 = row * TILE;
            let rows = TILE.min(height - y0);
            for tx in 0..bins.tiles_x {
                let x0 = tx * TILE;
                let cols = TILE.min(width - x0);
                // Tile state as rows of two 8-lane vectors. `last` holds list positions as
                // floats (exact below 2^24) and `alive` is a lane mask.
                let mut trans = [[f32x8::ONE; 2]; TILE];
                let mut colour = [[[f32x8::ZERO; 2]; TILE]; 3];
                let mut last = [[f32x8::ZERO; 2]; TILE];
                let mut alive = [[f32x8::ZERO; 2]; TILE];
                for row in alive.iter_mut().take(rows) {
                    for (h, mask) in row.iter_mut().enumerate() {
                        *mask = f32x8::splat(cols as f32).simd_gt(LANES[h]);
                    }
                }
                let mut remaining = rows * cols;
                let t_stop = f32x8::splat(T_STOP);
                for (k, &id) in bins.tile(row * bins.tiles_x + tx).iter().enumerate() {
                    if remaining == 0 {
                        break;
                    }
                    let s = Splat::new(proj, id as usize, x0, y0, rows);
                    let k1 = f32x8::splat((k + 1) as f32);
                    let conic = s.conic.map(f32x8::splat);
                    let opacity = f32x8::splat(s.opacity);
                    let col = [
                        f32x8::splat(s.colour.x),
                        f32x8::splat(s.colour.y),
                        f32x8::splat(s.colour.z),
                    ];
                    let dx0 = f32x8::splat(x0 as f32 + 0.5 - s.mean[0]);
                    let (h0, h1) = (s.columns.0 / HALF, s.columns.1 / HALF);
                    for r in s.rows.0..=s.rows.1 {
                        let dy = f32x8::splat((y0 + r) as f32 + 0.5 - s.mean[1]);
                        // A constant-bound loop, unrolled; a half the box misses is skipped.
                        for h in 0..2 {
                            if h < h0 || h > h1 {
                                continue;
                            }
                            let dx = dx0 + LANES[h];
                            let px = pixel_alpha(dx, dy, conic, opacity);
                            let a = px.alpha;
                            let t = trans[r][h];
                            let t_next = t * (f32x8::ONE - a);
                            let ok = alive[r][h] & px.passes;
                            let stop = ok & t_next.simd_le(t_stop);
                            let comp = ok & t_next.simd_gt(t_stop);
                            let w = comp.select(a * t, f32x8::ZERO);
                            for c in 0..3 {
                                colour[c][r][h] += w * col[c];
                            }
                            trans[r][h] = comp.select(t_next, t);
                            last[r][h] = comp.select(k1, last[r][h]);
                            alive[r][h] = stop.select(f32x8::ZERO, alive[r][h]);
                            remaining -= stop.to_bitmask().count_ones() as usize;
                        }
                    }
                }
                let trans = trans.map(split_lanes);
                let colour = colour.map(|plane| plane.map(split_lanes));
                let last = last.map(split_lanes);
                for r in 0..rows {
                    for lane in 0..cols {
                        let q = r * width + x0 + lane;
                        let t = trans[r][lane];
                        for c in 0..3 {
                            image[3 * q + c] = colour[c][r][lane] + t * background[c];
                        }
                        alpha[q] = 1.0 - t;
                        trans_out[q] = t;
                        last_out[q] = last[r][lane] as u32;
                    }
                }
            }
        });
}

/// A row of two 8-lane vectors as 16 floats.
fn split_lanes(row: [f32x8; 2]) -> [f32; TILE] {
    let (a, b) = (row[0].to_array(), row[1].to_array());
    std::array::from_fn(|i| if i < 8 { a[i] } else { b[i - 8] })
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
    const F: usize = ScreenGrad::FLOATS;
    pair_grads.clear();
    pair_grads.resize(F * bins.intersections(), 0.0);
    let row_offsets: Vec<usize> = (0..=bins.tiles_y)
        .map(|r| F * bins.offsets[r * bins.tiles_x])
        .collect();
    split_by_offsets(pair_grads, &row_offsets)
        .into_par_iter()
        .enumerate()
        .for_each(|(row, out)| {
            let y0 = row * TILE;
            let rows = TILE.min(height - y0);
            let row_start = bins.offsets[row * bins.tiles_x];
            for tx in 0..bins.tiles_x {
                let x0 = tx * TILE;
                let cols = TILE.min(width - x0);
                let tile = row * bins.tiles_x + tx;
                // Per pixel, as rows of two 8-lane vectors: transmittance in front of the
                // current Gaussian, the colour composited behind it (normalised by that
                // transmittance), dL/dC, dL/dT_final, and one past the last list position
                // composited (as a float, exact below 2^24; 0 outside the image).
                let mut trans = [[0.0f32; TILE]; TILE];
                let mut d_col = [[[0.0f32; TILE]; TILE]; 3];
                let mut d_trans_final = [[0.0f32; TILE]; TILE];
                let mut last = [[0.0f32; TILE]; TILE];
                let mut k_end = 0;
                for r in 0..rows {
                    for lane in 0..cols {
                        let q = (y0 + r) * width + x0 + lane;
                        let t = rendered.transmittance[q];
                        trans[r][lane] = t;
                        let g = Vec3::from_slice(&d_image[3 * q..3 * q + 3]);
                        for c in 0..3 {
                            d_col[c][r][lane] = g[c];
                        }
                        // image = C + T bg and alpha = 1 − T give dL/dT = g·bg − dL/dalpha.
                        d_trans_final[r][lane] = t * (g.dot(background) - d_alpha[q]);
                        last[r][lane] = rendered.last[q] as f32;
                        k_end = k_end.max(rendered.last[q] as usize);
                    }
                }
                let mut trans = trans.map(|row| join_lanes(&row));
                let d_col = d_col.map(|plane| plane.map(|row| join_lanes(&row)));
                let d_trans_final = d_trans_final.map(|row| join_lanes(&row));
                let last = last.map(|row| join_lanes(&row));
                let mut behind = [[[f32x8::ZERO; 2]; TILE]; 3];
                let ids = bins.tile(tile);
                let alpha_max = f32x8::splat(ALPHA_MAX);
                for k in (0..k_end).rev() {
                    let s = Splat::new(proj, ids[k] as usize, x0, y0, rows);
                    let mut acc = [[f32x8::ZERO; 2]; F];
                    let chord = Chord::new(s.conic, s.sigma_limit);
                    let dx_lane0 = x0 as f32 + 0.5 - s.mean[0];
                    let dx0 = f32x8::splat(dx_lane0);
                    let conic = s.conic.map(f32x8::splat);
                    let [ca, cb, cc] = conic;
                    let opacity = f32x8::splat(s.opacity);
                    let col = s.colour.to_array().map(f32x8::splat);
                    let half = f32x8::splat(0.5);
                    let k32 = f32x8::splat(k as f32);
                    for r in s.rows.0..=s.rows.1 {
                        let dy_row = (y0 + r) as f32 + 0.5 - s.mean[1];
                        let Some((h0, h1)) = s.row_halves(&chord, dx_lane0, dy_row) else {
                            continue;
                        };
                        let dy = f32x8::splat(dy_row);
                        for h in 0..2 {
                            if h < h0 || h > h1 {
                                continue;
                            }
                            let dx = dx0 + LANES[h];
                            let px = pixel_alpha(dx, dy, conic, opacity);
                            let (g, raw, a) = (px.falloff, px.raw, px.alpha);
                            let valid = k32.simd_lt(last[r][h]) & px.passes;
                            let one_minus = f32x8::ONE - a;
                            // Transmittance in front of this Gaussian.
                            let t = trans[r][h] / one_minus;
                            let [b0, b1, b2] = [behind[0][r][h], behind[1][r][h], behind[2][r][h]];
                            let [g0, g1, g2] = [d_col[0][r][h], d_col[1][r][h], d_col[2][r][h]];
                            let dot = (col[0] - b0) * g0 + (col[1] - b1) * g1 + (col[2] - b2) * g2;
                            let d_a = t * dot - d_trans_final[r][h] / one_minus;
                            let w = valid.select(a * t, f32x8::ZERO);
                            // The clamp at 0.99 passes no gradient where it is active.
                            let d_raw = (valid & raw.simd_lt(alpha_max)).select(d_a, f32x8::ZERO);
                            let d_sigma = -raw * d_raw;
                            acc[0][h] -= d_sigma * (ca * dx + cb * dy);
                            acc[1][h] -= d_sigma * (cb * dx + cc * dy);
                            acc[2][h] += d_sigma * half * dx * dx;
                            acc[3][h] += d_sigma * dx * dy;
                            acc[4][h] += d_sigma * half * dy * dy;
                            acc[5][h] += w * g0;
                            acc[6][h] += w * g1;
                            acc[7][h] += w * g2;
                            acc[8][h] += g * d_raw;
                            behind[0][r][h] = valid.select(a * col[0] + one_minus * b0, b0);
                            behind[1][r][h] = valid.select(a * col[1] + one_minus * b1, b1);
                            behind[2][r][h] = valid.select(a * col[2] + one_minus * b2, b2);
                            trans[r][h] = valid.select(t, trans[r][h]);
                        }
                    }
                    // Lane sums in pixel order, so the result does not depend on the halves.
                    let slot = F * (bins.offsets[tile] + k - row_start);
                    for (j, halves) in acc.iter().enumerate() {
                        out[slot + j] = split_lanes(*halves).iter().sum();
                    }
                }
            }
        });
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
        assert!(worst < 3e-7, "max relative error {worst}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert!(exp_nonpositive(-1000.0) < 1e-37);
    }

    #[test]
    fn vector_exp_is_bitwise_the_scalar_exp() {
        for i in 0..100_000 {
            let base = -90.0 * i as f32 / 100_000.0;
            let x: [f32; 8] = std::array::from_fn(|j| base - j as f32 * 1.7e-4);
            let v = exp_nonpositive_lanes(f32x8::from(x)).to_array();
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
