//! The other weight files a zero123 folder may hold: the fp16 variants the published repos
//! ship (`*.fp16.safetensors`) and PyTorch `.bin` pickles. The fixture folders are
//! rewritten into each format here and must give the fixtures' outputs again.
#![cfg(feature = "zero123")]

mod common;
use common::{copy_dir, fixture, worst};

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use skelgs_prior::zero123::verify::verify_model;
use skelgs_prior::zero123::{DType, Device, Tensor, Zero123};

/// A copy of a fixture folder (with its camera projection in `projection/`) whose every
/// weight file is rewritten by `rewrite(tensors, part_dir, stem, pickle)`, the original
/// safetensors file removed.
fn rewritten(
    src: &Path,
    projection: &str,
    rewrite: impl Fn(HashMap<String, Tensor>, &Path, &str, &str),
) -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    copy_dir(src, tmp.path());
    for part in ["unet", "vae", "image_encoder", projection] {
        // transformers names CLIP's file `model`, diffusers the others'.
        let (stem, pickle) = match part {
            "image_encoder" => ("model", "pytorch_model.bin"),
            _ => ("diffusion_pytorch_model", "diffusion_pytorch_model.bin"),
        };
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
fn write_torch_pickle(path: &Path, tensors: &HashMap<String, Tensor>) {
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

/// Every part as a `.bin` pickle of the same float32 weights: the same outputs, within
/// the fixtures' tolerances.
#[test]
fn pickled_weights_give_the_same_outputs() {
    let src = fixture("tiny_kxic");
    let tmp = rewritten(&src, "cc_projection", |tensors, dir, _, pickle| {
        write_torch_pickle(&dir.join(pickle), &tensors)
    });
    let model = Zero123::load(tmp.path(), &Device::Cpu).unwrap();
    let checks = verify_model(&model, tmp.path(), &Device::Cpu).unwrap();
    let all_pass = checks.iter().all(|c| c.passed());
    let (rel, name) = worst(&checks);
    eprintln!(".bin weights: worst rel {rel:.2e} ({name})");
    assert!(
        all_pass,
        "an output is out of tolerance: worst {rel:.2e} ({name})"
    );

    // A pickle that is not one is named.
    std::fs::write(tmp.path().join("unet/diffusion_pytorch_model.bin"), b"junk").unwrap();
    let err = Zero123::load(tmp.path(), &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("diffusion_pytorch_model.bin") && err.contains("PyTorch pickle"),
        "{err}"
    );
}

/// Every part only as its fp16 variant (`*.fp16.safetensors`, as the ashawkey/bennyguo
/// repos ship): loaded and run in f32, the outputs stay within a few f16 roundings of
/// the reference.
#[test]
fn fp16_variant_files_load() {
    let src = fixture("tiny_ashawkey");
    let tmp = rewritten(&src, "clip_camera_projection", |tensors, dir, stem, _| {
        let half: HashMap<String, Tensor> = tensors
            .into_iter()
            .map(|(k, t)| (k, t.to_dtype(DType::F16).unwrap()))
            .collect();
        candle_core::safetensors::save(&half, dir.join(format!("{stem}.fp16.safetensors")))
            .unwrap();
    });
    let model = Zero123::load(tmp.path(), &Device::Cpu).unwrap();
    assert_eq!(model.dtype, DType::F32);
    let (rel, name) = worst(&verify_model(&model, tmp.path(), &Device::Cpu).unwrap());
    eprintln!("fp16 weights, f32 compute: worst rel {rel:.2e} ({name})");
    assert!(rel < 2e-2, "worst rel {rel:.2e} ({name})");
}
