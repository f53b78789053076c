//! Finite-difference checks of the whole chain the dynamic stages differentiate:
//!
//! canonical Gaussians → FK + LBS (`skelgs_rig::kinematics`) → the field at (posed
//! position, t) (`skelgs_deform::apply`) → the rasterizer (`skelgs_render::Rasterizer`,
//! two views) → the stages' view loss (λ_rgb ((1 − k) L1 + k D-SSIM) + λ_mask MSE(alpha))
//! [+ the field's regularisers],
//!
//! glued exactly as `stage_rigid` and `stage_nonrigid` glue it (the field reads the posed
//! positions; its backward turns the posed-position gradient into the pre-field one,
//! which LBS maps back to the canonical model, whose rotation and position gradients are
//! then replaced by the canonical ones while scales, opacities and SH pass through). Every
//! parameter group of both stages is checked: the rigid stage's `poses` [T, B, 4] and
//! `root_translation` [T, 3]; the non-rigid stage's canonical means, quats, log-scales,
//! opacity logits, SH, the field's planes and its MLP.
//!
//! How the differences are taken. The chain is float32 (the kinematics is float64 inside
//! but writes float32 Gaussians; the field and the rasterizer are float32). A float32
//! image rounds each pixel by ~3e-8, which puts a noise of ~5e-10 on the loss: far too
//! much against the per-coordinate gradients here (1e-6 … 1e-2) at the small steps the
//! discontinuities below force. So the differences evaluate the chain up to the posed,
//! field-offset Gaussians with the production code (float32, as the stages run it) and
//! render those with the float64 dense rasterizer (`skelgs_render::reference`, the oracle
//! the tiled one matches to 1e-5), and the loss in float64 (the same L1, D-SSIM, MSE and
//! regularisers). What remains is the float32 rounding of the posed Gaussians, ~1e-11 on
//! the loss. The analytic side is the production backward, unchanged. Each checked
//! coordinate is perturbed by ±h in float32 and the difference divided by the step taken.
//!
//! The rendered loss is only piecewise smooth: a (pixel, Gaussian) pair crossing the
//! 1/255 alpha threshold, the 0.99 clamp or the transmittance stop, or a Gaussian entering
//! or leaving the view, makes a jump that the analytic gradient rightly ignores. So every
//! evaluation also keeps a record: the dense render's counts of composited pairs and
//! stopped pixels, and a replay of the tiled forward's rule on its projected Gaussians
//! and tile lists (with `composite::pixel_alpha`, the very alpha both of its passes use)
//! giving, per pixel, the Gaussians composited and whether they were clamped, and per
//! Gaussian whether it is visible and whether a colour channel is clamped at 0; and, for
//! the field, which hidden ReLUs are active and which bilinear cell each query falls in
//! at every Gaussian (kinks, not jumps, but a ReLU an h away from its corner bends the
//! difference by tens of per cent). A coordinate is differenced with the largest step of
//! 1e-3, 3e-4, 1e-4, 3e-5, 1e-5 whose ±h evaluations have exactly the base's record;
//! coordinates where none does are skipped and counted (at most a fifth of a group). The
//! scene keeps clear of the other non-smooth spots: colours well above 0, means inside
//! the view (no Jacobian clamp), small joint rotations (no quaternion sign flip in the
//! blend), L1 targets at least 0.05 from the rendered value, time-plane features away
//! from 1 (the time-L1 kink). Every coordinate of every group is checked (the poses: the
//! frames of the window; the root: the frame's own; the rest get exactly zero).
//!
//! Tolerance: |analytic − numeric| ≤ 1e-2 · max(|analytic|, |numeric|) + floor, with the
//! floor 1e-3 of the group's largest |analytic| (for coordinates whose gradient is nearly
//! zero). Worst relative errors seen (above 10× the floor): poses 2.6e-3, root
//! translation 8.6e-5, means 5.8e-3, quats 1.5e-4, log-scales 2.1e-5, opacity logits
//! 9.8e-6, SH 7.2e-6, field planes 5.3e-4, field MLP 3.0e-3; worst error / tolerance 0.26.
//! A 3 % error in one branch of LBS's quaternion-product backward fails poses and quats.
//! The errors are printed (`--nocapture`).

use glam::{DQuat, DVec3, Vec3};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use skelgs_core::gaussians::{logit, rgb_to_sh0, sh_coeffs};
use skelgs_core::{Camera, Gaussians, Orbit};
use skelgs_deform::apply::{self, time_coordinate, Bounds};
use skelgs_deform::field::{Field, FieldConfig};
use skelgs_deform::hexplane::{HexPlaneConfig, PLANES};
use skelgs_deform::regularise;
use skelgs_render::composite::{pixel_alpha, Lanes, ALPHA_MAX, T_STOP};
use skelgs_render::loss::{dssim, l1, mse, ssim};
use skelgs_render::reference::{self, Params64};
use skelgs_render::tiles::TILE;
use skelgs_render::{Gradients, Rasterizer};
use skelgs_rig::kinematics::{self, FrameKinematics};
use skelgs_rig::motion::{frame_kinematics, Motion};
use skelgs_rig::skeleton::Skeleton;
use skelgs_rig::skinning::{skin, SkinWeights, SkinningMode};

