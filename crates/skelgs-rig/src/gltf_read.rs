//! Checked reading of a parsed glTF (`gltf::json::Root`): every index, accessor and
//! transform the rig and motion importers use is validated here, with an error naming
//! the file, the element (`skins[0].inverseBindMatrices`, `animations[0].channels[3]`),
//! the field and what was expected. Nothing here goes through the `gltf` crate's
//! wrappers, which unwrap indices and slice buffers unchecked.

use gj::accessor::{ComponentType, Type};
use glam::{Mat4, Quat, Vec3};
use gltf::json as gj;

use crate::limits::{MAX_COORDINATE, MAX_JOINTS, MIN_DETERMINANT};
use crate::RigError;

/// A parsed glTF with its buffers' bytes (each at least its declared `byteLength`).
pub(crate) struct Doc<'a> {
    pub root: &'a gj::Root,
    pub buffers: &'a [Vec<u8>],
    pub origin: &'a str,
}

/// A node's rest transform, decomposed.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Trs {
    pub t: Vec3,
    pub r: Quat,
    pub s: Vec3,
}

impl Trs {
    pub fn matrix(&self) -> Mat4 {
        Mat4::from_scale_rotation_translation(self.s, self.r, self.t)
    }
}

fn type_name(t: Type) -> &'static str {
    match t {
        Type::Scalar => "SCALAR",
        Type::Vec2 => "VEC2",
        Type::Vec3 => "VEC3",
        Type::Vec4 => "VEC4",
        Type::Mat2 => "MAT2",
        Type::Mat3 => "MAT3",
        Type::Mat4 => "MAT4",
    }
}

fn components(t: Type) -> usize {
    match t {
        Type::Scalar => 1,
        Type::Vec2 => 2,
        Type::Vec3 => 3,
        Type::Vec4 | Type::Mat2 => 4,
        Type::Mat3 => 9,
        Type::Mat4 => 16,
    }
}

fn component_name(c: ComponentType) -> &'static str {
    match c {
        ComponentType::I8 => "BYTE",
        ComponentType::U8 => "UNSIGNED_BYTE",
        ComponentType::I16 => "SHORT",
        ComponentType::U16 => "UNSIGNED_SHORT",
        ComponentType::U32 => "UNSIGNED_INT",
        ComponentType::F32 => "FLOAT",
    }
}

fn component_size(c: ComponentType) -> usize {
    match c {
        ComponentType::I8 | ComponentType::U8 => 1,
        ComponentType::I16 | ComponentType::U16 => 2,
        ComponentType::U32 | ComponentType::F32 => 4,
    }
}

/// What an accessor must hold.
pub(crate) struct Expect<'e> {
    /// What it is for, in errors ("skins[0].inverseBindMatrices").
    pub what: &'e str,
    pub kind: Type,
    /// Normalised BYTE/UNSIGNED_BYTE/SHORT/UNSIGNED_SHORT are allowed besides FLOAT.
    pub normalized_ints: bool,
}

impl<'a> Doc<'a> {
    pub fn err(&self, message: String) -> RigError {
        RigError::Invalid {
            origin: self.origin.to_string(),
            message,
        }
    }

    /// `index` of `field` must be one of the `len` elements of `array`.
    pub fn index(
        &self,
        field: &str,
        index: usize,
        array: &str,
        len: usize,
    ) -> Result<usize, RigError> {
        if index < len {
            Ok(index)
        } else {
            Err(self.err(format!(
                "{field} is {index}, but {}",
                match len {
                    0 => format!("the file has no {array}"),
                    1 => format!("the file has one {array} element (index 0)"),
                    n => format!("the file's {array} are 0..={}", n - 1),
                }
            )))
        }
    }

    pub fn node_name(&self, node: usize, fallback: String) -> String {
        self.root.nodes[node].name.clone().unwrap_or(fallback)
    }

    /// A node in errors: `nodes[3] ("arm")`.
    pub fn node_label(&self, node: usize) -> String {
        match &self.root.nodes[node].name {
            Some(n) => format!("nodes[{node}] (\"{n}\")"),
            None => format!("nodes[{node}]"),
        }
    }

