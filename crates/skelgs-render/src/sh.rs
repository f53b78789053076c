//! Real spherical harmonics up to degree 3 in the basis of the original 3DGS code and
//! gsplat (`docs/formats.md`, "Colour from SH": index `k = l² + l + m`, degree-1 basis
//! `(-C1 y, C1 z, -C1 x)`).

use glam::Vec3;
use skelgs_core::gaussians::SH_C0;

const C1: f32 = 0.488_602_52;
const C2: [f32; 5] = [
    1.092_548_4,
    -1.092_548_4,
    0.315_391_57,
    -1.092_548_4,
    0.546_274_2,
];
const C3: [f32; 7] = [
    -0.590_043_6,
    2.890_611_4,
    -0.457_045_8,
    0.373_176_33,
    -0.457_045_8,
    1.445_305_7,
    -0.590_043_6,
];

/// The basis values `Y_k(d)` for `k < (degree+1)²` at the unit direction `d`.
#[inline(always)]
pub fn basis(degree: u32, d: Vec3, out: &mut [f32; 16]) {
    let (x, y, z) = (d.x, d.y, d.z);
    out[0] = SH_C0;
    if degree >= 1 {
        out[1] = -C1 * y;
        out[2] = C1 * z;
        out[3] = -C1 * x;
    }
    if degree >= 2 {
        let (xx, yy, zz) = (x * x, y * y, z * z);
        out[4] = C2[0] * x * y;
        out[5] = C2[1] * y * z;
        out[6] = C2[2] * (2.0 * zz - xx - yy);
        out[7] = C2[3] * x * z;
        out[8] = C2[4] * (xx - yy);
        if degree >= 3 {
            out[9] = C3[0] * y * (3.0 * xx - yy);
            out[10] = C3[1] * x * y * z;
            out[11] = C3[2] * y * (4.0 * zz - xx - yy);
            out[12] = C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy);
            out[13] = C3[4] * x * (4.0 * zz - xx - yy);
            out[14] = C3[5] * z * (xx - yy);
            out[15] = C3[6] * x * (xx - 3.0 * yy);
        }
    }
}

/// The gradients `∂Y_k/∂d` of [`basis`] with respect to the (unit) direction components.
#[inline(always)]
pub fn basis_gradient(degree: u32, d: Vec3, out: &mut [Vec3; 16]) {
    let (x, y, z) = (d.x, d.y, d.z);
    out[0] = Vec3::ZERO;
    if degree >= 1 {
        out[1] = Vec3::new(0.0, -C1, 0.0);
        out[2] = Vec3::new(0.0, 0.0, C1);
        out[3] = Vec3::new(-C1, 0.0, 0.0);
    }
    if degree >= 2 {
        let (xx, yy, zz) = (x * x, y * y, z * z);
        out[4] = C2[0] * Vec3::new(y, x, 0.0);
        out[5] = C2[1] * Vec3::new(0.0, z, y);
        out[6] = C2[2] * Vec3::new(-2.0 * x, -2.0 * y, 4.0 * z);
        out[7] = C2[3] * Vec3::new(z, 0.0, x);
        out[8] = C2[4] * Vec3::new(2.0 * x, -2.0 * y, 0.0);
        if degree >= 3 {
            out[9] = C3[0] * Vec3::new(6.0 * x * y, 3.0 * xx - 3.0 * yy, 0.0);
            out[10] = C3[1] * Vec3::new(y * z, x * z, x * y);
            out[11] = C3[2] * Vec3::new(-2.0 * x * y, 4.0 * zz - xx - 3.0 * yy, 8.0 * y * z);
            out[12] = C3[3] * Vec3::new(-6.0 * x * z, -6.0 * y * z, 6.0 * zz - 3.0 * xx - 3.0 * yy);
            out[13] = C3[4] * Vec3::new(4.0 * zz - 3.0 * xx - yy, -2.0 * x * y, 8.0 * x * z);
            out[14] = C3[5] * Vec3::new(2.0 * x * z, -2.0 * y * z, xx - yy);
            out[15] = C3[6] * Vec3::new(3.0 * xx - 3.0 * yy, -6.0 * x * y, 0.0);
        }
    }
}

/// The unclamped colour `Σ_k sh[k] Y_k(d) + 0.5` per channel; `sh` is `[K,3]`.
#[inline(always)]
pub fn colour(degree: u32, d: Vec3, sh: &[f32]) -> Vec3 {
    let mut y = [0.0; 16];
    colour_and_basis(degree, d, sh, &mut y)
}

/// [`colour`], also leaving the basis values in `y` (the backward needs both).
#[inline(always)]
pub fn colour_and_basis(degree: u32, d: Vec3, sh: &[f32], y: &mut [f32; 16]) -> Vec3 {
    basis(degree, d, y);
    let mut c = Vec3::splat(0.5);
    for (k, coeffs) in sh.chunks_exact(3).enumerate() {
        c += y[k] * Vec3::new(coeffs[0], coeffs[1], coeffs[2]);
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gradient_matches_finite_differences() {
        let d = Vec3::new(0.3, -0.5, 0.8);
        let mut g = [Vec3::ZERO; 16];
        basis_gradient(3, d, &mut g);
        let h = 1e-3;
        for axis in 0..3 {
            let mut e = Vec3::ZERO;
            e[axis] = h;
            let (mut plus, mut minus) = ([0.0; 16], [0.0; 16]);
            basis(3, d + e, &mut plus);
            basis(3, d - e, &mut minus);
            for k in 0..16 {
                let fd = (plus[k] - minus[k]) / (2.0 * h);
                assert!(
                    (fd - g[k][axis]).abs() < 2e-3,
                    "k {k} axis {axis}: fd {fd} vs {}",
                    g[k][axis]
                );
            }
        }
    }

    #[test]
    fn basis_is_orthonormal_on_the_sphere() {
        // Monte Carlo over a Fibonacci sphere: ∫ Y_i Y_j dΩ = δ_ij.
        let n = 20000;
        let mut gram = [[0.0f64; 16]; 16];
        for s in 0..n {
            let zc = 1.0 - 2.0 * (s as f64 + 0.5) / n as f64;
            let r = (1.0 - zc * zc).sqrt();
            let phi = s as f64 * std::f64::consts::PI * (3.0 - 5f64.sqrt());
            let d = Vec3::new((r * phi.cos()) as f32, (r * phi.sin()) as f32, zc as f32);
            let mut y = [0.0; 16];
            basis(3, d, &mut y);
            for i in 0..16 {
                for j in 0..16 {
                    gram[i][j] += y[i] as f64 * y[j] as f64 * 4.0 * std::f64::consts::PI / n as f64;
                }
            }
        }
        for (i, row) in gram.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                let expect = if i == j { 1.0 } else { 0.0 };
                assert!((v - expect).abs() < 2e-3, "gram[{i}][{j}] = {v}");
            }
        }
    }
}
