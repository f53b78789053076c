//! The opacity-weighted density of the Gaussians on a regular grid, and the solid it
//! encloses: `ρ(x) = Σ_i σ_i exp(−½ (x − μ_i)ᵀ Σ_i⁻¹ (x − μ_i))`, evaluated only within
//! 3σ of each Gaussian.

use glam::{Mat3, Quat, Vec3};
use rayon::prelude::*;
use skelgs_core::Gaussians;

/// Values at the points `origin + voxel · (i, j, k)`, x fastest.
#[derive(Clone, Debug, PartialEq)]
pub struct Grid {
    pub origin: Vec3,
    pub voxel: f32,
    /// Number of points along x, y, z.
    pub dims: [usize; 3],
    pub values: Vec<f32>,
}

impl Grid {
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (k * self.dims[1] + j) * self.dims[0] + i
    }

    pub fn point(&self, i: usize, j: usize, k: usize) -> Vec3 {
        self.origin + self.voxel * Vec3::new(i as f32, j as f32, k as f32)
    }

    /// The grid point nearest to `p`, if `p` is inside the grid's box.
    pub fn nearest(&self, p: Vec3) -> Option<[usize; 3]> {
        let f = (p - self.origin) / self.voxel;
        let mut out = [0usize; 3];
        for a in 0..3 {
            let r = f[a].round();
            if !(r >= 0.0 && r <= (self.dims[a] - 1) as f32) {
                return None;
            }
            out[a] = r as usize;
        }
        Some(out)
    }

    /// A grid of `f(point)` over a box (for tests and analytic fields).
    pub fn from_fn(
        origin: Vec3,
        voxel: f32,
        dims: [usize; 3],
        f: impl Fn(Vec3) -> f32 + Sync,
    ) -> Grid {
        let mut g = Grid {
            origin,
            voxel,
            dims,
            values: vec![0.0; dims[0] * dims[1] * dims[2]],
        };
        let plane = dims[0] * dims[1];
        let (o, v) = (g.origin, g.voxel);
        g.values
            .par_chunks_mut(plane)
            .enumerate()
            .for_each(|(k, slab)| {
                for j in 0..dims[1] {
                    for i in 0..dims[0] {
                        slab[j * dims[0] + i] = f(o + v * Vec3::new(i as f32, j as f32, k as f32));
                    }
                }
            });
        g
    }
}

/// One Gaussian as the density needs it.
struct Blob {
    mean: Vec3,
    inv_cov: Mat3,
    opacity: f32,
    /// Half extent of its 3σ box per axis.
    reach: Vec3,
}

/// Empty voxels around the Gaussians' bounds.
pub const MARGIN: usize = 6;

/// The density of `g` on a grid with `resolution` cells along the longest side of the
/// Gaussians' 3σ bounding box (plus a margin of [`MARGIN`] voxels).
pub fn density(g: &Gaussians, resolution: usize) -> Grid {
    let blobs: Vec<Blob> = (0..g.len())
        .filter(|&i| g.opacity(i) > 1e-3 && g.mean(i).is_finite())
        .map(|i| {
            let q = g.quat_wxyz(i);
            let rot = Mat3::from_quat(Quat::from_xyzw(q[1], q[2], q[3], q[0]).normalize());
            let s = g.log_scale(i).exp().max(Vec3::splat(1e-6));
            let cov = rot * Mat3::from_diagonal(s * s) * rot.transpose();
            let inv = rot * Mat3::from_diagonal(1.0 / (s * s)) * rot.transpose();
            let variance = Vec3::new(cov.x_axis.x, cov.y_axis.y, cov.z_axis.z).max(Vec3::ZERO);
            let reach = 3.0 * variance.map(f32::sqrt);
            Blob {
                mean: g.mean(i),
                inv_cov: inv,
                opacity: g.opacity(i),
                reach,
            }
        })
        .collect();
    let (mut lo, mut hi) = (Vec3::INFINITY, Vec3::NEG_INFINITY);
    for b in &blobs {
        lo = lo.min(b.mean - b.reach);
        hi = hi.max(b.mean + b.reach);
    }
    if blobs.is_empty() {
        lo = Vec3::splat(-0.5);
        hi = Vec3::splat(0.5);
    }
    let voxel = (hi - lo).max_element().max(1e-6) / resolution.max(2) as f32;
    // A margin of MARGIN voxels on every side, wider than any closing.
    let origin = lo - MARGIN as f32 * voxel;
    let dims = ((hi - lo) / voxel)
        .ceil()
        .as_uvec3()
        .to_array()
        .map(|d| d as usize + 2 * MARGIN + 1);
    let mut grid = Grid {
        origin,
        voxel,
        dims,
        values: vec![0.0; dims[0] * dims[1] * dims[2]],
    };
    // Bucket the Gaussians by the z planes they reach, then fill planes in parallel:
    // every plane sums its Gaussians in index order, so the result is deterministic.
    let mut per_plane: Vec<Vec<u32>> = vec![Vec::new(); dims[2]];
    let coord = |x: f32, a: usize| ((x - origin[a]) / voxel).clamp(0.0, (dims[a] - 1) as f32);
    for (bi, b) in blobs.iter().enumerate() {
        let z0 = coord(b.mean.z - b.reach.z, 2).ceil() as usize;
        let z1 = coord(b.mean.z + b.reach.z, 2).floor() as usize;
        for plane in per_plane.iter_mut().take(z1 + 1).skip(z0) {
            plane.push(bi as u32);
        }
    }
    let plane_len = dims[0] * dims[1];
    grid.values
        .par_chunks_mut(plane_len)
        .enumerate()
        .for_each(|(k, slab)| {
            let z = origin.z + voxel * k as f32;
            for &bi in &per_plane[k] {
                let b = &blobs[bi as usize];
                let (x0, x1) = (
                    coord(b.mean.x - b.reach.x, 0).ceil() as usize,
                    coord(b.mean.x + b.reach.x, 0).floor() as usize,
                );
                let (y0, y1) = (
                    coord(b.mean.y - b.reach.y, 1).ceil() as usize,
                    coord(b.mean.y + b.reach.y, 1).floor() as usize,
                );
                for j in y0..=y1 {
                    for i in x0..=x1 {
                        let d =
                            Vec3::new(origin.x + voxel * i as f32, origin.y + voxel * j as f32, z)
                                - b.mean;
                        let m = d.dot(b.inv_cov * d);
                        if m < 9.0 {
                            slab[j * dims[0] + i] += b.opacity * (-0.5 * m).exp();
                        }
                    }
                }
            }
        });
    grid
}

