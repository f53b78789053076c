//! The zero123 UNet (diffusers' `UNet2DConditionModel`, SD 1.x layout), built here on
//! the CPU kernels the VAE encoder uses: every convolution is a [`FrozenConv`] and every
//! GroupNorm + SiLU a [`NormSilu`] (both ours on the CPU in f32/f64, candle's elsewhere),
//! and the attention is [`attention`]. Same tensor names as diffusers, so it loads the
//! same folders as candle's UNet; the fixtures check it against PyTorch.
//!
//! Architecture: sinusoidal timestep → two linears (SiLU between); `conv_in`; down
//! levels of ResNet blocks (each with the timestep's projection added), each followed
//! on cross-attention levels by a transformer (GroupNorm, `proj_in`, self-attention,
//! cross-attention to the conditioning, GEGLU feed-forward, `proj_out`, residual), and
//! a stride-2 convolution but on the last level; a mid block ResNet, transformer,
//! ResNet; up levels with one more ResNet each, fed the down path's outputs
//! concatenated on channels, and a nearest ×2 upsampling convolution; GroupNorm, SiLU,
//! `conv_out`.

use std::collections::HashMap;

use candle_core::{Module, Tensor, D};
use candle_nn::{GroupNorm, LayerNorm, Linear, VarBuilder};

use super::encoder::{FrozenConv, NormSilu};

/// The transformer's GroupNorm and LayerNorms' eps (fixed in diffusers).
const TRANSFORMER_NORM_EPS: f64 = 1e-6;
const LAYER_NORM_EPS: f64 = 1e-5;

/// One level of the UNet.
#[derive(Clone, Debug)]
pub struct LevelConfig {
    pub channels: usize,
    /// Transformer layers after each ResNet block (None: a level without attention).
    pub transformer_layers: Option<usize>,
    pub heads: usize,
}

/// The UNet's shape.
#[derive(Clone, Debug)]
pub struct UnetConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    pub levels: Vec<LevelConfig>,
    pub layers_per_block: usize,
    pub cross_attention_dim: usize,
    pub flip_sin_to_cos: bool,
    pub freq_shift: f64,
    pub norm_num_groups: usize,
    pub norm_eps: f64,
    pub downsample_padding: usize,
    pub mid_block_scale_factor: f64,
    pub use_linear_projection: bool,
    pub center_input_sample: bool,
    /// GEGLU with the exact (erf) GELU, as diffusers; false: the tanh form, as candle's
    /// UNet (zero123's fixtures check both).
    pub exact_gelu: bool,
}

/// Reference attention (Zero123++): a pass in `Write` mode stores each self-attention's
/// input (after its LayerNorm) under the block's diffusers name
/// (`down_blocks.0.attentions.0.transformer_blocks.0.attn1`); a pass in `Read` mode
/// appends the stored tokens to that self-attention's keys and values.
#[derive(Debug, Default)]
pub enum Reference {
    #[default]
    Off,
    Write(HashMap<String, Tensor>),
    Read(HashMap<String, Tensor>),
}

fn linear(vb: &VarBuilder, c_in: usize, c_out: usize, bias: bool) -> candle_core::Result<Linear> {
    let w = vb.get((c_out, c_in), "weight")?;
    let b = if bias {
        Some(vb.get(c_out, "bias")?)
    } else {
        None
    };
    Ok(Linear::new(w, b))
}

fn layer_norm(vb: &VarBuilder, c: usize) -> candle_core::Result<LayerNorm> {
    Ok(LayerNorm::new(
        vb.get(c, "weight")?,
        vb.get(c, "bias")?,
        LAYER_NORM_EPS,
    ))
}

/// A ResNet block with the timestep: `skip(x) + conv2(ns2(conv1(ns1(x)) + proj(temb)))`,
/// divided by the output scale; `temb` arrives already through SiLU.
struct Resnet {
    norm1: NormSilu,
    conv1: FrozenConv,
    time_emb_proj: Linear,
    norm2: NormSilu,
    conv2: FrozenConv,
    shortcut: Option<FrozenConv>,
    scale: f64,
}

