//! CLIP's two towers as transformers builds them (`CLIPTextModel`,
//! `CLIPVisionModelWithProjection`), in candle, with both of transformers' activations:
//! `quick_gelu` (OpenAI's checkpoints) and exact `gelu` (OpenCLIP's ViT-H, which
//! Stable Diffusion 2 and Zero123++ use). Tensor names are transformers' own.
//!
//! Each layer is pre-norm: `x + attn(ln1(x))`, then `x + fc2(act(fc1(ln2(x))))`. The
//! text tower adds a causal mask and ends in `final_layer_norm` (its last hidden state
//! is what Stable Diffusion cross-attends to); the vision tower embeds patches plus a
//! class token, normalises before (`pre_layrnorm`, sic) and after (`post_layernorm`, on
//! the class token), and projects.

use candle_core::{Device, Module, Tensor, D};
use candle_nn::{Conv2d, Conv2dConfig, Embedding, LayerNorm, Linear, VarBuilder};
use serde::Deserialize;

/// transformers' `hidden_act` of CLIP.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    QuickGelu,
    Gelu,
}

impl Activation {
    pub fn parse(name: &str) -> Option<Activation> {
        match name {
            "quick_gelu" => Some(Activation::QuickGelu),
            "gelu" => Some(Activation::Gelu),
            _ => None,
        }
    }

    fn forward(self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Activation::QuickGelu => x * candle_nn::ops::sigmoid(&(x * 1.702)?)?,
            Activation::Gelu => x.gelu_erf(),
        }
    }
}

fn default_eps() -> f64 {
    1e-5
}

/// The keys of a tower's `config.json` that shape it (others are ignored).
#[derive(Clone, Debug, Deserialize)]
pub struct TowerConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub hidden_act: String,
    #[serde(default = "default_eps")]
    pub layer_norm_eps: f64,
    /// Text: vocabulary and sequence length.
    #[serde(default)]
    pub vocab_size: usize,
    #[serde(default)]
    pub max_position_embeddings: usize,
    /// Vision: image side, patch side, channels.
    #[serde(default)]
    pub image_size: usize,
    #[serde(default)]
    pub patch_size: usize,
    #[serde(default)]
    pub num_channels: Option<usize>,
    #[serde(default)]
    pub projection_dim: usize,
}

impl TowerConfig {
    fn activation(&self) -> candle_core::Result<Activation> {
        Activation::parse(&self.hidden_act).ok_or_else(|| {
            candle_core::Error::Msg(format!(
                "hidden_act \"{}\" is not CLIP's quick_gelu or gelu",
                self.hidden_act
            ))
        })
    }
}

fn linear(vb: &VarBuilder, c_in: usize, c_out: usize) -> candle_core::Result<Linear> {
    candle_nn::linear(c_in, c_out, vb.clone())
}

struct Layer {
    ln1: LayerNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    ln2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

/// The layers shared by both towers.
struct Encoder {
    layers: Vec<Layer>,
    heads: usize,
    act: Activation,
}

impl Encoder {
    fn load(vb: &VarBuilder, cfg: &TowerConfig) -> candle_core::Result<Encoder> {
        let (c, m, eps) = (cfg.hidden_size, cfg.intermediate_size, cfg.layer_norm_eps);
        if cfg.num_attention_heads == 0 || c % cfg.num_attention_heads != 0 {
            candle_core::bail!(
                "hidden_size {c} is not a multiple of num_attention_heads {}",
                cfg.num_attention_heads
            );
        }
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| {
                let vb = vb.pp("layers").pp(i.to_string());
                let a = vb.pp("self_attn");
                Ok(Layer {
                    ln1: candle_nn::layer_norm(c, eps, vb.pp("layer_norm1"))?,
                    q: linear(&a.pp("q_proj"), c, c)?,
                    k: linear(&a.pp("k_proj"), c, c)?,
                    v: linear(&a.pp("v_proj"), c, c)?,
                    out: linear(&a.pp("out_proj"), c, c)?,
                    ln2: candle_nn::layer_norm(c, eps, vb.pp("layer_norm2"))?,
                    fc1: linear(&vb.pp("mlp").pp("fc1"), c, m)?,
                    fc2: linear(&vb.pp("mlp").pp("fc2"), m, c)?,
                })
            })
            .collect::<candle_core::Result<_>>()?;
        Ok(Encoder {
            layers,
            heads: cfg.num_attention_heads,
            act: cfg.activation()?,
        })
    }

    /// `x` `[B, N, C]`; `mask` `[N, N]` added to the attention logits.
    fn forward(&self, x: &Tensor, mask: Option<&Tensor>) -> candle_core::Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let (h, d) = (self.heads, c / self.heads);
        let split = |t: Tensor| t.reshape((b, n, h, d))?.transpose(1, 2)?.contiguous();
        let mut x = x.clone();
        for l in &self.layers {
            let y = l.ln1.forward(&x)?;
            let q = split((l.q.forward(&y)? * (d as f64).powf(-0.5))?)?;
            let k = split(l.k.forward(&y)?)?;
            let v = split(l.v.forward(&y)?)?;
            let mut s = q.matmul(&k.t()?)?;
            if let Some(mask) = mask {
                s = s.broadcast_add(mask)?;
            }
            let o = candle_nn::ops::softmax_last_dim(&s)?.matmul(&v)?;
            let o = o.transpose(1, 2)?.reshape((b, n, c))?;
            x = (l.out.forward(&o)? + x)?;
            let y = l
                .fc2
                .forward(&self.act.forward(&l.fc1.forward(&l.ln2.forward(&x)?)?)?)?;
            x = (y + x)?;
        }
        Ok(x)
    }
}

