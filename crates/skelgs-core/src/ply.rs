//! Standard 3DGS PLY files (`docs/formats.md`, "Gaussians: the 3DGS PLY").
//!
//! Reading accepts binary little-endian and ASCII files, any property order, unknown
//! properties and elements (skipped), and infers the SH degree from the `f_rest` count.
//! Writing always produces binary little-endian in the property order of
//! `docs/formats.md`.

use std::path::Path;

use crate::error::{CoreError, Result};
use crate::gaussians::{sh_coeffs, Gaussians, MAX_SH_DEGREE};
use crate::io;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Format {
    BinaryLittleEndian,
    Ascii,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Option<Scalar> {
        Some(match name {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    /// Reads one little-endian value; `bytes` holds at least `size()` bytes.
    fn read_le(self, b: &[u8]) -> f64 {
        match self {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F64 => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
        }
    }
}

#[derive(Clone, Debug)]
enum PropertyKind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

#[derive(Clone, Debug)]
struct Property {
    name: String,
    kind: PropertyKind,
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: usize,
    properties: Vec<Property>,
}

impl Element {
    /// The fewest bytes one binary row can take (a list at least its count).
    fn min_row_bytes(&self) -> usize {
        self.properties
            .iter()
            .map(|p| match p.kind {
                PropertyKind::Scalar(s) => s.size(),
                PropertyKind::List { count, .. } => count.size(),
            })
            .sum()
    }

    /// The size of every binary row when the element has no list property.
    fn fixed_row_bytes(&self) -> Option<usize> {
        self.properties
            .iter()
            .map(|p| match p.kind {
                PropertyKind::Scalar(s) => Some(s.size()),
                PropertyKind::List { .. } => None,
            })
            .sum()
    }
}

impl Scalar {
    fn is_integer(self) -> bool {
        !matches!(self, Scalar::F32 | Scalar::F64)
    }

    fn name(self) -> &'static str {
        match self {
            Scalar::I8 => "char",
            Scalar::U8 => "uchar",
            Scalar::I16 => "short",
            Scalar::U16 => "ushort",
            Scalar::I32 => "int",
            Scalar::U32 => "uint",
            Scalar::F32 => "float",
            Scalar::F64 => "double",
        }
    }
}

struct Header {
    format: Format,
    elements: Vec<Element>,
    /// Byte offset of the body.
    body_start: usize,
}

fn parse_header(path: &Path, bytes: &[u8]) -> Result<Header> {
    use crate::limits::{MAX_PLY_ELEMENT_ROWS, MAX_PLY_HEADER_BYTES};
    let err = |message: String| CoreError::Ply {
        path: path.into(),
        message,
    };
    if !bytes.starts_with(b"ply\n") && !bytes.starts_with(b"ply\r\n") {
        return Err(err("not a PLY file (it does not start with 'ply')".into()));
    }
    let end_marker = b"\nend_header";
    let window = &bytes[..bytes.len().min(MAX_PLY_HEADER_BYTES + end_marker.len() + 2)];
    let end = window
        .windows(end_marker.len())
        .position(|w| w == end_marker)
        .map(|p| p + 1)
        .ok_or_else(|| {
            if bytes.len() > window.len() {
                err(format!(
                    "PLY header has no 'end_header' line within its first {MAX_PLY_HEADER_BYTES} bytes ({})",
                    crate::limit_text!(MAX_PLY_HEADER_BYTES)
                ))
            } else {
                err("PLY header has no 'end_header' line".into())
            }
        })?;
    let mut body_start = end + b"end_header".len();
    if bytes.get(body_start) == Some(&b'\r') {
        body_start += 1;
    }
    if bytes.get(body_start) != Some(&b'\n') {
        return Err(err("'end_header' is not followed by a newline".into()));
    }
    body_start += 1;
    let text = std::str::from_utf8(&bytes[..end])
        .map_err(|_| err("PLY header is not valid text".into()))?;

    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    for (n, line) in text.lines().enumerate().skip(1) {
        let words: Vec<&str> = line.split_whitespace().collect();
        let at = |m: String| err(format!("header line {}: {m}", n + 1));
        let new_property = |elements: &mut Vec<Element>, name: &str, kind: PropertyKind| {
            let element = elements
                .last_mut()
                .ok_or_else(|| at("property before any element".into()))?;
            if element.properties.iter().any(|p| p.name == name) {
                return Err(at(format!(
                    "property '{name}' of element '{}' is declared twice",
                    element.name
                )));
            }
            element.properties.push(Property {
                name: name.to_string(),
                kind,
            });
            Ok(())
        };
        match words.as_slice() {
            [] => {}
            ["comment", ..] | ["obj_info", ..] => {}
            ["format", kind, version] => {
                if format.is_some() {
                    return Err(at("a second 'format' line".into()));
                }
                if *version != "1.0" {
                    return Err(at(format!("PLY version '{version}', expected 1.0")));
                }
                format =
                    Some(match *kind {
                        "binary_little_endian" => Format::BinaryLittleEndian,
                        "ascii" => Format::Ascii,
                        "binary_big_endian" => return Err(at(
                            "big-endian PLY is not supported; convert it to binary_little_endian"
                                .into(),
                        )),
                        other => return Err(at(format!("unknown PLY format '{other}'"))),
                    });
            }
            ["element", name, count] => {
                let count: u64 = count.parse().map_err(|_| {
                    at(format!(
                        "element '{name}' count '{count}' is not a non-negative integer"
                    ))
                })?;
                if count > MAX_PLY_ELEMENT_ROWS {
                    return Err(at(format!(
                        "element '{name}' count {count} is above {}",
                        crate::limit_text!(MAX_PLY_ELEMENT_ROWS)
                    )));
                }
                if elements.iter().any(|e| e.name == *name) {
                    return Err(at(format!("element '{name}' is declared twice")));
                }
                elements.push(Element {
                    name: name.to_string(),
                    count: count as usize,
                    properties: Vec::new(),
                });
            }
            ["property", "list", count, item, name] => {
                let count =
                    Scalar::parse(count).ok_or_else(|| at(format!("unknown type '{count}'")))?;
                if !count.is_integer() {
                    return Err(at(format!(
                        "list property '{name}' has count type {}, expected an integer type",
                        count.name()
                    )));
                }
                let item =
                    Scalar::parse(item).ok_or_else(|| at(format!("unknown type '{item}'")))?;
                new_property(&mut elements, name, PropertyKind::List { count, item })?;
            }
            ["property", ty, name] => {
                let ty = Scalar::parse(ty).ok_or_else(|| at(format!("unknown type '{ty}'")))?;
                new_property(&mut elements, name, PropertyKind::Scalar(ty))?;
            }
            _ => return Err(at(format!("cannot parse '{line}'"))),
        }
    }
    let format = format.ok_or_else(|| err("PLY header has no 'format' line".into()))?;
    Ok(Header {
        format,
        elements,
        body_start,
    })
}

/// Where each Gaussian field is found among the vertex properties.
struct Layout {
    sh_degree: u32,
    /// Property index for each of the 3 + 3 + 1 + 3 + 4 fixed fields.
    xyz: [usize; 3],
    dc: [usize; 3],
    opacity: usize,
    scale: [usize; 3],
    rot: [usize; 4],
    /// Property index of `f_rest_j`, in j order.
    rest: Vec<usize>,
}

fn vertex_layout(path: &Path, element: &Element) -> Result<Layout> {
    let err = |message: String| CoreError::Ply {
        path: path.into(),
        message,
    };
    let find = |name: &str| -> Result<usize> {
        let i = element
            .properties
            .iter()
            .position(|p| p.name == name)
            .ok_or_else(|| err(format!("vertex property '{name}' is missing")))?;
        match element.properties[i].kind {
            PropertyKind::Scalar(Scalar::F32 | Scalar::F64) => Ok(i),
            PropertyKind::Scalar(s) => Err(err(format!(
                "vertex property '{name}' has type {}, expected float or double (the Gaussian \
                 properties are raw float parameters)",
                s.name()
            ))),
            PropertyKind::List { .. } => Err(err(format!(
                "vertex property '{name}' is a list, expected a float"
            ))),
        }
    };
    fn fixed<const N: usize>(
        find: impl Fn(&str) -> Result<usize>,
        prefix: &str,
    ) -> Result<[usize; N]> {
        let mut out = [0; N];
        for (j, slot) in out.iter_mut().enumerate() {
            *slot = find(&format!("{prefix}{j}"))?;
        }
        Ok(out)
    }
    let rest_count = element
        .properties
        .iter()
        .filter(|p| p.name.starts_with("f_rest_"))
        .count();
    let sh_degree = (0..=MAX_SH_DEGREE)
        .find(|&d| 3 * (sh_coeffs(d) - 1) == rest_count)
        .ok_or_else(|| {
            err(format!(
                "{rest_count} f_rest properties match no SH degree (expected 0, 9, 24 or 45)"
            ))
        })?;
    Ok(Layout {
        sh_degree,
        xyz: [find("x")?, find("y")?, find("z")?],
        dc: fixed(find, "f_dc_")?,
        opacity: find("opacity")?,
        scale: fixed(find, "scale_")?,
        rot: fixed(find, "rot_")?,
        rest: (0..rest_count)
            .map(|j| find(&format!("f_rest_{j}")))
            .collect::<Result<_>>()?,
    })
}

/// Reads rows of one element of a binary body.
struct BinaryReader<'a> {
    path: &'a Path,
    element: &'a Element,
}

impl BinaryReader<'_> {
    fn err(&self, message: String) -> CoreError {
        CoreError::Ply {
            path: self.path.into(),
            message,
        }
    }

    /// Reads row `row` at `offset` into `values` (NaN for lists); returns the new offset.
    fn row(&self, body: &[u8], mut offset: usize, row: usize, values: &mut [f64]) -> Result<usize> {
        for (slot, p) in values.iter_mut().zip(&self.element.properties) {
            match p.kind {
                PropertyKind::Scalar(s) => {
                    *slot = s.read_le(self.take(body, offset, s.size())?);
                    offset += s.size();
                }
                PropertyKind::List { count, item } => {
                    let n = count.read_le(self.take(body, offset, count.size())?);
                    offset += count.size();
                    let len = list_len(n).map_err(|m| {
                        self.err(format!(
                            "element '{}' row {row}: list property '{}' {m}",
                            self.element.name, p.name
                        ))
                    })? * item.size();
                    self.take(body, offset, len)?;
                    offset += len;
                    *slot = f64::NAN;
                }
            }
        }
        Ok(offset)
    }

    fn take<'b>(&self, body: &'b [u8], offset: usize, len: usize) -> Result<&'b [u8]> {
        offset
            .checked_add(len)
            .and_then(|end| body.get(offset..end))
            .ok_or_else(|| {
                self.err(format!(
                    "file is truncated: element '{}' needs more data than the {} bytes after the header",
                    self.element.name,
                    body.len()
                ))
            })
    }
}

