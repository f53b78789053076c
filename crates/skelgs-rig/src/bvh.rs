//! BVH (Biovision hierarchy) of a skeletal motion, written and read.
//!
//! A BVH joint's world transform is `M_parent · T(offset) · R`, which is our kinematics
//! with `offset = rest_j − rest_parent` and `R` the joint's local rotation. The root is
//! written with OFFSET 0 and absolute position channels (`rest_root + t_o`), so readers
//! that add the offset and readers that ignore it agree. Rotations are Euler angles in
//! degrees, channel order Z X Y (`R = Rz · Rx · Ry`), the most common convention.

use std::fmt::Write as _;
use std::path::Path;

use glam::{EulerRot, Quat, Vec3};
use skelgs_core::io;

use crate::motion::Motion;
use crate::skeleton::Skeleton;
use crate::RigError;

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
    hierarchy(skeleton, root, 0, &mut s, &mut order);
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

fn hierarchy(sk: &Skeleton, j: usize, depth: usize, s: &mut String, order: &mut Vec<usize>) {
    let pad = "  ".repeat(depth);
    let parent = sk.parents[j];
    let offset = if parent < 0 {
        Vec3::ZERO
    } else {
        sk.positions[j] - sk.positions[parent as usize]
    };
    let kind = if parent < 0 { "ROOT" } else { "JOINT" };
    let _ = writeln!(s, "{pad}{kind} {}\n{pad}{{", sk.names[j]);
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
        hierarchy(sk, c, depth + 1, s, order);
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
    let text = std::fs::read_to_string(path).map_err(|e| RigError::Invalid {
        origin: path.display().to_string(),
        message: format!("unreadable: {e}"),
    })?;
    parse(&text).map_err(|message| RigError::Invalid {
        origin: path.display().to_string(),
        message,
    })
}

/// Parses BVH text.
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
    let number = |(line, t): (usize, &str)| -> Result<f32, String> {
        t.parse::<f32>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| format!("line {line}: \"{t}\" is not a number"))
    };
    // Stack of open blocks: Some(joint) or None for an end site.
    let mut stack: Vec<Option<usize>> = Vec::new();
    loop {
        let (line, t) = next("a joint or MOTION")?;
        match t {
            "ROOT" | "JOINT" => {
                if (t == "ROOT") != stack.is_empty() {
                    return Err(format!("line {line}: {t} in the wrong place"));
                }
                let (_, name) = next("a joint name")?;
                let parent = stack.iter().rev().find_map(|s| *s).map_or(-1, |p| p as i32);
                bvh.names.push(name.to_string());
                bvh.parents.push(parent);
                bvh.offsets.push(Vec3::ZERO);
                bvh.channels.push(Vec::new());
                let (line, brace) = next("{")?;
                if brace != "{" {
                    return Err(format!("line {line}: expected {{ after {t} {name}"));
                }
                stack.push(Some(bvh.names.len() - 1));
            }
            "End" => {
                let (line, site) = next("Site")?;
                let (_, brace) = next("{")?;
                if site != "Site" || brace != "{" {
                    return Err(format!("line {line}: expected End Site {{"));
                }
                stack.push(None);
            }
            "OFFSET" => {
                let v = Vec3::new(
                    number(next("x")?)?,
                    number(next("y")?)?,
                    number(next("z")?)?,
                );
                match stack.last() {
                    Some(Some(j)) => bvh.offsets[*j] = v,
                    Some(None) => {}
                    None => return Err(format!("line {line}: OFFSET outside a joint")),
                }
            }
            "CHANNELS" => {
                let Some(Some(j)) = stack.last().copied() else {
                    return Err(format!("line {line}: CHANNELS outside a joint"));
                };
                let n = number(next("a channel count")?)? as usize;
                for _ in 0..n {
                    let (line, c) = next("a channel name")?;
                    if ![
                        "Xposition",
                        "Yposition",
                        "Zposition",
                        "Xrotation",
                        "Yrotation",
                        "Zrotation",
                    ]
                    .contains(&c)
                    {
                        return Err(format!("line {line}: unknown channel \"{c}\""));
                    }
                    bvh.channels[j].push(c.to_string());
                }
            }
            "}" => {
                if stack.pop().is_none() {
                    return Err(format!("line {line}: unmatched }}"));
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
    let (line, t) = next("Frames:")?;
    if t != "Frames:" {
        return Err(format!("line {line}: expected \"Frames:\", found \"{t}\""));
    }
    let frames = number(next("the frame count")?)? as usize;
    let (l1, a) = next("Frame")?;
    let (_, b) = next("Time:")?;
    if a != "Frame" || b != "Time:" {
        return Err(format!("line {l1}: expected \"Frame Time:\""));
    }
    bvh.frame_time = number(next("the frame time")?)?;
    let per_frame: usize = bvh.channels.iter().map(|c| c.len()).sum();
    for f in 0..frames {
        let mut row = Vec::with_capacity(per_frame);
        for _ in 0..per_frame {
            row.push(number(next(&format!("a value of frame {f}"))?)?);
        }
        bvh.values.push(row);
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