/// `CLIPTextModel`: token ids to the last hidden state `[B, L, C]`.
pub struct TextTower {
    tokens: Embedding,
    positions: Tensor,
    encoder: Encoder,
    final_norm: LayerNorm,
    pub max_len: usize,
}

impl TextTower {
    /// `vb` at the model's root: `text_model.*` as transformers 4 saves it, or the
    /// same names without the prefix as transformers 5 does.
    pub fn load(vb: &VarBuilder, cfg: &TowerConfig) -> candle_core::Result<TextTower> {
        let vb = if vb.contains_tensor("text_model.embeddings.token_embedding.weight") {
            vb.pp("text_model")
        } else {
            vb.clone()
        };
        let (c, l) = (cfg.hidden_size, cfg.max_position_embeddings);
        let e = vb.pp("embeddings");
        Ok(TextTower {
            tokens: candle_nn::embedding(cfg.vocab_size, c, e.pp("token_embedding"))?,
            positions: e.pp("position_embedding").get((l, c), "weight")?,
            encoder: Encoder::load(&vb.pp("encoder"), cfg)?,
            final_norm: candle_nn::layer_norm(c, cfg.layer_norm_eps, vb.pp("final_layer_norm"))?,
            max_len: l,
        })
    }

    pub fn forward(&self, ids: &[u32], device: &Device) -> candle_core::Result<Tensor> {
        let n = ids.len();
        if n == 0 || n > self.max_len {
            candle_core::bail!("{n} tokens for a text tower of {} positions", self.max_len);
        }
        let ids = Tensor::from_slice(ids, (1, n), device)?;
        let x = self
            .tokens
            .forward(&ids)?
            .broadcast_add(&self.positions.narrow(0, 0, n)?)?;
        let dtype = x.dtype();
        let mask: Vec<f32> = (0..n * n)
            .map(|i| {
                if i % n > i / n {
                    f32::NEG_INFINITY
                } else {
                    0.0
                }
            })
            .collect();
        let mask = Tensor::from_vec(mask, (n, n), device)?.to_dtype(dtype)?;
        self.final_norm
            .forward(&self.encoder.forward(&x, Some(&mask))?)
    }
}

/// `CLIPVisionModelWithProjection`: pixel values `[B, 3, S, S]` to the image embeddings
/// `[B, P]` (the projected, post-normed class token; not normalised to unit length).
pub struct VisionTower {
    patch: Conv2d,
    class: Tensor,
    positions: Tensor,
    pre_norm: LayerNorm,
    encoder: Encoder,
    post_norm: LayerNorm,
    projection: Linear,
    pub image_size: usize,
}

impl VisionTower {
    /// `vb` at the model's root (`vision_model.*`, `visual_projection.weight`).
    pub fn load(vb: &VarBuilder, cfg: &TowerConfig) -> candle_core::Result<VisionTower> {
        let v = vb.pp("vision_model");
        let e = v.pp("embeddings");
        let (c, p, s) = (cfg.hidden_size, cfg.patch_size, cfg.image_size);
        if p == 0 || s % p != 0 {
            candle_core::bail!("image_size {s} is not a multiple of patch_size {p}");
        }
        let n = (s / p) * (s / p) + 1;
        let channels = cfg.num_channels.unwrap_or(3);
        let conv = Conv2dConfig {
            stride: p,
            ..Default::default()
        };
        Ok(VisionTower {
            patch: Conv2d::new(
                e.pp("patch_embedding").get((c, channels, p, p), "weight")?,
                None,
                conv,
            ),
            class: e.get(c, "class_embedding")?,
            positions: e.pp("position_embedding").get((n, c), "weight")?,
            pre_norm: candle_nn::layer_norm(c, cfg.layer_norm_eps, v.pp("pre_layrnorm"))?,
            encoder: Encoder::load(&v.pp("encoder"), cfg)?,
            post_norm: candle_nn::layer_norm(c, cfg.layer_norm_eps, v.pp("post_layernorm"))?,
            projection: candle_nn::linear_no_bias(
                c,
                cfg.projection_dim,
                vb.pp("visual_projection"),
            )?,
            image_size: s,
        })
    }

    pub fn forward(&self, pixels: &Tensor) -> candle_core::Result<Tensor> {
        let b = pixels.dim(0)?;
        let patches = self
            .patch
            .forward(pixels)?
            .flatten_from(2)?
            .transpose(1, 2)?;
        let c = patches.dim(D::Minus1)?;
        let class = self.class.reshape((1, 1, c))?.broadcast_as((b, 1, c))?;
        let x = Tensor::cat(&[&class.to_dtype(patches.dtype())?, &patches], 1)?
            .broadcast_add(&self.positions)?;
        let x = self.encoder.forward(&self.pre_norm.forward(&x)?, None)?;
        let cls = self.post_norm.forward(&x.narrow(1, 0, 1)?.squeeze(1)?)?;
        self.projection.forward(&cls)
    }
}