/// A list length read from a file: a non-negative integer up to the limit.
fn list_len(n: f64) -> std::result::Result<usize, String> {
    use crate::limits::MAX_PLY_LIST_LEN;
    if !(n >= 0.0 && n.fract() == 0.0) {
        return Err(format!("has length {n}, expected a non-negative integer"));
    }
    if n > MAX_PLY_LIST_LEN as f64 {
        return Err(format!(
            "has length {n}, above {}",
            crate::limit_text!(MAX_PLY_LIST_LEN)
        ));
    }
    Ok(n as usize)
}

/// Reads a 3DGS PLY file.
pub fn read_ply(path: &Path) -> Result<Gaussians> {
    let bytes = io::read_file(path)?;
    parse_ply(path, &bytes)
}

/// Collects the Gaussians row by row.
struct Builder<'a> {
    path: &'a Path,
    vertex: &'a Element,
    layout: Layout,
    k: usize,
    g: Gaussians,
}

impl Builder<'_> {
    /// Room for `n` Gaussians. The count is bounded by the data present, but the arrays
    /// are about as large again as the file already in memory, so the reservation is
    /// fallible: a cloud that does not fit is a named error, not an abort.
    fn reserve(&mut self, n: usize) -> Result<()> {
        let per = 3 + 4 + 3 + 1 + 3 * self.k;
        let g = &mut self.g;
        let ok = g.means.try_reserve_exact(3 * n).is_ok()
            && g.quats.try_reserve_exact(4 * n).is_ok()
            && g.log_scales.try_reserve_exact(3 * n).is_ok()
            && g.opacity_logits.try_reserve_exact(n).is_ok()
            && g.sh.try_reserve_exact(3 * self.k * n).is_ok();
        if ok {
            return Ok(());
        }
        *g = Gaussians::new(g.sh_degree);
        Err(CoreError::Ply {
            path: self.path.into(),
            message: format!(
                "element 'vertex' has {n} rows: their {} bytes of Gaussians do not fit in memory",
                n as u128 * per as u128 * 4
            ),
        })
    }

    /// Adds vertex `i` from its property values.
    fn push(&mut self, i: usize, v: &[f64]) -> Result<()> {
        use crate::limits::{MAX_WORLD_COORDINATE, OPACITY_LOGIT_INFINITY};
        let layout = &self.layout;
        let get = |p: usize| -> Result<f32> {
            let x = v[p];
            let name = &self.vertex.properties[p].name;
            let err = |m: String| CoreError::Ply {
                path: self.path.into(),
                message: format!("vertex {i}: property '{name}' {m}"),
            };
            if x.is_infinite() && p == layout.opacity {
                // An opacity of exactly 1 or 0 (a logit of ±inf).
                return Ok(OPACITY_LOGIT_INFINITY.copysign(x as f32));
            }
            if !x.is_finite() {
                return Err(err(format!("is not finite ({x})")));
            }
            let y = x as f32;
            if !y.is_finite() {
                return Err(err(format!("= {x:e} is out of the float32 range")));
            }
            Ok(y)
        };
        let g = &mut self.g;
        for &p in &layout.xyz {
            let x = get(p)?;
            if x.abs() > MAX_WORLD_COORDINATE {
                return Err(CoreError::Ply {
                    path: self.path.into(),
                    message: format!(
                        "vertex {i}: property '{}' = {x:e} is beyond ±{MAX_WORLD_COORDINATE:e}, {}",
                        self.vertex.properties[p].name,
                        crate::limit_text!(MAX_WORLD_COORDINATE)
                    ),
                });
            }
            g.means.push(x);
        }
        for &p in &layout.rot {
            g.quats.push(get(p)?);
        }
        for &p in &layout.scale {
            g.log_scales.push(get(p)?);
        }
        g.opacity_logits.push(get(layout.opacity)?);
        for c in 0..3 {
            g.sh.push(get(layout.dc[c])?);
        }
        // sh is [K,3] coefficient-major; f_rest is channel-major: f_rest[c*(K-1) + k-1].
        let k = self.k;
        for kk in 1..k {
            for c in 0..3 {
                g.sh.push(get(layout.rest[c * (k - 1) + kk - 1])?);
            }
        }
        Ok(())
    }
}

