//! The VAE encoder, built here rather than taken from candle, for one reason: SDS sends
//! its gradient back to the rendered image through the encoder, and candle's backward of
//! a convolution always computes the kernel's gradient too (frozen weights here) and
//! does the input's with a naive CPU transposed convolution. On the CPU every
//! convolution of this encoder is a [`FrozenConv`] and every GroupNorm + SiLU a
//! `NormSilu`, both our kernels (`crate::kernels`) whose backward computes the input
//! gradient only (the convolution's by col2im), and each ResNet block runs as one op
//! whose backward goes straight through its five parts.
//!
//! Architecture (diffusers' `Encoder` with `DownEncoderBlock2D`s, SD 1.x): `conv_in`;
//! per level `layers_per_block` ResNet blocks, then a stride-2 convolution after
//! padding right and bottom by one (all levels but the last); a mid block of ResNet,
//! single-head self-attention, ResNet; GroupNorm, SiLU, `conv_out` to mean and
//! log-variance; `quant_conv`. Only the mean is kept, so only the mean's rows of
//! `quant_conv` are used. GroupNorm eps is 1e-6 throughout.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Module, Shape, Tensor, WithDType};
use candle_nn::{GroupNorm, VarBuilder};
use candle_transformers::models::stable_diffusion::attention::{
    AttentionBlock, AttentionBlockConfig,
};

use crate::kernels::conv::{self as conv_cpu, ConvShape};
use crate::kernels::group_norm::{self, NormShape};
use crate::kernels::Element;

const NORM_EPS: f64 = 1e-6;

/// A convolution with frozen weights (square kernel, symmetric padding and optionally
/// more after the last row and column, no dilation or groups).
pub struct FrozenConv {
    /// candle's kernel and bias, kept only where our kernels do not run (they hold their
    /// own copy: the UNet's weights are gigabytes).
    candle: Option<(Tensor, Option<Tensor>)>,
    padding: usize,
    pad_end: usize,
    stride: usize,
    /// Our CPU kernels' copy of the weights (f32 or f64 on the CPU, when asked for): the
    /// op's forward and its input-only backward.
    cpu: Option<CpuConv>,
}

impl FrozenConv {
    /// A convolution of `kernel` `[C_out, C_in, k, k]`; `cpu_kernels` runs it with
    /// our CPU kernels, whose backward skips the kernel gradient (f32 and f64 on the
    /// CPU; otherwise candle's convolution and autograd).
    pub fn new(
        kernel: Tensor,
        bias: Option<Tensor>,
        padding: usize,
        stride: usize,
        cpu_kernels: bool,
    ) -> candle_core::Result<FrozenConv> {
        let (c_out, c_in, k_h, k_w) = kernel.dims4()?;
        if k_h != k_w || padding >= k_h || stride == 0 {
            candle_core::bail!(
                "FrozenConv takes a square kernel with padding below its size and stride ≥ 1, \
                 got {k_h}x{k_w}, padding {padding}, stride {stride}"
            );
        }
        let weights = match kernel.dtype() {
            _ if !(cpu_kernels && kernel.device().is_cpu()) => None,
            DType::F32 => Some(CpuWeights::F32(Weights::new(&kernel, bias.as_ref())?)),
            DType::F64 => Some(CpuWeights::F64(Weights::new(&kernel, bias.as_ref())?)),
            _ => None,
        };
        let cpu = weights.map(|weights| CpuConv {
            weights: Arc::new(weights),
            c_out,
            c_in,
            k: k_h,
            padding,
            pad_end: 0,
            stride,
        });
        Ok(FrozenConv {
            candle: if cpu.is_some() {
                None
            } else {
                Some((kernel, bias))
            },
            padding,
            pad_end: 0,
            stride,
            cpu,
        })
    }

    /// The same convolution with `pad_end` more zero rows and columns after the input's
    /// last (diffusers' downsamplers pad right and bottom by one, then convolve with
    /// padding 0); our kernel reads them as zeros instead of copying the input padded.
    pub(super) fn padded_at_end(mut self, pad_end: usize) -> FrozenConv {
        self.pad_end = pad_end;
        if let Some(cpu) = &mut self.cpu {
            cpu.pad_end = pad_end;
        }
        self
    }

    /// Loads `{vb}.weight` `[C_out, C_in, k, k]` and `{vb}.bias`.
    pub(super) fn load(
        vb: &VarBuilder,
        c_in: usize,
        c_out: usize,
        k: usize,
        padding: usize,
        stride: usize,
        cpu_kernels: bool,
    ) -> candle_core::Result<FrozenConv> {
        let kernel = vb.get((c_out, c_in, k, k), "weight")?;
        let bias = vb.get(c_out, "bias")?;
        FrozenConv::new(kernel, Some(bias), padding, stride, cpu_kernels)
    }
}

