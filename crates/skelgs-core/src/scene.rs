//! Seeded synthetic Gaussian scenes for demos, tests and benchmarks.

use glam::Vec3;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

use crate::gaussians::{logit, sh_coeffs, Gaussians, SH_C0};

/// `n` Gaussians uniform in a ball of radius 0.5, log-uniform scales in [0.005, 0.03],
/// opacities uniform in [0.3, 0.9], random rotations, random SH0 colours and small
/// higher-order coefficients; identical for the same seed.
pub fn random_ball(n: usize, sh_degree: u32, seed: u64) -> Gaussians {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let mut g = Gaussians::new(sh_degree);
    let k = sh_coeffs(sh_degree);
    let mut sh = vec![0.0; 3 * k];
    let (lo, hi) = (0.005f32.ln(), 0.03f32.ln());
    for _ in 0..n {
        let mean = loop {
            let p = Vec3::new(rng.random(), rng.random(), rng.random()) * 2.0 - 1.0;
            if p.length_squared() <= 1.0 {
                break p * 0.5;
            }
        };
        let log_scale = Vec3::new(
            rng.random_range(lo..hi),
            rng.random_range(lo..hi),
            rng.random_range(lo..hi),
        );
        let quat = [
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        ];
        let opacity = logit(rng.random_range(0.3..0.9));
        // SH0 such that the colour (C0 * dc + 0.5) is uniform in [0, 1].
        for (j, c) in sh.iter_mut().enumerate() {
            *c = if j < 3 {
                rng.random_range(-0.5..0.5) / SH_C0
            } else {
                rng.random_range(-0.1..0.1)
            };
        }
        g.push(mean, quat, log_scale, opacity, &sh);
    }
    g
}
