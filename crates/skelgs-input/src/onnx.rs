//! Reading an ONNX model (`ModelProto`, protocol buffers) into plain Rust types: the
//! graph's nodes in file order (ONNX requires topological order), its initialisers as
//! f32 or i64 tensors, and its inputs and outputs. Only what inference of a
//! convolutional network needs is kept; every length and count is checked against the
//! bytes present before anything is allocated from it.
//!
//! Field numbers are those of `onnx.proto` (ModelProto.graph = 7, GraphProto.node = 1,
//! …); half-precision tensors are widened to f32 on reading, so the whole graph runs in
//! f32.

use std::collections::HashMap;

/// A decoding error, with the path of message fields that led to it.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct DecodeError(pub String);

type Result<T> = std::result::Result<T, DecodeError>;

fn fail<T>(message: impl Into<String>) -> Result<T> {
    Err(DecodeError(message.into()))
}

/// A dense tensor of f32 or i64, row-major.
#[derive(Clone, Debug, PartialEq)]
pub enum Tensor {
    F32 { shape: Vec<usize>, data: Vec<f32> },
    I64 { shape: Vec<usize>, data: Vec<i64> },
}

impl Tensor {
    pub fn shape(&self) -> &[usize] {
        match self {
            Tensor::F32 { shape, .. } | Tensor::I64 { shape, .. } => shape,
        }
    }
}

/// An attribute value of a node.
#[derive(Clone, Debug, PartialEq)]
pub enum Attribute {
    Float(f32),
    Int(i64),
    Bytes(Vec<u8>),
    Tensor(Tensor),
    Floats(Vec<f32>),
    Ints(Vec<i64>),
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Node {
    pub name: String,
    pub op_type: String,
    pub domain: String,
    /// Input value names; an empty name is an omitted optional input.
    pub inputs: Vec<String>,
    pub outputs: Vec<String>,
    pub attributes: HashMap<String, Attribute>,
}

impl Node {
    pub fn int(&self, name: &str) -> Option<i64> {
        match self.attributes.get(name) {
            Some(Attribute::Int(v)) => Some(*v),
            _ => None,
        }
    }

    pub fn ints(&self, name: &str) -> Option<&[i64]> {
        match self.attributes.get(name) {
            Some(Attribute::Ints(v)) => Some(v),
            _ => None,
        }
    }

    pub fn bytes(&self, name: &str) -> Option<&[u8]> {
        match self.attributes.get(name) {
            Some(Attribute::Bytes(v)) => Some(v),
            _ => None,
        }
    }

