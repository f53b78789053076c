//! Rasterizer pass 1 of 3: each 3D Gaussian to its screen-space footprint (EWA splatting,
//! `docs/formats.md`, "Rasterization rule"), its colour and opacity; and the backward
//! of it.
//!
//! Both run eight Gaussians at a time, one per lane of an [`F32x8`] (in
//! `skelgs_core::simd!`, as the compositing does). The lanes' vector and matrix
//! products are glam's, operation for operation, so each lane has the bits of the
//! scalar maths; what calls the maths library (`exp`, `ln`) and the SH sum stay
//! scalar, per Gaussian.

use glam::{Mat3, Vec2, Vec3};
use rayon::prelude::*;
use skelgs_core::gaussians::sigmoid;
use skelgs_core::{Camera, Gaussians};

#[cfg(target_arch = "x86_64")]
use crate::f32x8::Avx2;
use crate::f32x8::{each, F32x8, Portable};
use crate::sh;
use crate::Gradients;

/// Gaussians closer than this to the camera plane are culled.
pub const NEAR_PLANE: f32 = 0.01;
/// Low-pass dilation added to the 2D covariance.
pub const COV2D_DILATION: f32 = 0.3;
/// The smallest alpha that is composited.
pub const ALPHA_MIN: f32 = 1.0 / 255.0;
/// gsplat's radius rule `ceil(3.33 sqrt(Σ2d_ii))`, kept for inspection output.
const GSPLAT_RADIUS_SIGMAS: f32 = 3.33;

/// Per-Gaussian screen-space quantities of one view (structure of arrays).
#[derive(Clone, Debug, Default)]
pub struct Projected {
    /// `[N,2]` pixel coordinates of the projected mean.
    pub means2d: Vec<f32>,
    /// `[N,3]` `(a, b, c)` of the inverse dilated 2D covariance `[[a, b], [b, c]]`.
    pub conics: Vec<f32>,
    /// `[N]` camera-space z of every Gaussian.
    pub depths: Vec<f32>,
    /// `[N,2]` gsplat's integer radii, 0 for culled Gaussians (inspection only).
    pub radii: Vec<i32>,
    /// `[N,3]` colour after the clamp at 0.
    pub colours: Vec<f32>,
    /// `[N]` opacity (sigmoid of the logit).
    pub opacities: Vec<f32>,
    /// `[N,4]` inclusive pixel bounding box `x0, y0, x1, y1` of the pixels whose alpha can
    /// reach 1/255; `x0 > x1` for Gaussians that touch no pixel.
    pub bounds: Vec<i32>,
    /// `[N]` the falloff σ above which no pixel can pass `alpha ≥ 1/255`, with slack for
    /// float rounding: the tiles and the pixel rows skip what lies outside the ellipse
    /// `σ ≤ sigma_limit` (the box `bounds` is its bounding box).
    pub sigma_limits: Vec<f32>,
    /// `[N]` the same quantities as the binning and the compositing read them, one cache
    /// line per Gaussian: they visit the Gaussians in depth order, scattered over the
    /// arrays, and one line is what they can ask for ahead ([`Projected::prefetch`]).
    pub splats: Vec<Splat>,
}

/// How many Gaussians ahead the binning and the compositing ask for the record of
/// [`Projected::prefetch`]: they visit the Gaussians in depth order, scattered over the
/// array, so each record is a cache miss that this hides behind the Gaussians before it
/// (eight measured a little better than four).
pub(crate) const PREFETCH: usize = 8;

/// One Gaussian's screen quantities packed together (the copy in [`Projected::splats`]).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[repr(C, align(64))]
pub struct Splat {
    pub mean: [f32; 2],
    pub conic: [f32; 3],
    pub opacity: f32,
    pub colour: [f32; 3],
    pub sigma_limit: f32,
    /// Inclusive pixel box `x0, y0, x1, y1`, as [`Projected::bounds`].
    pub bounds: [i32; 4],
}

impl Projected {
    pub fn len(&self) -> usize {
        self.depths.len()
    }

    pub fn is_empty(&self) -> bool {
        self.depths.is_empty()
    }

