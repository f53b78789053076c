//! Fit configuration: presets, TOML overrides, and validation that names the key.

use serde::{Deserialize, Serialize};

use skelgs_rig::extract::RigOptions;
use skelgs_rig::skinning::SkinningMode;

use crate::stage_id::StageId;
use crate::FitError;

/// At most this many steps in a stage (a stage's history is kept in memory).
pub const MAX_STEPS: u32 = 1_000_000;
/// At most this many Gaussians, initial or densified.
pub const MAX_GAUSSIANS: u32 = 20_000_000;
/// At most this many values in the non-rigid field's spatial planes (1 GiB of f32).
pub const MAX_FIELD_PARAMETERS: u64 = 1 << 28;
/// At most this many steps per frame of the clip in a per-frame budget (the rigid stage's,
/// its re-fits' and the Gaussians' training in rigid mode).
pub const MAX_STEPS_PER_FRAME: u32 = 10_000;
/// At most this weight on a loss term or regulariser: over 30 times the presets' largest
/// (3e4), far below where the f32 loss and its gradients overflow.
pub const MAX_LOSS_WEIGHT: f32 = 1e6;

/// World lengths (radii, offsets) are bounded as the readers bound coordinates.
const WORLD: f32 = skelgs_core::limits::MAX_WORLD_COORDINATE;
/// A stage's step count, and intervals in steps.
const STEPS: Range = Range::Count(1, MAX_STEPS as u64);
/// Step numbers and intervals where 0 means "from the start" or "never".
const STEPS_OR_NONE: Range = Range::Count(0, MAX_STEPS as u64);
/// A per-frame budget where 0 skips that phase.
const PER_FRAME: Range = Range::Count(0, MAX_STEPS_PER_FRAME as u64);
const GAUSSIANS: Range = Range::Count(1, MAX_GAUSSIANS as u64);
/// Anchor views per step (the fit also refuses more than the dataset has).
const ANCHORS: Range = Range::Count(0, skelgs_core::limits::MAX_VIEWS as u64);
const UNIT: Range = Range::closed(0.0, 1.0);
/// An Adam rate that may be 0 (the parameter frozen).
const RATE: Range = Range::right_open(0.0, 1.0);
/// An exponentially decaying rate's ends (0 has no logarithm).
const DECAYING_RATE: Range = Range::open(0.0, 1.0);
const WEIGHT: Range = Range::closed(0.0, MAX_LOSS_WEIGHT);

/// A configuration value as read.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Number {
    Count(u64),
    Real(f32),
}

/// Shortest form that reads back as the same f32 (`0.2`, not `0.20000000298023224`), in
/// exponent form when large or small (`1e7`, `1.6e-4`), as a user writes such values.
impl std::fmt::Display for Number {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            Number::Count(n) => write!(f, "{n}"),
            Number::Real(v) if v != 0.0 && v.is_finite() && !(1e-3..1e6).contains(&v.abs()) => {
                write!(f, "{v:e}")
            }
            Number::Real(v) => write!(f, "{v}"),
        }
    }
}

/// The values a configuration key admits, as its error and docs/formats.md state them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Range {
    /// Whole numbers from the first to the second, both included.
    Count(u64, u64),
    /// Finite reals from `lo` to `hi`; an open end is excluded.
    Real {
        lo: f32,
        lo_open: bool,
        hi: f32,
        hi_open: bool,
    },
}

impl Range {
    /// `[lo, hi]`.
    pub const fn closed(lo: f32, hi: f32) -> Range {
        Range::Real {
            lo,
            lo_open: false,
            hi,
            hi_open: false,
        }
    }

    /// `(lo, hi)`.
    pub const fn open(lo: f32, hi: f32) -> Range {
        Range::Real {
            lo,
            lo_open: true,
            hi,
            hi_open: true,
        }
    }

    /// `[lo, hi)`.
    pub const fn right_open(lo: f32, hi: f32) -> Range {
        Range::Real {
            lo,
            lo_open: false,
            hi,
            hi_open: true,
        }
    }

    /// `(lo, hi]`.
    pub const fn left_open(lo: f32, hi: f32) -> Range {
        Range::Real {
            lo,
            lo_open: true,
            hi,
            hi_open: false,
        }
    }

    /// Whether `value` lies in the range (NaN and infinities never do).
    pub fn admits(&self, value: Number) -> bool {
        match (*self, value) {
            (Range::Count(lo, hi), Number::Count(n)) => (lo..=hi).contains(&n),
            (
                Range::Real {
                    lo,
                    lo_open,
                    hi,
                    hi_open,
                },
                Number::Real(v),
            ) => {
                v.is_finite()
                    && if lo_open { v > lo } else { v >= lo }
                    && if hi_open { v < hi } else { v <= hi }
            }
            _ => false,
        }
    }
}

impl std::fmt::Display for Range {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            Range::Count(lo, hi) => write!(f, "{lo}..={hi}"),
            Range::Real {
                lo,
                lo_open,
                hi,
                hi_open,
            } => write!(
                f,
                "{}{}, {}{}",
                if lo_open { '(' } else { '[' },
                Number::Real(lo),
                Number::Real(hi),
                if hi_open { ')' } else { ']' }
            ),
        }
    }
}

/// One numeric key of a configuration (`rigid.window`), its value and its range.
#[derive(Clone, Debug, PartialEq)]
pub struct Limit {
    pub key: String,
    pub value: Number,
    pub range: Range,
}

/// The limits of a configuration's keys, as [`FitConfig::limits`] collects them.
struct Limits(Vec<Limit>);

impl Limits {
    fn count(&mut self, key: impl Into<String>, value: u64, range: Range) {
        self.0.push(Limit {
            key: key.into(),
            value: Number::Count(value),
            range,
        });
    }

    fn real(&mut self, key: impl Into<String>, value: f32, range: Range) {
        self.0.push(Limit {
            key: key.into(),
            value: Number::Real(value),
            range,
        });
    }
}

/// A refused configuration: the key and why.
struct Refusal {
    key: String,
    message: String,
}

/// Why a stored configuration (in `asset.json` or a checkpoint) was refused.
#[derive(Debug, thiserror::Error)]
pub enum StoredConfigError {
    /// Not a configuration's layout (a missing or unknown key, a wrong type).
    #[error(transparent)]
    Layout(#[from] serde_json::Error),
    /// A value outside its range, or values that cannot work together, as
    /// [`FitConfig::validate`] refuses them in a `--config` file.
    #[error("{key}: {message}")]
    Invalid { key: String, message: String },
}

/// Which photometric loss the RGB term uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RgbLoss {
    /// Mean squared error (the paper's reconstruction loss).
    L2,
    /// `(1 − λ) L1 + λ D-SSIM`, as 3DGS.
    L1Dssim,
}

/// Learning rates of the Gaussian parameters (DreamGaussian's, for objects of radius 0.5;
/// positions scale with the object radius).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GaussianLr {
    pub position_init: f32,
    pub position_final: f32,
    /// Damping of the position rate over the first `position_delay_steps` steps.
    pub position_delay_mult: f32,
    pub position_delay_steps: u32,
    pub feature: f32,
    pub opacity: f32,
    pub scaling: f32,
    pub rotation: f32,
}

