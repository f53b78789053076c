//! Zero-1-to-3 (zero123-xl) in candle: a diffusers-layout folder loaded from disk (both
//! published layouts: `clip_camera_projection/` with `proj.*`, and `cc_projection/` with
//! `projection.*`; safetensors, fp16 variants or `.bin` pickles), conditioning (CLIP
//! image embedding, camera embedding, the input view's VAE latent), classifier-free
//! guidance, SDS with its gradient back to the rendered image, and DDIM sampling.
//!
//! Conventions (those of the reference implementation, checked by the fixtures):
//! the VAE sees `2x − 1` and its encoder's *mean*; the UNet's 8 input channels are the
//! noisy latent (scaled by 0.18215) then the input view's latent (unscaled); the
//! unconditional branch zeroes both the projected embedding and the concat latent;
//! batches are `[cond, uncond]`.

pub(crate) mod config;
pub mod encoder;
pub(crate) mod load;
pub(crate) mod unet;
pub mod verify;

use candle_core::{Module, Var, D};
use candle_nn::Linear;
use candle_transformers::models::clip::vision_model::ClipVisionTransformer;
use candle_transformers::models::stable_diffusion::unet_2d::UNet2DConditionModel;
use candle_transformers::models::stable_diffusion::vae::AutoEncoderKL;

pub use candle_core::{DType, Device, Tensor};
pub use config::{ClipConfig, Layout};
pub use encoder::VaeEncoder;
pub use load::clip_vision;

use crate::{run_err, Image, PriorError, RelativeCamera, SdsGradient};

/// SD 1.x's latent scale.
pub const LATENT_SCALE: f64 = 0.18215;
/// CLIP's input normalisation, digit for digit as published.
#[allow(clippy::excessive_precision)]
pub const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
#[allow(clippy::excessive_precision)]
pub const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_58, 0.275_777_11];

/// A loaded zero123 model.
pub struct Zero123 {
    pub device: Device,
    /// The weights' and activations' precision: f32 on the CPU, f16 on CUDA by default.
    pub dtype: DType,
    pub layout: Layout,
    /// Side of the VAE's input image and of the latent.
    pub image_size: usize,
    pub latent_size: usize,
    /// Side of CLIP's input.
    pub clip_size: usize,
    /// `ᾱ_t` for t = 0…T−1 (float64 recomputation of the scheduler's table).
    pub alphas_cumprod: Vec<f64>,
    /// DDIM's `steps_offset` (1 for zero123).
    pub steps_offset: usize,
    clip: ClipVisionTransformer,
    visual_projection: Linear,
    projection: Linear,
    unet: UnetModel,
    /// The VAE encoder to the latent mean (ours, for its input-only backward).
    encoder: VaeEncoder,
    /// candle's VAE, for its decoder.
    vae: AutoEncoderKL,
}

/// How the VAE encoder's backward (the SDS gradient's path to the image) is computed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EncoderBackward {
    /// Input gradients only, through the frozen weights (CPU; elsewhere as `Autograd`).
    InputOnly,
    /// candle's autograd, which also computes every kernel's gradient.
    Autograd,
}

/// Which UNet runs the noise prediction.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UnetKernels {
    /// Ours (`unet.rs`): our CPU convolutions and fused GroupNorm + SiLU, the one-token
    /// cross-attention without its softmax.
    Ours,
    /// candle-transformers' `UNet2DConditionModel`.
    Candle,
}

/// A loaded UNet of either kind.
enum UnetModel {
    Ours(unet::Unet),
    Candle(UNet2DConditionModel),
}

impl UnetModel {
    fn forward(&self, x: &Tensor, t: f64, context: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            UnetModel::Ours(u) => u.forward(x, t, context),
            UnetModel::Candle(u) => u.forward(x, t, context),
        }
    }
}