    /// Asks the cache for Gaussian i's record in [`Projected::splats`] without waiting
    /// for it.
    #[inline(always)]
    pub(crate) fn prefetch(&self, i: usize) {
        let record: *const Splat = &self.splats[i];
        #[cfg(target_arch = "x86_64")]
        // SAFETY: a prefetch is a hint; it reads nothing and cannot fault.
        unsafe {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            _mm_prefetch::<_MM_HINT_T0>(record.cast());
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = record;
    }

    /// Whether Gaussian i reaches at least one pixel.
    pub fn is_visible(&self, i: usize) -> bool {
        self.bounds[4 * i] <= self.bounds[4 * i + 2]
    }

    pub(crate) fn resize(&mut self, n: usize) {
        self.means2d.resize(2 * n, 0.0);
        self.conics.resize(3 * n, 0.0);
        self.depths.resize(n, 0.0);
        self.radii.resize(2 * n, 0);
        self.colours.resize(3 * n, 0.0);
        self.opacities.resize(n, 0.0);
        self.bounds.resize(4 * n, 0);
        self.sigma_limits.resize(n, 0.0);
        self.splats.resize(n, Splat::default());
    }
}

/// How many Gaussians one rayon task projects, eight at a time.
const CHUNK: usize = 64;

/// A 3-vector of eight Gaussians, lane l of each component for Gaussian l. Its products
/// and sums are glam's `Vec3` and `Mat3` ones in the same order, so every lane gets the
/// bits that the scalar maths gives for its Gaussian.
#[derive(Clone, Copy)]
struct V3<L> {
    x: L,
    y: L,
    z: L,
}

impl<L: F32x8> V3<L> {
    #[inline(always)]
    fn splat(v: Vec3) -> V3<L> {
        V3 {
            x: L::splat(v.x),
            y: L::splat(v.y),
            z: L::splat(v.z),
        }
    }

    /// Lane l of each component from the vector `v(l)`.
    #[inline(always)]
    fn gather(v: impl Fn(usize) -> Vec3) -> V3<L> {
        let lanes: [Vec3; 8] = each(v);
        V3 {
            x: L::from_array(each(|l| lanes[l].x)),
            y: L::from_array(each(|l| lanes[l].y)),
            z: L::from_array(each(|l| lanes[l].z)),
        }
    }

    /// Lane l's vector.
    #[inline(always)]
    fn lanes(self) -> [Vec3; 8] {
        let (x, y, z) = (self.x.to_array(), self.y.to_array(), self.z.to_array());
        each(|l| Vec3::new(x[l], y[l], z[l]))
    }

    #[inline(always)]
    fn add(self, o: V3<L>) -> V3<L> {
        V3 {
            x: self.x + o.x,
            y: self.y + o.y,
            z: self.z + o.z,
        }
    }

    #[inline(always)]
    fn sub(self, o: V3<L>) -> V3<L> {
        V3 {
            x: self.x - o.x,
            y: self.y - o.y,
            z: self.z - o.z,
        }
    }

    /// `self · s` per component.
    #[inline(always)]
    fn scale(self, s: L) -> V3<L> {
        V3 {
            x: self.x * s,
            y: self.y * s,
            z: self.z * s,
        }
    }

    /// `self / s` per component.
    #[inline(always)]
    fn div(self, s: L) -> V3<L> {
        V3 {
            x: self.x / s,
            y: self.y / s,
            z: self.z / s,
        }
    }

    #[inline(always)]
    fn dot(self, o: V3<L>) -> L {
        self.x * o.x + self.y * o.y + self.z * o.z
    }

    #[inline(always)]
    fn select(mask: L, on_true: V3<L>, on_false: V3<L>) -> V3<L> {
        V3 {
            x: mask.select(on_true.x, on_false.x),
            y: mask.select(on_true.y, on_false.y),
            z: mask.select(on_true.z, on_false.z),
        }
    }
}

/// A 3×3 matrix of eight Gaussians, as glam's `Mat3`: three columns.
#[derive(Clone, Copy)]
struct M3<L> {
    cols: [V3<L>; 3],
}

impl<L: F32x8> M3<L> {
    #[inline(always)]
    fn splat(m: Mat3) -> M3<L> {
        M3 {
            cols: each(|j| V3::splat(m.col(j))),
        }
    }

    /// `diag(d)`, its zeros multiplied like glam's `Mat3::from_diagonal`'s.
    #[inline(always)]
    fn diagonal(d: V3<L>) -> M3<L> {
        let zero = L::splat(0.0);
        M3 {
            cols: [
                V3 {
                    x: d.x,
                    y: zero,
                    z: zero,
                },
                V3 {
                    x: zero,
                    y: d.y,
                    z: zero,
                },
                V3 {
                    x: zero,
                    y: zero,
                    z: d.z,
                },
            ],
        }
    }

    /// `M v` as glam: `((c0 v.x) + (c1 v.y)) + (c2 v.z)`.
    #[inline(always)]
    fn mul_vec(&self, v: V3<L>) -> V3<L> {
        let [c0, c1, c2] = self.cols;
        c0.scale(v.x).add(c1.scale(v.y)).add(c2.scale(v.z))
    }

    #[inline(always)]
    fn mul_mat(&self, m: &M3<L>) -> M3<L> {
        M3 {
            cols: [
                self.mul_vec(m.cols[0]),
                self.mul_vec(m.cols[1]),
                self.mul_vec(m.cols[2]),
            ],
        }
    }

    #[inline(always)]
    fn transpose(&self) -> M3<L> {
        let [c0, c1, c2] = self.cols;
        M3 {
            cols: [
                V3 {
                    x: c0.x,
                    y: c1.x,
                    z: c2.x,
                },
                V3 {
                    x: c0.y,
                    y: c1.y,
                    z: c2.y,
                },
                V3 {
                    x: c0.z,
                    y: c1.z,
                    z: c2.z,
                },
            ],
        }
    }