impl GaussianLr {
    /// The rates' limits under `prefix` (e.g. `static.lr`): Adam's steps in [0, 1).
    fn limits(&self, prefix: &str, l: &mut Limits) {
        for (key, v) in [
            ("position_init", self.position_init),
            ("position_final", self.position_final),
        ] {
            l.real(format!("{prefix}.{key}"), v, RATE);
        }
        l.real(
            format!("{prefix}.position_delay_mult"),
            self.position_delay_mult,
            UNIT,
        );
        l.count(
            format!("{prefix}.position_delay_steps"),
            self.position_delay_steps.into(),
            STEPS_OR_NONE,
        );
        for (key, v) in [
            ("feature", self.feature),
            ("opacity", self.opacity),
            ("scaling", self.scaling),
            ("rotation", self.rotation),
        ] {
            l.real(format!("{prefix}.{key}"), v, RATE);
        }
    }
}

/// Densification and pruning (3DGS): clone or split where the view-averaged screen-space
/// position gradient is large, prune transparent and oversized Gaussians, reset opacity.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DensifyConfig {
    /// First step at which to densify, and the step after which it stops.
    pub from: u32,
    pub until: u32,
    pub every: u32,
    /// Threshold on the view-averaged |dL/dmean2d| in 3DGS's NDC units (pixel gradient ×
    /// width / 2), of the loss divided by its total weight, so that it depends neither on
    /// the image size nor on the loss weights.
    pub grad_threshold: f32,
    /// Gaussians with max scale ≤ `percent_dense · extent` are cloned, larger ones split.
    pub percent_dense: f32,
    /// Scene extent in units of the object radius (DreamGaussian: 4 at radius 0.5).
    pub extent_radii: f32,
    pub min_opacity: f32,
    /// Opacity reset interval in steps (0: never).
    pub opacity_reset_every: u32,
    /// After the first reset, prune Gaussians whose 3σ screen radius exceeds this fraction
    /// of the image width, or whose world scale exceeds 0.1 · extent.
    pub max_screen_fraction: f32,
    /// Densification stops adding beyond this many Gaussians.
    pub max_gaussians: u32,
}

/// The static stage (paper §3.1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StaticConfig {
    pub steps: u32,
    pub num_points: u32,
    /// Radius of the initial sphere; 0 estimates the object radius from the masks.
    pub init_radius: f32,
    pub sh_degree: u32,
    /// Anchor views rendered per step besides the reference view (0 … all).
    pub anchors_per_step: u32,
    pub loss: Losses,
    pub lr: GaussianLr,
    pub densify: DensifyConfig,
    /// Checkpoint interval in steps (a checkpoint is also written at the end).
    pub checkpoint_every: u32,
    /// Floaters pruned before the model is written: Gaussians below this opacity whose
    /// largest weight in a training view (Σ over its pixels of `T α`) is under
    /// `prune_weight` pixels (0: keep every Gaussian; absent in assets written before
    /// it existed, which were not pruned).
    #[serde(default)]
    pub prune_opacity: f32,
    #[serde(default)]
    pub prune_weight: f32,
}

/// The photometric and mask loss terms of a stage (`[STAGE.loss]`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Losses {
    pub lambda_rgb: f32,
    pub lambda_mask: f32,
    pub rgb_loss: RgbLoss,
    /// λ of D-SSIM in the `l1_dssim` loss.
    pub lambda_dssim: f32,
    /// Weight of the coarse mask term: the mask's squared error after both masks are
    /// blurred (0: off). It reaches a limb whose target lies beyond its own pixels.
    #[serde(default)]
    pub lambda_mask_coarse: f32,
    /// The coarse term's blur: the Gaussian's σ as a fraction of the image height.
    #[serde(default = "Losses::default_coarse_blur")]
    pub mask_coarse_blur: f32,
}

impl Losses {
    /// The paper's weights: reconstruction 2e4, mask 1e3, squared error.
    pub const PAPER: Losses = Losses {
        lambda_rgb: 2e4,
        lambda_mask: 1e3,
        rgb_loss: RgbLoss::L2,
        lambda_dssim: 0.2,
        lambda_mask_coarse: 0.0,
        mask_coarse_blur: 0.05,
    };

    fn default_coarse_blur() -> f32 {
        Losses::PAPER.mask_coarse_blur
    }

    /// The loss terms' limits under `prefix` (e.g. `rigid.loss`).
    fn limits(&self, prefix: &str, l: &mut Limits) {
        l.real(format!("{prefix}.lambda_rgb"), self.lambda_rgb, WEIGHT);
        l.real(format!("{prefix}.lambda_mask"), self.lambda_mask, WEIGHT);
        l.real(format!("{prefix}.lambda_dssim"), self.lambda_dssim, UNIT);
        l.real(
            format!("{prefix}.lambda_mask_coarse"),
            self.lambda_mask_coarse,
            WEIGHT,
        );
        // A fraction of the image height.
        l.real(
            format!("{prefix}.mask_coarse_blur"),
            self.mask_coarse_blur,
            UNIT,
        );
    }
}

/// The rigid stage (paper §3.2): per-frame joint rotations and a root translation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RigidConfig {
    /// Steps per frame of the clip: the stage runs `steps_per_frame × frames` steps, so
    /// every frame gets the same work however long the clip is.
    pub steps_per_frame: u32,
    /// A step count for the whole stage instead, whatever the clip's length (assets
    /// written before `steps_per_frame` existed recorded this).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub steps: Option<u32>,
    /// Anchor views rendered per step besides the reference view.
    pub anchors_per_step: u32,
    /// Half-width of the pose smoothing window (paper eq. 8; 0 switches it off).
    pub window: u32,
    /// Fraction of the steps over which the frames are solved outward from the
    /// canonical frame, each newly reached frame starting from its solved neighbours'
    /// motion carried on; the rest of the steps refine every frame. 0 draws any frame
    /// from the first step, all starting from the rest pose.
    pub sweep: f32,
    /// Learning rates of the quaternion components and of the root translation
    /// (world units), decaying exponentially over the steps.
    pub lr_pose_init: f32,
    pub lr_pose_final: f32,
    pub lr_root_init: f32,
    pub lr_root_final: f32,
    pub loss: Losses,
    /// Checkpoint interval in steps (a checkpoint is also written at the end).
    pub checkpoint_every: u32,
    /// The extracted skeleton's simplification after the fit.
    pub simplify: SimplifyConfig,
    /// Skinning refinement; a manifest written before it existed reads it as off.
    #[serde(default)]
    pub refine_skin: SkinRefineConfig,
    /// The canonical Gaussians trained under the fitted motion in `rigid` mode; a
    /// manifest written before it existed reads it as off.
    #[serde(default)]
    pub refine_gaussians: GaussianRefineConfig,
}

/// In `rigid` mode the rigid stage is the last, so after the motion is fitted (and the
/// skeleton simplified) it trains the canonical Gaussians (colour, opacity, shape and a
/// little position) on every frame under that motion, frozen, as the non-rigid stage
/// does in `full` mode; then re-fits the motion to them (weights fixed) and trains them
/// again. Their count stays.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GaussianRefineConfig {
    pub enabled: bool,
    /// Steps per frame of the clip: the Gaussians' first training.
    pub steps_per_frame: u32,
    /// Then the motion's re-fit to them (0: none).
    pub refit_steps_per_frame: u32,
    /// Then their second training.
    pub again_steps_per_frame: u32,
    /// Their learning rates (positions scaled by the object radius), over those steps.
    pub lr: GaussianLr,
}

