//! Rasterizer pass 2 of 3: bin the visible Gaussians into 16×16 pixel tiles, each
//! tile's list front to back (camera z, ties by index): the Gaussians are sorted once and
//! the tiles filled in that order.

use rayon::prelude::*;

use crate::ellipse;
use crate::project::{Projected, PREFETCH};

/// Tile edge in pixels.
pub const TILE: usize = 16;

/// Per-tile lists of Gaussian indices, depth sorted, in one flat array.
#[derive(Clone, Debug, Default)]
pub struct TileBins {
    pub tiles_x: usize,
    pub tiles_y: usize,
    /// `offsets[t]..offsets[t+1]` is tile t's range in `ids`; tiles are row-major.
    pub offsets: Vec<usize>,
    pub ids: Vec<u32>,
    /// The visible Gaussians' `(depth bits, index)`, sorted.
    keys: Vec<u64>,
    /// The radix sort's second buffer.
    sort_scratch: Vec<u64>,
    /// Per chunk of the depth-sorted Gaussians, per tile row, the chunk's Gaussians
    /// that reach the row with the tiles they reach there, in depth order.
    chunks: Vec<Vec<Vec<RowSpan>>>,
}

/// One Gaussian in one tile row: the row's tiles `first..=last` (columns) reach it.
#[derive(Clone, Copy, Debug)]
struct RowSpan {
    id: u32,
    first: u32,
    last: u32,
}

/// Gaussians per binning chunk: enough work per task, and enough tasks that two threads
/// share 10k Gaussians evenly (with 2048, five chunks made one thread do three).
const CHUNK: usize = 512;

impl TileBins {
    /// Number of (tile, Gaussian) pairs.
    pub fn intersections(&self) -> usize {
        self.ids.len()
    }

    /// The depth-sorted Gaussians of tile `t`.
    pub fn tile(&self, t: usize) -> &[u32] {
        &self.ids[self.offsets[t]..self.offsets[t + 1]]
    }

    /// Range in `ids` of the tiles of tile row `row`.
    pub fn row_range(&self, row: usize) -> std::ops::Range<usize> {
        self.offsets[row * self.tiles_x]..self.offsets[(row + 1) * self.tiles_x]
    }

    /// Rebuilds the bins for `proj` on a `width`×`height` image, reusing the buffers.
    pub fn build(&mut self, proj: &Projected, width: u32, height: u32) {
        self.tiles_x = (width as usize).div_ceil(TILE);
        self.tiles_y = (height as usize).div_ceil(TILE);
        let tiles = self.tiles_x * self.tiles_y;
        self.offsets.clear();
        self.offsets.resize(tiles + 1, 0);
        // The visible Gaussians sorted once by (depth, index); then the tiles each one's
        // ellipse reaches, found in parallel over chunks of that order; then a count per
        // tile, a prefix sum and a fill in that order, which leaves every tile's list
        // sorted (one sort of N keys instead of one per tile).
        self.keys.clear();
        self.keys.extend(
            (0..proj.len())
                .filter(|&i| proj.is_visible(i))
                // Depths of visible Gaussians are > 0, so their bit patterns sort like
                // the values.
                .map(|i| ((proj.depths[i].to_bits() as u64) << 32) | i as u64),
        );
        sort_by_depth(&mut self.keys, &mut self.sort_scratch);
        let order = &self.keys;
        self.chunks
            .resize_with(order.len().div_ceil(CHUNK), Vec::new);
        let (tiles_x, tiles_y) = (self.tiles_x, self.tiles_y);
        self.chunks
            .par_iter_mut()
            .zip(order.par_chunks(CHUNK))
            .for_each(|(rows, keys)| {
                rows.resize_with(tiles_y, Vec::new);
                rows.iter_mut().for_each(Vec::clear);
                skelgs_core::simd!(for (j, &key) in keys.iter().enumerate() {
                    // The records are visited in depth order, scattered: ask ahead
                    // (a key's low half is the index).
                    if let Some(&ahead) = keys.get(j + PREFETCH) {
                        proj.prefetch((ahead as u32) as usize);
                    }
                    let id = key as u32;
                    for_each_row_span(proj, id as usize, |row, first, last| {
                        rows[row].push(RowSpan {
                            id,
                            first: first as u32,
                            last: last as u32,
                        })
                    });
                })
            });
        // Per tile row in parallel: its tiles' counts, then (after the prefix sum) its
        // tiles' lists, chunk after chunk, so each list keeps the depth order. A
        // Gaussian is one record per row it reaches, not one per tile: at 1M Gaussians
        // and 1080p, 3.8 M records where there are 16.6 M pairs.
        let chunks = &self.chunks;
        self.offsets[1..]
            .par_chunks_mut(tiles_x)
            .enumerate()
            .for_each(|(row, counts)| {
                // Each span adds one to its tiles: as a difference, +1 at its first
                // and −1 after its last, then one running sum (no loop per span).
                let mut steps = vec![0isize; tiles_x + 1];
                for span in chunks.iter().flat_map(|rows| &rows[row]) {
                    steps[span.first as usize] += 1;
                    steps[span.last as usize + 1] -= 1;
                }
                let mut running = 0;
                for (count, step) in counts.iter_mut().zip(&steps) {
                    running += step;
                    *count = running as usize;
                }
            });
        for t in 0..tiles {
            self.offsets[t + 1] += self.offsets[t];
        }
        self.ids.clear();
        self.ids.resize(self.offsets[tiles], 0);
        let row_starts: Vec<usize> = (0..=tiles_y).map(|r| self.offsets[r * tiles_x]).collect();
        let offsets = &self.offsets;
        split_by_offsets(&mut self.ids, &row_starts)
            .into_par_iter()
            .enumerate()
            .for_each(|(row, ids)| {
                let first = row * tiles_x;
                let mut cursor: Vec<usize> = offsets[first..first + tiles_x]
                    .iter()
                    .map(|&o| o - row_starts[row])
                    .collect();
                for span in chunks.iter().flat_map(|rows| &rows[row]) {
                    for c in &mut cursor[span.first as usize..=span.last as usize] {
                        ids[*c] = span.id;
                        *c += 1;
                    }
                }
            });
    }
}

