//! `skelgs edit`: pose joints, move the root and retime an asset's motion, without any
//! optimisation; the edited asset renders at once.

use std::ops::RangeInclusive;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use glam::{Quat, Vec3, Vec4};
use skelgs_fit::asset::Asset;
use skelgs_fit::edited::write_edited;
use skelgs_rig::edit::{self, joint_index, parse_frames, Edit, Rotation};
use skelgs_rig::motion::Retime;
use skelgs_rig::skeleton::Skeleton;
use skelgs_studio::protocol::MAX_WINDOW;

use crate::values::{self, Interval};

#[derive(Args, Debug)]
pub struct EditArgs {
    /// The asset to edit (it is not changed unless --out names it).
    pub asset: PathBuf,
    /// The edited asset's folder.
    #[arg(long, value_name = "ASSET2")]
    pub out: PathBuf,
    /// Set a joint's local rotation (relative to its parent), Euler degrees in --order:
    /// `JOINT@FRAME=RX,RY,RZ`. JOINT is a name or an index; FRAME is `K` or a range
    /// `A:B`, or omitted for --range. Repeatable.
    #[arg(long, value_name = "JOINT@FRAME=RX,RY,RZ", allow_hyphen_values = true)]
    pub rotate: Vec<String>,
    /// Axis order of --rotate's Euler angles, turning about the parent's fixed axes in
    /// this order (Blender's Euler modes).
    #[arg(long, default_value = "XYZ")]
    pub order: String,
    /// Set a joint's local rotation as an axis and an angle: `JOINT@FRAME=AX,AY,AZ,DEG`.
    #[arg(
        long,
        value_name = "JOINT@FRAME=AX,AY,AZ,DEG",
        allow_hyphen_values = true
    )]
    pub rotate_axis: Vec<String>,
    /// Set a joint's local rotation as a quaternion: `JOINT@FRAME=W,X,Y,Z` (any length
    /// but zero: it is normalised).
    #[arg(long, value_name = "JOINT@FRAME=W,X,Y,Z", allow_hyphen_values = true)]
    pub rotate_quat: Vec<String>,
    /// Set the root translation (the offset from the rest pose, world units):
    /// `FRAME=X,Y,Z`.
    #[arg(long, value_name = "FRAME=X,Y,Z", allow_hyphen_values = true)]
    pub translate: Vec<String>,
    /// Frames on each side of the edited frames over which the change fades out
    /// (raised cosine), at most 10000; 0 changes only the edited frames.
    #[arg(long, default_value_t = 4, value_parser = values::count(0, MAX_WINDOW))]
    pub window: usize,
    /// The frames of edits that name none, `A:B`.
    #[arg(long, value_name = "A:B")]
    pub range: Option<String>,
    /// Keep frames A..=B (after the pose edits; retimes apply in the order trim, speed,
    /// reverse, loop).
    #[arg(long, value_name = "A:B")]
    pub trim: Option<String>,
    /// Play F times as fast, F in (0, 1e6].
    #[arg(long, value_name = "F", allow_negative_numbers = true,
          value_parser = values::number::<f32>(Interval::above(0.0, 1e6)))]
    pub speed: Option<f32>,
    /// Play backwards.
    #[arg(long)]
    pub reverse: bool,
    /// Play N times in a row.
    #[arg(long, value_name = "N")]
    pub r#loop: Option<usize>,
}

fn parse_numbers(s: &str, n: usize, what: &str) -> Result<Vec<f32>> {
    let v: Vec<f32> = s
        .split(',')
        .map(|t| t.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("{what}: \"{s}\" is not {n} comma-separated numbers"))?;
    if v.len() != n || v.iter().any(|x| !x.is_finite()) {
        bail!("{what}: \"{s}\" is not {n} comma-separated finite numbers");
    }
    Ok(v)
}

/// The quaternion `W,X,Y,Z` scaled to unit length, its components divided by the
/// largest first so that large ones (1e20, whose squares overflow f32) normalise too. Zero
/// stays zero, for [`Rotation::quat`] to refuse.
fn normalised_quat(v: &[f32]) -> Quat {
    let xyzw = Vec4::new(v[1], v[2], v[3], v[0]);
    let largest = xyzw.abs().max_element();
    if largest > 0.0 {
        Quat::from_vec4(xyzw / largest).normalize()
    } else {
        Quat::from_vec4(xyzw)
    }
}

