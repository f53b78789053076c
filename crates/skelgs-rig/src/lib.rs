//! From canonical Gaussians to a rig (paper §3.1 "Skeleton Generation", §3.2 "Skeletal
//! Skinning Weights"): the density [`grid`] and the solid it encloses, the [`surface`]
//! mesh, [`joints`] on the medial axis, the kinematic [`tree`], [`skinning`] weights,
//! and [`skeleton`] import and export; then [`kinematics`] (FK + LBS) and the
//! [`motion`] it plays, with its edits, and [`simplify`] for a skeleton after a fit.

pub mod align;
pub mod bvh;
pub mod edit;
pub mod extract;
pub mod gltf_export;
pub mod gltf_io;
pub(crate) mod gltf_read;
pub mod grid;
pub mod joints;
pub mod kinematics;
pub mod limits;
pub mod motion;
pub mod motion_import;
pub mod naming;
pub mod simplify;
pub mod skeleton;
pub mod skinning;
pub mod surface;
pub mod tree;

/// Errors of building or importing a rig, naming the source.
#[derive(Debug, thiserror::Error)]
pub enum RigError {
    #[error(transparent)]
    Core(#[from] skelgs_core::CoreError),
    #[error("{origin}: {message}")]
    Invalid { origin: String, message: String },
}

/// Reads a whole regular file of at most `max` bytes (the limit's `name` in the error);
/// a larger file, or one that is not a regular file (a device, a pipe), is refused
/// before anything is read.
pub(crate) fn read_limited(
    path: &std::path::Path,
    max: u64,
    name: &str,
) -> Result<Vec<u8>, RigError> {
    use std::io::Read;
    let bad = |message: String| RigError::Invalid {
        origin: path.display().to_string(),
        message,
    };
    let file = std::fs::File::open(path).map_err(|e| bad(format!("unreadable: {e}")))?;
    let meta = file
        .metadata()
        .map_err(|e| bad(format!("unreadable: {e}")))?;
    if !meta.is_file() {
        return Err(bad("is not a regular file".into()));
    }
    if meta.len() > max {
        return Err(bad(format!(
            "has {} bytes, more than {name} = {max}",
            meta.len()
        )));
    }
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    file.take(max + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| bad(format!("unreadable: {e}")))?;
    if bytes.len() as u64 > max {
        return Err(bad(format!("has more than {name} = {max} bytes")));
    }
    Ok(bytes)
}
