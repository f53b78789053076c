//! Rigs in glTF 2.0: import the skin of a GLB/glTF (joint names, hierarchy, rest
//! positions in world space; this is how UniRig's output and Blender rigs arrive), and
//! write a skeleton as a skinned GLB (nodes + skin with inverse bind matrices).

use std::path::Path;

use glam::{Mat4, Vec3};
use serde_json::json;
use skelgs_core::io;

use crate::skeleton::Skeleton;
use crate::RigError;

/// Reads the first skin of a `.glb` or `.gltf` file (external `.bin` buffers are read
/// from beside it; base64 `data:` buffers are not supported).
pub fn import_gltf(path: &Path) -> Result<Skeleton, RigError> {
    let origin = path.display().to_string();
    let bad = |message: String| RigError::Invalid {
        origin: origin.clone(),
        message,
    };
    let (gltf, buffers) = load(path)?;
    let doc = &gltf.document;
    let mut skins = doc.skins();
    let skin = skins
        .next()
        .ok_or_else(|| bad("has no skin (no armature to import)".into()))?;
    if skins.next().is_some() {
        tracing::warn!("{origin}: several skins; importing the first");
    }

    // World transforms of every node, and parents.
    let n = doc.nodes().count();
    let mut parent = vec![usize::MAX; n];
    for node in doc.nodes() {
        for child in node.children() {
            parent[child.index()] = node.index();
        }
    }
    let local: Vec<Mat4> = doc
        .nodes()
        .map(|node| Mat4::from_cols_array_2d(&node.transform().matrix()))
        .collect();
    let world = |mut i: usize| {
        let mut m = Mat4::IDENTITY;
        while i != usize::MAX {
            m = local[i] * m;
            i = parent[i];
        }
        m
    };

    let joints: Vec<gltf::Node> = skin.joints().collect();
    if joints.is_empty() {
        return Err(bad("the skin has no joints".into()));
    }
    let reader = skin.reader(|b| buffers.get(b.index()).and_then(|d| d.as_deref()));
    let ibms: Option<Vec<Mat4>> = reader
        .read_inverse_bind_matrices()
        .map(|it| it.map(|m| Mat4::from_cols_array_2d(&m)).collect());
    if let Some(m) = &ibms {
        if m.len() != joints.len() {
            return Err(bad(format!(
                "the skin has {} joints but {} inverse bind matrices",
                joints.len(),
                m.len()
            )));
        }
    }
    let joint_of_node: std::collections::HashMap<usize, usize> = joints
        .iter()
        .enumerate()
        .map(|(j, node)| (node.index(), j))
        .collect();
    let mut names = Vec::new();
    let mut parents = Vec::new();
    let mut positions = Vec::new();
    for (j, node) in joints.iter().enumerate() {
        names.push(
            node.name()
                .map(str::to_string)
                .unwrap_or_else(|| format!("joint_{j}")),
        );
        let mut up = parent[node.index()];
        while up != usize::MAX && !joint_of_node.contains_key(&up) {
            up = parent[up];
        }
        parents.push(if up == usize::MAX {
            -1
        } else {
            joint_of_node[&up] as i32
        });
        let rest = match &ibms {
            Some(m) => m[j].inverse().transform_point3(Vec3::ZERO),
            None => world(node.index()).transform_point3(Vec3::ZERO),
        };
        positions.push(rest);
    }
    Skeleton::from_unordered(names, parents, positions, &origin)
}

