//! `skelgs render`: one image of a Gaussian scene (an asset, a PLY or a generated one),
//! a turntable as GIF or MP4, and optionally the gradients of a weighted sum of the
//! image (the check that the fixtures and research extensions need).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use glam::Vec3;
use skelgs_core::canvas::Canvas;
use skelgs_core::tensors::{self, NamedTensor, TensorFile};
use skelgs_core::Dataset;
use skelgs_core::{image_io, io, Camera};
use skelgs_fit::asset::{Animator, Asset, Constraints};
use skelgs_render::{Gradients, Rasterizer};
use skelgs_rig::skeleton::Skeleton;

use crate::scene_args::SceneArgs;
use crate::values::{self, Interval};

/// Largest |loss weight| `--loss-weights` takes: the gradients sum weights over pixels
/// and Gaussians, and much larger ones overflow f32.
pub const MAX_LOSS_WEIGHT: f32 = 1e6;

#[derive(Args, Debug)]
pub struct RenderArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    /// Background colour `R,G,B`, each in [0, 1].
    #[arg(long, value_name = "R,G,B", default_value = "1,1,1", allow_hyphen_values = true,
          value_parser = values::triple(["R", "G", "B"], [Interval::closed(0.0, 1.0); 3]))]
    pub background: Vec3,
    /// Output: a PNG, or with `--turntable` a `.gif` or `.mp4` (MP4 needs ffmpeg).
    #[arg(long, value_name = "OUT.png|gif|mp4")]
    pub out: PathBuf,
    /// Render N views turning once around the object (starting at the orbit azimuth).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..=3600),
          conflicts_with_all = ["loss_weights", "camera"])]
    pub turntable: Option<u32>,
    /// Render the asset at this frame: its fitted pose (the canonical model if it does
    /// not move yet).
    #[arg(long, value_name = "T", requires = "asset", conflicts_with = "frames")]
    pub frame: Option<usize>,
    /// `all`: render every frame of the asset into `--out` (.gif or .mp4).
    #[arg(long, value_name = "all", requires = "asset", conflicts_with = "turntable",
          value_parser = clap::builder::PossibleValuesParser::new(["all"]))]
    pub frames: Option<String>,
    /// With `--frames all`: the dataset's reference video beside our render from its
    /// reference camera and from its first eval camera.
    #[arg(long, value_name = "DATASET", requires = "frames")]
    pub beside: Option<PathBuf>,
    /// Draw the asset's skeleton (joints and bones) over the render.
    #[arg(long, requires = "asset", conflicts_with = "rgba")]
    pub skeleton: bool,
    /// Frames per second of the turntable.
    #[arg(long, default_value_t = 24, value_parser = clap::value_parser!(u32).range(1..=120))]
    pub fps: u32,
    /// Write RGBA (alpha = 1 − transmittance) instead of RGB.
    #[arg(long)]
    pub rgba: bool,
    /// Safetensors with `w_image` [H,W,3] and `w_alpha` [H,W], finite and at most 1e6 in
    /// magnitude: the loss `sum(image * w_image) + sum(alpha * w_alpha)` is differentiated
    /// (other tensors are ignored).
    #[arg(long, value_name = "W.safetensors", requires = "grads_out")]
    pub loss_weights: Option<PathBuf>,
    /// Where to write the gradients (`grad_means`, `grad_quats`, `grad_log_scales`,
    /// `grad_opacity_logits`, `grad_sh`), the `image`, `alpha` and the 2D projection.
    #[arg(long, value_name = "G.safetensors", requires = "loss_weights")]
    pub grads_out: Option<PathBuf>,
}

/// The asset's skeleton when `--skeleton` asks for it (clap makes it need an asset).
fn skeleton(args: &RenderArgs, asset: Option<&Asset>) -> Result<Option<Skeleton>> {
    if !args.skeleton {
        return Ok(None);
    }
    let asset = asset.expect("clap requires an asset");
    match asset.skeleton()? {
        Some(s) => Ok(Some(s)),
        None => anyhow::bail!(
            "{} has no skeleton yet: run `skelgs rig {}` first",
            asset.dir.display(),
            asset.dir.display()
        ),
    }
}

/// The last render as RGB8, with the skeleton drawn over it when given.
fn picture(r: &Rasterizer, cam: &Camera, skeleton: Option<&Skeleton>) -> Vec<u8> {
    let rgb: Vec<u8> = r
        .rendered
        .image
        .iter()
        .map(|&v| image_io::to_u8(v))
        .collect();
    match skeleton {
        None => rgb,
        Some(s) => {
            let mut canvas = Canvas {
                width: cam.width,
                height: cam.height,
                pixels: rgb,
            };
            crate::overlay::draw_skeleton(&mut canvas, s, cam);
            canvas.pixels
        }
    }
}

/// The skeleton moved to `frame`.
fn posed_skeleton(skeleton: &Skeleton, animator: &Animator, frame: usize) -> Skeleton {
    Skeleton {
        positions: animator.joints_at(skeleton, frame),
        ..skeleton.clone()
    }
}

