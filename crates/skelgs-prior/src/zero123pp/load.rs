//! Loading a diffusers-layout Zero123++ folder: `model_index.json` (with
//! `ramping_coefficients`), `unet/`, `vae/`, `text_encoder/`, `tokenizer/`,
//! `vision_encoder/`, `feature_extractor_clip/`, `feature_extractor_vae/`,
//! `scheduler/`; each part's weights as safetensors, an fp16 variant or a `.bin`
//! pickle, with errors that name the file.

use std::path::Path;

use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use candle_transformers::models::stable_diffusion::vae::AutoEncoderKL;

use super::scheduler::{EulerAncestral, EulerConfig};
use super::Zero123pp;
use crate::clip::{TextTower, TowerConfig, VisionTower};
use crate::pil::ClipProcessor;
use crate::weights::{load_err, RandomWeights};
use crate::zero123::config::{UNetConfig, VaeConfig};
use crate::zero123::encoder::VaeEncoder;
use crate::zero123::load::{
    ours_unet, part_weights, read_config, vae, DIFFUSERS_FILES, TRANSFORMERS_FILES,
};
use crate::zero123::unet::Unet;
use crate::zero123::EncoderBackward;
use crate::{run_err, PriorError};

const PARTS: [&str; 8] = [
    "unet",
    "vae",
    "text_encoder",
    "tokenizer",
    "vision_encoder",
    "feature_extractor_clip",
    "feature_extractor_vae",
    "scheduler",
];

/// The parts every folder has, checked against each other.
struct Parts {
    unet: UNetConfig,
    vae: VaeConfig,
    text: TowerConfig,
    vision: TowerConfig,
}

fn check(parts: &Parts, tokens: usize, ramp: usize, folder: &Path) -> Result<(), PriorError> {
    let p = |part: &str| folder.join(part).join("config.json");
    let latent = parts.vae.latent_channels;
    if parts.unet.in_channels != latent || parts.unet.out_channels != latent {
        return Err(load_err(
            &p("unet"),
            format!(
                "in/out channels {}/{} differ from the VAE's {latent} latent channels (Zero123++ denoises the latent alone)",
                parts.unet.in_channels, parts.unet.out_channels
            ),
        ));
    }
    for (what, size) in [
        ("text_encoder hidden_size", parts.text.hidden_size),
        ("vision_encoder projection_dim", parts.vision.projection_dim),
    ] {
        if size != parts.unet.cross_attention_dim {
            return Err(load_err(
                &p("unet"),
                format!(
                    "cross_attention_dim {} differs from the {what} {size}",
                    parts.unet.cross_attention_dim
                ),
            ));
        }
    }
    if ramp != tokens || tokens > parts.text.max_position_embeddings {
        return Err(load_err(
            &folder.join("model_index.json"),
            format!(
                "{ramp} ramping_coefficients for {tokens} tokens (the tokenizer's model_max_length; the text encoder has {} positions)",
                parts.text.max_position_embeddings
            ),
        ));
    }
    Ok(())
}

/// UNet config keys that change the architecture, with the values our UNet builds (an
/// absent key takes diffusers' default, which is this value).
const UNET_FIXED: [(&str, &str); 18] = [
    ("class_embed_type", "null"),
    ("addition_embed_type", "null"),
    ("num_class_embeds", "null"),
    ("encoder_hid_dim", "null"),
    ("time_cond_proj_dim", "null"),
    ("timestep_post_act", "null"),
    ("resnet_time_scale_shift", "\"default\""),
    ("time_embedding_type", "\"positional\""),
    ("act_fn", "\"silu\""),
    ("only_cross_attention", "false"),
    ("dual_cross_attention", "false"),
    ("mid_block_type", "\"UNetMidBlock2DCrossAttn\""),
    ("attention_type", "\"default\""),
    ("encoder_hid_dim_type", "null"),
    ("cross_attention_norm", "null"),
    ("class_embeddings_concat", "false"),
    ("reverse_transformer_layers_per_block", "null"),
    // attention_head_dim holds the head counts (diffusers' old naming) when this is null.
    ("num_attention_heads", "null"),
];

/// Refuses a UNet config whose architecture our UNet does not build, by key.
fn check_unet_keys(path: &Path) -> Result<(), PriorError> {
    let raw: serde_json::Value = read_config(path)?;
    for (key, want) in UNET_FIXED {
        if let Some(v) = raw.get(key) {
            if v.to_string() != want {
                return Err(load_err(
                    path,
                    format!("{key} is {v}; Zero123++'s UNet has {want} (not supported otherwise)"),
                ));
            }
        }
    }
    for key in ["conv_in_kernel", "conv_out_kernel"] {
        if raw.get(key).is_some_and(|v| v.as_u64() != Some(3)) {
            return Err(load_err(
                path,
                format!("{key} is {}; only 3 is supported", raw[key]),
            ));
        }
    }
    Ok(())
}

/// A special token's text in a tokenizer config: a string or `{"content": …}`.
fn token_text(v: &serde_json::Value) -> Option<String> {
    v.as_str()
        .map(str::to_string)
        .or_else(|| v["content"].as_str().map(str::to_string))
}

