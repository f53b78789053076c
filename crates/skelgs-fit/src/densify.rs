//! Adaptive density control of 3DGS: clone small Gaussians and split large ones where the
//! screen-space position gradient is large, prune transparent and oversized ones, and
//! periodically reset opacity.

use glam::{Quat, Vec3};
use rand::Rng;
use skelgs_core::gaussians::{logit, sigmoid};
use skelgs_core::{Camera, Gaussians};
use skelgs_render::{Gradients, Projected, Rasterizer};

use crate::config::DensifyConfig;
use crate::model::GaussianModel;

/// Per-Gaussian statistics gathered between densification steps.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DensifyStats {
    /// Σ over views where visible of |dL/dmean2d| in 3DGS's NDC units (the pixel-space
    /// gradient times half the image width), of the loss normalised by its weights.
    pub grad_accum: Vec<f32>,
    /// Number of views in which each Gaussian was visible.
    pub visible: Vec<f32>,
    /// Largest 3σ screen radius seen, as a fraction of the image width.
    pub max_radius: Vec<f32>,
}

/// What one densification step did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DensifyReport {
    pub cloned: usize,
    pub split: usize,
    pub pruned: usize,
}

impl DensifyStats {
    pub fn new(n: usize) -> DensifyStats {
        DensifyStats {
            grad_accum: vec![0.0; n],
            visible: vec![0.0; n],
            max_radius: vec![0.0; n],
        }
    }

    /// Records one rendered view: its projection and the `[N, 9]` screen gradients of
    /// the backward (`dmean2d` first), scaled by `scale`.
    pub fn observe(&mut self, projected: &Projected, screen_grads: &[f32], width: u32, scale: f32) {
        let n = self.visible.len();
        assert_eq!(projected.len(), n, "stats and projection disagree");
        for i in 0..n {
            // gsplat's radii are per axis, [N, 2]; 0 means culled.
            let r = projected.radii[2 * i].max(projected.radii[2 * i + 1]);
            if r <= 0 {
                continue;
            }
            let (gx, gy) = (screen_grads[9 * i], screen_grads[9 * i + 1]);
            self.grad_accum[i] += scale * 0.5 * width as f32 * (gx * gx + gy * gy).sqrt();
            self.visible[i] += 1.0;
            self.max_radius[i] = self.max_radius[i].max(r as f32 / width as f32);
        }
    }
}

