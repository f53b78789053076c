//! Zero123++ (v1.1 and v1.2) in candle: six views of an object from one image, as a
//! 3 × 2 grid, with the maths of the official custom pipeline
//! (`SUDO-AI-3D/zero123plus`, `diffusers-support/pipeline.py`):
//!
//! - the input (RGBA composited on grey 127) goes through two CLIP image processors:
//!   one for the VAE, one for the CLIP vision tower;
//! - the VAE's latent is *sampled* (mean + σ·z) and left unscaled; with guidance, the
//!   latent of an all-zero image is the negative one, batch `[negative, input]`;
//! - the text embedding of the empty prompt plus the CLIP image embedding times the
//!   ramp `ramping_coefficients[i]` per token is the conditional context; the plain
//!   empty-prompt embedding is the unconditional one;
//! - every step runs the UNet twice: first on the reference latent noised to the step's
//!   σ with fresh noise (and scaled as a model input), storing each self-attention's
//!   input; then on the sample, each self-attention also attending to the stored
//!   tokens ([`Reference`]);
//! - v-prediction, classifier-free guidance, Euler-ancestral steps ([`scheduler`]);
//! - the latent is unscaled (`x/0.75 + 0.22`), divided by the VAE's scaling factor,
//!   decoded, and the image unscaled (`x/0.5·0.8`) before `x/2 + 0.5`.
//!
//! Every random draw goes through a [`Noise`] in the pipeline's order, so a recorded
//! sequence replays the reference run exactly (the fixture test does).

mod load;
pub mod scheduler;
pub mod verify;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_transformers::models::stable_diffusion::vae::AutoEncoderKL;

use crate::clip::VisionTower;
use crate::pil::ClipProcessor;
use crate::zero123::encoder::VaeEncoder;
use crate::zero123::unet::{Reference, Unet};
use crate::{run_err, PriorError};
pub use scheduler::EulerAncestral;

/// A loaded Zero123++.
pub struct Zero123pp {
    pub device: Device,
    pub dtype: DType,
    unet: Unet,
    latent_channels: usize,
    encoder: VaeEncoder,
    vae: AutoEncoderKL,
    scaling_factor: f64,
    /// Pixels per latent cell.
    pub vae_factor: usize,
    /// The empty prompt's CLIP text embedding `[1, L, C]` (the pipeline's prompt).
    text_embeds: Tensor,
    /// The empty prompt's token ids.
    pub(crate) tokens: Vec<u32>,
    vision: VisionTower,
    ramp: Vec<f32>,
    pub scheduler: EulerAncestral,
    pub clip_processor: ClipProcessor,
    pub vae_processor: ClipProcessor,
}

/// One generation's settings.
#[derive(Clone, Debug, PartialEq)]
pub struct Generate {
    pub steps: usize,
    pub guidance: f64,
    /// The grid's size (640 × 960 for both releases).
    pub width: usize,
    pub height: usize,
}

impl Default for Generate {
    /// The official README's settings: 75 steps, guidance 4, 640 × 960.
    fn default() -> Self {
        Generate {
            steps: 75,
            guidance: 4.0,
            width: 640,
            height: 960,
        }
    }
}

/// Where the pipeline's standard normal draws come from.
pub trait Noise {
    fn normal(&mut self, shape: &[usize], device: &Device) -> Result<Tensor, PriorError>;
}

/// Seeded draws: the n-th draw is [`crate::zero123::seeded_normal`] of `seed` and n.
pub struct SeededNoise {
    pub seed: u64,
    draws: u64,
}

impl SeededNoise {
    pub fn new(seed: u64) -> SeededNoise {
        SeededNoise { seed, draws: 0 }
    }
}

impl Noise for SeededNoise {
    fn normal(&mut self, shape: &[usize], device: &Device) -> Result<Tensor, PriorError> {
        self.draws += 1;
        let seed = self
            .seed
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(self.draws);
        crate::zero123::seeded_normal(seed, shape, device)
    }
}

/// Named intermediates of a run (the fixture's keys), for `skelgs prior verify`.
pub type Trace = HashMap<String, Tensor>;

