//! The trainable Gaussian cloud: one parameter group per raw field of [`Gaussians`].

use std::num::NonZero;

use glam::Vec3;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rand::Rng;
use skelgs_core::gaussians::{logit, rgb_to_sh0, sh_coeffs};
use skelgs_core::Gaussians;
use skelgs_render::Gradients;

use crate::config::GaussianLr;
use crate::optim::{Adam, ParamGroup, Schedule};

/// Gaussians as parameter groups. The SH coefficients are two groups, as in 3DGS: the
/// base colour (`sh_dc`) and, above degree 0, the higher bands (`sh_rest`, at a
/// twentieth of the rate).
#[derive(Clone, Debug, PartialEq)]
pub struct GaussianModel {
    pub sh_degree: u32,
    pub means: ParamGroup,
    pub quats: ParamGroup,
    pub log_scales: ParamGroup,
    pub opacity_logits: ParamGroup,
    pub sh_dc: ParamGroup,
    pub sh_rest: Option<ParamGroup>,
}

/// Opacity of freshly created Gaussians (3DGS).
pub const INITIAL_OPACITY: f32 = 0.1;

impl GaussianModel {
    /// `n` Gaussians uniform in the ball of `radius` at the origin, random colours,
    /// opacity 0.1, identity rotations, and isotropic scales from the mean squared
    /// distance to the three nearest neighbours (3DGS).
    pub fn in_sphere(
        n: usize,
        radius: f32,
        sh_degree: u32,
        rng: &mut impl Rng,
        lr: &GaussianLr,
        steps: u32,
    ) -> GaussianModel {
        let mut g = Gaussians::new(sh_degree);
        let k = sh_coeffs(sh_degree);
        let mut points = Vec::with_capacity(n);
        for _ in 0..n {
            // A uniform direction and a radius with density ∝ r².
            let z: f32 = rng.random_range(-1.0..1.0);
            let phi: f32 = rng.random_range(0.0..std::f32::consts::TAU);
            let r = radius * rng.random::<f32>().cbrt();
            let s = (1.0 - z * z).max(0.0).sqrt();
            points.push(r * Vec3::new(s * phi.cos(), s * phi.sin(), z));
        }
        let scales = nearest_neighbour_scales(&points);
        for (p, s) in points.iter().zip(scales) {
            let mut sh = vec![0.0; 3 * k];
            for c in sh.iter_mut().take(3) {
                *c = rgb_to_sh0(rng.random::<f32>());
            }
            g.push(
                *p,
                [1.0, 0.0, 0.0, 0.0],
                Vec3::splat(s.ln()),
                logit(INITIAL_OPACITY),
                &sh,
            );
        }
        GaussianModel::from_gaussians(&g, lr, steps, radius)
    }

    /// Gaussians at `points` with the colours `rgb` (the shape prior's initial model,
    /// inside its inflated volume), sized like [`GaussianModel::in_sphere`]'s.
    pub fn at_points(
        points: &[Vec3],
        rgb: &[Vec3],
        sh_degree: u32,
        object_radius: f32,
        lr: &GaussianLr,
        steps: u32,
    ) -> GaussianModel {
        let mut g = Gaussians::new(sh_degree);
        let k = sh_coeffs(sh_degree);
        let scales = nearest_neighbour_scales(points);
        for ((p, c), s) in points.iter().zip(rgb).zip(scales) {
            let mut sh = vec![0.0; 3 * k];
            for (v, x) in sh.iter_mut().zip(c.to_array()) {
                *v = rgb_to_sh0(x);
            }
            g.push(
                *p,
                [1.0, 0.0, 0.0, 0.0],
                Vec3::splat(s.ln()),
                logit(INITIAL_OPACITY),
                &sh,
            );
        }
        GaussianModel::from_gaussians(&g, lr, steps, object_radius)
    }

