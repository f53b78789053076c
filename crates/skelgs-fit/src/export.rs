//! The GLB of an asset with a given motion: armature, skin, animation, a skinned proxy
//! mesh with vertex colours and the Gaussians (`skelgs export --glb` and the studio).

use skelgs_rig::extract::{surface_of, RigOptions};
use skelgs_rig::gltf_export::{to_glb, Export};
use skelgs_rig::motion::Motion;
use skelgs_rig::skeleton::Skeleton;
use skelgs_rig::skinning::{skin, SkinningMode};

use crate::asset::Asset;
use crate::FitError;

/// What went into a GLB.
pub struct GlbSummary {
    pub joints: usize,
    pub frames: usize,
    pub triangles: usize,
    pub gaussians: usize,
}

/// The GLB bytes of `asset` rigged by `skeleton`, animated by `motion` at `fps` frames per
/// second, with the proxy mesh and the Gaussians when asked.
pub fn glb(
    asset: &Asset,
    skeleton: &Skeleton,
    motion: Option<(&Motion, f32)>,
    with_mesh: bool,
    with_gaussians: bool,
) -> Result<(Vec<u8>, GlbSummary), FitError> {
    let gaussian_skin = asset.skin()?;
    let mesh = if with_mesh {
        let mut surface = surface_of(&asset.canonical, &RigOptions::default())?
            .mesh
            .largest_component();
        surface.colour_from(&asset.canonical);
        // Skinned as the Gaussians were (an asset without a record: as the paper).
        let mode = asset
            .manifest
            .skinning
            .as_ref()
            .map_or(SkinningMode::Idw, |s| s.mode);
        let weights = skin(&surface.positions, skeleton, 4, mode);
        Some((surface, weights))
    } else {
        None
    };
    let export = Export {
        skeleton,
        motion,
        mesh: mesh.as_ref().map(|(m, w)| (m, w)),
        gaussians: with_gaussians.then_some((&asset.canonical, gaussian_skin.as_ref())),
    };
    let bytes = to_glb(&export)?;
    Ok((
        bytes,
        GlbSummary {
            joints: skeleton.len(),
            frames: motion.map_or(0, |(m, _)| m.frames),
            triangles: mesh.as_ref().map_or(0, |(m, _)| m.triangles.len()),
            gaussians: if with_gaussians {
                asset.canonical.len()
            } else {
                0
            },
        },
    ))
}