const SIZE: u32 = 32;
const FRAMES: usize = 3;
const WINDOW: usize = 1;
const FRAME: usize = 1;
const LAMBDA_RGB: f32 = 1.0;
const LAMBDA_MASK: f32 = 0.5;
const LAMBDA_DSSIM: f32 = 0.2;
const LAMBDA_PLANE_TV: f32 = 0.04;
const LAMBDA_TIME_SMOOTHNESS: f32 = 0.2;
const LAMBDA_TIME_L1: f32 = 0.02;
const STEPS: [f32; 5] = [1e-3, 3e-4, 1e-4, 3e-5, 1e-5];
const RELATIVE: f64 = 1e-2;
const FLOOR: f64 = 1e-3;

struct Scene {
    skeleton: Skeleton,
    skin: SkinWeights,
    canonical: Gaussians,
    theta: Vec<f32>,
    root: Vec<f32>,
    field: Field,
    bounds: Bounds,
    cameras: Vec<Camera>,
    background: Vec3,
    /// Per view: RGB `[H,W,3]` and alpha `[H,W]` targets.
    targets: Vec<(Vec<f32>, Vec<f32>)>,
}

/// root → spine → {arm_l, arm_r}
fn skeleton() -> Skeleton {
    Skeleton {
        names: ["root", "spine", "arm_l", "arm_r"]
            .map(String::from)
            .to_vec(),
        parents: vec![-1, 0, 1, 1],
        positions: vec![
            Vec3::new(0.0, -0.2, 0.0),
            Vec3::new(0.0, 0.05, 0.0),
            Vec3::new(0.15, 0.15, 0.0),
            Vec3::new(-0.15, 0.12, 0.05),
        ],
    }
}

fn random_quat(rng: &mut impl Rng, max_angle: f64, scale: (f64, f64)) -> [f32; 4] {
    let axis = DVec3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
    )
    .normalize();
    let q = DQuat::from_axis_angle(axis, rng.random_range(-max_angle..max_angle))
        * rng.random_range(scale.0..scale.1);
    [q.w as f32, q.x as f32, q.y as f32, q.z as f32]
}