    #[inline(always)]
    fn add(&self, m: &M3<L>) -> M3<L> {
        M3 {
            cols: each(|j| self.cols[j].add(m.cols[j])),
        }
    }

    /// `s · M` per element.
    #[inline(always)]
    fn scale(&self, s: L) -> M3<L> {
        M3 {
            cols: each(|j| self.cols[j].scale(s)),
        }
    }

    /// `a bᵀ`.
    #[inline(always)]
    fn outer(a: V3<L>, b: V3<L>) -> M3<L> {
        M3 {
            cols: [a.scale(b.x), a.scale(b.y), a.scale(b.z)],
        }
    }
}

/// Rotation matrix of a normalised w-first quaternion.
#[inline(always)]
fn quat_to_mat<L: F32x8>([w, x, y, z]: [L; 4]) -> M3<L> {
    let (one, two) = (L::splat(1.0), L::splat(2.0));
    let v = |x, y, z| V3 { x, y, z };
    M3 {
        cols: [
            v(
                one - two * (y * y + z * z),
                two * (x * y + w * z),
                two * (x * z - w * y),
            ),
            v(
                two * (x * y - w * z),
                one - two * (x * x + z * z),
                two * (y * z + w * x),
            ),
            v(
                two * (x * z + w * y),
                two * (y * z - w * x),
                one - two * (x * x + y * y),
            ),
        ],
    }
}

/// Gradient of `quat_to_mat(q)` with respect to the normalised quaternion (w, x, y, z).
#[inline(always)]
fn quat_mat_backward<L: F32x8>([w, x, y, z]: [L; 4], d: &M3<L>) -> [L; 4] {
    let two = L::splat(2.0);
    // g(i, j) = dL/dR_ij (row i, column j).
    let g = |i: usize, j: usize| {
        let c = d.cols[j];
        [c.x, c.y, c.z][i]
    };
    [
        two * (-z * g(0, 1) + y * g(0, 2) + z * g(1, 0) - x * g(1, 2) - y * g(2, 0) + x * g(2, 1)),
        two * (y * g(0, 1) + z * g(0, 2) + y * g(1, 0) - two * x * g(1, 1) - w * g(1, 2)
            + z * g(2, 0)
            + w * g(2, 1)
            - two * x * g(2, 2)),
        two * (-two * y * g(0, 0) + x * g(0, 1) + w * g(0, 2) + x * g(1, 0) + z * g(1, 2)
            - w * g(2, 0)
            + z * g(2, 1)
            - two * y * g(2, 2)),
        two * (-two * z * g(0, 0) - w * g(0, 1) + x * g(0, 2) + w * g(1, 0) - two * z * g(1, 1)
            + y * g(1, 2)
            + x * g(2, 0)
            + y * g(2, 1)),
    ]
}

/// Eight Gaussians of `g` from `first` on, as lanes: lane l is Gaussian
/// `min(first + l, N − 1)`, so that a last batch of fewer than eight repeats its last
/// Gaussian in the lanes past the end (computed, never written).
#[derive(Clone, Copy)]
struct Batch {
    first: usize,
    count: usize,
    last: usize,
}

impl Batch {
    /// The batches that cover Gaussians `first..first + len` of `n`.
    #[inline(always)]
    fn covering(first: usize, len: usize, n: usize) -> impl Iterator<Item = Batch> {
        (first..first + len).step_by(8).map(move |first| Batch {
            first,
            count: (n - first).min(8),
            last: n - 1,
        })
    }

    #[inline(always)]
    fn index(&self, l: usize) -> usize {
        (self.first + l).min(self.last)
    }