/// The empty prompt's ids, padded to `model_max_length` as the pipeline tokenizes it:
/// `[bos, eos, pad, …]`. Reads `tokenizer_config.json` and `special_tokens_map.json`
/// for the tokens and `vocab.json` (or a fast `tokenizer.json`) for their ids.
fn empty_prompt(dir: &Path) -> Result<Vec<u32>, PriorError> {
    let read_json = |name: &str| -> Result<Option<serde_json::Value>, PriorError> {
        let path = dir.join(name);
        if !path.is_file() {
            return Ok(None);
        }
        read_config(&path).map(Some)
    };
    let config = read_json("tokenizer_config.json")?.unwrap_or_default();
    let map = read_json("special_tokens_map.json")?.unwrap_or_default();
    let special = |key: &str, default: &str| {
        token_text(&map[key])
            .or_else(|| token_text(&config[key]))
            .unwrap_or_else(|| default.to_string())
    };
    let (bos, eos) = (
        special("bos_token", "<|startoftext|>"),
        special("eos_token", "<|endoftext|>"),
    );
    // CLIPTokenizer pads with its eos token unless told otherwise.
    let pad = special("pad_token", &eos);
    let max_len = config["model_max_length"].as_u64().unwrap_or(77);
    if !(2..=4096).contains(&max_len) {
        return Err(load_err(
            &dir.join("tokenizer_config.json"),
            format!("model_max_length {max_len} is out of range"),
        ));
    }
    let mut ids: std::collections::HashMap<String, u64> = Default::default();
    if let Some(vocab) = read_json("vocab.json")? {
        for (k, v) in vocab.as_object().into_iter().flatten() {
            ids.insert(k.clone(), v.as_u64().unwrap_or(u64::MAX));
        }
    }
    if let Some(fast) = read_json("tokenizer.json")? {
        for (k, v) in fast["model"]["vocab"].as_object().into_iter().flatten() {
            ids.entry(k.clone())
                .or_insert(v.as_u64().unwrap_or(u64::MAX));
        }
        for t in fast["added_tokens"].as_array().into_iter().flatten() {
            if let (Some(k), Some(id)) = (t["content"].as_str(), t["id"].as_u64()) {
                ids.insert(k.to_string(), id);
            }
        }
    }
    let id = |token: &str| -> Result<u32, PriorError> {
        ids.get(token)
            .and_then(|&i| u32::try_from(i).ok())
            .ok_or_else(|| {
                load_err(
                    dir,
                    format!("the token {token:?} has no id in vocab.json or tokenizer.json"),
                )
            })
    };
    let mut out = vec![id(&bos)?, id(&eos)?];
    out.resize(max_len as usize, id(&pad)?);
    Ok(out)
}

fn processor(folder: &Path, part: &str) -> Result<ClipProcessor, PriorError> {
    let path = folder.join(part).join("preprocessor_config.json");
    ClipProcessor::read(&path).map_err(|e| load_err(&path, e))
}

pub fn load(folder: &Path, device: &Device, dtype: DType) -> Result<Zero123pp, PriorError> {
    if !folder.is_dir() {
        return Err(load_err(folder, "is not a folder"));
    }
    for part in PARTS {
        if !folder.join(part).is_dir() {
            return Err(load_err(
                folder,
                format!("has no {part}/ folder: not a Zero123++ folder (sudo-ai/zero123plus-v1.1 or -v1.2)"),
            ));
        }
    }
    let index_path = folder.join("model_index.json");
    let index: serde_json::Value = read_config(&index_path)?;
    let ramp: Vec<f32> = index["ramping_coefficients"]
        .as_array()
        .and_then(|a| a.iter().map(|x| x.as_f64().map(|v| v as f32)).collect())
        .ok_or_else(|| {
            load_err(
                &index_path,
                "has no ramping_coefficients list of numbers (Zero123++'s model_index.json has one)",
            )
        })?;
    let cfg = |part: &str| folder.join(part).join("config.json");
    check_unet_keys(&cfg("unet"))?;
    let parts = Parts {
        unet: read_config(&cfg("unet"))?,
        vae: read_config(&cfg("vae"))?,
        text: read_config(&cfg("text_encoder"))?,
        vision: read_config(&cfg("vision_encoder"))?,
    };
    let tokens = empty_prompt(&folder.join("tokenizer"))?;
    check(&parts, tokens.len(), ramp.len(), folder)?;

    let sched_path = folder.join("scheduler").join("scheduler_config.json");
    let sched: EulerConfig = read_config(&sched_path)?;
    let scheduler = EulerAncestral::new(&sched, &sched_path)?;

    let (vb, path) = part_weights(
        &folder.join("text_encoder"),
        TRANSFORMERS_FILES,
        device,
        dtype,
    )?;
    let text = TextTower::load(&vb, &parts.text).map_err(|e| load_err(&path, e))?;
    let (vb, path) = part_weights(
        &folder.join("vision_encoder"),
        TRANSFORMERS_FILES,
        device,
        dtype,
    )?;
    let vision = VisionTower::load(&vb, &parts.vision).map_err(|e| load_err(&path, e))?;
    let (vb, path) = part_weights(&folder.join("unet"), DIFFUSERS_FILES, device, dtype)?;
    let unet = ours_unet(&vb, &parts.unet, true).map_err(|e| load_err(&path, e))?;
    let (vb, path) = part_weights(&folder.join("vae"), DIFFUSERS_FILES, device, dtype)?;
    let (encoder, decoder) =
        vae(&vb, &parts.vae, EncoderBackward::InputOnly).map_err(|e| load_err(&path, e))?;
    assemble(
        device,
        dtype,
        &parts,
        (unet, encoder, decoder, text, vision),
        tokens,
        ramp,
        scheduler,
        processor(folder, "feature_extractor_clip")?,
        processor(folder, "feature_extractor_vae")?,
    )
}

