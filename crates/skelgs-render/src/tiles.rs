//! Rasterizer pass 2 of 3: bin the visible Gaussians into 16×16 pixel tiles, each
//! tile's list front to back (camera z, ties by index): the Gaussians are sorted once and
//! the tiles filled in that order.

use rayon::prelude::*;

use crate::ellipse;
use crate::project::Projected;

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
    /// Per chunk of the depth-sorted Gaussians, per tile row, the chunk's (tile,
    /// Gaussian) pairs in that row, in depth order.
    chunks: Vec<Vec<Vec<(u32, u32)>>>,
}

/// Gaussians per binning chunk: enough work per task, few tasks.
const CHUNK: usize = 2048;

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
                for &key in keys {
                    let i = key as u32;
                    for_each_tile(proj, i as usize, tiles_x, |t| {
                        rows[t / tiles_x].push((t as u32, i))
                    });
                }
            });
        // Per tile row in parallel: its tiles' counts, then (after the prefix sum) its
        // tiles' lists, chunk after chunk, so each list keeps the depth order.
        let chunks = &self.chunks;
        self.offsets[1..]
            .par_chunks_mut(tiles_x)
            .enumerate()
            .for_each(|(row, counts)| {
                for &(t, _) in chunks.iter().flat_map(|rows| &rows[row]) {
                    counts[t as usize - row * tiles_x] += 1;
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
                for &(t, i) in chunks.iter().flat_map(|rows| &rows[row]) {
                    let c = &mut cursor[t as usize - first];
                    ids[*c] = i;
                    *c += 1;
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
    let radix = 1usize << RADIX_BITS;
    let mut counts = vec![0usize; radix];
    scratch.clear();
    scratch.resize(keys.len(), 0);
    for pass in 0..32u32.div_ceil(RADIX_BITS) {
        let shift = 32 + pass * RADIX_BITS;
        let digit = |key: u64| (key >> shift) as usize & (radix - 1);
        counts.fill(0);
        for &key in keys.iter() {
            counts[digit(key)] += 1;
        }
        if counts.iter().any(|&c| c == keys.len()) {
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

/// Calls `f` with every tile (row-major index) of the visible Gaussian `i` that its
/// ellipse reaches: the tiles of its bounding box, less those whose pixel centres inside
/// the box all lie outside the ellipse.
fn for_each_tile(proj: &Projected, i: usize, tiles_x: usize, mut f: impl FnMut(usize)) {
    let s = &proj.splats[i];
    let [bx0, by0, bx1, by1] = s.bounds.map(|b| b as usize);
    let (tx0, ty0, tx1, ty1) = (bx0 / TILE, by0 / TILE, bx1 / TILE, by1 / TILE);
    let [mx, my] = s.mean.map(f64::from);
    // The pixel centres `lo..=hi` of the box inside tile `t`, as offsets from the mean.
    let span = |t: usize, lo: usize, hi: usize, m: f64| {
        let (p0, p1) = ((t * TILE).max(lo), (t * TILE + TILE - 1).min(hi));
        (p0 as f64 + 0.5 - m, p1 as f64 + 0.5 - m)
    };
    let single = (tx0 == tx1) as usize + (ty0 == ty1) as usize;
    let ellipse = (single == 0).then(|| ellipse::Ellipse::new(s.conic, s.sigma_limit));
    for ty in ty0..=ty1 {
        let y = span(ty, by0, by1, my);
        for tx in tx0..=tx1 {
            // A box within one tile row or column: every tile of it holds part of the
            // ellipse's own bounding box's span, so the test matters only with more.
            if ellipse
                .as_ref()
                .is_none_or(|e| e.reaches_rect(span(tx, bx0, bx1, mx), y))
            {
                f(ty * tiles_x + tx);
            }
        }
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
