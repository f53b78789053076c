//! `skelgs rig`: the skeleton and skinning weights of an asset.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;
use skelgs_fit::asset::{Asset, StageId};
use skelgs_fit::rigging::{rig_asset, RigSource};
use skelgs_rig::align::RigTransform;
use skelgs_rig::extract::RigOptions;
use skelgs_rig::skinning::SkinningMode;

use crate::values::{self, Interval};

#[derive(Args, Debug)]
pub struct RigArgs {
    /// The asset folder (after `skelgs fit`).
    pub asset: PathBuf,
    /// Import this rig instead of extracting one: a glTF/GLB with a skin (UniRig's
    /// output, a Blender export) or a rig JSON (docs/formats.md).
    #[arg(long, value_name = "FILE")]
    pub import: Option<PathBuf>,
    /// Map the imported rig: `S,TX,TY,TZ[,RX,RY,RZ]` (p ↦ S·R p + T, degrees): S in
    /// [1e-6, 1e6], |T| ≤ 1e6, |R| ≤ 1e6°.
    #[arg(long, value_name = "S,TX,TY,TZ[,RX,RY,RZ]", requires = "import",
          allow_hyphen_values = true, value_parser = parse_rig_transform)]
    pub rig_transform: Option<RigTransform>,
    /// At most this many extracted joints [default: the asset's `[rig]` configuration,
    /// 40 unless configured].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=256))]
    pub max_joints: Option<u32>,
    /// Skinning distance: to the joint (`idw`, the paper), to the bone from it to its
    /// parent (`bone`) or to its limb, the bones to its children (`limb`) [default: the
    /// asset's configuration, `limb` unless configured].
    #[arg(long, value_enum)]
    pub skinning: Option<SkinningMode>,
    /// Joints per Gaussian [default: the asset's configuration, 4 unless configured].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=16))]
    pub k: Option<u32>,
    /// Density grid cells along the longest side [default: the asset's configuration,
    /// 128 unless configured].
    #[arg(long, value_parser = clap::value_parser!(u32).range(16..=512))]
    pub resolution: Option<u32>,
    /// Density iso-level of the surface, in (0, 1e6].
    #[arg(long, default_value_t = 0.5, allow_negative_numbers = true,
          value_parser = values::number::<f32>(Interval::above(0.0, 1e6)))]
    pub iso: f32,
    /// Compare with the true joints of this dataset's `ground_truth.json` at the canonical
    /// frame: symmetric Chamfer distance.
    #[arg(long, value_name = "DATASET")]
    pub compare: Option<PathBuf>,
    /// Also write the surface mesh here (`.ply` or `.obj`), e.g. for an external rigger.
    #[arg(long, value_name = "FILE")]
    pub mesh_out: Option<PathBuf>,
}

/// `--rig-transform`: [`RigTransform::parse`], then the bounds it leaves open, so that a
/// scale of 1e-30 or an angle of 1e9° (whose remainder f32 no longer holds) is refused by
/// name rather than applied.
fn parse_rig_transform(s: &str) -> Result<RigTransform, String> {
    let t = RigTransform::parse(s)?;
    let (tr, r) = (t.translation, t.rotation_deg);
    let world = Interval::symmetric(values::MAX_WORLD);
    let degrees = Interval::symmetric(values::MAX_DEGREES);
    let components = [
        ("S", t.scale, Interval::closed(1e-6, values::MAX_WORLD)),
        ("TX", tr.x, world),
        ("TY", tr.y, world),
        ("TZ", tr.z, world),
        ("RX", r.x, degrees),
        ("RY", r.y, degrees),
        ("RZ", r.z, degrees),
    ];
    // The components as written (parse checked their count), for the error.
    for ((name, v, range), text) in components.into_iter().zip(s.split(',')) {
        range
            .check(v as f64)
            .map_err(|why| format!("{name} = {} {why}", text.trim()))?;
    }
    Ok(t)
}

