//! Running an ONNX graph ([`crate::onnx::Model`]) on the CPU, in f32: the operators a
//! convolutional segmentation network is exported with (Conv, MaxPool, Resize, Relu,
//! Sigmoid, the elementwise arithmetic, Concat, and the shape plumbing Shape, Slice,
//! Cast, Constant). Convolutions run on skelgs-prior's im2col + GEMM kernels; half
//! precision casts are kept in f32, so an f16 export runs at f32 accuracy. Any other
//! operator, or an attribute outside what is implemented, is refused by name when the
//! graph is built, before anything runs.

use std::collections::HashMap;

use rayon::prelude::*;
use skelgs_prior::kernels::conv::{conv2d_into, ConvShape};

use crate::onnx::{self, Attribute, Model, Node, Tensor};

/// The largest tensor one operator may produce (elements): sizes computed inside the
/// graph cannot make the runner allocate without bound.
pub const MAX_TENSOR_ELEMENTS: usize = 1 << 30;

/// What went wrong, and at which node.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct GraphError(pub String);

type Result<T> = std::result::Result<T, GraphError>;

fn at(node: &Node, message: impl std::fmt::Display) -> GraphError {
    GraphError(format!(
        "node \"{}\" ({}): {message}",
        node.name, node.op_type
    ))
}

/// The operators [`Graph::new`] accepts.
pub const OPERATORS: &[&str] = &[
    "Add", "Cast", "Concat", "Constant", "Conv", "Div", "Identity", "MaxPool", "Mul", "Relu",
    "Resize", "Shape", "Sigmoid", "Slice", "Sub",
];

/// A checked graph, ready to run.
pub struct Graph {
    model: Model,
    /// For each node, the values whose last use it is (freed after it runs).
    frees: Vec<Vec<String>>,
}

impl Graph {
    /// Checks that every node is an operator [`OPERATORS`] lists with attributes this
    /// runner implements, and that every input is produced before it is used.
    pub fn new(mut model: Model) -> Result<Graph> {
        model.nodes = topological(std::mem::take(&mut model.nodes), &model)?;
        let mut known: std::collections::HashSet<&str> =
            model.initializers.keys().map(String::as_str).collect();
        known.extend(model.inputs.iter().map(|i| i.name.as_str()));
        for node in &model.nodes {
            if !node.domain.is_empty() && node.domain != "ai.onnx" {
                return Err(at(
                    node,
                    format!("domain \"{}\" is not supported", node.domain),
                ));
            }
            if !OPERATORS.contains(&node.op_type.as_str()) {
                return Err(at(
                    node,
                    format!(
                        "operator not supported (supported: {})",
                        OPERATORS.join(", ")
                    ),
                ));
            }
            check_attributes(node)?;
            for input in node.inputs.iter().filter(|i| !i.is_empty()) {
                if !known.contains(input.as_str()) {
                    return Err(at(
                        node,
                        format!("input \"{input}\" is not produced before this node"),
                    ));
                }
            }
            known.extend(node.outputs.iter().map(String::as_str));
        }
        for output in &model.outputs {
            if !known.contains(output.name.as_str()) {
                return Err(GraphError(format!(
                    "graph output \"{}\" is produced by no node",
                    output.name
                )));
            }
        }
        let mut last_use: HashMap<&str, usize> = HashMap::new();
        for (i, node) in model.nodes.iter().enumerate() {
            for input in &node.inputs {
                last_use.insert(input, i);
            }
        }
        let outputs: std::collections::HashSet<&str> =
            model.outputs.iter().map(|o| o.name.as_str()).collect();
        let mut frees = vec![Vec::new(); model.nodes.len()];
        for (name, i) in last_use {
            if !outputs.contains(name) && !model.initializers.contains_key(name) {
                frees[i].push(name.to_string());
            }
        }
        Ok(Graph { model, frees })
    }

    /// Runs the graph on named inputs and returns its outputs, in the graph's order.
    pub fn run(&self, inputs: Vec<(String, Tensor)>) -> Result<Vec<(String, Tensor)>> {
        let mut values: HashMap<String, Tensor> = HashMap::new();
        for declared in &self.model.inputs {
            if self.model.initializers.contains_key(&declared.name) {
                continue;
            }
            if !inputs.iter().any(|(n, _)| n == &declared.name) {
                return Err(GraphError(format!(
                    "graph input \"{}\" was not given",
                    declared.name
                )));
            }
        }
        for (name, tensor) in inputs {
            let declared = self
                .model
                .inputs
                .iter()
                .find(|i| i.name == name)
                .ok_or_else(|| GraphError(format!("\"{name}\" is not an input of the graph")))?;
            let shape = tensor.shape();
            let fits = declared.shape.len() == shape.len()
                && declared
                    .shape
                    .iter()
                    .zip(shape)
                    .all(|(d, &s)| d.is_none_or(|d| d == s));
            if !declared.shape.is_empty() && !fits {
                return Err(GraphError(format!(
                    "input \"{name}\" has shape {shape:?}, the graph declares {:?}",
                    declared.shape
                )));
            }
            values.insert(name, tensor);
        }
        // Time per operator type, for the debug log.
        let mut profile: Vec<(&str, std::time::Duration)> = Vec::new();
        for (node, frees) in self.model.nodes.iter().zip(&self.frees) {
            let start = std::time::Instant::now();
            let outputs = match in_place(node, frees, &mut values) {
                Some(t) => vec![t],
                None => {
                    let get = |i: usize| -> Option<&Tensor> {
                        let name = node.inputs.get(i).filter(|n| !n.is_empty())?;
                        values
                            .get(name)
                            .or_else(|| self.model.initializers.get(name))
                    };
                    run_node(node, &get)?
                }
            };
            let spent = start.elapsed();
            match profile.iter_mut().find(|(op, _)| *op == node.op_type) {
                Some((_, t)) => *t += spent,
                None => profile.push((&node.op_type, spent)),
            }
            for (name, t) in node.outputs.iter().zip(outputs) {
                values.insert(name.clone(), t);
            }
            for name in frees {
                values.remove(name);
            }
        }
        profile.sort_by(|a, b| b.1.cmp(&a.1));
        tracing::debug!(
            "graph run: {}",
            profile
                .iter()
                .map(|(op, t)| format!("{op} {:.1} ms", t.as_secs_f64() * 1e3))
                .collect::<Vec<_>>()
                .join(", ")
        );
        self.model
            .outputs
            .iter()
            .map(|o| {
                let t = values
                    .remove(&o.name)
                    .or_else(|| self.model.initializers.get(&o.name).cloned());
                t.map(|t| (o.name.clone(), t))
                    .ok_or_else(|| GraphError(format!("output \"{}\" was not computed", o.name)))
            })
            .collect()
    }
}

