//! `skelgs edit`: pose joints, move the root and retime an asset's motion, without any
//! optimisation; the edited asset renders at once.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use glam::{Quat, Vec3};
use skelgs_core::io;
use skelgs_fit::asset::{Asset, MotionInfo};
use skelgs_rig::motion::{axis_angle, euler_degrees, Motion, Retime};
use skelgs_rig::skeleton::Skeleton;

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
    #[arg(long, value_name = "JOINT@FRAME=RX,RY,RZ")]
    pub rotate: Vec<String>,
    /// Axis order of --rotate's Euler angles, turning about the parent's fixed axes in
    /// this order (Blender's Euler modes).
    #[arg(long, default_value = "XYZ")]
    pub order: String,
    /// Set a joint's local rotation as an axis and an angle: `JOINT@FRAME=AX,AY,AZ,DEG`.
    #[arg(long, value_name = "JOINT@FRAME=AX,AY,AZ,DEG")]
    pub rotate_axis: Vec<String>,
    /// Set a joint's local rotation as a quaternion: `JOINT@FRAME=W,X,Y,Z`.
    #[arg(long, value_name = "JOINT@FRAME=W,X,Y,Z")]
    pub rotate_quat: Vec<String>,
    /// Set the root translation (the offset from the rest pose, world units):
    /// `FRAME=X,Y,Z`.
    #[arg(long, value_name = "FRAME=X,Y,Z")]
    pub translate: Vec<String>,
    /// Frames on each side of the edited frames over which the change fades out
    /// (raised cosine); 0 changes only the edited frames.
    #[arg(long, default_value_t = 4)]
    pub window: usize,
    /// The frames of edits that name none, `A:B`.
    #[arg(long, value_name = "A:B")]
    pub range: Option<String>,
    /// Keep frames A..=B (after the pose edits; retimes apply in the order trim, speed,
    /// reverse, loop).
    #[arg(long, value_name = "A:B")]
    pub trim: Option<String>,
    /// Play F times as fast.
    #[arg(long, value_name = "F")]
    pub speed: Option<f32>,
    /// Play backwards.
    #[arg(long)]
    pub reverse: bool,
    /// Play N times in a row.
    #[arg(long, value_name = "N")]
    pub r#loop: Option<usize>,
}