impl Resnet {
    fn load(
        vb: &VarBuilder,
        c_in: usize,
        c_out: usize,
        temb: usize,
        cfg: &UnetConfig,
        scale: f64,
        cpu: bool,
    ) -> candle_core::Result<Resnet> {
        let (g, eps) = (cfg.norm_num_groups, cfg.norm_eps);
        Ok(Resnet {
            norm1: NormSilu::load(&vb.pp("norm1"), g, c_in, eps, cpu)?,
            conv1: FrozenConv::load(&vb.pp("conv1"), c_in, c_out, 3, 1, 1, cpu)?,
            time_emb_proj: linear(&vb.pp("time_emb_proj"), temb, c_out, true)?,
            norm2: NormSilu::load(&vb.pp("norm2"), g, c_out, eps, cpu)?,
            conv2: FrozenConv::load(&vb.pp("conv2"), c_out, c_out, 3, 1, 1, cpu)?,
            shortcut: if c_in != c_out {
                Some(FrozenConv::load(
                    &vb.pp("conv_shortcut"),
                    c_in,
                    c_out,
                    1,
                    0,
                    1,
                    cpu,
                )?)
            } else {
                None
            },
            scale,
        })
    }

    fn forward(&self, x: &Tensor, temb: &Tensor) -> candle_core::Result<Tensor> {
        let h = self.conv1.forward(&self.norm1.forward(x)?)?;
        let t = self
            .time_emb_proj
            .forward(temb)?
            .unsqueeze(2)?
            .unsqueeze(3)?;
        let h = h.broadcast_add(&t)?;
        let h = self.conv2.forward(&self.norm2.forward(&h)?)?;
        let skip = match &self.shortcut {
            Some(conv) => conv.forward(x)?,
            None => x.clone(),
        };
        let out = (skip + h)?;
        if self.scale == 1.0 {
            Ok(out)
        } else {
            out / self.scale
        }
    }
}

/// Multi-head attention of `x` `[B, N, C]` to `context` `[B, M, C_ctx]`.
struct Attention {
    to_q: Linear,
    to_k: Linear,
    to_v: Linear,
    to_out: Linear,
    heads: usize,
}

impl Attention {
    fn load(
        vb: &VarBuilder,
        c: usize,
        c_ctx: usize,
        heads: usize,
    ) -> candle_core::Result<Attention> {
        Ok(Attention {
            to_q: linear(&vb.pp("to_q"), c, c, false)?,
            to_k: linear(&vb.pp("to_k"), c_ctx, c, false)?,
            to_v: linear(&vb.pp("to_v"), c_ctx, c, false)?,
            to_out: linear(&vb.pp("to_out").pp("0"), c, c, true)?,
            heads,
        })
    }

    fn forward(&self, x: &Tensor, context: &Tensor) -> candle_core::Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let m = context.dim(1)?;
        if m == 1 {
            // One key: its softmax weight is exactly 1, so every query gets the value.
            // (zero123's conditioning is one token; this skips the queries and keys.)
            let v = self.to_out.forward(&self.to_v.forward(context)?)?;
            return v.broadcast_as((b, n, c))?.contiguous();
        }
        let h = self.heads;
        let d = c / h;
        // [B, N, C] → [B·H, N, d].
        let split = |t: Tensor, len: usize| -> candle_core::Result<Tensor> {
            t.reshape((b, len, h, d))?
                .transpose(1, 2)?
                .contiguous()?
                .reshape((b * h, len, d))
        };
        let q = split(self.to_q.forward(x)?, n)?;
        let k = split(self.to_k.forward(context)?, m)?;
        let v = split(self.to_v.forward(context)?, m)?;
        let o = attention(&q, &k, &v, (d as f64).powf(-0.5))?;
        let o = o
            .reshape((b, h, n, d))?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b, n, c))?;
        self.to_out.forward(&o)
    }
}

