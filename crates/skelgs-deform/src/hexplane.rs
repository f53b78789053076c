//! HexPlane (paper §3.3): six feature planes xy, xz, yz, xt, yt, zt at several spatial
//! resolutions. A query `(x, y, z, t) ∈ [−1, 1]⁴` samples each plane bilinearly, multiplies
//! the six features elementwise and concatenates the products across scales. The time
//! resolution is its own, so the memory grows linearly with the clip length.

use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// Which two of (x, y, z, t) each plane spans; the first three are spatial.
pub const PLANES: [(usize, usize); 6] = [(0, 1), (0, 2), (1, 2), (0, 3), (1, 3), (2, 3)];

/// Sizes of the field.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HexPlaneConfig {
    /// Features per plane.
    pub features: usize,
    /// Spatial resolution at multiplier 1.
    pub resolution: usize,
    /// Time resolution (grid points along t).
    pub time_resolution: usize,
    /// Spatial resolution multipliers, one scale each.
    pub multires: Vec<usize>,
}

/// One plane: `height × width × features`, row-major (v, u, c).
#[derive(Clone, Debug, PartialEq)]
pub struct Plane {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

/// The planes of every scale: `planes[scale][p]`.
#[derive(Clone, Debug, PartialEq)]
pub struct HexPlane {
    pub features: usize,
    pub planes: Vec<[Plane; 6]>,
}

/// Where a coordinate falls on a grid axis: the lower index, the fraction, and
/// d(fraction)/d(coordinate) ([`locate`]).
type Position = (usize, f32, f32);

/// Bilinear sampling position of coordinate `x ∈ [−1, 1]` on `n` grid points (corners
/// aligned).
#[inline(always)]
fn locate(x: f32, n: usize) -> Position {
    let scale = 0.5 * (n - 1) as f32;
    let g = ((x.clamp(-1.0, 1.0) + 1.0) * scale).min((n - 1) as f32);
    let i = (g.floor() as usize).min(n.saturating_sub(2));
    let inside = x > -1.0 && x < 1.0;
    (i, g - i as f32, if inside { scale } else { 0.0 })
}

impl HexPlaneConfig {
    /// The (width, height) of plane `p` (of [`PLANES`]) at the spatial multiplier `m`, or
    /// `None` when it overflows: a stored field's header is checked against its tensors
    /// with these sizes before the field is made from them.
    pub fn plane_size(&self, p: usize, m: usize) -> Option<(usize, usize)> {
        let size = |axis: usize| {
            Some(if axis == 3 {
                self.time_resolution.max(2)
            } else {
                self.resolution.checked_mul(m)?.max(2)
            })
        };
        let (a, b) = PLANES[p];
        Some((size(a)?, size(b)?))
    }
}

impl HexPlane {
    /// Spatial planes uniform in [0.1, 0.5] (a small positive product), time planes at 1
    /// (the identity of the product), as K-Planes initialises them.
    pub fn new(cfg: &HexPlaneConfig, seed: u64) -> HexPlane {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
        let planes = cfg
            .multires
            .iter()
            .map(|&m| {
                std::array::from_fn(|p| {
                    let b = PLANES[p].1;
                    let (width, height) = cfg
                        .plane_size(p, m)
                        .expect("a configuration's sizes are validated before a field is made");
                    let n = width * height * cfg.features;
                    let data = if b == 3 {
                        vec![1.0; n]
                    } else {
                        (0..n).map(|_| rng.random_range(0.1..0.5)).collect()
                    };
                    Plane {
                        width,
                        height,
                        data,
                    }
                })
            })
            .collect();
        HexPlane {
            features: cfg.features,
            planes,
        }
    }

    /// Output width: features × scales.
    pub fn output_dim(&self) -> usize {
        self.features * self.planes.len()
    }

    /// Number of parameters.
    pub fn parameter_count(&self) -> usize {
        self.planes.iter().flatten().map(|p| p.data.len()).sum()
    }

    /// Features at `q = (x, y, z, t)` into `out` (`output_dim` values).
    #[inline(always)]
    pub fn sample(&self, q: [f32; 4], out: &mut [f32]) {
        let c = self.features;
        for (s, planes) in self.planes.iter().enumerate() {
            let o = &mut out[s * c..(s + 1) * c];
            o.fill(1.0);
            let at = positions(planes, q);
            for (p, plane) in planes.iter().enumerate() {
                let (a, b) = PLANES[p];
                bilinear(plane, c, at[a], at[b], |k, x| o[k] *= x);
            }
        }
    }