    /// The parent of every node: children must exist, no node may have two parents
    /// (or be listed twice), and there is no cycle.
    pub fn parents(&self) -> Result<Vec<Option<usize>>, RigError> {
        let n = self.root.nodes.len();
        let mut parent: Vec<Option<usize>> = vec![None; n];
        for (i, node) in self.root.nodes.iter().enumerate() {
            for (k, child) in node.children.iter().flatten().enumerate() {
                let c = self.index(
                    &format!("nodes[{i}].children[{k}]"),
                    child.value(),
                    "nodes",
                    n,
                )?;
                if c == i {
                    return Err(self.err(format!(
                        "nodes[{i}].children[{k}]: {} is its own child",
                        self.node_label(i)
                    )));
                }
                if let Some(p) = parent[c] {
                    return Err(self.err(format!(
                        "nodes[{i}].children[{k}]: {} is already a child of nodes[{p}]; a node has at most one parent",
                        self.node_label(c)
                    )));
                }
                parent[c] = Some(i);
            }
        }
        for start in 0..n {
            let (mut at, mut steps) = (start, 0);
            while let Some(p) = parent[at] {
                at = p;
                steps += 1;
                if steps > n {
                    return Err(self.err(format!(
                        "nodes: the parents of {} form a cycle (nodes[].children)",
                        self.node_label(start)
                    )));
                }
            }
        }
        Ok(parent)
    }

    /// The rest transform of `node`: finite, a non-zero rotation, a scale with no zero
    /// component, or an invertible matrix; coordinates within `MAX_COORDINATE`.
    pub fn rest(&self, node: usize) -> Result<Trs, RigError> {
        let n = &self.root.nodes[node];
        let label = || self.node_label(node);
        if let Some(m) = n.matrix {
            if let Some(v) = m.iter().find(|v| !v.is_finite()) {
                return Err(self.err(format!("{}.matrix has a non-finite value {v}", label())));
            }
            let mat = Mat4::from_cols_array(&m);
            let det = mat.determinant();
            if !(det.abs() >= MIN_DETERMINANT) {
                return Err(self.err(format!(
                    "{}.matrix is singular (determinant {det}, expected |det| ≥ MIN_DETERMINANT = {MIN_DETERMINANT}); a zero scale has no inverse",
                    label()
                )));
            }
            let (s, r, t) = mat.to_scale_rotation_translation();
            if t.abs().max_element() > MAX_COORDINATE {
                return Err(self.err(format!(
                    "{}.matrix translates by {t}, beyond {}",
                    label(),
                    crate::limit!(MAX_COORDINATE)
                )));
            }
            if !(s.is_finite() && r.is_finite()) {
                return Err(self.err(format!(
                    "{}.matrix does not decompose into scale, rotation, translation",
                    label()
                )));
            }
            return Ok(Trs { t, r, s });
        }
        let t = Vec3::from(n.translation.unwrap_or([0.0; 3]));
        if !t.is_finite() || t.abs().max_element() > MAX_COORDINATE {
            return Err(self.err(format!(
                "{}.translation {t} is not finite or beyond {}",
                label(),
                crate::limit!(MAX_COORDINATE)
            )));
        }
        let r = match &n.rotation {
            Some(q) => self.unit_quat(q.0, &format!("{}.rotation", label()))?,
            None => Quat::IDENTITY,
        };
        let s = Vec3::from(n.scale.unwrap_or([1.0; 3]));
        self.check_scale(s, &format!("{}.scale", label()))?;
        Ok(Trs { t, r, s })
    }

    /// `[x, y, z, w]` as a unit quaternion; NaN, infinite and zero are refused.
    pub fn unit_quat(&self, q: [f32; 4], what: &str) -> Result<Quat, RigError> {
        let len = q
            .iter()
            .map(|&v| (v as f64) * (v as f64))
            .sum::<f64>()
            .sqrt();
        if !len.is_finite() || len < 1e-6 {
            let shown: Vec<String> = q.iter().map(f32::to_string).collect();
            return Err(self.err(format!(
                "{what} {} is not a rotation (expected a finite, non-zero quaternion x, y, z, w)",
                shown.join(", ")
            )));
        }
        Ok(Quat::from_array(q.map(|v| (v as f64 / len) as f32)))
    }

