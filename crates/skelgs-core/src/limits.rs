//! Every user-facing limit of the skelgs-core readers, in one place. A reader that
//! refuses an input because of one of these names the constant in its message (e.g.
//! "above the limit MAX_IMAGE_PIXELS = 33554432"), so the limit can be found here.
//!
//! The limits keep a malformed or hostile file from sizing an allocation: a reader
//! checks every count against the bytes actually present (binary formats) and against
//! these limits (text formats, and sizes that decide later allocations, such as a
//! camera's pixel count) before it allocates anything from it.

/// Room a PNG reader gives its decoder, beyond the pixels, for a compressed ICC profile
/// (`iCCP`): real profiles are at most a few MiB
/// ([`crate::image_io::png_limits`]).
pub const MAX_PNG_ICC_PROFILE_BYTES: u64 = 16 << 20;

/// Largest width or height of a camera image, in pixels.
pub const MAX_IMAGE_SIDE: u32 = 32_768;

/// Largest pixel count (`width · height`) of a camera image: 8192 × 4096. The renderer
/// and the losses keep a few dozen bytes per pixel, so this bounds one image's working
/// memory to about a gigabyte.
pub const MAX_IMAGE_PIXELS: u64 = 1 << 25;

/// Focal lengths must lie in `[MIN_FOCAL_RATIO · S, MAX_FOCAL_RATIO · S]` where `S` is
/// the image size along the same axis (`fx` with the width, `fy` with the height): a
/// field of view between about 0.06° and 179.9°.
pub const MIN_FOCAL_RATIO: f32 = 1e-3;
/// See [`MIN_FOCAL_RATIO`].
pub const MAX_FOCAL_RATIO: f32 = 1e3;

/// The principal point may lie at most this many image sizes outside the image:
/// `cx ∈ [−k W, (1 + k) W]`, `cy ∈ [−k H, (1 + k) H]`.
pub const PRINCIPAL_POINT_MARGIN: f32 = 4.0;

/// Largest magnitude of a camera translation and of an orbit radius, in world units.
/// Datasets are normalised to the unit ball (`docs/formats.md`, "World frame").
pub const MAX_WORLD_COORDINATE: f32 = 1e6;

/// Largest `frames` of a dataset (and of its ground truth): frame files are named with
/// four digits, `0000.png` to `9999.png`.
pub const MAX_FRAMES: usize = 10_000;

/// Frame rates a dataset may have (`fps`), in frames per second: from one frame every
/// 1000 s (a GIF's longest delay is 655.35 s) to 10⁴. Outside it the frame times are
/// absurd (1e-30 fps puts frame 1 at 1e30 s).
pub const MIN_FPS: f32 = 1e-3;
/// See [`MIN_FPS`].
pub const MAX_FPS: f32 = 1e4;

/// Largest number of views of a dataset.
pub const MAX_VIEWS: usize = 1_024;

/// Largest number of frame images of a dataset, `frames · views`.
pub const MAX_DATASET_IMAGES: usize = 1_000_000;

/// Longest view name, in bytes.
pub const MAX_NAME_LEN: usize = 255;

/// Largest JSON manifest (`dataset.json`, camera JSON, `ground_truth.json`), in bytes.
pub const MAX_JSON_BYTES: u64 = 64 << 20;

/// Deepest nesting of a JSON document.
pub const MAX_JSON_DEPTH: usize = 64;

/// Largest number of joints of a ground truth.
pub const MAX_JOINTS: usize = 65_535;

/// Longest PLY header, in bytes.
pub const MAX_PLY_HEADER_BYTES: usize = 1 << 20;

/// Largest row count of one PLY element. Binary files are further checked against the
/// bytes present; ASCII files against the lines present.
pub const MAX_PLY_ELEMENT_ROWS: u64 = 1 << 28;

/// Largest item count of one list property entry of a PLY row.
pub const MAX_PLY_LIST_LEN: u64 = 1 << 16;

/// An opacity logit of `+inf` (opacity 1, as PlayCanvas's splat-transform writes after
/// a round trip) is read as this value and `-inf` as its negative: `sigmoid(30)` is 1 in
/// float32, so the rendered result is the same and every later computation stays finite.
pub const OPACITY_LOGIT_INFINITY: f32 = 30.0;

/// Longest safetensors header, in bytes.
pub const MAX_SAFETENSORS_HEADER_BYTES: u64 = 16 << 20;

/// Largest number of tensors in a safetensors file.
pub const MAX_TENSORS: usize = 100_000;

/// Most dimensions of a tensor.
pub const MAX_TENSOR_RANK: usize = 8;

/// Formats a limit for a message: `NAME = value`.
#[macro_export]
#[doc(hidden)]
macro_rules! limit_text {
    ($name:ident) => {
        format!(
            "the limit {} = {} (skelgs_core::limits)",
            stringify!($name),
            $crate::limits::$name
        )
    };
}