/// Writes `skeleton` as a binary glTF: one node per joint (translation relative to its
/// parent), a skin whose inverse bind matrices put the bind pose at the rest positions.
pub fn write_skeleton_glb(skeleton: &Skeleton, path: &Path) -> Result<(), RigError> {
    let n = skeleton.len();
    let mut bin: Vec<u8> = Vec::with_capacity(64 * n);
    for p in &skeleton.positions {
        for v in Mat4::from_translation(-*p).to_cols_array() {
            bin.extend_from_slice(&v.to_le_bytes());
        }
    }
    let nodes: Vec<serde_json::Value> = (0..n)
        .map(|j| {
            let parent = skeleton.parents[j];
            let offset = if parent < 0 {
                skeleton.positions[j]
            } else {
                skeleton.positions[j] - skeleton.positions[parent as usize]
            };
            let children: Vec<usize> = skeleton.children(j).collect();
            let mut node = json!({"name": skeleton.names[j], "translation": offset.to_array()});
            if !children.is_empty() {
                node["children"] = json!(children);
            }
            node
        })
        .collect();
    let root = skeleton.parents.iter().position(|&p| p < 0).unwrap_or(0);
    let doc = json!({
        "asset": {"version": "2.0", "generator": "skelgs"},
        "scene": 0,
        "scenes": [{"nodes": [root]}],
        "nodes": nodes,
        "skins": [{"joints": (0..n).collect::<Vec<_>>(), "skeleton": root, "inverseBindMatrices": 0}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": n, "type": "MAT4"}],
        "bufferViews": [{"buffer": 0, "byteLength": bin.len()}],
        "buffers": [{"byteLength": bin.len()}],
    });
    io::write_atomic(
        path,
        &glb(&serde_json::to_vec(&doc).expect("serialisable"), &bin),
    )?;
    Ok(())
}

/// The data of each buffer of a glTF, by index.
pub type Buffers = Vec<Option<Vec<u8>>>;

/// Reads a `.glb` or `.gltf` and its buffers (external `.bin` files from beside it;
/// base64 `data:` buffers are refused).
pub fn load(path: &Path) -> Result<(gltf::Gltf, Buffers), RigError> {
    let bad = |message: String| RigError::Invalid {
        origin: path.display().to_string(),
        message,
    };
    let bytes = io::read_file(path)?;
    // Structure only: files may carry attributes of extensions the gltf crate's
    // validation does not know (KHR_gaussian_splatting's among them).
    let gltf = gltf::Gltf::from_slice_without_validation(&bytes)
        .map_err(|e| bad(format!("not a readable glTF: {e}")))?;
    let mut buffers = Vec::new();
    for buffer in gltf.document.buffers() {
        buffers.push(match buffer.source() {
            gltf::buffer::Source::Bin => gltf.blob.clone(),
            gltf::buffer::Source::Uri(uri) if uri.starts_with("data:") => {
                return Err(bad(
                    "base64 data: buffers are not supported; export a .glb instead".into(),
                ))
            }
            gltf::buffer::Source::Uri(uri) => {
                let file = path.parent().unwrap_or(Path::new(".")).join(uri);
                Some(io::read_file(&file)?)
            }
        });
    }
    Ok((gltf, buffers))
}

/// The GLB container: header, JSON chunk (space padded), BIN chunk (zero padded).
pub fn glb(json: &[u8], bin: &[u8]) -> Vec<u8> {
    let pad = |len: usize| (4 - len % 4) % 4;
    let json_len = json.len() + pad(json.len());
    let bin_len = bin.len() + pad(bin.len());
    let total = 12 + 8 + json_len + if bin.is_empty() { 0 } else { 8 + bin_len };
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(json_len as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(json);
    out.extend(std::iter::repeat_n(b' ', pad(json.len())));
    if !bin.is_empty() {
        out.extend_from_slice(&(bin_len as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(bin);
        out.extend(std::iter::repeat_n(0u8, pad(bin.len())));
    }
    out
}

/// Imports a rig by extension: `.glb`/`.gltf` skins, or the rig `.json` of
/// `docs/formats.md`.
pub fn import_rig(path: &Path) -> Result<Skeleton, RigError> {
    match path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .as_deref()
    {
        Some("glb") | Some("gltf") => import_gltf(path),
        Some("json") => Skeleton::load_json(path),
        _ => Err(RigError::Invalid {
            origin: path.display().to_string(),
            message: "unknown rig format: expected .glb, .gltf or a rig .json".into(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arm() -> Skeleton {
        Skeleton {
            names: vec![
                "root".into(),
                "spine".into(),
                "arm_l".into(),
                "arm_r".into(),
            ],
            parents: vec![-1, 0, 1, 1],
            positions: vec![
                Vec3::new(0.0, 0.1, 0.0),
                Vec3::new(0.0, 0.3, 0.05),
                Vec3::new(0.2, 0.3, 0.0),
                Vec3::new(-0.2, 0.32, 0.0),
            ],
        }
    }

    #[test]
    fn glb_round_trip() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("rig.glb");
        let s = arm();
        write_skeleton_glb(&s, &path).unwrap();
        let back = import_rig(&path).unwrap();
        assert_eq!(back.names, s.names);
        assert_eq!(back.parents, s.parents);
        for (a, b) in back.positions.iter().zip(&s.positions) {
            assert!((*a - *b).length() < 1e-6, "{a} vs {b}");
        }
        let json = tmp.path().join("rig.json");
        s.save_json(&json).unwrap();
        assert_eq!(import_rig(&json).unwrap(), s);
    }

    #[test]
    fn bad_files_are_named() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("broken.glb");
        std::fs::write(&path, b"glTF nonsense").unwrap();
        let e = import_rig(&path).unwrap_err().to_string();
        assert!(
            e.contains("broken.glb") && e.contains("not a readable glTF"),
            "{e}"
        );
        let none = tmp.path().join("plain.glb");
        std::fs::write(&none, glb(br#"{"asset":{"version":"2.0"}}"#, &[])).unwrap();
        let e = import_rig(&none).unwrap_err().to_string();
        assert!(e.contains("has no skin"), "{e}");
        let e = import_rig(&tmp.path().join("rig.fbx"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown rig format"), "{e}");
    }
}
