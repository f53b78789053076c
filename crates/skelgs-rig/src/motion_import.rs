//! Motion from other tools onto an asset's skeleton: the first animation of a glTF/GLB
//! (for example one edited in Blender) or a BVH, joints matched by name.
//!
//! glTF: whatever rest orientation the file gives its nodes (Blender's exporter adds
//! its own), joint j's skinning transform `G_j(t) = N_j(t) · IBM_j` (node world matrix
//! times inverse bind matrix) is what moves the skin. Ours is
//! `G_j = G_parent · T(J_j) R_j T(−J_j)` and, at the root, `T(J + t_o) R T(−J)`, so
//! `R_j = rot(G_parent⁻¹ G_j)` and `t_o = G_root J − J`. BVH: rotations are relative to
//! the rest pose by convention, and the root's position channels are absolute.

use std::collections::HashMap;
use std::path::Path;

use glam::{Mat3, Mat4, Quat, Vec3};

use crate::bvh;
use crate::gltf_read::{Doc, Expect, Trs};
use crate::limits::{MAX_COORDINATE, MAX_FRAMES, MAX_FRAME_JOINTS};
use crate::motion::Motion;
use crate::skeleton::Skeleton;
use crate::RigError;
use gltf::json::accessor::Type;

fn bad(path: &Path, message: String) -> RigError {
    RigError::Invalid {
        origin: path.display().to_string(),
        message,
    }
}

/// Every skeleton joint must be in the file, under `wanted[j]`, its name in the file's
/// format (a BVH name is mapped, `bvh::names`); lists the misses on both sides.
fn match_names(
    path: &Path,
    skeleton: &Skeleton,
    wanted: &[String],
    file_names: &[String],
) -> Result<Vec<usize>, RigError> {
    let index: HashMap<&str, usize> = file_names
        .iter()
        .enumerate()
        .map(|(i, n)| (n.as_str(), i))
        .collect();
    let missing: Vec<String> = wanted
        .iter()
        .zip(&skeleton.names)
        .filter(|(w, _)| !index.contains_key(w.as_str()))
        .map(|(w, n)| {
            if w == n {
                w.escape_debug().to_string()
            } else {
                format!(
                    "{} (the asset's \"{}\")",
                    w.escape_debug(),
                    n.escape_debug()
                )
            }
        })
        .collect();
    if !missing.is_empty() {
        // Escaped: a glTF node name may hold a line break.
        let extra: Vec<String> = file_names
            .iter()
            .filter(|n| !wanted.contains(n))
            .map(|n| n.escape_debug().to_string())
            .collect();
        return Err(bad(
            path,
            format!(
                "joints of the asset not in the file: {}; joints of the file not in the asset: {}",
                missing.join(", "),
                if extra.is_empty() {
                    "none".to_string()
                } else {
                    extra.join(", ")
                }
            ),
        ));
    }
    Ok(wanted.iter().map(|n| index[n.as_str()]).collect())
}

/// Reads the motion of a `.glb`/`.gltf` or `.bvh` file onto `skeleton`, sampling
/// `fps` frames per second (glTF keys are times).
pub fn import_motion(path: &Path, skeleton: &Skeleton, fps: f32) -> Result<Motion, RigError> {
    match path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_lowercase)
        .as_deref()
    {
        Some("bvh") => import_bvh(path, skeleton),
        Some("glb") | Some("gltf") => import_gltf_motion(path, skeleton, fps),
        _ => Err(bad(path, "is neither .glb, .gltf nor .bvh".into())),
    }
}