fn scene() -> Scene {
    let mut rng = Pcg64Mcg::seed_from_u64(2024);
    let skeleton = skeleton();
    let degree = 1;
    let k = sh_coeffs(degree);
    let mut canonical = Gaussians::new(degree);
    let n = 36;
    for _ in 0..n {
        let mean = Vec3::new(
            rng.random_range(-0.3..0.3),
            rng.random_range(-0.3..0.3),
            rng.random_range(-0.2..0.2),
        );
        let quat = random_quat(&mut rng, 3.0, (0.8, 1.2));
        let log_scale = Vec3::new(
            rng.random_range(-2.8..-2.1),
            rng.random_range(-2.8..-2.1),
            rng.random_range(-2.8..-2.1),
        );
        let mut sh = vec![0.0f32; 3 * k];
        for (j, c) in sh.iter_mut().enumerate() {
            *c = if j < 3 {
                rgb_to_sh0(rng.random_range(0.3..0.75))
            } else {
                rng.random_range(-0.08..0.08)
            };
        }
        canonical.push(
            mean,
            quat,
            log_scale,
            logit(rng.random_range(0.25..0.6)),
            &sh,
        );
    }
    let points: Vec<Vec3> = canonical.means.chunks(3).map(Vec3::from_slice).collect();
    let skin = skin(&points, &skeleton, 2, SkinningMode::Idw);

    // Raw (unnormalised) poses: small rotations, so the blend's sign alignment never
    // flips; a little root motion.
    let theta: Vec<f32> = (0..FRAMES * skeleton.len())
        .flat_map(|_| random_quat(&mut rng, 0.35, (0.85, 1.15)))
        .collect();
    let root: Vec<f32> = (0..3 * FRAMES)
        .map(|_| rng.random_range(-0.04..0.04))
        .collect();

    // A tiny field with every parameter random; small heads so that the offsets are a
    // fraction of a Gaussian's size. Time planes stay away from 1 (time L1's kink).
    let cfg = FieldConfig {
        hexplane: HexPlaneConfig {
            features: 2,
            resolution: 3,
            time_resolution: 3,
            multires: vec![1, 2],
        },
        hidden: 6,
    };
    let mut field = Field::new(&cfg, 5);
    for planes in field.planes.planes.iter_mut() {
        for (p, plane) in planes.iter_mut().enumerate() {
            let time = PLANES[p].1 == 3;
            for v in plane.data.iter_mut() {
                *v = if time {
                    let d = rng.random_range(0.1..0.4);
                    if rng.random::<bool>() {
                        1.0 + d
                    } else {
                        1.0 - d
                    }
                } else {
                    rng.random_range(0.5..1.3)
                };
            }
        }
    }
    for v in field.hidden.bias.iter_mut() {
        *v = rng.random_range(-0.2..0.2);
    }
    for v in field.heads.weight.iter_mut() {
        *v = rng.random_range(-0.03..0.03);
    }
    for v in field.heads.bias.iter_mut() {
        *v = rng.random_range(-0.02..0.02);
    }

    // The field's box as the stage builds it: the posed Gaussians of every frame, padded.
    let motion = motion_of(&theta, &root);
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    for f in 0..FRAMES {
        let k = motion.kinematics(&skeleton, f);
        let (mut m, mut q) = (canonical.means.clone(), canonical.quats.clone());
        kinematics::deform(
            &k,
            &canonical.means,
            &canonical.quats,
            &skin,
            &mut m,
            &mut q,
        );
        let b = Bounds::of(&m, 0.0);
        for a in 0..3 {
            lo[a] = lo[a].min(b.lo[a]);
            hi[a] = hi[a].max(b.hi[a]);
        }
    }
    let bounds = Bounds::of(&[lo, hi].concat(), 0.1);

    let cameras = [(20.0f32, 10.0f32), (115.0, -15.0)]
        .map(|(az, el)| {
            Camera::orbit(
                Orbit {
                    azimuth_deg: az,
                    elevation_deg: el,
                    radius: 2.4,
                },
                SIZE,
                SIZE,
                40.0,
            )
        })
        .to_vec();
    let mut sc = Scene {
        skeleton,
        skin,
        canonical,
        theta,
        root,
        field,
        bounds,
        cameras,
        background: Vec3::new(0.9, 0.8, 0.7),
        targets: Vec::new(),
    };
    // Targets: the chain's own render, offset by 0.05–0.15 with a random sign per value,
    // so that no L1 term sits at its kink.
    let posed = nonrigid_posed(&sc, &sc.canonical, &sc.field).0;
    let mut r = Rasterizer::new();
    sc.targets = sc
        .cameras
        .iter()
        .map(|cam| {
            let out = r.forward(&posed, cam, sc.background);
            let mut off = |v: &[f32]| -> Vec<f32> {
                v.iter()
                    .map(|&x| {
                        let d = rng.random_range(0.05..0.15);
                        if rng.random::<bool>() {
                            x + d
                        } else {
                            x - d
                        }
                    })
                    .collect()
            };
            (off(&out.image), off(&out.alpha))
        })
        .collect();
    // The scene is where the test assumes it is: every mean well inside both views.
    for cam in &sc.cameras {
        r.forward(&posed, cam, sc.background);
        for (i, m) in r.projected.means2d.chunks(2).enumerate() {
            assert!(
                r.projected.is_visible(i) && m.iter().all(|&v| v > 1.0 && v < SIZE as f32 - 1.0),
                "Gaussian {i} is not inside the view: {m:?}"
            );
        }
        assert!(
            r.projected.colours.iter().all(|&c| c > 0.05),
            "clamped colour"
        );
    }
    // The float64 side computes what the float32 side does: the dense render is the tiled
    // one to 1e-5, and the float64 SSIM is the library's.
    let p = Params64::from(&posed);
    let bg = sc.background.to_array().map(|v| v as f64);
    for (cam, target) in sc.cameras.iter().zip(&sc.targets) {
        let tiled = r.forward(&posed, cam, sc.background).image.clone();
        let dense = reference::render(&p, cam, bg);
        let err = tiled
            .iter()
            .zip(&dense.image)
            .map(|(a, b)| (*a as f64 - b).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-5, "tiled and dense renders differ by {err:e}");
        let t64: Vec<f64> = target.0.iter().map(|&v| v as f64).collect();
        let img64: Vec<f64> = tiled.iter().map(|&v| v as f64).collect();
        let (a, b) = (
            ssim(&tiled, &target.0, SIZE as usize, SIZE as usize, 3, None),
            ssim64(&img64, &t64, SIZE as usize, SIZE as usize),
        );
        assert!((a - b).abs() < 1e-12, "ssim {a} vs ssim64 {b}");
    }
    sc
}

fn motion_of(theta: &[f32], root: &[f32]) -> Motion {
    Motion {
        frames: FRAMES,
        theta: theta.to_vec(),
        root: root.to_vec(),
        window: WINDOW,
    }
}

/// Per pixel of every view, the Gaussians composited (with bit 31 set where the 0.99
/// clamp is active), then per Gaussian and view whether it is visible and whether a
/// colour channel is clamped at 0: everything whose change makes the loss jump or kink.
type Record = Vec<Vec<u32>>;

