//! `skelgs export` (GLB, BVH, one-frame and per-frame PLY) and `skelgs import-motion` (GLB/BVH back
//! onto the asset's skeleton).

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use glam::Vec3;
use skelgs_core::{ply, Gaussians};
use skelgs_fit::asset::Asset;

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
    /// The asset's own model (the canonical Gaussians its GLB and motion use: the
    /// `canonical` file of asset.json) as one standard 3DGS PLY for splat viewers.
    #[arg(long, value_name = "OUT.ply")]
    pub ply: Option<PathBuf>,
    /// The axes of `--ply` and `--ply-frames`: `3dgs` (the usual 3DGS PLY frame, y down,
    /// which SuperSplat, PlayCanvas and other splat viewers open upright: ours turned
    /// 180° about Z) or `skelgs` (the asset's own, +Y up, as `canonical.ply`).
    #[arg(long, value_enum, default_value = "3dgs")]
    pub ply_axes: PlyAxes,
    /// Frames per second of the GLB animation and the BVH (default: the clip's). The
    /// motion is resampled (slerp) to this rate, so every key lands on a frame of an
    /// animation tool set to it (Blender: Output Properties → Frame Rate), over the whole
    /// clip: the last key is the first at or past the clip's last frame.
    #[arg(long, value_name = "FPS", allow_negative_numbers = true, value_parser = parse_fps)]
    pub fps: Option<f32>,
    /// Leave the proxy mesh out of the GLB.
    #[arg(long)]
    pub no_mesh: bool,
    /// Leave the Gaussians out of the GLB.
    #[arg(long)]
    pub no_gaussians: bool,
}

/// The axes of exported PLY files.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum PlyAxes {
    /// The common 3DGS PLY frame (y down): ours turned 180° about Z.
    #[value(name = "3dgs")]
    Gaussian,
    /// The asset's own frame (+Y up).
    Skelgs,
}

impl PlyAxes {
    /// `g` (in the asset's axes) in these axes.
    fn apply(self, g: Gaussians) -> Gaussians {
        match self {
            PlyAxes::Gaussian => turned_about_z(&g),
            PlyAxes::Skelgs => g,
        }
    }

    fn describe(self) -> &'static str {
        match self {
            PlyAxes::Gaussian => "3DGS, y down",
            PlyAxes::Skelgs => "skelgs, +Y up",
        }
    }
}

fn parse_fps(s: &str) -> Result<f32, String> {
    let fps: f32 = s.parse().map_err(|e| format!("{s}: {e}"))?;
    if (1.0..=240.0).contains(&fps) {
        Ok(fps)
    } else {
        Err(format!("{s} is outside 1..=240 frames per second"))
    }
}

/// `g` turned 180° about Z (x, y → −x, −y): positions, rotations (q ↦ r q with r the
/// half turn) and the view-dependent colour (the SH coefficient of degree l, order m
/// changes sign with m, as `(−1)^|m|`).
fn turned_about_z(g: &Gaussians) -> Gaussians {
    let mut out = g.clone();
    for p in out.means.chunks_exact_mut(3) {
        p[0] = -p[0];
        p[1] = -p[1];
    }
    for q in out.quats.chunks_exact_mut(4) {
        let [w, x, y, z] = [q[0], q[1], q[2], q[3]];
        q.copy_from_slice(&[-z, -y, x, w]);
    }
    let k = g.sh_coeffs();
    for coeffs in out.sh.chunks_exact_mut(3 * k) {
        for (c, rgb) in coeffs.chunks_exact_mut(3).enumerate() {
            let l = (c as f64).sqrt() as usize;
            let m = c as i64 - (l * l + l) as i64;
            if m.abs() % 2 == 1 {
                rgb.iter_mut().for_each(|v| *v = -*v);
            }
        }
    }
    out
}

