//! Score distillation in every stage (paper supplementary: the static and the dynamic
//! stages are guided by multi-view SDS). Each step renders `views_per_step` random views
//! around the reference camera (any azimuth, elevation within a range of the
//! reference's, Zero-1-to-3's field of view and radius), asks the prior for their
//! gradient relative to the nearest input view of the step's frame (its reference or an
//! anchor, as STAG4D), and sends it, times λ_sds, back through the rasterizer. The prior
//! is conditioned on an input view the first time one is needed.

use std::sync::Arc;

use glam::Vec3;
use rand_pcg::Pcg64Mcg;
use skelgs_core::dataset::{DatasetInfo, Target};
use skelgs_core::{Camera, Gaussians, Role};
use skelgs_prior::{Guidance, InputKey, ViewAngles};
use skelgs_render::{Gradients, Rasterizer};

use crate::config::PriorConfig;
use crate::loss::LossBuffers;
use crate::targets::TargetCache;
use crate::FitError;

/// Where a camera looks from, as the prior's angles.
pub fn view_angles(camera: &Camera) -> ViewAngles {
    let o = camera.orbit_of_centre();
    ViewAngles {
        azimuth_deg: o.azimuth_deg,
        elevation_deg: o.elevation_deg,
        radius: o.radius,
    }
}

/// The input views of every frame of a dataset: the reference, then the anchors, as
/// (view index, where it looks from).
pub fn dataset_inputs(info: &DatasetInfo) -> Vec<(usize, ViewAngles)> {
    std::iter::once(info.reference())
        .chain(info.views_with_role(Role::Anchor))
        .map(|v| (v, view_angles(&info.views[v].camera)))
        .collect()
}

/// An SDS view: a random azimuth and an elevation within the configured range of the
/// reference view's, at the prior's image size, and where it looks from.
pub fn sds_view(
    rng: &mut impl rand::Rng,
    reference: &Camera,
    cfg: &PriorConfig,
    size: usize,
) -> (Camera, ViewAngles) {
    let r = cfg.elevation_range_deg;
    let ref_orbit = reference.orbit_of_centre();
    let d_az: f32 = rng.random_range(-180.0..180.0);
    let d_el: f32 = rng.random_range(-r..=r);
    let orbit = skelgs_core::camera::Orbit {
        azimuth_deg: ref_orbit.azimuth_deg + d_az,
        elevation_deg: (ref_orbit.elevation_deg + d_el).clamp(-89.0, 89.0),
        radius: cfg.radius,
    };
    let angles = ViewAngles {
        azimuth_deg: orbit.azimuth_deg,
        elevation_deg: orbit.elevation_deg,
        radius: orbit.radius,
    };
    let camera = Camera::orbit(orbit, size as u32, size as u32, cfg.fov_deg);
    (camera, angles)
}

/// The prior of a stage and what it needs to know of the step.
pub struct SdsStep<'a> {
    pub guidance: &'a mut dyn Guidance,
    pub config: &'a PriorConfig,
    pub frame: usize,
    /// The reference camera, about which SDS views are drawn.
    pub reference: &'a Camera,
    /// The frame's input views (see [`dataset_inputs`]).
    pub inputs: &'a [(usize, ViewAngles)],
    /// The stage's progress in [0, 1], which anneals the timestep.
    pub progress: f32,
    pub background: Vec3,
    /// The step's own stream: the SDS cameras and noise seeds.
    pub rng: Pcg64Mcg,
}