#[allow(clippy::too_many_arguments)]
fn assemble(
    device: &Device,
    dtype: DType,
    parts: &Parts,
    (unet, encoder, vae, text, vision): (Unet, VaeEncoder, AutoEncoderKL, TextTower, VisionTower),
    tokens: Vec<u32>,
    ramp: Vec<f32>,
    scheduler: EulerAncestral,
    clip_processor: ClipProcessor,
    vae_processor: ClipProcessor,
) -> Result<Zero123pp, PriorError> {
    // The prompt is always the empty one: its embedding is the model's, made once.
    let text_embeds = text
        .forward(&tokens, device)
        .map_err(|e| PriorError::Run(format!("the text encoder: {e}")))?;
    Ok(Zero123pp {
        device: device.clone(),
        dtype,
        unet,
        latent_channels: parts.vae.latent_channels,
        encoder,
        vae,
        scaling_factor: parts.vae.scaling_factor,
        vae_factor: 1 << parts.vae.block_out_channels.len().saturating_sub(1),
        text_embeds,
        tokens,
        vision,
        ramp,
        scheduler,
        clip_processor,
        vae_processor,
    })
}

/// See [`Zero123pp::full_size_random`].
pub fn full_size_random(device: &Device) -> Result<Zero123pp, PriorError> {
    let parts = Parts {
        unet: serde_json::from_value(serde_json::json!({
            "block_out_channels": [320, 640, 1280, 1280],
            "down_block_types": ["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"],
            "layers_per_block": 2, "attention_head_dim": [5, 10, 20, 20],
            "cross_attention_dim": 1024, "use_linear_projection": true,
            "in_channels": 4, "out_channels": 4, "sample_size": 96
        }))
        .expect("a valid UNet config"),
        vae: serde_json::from_value(serde_json::json!({
            "block_out_channels": [128, 256, 512, 512], "layers_per_block": 2,
            "latent_channels": 4, "norm_num_groups": 32
        }))
        .expect("a valid VAE config"),
        text: serde_json::from_value(serde_json::json!({
            "hidden_size": 1024, "intermediate_size": 4096, "num_hidden_layers": 23,
            "num_attention_heads": 16, "hidden_act": "gelu", "vocab_size": 49408,
            "max_position_embeddings": 77, "projection_dim": 512
        }))
        .expect("a valid text config"),
        vision: serde_json::from_value(serde_json::json!({
            "hidden_size": 1280, "intermediate_size": 5120, "num_hidden_layers": 32,
            "num_attention_heads": 16, "hidden_act": "gelu", "image_size": 224,
            "patch_size": 14, "projection_dim": 1024
        }))
        .expect("a valid vision config"),
    };
    let mut tokens = vec![49406, 49407];
    tokens.resize(77, 0);
    check(&parts, 77, 77, Path::new("zero123plus-v1.2 shapes"))?;
    let dtype = DType::F32;
    let vb = VarBuilder::from_backend(Box::new(RandomWeights), dtype, device.clone());
    let text = TextTower::load(&vb.pp("text"), &parts.text).map_err(run_err)?;
    let vision = VisionTower::load(&vb.pp("vision"), &parts.vision).map_err(run_err)?;
    let unet = ours_unet(&vb.pp("unet"), &parts.unet, true).map_err(run_err)?;
    let (encoder, decoder) =
        vae(&vb.pp("vae"), &parts.vae, EncoderBackward::InputOnly).map_err(run_err)?;
    let sched: EulerConfig = serde_json::from_value(serde_json::json!({
        "beta_start": 0.00085, "beta_end": 0.012, "beta_schedule": "scaled_linear",
        "prediction_type": "v_prediction", "timestep_spacing": "trailing", "steps_offset": 1
    }))
    .expect("a valid scheduler config");
    let scheduler = EulerAncestral::new(&sched, Path::new("zero123plus-v1.2 scheduler"))?;
    let square = |side: usize, mean: [f32; 3], std: [f32; 3]| ClipProcessor {
        shortest_edge: side,
        crop: Some((side, side)),
        mean,
        std,
    };
    assemble(
        device,
        dtype,
        &parts,
        (unet, encoder, decoder, text, vision),
        tokens,
        vec![0.5; 77],
        scheduler,
        square(224, ClipProcessor::OPENAI.mean, ClipProcessor::OPENAI.std),
        square(320, [0.5; 3], [0.5; 3]),
    )
}