/// Bits of the depth sorted per pass of [`sort_by_depth`]: three passes cover 32 bits,
/// and the 2048 counts stay in L1.
const RADIX_BITS: u32 = 11;

/// Sorts keys `depth bits << 32 | index`, given in index order, by depth and then index,
/// as sorting the u64s would: a stable least-significant-digit radix sort of the depth
/// bits (the index order of equal depths is kept). A pass whose digit every key shares
/// (the exponent's, for depths within a factor of two) moves nothing and is skipped.
fn sort_by_depth(keys: &mut Vec<u64>, scratch: &mut Vec<u64>) {
    const RADIX: usize = 1 << RADIX_BITS;
    let mut counts = [0usize; RADIX];
    scratch.clear();
    scratch.resize(keys.len(), 0);
    for pass in 0..32u32.div_ceil(RADIX_BITS) {
        let shift = 32 + pass * RADIX_BITS;
        let digit = |key: u64| (key >> shift) as usize & (RADIX - 1);
        counts.fill(0);
        for &key in keys.iter() {
            counts[digit(key)] += 1;
        }
        if counts.contains(&keys.len()) {
            continue;
        }
        let mut start = 0;
        for c in counts.iter_mut() {
            (*c, start) = (start, start + *c);
        }
        for &key in keys.iter() {
            let slot = &mut counts[digit(key)];
            scratch[*slot] = key;
            *slot += 1;
        }
        std::mem::swap(keys, scratch);
    }
}