impl Module for FrozenConv {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match (&self.cpu, &self.candle) {
            // Recorded for the backward only when `x` is tracked; a dtype other than the
            // kernel's is refused by the op.
            (Some(op), _) => x.contiguous()?.apply_op1(op.clone()),
            (None, Some((kernel, bias))) => {
                let x =
                    &x.pad_with_zeros(3, 0, self.pad_end)?
                        .pad_with_zeros(2, 0, self.pad_end)?;
                let y = x.conv2d(kernel, self.padding, self.stride, 1, 1)?;
                match bias {
                    Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?),
                    None => Ok(y),
                }
            }
            (None, None) => unreachable!("a FrozenConv keeps candle's weights without ours"),
        }
    }
}

/// Where a contiguous input of `op` lies in its storage.
fn contiguous_range(layout: &Layout, op: &str) -> candle_core::Result<std::ops::Range<usize>> {
    layout
        .contiguous_offsets()
        .map(|(start, end)| start..end)
        .ok_or_else(|| candle_core::Error::Msg(format!("{op}: the input is not contiguous")))
}

/// `f` of a CPU tensor's values in place (made contiguous first if need be): the
/// backward ops read their gradients and saved inputs without copying them out.
fn with_cpu_slice<T: WithDType, R>(
    t: &Tensor,
    op: &str,
    f: impl FnOnce(&[T]) -> R,
) -> candle_core::Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    let candle_core::Storage::Cpu(storage) = &*storage else {
        candle_core::bail!("{op}: the tensor is not on the CPU");
    };
    Ok(f(&storage.as_slice::<T>()?[contiguous_range(layout, op)?]))
}

/// A kernel, its layout for the input gradient (made at the first backward: the UNet
/// never needs it) and the bias, as plain buffers.
struct Weights<T> {
    kernel: Vec<T>,
    backward: std::sync::OnceLock<Vec<T>>,
    bias: Option<Vec<T>>,
}

impl<T: Element + WithDType> Weights<T> {
    fn new(kernel: &Tensor, bias: Option<&Tensor>) -> candle_core::Result<Weights<T>> {
        let kernel: Vec<T> = kernel.flatten_all()?.to_vec1()?;
        Ok(Weights {
            backward: std::sync::OnceLock::new(),
            kernel,
            bias: bias.map(|b| b.to_vec1()).transpose()?,
        })
    }
}

enum CpuWeights {
    F32(Weights<f32>),
    F64(Weights<f64>),
}

/// The element types our CPU ops run on, with typed access to their weights.
trait CpuElement: Element + WithDType {
    fn conv(w: &CpuWeights) -> candle_core::Result<&Weights<Self>>;
    fn norm(p: &NormParams) -> candle_core::Result<(&[Self], &[Self])>;
}

macro_rules! cpu_element {
    ($t:ty, $v:ident) => {
        impl CpuElement for $t {
            fn conv(w: &CpuWeights) -> candle_core::Result<&Weights<$t>> {
                match w {
                    CpuWeights::$v(w) => Ok(w),
                    _ => candle_core::bail!(
                        "FrozenConv: the input's dtype differs from the kernel's"
                    ),
                }
            }
            fn norm(p: &NormParams) -> candle_core::Result<(&[$t], &[$t])> {
                match p {
                    NormParams::$v(g, b) => Ok((g, b)),
                    _ => {
                        candle_core::bail!("GroupNorm: the input's dtype differs from the weights'")
                    }
                }
            }
        }
    };
}
cpu_element!(f32, F32);
cpu_element!(f64, F64);

/// The op of a CPU [`FrozenConv`]: our convolution forward, and a backward that is the
/// input gradient only (the weights are frozen).
#[derive(Clone)]
struct CpuConv {
    weights: Arc<CpuWeights>,
    c_out: usize,
    c_in: usize,
    k: usize,
    padding: usize,
    pad_end: usize,
    stride: usize,
}

