//! Rasterizer pass 1 of 3: each 3D Gaussian to its screen-space footprint (EWA splatting,
//! `docs/formats.md`, "Rasterization rule"), its colour and opacity; and the backward
//! of it.

use glam::{Mat3, Vec2, Vec3};
use rayon::prelude::*;
use skelgs_core::gaussians::sigmoid;
use skelgs_core::{Camera, Gaussians};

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

/// Rotation matrix of a normalised w-first quaternion.
#[inline(always)]
fn quat_to_mat(w: f32, x: f32, y: f32, z: f32) -> Mat3 {
    Mat3::from_cols(
        Vec3::new(
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y + w * z),
            2.0 * (x * z - w * y),
        ),
        Vec3::new(
            2.0 * (x * y - w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z + w * x),
        ),
        Vec3::new(
            2.0 * (x * z + w * y),
            2.0 * (y * z - w * x),
            1.0 - 2.0 * (x * x + y * y),
        ),
    )
}

/// Everything the forward computes for one Gaussian, kept so that the backward replays
/// exactly the same arithmetic.
struct Footprint {
    p_cam: Vec3,
    /// Normalised quaternion (w, x, y, z) and the raw norm; norm 0 means "no rotation".
    q: [f32; 4],
    q_norm: f32,
    rot: Mat3,
    scale: Vec3,
    cov3d: Mat3,
    /// Jacobian-clamped x/z and y/z and whether the clamp was active.
    u: Vec2,
    clamped: [bool; 2],
    /// Rows of `J W` (2x3).
    t0: Vec3,
    t1: Vec3,
    /// Dilated 2D covariance `[[s00, s01], [s01, s11]]`.
    s00: f32,
    s01: f32,
    s11: f32,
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

    /// The EWA footprint of Gaussian i, or None when it is behind the near plane or degenerate.
    #[inline(always)]
    fn footprint(&self, g: &Gaussians, i: usize) -> Option<Footprint> {
        let p_cam = self.rot * g.mean(i) + self.trans;
        let z = p_cam.z;
        // Written so that NaN is culled too.
        if !(z > NEAR_PLANE) {
            return None;
        }
        let [qw, qx, qy, qz] = g.quat_wxyz(i);
        let q_norm = (qw * qw + qx * qx + qy * qy + qz * qz).sqrt();
        let q = if q_norm > 0.0 && q_norm.is_finite() {
            [qw / q_norm, qx / q_norm, qy / q_norm, qz / q_norm]
        } else {
            [1.0, 0.0, 0.0, 0.0]
        };
        let rot = quat_to_mat(q[0], q[1], q[2], q[3]);
        let scale = g.log_scale(i).exp();
        let m = rot * Mat3::from_diagonal(scale);
        let cov3d = m * m.transpose();

        let (rx, ry) = (p_cam.x / z, p_cam.y / z);
        let u = Vec2::new(
            rx.clamp(self.lim_x.0, self.lim_x.1),
            ry.clamp(self.lim_y.0, self.lim_y.1),
        );
        let clamped = [u.x != rx, u.y != ry];
        let w = self.rot.transpose(); // columns of w are rows of the camera rotation
        let t0 = (self.fx / z) * w.col(0) - (self.fx * u.x / z) * w.col(2);
        let t1 = (self.fy / z) * w.col(1) - (self.fy * u.y / z) * w.col(2);
        let s00 = t0.dot(cov3d * t0) + COV2D_DILATION;
        let s01 = t0.dot(cov3d * t1);
        let s11 = t1.dot(cov3d * t1) + COV2D_DILATION;
        let det = s00 * s11 - s01 * s01;
        if !(det > 0.0) || !det.is_finite() {
            return None;
        }
        Some(Footprint {
            p_cam,
            q,
            q_norm,
            rot,
            scale,
            cov3d,
            u,
            clamped,
            t0,
            t1,
            s00,
            s01,
            s11,
        })
    }

    #[inline(always)]
    fn view_dir(&self, mean: Vec3) -> (Vec3, f32) {
        let v = mean - self.centre;
        let len = v.length();
        (if len > 0.0 { v / len } else { Vec3::Z }, len)
    }
}