pub fn run(args: &ExportArgs) -> Result<()> {
    if args.glb.is_none() && args.bvh.is_none() && args.ply.is_none() && args.ply_frames.is_none() {
        bail!("nothing to export: give --glb, --bvh, --ply and/or --ply-frames");
    }
    let asset = Asset::open(&args.asset)?;
    let clip_fps = asset.manifest.fps;
    let fps = args.fps.unwrap_or(clip_fps);
    let skeleton = asset.skeleton()?;
    let motion = match (&skeleton, asset.motion()?) {
        (Some(s), Some(m)) => {
            let baked = m.baked(s);
            Some(if fps == clip_fps || baked.frames < 2 {
                baked
            } else {
                // The whole clip, first key to last ((N − 1) / r), at the new rate:
                // frame i shows clip time i / fps, up to the first at or past the clip's
                // last frame, which holds its pose (`resample` clamps).
                let last = (baked.frames - 1) as f64 / clip_fps as f64;
                let n = (last * fps as f64 - 1e-6).ceil() as usize + 1;
                let times: Vec<f32> = (0..n)
                    .map(|i| (i as f64 * clip_fps as f64 / fps as f64) as f32)
                    .collect();
                baked.try_resample(&times)?
            })
        }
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
            let (bytes, made) = skelgs_fit::export::glb(
                &asset,
                skeleton,
                motion.as_ref().map(|m| (m, fps)),
                !args.no_mesh,
                !args.no_gaussians,
            )?;
            skelgs_core::io::write_atomic(path, &bytes)?;
            println!(
                "wrote {}: {} joints, {} frames of animation at {fps} fps, {} mesh triangles, {} Gaussians",
                path.display(),
                made.joints,
                made.frames,
                made.triangles,
                made.gaussians
            );
        }
        if let Some(path) = &args.bvh {
            let Some(m) = &motion else {
                bail!("{} has no motion to write as BVH", args.asset.display());
            };
            skelgs_rig::bvh::write(skeleton, m, fps, path)?;
            println!(
                "wrote {}: {} joints, {} frames at {fps} fps",
                path.display(),
                skeleton.len(),
                m.frames
            );
        }
    }
    if let Some(path) = &args.ply {
        ply::write_ply(path, &args.ply_axes.apply(asset.canonical.clone()))?;
        println!(
            "wrote {}: the {} Gaussians of {} ({} axes)",
            path.display(),
            asset.canonical.len(),
            asset.manifest.canonical,
            args.ply_axes.describe()
        );
    }
    if let Some(dir) = &args.ply_frames {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let animator = asset.animator()?;
        let frames = asset.frames()?;
        for &f in &frames {
            let g = args.ply_axes.apply(animator.gaussians_at(f));
            ply::write_ply(&dir.join(format!("frame_{f:04}.ply")), &g)?;
        }
        println!(
            "wrote {} PLY frames into {} ({} axes)",
            frames.len(),
            dir.display(),
            args.ply_axes.describe()
        );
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
    skelgs_fit::edited::write_edited(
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The half turn about Z keeps every rendered colour: the SH of a turned Gaussian,
    /// seen from the turned direction, is the original seen from the original.
    #[test]
    fn the_half_turn_keeps_colours_and_turns_twice_to_identity() {
        let mut g = Gaussians::new(3);
        let k = g.sh_coeffs();
        g.means = vec![0.3, -0.2, 0.1];
        g.quats = vec![0.9, 0.1, -0.3, 0.2];
        g.log_scales = vec![-3.0, -2.5, -2.0];
        g.opacity_logits = vec![0.5];
        g.sh = (0..3 * k)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.1)
            .collect();
        let t = turned_about_z(&g);
        for dir in [
            glam::Vec3::new(0.3, -0.5, 0.8),
            glam::Vec3::new(-0.7, 0.2, 0.1),
        ] {
            let dir = dir.normalize();
            let turned = glam::Vec3::new(-dir.x, -dir.y, dir.z);
            let a = skelgs_render::sh::colour(3, dir, &g.sh);
            let b = skelgs_render::sh::colour(3, turned, &t.sh);
            assert!((a - b).abs().max_element() < 1e-6, "{a} vs {b}");
        }
        let back = turned_about_z(&t);
        assert_eq!(back.means, g.means);
        assert_eq!(back.sh, g.sh);
        // Two half turns are a full turn: the quaternion comes back negated.
        let q: Vec<f32> = back.quats.iter().map(|v| -v).collect();
        assert_eq!(q, g.quats);
    }
}