/// `softmax(q kᵀ · scale) v` for `[B, N, d]`, `[B, M, d]`, `[B, M, d]`: on the CPU in
/// f32 our blocked kernel ([`crate::kernels::attention`]), elsewhere candle's ops.
fn attention(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64) -> candle_core::Result<Tensor> {
    if q.device().is_cpu() && q.dtype() == candle_core::DType::F32 {
        let (b, n, d) = q.dims3()?;
        let m = k.dim(1)?;
        let flat = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
        let out = crate::kernels::attention::attention(
            &flat(q)?,
            &flat(k)?,
            &flat(v)?,
            b,
            (n, m, d),
            scale as f32,
        );
        return Tensor::from_vec(out, (b, n, d), q.device());
    }
    let s = (q * scale)?.matmul(&k.t()?)?;
    candle_nn::ops::softmax_last_dim(&s)?.matmul(v)
}

/// diffusers' `BasicTransformerBlock`: self-attention, cross-attention, GEGLU, each
/// after a LayerNorm and added back.
struct TransformerBlock {
    /// diffusers' name of the self-attention, for [`Reference`].
    name: String,
    exact_gelu: bool,
    norm1: LayerNorm,
    attn1: Attention,
    norm2: LayerNorm,
    attn2: Attention,
    norm3: LayerNorm,
    ff_in: Linear,
    ff_out: Linear,
}

impl TransformerBlock {
    fn load(
        vb: &VarBuilder,
        name: String,
        c: usize,
        cfg: &UnetConfig,
        heads: usize,
    ) -> candle_core::Result<TransformerBlock> {
        let c_ctx = cfg.cross_attention_dim;
        Ok(TransformerBlock {
            name,
            exact_gelu: cfg.exact_gelu,
            norm1: layer_norm(&vb.pp("norm1"), c)?,
            attn1: Attention::load(&vb.pp("attn1"), c, c, heads)?,
            norm2: layer_norm(&vb.pp("norm2"), c)?,
            attn2: Attention::load(&vb.pp("attn2"), c, c_ctx, heads)?,
            norm3: layer_norm(&vb.pp("norm3"), c)?,
            ff_in: linear(&vb.pp("ff").pp("net").pp("0").pp("proj"), c, 8 * c, true)?,
            ff_out: linear(&vb.pp("ff").pp("net").pp("2"), 4 * c, c, true)?,
        })
    }

    fn forward(
        &self,
        x: &Tensor,
        context: &Tensor,
        reference: &mut Reference,
    ) -> candle_core::Result<Tensor> {
        let n = self.norm1.forward(x)?;
        let own = match reference {
            Reference::Off => n.clone(),
            Reference::Write(store) => {
                store.insert(self.name.clone(), n.clone());
                n.clone()
            }
            Reference::Read(store) => {
                let r = store.get(&self.name).ok_or_else(|| {
                    candle_core::Error::Msg(format!("no reference tokens for {}", self.name))
                })?;
                Tensor::cat(&[&n, r], 1)?
            }
        };
        let x = (self.attn1.forward(&n, &own)? + x)?;
        let x = (self.attn2.forward(&self.norm2.forward(&x)?, context)? + x)?;
        // GEGLU: the first half times GELU of the second.
        let h = self.ff_in.forward(&self.norm3.forward(&x)?)?;
        let half = h.dim(D::Minus1)? / 2;
        let gate = h.narrow(D::Minus1, half, half)?;
        let gate = if self.exact_gelu {
            gate.gelu_erf()?
        } else {
            gate.gelu()?
        };
        let h = (h.narrow(D::Minus1, 0, half)? * gate)?;
        self.ff_out.forward(&h)? + x
    }
}

/// The 1×1 projection in or out of a transformer: a convolution or (linear projection)
/// a linear layer on `[B, H·W, C]`.
enum Projection {
    Conv(FrozenConv),
    Linear(Linear),
}