/// Calls `f(row, first, last)` for every tile row that the ellipse of the visible
/// Gaussian `i` reaches, with the columns of the tiles it reaches there: per tile row of
/// its bounding box, the tiles holding a pixel centre of the box within the offsets
/// where the ellipse meets the row's band of pixel centres.
#[inline(always)]
fn for_each_row_span(proj: &Projected, i: usize, mut f: impl FnMut(usize, usize, usize)) {
    let s = &proj.splats[i];
    // In u32 and f64 (a visible Gaussian's box is within the image): converting
    // between usize and f64 takes several instructions on x86-64 where u32 and f64
    // take one or two, and this is the binning's per-Gaussian work.
    let [bx0, by0, bx1, by1] = s.bounds.map(|b| b as u32);
    let tile = TILE as u32;
    let (tx0, ty0, tx1, ty1) = (bx0 / tile, by0 / tile, bx1 / tile, by1 / tile);
    let [mx, my] = s.mean.map(f64::from);
    // A box within one tile row or column: every tile of it holds part of the ellipse's
    // own bounding box's span, so the test matters only with more.
    let ellipse = (tx0 != tx1 && ty0 != ty1).then(|| ellipse::Ellipse::new(s.conic, s.sigma_limit));
    for ty in ty0..=ty1 {
        let (first, last) = match &ellipse {
            None => (tx0, tx1),
            Some(e) => {
                // The pixel-centre rows of the box in this tile row, as offsets.
                let (q0, q1) = ((ty * tile).max(by0), (ty * tile + tile - 1).min(by1));
                let band = (f64::from(q0) + 0.5 - my, f64::from(q1) + 0.5 - my);
                let Some((lo, hi)) = e.band_span(band) else {
                    continue;
                };
                // The box's pixel columns whose centres lie in lo..=hi.
                let p0 = (lo + mx - 0.5).ceil().max(f64::from(bx0));
                let p1 = (hi + mx - 0.5).floor().min(f64::from(bx1));
                if !(p0 <= p1) {
                    continue;
                }
                (p0 as u32 / tile, p1 as u32 / tile)
            }
        };
        f(ty as usize, first as usize, last as usize);
    }
}