    /// A string attribute (ONNX stores them as bytes).
    pub fn text(&self, name: &str) -> Option<String> {
        self.bytes(name)
            .map(|b| String::from_utf8_lossy(b).into_owned())
    }
}

/// A graph input or output: its name and the element type and shape it declares
/// (`None` for a symbolic dimension).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ValueInfo {
    pub name: String,
    pub elem_type: i64,
    pub shape: Vec<Option<usize>>,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Model {
    pub ir_version: i64,
    /// The default domain's opset version (0 when none is declared).
    pub opset: i64,
    pub nodes: Vec<Node>,
    pub initializers: HashMap<String, Tensor>,
    pub inputs: Vec<ValueInfo>,
    pub outputs: Vec<ValueInfo>,
}

/// ONNX element types (`TensorProto.DataType`) this reader keeps.
pub const FLOAT: i64 = 1;
pub const INT32: i64 = 6;
pub const INT64: i64 = 7;
pub const FLOAT16: i64 = 10;
pub const DOUBLE: i64 = 11;

/// Decodes a whole `ModelProto`.
pub fn decode_model(bytes: &[u8]) -> Result<Model> {
    let mut model = Model::default();
    let mut graph = None;
    for field in Fields(Reader::new(bytes)) {
        let (number, value) = field?;
        match (number, value) {
            (1, Value::Varint(v)) => model.ir_version = v as i64,
            (7, Value::Bytes(b)) => graph = Some(b),
            (8, Value::Bytes(b)) => {
                // OperatorSetIdProto: domain = 1, version = 2.
                let (mut domain, mut version) = (Vec::new(), 0);
                for f in Fields(Reader::new(b)) {
                    match f? {
                        (1, Value::Bytes(d)) => domain = d.to_vec(),
                        (2, Value::Varint(v)) => version = v as i64,
                        _ => {}
                    }
                }
                if domain.is_empty() || domain == b"ai.onnx" {
                    model.opset = version;
                }
            }
            _ => {}
        }
    }
    let Some(graph) = graph else {
        return fail("the model has no graph (not an ONNX ModelProto?)");
    };
    for field in Fields(Reader::new(graph)) {
        match field? {
            (1, Value::Bytes(b)) => {
                let n = model.nodes.len();
                model
                    .nodes
                    .push(decode_node(b).map_err(|e| DecodeError(format!("node {n}: {}", e.0)))?)
            }
            (5, Value::Bytes(b)) => {
                let (name, tensor) = decode_tensor(b)?;
                model.initializers.insert(name, tensor);
            }
            (11, Value::Bytes(b)) => model.inputs.push(decode_value_info(b)?),
            (12, Value::Bytes(b)) => model.outputs.push(decode_value_info(b)?),
            _ => {}
        }
    }
    Ok(model)
}

fn string(b: &[u8], what: &str) -> Result<String> {
    String::from_utf8(b.to_vec()).or_else(|_| fail(format!("{what} is not UTF-8")))
}

fn decode_node(bytes: &[u8]) -> Result<Node> {
    let mut node = Node::default();
    for field in Fields(Reader::new(bytes)) {
        match field? {
            (1, Value::Bytes(b)) => node.inputs.push(string(b, "an input name")?),
            (2, Value::Bytes(b)) => node.outputs.push(string(b, "an output name")?),
            (3, Value::Bytes(b)) => node.name = string(b, "the node name")?,
            (4, Value::Bytes(b)) => node.op_type = string(b, "the op type")?,
            (7, Value::Bytes(b)) => node.domain = string(b, "the domain")?,
            (5, Value::Bytes(b)) => {
                let (name, value) = decode_attribute(b)?;
                node.attributes.insert(name, value);
            }
            _ => {}
        }
    }
    Ok(node)
}

fn decode_attribute(bytes: &[u8]) -> Result<(String, Attribute)> {
    let mut name = String::new();
    let mut kind = 0u64;
    let (mut f, mut i, mut s, mut t) = (None, None, None, None);
    let (mut floats, mut ints) = (Vec::new(), Vec::new());
    for field in Fields(Reader::new(bytes)) {
        match field? {
            (1, Value::Bytes(b)) => name = string(b, "an attribute name")?,
            (20, Value::Varint(v)) => kind = v,
            (2, Value::Fixed32(v)) => f = Some(f32::from_bits(v)),
            (3, Value::Varint(v)) => i = Some(v as i64),
            (4, Value::Bytes(b)) => s = Some(b.to_vec()),
            (5, Value::Bytes(b)) => t = Some(decode_tensor(b)?.1),
            (7, Value::Fixed32(v)) => floats.push(f32::from_bits(v)),
            (7, Value::Bytes(b)) => floats.extend(packed_f32(b)?),
            (8, Value::Varint(v)) => ints.push(v as i64),
            (8, Value::Bytes(b)) => ints.extend(packed_varints(b)?),
            _ => {}
        }
    }
    // AttributeType: FLOAT 1, INT 2, STRING 3, TENSOR 4, FLOATS 6, INTS 7.
    let value = match kind {
        1 => f.map(Attribute::Float),
        2 => i.map(Attribute::Int),
        3 => s.map(Attribute::Bytes),
        4 => t.map(Attribute::Tensor),
        6 => Some(Attribute::Floats(floats)),
        7 => Some(Attribute::Ints(ints)),
        _ => None,
    };
    match value {
        Some(v) => Ok((name, v)),
        None => fail(format!(
            "attribute \"{name}\" has type {kind}, which this reader does not take"
        )),
    }
}

fn decode_value_info(bytes: &[u8]) -> Result<ValueInfo> {
    let mut info = ValueInfo::default();
    for field in Fields(Reader::new(bytes)) {
        match field? {
            (1, Value::Bytes(b)) => info.name = string(b, "a value name")?,
            // TypeProto.tensor_type = 1: elem_type = 1, shape = 2 (dim = 1: dim_value = 1).
            (2, Value::Bytes(b)) => {
                for f in Fields(Reader::new(b)) {
                    if let (1, Value::Bytes(tensor_type)) = f? {
                        for g in Fields(Reader::new(tensor_type)) {
                            match g? {
                                (1, Value::Varint(v)) => info.elem_type = v as i64,
                                (2, Value::Bytes(shape)) => {
                                    for d in Fields(Reader::new(shape)) {
                                        if let (1, Value::Bytes(dim)) = d? {
                                            let mut value = None;
                                            for e in Fields(Reader::new(dim)) {
                                                if let (1, Value::Varint(v)) = e? {
                                                    value = Some(v as usize);
                                                }
                                            }
                                            info.shape.push(value);
                                        }
                                    }
                                }
                                _ => {}
                            }
                        }
                    }
                }
            }
            _ => {}
        }
    }
    Ok(info)
}

/// A `TensorProto` as its name and an f32 (float, float16, double) or i64 (int64,
/// int32) tensor.
fn decode_tensor(bytes: &[u8]) -> Result<(String, Tensor)> {
    let mut name = String::new();
    let mut dims = Vec::new();
    let mut data_type = 0i64;
    let mut raw: Option<&[u8]> = None;
    let (mut floats, mut int32s, mut int64s, mut doubles) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut external = false;
    for field in Fields(Reader::new(bytes)) {
        match field? {
            (1, Value::Varint(v)) => dims.push(v as i64),
            (1, Value::Bytes(b)) => dims.extend(packed_varints(b)?),
            (2, Value::Varint(v)) => data_type = v as i64,
            (4, Value::Bytes(b)) => floats.extend(packed_f32(b)?),
            (4, Value::Fixed32(v)) => floats.push(f32::from_bits(v)),
            (5, Value::Bytes(b)) => int32s.extend(packed_varints(b)?),
            (5, Value::Varint(v)) => int32s.push(v as i64),
            (7, Value::Bytes(b)) => int64s.extend(packed_varints(b)?),
            (7, Value::Varint(v)) => int64s.push(v as i64),
            (8, Value::Bytes(b)) => name = string(b, "a tensor name")?,
            (9, Value::Bytes(b)) => raw = Some(b),
            (10, Value::Bytes(b)) => doubles.extend(packed_f64(b)?),
            (14, Value::Varint(1)) => external = true,
            _ => {}
        }
    }
    let context = |m: String| DecodeError(format!("tensor \"{name}\": {m}"));
    if external {
        return Err(context(
            "its data is in an external file, which is not read".into(),
        ));
    }
    let shape: Vec<usize> = dims
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| context(format!("negative dimension {d}"))))
        .collect::<Result<_>>()?;
    let count = shape
        .iter()
        .try_fold(1usize, |n, &d| n.checked_mul(d))
        .ok_or_else(|| context(format!("shape {shape:?} overflows")))?;
    let width = match data_type {
        FLOAT | INT32 => 4,
        INT64 | DOUBLE => 8,
        FLOAT16 => 2,
        other => return Err(context(format!("element type {other} is not read"))),
    };
    if let Some(r) = raw {
        if count.checked_mul(width) != Some(r.len()) {
            return Err(context(format!(
                "shape {shape:?} needs {count} elements, the raw data holds {} bytes",
                r.len()
            )));
        }
        // Raw little-endian data into the same lists the typed fields fill.
        match data_type {
            FLOAT => floats = packed_f32(r)?,
            DOUBLE => doubles = packed_f64(r)?,
            INT64 => {
                int64s = r
                    .chunks_exact(8)
                    .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                    .collect()
            }
            INT32 => {
                int32s = r
                    .chunks_exact(4)
                    .map(|c| i32::from_le_bytes(c.try_into().unwrap()) as i64)
                    .collect()
            }
            _ => {
                int32s = r
                    .chunks_exact(2)
                    .map(|c| u16::from_le_bytes([c[0], c[1]]) as i64)
                    .collect()
            }
        }
    }
    let have = match data_type {
        FLOAT => floats.len(),
        INT32 | FLOAT16 => int32s.len(),
        INT64 => int64s.len(),
        _ => doubles.len(),
    };
    if have != count {
        return Err(context(format!(
            "shape {shape:?} needs {count} elements, the data holds {have}"
        )));
    }
    let tensor = match data_type {
        FLOAT => Tensor::F32 {
            shape,
            data: floats,
        },
        FLOAT16 => Tensor::F32 {
            shape,
            data: int32s.iter().map(|&v| f16_to_f32(v as u16)).collect(),
        },
        DOUBLE => Tensor::F32 {
            shape,
            data: doubles.iter().map(|&v| v as f32).collect(),
        },
        INT64 => Tensor::I64 {
            shape,
            data: int64s,
        },
        // Int32 varints carry negative values sign-extended to 64 bits.
        _ => Tensor::I64 {
            shape,
            data: int32s.iter().map(|&v| v as i32 as i64).collect(),
        },
    };
    Ok((name, tensor))
}