fn record(r: &Rasterizer, cam: &Camera, out: &mut Record) {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let p = &r.projected;
    for y in 0..h {
        for x in 0..w {
            let (tx, ty) = (x / TILE, y / TILE);
            let x0 = tx * TILE;
            let mut t = 1.0f32;
            let mut pairs = Vec::new();
            for &id in r.bins.tile(ty * r.bins.tiles_x + tx) {
                let i = id as usize;
                let b = &p.bounds[4 * i..4 * i + 4];
                if (y as i32) < b[1] || (y as i32) > b[3] {
                    continue;
                }
                let dx = (x0 as f32 + 0.5 - p.means2d[2 * i]) + (x - x0) as f32;
                let dy = y as f32 + 0.5 - p.means2d[2 * i + 1];
                let conic = [p.conics[3 * i], p.conics[3 * i + 1], p.conics[3 * i + 2]];
                let px = pixel_alpha(dx, dy, conic, p.opacities[i]);
                if !px.passes {
                    continue;
                }
                // The forward's update `t − αt`, through the same `Lanes` method.
                let t_next = Lanes::mul_add(-px.alpha, t, t);
                if t_next <= T_STOP {
                    pairs.push(u32::MAX);
                    break;
                }
                pairs.push(id | if px.raw >= ALPHA_MAX { 1 << 31 } else { 0 });
                t = t_next;
            }
            out.push(pairs);
        }
    }
    out.push(
        (0..p.len())
            .map(|i| {
                p.is_visible(i) as u32 | ((p.colours[3 * i..3 * i + 3].contains(&0.0) as u32) << 1)
            })
            .collect(),
    );
}

/// The stages' `view_loss` with the L1 + D-SSIM photometric term: the loss of one view
/// (λ_rgb · rgb + λ_mask · mask) and, weighted by `weight`, its gradient.
fn view_loss(
    image: &[f32],
    alpha: &[f32],
    target: &(Vec<f32>, Vec<f32>),
    weight: f32,
    d_image: &mut Vec<f32>,
    d_alpha: &mut Vec<f32>,
) -> f64 {
    d_image.clear();
    d_image.resize(image.len(), 0.0);
    d_alpha.clear();
    d_alpha.resize(alpha.len(), 0.0);
    let k = LAMBDA_DSSIM;
    let s = SIZE as usize;
    let rgb = (1.0 - k as f64)
        * l1(
            image,
            &target.0,
            weight * LAMBDA_RGB * (1.0 - k),
            Some(d_image),
        )
        + k as f64
            * dssim(
                image,
                &target.0,
                s,
                s,
                3,
                weight * LAMBDA_RGB * k,
                Some(d_image),
            );
    let mask = mse(alpha, &target.1, weight * LAMBDA_MASK, Some(d_alpha));
    LAMBDA_RGB as f64 * rgb + LAMBDA_MASK as f64 * mask
}

/// Renders `g` from every view with the tiled rasterizer (the stages' `render_views`,
/// equal weights), adding the loss gradients into `grads`; returns the weighted loss.
fn render_views(sc: &Scene, g: &Gaussians, grads: &mut Gradients) -> f64 {
    let weight = 1.0 / sc.cameras.len() as f32;
    let mut raster = Rasterizer::new();
    let (mut d_image, mut d_alpha) = (Vec::new(), Vec::new());
    let mut loss = 0.0;
    for (cam, target) in sc.cameras.iter().zip(&sc.targets) {
        let out = raster.forward(g, cam, sc.background);
        let l = view_loss(
            &out.image,
            &out.alpha,
            target,
            weight,
            &mut d_image,
            &mut d_alpha,
        );
        loss += weight as f64 * l;
        raster.backward(g, &d_image, &d_alpha, grads);
    }
    loss
}

