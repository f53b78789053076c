//! The rig stage: give an asset its skeleton (extracted from the canonical Gaussians, or
//! imported) and its skinning weights.

use std::path::Path;

use skelgs_core::tensors::{self, NamedTensor};
use skelgs_rig::align::{check_alignment, RigTransform};
use skelgs_rig::extract::{extract, surface_of, RigOptions};
use skelgs_rig::gltf_io::import_rig;
use skelgs_rig::skeleton::Skeleton;
use skelgs_rig::skinning::{skin, SkinWeights, SkinningMode};
use skelgs_rig::surface::TriMesh;

use crate::asset::{remove_stale, Asset, RigInfo, SkinningInfo, StageId, RIG_TENSORS, SURFACE};
use crate::FitError;

/// Where the skeleton comes from.
pub enum RigSource<'a> {
    Extract(&'a RigOptions),
    /// An external rig; the surface is still made (with these options) for inspection.
    Import {
        path: &'a Path,
        transform: Option<RigTransform>,
        surface: &'a RigOptions,
    },
}

/// What rigging produced.
pub struct Rigged {
    pub skeleton: Skeleton,
    pub weights: SkinWeights,
    pub surface: Option<TriMesh>,
    pub timings: Vec<(String, f64)>,
}

/// Rigs `asset` in place: skeleton into `asset.json`, weights into `rig.safetensors`,
/// the extracted surface into `surface.ply`.
pub fn rig_asset(
    asset: &mut Asset,
    source: RigSource,
    k: usize,
    mode: SkinningMode,
) -> Result<Rigged, FitError> {
    // The static stage's model: the one the dynamic stages start from and the rig's
    // weights are remade for (`Asset::rig_skeleton_and_skin`), whatever later stages
    // refined.
    let g = &asset.static_canonical()?;
    let (skeleton, surface, mut timings, info_source, options) = match source {
        RigSource::Extract(opts) => {
            let ex = extract(g, opts)?;
            let t = ex
                .timings
                .iter()
                .map(|(n, s)| (n.to_string(), *s))
                .collect();
            (
                ex.skeleton,
                Some(ex.surface),
                t,
                "extracted".to_string(),
                Some(opts.clone()),
            )
        }
        RigSource::Import {
            path,
            transform,
            surface,
        } => {
            let made = surface_of(g, surface)?;
            let (mesh, surface_timings) = (made.mesh, made.timings);
            let start = std::time::Instant::now();
            let mut s = import_rig(path)?;
            if let Some(t) = transform {
                t.apply(&mut s);
            }
            check_alignment(&s, g).map_err(|message| FitError::Asset {
                path: path.to_path_buf(),
                message,
            })?;
            let mut t: Vec<(String, f64)> = surface_timings
                .iter()
                .map(|(n, s)| (n.to_string(), *s))
                .collect();
            t.push(("import".to_string(), start.elapsed().as_secs_f64()));
            (
                s,
                Some(mesh),
                t,
                format!("imported from {}", path.display()),
                None,
            )
        }
    };
    let start = std::time::Instant::now();
    let weights = skin(&g.centres(), &skeleton, k, mode);
    timings.push(("skinning".into(), start.elapsed().as_secs_f64()));

    let n = g.len();
    let indices: Vec<i32> = weights.indices.iter().map(|&i| i as i32).collect();
    tensors::write(
        &asset.dir.join(RIG_TENSORS),
        &[
            NamedTensor::i32("skin_indices", &[n, weights.k], &indices),
            NamedTensor::f32("skin_weights", &[n, weights.k], &weights.weights),
        ],
    )?;
    if let Some(mesh) = &surface {
        mesh.write_ply(&asset.dir.join(SURFACE))?;
    }
    let m = &mut asset.manifest;
    m.skeleton = Some(skeleton.to_json());
    m.skinning = Some(SkinningInfo {
        k: weights.k,
        mode,
        file: RIG_TENSORS.into(),
        refined: None,
    });
    m.rig = Some(RigInfo {
        source: info_source,
        joints: skeleton.len(),
        options,
        surface: surface.as_ref().map(|_| SURFACE.to_string()),
        timings: timings.clone(),
    });
    m.push_stage(StageId::Rig);
    // A new skeleton makes any fitted motion meaningless: the dynamic stages start over.
    let stale = asset.forget_later(StageId::Rig);
    asset.manifest.save(&asset.dir)?;
    remove_stale(&stale)?;
    Ok(Rigged {
        skeleton,
        weights,
        surface,
        timings,
    })
}