/// Projects every Gaussian (parallel over Gaussians), writing into `out`.
pub fn project(g: &Gaussians, cam: &Camera, out: &mut Projected) {
    let n = g.len();
    out.resize(n);
    let intr = Intrinsics::new(cam);
    let k3 = 3 * g.sh_coeffs();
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
        .par_chunks_mut(2)
        .zip(conics.par_chunks_mut(3))
        .zip(depths.par_iter_mut())
        .zip(radii.par_chunks_mut(2))
        .zip(colours.par_chunks_mut(3))
        .zip(opacities.par_iter_mut())
        .zip(bounds.par_chunks_mut(4))
        .zip(sigma_limits.par_iter_mut())
        .zip(splats.par_iter_mut())
        .enumerate()
        .for_each(
            |(
                i,
                ((((((((mean2d, conic), depth), radius), colour), opacity), bound), limit), splat),
            )| {
                // The Gaussian's arrays, written by a closure whose early returns are the
                // culls; then the record copied from them. In `simd!`'s copies: the SH
                // sums and the small matrix products take AVX2 and FMA's encodings.
                skelgs_core::simd!((|| {
                    let mean = g.mean(i);
                    *depth = (intr.rot * mean + intr.trans).z;
                    mean2d.fill(0.0);
                    conic.fill(0.0);
                    radius.fill(0);
                    bound.copy_from_slice(&[0, 0, -1, -1]);
                    *limit = 0.0;
                    let o = sigmoid(g.opacity_logits[i]);
                    *opacity = o;
                    let (dir, _) = intr.view_dir(mean);
                    let raw_colour = sh::colour(g.sh_degree, dir, &g.sh[k3 * i..k3 * (i + 1)]);
                    colour.copy_from_slice(&raw_colour.max(Vec3::ZERO).to_array());
                    // A NaN or infinite colour (non-finite SH, or SH that overflow) has no
                    // meaning, and compositing an infinite one turns the `0 · colour` of the
                    // pixels it does not cover into NaN along every row of its box: cull it.
                    if !raw_colour.is_finite() {
                        return;
                    }
                    let Some(f) = intr.footprint(g, i) else {
                        return;
                    };
                    let z = f.p_cam.z;
                    let m = Vec2::new(
                        intr.fx * f.p_cam.x / z + intr.cx,
                        intr.fy * f.p_cam.y / z + intr.cy,
                    );
                    let r = Vec2::new(
                        (GSPLAT_RADIUS_SIGMAS * f.s00.sqrt()).ceil(),
                        (GSPLAT_RADIUS_SIGMAS * f.s11.sqrt()).ceil(),
                    );
                    let inside = m.x + r.x > 0.0
                        && m.x - r.x < intr.width
                        && m.y + r.y > 0.0
                        && m.y - r.y < intr.height;
                    if !inside {
                        return;
                    }
                    let det = f.s00 * f.s11 - f.s01 * f.s01;
                    mean2d.copy_from_slice(&m.to_array());
                    conic.copy_from_slice(&[f.s11 / det, -f.s01 / det, f.s00 / det]);
                    radius.copy_from_slice(&[r.x as i32, r.y as i32]);
                    // Opacity-aware extent: alpha ≥ 1/255 needs σ ≤ ln(255 o), and the largest |dx|
                    // on that ellipse is sqrt(2 ln(255 o) Σ2d_xx). A hair of slack keeps float
                    // rounding at the boundary from dropping a pixel the rule keeps.
                    let level = (o / ALPHA_MIN).ln();
                    if !(level >= 0.0) {
                        return;
                    }
                    let e = (2.0 * level).sqrt() * 1.0001 + 1e-3;
                    let (ex, ey) = (e * f.s00.sqrt(), e * f.s11.sqrt());
                    // Pixel i has its centre at i + 0.5.
                    let x0 = ((m.x - ex - 0.5).ceil().max(0.0)) as i32;
                    let x1 = ((m.x + ex - 0.5).floor().min(intr.width - 1.0)) as i32;
                    let y0 = ((m.y - ey - 0.5).ceil().max(0.0)) as i32;
                    let y1 = ((m.y + ey - 0.5).floor().min(intr.height - 1.0)) as i32;
                    if x0 <= x1 && y0 <= y1 {
                        bound.copy_from_slice(&[x0, y0, x1, y1]);
                    }
                    // The same extent as a falloff, plus the rounding of σ's terms in f32: on
                    // that ellipse they reach 2 e² s00 s11 / det, and a few roundings of 2^-24
                    // each are far below the 1e-5 of it allowed.
                    *limit = 0.5 * e * e * (1.0 + 4e-5 * f.s00 * f.s11 / det);
                })());
                *splat = Splat {
                    mean: [mean2d[0], mean2d[1]],
                    conic: [conic[0], conic[1], conic[2]],
                    opacity: *opacity,
                    colour: [colour[0], colour[1], colour[2]],
                    sigma_limit: *limit,
                    bounds: [bound[0], bound[1], bound[2], bound[3]],
                };
            },
        );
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

/// Back-propagates screen-space gradients `screen` (`[N, 9]`, [`ScreenGrad`] layout) to the
/// raw parameters, adding into `grads` (parallel over Gaussians).
pub fn project_backward(
    g: &Gaussians,
    cam: &Camera,
    proj: &Projected,
    screen: &[f32],
    grads: &mut Gradients,
) {
    let intr = Intrinsics::new(cam);
    let degree = g.sh_degree;
    let k = g.sh_coeffs();
    let Gradients {
        means,
        quats,
        log_scales,
        opacity_logits,
        sh: sh_grads,
        means2d_abs,
    } = grads;
    means
        .par_chunks_mut(3)
        .zip(quats.par_chunks_mut(4))
        .zip(log_scales.par_chunks_mut(3))
        .zip(opacity_logits.par_iter_mut())
        .zip(sh_grads.par_chunks_mut(3 * k))
        .zip(means2d_abs.par_iter_mut())
        .enumerate()
        .for_each(
            |(i, (((((d_mean, d_quat), d_log_scale), d_logit), d_sh), d_abs))| {
                skelgs_core::simd!({
                    if !proj.is_visible(i) {
                        return;
                    }
                    let sg = ScreenGrad::from_slice(
                        &screen[ScreenGrad::FLOATS * i..ScreenGrad::FLOATS * (i + 1)],
                    );
                    *d_abs += length_without_overflow(sg.mean2d);
                    let Some(f) = intr.footprint(g, i) else {
                        return;
                    };
                    let mean = g.mean(i);

                    // Opacity: o = sigmoid(l).
                    let o = proj.opacities[i];
                    *d_logit += sg.opacity * o * (1.0 - o);

                    // Colour: c = max(Σ sh_k Y_k(dir) + 0.5, 0), dir = normalise(mean − centre).
                    let coeffs = g.sh_of(i);
                    let (dir, dist) = intr.view_dir(mean);
                    let mut y = [0.0; 16];
                    let raw = sh::colour_and_basis(degree, dir, coeffs, &mut y);
                    let d_raw = Vec3::select(raw.cmpge(Vec3::ZERO), sg.colour, Vec3::ZERO);
                    for kk in 0..k {
                        for c in 0..3 {
                            d_sh[3 * kk + c] += d_raw[c] * y[kk];
                        }
                    }
                    let mut d_mean_world = Vec3::ZERO;
                    if degree > 0 && dist > 0.0 {
                        let mut dy = [Vec3::ZERO; 16];
                        sh::basis_gradient(degree, dir, &mut dy);
                        let mut d_dir = Vec3::ZERO;
                        for kk in 1..k {
                            let c =
                                Vec3::new(coeffs[3 * kk], coeffs[3 * kk + 1], coeffs[3 * kk + 2]);
                            d_dir += d_raw.dot(c) * dy[kk];
                        }
                        d_mean_world += (d_dir - dir * dir.dot(d_dir)) / dist;
                    }

                    // Conic = inverse of the dilated 2D covariance: dΣ2 = −M G M.
                    let det = f.s00 * f.s11 - f.s01 * f.s01;
                    let (a, b, c) = (f.s11 / det, -f.s01 / det, f.s00 / det);
                    let (ga, gb, gc) = (sg.conic.x, 0.5 * sg.conic.y, sg.conic.z);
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
                    let d_cov3d = g00 * outer(f.t0, f.t0)
                        + g01 * (outer(f.t0, f.t1) + outer(f.t1, f.t0))
                        + g11 * outer(f.t1, f.t1);
                    let d_t0 = 2.0 * (f.cov3d * (g00 * f.t0 + g01 * f.t1));
                    let d_t1 = 2.0 * (f.cov3d * (g01 * f.t0 + g11 * f.t1));

                    // T = J W: J00 = fx/z, J02 = −fx u/z, J11 = fy/z, J12 = −fy v/z.
                    let w = intr.rot.transpose();
                    let (d_j00, d_j02) = (d_t0.dot(w.col(0)), d_t0.dot(w.col(2)));
                    let (d_j11, d_j12) = (d_t1.dot(w.col(1)), d_t1.dot(w.col(2)));
                    let (x, yc, z) = (f.p_cam.x, f.p_cam.y, f.p_cam.z);
                    let (fx, fy) = (intr.fx, intr.fy);
                    let mut d_pc = Vec3::ZERO;
                    d_pc.z += -fx / (z * z) * d_j00 - fy / (z * z) * d_j11;
                    d_pc.z += fx * f.u.x / (z * z) * d_j02 + fy * f.u.y / (z * z) * d_j12;
                    let (d_u, d_v) = (-fx / z * d_j02, -fy / z * d_j12);
                    if !f.clamped[0] {
                        d_pc.x += d_u / z;
                        d_pc.z -= d_u * x / (z * z);
                    }
                    if !f.clamped[1] {
                        d_pc.y += d_v / z;
                        d_pc.z -= d_v * yc / (z * z);
                    }
                    // Mean: (fx x/z + cx, fy y/z + cy).
                    d_pc.x += fx / z * sg.mean2d.x;
                    d_pc.y += fy / z * sg.mean2d.y;
                    d_pc.z -= (fx * x * sg.mean2d.x + fy * yc * sg.mean2d.y) / (z * z);
                    d_mean_world += intr.rot.transpose() * d_pc;
                    for (dst, v) in d_mean.iter_mut().zip(d_mean_world.to_array()) {
                        *dst += v;
                    }

                    // Σ = (R S)(R S)ᵀ: d(RS) = 2 dΣ R S, dR_ij = d(RS)_ij s_j, ds_j = Σ_i d(RS)_ij R_ij.
                    let rs = f.rot * Mat3::from_diagonal(f.scale);
                    let d_rs = 2.0 * d_cov3d * rs;
                    let mut d_rot = Mat3::ZERO;
                    for j in 0..3 {
                        *d_rot.col_mut(j) = d_rs.col(j) * f.scale[j];
                        d_log_scale[j] += d_rs.col(j).dot(f.rot.col(j)) * f.scale[j];
                    }
                    if f.q_norm > 0.0 && f.q_norm.is_finite() {
                        let dq = quat_mat_backward(f.q, d_rot);
                        let q = f.q;
                        let dot = dq[0] * q[0] + dq[1] * q[1] + dq[2] * q[2] + dq[3] * q[3];
                        for j in 0..4 {
                            d_quat[j] += (dq[j] - q[j] * dot) / f.q_norm;
                        }
                    }
                })
            },
        );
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

/// `a bᵀ`.
#[inline(always)]
fn outer(a: Vec3, b: Vec3) -> Mat3 {
    Mat3::from_cols(a * b.x, a * b.y, a * b.z)
}

/// Gradient of `quat_to_mat(q)` with respect to the normalised quaternion (w, x, y, z).
#[inline(always)]
fn quat_mat_backward(q: [f32; 4], d: Mat3) -> [f32; 4] {
    let [w, x, y, z] = q;
    // g(i, j) = dL/dR_ij (row i, column j).
    let g = |i: usize, j: usize| d.col(j)[i];
    [
        2.0 * (-z * g(0, 1) + y * g(0, 2) + z * g(1, 0) - x * g(1, 2) - y * g(2, 0) + x * g(2, 1)),
        2.0 * (y * g(0, 1) + z * g(0, 2) + y * g(1, 0) - 2.0 * x * g(1, 1) - w * g(1, 2)
            + z * g(2, 0)
            + w * g(2, 1)
            - 2.0 * x * g(2, 2)),
        2.0 * (-2.0 * y * g(0, 0) + x * g(0, 1) + w * g(0, 2) + x * g(1, 0) + z * g(1, 2)
            - w * g(2, 0)
            + z * g(2, 1)
            - 2.0 * y * g(2, 2)),
        2.0 * (-2.0 * z * g(0, 0) - w * g(0, 1) + x * g(0, 2) + w * g(1, 0) - 2.0 * z * g(1, 1)
            + y * g(1, 2)
            + x * g(2, 0)
            + y * g(2, 1)),
    ]
}