/// The official pipeline's `to_rgb_image`: RGBA pasted over grey 127 with its alpha
/// (Pillow's rounding: `(a·src + (255 − a)·dst + 128) / 255` done with shifts).
pub fn composite_on_grey(rgba: &[u8]) -> Vec<u8> {
    let blend = |src: u8, a: u8| -> u8 {
        let t = src as u32 * a as u32 + 127 * (255 - a as u32) + 128;
        (((t >> 8) + t) >> 8) as u8
    };
    rgba.chunks_exact(4)
        .flat_map(|p| [blend(p[0], p[3]), blend(p[1], p[3]), blend(p[2], p[3])])
        .collect()
}

impl Zero123pp {
    /// Loads a diffusers-layout Zero123++ folder (`sudo-ai/zero123plus-v1.1` or
    /// `-v1.2`): f32 on the CPU, f16 on CUDA.
    pub fn load(folder: &std::path::Path, device: &Device) -> Result<Zero123pp, PriorError> {
        let dtype = if device.is_cuda() {
            DType::F16
        } else {
            DType::F32
        };
        load::load(folder, device, dtype)
    }

    /// v1.2's full shapes with random weights (for timing without a download): SD2's
    /// UNet (320–1280, heads 5/10/20/20, linear projections, cross dim 1024), SD's VAE,
    /// OpenCLIP ViT-H/14 text (23 layers) and vision towers, 77 tokens.
    pub fn full_size_random(device: &Device) -> Result<Zero123pp, PriorError> {
        load::full_size_random(device)
    }

    fn input(&self, t: Tensor) -> Result<Tensor, PriorError> {
        t.to_dtype(self.dtype).map_err(run_err)
    }

    fn pixels(
        &self,
        processor: &ClipProcessor,
        rgb: &[u8],
        width: usize,
        height: usize,
    ) -> Result<Tensor, PriorError> {
        let (px, w, h) = processor.pixels(rgb, width, height);
        self.input(Tensor::from_vec(px, (1, 3, h, w), &self.device).map_err(run_err)?)
    }

    /// A latent sampled from the VAE's distribution of `x` (the processor's [−1, 1]).
    fn sample_latent(&self, x: &Tensor, noise: &mut dyn Noise) -> Result<Tensor, PriorError> {
        let (mean, logvar) = self.encoder.moments(x).map_err(run_err)?;
        let z = self.input(noise.normal(mean.dims(), &self.device)?)?;
        let f = || mean + (logvar.clamp(-30f32, 20f32)? * 0.5)?.exp()?.mul(&z)?;
        f().map_err(run_err)
    }

