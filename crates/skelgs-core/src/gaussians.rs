//! The Gaussian cloud as a structure of arrays of raw (unconstrained) parameters,
//! exactly as a 3DGS PLY stores them (`docs/formats.md`, "Gaussians: the 3DGS PLY").

use glam::{Quat, Vec3};

use crate::error::{CoreError, Result};

/// The degree-0 real SH basis constant, `1 / (2 sqrt(pi))` (`docs/formats.md`, "Colour
/// from SH").
pub const SH_C0: f32 = 0.282_094_79;

/// Highest supported spherical-harmonics degree.
pub const MAX_SH_DEGREE: u32 = 3;

/// Number of SH coefficients per colour channel for a degree: `(degree + 1)²`.
pub const fn sh_coeffs(degree: u32) -> usize {
    ((degree + 1) * (degree + 1)) as usize
}

/// N Gaussians, raw parameters:
/// - `means` `[N,3]` world positions,
/// - `quats` `[N,4]` rotations, w first, not necessarily normalised,
/// - `log_scales` `[N,3]` natural logs of the axis scales,
/// - `opacity_logits` `[N]` (sigmoid on use),
/// - `sh` `[N,K,3]` SH coefficients, coefficient-major with the channel last, `K = (degree+1)²`.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Gaussians {
    pub sh_degree: u32,
    pub means: Vec<f32>,
    pub quats: Vec<f32>,
    pub log_scales: Vec<f32>,
    pub opacity_logits: Vec<f32>,
    pub sh: Vec<f32>,
}

impl Gaussians {
    /// An empty cloud of the given SH degree.
    pub fn new(sh_degree: u32) -> Gaussians {
        assert!(
            sh_degree <= MAX_SH_DEGREE,
            "SH degree {sh_degree} > {MAX_SH_DEGREE}"
        );
        Gaussians {
            sh_degree,
            ..Default::default()
        }
    }

    /// Number of Gaussians.
    pub fn len(&self) -> usize {
        self.opacity_logits.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// SH coefficients per channel, `K`.
    pub fn sh_coeffs(&self) -> usize {
        sh_coeffs(self.sh_degree)
    }

    /// Appends one Gaussian; `sh` holds `K*3` values, coefficient-major.
    pub fn push(
        &mut self,
        mean: Vec3,
        quat_wxyz: [f32; 4],
        log_scale: Vec3,
        opacity_logit: f32,
        sh: &[f32],
    ) {
        assert_eq!(
            sh.len(),
            self.sh_coeffs() * 3,
            "SH length does not match degree {}",
            self.sh_degree
        );
        self.means.extend_from_slice(&mean.to_array());
        self.quats.extend_from_slice(&quat_wxyz);
        self.log_scales.extend_from_slice(&log_scale.to_array());
        self.opacity_logits.push(opacity_logit);
        self.sh.extend_from_slice(sh);
    }

    #[inline]
    pub fn mean(&self, i: usize) -> Vec3 {
        Vec3::from_slice(&self.means[3 * i..3 * i + 3])
    }

    /// Every Gaussian's centre.
    pub fn centres(&self) -> Vec<Vec3> {
        self.means.chunks_exact(3).map(Vec3::from_slice).collect()
    }

    pub fn log_scale(&self, i: usize) -> Vec3 {
        Vec3::from_slice(&self.log_scales[3 * i..3 * i + 3])
    }

    /// The raw quaternion, w first.
    pub fn quat_wxyz(&self, i: usize) -> [f32; 4] {
        let q = &self.quats[4 * i..4 * i + 4];
        [q[0], q[1], q[2], q[3]]
    }

    /// The normalised rotation; a zero-length or non-finite quaternion means no rotation.
    pub fn rotation(&self, i: usize) -> Quat {
        let [w, x, y, z] = self.quat_wxyz(i);
        let q = Quat::from_xyzw(x, y, z, w);
        let n2 = q.length_squared();
        if n2.is_finite() && n2 > 0.0 {
            q / n2.sqrt()
        } else {
            Quat::IDENTITY
        }
    }

    /// Opacity in (0, 1): `sigmoid(logit)`.
    pub fn opacity(&self, i: usize) -> f32 {
        sigmoid(self.opacity_logits[i])
    }

    /// The SH coefficients of Gaussian i, `K*3` values.
    #[inline]
    pub fn sh_of(&self, i: usize) -> &[f32] {
        let n = self.sh_coeffs() * 3;
        &self.sh[n * i..n * (i + 1)]
    }

    /// Checks that every array has the length N implies and every value is finite.
    pub fn validate(&self) -> Result<()> {
        let n = self.len();
        let k = self.sh_coeffs();
        if self.sh_degree > MAX_SH_DEGREE {
            return Err(CoreError::Gaussians(format!(
                "SH degree {} > {MAX_SH_DEGREE}",
                self.sh_degree
            )));
        }
        for (name, values, per) in [
            ("means", &self.means, 3),
            ("quats", &self.quats, 4),
            ("log_scales", &self.log_scales, 3),
            ("sh", &self.sh, 3 * k),
        ] {
            if values.len() != n * per {
                return Err(CoreError::Gaussians(format!(
                    "{name} has {} values, expected {} for {n} Gaussians",
                    values.len(),
                    n * per
                )));
            }
        }
        for (name, values, per) in [
            ("means", &self.means, 3),
            ("quats", &self.quats, 4),
            ("log_scales", &self.log_scales, 3),
            ("opacity_logits", &self.opacity_logits, 1),
            ("sh", &self.sh, 3 * k),
        ] {
            if let Some(j) = values.iter().position(|v| !v.is_finite()) {
                return Err(CoreError::Gaussians(format!(
                    "{name} of Gaussian {} is not finite ({})",
                    j / per,
                    values[j]
                )));
            }
        }
        Ok(())
    }
}

/// The logistic function.
#[inline]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// The inverse of [`sigmoid`].
pub fn logit(p: f32) -> f32 {
    (p / (1.0 - p)).ln()
}

/// The SH0 coefficient whose colour (`SH_C0 * dc + 0.5`) is `rgb`.
pub fn rgb_to_sh0(rgb: f32) -> f32 {
    (rgb - 0.5) / SH_C0
}