    pub fn check_scale(&self, s: Vec3, what: &str) -> Result<(), RigError> {
        if !s.is_finite() || s.abs().min_element() < 1e-6 || s.abs().max_element() > MAX_COORDINATE
        {
            return Err(self.err(format!(
                "{what} {s} is not a usable scale (expected finite components with 1e-6 ≤ |s| ≤ {}; a zero scale has no inverse)",
                crate::limit!(MAX_COORDINATE)
            )));
        }
        Ok(())
    }

    /// The joints of `skins[skin]`: existing nodes, each once, at least one, at most
    /// `MAX_JOINTS`.
    pub fn skin_joints(&self, skin: usize) -> Result<Vec<usize>, RigError> {
        let s = &self.root.skins[skin];
        if s.joints.is_empty() {
            return Err(self.err(format!(
                "skins[{skin}].joints is empty: the skin has no joints"
            )));
        }
        if s.joints.len() > MAX_JOINTS {
            return Err(self.err(format!(
                "skins[{skin}].joints lists {} joints, more than {}",
                s.joints.len(),
                crate::limit!(MAX_JOINTS)
            )));
        }
        let mut seen = std::collections::HashMap::new();
        let mut out = Vec::with_capacity(s.joints.len());
        for (k, j) in s.joints.iter().enumerate() {
            let node = self.index(
                &format!("skins[{skin}].joints[{k}]"),
                j.value(),
                "nodes",
                self.root.nodes.len(),
            )?;
            if let Some(first) = seen.insert(node, k) {
                return Err(self.err(format!(
                    "skins[{skin}].joints[{k}]: {} is already joint {first}; each joint is listed once",
                    self.node_label(node)
                )));
            }
            out.push(node);
        }
        if let Some(root) = &s.skeleton {
            self.index(
                &format!("skins[{skin}].skeleton"),
                root.value(),
                "nodes",
                self.root.nodes.len(),
            )?;
        }
        Ok(out)
    }

    /// The inverse bind matrices of `skins[skin]` (None when the skin has none): one
    /// finite, invertible MAT4 of FLOAT per joint.
    pub fn inverse_bind_matrices(
        &self,
        skin: usize,
        joints: usize,
    ) -> Result<Option<Vec<Mat4>>, RigError> {
        let Some(index) = &self.root.skins[skin].inverse_bind_matrices else {
            return Ok(None);
        };
        let what = format!("skins[{skin}].inverseBindMatrices");
        let a = self.index(&what, index.value(), "accessors", self.root.accessors.len())?;
        let values = self.floats(
            a,
            &Expect {
                what: &what,
                kind: Type::Mat4,
                normalized_ints: false,
            },
        )?;
        let count = values.len() / 16;
        if count != joints {
            return Err(self.err(format!(
                "{what} (accessors[{a}]) has {count} matrices; the skin has {joints} joints, one matrix each"
            )));
        }
        let mut out = Vec::with_capacity(count);
        for (j, m) in values.chunks_exact(16).enumerate() {
            let mat = Mat4::from_cols_slice(m);
            if let Some(v) = m.iter().find(|v| !v.is_finite()) {
                return Err(self.err(format!("{what}: matrix {j} has a non-finite value {v}")));
            }
            let det = mat.determinant();
            if !(det.abs() >= MIN_DETERMINANT) || !mat.inverse().is_finite() {
                return Err(self.err(format!(
                    "{what}: matrix {j} is singular (determinant {det}, expected |det| ≥ MIN_DETERMINANT = {MIN_DETERMINANT})"
                )));
            }
            out.push(mat);
        }
        Ok(Some(out))
    }

