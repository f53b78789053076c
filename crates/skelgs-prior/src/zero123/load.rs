//! Loading a zero123 folder: find each part's weights (safetensors, an fp16 variant, or
//! a `.bin` pickle), read its config, and build the candle modules, with errors that name
//! the missing file or tensor.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use candle_transformers::models::clip::text_model::Activation;
use candle_transformers::models::clip::vision_model::{ClipVisionConfig, ClipVisionTransformer};
use candle_transformers::models::stable_diffusion::unet_2d::{
    BlockConfig, UNet2DConditionModel, UNet2DConditionModelConfig,
};
use candle_transformers::models::stable_diffusion::vae::{AutoEncoderKL, AutoEncoderKLConfig};

use super::config::{
    AttentionHeads, ClipConfig, LayersPerBlock, Layout, SchedulerConfig, UNetConfig, VaeConfig,
};
use super::encoder::{EncoderShape, VaeEncoder};
use super::unet::{LevelConfig, Unet, UnetConfig};
use super::{EncoderBackward, LoadOptions, UnetKernels, UnetModel, Zero123};
use crate::weights::{load_err, read_tensors, RandomWeights};
use crate::{run_err, PriorError};

pub(crate) fn read_config<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, PriorError> {
    let text =
        std::fs::read_to_string(path).map_err(|e| load_err(path, format!("unreadable: {e}")))?;
    serde_json::from_str(&text).map_err(|e| load_err(path, format!("not a valid config: {e}")))
}

/// The weights file of a part: the f32 safetensors, else the fp16 variant, else a pickle.
pub(crate) fn weights_file(dir: &Path, stem: &str, pickle: &str) -> Result<PathBuf, PriorError> {
    let candidates = [
        format!("{stem}.safetensors"),
        format!("{stem}.fp16.safetensors"),
        pickle.to_string(),
    ];
    candidates
        .iter()
        .map(|c| dir.join(c))
        .find(|p| p.is_file())
        .ok_or_else(|| {
            load_err(
                dir,
                format!("has none of the weight files {}", candidates.join(", ")),
            )
        })
}

/// A part's weight file names: transformers calls its files `model`, diffusers
/// `diffusion_pytorch_model` (stem, pickle).
pub(crate) const TRANSFORMERS_FILES: (&str, &str) = ("model", "pytorch_model.bin");
pub(crate) const DIFFUSERS_FILES: (&str, &str) =
    ("diffusion_pytorch_model", "diffusion_pytorch_model.bin");

/// The tensors of the part in `dir` as a `VarBuilder`, and the file they came from.
pub(crate) fn part_weights(
    dir: &Path,
    (stem, pickle): (&str, &str),
    device: &Device,
    dtype: DType,
) -> Result<(VarBuilder<'static>, PathBuf), PriorError> {
    let path = weights_file(dir, stem, pickle)?;
    let vb = VarBuilder::from_tensors(read_tensors(&path, device, dtype)?, dtype, device);
    Ok((vb, path))
}

/// The VAE: our encoder (to the mean) and candle's `AutoEncoderKL` for the decoder,
/// sharing the tensors.
pub(crate) fn vae(
    vb: &VarBuilder,
    cfg: &VaeConfig,
    backward: EncoderBackward,
) -> candle_core::Result<(VaeEncoder, AutoEncoderKL)> {
    let encoder = VaeEncoder::load(
        vb,
        &EncoderShape {
            in_channels: cfg.in_channels,
            block_out_channels: &cfg.block_out_channels,
            layers_per_block: cfg.layers_per_block,
            latent_channels: cfg.latent_channels,
            norm_num_groups: cfg.norm_num_groups,
        },
        backward == EncoderBackward::InputOnly,
    )?;
    let vae = AutoEncoderKL::new(
        vb.clone(),
        cfg.in_channels,
        cfg.out_channels,
        AutoEncoderKLConfig {
            block_out_channels: cfg.block_out_channels.clone(),
            layers_per_block: cfg.layers_per_block,
            latent_channels: cfg.latent_channels,
            norm_num_groups: cfg.norm_num_groups,
            use_quant_conv: true,
            use_post_quant_conv: true,
        },
    )?;
    Ok((encoder, vae))
}

