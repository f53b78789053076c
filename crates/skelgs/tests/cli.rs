//! End-to-end tests of the `skelgs` command.

use std::path::{Path, PathBuf};
use std::process::Command;

fn skelgs() -> Command {
    Command::new(env!("CARGO_BIN_EXE_skelgs"))
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).to_string()
}

fn run_err(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    assert!(!out.status.success(), "expected failure");
    String::from_utf8_lossy(&out.stderr).to_string()
}

fn shared() -> Option<PathBuf> {
    let dir = std::env::var_os("SKELGS_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared"));
    if dir.join("fixtures/raster").is_dir() {
        Some(dir)
    } else {
        eprintln!("skipping: {} is absent", dir.display());
        None
    }
}

#[test]
fn help_for_every_command() {
    for args in [
        vec!["--help"],
        vec!["render", "--help"],
        vec!["bench", "--help"],
        vec!["bench", "render", "--help"],
    ] {
        let text = run_ok(skelgs().args(&args));
        assert!(text.contains("Usage"), "{args:?}: {text}");
    }
}

#[test]
fn renders_a_generated_scene_to_png() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ball.png");
    run_ok(
        skelgs()
            .args([
                "render", "--random", "500", "--size", "64x48", "--orbit", "30,10,2", "--rgba",
                "--out",
            ])
            .arg(&out),
    );
    let img = image::open(&out).unwrap().to_rgba8();
    assert_eq!(img.dimensions(), (64, 48));
    assert!(
        img.pixels().any(|p| p[3] > 200),
        "the ball must cover some pixels"
    );
    assert!(img.pixels().any(|p| p[3] == 0), "the corners must be empty");
}

#[test]
fn gradients_of_a_fixture_match_its_oracle() {
    let Some(shared) = shared() else { return };
    let case = shared.join("fixtures/raster/random200_sh1");
    let dir = tempfile::tempdir().unwrap();
    let grads = dir.path().join("g.safetensors");
    run_ok(
        skelgs()
            .arg("render")
            .arg("--ply")
            .arg(case.join("gaussians.ply"))
            .arg("--camera")
            .arg(case.join("camera.json"))
            .args(["--background", "1,1,1", "--out"])
            .arg(dir.path().join("r.png"))
            .arg("--loss-weights")
            .arg(case.join("expected.safetensors"))
            .arg("--grads-out")
            .arg(&grads),
    );
    let ours = skelgs_core::tensors::TensorFile::open(&grads).unwrap();
    let oracle =
        skelgs_core::tensors::TensorFile::open(&case.join("expected.safetensors")).unwrap();
    for (name, shape) in [
        ("grad_means", vec![200, 3]),
        ("grad_sh", vec![200, 4, 3]),
        ("image", vec![48, 64, 3]),
    ] {
        let (a, b) = (
            ours.f32(name, &shape).unwrap(),
            oracle.f32(name, &shape).unwrap(),
        );
        let err: f32 = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).powi(2))
            .sum::<f32>()
            .sqrt();
        let norm: f32 = b.iter().map(|y| y * y).sum::<f32>().sqrt();
        assert!(err / norm < 1e-4, "{name}: relative error {}", err / norm);
    }
}

#[test]
fn bench_prints_json() {
    let text = run_ok(skelgs().args([
        "bench", "render", "--random", "300", "--size", "32x32", "--views", "2", "--iters", "2",
        "--json",
    ]));
    let v: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    for key in [
        "forward_ms",
        "backward_ms",
        "fps",
        "gaussians",
        "intersections",
    ] {
        assert!(v.get(key).is_some(), "missing {key} in {text}");
    }
    assert_eq!(v["gaussians"], 300);
}

#[test]
fn bad_input_gives_one_clear_line() {
    let dir = tempfile::tempdir().unwrap();
    let ply = dir.path().join("broken.ply");
    std::fs::write(
        &ply,
        b"ply\nformat binary_big_endian 1.0\nelement vertex 1\nend_header\n",
    )
    .unwrap();
    let err = run_err(
        skelgs()
            .arg("render")
            .arg("--ply")
            .arg(&ply)
            .arg("--out")
            .arg(dir.path().join("x.png")),
    );
    assert!(
        err.starts_with("error: ") && err.contains("broken.ply") && err.contains("big-endian"),
        "{err}"
    );
    assert_eq!(err.trim().lines().count(), 1, "{err}");

    let err = run_err(skelgs().args([
        "render", "--random", "10", "--size", "0x5", "--out", "x.png",
    ]));
    assert!(err.contains("size"), "{err}");

    // Loss weights whose shape does not match the image.
    let w = dir.path().join("w.safetensors");
    skelgs_core::tensors::write(
        &w,
        &[
            skelgs_core::tensors::NamedTensor::f32("w_image", &[2, 2, 3], &[0.0; 12]),
            skelgs_core::tensors::NamedTensor::f32("w_alpha", &[2, 2], &[0.0; 4]),
        ],
    )
    .unwrap();
    let err = run_err(
        skelgs()
            .args(["render", "--random", "10", "--size", "8x8", "--out"])
            .arg(dir.path().join("y.png"))
            .arg("--loss-weights")
            .arg(&w)
            .arg("--grads-out")
            .arg(dir.path().join("g.safetensors")),
    );
    assert!(
        err.contains("w_image") && err.contains("[2, 2, 3], expected [8, 8, 3]"),
        "{err}"
    );
}
