//! The other weight files a zero123 folder may hold: the fp16 variants the published repos
//! ship (`*.fp16.safetensors`) and PyTorch `.bin` pickles. The fixture folders are
//! rewritten into each format here and must give the fixtures' outputs again.
#![cfg(feature = "zero123")]

mod common;
use common::{fixture, rewritten, worst, write_fp16, write_torch_pickle, ZERO123_EXACT};

use skelgs_prior::zero123::verify::verify_model;
use skelgs_prior::zero123::{DType, Device, Zero123};

/// A zero123 folder's parts (with its camera projection in `projection/`): transformers
/// names CLIP's file `model`, diffusers the others'.
fn zero123_parts(projection: &str) -> Vec<common::Part<'_>> {
    let diffusers = ("diffusion_pytorch_model", "diffusion_pytorch_model.bin");
    vec![
        ("unet", diffusers.0, diffusers.1),
        ("vae", diffusers.0, diffusers.1),
        ("image_encoder", "model", "pytorch_model.bin"),
        (projection, diffusers.0, diffusers.1),
    ]
}

/// Every part as a `.bin` pickle of the same float32 weights: the same outputs, within
/// the fixtures' tolerances.
#[test]
fn pickled_weights_give_the_same_outputs() {
    let src = fixture("tiny_kxic");
    let tmp = rewritten(
        &src,
        &zero123_parts("cc_projection"),
        |tensors, dir, _, pickle| write_torch_pickle(&dir.join(pickle), &tensors),
    );
    let model = Zero123::load(tmp.path(), &Device::Cpu).unwrap();
    let checks = verify_model(&model, tmp.path(), &Device::Cpu).unwrap();
    let all_pass = checks.iter().all(|c| c.passed());
    let (rel, name) = worst(&checks, &ZERO123_EXACT);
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
    let tmp = rewritten(
        &src,
        &zero123_parts("clip_camera_projection"),
        |tensors, dir, stem, _| write_fp16(tensors, dir, stem),
    );
    let model = Zero123::load(tmp.path(), &Device::Cpu).unwrap();
    assert_eq!(model.dtype, DType::F32);
    let (rel, name) = worst(
        &verify_model(&model, tmp.path(), &Device::Cpu).unwrap(),
        &ZERO123_EXACT,
    );
    eprintln!("fp16 weights, f32 compute: worst rel {rel:.2e} ({name})");
    assert!(rel < 2e-2, "worst rel {rel:.2e} ({name})");
}