    /// Floats of scratch space that [`HexPlane::sample_backward_deferred`] needs.
    pub fn scratch_len(&self) -> usize {
        7 * self.features
    }

    /// Floats per query of [`HexPlane::sample_backward_deferred`]'s output: one feature
    /// gradient per plane of every scale, plane `p` of scale `s` at `(6 s + p) · features`.
    pub fn deferred_len(&self) -> usize {
        6 * self.features * self.planes.len()
    }

    /// Back-propagates `d_out` at `q` as far as the planes' sampled features: returns
    /// d/dq and writes into `deferred` ([`HexPlane::deferred_len`] floats) the gradient
    /// of each plane's sampled feature, which [`HexPlane::scatter`] spreads onto the
    /// plane's corners. Apart, many queries can be differentiated in parallel and each
    /// plane's gradient summed by one task, in query order, with no per-task copies.
    #[inline(always)]
    pub fn sample_backward_deferred(
        &self,
        q: [f32; 4],
        d_out: &[f32],
        scratch: &mut [f32],
        deferred: &mut [f32],
    ) -> [f32; 4] {
        let c = self.features;
        let mut dq = [0.0f32; 4];
        let (feats, before) = scratch[..7 * c].split_at_mut(6 * c);
        for (s, planes) in self.planes.iter().enumerate() {
            let at = positions(planes, q);
            for (p, plane) in planes.iter().enumerate() {
                let f = &mut feats[p * c..(p + 1) * c];
                let (a, b) = PLANES[p];
                bilinear(plane, c, at[a], at[b], |k, x| f[k] = x);
            }
            // d(product)/d(f_p) = the product of the other five: the planes before p
            // times d_out times the planes after p, the latter built from the back
            // into this scale's deferred rows (row p holds d_out · f_{p+1} ⋯ f_5).
            let out = &mut deferred[6 * s * c..6 * (s + 1) * c];
            out[5 * c..].copy_from_slice(&d_out[s * c..(s + 1) * c]);
            for p in (0..5).rev() {
                let (head, tail) = out.split_at_mut((p + 1) * c);
                let f = &feats[(p + 1) * c..(p + 2) * c];
                for ((a, &next), &x) in head[p * c..].iter_mut().zip(&tail[..c]).zip(f) {
                    *a = next * x;
                }
            }
            before.fill(1.0);
            for p in 0..6 {
                let (f, g) = (&feats[p * c..(p + 1) * c], &mut out[p * c..(p + 1) * c]);
                for ((gk, b), &x) in g.iter_mut().zip(before.iter_mut()).zip(f) {
                    *gk *= *b;
                    *b *= x;
                }
                let (a, b) = PLANES[p];
                let (du, dv) = bilinear_d_uv(&planes[p], c, at[a], at[b], g);
                dq[a] += du;
                dq[b] += dv;
            }
        }
        dq
    }

    /// Adds the feature gradient `g` of plane `p` of scale `s`, sampled at `q`, onto
    /// that plane's four corners in `grad`.
    #[inline(always)]
    pub fn scatter(&self, s: usize, p: usize, q: [f32; 4], g: &[f32], grad: &mut [f32]) {
        let ((a, b), plane) = (PLANES[p], &self.planes[s][p]);
        let (u, v) = (locate(q[a], plane.width), locate(q[b], plane.height));
        bilinear_scatter(plane, self.features, u, v, g, grad);
    }

