//! Zero-1-to-3 against the reference implementation's outputs on tiny random-weight
//! models in both published layouts (`testdata/zero123`), and bad folders.
#![cfg(feature = "zero123")]

mod common;
use common::{copy_dir, fixture, worst, ZERO123_EXACT};

use skelgs_prior::zero123::{
    clamp01, seeded_normal, verify::verify, Device, EncoderBackward, Layout, LoadOptions,
    UnetKernels, Zero123,
};
use skelgs_prior::RelativeCamera;

#[test]
fn every_output_matches_the_reference_in_both_layouts() {
    for (name, layout) in [
        ("tiny_ashawkey", Layout::ClipCameraProjection),
        ("tiny_kxic", Layout::CcProjection),
    ] {
        let dir = fixture(name);
        let model = Zero123::load(&dir, &Device::Cpu).unwrap();
        assert_eq!(model.layout, layout);
        let checks = verify(&dir, &Device::Cpu).unwrap();
        for c in &checks {
            eprintln!(
                "{name}: {:<40} rel {:.2e} (tolerance {:.0e})",
                c.name, c.rel, c.tolerance
            );
        }
        let failed: Vec<_> = checks.iter().filter(|c| !c.passed()).collect();
        assert!(failed.is_empty(), "{name}: {failed:?}");
        assert!(checks.len() >= 30, "{} checks", checks.len());
    }
}

#[test]
fn bad_folders_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let e = Zero123::load(tmp.path(), &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("neither clip_camera_projection/ nor cc_projection/"),
        "{e}"
    );
    let src = fixture("tiny_ashawkey");
    // A copy without the UNet's weights, then with a truncated projection.
    let copy = tmp.path().join("m");
    copy_dir(&src, &copy);
    std::fs::remove_file(copy.join("unet/diffusion_pytorch_model.safetensors")).unwrap();
    let e = Zero123::load(&copy, &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("unet") && e.contains("diffusion_pytorch_model.safetensors"),
        "{e}"
    );
    copy_dir(&src, &copy);
    std::fs::write(
        copy.join("clip_camera_projection/diffusion_pytorch_model.safetensors"),
        b"junk",
    )
    .unwrap();
    let e = Zero123::load(&copy, &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("clip_camera_projection") && e.contains("safetensors"),
        "{e}"
    );
}

/// The half-precision path (what CUDA runs) on the CPU: every output stays within a few
/// f16 rounding steps of the f32 reference.
#[test]
fn half_precision_runs_the_same_cases() {
    let dir = fixture("tiny_ashawkey");
    let options = LoadOptions {
        dtype: skelgs_prior::zero123::DType::F16,
        ..LoadOptions::for_device(&Device::Cpu)
    };
    let model = Zero123::load_with(&dir, &Device::Cpu, options).unwrap();
    let checks = skelgs_prior::zero123::verify::verify_model(&model, &dir, &Device::Cpu).unwrap();
    let worst = worst(&checks, &ZERO123_EXACT);
    eprintln!("f16 on the CPU: worst rel {:.2e} ({})", worst.0, worst.1);
    assert!(worst.0 < 2e-2, "{worst:?}");
}

#[test]
fn a_projection_of_the_wrong_shape_names_the_expected_one() {
    let src = fixture("tiny_ashawkey");
    let tmp = tempfile::tempdir().unwrap();
    let copy = tmp.path().join("m");
    copy_dir(&src, &copy);
    let bytes: Vec<u8> = vec![0u8; 48 * 51 * 4];
    let bias: Vec<u8> = vec![0u8; 48 * 4];
    let views = vec![
        (
            "proj.weight".to_string(),
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![48, 51], &bytes)
                .unwrap(),
        ),
        (
            "proj.bias".to_string(),
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![48], &bias).unwrap(),
        ),
    ];
    std::fs::write(
        copy.join("clip_camera_projection/diffusion_pytorch_model.safetensors"),
        safetensors::serialize(views, None).unwrap(),
    )
    .unwrap();
    let e = Zero123::load(&copy, &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("proj.weight") && e.contains("[48, 51]") && e.contains("[48, 52]"),
        "{e}"
    );
}