/// Clones, splits and prunes (3DGS `densify_and_prune`). `extent` is the scene extent in
/// world units; `prune_large` enables the screen- and world-size pruning that 3DGS turns
/// on after the first opacity reset. Returns the new statistics (zeroed) with the report.
pub fn densify_and_prune(
    model: &mut GaussianModel,
    stats: &DensifyStats,
    cfg: &DensifyConfig,
    extent: f32,
    prune_large: bool,
    rng: &mut impl Rng,
) -> (DensifyStats, DensifyReport) {
    let n = model.len();
    let threshold_scale = cfg.percent_dense * extent;
    let mut clone = Vec::new();
    let mut split = Vec::new();
    for i in 0..n {
        let avg = if stats.visible[i] > 0.0 {
            stats.grad_accum[i] / stats.visible[i]
        } else {
            0.0
        };
        if avg >= cfg.grad_threshold {
            if model.max_scale(i) <= threshold_scale {
                clone.push(i);
            } else {
                split.push(i);
            }
        }
    }
    if tracing::enabled!(tracing::Level::DEBUG) {
        let mut avg: Vec<f32> = (0..n)
            .filter(|&i| stats.visible[i] > 0.0)
            .map(|i| stats.grad_accum[i] / stats.visible[i])
            .collect();
        avg.sort_by(f32::total_cmp);
        let q = |f: f32| {
            avg.get(((avg.len() as f32 - 1.0) * f) as usize)
                .copied()
                .unwrap_or(0.0)
        };
        tracing::debug!(
            "densify: mean |dL/dmean2d| quantiles 50% {:.2e} 90% {:.2e} 99% {:.2e}; threshold {:.2e}",
            q(0.5), q(0.9), q(0.99), cfg.grad_threshold
        );
    }
    // Each clone adds one, each split adds one net (two children replace the parent).
    let room = (cfg.max_gaussians as usize).saturating_sub(n);
    if clone.len() + split.len() > room {
        clone.clear();
        split.clear();
    }

    let mut added: Vec<(usize, Vec3, Vec3)> = Vec::new(); // (source row, mean, log scale)
    for &i in &clone {
        added.push((i, mean(model, i), log_scale(model, i)));
    }
    for &i in &split {
        let q = &model.quats.values[4 * i..4 * i + 4];
        let rot = Quat::from_xyzw(q[1], q[2], q[3], q[0]).normalize();
        let s = log_scale(model, i).exp();
        let child_scale = (s / 1.6).ln();
        for _ in 0..2 {
            let z = Vec3::new(normal(rng), normal(rng), normal(rng));
            added.push((i, mean(model, i) + rot * (s * z), child_scale));
        }
    }
    for g in model.groups_mut() {
        let row = g.row;
        let mut rows = Vec::with_capacity(added.len() * row);
        for &(src, _, _) in &added {
            rows.extend_from_slice(&g.values[src * row..(src + 1) * row]);
        }
        g.append_rows(&rows);
    }
    for (k, &(_, m, s)) in added.iter().enumerate() {
        let r = n + k;
        model.means.values[3 * r..3 * r + 3].copy_from_slice(&m.to_array());
        model.log_scales.values[3 * r..3 * r + 3].copy_from_slice(&s.to_array());
    }

    // Prune: split parents, transparent Gaussians, and (late) oversized ones.
    let total = model.len();
    let mut keep = vec![true; total];
    for &i in &split {
        keep[i] = false;
    }
    for (i, k) in keep.iter_mut().enumerate() {
        let opacity = sigmoid(model.opacity_logits.values[i]);
        let mut prune = opacity < cfg.min_opacity;
        if prune_large {
            // New rows inherit their source's screen radius.
            let source = if i < n { i } else { added[i - n].0 };
            prune |= stats.max_radius[source] > cfg.max_screen_fraction;
            prune |= model.max_scale(i) > 0.1 * extent;
        }
        if prune {
            *k = false;
        }
    }
    let kept = keep.iter().filter(|&&k| k).count();
    let pruned = total - kept - split.len();
    model.retain(&keep);
    (
        DensifyStats::new(model.len()),
        DensifyReport {
            cloned: clone.len(),
            split: split.len(),
            pruned,
        },
    )
}

/// Caps every opacity at 0.01 and clears its optimiser moments (3DGS `reset_opacity`).
pub fn reset_opacity(model: &mut GaussianModel) {
    let cap = logit(0.01);
    let values = model
        .opacity_logits
        .values
        .iter()
        .map(|&v| v.min(cap))
        .collect();
    model.opacity_logits.replace_values(values);
}

/// Each Gaussian's largest accumulated weight over `cameras`: in each view the sum over
/// the pixels of `T α` (its share of the pixel's colour, occlusion included), in pixels.
/// It is the colour gradient of a backward with `dL/dC = 1` on one channel, so it
/// needs no change to the rasterizer and holds whatever the Gaussian's colour.
pub fn max_view_weights(
    gaussians: &Gaussians,
    cameras: &[&Camera],
    background: Vec3,
    raster: &mut Rasterizer,
) -> Vec<f32> {
    let mut weights = vec![0.0f32; gaussians.len()];
    let mut grads = Gradients::default();
    for camera in cameras {
        let pixels = camera.width as usize * camera.height as usize;
        raster.forward(gaussians, camera, background);
        let mut d_image = vec![0.0f32; 3 * pixels];
        d_image.iter_mut().step_by(3).for_each(|d| *d = 1.0);
        grads.reset(gaussians);
        raster.backward(gaussians, &d_image, &vec![0.0; pixels], &mut grads);
        // `[N, 9]`: dmean2d (2), dconic (3), dcolour (3), dopacity (1).
        let screen = raster.screen_gradients();
        for (i, w) in weights.iter_mut().enumerate() {
            *w = w.max(screen[9 * i + 5]);
        }
    }
    weights
}

/// Which Gaussians are floaters: opacity below `max_opacity` and a largest view weight
/// ([`max_view_weights`]) below `max_weight` pixels. An opaque Gaussian hidden inside the
/// object stays (a pose or an eval view may show it); a nearly transparent one that no
/// training view draws with a pixel's worth of colour is only render time.
pub fn floaters(
    model: &GaussianModel,
    weights: &[f32],
    max_opacity: f32,
    max_weight: f32,
) -> Vec<bool> {
    (0..model.len())
        .map(|i| sigmoid(model.opacity_logits.values[i]) < max_opacity && weights[i] < max_weight)
        .collect()
}