/// How a model is loaded.
#[derive(Clone, Copy, Debug)]
pub struct LoadOptions {
    /// The weights' and activations' precision (F32, F16 or BF16).
    pub dtype: DType,
    pub encoder_backward: EncoderBackward,
    pub unet: UnetKernels,
}

impl LoadOptions {
    /// f32 on the CPU, f16 on CUDA; the input-only encoder backward.
    pub fn for_device(device: &Device) -> LoadOptions {
        LoadOptions {
            dtype: if device.is_cuda() {
                DType::F16
            } else {
                DType::F32
            },
            encoder_backward: EncoderBackward::InputOnly,
            // candle's on CUDA (ours would run candle's kernels there anyway).
            unet: if device.is_cuda() {
                UnetKernels::Candle
            } else {
                UnetKernels::Ours
            },
        }
    }
}

/// The conditioning of one input view: its CLIP embedding and its VAE latent.
#[derive(Clone)]
pub struct Conditioning {
    /// `[1, P]`.
    pub image_embeds: Tensor,
    /// `[1, 4, h, w]`, unscaled.
    pub latent: Tensor,
}

/// Everything one SDS evaluation computes.
pub struct SdsParts {
    pub latent: Tensor,
    pub latent_noisy: Tensor,
    pub eps_cond: Tensor,
    pub eps_uncond: Tensor,
    pub eps_cfg: Tensor,
    pub w: f64,
    pub grad_latent: Tensor,
    pub loss: f64,
    pub grad_image: Tensor,
}

impl Zero123 {
    /// Loads the model in `folder` on `device` with [`LoadOptions::for_device`].
    pub fn load(folder: &std::path::Path, device: &Device) -> Result<Zero123, PriorError> {
        load::load(folder, device, LoadOptions::for_device(device))
    }

    /// Loads the model in `folder` on `device` with `options`.
    pub fn load_with(
        folder: &std::path::Path,
        device: &Device,
        options: LoadOptions,
    ) -> Result<Zero123, PriorError> {
        load::load(folder, device, options)
    }

    /// `x` on the model's device in its precision (inputs arrive as f32).
    fn input(&self, x: &Tensor) -> Result<Tensor, PriorError> {
        x.to_device(&self.device)
            .and_then(|x| x.to_dtype(self.dtype))
            .map_err(run_err)
    }

    /// zero123-xl's full shapes with random weights, in f32: for timing without the real
    /// weights.
    pub fn full_size_random(
        device: &Device,
        encoder_backward: EncoderBackward,
        unet: UnetKernels,
    ) -> Result<Zero123, PriorError> {
        load::zero123_xl_random(device, encoder_backward, unet)
    }

    /// CLIP pixel values `[1, 3, S, S]` of an 8-bit HWC RGB image: Pillow's bicubic resize
    /// to S when the size differs (as CLIP's image processor), then `/255` and the CLIP
    /// mean and std.
    pub fn clip_pixels(
        &self,
        rgb_u8: &[u8],
        width: usize,
        height: usize,
    ) -> Result<Tensor, PriorError> {
        let s = self.clip_size;
        let resized = if (width, height) == (s, s) {
            rgb_u8.to_vec()
        } else {
            crate::pil::resize_bicubic_u8(rgb_u8, width, height, 3, s, s)
        };
        let mut planar = vec![0f32; 3 * s * s];
        for (i, px) in resized.chunks_exact(3).enumerate() {
            for c in 0..3 {
                planar[c * s * s + i] = (px[c] as f32 / 255.0 - CLIP_MEAN[c]) / CLIP_STD[c];
            }
        }
        let t = Tensor::from_vec(planar, (1, 3, s, s), &self.device).map_err(run_err)?;
        self.input(&t)
    }

    /// CLIP's pooled output (post-layernorm CLS) and the image embedding (its projection,
    /// not normalised).
    pub fn clip_embed(&self, pixels: &Tensor) -> Result<(Tensor, Tensor), PriorError> {
        let pooled = self.clip.forward(pixels).map_err(run_err)?;
        let embeds = self.visual_projection.forward(&pooled).map_err(run_err)?;
        Ok((pooled, embeds))
    }