/// The paper preset's rates for the canonical Gaussians in the non-rigid stage.
const NONRIGID_LR: GaussianLr = GaussianLr {
    position_init: 1.6e-4,
    position_final: 1.6e-6,
    position_delay_mult: 0.02,
    position_delay_steps: 0,
    feature: 0.0025,
    opacity: 0.05,
    scaling: 0.005,
    rotation: 0.001,
};

/// Off, as a manifest written before the refinement existed reads it; the presets turn
/// it on. The rates are the non-rigid stage's but for positions, ten times theirs: on
/// `cesium_man` (paper preset) that scored 0.2 dB higher, and three times more 0.2 dB
/// lower (docs/design.md, "rigid").
impl Default for GaussianRefineConfig {
    fn default() -> Self {
        GaussianRefineConfig {
            enabled: false,
            steps_per_frame: 62,
            refit_steps_per_frame: 25,
            again_steps_per_frame: 31,
            lr: GaussianLr {
                position_init: 10.0 * NONRIGID_LR.position_init,
                position_final: 10.0 * NONRIGID_LR.position_final,
                ..NONRIGID_LR
            },
        }
    }
}

/// Skinning refinement in the rigid stage (the paper's future work): each Gaussian's
/// weights over its K joints (the joints stay those the rig chose, so the weights stay
/// sparse) are optimised with the poses, pulled towards the rig's weights and towards
/// their neighbours' (docs/design.md, "rigid").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SkinRefineConfig {
    pub enabled: bool,
    /// Fraction of the rigid stage's steps after which the weights move too.
    pub from: f32,
    /// Adam's rate on the weights' logits.
    pub lr: f32,
    /// Weight of `Σ_i Σ_k (w_ik − w⁰_ik)²`, the distance from the rig's weights.
    pub lambda_prior: f32,
    /// Weight of `Σ_i mean_{j ∈ N(i)} Σ_J (w_iJ − w_jJ)²` over each Gaussian's nearest
    /// canonical neighbours.
    pub lambda_smooth: f32,
    /// Neighbours per Gaussian for the smoothness term.
    pub neighbours: usize,
}

/// Off, as a manifest written before the refinement existed reads it; the presets turn
/// it on.
impl Default for SkinRefineConfig {
    fn default() -> Self {
        SkinRefineConfig {
            enabled: false,
            from: 0.5,
            lr: 0.01,
            lambda_prior: 1e-3,
            lambda_smooth: 1e-3,
            neighbours: 8,
        }
    }
}

/// After the rigid stage, an extracted skeleton loses the joints that never bend and
/// the leaves that carry almost nothing; the model is re-skinned and the motion briefly
/// re-fitted (an imported rig is kept as it is).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimplifyConfig {
    pub enabled: bool,
    /// A joint whose local rotation stays within this many degrees of the rest pose over
    /// the clip merges into its parent (tried again at 0.7× and 0.49× when too much
    /// quality is lost).
    pub merge_degrees: f32,
    /// A leaf joint with less than this fraction of the skinning weight is dropped.
    pub min_weight: f32,
    /// Steps per frame of the re-fit on the simplified skeleton.
    pub refit_steps_per_frame: u32,
    /// The simplified skeleton is kept only if the training views' PSNR over the clip
    /// falls by at most this many dB; otherwise the full skeleton stays.
    pub max_loss_db: f32,
}

impl Default for SimplifyConfig {
    fn default() -> Self {
        SimplifyConfig {
            enabled: true,
            merge_degrees: 10.0,
            min_weight: 0.01,
            refit_steps_per_frame: 25,
            max_loss_db: 0.3,
        }
    }
}

impl SimplifyConfig {
    pub fn options(&self) -> skelgs_rig::simplify::SimplifyOptions {
        skelgs_rig::simplify::SimplifyOptions {
            merge_degrees: self.merge_degrees,
            min_weight: self.min_weight,
        }
    }
}

impl Default for RigidConfig {
    fn default() -> Self {
        Preset::Paper.config().rigid
    }
}

impl RigidConfig {
    /// The stage's steps on a clip of `frames` frames.
    pub fn steps(&self, frames: usize) -> u32 {
        self.steps.unwrap_or_else(|| {
            (self.steps_per_frame as u64 * frames as u64).min(u32::MAX as u64) as u32
        })
    }
}

/// The non-rigid stage (paper §3.3): a HexPlane + MLP field on top of the skeletal motion
/// (or, in `nonrigid` mode, on the canonical model alone), trained together with the
/// canonical Gaussians; the skeleton, weights and poses stay frozen.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NonrigidConfig {
    pub steps: u32,
    /// Anchor views rendered per step besides the reference view.
    pub anchors_per_step: u32,
    /// Features per plane.
    pub features: usize,
    /// Spatial plane resolution at multiplier 1, and the multipliers (one scale each).
    pub resolution: usize,
    pub multires: Vec<usize>,
    /// Frames per time cell: the time resolution is `frames / frames_per_time_cell + 1`,
    /// so the field's memory grows linearly with the clip.
    pub frames_per_time_cell: usize,
    /// Width of the MLP's hidden layer.
    pub hidden: usize,
    /// Padding of the field's box around the posed Gaussians of all frames, as a
    /// fraction of its size per side.
    pub bounds_padding: f32,
    /// Learning rates of the plane features and of the MLP, decaying exponentially.
    pub lr_planes_init: f32,
    pub lr_planes_final: f32,
    pub lr_mlp_init: f32,
    pub lr_mlp_final: f32,
    /// Rates of the canonical Gaussians (positions scale with the object radius).
    pub lr: GaussianLr,
    pub loss: Losses,
    /// Regulariser weights: spatial plane TV, second difference along time, and the L1
    /// pull of the time planes towards the identity.
    pub lambda_plane_tv: f32,
    pub lambda_time_smoothness: f32,
    pub lambda_time_l1: f32,
    /// Checkpoint interval in steps (a checkpoint is also written at the end).
    pub checkpoint_every: u32,
    /// Floaters pruned from the refined model before it is written, as
    /// `static.prune_opacity`, over every frame's training views; only in `nonrigid`
    /// mode, where no skinning weights share its rows (absent in assets written before
    /// it existed, which were not pruned).
    #[serde(default = "zero")]
    pub prune_opacity: f32,
    #[serde(default = "zero")]
    pub prune_weight: f32,
}

/// A key that manifests written before it existed do not have: off.
fn zero() -> f32 {
    0.0
}

impl NonrigidConfig {
    /// The field's shape for a clip of `frames` frames.
    pub fn field(&self, frames: usize) -> skelgs_deform::field::FieldConfig {
        skelgs_deform::field::FieldConfig {
            hexplane: skelgs_deform::hexplane::HexPlaneConfig {
                features: self.features,
                resolution: self.resolution,
                time_resolution: (frames / self.frames_per_time_cell + 1).max(2),
                multires: self.multires.clone(),
            },
            hidden: self.hidden,
        }
    }
}

impl Default for NonrigidConfig {
    fn default() -> Self {
        Preset::Paper.config().nonrigid
    }
}

/// Score distillation from a diffusion prior (paper supplementary, DreamGaussian/STAG4D):
/// extra views per step at random azimuths and elevations around the reference, each
/// pulled by the prior's SDS gradient. Used only when the fit is given a prior.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PriorConfig {
    /// SDS views rendered per step.
    pub views_per_step: u32,
    /// The rigid and non-rigid stages render SDS views on every `dynamic_every`-th step
    /// (1: every step; 0: never). The static stage always does.
    pub dynamic_every: u32,
    /// Weight of the SDS gradient (the paper: 1, with reconstruction 2e4 and mask 1e3).
    pub lambda_sds: f32,
    /// SDS views' elevations are within ± this of the reference view's (degrees).
    pub elevation_range_deg: f32,
    /// Their camera: Zero-1-to-3's field of view and distance.
    pub fov_deg: f32,
    pub radius: f32,
}