/// Removes the floaters of `model` as [`floaters`] finds them over `cameras` (nothing when
/// `max_opacity` is 0); returns how many went.
pub fn prune_floaters(
    model: &mut GaussianModel,
    cameras: &[&Camera],
    background: Vec3,
    max_opacity: f32,
    max_weight: f32,
) -> usize {
    if max_opacity <= 0.0 || model.is_empty() {
        return 0;
    }
    let weights = max_view_weights(
        &model.gaussians(),
        cameras,
        background,
        &mut Rasterizer::new(),
    );
    let gone = floaters(model, &weights, max_opacity, max_weight);
    let pruned = gone.iter().filter(|&&f| f).count();
    if tracing::enabled!(tracing::Level::DEBUG) {
        let transparent = (0..model.len())
            .filter(|&i| sigmoid(model.opacity_logits.values[i]) < max_opacity)
            .count();
        let mut w: Vec<f32> = weights.clone();
        w.sort_by(f32::total_cmp);
        let q = |f: f32| {
            w.get(((w.len() as f32 - 1.0) * f) as usize)
                .copied()
                .unwrap_or(0.0)
        };
        tracing::debug!(
            "floaters: {transparent} of {} below opacity {max_opacity}, {pruned} of them with view weight < {max_weight} px; weight quantiles 10% {:.3} 50% {:.3} 90% {:.3}",
            model.len(), q(0.1), q(0.5), q(0.9)
        );
    }
    let keep: Vec<bool> = gone.iter().map(|&f| !f).collect();
    model.retain(&keep);
    pruned
}

fn mean(model: &GaussianModel, i: usize) -> Vec3 {
    Vec3::from_slice(&model.means.values[3 * i..3 * i + 3])
}

fn log_scale(model: &GaussianModel, i: usize) -> Vec3 {
    Vec3::from_slice(&model.log_scales.values[3 * i..3 * i + 3])
}