    /// The camera embeddings `[B, 1, 4]`.
    pub fn camera_tensor(&self, cameras: &[RelativeCamera]) -> Result<Tensor, PriorError> {
        let v: Vec<f32> = cameras.iter().flat_map(|c| c.embedding()).collect();
        let t = Tensor::from_vec(v, (cameras.len(), 1, 4), &self.device).map_err(run_err)?;
        self.input(&t)
    }

    /// The projected conditioning `[B, 1, P]`: `proj(concat(embeds, camera))`, embedding
    /// first.
    pub fn project(
        &self,
        image_embeds: &Tensor,
        cameras: &[RelativeCamera],
    ) -> Result<Tensor, PriorError> {
        let b = cameras.len();
        let t = self.camera_tensor(cameras)?;
        let image_embeds = &self.input(image_embeds)?;
        let f = || -> candle_core::Result<Tensor> {
            let e = image_embeds.unsqueeze(1)?.repeat((b, 1, 1))?;
            let input = Tensor::cat(&[&e, &t], D::Minus1)?;
            self.projection.forward(&input)
        };
        f().map_err(run_err)
    }

    /// The VAE encoder's mean of images `[B, 3, H, W]` in [0, 1] (unscaled).
    pub fn encode_mean(&self, image: &Tensor) -> Result<Tensor, PriorError> {
        // A tracked input (the SDS path) already has the model's precision.
        let image = &if image.dtype() == self.dtype {
            image.clone()
        } else {
            self.input(image)?
        };
        let f = || -> candle_core::Result<Tensor> {
            let x = ((image * 2.0)? - 1.0)?;
            self.encoder.forward(&x)
        };
        f().map_err(run_err)
    }

    /// The raw decoder output (≈ [−1, 1]) of scaled latents.
    pub fn decode_raw(&self, latent_scaled: &Tensor) -> Result<Tensor, PriorError> {
        let z = (self.input(latent_scaled)? / LATENT_SCALE).map_err(run_err)?;
        self.vae.decode(&z).map_err(run_err)
    }

    /// The UNet's noise predictions (conditional, unconditional) for a noisy latent
    /// `[1, 4, h, w]` at timestep `t`.
    pub fn eps(
        &self,
        latent_noisy: &Tensor,
        cond: &Conditioning,
        projected: &Tensor,
        t: usize,
    ) -> Result<(Tensor, Tensor), PriorError> {
        let (latent_noisy, projected) = (&self.input(latent_noisy)?, &self.input(projected)?);
        let cond_latent = self.input(&cond.latent)?;
        let f = || -> candle_core::Result<(Tensor, Tensor)> {
            let zeros = cond_latent.zeros_like()?;
            let sample = Tensor::cat(
                &[
                    &Tensor::cat(&[latent_noisy, &cond_latent], 1)?,
                    &Tensor::cat(&[latent_noisy, &zeros], 1)?,
                ],
                0,
            )?;
            let ehs = Tensor::cat(&[projected, &projected.zeros_like()?], 0)?;
            let eps = self.unet.forward(&sample, t as f64, &ehs)?;
            Ok((eps.narrow(0, 0, 1)?, eps.narrow(0, 1, 1)?))
        };
        f().map_err(run_err)
    }

    /// The conditioning of an input view: the 8-bit image for CLIP and the [0, 1] image
    /// at the VAE's size for the latent.
    pub fn condition(
        &self,
        clip_pixels: &Tensor,
        vae_image: &Tensor,
    ) -> Result<Conditioning, PriorError> {
        Ok(Conditioning {
            image_embeds: self.clip_embed(clip_pixels)?.1,
            latent: self.encode_mean(vae_image)?,
        })
    }