/// Every frame of the asset, from the orbit camera or beside the dataset's videos.
fn clip(args: &RenderArgs, asset: &Asset, skeleton: Option<&Skeleton>) -> Result<()> {
    let animator = asset.animator()?;
    let frames = asset.manifest.frames;
    let beside = args.beside.as_ref().map(|d| Dataset::open(d)).transpose()?;
    if let Some(ds) = &beside {
        let fitted = asset.manifest.source_frames();
        if ds.info.frames != fitted {
            anyhow::bail!(
                "--beside {}: the dataset has {} frames, the asset was fitted on {fitted}; give the dataset it was fitted to ({})",
                ds.dir.display(),
                ds.info.frames,
                asset.manifest.dataset.path
            );
        }
    }
    let mut r = Rasterizer::new();
    let mut out = Vec::with_capacity(frames);
    for t in 0..frames {
        let g = animator.gaussians_at(t);
        let posed = skeleton.map(|s| posed_skeleton(s, &animator, t));
        match &beside {
            None => {
                let cam = args.scene.camera.camera(0.0)?;
                r.forward(&g, &cam, args.background);
                out.push((cam.width, cam.height, picture(&r, &cam, posed.as_ref())));
            }
            Some(ds) => {
                let info = &ds.info;
                let reference = info.reference();
                let mut panels = Vec::new();
                let truth = ds.load(reference, t.min(info.frames - 1))?;
                let cam = &info.views[reference].camera;
                panels.push((
                    cam.width,
                    cam.height,
                    truth
                        .rgb
                        .iter()
                        .map(|&v| image_io::to_u8(v))
                        .collect::<Vec<u8>>(),
                ));
                let mut views = vec![reference];
                views.extend(
                    info.views_with_role(skelgs_core::Role::Eval)
                        .first()
                        .copied(),
                );
                for v in views {
                    let cam = &info.views[v].camera;
                    r.forward(&g, cam, info.background);
                    panels.push((cam.width, cam.height, picture(&r, cam, posed.as_ref())));
                }
                let (w, h) = (
                    panels.iter().map(|p| p.0).sum::<u32>(),
                    panels.iter().map(|p| p.1).max().unwrap_or(0),
                );
                let mut canvas = Canvas::new(w, h, [255, 255, 255]);
                let mut x = 0;
                for (pw, ph, px) in &panels {
                    canvas.blit(x, 0, *pw, *ph, px);
                    x += *pw as i64;
                }
                out.push((w, h, canvas.pixels));
            }
        }
    }
    crate::video::write_by_extension(&args.out, &out, args.fps)?;
    tracing::info!("wrote {frames} frames to {}", args.out.display());
    Ok(())
}

/// The output's format from its extension: refused before any work when it is not one
/// that `args` can write (a still is a PNG; a turntable or clip a GIF or MP4).
fn check_output(args: &RenderArgs) -> Result<()> {
    let ext = args
        .out
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let animated = args.turntable.is_some() || args.frames.is_some();
    let ok = match ext.as_deref() {
        Some("gif" | "mp4") => animated,
        Some("png") => !animated,
        _ => false,
    };
    if !ok {
        anyhow::bail!(
            "--out {}: {} written as {}",
            args.out.display(),
            if animated {
                "animations are"
            } else {
                "a still is"
            },
            if animated { ".gif or .mp4" } else { ".png" }
        );
    }
    Ok(())
}

