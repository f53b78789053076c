//! The slow, obvious rasterizer: every Gaussian at every pixel centre, in float64, written
//! line by line from `docs/formats.md`, "Rasterization rule". It documents the maths and
//! is the oracle that tests (and finite differences) check the fast tiled path against.

use skelgs_core::gaussians::{sh_coeffs, SH_C0};
use skelgs_core::{Camera, Gaussians};

/// Raw Gaussian parameters in float64 (same layouts as [`Gaussians`]).
#[derive(Clone, Debug)]
pub struct Params64 {
    pub sh_degree: u32,
    pub means: Vec<f64>,
    pub quats: Vec<f64>,
    pub log_scales: Vec<f64>,
    pub opacity_logits: Vec<f64>,
    pub sh: Vec<f64>,
}

impl From<&Gaussians> for Params64 {
    fn from(g: &Gaussians) -> Params64 {
        let f = |v: &[f32]| v.iter().map(|&x| x as f64).collect();
        Params64 {
            sh_degree: g.sh_degree,
            means: f(&g.means),
            quats: f(&g.quats),
            log_scales: f(&g.log_scales),
            opacity_logits: f(&g.opacity_logits),
            sh: f(&g.sh),
        }
    }
}

/// A dense float64 render: `image` `[H,W,3]`, `alpha` `[H,W]`, and the number of
/// (pixel, Gaussian) pairs composited and pixels stopped, which identify the branch taken.
#[derive(Clone, Debug)]
pub struct Dense {
    pub image: Vec<f64>,
    pub alpha: Vec<f64>,
    pub composited: usize,
    pub stopped: usize,
}

type M3 = [[f64; 3]; 3];

fn mat_mul(a: &M3, b: &M3) -> M3 {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

fn transpose(a: &M3) -> M3 {
    let mut t = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            t[i][j] = a[j][i];
        }
    }
    t
}

/// The real SH basis (3DGS order), float64.
fn sh_basis(d: [f64; 3]) -> [f64; 16] {
    let [x, y, z] = d;
    let (xx, yy, zz) = (x * x, y * y, z * z);
    let c1 = 0.4886025119029199;
    [
        SH_C0 as f64,
        -c1 * y,
        c1 * z,
        -c1 * x,
        1.0925484305920792 * x * y,
        -1.0925484305920792 * y * z,
        0.31539156525252005 * (2.0 * zz - xx - yy),
        -1.0925484305920792 * x * z,
        0.5462742152960396 * (xx - yy),
        -0.5900435899266435 * y * (3.0 * xx - yy),
        2.890611442640554 * x * y * z,
        -0.4570457994644658 * y * (4.0 * zz - xx - yy),
        0.3731763325901154 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
        -0.4570457994644658 * x * (4.0 * zz - xx - yy),
        1.445305721320277 * z * (xx - yy),
        -0.5900435899266435 * x * (xx - 3.0 * yy),
    ]
}

/// One projected Gaussian.
struct Splat {
    depth: f64,
    mean: [f64; 2],
    conic: [f64; 3],
    opacity: f64,
    colour: [f64; 3],
}