    /// The conditioning of an 8-bit HWC RGB input view of any size: CLIP's pixels from
    /// it (see [`Zero123::clip_pixels`]) and the VAE latent of its Pillow-bicubic resize
    /// to the model's image size.
    pub fn condition_rgb8(
        &self,
        rgb_u8: &[u8],
        width: usize,
        height: usize,
    ) -> Result<Conditioning, PriorError> {
        let s = self.image_size;
        let small = crate::pil::resize_bicubic_u8(rgb_u8, width, height, 3, s, s);
        let mut planar = vec![0f32; 3 * s * s];
        for (i, px) in small.chunks_exact(3).enumerate() {
            for c in 0..3 {
                planar[c * s * s + i] = px[c] as f32 / 255.0;
            }
        }
        let image = Tensor::from_vec(planar, (1, 3, s, s), &self.device).map_err(run_err)?;
        self.condition(&self.clip_pixels(rgb_u8, width, height)?, &image)
    }

    /// One SDS evaluation (DreamGaussian's recipe) of `rendered` `[1, 3, H, W]` in [0, 1]
    /// at timestep `t` with `noise`, guidance scale `guidance`. The gradient reaches the
    /// image through the VAE encoder only (none through the UNet).
    #[allow(clippy::too_many_arguments)]
    pub fn sds_parts(
        &self,
        rendered: &Tensor,
        cond: &Conditioning,
        camera: RelativeCamera,
        t: usize,
        noise: &Tensor,
        guidance: f64,
    ) -> Result<SdsParts, PriorError> {
        let projected = self.project(&cond.image_embeds, &[camera])?;
        let image = Var::from_tensor(&self.input(rendered)?).map_err(run_err)?;
        let noise = &self.input(noise)?;
        let latent = (self.encode_mean(image.as_tensor())? * LATENT_SCALE).map_err(run_err)?;
        let a = self.alphas_cumprod[t] as f32 as f64;
        let f = || -> candle_core::Result<Tensor> {
            (latent.detach() * a.sqrt())? + (noise * (1.0 - a).sqrt())?
        };
        let latent_noisy = f().map_err(run_err)?;
        let (eps_cond, eps_uncond) = self.eps(&latent_noisy, cond, &projected, t)?;
        let w = 1.0 - a;
        let g = || -> candle_core::Result<(Tensor, Tensor, Tensor, f64)> {
            let eps_cfg = (&eps_uncond + ((&eps_cond - &eps_uncond)? * guidance)?)?;
            let grad_latent = ((&eps_cfg - noise)? * w)?;
            let loss = grad_latent
                .to_dtype(DType::F64)?
                .sqr()?
                .sum_all()?
                .to_scalar::<f64>()?
                * 0.5;
            // d loss / d latent is grad_latent: back-propagate it through the encoder.
            let surrogate = (&latent * &grad_latent)?.sum_all()?;
            let grads = surrogate.backward()?;
            let grad_image = grads
                .get(image.as_tensor())
                .cloned()
                .unwrap_or(rendered.zeros_like()?);
            Ok((eps_cfg, grad_latent, grad_image, loss))
        };
        let (eps_cfg, grad_latent, grad_image, loss) = g().map_err(run_err)?;
        Ok(SdsParts {
            latent: latent.detach(),
            latent_noisy,
            eps_cond,
            eps_uncond,
            eps_cfg,
            w,
            grad_latent,
            loss,
            grad_image,
        })
    }

    /// DDIM (eta 0) timesteps for `steps` steps: `[(t, ᾱ_t, ᾱ_prev)]`.
    pub fn ddim_schedule(&self, steps: usize) -> Vec<(usize, f64, f64)> {
        let n = self.alphas_cumprod.len();
        let ratio = n / steps.max(1);
        (0..steps)
            .rev()
            .map(|s| {
                let t = s * ratio + self.steps_offset;
                let prev = t as i64 - ratio as i64;
                // set_alpha_to_one = false: the last step's previous ᾱ is ᾱ_0.
                let a_prev = if prev >= 0 {
                    self.alphas_cumprod[prev as usize]
                } else {
                    self.alphas_cumprod[0]
                };
                (t, self.alphas_cumprod[t], a_prev)
            })
            .collect()
    }