impl CpuConv {
    fn shape(&self, dims: &[usize]) -> candle_core::Result<(usize, ConvShape)> {
        let &[b, c_in, h, w] = dims else {
            candle_core::bail!("FrozenConv: input of shape {dims:?}, expected [B, C, H, W]");
        };
        let pad = 2 * self.padding + self.pad_end;
        if c_in != self.c_in || h + pad < self.k || w + pad < self.k {
            candle_core::bail!(
                "FrozenConv: input of shape {dims:?} for a kernel [{}, {}, {k}, {k}] with \
                 padding {} (and {} after the end)",
                self.c_out,
                self.c_in,
                self.padding,
                self.pad_end,
                k = self.k
            );
        }
        Ok((
            b,
            ConvShape {
                c_in,
                h,
                w,
                c_out: self.c_out,
                k: self.k,
                padding: self.padding,
                pad_end: self.pad_end,
                stride: self.stride,
                dilation: 1,
            },
        ))
    }

    fn forward<T: Element>(
        weights: &Weights<T>,
        x: &[T],
        b: usize,
        s: &ConvShape,
    ) -> (Vec<T>, Shape) {
        let mut out = vec![T::ZERO; b * s.c_out * s.out_h() * s.out_w()];
        conv_cpu::conv2d_into(x, b, &weights.kernel, weights.bias.as_deref(), s, &mut out);
        (out, Shape::from((b, s.c_out, s.out_h(), s.out_w())))
    }

    fn input_grad<T: Element>(weights: &Weights<T>, g: &[T], b: usize, s: &ConvShape) -> Vec<T> {
        let backward = weights
            .backward
            .get_or_init(|| conv_cpu::backward_kernel(&weights.kernel, s));
        let mut out = vec![T::ZERO; b * s.c_in * s.h * s.w];
        conv_cpu::conv2d_input_grad_into(g, b, backward, s, &mut out);
        out
    }
}

/// The `CustomOp1` of a CPU op whose work is its typed `run_forward::<T>` and
/// `run_backward::<T>` (f32 or f64, through [`CpuElement`]): one dispatch on the dtype.
macro_rules! typed_cpu_op {
    ($op:ty, $name:literal) => {
        impl CustomOp1 for $op {
            fn name(&self) -> &'static str {
                $name
            }

            fn cpu_fwd(
                &self,
                storage: &CpuStorage,
                layout: &Layout,
            ) -> candle_core::Result<(CpuStorage, Shape)> {
                match storage {
                    CpuStorage::F32(x) => self.run_forward(x, layout),
                    CpuStorage::F64(x) => self.run_forward(x, layout),
                    _ => candle_core::bail!("{}: the input is neither f32 nor f64", $name),
                }
            }

            fn bwd(
                &self,
                arg: &Tensor,
                _res: &Tensor,
                grad: &Tensor,
            ) -> candle_core::Result<Option<Tensor>> {
                Ok(Some(match arg.dtype() {
                    DType::F32 => self.run_backward::<f32>(arg, grad)?,
                    DType::F64 => self.run_backward::<f64>(arg, grad)?,
                    other => candle_core::bail!("{}: f32 or f64 input, got {other:?}", $name),
                }))
            }
        }
    };
}

typed_cpu_op!(CpuConv, "frozen-conv2d");

impl CpuConv {
    fn run_forward<T: CpuElement>(
        &self,
        x: &[T],
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (b, s) = self.shape(layout.dims())?;
        let x = &x[contiguous_range(layout, self.name())?];
        let (out, shape) = CpuConv::forward(T::conv(&self.weights)?, x, b, &s);
        Ok((T::to_cpu_storage_owned(out), shape))
    }

    fn run_backward<T: CpuElement>(
        &self,
        arg: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Tensor> {
        let (b, s) = self.shape(arg.dims())?;
        let weights = T::conv(&self.weights)?;
        let dx = with_cpu_slice(grad, self.name(), |g| {
            CpuConv::input_grad(weights, g, b, &s)
        })?;
        Tensor::from_vec(dx, (b, s.c_in, s.h, s.w), grad.device())
    }
}

/// GroupNorm then SiLU: on the CPU (when asked for) our fused op, whose backward is the
/// input gradient only; otherwise candle's modules.
pub(super) struct NormSilu {
    norm: GroupNorm,
    cpu: Option<CpuNormSilu>,
}

impl NormSilu {
    pub(super) fn load(
        vb: &VarBuilder,
        groups: usize,
        channels: usize,
        eps: f64,
        cpu_kernels: bool,
    ) -> candle_core::Result<NormSilu> {
        let gamma = vb.get_with_hints(channels, "weight", candle_nn::Init::Const(1.0))?;
        let beta = vb.get(channels, "bias")?;
        let params = match gamma.dtype() {
            _ if !(cpu_kernels && gamma.device().is_cpu()) => None,
            DType::F32 => Some(NormParams::F32(gamma.to_vec1()?, beta.to_vec1()?)),
            DType::F64 => Some(NormParams::F64(gamma.to_vec1()?, beta.to_vec1()?)),
            _ => None,
        };
        let cpu = params.map(|params| CpuNormSilu {
            params: Arc::new(params),
            channels,
            groups,
            eps,
        });
        Ok(NormSilu {
            norm: GroupNorm::new(gamma, beta, channels, groups, eps)?,
            cpu,
        })
    }
}

impl Module for NormSilu {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match &self.cpu {
            Some(op) if x.device().is_cpu() && x.dtype() == op.dtype() => {
                x.contiguous()?.apply_op1(op.clone())
            }
            _ => candle_nn::ops::silu(&self.norm.forward(x)?),
        }
    }
}