    /// Lane l's value `f(Gaussian index)`.
    #[inline(always)]
    fn lanes<L: F32x8>(&self, f: impl Fn(usize) -> f32) -> L {
        L::from_array(each(|l| f(self.index(l))))
    }
}

/// Whether lane l of a mask is set.
#[inline(always)]
fn is_set<L: F32x8>(mask: L, l: usize) -> bool {
    mask.bitmask() & (1 << l) != 0
}

/// The EWA footprint of eight Gaussians, made by the same code in the forward and in
/// the backward (which makes it again rather than store it), so both see its bits.
struct Footprint<L> {
    p_cam: V3<L>,
    /// Normalised quaternion (w, x, y, z), or (1, 0, 0, 0) where `rotates` is clear.
    q: [L; 4],
    q_norm: L,
    /// Set where the raw quaternion has a positive, finite norm.
    rotates: L,
    rot: M3<L>,
    /// `R S`.
    rs: M3<L>,
    cov3d: M3<L>,
    /// Jacobian-clamped x/z and y/z, and where the clamp left them as they were.
    u: [L; 2],
    unclamped: [L; 2],
    /// Rows of `J W` (2x3).
    t0: V3<L>,
    t1: V3<L>,
    /// Dilated 2D covariance `[[s00, s01], [s01, s11]]` and its determinant.
    s00: L,
    s01: L,
    s11: L,
    det: L,
    /// Set where the Gaussian is in front of the near plane and its 2D covariance is
    /// positive definite: the lanes whose footprint means anything.
    valid: L,
}

/// `min(max(x, lo), hi)` as `f32::clamp` (NaN stays NaN).
#[inline(always)]
fn clamp<L: F32x8>(x: L, lo: L, hi: L) -> L {
    let x = x.lt(lo).select(lo, x);
    x.gt(hi).select(hi, x)
}

/// The camera-dependent constants of the projection.
struct Intrinsics {
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    lim_x: (f32, f32),
    lim_y: (f32, f32),
    width: f32,
    height: f32,
    rot: Mat3,
    trans: Vec3,
    centre: Vec3,
}

impl Intrinsics {
    fn new(cam: &Camera) -> Intrinsics {
        let (w, h) = (cam.width as f32, cam.height as f32);
        let (tan_x, tan_y) = (0.5 * w / cam.fx, 0.5 * h / cam.fy);
        Intrinsics {
            fx: cam.fx,
            fy: cam.fy,
            cx: cam.cx,
            cy: cam.cy,
            lim_x: (
                -(cam.cx / cam.fx + 0.3 * tan_x),
                (w - cam.cx) / cam.fx + 0.3 * tan_x,
            ),
            lim_y: (
                -(cam.cy / cam.fy + 0.3 * tan_y),
                (h - cam.cy) / cam.fy + 0.3 * tan_y,
            ),
            width: w,
            height: h,
            rot: cam.rotation,
            trans: cam.translation,
            centre: cam.centre(),
        }
    }

    /// The EWA footprint of eight Gaussians: their means, raw quaternions and scales.
    /// Lanes where it means nothing (behind the near plane, degenerate) have `valid`
    /// clear and whatever the arithmetic gave.
    #[inline(always)]
    fn footprint<L: F32x8>(&self, mean: V3<L>, quat: [L; 4], scale: V3<L>) -> Footprint<L> {
        let p_cam = M3::splat(self.rot).mul_vec(mean).add(V3::splat(self.trans));
        let z = p_cam.z;
        let [qw, qx, qy, qz] = quat;
        let q_norm = (qw * qw + qx * qx + qy * qy + qz * qz).sqrt();
        let rotates = q_norm.gt(L::splat(0.0)) & q_norm.lt(L::splat(f32::INFINITY));
        let (one, zero) = (L::splat(1.0), L::splat(0.0));
        let q = [
            rotates.select(qw / q_norm, one),
            rotates.select(qx / q_norm, zero),
            rotates.select(qy / q_norm, zero),
            rotates.select(qz / q_norm, zero),
        ];
        let rot = quat_to_mat(q);
        let rs = rot.mul_mat(&M3::diagonal(scale));
        let cov3d = rs.mul_mat(&rs.transpose());

        let (rx, ry) = (p_cam.x / z, p_cam.y / z);
        let u = [
            clamp(rx, L::splat(self.lim_x.0), L::splat(self.lim_x.1)),
            clamp(ry, L::splat(self.lim_y.0), L::splat(self.lim_y.1)),
        ];
        // `u == r`, false for NaN as `!(u != r)` is.
        let unclamped = [u[0].ge(rx) & u[0].le(rx), u[1].ge(ry) & u[1].le(ry)];
        let w = M3::splat(self.rot.transpose()); // columns of w are rows of the camera rotation
        let (fx, fy) = (L::splat(self.fx), L::splat(self.fy));
        let t0 = w.cols[0].scale(fx / z).sub(w.cols[2].scale(fx * u[0] / z));
        let t1 = w.cols[1].scale(fy / z).sub(w.cols[2].scale(fy * u[1] / z));
        let dilation = L::splat(COV2D_DILATION);
        let s00 = t0.dot(cov3d.mul_vec(t0)) + dilation;
        let s01 = t0.dot(cov3d.mul_vec(t1));
        let s11 = t1.dot(cov3d.mul_vec(t1)) + dilation;
        let det = s00 * s11 - s01 * s01;
        let valid = z.gt(L::splat(NEAR_PLANE)) & det.gt(zero) & det.lt(L::splat(f32::INFINITY));
        Footprint {
            p_cam,
            q,
            q_norm,
            rotates,
            rot,
            rs,
            cov3d,
            u,
            unclamped,
            t0,
            t1,
            s00,
            s01,
            s11,
            det,
            valid,
        }
    }

