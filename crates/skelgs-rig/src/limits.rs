//! The limits the readers (rig GLB/glTF, rig JSON, motion GLB/glTF, BVH) and the motion
//! edits enforce, in one place. Each is checked *before* anything of that size is
//! allocated, and an input beyond one is refused with an error that names the limit
//! (the constant's name and value), so a user knows what to change.

/// Most frames of a motion: an imported clip (glTF clip length × fps + 1, a BVH's
/// `Frames:`) and the result of a retime (`--speed`, `--loop`). 100 000 frames is
/// about 55 minutes at 30 fps.
pub const MAX_FRAMES: usize = 100_000;

/// Most joints of a rig (a glTF skin, a rig JSON, a BVH hierarchy).
pub const MAX_JOINTS: usize = 4096;

/// Most frames × joints of a motion (its `[T, B, 4]` rotations: 64 MiB of f32).
pub const MAX_FRAME_JOINTS: usize = 4_000_000;

/// Largest absolute coordinate (scene units) of a joint position, node translation,
/// BVH offset or position channel, or a root translation edit. Beyond it f32 geometry
/// loses all precision (and squares overflow); every real asset is far inside.
pub const MAX_COORDINATE: f32 = 1.0e6;

/// Largest |angle| in degrees of a BVH rotation channel or an Euler edit (a larger
/// one is not a real pose: f32 has no precision left for its remainder).
pub const MAX_ANGLE_DEGREES: f32 = 1.0e6;

/// Largest external glTF buffer (`.bin` beside the `.gltf`) that is read.
pub const MAX_BUFFER_BYTES: u64 = 1 << 30;

/// Largest BVH or rig JSON file that is read.
pub const MAX_TEXT_BYTES: u64 = 1 << 30;

/// Most channels of one BVH joint (three positions and three rotations).
pub const MAX_BVH_CHANNELS: usize = 6;

/// Smallest |determinant| of an inverse bind matrix or a node matrix, and smallest
/// |component| of a node scale: below it the transform has no inverse.
pub const MIN_DETERMINANT: f32 = 1.0e-12;

/// Names a limit in an error: `"MAX_FRAMES = 100000"`.
#[macro_export]
#[doc(hidden)]
macro_rules! limit {
    ($name:ident) => {
        format!("{} = {}", stringify!($name), $crate::limits::$name)
    };
}
