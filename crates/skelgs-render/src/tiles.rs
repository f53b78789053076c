//! Rasterizer pass 2 of 3: bin the visible Gaussians into 16×16 pixel tiles and sort
//! each tile's list front to back (camera z, ties by index).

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
    keys: Vec<u64>,
    cursor: Vec<usize>,
    /// Per chunk of Gaussians, its (tile, Gaussian) pairs in index order.
    chunks: Vec<Vec<(u32, u32)>>,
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
        // The tiles each Gaussian's ellipse reaches, found in parallel (chunks of
        // Gaussians, in index order); then a count per tile, a prefix sum, a fill in index
        // order, and a sort of each tile by (depth, index).
        let n = proj.len();
        self.chunks.resize_with(n.div_ceil(CHUNK), Vec::new);
        let tiles_x = self.tiles_x;
        self.chunks
            .par_iter_mut()
            .enumerate()
            .for_each(|(c, hits)| {
                hits.clear();
                for i in (c * CHUNK..n.min((c + 1) * CHUNK)).filter(|&i| proj.is_visible(i)) {
                    for_each_tile(proj, i, tiles_x, |t| hits.push((t as u32, i as u32)));
                }
            });
        for &(t, _) in self.chunks.iter().flatten() {
            self.offsets[t as usize + 1] += 1;
        }
        for t in 0..tiles {
            self.offsets[t + 1] += self.offsets[t];
        }
        let total = self.offsets[tiles];
        self.keys.clear();
        self.keys.resize(total, 0);
        self.cursor.clear();
        self.cursor.extend_from_slice(&self.offsets[..tiles]);
        for &(t, i) in self.chunks.iter().flatten() {
            // Depths of visible Gaussians are > 0, so their bit patterns sort like the values.
            let key = ((proj.depths[i as usize].to_bits() as u64) << 32) | i as u64;
            let t = t as usize;
            self.keys[self.cursor[t]] = key;
            self.cursor[t] += 1;
        }
        split_by_offsets(&mut self.keys, &self.offsets)
            .into_par_iter()
            .for_each(|s| s.sort_unstable());
        self.ids.clear();
        self.ids.extend(self.keys.iter().map(|&k| k as u32));
    }
}

/// Calls `f` with every tile (row-major index) of the visible Gaussian `i` that its
/// ellipse reaches: the tiles of its bounding box, less those whose pixel centres inside
/// the box all lie outside the ellipse.
fn for_each_tile(proj: &Projected, i: usize, tiles_x: usize, mut f: impl FnMut(usize)) {
    let b = &proj.bounds[4 * i..4 * i + 4];
    let (bx0, by0, bx1, by1) = (b[0] as usize, b[1] as usize, b[2] as usize, b[3] as usize);
    let (tx0, ty0, tx1, ty1) = (bx0 / TILE, by0 / TILE, bx1 / TILE, by1 / TILE);
    let conic = [
        proj.conics[3 * i],
        proj.conics[3 * i + 1],
        proj.conics[3 * i + 2],
    ];
    let (mx, my) = (proj.means2d[2 * i] as f64, proj.means2d[2 * i + 1] as f64);
    let limit = proj.sigma_limits[i];
    // The pixel centres `lo..=hi` of the box inside tile `t`, as offsets from the mean.
    let span = |t: usize, lo: usize, hi: usize, m: f64| {
        let (p0, p1) = ((t * TILE).max(lo), (t * TILE + TILE - 1).min(hi));
        (p0 as f64 + 0.5 - m, p1 as f64 + 0.5 - m)
    };
    let single = (tx0 == tx1) as usize + (ty0 == ty1) as usize;
    for ty in ty0..=ty1 {
        let y = span(ty, by0, by1, my);
        for tx in tx0..=tx1 {
            // A box within one tile row or column: every tile of it holds part of the
            // ellipse's own bounding box's span, so the test matters only with more.
            if single > 0 || ellipse::reaches_rect(conic, limit, span(tx, bx0, bx1, mx), y) {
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