/// Splits `data` into the consecutive pieces `offsets[i]..offsets[i+1]` (offsets start at 0).
pub fn split_by_offsets<'a, T>(mut data: &'a mut [T], offsets: &[usize]) -> Vec<&'a mut [T]> {
    let mut pieces = Vec::with_capacity(offsets.len().saturating_sub(1));
    for w in offsets.windows(2) {
        let (head, tail) = std::mem::take(&mut data).split_at_mut(w[1] - w[0]);
        pieces.push(head);
        data = tail;
    }
    pieces
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// `n` Gaussians with random means, tilted and elongated conics and limits, on a
    /// `size`² image, each with the bounding box of its ellipse's pixel centres.
    fn random_projected(n: usize, size: u32, rng: &mut rand_pcg::Pcg64) -> Projected {
        let mut p = Projected::default();
        p.resize(n);
        for i in 0..n {
            let (angle, s0, s1): (f32, f32, f32) = (
                rng.random_range(0.0..std::f32::consts::PI),
                rng.random_range(0.3f32..12.0),
                rng.random_range(0.3f32..40.0),
            );
            let (c, s) = (angle.cos(), angle.sin());
            // Σ = R diag(s0², s1²) Rᵀ; the conic is its inverse.
            let (xx, xy, yy) = (
                c * c * s0 * s0 + s * s * s1 * s1,
                c * s * (s0 * s0 - s1 * s1),
                s * s * s0 * s0 + c * c * s1 * s1,
            );
            let det = xx * yy - xy * xy;
            let conic = [yy / det, -xy / det, xx / det];
            let limit = rng.random_range(0.5f32..6.0);
            let mean = [
                rng.random_range(-20.0..size as f32 + 20.0),
                rng.random_range(-20.0..size as f32 + 20.0),
            ];
            let (ex, ey) = ((2.0 * limit * xx).sqrt(), (2.0 * limit * yy).sqrt());
            let last = size as f32 - 1.0;
            let x0 = (mean[0] - ex - 0.5).ceil().max(0.0);
            let x1 = (mean[0] + ex - 0.5).floor().min(last);
            let y0 = (mean[1] - ey - 0.5).ceil().max(0.0);
            let y1 = (mean[1] + ey - 0.5).floor().min(last);
            let bounds = if x0 <= x1 && y0 <= y1 {
                [x0 as i32, y0 as i32, x1 as i32, y1 as i32]
            } else {
                [0, 0, -1, -1]
            };
            p.bounds[4 * i..4 * i + 4].copy_from_slice(&bounds);
            // Few distinct depths, so that ties (broken by the index) are common.
            p.depths[i] = 1.0 + rng.random_range(0..40) as f32 * 0.05;
            p.splats[i] = crate::project::Splat {
                mean,
                conic,
                sigma_limit: limit,
                bounds,
                ..Default::default()
            };
        }
        p
    }

    /// Every tile holding a pixel centre inside a Gaussian's ellipse has it in its list
    /// (checked pixel by pixel), and every tile listed meets the ellipse (sampled at a
    /// tenth of a pixel over the tile's part of the box). Each list is in front-to-back
    /// order, equal depths by index.
    #[test]
    fn bins_hold_exactly_the_tiles_the_ellipses_reach() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let size = 96u32;
        // More visible Gaussians than one binning chunk holds.
        let proj = random_projected(1500, size, &mut rng);
        let mut bins = TileBins::default();
        bins.build(&proj, size, size);
        let tiles = bins.tiles_x * bins.tiles_y;
        for t in 0..tiles {
            let order: Vec<(f32, u32)> = bins
                .tile(t)
                .iter()
                .map(|&i| (proj.depths[i as usize], i))
                .collect();
            assert!(
                order.windows(2).all(|w| w[0] < w[1]),
                "tile {t} is not in (depth, index) order: {order:?}"
            );
        }
        let listed = |t: usize, i: u32| bins.tile(t).contains(&i);
        for (i, s) in proj.splats.iter().enumerate() {
            if !proj.is_visible(i) {
                continue;
            }
            let [a, b, c] = s.conic.map(f64::from);
            let sigma = |dx: f64, dy: f64| 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy;
            let [bx0, by0, bx1, by1] = s.bounds.map(|v| v as usize);
            let [mx, my] = s.mean.map(f64::from);
            for t in 0..tiles {
                let (tx, ty) = (t % bins.tiles_x, t / bins.tiles_x);
                let cols = (tx * TILE).max(bx0)..=(tx * TILE + TILE - 1).min(bx1);
                let rows = (ty * TILE).max(by0)..=(ty * TILE + TILE - 1).min(by1);
                let in_box = !cols.is_empty() && !rows.is_empty();
                if !in_box {
                    assert!(
                        !listed(t, i as u32),
                        "Gaussian {i} listed in tile {t} outside its box"
                    );
                    continue;
                }
                let inside = rows.clone().any(|q| {
                    cols.clone().any(|p| {
                        sigma(p as f64 + 0.5 - mx, q as f64 + 0.5 - my) <= s.sigma_limit as f64
                    })
                });
                if inside {
                    assert!(listed(t, i as u32), "Gaussian {i} missing from tile {t}");
                }
                if listed(t, i as u32) {
                    let (x0, x1) = (
                        *cols.start() as f64 + 0.5 - mx,
                        *cols.end() as f64 + 0.5 - mx,
                    );
                    let (y0, y1) = (
                        *rows.start() as f64 + 0.5 - my,
                        *rows.end() as f64 + 0.5 - my,
                    );
                    let steps = |lo: f64, hi: f64| ((hi - lo) * 10.0).ceil() as usize + 1;
                    let (nx, ny) = (steps(x0, x1), steps(y0, y1));
                    let meets = (0..ny).any(|u| {
                        let dy = y0 + (y1 - y0) * u as f64 / (ny - 1).max(1) as f64;
                        (0..nx).any(|v| {
                            let dx = x0 + (x1 - x0) * v as f64 / (nx - 1).max(1) as f64;
                            sigma(dx, dy) <= s.sigma_limit as f64 * 1.01 + 0.01
                        })
                    });
                    // A box of one tile row or column lists all its tiles.
                    let single = bx0 / TILE == bx1 / TILE || by0 / TILE == by1 / TILE;
                    assert!(
                        meets || single,
                        "Gaussian {i} listed in tile {t} it does not reach"
                    );
                }
            }
        }
    }

    /// The radix sort orders as sorting the u64 keys does: by depth, equal depths by
    /// index; with many ties, with depths that share their high digits (skipped passes),
    /// and with depths spread over the whole positive range.
    #[test]
    fn radix_sort_orders_as_a_u64_sort() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        let spreads: [&dyn Fn(&mut rand_pcg::Pcg64) -> f32; 3] = [
            &|r| 1.0 + r.random_range(0..8) as f32 * 0.125,
            &|r| r.random_range(1.0f32..1.5),
            &|r| f32::from_bits(r.random_range(1u32..0x7f80_0000)),
        ];
        let mut scratch = Vec::new();
        for depth in spreads {
            for n in [0, 1, 2, 1000, 5000] {
                let mut keys: Vec<u64> = (0..n)
                    .map(|i| ((depth(&mut rng).to_bits() as u64) << 32) | i as u64)
                    .collect();
                let mut expected = keys.clone();
                expected.sort_unstable();
                sort_by_depth(&mut keys, &mut scratch);
                assert_eq!(keys, expected, "{n} keys");
            }
        }
    }
}