/// γ and β as plain buffers.
enum NormParams {
    F32(Vec<f32>, Vec<f32>),
    F64(Vec<f64>, Vec<f64>),
}

/// The op of a CPU [`NormSilu`].
#[derive(Clone)]
struct CpuNormSilu {
    params: Arc<NormParams>,
    channels: usize,
    groups: usize,
    eps: f64,
}

impl CpuNormSilu {
    fn dtype(&self) -> DType {
        match self.params.as_ref() {
            NormParams::F32(..) => DType::F32,
            NormParams::F64(..) => DType::F64,
        }
    }

    fn shape(&self, dims: &[usize]) -> candle_core::Result<NormShape> {
        match dims {
            [_, c, h, w] if *c == self.channels => Ok(NormShape {
                channels: self.channels,
                groups: self.groups,
                pixels: h * w,
                eps: self.eps,
            }),
            _ => candle_core::bail!(
                "GroupNorm: input of shape {dims:?}, expected [B, {}, H, W]",
                self.channels
            ),
        }
    }
}

typed_cpu_op!(CpuNormSilu, "group-norm-silu");

impl CpuNormSilu {
    fn run_forward<T: CpuElement>(
        &self,
        x: &[T],
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let s = self.shape(layout.dims())?;
        let (gamma, beta) = T::norm(&self.params)?;
        let x = &x[contiguous_range(layout, self.name())?];
        let out = group_norm::forward(x, gamma, beta, &s);
        Ok((T::to_cpu_storage_owned(out), layout.shape().clone()))
    }

    fn run_backward<T: CpuElement>(
        &self,
        arg: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Tensor> {
        let s = self.shape(arg.dims())?;
        let (gamma, beta) = T::norm(&self.params)?;
        let dx = with_cpu_slice(arg, self.name(), |x| {
            with_cpu_slice(grad, self.name(), |g| {
                group_norm::input_grad(x, gamma, beta, g, &s)
            })
        })??;
        Tensor::from_vec(dx, arg.shape(), arg.device())
    }
}

/// A ResNet block without time embedding: `x + conv2(silu(norm2(conv1(silu(norm1(x))))))`,
/// the skip through a 1×1 convolution when the channel count changes.
struct ResnetBlock {
    norm1: NormSilu,
    conv1: FrozenConv,
    norm2: NormSilu,
    conv2: FrozenConv,
    shortcut: Option<FrozenConv>,
}

impl ResnetBlock {
    fn load(
        vb: &VarBuilder,
        c_in: usize,
        c_out: usize,
        groups: usize,
        cpu_kernels: bool,
    ) -> candle_core::Result<ResnetBlock> {
        Ok(ResnetBlock {
            norm1: NormSilu::load(&vb.pp("norm1"), groups, c_in, NORM_EPS, cpu_kernels)?,
            conv1: FrozenConv::load(&vb.pp("conv1"), c_in, c_out, 3, 1, 1, cpu_kernels)?,
            norm2: NormSilu::load(&vb.pp("norm2"), groups, c_out, NORM_EPS, cpu_kernels)?,
            conv2: FrozenConv::load(&vb.pp("conv2"), c_out, c_out, 3, 1, 1, cpu_kernels)?,
            shortcut: if c_in != c_out {
                Some(FrozenConv::load(
                    &vb.pp("conv_shortcut"),
                    c_in,
                    c_out,
                    1,
                    0,
                    1,
                    cpu_kernels,
                )?)
            } else {
                None
            },
        })
    }
}

impl ResnetBlock {
    /// The block as one op, where all its parts run on our CPU kernels in `x`'s dtype.
    fn cpu_op(&self, x: &Tensor) -> Option<CpuResnet> {
        let norm = |n: &NormSilu| n.cpu.clone().filter(|op| op.dtype() == x.dtype());
        let shortcut = match &self.shortcut {
            Some(conv) => Some(conv.cpu.clone()?),
            None => None,
        };
        x.device().is_cpu().then_some(())?;
        Some(CpuResnet {
            norm1: norm(&self.norm1)?,
            conv1: self.conv1.cpu.clone()?,
            norm2: norm(&self.norm2)?,
            conv2: self.conv2.cpu.clone()?,
            shortcut,
            saved: Arc::new(std::sync::Mutex::new(None)),
        })
    }
}

impl Module for ResnetBlock {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        if let Some(op) = self.cpu_op(x) {
            return x.contiguous()?.apply_op1(op);
        }
        let h = self.norm1.forward(x)?.apply(&self.conv1)?;
        let h = self.norm2.forward(&h)?.apply(&self.conv2)?;
        let skip = match &self.shortcut {
            Some(conv) => conv.forward(x)?,
            None => x.clone(),
        };
        skip + h
    }
}