    /// Zeroed gradient buffers shaped like the planes.
    pub fn zero_grad(&self) -> Vec<[Vec<f32>; 6]> {
        self.planes
            .iter()
            .map(|ps| std::array::from_fn(|p| vec![0.0; ps[p].data.len()]))
            .collect()
    }
}

/// Where `q` falls along each axis on the grids of one scale's planes: each axis is
/// located once per query and scale, not once per plane that spans it.
#[inline(always)]
fn positions(planes: &[Plane; 6], q: [f32; 4]) -> [Position; 4] {
    let n = axis_sizes(planes);
    std::array::from_fn(|axis| locate(q[axis], n[axis]))
}

/// The grid size of each axis of one scale: xy spans axes 0 and 1, xz axis 2, xt the
/// time axis 3 ([`PLANES`]); [`HexPlane::new`] gives every plane of a scale the same
/// size along the same axis.
#[inline(always)]
fn axis_sizes(planes: &[Plane; 6]) -> [usize; 4] {
    [
        planes[0].width,
        planes[0].height,
        planes[1].height,
        planes[3].height,
    ]
}

#[inline(always)]
fn bilinear(plane: &Plane, c: usize, u: Position, v: Position, mut emit: impl FnMut(usize, f32)) {
    let (top, bottom, (fu, _), (fv, _)) = cell(plane, c, u, v);
    let (a, b) = plane.data[top..top + 2 * c].split_at(c);
    let (cc, d) = plane.data[bottom..bottom + 2 * c].split_at(c);
    for k in 0..c {
        let top = a[k] + fu * (b[k] - a[k]);
        let bottom = cc[k] + fu * (d[k] - cc[k]);
        emit(k, top + fv * (bottom - top));
    }
}

/// The row-major offsets of corners (i, j) and (i, j + 1) of the cell at positions
/// `(u, v)`, and the fractions and their derivatives along u and v. Corners (i, j) and
/// (i + 1, j) are one run of 2c floats, and so are the two of row j + 1, a row (at least
/// 2c floats) later.
#[inline(always)]
fn cell(
    plane: &Plane,
    c: usize,
    u: Position,
    v: Position,
) -> (usize, usize, (f32, f32), (f32, f32)) {
    let ((i, fu, su), (j, fv, sv)) = (u, v);
    let top = (j * plane.width + i) * c;
    (top, top + plane.width * c, (fu, su), (fv, sv))
}

/// d/du, d/dv of the features sampled at `(u, v)` dotted with `g`.
#[inline(always)]
fn bilinear_d_uv(plane: &Plane, c: usize, u: Position, v: Position, g: &[f32]) -> (f32, f32) {
    let (top, bottom, (fu, su), (fv, sv)) = cell(plane, c, u, v);
    let (a, b) = plane.data[top..top + 2 * c].split_at(c);
    let (cc, d) = plane.data[bottom..bottom + 2 * c].split_at(c);
    let du = (1.0 - fv) * dot_of_difference(g, b, a) + fv * dot_of_difference(g, d, cc);
    let dv = (1.0 - fu) * dot_of_difference(g, cc, a) + fu * dot_of_difference(g, d, b);
    (du * su, dv * sv)
}

/// Scatters `g` into the four corners of the cell `(u, v)` falls in, with the bilinear
/// weights.
#[inline(always)]
fn bilinear_scatter(
    plane: &Plane,
    c: usize,
    u: Position,
    v: Position,
    g: &[f32],
    grad: &mut [f32],
) {
    let (top, bottom, (fu, _), (fv, _)) = cell(plane, c, u, v);
    let (upper, lower) = grad[top..bottom + 2 * c].split_at_mut(bottom - top);
    let (ga, gb) = upper[..2 * c].split_at_mut(c);
    let (gc, gd) = lower.split_at_mut(c);
    let w = [
        (1.0 - fu) * (1.0 - fv),
        fu * (1.0 - fv),
        (1.0 - fu) * fv,
        fu * fv,
    ];
    for (corner, wk) in [ga, gb, gc, gd].into_iter().zip(w) {
        for (gr, &gk) in corner.iter_mut().zip(g) {
            *gr += wk * gk;
        }
    }
}

/// `Σ g_k (hi_k − lo_k)` in eight interleaved partial sums, which vectorise.
#[inline(always)]
fn dot_of_difference(g: &[f32], hi: &[f32], lo: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (g8, h8, l8) = (g.chunks_exact(8), hi.chunks_exact(8), lo.chunks_exact(8));
    let tail: f32 = (g8
        .remainder()
        .iter()
        .zip(h8.remainder())
        .zip(l8.remainder()))
    .map(|((&gk, &h), &l)| gk * (h - l))
    .sum();
    for ((g8, h8), l8) in g8.zip(h8).zip(l8) {
        for l in 0..8 {
            acc[l] += g8[l] * (h8[l] - l8[l]);
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What [`positions`] relies on: every plane of a scale has the sizes of [`axis_sizes`].
    #[test]
    fn the_planes_of_a_scale_agree_on_every_axis() {
        let cfg = HexPlaneConfig {
            features: 2,
            resolution: 5,
            time_resolution: 3,
            multires: vec![1, 2, 3],
        };
        for planes in &HexPlane::new(&cfg, 0).planes {
            let n = axis_sizes(planes);
            for (plane, (a, b)) in planes.iter().zip(PLANES) {
                assert_eq!((plane.width, plane.height), (n[a], n[b]), "plane {a}{b}");
            }
            assert_ne!(n[3], n[0], "the time axis has its own size");
        }
    }
}