/// SSIM in float64 of float64 images, the same definition as `skelgs_render::ssim` (11x11
/// Gaussian window, σ = 1.5, zero-padded "same" blur, C1 = 0.01², C2 = 0.03², mean over
/// pixels and channels); checked against it in `scene`.
fn ssim64(pred: &[f64], target: &[f64], w: usize, h: usize) -> f64 {
    let mut g = [0.0f64; 11];
    for (i, v) in g.iter_mut().enumerate() {
        let d = i as f64 - 5.0;
        *v = (-d * d / (2.0 * 1.5 * 1.5)).exp();
    }
    let total: f64 = g.iter().sum();
    g.iter_mut().for_each(|v| *v /= total);
    let blur = |p: &[f64]| -> Vec<f64> {
        let mut tmp = vec![0.0; w * h];
        let mut out = vec![0.0; w * h];
        for y in 0..h {
            for x in 0..w {
                tmp[y * w + x] = (x.saturating_sub(5)..=(x + 5).min(w - 1))
                    .map(|xx| g[xx + 5 - x] * p[y * w + xx])
                    .sum();
            }
        }
        for y in 0..h {
            for x in 0..w {
                out[y * w + x] = (y.saturating_sub(5)..=(y + 5).min(h - 1))
                    .map(|yy| g[yy + 5 - y] * tmp[yy * w + x])
                    .sum();
            }
        }
        out
    };
    let (c1, c2) = (0.01f64 * 0.01, 0.03f64 * 0.03);
    let mut sum = 0.0;
    for c in 0..3 {
        let x: Vec<f64> = (0..w * h).map(|i| pred[3 * i + c]).collect();
        let y: Vec<f64> = (0..w * h).map(|i| target[3 * i + c]).collect();
        let sq = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(p, q)| p * q).collect::<Vec<_>>();
        let (mx, my) = (blur(&x), blur(&y));
        let (exx, eyy, exy) = (blur(&sq(&x, &x)), blur(&sq(&y, &y)), blur(&sq(&x, &y)));
        for i in 0..w * h {
            let (ux, uy) = (mx[i], my[i]);
            let a1 = 2.0 * ux * uy + c1;
            let a2 = 2.0 * (exy[i] - ux * uy) + c2;
            let b1 = ux * ux + uy * uy + c1;
            let b2 = (exx[i] - ux * ux) + (eyy[i] - uy * uy) + c2;
            sum += a1 * a2 / (b1 * b2);
        }
    }
    sum / (3 * w * h) as f64
}

/// `view_loss` in float64 on a float64 render.
fn view_loss64(image: &[f64], alpha: &[f64], target: &(Vec<f32>, Vec<f32>)) -> f64 {
    let k = LAMBDA_DSSIM as f64;
    let s = SIZE as usize;
    let t_rgb: Vec<f64> = target.0.iter().map(|&v| v as f64).collect();
    let l1: f64 = image
        .iter()
        .zip(&t_rgb)
        .map(|(p, t)| (p - t).abs())
        .sum::<f64>()
        / image.len() as f64;
    let dssim = 1.0 - ssim64(image, &t_rgb, s, s);
    let mask: f64 = alpha
        .iter()
        .zip(&target.1)
        .map(|(p, &t)| (p - t as f64).powi(2))
        .sum::<f64>()
        / alpha.len() as f64;
    LAMBDA_RGB as f64 * ((1.0 - k) * l1 + k * dssim) + LAMBDA_MASK as f64 * mask
}

/// The loss of `g` for the differences: every view rendered with the float64 dense
/// rasterizer, the loss in float64; with the record of both rasterizers' decisions.
fn render_views64(sc: &Scene, g: &Gaussians) -> (f64, Record) {
    let weight = 1.0 / sc.cameras.len() as f64;
    let p = Params64::from(g);
    let bg = sc.background.to_array().map(|v| v as f64);
    let mut raster = Rasterizer::new();
    let mut rec = Record::new();
    let mut loss = 0.0;
    for (cam, target) in sc.cameras.iter().zip(&sc.targets) {
        let dense = reference::render(&p, cam, bg);
        loss += weight * view_loss64(&dense.image, &dense.alpha, target);
        rec.push(vec![dense.composited as u32, dense.stopped as u32]);
        raster.forward(g, cam, sc.background);
        record(&raster, cam, &mut rec);
    }
    (loss, rec)
}

// ---------------------------------------------------------------------------------------
// The rigid stage: poses and root translation drive the frozen canonical model.

struct RigidGrads {
    theta: Vec<f64>,
    root: Vec<f64>,
}

fn rigid(sc: &Scene, theta: &[f32], root: &[f32], want: bool) -> (f64, Record, Option<RigidGrads>) {
    let k = frame_kinematics(&sc.skeleton, theta, root, FRAMES, FRAME, WINDOW);
    let mut deformed = sc.canonical.clone();
    let c = &sc.canonical;
    kinematics::deform(
        &k,
        &c.means,
        &c.quats,
        &sc.skin,
        &mut deformed.means,
        &mut deformed.quats,
    );
    if !want {
        let (loss, rec) = render_views64(sc, &deformed);
        return (loss, rec, None);
    }
    let mut grads = Gradients::default();
    grads.reset(&deformed);
    let loss = render_views(sc, &deformed, &mut grads);
    let rec = render_views64(sc, &deformed).1;
    let n = c.len();
    let (mut scratch_means, mut scratch_quats) = (vec![0.0f32; 3 * n], vec![0.0f32; 4 * n]);
    let joint_grads = kinematics::deform_backward(
        &k,
        &c.means,
        &c.quats,
        &sc.skin,
        &grads.means,
        &grads.quats,
        &mut scratch_means,
        &mut scratch_quats,
    );
    let mut d_theta = vec![0.0f64; theta.len()];
    let mut d_root = vec![0.0f64; root.len()];
    kinematics::fk_backward(
        &sc.skeleton,
        &k,
        &joint_grads,
        FRAMES,
        WINDOW,
        &mut d_theta,
        &mut d_root,
    );
    // The stage stores the gradients as float32.
    let f32_round = |v: Vec<f64>| v.into_iter().map(|d| d as f32 as f64).collect();
    (
        loss,
        rec,
        Some(RigidGrads {
            theta: f32_round(d_theta),
            root: f32_round(d_root),
        }),
    )
}