/// diffusers' `Transformer2DModel` over `[B, C, H, W]`.
struct Transformer {
    norm: GroupNorm,
    proj_in: Projection,
    blocks: Vec<TransformerBlock>,
    proj_out: Projection,
}

impl Transformer {
    fn load(
        vb: &VarBuilder,
        name: &str,
        c: usize,
        layers: usize,
        heads: usize,
        cfg: &UnetConfig,
        cpu: bool,
    ) -> candle_core::Result<Transformer> {
        let proj = |name: &str| -> candle_core::Result<Projection> {
            if cfg.use_linear_projection {
                Ok(Projection::Linear(linear(&vb.pp(name), c, c, true)?))
            } else {
                Ok(Projection::Conv(FrozenConv::load(
                    &vb.pp(name),
                    c,
                    c,
                    1,
                    0,
                    1,
                    cpu,
                )?))
            }
        };
        let norm = GroupNorm::new(
            vb.pp("norm").get(c, "weight")?,
            vb.pp("norm").get(c, "bias")?,
            c,
            cfg.norm_num_groups,
            TRANSFORMER_NORM_EPS,
        )?;
        let blocks = (0..layers)
            .map(|i| {
                let vb = vb.pp("transformer_blocks").pp(i.to_string());
                let name = format!("{name}.transformer_blocks.{i}.attn1");
                TransformerBlock::load(&vb, name, c, cfg, heads)
            })
            .collect::<candle_core::Result<_>>()?;
        Ok(Transformer {
            norm,
            proj_in: proj("proj_in")?,
            blocks,
            proj_out: proj("proj_out")?,
        })
    }

    fn forward(
        &self,
        x: &Tensor,
        context: &Tensor,
        reference: &mut Reference,
    ) -> candle_core::Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        let to_tokens = |t: Tensor| t.permute((0, 2, 3, 1))?.reshape((b, h * w, c));
        let to_image = |t: Tensor| t.reshape((b, h, w, c))?.permute((0, 3, 1, 2))?.contiguous();
        let n = self.norm.forward(x)?;
        let mut t = match &self.proj_in {
            Projection::Conv(conv) => to_tokens(conv.forward(&n)?)?,
            Projection::Linear(l) => l.forward(&to_tokens(n)?)?,
        };
        for block in &self.blocks {
            t = block.forward(&t, context, reference)?;
        }
        let out = match &self.proj_out {
            Projection::Conv(conv) => conv.forward(&to_image(t)?)?,
            Projection::Linear(l) => to_image(l.forward(&t)?)?,
        };
        out + x
    }
}

/// A down or up level: ResNet blocks each with an optional transformer, then the
/// resampling convolution.
struct Level {
    resnets: Vec<Resnet>,
    transformers: Vec<Transformer>,
    resample: Option<FrozenConv>,
}

impl Level {
    fn block(
        &self,
        i: usize,
        x: &Tensor,
        temb: &Tensor,
        context: &Tensor,
        reference: &mut Reference,
    ) -> candle_core::Result<Tensor> {
        let h = self.resnets[i].forward(x, temb)?;
        match self.transformers.get(i) {
            Some(t) => t.forward(&h, context, reference),
            None => Ok(h),
        }
    }
}

/// The UNet.
pub struct Unet {
    cfg: UnetConfig,
    time_1: Linear,
    time_2: Linear,
    conv_in: FrozenConv,
    down: Vec<Level>,
    mid: (Resnet, Transformer, Resnet),
    up: Vec<Level>,
    norm_out: NormSilu,
    conv_out: FrozenConv,
}