fn unet_config(cfg: &UNetConfig) -> UNet2DConditionModelConfig {
    let n = cfg.block_out_channels.len();
    let heads = |i: usize| match &cfg.attention_head_dim {
        AttentionHeads::One(h) => *h,
        AttentionHeads::PerBlock(v) => v[i.min(v.len() - 1)],
    };
    let layers = |i: usize| match &cfg.transformer_layers_per_block {
        None => 1,
        Some(LayersPerBlock::One(k)) => *k,
        Some(LayersPerBlock::PerBlock(v)) => v[i.min(v.len() - 1)],
    };
    let blocks = (0..n)
        .map(|i| BlockConfig {
            out_channels: cfg.block_out_channels[i],
            use_cross_attn: cfg
                .down_block_types
                .get(i)
                .is_some_and(|t| t.contains("CrossAttn"))
                .then(|| layers(i)),
            attention_head_dim: heads(i),
        })
        .collect();
    UNet2DConditionModelConfig {
        center_input_sample: cfg.center_input_sample,
        flip_sin_to_cos: cfg.flip_sin_to_cos,
        freq_shift: cfg.freq_shift,
        blocks,
        layers_per_block: cfg.layers_per_block,
        downsample_padding: cfg.downsample_padding,
        mid_block_scale_factor: cfg.mid_block_scale_factor.unwrap_or(1.0),
        norm_num_groups: cfg.norm_num_groups,
        norm_eps: cfg.norm_eps,
        cross_attention_dim: cfg.cross_attention_dim,
        sliced_attention_size: None,
        use_linear_projection: cfg.use_linear_projection,
    }
}

/// The UNet of `kind` (ours runs our CPU kernels on the CPU in f32 and f64).
fn build_unet(
    vb: VarBuilder,
    cfg: &UNetConfig,
    kind: UnetKernels,
) -> candle_core::Result<UnetModel> {
    Ok(match kind {
        UnetKernels::Candle => UnetModel::Candle(UNet2DConditionModel::new(
            vb,
            cfg.in_channels,
            cfg.out_channels,
            false,
            unet_config(cfg),
        )?),
        UnetKernels::Ours => UnetModel::Ours(ours_unet(&vb, cfg, false)?),
    })
}

/// Our UNet (CPU kernels on the CPU) from a diffusers UNet config; `exact_gelu` as
/// [`UnetConfig::exact_gelu`].
pub(crate) fn ours_unet(
    vb: &VarBuilder,
    cfg: &UNetConfig,
    exact_gelu: bool,
) -> candle_core::Result<Unet> {
    let c = unet_config(cfg);
    let ours = UnetConfig {
        in_channels: cfg.in_channels,
        out_channels: cfg.out_channels,
        levels: c
            .blocks
            .iter()
            .map(|b| LevelConfig {
                channels: b.out_channels,
                transformer_layers: b.use_cross_attn,
                heads: b.attention_head_dim,
            })
            .collect(),
        layers_per_block: c.layers_per_block,
        cross_attention_dim: c.cross_attention_dim,
        flip_sin_to_cos: c.flip_sin_to_cos,
        freq_shift: c.freq_shift,
        norm_num_groups: c.norm_num_groups,
        norm_eps: c.norm_eps,
        downsample_padding: c.downsample_padding,
        mid_block_scale_factor: c.mid_block_scale_factor,
        use_linear_projection: c.use_linear_projection,
        center_input_sample: c.center_input_sample,
        exact_gelu,
    };
    Unet::load(vb, ours, true)
}

/// `ᾱ_t` for t = 0…T−1 of a diffusers beta schedule (`scaled_linear` or `linear`),
/// recomputed in float64; `path` names the scheduler config in errors.
pub(crate) fn alphas_cumprod_of(
    schedule: &str,
    (beta_start, beta_end): (f64, f64),
    n: usize,
    path: &Path,
) -> Result<Vec<f64>, PriorError> {
    if !(2..=100_000).contains(&n) {
        return Err(load_err(
            path,
            format!("num_train_timesteps {n} is out of range"),
        ));
    }
    let lerp = |a: f64, b: f64, i: usize| a + (b - a) * i as f64 / (n - 1) as f64;
    let betas: Vec<f64> = match schedule {
        "scaled_linear" => (0..n)
            .map(|i| lerp(beta_start.sqrt(), beta_end.sqrt(), i).powi(2))
            .collect(),
        "linear" => (0..n).map(|i| lerp(beta_start, beta_end, i)).collect(),
        other => {
            return Err(load_err(
                path,
                format!("beta_schedule \"{other}\" is not supported"),
            ))
        }
    };
    let mut acc = 1.0;
    Ok(betas
        .iter()
        .map(|b| {
            acc *= 1.0 - b;
            acc
        })
        .collect())
}

