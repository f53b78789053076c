//! Skinning refinement (`rigid.refine_skin`): the rig's weights are a guess from
//! distances alone, and a Gaussian of an upper arm that lies nearer the chest than the
//! shoulder follows the chest. Here each Gaussian's weights over its K joints are
//! parameters of the rigid stage: `w_i = softmax(l_i)`, with the image loss's gradient
//! (`kinematics::skin_weights_backward`) and two regularisers,
//!
//! - `λ_prior Σ_i Σ_k (w_ik − w⁰_ik)²`, the distance from the rig's weights `w⁰`, and
//! - `λ_smooth Σ_i (1/M) Σ_{j ∈ N(i)} Σ_J (w_iJ − w_jJ)²` over the M nearest canonical
//!   neighbours, compared joint by joint (a joint missing from a list weighs 0 there).
//!
//! The joints of each Gaussian stay those the rig chose, so the weights stay sparse and
//! every exporter reads them as before.

use std::num::NonZero;

use glam::Vec3;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use skelgs_rig::skinning::SkinWeights;

use crate::config::SkinRefineConfig;
use crate::optim::{ParamGroup, Schedule};

/// The weights being refined: logits, the rig's weights and the neighbour graph.
pub struct SkinRefiner {
    /// `[N, K]` logits, trained by Adam.
    pub logits: ParamGroup,
    /// The rig's weights, normalised per Gaussian.
    initial: SkinWeights,
    /// The current weights, `softmax(logits)` (the rig's until the refinement starts).
    pub skin: SkinWeights,
    /// The image loss's gradient with respect to `skin`, which the stage writes.
    pub d_weights: Vec<f32>,
    /// The whole loss's gradient with respect to `skin`, in float64.
    scratch: Vec<f64>,
    /// `[N, M]` nearest canonical neighbours of each Gaussian (itself excluded).
    neighbours: Vec<u32>,
    m: usize,
    lambda_prior: f64,
    lambda_smooth: f64,
}

/// The floor of a weight in logit space: `ln` of it starts the logits.
const MIN_WEIGHT: f32 = 1e-6;

impl SkinRefiner {
    /// Starts from the rig's `skin` of the Gaussians centred at `centres`.
    pub fn new(centres: &[Vec3], skin: &SkinWeights, cfg: &SkinRefineConfig) -> SkinRefiner {
        let kk = skin.k;
        let mut initial = skin.clone();
        for row in initial.weights.chunks_mut(kk) {
            let total: f32 = row.iter().sum();
            row.iter_mut().for_each(|w| *w /= total);
        }
        let logits = initial
            .weights
            .iter()
            .map(|&w| w.max(MIN_WEIGHT).ln())
            .collect();
        let m = cfg.neighbours.min(centres.len().saturating_sub(1));
        SkinRefiner {
            logits: ParamGroup::new("skin_logits", kk, logits, Schedule::constant(cfg.lr)),
            skin: skin.clone(),
            d_weights: vec![0.0; skin.weights.len()],
            scratch: Vec::new(),
            initial,
            neighbours: nearest_neighbours(centres, m),
            m,
            lambda_prior: cfg.lambda_prior as f64,
            lambda_smooth: cfg.lambda_smooth as f64,
        }
    }

    /// Sets `skin` to the softmax of the logits.
    pub fn refresh(&mut self) {
        let kk = self.skin.k;
        for (w, l) in self
            .skin
            .weights
            .chunks_mut(kk)
            .zip(self.logits.values.chunks(kk))
        {
            let top = l.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut total = 0.0f64;
            for (w, &l) in w.iter_mut().zip(l) {
                let e = ((l - top) as f64).exp();
                *w = e as f32;
                total += e;
            }
            w.iter_mut().for_each(|w| *w = (*w as f64 / total) as f32);
        }
    }