impl<'a> SdsStep<'a> {
    /// Step `step` of `steps` of a dynamic stage, at `frame`: SDS views about the
    /// dataset's reference camera, judged against the frame's input views (`inputs`,
    /// see [`dataset_inputs`]); None on the steps without SDS (`prior.dynamic_every`).
    pub(crate) fn dynamic(
        guidance: &'a mut dyn Guidance,
        config: &'a PriorConfig,
        info: &'a DatasetInfo,
        inputs: &'a [(usize, ViewAngles)],
        frame: usize,
        (step, steps): (u32, u32),
        rng: Pcg64Mcg,
    ) -> Option<SdsStep<'a>> {
        config.sds_on_dynamic_step(step).then(|| SdsStep {
            guidance,
            config,
            frame,
            reference: &info.views[info.reference()].camera,
            inputs,
            progress: step as f32 / steps.max(1) as f32,
            background: info.background,
            rng,
        })
    }

    /// [`SdsStep::add_views`] with the input views' images from the dataset.
    pub(crate) fn add_dataset_views(
        &mut self,
        targets: &mut TargetCache,
        raster: &mut Rasterizer,
        gaussians: &Gaussians,
        buf: &mut LossBuffers,
        grads: &mut Gradients,
    ) -> Result<f64, FitError> {
        let frame = self.frame;
        self.add_views(
            &mut |view| targets.get(view, frame),
            raster,
            gaussians,
            buf,
            grads,
        )
    }

    /// Renders the step's SDS views of `gaussians`, adds their gradient to `grads` and
    /// returns their weighted loss. `target_of(view)` gives an input view's image at the
    /// step's frame, for conditioning.
    pub(crate) fn add_views(
        &mut self,
        target_of: &mut dyn FnMut(usize) -> Result<Arc<Target>, FitError>,
        raster: &mut Rasterizer,
        gaussians: &Gaussians,
        buf: &mut LossBuffers,
        grads: &mut Gradients,
    ) -> Result<f64, FitError> {
        let p = self.config;
        let size = self.guidance.image_size();
        let n = size * size;
        let scale = p.lambda_sds / p.views_per_step.max(1) as f32;
        let mut loss = 0.0;
        for _ in 0..p.views_per_step {
            let (camera, angles) = sds_view(&mut self.rng, self.reference, p, size);
            let &(view, input_angles) = self
                .inputs
                .iter()
                .min_by(|a, b| angles.angle_to(&a.1).total_cmp(&angles.angle_to(&b.1)))
                .ok_or_else(|| FitError::Prior("no input view to condition on".into()))?;
            let input = InputKey {
                frame: self.frame,
                view,
            };
            if !self.guidance.is_conditioned(input) {
                let t = target_of(view)?;
                let rgb: Vec<u8> = t
                    .rgb
                    .iter()
                    .map(|&x| skelgs_core::image_io::to_u8(x))
                    .collect();
                self.guidance
                    .condition(
                        input,
                        input_angles,
                        &rgb,
                        t.width as usize,
                        t.height as usize,
                    )
                    .map_err(|e| FitError::Prior(e.to_string()))?;
            }
            let out = raster.forward(gaussians, &camera, self.background);
            // Interleaved [H, W, 3] ↔ the prior's planar [3, H, W].
            let mut planar = vec![0.0f32; 3 * n];
            for (i, px) in out.image.chunks_exact(3).enumerate() {
                for c in 0..3 {
                    planar[c * n + i] = px[c];
                }
            }
            let seed = rand::Rng::random::<u64>(&mut self.rng);
            let image = skelgs_prior::Image {
                width: size,
                height: size,
                data: planar,
            };
            let g = self
                .guidance
                .sds(&image, angles, input, self.progress, seed)
                .map_err(|e| FitError::Prior(e.to_string()))?;
            if g.image.len() != 3 * n {
                return Err(FitError::Prior(format!(
                    "the prior's gradient has {} values for a {size}x{size} RGB view",
                    g.image.len()
                )));
            }
            buf.d_image.clear();
            buf.d_image.resize(3 * n, 0.0);
            for i in 0..n {
                for c in 0..3 {
                    buf.d_image[3 * i + c] = scale * g.image[c * n + i];
                }
            }
            buf.d_alpha.clear();
            buf.d_alpha.resize(n, 0.0);
            raster.backward(gaussians, &buf.d_image, &buf.d_alpha, grads);
            loss += scale as f64 * g.loss;
        }
        Ok(loss)
    }
}
