//! `skelgs export` (GLB, BVH, per-frame PLY) and `skelgs import-motion` (GLB/BVH back
//! onto the asset's skeleton).

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use glam::Vec3;
use skelgs_core::ply;
use skelgs_fit::asset::Asset;
use skelgs_rig::extract::{surface_of, RigOptions};
use skelgs_rig::gltf_export::{write_glb, Export};
use skelgs_rig::skinning::{skin, SkinningMode};

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// The asset folder.
    pub asset: PathBuf,
    /// A binary glTF: armature, skin, the motion as an animation, a skinned proxy mesh
    /// with vertex colours, and the Gaussians as a KHR_gaussian_splatting primitive.
    #[arg(long, value_name = "OUT.glb")]
    pub glb: Option<PathBuf>,
    /// The motion as BVH.
    #[arg(long, value_name = "OUT.bvh")]
    pub bvh: Option<PathBuf>,
    /// The fully deformed Gaussians (rigid + non-rigid) of every frame as standard 3DGS
    /// PLY files, `DIR/frame_0000.ply` …
    #[arg(long, value_name = "DIR")]
    pub ply_frames: Option<PathBuf>,
    /// Leave the proxy mesh out of the GLB.
    #[arg(long)]
    pub no_mesh: bool,
    /// Leave the Gaussians out of the GLB.
    #[arg(long)]
    pub no_gaussians: bool,
}

pub fn run(args: &ExportArgs) -> Result<()> {
    if args.glb.is_none() && args.bvh.is_none() && args.ply_frames.is_none() {
        bail!("nothing to export: give --glb, --bvh and/or --ply-frames");
    }
    let asset = Asset::open(&args.asset)?;
    let fps = asset.manifest.fps;
    let skeleton = asset.skeleton()?;
    let motion = match (&skeleton, asset.motion()?) {
        (Some(s), Some(m)) => Some(m.baked(s)),
        _ => None,
    };
    if args.glb.is_some() || args.bvh.is_some() {
        let Some(skeleton) = &skeleton else {
            bail!(
                "{} has no skeleton: GLB and BVH export need one (this asset's motion is the field alone; use --ply-frames)",
                args.asset.display()
            );
        };
        if let Some(path) = &args.glb {
            let gaussian_skin = asset.skin()?;
            let mesh = if args.no_mesh {
                None
            } else {
                let mut surface = surface_of(&asset.canonical, &RigOptions::default())?
                    .mesh
                    .largest_component();
                surface.colour_from(&asset.canonical);
                let weights = skin(&surface.positions, skeleton, 4, SkinningMode::Idw);
                Some((surface, weights))
            };
            let export = Export {
                skeleton,
                motion: motion.as_ref().map(|m| (m, fps)),
                mesh: mesh.as_ref().map(|(m, w)| (m, w)),
                gaussians: (!args.no_gaussians)
                    .then_some((&asset.canonical, gaussian_skin.as_ref())),
            };
            write_glb(&export, path)?;
            println!(
                "wrote {}: {} joints, {} frames of animation, {} mesh triangles, {} Gaussians",
                path.display(),
                skeleton.len(),
                motion.as_ref().map_or(0, |m| m.frames),
                mesh.as_ref().map_or(0, |(m, _)| m.triangles.len()),
                if args.no_gaussians {
                    0
                } else {
                    asset.canonical.len()
                }
            );
        }
        if let Some(path) = &args.bvh {
            let Some(m) = &motion else {
                bail!("{} has no motion to write as BVH", args.asset.display());
            };
            skelgs_rig::bvh::write(skeleton, m, fps, path)?;
            println!(
                "wrote {}: {} joints, {} frames",
                path.display(),
                skeleton.len(),
                m.frames
            );
        }
    }
    if let Some(dir) = &args.ply_frames {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let animator = asset.animator()?;
        let frames = asset.frames()?;
        for &f in &frames {
            ply::write_ply(
                &dir.join(format!("frame_{f:04}.ply")),
                &animator.gaussians_at(f),
            )?;
        }
        println!("wrote {} PLY frames into {}", frames.len(), dir.display());
    }
    Ok(())
}

#[derive(Args, Debug)]
pub struct ImportMotionArgs {
    /// The asset whose skeleton receives the motion.
    pub asset: PathBuf,
    /// A `.glb`/`.gltf` with an animation (e.g. edited in Blender) or a `.bvh`; joints
    /// are matched by name.
    pub file: PathBuf,
    /// The asset with the imported motion.
    #[arg(long, value_name = "ASSET2")]
    pub out: PathBuf,
}

pub fn import_motion(args: &ImportMotionArgs) -> Result<()> {
    let asset = Asset::open(&args.asset)?;
    let Some(skeleton) = asset.skeleton()? else {
        bail!(
            "{} has no skeleton to put a motion on",
            args.asset.display()
        );
    };
    let motion =
        skelgs_rig::motion_import::import_motion(&args.file, &skeleton, asset.manifest.fps)?;
    let same_length = motion.frames == asset.manifest.frames;
    let times = (!same_length).then(|| {
        // A clip of another length plays the field's time axis at the same speed.
        let last = (asset.manifest.source_frames() - 1) as f32;
        (0..motion.frames).map(|f| (f as f32).min(last)).collect()
    });
    let root_offset: Vec3 = (0..motion.frames)
        .map(|t| motion.root_translation(t))
        .fold(Vec3::ZERO, |a, b| a.max(b.abs()));
    crate::edit_cmd::write_edited(
        &asset,
        &args.out,
        &motion,
        vec![format!("import-motion {}", args.file.display())],
        times,
    )?;
    println!(
        "wrote {}: {} frames of {} joints from {} (largest root offset {:.3})",
        args.out.display(),
        motion.frames,
        skeleton.len(),
        args.file.display(),
        root_offset.max_element()
    );
    Ok(())
}