    /// Parameter groups holding `g`, with the learning rates of `lr` (positions scaled
    /// by `object_radius / 0.5`, the radius DreamGaussian's rates are tuned for).
    pub fn from_gaussians(
        g: &Gaussians,
        lr: &GaussianLr,
        steps: u32,
        object_radius: f32,
    ) -> GaussianModel {
        let n = g.len();
        let k = g.sh_coeffs();
        let (mut dc, mut rest) = (
            Vec::with_capacity(3 * n),
            Vec::with_capacity(3 * (k - 1) * n),
        );
        for i in 0..n {
            let row = &g.sh[3 * k * i..3 * k * (i + 1)];
            dc.extend_from_slice(&row[..3]);
            rest.extend_from_slice(&row[3..]);
        }
        let spatial = object_radius / 0.5;
        let mut position = Schedule::exponential(
            lr.position_init * spatial,
            lr.position_final * spatial,
            steps,
        );
        position.delay_steps = lr.position_delay_steps;
        position.delay_mult = lr.position_delay_mult;
        GaussianModel {
            sh_degree: g.sh_degree,
            means: ParamGroup::new("means", 3, g.means.clone(), position),
            quats: ParamGroup::new("quats", 4, g.quats.clone(), Schedule::constant(lr.rotation)),
            log_scales: ParamGroup::new(
                "log_scales",
                3,
                g.log_scales.clone(),
                Schedule::constant(lr.scaling),
            ),
            opacity_logits: ParamGroup::new(
                "opacity_logits",
                1,
                g.opacity_logits.clone(),
                Schedule::constant(lr.opacity),
            ),
            sh_dc: ParamGroup::new("sh_dc", 3, dc, Schedule::constant(lr.feature)),
            sh_rest: (k > 1).then(|| {
                ParamGroup::new(
                    "sh_rest",
                    3 * (k - 1),
                    rest,
                    Schedule::constant(lr.feature / 20.0),
                )
            }),
        }
    }