/// Parses 3DGS PLY bytes; `path` names the source in errors.
///
/// Every element count is checked against the data present before anything is sized
/// from it (binary: the bytes after the header; ASCII: the rows present, and
/// [`crate::limits::MAX_PLY_ELEMENT_ROWS`] for both), and data after the last element
/// is refused. An opacity logit of ±inf is read as ±[`crate::limits::OPACITY_LOGIT_INFINITY`];
/// every other value must be finite, and a mean within
/// ±[`crate::limits::MAX_WORLD_COORDINATE`] (as cameras are): beyond, squaring it in the
/// projection overflows float32.
pub fn parse_ply(path: &Path, bytes: &[u8]) -> Result<Gaussians> {
    let err = |message: String| CoreError::Ply {
        path: path.into(),
        message,
    };
    let header = parse_header(path, bytes)?;
    let vertex_index = header
        .elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| err("PLY has no 'vertex' element".into()))?;
    let vertex = &header.elements[vertex_index];
    let layout = vertex_layout(path, vertex)?;
    let n = vertex.count;
    let k = sh_coeffs(layout.sh_degree);
    let body = &bytes[header.body_start..];
    let np = vertex.properties.len();
    let mut builder = Builder {
        path,
        vertex,
        g: Gaussians::new(layout.sh_degree),
        layout,
        k,
    };
    let mut row = vec![0.0f64; np];

    match header.format {
        Format::BinaryLittleEndian => {
            let mut offset = 0usize;
            for (ei, element) in header.elements.iter().enumerate() {
                let reader = BinaryReader { path, element };
                let left = body.len() - offset;
                let min_row = element.min_row_bytes();
                let need = element.count.saturating_mul(min_row);
                if need > left {
                    return Err(err(format!(
                        "file is truncated: element '{}' declares {} rows of at least {min_row} bytes ({need} bytes), {left} bytes are left after the header{}",
                        element.name,
                        element.count,
                        if ei > 0 { " and the elements before it" } else { "" }
                    )));
                }
                if ei == vertex_index {
                    // The count is now bounded by the bytes present.
                    builder.reserve(n)?;
                    for i in 0..n {
                        offset = reader.row(body, offset, i, &mut row)?;
                        builder.push(i, &row)?;
                    }
                } else if let Some(stride) = element.fixed_row_bytes() {
                    offset += stride * element.count;
                } else {
                    let mut scratch = vec![0.0; element.properties.len()];
                    for r in 0..element.count {
                        offset = reader.row(body, offset, r, &mut scratch)?;
                    }
                }
            }
            if offset != body.len() {
                let last = header.elements.last().map_or("", |e| e.name.as_str());
                return Err(err(format!(
                    "{} trailing bytes after the last element '{last}': the header's counts describe {offset} bytes of data, the file holds {} (is an element count too low?)",
                    body.len() - offset,
                    body.len()
                )));
            }
        }
        Format::Ascii => {
            let text = std::str::from_utf8(body)
                .map_err(|_| err("ASCII PLY body is not valid text".into()))?;
            let mut lines = text.lines().filter(|l| !l.trim().is_empty());
            // At most one row per line present.
            builder.reserve(n.min(text.len() / (2 * np.max(1))))?;
            for (ei, element) in header.elements.iter().enumerate() {
                if element.properties.is_empty() {
                    continue;
                }
                let is_vertex = ei == vertex_index;
                let mut scratch = vec![0.0; element.properties.len()];
                for r in 0..element.count {
                    let line = lines.next().ok_or_else(|| {
                        if is_vertex {
                            err(format!("file is truncated: vertex {r} of {n} is missing"))
                        } else {
                            err(format!(
                                "file is truncated inside element '{}': row {r} of {} is missing",
                                element.name, element.count
                            ))
                        }
                    })?;
                    let what = if is_vertex {
                        format!("vertex {r}")
                    } else {
                        format!("element '{}' row {r}", element.name)
                    };
                    let values = if is_vertex { &mut row } else { &mut scratch };
                    ascii_row(path, element, &what, line, values)?;
                    if is_vertex {
                        builder.push(r, &row)?;
                    }
                }
            }
            if let Some(extra) = lines.next() {
                let more = 1 + lines.count();
                let last = header.elements.last().map_or("", |e| e.name.as_str());
                let mut shown: String = extra.chars().take(40).collect();
                if shown.len() < extra.len() {
                    shown.push('…');
                }
                return Err(err(format!(
                    "{more} trailing line{} after the last element '{last}' (first: '{shown}'; is an element count too low?)",
                    if more == 1 { "" } else { "s" }
                )));
            }
        }
    }
    Ok(builder.g)
}