    /// The regularisers' value; writes the logits' gradient from `d_weights` (the image
    /// loss's gradient with respect to the current weights) plus the regularisers'.
    pub fn backward(&mut self) -> f64 {
        let kk = self.skin.k;
        let w = &self.skin;
        let g = &mut self.scratch;
        g.clear();
        g.extend(self.d_weights.iter().map(|&v| v as f64));
        let mut loss = 0.0;
        for (gi, (wi, w0)) in g
            .chunks_mut(kk)
            .zip(w.weights.chunks(kk).zip(self.initial.weights.chunks(kk)))
        {
            for s in 0..kk {
                let d = wi[s] as f64 - w0[s] as f64;
                loss += self.lambda_prior * d * d;
                gi[s] += 2.0 * self.lambda_prior * d;
            }
        }
        if self.m > 0 && self.lambda_smooth > 0.0 {
            let scale = self.lambda_smooth / self.m as f64;
            for i in 0..w.weights.len() / kk {
                for &j in &self.neighbours[self.m * i..self.m * (i + 1)] {
                    let j = j as usize;
                    // Σ_J (w_iJ − w_jJ)² over the union of the two joint lists: first
                    // i's joints (with j's weight of each, 0 where j lacks it) …
                    let mut shared = [false; 16];
                    for s in 0..kk {
                        let joint = w.indices[kk * i + s];
                        let r = (0..kk).find(|&r| w.indices[kk * j + r] == joint);
                        let other = r.map_or(0.0, |r| w.weights[kk * j + r] as f64);
                        let d = w.weights[kk * i + s] as f64 - other;
                        loss += scale * d * d;
                        g[kk * i + s] += 2.0 * scale * d;
                        if let Some(r) = r {
                            shared[r] = true;
                            g[kk * j + r] -= 2.0 * scale * d;
                        }
                    }
                    // … then j's joints that i lacks: (0 − w_jJ)².
                    for r in (0..kk).filter(|&r| !shared[r]) {
                        let d = w.weights[kk * j + r] as f64;
                        loss += scale * d * d;
                        g[kk * j + r] += 2.0 * scale * d;
                    }
                }
            }
        }
        // Through the softmax: dl_s = w_s (g_s − Σ_r w_r g_r).
        for ((dl, gi), wi) in self
            .logits
            .grad
            .chunks_mut(kk)
            .zip(g.chunks(kk))
            .zip(w.weights.chunks(kk))
        {
            let mean: f64 = gi.iter().zip(wi).map(|(g, &w)| g * w as f64).sum();
            for s in 0..kk {
                dl[s] = (wi[s] as f64 * (gi[s] - mean)) as f32;
            }
        }
        loss
    }

    /// Mean over Gaussians of `Σ_k |w_k − w⁰_k|`: how far the weights moved (0 to 2).
    pub fn mean_change(&self) -> f64 {
        mean_change(&self.skin, &self.initial)
    }
}

/// Mean over Gaussians of `Σ_k |w_k − w⁰_k|` between two weight sets over the same joints.
pub fn mean_change(w: &SkinWeights, w0: &SkinWeights) -> f64 {
    let n = w.weights.len() / w.k.max(1);
    let total: f64 = w
        .weights
        .iter()
        .zip(&w0.weights)
        .map(|(a, b)| (*a as f64 - *b as f64).abs())
        .sum();
    total / n.max(1) as f64
}