    /// Unit vectors from the camera centre to `mean` (+z where they coincide), and the
    /// distances.
    #[inline(always)]
    fn view_dir<L: F32x8>(&self, mean: V3<L>) -> (V3<L>, L) {
        let v = mean.sub(V3::splat(self.centre));
        let len = v.dot(v).sqrt();
        let dir = V3::select(len.gt(L::splat(0.0)), v.div(len), V3::splat(Vec3::Z));
        (dir, len)
    }
}

/// One rayon task's share of [`Projected`]'s arrays: `CHUNK` Gaussians from `first`.
struct ProjectedChunk<'a> {
    first: usize,
    means2d: &'a mut [f32],
    conics: &'a mut [f32],
    depths: &'a mut [f32],
    radii: &'a mut [i32],
    colours: &'a mut [f32],
    opacities: &'a mut [f32],
    bounds: &'a mut [i32],
    sigma_limits: &'a mut [f32],
    splats: &'a mut [Splat],
}

/// Projects every Gaussian (parallel over chunks of Gaussians, eight at a time in
/// vector lanes), writing into `out`.
pub fn project(g: &Gaussians, cam: &Camera, out: &mut Projected) {
    let n = g.len();
    out.resize(n);
    let intr = Intrinsics::new(cam);
    let Projected {
        means2d,
        conics,
        depths,
        radii,
        colours,
        opacities,
        bounds,
        sigma_limits,
        splats,
    } = out;
    means2d
        .par_chunks_mut(2 * CHUNK)
        .zip(conics.par_chunks_mut(3 * CHUNK))
        .zip(depths.par_chunks_mut(CHUNK))
        .zip(radii.par_chunks_mut(2 * CHUNK))
        .zip(colours.par_chunks_mut(3 * CHUNK))
        .zip(opacities.par_chunks_mut(CHUNK))
        .zip(bounds.par_chunks_mut(4 * CHUNK))
        .zip(sigma_limits.par_chunks_mut(CHUNK))
        .zip(splats.par_chunks_mut(CHUNK))
        .enumerate()
        .for_each(
            |(
                c,
                (
                    (
                        ((((((means2d, conics), depths), radii), colours), opacities), bounds),
                        sigma_limits,
                    ),
                    splats,
                ),
            )| {
                let mut out = ProjectedChunk {
                    first: c * CHUNK,
                    means2d,
                    conics,
                    depths,
                    radii,
                    colours,
                    opacities,
                    bounds,
                    sigma_limits,
                    splats,
                };
                skelgs_core::simd!(V, Avx2, Portable => {
                    for batch in Batch::covering(out.first, out.depths.len(), n) {
                        project_batch::<V>(g, &intr, batch, &mut out);
                    }
                })
            },
        );
}

