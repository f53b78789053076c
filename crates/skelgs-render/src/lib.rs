//! A differentiable tile-based CPU rasterizer for 3D Gaussians.
//!
//! The forward is three passes, each in its own module:
//! [`project`] (EWA projection, conics, opacity-aware extents, SH colour),
//! [`tiles`] (16×16 binning and per-tile depth order) and [`composite`] (front-to-back
//! compositing with the rule of `docs/formats.md`). The backward runs them in reverse and
//! returns gradients with respect to the raw stored parameters. [`reference`] holds the
//! slow, obvious float64 version of the same maths, used by tests and benchmarks only.

// `!(x > y)` is deliberate in the culling tests: it is true for NaN, which must be culled.
#![allow(clippy::neg_cmp_op_on_partial_ord)]
// The small dense maths reads best with explicit indices, as in the formulas.
#![allow(clippy::needless_range_loop)]

pub mod composite;
pub mod ellipse;
pub mod f32x8;
pub mod loss;
pub mod project;
pub mod reference;
pub mod sh;
pub mod ssim;
pub mod tiles;

use glam::Vec3;
use skelgs_core::{Camera, Gaussians};

pub use composite::Rendered;
pub use project::Projected;
pub use tiles::TileBins;

/// Gradients with respect to the raw parameters of a [`Gaussians`] (same layouts), plus
/// the accumulated screen-space gradient norm `Σ_views |dL/dmean2d|` that densification uses.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Gradients {
    pub means: Vec<f32>,
    pub quats: Vec<f32>,
    pub log_scales: Vec<f32>,
    pub opacity_logits: Vec<f32>,
    pub sh: Vec<f32>,
    /// `[N]` sum over the views of the pixel-space norm of dL/dmean2d.
    pub means2d_abs: Vec<f32>,
}

impl Gradients {
    /// Zeroed gradients for `g`.
    pub fn zeros_like(g: &Gaussians) -> Gradients {
        let mut grads = Gradients::default();
        grads.reset(g);
        grads
    }

    /// Resizes to `g` and sets every entry to zero, keeping the allocations.
    pub fn reset(&mut self, g: &Gaussians) {
        let n = g.len();
        for (v, len) in [
            (&mut self.means, 3 * n),
            (&mut self.quats, 4 * n),
            (&mut self.log_scales, 3 * n),
            (&mut self.opacity_logits, n),
            (&mut self.sh, 3 * g.sh_coeffs() * n),
            (&mut self.means2d_abs, n),
        ] {
            v.clear();
            v.resize(len, 0.0);
        }
    }

    /// Adds `other` into `self` (same shapes).
    pub fn add(&mut self, other: &Gradients) {
        for (a, b) in [
            (&mut self.means, &other.means),
            (&mut self.quats, &other.quats),
            (&mut self.log_scales, &other.log_scales),
            (&mut self.opacity_logits, &other.opacity_logits),
            (&mut self.sh, &other.sh),
            (&mut self.means2d_abs, &other.means2d_abs),
        ] {
            assert_eq!(a.len(), b.len(), "gradient shapes differ");
            a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
        }
    }
}

/// One view's rasterizer: the forward output and every buffer the backward needs, reused
/// across calls so that a training loop allocates nothing per step.
#[derive(Clone, Debug, Default)]
pub struct Rasterizer {
    pub projected: Projected,
    pub bins: TileBins,
    pub rendered: Rendered,
    camera: Option<Camera>,
    background: Vec3,
    pair_grads: Vec<f32>,
    screen_grads: Vec<f32>,
}

impl Rasterizer {
    pub fn new() -> Rasterizer {
        Rasterizer::default()
    }

    /// Renders `g` from `camera` over `background`; the result is in `self.rendered`
    /// (`image` `[H,W,3]`, `alpha` `[H,W]`) and the per-Gaussian 2D quantities in
    /// `self.projected`.
    pub fn forward(&mut self, g: &Gaussians, camera: &Camera, background: Vec3) -> &Rendered {
        project::project(g, camera, &mut self.projected);
        self.bins
            .build(&self.projected, camera.width, camera.height);
        let (w, h) = (camera.width as usize, camera.height as usize);
        composite::forward(
            &self.bins,
            &self.projected,
            w,
            h,
            background,
            &mut self.rendered,
        );
        self.camera = Some(camera.clone());
        self.background = background;
        &self.rendered
    }

    /// Back-propagates `d_image` (`[H,W,3]`) and `d_alpha` (`[H,W]`) of the last forward
    /// to the raw parameters of `g` (the same Gaussians), adding into `grads`.
    pub fn backward(
        &mut self,
        g: &Gaussians,
        d_image: &[f32],
        d_alpha: &[f32],
        grads: &mut Gradients,
    ) {
        let camera = self
            .camera
            .as_ref()
            .expect("Rasterizer::backward called before forward");
        let (w, h) = (camera.width as usize, camera.height as usize);
        assert_eq!(
            g.len(),
            self.projected.len(),
            "backward got other Gaussians than forward"
        );
        assert_eq!(d_image.len(), 3 * w * h, "d_image must be [H,W,3]");
        assert_eq!(d_alpha.len(), w * h, "d_alpha must be [H,W]");
        if grads.opacity_logits.len() != g.len() {
            grads.reset(g);
        }
        composite::backward(
            &self.bins,
            &self.projected,
            w,
            h,
            self.background,
            &self.rendered,
            d_image,
            d_alpha,
            &mut self.pair_grads,
        );
        composite::reduce_pairs(
            &self.bins,
            &self.pair_grads,
            g.len(),
            &mut self.screen_grads,
        );
        project::project_backward(g, camera, &self.projected, &self.screen_grads, grads);
    }

    /// Per-Gaussian screen-space gradients of the last backward, `[N, 9]`:
    /// `dmean2d (2), dconic (3), dcolour (3), dopacity (1)`.
    pub fn screen_gradients(&self) -> &[f32] {
        &self.screen_grads
    }
}