fn import_bvh(path: &Path, skeleton: &Skeleton) -> Result<Motion, RigError> {
    let b = bvh::read(path)?;
    let wanted = bvh::names(skeleton);
    let map = match_names(path, skeleton, &wanted, &b.names)?;
    for (j, &f) in map.iter().enumerate() {
        let parent = skeleton.parents[j];
        if parent >= 0 && b.parents[f] != map[parent as usize] as i32 {
            let in_file = match b.parents[f] {
                q if q >= 0 => b.names[q as usize].as_str(),
                _ => "none (it is the file's root)",
            };
            return Err(bad(
                path,
                format!(
                    "joint {}'s parent is {in_file} in the file but {} in the asset",
                    wanted[j], wanted[parent as usize]
                ),
            ));
        }
    }
    if b.frames() == 0 {
        return Err(bad(path, "has no frames".into()));
    }
    let joints = skeleton.len();
    if b.frames().saturating_mul(joints) > MAX_FRAME_JOINTS {
        return Err(bad(
            path,
            format!(
                "{} frames of {joints} joints are more than {}",
                b.frames(),
                crate::limit!(MAX_FRAME_JOINTS)
            ),
        ));
    }
    let root = skeleton.parents.iter().position(|&p| p < 0).unwrap_or(0);
    let mut m = Motion::rest(b.frames(), joints);
    for t in 0..b.frames() {
        for (j, &f) in map.iter().enumerate() {
            let q = b.rotation(t, f);
            m.theta[4 * (t * joints + j)..4 * (t * joints + j) + 4]
                .copy_from_slice(&[q.w, q.x, q.y, q.z]);
        }
        let p = b.position(t, map[root]) - skeleton.positions[root];
        m.root[3 * t..3 * t + 3].copy_from_slice(&p.to_array());
    }
    Ok(m)
}

/// One animated property of a node, sampled at a time.
struct Track {
    times: Vec<f32>,
    values: Vec<[f32; 4]>,
    step: bool,
}

impl Track {
    fn sample(&self, t: f32, rotation: bool) -> [f32; 4] {
        let n = self.times.len();
        if n == 1 || t <= self.times[0] {
            return self.values[0];
        }
        if t >= self.times[n - 1] {
            return self.values[n - 1];
        }
        let i = self.times.partition_point(|&x| x <= t) - 1;
        if self.step {
            return self.values[i];
        }
        let f = (t - self.times[i]) / (self.times[i + 1] - self.times[i]).max(1e-12);
        let (a, b) = (self.values[i], self.values[i + 1]);
        if rotation {
            let q = Quat::from_array(a).slerp(Quat::from_array(b), f);
            q.to_array()
        } else {
            std::array::from_fn(|k| a[k] + f * (b[k] - a[k]))
        }
    }
}

