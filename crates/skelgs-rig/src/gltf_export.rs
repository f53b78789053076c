//! The asset as one binary glTF 2.0 file for Blender and other animation tools: the
//! armature (one node per joint, rest pose), its skin (inverse bind matrices), the motion
//! as an animation (a rotation key per joint per frame, root translation), a skinned
//! proxy mesh with vertex colours, and the Gaussians as a `KHR_gaussian_splatting` point
//! primitive, skinned too.
//!
//! Our world is glTF's (+Y up, front +Z), so no axis change is needed. A joint node's
//! local transform is `T(rest_j − rest_parent) · R_j` (the root: `T(rest_root + t_o) ·
//! R_root`), and its inverse bind matrix is `T(−rest_j)`, which reproduces our linear
//! blend skinning exactly.

use std::path::Path;

use glam::{Mat4, Vec3};
use serde_json::{json, Value};
use skelgs_core::gaussians::sigmoid;
use skelgs_core::{io, Gaussians};

use crate::gltf_io::glb;
use crate::motion::Motion;
use crate::skeleton::Skeleton;
use crate::skinning::SkinWeights;
use crate::surface::TriMesh;
use crate::RigError;

/// The name of the splat extension.
pub const KHR_GAUSSIAN_SPLATTING: &str = "KHR_gaussian_splatting";

/// What goes into the file.
pub struct Export<'a> {
    pub skeleton: &'a Skeleton,
    /// A baked motion and its frame rate.
    pub motion: Option<(&'a Motion, f32)>,
    /// The proxy mesh and its skinning weights.
    pub mesh: Option<(&'a TriMesh, &'a SkinWeights)>,
    /// The canonical Gaussians and, when they are skinned, their weights.
    pub gaussians: Option<(&'a Gaussians, Option<&'a SkinWeights>)>,
}

/// The binary buffer with its views and accessors.
#[derive(Default)]
struct Buffers {
    bin: Vec<u8>,
    views: Vec<Value>,
    accessors: Vec<Value>,
}

const FLOAT: u32 = 5126;
const UNSIGNED_SHORT: u32 = 5123;
const UNSIGNED_INT: u32 = 5125;
const ARRAY_BUFFER: u32 = 34962;
const ELEMENT_ARRAY_BUFFER: u32 = 34963;

impl Buffers {
    fn view(&mut self, bytes: &[u8], target: Option<u32>) -> usize {
        while !self.bin.len().is_multiple_of(4) {
            self.bin.push(0);
        }
        let mut v = json!({"buffer": 0, "byteOffset": self.bin.len(), "byteLength": bytes.len()});
        if let Some(t) = target {
            v["target"] = json!(t);
        }
        self.bin.extend_from_slice(bytes);
        self.views.push(v);
        self.views.len() - 1
    }

    /// Float data of `kind` (SCALAR, VEC3, …); `bounds` adds min/max (required for
    /// POSITION and animation inputs).
    fn floats(&mut self, data: &[f32], kind: &str, bounds: bool, target: Option<u32>) -> usize {
        let width = match kind {
            "SCALAR" => 1,
            "VEC2" => 2,
            "VEC3" => 3,
            "VEC4" => 4,
            "MAT4" => 16,
            _ => unreachable!("accessor type {kind}"),
        };
        let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        let view = self.view(&bytes, target);
        let mut a = json!({"bufferView": view, "componentType": FLOAT, "count": data.len() / width, "type": kind});
        if bounds && !data.is_empty() {
            let (mut lo, mut hi) = (vec![f32::INFINITY; width], vec![f32::NEG_INFINITY; width]);
            for row in data.chunks_exact(width) {
                for (c, v) in row.iter().enumerate() {
                    lo[c] = lo[c].min(*v);
                    hi[c] = hi[c].max(*v);
                }
            }
            a["min"] = json!(lo);
            a["max"] = json!(hi);
        }
        self.accessors.push(a);
        self.accessors.len() - 1
    }