/// zero123's `ᾱ_t` (an epsilon-prediction scheduler).
fn alphas_cumprod(cfg: &SchedulerConfig, path: &Path) -> Result<Vec<f64>, PriorError> {
    if cfg.prediction_type != "epsilon" {
        return Err(load_err(
            path,
            format!(
                "prediction_type \"{}\" is not supported (epsilon only)",
                cfg.prediction_type
            ),
        ));
    }
    alphas_cumprod_of(
        &cfg.beta_schedule,
        (cfg.beta_start, cfg.beta_end),
        cfg.num_train_timesteps,
        path,
    )
}

pub fn load(folder: &Path, device: &Device, options: LoadOptions) -> Result<Zero123, PriorError> {
    let dtype = options.dtype;
    if !folder.is_dir() {
        return Err(load_err(folder, "is not a folder"));
    }
    let layout = if folder.join("clip_camera_projection").is_dir() {
        Layout::ClipCameraProjection
    } else if folder.join("cc_projection").is_dir() {
        Layout::CcProjection
    } else {
        return Err(load_err(
            folder,
            "has neither clip_camera_projection/ nor cc_projection/: not a zero123 folder",
        ));
    };
    for part in ["unet", "vae", "image_encoder", "scheduler"] {
        if !folder.join(part).is_dir() {
            return Err(load_err(folder, format!("has no {part}/ folder")));
        }
    }

    // CLIP image encoder with its projection.
    let dir = folder.join("image_encoder");
    let clip_cfg: ClipConfig = read_config(&dir.join("config.json"))?;
    let (vb, path) = part_weights(&dir, TRANSFORMERS_FILES, device, dtype)?;
    let (clip, visual_projection) = clip_vision(&vb, &clip_cfg, &dir.join("config.json"), &path)?;

    // Camera projection: sizes from the weight, [P, P + 4].
    let dir = folder.join(layout.folder());
    let path = weights_file(&dir, DIFFUSERS_FILES.0, DIFFUSERS_FILES.1)?;
    let tensors = read_tensors(&path, device, dtype)?;
    let key = format!("{}.weight", layout.prefix());
    let shape = tensors
        .get(&key)
        .ok_or_else(|| {
            load_err(
                &path,
                format!("tensor {key} is missing (expected [P, P + 4])"),
            )
        })?
        .dims()
        .to_vec();
    if shape.len() != 2 || shape[1] != shape[0] + 4 || shape[0] != clip_cfg.projection_dim {
        return Err(load_err(
            &path,
            format!(
                "tensor {key} has shape {shape:?}, expected [{p}, {}] for CLIP's projection_dim {p}",
                clip_cfg.projection_dim + 4,
                p = clip_cfg.projection_dim
            ),
        ));
    }
    let vb = VarBuilder::from_tensors(tensors, dtype, device);
    let projection = candle_nn::linear(shape[1], shape[0], vb.pp(layout.prefix()))
        .map_err(|e| load_err(&path, e))?;

    // UNet.
    let dir = folder.join("unet");
    let unet_cfg: UNetConfig = read_config(&dir.join("config.json"))?;
    if unet_cfg.in_channels != 8 {
        return Err(load_err(
            &dir.join("config.json"),
            format!(
                "in_channels is {}, zero123 has 8 (noisy latent + input-view latent)",
                unet_cfg.in_channels
            ),
        ));
    }
    if unet_cfg.cross_attention_dim != clip_cfg.projection_dim {
        return Err(load_err(
            &dir.join("config.json"),
            format!(
                "cross_attention_dim {} differs from CLIP's projection_dim {}",
                unet_cfg.cross_attention_dim, clip_cfg.projection_dim
            ),
        ));
    }
    let (vb, path) = part_weights(&dir, DIFFUSERS_FILES, device, dtype)?;
    let unet = build_unet(vb, &unet_cfg, options.unet).map_err(|e| load_err(&path, e))?;

    // VAE.
    let dir = folder.join("vae");
    let vae_cfg: VaeConfig = read_config(&dir.join("config.json"))?;
    let (vb, path) = part_weights(&dir, DIFFUSERS_FILES, device, dtype)?;
    let (encoder, vae) =
        vae(&vb, &vae_cfg, options.encoder_backward).map_err(|e| load_err(&path, e))?;

    let sched_path = folder.join("scheduler").join("scheduler_config.json");
    let sched: SchedulerConfig = read_config(&sched_path)?;
    if sched.set_alpha_to_one {
        return Err(load_err(
            &sched_path,
            "set_alpha_to_one true is not zero123's scheduler",
        ));
    }
    let factor = 1usize << (vae_cfg.block_out_channels.len().saturating_sub(1));
    Ok(Zero123 {
        device: device.clone(),
        dtype,
        layout,
        image_size: unet_cfg.sample_size * factor,
        latent_size: unet_cfg.sample_size,
        clip_size: clip_cfg.image_size,
        alphas_cumprod: alphas_cumprod(&sched, &sched_path)?,
        steps_offset: sched.steps_offset,
        clip,
        visual_projection,
        projection,
        unet,
        encoder,
        vae,
    })
}

