//! CLIP image similarity: the cosine of the CLIP image embeddings (the projected,
//! post-layernorm class token) of a render and its ground truth, with CLIP's image
//! processor reproduced exactly: Pillow bicubic resize of the short side, centre crop,
//! `/255`, the CLIP mean and std.
//!
//! Weights: a transformers folder of `openai/clip-vit-base-patch32` or `-large-patch14`
//! (`CLIPModel`, or `CLIPVisionModelWithProjection`): `config.json`,
//! `preprocessor_config.json`, and `model.safetensors` or `pytorch_model.bin`. The
//! vision tower is the one the zero123 prior runs.

use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use candle_transformers::models::clip::vision_model::ClipVisionTransformer;
use serde::Deserialize;
use skelgs_prior::weights::{read_tensors, RandomWeights};
use skelgs_prior::zero123::{clip_vision, ClipConfig};

use crate::{find_file, load_err, run_err, MetricsError, RgbU8};

const DOWNLOAD: &str = "download a transformers CLIP folder (e.g. huggingface.co/openai/clip-vit-base-patch32: config.json, preprocessor_config.json, model.safetensors or pytorch_model.bin)";

/// Image pairs embedded in one pass by the callers that score many (a few hundred MB of
/// activations at ViT-B/32).
pub const BATCH_PAIRS: usize = 8;

/// The vision config; absent keys take transformers' `CLIPVisionConfig` defaults
/// (ViT-B/32).
#[derive(Clone, Debug, Deserialize)]
#[serde(default)]
struct VisionConfig {
    hidden_size: usize,
    intermediate_size: usize,
    num_hidden_layers: usize,
    num_attention_heads: usize,
    image_size: usize,
    patch_size: usize,
    projection_dim: usize,
    num_channels: usize,
    hidden_act: String,
}

impl Default for VisionConfig {
    fn default() -> Self {
        Self {
            hidden_size: 768,
            intermediate_size: 3072,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            image_size: 224,
            patch_size: 32,
            projection_dim: 512,
            num_channels: 3,
            hidden_act: "quick_gelu".into(),
        }
    }
}

/// `config.json` of either class: a `CLIPModel` nests the vision config and holds the
/// projection size at the top.
#[derive(Deserialize)]
struct AnyConfig {
    vision_config: Option<VisionConfig>,
    projection_dim: Option<usize>,
    #[serde(flatten)]
    flat: serde_json::Value,
}

pub use skelgs_prior::pil::ClipProcessor as Preprocess;

/// A loaded CLIP image encoder.
pub struct ClipSimilarity {
    pub preprocess: Preprocess,
    pub image_size: usize,
    vision: ClipVisionTransformer,
    projection: candle_nn::Linear,
    device: Device,
}