/// The SDS image gradient through the input-only encoder backward equals candle's
/// autograd (which also differentiates the frozen kernels) on both models.
#[test]
fn the_input_only_encoder_backward_equals_candle_autograd() {
    for name in ["tiny_ashawkey", "tiny_kxic"] {
        let dir = fixture(name);
        let cpu = &Device::Cpu;
        let load = |encoder_backward| {
            let options = LoadOptions {
                encoder_backward,
                ..LoadOptions::for_device(cpu)
            };
            Zero123::load_with(&dir, cpu, options).unwrap()
        };
        let (fast, reference) = (
            load(EncoderBackward::InputOnly),
            load(EncoderBackward::Autograd),
        );
        let s = fast.image_size;
        let image = clamp01(
            &seeded_normal(3, &[1, 3, s, s], cpu)
                .unwrap()
                .affine(0.3, 0.5)
                .unwrap(),
        )
        .unwrap();
        let view: Vec<u8> = (0..3 * s * s).map(|i| (i * 37 % 251) as u8).collect();
        let noise = seeded_normal(4, &[1, 4, fast.latent_size, fast.latent_size], cpu).unwrap();
        let camera = RelativeCamera {
            d_polar_deg: -10.0,
            d_azimuth_deg: 60.0,
            d_radius: 0.0,
        };
        let grad = |m: &Zero123| -> Vec<f32> {
            let cond = m.condition_rgb8(&view, s, s).unwrap();
            let parts = m
                .sds_parts(&image, &cond, camera, 600, &noise, 5.0)
                .unwrap();
            parts.grad_image.flatten_all().unwrap().to_vec1().unwrap()
        };
        let (g, g_ref) = (grad(&fast), grad(&reference));
        let scale = g_ref.iter().fold(0f32, |m, v| m.max(v.abs()));
        let worst = g
            .iter()
            .zip(&g_ref)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        eprintln!("{name}: max |Δ| / max |g| = {:.2e}", worst / scale);
        assert!(scale > 0.0, "{name}: the gradient is zero");
        assert!(worst <= 1e-5 * scale, "{name}: {worst} vs scale {scale}");
    }
}

/// Our UNet (our CPU convolutions and GroupNorm + SiLU, the one-token cross-attention
/// without its softmax) and candle-transformers' predict the same noise, with and
/// without the conditioning, on both models.
#[test]
fn our_unet_equals_candles() {
    for name in ["tiny_ashawkey", "tiny_kxic"] {
        let dir = fixture(name);
        let cpu = &Device::Cpu;
        let load = |unet| {
            let options = LoadOptions {
                unet,
                ..LoadOptions::for_device(cpu)
            };
            Zero123::load_with(&dir, cpu, options).unwrap()
        };
        let (ours, candle) = (load(UnetKernels::Ours), load(UnetKernels::Candle));
        let s = ours.image_size;
        let view: Vec<u8> = (0..3 * s * s).map(|i| (i * 53 % 247) as u8).collect();
        let cond = ours.condition_rgb8(&view, s, s).unwrap();
        let camera = RelativeCamera {
            d_polar_deg: 15.0,
            d_azimuth_deg: -120.0,
            d_radius: 0.0,
        };
        let latent = seeded_normal(5, &[1, 4, ours.latent_size, ours.latent_size], cpu).unwrap();
        let eps = |m: &Zero123| -> Vec<f32> {
            let projected = m.project(&cond.image_embeds, &[camera]).unwrap();
            let (c, u) = m.eps(&latent, &cond, &projected, 700).unwrap();
            [c, u]
                .iter()
                .flat_map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
                .collect()
        };
        let (e, e_ref) = (eps(&ours), eps(&candle));
        let scale = e_ref.iter().fold(0f32, |m, v| m.max(v.abs()));
        let worst = e
            .iter()
            .zip(&e_ref)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        eprintln!("{name}: UNet max |Δ| / max |eps| = {:.2e}", worst / scale);
        assert!(scale > 0.0, "{name}: the prediction is zero");
        assert!(worst <= 1e-5 * scale, "{name}: {worst} vs scale {scale}");
    }
}