/// The nodes in an order where every input is produced before it is used, keeping the
/// file's order where it already is (ONNX requires it, but exporters that add nodes
/// afterwards, such as f16 converters' casts, do not always follow it). Nodes whose
/// inputs never become available are left at the end, for [`Graph::new`] to name.
fn topological(nodes: Vec<Node>, model: &Model) -> Result<Vec<Node>> {
    let mut available: std::collections::HashSet<String> =
        model.initializers.keys().cloned().collect();
    available.extend(model.inputs.iter().map(|i| i.name.clone()));
    let producers: std::collections::HashSet<String> = nodes
        .iter()
        .flat_map(|n| n.outputs.iter().cloned())
        .collect();
    // Inputs no node produces are either given or missing: Graph::new tells which.
    let ready = |n: &Node, available: &std::collections::HashSet<String>| {
        n.inputs
            .iter()
            .all(|i| i.is_empty() || available.contains(i) || !producers.contains(i))
    };
    let mut pending: Vec<Option<Node>> = nodes.into_iter().map(Some).collect();
    let mut order = Vec::with_capacity(pending.len());
    loop {
        let mut progressed = false;
        for slot in pending.iter_mut() {
            if slot.as_ref().is_some_and(|n| ready(n, &available)) {
                let n = slot.take().expect("checked");
                available.extend(n.outputs.iter().cloned());
                order.push(n);
                progressed = true;
            }
        }
        if !progressed {
            break;
        }
    }
    if let Some(stuck) = pending.into_iter().flatten().next() {
        return Err(at(&stuck, "its inputs are never produced (a cycle?)"));
    }
    Ok(order)
}

/// The elementwise operator of `node` on floats, if it is one (Relu, Sigmoid).
fn elementwise(node: &Node) -> Option<fn(f32) -> f32> {
    match node.op_type.as_str() {
        "Relu" => Some(|v| v.max(0.0)),
        "Sigmoid" => Some(|v| 1.0 / (1.0 + (-v).exp())),
        _ => None,
    }
}

/// Whether `node` is a Cast to a float type (all kept in f32).
fn casts_to_float(node: &Node) -> bool {
    matches!(
        node.int("to"),
        Some(onnx::FLOAT | onnx::FLOAT16 | onnx::DOUBLE)
    )
}

/// Elementwise f32 operators on an input this node is the last user of: computed in
/// that tensor's own buffer (no copy; Identity and a cast between float types are a
/// move).
fn in_place(node: &Node, frees: &[String], values: &mut HashMap<String, Tensor>) -> Option<Tensor> {
    let input = node.inputs.first()?;
    let f = elementwise(node);
    let moves = node.op_type == "Identity" || (node.op_type == "Cast" && casts_to_float(node));
    if (f.is_none() && !moves)
        || !frees.contains(input)
        || !matches!(values.get(input), Some(Tensor::F32 { .. }))
    {
        return None;
    }
    let Some(Tensor::F32 { shape, mut data }) = values.remove(input) else {
        unreachable!("checked above")
    };
    if let Some(f) = f {
        data.par_iter_mut()
            .with_min_len(1 << 14)
            .for_each(|v| *v = f(*v));
    }
    Some(Tensor::F32 { shape, data })
}

