//! Mutation test of the safetensors reader (`skelgs_core::tensors::TensorFile`): a valid
//! file written by `tensors::write_with_metadata`, then truncated, byte-flipped, with
//! the header length, shapes, dtypes and offsets changed, keys dropped and duplicated.
//! No case may panic, allocate above the bound, or be accepted when it must be refused;
//! every error names the file.

mod common;

use std::collections::HashMap;

use common::{Case, Verdict};
use serde_json::{json, Value};
use skelgs_core::tensors::{self, NamedTensor, TensorFile};

const NAME: &str = "mutated.safetensors";

fn base() -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.safetensors");
    let meta = HashMap::from([("format".to_string(), "test/1".to_string())]);
    tensors::write_with_metadata(
        &path,
        &[
            NamedTensor::f32("a", &[2, 3], &[1., 2., 3., 4., 5., 6.]),
            NamedTensor::i32("b", &[4], &[7, 8, 9, 10]),
            NamedTensor::f32("c", &[1, 1, 2], &[0.5, -0.5]),
        ],
        Some(meta),
    )
    .unwrap();
    std::fs::read(&path).unwrap()
}

fn split(bytes: &[u8]) -> (Value, Vec<u8>) {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    (
        serde_json::from_slice(&bytes[8..8 + n]).unwrap(),
        bytes[8 + n..].to_vec(),
    )
}

fn assemble_text(header: &str, data: &[u8]) -> Vec<u8> {
    let mut h = header.as_bytes().to_vec();
    while h.len() % 8 != 0 {
        h.push(b' ');
    }
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&h);
    out.extend_from_slice(data);
    out
}

fn assemble(header: &Value, data: &[u8]) -> Vec<u8> {
    assemble_text(&serde_json::to_string(header).unwrap(), data)
}

fn cases() -> Vec<Case<Vec<u8>>> {
    let bytes = base();
    let (header, data) = split(&bytes);
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap());
    let mut cases = Vec::new();
    cases.push(Case::new("as written", bytes.clone(), false));
    cases.push(Case::new("reassembled", assemble(&header, &data), false));
    for (cut, b) in common::truncations(&bytes, 2) {
        cases.push(Case::new(format!("truncated at {cut}"), b, true));
    }
    for (label, b) in common::flips(&bytes, 2) {
        // A flip in the data changes a value (there is no checksum); a flip in the
        // header must be caught or harmless.
        cases.push(Case::new(label, b, false));
    }
    let file_len = bytes.len() as u64;
    for len in [
        0,
        1,
        2,
        n - 8,
        n - 1,
        n + 1,
        n + 8,
        file_len - 8,
        file_len,
        file_len + 1,
        100_000_000,
        1 << 40,
        u64::MAX,
    ] {
        let mut b = bytes.clone();
        b[..8].copy_from_slice(&len.to_le_bytes());
        cases.push(Case::new(format!("header length {len}"), b, len != n));
    }
    let mut appended = bytes.clone();
    appended.extend_from_slice(&[0; 8]);
    cases.push(Case::new("8 trailing bytes", appended, true));
    // Shapes, dtypes, offsets of every tensor.
    for t in ["a", "b", "c"] {
        for shape in [
            json!([3, 3]),
            json!([2, 2]),
            json!([]),
            json!([0]),
            json!([4294967296u64, 4294967296u64, 4294967296u64]),
            json!([18446744073709551615u64, 2]),
            json!([-1, 6]),
            json!([2.5, 3]),
            json!("six"),
            json!([6, 1, 1, 1, 1, 1, 1, 1]),
        ] {
            let mut h = header.clone();
            h[t]["shape"] = shape.clone();
            // Same element count with another shape is a valid file, refused by the
            // reader's shape check; everything else is broken.
            cases.push(Case::new(
                format!("{t} shape {shape}"),
                assemble(&h, &data),
                true,
            ));
        }
        for dtype in ["I32", "F32", "F64", "F16", "U8", "BOGUS", "", "f32"] {
            let mut h = header.clone();
            let same = h[t]["dtype"] == dtype;
            h[t]["dtype"] = json!(dtype);
            cases.push(Case::new(
                format!("{t} dtype {dtype}"),
                assemble(&h, &data),
                !same,
            ));
        }
        let [s, e] = [0, 1].map(|i| h_off(&header, t, i));
        for offsets in [
            json!([s, e + 4]),
            json!([s + 4, e]),
            json!([e, s]),
            json!([s, 1u64 << 62]),
            json!([s, 18446744073709551615u64]),
            json!([-4, e]),
            json!([s]),
            json!([s, e, e]),
            json!(null),
        ] {
            let mut h = header.clone();
            h[t]["data_offsets"] = offsets.clone();
            cases.push(Case::new(
                format!("{t} data_offsets {offsets}"),
                assemble(&h, &data),
                true,
            ));
        }
    }
    for path in common::json_key_paths(&header) {
        // The metadata is free text: the reader asks nothing of it.
        let optional = path[0] == "__metadata__";
        cases.push(Case::new(
            format!("drop {}", path.join(".")),
            assemble(&common::json_drop(&header, &path), &data),
            !optional,
        ));
        let text = serde_json::to_string(&header).unwrap();
        let _ = text;
        let dup = common::json_duplicate_text(&header, &path, "\"x\"");
        cases.push(Case::new(
            format!("duplicate {}", path.join(".")),
            assemble_text(&dup, &data),
            true,
        ));
    }
    for (label, meta) in [
        ("metadata number", json!({"format": 1})),
        ("metadata nested", json!({"format": {"x": "y"}})),
        ("metadata list", json!(["format"])),
        ("metadata null", Value::Null),
    ] {
        let mut h = header.clone();
        h["__metadata__"] = meta;
        cases.push(Case::new(
            label,
            assemble(&h, &data),
            label != "metadata null",
        ));
    }
    for (label, text) in [
        ("header not JSON", "{\"a\": ".to_string()),
        ("header a list", "[]".to_string()),
        ("header nested deeply", "[".repeat(100_000)),
        ("header with NUL", "{\"a\"\0}".to_string()),
    ] {
        cases.push(Case::new(label, assemble_text(&text, &data), true));
    }
    cases
}

fn h_off(header: &Value, t: &str, i: usize) -> u64 {
    header[t]["data_offsets"][i].as_u64().unwrap()
}

fn run(bytes: &Vec<u8>) -> Verdict {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(NAME);
    std::fs::write(&path, bytes).unwrap();
    let f = match TensorFile::open(&path) {
        Ok(f) => f,
        Err(e) => return Verdict::Error(e.to_string()),
    };
    let _ = f.names();
    let _ = f.metadata();
    for t in ["a", "b", "c", "missing"] {
        let _ = f.shape(t);
    }
    let reads = [
        f.f32("a", &[2, 3]).map(|_| ()),
        f.i32("b", &[4]).map(|_| ()),
        f.f32("c", &[1, 1, 2]).map(|_| ()),
    ];
    for r in reads {
        if let Err(e) = r {
            return Verdict::Error(e.to_string());
        }
    }
    Verdict::Accepted { valid: true }
}

#[test]
fn safetensors_reader_survives_mutations() {
    let _guard = common::serial();
    let cases = cases();
    let tally = common::run_cases(
        "safetensors",
        "safetensors_reader_survives_mutations",
        NAME,
        &cases,
        &run,
    );
    assert!(tally.cases >= 300, "only {} cases", tally.cases);
    common::assert_clean(&tally);
}
