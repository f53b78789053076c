//! Zero-1-to-3 against the reference implementation's outputs on tiny random-weight
//! models in both published layouts (`../shared/fixtures/zero123`), and bad folders.
#![cfg(feature = "zero123")]

use std::path::PathBuf;

use skelgs_prior::zero123::{verify::verify, Device, Layout, Zero123};

fn fixture(name: &str) -> Option<PathBuf> {
    let shared = std::env::var("SKELGS_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|_| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared")));
    let dir = shared.join("fixtures/zero123").join(name);
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("skipping: {} is absent", dir.display());
        None
    }
}

#[test]
fn every_output_matches_the_reference_in_both_layouts() {
    for (name, layout) in [
        ("tiny_ashawkey", Layout::ClipCameraProjection),
        ("tiny_kxic", Layout::CcProjection),
    ] {
        let Some(dir) = fixture(name) else { return };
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
    let Some(src) = fixture("tiny_ashawkey") else {
        return;
    };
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

fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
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