// ---------------------------------------------------------------------------------------
// The non-rigid stage: canonical model and field, on top of the frozen motion.

struct NonrigidGrads {
    canonical: Gradients,
    planes: Vec<f32>,
    mlp: Vec<f32>,
}

/// canonical → LBS at the frozen poses → field at (posed position, t); returns the
/// offset Gaussians, the posed positions the field read, and the field's cache.
fn nonrigid_posed(
    sc: &Scene,
    canonical: &Gaussians,
    field: &Field,
) -> (
    Gaussians,
    Vec<f32>,
    skelgs_deform::field::FieldCache,
    FrameKinematics,
) {
    let motion = motion_of(&sc.theta, &sc.root);
    let k = motion.kinematics(&sc.skeleton, FRAME);
    let mut work = canonical.clone();
    kinematics::deform(
        &k,
        &canonical.means,
        &canonical.quats,
        &sc.skin,
        &mut work.means,
        &mut work.quats,
    );
    let before_field = work.means.clone();
    let t = time_coordinate(FRAME, FRAMES);
    let cache = apply::apply(
        field,
        &sc.bounds,
        t,
        &mut work.means,
        &mut work.quats,
        &mut work.log_scales,
    );
    (work, before_field, cache, k)
}

fn nonrigid(
    sc: &Scene,
    canonical: &Gaussians,
    field: &Field,
    want: bool,
) -> (f64, Record, Option<NonrigidGrads>) {
    let (work, before_field, cache, k) = nonrigid_posed(sc, canonical, field);
    let mut field_grad = field.zero_grad();
    let hp = &field.planes;
    let reg = regularise::plane_tv(hp, LAMBDA_PLANE_TV, &mut field_grad.planes)
        * LAMBDA_PLANE_TV as f64
        + regularise::time_smoothness(hp, LAMBDA_TIME_SMOOTHNESS, &mut field_grad.planes)
            * LAMBDA_TIME_SMOOTHNESS as f64
        + regularise::time_l1(hp, LAMBDA_TIME_L1, &mut field_grad.planes) * LAMBDA_TIME_L1 as f64;
    if !want {
        let (loss, mut rec) = render_views64(sc, &work);
        rec.push(field_record(field, &sc.bounds, &before_field));
        return (loss + reg, rec, None);
    }
    let mut grads = Gradients::default();
    grads.reset(&work);
    let loss = render_views(sc, &work, &mut grads);
    let mut rec = render_views64(sc, &work).1;
    rec.push(field_record(field, &sc.bounds, &before_field));
    let t = time_coordinate(FRAME, FRAMES);
    apply::apply_backward(
        field,
        &sc.bounds,
        t,
        &before_field,
        &cache,
        &mut grads.means,
        &grads.quats,
        &grads.log_scales,
        &mut field_grad,
    );
    let n = canonical.len();
    let (mut d_means, mut d_quats) = (vec![0.0f32; 3 * n], vec![0.0f32; 4 * n]);
    kinematics::deform_backward(
        &k,
        &canonical.means,
        &canonical.quats,
        &sc.skin,
        &grads.means,
        &grads.quats,
        &mut d_means,
        &mut d_quats,
    );
    grads.means.copy_from_slice(&d_means);
    grads.quats.copy_from_slice(&d_quats);
    let mut planes = vec![0.0; field.flat_planes().len()];
    let mut mlp = vec![0.0; field.flat_mlp().len()];
    field_grad.write_flat_planes(&mut planes);
    field_grad.write_flat_mlp(&mut mlp);
    (
        loss + reg,
        rec,
        Some(NonrigidGrads {
            canonical: grads,
            planes,
            mlp,
        }),
    )
}