/// A whole [`ResnetBlock`] as one op on our CPU kernels. Through candle each of its
/// five ops would have its own backward node, and candle's backward allocates, zeroes
/// and adds a gradient tensor for every node (the encoder's largest are 32 MiB); here
/// the backward runs straight through, from the one tensor the forward keeps: the
/// first convolution's output, the second norm's input (the first norm's is the op's
/// input).
#[derive(Clone)]
struct CpuResnet {
    norm1: CpuNormSilu,
    conv1: CpuConv,
    norm2: CpuNormSilu,
    conv2: CpuConv,
    shortcut: Option<CpuConv>,
    /// The first convolution's output, kept by the forward for the backward.
    saved: Arc<std::sync::Mutex<Option<CpuStorage>>>,
}

impl CpuResnet {
    /// The block's output and the first convolution's output.
    fn forward<T: CpuElement>(
        &self,
        x: &[T],
        dims: &[usize],
    ) -> candle_core::Result<(Vec<T>, Vec<T>)> {
        let (b, s1) = self.conv1.shape(dims)?;
        let (g1, b1) = T::norm(&self.norm1.params)?;
        let h1 = group_norm::forward(x, g1, b1, &self.norm1.shape(dims)?);
        let (c1, _) = CpuConv::forward(T::conv(&self.conv1.weights)?, &h1, b, &s1);
        let mid = [b, s1.c_out, s1.out_h(), s1.out_w()];
        let (b2, s2) = self.conv2.shape(&mid)?;
        let (g2, bt2) = T::norm(&self.norm2.params)?;
        let h2 = group_norm::forward(&c1, g2, bt2, &self.norm2.shape(&mid)?);
        let (mut out, _) = CpuConv::forward(T::conv(&self.conv2.weights)?, &h2, b2, &s2);
        match &self.shortcut {
            Some(conv) => {
                let (b, s) = conv.shape(dims)?;
                let (skip, _) = CpuConv::forward(T::conv(&conv.weights)?, x, b, &s);
                out.iter_mut().zip(&skip).for_each(|(o, &v)| *o = *o + v);
            }
            None => out.iter_mut().zip(x).for_each(|(o, &v)| *o = *o + v),
        }
        Ok((out, c1))
    }

    /// `∂L/∂x` from the output's gradient `g`, the input `x` and the first
    /// convolution's output `c1`.
    fn input_grad<T: CpuElement>(
        &self,
        x: &[T],
        c1: &[T],
        g: &[T],
        dims: &[usize],
    ) -> candle_core::Result<Vec<T>> {
        let (b, s1) = self.conv1.shape(dims)?;
        let mid = [b, s1.c_out, s1.out_h(), s1.out_w()];
        let (_, s2) = self.conv2.shape(&mid)?;
        let d_h2 = CpuConv::input_grad(T::conv(&self.conv2.weights)?, g, b, &s2);
        let (g2, bt2) = T::norm(&self.norm2.params)?;
        let d_c1 = group_norm::input_grad(c1, g2, bt2, &d_h2, &self.norm2.shape(&mid)?);
        let d_h1 = CpuConv::input_grad(T::conv(&self.conv1.weights)?, &d_c1, b, &s1);
        let (g1, b1) = T::norm(&self.norm1.params)?;
        let mut dx = group_norm::input_grad(x, g1, b1, &d_h1, &self.norm1.shape(dims)?);
        match &self.shortcut {
            Some(conv) => {
                let (_, s) = conv.shape(dims)?;
                let d_skip = CpuConv::input_grad(T::conv(&conv.weights)?, g, b, &s);
                dx.iter_mut().zip(&d_skip).for_each(|(d, &v)| *d = *d + v);
            }
            None => dx.iter_mut().zip(g).for_each(|(d, &v)| *d = *d + v),
        }
        Ok(dx)
    }