/// IEEE half precision to f32, exactly (subnormals, infinities and NaN included).
pub fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h as u32) & 0x8000) << 16;
    let exponent = ((h >> 10) & 0x1f) as u32;
    let mantissa = (h & 0x3ff) as u32;
    let bits = match (exponent, mantissa) {
        (0, 0) => sign,
        // Subnormal: the value is mantissa · 2^−24.
        (0, m) => {
            let v = m as f32 * (-24f32).exp2();
            return if sign != 0 { -v } else { v };
        }
        (0x1f, m) => sign | 0x7f80_0000 | (m << 13),
        (e, m) => sign | ((e + 112) << 23) | (m << 13),
    };
    f32::from_bits(bits)
}

/// One wire-format value.
enum Value<'a> {
    Varint(u64),
    /// Skipped: ONNX's doubles are read from packed fields only.
    Fixed64,
    Bytes(&'a [u8]),
    Fixed32(u32),
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn new(bytes: &'a [u8]) -> Reader<'a> {
        Reader { bytes, at: 0 }
    }

    fn varint(&mut self) -> Result<u64> {
        let mut value = 0u64;
        for shift in (0..64).step_by(7) {
            let Some(&b) = self.bytes.get(self.at) else {
                return fail("truncated varint");
            };
            self.at += 1;
            value |= ((b & 0x7f) as u64) << shift;
            if b & 0x80 == 0 {
                return Ok(value);
            }
        }
        fail("varint longer than 10 bytes")
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        if n > self.bytes.len() - self.at {
            return fail(format!(
                "a field of {n} bytes runs past the end of its message ({} bytes left)",
                self.bytes.len() - self.at
            ));
        }
        let b = &self.bytes[self.at..self.at + n];
        self.at += n;
        Ok(b)
    }
}

/// The fields of one message, in order.
struct Fields<'a>(Reader<'a>);