/// The field's kinks at each Gaussian's query: which hidden ReLUs are active and which
/// bilinear cell each spatial coordinate falls in, at every scale (the same arithmetic as
/// `Bounds::normalise`, `Dense::forward` and `hexplane::locate`).
fn field_record(field: &Field, bounds: &Bounds, posed: &[f32]) -> Vec<u32> {
    let t = time_coordinate(FRAME, FRAMES);
    let hid = &field.hidden;
    let mut out = Vec::new();
    for p in posed.chunks_exact(3) {
        let q: [f32; 3] = std::array::from_fn(|a| {
            2.0 * (p[a] - bounds.lo[a]) / (bounds.hi[a] - bounds.lo[a]) - 1.0
        });
        let mut feats = vec![0.0f32; field.planes.output_dim()];
        field.planes.sample([q[0], q[1], q[2], t], &mut feats);
        let active = (0..hid.outputs).fold(0u32, |mask, o| {
            let row = &hid.weight[o * hid.inputs..(o + 1) * hid.inputs];
            let pre = hid.bias[o] + row.iter().zip(&feats).map(|(w, v)| w * v).sum::<f32>();
            mask | ((pre > 0.0) as u32) << o
        });
        out.push(active);
        for planes in &field.planes.planes {
            // Grid sizes along x, y (the xy plane) and z (the xz plane).
            for (a, n) in [planes[0].width, planes[0].height, planes[1].height]
                .into_iter()
                .enumerate()
            {
                let scale = 0.5 * (n - 1) as f32;
                let g = ((q[a].clamp(-1.0, 1.0) + 1.0) * scale).min((n - 1) as f32);
                let inside = q[a] > -1.0 && q[a] < 1.0;
                out.push((g.floor() as u32).min(n as u32 - 2) | (inside as u32) << 16);
            }
        }
    }
    out
}

// ---------------------------------------------------------------------------------------
// The difference quotients.

#[derive(Debug, Default)]
struct Report {
    checked: usize,
    skipped: usize,
    /// Worst error relative to max(|analytic|, |numeric|), and where.
    worst_relative: (f64, usize, f64, f64),
    /// Worst |analytic − numeric| / (tolerance), and where.
    worst_ratio: (f64, usize, f64, f64),
    steps: [usize; STEPS.len()],
    failures: Vec<String>,
}

/// Checks `analytic` against central differences of `eval` over `coords` of `values`.
fn check_group(
    name: &str,
    values: &[f32],
    analytic: &[f64],
    coords: &[usize],
    base: &Record,
    eval: &dyn Fn(&[f32]) -> (f64, Record),
) -> Report {
    assert_eq!(values.len(), analytic.len(), "{name}: gradient size");
    let scale = coords
        .iter()
        .map(|&j| analytic[j].abs())
        .fold(0.0, f64::max);
    assert!(
        scale > 0.0,
        "{name}: the gradient is zero, the test would prove nothing"
    );
    let floor = FLOOR * scale;
    let mut rep = Report::default();
    let mut v = values.to_vec();
    for &j in coords {
        let mut numeric = None;
        for (s, &h) in STEPS.iter().enumerate() {
            let (up, down) = (values[j] + h, values[j] - h);
            v[j] = up;
            let (lp, rp) = eval(&v);
            v[j] = down;
            let (lm, rm) = eval(&v);
            v[j] = values[j];
            if &rp == base && &rm == base {
                numeric = Some((lp - lm) / (up as f64 - down as f64));
                rep.steps[s] += 1;
                break;
            }
        }
        let Some(numeric) = numeric else {
            rep.skipped += 1;
            continue;
        };
        rep.checked += 1;
        let a = analytic[j];
        let err = (a - numeric).abs();
        let big = a.abs().max(numeric.abs());
        let tol = RELATIVE * big + floor;
        let rel = if big > 0.0 { err / big } else { 0.0 };
        // The relative error is reported where it means something (above the floor).
        if big > 10.0 * floor && rel > rep.worst_relative.0 {
            rep.worst_relative = (rel, j, a, numeric);
        }
        if err / tol > rep.worst_ratio.0 {
            rep.worst_ratio = (err / tol, j, a, numeric);
        }
        if err > tol {
            rep.failures.push(format!(
                "{name}[{j}]: analytic {a:.6e}, numeric {numeric:.6e} (error {err:.2e} > {tol:.2e})"
            ));
        }
    }
    println!(
        "{name:>16}: {} checked, {} skipped, steps {:?}; worst relative error {:.2e} \
         ({name}[{}]: {:.4e} vs {:.4e}); worst error / tolerance {:.3} ({name}[{}])",
        rep.checked,
        rep.skipped,
        rep.steps,
        rep.worst_relative.0,
        rep.worst_relative.1,
        rep.worst_relative.2,
        rep.worst_relative.3,
        rep.worst_ratio.0,
        rep.worst_ratio.1,
    );
    rep
}

/// Up to `count` coordinates of `0..len`, spread over the range, in a fixed random order.
fn sample(len: usize, count: usize, seed: u64) -> Vec<usize> {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let mut all: Vec<usize> = (0..len).collect();
    for i in (1..len).rev() {
        all.swap(i, rng.random_range(0..=i));
    }
    all.truncate(count.min(len));
    all.sort_unstable();
    all
}