fn project(p: &Params64, cam: &Camera, i: usize) -> Option<Splat> {
    let r = cam.rotation;
    let w: M3 = [0, 1, 2].map(|row| [0, 1, 2].map(|col| r.col(col)[row] as f64));
    let t = cam.translation.to_array().map(|v| v as f64);
    let m = [p.means[3 * i], p.means[3 * i + 1], p.means[3 * i + 2]];
    let pc: [f64; 3] = [0, 1, 2].map(|row| (0..3).map(|k| w[row][k] * m[k]).sum::<f64>() + t[row]);
    let (x, y, z) = (pc[0], pc[1], pc[2]);
    if z <= 0.01 {
        return None;
    }
    // Σ = R S Sᵀ Rᵀ from the normalised quaternion.
    let q = &p.quats[4 * i..4 * i + 4];
    let n = (q.iter().map(|v| v * v).sum::<f64>()).sqrt();
    let [qw, qx, qy, qz] = if n > 0.0 {
        [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
    } else {
        [1.0, 0.0, 0.0, 0.0]
    };
    let rot: M3 = [
        [
            1.0 - 2.0 * (qy * qy + qz * qz),
            2.0 * (qx * qy - qw * qz),
            2.0 * (qx * qz + qw * qy),
        ],
        [
            2.0 * (qx * qy + qw * qz),
            1.0 - 2.0 * (qx * qx + qz * qz),
            2.0 * (qy * qz - qw * qx),
        ],
        [
            2.0 * (qx * qz - qw * qy),
            2.0 * (qy * qz + qw * qx),
            1.0 - 2.0 * (qx * qx + qy * qy),
        ],
    ];
    let s = [0, 1, 2].map(|k| p.log_scales[3 * i + k].exp());
    let rs: M3 = [0, 1, 2].map(|a| [0, 1, 2].map(|b| rot[a][b] * s[b]));
    let cov = mat_mul(&rs, &transpose(&rs));
    // EWA with the clamped Jacobian.
    let (fx, fy, cx, cy) = (cam.fx as f64, cam.fy as f64, cam.cx as f64, cam.cy as f64);
    let (wd, hd) = (cam.width as f64, cam.height as f64);
    let (tanx, tany) = (0.5 * wd / fx, 0.5 * hd / fy);
    let u = (x / z).clamp(-(cx / fx + 0.3 * tanx), (wd - cx) / fx + 0.3 * tanx);
    let v = (y / z).clamp(-(cy / fy + 0.3 * tany), (hd - cy) / fy + 0.3 * tany);
    let j: [[f64; 3]; 2] = [[fx / z, 0.0, -fx * u / z], [0.0, fy / z, -fy * v / z]];
    let jw: [[f64; 3]; 2] =
        [0, 1].map(|a| [0, 1, 2].map(|b| (0..3).map(|k| j[a][k] * w[k][b]).sum()));
    let mut s2 = [[0.0; 2]; 2];
    for a in 0..2 {
        for b in 0..2 {
            s2[a][b] = (0..3)
                .map(|k| (0..3).map(|l| jw[a][k] * cov[k][l] * jw[b][l]).sum::<f64>())
                .sum();
        }
    }
    s2[0][0] += 0.3;
    s2[1][1] += 0.3;
    let det = s2[0][0] * s2[1][1] - s2[0][1] * s2[1][0];
    if det <= 0.0 {
        return None;
    }
    // Colour from the view direction.
    let c = cam.centre().to_array().map(|v| v as f64);
    let dv = [m[0] - c[0], m[1] - c[1], m[2] - c[2]];
    let len = (dv.iter().map(|v| v * v).sum::<f64>()).sqrt();
    let basis = sh_basis(dv.map(|v| v / len));
    let k = sh_coeffs(p.sh_degree);
    let coeffs = &p.sh[3 * k * i..3 * k * (i + 1)];
    let raw = [0, 1, 2].map(|ch| {
        (0..k)
            .map(|kk| coeffs[3 * kk + ch] * basis[kk])
            .sum::<f64>()
            + 0.5
    });
    if !raw.iter().all(|c| c.is_finite()) {
        return None;
    }
    let colour = raw.map(|c| c.max(0.0));
    Some(Splat {
        depth: z,
        mean: [fx * x / z + cx, fy * y / z + cy],
        conic: [s2[1][1] / det, -s2[0][1] / det, s2[0][0] / det],
        opacity: 1.0 / (1.0 + (-p.opacity_logits[i]).exp()),
        colour,
    })
}

/// Renders every Gaussian at every pixel centre with the rule of `docs/formats.md`, in
/// float64.
pub fn render(p: &Params64, cam: &Camera, background: [f64; 3]) -> Dense {
    let n = p.opacity_logits.len();
    let mut splats: Vec<(usize, Splat)> = (0..n)
        .filter_map(|i| project(p, cam, i).map(|s| (i, s)))
        .collect();
    // Stable sort by depth: ties keep index order.
    splats.sort_by(|a, b| a.1.depth.total_cmp(&b.1.depth));
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut out = Dense {
        image: vec![0.0; 3 * w * h],
        alpha: vec![0.0; w * h],
        composited: 0,
        stopped: 0,
    };
    for py in 0..h {
        for px in 0..w {
            let mut c = [0.0; 3];
            let mut t = 1.0f64;
            for (_, s) in &splats {
                let dx = px as f64 + 0.5 - s.mean[0];
                let dy = py as f64 + 0.5 - s.mean[1];
                let sigma =
                    0.5 * (s.conic[0] * dx * dx + s.conic[2] * dy * dy) + s.conic[1] * dx * dy;
                if sigma < 0.0 {
                    continue;
                }
                let a = (s.opacity * (-sigma).exp()).min(0.99);
                if a < 1.0 / 255.0 {
                    continue;
                }
                if t * (1.0 - a) <= 1e-4 {
                    out.stopped += 1;
                    break;
                }
                for ch in 0..3 {
                    c[ch] += s.colour[ch] * a * t;
                }
                t *= 1.0 - a;
                out.composited += 1;
            }
            let q = py * w + px;
            for ch in 0..3 {
                out.image[3 * q + ch] = c[ch] + t * background[ch];
            }
            out.alpha[q] = 1.0 - t;
        }
    }
    out
}

/// `sum(image * w_image) + sum(alpha * w_alpha)` of a dense render.
pub fn weighted_sum(d: &Dense, w_image: &[f32], w_alpha: &[f32]) -> f64 {
    let a: f64 = d
        .image
        .iter()
        .zip(w_image)
        .map(|(x, w)| x * *w as f64)
        .sum();
    let b: f64 = d
        .alpha
        .iter()
        .zip(w_alpha)
        .map(|(x, w)| x * *w as f64)
        .sum();
    a + b
}