impl<'a> Iterator for Fields<'a> {
    type Item = Result<(u64, Value<'a>)>;

    fn next(&mut self) -> Option<Self::Item> {
        let r = &mut self.0;
        if r.at >= r.bytes.len() {
            return None;
        }
        let item = (|| {
            let key = r.varint()?;
            let value = match key & 7 {
                0 => Value::Varint(r.varint()?),
                1 => {
                    r.take(8)?;
                    Value::Fixed64
                }
                2 => {
                    let n = usize::try_from(r.varint()?).or_else(|_| fail("length overflows"))?;
                    Value::Bytes(r.take(n)?)
                }
                5 => Value::Fixed32(u32::from_le_bytes(r.take(4)?.try_into().unwrap())),
                w => return fail(format!("wire type {w} is not used by ONNX")),
            };
            Ok((key >> 3, value))
        })();
        if item.is_err() {
            // Stop after the first error.
            r.at = r.bytes.len();
        }
        Some(item)
    }
}

fn packed_varints(b: &[u8]) -> Result<Vec<i64>> {
    let mut r = Reader::new(b);
    let mut out = Vec::new();
    while r.at < b.len() {
        out.push(r.varint()? as i64);
    }
    Ok(out)
}

fn packed_f32(b: &[u8]) -> Result<Vec<f32>> {
    if b.len() % 4 != 0 {
        return fail("packed floats not a multiple of 4 bytes");
    }
    Ok(b.chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect())
}

fn packed_f64(b: &[u8]) -> Result<Vec<f64>> {
    if b.len() % 8 != 0 {
        return fail("packed doubles not a multiple of 8 bytes");
    }
    Ok(b.chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect())
}

/// Writing the same subset, for tests that build small models (and for the tools that
/// assemble them): the inverse of the reader above.
pub mod write {
    use super::{Attribute, Node, Tensor, FLOAT, INT64};

