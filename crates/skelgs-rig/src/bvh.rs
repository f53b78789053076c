//! BVH (Biovision hierarchy) of a skeletal motion, written and read.
//!
//! A BVH joint's world transform is `M_parent · T(offset) · R`, which is our kinematics
//! with `offset = rest_j − rest_parent` and `R` the joint's local rotation. The root is
//! written with OFFSET 0 and absolute position channels (`rest_root + t_o`), so readers
//! that add the offset and readers that ignore it agree. Rotations are Euler angles in
//! degrees, channel order Z X Y (`R = Rz · Rx · Ry`), the most common convention.
//!
//! A BVH joint name is one token, so joints are written under [`names`]: whitespace and
//! control characters become `_`, and a name that would then clash gets a suffix. The
//! motion importer matches a file's joints against the same names.

use std::fmt::Write as _;
use std::path::Path;

use glam::{EulerRot, Quat, Vec3};
use skelgs_core::io;

use crate::limits::{
    MAX_ANGLE_DEGREES, MAX_BVH_CHANNELS, MAX_COORDINATE, MAX_FRAMES, MAX_FRAME_JOINTS, MAX_JOINTS,
    MAX_TEXT_BYTES,
};
use crate::motion::Motion;
use crate::skeleton::Skeleton;
use crate::RigError;

/// Whether `c` may stand in a BVH joint name: readers split the hierarchy at
/// whitespace, and a line break would start a new hierarchy line.
fn token_char(c: char) -> bool {
    !(c.is_whitespace() || c.is_control())
}

/// The name each joint of `skeleton` has in a BVH file, one token each and all distinct:
/// a name of token characters keeps itself; in any other, each whitespace or control
/// character becomes `_`, and if that is another joint's name (`Left Arm` and
/// `Left_Arm`) the first free `_2`, `_3`, … is appended. The writer and the motion
/// importer both use it, so a file we wrote maps back to the asset's joints.
pub fn names(skeleton: &Skeleton) -> Vec<String> {
    let kept = |n: &String| !n.is_empty() && n.chars().all(token_char);
    let mut taken: std::collections::HashSet<String> =
        skeleton.names.iter().filter(|n| kept(n)).cloned().collect();
    skeleton
        .names
        .iter()
        .map(|n| {
            if kept(n) {
                return n.clone();
            }
            let base: String = n
                .chars()
                .map(|c| if token_char(c) { c } else { '_' })
                .collect();
            let base = if base.is_empty() { "_".into() } else { base };
            let mut name = base.clone();
            let mut k = 2;
            while !taken.insert(name.clone()) {
                name = format!("{base}_{k}");
                k += 1;
            }
            name
        })
        .collect()
}

/// Writes `motion` on `skeleton` as BVH at `fps`.
pub fn write(skeleton: &Skeleton, motion: &Motion, fps: f32, path: &Path) -> Result<(), RigError> {
    io::write_atomic(path, to_string(skeleton, motion, fps).as_bytes())?;
    Ok(())
}

/// The BVH text; `motion` should be baked (window 0), or its raw rotations are written.
pub fn to_string(skeleton: &Skeleton, motion: &Motion, fps: f32) -> String {
    let mut s = String::from("HIERARCHY\n");
    let root = skeleton.parents.iter().position(|&p| p < 0).unwrap_or(0);
    let mut order = Vec::new();
    let names = names(skeleton);
    hierarchy(skeleton, &names, root, 0, &mut s, &mut order);
    let _ = writeln!(
        s,
        "MOTION\nFrames: {}\nFrame Time: {:.8}",
        motion.frames,
        1.0 / fps
    );
    for t in 0..motion.frames {
        let mut values: Vec<f32> = Vec::with_capacity(3 + 3 * order.len());
        let p = skeleton.positions[root] + motion.root_translation(t);
        values.extend(p.to_array());
        for &j in &order {
            let (z, x, y) = motion.rotation(t, j).to_euler(EulerRot::ZXY);
            values.extend([z.to_degrees(), x.to_degrees(), y.to_degrees()]);
        }
        let line: Vec<String> = values.iter().map(|v| format!("{v:.6}")).collect();
        s += &line.join(" ");
        s += "\n";
    }
    s
}