    fn joints(&mut self, skin: &SkinWeights) -> (usize, usize) {
        // glTF wants exactly four influences: pad or keep the four largest.
        let n = skin.indices.len() / skin.k;
        let (mut idx, mut w) = (Vec::with_capacity(4 * n), Vec::with_capacity(4 * n));
        for i in 0..n {
            let mut pairs: Vec<(u32, f32)> = (0..skin.k)
                .map(|k| (skin.indices[i * skin.k + k], skin.weights[i * skin.k + k]))
                .collect();
            pairs.sort_by(|a, b| b.1.total_cmp(&a.1));
            pairs.resize(4, (0, 0.0));
            let sum: f32 = pairs.iter().map(|p| p.1).sum::<f32>().max(1e-12);
            for (j, v) in pairs {
                idx.push(j as u16);
                w.push(v / sum);
            }
        }
        let bytes: Vec<u8> = idx.iter().flat_map(|v| v.to_le_bytes()).collect();
        let view = self.view(&bytes, Some(ARRAY_BUFFER));
        self.accessors.push(json!({"bufferView": view, "componentType": UNSIGNED_SHORT, "count": n, "type": "VEC4"}));
        let joints = self.accessors.len() - 1;
        (joints, self.floats(&w, "VEC4", false, Some(ARRAY_BUFFER)))
    }
}

/// Writes the GLB.
pub fn write_glb(e: &Export, path: &Path) -> Result<(), RigError> {
    io::write_atomic(path, &to_glb(e)?)?;
    Ok(())
}

