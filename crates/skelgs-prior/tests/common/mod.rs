//! What the zero123 and Zero123++ tests share (each test binary uses a part).
#![allow(dead_code)]

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use skelgs_prior::zero123::{DType, Device, Tensor};

use skelgs_prior::zero123::verify::Check;

/// A folder of the repository's `testdata/`; panics, naming the path, when it is
/// missing.
pub fn testdata(rel: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .nth(2)
        .expect("crates/<name> is two levels below the repository root")
        .join("testdata")
        .join(rel);
    assert!(
        dir.is_dir(),
        "the test fixture {} is missing (it is part of the repository)",
        dir.display()
    );
    dir
}

/// A zero123 fixture folder of `testdata/zero123/`.
pub fn fixture(name: &str) -> PathBuf {
    testdata(&format!("zero123/{name}"))
}

/// A copy of folder `from` at `to`.
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), &target).unwrap();
        }
    }
}

/// The largest relative error, and its output's name, of the checks whose names
/// contain none of `exact` (outputs exact by construction).
pub fn worst(checks: &[Check], exact: &[&str]) -> (f64, String) {
    checks
        .iter()
        .filter(|c| !exact.iter().any(|e| c.name.contains(e)))
        .map(|c| (c.rel, c.name.clone()))
        .fold((0.0, String::new()), |a, b| if b.0 > a.0 { b } else { a })
}

/// zero123's exact outputs: the Pillow resize and ᾱ.
pub const ZERO123_EXACT: [&str; 2] = ["Pillow", "alphas"];

/// Writes `tensors` as the fp16 variant `{stem}.fp16.safetensors` in `dir` (a
/// [`rewritten`] rewrite).
pub fn write_fp16(tensors: HashMap<String, Tensor>, dir: &Path, stem: &str) {
    let half: HashMap<String, Tensor> = tensors
        .into_iter()
        .map(|(k, t)| (k, t.to_dtype(DType::F16).unwrap()))
        .collect();
    candle_core::safetensors::save(&half, dir.join(format!("{stem}.fp16.safetensors"))).unwrap();
}

/// A model part: its folder (relative to the fixture), weight file stem and pickle name.
pub type Part<'a> = (&'a str, &'a str, &'a str);

/// A copy of a fixture folder whose every part's weight file is rewritten by
/// `rewrite(tensors, part_dir, stem, pickle)`, the original safetensors file removed.
pub fn rewritten(
    src: &Path,
    parts: &[Part],
    rewrite: impl Fn(HashMap<String, Tensor>, &Path, &str, &str),
) -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    copy_dir(src, tmp.path());
    for &(part, stem, pickle) in parts {
        let dir = tmp.path().join(part);
        let file = dir.join(format!("{stem}.safetensors"));
        let tensors = candle_core::safetensors::load(&file, &Device::Cpu).unwrap();
        std::fs::remove_file(&file).unwrap();
        rewrite(tensors, &dir, stem, pickle);
    }
    tmp
}

/// A state dict in PyTorch's zip format (what `torch.save` writes and the `.bin` files
/// of the published repos are): `archive/data.pkl`, a protocol-2 pickle of an
/// `OrderedDict` of `torch._utils._rebuild_tensor_v2(storage, 0, size, stride, False,
/// OrderedDict())` with persistent storage ids, and each storage's raw little-endian
/// bytes in `archive/data/{key}`. Float32 tensors only.
pub fn write_torch_pickle(path: &Path, tensors: &HashMap<String, Tensor>) {
    fn global(p: &mut Vec<u8>, module: &str, name: &str) {
        p.push(b'c');
        p.extend(format!("{module}\n{name}\n").bytes());
    }
    fn unicode(p: &mut Vec<u8>, s: &str) {
        p.push(b'X');
        p.extend((s.len() as u32).to_le_bytes());
        p.extend(s.bytes());
    }
    fn int(p: &mut Vec<u8>, v: usize) {
        p.push(b'J');
        p.extend((v as i32).to_le_bytes());
    }
    fn int_tuple(p: &mut Vec<u8>, v: &[usize]) {
        p.push(b'(');
        for &x in v {
            int(p, x);
        }
        p.push(b't');
    }
    fn ordered_dict(p: &mut Vec<u8>) {
        global(p, "collections", "OrderedDict");
        p.extend([b')', b'R']);
    }

    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    let mut pkl = vec![0x80, 2];
    ordered_dict(&mut pkl);
    pkl.push(b'(');
    let mut storages = Vec::new();
    for (key, name) in names.iter().enumerate() {
        let t = &tensors[*name];
        assert_eq!(t.dtype(), DType::F32, "{name}");
        let dims = t.dims().to_vec();
        let mut stride = vec![1usize; dims.len()];
        for i in (0..dims.len().saturating_sub(1)).rev() {
            stride[i] = stride[i + 1] * dims[i + 1];
        }
        let values: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        unicode(&mut pkl, name);
        global(&mut pkl, "torch._utils", "_rebuild_tensor_v2");
        pkl.push(b'(');
        // The storage: a persistent id ('storage', FloatStorage, key, location, numel).
        pkl.push(b'(');
        unicode(&mut pkl, "storage");
        global(&mut pkl, "torch", "FloatStorage");
        unicode(&mut pkl, &key.to_string());
        unicode(&mut pkl, "cpu");
        int(&mut pkl, values.len());
        pkl.extend([b't', b'Q']);
        int(&mut pkl, 0);
        int_tuple(&mut pkl, &dims);
        int_tuple(&mut pkl, &stride);
        pkl.push(0x89);
        ordered_dict(&mut pkl);
        pkl.extend([b't', b'R']);
        storages.push(
            values
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect::<Vec<u8>>(),
        );
    }
    pkl.extend([b'u', b'.']);

    let mut zip = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let options =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let mut entry = |name: &str, bytes: &[u8]| {
        zip.start_file(name, options).unwrap();
        zip.write_all(bytes).unwrap();
    };
    entry("archive/data.pkl", &pkl);
    for (key, bytes) in storages.iter().enumerate() {
        entry(&format!("archive/data/{key}"), bytes);
    }
    entry("archive/byteorder", b"little");
    entry("archive/version", b"3\n");
    zip.finish().unwrap();
}