impl ClipSimilarity {
    /// Loads a transformers CLIP folder (see the module docs).
    pub fn load(dir: &Path) -> Result<Self, MetricsError> {
        let config_path = find_file(dir, &["config.json"], DOWNLOAD)?;
        let text = std::fs::read_to_string(&config_path)
            .map_err(|e| load_err(&config_path, format!("unreadable: {e}")))?;
        let any: AnyConfig = serde_json::from_str(&text)
            .map_err(|e| load_err(&config_path, format!("not a CLIP config: {e}")))?;
        let cfg = match any.vision_config {
            Some(mut v) => {
                if let Some(p) = any.projection_dim {
                    v.projection_dim = p;
                }
                v
            }
            None => {
                let mut v: VisionConfig = serde_json::from_value(any.flat).map_err(|e| {
                    load_err(&config_path, format!("not a CLIP vision config: {e}"))
                })?;
                if let Some(p) = any.projection_dim {
                    v.projection_dim = p;
                }
                v
            }
        };
        let pre_path = dir.join("preprocessor_config.json");
        let preprocess = if pre_path.is_file() {
            Preprocess::read(&pre_path).map_err(|e| load_err(&pre_path, e))?
        } else {
            tracing::warn!(
                "{} is missing; using OpenAI's CLIP preprocessing (224 short side, 224² crop)",
                pre_path.display()
            );
            Preprocess::OPENAI
        };
        let weights = find_file(dir, &["model.safetensors", "pytorch_model.bin"], DOWNLOAD)?;
        let device = Device::Cpu;
        let tensors = read_tensors(&weights, &device, DType::F32)?;
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &device);
        Self::build(&vb, cfg, preprocess, &config_path, &weights)
    }

    /// ViT-B/32 (`b32`) or ViT-L/14 at full size with random weights: the real
    /// checkpoints' names and shapes build; for timing.
    pub fn random(large: bool) -> Result<Self, MetricsError> {
        let cfg = if large {
            VisionConfig {
                hidden_size: 1024,
                intermediate_size: 4096,
                num_hidden_layers: 24,
                num_attention_heads: 16,
                image_size: 224,
                patch_size: 14,
                projection_dim: 768,
                ..VisionConfig::default()
            }
        } else {
            VisionConfig::default()
        };
        let device = Device::Cpu;
        let vb = VarBuilder::from_backend(Box::new(RandomWeights), DType::F32, device);
        let p = Path::new("<random>");
        Self::build(&vb, cfg, Preprocess::OPENAI, p, p)
    }

    fn build(
        vb: &VarBuilder,
        v: VisionConfig,
        preprocess: Preprocess,
        config: &Path,
        weights: &Path,
    ) -> Result<Self, MetricsError> {
        let cfg = ClipConfig {
            hidden_size: v.hidden_size,
            intermediate_size: v.intermediate_size,
            num_hidden_layers: v.num_hidden_layers,
            num_attention_heads: v.num_attention_heads,
            image_size: v.image_size,
            patch_size: v.patch_size,
            projection_dim: v.projection_dim,
            num_channels: v.num_channels,
            hidden_act: v.hidden_act,
        };
        if preprocess.crop != Some((cfg.image_size, cfg.image_size)) {
            return Err(load_err(
                config,
                format!(
                    "the processor's crop {:?} is not the model's {s}×{s} input",
                    preprocess.crop,
                    s = cfg.image_size
                ),
            ));
        }
        let (vision, projection) = clip_vision(vb, &cfg, config, weights)?;
        Ok(Self {
            preprocess,
            image_size: cfg.image_size,
            vision,
            projection,
            device: Device::Cpu,
        })
    }

    /// The image embeddings `[N, P]` (not normalised) of pixel values `[N, 3, S, S]`.
    pub fn embed_pixels(&self, pixels: &Tensor) -> Result<Tensor, MetricsError> {
        let pooled = self.vision.forward(pixels).map_err(run_err)?;
        self.projection.forward(&pooled).map_err(run_err)
    }

    /// The image embedding of an 8-bit image.
    pub fn embed(&self, img: &RgbU8) -> Result<Vec<f32>, MetricsError> {
        Ok(self.embed_batch(&[img])?.remove(0))
    }

    /// The embeddings of several images in one pass (the matrix products run on all
    /// their tokens at once, which is several times faster than one image at a time).
    pub fn embed_batch(&self, imgs: &[&RgbU8]) -> Result<Vec<Vec<f32>>, MetricsError> {
        let mut all = Vec::new();
        let (mut w, mut h) = (0, 0);
        for img in imgs {
            let (px, pw, ph) = self.preprocess.pixels(&img.data, img.width, img.height);
            (w, h) = (pw, ph);
            all.extend(px);
        }
        let t = Tensor::from_vec(all, (imgs.len(), 3, h, w), &self.device).map_err(run_err)?;
        self.embed_pixels(&t)?.to_vec2::<f32>().map_err(run_err)
    }

    /// The cosine similarity of two images' embeddings.
    pub fn similarity(&self, a: &RgbU8, b: &RgbU8) -> Result<f64, MetricsError> {
        Ok(self.similarities(&[(a, b)])?[0])
    }

    /// The similarities of pairs, their images embedded in one pass.
    pub fn similarities(&self, pairs: &[(&RgbU8, &RgbU8)]) -> Result<Vec<f64>, MetricsError> {
        let imgs: Vec<&RgbU8> = pairs.iter().flat_map(|(a, b)| [*a, *b]).collect();
        let e = self.embed_batch(&imgs)?;
        Ok(e.chunks_exact(2).map(|ab| cosine(&ab[0], &ab[1])).collect())
    }
}

/// Cosine similarity in f64 (torch clamps each norm at 1e-8).
pub fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum();
    let na: f64 = a.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    dot / (na.max(1e-8) * nb.max(1e-8))
}