/// `K` or `A:B` → an inclusive range.
pub fn parse_frames(s: &str) -> Result<std::ops::RangeInclusive<usize>> {
    let num = |t: &str| {
        t.trim()
            .parse::<usize>()
            .with_context(|| format!("\"{t}\" is not a frame number"))
    };
    Ok(match s.split_once(':') {
        Some((a, b)) => num(a)?..=num(b)?,
        None => {
            let k = num(s)?;
            k..=k
        }
    })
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

/// A joint by name or index.
pub fn joint_index(skeleton: &Skeleton, s: &str) -> Result<usize> {
    if let Some(j) = skeleton.names.iter().position(|n| n == s) {
        return Ok(j);
    }
    match s.parse::<usize>() {
        Ok(j) if j < skeleton.len() => Ok(j),
        _ => bail!(
            "no joint \"{s}\": the skeleton's joints are {} (or an index below {})",
            skeleton.names.join(", "),
            skeleton.len()
        ),
    }
}

/// `JOINT[@FRAMES]=VALUES` → (joint, frames, values).
fn parse_spec<'a>(
    spec: &'a str,
    flag: &str,
    range: &Option<std::ops::RangeInclusive<usize>>,
) -> Result<(&'a str, std::ops::RangeInclusive<usize>, &'a str)> {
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

/// The edits of `args` applied to `motion` (baked first), and their descriptions.
pub fn apply_edits(
    args: &EditArgs,
    skeleton: &Skeleton,
    motion: &Motion,
) -> Result<(Motion, Vec<String>, Option<Vec<f32>>)> {
    let mut m = motion.baked(skeleton);
    let range = args.range.as_deref().map(parse_frames).transpose()?;
    let mut done = Vec::new();
    let rotations = [
        ("rotate", &args.rotate, 3),
        ("rotate-axis", &args.rotate_axis, 4),
        ("rotate-quat", &args.rotate_quat, 4),
    ];
    for (flag, specs, n) in rotations {
        for spec in specs {
            let (who, frames, values) = parse_spec(spec, flag, &range)?;
            let v = parse_numbers(values, n, &format!("--{flag} {spec}"))?;
            let q = match flag {
                "rotate" => euler_degrees(&args.order, Vec3::new(v[0], v[1], v[2]))?,
                "rotate-axis" => axis_angle(Vec3::new(v[0], v[1], v[2]), v[3])?,
                _ => {
                    let q = Quat::from_xyzw(v[1], v[2], v[3], v[0]);
                    if q.length() < 1e-6 {
                        bail!("--rotate-quat {spec}: the quaternion is zero");
                    }
                    q.normalize()
                }
            };
            let joint = joint_index(skeleton, who)?;
            m.set_rotation(joint, frames, q, args.window)
                .with_context(|| format!("--{flag} {spec}"))?;
            done.push(format!(
                "--{flag} {spec} (order {}, window {})",
                args.order, args.window
            ));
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
        m.set_root_translation(frames, Vec3::new(v[0], v[1], v[2]), args.window)
            .with_context(|| format!("--translate {spec}"))?;
        done.push(format!("--translate {spec} (window {})", args.window));
    }
    let mut retimes = Vec::new();
    if let Some(t) = &args.trim {
        let r = parse_frames(t)?;
        retimes.push((Retime::Trim(*r.start(), *r.end()), format!("--trim {t}")));
    }
    if let Some(f) = args.speed {
        retimes.push((Retime::Speed(f), format!("--speed {f}")));
    }
    if args.reverse {
        retimes.push((Retime::Reverse, "--reverse".into()));
    }
    if let Some(n) = args.r#loop {
        retimes.push((Retime::Loop(n), format!("--loop {n}")));
    }
    if retimes.is_empty() {
        return Ok((m, done, None));
    }
    let mut times: Vec<f32> = (0..m.frames).map(|f| f as f32).collect();
    for (r, text) in retimes {
        times = r.apply(&times)?;
        done.push(text);
    }
    Ok((m.try_resample(&times)?, done, Some(times)))
}

/// Copies the asset's files into `to` (unless it is the same folder).
pub fn copy_asset(from: &Path, to: &Path) -> Result<()> {
    if to.exists() && std::fs::canonicalize(from)? == std::fs::canonicalize(to)? {
        return Ok(());
    }
    skelgs_fit::pipeline::prepare_dir(to)?;
    for entry in std::fs::read_dir(from).with_context(|| format!("reading {}", from.display()))? {
        let entry = entry?;
        if entry.file_type()?.is_file() {
            let bytes = std::fs::read(entry.path())
                .with_context(|| format!("reading {}", entry.path().display()))?;
            io::write_atomic(&to.join(entry.file_name()), &bytes)?;
        }
    }
    Ok(())
}

/// Writes `motion` into the asset at `out` (a copy of `asset`), composing the source
/// times with any earlier retime.
///
/// The new asset is made in a staging folder beside `out` and moved into place only
/// when complete, so a failure leaves no half-made asset (and `out` as it was).
pub fn write_edited(
    asset: &Asset,
    out: &Path,
    motion: &Motion,
    edits: Vec<String>,
    times: Option<Vec<f32>>,
) -> Result<()> {
    skelgs_fit::pipeline::check_dir(out)?;
    let name = out
        .file_name()
        .ok_or_else(|| anyhow::anyhow!("{}: not a folder name", out.display()))?;
    let staging = out.with_file_name(format!(".{}.partial", name.to_string_lossy()));
    if staging.exists() {
        std::fs::remove_dir_all(&staging)
            .with_context(|| format!("removing the stale {}", staging.display()))?;
    }
    let made = write_edited_into(asset, &staging, motion, edits, times)
        .and_then(|()| publish(&staging, out));
    if made.is_err() {
        let _ = std::fs::remove_dir_all(&staging);
    }
    made
}

/// Moves the finished `staging` folder to `out`: renamed whole when `out` is absent,
/// else file by file (each move atomic), then `staging` is removed.
fn publish(staging: &Path, out: &Path) -> Result<()> {
    if !out.exists() {
        std::fs::rename(staging, out)
            .with_context(|| format!("moving {} to {}", staging.display(), out.display()))?;
        return Ok(());
    }
    for entry in std::fs::read_dir(staging)? {
        let entry = entry?;
        std::fs::rename(entry.path(), out.join(entry.file_name()))
            .with_context(|| format!("moving {} into {}", entry.path().display(), out.display()))?;
    }
    std::fs::remove_dir(staging).with_context(|| format!("removing {}", staging.display()))?;
    Ok(())
}

fn write_edited_into(
    asset: &Asset,
    out: &Path,
    motion: &Motion,
    edits: Vec<String>,
    times: Option<Vec<f32>>,
) -> Result<()> {
    copy_asset(&asset.dir, out)?;
    let mut edited = Asset::load(out)?;
    let m = &mut edited.manifest;
    let previous = m.motion.clone();
    let source_time = match (times, previous.as_ref().and_then(|p| p.source_time.clone())) {
        (Some(t), Some(before)) => Some(
            t.iter()
                .map(|&s| {
                    // Interpolate the earlier map at the new (fractional) frame.
                    let i = (s.floor() as usize).min(before.len() - 1);
                    let j = (i + 1).min(before.len() - 1);
                    before[i] + s.fract() * (before[j] - before[i])
                })
                .collect(),
        ),
        (Some(t), None) => Some(t),
        (None, before) => before,
    };
    let mut all = previous.map(|p| p.edits).unwrap_or_default();
    all.extend(edits);
    m.motion = Some(MotionInfo {
        window: 0,
        source_frames: asset.manifest.source_frames(),
        source_time,
        edits: all,
    });
    m.frames = motion.frames;
    // An imported motion gives a rigged asset its rigid stage.
    if !m.stages.iter().any(|s| s == "rigid") {
        let at = m
            .stages
            .iter()
            .position(|s| s == "rig")
            .map_or(m.stages.len(), |i| i + 1);
        m.stages.insert(at, "rigid".into());
    }
    edited.write_motion(motion)?;
    edited.manifest.save(out)?;
    // What is written must pass the check every reader applies.
    Asset::open(out)?;
    Ok(())
}

pub fn run(args: &EditArgs) -> Result<()> {
    let asset = Asset::open(&args.asset)?;
    let (Some(skeleton), Some(motion)) = (asset.skeleton()?, asset.motion()?) else {
        bail!(
            "{} has no skeletal motion to edit (fit it with --mode full or rigid)",
            args.asset.display()
        );
    };
    let start = Instant::now();
    let (edited, edits, times) = apply_edits(args, &skeleton, &motion)?;
    let seconds = start.elapsed().as_secs_f64();
    if edits.is_empty() {
        bail!("no edit given: see `skelgs edit --help`");
    }
    write_edited(&asset, &args.out, &edited, edits.clone(), times)?;
    println!(
        "wrote {}: {} frames, {} edit(s) in {:.2} ms: {}",
        args.out.display(),
        edited.frames,
        edits.len(),
        1e3 * seconds,
        edits.join("; ")
    );
    Ok(())
}