/// The attribute checks of [`Graph::new`]: what each operator implements.
fn check_attributes(node: &Node) -> Result<()> {
    match node.op_type.as_str() {
        "Conv" => {
            if node.int("group").unwrap_or(1) != 1 {
                return Err(at(node, "grouped convolutions are not supported"));
            }
            if node.text("auto_pad").is_some_and(|p| p != "NOTSET") {
                return Err(at(node, "auto_pad is not supported; explicit pads are"));
            }
            square(node, "strides")?;
            square(node, "dilations")?;
            if let Some(p) = node.ints("pads") {
                if p.iter().any(|&v| v != p[0]) {
                    return Err(at(node, format!("pads {p:?} are not symmetric")));
                }
            }
        }
        "MaxPool" => {
            if node.text("auto_pad").is_some_and(|p| p != "NOTSET") {
                return Err(at(node, "auto_pad is not supported; explicit pads are"));
            }
            if node
                .ints("dilations")
                .is_some_and(|d| d.iter().any(|&v| v != 1))
            {
                return Err(at(node, "dilated pooling is not supported"));
            }
            if node
                .ints("pads")
                .is_some_and(|p| p.iter().any(|&v| v != p[0]))
            {
                return Err(at(node, "asymmetric pads are not supported"));
            }
            if node.ints("kernel_shape").is_none_or(|k| k.len() != 2) {
                return Err(at(
                    node,
                    "only 2D pooling (kernel_shape of two) is supported",
                ));
            }
        }
        "Resize" => {
            let mode = node.text("mode").unwrap_or_else(|| "nearest".into());
            if mode != "linear" && mode != "nearest" {
                return Err(at(
                    node,
                    format!("mode \"{mode}\" is not supported (linear, nearest)"),
                ));
            }
            let ctm = node
                .text("coordinate_transformation_mode")
                .unwrap_or_else(|| "half_pixel".into());
            if ![
                "half_pixel",
                "pytorch_half_pixel",
                "align_corners",
                "asymmetric",
            ]
            .contains(&ctm.as_str())
            {
                return Err(at(
                    node,
                    format!("coordinate_transformation_mode \"{ctm}\" is not supported"),
                ));
            }
            if mode == "nearest" {
                let nm = node
                    .text("nearest_mode")
                    .unwrap_or_else(|| "round_prefer_floor".into());
                if !["floor", "round_prefer_floor", "round_prefer_ceil", "ceil"]
                    .contains(&nm.as_str())
                {
                    return Err(at(node, format!("nearest_mode \"{nm}\" is not supported")));
                }
            }
            if node.int("antialias").unwrap_or(0) != 0 {
                return Err(at(node, "antialiased resizing is not supported"));
            }
        }
        "Cast" => match node.int("to") {
            Some(onnx::FLOAT | onnx::FLOAT16 | onnx::DOUBLE | onnx::INT32 | onnx::INT64) => {}
            other => {
                return Err(at(
                    node,
                    format!("cast to element type {other:?} is not supported"),
                ))
            }
        },
        "Constant" => {
            let ok = matches!(node.attributes.get("value"), Some(Attribute::Tensor(_)))
                || ["value_float", "value_int", "value_floats", "value_ints"]
                    .iter()
                    .any(|k| node.attributes.contains_key(*k));
            if !ok {
                return Err(at(
                    node,
                    "only tensor, float and int constants are supported",
                ));
            }
        }
        _ => {}
    }
    Ok(())
}

fn square(node: &Node, name: &str) -> Result<()> {
    match node.ints(name) {
        Some(v) if v.len() != 2 || v[0] != v[1] => Err(at(
            node,
            format!("{name} {v:?}: only 2D convolutions with equal {name} are supported"),
        )),
        _ => Ok(()),
    }
}

fn count(shape: &[usize]) -> Option<usize> {
    shape
        .iter()
        .try_fold(1usize, |n, &d| n.checked_mul(d))
        .filter(|&n| n <= MAX_TENSOR_ELEMENTS)
}

fn zeros(node: &Node, shape: &[usize]) -> Result<Vec<f32>> {
    let n = count(shape).ok_or_else(|| {
        at(
            node,
            format!("output shape {shape:?} is above MAX_TENSOR_ELEMENTS = {MAX_TENSOR_ELEMENTS}"),
        )
    })?;
    Ok(vec![0.0; n])
}

fn f32s<'a>(node: &Node, t: Option<&'a Tensor>, what: &str) -> Result<(&'a [usize], &'a [f32])> {
    match t {
        Some(Tensor::F32 { shape, data }) => Ok((shape, data)),
        Some(Tensor::I64 { .. }) => Err(at(node, format!("{what} must be float, not int64"))),
        None => Err(at(node, format!("{what} is missing"))),
    }
}

fn ints(node: &Node, t: Option<&Tensor>, what: &str) -> Result<Vec<i64>> {
    match t {
        Some(Tensor::I64 { data, .. }) => Ok(data.clone()),
        Some(Tensor::F32 { .. }) => Err(at(node, format!("{what} must be int64"))),
        None => Err(at(node, format!("{what} is missing"))),
    }
}

fn dims4<'a>(node: &Node, shape: &'a [usize], what: &str) -> Result<[usize; 4]> {
    shape.try_into().map_err(|_| {
        at(
            node,
            format!("{what} must be 4D [N, C, H, W], got {shape:?}"),
        )
    })
}