/// A standard normal sample (Box–Muller).
fn normal(rng: &mut impl Rng) -> f32 {
    let u1: f32 = rng.random_range(f32::EPSILON..1.0);
    let u2: f32 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Preset;
    use rand::SeedableRng;

    fn model() -> GaussianModel {
        let mut g = skelgs_core::Gaussians::new(0);
        let sh = [0.0; 3];
        // 0: small, 1: large, 2: transparent, 3: small but quiet.
        g.push(
            Vec3::ZERO,
            [1.0, 0.0, 0.0, 0.0],
            Vec3::splat(0.01f32.ln()),
            logit(0.5),
            &sh,
        );
        g.push(
            Vec3::X,
            [1.0, 0.0, 0.0, 0.0],
            Vec3::new(0.2f32.ln(), 0.05f32.ln(), 0.05f32.ln()),
            logit(0.5),
            &sh,
        );
        g.push(
            Vec3::Y,
            [1.0, 0.0, 0.0, 0.0],
            Vec3::splat(0.01f32.ln()),
            logit(0.001),
            &sh,
        );
        g.push(
            Vec3::Z,
            [1.0, 0.0, 0.0, 0.0],
            Vec3::splat(0.01f32.ln()),
            logit(0.5),
            &sh,
        );
        GaussianModel::from_gaussians(&g, &Preset::Paper.config().static_stage.lr, 10, 0.5)
    }

    #[test]
    fn clone_split_and_prune() {
        let mut m = model();
        let cfg = Preset::Paper.config().static_stage.densify;
        let stats = DensifyStats {
            grad_accum: vec![1.0, 1.0, 0.0, 0.0],
            visible: vec![1.0, 1.0, 1.0, 1.0],
            max_radius: vec![0.01; 4],
        };
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(0);
        // extent 4 → clone at max scale ≤ 0.04.
        let (fresh, report) = densify_and_prune(&mut m, &stats, &cfg, 4.0, false, &mut rng);
        assert_eq!(
            report,
            DensifyReport {
                cloned: 1,
                split: 1,
                pruned: 1
            }
        );
        // 4 + 1 clone + 2 children − split parent − transparent = 5.
        assert_eq!(m.len(), 5);
        assert_eq!(fresh.visible.len(), 5);
        let g = m.gaussians();
        // Kept originals 0 and 3, then the clone of 0, then the two children of 1.
        assert_eq!(g.mean(2), Vec3::ZERO);
        for c in [3, 4] {
            assert!((g.log_scale(c).x - (0.2f32 / 1.6).ln()).abs() < 1e-6);
            assert!(
                (g.mean(c) - Vec3::X).length() < 1.5,
                "sampled near the parent"
            );
        }
    }

    #[test]
    fn view_weights_are_a_gaussian_s_pixels_and_floaters_need_both_tests() {
        // Camera at z = -2 looking down +z, f = 100 px, 128 × 64.
        let camera = Camera {
            width: 128,
            height: 64,
            fx: 100.0,
            fy: 100.0,
            cx: 64.0,
            cy: 32.0,
            rotation: glam::Mat3::IDENTITY,
            translation: Vec3::new(0.0, 0.0, 2.0),
            orbit: None,
        };
        let mut g = skelgs_core::Gaussians::new(0);
        let q = [1.0, 0.0, 0.0, 0.0];
        let mut add = |p: Vec3, scale: f32, opacity: f32| {
            g.push(p, q, Vec3::splat(scale.ln()), logit(opacity), &[0.0; 3])
        };
        // 0: alone, σ = 2.5 px; 1: behind two opaque ones (σ = 10 px) on its line of
        // sight; 4: off screen.
        add(Vec3::new(-0.6, 0.0, 0.0), 0.05, 0.04);
        add(Vec3::new(0.675, 0.0, 1.0), 0.05, 0.04);
        add(Vec3::new(0.45, 0.0, 0.0), 0.2, 0.999);
        add(Vec3::new(0.45, 0.0, 0.05), 0.2, 0.999);
        add(Vec3::new(30.0, 0.0, 0.0), 0.05, 0.04);
        let w = max_view_weights(&g, &[&camera], Vec3::ZERO, &mut Rasterizer::new());
        // Σ α = 2π σ² (o − 1/255) over the pixels where α passes 1/255 (the disc that
        // holds 1 − (1/255)/o of the mass), σ² = 2.5² + 0.3 with the 2D dilation; within
        // 6 %, since the pixels on the disc's rim (~35, each 1/255 at the cut) come and go
        // with where the centre falls.
        let expected = std::f32::consts::TAU * (2.5f32 * 2.5 + 0.3) * (0.04 - 1.0 / 255.0);
        assert!(
            (w[0] - expected).abs() < 0.06 * expected,
            "{} vs {expected}",
            w[0]
        );
        assert!(w[1] < 0.01 * w[0], "hidden: {}", w[1]);
        assert!(w[2] > 300.0, "about 2π (10 px)² at 0.99: {}", w[2]);
        assert_eq!(w[4], 0.0);
        let m = GaussianModel::from_gaussians(&g, &Preset::Paper.config().static_stage.lr, 10, 0.5);
        // Only transparent and unseen: the hidden and the off-screen one, not the opaque.
        assert_eq!(
            floaters(&m, &w, 0.05, 0.5),
            [false, true, false, false, true]
        );
        let mut pruned = m.clone();
        let n = prune_floaters(&mut pruned, &[&camera], Vec3::ZERO, 0.05, 0.5);
        assert_eq!((n, pruned.len()), (2, 3));
        assert_eq!(pruned.gaussians().mean(1), Vec3::new(0.45, 0.0, 0.0));
        // prune_opacity 0 keeps everything.
        let mut kept = m.clone();
        assert_eq!(
            prune_floaters(&mut kept, &[&camera], Vec3::ZERO, 0.0, 0.5),
            0
        );
        assert_eq!(kept, m);
    }

    #[test]
    fn late_pruning_removes_oversized_and_reset_caps_opacity() {
        let mut m = model();
        let cfg = Preset::Paper.config().static_stage.densify;
        let mut stats = DensifyStats::new(4);
        stats.max_radius[3] = 0.5; // 3σ radius half the image wide
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(0);
        // extent 1 → world-size prune above 0.1 (Gaussian 1 has 0.2).
        let (_, report) = densify_and_prune(&mut m, &stats, &cfg, 1.0, true, &mut rng);
        assert_eq!(report.pruned, 3);
        assert_eq!(m.len(), 1);
        m.opacity_logits.m[0] = 1.0;
        reset_opacity(&mut m);
        assert!((sigmoid(m.opacity_logits.values[0]) - 0.01).abs() < 1e-6);
        assert_eq!(m.opacity_logits.m[0], 0.0);
    }
}