/// The surface mesh formats `--mesh-out` writes.
#[derive(Clone, Copy)]
enum MeshFormat {
    Obj,
    Ply,
}

pub fn run(args: &RigArgs) -> Result<()> {
    // Refuse a bad mesh path before the asset is touched.
    let mesh_format = match &args.mesh_out {
        None => None,
        Some(path) => match path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .as_deref()
        {
            Some("obj") => Some(MeshFormat::Obj),
            Some("ply") => Some(MeshFormat::Ply),
            _ => bail!("--mesh-out {}: write a .ply or .obj", path.display()),
        },
    };
    // A re-rig replaces the rig and what was fitted on it, so files of an earlier
    // re-rig that was stopped half-way do not keep it from running again.
    let mut asset = Asset::open_to_redo(&args.asset, StageId::Rig)?;
    // The flags override the asset's `[rig]` configuration, which records what was used.
    let rig = &mut asset.manifest.config.rig;
    if let Some(v) = args.max_joints {
        rig.max_joints = v as usize;
    }
    if let Some(v) = args.k {
        rig.k = v as usize;
    }
    if let Some(v) = args.resolution {
        rig.resolution = v as usize;
    }
    if let Some(v) = args.skinning {
        rig.skinning = v;
    }
    let rig = rig.clone();
    let opts = RigOptions {
        iso: args.iso,
        ..rig.options()
    };
    let source = match &args.import {
        Some(path) => RigSource::Import {
            path,
            transform: args.rig_transform,
            surface: &opts,
        },
        None => RigSource::Extract(&opts),
    };
    let rigged = rig_asset(&mut asset, source, rig.k, rig.skinning)?;
    if let (Some(path), Some(format), Some(mesh)) = (&args.mesh_out, mesh_format, &rigged.surface) {
        match format {
            MeshFormat::Obj => mesh.write_obj(path)?,
            MeshFormat::Ply => mesh.write_ply(path)?,
        }
        println!(
            "wrote the surface ({} vertices, {} triangles) to {}",
            mesh.positions.len(),
            mesh.triangles.len(),
            path.display()
        );
    }
    let steps: Vec<String> = rigged
        .timings
        .iter()
        .map(|(n, s)| format!("{n} {:.3} s", s))
        .collect();
    println!(
        "rigged {}: {} joints, {} Gaussians skinned (K = {}, {}); {}",
        args.asset.display(),
        rigged.skeleton.len(),
        rigged.weights.indices.len() / rigged.weights.k.max(1),
        rigged.weights.k,
        match rig.skinning {
            SkinningMode::Idw => "idw",
            SkinningMode::Bone => "bone",
            SkinningMode::Limb => "limb",
        },
        steps.join(", ")
    );
    if let Some(dir) = &args.compare {
        let ds = skelgs_core::Dataset::open(dir)?;
        let Some(gt) = ds.ground_truth()? else {
            bail!("{} has no ground_truth.json to compare with", dir.display());
        };
        let frame = asset.manifest.canonical_frame;
        let truth: Vec<glam::Vec3> = gt
            .positions
            .get(frame)
            .ok_or_else(|| anyhow::anyhow!("the ground truth has no frame {frame}"))?
            .iter()
            .map(|p| glam::Vec3::from(*p))
            .collect();
        let ours = &rigged.skeleton.positions;
        let nearest = |p: &glam::Vec3, set: &[glam::Vec3]| {
            set.iter()
                .map(|q| (*p - *q).length())
                .fold(f32::INFINITY, f32::min)
        };
        let to_truth = ours.iter().map(|p| nearest(p, &truth)).sum::<f32>() / ours.len() as f32;
        let to_ours = truth.iter().map(|p| nearest(p, ours)).sum::<f32>() / truth.len() as f32;
        println!(
            "against {} ({} true joints, frame {frame}): Chamfer {:.4} (extracted→true {:.4}, true→extracted {:.4})",
            dir.display(),
            truth.len(),
            0.5 * (to_truth + to_ours),
            to_truth,
            to_ours
        );
    }
    Ok(())
}