fn finish(reports: Vec<(&str, Report)>) {
    let mut failures = Vec::new();
    for (name, r) in &reports {
        let total = r.checked + r.skipped;
        assert!(
            r.checked >= total.min(5) && r.skipped * 5 <= total,
            "{name}: {} checked, {} skipped (near a discontinuity at every step)",
            r.checked,
            r.skipped
        );
        failures.extend(r.failures.iter().cloned());
    }
    assert!(
        failures.is_empty(),
        "{} gradient entries disagree with the finite differences:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

#[test]
fn rigid_stage_chain_matches_finite_differences() {
    let sc = scene();
    let (_, base, grads) = rigid(&sc, &sc.theta, &sc.root, true);
    let grads = grads.unwrap();
    let b = sc.skeleton.len();
    // Poses: every coordinate of the frames in the window of FRAME (the others get no
    // gradient: checked exactly).
    let win = kinematics::window(FRAME, FRAMES, WINDOW);
    for f in 0..FRAMES {
        if !win.contains(&f) {
            assert!(grads.theta[4 * b * f..4 * b * (f + 1)]
                .iter()
                .all(|&g| g == 0.0));
        }
    }
    let theta_coords: Vec<usize> = win
        .clone()
        .flat_map(|f| 4 * b * f..4 * b * (f + 1))
        .collect();
    let poses = check_group(
        "poses",
        &sc.theta,
        &grads.theta,
        &theta_coords,
        &base,
        &|t| {
            let (l, r, _) = rigid(&sc, t, &sc.root, false);
            (l, r)
        },
    );
    // Root translation: the frame's own (it is not smoothed); the others are zero.
    for f in (0..FRAMES).filter(|&f| f != FRAME) {
        assert!(grads.root[3 * f..3 * f + 3].iter().all(|&g| g == 0.0));
    }
    let root_coords: Vec<usize> = (3 * FRAME..3 * FRAME + 3).collect();
    let root = check_group(
        "root_translation",
        &sc.root,
        &grads.root,
        &root_coords,
        &base,
        &|r| {
            let (l, rec, _) = rigid(&sc, &sc.theta, r, false);
            (l, rec)
        },
    );
    finish(vec![("poses", poses), ("root_translation", root)]);
}

#[test]
fn nonrigid_stage_chain_matches_finite_differences() {
    let sc = scene();
    let (_, base, grads) = nonrigid(&sc, &sc.canonical, &sc.field, true);
    let grads = grads.unwrap();
    let g = &grads.canonical;
    let c = &sc.canonical;
    type Get = fn(&Gaussians) -> &Vec<f32>;
    type Set = fn(&mut Gaussians) -> &mut Vec<f32>;
    let groups: [(&str, Get, Set, &Vec<f32>); 5] = [
        ("means", |g| &g.means, |g| &mut g.means, &g.means),
        ("quats", |g| &g.quats, |g| &mut g.quats, &g.quats),
        (
            "log_scales",
            |g| &g.log_scales,
            |g| &mut g.log_scales,
            &g.log_scales,
        ),
        (
            "opacity_logits",
            |g| &g.opacity_logits,
            |g| &mut g.opacity_logits,
            &g.opacity_logits,
        ),
        ("sh", |g| &g.sh, |g| &mut g.sh, &g.sh),
    ];
    let mut reports = Vec::new();
    for (s, (name, get, set, analytic)) in groups.into_iter().enumerate() {
        let analytic: Vec<f64> = analytic.iter().map(|&v| v as f64).collect();
        let values = get(c);
        let coords = sample(values.len(), usize::MAX, 100 + s as u64);
        let rep = check_group(name, values, &analytic, &coords, &base, &|v| {
            let mut g = c.clone();
            set(&mut g).copy_from_slice(v);
            let (l, r, _) = nonrigid(&sc, &g, &sc.field, false);
            (l, r)
        });
        reports.push((name, rep));
    }
    let planes = sc.field.flat_planes();
    let analytic: Vec<f64> = grads.planes.iter().map(|&v| v as f64).collect();
    let coords = sample(planes.len(), usize::MAX, 200);
    let rep = check_group("field.planes", &planes, &analytic, &coords, &base, &|v| {
        let mut f = sc.field.clone();
        f.set_flat_planes(v);
        let (l, r, _) = nonrigid(&sc, &sc.canonical, &f, false);
        (l, r)
    });
    reports.push(("field.planes", rep));
    let mlp = sc.field.flat_mlp();
    let analytic: Vec<f64> = grads.mlp.iter().map(|&v| v as f64).collect();
    let coords = sample(mlp.len(), usize::MAX, 300);
    let rep = check_group("field.mlp", &mlp, &analytic, &coords, &base, &|v| {
        let mut f = sc.field.clone();
        f.set_flat_mlp(v);
        let (l, r, _) = nonrigid(&sc, &sc.canonical, &f, false);
        (l, r)
    });
    reports.push(("field.mlp", rep));
    finish(reports);
}