impl Unet {
    /// Builds the UNet from `vb` at the UNet's root; `cpu` selects our CPU kernels.
    pub fn load(vb: &VarBuilder, cfg: UnetConfig, cpu: bool) -> candle_core::Result<Unet> {
        let levels = &cfg.levels;
        let n = levels.len();
        if n == 0 {
            candle_core::bail!("the UNet has no blocks");
        }
        let c0 = levels[0].channels;
        let top = &levels[n - 1];
        let temb = 4 * c0;
        let te = vb.pp("time_embedding");
        let time_1 = linear(&te.pp("linear_1"), c0, temb, true)?;
        let time_2 = linear(&te.pp("linear_2"), temb, temb, true)?;
        let conv_in = FrozenConv::load(&vb.pp("conv_in"), cfg.in_channels, c0, 3, 1, 1, cpu)?;
        let transformers = |vb: &VarBuilder, name: &str, level: &LevelConfig, count: usize| {
            (0..count)
                .filter_map(|j| {
                    level.transformer_layers.map(|layers| {
                        let vb = vb.pp("attentions").pp(j.to_string());
                        let name = format!("{name}.attentions.{j}");
                        let (c, heads) = (level.channels, level.heads);
                        Transformer::load(&vb, &name, c, layers, heads, &cfg, cpu)
                    })
                })
                .collect::<candle_core::Result<Vec<_>>>()
        };
        let mut down = Vec::with_capacity(n);
        for (i, level) in levels.iter().enumerate() {
            let vb = vb.pp("down_blocks").pp(i.to_string());
            let c_in = if i == 0 { c0 } else { levels[i - 1].channels };
            let resnets = (0..cfg.layers_per_block)
                .map(|j| {
                    let c = if j == 0 { c_in } else { level.channels };
                    let vb = vb.pp("resnets").pp(j.to_string());
                    Resnet::load(&vb, c, level.channels, temb, &cfg, 1.0, cpu)
                })
                .collect::<candle_core::Result<_>>()?;
            let resample = if i + 1 < n {
                let vb = vb.pp("downsamplers").pp("0").pp("conv");
                let (c, p) = (level.channels, cfg.downsample_padding.min(1));
                Some(FrozenConv::load(&vb, c, c, 3, p, 2, cpu)?)
            } else {
                None
            };
            down.push(Level {
                resnets,
                transformers: transformers(
                    &vb,
                    &format!("down_blocks.{i}"),
                    level,
                    cfg.layers_per_block,
                )?,
                resample,
            });
        }
        let mid_vb = vb.pp("mid_block");
        let s = cfg.mid_block_scale_factor;
        let c = top.channels;
        let mid = (
            Resnet::load(&mid_vb.pp("resnets").pp("0"), c, c, temb, &cfg, s, cpu)?,
            Transformer::load(
                &mid_vb.pp("attentions").pp("0"),
                "mid_block.attentions.0",
                c,
                top.transformer_layers.unwrap_or(1),
                top.heads,
                &cfg,
                cpu,
            )?,
            Resnet::load(&mid_vb.pp("resnets").pp("1"), c, c, temb, &cfg, s, cpu)?,
        );
        let mut up = Vec::with_capacity(n);
        for i in 0..n {
            let vb = vb.pp("up_blocks").pp(i.to_string());
            let level = &levels[n - 1 - i];
            let prev = if i == 0 {
                top.channels
            } else {
                levels[n - i].channels
            };
            let skip_last = levels[(n - 1 - i).saturating_sub(1)].channels;
            let count = cfg.layers_per_block + 1;
            let resnets = (0..count)
                .map(|j| {
                    let c_in = if j == 0 { prev } else { level.channels };
                    let skip = if j + 1 == count {
                        skip_last
                    } else {
                        level.channels
                    };
                    let vb = vb.pp("resnets").pp(j.to_string());
                    Resnet::load(&vb, c_in + skip, level.channels, temb, &cfg, 1.0, cpu)
                })
                .collect::<candle_core::Result<_>>()?;
            let resample = if i + 1 < n {
                let vb = vb.pp("upsamplers").pp("0").pp("conv");
                let c = level.channels;
                Some(FrozenConv::load(&vb, c, c, 3, 1, 1, cpu)?)
            } else {
                None
            };
            up.push(Level {
                resnets,
                transformers: transformers(&vb, &format!("up_blocks.{i}"), level, count)?,
                resample,
            });
        }
        let norm_out = NormSilu::load(
            &vb.pp("conv_norm_out"),
            cfg.norm_num_groups,
            c0,
            cfg.norm_eps,
            cpu,
        )?;
        let conv_out = FrozenConv::load(&vb.pp("conv_out"), c0, cfg.out_channels, 3, 1, 1, cpu)?;
        Ok(Unet {
            cfg,
            time_1,
            time_2,
            conv_in,
            down,
            mid,
            up,
            norm_out,
            conv_out,
        })
    }