/// The solid: grid points with density ≥ `iso`, plus every point that cannot be reached
/// from the grid's border without crossing such points (cavities of a hollow shell of
/// surface Gaussians are filled). Gaps in the shell narrower than about twice
/// `closing` voxels are bridged first (a morphological closing), so that the outside does
/// not leak into the cavity through them.
#[derive(Clone, Debug, PartialEq)]
pub struct Occupancy {
    pub grid: Grid,
    pub inside: Vec<bool>,
}

impl Occupancy {
    pub fn new(density: &Grid, iso: f32, closing: usize) -> Occupancy {
        let occupied: Vec<bool> = density.values.iter().map(|&v| v >= iso).collect();
        let walls = dilate(&occupied, density.dims, closing);
        let far_outside = flood_outside(&walls, density.dims);
        // Undo the dilation on the outside: grow it back, but never into the density.
        let outside = dilate(&far_outside, density.dims, closing);
        Occupancy {
            grid: density.clone(),
            inside: outside
                .iter()
                .zip(&occupied)
                .map(|(&o, &occ)| occ || !o)
                .collect(),
        }
    }

    /// Whether the grid point nearest to `p` is in the solid.
    pub fn contains(&self, p: Vec3) -> bool {
        self.grid
            .nearest(p)
            .is_some_and(|[i, j, k]| self.inside[self.grid.index(i, j, k)])
    }

    /// Whether the segment `a`–`b` stays in the solid, sampled every half voxel.
    pub fn segment_inside(&self, a: Vec3, b: Vec3) -> bool {
        let steps = ((b - a).length() / (0.5 * self.grid.voxel)).ceil().max(1.0) as usize;
        (0..=steps).all(|s| self.contains(a.lerp(b, s as f32 / steps as f32)))
    }

    /// The field to extract the outer surface from: the density, raised above `iso` in
    /// the filled cavities.
    pub fn surface_field(&self, iso: f32) -> Grid {
        let mut g = self.grid.clone();
        for (v, &inside) in g.values.iter_mut().zip(&self.inside) {
            if inside && *v < iso {
                *v = 2.0 * iso;
            }
        }
        g
    }

    /// Number of solid grid points times the voxel volume.
    pub fn volume(&self) -> f32 {
        self.inside.iter().filter(|&&b| b).count() as f32 * self.grid.voxel.powi(3)
    }
}