impl PriorConfig {
    /// Whether step `step` (from 0) of a rigid or non-rigid stage renders SDS views.
    pub fn sds_on_dynamic_step(&self, step: u32) -> bool {
        self.dynamic_every > 0 && step % self.dynamic_every == 0
    }
}

impl Default for PriorConfig {
    fn default() -> Self {
        PriorConfig {
            views_per_step: 1,
            dynamic_every: 1,
            lambda_sds: 1.0,
            elevation_range_deg: 30.0,
            fov_deg: 49.1,
            radius: 2.0,
        }
    }
}

/// Whether a fit uses the single-view shape prior ([`crate::shape_prior`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum ShapePriorKind {
    /// Inflate when the dataset has no anchor views and no diffusion prior is given.
    Auto,
    /// Always inflate the reference silhouette (even with anchors or a prior).
    Inflate,
    /// Never.
    None,
}

/// Which frames the shape prior's pseudo-anchor views supervise.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ShapePriorFrames {
    /// The canonical frame in the static stage (masks and colours), and every frame's
    /// inflated silhouette as a mask in the rigid and non-rigid stages.
    All,
    /// The static stage only.
    Canonical,
}

/// The weights-free single-view shape prior: the reference silhouette inflated into a
/// closed volume, seen from the six anchor cameras as pseudo views with lower weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ShapePriorConfig {
    pub kind: ShapePriorKind,
    pub frames: ShapePriorFrames,
    /// Pseudo views rendered per step (of the six).
    pub views_per_step: u32,
    /// The pseudo views' mask and RGB weights, together per step, as fractions of the
    /// reference view's (so at most 1: the reference keeps the authority).
    pub mask_weight: f32,
    pub rgb_weight: f32,
    /// Multiplies the depth scale (the half-depth of the thickest part, from the
    /// silhouette's own widths).
    pub depth_scale: f32,
    /// Where the inflated volume's middle lies along the reference camera's axis,
    /// relative to the world origin's depth (world units, positive away from the
    /// camera). One silhouette cannot tell it; 0 assumes the object centred at the
    /// origin, as `skelgs prepare` and the synthetic datasets place it.
    pub depth_offset: f32,
}

impl Default for ShapePriorConfig {
    fn default() -> Self {
        ShapePriorConfig {
            kind: ShapePriorKind::Auto,
            frames: ShapePriorFrames::All,
            views_per_step: 2,
            mask_weight: 0.5,
            rgb_weight: 0.1,
            depth_scale: 1.0,
            depth_offset: 0.0,
        }
    }
}

/// Rigging after the static stage (paper §3.2's skeleton extraction): the skeleton
/// extracted from the canonical Gaussians and the skinning weights of each Gaussian.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RigConfig {
    /// At most this many joints (crowded medial balls are merged until it holds).
    pub max_joints: usize,
    /// Joints that skin each Gaussian (K).
    pub k: usize,
    /// How the distance to a joint is measured for the weights.
    pub skinning: SkinningMode,
    /// Grid cells along the longest side of the Gaussians' bounds.
    pub resolution: usize,
}

impl Default for RigConfig {
    fn default() -> Self {
        let options = RigOptions::default();
        RigConfig {
            max_joints: options.max_joints,
            k: 4,
            // As a manifest written before the limb distance read it; the presets take
            // the limb distance.
            skinning: SkinningMode::Idw,
            resolution: options.resolution,
        }
    }
}

impl RigConfig {
    /// The extraction options this configures (the rest at their defaults).
    pub fn options(&self) -> RigOptions {
        RigOptions {
            resolution: self.resolution,
            max_joints: self.max_joints,
            ..RigOptions::default()
        }
    }
}

/// Whether a fit trains on the dataset's anchor views.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum AnchorViews {
    /// Train on them (where the dataset has them).
    #[default]
    Use,
    /// Hold them out and train on the reference view alone, as if the dataset were one
    /// video: to measure what a single video gives (the shape prior then applies).
    Ignore,
}

impl AnchorViews {
    pub fn name(self) -> &'static str {
        match self {
            AnchorViews::Use => "use",
            AnchorViews::Ignore => "ignore",
        }
    }
}

/// Everything a fit is configured by.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitConfig {
    pub seed: u64,
    /// Old manifests have no such key: they used their anchors.
    #[serde(default)]
    pub anchor_views: AnchorViews,
    #[serde(rename = "static")]
    pub static_stage: StaticConfig,
    #[serde(default)]
    pub rig: RigConfig,
    #[serde(default)]
    pub rigid: RigidConfig,
    #[serde(default)]
    pub nonrigid: NonrigidConfig,
    #[serde(default)]
    pub prior: PriorConfig,
    #[serde(default)]
    pub shape_prior: ShapePriorConfig,
}

/// Named starting points for a configuration.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    /// The paper's step counts.
    Paper,
    /// Short, for demos and tests.
    Quick,
    /// With the diffusion prior on a CPU, in the spirit of DreamGaussian: 500 static
    /// steps, each with an SDS view, then the quick preset's dynamic stages with SDS on
    /// every 10th step (720 SDS evaluations in a full fit of 32 frames).
    CpuPrior,
}