pub fn run(args: &RenderArgs) -> Result<()> {
    check_output(args)?;
    // An asset is read once, whatever is drawn from it.
    let asset = args
        .scene
        .source
        .asset
        .as_ref()
        .map(|d| Asset::open(d))
        .transpose()?;
    if let Some(asset) = &asset {
        let c = asset.manifest.constraints;
        let line = Constraints::describe(c);
        match c {
            Some(Constraints::ReferenceOnly) => tracing::warn!("the asset's constraints: {line}"),
            _ => tracing::info!("the asset's constraints: {line}"),
        }
    }
    let skeleton = skeleton(args, asset.as_ref())?;
    if args.frames.is_some() {
        return clip(
            args,
            asset.as_ref().expect("clap requires an asset"),
            skeleton.as_ref(),
        );
    }
    let (g, skeleton) = match (&asset, args.frame) {
        (Some(asset), Some(t)) => {
            if t >= asset.manifest.frames {
                anyhow::bail!(
                    "--frame {t} is out of range: the asset has frames 0..{}",
                    asset.manifest.frames - 1
                );
            }
            let animator = asset.animator()?;
            let posed = skeleton.as_ref().map(|s| posed_skeleton(s, &animator, t));
            (animator.gaussians_at(t), posed)
        }
        (Some(asset), None) => (asset.canonical.clone(), skeleton),
        (None, _) => (args.scene.gaussians()?, skeleton),
    };
    if let Some(n) = args.turntable {
        return turntable(args, &g, n, skeleton.as_ref());
    }
    let cam = args.scene.camera.camera(0.0)?;
    let (w, h) = (cam.width as usize, cam.height as usize);
    // The loss weights are read before anything is written, so bad ones leave nothing.
    let weights = match &args.loss_weights {
        Some(path) => {
            let file = TensorFile::open(path)?;
            let w_image = file.f32("w_image", &[h, w, 3]).context("loss weights")?;
            let w_alpha = file.f32("w_alpha", &[h, w]).context("loss weights")?;
            for (name, values) in [("w_image", &w_image), ("w_alpha", &w_alpha)] {
                check_weights(path, name, values)?;
            }
            Some((w_image, w_alpha))
        }
        None => None,
    };
    let mut r = Rasterizer::new();
    r.forward(&g, &cam, args.background);
    // The gradients too come before anything is written: overflowed ones leave nothing.
    let grads = match &weights {
        Some((w_image, w_alpha)) => {
            let mut grads = Gradients::zeros_like(&g);
            r.backward(&g, w_image, w_alpha, &mut grads);
            check_gradients(&grads)?;
            Some(grads)
        }
        None => None,
    };
    if args.rgba {
        image_io::save_png(
            &args.out,
            cam.width,
            cam.height,
            &r.rendered.image,
            Some(&r.rendered.alpha),
        )?;
    } else {
        io::write_atomic(
            &args.out,
            &image_io::encode_png_rgb8(
                cam.width,
                cam.height,
                &picture(&r, &cam, skeleton.as_ref()),
            )?,
        )?;
    }
    tracing::info!(
        "rendered {} Gaussians ({} tile intersections) at {w}x{h} to {}",
        g.len(),
        r.bins.intersections(),
        args.out.display()
    );

    if let (Some(grads), Some(out)) = (&grads, &args.grads_out) {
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
                NamedTensor::f32("image", &[h, w, 3], &r.rendered.image),
                NamedTensor::f32("alpha", &[h, w], &r.rendered.alpha),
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

/// Refuses loss weights that are not finite or beyond [`MAX_LOSS_WEIGHT`], naming the
/// file, the tensor and the first bad element.
fn check_weights(path: &std::path::Path, name: &str, values: &[f32]) -> Result<()> {
    if let Some((i, v)) = values
        .iter()
        .enumerate()
        .find(|(_, v)| !(v.abs() <= MAX_LOSS_WEIGHT))
    {
        anyhow::bail!(
            "--loss-weights {}: {name}[{i}] = {v:e} is not a finite number of magnitude at most {MAX_LOSS_WEIGHT:e} (MAX_LOSS_WEIGHT)",
            path.display()
        );
    }
    Ok(())
}

/// Refuses to write gradients that overflowed (weights within bounds can still meet an
/// extreme scene), naming the first one.
fn check_gradients(grads: &Gradients) -> Result<()> {
    for (name, values) in [
        ("grad_means", &grads.means),
        ("grad_quats", &grads.quats),
        ("grad_log_scales", &grads.log_scales),
        ("grad_opacity_logits", &grads.opacity_logits),
        ("grad_sh", &grads.sh),
    ] {
        if let Some((i, v)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            anyhow::bail!(
                "the gradient {name}[{i}] is {v}: the loss overflowed f32 (give smaller --loss-weights); nothing was written"
            );
        }
    }
    Ok(())
}

/// Renders `n` views around the object and encodes them as a GIF or, with ffmpeg, an MP4.
fn turntable(
    args: &RenderArgs,
    g: &skelgs_core::Gaussians,
    n: u32,
    skeleton: Option<&Skeleton>,
) -> Result<()> {
    let mut r = Rasterizer::new();
    let mut frames = Vec::with_capacity(n as usize);
    for k in 0..n {
        let cam = args.scene.camera.camera(360.0 * k as f32 / n as f32)?;
        r.forward(g, &cam, args.background);
        frames.push((cam.width, cam.height, picture(&r, &cam, skeleton)));
    }
    crate::video::write_by_extension(&args.out, &frames, args.fps)?;
    tracing::info!("wrote a {n}-view turntable to {}", args.out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gradients_that_overflowed_are_named_not_written() {
        let mut grads = Gradients {
            means: vec![0.0; 6],
            quats: vec![0.0; 8],
            log_scales: vec![0.0; 6],
            opacity_logits: vec![0.0; 2],
            sh: vec![0.0; 6],
            means2d_abs: vec![0.0; 2],
        };
        assert!(check_gradients(&grads).is_ok());
        grads.log_scales[4] = f32::INFINITY;
        let e = check_gradients(&grads).unwrap_err().to_string();
        assert!(
            e.starts_with("the gradient grad_log_scales[4] is inf"),
            "{e}"
        );
        grads.log_scales[4] = 0.0;
        grads.sh[1] = f32::NAN;
        let e = check_gradients(&grads).unwrap_err().to_string();
        assert!(e.starts_with("the gradient grad_sh[1] is NaN"), "{e}");
    }
}
