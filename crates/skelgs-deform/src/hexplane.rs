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

/// Bilinear sampling position of coordinate `x ∈ [−1, 1]` on `n` grid points (corners
/// aligned): the lower index, the fraction, and d(fraction)/dx.
fn locate(x: f32, n: usize) -> (usize, f32, f32) {
    let scale = 0.5 * (n - 1) as f32;
    let g = ((x.clamp(-1.0, 1.0) + 1.0) * scale).min((n - 1) as f32);
    let i = (g.floor() as usize).min(n.saturating_sub(2));
    let inside = x > -1.0 && x < 1.0;
    (i, g - i as f32, if inside { scale } else { 0.0 })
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
                    let (a, b) = PLANES[p];
                    let size = |axis: usize| {
                        if axis == 3 {
                            cfg.time_resolution.max(2)
                        } else {
                            (cfg.resolution * m).max(2)
                        }
                    };
                    let (width, height) = (size(a), size(b));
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
    pub fn sample(&self, q: [f32; 4], out: &mut [f32]) {
        let c = self.features;
        let mut f = vec![0.0f32; c];
        for (s, planes) in self.planes.iter().enumerate() {
            let o = &mut out[s * c..(s + 1) * c];
            o.iter_mut().for_each(|v| *v = 1.0);
            for (p, plane) in planes.iter().enumerate() {
                bilinear(plane, c, q[PLANES[p].0], q[PLANES[p].1], &mut f);
                o.iter_mut().zip(&f).for_each(|(v, x)| *v *= x);
            }
        }
    }

    /// Back-propagates `d_out` at `q`: adds into `grad` (same layout as the planes) and
    /// returns d/dq.
    pub fn sample_backward(
        &self,
        q: [f32; 4],
        d_out: &[f32],
        grad: &mut [[Vec<f32>; 6]],
    ) -> [f32; 4] {
        let c = self.features;
        let mut dq = [0.0f32; 4];
        let mut feats = vec![vec![0.0f32; c]; 6];
        let mut g = vec![0.0f32; c];
        for (s, planes) in self.planes.iter().enumerate() {
            for (p, plane) in planes.iter().enumerate() {
                bilinear(plane, c, q[PLANES[p].0], q[PLANES[p].1], &mut feats[p]);
            }
            let d = &d_out[s * c..(s + 1) * c];
            for p in 0..6 {
                // d(product)/d(f_p) = product of the other five.
                g.copy_from_slice(d);
                for (other, f) in feats.iter().enumerate() {
                    if other != p {
                        g.iter_mut().zip(f).for_each(|(x, y)| *x *= y);
                    }
                }
                let (a, b) = PLANES[p];
                let (du, dv) = bilinear_backward(&planes[p], c, q[a], q[b], &g, &mut grad[s][p]);
                dq[a] += du;
                dq[b] += dv;
            }
        }
        dq
    }

    /// Zeroed gradient buffers shaped like the planes.
    pub fn zero_grad(&self) -> Vec<[Vec<f32>; 6]> {
        self.planes
            .iter()
            .map(|ps| std::array::from_fn(|p| vec![0.0; ps[p].data.len()]))
            .collect()
    }
}

fn bilinear(plane: &Plane, c: usize, u: f32, v: f32, out: &mut [f32]) {
    let (i, fu, _) = locate(u, plane.width);
    let (j, fv, _) = locate(v, plane.height);
    let at = |jj: usize, ii: usize| {
        &plane.data[(jj * plane.width + ii) * c..(jj * plane.width + ii + 1) * c]
    };
    let (a, b, cc, d) = (at(j, i), at(j, i + 1), at(j + 1, i), at(j + 1, i + 1));
    for k in 0..c {
        let top = a[k] + fu * (b[k] - a[k]);
        let bottom = cc[k] + fu * (d[k] - cc[k]);
        out[k] = top + fv * (bottom - top);
    }
}

/// Scatters `g` into the four corners and returns d/du, d/dv.
fn bilinear_backward(
    plane: &Plane,
    c: usize,
    u: f32,
    v: f32,
    g: &[f32],
    grad: &mut [f32],
) -> (f32, f32) {
    let (i, fu, su) = locate(u, plane.width);
    let (j, fv, sv) = locate(v, plane.height);
    let idx = |jj: usize, ii: usize| (jj * plane.width + ii) * c;
    let (ia, ib, ic, id) = (idx(j, i), idx(j, i + 1), idx(j + 1, i), idx(j + 1, i + 1));
    let (mut du, mut dv) = (0.0f32, 0.0f32);
    let w = [
        (1.0 - fu) * (1.0 - fv),
        fu * (1.0 - fv),
        (1.0 - fu) * fv,
        fu * fv,
    ];
    for k in 0..c {
        let (a, b, cc, d) = (
            plane.data[ia + k],
            plane.data[ib + k],
            plane.data[ic + k],
            plane.data[id + k],
        );
        grad[ia + k] += w[0] * g[k];
        grad[ib + k] += w[1] * g[k];
        grad[ic + k] += w[2] * g[k];
        grad[id + k] += w[3] * g[k];
        du += g[k] * ((b - a) * (1.0 - fv) + (d - cc) * fv);
        dv += g[k] * ((cc - a) * (1.0 - fu) + (d - b) * fu);
    }
    (du * su, dv * sv)
}