impl Preset {
    pub fn name(self) -> &'static str {
        match self {
            Preset::Paper => "paper",
            Preset::Quick => "quick",
            Preset::CpuPrior => "cpu-prior",
        }
    }

    pub fn config(self) -> FitConfig {
        let paper = FitConfig {
            seed: 0,
            anchor_views: AnchorViews::Use,
            static_stage: StaticConfig {
                steps: 1500,
                num_points: 10_000,
                init_radius: 0.0,
                sh_degree: 0,
                anchors_per_step: 2,
                loss: Losses::PAPER,
                lr: GaussianLr {
                    position_init: 1e-3,
                    position_final: 2e-5,
                    position_delay_mult: 0.02,
                    position_delay_steps: 0,
                    feature: 0.01,
                    opacity: 0.05,
                    scaling: 0.005,
                    rotation: 0.005,
                },
                densify: DensifyConfig {
                    from: 100,
                    until: 1000,
                    every: 100,
                    grad_threshold: 1e-4,
                    percent_dense: 0.01,
                    extent_radii: 8.0,
                    min_opacity: 0.01,
                    opacity_reset_every: 700,
                    max_screen_fraction: 0.2,
                    max_gaussians: 200_000,
                },
                checkpoint_every: 500,
                // Off: the rig is extracted from this model's opacity-weighted density,
                // and pruning it moved quick full fits of the demo's data by -0.2 to
                // -4.6 dB on the eval views (the static model alone: +0.04 dB); 0.05 is
                // the value to turn it on with.
                prune_opacity: 0.0,
                prune_weight: 0.5,
            },
            rigid: RigidConfig {
                // The paper's 2500 steps were for 32-frame clips.
                steps_per_frame: 78,
                steps: None,
                anchors_per_step: 2,
                window: 1,
                sweep: 0.5,
                lr_pose_init: 5e-3,
                lr_pose_final: 5e-4,
                lr_root_init: 2e-3,
                lr_root_final: 2e-4,
                // The coarse mask term pulls a fast limb to where it went, which the
                // per-pixel terms cannot see from a neighbouring frame's pose
                // (docs/design.md, "rigid").
                loss: Losses {
                    lambda_mask_coarse: 3e4,
                    ..Losses::PAPER
                },
                checkpoint_every: 500,
                simplify: SimplifyConfig::default(),
                // Weak pulls: on cesium_man's rigid stage (paper preset), 1e-3 scored
                // best of 1e-3 … 10 (docs/design.md, "rigid").
                refine_skin: SkinRefineConfig {
                    enabled: true,
                    ..SkinRefineConfig::default()
                },
                refine_gaussians: GaussianRefineConfig {
                    enabled: true,
                    ..GaussianRefineConfig::default()
                },
            },
            // Limb distances beat the paper's joint distances on cesium_man's rigid-only
            // fit by 0.3–0.4 dB (docs/design.md, "rig").
            rig: RigConfig {
                skinning: SkinningMode::Limb,
                ..RigConfig::default()
            },
            prior: PriorConfig::default(),
            shape_prior: ShapePriorConfig::default(),
            nonrigid: NonrigidConfig {
                steps: 7000,
                anchors_per_step: 2,
                features: 16,
                resolution: 32,
                multires: vec![1, 2],
                frames_per_time_cell: 2,
                hidden: 64,
                bounds_padding: 0.1,
                lr_planes_init: 1.6e-3,
                lr_planes_final: 1.6e-5,
                lr_mlp_init: 1.6e-4,
                lr_mlp_final: 1.6e-6,
                lr: NONRIGID_LR,
                loss: Losses::PAPER,
                lambda_plane_tv: 0.04,
                lambda_time_smoothness: 0.2,
                lambda_time_l1: 0.02,
                checkpoint_every: 1000,
                // Quick nonrigid-mode fits of the demo's data and of a 4-frame quadruped:
                // 0.05 cost them -0.02 and -0.07 dB on the eval views, 0.02 0.00 and
                // -0.01 dB (977 and 1152 of their 1728 Gaussians pruned).
                prune_opacity: 0.02,
                prune_weight: 0.5,
            },
        };
        match self {
            Preset::Paper => paper,
            Preset::CpuPrior => {
                // DreamGaussian's image-to-3D schedule: 500 steps with one SDS view each,
                // densifying every 100 from step 100 (here until 400, to settle).
                let mut c = Preset::Quick.config();
                let s = &mut c.static_stage;
                s.steps = 500;
                s.densify.from = 100;
                s.densify.until = 400;
                s.densify.every = 100;
                // An SDS step costs seconds on a CPU: the motion mostly comes from the
                // video, the prior keeps the sides plausible on a tenth of the steps.
                c.prior.dynamic_every = 10;
                c
            }
            Preset::Quick => {
                let mut c = paper;
                let s = &mut c.static_stage;
                s.steps = 300;
                s.num_points = 5_000;
                s.densify.from = 50;
                s.densify.until = 220;
                s.densify.every = 50;
                s.densify.opacity_reset_every = 0;
                s.checkpoint_every = 100;
                c.rigid.steps_per_frame = 50;
                let g = &mut c.rigid.refine_gaussians;
                (
                    g.steps_per_frame,
                    g.refit_steps_per_frame,
                    g.again_steps_per_frame,
                ) = (20, 10, 10);
                c.nonrigid.steps = 600;
                c.nonrigid.checkpoint_every = 200;
                c
            }
        }
    }
}

impl FitConfig {
    /// The SDS evaluations (prior calls) of `stages` of a fit with this configuration: the static
    /// stage on every step, the dynamic ones on every `dynamic_every`-th, each
    /// `views_per_step` times, on a clip of `frames` frames. The rig step has none.
    pub fn sds_evaluations(&self, stages: &[StageId], frames: usize) -> u64 {
        let p = &self.prior;
        let dynamic = |steps: u32| match p.dynamic_every {
            0 => 0,
            n => steps.div_ceil(n) as u64,
        };
        let steps: u64 = stages
            .iter()
            .map(|s| match s {
                StageId::Static => self.static_stage.steps as u64,
                StageId::Rig => 0,
                StageId::Rigid => dynamic(self.rigid.steps(frames)),
                StageId::Nonrigid => dynamic(self.nonrigid.steps),
            })
            .sum();
        steps * p.views_per_step as u64
    }

    /// `preset` with the keys of a TOML document laid over it. Unknown keys are refused.
    pub fn from_toml(preset: Preset, text: &str, origin: &str) -> Result<FitConfig, FitError> {
        let overrides: toml::Table =
            text.parse()
                .map_err(|e: toml::de::Error| FitError::Config {
                    key: origin.to_string(),
                    message: e.message().to_string(),
                })?;
        let base = toml::Table::try_from(preset.config()).expect("config serialises");
        let mut merged = base.clone();
        merge(&mut merged, overrides.clone());
        let config: FitConfig =
            toml::Value::Table(merged)
                .try_into()
                .map_err(|e: toml::de::Error| FitError::Config {
                    key: match culprit(&base, &overrides, &[]) {
                        Some(key) => format!("{origin}: {key}"),
                        None => origin.to_string(),
                    },
                    message: e.message().to_string(),
                })?;
        // A number beyond f32 reads as ±inf: the error shows it as written.
        for limit in config.limits() {
            if let (Number::Real(v), Some(w)) = (limit.value, written(&overrides, &limit.key)) {
                if v.is_infinite() && w.is_finite() {
                    return Err(FitError::Config {
                        key: format!("{origin}: {}", limit.key),
                        message: format!("{w:e} is outside {}", limit.range),
                    });
                }
            }
        }
        // A value out of range names the file as well as the key.
        config.validate().map_err(|e| match e {
            FitError::Config { key, message } => FitError::Config {
                key: format!("{origin}: {key}"),
                message,
            },
            other => other,
        })?;
        Ok(config)
    }