/// Parses one ASCII row of `element` into `values` (NaN for lists).
fn ascii_row(
    path: &Path,
    element: &Element,
    what: &str,
    line: &str,
    values: &mut [f64],
) -> Result<()> {
    let err = |message: String| CoreError::Ply {
        path: path.into(),
        message: format!("{what}: {message}"),
    };
    let mut words = line.split_whitespace();
    let mut next = || -> Result<f64> {
        let w = words.next().ok_or_else(|| err("too few values".into()))?;
        w.parse::<f64>()
            .map_err(|_| err(format!("'{w}' is not a number")))
    };
    for (slot, p) in values.iter_mut().zip(&element.properties) {
        match p.kind {
            PropertyKind::Scalar(_) => *slot = next()?,
            PropertyKind::List { .. } => {
                let count = list_len(next()?)
                    .map_err(|m| err(format!("list property '{}' {m}", p.name)))?;
                for _ in 0..count {
                    next()?;
                }
                *slot = f64::NAN;
            }
        }
    }
    if words.next().is_some() {
        return Err(err(format!(
            "more values than the {} properties of element '{}'",
            element.properties.len(),
            element.name
        )));
    }
    Ok(())
}

/// The property names of `docs/formats.md`, in order, for a degree.
pub fn property_names(sh_degree: u32) -> Vec<String> {
    let k = sh_coeffs(sh_degree);
    let mut names: Vec<String> = [
        "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    names.extend((0..3 * (k - 1)).map(|j| format!("f_rest_{j}")));
    names.push("opacity".into());
    names.extend((0..3).map(|j| format!("scale_{j}")));
    names.extend((0..4).map(|j| format!("rot_{j}")));
    names
}

/// Encodes Gaussians as binary little-endian PLY in the property order of
/// `docs/formats.md`.
pub fn encode_ply(g: &Gaussians) -> Result<Vec<u8>> {
    g.validate()?;
    let names = property_names(g.sh_degree);
    let mut out = String::from("ply\nformat binary_little_endian 1.0\ncomment written by skelgs\n");
    out.push_str(&format!("element vertex {}\n", g.len()));
    for name in &names {
        out.push_str(&format!("property float {name}\n"));
    }
    out.push_str("end_header\n");
    let k = g.sh_coeffs();
    let mut bytes = out.into_bytes();
    bytes.reserve(g.len() * names.len() * 4);
    let mut put = |x: f32| bytes.extend_from_slice(&x.to_le_bytes());
    for i in 0..g.len() {
        g.means[3 * i..3 * i + 3].iter().for_each(|&x| put(x));
        (0..3).for_each(|_| put(0.0));
        let sh = g.sh_of(i);
        (0..3).for_each(|c| put(sh[c]));
        for c in 0..3 {
            for kk in 1..k {
                put(sh[3 * kk + c]);
            }
        }
        put(g.opacity_logits[i]);
        g.log_scales[3 * i..3 * i + 3].iter().for_each(|&x| put(x));
        g.quats[4 * i..4 * i + 4].iter().for_each(|&x| put(x));
    }
    Ok(bytes)
}

/// Writes Gaussians to a standard 3DGS PLY file, atomically.
pub fn write_ply(path: &Path, g: &Gaussians) -> Result<()> {
    io::write_atomic(path, &encode_ply(g)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene;

    fn p() -> &'static Path {
        Path::new("test.ply")
    }

    fn header(props: &[&str], n: usize) -> String {
        let mut h = format!("ply\nformat binary_little_endian 1.0\nelement vertex {n}\n");
        for name in props {
            h.push_str(&format!("property float {name}\n"));
        }
        h + "end_header\n"
    }

    #[test]
    fn round_trip_every_degree() {
        for degree in 0..=3 {
            let g = scene::random_ball(57, degree, 7);
            let bytes = encode_ply(&g).unwrap();
            let back = parse_ply(p(), &bytes).unwrap();
            assert_eq!(back, g, "degree {degree}");
        }
    }

    #[test]
    fn any_order_unknown_properties_and_ascii() {
        // Shuffled properties, an unknown scalar and an unknown list, plus a face element.
        let names = [
            "rot_3", "opacity", "z", "x", "y", "f_dc_2", "f_dc_1", "f_dc_0", "scale_0", "scale_1",
            "scale_2", "rot_0", "rot_1", "rot_2",
        ];
        let mut text = String::from("ply\nformat ascii 1.0\nelement vertex 2\n");
        for name in names {
            text.push_str(&format!("property float {name}\n"));
        }
        text.push_str("property uchar red\nproperty list uchar int tags\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n");
        text.push_str("0.4 1.5 3 1 2 0.3 0.2 0.1 -1 -2 -3 1 0.1 0.2 7 2 5 6\n");
        text.push_str("0.0 0.0 0 0 0 0 0 0 0 0 0 1 0 0 0 0\n3 0 1 1\n");
        let g = parse_ply(p(), text.as_bytes()).unwrap();
        assert_eq!(g.len(), 2);
        assert_eq!(g.sh_degree, 0);
        assert_eq!(&g.means[..3], &[1.0, 2.0, 3.0]);
        assert_eq!(&g.quats[..4], &[1.0, 0.1, 0.2, 0.4]);
        assert_eq!(&g.sh[..3], &[0.1, 0.2, 0.3]);
        assert_eq!(g.opacity_logits[0], 1.5);
        assert_eq!(&g.log_scales[..3], &[-1.0, -2.0, -3.0]);
    }

    #[test]
    fn f_rest_is_channel_major() {
        let mut names: Vec<String> = property_names(1);
        names.reverse();
        let refs: Vec<&str> = names.iter().map(|s| s.as_str()).collect();
        let mut bytes = header(&refs, 1).into_bytes();
        for name in &names {
            let v = match name.strip_prefix("f_rest_") {
                Some(j) => 10.0 + j.parse::<f32>().unwrap(),
                None => 0.5,
            };
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        let g = parse_ply(p(), &bytes).unwrap();
        assert_eq!(g.sh_degree, 1);
        // f_rest[c*3 + k-1] = sh[k][c]
        for kk in 1..4 {
            for c in 0..3 {
                assert_eq!(g.sh[3 * kk + c], 10.0 + (c * 3 + kk - 1) as f32);
            }
        }
    }

    fn expect_error(bytes: &[u8], needle: &str) {
        let e = parse_ply(p(), bytes).unwrap_err().to_string();
        assert!(
            e.contains(needle) && e.contains("test.ply"),
            "expected '{needle}' in: {e}"
        );
    }

    #[test]
    fn bad_inputs_are_named() {
        let good = encode_ply(&scene::random_ball(3, 0, 1)).unwrap();
        expect_error(&good[..good.len() - 5], "truncated");
        expect_error(b"hello", "not a PLY");
        expect_error(
            b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n",
            "end_header",
        );
        let be =
            String::from_utf8_lossy(&good).replace("binary_little_endian", "binary_big_endian");
        expect_error(be.as_bytes(), "big-endian");
        let names = property_names(0);
        let without_opacity: Vec<&str> = names
            .iter()
            .map(|s| s.as_str())
            .filter(|s| *s != "opacity")
            .collect();
        expect_error(
            header(&without_opacity, 0).as_bytes(),
            "'opacity' is missing",
        );
        let mut with_rest: Vec<&str> = names.iter().map(|s| s.as_str()).collect();
        with_rest.push("f_rest_0");
        expect_error(header(&with_rest, 0).as_bytes(), "1 f_rest properties");
        let list = header(&names.iter().map(|s| s.as_str()).collect::<Vec<_>>(), 0)
            .replace("property float x\n", "property list uchar float x\n");
        expect_error(list.as_bytes(), "'x' is a list");
        let mut nan = encode_ply(&scene::random_ball(2, 0, 1)).unwrap();
        let body = nan.len() - 2 * 17 * 4;
        nan[body + 17 * 4 + 4..body + 17 * 4 + 8].copy_from_slice(&f32::NAN.to_le_bytes());
        expect_error(&nan, "vertex 1: property 'y' is not finite");
        expect_error(
            b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n",
            "missing",
        );
    }

    #[test]
    fn a_cloud_that_does_not_fit_in_memory_is_a_named_error() {
        let vertex = Element {
            name: "vertex".into(),
            count: 0,
            properties: Vec::new(),
        };
        let mut builder = Builder {
            path: p(),
            vertex: &vertex,
            layout: Layout {
                sh_degree: 0,
                xyz: [0; 3],
                dc: [0; 3],
                opacity: 0,
                scale: [0; 3],
                rot: [0; 4],
                rest: Vec::new(),
            },
            k: 1,
            g: Gaussians::new(0),
        };
        // More than the address space holds: the reservation fails, whatever the machine.
        let n = isize::MAX as usize / 64;
        let e = builder.reserve(n).unwrap_err().to_string();
        assert!(
            e.contains("test.ply") && e.contains(&n.to_string()) && e.contains("do not fit"),
            "{e}"
        );
        builder.reserve(10).unwrap();
    }

    #[test]
    fn ascii_truncated_and_garbage() {
        let names = property_names(0);
        let mut text = String::from("ply\nformat ascii 1.0\nelement vertex 2\n");
        for n in &names {
            text.push_str(&format!("property float {n}\n"));
        }
        text.push_str("end_header\n");
        let row = vec!["0"; names.len()].join(" ");
        expect_error(
            format!("{text}{row}\n").as_bytes(),
            "vertex 1 of 2 is missing",
        );
        expect_error(
            format!("{text}{row}\n{}\n", row.replacen('0', "abc", 1)).as_bytes(),
            "'abc' is not a number",
        );
    }
}