/// The GLB bytes.
pub fn to_glb(e: &Export) -> Result<Vec<u8>, RigError> {
    let sk = e.skeleton;
    let b = sk.len();
    if sk.len() > u16::MAX as usize {
        return Err(RigError::Invalid {
            origin: "glTF export".into(),
            message: format!("{b} joints do not fit glTF's 16-bit joint indices"),
        });
    }
    let mut buf = Buffers::default();
    let root = sk.parents.iter().position(|&p| p < 0).unwrap_or(0);

    // The armature: joint nodes 0..B in the skeleton's order.
    let offset = |j: usize| match sk.parents[j] {
        p if p >= 0 => sk.positions[j] - sk.positions[p as usize],
        _ => sk.positions[j],
    };
    let mut nodes: Vec<Value> = (0..b)
        .map(|j| {
            let mut node = json!({"name": sk.names[j], "translation": offset(j).to_array()});
            let children: Vec<usize> = sk.children(j).collect();
            if !children.is_empty() {
                node["children"] = json!(children);
            }
            node
        })
        .collect();
    let ibm: Vec<f32> = sk
        .positions
        .iter()
        .flat_map(|p| Mat4::from_translation(-*p).to_cols_array())
        .collect();
    let ibm = buf.floats(&ibm, "MAT4", false, None);
    let skins = json!([{"name": "armature", "joints": (0..b).collect::<Vec<_>>(), "skeleton": root, "inverseBindMatrices": ibm}]);
    let mut scene_nodes = vec![root];
    let mut meshes = Vec::new();
    let mut materials = Vec::new();
    let mut extensions_used: Vec<&str> = Vec::new();

    if let Some((mesh, weights)) = e.mesh {
        let positions: Vec<f32> = mesh.positions.iter().flat_map(|p| p.to_array()).collect();
        let mut attributes =
            json!({"POSITION": buf.floats(&positions, "VEC3", true, Some(ARRAY_BUFFER))});
        let normals = vertex_normals(mesh);
        attributes["NORMAL"] = json!(buf.floats(&normals, "VEC3", false, Some(ARRAY_BUFFER)));
        if mesh.colours.len() == mesh.positions.len() {
            let c: Vec<f32> = mesh.colours.iter().flat_map(|c| c.to_array()).collect();
            attributes["COLOR_0"] = json!(buf.floats(&c, "VEC3", false, Some(ARRAY_BUFFER)));
        }
        let (j, w) = buf.joints(weights);
        attributes["JOINTS_0"] = json!(j);
        attributes["WEIGHTS_0"] = json!(w);
        let idx: Vec<u8> = mesh
            .triangles
            .iter()
            .flatten()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let view = buf.view(&idx, Some(ELEMENT_ARRAY_BUFFER));
        buf.accessors.push(json!({"bufferView": view, "componentType": UNSIGNED_INT, "count": 3 * mesh.triangles.len(), "type": "SCALAR"}));
        let indices = buf.accessors.len() - 1;
        materials.push(json!({"name": "vertex colour", "pbrMetallicRoughness": {"baseColorFactor": [1, 1, 1, 1], "metallicFactor": 0, "roughnessFactor": 1}}));
        meshes.push(json!({"name": "proxy", "primitives": [{"attributes": attributes, "indices": indices, "material": 0, "mode": 4}]}));
        nodes.push(json!({"name": "proxy", "mesh": meshes.len() - 1, "skin": 0}));
        scene_nodes.push(nodes.len() - 1);
    }

    if let Some((g, weights)) = e.gaussians {
        let n = g.len();
        let positions = g.means.clone();
        let mut attributes =
            json!({"POSITION": buf.floats(&positions, "VEC3", true, Some(ARRAY_BUFFER))});
        let (mut rot, mut scale, mut opacity, mut colour) = (
            Vec::with_capacity(4 * n),
            Vec::with_capacity(3 * n),
            Vec::with_capacity(n),
            Vec::with_capacity(4 * n),
        );
        for i in 0..n {
            let q = g.rotation(i);
            rot.extend([q.x, q.y, q.z, q.w]);
            scale.extend(g.log_scales[3 * i..3 * i + 3].iter().map(|s| s.exp()));
            let a = sigmoid(g.opacity_logits[i]);
            opacity.push(a);
            let sh = g.sh_of(i);
            colour.extend(
                (0..3).map(|c| (sh[c] * skelgs_core::gaussians::SH_C0 + 0.5).clamp(0.0, 1.0)),
            );
            colour.push(a);
        }
        let ext = |name: &str| format!("{KHR_GAUSSIAN_SPLATTING}:{name}");
        attributes["COLOR_0"] = json!(buf.floats(&colour, "VEC4", false, Some(ARRAY_BUFFER)));
        attributes[ext("ROTATION")] = json!(buf.floats(&rot, "VEC4", false, Some(ARRAY_BUFFER)));
        attributes[ext("SCALE")] = json!(buf.floats(&scale, "VEC3", false, Some(ARRAY_BUFFER)));
        attributes[ext("OPACITY")] =
            json!(buf.floats(&opacity, "SCALAR", false, Some(ARRAY_BUFFER)));
        let k = g.sh_coeffs();
        for degree in 0..=g.sh_degree as usize {
            for m in 0..2 * degree + 1 {
                let coef = degree * degree + m;
                let values: Vec<f32> = (0..n)
                    .flat_map(|i| g.sh_of(i)[3 * coef..3 * coef + 3].to_vec())
                    .collect();
                debug_assert!(coef < k);
                attributes[ext(&format!("SH_DEGREE_{degree}_COEF_{m}"))] =
                    json!(buf.floats(&values, "VEC3", false, Some(ARRAY_BUFFER)));
            }
        }
        let mut node = json!({"name": "gaussians"});
        if let Some(w) = weights {
            let (j, wt) = buf.joints(w);
            attributes["JOINTS_0"] = json!(j);
            attributes["WEIGHTS_0"] = json!(wt);
            node["skin"] = json!(0);
        }
        meshes.push(json!({"name": "gaussians", "primitives": [{"attributes": attributes, "mode": 0,
            "extensions": {KHR_GAUSSIAN_SPLATTING: {"kernel": "ellipse", "colorSpace": "srgb_rec709_display"}}}]}));
        node["mesh"] = json!(meshes.len() - 1);
        nodes.push(node);
        scene_nodes.push(nodes.len() - 1);
        extensions_used.push(KHR_GAUSSIAN_SPLATTING);
    }

    let mut doc = json!({
        "asset": {"version": "2.0", "generator": "skelgs"},
        "scene": 0,
        "scenes": [{"name": "skelgs", "nodes": scene_nodes}],
        "nodes": nodes,
        "skins": skins,
    });
    if let Some((motion, fps)) = e.motion {
        if motion.joints() != b {
            return Err(RigError::Invalid {
                origin: "glTF export".into(),
                message: format!(
                    "the motion has {} joints, the skeleton {b}",
                    motion.joints()
                ),
            });
        }
        let times: Vec<f32> = (0..motion.frames).map(|t| t as f32 / fps).collect();
        let input = buf.floats(&times, "SCALAR", true, None);
        let (mut samplers, mut channels) = (Vec::new(), Vec::new());
        for j in 0..b {
            let q: Vec<f32> = (0..motion.frames)
                .flat_map(|t| {
                    let q = motion.rotation(t, j);
                    [q.x, q.y, q.z, q.w]
                })
                .collect();
            samplers.push(json!({"input": input, "output": buf.floats(&q, "VEC4", false, None), "interpolation": "LINEAR"}));
            channels.push(
                json!({"sampler": samplers.len() - 1, "target": {"node": j, "path": "rotation"}}),
            );
        }
        let t: Vec<f32> = (0..motion.frames)
            .flat_map(|f| (sk.positions[root] + motion.root_translation(f)).to_array())
            .collect();
        samplers.push(json!({"input": input, "output": buf.floats(&t, "VEC3", false, None), "interpolation": "LINEAR"}));
        channels.push(
            json!({"sampler": samplers.len() - 1, "target": {"node": root, "path": "translation"}}),
        );
        doc["animations"] = json!([{"name": "motion", "samplers": samplers, "channels": channels}]);
    }
    if !meshes.is_empty() {
        doc["meshes"] = json!(meshes);
    }
    if !materials.is_empty() {
        doc["materials"] = json!(materials);
    }
    if !extensions_used.is_empty() {
        doc["extensionsUsed"] = json!(extensions_used);
    }
    while !buf.bin.len().is_multiple_of(4) {
        buf.bin.push(0);
    }
    doc["accessors"] = json!(buf.accessors);
    doc["bufferViews"] = json!(buf.views);
    doc["buffers"] = json!([{"byteLength": buf.bin.len()}]);
    Ok(glb(
        &serde_json::to_vec(&doc).expect("serialisable"),
        &buf.bin,
    ))
}

