//! The diffusion prior of skelgs (paper supplementary, "Additional Information on Loss
//! Functions"): for a real monocular video there are no true side views, so the fit is
//! guided by score distillation (SDS) from a view-conditioned diffusion model, and
//! anchor views can be sampled from it.
//!
//! [`Guidance`] is what a fit talks to; [`zero123`] (cargo feature `zero123`) is
//! Zero-1-to-3 (zero123-xl) in candle, loaded from a diffusers-layout folder;
//! [`zero123pp`] (same feature) is Zero123++, the paper's anchor generator.

#[cfg(feature = "zero123")]
pub mod zero123;

#[cfg(feature = "zero123")]
pub mod zero123pp;

#[cfg(feature = "zero123")]
pub mod clip;

pub mod pil;

#[cfg(feature = "kernels")]
pub mod kernels;

#[cfg(feature = "zero123")]
pub mod weights;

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

/// Where a camera looks from, about the object at the origin (the orbit of
/// `docs/formats.md`, "Orbit cameras").
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ViewAngles {
    pub azimuth_deg: f32,
    pub elevation_deg: f32,
    pub radius: f32,
}

impl ViewAngles {
    /// The camera of `self` relative to `from` (Zero-1-to-3's polar angle is measured
    /// from the up axis, so Δpolar = −Δelevation).
    pub fn relative_to(&self, from: &ViewAngles) -> RelativeCamera {
        RelativeCamera {
            d_polar_deg: -(self.elevation_deg - from.elevation_deg),
            d_azimuth_deg: wrap_degrees(self.azimuth_deg - from.azimuth_deg),
            d_radius: self.radius - from.radius,
        }
    }

    /// Angle between the two viewing directions (degrees).
    pub fn angle_to(&self, other: &ViewAngles) -> f32 {
        let dir = |v: &ViewAngles| {
            let (az, el) = (v.azimuth_deg.to_radians(), v.elevation_deg.to_radians());
            [el.cos() * az.sin(), el.sin(), el.cos() * az.cos()]
        };
        let (a, b) = (dir(self), dir(other));
        let dot: f32 = (0..3).map(|i| a[i] * b[i]).sum();
        dot.clamp(-1.0, 1.0).acos().to_degrees()
    }
}

/// An angle in (−180, 180].
pub fn wrap_degrees(a: f32) -> f32 {
    let r = a.rem_euclid(360.0);
    if r > 180.0 {
        r - 360.0
    } else {
        r
    }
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

/// An input view a prior is conditioned on: one view of the dataset at one frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct InputKey {
    pub frame: usize,
    /// The dataset's view index.
    pub view: usize,
}

/// A source of score-distillation gradients for rendered views. The fit does not know
/// which model is behind it. It conditions the prior on input views (the reference and
/// the anchors of a frame) as it first needs them, and asks for the gradient of a
/// rendered view relative to one of them (the nearest).
pub trait Guidance {
    /// The side of the square images it judges.
    fn image_size(&self) -> usize;

    /// Whether `input` has been conditioned on.
    fn is_conditioned(&self, input: InputKey) -> bool;

    /// Conditions on `input`: an 8-bit HWC RGB image of any size, seen from `angles`.
    fn condition(
        &mut self,
        input: InputKey,
        angles: ViewAngles,
        rgb_u8: &[u8],
        width: usize,
        height: usize,
    ) -> Result<(), PriorError>;

    /// The SDS gradient of `rendered`, seen from `view`, judged relative to the
    /// conditioned `input`. `progress` in [0, 1] anneals the timestep; `seed` makes the
    /// noise reproducible.
    fn sds(
        &mut self,
        rendered: &Image,
        view: ViewAngles,
        input: InputKey,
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

/// A candle error's message, without the backtrace candle appends to it when
/// RUST_BACKTRACE is set: the message is for the user, and the command's own error
/// reporting gives the backtrace where one is asked for.
#[cfg(feature = "zero123")]
pub(crate) fn candle_message(e: candle_core::Error) -> String {
    match e {
        candle_core::Error::WithBacktrace { inner, .. } => inner.to_string(),
        e => e.to_string(),
    }
}

/// A candle error as a [`PriorError::Run`].
#[cfg(feature = "zero123")]
pub(crate) fn run_err(e: candle_core::Error) -> PriorError {
    PriorError::Run(candle_message(e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_cameras_and_the_nearest_view() {
        let reference = ViewAngles {
            azimuth_deg: 0.0,
            elevation_deg: 0.0,
            radius: 2.0,
        };
        let view = ViewAngles {
            azimuth_deg: -170.0,
            elevation_deg: 20.0,
            radius: 2.0,
        };
        let anchor = ViewAngles {
            azimuth_deg: 210.0,
            elevation_deg: -10.0,
            radius: 2.0,
        };
        let r = view.relative_to(&reference);
        assert_eq!(
            (r.d_polar_deg, r.d_azimuth_deg, r.d_radius),
            (-20.0, -170.0, 0.0)
        );
        // Across the ±180° seam: 210° is −150°, 20° away in azimuth.
        let a = view.relative_to(&anchor);
        assert!((a.d_azimuth_deg - -20.0).abs() < 1e-4 && (a.d_polar_deg - -30.0).abs() < 1e-4);
        assert!(view.angle_to(&anchor) < view.angle_to(&reference));
        assert!((reference.angle_to(&reference)).abs() < 1e-3);
        assert_eq!(wrap_degrees(540.0), 180.0);
        assert_eq!(wrap_degrees(-190.0), 170.0);
    }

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