fn hierarchy(
    sk: &Skeleton,
    names: &[String],
    j: usize,
    depth: usize,
    s: &mut String,
    order: &mut Vec<usize>,
) {
    let pad = "  ".repeat(depth);
    let parent = sk.parents[j];
    let offset = if parent < 0 {
        Vec3::ZERO
    } else {
        sk.positions[j] - sk.positions[parent as usize]
    };
    let kind = if parent < 0 { "ROOT" } else { "JOINT" };
    let _ = writeln!(s, "{pad}{kind} {}\n{pad}{{", names[j]);
    let _ = writeln!(
        s,
        "{pad}  OFFSET {:.6} {:.6} {:.6}",
        offset.x, offset.y, offset.z
    );
    if parent < 0 {
        let _ = writeln!(
            s,
            "{pad}  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"
        );
    } else {
        let _ = writeln!(s, "{pad}  CHANNELS 3 Zrotation Xrotation Yrotation");
    }
    order.push(j);
    let children: Vec<usize> = sk.children(j).collect();
    if children.is_empty() {
        // An end site continuing the bone, so importers show a bone of some length.
        let tip = if parent < 0 {
            Vec3::Y * 0.05
        } else {
            offset * 0.5
        };
        let _ = writeln!(
            s,
            "{pad}  End Site\n{pad}  {{\n{pad}    OFFSET {:.6} {:.6} {:.6}\n{pad}  }}",
            tip.x, tip.y, tip.z
        );
    }
    for c in children {
        hierarchy(sk, names, c, depth + 1, s, order);
    }
    let _ = writeln!(s, "{pad}}}");
}

/// A BVH file read back: its joints (in file order) and their per-frame values.
#[derive(Clone, Debug, PartialEq)]
pub struct Bvh {
    pub names: Vec<String>,
    pub parents: Vec<i32>,
    pub offsets: Vec<Vec3>,
    /// Channel names of each joint, in file order.
    pub channels: Vec<Vec<String>>,
    pub frame_time: f32,
    /// `[frames][all channels]`.
    pub values: Vec<Vec<f32>>,
}

impl Bvh {
    pub fn frames(&self) -> usize {
        self.values.len()
    }

    /// Joint `j`'s local rotation at `frame`: its rotation channels composed in file
    /// order (`Zrotation Xrotation Yrotation` → `Rz · Rx · Ry`).
    pub fn rotation(&self, frame: usize, j: usize) -> Quat {
        let first: usize = self.channels[..j].iter().map(|c| c.len()).sum();
        let mut q = Quat::IDENTITY;
        for (k, name) in self.channels[j].iter().enumerate() {
            let angle = self.values[frame][first + k].to_radians();
            q *= match name.as_str() {
                "Xrotation" => Quat::from_rotation_x(angle),
                "Yrotation" => Quat::from_rotation_y(angle),
                "Zrotation" => Quat::from_rotation_z(angle),
                _ => Quat::IDENTITY,
            };
        }
        q
    }

    /// Joint `j`'s position channels at `frame` (zero where absent).
    pub fn position(&self, frame: usize, j: usize) -> Vec3 {
        let first: usize = self.channels[..j].iter().map(|c| c.len()).sum();
        let mut p = Vec3::ZERO;
        for (k, name) in self.channels[j].iter().enumerate() {
            let v = self.values[frame][first + k];
            match name.as_str() {
                "Xposition" => p.x = v,
                "Yposition" => p.y = v,
                "Zposition" => p.z = v,
                _ => {}
            }
        }
        p
    }
}

/// Reads a BVH file, naming the line of any problem.
pub fn read(path: &Path) -> Result<Bvh, RigError> {
    let bytes = crate::read_limited(path, MAX_TEXT_BYTES, "MAX_TEXT_BYTES")?;
    let text = String::from_utf8(bytes).map_err(|e| RigError::Invalid {
        origin: path.display().to_string(),
        message: format!("is not UTF-8 text: {e}"),
    })?;
    parse(&text).map_err(|message| RigError::Invalid {
        origin: path.display().to_string(),
        message,
    })
}

/// An open block of the hierarchy: a joint's, or an end site of `joint`.
struct Block {
    joint: usize,
    end_site: bool,
    /// Where it starts (its `JOINT`, `ROOT` or `End` line).
    line: usize,
    /// The line of its `OFFSET`, once read.
    offset: Option<usize>,
}

