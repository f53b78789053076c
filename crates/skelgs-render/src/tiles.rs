//! Rasterizer pass 2 of 3: bin the visible Gaussians into 16×16 pixel tiles and sort
//! each tile's list front to back (camera z, ties by index).

use rayon::prelude::*;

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
}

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
        let tile_rect = |i: usize| {
            let b = &proj.bounds[4 * i..4 * i + 4];
            (
                b[0] as usize / TILE,
                b[1] as usize / TILE,
                b[2] as usize / TILE,
                b[3] as usize / TILE,
            )
        };
        // Count, prefix-sum, fill in index order, then sort each tile by (depth, index).
        for i in (0..proj.len()).filter(|&i| proj.is_visible(i)) {
            let (tx0, ty0, tx1, ty1) = tile_rect(i);
            for ty in ty0..=ty1 {
                for tx in tx0..=tx1 {
                    self.offsets[ty * self.tiles_x + tx + 1] += 1;
                }
            }
        }
        for t in 0..tiles {
            self.offsets[t + 1] += self.offsets[t];
        }
        let total = self.offsets[tiles];
        self.keys.clear();
        self.keys.resize(total, 0);
        self.cursor.clear();
        self.cursor.extend_from_slice(&self.offsets[..tiles]);
        for i in (0..proj.len()).filter(|&i| proj.is_visible(i)) {
            let (tx0, ty0, tx1, ty1) = tile_rect(i);
            // Depths of visible Gaussians are > 0, so their bit patterns sort like the values.
            let key = ((proj.depths[i].to_bits() as u64) << 32) | i as u64;
            for ty in ty0..=ty1 {
                for tx in tx0..=tx1 {
                    let t = ty * self.tiles_x + tx;
                    self.keys[self.cursor[t]] = key;
                    self.cursor[t] += 1;
                }
            }
        }
        split_by_offsets(&mut self.keys, &self.offsets)
            .into_par_iter()
            .for_each(|s| s.sort_unstable());
        self.ids.clear();
        self.ids.extend(self.keys.iter().map(|&k| k as u32));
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