    fn run_forward<T: CpuElement>(
        &self,
        x: &[T],
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = &x[contiguous_range(layout, self.name())?];
        let (out, c1) = self.forward(x, layout.dims())?;
        // Both convolutions keep the size (3×3, padding 1, stride 1).
        let (b, s) = self.conv1.shape(layout.dims())?;
        *self.saved.lock().map_err(|_| poisoned())? = Some(T::to_cpu_storage_owned(c1));
        Ok((
            T::to_cpu_storage_owned(out),
            Shape::from((b, self.conv2.c_out, s.out_h(), s.out_w())),
        ))
    }

    fn run_backward<T: CpuElement>(
        &self,
        arg: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Tensor> {
        let saved = self.saved.lock().map_err(|_| poisoned())?;
        let dims = arg.dims();
        // candle runs the backward of a node only after its forward succeeded.
        let c1 = saved.as_ref().ok_or_else(|| {
            candle_core::Error::Msg("resnet-block: the backward ran without a forward".into())
        })?;
        let c1 = T::cpu_storage_as_slice(c1)?;
        let dx = with_cpu_slice(arg, self.name(), |x: &[T]| {
            with_cpu_slice(grad, self.name(), |g: &[T]| self.input_grad(x, c1, g, dims))
        })???;
        Tensor::from_vec(dx, arg.shape(), arg.device())
    }
}

fn poisoned() -> candle_core::Error {
    candle_core::Error::Msg("resnet-block: a thread panicked holding its saved tensor".into())
}

typed_cpu_op!(CpuResnet, "resnet-block");

/// One level: ResNet blocks, then (all but the last level) the stride-2 downsampler.
struct Level {
    resnets: Vec<ResnetBlock>,
    downsample: Option<FrozenConv>,
}

/// The VAE encoder up to the latent mean.
pub struct VaeEncoder {
    conv_in: FrozenConv,
    levels: Vec<Level>,
    mid: (ResnetBlock, AttentionBlock, ResnetBlock),
    norm_out: NormSilu,
    conv_out: FrozenConv,
    /// The mean's rows of `quant_conv`: `[latent, 2·latent, 1, 1]`.
    quant_mean: FrozenConv,
    /// The log-variance's rows (for sampling the latent, as Zero123++ does).
    quant_logvar: FrozenConv,
}

/// The shape of an SD-style VAE encoder.
pub struct EncoderShape<'a> {
    pub in_channels: usize,
    pub block_out_channels: &'a [usize],
    pub layers_per_block: usize,
    pub latent_channels: usize,
    pub norm_num_groups: usize,
}

impl VaeEncoder {
    /// Builds the encoder from the VAE's tensors (`vb` at the VAE's root: `encoder.*`,
    /// `quant_conv.*`). `cpu_kernels` selects our CPU kernels, whose backward is the
    /// input gradient only.
    pub fn load(
        vb: &VarBuilder,
        shape: &EncoderShape,
        cpu_kernels: bool,
    ) -> candle_core::Result<VaeEncoder> {
        let enc = vb.pp("encoder");
        let channels = shape.block_out_channels;
        let groups = shape.norm_num_groups;
        let top = *channels
            .last()
            .ok_or_else(|| candle_core::Error::Msg("the VAE has no blocks".into()))?;
        let conv_in = FrozenConv::load(
            &enc.pp("conv_in"),
            shape.in_channels,
            channels[0],
            3,
            1,
            1,
            cpu_kernels,
        )?;
        let mut levels = Vec::with_capacity(channels.len());
        for (i, &c_out) in channels.iter().enumerate() {
            let block = enc.pp("down_blocks").pp(i.to_string());
            let mut c_in = if i == 0 { channels[0] } else { channels[i - 1] };
            let mut resnets = Vec::with_capacity(shape.layers_per_block);
            for j in 0..shape.layers_per_block {
                let vb = block.pp("resnets").pp(j.to_string());
                resnets.push(ResnetBlock::load(&vb, c_in, c_out, groups, cpu_kernels)?);
                c_in = c_out;
            }
            let downsample = if i + 1 < channels.len() {
                let vb = block.pp("downsamplers").pp("0").pp("conv");
                Some(FrozenConv::load(&vb, c_out, c_out, 3, 0, 2, cpu_kernels)?.padded_at_end(1))
            } else {
                None
            };
            levels.push(Level {
                resnets,
                downsample,
            });
        }
        let mid_vb = enc.pp("mid_block");
        let attention = AttentionBlock::new(
            mid_vb.pp("attentions").pp("0"),
            top,
            AttentionBlockConfig {
                num_head_channels: None,
                num_groups: groups,
                rescale_output_factor: 1.0,
                eps: NORM_EPS,
            },
        )?;
        let mid = (
            ResnetBlock::load(&mid_vb.pp("resnets").pp("0"), top, top, groups, cpu_kernels)?,
            attention,
            ResnetBlock::load(&mid_vb.pp("resnets").pp("1"), top, top, groups, cpu_kernels)?,
        );
        let norm_out =
            NormSilu::load(&enc.pp("conv_norm_out"), groups, top, NORM_EPS, cpu_kernels)?;
        let l = shape.latent_channels;
        let conv_out = FrozenConv::load(&enc.pp("conv_out"), top, 2 * l, 3, 1, 1, cpu_kernels)?;
        let quant = vb.pp("quant_conv");
        let quant_mean = FrozenConv::new(
            quant.get((2 * l, 2 * l, 1, 1), "weight")?.narrow(0, 0, l)?,
            Some(quant.get(2 * l, "bias")?.narrow(0, 0, l)?),
            0,
            1,
            cpu_kernels,
        )?;
        let quant_logvar = FrozenConv::new(
            quant.get((2 * l, 2 * l, 1, 1), "weight")?.narrow(0, l, l)?,
            Some(quant.get(2 * l, "bias")?.narrow(0, l, l)?),
            0,
            1,
            cpu_kernels,
        )?;
        Ok(VaeEncoder {
            conv_in,
            levels,
            mid,
            norm_out,
            conv_out,
            quant_mean,
            quant_logvar,
        })
    }
}