/// Area-weighted vertex normals.
fn vertex_normals(mesh: &TriMesh) -> Vec<f32> {
    let mut n = vec![Vec3::ZERO; mesh.positions.len()];
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| mesh.positions[i as usize]);
        let face = (b - a).cross(c - a);
        for &i in t {
            n[i as usize] += face;
        }
    }
    n.iter()
        .flat_map(|v| v.normalize_or(Vec3::Y).to_array())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::angle_between;
    use crate::motion_import::import_motion;
    use glam::{EulerRot, Quat};

    fn motion() -> Motion {
        let mut m = Motion::rest(5, 4);
        for t in 0..5 {
            let a = 0.2 * t as f32;
            m.set_rotation(
                1,
                t..=t,
                Quat::from_euler(EulerRot::XYZ, a, -0.5 * a, 0.1),
                0,
            )
            .unwrap();
            m.set_rotation(3, t..=t, Quat::from_rotation_z(-a), 0)
                .unwrap();
            m.set_root_translation(t..=t, Vec3::new(0.02 * t as f32, 0.0, -0.01), 0)
                .unwrap();
        }
        m
    }

    #[test]
    fn the_glb_reads_back_and_its_motion_comes_back() {
        let sk = crate::bvh::tests::four_joints();
        let m = motion();
        let mut g = Gaussians::new(1);
        for i in 0..3 {
            g.push(
                Vec3::new(0.0, 0.1 * i as f32, 0.0),
                [1.0, 0.0, 0.0, 0.0],
                Vec3::splat(-3.0),
                0.5,
                &[0.1; 12],
            );
        }
        let w = SkinWeights {
            k: 2,
            indices: vec![0, 1, 1, 2, 2, 3],
            weights: vec![0.5, 0.5, 0.75, 0.25, 1.0, 0.0],
        };
        let mesh = TriMesh {
            positions: vec![Vec3::ZERO, Vec3::X * 0.1, Vec3::Y * 0.1],
            triangles: vec![[0, 1, 2]],
            colours: vec![Vec3::ONE; 3],
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.glb");
        let export = Export {
            skeleton: &sk,
            motion: Some((&m, 16.0)),
            mesh: Some((&mesh, &w)),
            gaussians: Some((&g, Some(&w))),
        };
        write_glb(&export, &path).unwrap();

        // Valid glTF. The gltf crate does not know the extension's attribute semantics
        // (`KHR_gaussian_splatting:…`), so without the splats the file passes its full
        // validation, and with them it is read structurally.
        let plain = dir.path().join("plain.glb");
        write_glb(
            &Export {
                gaussians: None,
                ..export
            },
            &plain,
        )
        .unwrap();
        gltf::Gltf::open(&plain).unwrap();
        let gltf =
            gltf::Gltf::from_slice_without_validation(&std::fs::read(&path).unwrap()).unwrap();
        let doc = &gltf.document;
        assert_eq!(doc.skins().next().unwrap().joints().count(), 4);
        assert_eq!(doc.animations().next().unwrap().channels().count(), 5);
        assert_eq!(doc.meshes().count(), 2);
        let splats = doc.meshes().nth(1).unwrap().primitives().next().unwrap();
        assert_eq!(splats.mode(), gltf::mesh::Mode::Points);
        assert!(doc.extensions_used().any(|e| e == KHR_GAUSSIAN_SPLATTING));
        let mut names = crate::gltf_io::import_gltf(&path).unwrap().names;
        names.sort();
        let mut expected = sk.names.clone();
        expected.sort();
        assert_eq!(names, expected);

        // The animation, read back onto the skeleton, is the motion.
        let back = import_motion(&path, &sk, 16.0).unwrap();
        assert_eq!(back.frames, 5);
        for t in 0..5 {
            for j in 0..4 {
                let angle =
                    angle_between(back.rotation(t, j).as_dquat(), m.rotation(t, j).as_dquat());
                assert!(angle < 1e-5, "frame {t} joint {j}: {angle}");
            }
            assert!((back.root_translation(t) - m.root_translation(t)).length() < 1e-5);
        }
        // A skeleton with a joint the file lacks is refused by name.
        let mut other = sk.clone();
        other.names[2] = "neck".into();
        let e = import_motion(&path, &other, 16.0).unwrap_err().to_string();
        assert!(e.contains("neck") && e.contains("head"), "{e}");
    }

    #[test]
    fn bvh_motion_comes_back_through_the_importer() {
        let sk = crate::bvh::tests::four_joints();
        let m = motion();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.bvh");
        crate::bvh::write(&sk, &m, 16.0, &path).unwrap();
        let back = import_motion(&path, &sk, 16.0).unwrap();
        for t in 0..5 {
            for j in 0..4 {
                let angle =
                    angle_between(back.rotation(t, j).as_dquat(), m.rotation(t, j).as_dquat());
                assert!(angle < 1e-6, "frame {t} joint {j}: {angle}");
            }
            assert!((back.root_translation(t) - m.root_translation(t)).length() < 1e-5);
        }
    }
}