/// zero123-xl's shapes with random weights ([`RandomWeights`]; for timing without a
/// download): UNet
/// [320, 640, 1280, 1280] with three cross-attention levels, 2 layers, 8 heads, cross
/// dim 768, latent 32²; VAE [128, 256, 512, 512], 2 layers; CLIP ViT-L/14 with a 768
/// projection; camera projection 772 → 768.
pub fn zero123_xl_random(
    device: &Device,
    backward: EncoderBackward,
    unet: UnetKernels,
) -> Result<Zero123, PriorError> {
    let vb = VarBuilder::from_backend(Box::new(RandomWeights), DType::F32, device.clone());
    let clip = ClipVisionTransformer::new(
        vb.pp("vision_model"),
        &ClipVisionConfig {
            embed_dim: 1024,
            activation: Activation::QuickGelu,
            intermediate_size: 4096,
            num_hidden_layers: 24,
            num_attention_heads: 16,
            projection_dim: 768,
            num_channels: 3,
            image_size: 224,
            patch_size: 14,
        },
    )
    .map_err(run_err)?;
    let visual_projection =
        candle_nn::linear_no_bias(1024, 768, vb.pp("visual_projection")).map_err(run_err)?;
    let projection = candle_nn::linear(772, 768, vb.pp("proj")).map_err(run_err)?;
    let unet_cfg: UNetConfig = serde_json::from_value(serde_json::json!({
        "block_out_channels": [320, 640, 1280, 1280],
        "down_block_types": ["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"],
        "layers_per_block": 2, "attention_head_dim": 8, "cross_attention_dim": 768,
        "in_channels": 8, "sample_size": 32
    }))
    .expect("a valid config");
    let unet = build_unet(vb.pp("unet"), &unet_cfg, unet).map_err(run_err)?;
    let vae_cfg: VaeConfig = serde_json::from_value(serde_json::json!({
        "block_out_channels": [128, 256, 512, 512], "layers_per_block": 2,
        "latent_channels": 4, "norm_num_groups": 32
    }))
    .expect("a valid config");
    let (encoder, vae) = vae(&vb.pp("vae"), &vae_cfg, backward).map_err(run_err)?;
    let sched: SchedulerConfig = serde_json::from_value(serde_json::json!({})).expect("defaults");
    Ok(Zero123 {
        device: device.clone(),
        dtype: DType::F32,
        layout: Layout::ClipCameraProjection,
        image_size: 256,
        latent_size: 32,
        clip_size: 224,
        alphas_cumprod: alphas_cumprod(&sched, Path::new("zero123-xl defaults"))?,
        steps_offset: 1,
        clip,
        visual_projection,
        projection,
        unet,
        encoder,
        vae,
    })
}

/// CLIP's vision tower and its projection, as transformers'
/// `CLIPVisionModelWithProjection` and `CLIPModel` name them (`vision_model.*`,
/// `visual_projection.weight`). `config` and `weights` name the files in errors.
pub fn clip_vision(
    vb: &VarBuilder,
    cfg: &ClipConfig,
    config: &Path,
    weights: &Path,
) -> Result<(ClipVisionTransformer, candle_nn::Linear), PriorError> {
    if cfg.hidden_act != "quick_gelu" {
        return Err(load_err(
            config,
            format!(
                "hidden_act \"{}\": only quick_gelu is supported",
                cfg.hidden_act
            ),
        ));
    }
    let clip = ClipVisionTransformer::new(
        vb.pp("vision_model"),
        &ClipVisionConfig {
            embed_dim: cfg.hidden_size,
            activation: Activation::QuickGelu,
            intermediate_size: cfg.intermediate_size,
            num_hidden_layers: cfg.num_hidden_layers,
            num_attention_heads: cfg.num_attention_heads,
            projection_dim: cfg.projection_dim,
            num_channels: cfg.num_channels,
            image_size: cfg.image_size,
            patch_size: cfg.patch_size,
        },
    )
    .map_err(|e| load_err(weights, e))?;
    let projection = candle_nn::linear_no_bias(
        cfg.hidden_size,
        cfg.projection_dim,
        vb.pp("visual_projection"),
    )
    .map_err(|e| load_err(weights, e))?;
    Ok((clip, projection))
}
