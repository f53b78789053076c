//! `skelgs demo`: the main job end to end on a procedural subject, as the commands a user
//! would type (each is printed), so the demo doubles as a tutorial.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::Args;
use skelgs_fit::asset::Asset;

use crate::values;

#[derive(Args, Debug)]
pub struct DemoArgs {
    /// Where everything goes.
    #[arg(long, default_value = "skelgs-demo")]
    pub out: PathBuf,
    /// The subject: worm, quadruped or biped.
    #[arg(long, default_value = "quadruped",
          value_parser = clap::builder::PossibleValuesParser::new(skelgs_synth::subjects::SUBJECTS))]
    pub subject: String,
    /// Frames of the clip (1 to 10000, as `synth` makes).
    #[arg(long, default_value_t = 24, value_parser = values::count(1, 10_000))]
    pub frames: usize,
    /// Image size (16 to 4096, as `synth` makes).
    #[arg(long, default_value_t = 192, value_parser = clap::value_parser!(u32).range(16..=4096))]
    pub size: u32,
}

/// The joint to pose in the edit: the parent of the leaf farthest from the root, which
/// is usually a limb, so the edit is easy to see.
fn limb_to_edit(asset: &Asset) -> Result<String> {
    let skeleton = asset
        .skeleton()?
        .ok_or_else(|| anyhow::anyhow!("the demo asset has no skeleton"))?;
    let root = skeleton.parents.iter().position(|&p| p < 0).unwrap_or(0);
    let leaf = (0..skeleton.len())
        .filter(|&j| skeleton.children(j).next().is_none() && j != root)
        .max_by(|&a, &b| {
            let d = |j: usize| (skeleton.positions[j] - skeleton.positions[root]).length();
            d(a).total_cmp(&d(b))
        })
        .unwrap_or(root);
    let joint = match skeleton.parents[leaf] {
        p if p >= 0 => p as usize,
        _ => leaf,
    };
    Ok(skeleton.names[joint].clone())
}

pub fn run(args: &DemoArgs, skelgs: &dyn Fn(&[String]) -> Result<()>) -> Result<()> {
    let start = Instant::now();
    std::fs::create_dir_all(&args.out)?;
    let path = |name: &str| args.out.join(name).display().to_string();
    let step = |argv: Vec<String>| -> Result<()> {
        println!("\n$ skelgs {}", argv.join(" "));
        skelgs(&argv)
    };
    let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<String>>();
    let (data, asset, edited) = (path("data"), path("asset"), path("edited"));
    let (frames, size) = (args.frames.to_string(), args.size.to_string());
    let orbit_size = format!("{}x{}", args.size, args.size);

    step(s(&[
        "synth",
        &args.subject,
        "--out",
        &data,
        "--frames",
        &frames,
        "--size",
        &size,
    ]))?;
    step(s(&["fit", &data, "--out", &asset, "--preset", "quick"]))?;
    step(s(&[
        "eval",
        &asset,
        &data,
        "--json",
        &path("eval.json"),
        "--sheet",
        &path("eval.png"),
    ]))?;
    step(s(&[
        "export",
        &asset,
        "--glb",
        &path("asset.glb"),
        "--bvh",
        &path("motion.bvh"),
    ]))?;
    step(s(&[
        "render",
        &asset,
        "--orbit",
        "30,15,2",
        "--size",
        &orbit_size,
        "--turntable",
        "36",
        "--out",
        &path("turntable.gif"),
    ]))?;
    step(s(&[
        "render",
        &asset,
        "--frames",
        "all",
        "--beside",
        &data,
        "--skeleton",
        "--out",
        &path("motion.gif"),
    ]))?;
    let joint = limb_to_edit(&Asset::load(&args.out.join("asset"))?)?;
    let last = args.frames.saturating_sub(1);
    step(s(&[
        "edit",
        &asset,
        "--out",
        &edited,
        "--rotate-axis",
        &format!("{joint}=0,0,1,60"),
        "--range",
        &format!("0:{last}"),
    ]))?;
    step(s(&[
        "render",
        &edited,
        "--frames",
        "all",
        "--beside",
        &data,
        "--skeleton",
        "--out",
        &path("edited_motion.gif"),
    ]))?;
    println!(
        "\ndone in {:.0} s. In {}:\n  data/              the synthetic dataset (ref, 6 anchors, 4 eval views)\n  asset/             the fitted asset (canonical.ply opens in 3DGS viewers)\n  eval.json, eval.png  novel-view scores and truth | render | difference\n  asset.glb          armature + animation + skinned mesh + Gaussians (Blender: File > Import > glTF)\n  motion.bvh         the motion as BVH\n  turntable.gif      the canonical model from all sides\n  motion.gif         reference video | render | eval view, with the skeleton\n  edited/, edited_motion.gif  the motion with joint {joint} turned 60° about Z",
        start.elapsed().as_secs_f64(),
        args.out.display()
    );
    Ok(())
}