fn run_node<'a>(node: &Node, get: &dyn Fn(usize) -> Option<&'a Tensor>) -> Result<Vec<Tensor>> {
    let one = |t: Tensor| Ok(vec![t]);
    match node.op_type.as_str() {
        "Conv" => one(conv(node, get)?),
        "MaxPool" => one(max_pool(node, get)?),
        "Resize" => one(resize(node, get)?),
        "Relu" | "Sigmoid" => one(map(
            node,
            get(0),
            elementwise(node).expect("an elementwise operator"),
        )?),
        "Identity" => one(get(0).ok_or_else(|| at(node, "input is missing"))?.clone()),
        "Add" => one(binary(node, get, |a, b| a + b, |a, b| a.wrapping_add(b))?),
        "Sub" => one(binary(node, get, |a, b| a - b, |a, b| a.wrapping_sub(b))?),
        "Mul" => one(binary(node, get, |a, b| a * b, |a, b| a.wrapping_mul(b))?),
        "Div" => one(binary(
            node,
            get,
            |a, b| a / b,
            |a, b| if b == 0 { 0 } else { a / b },
        )?),
        "Concat" => one(concat(node, get)?),
        "Shape" => {
            let shape = get(0).ok_or_else(|| at(node, "input is missing"))?.shape();
            let rank = shape.len() as i64;
            let clamp = |v: i64| (if v < 0 { v + rank } else { v }).clamp(0, rank) as usize;
            let start = clamp(node.int("start").unwrap_or(0));
            let end = clamp(node.int("end").unwrap_or(rank)).max(start);
            let data: Vec<i64> = shape[start..end].iter().map(|&d| d as i64).collect();
            one(Tensor::I64 {
                shape: vec![data.len()],
                data,
            })
        }
        "Slice" => one(slice(node, get)?),
        "Cast" => {
            let t = get(0).ok_or_else(|| at(node, "input is missing"))?;
            one(match (t, casts_to_float(node)) {
                (Tensor::F32 { .. }, true) | (Tensor::I64 { .. }, false) => t.clone(),
                (Tensor::I64 { shape, data }, true) => Tensor::F32 {
                    shape: shape.clone(),
                    data: data.iter().map(|&v| v as f32).collect(),
                },
                (Tensor::F32 { shape, data }, false) => Tensor::I64 {
                    shape: shape.clone(),
                    data: data.iter().map(|&v| v as i64).collect(),
                },
            })
        }
        "Constant" => one(
            match [
                "value",
                "value_float",
                "value_int",
                "value_floats",
                "value_ints",
            ]
            .iter()
            .find_map(|k| node.attributes.get(*k))
            {
                Some(Attribute::Tensor(t)) => t.clone(),
                Some(Attribute::Float(f)) => Tensor::F32 {
                    shape: vec![],
                    data: vec![*f],
                },
                Some(Attribute::Int(i)) => Tensor::I64 {
                    shape: vec![],
                    data: vec![*i],
                },
                Some(Attribute::Floats(f)) => Tensor::F32 {
                    shape: vec![f.len()],
                    data: f.clone(),
                },
                Some(Attribute::Ints(i)) => Tensor::I64 {
                    shape: vec![i.len()],
                    data: i.clone(),
                },
                _ => return Err(at(node, "no constant value")),
            },
        ),
        other => Err(at(node, format!("operator {other} is not supported"))),
    }
}

fn map(node: &Node, t: Option<&Tensor>, f: impl Fn(f32) -> f32 + Sync) -> Result<Tensor> {
    let (shape, data) = f32s(node, t, "the input")?;
    Ok(Tensor::F32 {
        shape: shape.to_vec(),
        data: data
            .par_iter()
            .with_min_len(1 << 14)
            .map(|&v| f(v))
            .collect(),
    })
}

/// NumPy broadcasting of two shapes.
fn broadcast(node: &Node, a: &[usize], b: &[usize]) -> Result<Vec<usize>> {
    let rank = a.len().max(b.len());
    (0..rank)
        .map(|i| {
            let da = if i + a.len() >= rank {
                a[i + a.len() - rank]
            } else {
                1
            };
            let db = if i + b.len() >= rank {
                b[i + b.len() - rank]
            } else {
                1
            };
            match (da, db) {
                _ if da == db => Ok(da),
                (1, d) | (d, 1) => Ok(d),
                _ => Err(at(node, format!("shapes {a:?} and {b:?} do not broadcast"))),
            }
        })
        .collect()
}

/// Element strides of `shape` seen as `out` (rank-aligned on the right; 0 on
/// broadcast axes).
fn broadcast_strides(shape: &[usize], out: &[usize]) -> Vec<usize> {
    let mut strides = vec![0; out.len()];
    let mut s = 1;
    for i in (0..shape.len()).rev() {
        let j = i + out.len() - shape.len();
        strides[j] = if shape[i] == 1 { 0 } else { s };
        s *= shape[i];
    }
    strides
}

fn broadcast_apply<T: Copy + Send + Sync>(
    a: (&[usize], &[T]),
    b: (&[usize], &[T]),
    out: &[usize],
    f: impl Fn(T, T) -> T + Sync,
) -> Vec<T> {
    if a.0 == b.0 {
        return a.1.iter().zip(b.1).map(|(&x, &y)| f(x, y)).collect();
    }
    let (sa, sb) = (broadcast_strides(a.0, out), broadcast_strides(b.0, out));
    let n: usize = out.iter().product();
    (0..n)
        .map(|mut flat| {
            let (mut ia, mut ib) = (0, 0);
            for axis in (0..out.len()).rev() {
                let k = flat % out[axis];
                flat /= out[axis];
                ia += k * sa[axis];
                ib += k * sb[axis];
            }
            f(a.1[ia], b.1[ib])
        })
        .collect()
}

fn binary<'a>(
    node: &Node,
    get: &dyn Fn(usize) -> Option<&'a Tensor>,
    f: impl Fn(f32, f32) -> f32 + Sync,
    g: impl Fn(i64, i64) -> i64 + Sync,
) -> Result<Tensor> {
    match (get(0), get(1)) {
        (Some(Tensor::F32 { shape: sa, data: a }), Some(Tensor::F32 { shape: sb, data: b })) => {
            let shape = broadcast(node, sa, sb)?;
            count(&shape).ok_or_else(|| at(node, "output too large"))?;
            Ok(Tensor::F32 {
                data: broadcast_apply((sa, a), (sb, b), &shape, f),
                shape,
            })
        }
        (Some(Tensor::I64 { shape: sa, data: a }), Some(Tensor::I64 { shape: sb, data: b })) => {
            let shape = broadcast(node, sa, sb)?;
            count(&shape).ok_or_else(|| at(node, "output too large"))?;
            Ok(Tensor::I64 {
                data: broadcast_apply((sa, a), (sb, b), &shape, g),
                shape,
            })
        }
        (Some(_), Some(_)) => Err(at(node, "the two inputs have different element types")),
        _ => Err(at(node, "an input is missing")),
    }
}

