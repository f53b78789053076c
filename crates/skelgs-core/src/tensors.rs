//! Named float32/int32 tensors in safetensors files: reading with shape checks that name
//! the file and the tensor, and atomic writing.

use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::error::{CoreError, Result};
use crate::io;

/// A tensor to write: name, shape and little-endian data of its dtype.
pub struct NamedTensor {
    pub name: String,
    pub shape: Vec<usize>,
    dtype: Dtype,
    data: Vec<u8>,
}

impl NamedTensor {
    pub fn f32(name: &str, shape: &[usize], values: &[f32]) -> NamedTensor {
        NamedTensor::new(
            name,
            shape,
            Dtype::F32,
            values.len(),
            values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        )
    }

    pub fn i32(name: &str, shape: &[usize], values: &[i32]) -> NamedTensor {
        NamedTensor::new(
            name,
            shape,
            Dtype::I32,
            values.len(),
            values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        )
    }

    fn new(name: &str, shape: &[usize], dtype: Dtype, count: usize, data: Vec<u8>) -> NamedTensor {
        assert_eq!(
            shape.iter().product::<usize>(),
            count,
            "tensor {name}: shape does not match data"
        );
        NamedTensor {
            name: name.into(),
            shape: shape.to_vec(),
            dtype,
            data,
        }
    }
}

/// Writes tensors to a safetensors file atomically.
pub fn write(path: &Path, tensors: &[NamedTensor]) -> Result<()> {
    write_with_metadata(path, tensors, None)
}

/// Writes tensors plus a string-to-string metadata header (safetensors `__metadata__`).
pub fn write_with_metadata(
    path: &Path,
    tensors: &[NamedTensor],
    metadata: Option<std::collections::HashMap<String, String>>,
) -> Result<()> {
    let err = |message: String| CoreError::Tensors {
        path: path.into(),
        message,
    };
    let views = tensors
        .iter()
        .map(|t| {
            TensorView::new(t.dtype, t.shape.clone(), &t.data)
                .map(|v| (t.name.clone(), v))
                .map_err(|e| err(format!("tensor {}: {e}", t.name)))
        })
        .collect::<Result<Vec<_>>>()?;
    let mut bytes = safetensors::serialize(views, metadata).map_err(|e| err(e.to_string()))?;
    sort_header(&mut bytes);
    io::write_atomic(path, &bytes)
}

/// The safetensors crate writes its header (and the metadata) from hash maps, in an
/// order that changes from run to run. The same tensors must give the same bytes, so the
/// header is rewritten with its keys sorted: the same JSON reordered, so the same length,
/// padded with spaces to the same 8-byte boundary as before.
fn sort_header(bytes: &mut [u8]) {
    use std::collections::BTreeMap;
    type Sorted = BTreeMap<String, serde_json::Value>;
    let Some(n) = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")) as usize)
    else {
        return;
    };
    let Some(header) = bytes.get(8..8 + n) else {
        return;
    };
    let Ok(mut entries) = serde_json::from_slice::<Sorted>(header) else {
        return;
    };
    for value in entries.values_mut() {
        if let Ok(inner) = serde_json::from_value::<Sorted>(value.clone()) {
            *value = serde_json::to_value(inner).expect("a map of JSON values");
        }
    }
    let Ok(sorted) = serde_json::to_vec(&entries) else {
        return;
    };
    if sorted.len() <= n {
        let slot = &mut bytes[8..8 + n];
        slot[..sorted.len()].copy_from_slice(&sorted);
        slot[sorted.len()..].fill(b' ');
    }
}

/// The size in bytes of one element of a safetensors dtype.
fn dtype_size(name: &str) -> Option<u64> {
    Some(match name {
        "BOOL" | "U8" | "I8" | "F8_E5M2" | "F8_E4M3" => 1,
        "I16" | "U16" | "F16" | "BF16" => 2,
        "I32" | "U32" | "F32" => 4,
        "I64" | "U64" | "F64" => 8,
        _ => return None,
    })
}