    pub fn len(&self) -> usize {
        self.opacity_logits.values.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Every group, in a fixed order (the checkpoint order).
    pub fn groups(&self) -> Vec<&ParamGroup> {
        let mut g = vec![
            &self.means,
            &self.quats,
            &self.log_scales,
            &self.opacity_logits,
            &self.sh_dc,
        ];
        g.extend(self.sh_rest.as_ref());
        g
    }

    pub fn groups_mut(&mut self) -> Vec<&mut ParamGroup> {
        let mut g = vec![
            &mut self.means,
            &mut self.quats,
            &mut self.log_scales,
            &mut self.opacity_logits,
            &mut self.sh_dc,
        ];
        g.extend(self.sh_rest.as_mut());
        g
    }

    /// Writes the current values into `out` (reusing its allocations).
    pub fn write_gaussians(&self, out: &mut Gaussians) {
        let n = self.len();
        let k = sh_coeffs(self.sh_degree);
        out.sh_degree = self.sh_degree;
        out.means.clone_from(&self.means.values);
        out.quats.clone_from(&self.quats.values);
        out.log_scales.clone_from(&self.log_scales.values);
        out.opacity_logits.clone_from(&self.opacity_logits.values);
        out.sh.resize(3 * k * n, 0.0);
        for i in 0..n {
            let row = &mut out.sh[3 * k * i..3 * k * (i + 1)];
            row[..3].copy_from_slice(&self.sh_dc.values[3 * i..3 * i + 3]);
            if let Some(rest) = &self.sh_rest {
                row[3..].copy_from_slice(&rest.values[3 * (k - 1) * i..3 * (k - 1) * (i + 1)]);
            }
        }
    }

    pub fn gaussians(&self) -> Gaussians {
        let mut g = Gaussians::new(self.sh_degree);
        self.write_gaussians(&mut g);
        g
    }

    /// Adds rasterizer gradients (the layouts of [`Gaussians`]) into the groups.
    pub fn accumulate(&mut self, grads: &Gradients) {
        let k = sh_coeffs(self.sh_degree);
        let add = |dst: &mut Vec<f32>, src: &[f32]| {
            assert_eq!(dst.len(), src.len(), "gradient shape");
            dst.iter_mut().zip(src).for_each(|(d, s)| *d += s);
        };
        add(&mut self.means.grad, &grads.means);
        add(&mut self.quats.grad, &grads.quats);
        add(&mut self.log_scales.grad, &grads.log_scales);
        add(&mut self.opacity_logits.grad, &grads.opacity_logits);
        for i in 0..self.len() {
            let row = &grads.sh[3 * k * i..3 * k * (i + 1)];
            for (d, g) in self.sh_dc.grad[3 * i..3 * i + 3].iter_mut().zip(row) {
                *d += g;
            }
            if let Some(rest) = &mut self.sh_rest {
                for (j, v) in row[3..].iter().enumerate() {
                    rest.grad[3 * (k - 1) * i + j] += v;
                }
            }
        }
    }

    pub fn zero_grad(&mut self) {
        for g in self.groups_mut() {
            g.zero_grad();
        }
    }

    /// One Adam step of every group that is not frozen.
    pub fn adam_step(&mut self, adam: &Adam, step: u32) {
        for g in self.groups_mut() {
            g.adam_step(adam, step);
        }
    }

    /// The name and index of the first non-finite gradient, if any.
    pub fn first_non_finite_grad(&self) -> Option<(&str, usize)> {
        self.groups().into_iter().find_map(|g| {
            g.first_non_finite_grad()
                .map(|i| (g.name.as_str(), i / g.row))
        })
    }

    /// Keeps the Gaussians where `keep` is true.
    pub fn retain(&mut self, keep: &[bool]) {
        for g in self.groups_mut() {
            g.retain_rows(keep);
        }
    }

    /// Largest axis scale of Gaussian `i`.
    pub fn max_scale(&self, i: usize) -> f32 {
        let s = &self.log_scales.values[3 * i..3 * i + 3];
        s[0].max(s[1]).max(s[2]).exp()
    }
}

/// Isotropic initial scale per point: `sqrt(mean of squared distances to the 3 nearest
/// other points)`, never below 1e-7.
fn nearest_neighbour_scales(points: &[Vec3]) -> Vec<f32> {
    if points.len() < 2 {
        return vec![0.01; points.len()];
    }
    let coords: Vec<[f32; 3]> = points.iter().map(|p| p.to_array()).collect();
    let tree: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice(&coords);
    let k = 4.min(points.len());
    coords
        .iter()
        .map(|c| {
            let nearest = tree.nearest_n::<SquaredEuclidean>(c, NonZero::new(k).expect("k ≥ 2"));
            // The query point itself is among the results at distance 0.
            let others: Vec<f32> = nearest.iter().skip(1).map(|n| n.distance).collect();
            let mean = others.iter().sum::<f32>() / others.len() as f32;
            mean.sqrt().max(1e-7)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Preset;
    use rand::SeedableRng;

    #[test]
    fn sphere_init_is_inside_and_round_trips_to_gaussians() {
        let lr = Preset::Paper.config().static_stage.lr;
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(1);
        let m = GaussianModel::in_sphere(500, 0.4, 1, &mut rng, &lr, 100);
        assert_eq!(m.len(), 500);
        let g = m.gaussians();
        g.validate().unwrap();
        for i in 0..g.len() {
            assert!(g.mean(i).length() <= 0.4 + 1e-6);
            assert!((g.opacity(i) - INITIAL_OPACITY).abs() < 1e-6);
        }
        let back = GaussianModel::from_gaussians(&g, &lr, 100, 0.4);
        assert_eq!(back.gaussians(), g);
        // Scales: about the spacing of 500 points in the ball (0.4 / 500^(1/3) ≈ 0.05).
        let mean_scale: f32 = (0..500).map(|i| m.max_scale(i)).sum::<f32>() / 500.0;
        assert!((0.02..0.08).contains(&mean_scale), "{mean_scale}");
    }

    #[test]
    fn groups_stay_aligned_through_retain() {
        let lr = Preset::Paper.config().static_stage.lr;
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(2);
        for degree in [0, 2] {
            let mut m = GaussianModel::in_sphere(10, 0.5, degree, &mut rng, &lr, 10);
            let keep: Vec<bool> = (0..10).map(|i| i % 3 != 0).collect();
            let before = m.gaussians();
            m.retain(&keep);
            let after = m.gaussians();
            assert_eq!(after.len(), 6);
            assert_eq!(after.mean(0), before.mean(1));
            assert_eq!(after.sh_of(5), before.sh_of(8));
        }
    }
}