    fn varint(out: &mut Vec<u8>, mut v: u64) {
        while v >= 0x80 {
            out.push((v as u8) | 0x80);
            v >>= 7;
        }
        out.push(v as u8);
    }

    fn key(out: &mut Vec<u8>, field: u64, wire: u64) {
        varint(out, (field << 3) | wire);
    }

    fn bytes(out: &mut Vec<u8>, field: u64, b: &[u8]) {
        key(out, field, 2);
        varint(out, b.len() as u64);
        out.extend_from_slice(b);
    }

    fn int(out: &mut Vec<u8>, field: u64, v: i64) {
        key(out, field, 0);
        varint(out, v as u64);
    }

    /// A `TensorProto` with raw little-endian data.
    pub fn tensor(name: &str, t: &Tensor) -> Vec<u8> {
        let mut out = Vec::new();
        for &d in t.shape() {
            int(&mut out, 1, d as i64);
        }
        let raw: Vec<u8> = match t {
            Tensor::F32 { data, .. } => {
                int(&mut out, 2, FLOAT);
                data.iter().flat_map(|v| v.to_le_bytes()).collect()
            }
            Tensor::I64 { data, .. } => {
                int(&mut out, 2, INT64);
                data.iter().flat_map(|v| v.to_le_bytes()).collect()
            }
        };
        bytes(&mut out, 8, name.as_bytes());
        bytes(&mut out, 9, &raw);
        out
    }

    fn attribute(name: &str, a: &Attribute) -> Vec<u8> {
        let mut out = Vec::new();
        bytes(&mut out, 1, name.as_bytes());
        match a {
            Attribute::Float(f) => {
                key(&mut out, 2, 5);
                out.extend(f.to_bits().to_le_bytes());
                int(&mut out, 20, 1);
            }
            Attribute::Int(i) => {
                int(&mut out, 3, *i);
                int(&mut out, 20, 2);
            }
            Attribute::Bytes(s) => {
                bytes(&mut out, 4, s);
                int(&mut out, 20, 3);
            }
            Attribute::Tensor(t) => {
                bytes(&mut out, 5, &tensor("", t));
                int(&mut out, 20, 4);
            }
            Attribute::Floats(fs) => {
                let packed: Vec<u8> = fs.iter().flat_map(|f| f.to_bits().to_le_bytes()).collect();
                bytes(&mut out, 7, &packed);
                int(&mut out, 20, 6);
            }
            Attribute::Ints(is) => {
                let mut packed = Vec::new();
                for &i in is {
                    varint(&mut packed, i as u64);
                }
                bytes(&mut out, 8, &packed);
                int(&mut out, 20, 7);
            }
        }
        out
    }

    fn node(n: &Node) -> Vec<u8> {
        let mut out = Vec::new();
        for i in &n.inputs {
            bytes(&mut out, 1, i.as_bytes());
        }
        for o in &n.outputs {
            bytes(&mut out, 2, o.as_bytes());
        }
        bytes(&mut out, 3, n.name.as_bytes());
        bytes(&mut out, 4, n.op_type.as_bytes());
        let mut names: Vec<&String> = n.attributes.keys().collect();
        names.sort();
        for name in names {
            bytes(&mut out, 5, &attribute(name, &n.attributes[name]));
        }
        out
    }