/// Checks the header and the byte layout of safetensors bytes (see [`TensorFile::open`]).
fn check_layout(bytes: &[u8]) -> std::result::Result<(), String> {
    use crate::limits::{MAX_SAFETENSORS_HEADER_BYTES, MAX_TENSORS, MAX_TENSOR_RANK};
    use serde_json::Value;
    let len = bytes.len() as u64;
    let Some(head) = bytes.get(..8) else {
        return Err(format!(
            "the file has {len} bytes, fewer than the 8 of the header length"
        ));
    };
    let n = u64::from_le_bytes(head.try_into().expect("8 bytes"));
    if n > MAX_SAFETENSORS_HEADER_BYTES {
        return Err(format!(
            "header length {n} is above {}",
            crate::limit_text!(MAX_SAFETENSORS_HEADER_BYTES)
        ));
    }
    if n > len - 8 {
        return Err(format!(
            "header length {n} is larger than the {} bytes after it",
            len - 8
        ));
    }
    let data_len = len - 8 - n;
    let header = crate::json::parse(&bytes[8..8 + n as usize])
        .map_err(|e| format!("the header is not valid JSON: {e}"))?;
    let Value::Object(entries) = header else {
        return Err("the header is not a JSON object".into());
    };
    if entries.len() > MAX_TENSORS {
        return Err(format!(
            "the header lists {} tensors, more than {}",
            entries.len(),
            crate::limit_text!(MAX_TENSORS)
        ));
    }
    let mut ranges: Vec<(u64, u64, &str)> = Vec::with_capacity(entries.len());
    for (name, entry) in &entries {
        if name == "__metadata__" {
            match entry {
                Value::Null => {}
                Value::Object(m) => {
                    if let Some((k, _)) = m.iter().find(|(_, v)| !v.is_string()) {
                        return Err(format!(
                            "__metadata__ key \"{k}\" is not a string (metadata maps strings to strings)"
                        ));
                    }
                }
                _ => return Err("__metadata__ is not an object of strings".into()),
            }
            continue;
        }
        let t = |m: String| format!("tensor '{name}': {m}");
        let Value::Object(fields) = entry else {
            return Err(t("the entry is not an object".into()));
        };
        if let Some(k) = fields
            .keys()
            .find(|k| !matches!(k.as_str(), "dtype" | "shape" | "data_offsets"))
        {
            return Err(t(format!(
                "unknown key \"{k}\" (expected dtype, shape, data_offsets)"
            )));
        }
        let dtype = match fields.get("dtype") {
            Some(Value::String(d)) => d.as_str(),
            Some(_) => return Err(t("dtype is not a string".into())),
            None => return Err(t("dtype is missing".into())),
        };
        let size = dtype_size(dtype)
            .ok_or_else(|| t(format!("dtype \"{dtype}\" is not a safetensors dtype")))?;
        let shape = match fields.get("shape") {
            Some(Value::Array(dims)) => dims,
            Some(_) => return Err(t("shape is not an array".into())),
            None => return Err(t("shape is missing".into())),
        };
        if shape.len() > MAX_TENSOR_RANK {
            return Err(t(format!(
                "shape has {} dimensions, more than {}",
                shape.len(),
                crate::limit_text!(MAX_TENSOR_RANK)
            )));
        }
        let mut count: u64 = 1;
        for d in shape {
            let d = d
                .as_u64()
                .ok_or_else(|| t(format!("shape entry {d} is not a non-negative integer")))?;
            count = count.checked_mul(d).ok_or_else(|| {
                t(format!(
                    "shape {shape:?} has more elements than a 64-bit count holds"
                ))
            })?;
        }
        let nbytes = count.checked_mul(size).ok_or_else(|| {
            t(format!(
                "shape {shape:?} of {dtype} needs more bytes than a 64-bit size holds"
            ))
        })?;
        let offsets = match fields.get("data_offsets") {
            Some(Value::Array(o)) if o.len() == 2 => o,
            Some(_) => return Err(t("data_offsets is not a pair [begin, end]".into())),
            None => return Err(t("data_offsets is missing".into())),
        };
        let (Some(begin), Some(end)) = (offsets[0].as_u64(), offsets[1].as_u64()) else {
            return Err(t("data_offsets are not non-negative integers".into()));
        };
        if begin > end || end > data_len {
            return Err(t(format!(
                "data_offsets [{begin}, {end}] are not a range inside the {data_len} data bytes"
            )));
        }
        if end - begin != nbytes {
            return Err(t(format!(
                "shape {shape:?} of {dtype} needs {nbytes} bytes, but data_offsets [{begin}, {end}] hold {}",
                end - begin
            )));
        }
        ranges.push((begin, end, name.as_str()));
    }
    ranges.sort_unstable();
    let mut at = 0u64;
    for (begin, end, name) in ranges {
        if begin != at {
            return Err(format!(
                "tensor '{name}' starts at data byte {begin}, expected {at} ({})",
                if begin < at {
                    "it overlaps the tensor before it"
                } else {
                    "a gap of unused bytes"
                }
            ));
        }
        at = end;
    }
    if at != data_len {
        return Err(format!(
            "{} trailing bytes after the last tensor (the data has {data_len} bytes, the tensors cover {at})",
            data_len - at
        ));
    }
    Ok(())
}

/// A safetensors file read into memory.
pub struct TensorFile {
    path: std::path::PathBuf,
    bytes: Vec<u8>,
}

