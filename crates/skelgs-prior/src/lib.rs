//! The diffusion prior of skelgs (paper supplementary, "Additional Information on Loss
//! Functions"): for a real monocular video there are no true side views, so the fit is
//! guided by score distillation (SDS) from a view-conditioned diffusion model, and
//! anchor views can be sampled from it.
//!
//! [`Guidance`] is what a fit talks to; [`zero123`] (cargo feature `zero123`) is
//! Zero-1-to-3 (zero123-xl) in candle, loaded from a diffusers-layout folder.

#[cfg(feature = "zero123")]
pub mod zero123;

pub mod pil;

/// A camera relative to the conditioning (input) view, Zero-1-to-3's parametrisation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RelativeCamera {
    /// Change of polar angle (degrees; positive looks from lower down, as Zero-1-to-3's
    /// polar angle is measured from the up axis).
    pub d_polar_deg: f32,
    pub d_azimuth_deg: f32,
    /// Change of camera distance.
    pub d_radius: f32,
}

impl RelativeCamera {
    /// Zero-1-to-3's camera embedding `[Δpolar (rad), sin Δaz, cos Δaz, Δradius]`.
    pub fn embedding(&self) -> [f32; 4] {
        let az = self.d_azimuth_deg.to_radians();
        [
            self.d_polar_deg.to_radians(),
            az.sin(),
            az.cos(),
            self.d_radius,
        ]
    }
}

/// An RGB image, `[3, H, W]` planar, values in [0, 1].
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

/// One SDS evaluation.
#[derive(Clone, Debug, PartialEq)]
pub struct SdsGradient {
    /// d(SDS loss)/d(image), `[3, H, W]`, same size as the rendered image.
    pub image: Vec<f32>,
    /// The surrogate loss `½ Σ (w (ε̂ − ε))²`, for logging.
    pub loss: f64,
    /// The diffusion timestep used.
    pub timestep: usize,
}

/// A source of score-distillation gradients for rendered views. The fit does not know
/// which model is behind it.
pub trait Guidance {
    /// The side of the square images it judges.
    fn image_size(&self) -> usize;

    /// The SDS gradient of `rendered` seen from `camera` (relative to the conditioning
    /// view). `progress` in [0, 1] anneals the timestep; `seed` makes the draw of the
    /// timestep and the noise reproducible.
    fn sds(
        &mut self,
        rendered: &Image,
        camera: RelativeCamera,
        progress: f32,
        seed: u64,
    ) -> Result<SdsGradient, PriorError>;
}

/// Errors of loading or running a prior, naming the file or tensor.
#[derive(Debug, thiserror::Error)]
pub enum PriorError {
    #[error("{path}: {message}")]
    Load { path: String, message: String },
    #[error("{0}")]
    Run(String),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_embedding_is_radians_then_sin_cos() {
        let c = RelativeCamera {
            d_polar_deg: 15.0,
            d_azimuth_deg: 60.0,
            d_radius: 0.25,
        };
        let e = c.embedding();
        assert!((e[0] - 15f32.to_radians()).abs() < 1e-7);
        assert!((e[1] - 60f32.to_radians().sin()).abs() < 1e-7);
        assert!((e[2] - 0.5).abs() < 1e-6);
        assert_eq!(e[3], 0.25);
    }
}