impl Block {
    /// `joint spine` or `the End Site of joint head`.
    fn label(&self, names: &[String]) -> String {
        if self.end_site {
            format!("the End Site of joint {}", names[self.joint])
        } else {
            format!("joint {}", names[self.joint])
        }
    }
}

const CHANNEL_NAMES: [&str; 6] = [
    "Xposition",
    "Yposition",
    "Zposition",
    "Xrotation",
    "Yrotation",
    "Zrotation",
];

/// Parses BVH text. The hierarchy is read as tokens; the motion line by line: after
/// `Frame Time:` every non-empty line is one frame with exactly one value per channel,
/// and there are exactly `Frames:` of them. Limits: [`crate::limits`].
pub fn parse(text: &str) -> Result<Bvh, String> {
    // Tokens with their line numbers.
    let tokens: Vec<(usize, &str)> = text
        .lines()
        .enumerate()
        .flat_map(|(i, l)| l.split_whitespace().map(move |t| (i + 1, t)))
        .collect();
    let mut at = 0;
    let mut next = |what: &str| -> Result<(usize, &str), String> {
        let t = tokens
            .get(at)
            .copied()
            .ok_or_else(|| format!("the file ends where {what} was expected"))?;
        at += 1;
        Ok(t)
    };
    let (line, t) = next("HIERARCHY")?;
    if t != "HIERARCHY" {
        return Err(format!("line {line}: expected HIERARCHY, found \"{t}\""));
    }
    let mut bvh = Bvh {
        names: Vec::new(),
        parents: Vec::new(),
        offsets: Vec::new(),
        channels: Vec::new(),
        frame_time: 0.0,
        values: Vec::new(),
    };
    let number = |(line, t): (usize, &str), what: &str| -> Result<f32, String> {
        t.parse::<f32>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| format!("line {line}: {what} \"{t}\" is not a finite number"))
    };
    let coordinate = |tok: (usize, &str), what: &str| -> Result<f32, String> {
        let v = number(tok, what)?;
        if v.abs() > MAX_COORDINATE {
            return Err(format!(
                "line {}: {what} {v} is beyond {}",
                tok.0,
                crate::limit!(MAX_COORDINATE)
            ));
        }
        Ok(v)
    };
    let count = |(line, t): (usize, &str),
                 what: &str,
                 max: usize,
                 limit: String|
     -> Result<usize, String> {
        let n: usize = t
            .parse()
            .map_err(|_| format!("line {line}: {what} \"{t}\" is not a whole number"))?;
        if n > max {
            return Err(format!("line {line}: {what} {n} is more than {limit}"));
        }
        Ok(n)
    };
    let mut stack: Vec<Block> = Vec::new();
    let mut names = std::collections::HashMap::new();
    loop {
        let (line, t) = next("a joint or MOTION")?;
        match t {
            "ROOT" | "JOINT" => {
                if (t == "ROOT") != stack.is_empty() {
                    return Err(format!("line {line}: {t} in the wrong place"));
                }
                if t == "ROOT" && !bvh.names.is_empty() {
                    return Err(format!(
                        "line {line}: a second ROOT; a BVH hierarchy has one root"
                    ));
                }
                if stack.last().is_some_and(|b| b.end_site) {
                    return Err(format!("line {line}: JOINT inside an End Site"));
                }
                let (_, name) = next("a joint name")?;
                if let Some(first) = names.insert(name.to_string(), line) {
                    return Err(format!(
                        "line {line}: joint name \"{name}\" is already used on line {first}"
                    ));
                }
                if bvh.names.len() >= MAX_JOINTS {
                    return Err(format!(
                        "line {line}: more joints than {}",
                        crate::limit!(MAX_JOINTS)
                    ));
                }
                let parent = stack.last().map_or(-1, |b| b.joint as i32);
                bvh.names.push(name.to_string());
                bvh.parents.push(parent);
                bvh.offsets.push(Vec3::ZERO);
                bvh.channels.push(Vec::new());
                let (brace_line, brace) = next("{")?;
                if brace != "{" {
                    return Err(format!("line {brace_line}: expected {{ after {t} {name}"));
                }
                stack.push(Block {
                    joint: bvh.names.len() - 1,
                    end_site: false,
                    line,
                    offset: None,
                });
            }
            "End" => {
                let (site_line, site) = next("Site")?;
                let (_, brace) = next("{")?;
                let joint = stack.last().filter(|b| !b.end_site).map(|b| b.joint);
                let (Some(joint), "Site", "{") = (joint, site, brace) else {
                    return Err(format!(
                        "line {site_line}: expected End Site {{ inside a joint"
                    ));
                };
                stack.push(Block {
                    joint,
                    end_site: true,
                    line,
                    offset: None,
                });
            }
            "OFFSET" => {
                let v = Vec3::new(
                    coordinate(next("x")?, "OFFSET x")?,
                    coordinate(next("y")?, "OFFSET y")?,
                    coordinate(next("z")?, "OFFSET z")?,
                );
                let Some(block) = stack.last_mut() else {
                    return Err(format!("line {line}: OFFSET outside a joint"));
                };
                if let Some(first) = block.offset {
                    return Err(format!(
                        "line {line}: {} has a second OFFSET (the first on line {first})",
                        block.label(&bvh.names)
                    ));
                }
                block.offset = Some(line);
                if !block.end_site {
                    bvh.offsets[block.joint] = v;
                }
            }
            "CHANNELS" => {
                let Some(j) = stack.last().filter(|b| !b.end_site).map(|b| b.joint) else {
                    return Err(format!("line {line}: CHANNELS outside a joint"));
                };
                if !bvh.channels[j].is_empty() {
                    return Err(format!(
                        "line {line}: joint {} has a second CHANNELS line",
                        bvh.names[j]
                    ));
                }
                let n = count(
                    next("a channel count")?,
                    "the channel count",
                    MAX_BVH_CHANNELS,
                    crate::limit!(MAX_BVH_CHANNELS),
                )?;
                for _ in 0..n {
                    let (line, c) = next("a channel name")?;
                    if !CHANNEL_NAMES.contains(&c) {
                        return Err(format!(
                            "line {line}: unknown channel \"{c}\" of joint {} (expected one of {})",
                            bvh.names[j],
                            CHANNEL_NAMES.join(", ")
                        ));
                    }
                    if bvh.channels[j].iter().any(|x| x == c) {
                        return Err(format!(
                            "line {line}: joint {} lists channel {c} twice",
                            bvh.names[j]
                        ));
                    }
                    bvh.channels[j].push(c.to_string());
                }
            }
            "}" => {
                let Some(block) = stack.pop() else {
                    return Err(format!("line {line}: unmatched }}"));
                };
                // Without it the joint would silently sit on its parent.
                if block.offset.is_none() {
                    return Err(format!(
                        "line {}: {} has no OFFSET (its block closes on line {line})",
                        block.line,
                        block.label(&bvh.names)
                    ));
                }
            }
            "MOTION" => {
                if !stack.is_empty() {
                    return Err(format!(
                        "line {line}: MOTION before the hierarchy is closed"
                    ));
                }
                break;
            }
            other => return Err(format!("line {line}: unexpected \"{other}\"")),
        }
    }
    if bvh.names.is_empty() {
        return Err("the hierarchy has no joint".into());
    }
    let (frames_line, t) = next("Frames:")?;
    if t != "Frames:" {
        return Err(format!(
            "line {frames_line}: expected \"Frames:\", found \"{t}\""
        ));
    }
    let frames = count(
        next("the frame count")?,
        "the frame count",
        MAX_FRAMES,
        crate::limit!(MAX_FRAMES),
    )?;
    let joints = bvh.names.len();
    if frames.saturating_mul(joints) > MAX_FRAME_JOINTS {
        return Err(format!(
            "line {frames_line}: {frames} frames of {joints} joints are more than {}",
            crate::limit!(MAX_FRAME_JOINTS)
        ));
    }
    let (l1, a) = next("Frame")?;
    let (_, b) = next("Time:")?;
    if a != "Frame" || b != "Time:" {
        return Err(format!("line {l1}: expected \"Frame Time:\""));
    }
    let (time_line, time) = next("the frame time")?;
    bvh.frame_time = number((time_line, time), "the frame time")?;
    if bvh.frame_time <= 0.0 {
        return Err(format!(
            "line {time_line}: the frame time {} s must be positive",
            bvh.frame_time
        ));
    }
    if let Some((line, t)) = tokens.get(at) {
        if *line == time_line {
            return Err(format!(
                "line {line}: \"{t}\" after the frame time; frames start on the next line"
            ));
        }
    }
    // Which joint and channel each value of a frame line is.
    let slots: Vec<(usize, &str)> = bvh
        .channels
        .iter()
        .enumerate()
        .flat_map(|(j, c)| c.iter().map(move |c| (j, c.as_str())))
        .collect();
    let per_frame = slots.len();
    bvh.values.reserve_exact(frames);
    for (i, l) in text.lines().enumerate().skip(time_line) {
        let line = i + 1;
        let mut row = Vec::with_capacity(per_frame);
        for (k, t) in l.split_whitespace().enumerate() {
            let f = bvh.values.len();
            if f >= frames {
                return Err(format!(
                    "line {line}: more frame lines than the {frames} of \"Frames:\" (line {frames_line})"
                ));
            }
            let Some(&(j, channel)) = slots.get(k) else {
                return Err(format!(
                    "line {line}: frame {f} has more than the {per_frame} values of the hierarchy's channels"
                ));
            };
            let what = format!("frame {f}, joint {} {channel}", bvh.names[j]);
            let v = if channel.ends_with("position") {
                coordinate((line, t), &what)?
            } else {
                let v = number((line, t), &what)?;
                if v.abs() > MAX_ANGLE_DEGREES {
                    return Err(format!(
                        "line {line}: {what} {v}° is beyond {}",
                        crate::limit!(MAX_ANGLE_DEGREES)
                    ));
                }
                v
            };
            row.push(v);
        }
        if row.is_empty() {
            continue;
        }
        if row.len() < per_frame {
            let (j, channel) = slots[row.len()];
            return Err(format!(
                "line {line}: frame {} has {} values, not {per_frame}: joint {} {channel} and after are missing",
                bvh.values.len(),
                row.len(),
                bvh.names[j]
            ));
        }
        bvh.values.push(row);
    }
    if bvh.values.len() != frames {
        return Err(format!(
            "line {frames_line}: \"Frames: {frames}\", but {} frame lines follow",
            bvh.values.len()
        ));
    }
    Ok(bvh)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::motion::angle_between;

    /// Four joints: hips → spine → head, hips → leg.
    pub(crate) fn four_joints() -> Skeleton {
        Skeleton {
            names: vec!["hips".into(), "spine".into(), "head".into(), "leg".into()],
            parents: vec![-1, 0, 1, 0],
            positions: vec![
                Vec3::new(0.0, 0.1, 0.0),
                Vec3::new(0.0, 0.3, 0.0),
                Vec3::new(0.0, 0.5, 0.05),
                Vec3::new(0.1, -0.2, 0.0),
            ],
        }
    }

    #[test]
    fn round_trip() {
        let sk = four_joints();
        let mut m = Motion::rest(3, 4);
        m.set_rotation(1, 1..=1, Quat::from_euler(EulerRot::XYZ, 0.3, -0.5, 0.2), 0)
            .unwrap();
        m.set_rotation(3, 2..=2, Quat::from_rotation_z(1.2), 0)
            .unwrap();
        m.set_root_translation(2..=2, Vec3::new(0.1, 0.0, -0.2), 0)
            .unwrap();
        let text = to_string(&sk, &m, 24.0);
        let b = parse(&text).unwrap();
        assert_eq!(b.names, sk.names);
        assert_eq!(b.parents, sk.parents);
        assert_eq!(b.frames(), 3);
        assert!((b.frame_time - 1.0 / 24.0).abs() < 1e-7);
        for t in 0..3 {
            for j in 0..4 {
                let angle = angle_between(b.rotation(t, j).as_dquat(), m.rotation(t, j).as_dquat());
                assert!(angle < 1e-6, "frame {t} joint {j}: {angle}");
            }
            let p = b.position(t, 0) - sk.positions[0];
            assert!((p - m.root_translation(t)).length() < 1e-5);
        }
        assert!((b.offsets[2] - (sk.positions[2] - sk.positions[1])).length() < 1e-6);
        let e = parse("HIERARCHY\nROOT a\n{\nOFFSET 0 0 x\n").unwrap_err();
        assert!(e.contains("line 4") && e.contains("\"x\""), "{e}");
        assert!(parse("HIERARCHY\nMOTION\n")
            .unwrap_err()
            .contains("no joint"));
    }
}