/// `JOINT[@FRAMES]=VALUES` → (joint, frames, values).
fn parse_spec<'a>(
    spec: &'a str,
    flag: &str,
    range: &Option<RangeInclusive<usize>>,
) -> Result<(&'a str, RangeInclusive<usize>, &'a str)> {
    let (target, values) = spec
        .split_once('=')
        .with_context(|| format!("--{flag} {spec}: expected TARGET=VALUES"))?;
    let (who, frames) = match target.split_once('@') {
        Some((who, f)) => (who, parse_frames(f)?),
        None => match range {
            Some(r) => (target, r.clone()),
            None => bail!("--{flag} {spec}: name the frames (@K or @A:B) or give --range"),
        },
    };
    Ok((who, frames, values))
}

/// The edits `args` ask for, in the order they apply: rotations, the root translation,
/// then the retimes (trim, speed, reverse, loop).
pub fn edits_of(args: &EditArgs, skeleton: &Skeleton) -> Result<Vec<Edit>> {
    let range = args.range.as_deref().map(parse_frames).transpose()?;
    let mut edits = Vec::new();
    let rotations = [
        ("rotate", &args.rotate, 3),
        ("rotate-axis", &args.rotate_axis, 4),
        ("rotate-quat", &args.rotate_quat, 4),
    ];
    for (flag, specs, n) in rotations {
        for spec in specs {
            let (who, frames, values) = parse_spec(spec, flag, &range)?;
            let v = parse_numbers(values, n, &format!("--{flag} {spec}"))?;
            let rotation = match flag {
                "rotate" => Rotation::Euler {
                    order: args.order.clone(),
                    degrees: Vec3::new(v[0], v[1], v[2]),
                },
                "rotate-axis" => Rotation::AxisAngle {
                    axis: Vec3::new(v[0], v[1], v[2]),
                    degrees: v[3],
                },
                _ => Rotation::Quat(normalised_quat(&v)),
            };
            // Refuse a bad rotation here, naming the flag, rather than when applied.
            rotation
                .quat()
                .with_context(|| format!("--{flag} {spec}"))?;
            edits.push(Edit::Rotate {
                joint: joint_index(skeleton, who)?,
                frames,
                rotation,
                window: args.window,
            });
        }
    }
    for spec in &args.translate {
        let (frames, values) = match spec.split_once('=') {
            Some((f, v)) => (parse_frames(f)?, v),
            None => match &range {
                Some(r) => (r.clone(), spec.as_str()),
                None => bail!("--translate {spec}: expected FRAME=X,Y,Z or --range"),
            },
        };
        let v = parse_numbers(values, 3, &format!("--translate {spec}"))?;
        edits.push(Edit::Translate {
            frames,
            offset: Vec3::new(v[0], v[1], v[2]),
            window: args.window,
        });
    }
    if let Some(t) = &args.trim {
        let r = parse_frames(t)?;
        edits.push(Edit::Retime(Retime::Trim(*r.start(), *r.end())));
    }
    if let Some(f) = args.speed {
        edits.push(Edit::Retime(Retime::Speed(f)));
    }
    if args.reverse {
        edits.push(Edit::Retime(Retime::Reverse));
    }
    if let Some(n) = args.r#loop {
        edits.push(Edit::Retime(Retime::Loop(n)));
    }
    Ok(edits)
}

pub fn run(args: &EditArgs) -> Result<()> {
    let asset = Asset::open(&args.asset)?;
    let (Some(skeleton), Some(motion)) = (asset.skeleton()?, asset.motion()?) else {
        bail!(
            "{} has no skeletal motion to edit (fit it with --mode full or rigid)",
            args.asset.display()
        );
    };
    let edits = edits_of(args, &skeleton)?;
    if edits.is_empty() {
        bail!("no edit given: see `skelgs edit --help`");
    }
    let start = Instant::now();
    let edited = edit::apply(&skeleton, &motion, &edits)?;
    let seconds = start.elapsed().as_secs_f64();
    let edits: Vec<String> = edits.iter().map(|e| e.describe(&skeleton)).collect();
    write_edited(
        &asset,
        &args.out,
        &edited.motion,
        edits.clone(),
        edited.times,
    )?;
    println!(
        "wrote {}: {} frames, {} edit(s) in {:.2} ms: {}",
        args.out.display(),
        edited.motion.frames,
        edits.len(),
        1e3 * seconds,
        edits.join("; ")
    );
    Ok(())
}
