//! Rigs in glTF 2.0: import the skin of a GLB/glTF (joint names, hierarchy, rest
//! positions in world space; this is how UniRig's output and Blender rigs arrive), and
//! write a skeleton as a skinned GLB (nodes + skin with inverse bind matrices).

use std::path::Path;

use glam::{Mat4, Vec3};
use serde_json::json;
use skelgs_core::io;

use crate::gltf_read::Doc;
use crate::limits::{MAX_BUFFER_BYTES, MAX_COORDINATE};
use crate::skeleton::Skeleton;
use crate::RigError;

/// Reads the first skin of a `.glb` or `.gltf` file (external `.bin` buffers are read
/// from beside it; base64 `data:` buffers are not supported). Every index, accessor and
/// transform used is checked first (`gltf_read`), so a broken file is a named error.
pub fn import_gltf(path: &Path) -> Result<Skeleton, RigError> {
    let origin = path.display().to_string();
    let (gltf, buffers) = load_checked(path)?;
    let doc = Doc {
        root: gltf.document.as_json(),
        buffers: &buffers,
        origin: &origin,
    };
    if doc.root.skins.is_empty() {
        return Err(doc.err("has no skin (no armature to import)".into()));
    }
    if doc.root.skins.len() > 1 {
        tracing::warn!("{origin}: several skins; importing the first");
    }
    let parent = doc.parents()?;
    let joints = doc.skin_joints(0)?;
    let ibms = doc.inverse_bind_matrices(0, joints.len())?;
    // World transforms (only needed without inverse bind matrices); every node on a
    // joint's chain must have a usable rest transform.
    let world = |mut i: usize| -> Result<Mat4, RigError> {
        let mut m = Mat4::IDENTITY;
        loop {
            m = doc.rest(i)?.matrix() * m;
            match parent[i] {
                Some(p) => i = p,
                None => return Ok(m),
            }
        }
    };
    let joint_of_node: std::collections::HashMap<usize, usize> = joints
        .iter()
        .enumerate()
        .map(|(j, &node)| (node, j))
        .collect();
    let mut names = Vec::new();
    let mut parents = Vec::new();
    let mut positions = Vec::new();
    for (j, &node) in joints.iter().enumerate() {
        names.push(doc.node_name(node, format!("joint_{j}")));
        let mut up = parent[node];
        while let Some(u) = up {
            if joint_of_node.contains_key(&u) {
                break;
            }
            up = parent[u];
        }
        parents.push(up.map_or(-1, |u| joint_of_node[&u] as i32));
        let rest = match &ibms {
            Some(m) => m[j].inverse().transform_point3(Vec3::ZERO),
            None => world(node)?.transform_point3(Vec3::ZERO),
        };
        if !rest.is_finite() || rest.abs().max_element() > MAX_COORDINATE {
            return Err(doc.err(format!(
                "joint {j} ({}) has its rest position at {rest}, not finite or beyond {}",
                doc.node_label(node),
                crate::limit!(MAX_COORDINATE)
            )));
        }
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
/// base64 `data:` buffers are refused). Every buffer is present and at least its
/// declared `byteLength`.
pub fn load(path: &Path) -> Result<(gltf::Gltf, Buffers), RigError> {
    let (gltf, buffers) = load_checked(path)?;
    Ok((gltf, buffers.into_iter().map(Some).collect()))
}

/// [`load`] with each buffer cut to its declared `byteLength`.
pub(crate) fn load_checked(path: &Path) -> Result<(gltf::Gltf, Vec<Vec<u8>>), RigError> {
    let bad = |message: String| RigError::Invalid {
        origin: path.display().to_string(),
        message,
    };
    let bytes = crate::read_limited(path, MAX_BUFFER_BYTES, "MAX_BUFFER_BYTES")?;
    let (json, blob) = if bytes.starts_with(b"glTF") {
        glb_chunks(&bytes).map_err(|e| bad(format!("not a readable glTF: {e}")))?
    } else {
        (&bytes[..], None)
    };
    // Structure only: files may carry attributes of extensions the gltf crate's
    // validation does not know (KHR_gaussian_splatting's among them); what the
    // importers use is checked by `gltf_read`.
    let root =
        gltf::json::Root::from_slice(json).map_err(|e| bad(format!("not a readable glTF: {e}")))?;
    let gltf = gltf::Gltf {
        document: gltf::Document::from_json_without_validation(root),
        blob: blob.map(<[u8]>::to_vec),
    };
    let mut buffers = Vec::new();
    for (b, buffer) in gltf.document.as_json().buffers.iter().enumerate() {
        let declared = buffer.byte_length.0;
        let mut data = match buffer.uri.as_deref() {
            None => gltf.blob.clone().ok_or_else(|| {
                bad(format!(
                    "buffers[{b}] has no uri, so it is the GLB's BIN chunk, but the file has none"
                ))
            })?,
            Some(uri) if uri.starts_with("data:") => {
                return Err(bad(format!(
                "buffers[{b}].uri: base64 data: buffers are not supported; export a .glb instead"
            )))
            }
            Some(uri) if uri.contains("://") || Path::new(uri).is_absolute() => {
                return Err(bad(format!(
                    "buffers[{b}].uri \"{uri}\": expected a file name relative to the glTF"
                )))
            }
            Some(uri) => {
                let file = path.parent().unwrap_or(Path::new(".")).join(uri);
                crate::read_limited(&file, MAX_BUFFER_BYTES, "MAX_BUFFER_BYTES")
                    .map_err(|e| bad(format!("buffers[{b}].uri \"{uri}\": {e}")))?
            }
        };
        if (data.len() as u64) < declared {
            return Err(bad(format!(
                "buffers[{b}].byteLength is {declared}, but its data has only {} bytes",
                data.len()
            )));
        }
        data.truncate(declared as usize);
        buffers.push(data);
    }
    Ok((gltf, buffers))
}

/// The JSON and BIN chunks of a GLB container (glTF 2.0, "Binary glTF Layout"). The
/// header's length must be the file's and the first chunk JSON; one chunk may be BIN;
/// chunks of other types are skipped, as the spec asks of readers (extensions may add
/// them). The `gltf` crate's reader refuses those, so the container is read here.
fn glb_chunks(bytes: &[u8]) -> Result<(&[u8], Option<&[u8]>), String> {
    let word = |at: usize| u32::from_le_bytes(bytes[at..at + 4].try_into().expect("4 bytes"));
    let kind_name = |kind: &[u8]| match kind {
        b"BIN\0" => "BIN".to_string(),
        _ => format!("\"{}\"", kind.escape_ascii()),
    };
    if bytes.len() < 12 {
        return Err(format!(
            "a GLB of {} bytes, fewer than the 12 of its header",
            bytes.len()
        ));
    }
    let version = word(4);
    if version != 2 {
        return Err(format!(
            "GLB version {version}; only version 2 (glTF 2.0) is read"
        ));
    }
    let declared = word(8);
    if declared as usize != bytes.len() {
        return Err(format!(
            "the GLB header says the file has {declared} bytes, but it has {}",
            bytes.len()
        ));
    }
    let (mut json, mut bin) = (None, None);
    let (mut at, mut k) = (12, 0);
    while at < bytes.len() {
        if bytes.len() - at < 8 {
            return Err(format!(
                "GLB chunk {k} at byte {at}: its 8-byte header runs past the end of the file ({} bytes)",
                bytes.len()
            ));
        }
        let len = word(at) as usize;
        let kind = &bytes[at + 4..at + 8];
        let start = at + 8;
        let Some(end) = start.checked_add(len).filter(|&e| e <= bytes.len()) else {
            return Err(format!(
                "GLB chunk {k} ({}) at byte {at} is {len} bytes long, which runs past the end of the file ({} bytes)",
                kind_name(kind),
                bytes.len()
            ));
        };
        let data = &bytes[start..end];
        match kind {
            b"JSON" if k == 0 => json = Some(data),
            _ if k == 0 => {
                return Err(format!(
                    "GLB chunk 0 is of type {}; the first chunk must be JSON",
                    kind_name(kind)
                ))
            }
            b"JSON" => return Err(format!("GLB chunk {k} is a second JSON chunk")),
            b"BIN\0" if bin.is_some() => {
                return Err(format!(
                    "GLB chunk {k} is a second BIN chunk; a GLB has at most one"
                ))
            }
            b"BIN\0" => bin = Some(data),
            _ => tracing::debug!(
                "skipping GLB chunk {k} of unknown type {} ({len} bytes)",
                kind_name(kind)
            ),
        }
        at = end;
        k += 1;
    }
    match json {
        Some(json) => Ok((json, bin)),
        None => Err("a GLB without chunks: the JSON chunk is missing".into()),
    }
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