fn conv<'a>(node: &Node, get: &dyn Fn(usize) -> Option<&'a Tensor>) -> Result<Tensor> {
    let (xs, x) = f32s(node, get(0), "the input X")?;
    let (ws, w) = f32s(node, get(1), "the kernel W")?;
    let [n, c_in, h, width] = dims4(node, xs, "X")?;
    let [c_out, wc, kh, kw] = dims4(node, ws, "W")?;
    if wc != c_in || kh != kw {
        return Err(at(
            node,
            format!("kernel {ws:?} does not fit input {xs:?} (square kernels only)"),
        ));
    }
    let bias = match get(2) {
        Some(_) => {
            let (bs, b) = f32s(node, get(2), "the bias B")?;
            if bs != [c_out] {
                return Err(at(node, format!("bias shape {bs:?}, expected [{c_out}]")));
            }
            Some(b)
        }
        None => None,
    };
    let first = |name: &str, default: i64| node.ints(name).map_or(default, |v| v[0]);
    let s = ConvShape {
        c_in,
        h,
        w: width,
        c_out,
        k: kh,
        padding: first("pads", 0) as usize,
        pad_end: 0,
        stride: first("strides", 1).max(1) as usize,
        dilation: first("dilations", 1).max(1) as usize,
    };
    if h + 2 * s.padding < s.span() || width + 2 * s.padding < s.span() {
        return Err(at(
            node,
            format!(
                "the kernel's reach {} exceeds the padded input {xs:?}",
                s.span()
            ),
        ));
    }
    let shape = [n, c_out, s.out_h(), s.out_w()];
    let mut out = zeros(node, &shape)?;
    conv2d_into(x, n, w, bias, &s, &mut out);
    Ok(Tensor::F32 {
        shape: shape.to_vec(),
        data: out,
    })
}

/// Output length of a pooling window sweep, ONNX's rule (with `ceil_mode`, a last
/// window must start inside the input or its left padding).
fn pooled_len(len: usize, k: usize, stride: usize, pad: usize, ceil: bool) -> Option<usize> {
    let span = (len + 2 * pad).checked_sub(k)?;
    let mut out = if ceil {
        span.div_ceil(stride)
    } else {
        span / stride
    } + 1;
    if ceil && (out - 1) * stride >= len + pad {
        out -= 1;
    }
    Some(out)
}

fn max_pool<'a>(node: &Node, get: &dyn Fn(usize) -> Option<&'a Tensor>) -> Result<Tensor> {
    let (xs, x) = f32s(node, get(0), "the input X")?;
    let [n, c, h, w] = dims4(node, xs, "X")?;
    let k = node.ints("kernel_shape").unwrap_or(&[1, 1]);
    let (kh, kw) = (k[0].max(1) as usize, k[1].max(1) as usize);
    let strides = node.ints("strides").unwrap_or(&[1, 1]);
    let (sh, sw) = (
        strides[0].max(1) as usize,
        strides.get(1).copied().unwrap_or(1).max(1) as usize,
    );
    let pad = node.ints("pads").map_or(0, |p| p[0].max(0) as usize);
    let ceil = node.int("ceil_mode").unwrap_or(0) != 0;
    let (Some(ho), Some(wo)) = (
        pooled_len(h, kh, sh, pad, ceil),
        pooled_len(w, kw, sw, pad, ceil),
    ) else {
        return Err(at(
            node,
            format!("kernel {kh}x{kw} is larger than the padded input {xs:?}"),
        ));
    };
    let shape = [n, c, ho, wo];
    let mut out = zeros(node, &shape)?;
    out.par_chunks_mut(ho * wo)
        .enumerate()
        .for_each(|(plane, dst)| {
            let src = &x[plane * h * w..(plane + 1) * h * w];
            for oy in 0..ho {
                let y0 = (oy * sh) as isize - pad as isize;
                for ox in 0..wo {
                    let x0 = (ox * sw) as isize - pad as isize;
                    let mut m = f32::NEG_INFINITY;
                    for y in y0.max(0)..(y0 + kh as isize).min(h as isize) {
                        for xx in x0.max(0)..(x0 + kw as isize).min(w as isize) {
                            m = m.max(src[y as usize * w + xx as usize]);
                        }
                    }
                    dst[oy * wo + ox] = m;
                }
            }
        });
    Ok(Tensor::F32 {
        shape: shape.to_vec(),
        data: out,
    })
}

/// Where output coordinate `o` samples the input, by ONNX's coordinate transformations.
fn source_coordinate(mode: &str, o: usize, len_in: usize, len_out: usize, scale: f32) -> f32 {
    let o = o as f32;
    match mode {
        "align_corners" if len_out > 1 => o * (len_in as f32 - 1.0) / (len_out as f32 - 1.0),
        "align_corners" => 0.0,
        "asymmetric" => o / scale,
        "pytorch_half_pixel" if len_out == 1 => 0.0,
        _ => (o + 0.5) / scale - 0.5,
    }
}

/// Per output index along one axis: the two input indices and the second's weight.
fn axis_taps(
    linear: bool,
    nearest: &str,
    ctm: &str,
    len_in: usize,
    len_out: usize,
    scale: f32,
) -> Vec<(usize, usize, f32)> {
    (0..len_out)
        .map(|o| {
            let x = source_coordinate(ctm, o, len_in, len_out, scale);
            if linear {
                let x = x.clamp(0.0, (len_in - 1) as f32);
                let i0 = x.floor() as usize;
                let i1 = (i0 + 1).min(len_in - 1);
                (i0, i1, x - i0 as f32)
            } else {
                let i = match nearest {
                    "floor" => x.floor(),
                    "ceil" => x.ceil(),
                    "round_prefer_ceil" => (x + 0.5).floor(),
                    _ => (x - 0.5).ceil(),
                };
                let i = (i.max(0.0) as usize).min(len_in - 1);
                (i, i, 0.0)
            }
        })
        .collect()
}