/// Projects the eight Gaussians of `batch` into their places in `out`.
#[inline(always)]
fn project_batch<L: F32x8>(
    g: &Gaussians,
    intr: &Intrinsics,
    batch: Batch,
    out: &mut ProjectedChunk,
) {
    let k3 = 3 * g.sh_coeffs();
    let mean = V3::<L>::gather(|l| g.mean(batch.index(l)));
    let (dir, _) = intr.view_dir(mean);
    let dirs = dir.lanes();
    // Per Gaussian, as scalars: what calls the maths library (the same `exp` and `ln`
    // as the scalar maths everywhere else) and the SH sum of any degree.
    let opacity: [f32; 8] = each(|l| sigmoid(g.opacity_logits[batch.index(l)]));
    let raw_colour: [Vec3; 8] = each(|l| {
        let i = batch.index(l);
        sh::colour(g.sh_degree, dirs[l], &g.sh[k3 * i..k3 * (i + 1)])
    });
    let level = L::from_array(each(|l| (opacity[l] / ALPHA_MIN).ln()));
    let scale = V3::gather(|l| g.log_scale(batch.index(l)).exp());
    let quat = each(|c| batch.lanes(|i| g.quats[4 * i + c]));
    let f = intr.footprint(mean, quat, scale);

    let z = f.p_cam.z;
    let m = [
        L::splat(intr.fx) * f.p_cam.x / z + L::splat(intr.cx),
        L::splat(intr.fy) * f.p_cam.y / z + L::splat(intr.cy),
    ];
    let sigmas = L::splat(GSPLAT_RADIUS_SIGMAS);
    let r = [
        (sigmas * f.s00.sqrt()).ceil(),
        (sigmas * f.s11.sqrt()).ceil(),
    ];
    let zero = L::splat(0.0);
    let inside = (m[0] + r[0]).gt(zero)
        & (m[0] - r[0]).lt(L::splat(intr.width))
        & (m[1] + r[1]).gt(zero)
        & (m[1] - r[1]).lt(L::splat(intr.height));
    // A NaN or infinite colour (non-finite SH, or SH that overflow) has no meaning, and
    // compositing an infinite one turns the `0 · colour` of the pixels it does not cover
    // into NaN along every row of its box: it is culled with the rest.
    let colour_finite = L::from_array(each(|l| {
        f32::from_bits(if raw_colour[l].is_finite() {
            u32::MAX
        } else {
            0
        })
    }));
    let visible = colour_finite & f.valid & inside;
    let conic = [f.s11 / f.det, -f.s01 / f.det, f.s00 / f.det];
    // Opacity-aware extent: alpha ≥ 1/255 needs σ ≤ ln(255 o), and the largest |dx| on
    // that ellipse is sqrt(2 ln(255 o) Σ2d_xx). A hair of slack keeps float rounding at
    // the boundary from dropping a pixel the rule keeps.
    let reaches = visible & level.ge(zero);
    let e = (L::splat(2.0) * level).sqrt() * L::splat(1.0001) + L::splat(1e-3);
    let (ex, ey) = (e * f.s00.sqrt(), e * f.s11.sqrt());
    // Pixel i has its centre at i + 0.5.
    let half = L::splat(0.5);
    let box_lanes: [[f32; 8]; 4] = [
        (m[0] - ex - half).ceil().max(zero).to_array(),
        (m[1] - ey - half).ceil().max(zero).to_array(),
        (m[0] + ex - half)
            .floor()
            .min(L::splat(intr.width - 1.0))
            .to_array(),
        (m[1] + ey - half)
            .floor()
            .min(L::splat(intr.height - 1.0))
            .to_array(),
    ];
    // The same extent as a falloff, plus the rounding of σ's terms in f32: on that
    // ellipse they reach 2 e² s00 s11 / det, and a few roundings of 2^-24 each are far
    // below the 1e-5 of it allowed.
    let limit = half * e * e * (L::splat(1.0) + L::splat(4e-5) * f.s00 * f.s11 / f.det);
    let limit = reaches.select(limit, zero).to_array();
    let depth = z.to_array();
    let m: [[f32; 8]; 2] = each(|c| visible.select(m[c], zero).to_array());
    let r: [[f32; 8]; 2] = each(|c| visible.select(r[c], zero).to_array());
    let conic: [[f32; 8]; 3] = each(|c| visible.select(conic[c], zero).to_array());

    for l in 0..batch.count {
        let j = batch.first + l - out.first;
        let bound: [i32; 4] = each(|c| box_lanes[c][l] as i32);
        let bound = if is_set(reaches, l) && bound[0] <= bound[2] && bound[1] <= bound[3] {
            bound
        } else {
            [0, 0, -1, -1]
        };
        let colour = raw_colour[l].max(Vec3::ZERO).to_array();
        out.depths[j] = depth[l];
        out.opacities[j] = opacity[l];
        out.means2d[2 * j..2 * j + 2].copy_from_slice(&[m[0][l], m[1][l]]);
        out.conics[3 * j..3 * j + 3].copy_from_slice(&[conic[0][l], conic[1][l], conic[2][l]]);
        out.radii[2 * j..2 * j + 2].copy_from_slice(&[r[0][l] as i32, r[1][l] as i32]);
        out.colours[3 * j..3 * j + 3].copy_from_slice(&colour);
        out.bounds[4 * j..4 * j + 4].copy_from_slice(&bound);
        out.sigma_limits[j] = limit[l];
        out.splats[j] = Splat {
            mean: [m[0][l], m[1][l]],
            conic: [conic[0][l], conic[1][l], conic[2][l]],
            opacity: opacity[l],
            colour,
            sigma_limit: limit[l],
            bounds: bound,
        };
    }
}

/// The gradients of one view's loss with respect to the 2D quantities of one Gaussian.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ScreenGrad {
    pub mean2d: Vec2,
    /// With respect to the stored triple `(a, b, c)`.
    pub conic: Vec3,
    /// With respect to the clamped colour.
    pub colour: Vec3,
    /// With respect to the sigmoid opacity.
    pub opacity: f32,
}

impl ScreenGrad {
    pub const FLOATS: usize = 9;

    pub fn from_slice(s: &[f32]) -> ScreenGrad {
        ScreenGrad {
            mean2d: Vec2::new(s[0], s[1]),
            conic: Vec3::new(s[2], s[3], s[4]),
            colour: Vec3::new(s[5], s[6], s[7]),
            opacity: s[8],
        }
    }
}
/// One rayon task's share of [`Gradients`]: `CHUNK` Gaussians from `first`.
struct GradientsChunk<'a> {
    first: usize,
    means: &'a mut [f32],
    quats: &'a mut [f32],
    log_scales: &'a mut [f32],
    opacity_logits: &'a mut [f32],
    sh: &'a mut [f32],
    means2d_abs: &'a mut [f32],
}