    /// The sinusoidal timestep embedding `[B, C0]` (diffusers' `get_timestep_embedding`
    /// with max period 10⁴), computed in f64.
    fn timestep(&self, t: f64, batch: usize, x: &Tensor) -> candle_core::Result<Tensor> {
        let half = self.cfg.levels[0].channels / 2;
        let freq = |i: usize| {
            (-(10_000f64.ln()) * i as f64 / (half as f64 - self.cfg.freq_shift)).exp() * t
        };
        let sin: Vec<f64> = (0..half).map(|i| freq(i).sin()).collect();
        let cos: Vec<f64> = (0..half).map(|i| freq(i).cos()).collect();
        let row: Vec<f64> = if self.cfg.flip_sin_to_cos {
            [cos, sin].concat()
        } else {
            [sin, cos].concat()
        };
        let row = Tensor::from_vec(row, (1, 2 * half), x.device())?.to_dtype(x.dtype())?;
        row.broadcast_as((batch, 2 * half))?.contiguous()
    }

    /// The predicted noise for `x` `[B, C_in, H, W]` at timestep `t`, conditioned on
    /// `context` `[B, M, C_ctx]`.
    pub fn forward(&self, x: &Tensor, t: f64, context: &Tensor) -> candle_core::Result<Tensor> {
        self.forward_with(x, t, context, &mut Reference::Off)
    }

    /// [`Unet::forward`] with reference attention.
    pub fn forward_with(
        &self,
        x: &Tensor,
        t: f64,
        context: &Tensor,
        reference: &mut Reference,
    ) -> candle_core::Result<Tensor> {
        let b = x.dim(0)?;
        let x = if self.cfg.center_input_sample {
            ((x * 2.0)? - 1.0)?
        } else {
            x.clone()
        };
        let emb = self.timestep(t, b, &x)?;
        let emb = self.time_2.forward(&self.time_1.forward(&emb)?.silu()?)?;
        // Every ResNet block applies SiLU to the embedding first: once here.
        let temb = emb.silu()?;
        let mut h = self.conv_in.forward(&x)?;
        let mut skips = vec![h.clone()];
        for level in &self.down {
            for i in 0..level.resnets.len() {
                h = level.block(i, &h, &temb, context, reference)?;
                skips.push(h.clone());
            }
            if let Some(conv) = &level.resample {
                if self.cfg.downsample_padding == 0 {
                    // diffusers pads right and bottom by one for padding 0.
                    h = h.pad_with_zeros(3, 0, 1)?.pad_with_zeros(2, 0, 1)?;
                }
                h = conv.forward(&h)?;
                skips.push(h.clone());
            }
        }
        let (r0, tr, r1) = &self.mid;
        h = r1.forward(
            &tr.forward(&r0.forward(&h, &temb)?, context, reference)?,
            &temb,
        )?;
        for level in &self.up {
            for i in 0..level.resnets.len() {
                let skip = skips.pop().expect("one skip per up ResNet");
                let x = Tensor::cat(&[&h, &skip], 1)?;
                h = level.block(i, &x, &temb, context, reference)?;
            }
            if let Some(conv) = &level.resample {
                // Up to the next skip's size (the down path may have rounded down).
                let (_, _, sh, sw) = skips.last().expect("a skip below").dims4()?;
                h = conv.forward(&h.upsample_nearest2d(sh, sw)?)?;
            }
        }
        self.conv_out.forward(&self.norm_out.forward(&h)?)
    }
}
