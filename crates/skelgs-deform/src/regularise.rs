//! Regularisers of the HexPlane (paper supplementary, after K-Planes/4DGaussians): total
//! variation of the spatial planes, smoothness along time (second difference) and an L1
//! pull of the time planes towards 1, the identity of the feature product. Each returns
//! its value and adds `weight · gradient` into the plane gradients.

use crate::hexplane::{HexPlane, PLANES};

/// Mean squared difference between neighbouring cells of the spatial planes (xy, xz, yz).
pub fn plane_tv(hp: &HexPlane, weight: f32, grad: &mut [[Vec<f32>; 6]]) -> f64 {
    let c = hp.features;
    let spatial = || {
        hp.planes.iter().enumerate().flat_map(|(s, planes)| {
            planes
                .iter()
                .enumerate()
                .filter(|(p, _)| PLANES[*p].1 != 3)
                .map(move |(p, plane)| (s, p, plane))
        })
    };
    // Differences: (w − 1) h along u and w (h − 1) along v, per feature.
    let count: usize = spatial()
        .map(|(_, _, pl)| c * ((pl.width - 1) * pl.height + pl.width * (pl.height - 1)))
        .sum();
    let scale = weight * 2.0 / count.max(1) as f32;
    // In `simd!`'s copies: the runs' loops vectorise eight lanes wide where AVX2 is.
    let sum = skelgs_core::simd!({
        let mut sum = 0.0f64;
        for (s, p, plane) in spatial() {
            let (w, h, x) = (plane.width, plane.height, &plane.data);
            let g = &mut grad[s][p];
            let row = w * c;
            // A row of cells is one run of `row` floats: its differences along u pair the run
            // from the second cell on with the run up to the last but one, and those along v
            // pair a row with the next. Whole runs at a time, so the loops vectorise.
            for v in 0..h {
                let r = v * row;
                sum += difference_tv(x, g, (r + c, r), row - c, scale);
                if v + 1 < h {
                    sum += difference_tv(x, g, (r + row, r), row, scale);
                }
            }
        }
        sum
    });
    sum / count.max(1) as f64
}

/// For the runs `x[hi..hi + len]` and `x[lo..lo + len]`, the sum of their squared
/// differences `d = x_hi − x_lo` (in eight f32 partial sums over the run, about 1e-7 of
/// the run's sum; the reported value only); adds `scale · d` into the gradient at `hi`
/// and takes it away at `lo`.
#[inline(always)]
fn difference_tv(
    x: &[f32],
    g: &mut [f32],
    (hi, lo): (usize, usize),
    len: usize,
    scale: f32,
) -> f64 {
    let (a, b) = (&x[hi..hi + len], &x[lo..lo + len]);
    let mut acc = [0.0f32; 8];
    let (a8, b8) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = (a8.remainder().iter().zip(b8.remainder()))
        .map(|(&xa, &xb)| (xa - xb) * (xa - xb))
        .sum();
    for (xa, xb) in a8.zip(b8) {
        for l in 0..8 {
            let d = xa[l] - xb[l];
            acc[l] += d * d;
        }
    }
    for (gk, (&xa, &xb)) in g[hi..hi + len].iter_mut().zip(a.iter().zip(b)) {
        *gk += scale * (xa - xb);
    }
    for (gk, (&xa, &xb)) in g[lo..lo + len].iter_mut().zip(a.iter().zip(b)) {
        *gk -= scale * (xa - xb);
    }
    acc.iter().map(|&v| v as f64).sum::<f64>() + tail as f64
}

/// Mean squared second difference along time of the time planes (xt, yt, zt).
pub fn time_smoothness(hp: &HexPlane, weight: f32, grad: &mut [[Vec<f32>; 6]]) -> f64 {
    let c = hp.features;
    let temporal = || {
        hp.planes.iter().enumerate().flat_map(|(s, planes)| {
            planes
                .iter()
                .enumerate()
                .filter(|(p, _)| PLANES[*p].1 == 3)
                .map(move |(p, plane)| (s, p, plane))
        })
    };
    // The plane's height is time.
    let count: usize = temporal()
        .map(|(_, _, pl)| c * pl.width * pl.height.saturating_sub(2))
        .sum();
    let scale = weight * 2.0 / count.max(1) as f32;
    let mut sum = 0.0f64;
    for (s, p, plane) in temporal() {
        let (w, h, data) = (plane.width, plane.height, &plane.data);
        let g = &mut grad[s][p];
        for t in 1..h.saturating_sub(1) {
            for u in 0..w {
                let at = |tt: usize| (tt * w + u) * c;
                let (a, b, cc) = (at(t - 1), at(t), at(t + 1));
                for k in 0..c {
                    let d = data[cc + k] - 2.0 * data[b + k] + data[a + k];
                    sum += (d * d) as f64;
                    g[a + k] += scale * d;
                    g[b + k] -= 2.0 * scale * d;
                    g[cc + k] += scale * d;
                }
            }
        }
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