    /// DDIM sampling of the view at `camera` from `noise` `[1, 4, h, w]`: returns the
    /// trajectory (initial latent, then after each step) and the guided ε of each step.
    pub fn ddim(
        &self,
        cond: &Conditioning,
        camera: RelativeCamera,
        noise: &Tensor,
        steps: usize,
        guidance: f64,
    ) -> Result<(Vec<Tensor>, Vec<Tensor>), PriorError> {
        let projected = self.project(&cond.image_embeds, &[camera])?;
        let mut x = self.input(noise)?;
        let (mut trajectory, mut eps_rows) = (vec![x.clone()], Vec::new());
        for (t, a, a_prev) in self.ddim_schedule(steps) {
            let (a, a_prev) = (a as f32 as f64, a_prev as f32 as f64);
            let (ec, eu) = self.eps(&x, cond, &projected, t)?;
            let f = || -> candle_core::Result<(Tensor, Tensor)> {
                let eps = (&eu + ((&ec - &eu)? * guidance)?)?;
                let x0 = ((&x - (&eps * (1.0 - a).sqrt())?)? / a.sqrt())?;
                let next = ((x0 * a_prev.sqrt())? + (&eps * (1.0 - a_prev).sqrt())?)?;
                Ok((next, eps))
            };
            let (next, eps) = f().map_err(run_err)?;
            x = next;
            trajectory.push(x.clone());
            eps_rows.push(eps);
        }
        Ok((trajectory, eps_rows))
    }

    /// A novel view: DDIM from seeded noise, decoded to an image in [0, 1].
    pub fn novel_view(
        &self,
        cond: &Conditioning,
        camera: RelativeCamera,
        steps: usize,
        guidance: f64,
        seed: u64,
    ) -> Result<Image, PriorError> {
        let noise = seeded_normal(
            seed,
            &[1, 4, self.latent_size, self.latent_size],
            &self.device,
        )?;
        let (trajectory, _) = self.ddim(cond, camera, &noise, steps, guidance)?;
        let raw = self.decode_raw(trajectory.last().expect("steps + 1 rows"))?;
        let f = || -> candle_core::Result<Vec<f32>> {
            ((raw.to_dtype(DType::F32)? / 2.0)? + 0.5)?
                .clamp(0f32, 1f32)?
                .flatten_all()?
                .to_vec1::<f32>()
        };
        Ok(Image {
            width: self.image_size,
            height: self.image_size,
            data: f().map_err(run_err)?,
        })
    }
}

/// `x` clamped to [0, 1].
pub fn clamp01(x: &Tensor) -> Result<Tensor, PriorError> {
    x.clamp(0f32, 1f32).map_err(run_err)
}

/// The device named `cpu` or `cuda` (the latter in a build with the `cuda` feature).
pub fn device(name: &str) -> Result<Device, PriorError> {
    match name {
        "cpu" => Ok(Device::Cpu),
        #[cfg(feature = "cuda")]
        "cuda" => Device::new_cuda(0)
            .map_err(|e| PriorError::Run(format!("CUDA device 0: {}", crate::candle_message(e)))),
        #[cfg(not(feature = "cuda"))]
        "cuda" => Err(PriorError::Run(
            "this build has no CUDA support: build with --features cuda (needs the CUDA toolkit)"
                .into(),
        )),
        other => Err(PriorError::Run(format!(
            "unknown device \"{other}\" (cpu or cuda)"
        ))),
    }
}