/// Back-propagates screen-space gradients `screen` (`[N, 9]`, [`ScreenGrad`] layout) to the
/// raw parameters, adding into `grads` (parallel over chunks of Gaussians, eight at a
/// time in vector lanes).
pub fn project_backward(
    g: &Gaussians,
    cam: &Camera,
    proj: &Projected,
    screen: &[f32],
    grads: &mut Gradients,
) {
    let n = g.len();
    let intr = Intrinsics::new(cam);
    let k3 = 3 * g.sh_coeffs();
    let Gradients {
        means,
        quats,
        log_scales,
        opacity_logits,
        sh,
        means2d_abs,
    } = grads;
    means
        .par_chunks_mut(3 * CHUNK)
        .zip(quats.par_chunks_mut(4 * CHUNK))
        .zip(log_scales.par_chunks_mut(3 * CHUNK))
        .zip(opacity_logits.par_chunks_mut(CHUNK))
        .zip(sh.par_chunks_mut(k3 * CHUNK))
        .zip(means2d_abs.par_chunks_mut(CHUNK))
        .enumerate()
        .for_each(
            |(c, (((((means, quats), log_scales), opacity_logits), sh), means2d_abs))| {
                let mut out = GradientsChunk {
                    first: c * CHUNK,
                    means,
                    quats,
                    log_scales,
                    opacity_logits,
                    sh,
                    means2d_abs,
                };
                skelgs_core::simd!(V, Avx2, Portable => {
                    for batch in Batch::covering(out.first, out.opacity_logits.len(), n) {
                        project_backward_batch::<V>(g, &intr, proj, screen, batch, &mut out);
                    }
                })
            },
        );
}