    fn value_info(name: &str, elem_type: i64, shape: &[usize]) -> Vec<u8> {
        let mut dims = Vec::new();
        for &d in shape {
            let mut dim = Vec::new();
            int(&mut dim, 1, d as i64);
            bytes(&mut dims, 1, &dim);
        }
        let mut tensor_type = Vec::new();
        int(&mut tensor_type, 1, elem_type);
        bytes(&mut tensor_type, 2, &dims);
        let mut ty = Vec::new();
        bytes(&mut ty, 1, &tensor_type);
        let mut out = Vec::new();
        bytes(&mut out, 1, name.as_bytes());
        bytes(&mut out, 2, &ty);
        out
    }

    /// A `ModelProto` at opset `opset` with float inputs and outputs of the given shapes.
    pub fn model(
        opset: i64,
        nodes: &[Node],
        initializers: &[(&str, Tensor)],
        inputs: &[(&str, &[usize])],
        outputs: &[(&str, &[usize])],
    ) -> Vec<u8> {
        let mut graph = Vec::new();
        for n in nodes {
            bytes(&mut graph, 1, &node(n));
        }
        bytes(&mut graph, 2, b"test");
        for (name, t) in initializers {
            bytes(&mut graph, 5, &tensor(name, t));
        }
        for (name, shape) in inputs {
            bytes(&mut graph, 11, &value_info(name, FLOAT, shape));
        }
        for (name, shape) in outputs {
            bytes(&mut graph, 12, &value_info(name, FLOAT, shape));
        }
        let mut opset_id = Vec::new();
        int(&mut opset_id, 2, opset);
        let mut out = Vec::new();
        int(&mut out, 1, 8);
        bytes(&mut out, 8, &opset_id);
        bytes(&mut out, 7, &graph);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_precision_widens_exactly() {
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x7bff), 65504.0);
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
        assert_eq!(f16_to_f32(0x8001), -(2f32.powi(-24)));
        assert_eq!(f16_to_f32(0x03ff), 1023.0 * 2f32.powi(-24));
        assert_eq!(f16_to_f32(0x3555), 0.333_251_95);
        assert!(f16_to_f32(0x7c00).is_infinite());
        assert!(f16_to_f32(0x7e00).is_nan());
    }

    #[test]
    fn a_written_model_reads_back() {
        let node = Node {
            name: "c".into(),
            op_type: "Conv".into(),
            inputs: vec!["x".into(), "w".into(), String::new()],
            outputs: vec!["y".into()],
            attributes: [
                ("pads".to_string(), Attribute::Ints(vec![1, 1, 1, 1])),
                ("group".to_string(), Attribute::Int(1)),
                ("alpha".to_string(), Attribute::Float(0.5)),
                ("mode".to_string(), Attribute::Bytes(b"linear".to_vec())),
            ]
            .into_iter()
            .collect(),
            ..Node::default()
        };
        let w = Tensor::F32 {
            shape: vec![1, 1, 3, 3],
            data: (0..9).map(|v| v as f32).collect(),
        };
        let bytes = write::model(
            15,
            &[node.clone()],
            &[("w", w.clone())],
            &[("x", &[1, 1, 4, 4])],
            &[("y", &[1, 1, 4, 4])],
        );
        let model = decode_model(&bytes).unwrap();
        assert_eq!(model.opset, 15);
        assert_eq!(model.nodes, vec![node]);
        assert_eq!(model.initializers["w"], w);
        assert_eq!(
            model.inputs[0].shape,
            vec![Some(1), Some(1), Some(4), Some(4)]
        );
        assert_eq!(model.outputs[0].name, "y");
    }

    #[test]
    fn truncated_and_lying_models_are_refused() {
        let w = Tensor::F32 {
            shape: vec![2, 2],
            data: vec![1.0, 2.0, 3.0, 4.0],
        };
        let bytes = write::model(15, &[], &[("w", w)], &[], &[]);
        for cut in [1, bytes.len() / 2, bytes.len() - 1] {
            assert!(decode_model(&bytes[..cut]).is_err(), "cut at {cut}");
        }
        // A tensor that claims more elements than its data holds.
        let mut t = write::tensor(
            "big",
            &Tensor::F32 {
                shape: vec![2],
                data: vec![1.0, 2.0],
            },
        );
        t[1] = 100; // first dim 2 → 100
        let err = decode_tensor(&t).unwrap_err().0;
        assert!(err.contains("\"big\"") && err.contains("100"), "{err}");
    }
}