    /// Every numeric key of the configuration with its value and the range it must lie
    /// in, in the order of `--print-config`: what [`FitConfig::validate`] checks first
    /// (docs/formats.md, "Configuration ranges", lists the same).
    pub fn limits(&self) -> Vec<Limit> {
        let mut l = Limits(Vec::new());
        l.count("seed", self.seed, Range::Count(0, u64::MAX));

        let s = &self.static_stage;
        l.count("static.steps", s.steps.into(), STEPS);
        l.count("static.num_points", s.num_points.into(), GAUSSIANS);
        // 0 estimates the radius from the masks.
        l.real(
            "static.init_radius",
            s.init_radius,
            Range::closed(0.0, WORLD),
        );
        l.count(
            "static.sh_degree",
            s.sh_degree.into(),
            Range::Count(0, skelgs_core::gaussians::MAX_SH_DEGREE as u64),
        );
        l.count(
            "static.anchors_per_step",
            s.anchors_per_step.into(),
            ANCHORS,
        );
        s.loss.limits("static.loss", &mut l);
        s.lr.limits("static.lr", &mut l);
        let d = &s.densify;
        l.count("static.densify.from", d.from.into(), STEPS_OR_NONE);
        l.count("static.densify.until", d.until.into(), STEPS_OR_NONE);
        l.count("static.densify.every", d.every.into(), STEPS);
        // 3DGS's threshold is 2e-4; at 1 nothing densifies.
        l.real(
            "static.densify.grad_threshold",
            d.grad_threshold,
            Range::left_open(0.0, 1.0),
        );
        l.real(
            "static.densify.percent_dense",
            d.percent_dense,
            Range::left_open(0.0, 1.0),
        );
        l.real(
            "static.densify.extent_radii",
            d.extent_radii,
            Range::left_open(0.0, 100.0),
        );
        l.real("static.densify.min_opacity", d.min_opacity, RATE);
        l.count(
            "static.densify.opacity_reset_every",
            d.opacity_reset_every.into(),
            STEPS_OR_NONE,
        );
        l.real(
            "static.densify.max_screen_fraction",
            d.max_screen_fraction,
            Range::left_open(0.0, 10.0),
        );
        l.count(
            "static.densify.max_gaussians",
            d.max_gaussians.into(),
            GAUSSIANS,
        );
        l.count("static.checkpoint_every", s.checkpoint_every.into(), STEPS);
        // 0 prunes no floater; at 1 every Gaussian under the weight would go.
        l.real("static.prune_opacity", s.prune_opacity, RATE);
        l.real(
            "static.prune_weight",
            s.prune_weight,
            Range::closed(0.0, WORLD),
        );

        // The limits `skelgs rig` also enforces on its flags.
        let g = &self.rig;
        l.count("rig.max_joints", g.max_joints as u64, Range::Count(1, 256));
        l.count("rig.k", g.k as u64, Range::Count(1, 16));
        l.count("rig.resolution", g.resolution as u64, Range::Count(16, 512));

        let r = &self.rigid;
        l.count(
            "rigid.steps_per_frame",
            r.steps_per_frame.into(),
            Range::Count(1, MAX_STEPS_PER_FRAME.into()),
        );
        // 0 keeps the rest pose on every frame: asked for by name, not by a per-frame 0.
        if let Some(steps) = r.steps {
            l.count("rigid.steps", steps.into(), STEPS_OR_NONE);
        }
        l.count("rigid.anchors_per_step", r.anchors_per_step.into(), ANCHORS);
        l.count("rigid.window", r.window.into(), Range::Count(0, 16));
        l.real("rigid.sweep", r.sweep, UNIT);
        for (key, v) in [
            ("rigid.lr_pose_init", r.lr_pose_init),
            ("rigid.lr_pose_final", r.lr_pose_final),
            ("rigid.lr_root_init", r.lr_root_init),
            ("rigid.lr_root_final", r.lr_root_final),
        ] {
            l.real(key, v, DECAYING_RATE);
        }
        r.loss.limits("rigid.loss", &mut l);
        l.count("rigid.checkpoint_every", r.checkpoint_every.into(), STEPS);
        let m = &r.simplify;
        l.real(
            "rigid.simplify.merge_degrees",
            m.merge_degrees,
            Range::closed(0.0, 180.0),
        );
        l.real("rigid.simplify.min_weight", m.min_weight, UNIT);
        l.count(
            "rigid.simplify.refit_steps_per_frame",
            m.refit_steps_per_frame.into(),
            PER_FRAME,
        );
        l.real(
            "rigid.simplify.max_loss_db",
            m.max_loss_db,
            Range::closed(0.0, 100.0),
        );
        let f = &r.refine_skin;
        l.real("rigid.refine_skin.from", f.from, UNIT);
        l.real("rigid.refine_skin.lr", f.lr, Range::open(0.0, 10.0));
        l.real("rigid.refine_skin.lambda_prior", f.lambda_prior, WEIGHT);
        l.real("rigid.refine_skin.lambda_smooth", f.lambda_smooth, WEIGHT);
        l.count(
            "rigid.refine_skin.neighbours",
            f.neighbours as u64,
            Range::Count(1, 64),
        );
        let g = &r.refine_gaussians;
        for (key, v) in [
            ("steps_per_frame", g.steps_per_frame),
            ("refit_steps_per_frame", g.refit_steps_per_frame),
            ("again_steps_per_frame", g.again_steps_per_frame),
        ] {
            l.count(format!("rigid.refine_gaussians.{key}"), v.into(), PER_FRAME);
        }
        g.lr.limits("rigid.refine_gaussians.lr", &mut l);

        let n = &self.nonrigid;
        l.count("nonrigid.steps", n.steps.into(), STEPS);
        l.count(
            "nonrigid.anchors_per_step",
            n.anchors_per_step.into(),
            ANCHORS,
        );
        l.count("nonrigid.features", n.features as u64, Range::Count(1, 256));
        l.count(
            "nonrigid.resolution",
            n.resolution as u64,
            Range::Count(2, 512),
        );
        for (i, &m) in n.multires.iter().enumerate() {
            l.count(
                format!("nonrigid.multires[{i}]"),
                m as u64,
                Range::Count(1, 16),
            );
        }
        l.count(
            "nonrigid.frames_per_time_cell",
            n.frames_per_time_cell as u64,
            Range::Count(1, 1024),
        );
        l.count("nonrigid.hidden", n.hidden as u64, Range::Count(1, 1024));
        // A fraction of the box's size per side: beyond 10 the Gaussians share a few
        // cells of the planes.
        l.real(
            "nonrigid.bounds_padding",
            n.bounds_padding,
            Range::closed(0.0, 10.0),
        );
        for (key, v) in [
            ("nonrigid.lr_planes_init", n.lr_planes_init),
            ("nonrigid.lr_planes_final", n.lr_planes_final),
            ("nonrigid.lr_mlp_init", n.lr_mlp_init),
            ("nonrigid.lr_mlp_final", n.lr_mlp_final),
        ] {
            l.real(key, v, DECAYING_RATE);
        }
        n.lr.limits("nonrigid.lr", &mut l);
        n.loss.limits("nonrigid.loss", &mut l);
        for (key, v) in [
            ("nonrigid.lambda_plane_tv", n.lambda_plane_tv),
            ("nonrigid.lambda_time_smoothness", n.lambda_time_smoothness),
            ("nonrigid.lambda_time_l1", n.lambda_time_l1),
        ] {
            l.real(key, v, WEIGHT);
        }
        l.count(
            "nonrigid.checkpoint_every",
            n.checkpoint_every.into(),
            STEPS,
        );
        l.real("nonrigid.prune_opacity", n.prune_opacity, RATE);
        l.real(
            "nonrigid.prune_weight",
            n.prune_weight,
            Range::closed(0.0, WORLD),
        );

        let p = &self.prior;
        // Each SDS view is a diffusion evaluation (seconds on a CPU).
        l.count(
            "prior.views_per_step",
            p.views_per_step.into(),
            Range::Count(1, 16),
        );
        l.count("prior.dynamic_every", p.dynamic_every.into(), STEPS_OR_NONE);
        l.real("prior.lambda_sds", p.lambda_sds, WEIGHT);
        l.real(
            "prior.elevation_range_deg",
            p.elevation_range_deg,
            Range::closed(0.0, 89.0),
        );
        l.real("prior.fov_deg", p.fov_deg, Range::open(1.0, 170.0));
        l.real("prior.radius", p.radius, Range::left_open(0.0, WORLD));

        let h = &self.shape_prior;
        // Six anchor cameras.
        l.count(
            "shape_prior.views_per_step",
            h.views_per_step.into(),
            Range::Count(1, 6),
        );
        // Fractions of the reference view's: it keeps the authority.
        l.real("shape_prior.mask_weight", h.mask_weight, UNIT);
        l.real("shape_prior.rgb_weight", h.rgb_weight, UNIT);
        l.real(
            "shape_prior.depth_scale",
            h.depth_scale,
            Range::left_open(0.0, 10.0),
        );
        l.real(
            "shape_prior.depth_offset",
            h.depth_offset,
            Range::closed(-WORLD, WORLD),
        );
        l.0
    }