/// The backward of [`project_batch`] for the eight Gaussians of `batch`.
#[inline(always)]
fn project_backward_batch<L: F32x8>(
    g: &Gaussians,
    intr: &Intrinsics,
    proj: &Projected,
    screen: &[f32],
    batch: Batch,
    out: &mut GradientsChunk,
) {
    // Nothing reaches the gradients of a Gaussian that touches no pixel.
    if (0..batch.count).all(|l| !proj.is_visible(batch.index(l))) {
        return;
    }
    let sg: [ScreenGrad; 8] = each(|l| {
        let i = batch.index(l);
        ScreenGrad::from_slice(&screen[ScreenGrad::FLOATS * i..ScreenGrad::FLOATS * (i + 1)])
    });
    let mean = V3::<L>::gather(|l| g.mean(batch.index(l)));
    let scale = V3::gather(|l| g.log_scale(batch.index(l)).exp());
    let quat = each(|c| batch.lanes(|i| g.quats[4 * i + c]));
    let f = intr.footprint(mean, quat, scale);
    let (dir, dist) = intr.view_dir(mean);
    let (dirs, dists) = (dir.lanes(), dist.to_array());

    // Per Gaussian, as scalars: the opacity, the SH colour of any degree, and the
    // densification statistic.
    let k = g.sh_coeffs();
    let mut sh_d_mean = [Vec3::ZERO; 8];
    for l in 0..batch.count {
        let i = batch.index(l);
        if !proj.is_visible(i) {
            continue;
        }
        let j = i - out.first;
        out.means2d_abs[j] += length_without_overflow(sg[l].mean2d);
        if !is_set(f.valid, l) {
            continue;
        }
        // Opacity: o = sigmoid(l).
        let o = proj.opacities[i];
        out.opacity_logits[j] += sg[l].opacity * o * (1.0 - o);

        // Colour: c = max(Σ sh_k Y_k(dir) + 0.5, 0), dir = normalise(mean − centre).
        let coeffs = g.sh_of(i);
        let (dir, dist) = (dirs[l], dists[l]);
        let mut y = [0.0; 16];
        let raw = sh::colour_and_basis(g.sh_degree, dir, coeffs, &mut y);
        let d_raw = Vec3::select(raw.cmpge(Vec3::ZERO), sg[l].colour, Vec3::ZERO);
        let d_sh = &mut out.sh[3 * k * j..3 * k * (j + 1)];
        for kk in 0..k {
            for c in 0..3 {
                d_sh[3 * kk + c] += d_raw[c] * y[kk];
            }
        }
        if g.sh_degree > 0 && dist > 0.0 {
            let mut dy = [Vec3::ZERO; 16];
            sh::basis_gradient(g.sh_degree, dir, &mut dy);
            let mut d_dir = Vec3::ZERO;
            for kk in 1..k {
                let c = Vec3::new(coeffs[3 * kk], coeffs[3 * kk + 1], coeffs[3 * kk + 2]);
                d_dir += d_raw.dot(c) * dy[kk];
            }
            sh_d_mean[l] += (d_dir - dir * dir.dot(d_dir)) / dist;
        }
    }

    // Conic = inverse of the dilated 2D covariance: dΣ2 = −M G M.
    let lanes = |f: fn(&ScreenGrad) -> f32| L::from_array(each(|l| f(&sg[l])));
    let det = f.det;
    let (a, b, c) = (f.s11 / det, -f.s01 / det, f.s00 / det);
    let (ga, gb, gc) = (
        lanes(|s| s.conic.x),
        L::splat(0.5) * lanes(|s| s.conic.y),
        lanes(|s| s.conic.z),
    );
    // M G = [[a ga + b gb, a gb + b gc], [b ga + c gb, b gb + c gc]]
    let (mg00, mg01, mg10, mg11) = (
        a * ga + b * gb,
        a * gb + b * gc,
        b * ga + c * gb,
        b * gb + c * gc,
    );
    let g00 = -(mg00 * a + mg01 * b);
    let g01 = -(mg00 * b + mg01 * c);
    let g11 = -(mg10 * b + mg11 * c);

    // Σ2 = T Σ Tᵀ + 0.3 I with T rows t0, t1: dΣ = Tᵀ G T, dT = 2 G T Σ.
    let (t0, t1) = (f.t0, f.t1);
    let d_cov3d = M3::outer(t0, t0)
        .scale(g00)
        .add(&M3::outer(t0, t1).add(&M3::outer(t1, t0)).scale(g01))
        .add(&M3::outer(t1, t1).scale(g11));
    let two = L::splat(2.0);
    let d_t0 = f.cov3d.mul_vec(t0.scale(g00).add(t1.scale(g01))).scale(two);
    let d_t1 = f.cov3d.mul_vec(t0.scale(g01).add(t1.scale(g11))).scale(two);

    // T = J W: J00 = fx/z, J02 = −fx u/z, J11 = fy/z, J12 = −fy v/z.
    let w = M3::splat(intr.rot.transpose());
    let (d_j00, d_j02) = (d_t0.dot(w.cols[0]), d_t0.dot(w.cols[2]));
    let (d_j11, d_j12) = (d_t1.dot(w.cols[1]), d_t1.dot(w.cols[2]));
    let V3 { x, y: yc, z } = f.p_cam;
    let (fx, fy) = (L::splat(intr.fx), L::splat(intr.fy));
    let zero = L::splat(0.0);
    let mut d_pc = V3 {
        x: zero,
        y: zero,
        z: zero,
    };
    d_pc.z += -fx / (z * z) * d_j00 - fy / (z * z) * d_j11;
    d_pc.z += fx * f.u[0] / (z * z) * d_j02 + fy * f.u[1] / (z * z) * d_j12;
    let (d_u, d_v) = (-fx / z * d_j02, -fy / z * d_j12);
    d_pc.x = f.unclamped[0].select(d_pc.x + d_u / z, d_pc.x);
    d_pc.z = f.unclamped[0].select(d_pc.z - d_u * x / (z * z), d_pc.z);
    d_pc.y = f.unclamped[1].select(d_pc.y + d_v / z, d_pc.y);
    d_pc.z = f.unclamped[1].select(d_pc.z - d_v * yc / (z * z), d_pc.z);
    // Mean: (fx x/z + cx, fy y/z + cy).
    let (gmx, gmy) = (lanes(|s| s.mean2d.x), lanes(|s| s.mean2d.y));
    d_pc.x += fx / z * gmx;
    d_pc.y += fy / z * gmy;
    d_pc.z = d_pc.z - (fx * x * gmx + fy * yc * gmy) / (z * z);
    let d_mean = V3::gather(|l| sh_d_mean[l]).add(w.mul_vec(d_pc)).lanes();

    // Σ = (R S)(R S)ᵀ: d(RS) = 2 dΣ R S, dR_ij = d(RS)_ij s_j, ds_j = Σ_i d(RS)_ij R_ij.
    let d_rs = d_cov3d.scale(two).mul_mat(&f.rs);
    let scales = [scale.x, scale.y, scale.z];
    let d_rot = M3 {
        cols: each(|j| d_rs.cols[j].scale(scales[j])),
    };
    let d_log_scale: [[f32; 8]; 3] =
        each(|j| (d_rs.cols[j].dot(f.rot.cols[j]) * scales[j]).to_array());
    let dq = quat_mat_backward(f.q, &d_rot);
    let q = f.q;
    let dot = dq[0] * q[0] + dq[1] * q[1] + dq[2] * q[2] + dq[3] * q[3];
    let d_quat: [[f32; 8]; 4] = each(|j| ((dq[j] - q[j] * dot) / f.q_norm).to_array());

    for l in 0..batch.count {
        let i = batch.index(l);
        if !proj.is_visible(i) || !is_set(f.valid, l) {
            continue;
        }
        let j = i - out.first;
        for (dst, v) in out.means[3 * j..3 * j + 3]
            .iter_mut()
            .zip(d_mean[l].to_array())
        {
            *dst += v;
        }
        for (dst, v) in out.log_scales[3 * j..3 * j + 3].iter_mut().zip(d_log_scale) {
            *dst += v[l];
        }
        if is_set(f.rotates, l) {
            for (dst, v) in out.quats[4 * j..4 * j + 4].iter_mut().zip(d_quat) {
                *dst += v[l];
            }
        }
    }
}

/// `|v|`, also where `|v|²` overflows f32 although `|v|` does not (huge but finite
/// gradients, e.g. behind a Gaussian with a huge colour, would otherwise give an infinite
/// densification statistic); bit for bit `v.length()` wherever that is finite.
#[inline(always)]
fn length_without_overflow(v: Vec2) -> f32 {
    let plain = v.length();
    if plain.is_finite() || !v.is_finite() {
        return plain;
    }
    let m = v.x.abs().max(v.y.abs());
    m * (v / m).length()
}
