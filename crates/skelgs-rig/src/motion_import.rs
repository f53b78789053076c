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
use crate::motion::Motion;
use crate::skeleton::Skeleton;
use crate::RigError;

fn bad(path: &Path, message: String) -> RigError {
    RigError::Invalid {
        origin: path.display().to_string(),
        message,
    }
}

/// Every skeleton joint must be in the file; lists the misses on both sides.
fn match_names(
    path: &Path,
    skeleton: &Skeleton,
    file_names: &[String],
) -> Result<Vec<usize>, RigError> {
    let index: HashMap<&str, usize> = file_names
        .iter()
        .enumerate()
        .map(|(i, n)| (n.as_str(), i))
        .collect();
    let missing: Vec<&str> = skeleton
        .names
        .iter()
        .filter(|n| !index.contains_key(n.as_str()))
        .map(String::as_str)
        .collect();
    if !missing.is_empty() {
        let extra: Vec<&str> = file_names
            .iter()
            .filter(|n| !skeleton.names.contains(n))
            .map(String::as_str)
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
    Ok(skeleton.names.iter().map(|n| index[n.as_str()]).collect())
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
    let map = match_names(path, skeleton, &b.names)?;
    for (j, &f) in map.iter().enumerate() {
        let parent_ok = match (skeleton.parents[j], b.parents[f]) {
            (-1, _) => true,
            (p, q) => q >= 0 && b.names[q as usize] == skeleton.names[p as usize],
        };
        if !parent_ok {
            return Err(bad(
                path,
                format!(
                    "joint {}'s parent differs from the asset's",
                    skeleton.names[j]
                ),
            ));
        }
    }
    if b.frames() == 0 {
        return Err(bad(path, "has no frames".into()));
    }
    let joints = skeleton.len();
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
    let (gltf, buffers) = crate::gltf_io::load(path)?;
    let doc = &gltf.document;
    let skin = doc
        .skins()
        .next()
        .ok_or_else(|| bad(path, "has no skin (no armature)".into()))?;
    let nodes: Vec<gltf::Node> = skin.joints().collect();
    let names: Vec<String> = nodes
        .iter()
        .enumerate()
        .map(|(i, n)| {
            n.name()
                .map_or_else(|| format!("joint_{i}"), str::to_string)
        })
        .collect();
    let map = match_names(path, skeleton, &names)?;
    let reader = skin.reader(|b| buffers.get(b.index()).and_then(|d| d.as_deref()));
    let ibm: Option<Vec<Mat4>> = reader
        .read_inverse_bind_matrices()
        .map(|it| it.map(|m| Mat4::from_cols_array_2d(&m)).collect());

    let animation = doc
        .animations()
        .next()
        .ok_or_else(|| bad(path, "has no animation".into()))?;
    // (node, property) → track; property 0 translation, 1 rotation, 2 scale.
    let mut tracks: HashMap<(usize, u8), Track> = HashMap::new();
    let mut end = 0.0f32;
    for channel in animation.channels() {
        let r = channel.reader(|b| buffers.get(b.index()).and_then(|d| d.as_deref()));
        let Some(times) = r.read_inputs().map(|i| i.collect::<Vec<f32>>()) else {
            continue;
        };
        let step = channel.sampler().interpolation() == gltf::animation::Interpolation::Step;
        let cubic =
            channel.sampler().interpolation() == gltf::animation::Interpolation::CubicSpline;
        use gltf::animation::util::ReadOutputs;
        let (kind, mut values): (u8, Vec<[f32; 4]>) = match r.read_outputs() {
            Some(ReadOutputs::Translations(it)) => {
                (0, it.map(|v| [v[0], v[1], v[2], 0.0]).collect())
            }
            Some(ReadOutputs::Rotations(it)) => (1, it.into_f32().collect()),
            Some(ReadOutputs::Scales(it)) => (2, it.map(|v| [v[0], v[1], v[2], 0.0]).collect()),
            _ => continue,
        };
        if cubic {
            // Keep the value of each (in-tangent, value, out-tangent) triple.
            values = values.chunks(3).map(|c| c[1]).collect();
        }
        if values.len() != times.len() || times.is_empty() {
            return Err(bad(
                path,
                "an animation sampler's input and output counts differ".into(),
            ));
        }
        end = end.max(*times.last().expect("non-empty"));
        tracks.insert(
            (channel.target().node().index(), kind),
            Track {
                times,
                values,
                step,
            },
        );
    }
    let frames = (end * fps).round() as usize + 1;

    // Node parents and rest transforms.
    let count = doc.nodes().count();
    let mut parent = vec![usize::MAX; count];
    for node in doc.nodes() {
        for child in node.children() {
            parent[child.index()] = node.index();
        }
    }
    let rest: Vec<(Vec3, Quat, Vec3)> = doc
        .nodes()
        .map(|n| {
            let (t, r, s) = n.transform().decomposed();
            (Vec3::from(t), Quat::from_array(r), Vec3::from(s))
        })
        .collect();
    let local_at = |node: usize, t: f32| -> Mat4 {
        let (mut tr, mut rot, mut sc) = rest[node];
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
        let mut i = node;
        while i != usize::MAX {
            let l = match t {
                Some(t) => local_at(i, t),
                None => {
                    let (tr, rot, sc) = rest[i];
                    Mat4::from_scale_rotation_translation(sc, rot, tr)
                }
            };
            m = l * m;
            i = parent[i];
        }
        m
    };
    let ibm_of = |f: usize| match &ibm {
        Some(m) => m[f],
        None => world_at(nodes[f].index(), None).inverse(),
    };

    let joints = skeleton.len();
    let root = skeleton.parents.iter().position(|&p| p < 0).unwrap_or(0);
    let mut motion = Motion::rest(frames, joints);
    for frame in 0..frames {
        let t = frame as f32 / fps;
        let g: Vec<Mat4> = (0..joints)
            .map(|j| world_at(nodes[map[j]].index(), Some(t)) * ibm_of(map[j]))
            .collect();
        for j in 0..joints {
            let relative = match skeleton.parents[j] {
                p if p >= 0 => g[p as usize].inverse() * g[j],
                _ => g[j],
            };
            let q = Quat::from_mat3(&Mat3::from_mat4(relative)).normalize();
            let at = 4 * (frame * joints + j);
            motion.theta[at..at + 4].copy_from_slice(&[q.w, q.x, q.y, q.z]);
        }
        let jr = skeleton.positions[root];
        let t_o = g[root].transform_point3(jr) - jr;
        motion.root[3 * frame..3 * frame + 3].copy_from_slice(&t_o.to_array());
    }
    Ok(motion)
}