impl TensorFile {
    /// Reads a safetensors file and checks its layout: the header length against the file,
    /// then every tensor's dtype, shape (the product must not overflow and must agree
    /// with the byte range) and data offsets (inside the data, no gaps, no overlaps, no
    /// trailing bytes), naming the tensor and the field that is wrong.
    pub fn open(path: &Path) -> Result<TensorFile> {
        let bytes = io::read_file(path)?;
        check_layout(&bytes).map_err(|message| CoreError::Tensors {
            path: path.into(),
            message: format!("not a valid safetensors file: {message}"),
        })?;
        SafeTensors::deserialize(&bytes).map_err(|e| CoreError::Tensors {
            path: path.into(),
            message: format!("not a safetensors file: {e}"),
        })?;
        Ok(TensorFile {
            path: path.into(),
            bytes,
        })
    }

    fn parsed(&self) -> SafeTensors<'_> {
        SafeTensors::deserialize(&self.bytes).expect("checked in open")
    }

    /// Names of the tensors in the file.
    pub fn names(&self) -> Vec<String> {
        self.parsed()
            .names()
            .into_iter()
            .map(|s| s.to_string())
            .collect()
    }

    /// The metadata header, empty when the file has none.
    pub fn metadata(&self) -> std::collections::HashMap<String, String> {
        let (_, meta) = SafeTensors::read_metadata(&self.bytes).expect("checked in open");
        meta.metadata().clone().unwrap_or_default()
    }

    /// The shape of tensor `name`, when it exists.
    pub fn shape(&self, name: &str) -> Option<Vec<usize>> {
        self.parsed().tensor(name).ok().map(|t| t.shape().to_vec())
    }

    /// The values of tensor `name`, checked for dtype and shape, each decoded from its
    /// four little-endian bytes by `decode`.
    ///
    /// The tensor's bytes are in memory already (its size was checked against the file),
    /// but its values are as large again, so their allocation is fallible: a tensor that
    /// does not fit is a named error, not an abort.
    fn values<T>(
        &self,
        name: &str,
        shape: &[usize],
        dtype: Dtype,
        decode: fn([u8; 4]) -> T,
    ) -> Result<Vec<T>> {
        let err = |message: String| CoreError::Tensors {
            path: self.path.clone(),
            message,
        };
        let st = self.parsed();
        let t = st
            .tensor(name)
            .map_err(|_| err(format!("tensor '{name}' is missing")))?;
        if t.dtype() != dtype {
            return Err(err(format!(
                "tensor '{name}' has dtype {:?}, expected {dtype:?}",
                t.dtype()
            )));
        }
        if t.shape() != shape {
            return Err(err(format!(
                "tensor '{name}' has shape {:?}, expected {shape:?}",
                t.shape()
            )));
        }
        let data = t.data();
        let mut values = Vec::new();
        values.try_reserve_exact(data.len() / 4).map_err(|_| {
            err(format!(
                "tensor '{name}' of shape {shape:?}: its {} bytes do not fit in memory",
                data.len()
            ))
        })?;
        values.extend(
            data.chunks_exact(4)
                .map(|b| decode(b.try_into().expect("4 bytes"))),
        );
        Ok(values)
    }

    /// Reads float32 tensor `name`, which must have exactly `shape` and finite values.
    pub fn f32(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let values = self.values(name, shape, Dtype::F32, f32::from_le_bytes)?;
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(CoreError::Tensors {
                path: self.path.clone(),
                message: format!("tensor '{name}' has a non-finite value at flat index {i}"),
            });
        }
        Ok(values)
    }

    /// Reads int32 tensor `name`, which must have exactly `shape`.
    pub fn i32(&self, name: &str, shape: &[usize]) -> Result<Vec<i32>> {
        self.values(name, shape, Dtype::I32, i32::from_le_bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_errors() {
        let dir = std::env::temp_dir().join(format!("skelgs-tensors-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.safetensors");
        write(
            &path,
            &[
                NamedTensor::f32("a", &[2, 3], &[1., 2., 3., 4., 5., 6.]),
                NamedTensor::i32("b", &[1], &[7]),
            ],
        )
        .unwrap();
        let f = TensorFile::open(&path).unwrap();
        assert_eq!(f.f32("a", &[2, 3]).unwrap(), vec![1., 2., 3., 4., 5., 6.]);
        let e = f.f32("a", &[3, 2]).unwrap_err().to_string();
        assert!(
            e.contains("shape [2, 3], expected [3, 2]") && e.contains("t.safetensors"),
            "{e}"
        );
        assert!(f.f32("b", &[1]).unwrap_err().to_string().contains("dtype"));
        assert!(f
            .f32("c", &[1])
            .unwrap_err()
            .to_string()
            .contains("'c' is missing"));
        std::fs::write(&path, b"garbage").unwrap();
        assert!(TensorFile::open(&path).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