/// `[N, m]` indices of each point's `m` nearest other points.
fn nearest_neighbours(points: &[Vec3], m: usize) -> Vec<u32> {
    if m == 0 {
        return Vec::new();
    }
    let coords: Vec<[f32; 3]> = points.iter().map(|p| p.to_array()).collect();
    let tree: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice(&coords);
    let want = NonZero::new(m + 1).expect("m + 1 ≥ 1");
    let mut out = Vec::with_capacity(points.len() * m);
    for (i, c) in coords.iter().enumerate() {
        let found = tree.nearest_n::<SquaredEuclidean>(c, want);
        // Usually the point itself comes first; a twin at distance 0 may take its place.
        let others = found
            .iter()
            .map(|n| n.item as u32)
            .filter(|&j| j as usize != i);
        let before = out.len();
        out.extend(others.take(m));
        // Fewer than m found besides itself only when points coincide: repeat the last.
        while out.len() < before + m {
            let last = *out.last().unwrap_or(&(i as u32));
            out.push(last);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The refiner's loss `Σ d·w + regularisers` as a function of the logits, written
    /// densely over all joints in float64: an independent reading of the module doc.
    fn dense_loss(r: &SkinRefiner, logits: &[f64], probe: &[f64], joints: usize) -> f64 {
        let kk = r.skin.k;
        let n = logits.len() / kk;
        let mut dense = vec![0.0f64; n * joints];
        let mut loss = 0.0;
        for i in 0..n {
            let l = &logits[kk * i..kk * (i + 1)];
            let total: f64 = l.iter().map(|v| v.exp()).sum();
            for s in 0..kk {
                let w = l[s].exp() / total;
                dense[joints * i + r.skin.indices[kk * i + s] as usize] = w;
                loss += probe[kk * i + s] * w;
                let d = w - r.initial.weights[kk * i + s] as f64;
                loss += r.lambda_prior * d * d;
            }
        }
        for i in 0..n {
            for &j in &r.neighbours[r.m * i..r.m * (i + 1)] {
                for joint in 0..joints {
                    let d = dense[joints * i + joint] - dense[joints * j as usize + joint];
                    loss += r.lambda_smooth / r.m as f64 * d * d;
                }
            }
        }
        loss
    }

    #[test]
    fn the_logits_gradient_matches_finite_differences() {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(3);
        let (n, kk, joints) = (24, 3, 6);
        let centres: Vec<Vec3> = (0..n)
            .map(|_| Vec3::new(rng.random(), rng.random(), rng.random()))
            .collect();
        // Each Gaussian has three distinct joints of six, so neighbours' lists differ.
        let mut indices = Vec::new();
        for _ in 0..n {
            let mut row: Vec<u32> = Vec::new();
            while row.len() < kk {
                let j = rng.random_range(0..joints as u32);
                if !row.contains(&j) {
                    row.push(j);
                }
            }
            indices.extend(row);
        }
        let weights = (0..n * kk).map(|_| rng.random_range(0.1..1.0)).collect();
        let skin = SkinWeights {
            k: kk,
            indices,
            weights,
        };
        let cfg = SkinRefineConfig {
            lambda_prior: 0.7,
            lambda_smooth: 1.3,
            neighbours: 4,
            ..SkinRefineConfig::default()
        };
        let mut r = SkinRefiner::new(&centres, &skin, &cfg);
        assert_eq!(r.neighbours.len(), n * 4);
        // Move the logits off the rig's weights, so the prior has a gradient.
        for l in &mut r.logits.values {
            *l += rng.random_range(-0.5..0.5);
        }
        r.refresh();
        let probe: Vec<f64> = (0..n * kk).map(|_| rng.random_range(-1.0..1.0)).collect();
        r.d_weights = probe.iter().map(|&v| v as f32).collect();
        let reg = r.backward();
        let logits: Vec<f64> = r.logits.values.iter().map(|&v| v as f64).collect();
        let image: f64 = probe
            .iter()
            .zip(&r.skin.weights)
            .map(|(p, &w)| p * w as f64)
            .sum();
        let whole = dense_loss(&r, &logits, &probe, joints);
        assert!(
            (image + reg - whole).abs() < 1e-5 * whole.abs().max(1.0),
            "the regularisers' value: {} vs {whole}",
            image + reg
        );
        let h = 1e-6;
        for i in 0..logits.len() {
            let (mut plus, mut minus) = (logits.clone(), logits.clone());
            plus[i] += h;
            minus[i] -= h;
            let numeric = (dense_loss(&r, &plus, &probe, joints)
                - dense_loss(&r, &minus, &probe, joints))
                / (2.0 * h);
            let analytic = r.logits.grad[i] as f64;
            assert!(
                (analytic - numeric).abs() <= 1e-5 * (1.0 + numeric.abs()),
                "logit {i}: analytic {analytic} numeric {numeric}"
            );
        }
    }

    #[test]
    fn the_refinement_starts_from_the_rigs_weights() {
        let centres = [Vec3::ZERO, Vec3::X, Vec3::Y];
        let skin = SkinWeights {
            k: 2,
            indices: vec![0, 1, 1, 2, 2, 0],
            weights: vec![0.25, 0.75, 1.0, 3.0, 0.5, 0.5],
        };
        let mut r = SkinRefiner::new(&centres, &skin, &SkinRefineConfig::default());
        r.refresh();
        let expected = [0.25, 0.75, 0.25, 0.75, 0.5, 0.5];
        for (w, e) in r.skin.weights.iter().zip(expected) {
            assert!((w - e).abs() < 1e-6, "{w} vs {e}");
        }
        assert!(r.mean_change() < 1e-5);
        assert_eq!(r.m, 2, "three points have two neighbours each");
    }
}