fn resize<'a>(node: &Node, get: &dyn Fn(usize) -> Option<&'a Tensor>) -> Result<Tensor> {
    let (xs, x) = f32s(node, get(0), "the input X")?;
    let [n, c, h, w] = dims4(node, xs, "X")?;
    // Opset 11+: X, roi, scales, sizes; opset 10: X, scales.
    let (scales, sizes) = if node.inputs.len() == 2 {
        (get(1), None)
    } else {
        (get(2), get(3))
    };
    let (ho, wo, scale_h, scale_w) = if let Some(sizes) = sizes {
        let s = ints(node, Some(sizes), "sizes")?;
        if s.len() != 4 || s[0] != n as i64 || s[1] != c as i64 || s[2] < 1 || s[3] < 1 {
            return Err(at(
                node,
                format!("sizes {s:?} must keep N and C of {xs:?} and be positive"),
            ));
        }
        let (ho, wo) = (s[2] as usize, s[3] as usize);
        (ho, wo, ho as f32 / h as f32, wo as f32 / w as f32)
    } else {
        let (ss, s) = f32s(node, scales, "scales (or sizes)")?;
        if ss != [4] || s[0] != 1.0 || s[1] != 1.0 || !(s[2] > 0.0 && s[3] > 0.0) {
            return Err(at(
                node,
                format!("scales {s:?} must be [1, 1, sh, sw] with positive sh, sw"),
            ));
        }
        let ho = (h as f32 * s[2]).floor() as usize;
        let wo = (w as f32 * s[3]).floor() as usize;
        (ho.max(1), wo.max(1), s[2], s[3])
    };
    let text = |name: &str, default: &str| node.text(name).unwrap_or_else(|| default.into());
    let linear = text("mode", "nearest") == "linear";
    let ctm = text("coordinate_transformation_mode", "half_pixel");
    let nearest = text("nearest_mode", "round_prefer_floor");
    let shape = [n, c, ho, wo];
    let mut out = zeros(node, &shape)?;
    let rows = axis_taps(linear, &nearest, &ctm, h, ho, scale_h);
    let cols = axis_taps(linear, &nearest, &ctm, w, wo, scale_w);
    out.par_chunks_mut(ho * wo)
        .enumerate()
        .for_each(|(plane, dst)| {
            let src = &x[plane * h * w..(plane + 1) * h * w];
            for (oy, &(y0, y1, fy)) in rows.iter().enumerate() {
                let (r0, r1) = (&src[y0 * w..(y0 + 1) * w], &src[y1 * w..(y1 + 1) * w]);
                for (d, &(x0, x1, fx)) in dst[oy * wo..(oy + 1) * wo].iter_mut().zip(&cols) {
                    let top = r0[x0] + (r0[x1] - r0[x0]) * fx;
                    let bottom = r1[x0] + (r1[x1] - r1[x0]) * fx;
                    *d = top + (bottom - top) * fy;
                }
            }
        });
    Ok(Tensor::F32 {
        shape: shape.to_vec(),
        data: out,
    })
}

fn axis(node: &Node, a: i64, rank: usize) -> Result<usize> {
    let r = rank as i64;
    if a < -r || a >= r.max(1) {
        return Err(at(node, format!("axis {a} is outside rank {rank}")));
    }
    Ok(if a < 0 { (a + r) as usize } else { a as usize })
}

/// Concatenation along an axis of f32 or i64 tensors of the same rank.
fn concat<'a>(node: &Node, get: &dyn Fn(usize) -> Option<&'a Tensor>) -> Result<Tensor> {
    let parts: Vec<&Tensor> = (0..node.inputs.len()).filter_map(get).collect();
    let first = parts.first().ok_or_else(|| at(node, "no inputs"))?;
    let rank = first.shape().len();
    let ax = axis(node, node.int("axis").unwrap_or(0), rank)?;
    let mut shape = first.shape().to_vec();
    shape[ax] = 0;
    for p in &parts {
        let s = p.shape();
        if s.len() != rank || (0..rank).any(|i| i != ax && s[i] != first.shape()[i]) {
            return Err(at(
                node,
                format!(
                    "input shapes {:?} and {s:?} do not concatenate on axis {ax}",
                    first.shape()
                ),
            ));
        }
        shape[ax] += s[ax];
    }
    count(&shape).ok_or_else(|| at(node, "output too large"))?;
    let outer: usize = shape[..ax].iter().product();
    fn gather<T: Copy + Send + Sync + Default>(
        parts: &[(&[usize], &[T])],
        outer: usize,
        ax: usize,
    ) -> Vec<T> {
        let blocks: Vec<usize> = parts
            .iter()
            .map(|(s, _)| s[ax..].iter().product())
            .collect();
        let row: usize = blocks.iter().sum();
        let mut out = vec![T::default(); outer * row];
        let mut at = 0;
        for o in 0..outer {
            for ((_, d), &block) in parts.iter().zip(&blocks) {
                // Activations are large: the copy runs in parallel chunks.
                out[at..at + block]
                    .par_chunks_mut(1 << 16)
                    .zip(d[o * block..(o + 1) * block].par_chunks(1 << 16))
                    .for_each(|(dst, src)| dst.copy_from_slice(src));
                at += block;
            }
        }
        out
    }
    match first {
        Tensor::F32 { .. } => {
            let p: Vec<(&[usize], &[f32])> = parts
                .iter()
                .map(|t| f32s(node, Some(t), "an input"))
                .collect::<Result<_>>()?;
            Ok(Tensor::F32 {
                data: gather(&p, outer, ax),
                shape,
            })
        }
        Tensor::I64 { .. } => {
            let p: Vec<(&[usize], &[i64])> = parts
                .iter()
                .map(|t| match t {
                    Tensor::I64 { shape, data } => Ok((shape.as_slice(), data.as_slice())),
                    _ => Err(at(node, "inputs mix element types")),
                })
                .collect::<Result<_>>()?;
            Ok(Tensor::I64 {
                data: gather(&p, outer, ax),
                shape,
            })
        }
    }
}