/// Grid points reachable from the border through points that are not walls (6-connected).
fn flood_outside(walls: &[bool], [nx, ny, nz]: [usize; 3]) -> Vec<bool> {
    let mut outside = vec![false; walls.len()];
    let mut stack = Vec::new();
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let border =
                    i == 0 || j == 0 || k == 0 || i == nx - 1 || j == ny - 1 || k == nz - 1;
                let idx = (k * ny + j) * nx + i;
                if border && !walls[idx] {
                    outside[idx] = true;
                    stack.push([i, j, k]);
                }
            }
        }
    }
    while let Some([i, j, k]) = stack.pop() {
        let neighbours = [
            (i.wrapping_sub(1), j, k),
            (i + 1, j, k),
            (i, j.wrapping_sub(1), k),
            (i, j + 1, k),
            (i, j, k.wrapping_sub(1)),
            (i, j, k + 1),
        ];
        for (a, b, c) in neighbours {
            if a >= nx || b >= ny || c >= nz {
                continue;
            }
            let idx = (c * ny + b) * nx + a;
            if !outside[idx] && !walls[idx] {
                outside[idx] = true;
                stack.push([a, b, c]);
            }
        }
    }
    outside
}

/// Dilation by a cube of half-width `r` voxels (separable running maxima).
fn dilate(set: &[bool], [nx, ny, nz]: [usize; 3], r: usize) -> Vec<bool> {
    if r == 0 {
        return set.to_vec();
    }
    let mut cur = set.to_vec();
    let strides = [1, nx, nx * ny];
    let dims = [nx, ny, nz];
    for axis in 0..3 {
        let (n, stride) = (dims[axis], strides[axis]);
        let mut next = vec![false; cur.len()];
        for (idx, out) in next.iter_mut().enumerate() {
            let pos = (idx / stride) % n;
            let lo = pos.saturating_sub(r);
            let hi = (pos + r).min(n - 1);
            let base = idx - pos * stride;
            *out = (lo..=hi).any(|p| cur[base + p * stride]);
        }
        cur = next;
    }
    cur
}

#[cfg(test)]
mod tests {
    use super::*;
    use skelgs_core::gaussians::logit;

    #[test]
    fn density_peaks_at_the_mean_with_the_opacity() {
        let mut g = Gaussians::new(0);
        g.push(
            Vec3::new(0.1, 0.0, 0.0),
            [1.0, 0.0, 0.0, 0.0],
            Vec3::splat(0.05f32.ln()),
            logit(0.8),
            &[0.0; 3],
        );
        let d = density(&g, 32);
        let peak = d.values.iter().copied().fold(0.0f32, f32::max);
        assert!((peak - 0.8).abs() < 0.05, "{peak}");
        // One standard deviation away along x: 0.8 · e^(−1/2).
        let [i, j, k] = d.nearest(Vec3::new(0.15, 0.0, 0.0)).unwrap();
        let p = d.point(i, j, k);
        let expected =
            0.8 * (-0.5 * ((p - Vec3::new(0.1, 0.0, 0.0)) / 0.05).length_squared()).exp();
        assert!((d.values[d.index(i, j, k)] - expected).abs() < 1e-5);
    }

    #[test]
    fn a_hollow_shell_encloses_a_solid() {
        // A shell of radius 0.3 and thickness 0.04, as surface Gaussians would give.
        let g = Grid::from_fn(Vec3::splat(-0.5), 0.02, [51; 3], |p| {
            if (p.length() - 0.3).abs() < 0.02 {
                1.0
            } else {
                0.0
            }
        });
        let occ = Occupancy::new(&g, 0.5, 0);
        assert!(occ.contains(Vec3::ZERO), "the cavity is filled");
        assert!(!occ.contains(Vec3::splat(0.4)));
        let v = occ.volume();
        let expected = 4.0 / 3.0 * std::f32::consts::PI * 0.32f32.powi(3);
        assert!((v - expected).abs() / expected < 0.1, "{v} vs {expected}");
        assert!(occ.segment_inside(Vec3::new(-0.25, 0.0, 0.0), Vec3::new(0.25, 0.0, 0.0)));
        assert!(!occ.segment_inside(Vec3::ZERO, Vec3::new(0.45, 0.0, 0.0)));

        // A shell with a hole leaks without the closing and holds with it.
        let holed = Grid::from_fn(Vec3::splat(-0.5), 0.02, [51; 3], |p| {
            let hole = p.x > 0.25 && p.y.abs() < 0.03 && p.z.abs() < 0.03;
            if (p.length() - 0.3).abs() < 0.02 && !hole {
                1.0
            } else {
                0.0
            }
        });
        assert!(
            !Occupancy::new(&holed, 0.5, 0).contains(Vec3::ZERO),
            "leaks through the hole"
        );
        let closed = Occupancy::new(&holed, 0.5, 3);
        assert!(closed.contains(Vec3::ZERO));
        assert!(
            !closed.contains(Vec3::splat(0.4)),
            "the outside stays outside"
        );
        assert!((closed.volume() - expected).abs() / expected < 0.1);
    }
}