fn import_gltf_motion(path: &Path, skeleton: &Skeleton, fps: f32) -> Result<Motion, RigError> {
    use gltf::animation::{Interpolation, Property};
    use gltf::json::validation::Checked;

    if !(fps.is_finite() && fps > 0.0) {
        return Err(bad(
            path,
            format!("the frame rate {fps} must be a positive number"),
        ));
    }
    let origin = path.display().to_string();
    let (gltf, buffers) = crate::gltf_io::load_checked(path)?;
    let doc = Doc {
        root: gltf.document.as_json(),
        buffers: &buffers,
        origin: &origin,
    };
    if doc.root.skins.is_empty() {
        return Err(doc.err("has no skin (no armature)".into()));
    }
    let parent = doc.parents()?;
    let nodes = doc.skin_joints(0)?;
    let names: Vec<String> = nodes
        .iter()
        .enumerate()
        .map(|(i, &n)| doc.node_name(n, format!("joint_{i}")))
        .collect();
    let mut seen = HashMap::new();
    for (i, n) in names.iter().enumerate() {
        if let Some(first) = seen.insert(n.as_str(), i) {
            return Err(doc.err(format!(
                "skins[0]: joints {first} and {i} are both named \"{n}\"; joints are matched by name"
            )));
        }
    }
    let map = match_names(path, skeleton, &skeleton.names, &names)?;
    let ibm = doc.inverse_bind_matrices(0, nodes.len())?;

    let Some(animation) = doc.root.animations.first() else {
        return Err(doc.err("has no animation".into()));
    };
    // (node, property) → track; property 0 translation, 1 rotation, 2 scale.
    let mut tracks: HashMap<(usize, u8), Track> = HashMap::new();
    let mut end = 0.0f32;
    for (c, channel) in animation.channels.iter().enumerate() {
        let at = format!("animations[0].channels[{c}]");
        let s = doc.index(
            &format!("{at}.sampler"),
            channel.sampler.value(),
            "samplers of animations[0]",
            animation.samplers.len(),
        )?;
        let node = doc.index(
            &format!("{at}.target.node"),
            channel.target.node.value(),
            "nodes",
            doc.root.nodes.len(),
        )?;
        let (kind, property, expect) = match channel.target.path {
            Checked::Valid(Property::Translation) => (0u8, "translation", Type::Vec3),
            Checked::Valid(Property::Rotation) => (1, "rotation", Type::Vec4),
            Checked::Valid(Property::Scale) => (2, "scale", Type::Vec3),
            // Morph target weights do not move joints.
            Checked::Valid(Property::MorphTargetWeights) => continue,
            Checked::Invalid => {
                return Err(doc.err(format!(
                    "{at}.target.path is not one of translation, rotation, scale, weights"
                )))
            }
        };
        let channel_label = format!("{at} ({} {property})", doc.node_label(node));
        let sampler = &animation.samplers[s];
        let interpolation = match sampler.interpolation {
            Checked::Valid(i) => i,
            Checked::Invalid => {
                return Err(doc.err(format!(
                    "animations[0].samplers[{s}].interpolation is not LINEAR, STEP or CUBICSPLINE"
                )))
            }
        };
        let input = doc.index(
            &format!("animations[0].samplers[{s}].input"),
            sampler.input.value(),
            "accessors",
            doc.root.accessors.len(),
        )?;
        let output = doc.index(
            &format!("animations[0].samplers[{s}].output"),
            sampler.output.value(),
            "accessors",
            doc.root.accessors.len(),
        )?;
        let times = doc.floats(
            input,
            &Expect {
                what: &format!(
                    "animations[0].samplers[{s}].input, the key times of {channel_label}"
                ),
                kind: Type::Scalar,
                normalized_ints: false,
            },
        )?;
        for (k, &t) in times.iter().enumerate() {
            if !(t.is_finite() && t >= 0.0) {
                return Err(doc.err(format!(
                    "{channel_label}: key time {k} is {t} s; expected a finite time ≥ 0"
                )));
            }
            if k > 0 && t <= times[k - 1] {
                return Err(doc.err(format!(
                    "{channel_label}: key time {k} ({t} s) is not after key time {} ({} s); key times must increase",
                    k - 1,
                    times[k - 1]
                )));
            }
        }
        let raw = doc.floats(
            output,
            &Expect {
                what: &format!("animations[0].samplers[{s}].output, the values of {channel_label}"),
                kind: expect,
                normalized_ints: kind == 1,
            },
        )?;
        let width = if kind == 1 { 4 } else { 3 };
        let per_key = if interpolation == Interpolation::CubicSpline {
            3
        } else {
            1
        };
        let elements = raw.len() / width;
        if elements != per_key * times.len() {
            return Err(doc.err(format!(
                "{channel_label}: animations[0].samplers[{s}] has {} key times and {elements} output values; {} expects {}",
                times.len(),
                match interpolation {
                    Interpolation::CubicSpline => "CUBICSPLINE (in-tangent, value, out-tangent per key)",
                    Interpolation::Step => "STEP",
                    Interpolation::Linear => "LINEAR",
                },
                per_key * times.len()
            )));
        }
        let mut values = Vec::with_capacity(times.len());
        for k in 0..times.len() {
            // CUBICSPLINE: keep the value of each (in-tangent, value, out-tangent).
            let e = per_key * k + per_key / 2;
            let v = &raw[e * width..e * width + width];
            let what = format!("{channel_label}: key {k} {property}");
            values.push(match kind {
                1 => doc.unit_quat([v[0], v[1], v[2], v[3]], &what)?.to_array(),
                0 => {
                    let t = Vec3::new(v[0], v[1], v[2]);
                    if !t.is_finite() || t.abs().max_element() > MAX_COORDINATE {
                        return Err(doc.err(format!(
                            "{what} {t} is not finite or beyond {}",
                            crate::limit!(MAX_COORDINATE)
                        )));
                    }
                    [v[0], v[1], v[2], 0.0]
                }
                _ => {
                    doc.check_scale(Vec3::new(v[0], v[1], v[2]), &what)?;
                    [v[0], v[1], v[2], 0.0]
                }
            });
        }
        end = end.max(*times.last().expect("count ≥ 1"));
        tracks.insert(
            (node, kind),
            Track {
                times,
                values,
                step: interpolation == Interpolation::Step,
            },
        );
    }
    let joints = skeleton.len();
    let frames_f = (end as f64 * fps as f64).round() + 1.0;
    if frames_f > MAX_FRAMES as f64 || frames_f * joints as f64 > MAX_FRAME_JOINTS as f64 {
        return Err(doc.err(format!(
            "animations[0] is {end} s long: {frames_f} frames at {fps} fps on {joints} joints, more than {} (or {})",
            crate::limit!(MAX_FRAMES),
            crate::limit!(MAX_FRAME_JOINTS)
        )));
    }
    let frames = frames_f as usize;

    // Rest transforms of every node on a joint's chain.
    let mut rest: Vec<Option<Trs>> = vec![None; doc.root.nodes.len()];
    for &n in &nodes {
        let mut at = Some(n);
        while let Some(i) = at {
            if rest[i].is_none() {
                rest[i] = Some(doc.rest(i)?);
            }
            at = parent[i];
        }
    }
    let rest_of = |i: usize| rest[i].expect("every node on a joint chain");
    let local_at = |node: usize, t: f32| -> Mat4 {
        let Trs {
            t: mut tr,
            r: mut rot,
            s: mut sc,
        } = rest_of(node);
        if let Some(k) = tracks.get(&(node, 0)) {
            let v = k.sample(t, false);
            tr = Vec3::new(v[0], v[1], v[2]);
        }
        if let Some(k) = tracks.get(&(node, 1)) {
            rot = Quat::from_array(k.sample(t, true)).normalize();
        }
        if let Some(k) = tracks.get(&(node, 2)) {
            let v = k.sample(t, false);
            sc = Vec3::new(v[0], v[1], v[2]);
        }
        Mat4::from_scale_rotation_translation(sc, rot, tr)
    };
    let world_at = |node: usize, t: Option<f32>| -> Mat4 {
        let mut m = Mat4::IDENTITY;
        let mut at = Some(node);
        while let Some(i) = at {
            let l = match t {
                Some(t) => local_at(i, t),
                None => rest_of(i).matrix(),
            };
            m = l * m;
            at = parent[i];
        }
        m
    };
    let ibm_of = |f: usize| match &ibm {
        Some(m) => m[f],
        None => world_at(nodes[f], None).inverse(),
    };

    let root = skeleton.parents.iter().position(|&p| p < 0).unwrap_or(0);
    let mut motion = Motion::rest(frames, joints);
    for frame in 0..frames {
        let t = frame as f32 / fps;
        let g: Vec<Mat4> = (0..joints)
            .map(|j| world_at(nodes[map[j]], Some(t)) * ibm_of(map[j]))
            .collect();
        for j in 0..joints {
            let relative = match skeleton.parents[j] {
                p if p >= 0 => g[p as usize].inverse() * g[j],
                _ => g[j],
            };
            let q = Quat::from_mat3(&Mat3::from_mat4(relative)).normalize();
            if !q.is_finite() {
                return Err(doc.err(format!(
                    "joint \"{}\" at frame {frame} ({t} s): its animated transform is singular or not finite",
                    skeleton.names[j]
                )));
            }
            let at = 4 * (frame * joints + j);
            motion.theta[at..at + 4].copy_from_slice(&[q.w, q.x, q.y, q.z]);
        }
        let jr = skeleton.positions[root];
        let t_o = g[root].transform_point3(jr) - jr;
        if !t_o.is_finite() || t_o.abs().max_element() > MAX_COORDINATE {
            return Err(doc.err(format!(
                "the root translation at frame {frame} ({t} s) is {t_o}, not finite or beyond {}",
                crate::limit!(MAX_COORDINATE)
            )));
        }
        motion.root[3 * frame..3 * frame + 3].copy_from_slice(&t_o.to_array());
    }
    Ok(motion)
}
