//! The configs of a diffusers-layout zero123 folder, read with unknown keys ignored and
//! the documented defaults for missing ones (old diffusers/transformers wrote fewer).

use serde::Deserialize;

/// Which published layout a folder has.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// `ashawkey/zero123-xl-diffusers` (DreamGaussian): `clip_camera_projection/`,
    /// `proj.weight`, `proj.bias`.
    ClipCameraProjection,
    /// `kxic/zero123-xl` (the diffusers community pipeline): `cc_projection/`,
    /// `projection.weight`, `projection.bias`.
    CcProjection,
}

impl Layout {
    pub fn folder(self) -> &'static str {
        match self {
            Layout::ClipCameraProjection => "clip_camera_projection",
            Layout::CcProjection => "cc_projection",
        }
    }

    pub fn prefix(self) -> &'static str {
        match self {
            Layout::ClipCameraProjection => "proj",
            Layout::CcProjection => "projection",
        }
    }
}

fn one() -> usize {
    1
}
fn eps() -> f64 {
    1e-5
}
fn yes() -> bool {
    true
}
fn groups() -> usize {
    32
}
fn heads() -> AttentionHeads {
    AttentionHeads::One(8)
}
fn cross() -> usize {
    768
}
fn four() -> usize {
    4
}
fn three() -> usize {
    3
}
fn sample_size() -> usize {
    32
}

/// `attention_head_dim`: one number for all blocks or one per block.
#[derive(Clone, Debug, Deserialize)]
#[serde(untagged)]
pub enum AttentionHeads {
    One(usize),
    PerBlock(Vec<usize>),
}

/// `transformer_layers_per_block`: one number or one per block.
#[derive(Clone, Debug, Deserialize)]
#[serde(untagged)]
pub enum LayersPerBlock {
    One(usize),
    PerBlock(Vec<usize>),
}

#[derive(Clone, Debug, Deserialize)]
pub struct UNetConfig {
    pub block_out_channels: Vec<usize>,
    pub down_block_types: Vec<String>,
    #[serde(default = "one")]
    pub layers_per_block: usize,
    #[serde(default = "heads")]
    pub attention_head_dim: AttentionHeads,
    #[serde(default = "cross")]
    pub cross_attention_dim: usize,
    #[serde(default = "yes")]
    pub flip_sin_to_cos: bool,
    #[serde(default)]
    pub freq_shift: f64,
    #[serde(default = "groups")]
    pub norm_num_groups: usize,
    #[serde(default = "eps")]
    pub norm_eps: f64,
    #[serde(default = "one")]
    pub downsample_padding: usize,
    #[serde(default)]
    pub use_linear_projection: bool,
    #[serde(default)]
    pub transformer_layers_per_block: Option<LayersPerBlock>,
    #[serde(default = "sample_size")]
    pub sample_size: usize,
    pub in_channels: usize,
    #[serde(default = "four")]
    pub out_channels: usize,
    #[serde(default)]
    pub center_input_sample: bool,
    #[serde(default)]
    pub mid_block_scale_factor: Option<f64>,
}

#[derive(Clone, Debug, Deserialize)]
pub struct VaeConfig {
    pub block_out_channels: Vec<usize>,
    #[serde(default = "one")]
    pub layers_per_block: usize,
    #[serde(default = "four")]
    pub latent_channels: usize,
    #[serde(default = "groups")]
    pub norm_num_groups: usize,
    #[serde(default = "three")]
    pub in_channels: usize,
    #[serde(default = "three")]
    pub out_channels: usize,
    /// The latent's scale (`AutoencoderKL`'s `scaling_factor`; SD's 0.18215).
    #[serde(default = "sd_scale")]
    pub scaling_factor: f64,
}

fn sd_scale() -> f64 {
    0.18215
}

#[derive(Clone, Debug, Deserialize)]
pub struct ClipConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    #[serde(default = "clip_image")]
    pub image_size: usize,
    #[serde(default = "patch")]
    pub patch_size: usize,
    pub projection_dim: usize,
    #[serde(default = "three")]
    pub num_channels: usize,
    #[serde(default = "quick_gelu")]
    pub hidden_act: String,
}

fn clip_image() -> usize {
    224
}
fn patch() -> usize {
    14
}
fn quick_gelu() -> String {
    "quick_gelu".into()
}

#[derive(Clone, Debug, Deserialize)]
pub struct SchedulerConfig {
    #[serde(default = "beta_start")]
    pub beta_start: f64,
    #[serde(default = "beta_end")]
    pub beta_end: f64,
    #[serde(default = "scaled_linear")]
    pub beta_schedule: String,
    #[serde(default = "train_steps")]
    pub num_train_timesteps: usize,
    #[serde(default = "one")]
    pub steps_offset: usize,
    #[serde(default)]
    pub set_alpha_to_one: bool,
    #[serde(default = "epsilon")]
    pub prediction_type: String,
}

fn beta_start() -> f64 {
    0.00085
}
fn beta_end() -> f64 {
    0.012
}
fn scaled_linear() -> String {
    "scaled_linear".into()
}
fn train_steps() -> usize {
    1000
}
fn epsilon() -> String {
    "epsilon".into()
}