impl VaeEncoder {
    /// The latent distribution's mean and log-variance (unscaled) of `x` `[B, 3, H, W]`
    /// in the VAE's [−1, 1] range.
    pub fn moments(&self, x: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let h = self.features(x)?;
        Ok((self.quant_mean.forward(&h)?, self.quant_logvar.forward(&h)?))
    }

    /// Everything before `quant_conv`.
    fn features(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = self.conv_in.forward(x)?;
        for level in &self.levels {
            for resnet in &level.resnets {
                h = resnet.forward(&h)?;
            }
            if let Some(down) = &level.downsample {
                h = down.forward(&h)?;
            }
        }
        let (first, attention, second) = &self.mid;
        h = second.forward(&attention.forward(&first.forward(&h)?)?)?;
        let h = self.norm_out.forward(&h)?;
        self.conv_out.forward(&h)
    }
}

impl Module for VaeEncoder {
    /// The latent mean (unscaled) of `x` `[B, 3, H, W]` in the VAE's [−1, 1] range.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.quant_mean.forward(&self.features(x)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn normal(seed: u64, shape: &[usize]) -> Tensor {
        super::super::seeded_normal(seed, shape, &Device::Cpu)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
    }

    fn values(t: &Tensor) -> Vec<f64> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    /// `L = Σ r ⊙ conv(x)` and its gradient with respect to `x`, by the given conv.
    fn loss_and_grad(conv: &FrozenConv, x: &Tensor, r: &Tensor) -> (f64, Vec<f64>) {
        let x = Var::from_tensor(x).unwrap();
        let loss = (conv.forward(x.as_tensor()).unwrap() * r)
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        let g = grads.get(x.as_tensor()).expect("a gradient");
        (loss.to_scalar().unwrap(), values(g))
    }

    /// The input-only backward against central finite differences (float64) and against
    /// candle's own convolution backward, for every kernel size, padding and stride the
    /// encoder uses (the downsampler's padding after the end too, which candle's path
    /// makes by padding the input), on odd and even sides (where stride 2 skips the last
    /// row or not).
    #[test]
    fn input_gradient_matches_finite_differences_and_candle() {
        for (k, p, s, end) in [
            (3, 1, 1, 0),
            (3, 0, 2, 0),
            (3, 0, 2, 1),
            (1, 0, 1, 0),
            (3, 1, 2, 0),
        ] {
            for (h, w) in [(7, 7), (6, 6), (7, 6), (6, 7)] {
                let kernel = normal(10 + k as u64, &[4, 3, k, k]);
                let bias = normal(20, &[4]);
                let x = normal(30, &[1, 3, h, w]);
                let fast = FrozenConv::new(kernel.clone(), Some(bias.clone()), p, s, true)
                    .unwrap()
                    .padded_at_end(end);
                let plain = FrozenConv::new(kernel, Some(bias), p, s, false)
                    .unwrap()
                    .padded_at_end(end);
                let out_shape = plain.forward(&x).unwrap().dims().to_vec();
                let r = normal(40, &out_shape);

                let (_, grad) = loss_and_grad(&fast, &x, &r);
                let scale = grad.iter().fold(0f64, |m, v| m.max(v.abs()));
                // candle's own backward takes the output padding of both axes from the
                // height, so it is compared on square inputs only.
                if h == w {
                    let (_, grad_ref) = loss_and_grad(&plain, &x, &r);
                    for (a, b) in grad.iter().zip(&grad_ref) {
                        assert!(
                            (a - b).abs() <= 1e-12 * scale,
                            "k {k} p {p} s {s}: {a} vs {b}"
                        );
                    }
                }

                let eps = 1e-6;
                let base = values(&x);
                let loss_at = |v: &[f64]| -> f64 {
                    let xt = Tensor::from_slice(v, (1, 3, h, w), &Device::Cpu).unwrap();
                    (plain.forward(&xt).unwrap() * &r)
                        .unwrap()
                        .sum_all()
                        .unwrap()
                        .to_scalar()
                        .unwrap()
                };
                for i in 0..base.len() {
                    let (mut up, mut down) = (base.clone(), base.clone());
                    up[i] += eps;
                    down[i] -= eps;
                    let fd = (loss_at(&up) - loss_at(&down)) / (2.0 * eps);
                    assert!(
                        (fd - grad[i]).abs() <= 1e-7 * scale,
                        "k {k} p {p} s {s} {h}x{w} at {i}: fd {fd} vs {}",
                        grad[i]
                    );
                }
            }
        }
    }

    /// The fused ResNet block (one op, its backward straight through) against the same
    /// block run as candle's modules and differentiated by candle's autograd, in f64,
    /// with and without the 1×1 skip convolution, on a batch of two.
    #[test]
    fn the_fused_resnet_block_equals_candles_modules() {
        for (c_in, c_out) in [(4, 4), (4, 8)] {
            let mut tensors = std::collections::HashMap::new();
            let mut add = |name: &str, shape: &[usize], seed: u64, offset: f64| {
                let t = (normal(seed, shape) * 0.5).unwrap() + offset;
                tensors.insert(name.to_string(), t.unwrap());
            };
            add("norm1.weight", &[c_in], 1, 1.0);
            add("norm1.bias", &[c_in], 2, 0.0);
            add("conv1.weight", &[c_out, c_in, 3, 3], 3, 0.0);
            add("conv1.bias", &[c_out], 4, 0.0);
            add("norm2.weight", &[c_out], 5, 1.0);
            add("norm2.bias", &[c_out], 6, 0.0);
            add("conv2.weight", &[c_out, c_out, 3, 3], 7, 0.0);
            add("conv2.bias", &[c_out], 8, 0.0);
            add("conv_shortcut.weight", &[c_out, c_in, 1, 1], 9, 0.0);
            add("conv_shortcut.bias", &[c_out], 10, 0.0);
            let vb = VarBuilder::from_tensors(tensors, DType::F64, &Device::Cpu);
            let fused = ResnetBlock::load(&vb, c_in, c_out, 2, true).unwrap();
            let modules = ResnetBlock::load(&vb, c_in, c_out, 2, false).unwrap();
            let x = normal(11, &[2, c_in, 7, 6]);
            assert!(fused.cpu_op(&x).is_some() && modules.cpu_op(&x).is_none());
            let r = normal(12, &[2, c_out, 7, 6]);
            let run = |block: &ResnetBlock| {
                let x = Var::from_tensor(&x).unwrap();
                let y = block.forward(x.as_tensor()).unwrap();
                let grads = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
                (
                    values(&y),
                    values(grads.get(x.as_tensor()).expect("a gradient")),
                )
            };
            let ((y, g), (y_ref, g_ref)) = (run(&fused), run(&modules));
            for (what, a, b) in [("output", &y, &y_ref), ("gradient", &g, &g_ref)] {
                let scale = b.iter().fold(0f64, |m, v| m.max(v.abs()));
                for (u, v) in a.iter().zip(b.iter()) {
                    assert!(
                        (u - v).abs() <= 1e-12 * scale,
                        "{c_in}->{c_out} {what}: {u} vs {v}"
                    );
                }
            }
        }
    }

    #[test]
    fn bad_shapes_are_refused() {
        let kernel = normal(1, &[2, 2, 3, 2]);
        assert!(FrozenConv::new(kernel, None, 1, 1, true).is_err());
        let kernel = normal(1, &[2, 2, 3, 3]);
        assert!(FrozenConv::new(kernel.clone(), None, 3, 1, true).is_err());
        assert!(FrozenConv::new(kernel, None, 1, 0, true).is_err());
    }
}