    /// Refuses out-of-range values, naming the key, the value as written and the
    /// range, and then combinations of values that cannot work.
    pub fn validate(&self) -> Result<(), FitError> {
        self.refusal().map_or(Ok(()), |r| {
            Err(FitError::Config {
                key: r.key,
                message: r.message,
            })
        })
    }

    /// What [`FitConfig::validate`] refuses first, if anything.
    fn refusal(&self) -> Option<Refusal> {
        let refuse = |key: &str, message: String| {
            Some(Refusal {
                key: key.to_string(),
                message,
            })
        };
        for limit in self.limits() {
            if !limit.range.admits(limit.value) {
                return refuse(
                    &limit.key,
                    format!("{} is outside {}", limit.value, limit.range),
                );
            }
        }
        for (prefix, lr) in [
            ("static.lr", &self.static_stage.lr),
            ("rigid.refine_gaussians.lr", &self.rigid.refine_gaussians.lr),
            ("nonrigid.lr", &self.nonrigid.lr),
        ] {
            if (lr.position_init > 0.0) != (lr.position_final > 0.0) {
                return refuse(
                    &format!("{prefix}.position_final"),
                    format!(
                        "{} must be 0 exactly when {prefix}.position_init ({}) is",
                        Number::Real(lr.position_final),
                        Number::Real(lr.position_init)
                    ),
                );
            }
        }
        for (prefix, loss) in [
            ("static.loss", &self.static_stage.loss),
            ("rigid.loss", &self.rigid.loss),
            ("nonrigid.loss", &self.nonrigid.loss),
        ] {
            if loss.lambda_rgb + loss.lambda_mask <= 0.0 {
                return refuse(
                    &format!("{prefix}.lambda_rgb"),
                    "lambda_rgb and lambda_mask are both 0: nothing to fit".into(),
                );
            }
        }
        let d = &self.static_stage.densify;
        if d.from > d.until {
            return refuse(
                "static.densify.from",
                format!(
                    "{} is after densify.until ({}): densification would never run",
                    d.from, d.until
                ),
            );
        }
        let n = &self.nonrigid;
        if !(1..=8).contains(&n.multires.len()) {
            return refuse(
                "nonrigid.multires",
                format!(
                    "{:?} has {} scales: give one to eight multipliers in 1..=16",
                    n.multires,
                    n.multires.len()
                ),
            );
        }
        // The three spatial planes of every scale, before anything is allocated (the
        // space-time planes grow with the clip, and are far smaller).
        let spatial: u64 = n
            .multires
            .iter()
            .map(|&m| 3 * (n.resolution as u64 * m as u64).pow(2) * n.features as u64)
            .sum();
        if spatial > MAX_FIELD_PARAMETERS {
            return refuse(
                "nonrigid.resolution",
                format!(
                    "the field's spatial planes (resolution {} × multires {:?} × {} features) would hold {spatial} values, above the limit of {MAX_FIELD_PARAMETERS}",
                    n.resolution, n.multires, n.features
                ),
            );
        }
        None
    }
}

/// `line` of TOML with each float of its value (after `=`, outside strings) in the
/// shortest form that reads back as the same f32.
fn shortest_floats(line: &str) -> String {
    let Some((key, value)) = line.split_once('=') else {
        return line.to_string();
    };
    if value.contains('"') || value.contains('\'') {
        return line.to_string();
    }
    let mut out = String::with_capacity(line.len());
    let mut token = String::new();
    let flush = |token: &mut String, out: &mut String| {
        let is_float = token.contains(['.', 'e', 'E']);
        match token.parse::<f64>() {
            Ok(x) if is_float && (x as f32) as f64 == x => out.push_str(&format!("{:?}", x as f32)),
            _ => out.push_str(token),
        }
        token.clear();
    };
    for c in value.chars() {
        let continues = c.is_ascii_digit()
            || matches!(c, '.' | 'e' | 'E')
            || (matches!(c, '-' | '+') && (token.is_empty() || token.ends_with(['e', 'E'])));
        if continues {
            token.push(c);
        } else {
            flush(&mut token, &mut out);
            out.push(c);
        }
    }
    flush(&mut token, &mut out);
    format!("{key}={out}")
}

impl FitConfig {
    /// The configuration as TOML that [`FitConfig::from_toml`] reads back, each number
    /// as the user would write it: the `toml` crate widens an f32 to f64 before it
    /// prints it (`0.2` becomes `0.20000000298023224`), and every float of the
    /// configuration is an f32, so each float is printed again in its shortest f32 form.
    pub fn to_toml(&self) -> String {
        let text = toml::to_string(self).expect("the configuration serialises to TOML");
        text.lines()
            .map(shortest_floats)
            .collect::<Vec<_>>()
            .join("\n")
            + "\n"
    }

    /// Reads a configuration stored as JSON (in `asset.json` or a checkpoint), moving
    /// the loss weights of configurations written before they had their own `loss`
    /// table into it.
    pub fn from_json(mut value: serde_json::Value) -> Result<FitConfig, StoredConfigError> {
        const LOSS_KEYS: [&str; 4] = ["lambda_rgb", "lambda_mask", "rgb_loss", "lambda_dssim"];
        for stage in ["static", "rigid", "nonrigid"] {
            let Some(table) = value.get_mut(stage).and_then(|s| s.as_object_mut()) else {
                continue;
            };
            if table.contains_key("loss") || !LOSS_KEYS.iter().any(|k| table.contains_key(*k)) {
                continue;
            }
            let mut loss = serde_json::Map::new();
            for key in LOSS_KEYS {
                if let Some(v) = table.remove(key) {
                    loss.insert(key.to_string(), v);
                }
            }
            table.insert("loss".into(), serde_json::Value::Object(loss));
        }
        let config: FitConfig = serde_json::from_value(value)?;
        // What a `--config` file may not hold, a stored configuration may not either.
        match config.refusal() {
            Some(r) => Err(StoredConfigError::Invalid {
                key: r.key,
                message: r.message,
            }),
            None => Ok(config),
        }
    }
}

/// The key of `overrides` (the tables at `path` of a document) whose value alone makes
/// `base` unreadable as a configuration: a deserialisation error does not say where it
/// is (`invalid value: integer `-1`, expected u32`).
fn culprit(base: &toml::Table, overrides: &toml::Table, path: &[&str]) -> Option<String> {
    overrides.iter().find_map(|(k, v)| {
        let mut one = toml::Table::from_iter([(k.clone(), v.clone())]);
        for table in path.iter().rev() {
            one = toml::Table::from_iter([(table.to_string(), toml::Value::Table(one))]);
        }
        let mut merged = base.clone();
        merge(&mut merged, one);
        if toml::Value::Table(merged).try_into::<FitConfig>().is_ok() {
            return None;
        }
        let inner = [path, &[k.as_str()]].concat();
        // The innermost key to blame, or the table itself.
        match v {
            toml::Value::Table(t) => culprit(base, t, &inner),
            _ => None,
        }
        .or_else(|| Some(inner.join(".")))
    })
}

/// The float that `overrides` sets at the dotted `key`, if any.
fn written(overrides: &toml::Table, key: &str) -> Option<f64> {
    let (tables, leaf) = match key.rsplit_once('.') {
        Some((tables, leaf)) => (tables.split('.').collect(), leaf),
        None => (Vec::new(), key),
    };
    let table = tables
        .into_iter()
        .try_fold(overrides, |t, k| t.get(k)?.as_table())?;
    table.get(leaf)?.as_float()
}

