//! Adaptive density control of 3DGS: clone small Gaussians and split large ones where the
//! screen-space position gradient is large, prune transparent and oversized ones, and
//! periodically reset opacity.

use glam::{Quat, Vec3};
use rand::Rng;
use skelgs_core::gaussians::{logit, sigmoid};
use skelgs_render::Projected;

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