    /// The values of `accessors[index]` as f32, `count × components` of them, after
    /// checking its type, component type, count, buffer view, buffer, offsets and
    /// stride against the buffer's actual length.
    pub fn floats(&self, index: usize, expect: &Expect) -> Result<Vec<f32>, RigError> {
        let at = format!("accessors[{index}] ({})", expect.what);
        let a = &self.root.accessors[index];
        let kind = match a.type_ {
            gj::validation::Checked::Valid(t) => t,
            gj::validation::Checked::Invalid => {
                return Err(self.err(format!(
                    "{at}.type is not a glTF accessor type; expected {}",
                    type_name(expect.kind)
                )))
            }
        };
        if kind != expect.kind {
            return Err(self.err(format!(
                "{at}.type is {}; expected {}",
                type_name(kind),
                type_name(expect.kind)
            )));
        }
        let component = match a.component_type {
            gj::validation::Checked::Valid(gj::accessor::GenericComponentType(c)) => c,
            gj::validation::Checked::Invalid => {
                return Err(self.err(format!(
                    "{at}.componentType is not a glTF component type; expected FLOAT (5126)"
                )))
            }
        };
        let allowed = component == ComponentType::F32
            || (expect.normalized_ints && a.normalized && component != ComponentType::U32);
        if !allowed {
            return Err(self.err(format!(
                "{at}.componentType is {}{}; expected FLOAT{}",
                component_name(component),
                if a.normalized { " (normalized)" } else { "" },
                if expect.normalized_ints {
                    " or a normalized BYTE, UNSIGNED_BYTE, SHORT or UNSIGNED_SHORT"
                } else {
                    ""
                }
            )));
        }
        if a.sparse.is_some() {
            return Err(self.err(format!(
                "{at}.sparse: sparse accessors are not supported here"
            )));
        }
        let count = a.count.0;
        if count == 0 {
            return Err(self.err(format!("{at}.count is 0; expected at least one element")));
        }
        let Some(view_index) = &a.buffer_view else {
            return Err(self.err(format!(
                "{at} has no bufferView (its data would be all zeros)"
            )));
        };
        let v = self.index(
            &format!("{at}.bufferView"),
            view_index.value(),
            "bufferViews",
            self.root.buffer_views.len(),
        )?;
        let view = &self.root.buffer_views[v];
        let b = self.index(
            &format!("bufferViews[{v}].buffer"),
            view.buffer.value(),
            "buffers",
            self.root.buffers.len(),
        )?;
        let data = &self.buffers[b];
        let view_offset = view.byte_offset.map_or(0, |o| o.0);
        let view_len = view.byte_length.0;
        let view_end = view_offset.checked_add(view_len);
        if view_end.is_none_or(|e| e > data.len() as u64) {
            return Err(self.err(format!(
                "bufferViews[{v}] (byteOffset {view_offset}, byteLength {view_len}) runs past the end of buffers[{b}] ({} bytes)",
                data.len()
            )));
        }
        let csize = component_size(component) as u64;
        let width = components(kind) as u64;
        let elem = csize * width;
        let stride = match &view.byte_stride {
            Some(gj::buffer::Stride(s)) => {
                let s = *s as u64;
                if s < elem || s % csize != 0 || !(4..=252).contains(&s) {
                    return Err(self.err(format!(
                        "bufferViews[{v}].byteStride is {s}; {at} needs a multiple of {csize} in {elem}..=252"
                    )));
                }
                s
            }
            None => elem,
        };
        let offset = a.byte_offset.map_or(0, |o| o.0);
        let end = (count - 1)
            .checked_mul(stride)
            .and_then(|x| x.checked_add(elem))
            .and_then(|x| x.checked_add(offset));
        if end.is_none_or(|e| e > view_len) {
            return Err(self.err(format!(
                "{at}: count {count} × stride {stride} from byteOffset {offset} does not fit bufferViews[{v}] ({view_len} bytes)"
            )));
        }
        let base = (view_offset + offset) as usize;
        let (count, stride, width, csize) = (
            count as usize,
            stride as usize,
            width as usize,
            csize as usize,
        );
        let mut out = Vec::with_capacity(count * width);
        for k in 0..count {
            for c in 0..width {
                let p = base + k * stride + c * csize;
                let bytes = &data[p..p + csize];
                out.push(match component {
                    ComponentType::F32 => f32::from_le_bytes(bytes.try_into().expect("4 bytes")),
                    ComponentType::I8 => (bytes[0] as i8 as f32 / 127.0).max(-1.0),
                    ComponentType::U8 => bytes[0] as f32 / 255.0,
                    ComponentType::I16 => {
                        (i16::from_le_bytes(bytes.try_into().expect("2 bytes")) as f32 / 32767.0)
                            .max(-1.0)
                    }
                    ComponentType::U16 => {
                        u16::from_le_bytes(bytes.try_into().expect("2 bytes")) as f32 / 65535.0
                    }
                    ComponentType::U32 => unreachable!("refused above"),
                });
            }
        }
        Ok(out)
    }
}