/// ONNX Slice (opset 10+): data, starts, ends, optional axes and steps.
fn slice<'a>(node: &Node, get: &dyn Fn(usize) -> Option<&'a Tensor>) -> Result<Tensor> {
    let data = get(0).ok_or_else(|| at(node, "data is missing"))?;
    let shape = data.shape().to_vec();
    let rank = shape.len();
    let starts = ints(node, get(1), "starts")?;
    let ends = ints(node, get(2), "ends")?;
    let axes = match get(3) {
        Some(t) => ints(node, Some(t), "axes")?,
        None => (0..starts.len() as i64).collect(),
    };
    let steps = match get(4) {
        Some(t) => ints(node, Some(t), "steps")?,
        None => vec![1; starts.len()],
    };
    if ends.len() != starts.len() || axes.len() != starts.len() || steps.len() != starts.len() {
        return Err(at(node, "starts, ends, axes and steps differ in length"));
    }
    // Per axis: first index, step and count.
    let mut ranges: Vec<(i64, i64, usize)> = shape.iter().map(|&d| (0, 1, d)).collect();
    for i in 0..starts.len() {
        let a = axis(node, axes[i], rank)?;
        let d = shape[a] as i64;
        let step = steps[i];
        if step == 0 {
            return Err(at(node, "a step of 0"));
        }
        let norm = |v: i64| if v < 0 { v + d } else { v };
        let (start, end) = if step > 0 {
            (norm(starts[i]).clamp(0, d), norm(ends[i]).clamp(0, d))
        } else {
            (
                norm(starts[i]).clamp(-1, d - 1),
                norm(ends[i]).clamp(-1, d - 1),
            )
        };
        let len = if step > 0 {
            ((end - start).max(0) + step - 1) / step
        } else {
            ((start - end).max(0) + (-step) - 1) / (-step)
        };
        ranges[a] = (start, step, len as usize);
    }
    let out_shape: Vec<usize> = ranges.iter().map(|r| r.2).collect();
    let n = count(&out_shape).ok_or_else(|| at(node, "output too large"))?;
    let mut strides = vec![1usize; rank];
    for i in (0..rank.saturating_sub(1)).rev() {
        strides[i] = strides[i + 1] * shape[i + 1];
    }
    let index = |mut flat: usize| -> usize {
        let mut src = 0i64;
        for a in (0..rank).rev() {
            let k = flat % out_shape[a].max(1);
            flat /= out_shape[a].max(1);
            src += (ranges[a].0 + k as i64 * ranges[a].1) * strides[a] as i64;
        }
        src as usize
    };
    Ok(match data {
        Tensor::F32 { data, .. } => Tensor::F32 {
            data: (0..n).map(|i| data[index(i)]).collect(),
            shape: out_shape,
        },
        Tensor::I64 { data, .. } => Tensor::I64 {
            data: (0..n).map(|i| data[index(i)]).collect(),
            shape: out_shape,
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::onnx::{decode_model, write};

    fn node(
        op: &str,
        inputs: &[&str],
        outputs: &[&str],
        attributes: Vec<(&str, Attribute)>,
    ) -> Node {
        Node {
            name: format!("{op}_{}", outputs[0]),
            op_type: op.into(),
            inputs: inputs.iter().map(|s| s.to_string()).collect(),
            outputs: outputs.iter().map(|s| s.to_string()).collect(),
            attributes: attributes
                .into_iter()
                .map(|(k, v)| (k.to_string(), v))
                .collect(),
            ..Node::default()
        }
    }

    fn f32s(shape: &[usize], data: Vec<f32>) -> Tensor {
        Tensor::F32 {
            shape: shape.to_vec(),
            data,
        }
    }

    fn i64s(data: Vec<i64>) -> Tensor {
        Tensor::I64 {
            shape: vec![data.len()],
            data,
        }
    }

    fn run(bytes: &[u8], x: Tensor) -> Vec<(String, Tensor)> {
        Graph::new(decode_model(bytes).unwrap())
            .unwrap()
            .run(vec![("x".into(), x)])
            .unwrap()
    }

    /// A 4×4 image through a written model: a 3×3 box-sum convolution (padding 1) plus
    /// a broadcast bias, ReLU, 2×2 max pooling, nearest upsampling back to 4×4 with
    /// `align_corners` sizes from Shape/Slice/Concat, and a reversed Slice; every value
    /// checked by hand.
    #[test]
    fn a_written_model_runs_as_defined() {
        let nodes = vec![
            node(
                "Conv",
                &["x", "box", ""],
                &["c"],
                vec![
                    ("pads", Attribute::Ints(vec![1; 4])),
                    ("kernel_shape", Attribute::Ints(vec![3, 3])),
                ],
            ),
            node("Add", &["c", "minus"], &["a"], vec![]),
            node("Relu", &["a"], &["r"], vec![]),
            node(
                "MaxPool",
                &["r"],
                &["p"],
                vec![
                    ("kernel_shape", Attribute::Ints(vec![2, 2])),
                    ("strides", Attribute::Ints(vec![2, 2])),
                ],
            ),
            node("Shape", &["x"], &["s"], vec![]),
            node("Slice", &["s", "two", "four"], &["hw"], vec![]),
            node("Slice", &["s", "zero", "two"], &["nc"], vec![]),
            node(
                "Concat",
                &["nc", "hw"],
                &["sizes"],
                vec![("axis", Attribute::Int(0))],
            ),
            node(
                "Resize",
                &["p", "", "", "sizes"],
                &["u"],
                vec![
                    ("mode", Attribute::Bytes(b"nearest".to_vec())),
                    (
                        "coordinate_transformation_mode",
                        Attribute::Bytes(b"asymmetric".to_vec()),
                    ),
                    ("nearest_mode", Attribute::Bytes(b"floor".to_vec())),
                ],
            ),
            node(
                "Slice",
                &["u", "last", "before_first", "three", "minus_one"],
                &["flipped"],
                vec![],
            ),
        ];
        let initializers = [
            ("box", f32s(&[1, 1, 3, 3], vec![1.0; 9])),
            ("minus", f32s(&[1], vec![-10.0])),
            ("zero", i64s(vec![0])),
            ("two", i64s(vec![2])),
            ("four", i64s(vec![4])),
            ("three", i64s(vec![3])),
            ("last", i64s(vec![-1])),
            ("before_first", i64s(vec![i64::MIN])),
            ("minus_one", i64s(vec![-1])),
        ];
        let bytes = write::model(
            13,
            &nodes,
            &initializers,
            &[("x", &[1, 1, 4, 4])],
            &[("u", &[1, 1, 4, 4]), ("flipped", &[1, 1, 4, 4])],
        );
        let x: Vec<f32> = (0..16).map(|v| v as f32).collect();
        let out = run(&bytes, f32s(&[1, 1, 4, 4], x.clone()));
        // The box sums of x (zero padding), minus 10, clamped at 0, pooled 2×2.
        let sum = |cx: i64, cy: i64| -> f32 {
            let mut s = 0.0;
            for y in cy - 1..=cy + 1 {
                for xx in cx - 1..=cx + 1 {
                    if (0..4).contains(&y) && (0..4).contains(&xx) {
                        s += x[(y * 4 + xx) as usize];
                    }
                }
            }
            (s - 10.0).max(0.0)
        };
        let pooled = |px: i64, py: i64| {
            [(0, 0), (1, 0), (0, 1), (1, 1)]
                .iter()
                .map(|(dx, dy)| sum(2 * px + dx, 2 * py + dy))
                .fold(f32::MIN, f32::max)
        };
        let Tensor::F32 { shape, data } = &out[0].1 else {
            panic!()
        };
        assert_eq!(shape, &vec![1, 1, 4, 4]);
        for y in 0..4 {
            for xx in 0..4 {
                assert_eq!(
                    data[y * 4 + xx],
                    pooled(xx as i64 / 2, y as i64 / 2),
                    "u at {xx},{y}"
                );
            }
        }
        let Tensor::F32 { data: flipped, .. } = &out[1].1 else {
            panic!()
        };
        for y in 0..4 {
            for xx in 0..4 {
                assert_eq!(
                    flipped[y * 4 + xx],
                    data[y * 4 + 3 - xx],
                    "flipped at {xx},{y}"
                );
            }
        }
    }

    /// Linear resizing with half-pixel centres: a 1×2 ramp doubled to 1×4.
    #[test]
    fn linear_resize_uses_half_pixel_centres() {
        let nodes = vec![node(
            "Resize",
            &["x", "", "scales"],
            &["y"],
            vec![("mode", Attribute::Bytes(b"linear".to_vec()))],
        )];
        let bytes = write::model(
            13,
            &nodes,
            &[("scales", f32s(&[4], vec![1.0, 1.0, 1.0, 2.0]))],
            &[("x", &[1, 1, 1, 2])],
            &[("y", &[1, 1, 1, 4])],
        );
        let out = run(&bytes, f32s(&[1, 1, 1, 2], vec![0.0, 4.0]));
        // Output x samples input (x + 0.5) / 2 − 0.5, clamped: −0.25, 0.25, 0.75, 1.25.
        assert_eq!(out[0].1, f32s(&[1, 1, 1, 4], vec![0.0, 1.0, 3.0, 4.0]));
    }

    #[test]
    fn unsupported_graphs_are_refused_by_name() {
        let gemm = write::model(
            13,
            &[node("Gemm", &["x", "x"], &["y"], vec![])],
            &[],
            &[("x", &[2, 2])],
            &[("y", &[2, 2])],
        );
        let err = Graph::new(decode_model(&gemm).unwrap())
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("\"Gemm_y\" (Gemm)") && err.contains("not supported"),
            "{err}"
        );
        let grouped = write::model(
            13,
            &[node(
                "Conv",
                &["x", "w"],
                &["y"],
                vec![("group", Attribute::Int(2))],
            )],
            &[("w", f32s(&[2, 1, 1, 1], vec![1.0, 1.0]))],
            &[("x", &[1, 2, 2, 2])],
            &[("y", &[1, 2, 2, 2])],
        );
        let err = Graph::new(decode_model(&grouped).unwrap())
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("grouped"), "{err}");
        let dangling = write::model(
            13,
            &[node("Relu", &["nowhere"], &["y"], vec![])],
            &[],
            &[("x", &[1])],
            &[("y", &[1])],
        );
        let err = Graph::new(decode_model(&dangling).unwrap())
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("\"nowhere\""), "{err}");
        // A wrong input shape is named before anything runs.
        let relu = write::model(
            13,
            &[node("Relu", &["x"], &["y"], vec![])],
            &[],
            &[("x", &[1, 3])],
            &[("y", &[1, 3])],
        );
        let graph = Graph::new(decode_model(&relu).unwrap()).unwrap();
        let err = graph
            .run(vec![("x".into(), f32s(&[1, 4], vec![0.0; 4]))])
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("[1, 4]"), "{err}");
    }
}
