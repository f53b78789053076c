//! Regularisers of the HexPlane (paper supplementary, after K-Planes/4DGaussians): total
//! variation of the spatial planes, smoothness along time (second difference) and an L1
//! pull of the time planes towards 1, the identity of the feature product. Each returns
//! its value and adds `weight · gradient` into the plane gradients.

use crate::hexplane::{HexPlane, PLANES};

/// Mean squared difference between neighbouring cells of the spatial planes (xy, xz, yz).
pub fn plane_tv(hp: &HexPlane, weight: f32, grad: &mut [[Vec<f32>; 6]]) -> f64 {
    let c = hp.features;
    let (mut sum, mut count) = (0.0f64, 0usize);
    let mut terms: Vec<(usize, usize, usize, usize, f32)> = Vec::new(); // (scale, plane, i, j, diff)
    for (s, planes) in hp.planes.iter().enumerate() {
        for (p, plane) in planes.iter().enumerate() {
            if PLANES[p].1 == 3 {
                continue;
            }
            let (w, h) = (plane.width, plane.height);
            for v in 0..h {
                for u in 0..w {
                    for k in 0..c {
                        let here = (v * w + u) * c + k;
                        for there in [
                            (u + 1 < w).then(|| here + c),
                            (v + 1 < h).then(|| here + w * c),
                        ]
                        .into_iter()
                        .flatten()
                        {
                            let d = plane.data[there] - plane.data[here];
                            sum += (d * d) as f64;
                            count += 1;
                            terms.push((s, p, here, there, d));
                        }
                    }
                }
            }
        }
    }
    let n = count.max(1) as f32;
    for (s, p, here, there, d) in terms {
        grad[s][p][there] += weight * 2.0 * d / n;
        grad[s][p][here] -= weight * 2.0 * d / n;
    }
    sum / count.max(1) as f64
}

/// Mean squared second difference along time of the time planes (xt, yt, zt).
pub fn time_smoothness(hp: &HexPlane, weight: f32, grad: &mut [[Vec<f32>; 6]]) -> f64 {
    let c = hp.features;
    let (mut sum, mut count) = (0.0f64, 0usize);
    let mut terms = Vec::new();
    for (s, planes) in hp.planes.iter().enumerate() {
        for (p, plane) in planes.iter().enumerate() {
            if PLANES[p].1 != 3 {
                continue;
            }
            let (w, h) = (plane.width, plane.height); // height = time
            for t in 1..h.saturating_sub(1) {
                for u in 0..w {
                    for k in 0..c {
                        let at = |tt: usize| (tt * w + u) * c + k;
                        let d =
                            plane.data[at(t + 1)] - 2.0 * plane.data[at(t)] + plane.data[at(t - 1)];
                        sum += (d * d) as f64;
                        count += 1;
                        terms.push((s, p, at(t - 1), at(t), at(t + 1), d));
                    }
                }
            }
        }
    }
    let n = count.max(1) as f32;
    for (s, p, a, b, cc, d) in terms {
        let g = weight * 2.0 * d / n;
        grad[s][p][a] += g;
        grad[s][p][b] -= 2.0 * g;
        grad[s][p][cc] += g;
    }
    sum / count.max(1) as f64
}

/// Mean |f − 1| over the time planes (sign gradient, 0 at 1).
pub fn time_l1(hp: &HexPlane, weight: f32, grad: &mut [[Vec<f32>; 6]]) -> f64 {
    let (mut sum, mut count) = (0.0f64, 0usize);
    for planes in &hp.planes {
        for (p, plane) in planes.iter().enumerate() {
            if PLANES[p].1 == 3 {
                count += plane.data.len();
                sum += plane
                    .data
                    .iter()
                    .map(|v| (v - 1.0).abs() as f64)
                    .sum::<f64>();
            }
        }
    }
    let n = count.max(1) as f32;
    for (s, planes) in hp.planes.iter().enumerate() {
        for (p, plane) in planes.iter().enumerate() {
            if PLANES[p].1 == 3 {
                for (g, v) in grad[s][p].iter_mut().zip(&plane.data) {
                    let d = v - 1.0;
                    if d != 0.0 {
                        *g += weight * d.signum() / n;
                    }
                }
            }
        }
    }
    sum / count.max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hexplane::HexPlaneConfig;
    use rand::{Rng, SeedableRng};

    #[test]
    fn regulariser_gradients_match_finite_differences() {
        let cfg = HexPlaneConfig {
            features: 2,
            resolution: 3,
            time_resolution: 4,
            multires: vec![1, 2],
        };
        let mut hp = HexPlane::new(&cfg, 1);
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(4);
        for p in hp.planes.iter_mut().flatten() {
            p.data
                .iter_mut()
                .for_each(|v| *v = rng.random_range(0.5..1.5));
        }
        type Reg = fn(&HexPlane, f32, &mut [[Vec<f32>; 6]]) -> f64;
        for (name, reg) in [
            ("tv", plane_tv as Reg),
            ("time", time_smoothness as Reg),
            ("l1", time_l1 as Reg),
        ] {
            let mut grad = hp.zero_grad();
            reg(&hp, 1.0, &mut grad);
            for s in 0..2 {
                for p in 0..6 {
                    for i in (0..hp.planes[s][p].data.len()).step_by(3) {
                        let h = 1e-3f32;
                        let mut up = hp.clone();
                        up.planes[s][p].data[i] += h;
                        let mut down = hp.clone();
                        down.planes[s][p].data[i] -= h;
                        let step = (up.planes[s][p].data[i] - down.planes[s][p].data[i]) as f64;
                        let numeric = (reg(&up, 0.0, &mut up.zero_grad())
                            - reg(&down, 0.0, &mut down.zero_grad()))
                            / step;
                        let analytic = grad[s][p][i] as f64;
                        assert!(
                            (analytic - numeric).abs() < 1e-4 * (1.0 + numeric.abs()),
                            "{name} {s}/{p}[{i}]: {analytic} vs {numeric}"
                        );
                    }
                }
            }
        }
        // A fresh field has time planes at exactly 1: no L1 pull and no time roughness.
        let fresh = HexPlane::new(&cfg, 2);
        assert_eq!(time_l1(&fresh, 1.0, &mut fresh.zero_grad()), 0.0);
        assert_eq!(time_smoothness(&fresh, 1.0, &mut fresh.zero_grad()), 0.0);
    }
}