/// Standard normal noise from a seed (Box–Muller over a PCG stream), so runs repeat.
pub fn seeded_normal(seed: u64, shape: &[usize], device: &Device) -> Result<Tensor, PriorError> {
    let n: usize = shape.iter().product();
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let mut uniform = || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    };
    let v: Vec<f32> = (0..n)
        .map(|_| {
            let (u1, u2) = (uniform(), uniform());
            ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
        })
        .collect();
    Tensor::from_vec(v, shape, device).map_err(run_err)
}

/// The model as a [`crate::Guidance`]: conditioned on each input view the fit asks for
/// (a frame's reference and anchors: STAG4D judges an SDS view relative to the nearest),
/// timestep annealed from 0.98 to 0.02 of the schedule with progress (DreamGaussian),
/// guidance scale 5.
pub struct Zero123Guidance {
    pub model: Zero123,
    /// The conditioned input views and where they look from.
    pub inputs: std::collections::HashMap<crate::InputKey, (crate::ViewAngles, Conditioning)>,
    pub guidance_scale: f64,
    pub t_range: (f32, f32),
}

impl Zero123Guidance {
    /// DreamGaussian's settings: guidance scale 5, t in [0.02, 0.98].
    pub fn new(model: Zero123) -> Zero123Guidance {
        Zero123Guidance {
            model,
            inputs: Default::default(),
            guidance_scale: 5.0,
            t_range: (0.02, 0.98),
        }
    }
}

impl crate::Guidance for Zero123Guidance {
    fn image_size(&self) -> usize {
        self.model.image_size
    }

    fn is_conditioned(&self, input: crate::InputKey) -> bool {
        self.inputs.contains_key(&input)
    }

    fn condition(
        &mut self,
        input: crate::InputKey,
        angles: crate::ViewAngles,
        rgb_u8: &[u8],
        width: usize,
        height: usize,
    ) -> Result<(), PriorError> {
        if rgb_u8.len() != 3 * width * height {
            return Err(PriorError::Run(format!(
                "input view {} of frame {}: {} bytes for a {width}x{height} RGB image",
                input.view,
                input.frame,
                rgb_u8.len()
            )));
        }
        let cond = self.model.condition_rgb8(rgb_u8, width, height)?;
        self.inputs.insert(input, (angles, cond));
        Ok(())
    }

    fn sds(
        &mut self,
        rendered: &Image,
        view: crate::ViewAngles,
        input: crate::InputKey,
        progress: f32,
        seed: u64,
    ) -> Result<SdsGradient, PriorError> {
        let m = &self.model;
        let (from, cond) = self.inputs.get(&input).ok_or_else(|| {
            PriorError::Run(format!(
                "input view {} of frame {} was not conditioned on",
                input.view, input.frame
            ))
        })?;
        let camera = view.relative_to(from);
        if (rendered.width, rendered.height) != (m.image_size, m.image_size) {
            return Err(PriorError::Run(format!(
                "the rendered view is {}x{}, the model takes {}x{}",
                rendered.width, rendered.height, m.image_size, m.image_size
            )));
        }
        let (lo, hi) = self.t_range;
        let frac = hi - (hi - lo) * progress.clamp(0.0, 1.0);
        let t = ((frac * m.alphas_cumprod.len() as f32) as usize).min(m.alphas_cumprod.len() - 1);
        let image = Tensor::from_vec(
            rendered.data.clone(),
            (1, 3, rendered.height, rendered.width),
            &m.device,
        )
        .map_err(run_err)?;
        let noise = seeded_normal(seed, &[1, 4, m.latent_size, m.latent_size], &m.device)?;
        let parts = m.sds_parts(&image, cond, camera, t, &noise, self.guidance_scale)?;
        Ok(SdsGradient {
            image: parts
                .grad_image
                .to_dtype(DType::F32)
                .and_then(|g| g.flatten_all())
                .and_then(|g| g.to_vec1::<f32>())
                .map_err(run_err)?,
            loss: parts.loss,
            timestep: t,
        })
    }
}