    /// The six views of `rgb` (8-bit HWC of `width × height`, already composited: see
    /// [`composite_on_grey`]) as the grid image `[3, H, W]` in [0, 1] (f32).
    /// `progress(step, steps)` is called after every step; `trace` collects the named
    /// intermediates.
    pub fn generate(
        &self,
        (rgb, width, height): (&[u8], usize, usize),
        opts: &Generate,
        noise: &mut dyn Noise,
        mut trace: Option<&mut Trace>,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<Tensor, PriorError> {
        if rgb.len() != width * height * 3 || width == 0 || height == 0 {
            return Err(PriorError::Run(format!(
                "an RGB image of {width}×{height} needs {} bytes, got {}",
                width * height * 3,
                rgb.len()
            )));
        }
        let f = self.vae_factor;
        if !opts.width.is_multiple_of(2 * f)
            || !opts.height.is_multiple_of(3 * f)
            || opts.width == 0
        {
            return Err(PriorError::Run(format!(
                "a grid of {}×{} does not split into 2×3 tiles of whole latent cells ({f} px)",
                opts.width, opts.height
            )));
        }
        let mut keep = |name: &str, t: &Tensor| {
            if let Some(trace) = trace.as_deref_mut() {
                trace.insert(name.to_string(), t.clone());
            }
        };
        let guided = opts.guidance > 1.0;
        let px_vae = self.pixels(&self.vae_processor, rgb, width, height)?;
        let px_clip = self.pixels(&self.clip_processor, rgb, width, height)?;
        if px_clip.dims()[2..] != [self.vision.image_size, self.vision.image_size] {
            return Err(PriorError::Run(format!(
                "the CLIP processor makes {:?} pixels, the vision tower takes {}²",
                &px_clip.dims()[2..],
                self.vision.image_size
            )));
        }
        keep("pixels.vae", &px_vae);
        keep("pixels.clip", &px_clip);

        let cond_lat = self.sample_latent(&px_vae, noise)?;
        keep("cond_lat", &cond_lat);
        let cond = if guided {
            let negative = self.sample_latent(&px_vae.zeros_like().map_err(run_err)?, noise)?;
            keep("negative_lat", &negative);
            Tensor::cat(&[&negative, &cond_lat], 0).map_err(run_err)?
        } else {
            cond_lat
        };
        let image_embeds = self.vision.forward(&px_clip).map_err(run_err)?;
        keep("image_embeds", &image_embeds);
        let text = &self.text_embeds;
        keep("text_embeds", text);
        let n = self.tokens.len();
        let ramp =
            self.input(Tensor::from_slice(&self.ramp, (1, n, 1), &self.device).map_err(run_err)?)?;
        let context = (|| {
            let mixed = (text + image_embeds.unsqueeze(1)?.broadcast_mul(&ramp)?)?;
            if guided {
                Tensor::cat(&[text, &mixed], 0)
            } else {
                Ok(mixed)
            }
        })()
        .map_err(run_err)?;

        let schedule = self.scheduler.schedule(opts.steps)?;
        let shape = [1, self.latent_channels, opts.height / f, opts.width / f];
        let mut latents =
            (noise.normal(&shape, &self.device)? * schedule.init_noise_sigma).map_err(run_err)?;
        for i in 0..opts.steps {
            let (t, sigma) = (schedule.timesteps[i], schedule.sigmas[i]);
            let scale = 1.0 / (sigma * sigma + 1.0).sqrt();
            // The reference pass: the condition latent noised to σ with fresh noise.
            let z = self.input(noise.normal(cond.dims(), &self.device)?)?;
            let noisy = (|| (&cond + (z * sigma)?)? * scale)().map_err(run_err)?;
            let mut store = Reference::Write(HashMap::new());
            self.unet
                .forward_with(&noisy, t, &context, &mut store)
                .map_err(run_err)?;
            let Reference::Write(stored) = store else {
                unreachable!("the store stays in write mode")
            };
            if i == 0 {
                for (name, tokens) in &stored {
                    keep(&format!("step0.reference.{name}"), tokens);
                }
            }
            let sample = if guided {
                Tensor::cat(&[&latents, &latents], 0).map_err(run_err)?
            } else {
                latents.clone()
            };
            let sample = self.input((sample * scale).map_err(run_err)?)?;
            let out = self
                .unet
                .forward_with(&sample, t, &context, &mut Reference::Read(stored))
                .and_then(|o| o.to_dtype(DType::F32))
                .map_err(run_err)?;
            if i == 0 {
                keep("step0.sample", &sample);
                keep("step0.encoder_hidden_states", &context);
                keep("step0.model_output", &out);
            }
            let pred = if guided {
                (|| {
                    let (u, c) = (out.narrow(0, 0, 1)?, out.narrow(0, 1, 1)?);
                    &u + ((c - &u)? * opts.guidance)?
                })()
                .map_err(run_err)?
            } else {
                out
            };
            let (a, b, up) = self
                .scheduler
                .step_coefficients(sigma, schedule.sigmas[i + 1]);
            // diffusers draws the step's noise even when σ_up is 0.
            let z = noise.normal(latents.dims(), &self.device)?;
            latents =
                (|| (latents.affine(a, 0.0)? + (pred * b)?)? + (z * up)?)().map_err(run_err)?;
            keep(&format!("latents.{i}"), &latents);
            progress(i + 1, opts.steps);
        }
        let grid = (|| {
            let l = ((latents / 0.75)? + 0.22)? / self.scaling_factor;
            let img = self
                .vae
                .decode(&l?.to_dtype(self.dtype)?)?
                .to_dtype(DType::F32)?;
            let img = ((img / 0.5)? * 0.8)?;
            ((img / 2.0)? + 0.5)?.clamp(0f32, 1f32)
        })()
        .map_err(run_err)?;
        keep("grid", &grid);
        grid.squeeze(0).map_err(run_err)
    }
}
