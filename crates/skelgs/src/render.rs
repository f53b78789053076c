//! `skelgs render`: one image of a Gaussian scene, and optionally the gradients of a
//! weighted sum of it (the check that the fixtures and research extensions need).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use glam::Vec3;
use skelgs_core::image_io;
use skelgs_core::tensors::{self, NamedTensor, TensorFile};
use skelgs_render::{Gradients, Rasterizer};

use crate::scene_args::{parse_triple, SceneArgs};

#[derive(Args, Debug)]
pub struct RenderArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    /// Background colour `R,G,B` in [0, 1].
    #[arg(long, value_name = "R,G,B", default_value = "1,1,1", value_parser = parse_triple)]
    pub background: Vec3,
    /// Output PNG.
    #[arg(long, value_name = "OUT.png")]
    pub out: PathBuf,
    /// Write RGBA (alpha = 1 − transmittance) instead of RGB.
    #[arg(long)]
    pub rgba: bool,
    /// Safetensors with `w_image` [H,W,3] and `w_alpha` [H,W]: the loss
    /// `sum(image * w_image) + sum(alpha * w_alpha)` is differentiated (other tensors are ignored).
    #[arg(long, value_name = "W.safetensors", requires = "grads_out")]
    pub loss_weights: Option<PathBuf>,
    /// Where to write the gradients (`grad_means`, `grad_quats`, `grad_log_scales`,
    /// `grad_opacity_logits`, `grad_sh`), the `image`, `alpha` and the 2D projection.
    #[arg(long, value_name = "G.safetensors", requires = "loss_weights")]
    pub grads_out: Option<PathBuf>,
}

pub fn run(args: &RenderArgs) -> Result<()> {
    let g = args.scene.gaussians()?;
    let cam = args.scene.camera.camera(0.0)?;
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut r = Rasterizer::new();
    r.forward(&g, &cam, args.background);
    let alpha = args.rgba.then_some(r.frame.alpha.as_slice());
    image_io::save_png(&args.out, cam.width, cam.height, &r.frame.image, alpha)?;
    tracing::info!(
        "rendered {} Gaussians ({} tile intersections) at {w}x{h} to {}",
        g.len(),
        r.bins.intersections(),
        args.out.display()
    );

    if let (Some(weights), Some(out)) = (&args.loss_weights, &args.grads_out) {
        let file = TensorFile::open(weights)?;
        let w_image = file.f32("w_image", &[h, w, 3]).context("loss weights")?;
        let w_alpha = file.f32("w_alpha", &[h, w]).context("loss weights")?;
        let mut grads = Gradients::zeros_like(&g);
        r.backward(&g, &w_image, &w_alpha, &mut grads);
        let n = g.len();
        let k = g.sh_coeffs();
        let p = &r.projected;
        tensors::write(
            out,
            &[
                NamedTensor::f32("grad_means", &[n, 3], &grads.means),
                NamedTensor::f32("grad_quats", &[n, 4], &grads.quats),
                NamedTensor::f32("grad_log_scales", &[n, 3], &grads.log_scales),
                NamedTensor::f32("grad_opacity_logits", &[n], &grads.opacity_logits),
                NamedTensor::f32("grad_sh", &[n, k, 3], &grads.sh),
                NamedTensor::f32("image", &[h, w, 3], &r.frame.image),
                NamedTensor::f32("alpha", &[h, w], &r.frame.alpha),
                NamedTensor::f32("means2d", &[n, 2], &p.means2d),
                NamedTensor::f32("conics", &[n, 3], &p.conics),
                NamedTensor::f32("depths", &[n], &p.depths),
                NamedTensor::i32("radii", &[n, 2], &p.radii),
            ],
        )?;
        tracing::info!("wrote gradients to {}", out.display());
    }
    Ok(())
}