/// Lays `over` onto `base`, recursing into tables.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn printed_numbers_are_as_a_person_writes_them() {
        let text = Preset::Quick.config().to_toml();
        assert!(text.contains("lambda_dssim = 0.2\n"), "{text}");
        assert!(!text.contains("0000000"), "{text}");
        let widened = format!("a = [-10.0, {:e}, {}, 7]", 3e-5f32 as f64, 0.05f32 as f64);
        assert_eq!(shortest_floats(&widened), "a = [-10.0, 3e-5, 0.05, 7]");
        assert_eq!(
            shortest_floats("name = \"1.10000002\""),
            "name = \"1.10000002\""
        );
    }

    #[test]
    fn printed_toml_reads_back_and_old_json_migrates() {
        for preset in [Preset::Paper, Preset::Quick, Preset::CpuPrior] {
            let mut c = preset.config();
            c.seed = 9;
            c.rig.k = 3;
            let back = FitConfig::from_toml(Preset::Paper, &c.to_toml(), "printed").unwrap();
            assert_eq!(back, c);
        }
        // A configuration written before the loss weights had their own table (and
        // before the coarse mask term, the skinning refinement and the Gaussians'
        // training in rigid mode, which it reads as off, and before the limb distance:
        // it reads the paper's).
        let mut c = Preset::Quick.config();
        let mut v = serde_json::to_value(&c).unwrap();
        for stage in ["static", "rigid", "nonrigid"] {
            let t = v[stage].as_object_mut().unwrap();
            let loss = t.remove("loss").unwrap();
            for (k, x) in loss.as_object().unwrap() {
                if k != "lambda_mask_coarse" && k != "mask_coarse_blur" {
                    t.insert(k.clone(), x.clone());
                }
            }
        }
        v.as_object_mut().unwrap().remove("rig");
        v["rigid"].as_object_mut().unwrap().remove("refine_skin");
        v["rigid"]
            .as_object_mut()
            .unwrap()
            .remove("refine_gaussians");
        c.rigid.loss.lambda_mask_coarse = 0.0;
        c.rigid.refine_skin.enabled = false;
        c.rigid.refine_gaussians = GaussianRefineConfig::default();
        c.rig = RigConfig::default();
        assert_eq!(c.rig.skinning, SkinningMode::Idw);
        assert_eq!(FitConfig::from_json(v).unwrap(), c);
    }

    #[test]
    fn cpu_prior_preset_is_the_documented_schedule() {
        let c = Preset::CpuPrior.config();
        c.validate().unwrap();
        assert_eq!(Preset::CpuPrior.name(), "cpu-prior");
        assert_eq!(
            (
                c.static_stage.steps,
                c.rigid.steps_per_frame,
                c.rigid.steps,
                c.nonrigid.steps
            ),
            (500, 50, None, 600)
        );
        assert_eq!((c.prior.views_per_step, c.prior.dynamic_every), (1, 10));
        let d = &c.static_stage.densify;
        assert_eq!((d.from, d.until, d.every), (100, 400, 100));
        // On an 8-frame clip: steps 0, 10, …, 390 of the rigid stage's 400; 0, …, 590 of
        // the non-rigid one.
        let on: Vec<u32> = (0..c.rigid.steps(8))
            .filter(|&s| c.prior.sds_on_dynamic_step(s))
            .collect();
        assert_eq!((on.len(), on[1], *on.last().unwrap()), (40, 10, 390));
        assert_eq!(c.sds_evaluations(&StageId::ALL, 8), 500 + 40 + 60);
        assert_eq!(
            c.sds_evaluations(&[StageId::Static, StageId::Nonrigid], 8),
            560
        );
        // The paper's preset guides every step of every stage (its rigid stage 78 steps
        // per frame); 0 turns the dynamic off.
        let mut p = Preset::Paper.config();
        assert_eq!(p.sds_evaluations(&StageId::ALL, 32), 1500 + 2496 + 7000);
        // A fixed step count overrides the per-frame budget.
        let mut fixed = p.clone();
        fixed.rigid.steps = Some(2500);
        assert_eq!(fixed.sds_evaluations(&StageId::ALL, 7), 1500 + 2500 + 7000);
        p.prior.dynamic_every = 0;
        p.prior.views_per_step = 2;
        assert!(!p.prior.sds_on_dynamic_step(0));
        assert_eq!(p.sds_evaluations(&StageId::ALL, 32), 3000);
    }

    #[test]
    fn presets_are_valid_and_overrides_apply() {
        Preset::Paper.config().validate().unwrap();
        Preset::Quick.config().validate().unwrap();
        let c = FitConfig::from_toml(
            Preset::Quick,
            "seed = 4\n[static]\nsteps = 7\n[static.densify]\nfrom = 3\n",
            "x.toml",
        )
        .unwrap();
        assert_eq!(
            (c.seed, c.static_stage.steps, c.static_stage.densify.from),
            (4, 7, 3)
        );
        assert_eq!(
            c.static_stage.num_points, 5_000,
            "untouched keys keep the preset"
        );
    }

    #[test]
    fn unknown_keys_and_bad_values_are_named() {
        let e = FitConfig::from_toml(Preset::Paper, "[static]\nstep = 7\n", "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown field `step`"), "{e}");
        let e = FitConfig::from_toml(Preset::Paper, "[static.lr]\nopacity = 2.0\n", "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("static.lr.opacity"), "{e}");
        let e = FitConfig::from_toml(Preset::Paper, "[static]\nsteps = -3\n", "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("x.toml"), "{e}");
        for (toml, key) in [
            ("[static]\nnum_points = 4000000000\n", "static.num_points"),
            ("[static]\nsteps = 4000000000\n", "static.steps"),
            (
                "[static.densify]\nmax_gaussians = 0\n",
                "static.densify.max_gaussians",
            ),
            (
                "[static.densify]\nfrom = 900\nuntil = 800\n",
                "static.densify.from",
            ),
            (
                "[nonrigid]\nresolution = 512\nfeatures = 256\nmultires = [16]\n",
                "nonrigid.resolution",
            ),
        ] {
            let e = FitConfig::from_toml(Preset::Paper, toml, "x.toml")
                .unwrap_err()
                .to_string();
            assert!(e.contains(key), "{toml}: {e}");
        }
        for (toml, key) in [
            (
                "[shape_prior]\nmask_weight = 1.5\n",
                "shape_prior.mask_weight",
            ),
            (
                "[shape_prior]\nviews_per_step = 0\n",
                "shape_prior.views_per_step",
            ),
            (
                "[shape_prior]\ndepth_offset = nan\n",
                "shape_prior.depth_offset",
            ),
            (
                "[shape_prior]\ndepth_scale = -1.0\n",
                "shape_prior.depth_scale",
            ),
        ] {
            let e = FitConfig::from_toml(Preset::Paper, toml, "x.toml")
                .unwrap_err()
                .to_string();
            assert!(e.contains(key) && e.contains("x.toml"), "{toml}: {e}");
        }
        let e = FitConfig::from_toml(Preset::Paper, "[rig]\nk = 0\n", "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("rig.k"), "{e}");
        let e = FitConfig::from_toml(
            Preset::Paper,
            "[static.loss]\nrgb_loss = \"l7\"\n",
            "x.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("l7"), "{e}");
    }
}
