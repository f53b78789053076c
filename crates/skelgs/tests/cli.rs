//! End-to-end tests of the `skelgs` command.

use std::path::{Path, PathBuf};
use std::process::Command;

mod common;
use common::{computed_files, run_err, run_ok, skelgs, testdata, testdata_dir};

/// A synth worm of `frames` frames at 48 px fitted with the TOML `config` and
/// `fit_args` (placed before `--config`): the dataset, the asset and the fit's output.
fn fitted_worm(
    tmp: &Path,
    frames: u32,
    config: &str,
    fit_args: &[&str],
) -> (PathBuf, PathBuf, String) {
    let data = tmp.join("worm");
    run_ok(
        skelgs()
            .args([
                "synth",
                "worm",
                "--frames",
                &frames.to_string(),
                "--size",
                "48",
                "--out",
            ])
            .arg(&data),
    );
    let config_path = tmp.join("short.toml");
    std::fs::write(&config_path, config).unwrap();
    let asset = tmp.join("asset");
    let out = run_ok(
        skelgs()
            .arg("fit")
            .arg(&data)
            .args(fit_args)
            .arg("--config")
            .arg(&config_path)
            .arg("--out")
            .arg(&asset),
    );
    (data, asset, out)
}

#[test]
fn help_for_every_command() {
    for args in [
        vec!["--help"],
        vec!["render", "--help"],
        vec!["bench", "--help"],
        vec!["bench", "render", "--help"],
        vec!["synth", "--help"],
        vec!["fit", "--help"],
        vec!["ablate", "--help"],
        vec!["prior", "verify", "--help"],
        vec!["edit", "--help"],
        vec!["export", "--help"],
        vec!["import-motion", "--help"],
        vec!["asset", "check", "--help"],
        vec!["demo", "--help"],
        vec!["prepare", "--help"],
        vec!["rig", "--help"],
        vec!["eval", "--help"],
        vec!["dataset", "--help"],
        vec!["dataset", "check", "--help"],
        vec!["dataset", "show", "--help"],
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
    let case = testdata("raster/random200_sh1");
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
        "forward_fastest_ms",
        "backward_fastest_ms",
        "fps",
        "gaussians",
        "intersections",
    ] {
        assert!(v.get(key).is_some(), "missing {key} in {text}");
    }
    assert_eq!(v["gaussians"], 300);
    // The fastest of the timed steps is positive and no slower than their mean.
    for pass in ["forward", "backward"] {
        let (fastest, mean) = (
            v[format!("{pass}_fastest_ms")].as_f64().unwrap(),
            v[format!("{pass}_ms")].as_f64().unwrap(),
        );
        assert!(
            fastest > 0.0 && fastest <= mean,
            "{pass}: {fastest} against {mean}"
        );
    }
}

#[test]
fn bench_saves_its_scene_for_other_renderers() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("scene");
    run_ok(
        skelgs()
            .args([
                "bench", "render", "--random", "300", "--size", "40x32", "--views", "2",
            ])
            .args(["--iters", "1", "--save-scene"])
            .arg(&scene),
    );
    // The saved cloud and cameras are the benchmark's: timing them again sees the same
    // Gaussians and intersections.
    let bench = |cmd: &mut Command| -> serde_json::Value {
        let text = run_ok(cmd.args(["--iters", "1", "--json"]));
        serde_json::from_str(text.trim()).unwrap()
    };
    let original = bench(skelgs().args([
        "bench", "render", "--random", "300", "--size", "40x32", "--orbit", "180,0,2",
    ]));
    let saved = bench(
        skelgs()
            .args(["bench", "render", "--ply"])
            .arg(scene.join("gaussians.ply"))
            .arg("--camera")
            .arg(scene.join("camera_01.json")),
    );
    assert_eq!(saved["gaussians"], 300);
    assert_eq!(saved["intersections"], original["intersections"]);
    for v in 0..2 {
        let img = image::open(scene.join(format!("render_{v:02}.png"))).unwrap();
        assert_eq!((img.width(), img.height()), (40, 32));
    }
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

#[test]
fn synth_then_check_then_show() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("worm");
    let out = run_ok(
        skelgs()
            .args([
                "synth", "worm", "--frames", "3", "--size", "48", "--seed", "2", "--out",
            ])
            .arg(&dir),
    );
    assert!(out.contains("3 frames x 11 views at 48x48"), "{out}");
    let out = run_ok(skelgs().args(["dataset", "check"]).arg(&dir));
    assert!(
        out.contains("33 frame files decoded") && out.contains("ground_truth.json: 5 joints"),
        "{out}"
    );
    assert!(out.trim_end().ends_with("valid"), "{out}");

    let sheet = tmp.path().join("sheet.png");
    run_ok(
        skelgs()
            .args(["dataset", "show", "--frames", "2", "--thumb", "32", "--out"])
            .arg(&sheet)
            .arg(&dir),
    );
    let img = image::open(&sheet).unwrap();
    assert!(
        img.width() > 2 * 32 && img.height() > 11 * 32,
        "{}x{}",
        img.width(),
        img.height()
    );
    let err = run_err(
        skelgs()
            .args(["dataset", "show", "--views", "ref,side", "--out"])
            .arg(&sheet)
            .arg(&dir),
    );
    assert!(err.contains("no view \"side\""), "{err}");

    // Break it: every problem is listed on stdout and the exit status says so.
    std::fs::remove_file(dir.join("eval_1/0002.png")).unwrap();
    std::fs::write(dir.join("anchor_3/0000.png"), b"not a png").unwrap();
    let out = skelgs()
        .args(["dataset", "check"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stdout.contains("eval_1: missing frame file: 0002.png"),
        "{stdout}"
    );
    assert!(
        stdout.contains("anchor_3/0000.png: not a readable PNG"),
        "{stdout}"
    );
    assert!(
        stderr.contains("is not a valid dataset: 2 errors"),
        "{stderr}"
    );
}

#[test]
fn synth_refuses_to_overwrite_a_folder_that_is_not_a_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(tmp.path().join("thesis.tex"), "years of work").unwrap();
    let err = run_err(
        skelgs()
            .args(["synth", "biped", "--frames", "1", "--size", "32", "--out"])
            .arg(tmp.path()),
    );
    assert!(err.contains("refusing to replace it"), "{err}");
    assert!(tmp.path().join("thesis.tex").exists());
    let err = run_err(skelgs().args(["synth", "dragon", "--out", "x"]));
    assert!(err.contains("invalid value 'dragon'"), "{err}");
}

#[test]
fn testdata_datasets_pass_the_check() {
    // The cut-down copies of the Blender-rendered datasets: 8 frames × 11 views.
    for name in ["rigged_simple", "cesium_man"] {
        let dir = testdata(name);
        let out = run_ok(skelgs().args(["dataset", "check"]).arg(&dir));
        assert!(
            out.contains("88 frame files decoded") && out.trim_end().ends_with("valid"),
            "{out}"
        );
    }
}

#[test]
fn fit_then_eval_then_render_an_asset() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, asset, out) = fitted_worm(
        tmp.path(),
        3,
        "seed = 3\n[static]\nsteps = 40\nnum_points = 600\ncheckpoint_every = 20\n",
        &["--preset", "quick", "--stages", "static"],
    );
    let config = tmp.path().join("short.toml"); // written by fitted_worm
    assert!(out.contains("40 steps"), "{out}");
    // A video of another length is refused beside the asset; so is a huge --random.
    let gif = tmp.path().join("beside.gif");
    let err = run_err(
        skelgs()
            .arg("render")
            .arg(&asset)
            .args(["--frames", "all", "--beside"])
            .arg(testdata_dir().join("rigged_simple"))
            .arg("--out")
            .arg(&gif),
    );
    assert!(err.contains("the dataset has 8 frames"), "{err}");
    assert!(!gif.exists());
    let err = run_err(
        skelgs()
            .args(["render", "--random", "4000000000", "--out"])
            .arg(tmp.path().join("r.png")),
    );
    assert!(err.contains("4000000000"), "{err}");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(asset.join("asset.json")).unwrap()).unwrap();
    assert_eq!(manifest["format"], "skelgs-asset/1");
    assert_eq!(manifest["canonical_frame"], 1, "the middle of 3 frames");
    assert_eq!(manifest["config"]["seed"], 3);
    assert_eq!(
        manifest["loss_history"]["static"].as_array().unwrap().len(),
        40
    );
    assert!(
        image::open(asset.join("loss_static.png")).is_ok(),
        "the loss curve"
    );
    let ply = std::fs::read(asset.join("canonical.ply")).unwrap();
    assert!(ply.starts_with(b"ply\n"));

    // Resuming a finished fit changes nothing.
    run_ok(
        skelgs()
            .arg("fit")
            .arg(&data)
            .args([
                "--preset", "quick", "--stages", "static", "--resume", "--config",
            ])
            .arg(&config)
            .arg("--out")
            .arg(&asset),
    );
    assert_eq!(std::fs::read(asset.join("canonical.ply")).unwrap(), ply);

    // With the anchors held out, the fit is a single video's: the shape prior fills in,
    // and the asset says so. A later stage may not bring the anchors back.
    let held_out = tmp.path().join("held_out");
    let fit_held_out = |extra: &[&str]| {
        let mut cmd = skelgs();
        cmd.arg("fit")
            .arg(&data)
            .args(["--preset", "quick", "--config"])
            .arg(&config)
            .arg("--out")
            .arg(&held_out)
            .args(extra);
        cmd
    };
    let out = run_ok(&mut fit_held_out(&[
        "--stages",
        "static",
        "--anchors",
        "ignore",
    ]));
    assert!(out.contains("anchor views are held out"), "{out}");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(held_out.join("asset.json")).unwrap()).unwrap();
    assert_eq!(manifest["constraints"], "shape-prior");
    assert_eq!(manifest["config"]["anchor_views"], "ignore");
    let err = run_err(&mut fit_held_out(&["--stages", "rig"]));
    assert!(
        err.contains("anchor_views") && err.contains("\"ignore\""),
        "{err}"
    );

    let json = tmp.path().join("eval.json");
    let sheet = tmp.path().join("eval.png");
    let out = run_ok(
        skelgs()
            .arg("eval")
            .arg(&asset)
            .arg(&data)
            .arg("--json")
            .arg(&json)
            .arg("--sheet")
            .arg(&sheet),
    );
    assert!(out.contains("eval_3") && out.contains("mean"), "{out}");
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    for key in ["psnr", "ssim", "mask_iou"] {
        assert!(report[key].as_f64().unwrap().is_finite(), "{key}");
    }
    assert_eq!(report["frames"], serde_json::json!([1]));
    assert_eq!(report["views"].as_array().unwrap().len(), 4);
    assert!(image::open(&sheet).is_ok());

    let gif = tmp.path().join("spin.gif");
    run_ok(
        skelgs()
            .arg("render")
            .arg(&asset)
            .args(["--turntable", "4", "--size", "32x32", "--out"])
            .arg(&gif),
    );
    let decoder = image::codecs::gif::GifDecoder::new(std::io::BufReader::new(
        std::fs::File::open(&gif).unwrap(),
    ))
    .unwrap();
    use image::AnimationDecoder;
    assert_eq!(decoder.into_frames().count(), 4);
    let err = run_err(skelgs().arg("render").arg(&asset).args([
        "--turntable",
        "4",
        "--out",
        "spin.webm",
    ]));
    assert!(err.contains(".gif or .mp4"), "{err}");
    let mp4 = tmp.path().join("spin.mp4");
    let mut cmd = skelgs();
    cmd.arg("render")
        .arg(&asset)
        .args(["--turntable", "4", "--size", "32x32", "--out"])
        .arg(&mp4);
    if Command::new("ffmpeg").arg("-version").output().is_ok() {
        run_ok(&mut cmd);
        let bytes = std::fs::read(&mp4).unwrap();
        assert_eq!(&bytes[4..8], b"ftyp", "an MP4 container");
    } else {
        let err = run_err(&mut cmd);
        assert!(
            err.contains("needs ffmpeg, which is not installed"),
            "{err}"
        );
        eprintln!("ffmpeg is absent: checked the message instead of the video");
    }
}

#[test]
fn fit_refuses_bad_datasets_and_bad_configs() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("biped");
    run_ok(
        skelgs()
            .args(["synth", "biped", "--frames", "2", "--size", "32", "--out"])
            .arg(&data),
    );
    let config = tmp.path().join("bad.toml");
    std::fs::write(&config, "[static]\nstesp = 10\n").unwrap();
    let err = run_err(
        skelgs()
            .arg("fit")
            .arg(&data)
            .arg("--config")
            .arg(&config)
            .arg("--out")
            .arg(tmp.path().join("a")),
    );
    assert!(
        err.contains("bad.toml") && err.contains("unknown field `stesp`"),
        "{err}"
    );
    std::fs::write(&config, "[static.densify]\nevery = 0\n").unwrap();
    let err = run_err(
        skelgs()
            .arg("fit")
            .arg(&data)
            .arg("--config")
            .arg(&config)
            .arg("--out")
            .arg(tmp.path().join("a")),
    );
    assert!(err.contains("static.densify.every"), "{err}");
    let err = run_err(
        skelgs()
            .arg("fit")
            .arg(&data)
            .args(["--frame", "5", "--out"])
            .arg(tmp.path().join("a")),
    );
    assert!(err.contains("canonical frame 5 is out of range"), "{err}");

    std::fs::remove_file(data.join("anchor_2/0001.png")).unwrap();
    let err = run_err(
        skelgs()
            .arg("fit")
            .arg(&data)
            .arg("--out")
            .arg(tmp.path().join("a")),
    );
    assert!(
        err.contains("is not a valid dataset")
            && err.contains("anchor_2: missing frame file: 0001.png"),
        "{err}"
    );
    let err = run_err(
        skelgs()
            .arg("eval")
            .arg(tmp.path().join("nothing"))
            .arg(&data),
    );
    assert!(err.contains("is not an asset folder"), "{err}");
}

#[test]
fn rig_an_asset_extracted_and_imported() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("quadruped");
    run_ok(
        skelgs()
            .args([
                "synth",
                "quadruped",
                "--frames",
                "3",
                "--size",
                "64",
                "--out",
            ])
            .arg(&data),
    );
    let asset = tmp.path().join("asset");
    run_ok(
        skelgs()
            .arg("fit")
            .arg(&data)
            .args(["--preset", "quick", "--stages", "static", "--out"])
            .arg(&asset),
    );
    let png = tmp.path().join("plain.png");
    let err = run_err(
        skelgs()
            .arg("render")
            .arg(&asset)
            .args(["--skeleton", "--size", "64x64", "--out"])
            .arg(&png),
    );
    assert!(err.contains("has no skeleton yet"), "{err}");

    // Bad output paths and inputs are refused before the asset or any file is touched.
    let before = std::fs::read(asset.join("asset.json")).unwrap();
    let err = run_err(
        skelgs()
            .arg("rig")
            .arg(&asset)
            .arg("--mesh-out")
            .arg(tmp.path().join("surface.stl")),
    );
    assert!(err.contains("write a .ply or .obj"), "{err}");
    assert_eq!(
        std::fs::read(asset.join("asset.json")).unwrap(),
        before,
        "not re-rigged"
    );
    let weights = tmp.path().join("w.safetensors");
    std::fs::write(&weights, b"not safetensors").unwrap();
    let still = tmp.path().join("still.png");
    let err = run_err(
        skelgs()
            .arg("render")
            .arg(&asset)
            .args(["--size", "32x32", "--loss-weights"])
            .arg(&weights)
            .arg("--grads-out")
            .arg(tmp.path().join("g.safetensors"))
            .arg("--out")
            .arg(&still),
    );
    assert!(err.contains("w.safetensors"), "{err}");
    assert!(
        !still.exists(),
        "no picture before the loss weights are read"
    );

    let obj = tmp.path().join("surface.obj");
    let out = run_ok(
        skelgs()
            .arg("rig")
            .arg(&asset)
            .arg("--mesh-out")
            .arg(&obj)
            .arg("--compare")
            .arg(&data),
    );
    assert!(out.contains("joints") && out.contains("Chamfer"), "{out}");
    assert!(std::fs::read_to_string(&obj)
        .unwrap()
        .starts_with("# skelgs surface\nv "));
    assert!(asset.join("surface.ply").exists());
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(asset.join("asset.json")).unwrap()).unwrap();
    let joints = manifest["skeleton"]["joints"].as_array().unwrap().clone();
    assert!(joints.len() >= 5, "{} joints", joints.len());
    assert_eq!(joints[0]["parent"], -1);
    assert_eq!(manifest["skinning"]["k"], 4);
    assert_eq!(manifest["stages"], serde_json::json!(["static", "rig"]));
    let n = manifest["statistics"]["static"]["gaussians"]
        .as_u64()
        .unwrap() as usize;
    let file = std::fs::read(asset.join("rig.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&file).unwrap();
    assert_eq!(st.tensor("skin_indices").unwrap().shape(), &[n, 4]);
    let w: Vec<f32> = st
        .tensor("skin_weights")
        .unwrap()
        .data()
        .chunks(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    for row in w.chunks(4) {
        assert!(row.iter().all(|&x| x >= 0.0) && (row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }

    let overlay = tmp.path().join("skeleton.png");
    run_ok(
        skelgs()
            .arg("render")
            .arg(&asset)
            .args(["--skeleton", "--orbit", "0,0,2", "--size", "96x96", "--out"])
            .arg(&overlay),
    );
    let img = image::open(&overlay).unwrap().to_rgb8();
    let red = img
        .pixels()
        .filter(|p| p[0] > 200 && p[1] < 80 && p[2] < 80)
        .count();
    assert!(red > 10, "joints are drawn ({red} red pixels)");

    // Import: the same joints as a rig JSON, scaled by 10 (a rig in other units).
    let scaled: Vec<serde_json::Value> = joints
        .iter()
        .map(|j| {
            let p: Vec<f64> = j["position"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| 10.0 * v.as_f64().unwrap())
                .collect();
            serde_json::json!({"name": j["name"], "parent": j["parent"], "position": p})
        })
        .collect();
    let rig = tmp.path().join("rig.json");
    std::fs::write(
        &rig,
        serde_json::to_vec(&serde_json::json!({"joints": scaled})).unwrap(),
    )
    .unwrap();
    let err = run_err(skelgs().arg("rig").arg(&asset).arg("--import").arg(&rig));
    assert!(
        err.contains("rig.json") && err.contains("--rig-transform"),
        "{err}"
    );
    let out = run_ok(
        skelgs()
            .arg("rig")
            .arg(&asset)
            .arg("--import")
            .arg(&rig)
            .args(["--rig-transform", "0.1,0,0,0", "--skinning", "bone"]),
    );
    assert!(out.contains(&format!("{} joints", joints.len())), "{out}");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(asset.join("asset.json")).unwrap()).unwrap();
    assert_eq!(manifest["skinning"]["mode"], "bone");
    assert!(manifest["rig"]["source"]
        .as_str()
        .unwrap()
        .starts_with("imported from"));

    std::fs::write(&rig, r#"{"joints": [{"name": "a", "parent": 1, "position": [0,0,0]}, {"name": "b", "parent": 0, "position": [0,0.1,0]}]}"#).unwrap();
    let err = run_err(skelgs().arg("rig").arg(&asset).arg("--import").arg(&rig));
    assert!(err.contains("no root"), "{err}");
}

#[test]
fn the_full_pipeline_moves_the_asset_through_every_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, asset, out) = fitted_worm(
        tmp.path(),
        4,
        "[static]\nsteps = 60\nnum_points = 800\n[rigid]\nsteps = 40\n[nonrigid]\nsteps = 30\n",
        &["--preset", "quick"],
    );
    let config = tmp.path().join("short.toml"); // written by fitted_worm
    assert!(
        out.contains("rigid: 4 frames x") && out.contains("pose parameters"),
        "{out}"
    );
    assert!(out.contains("nonrigid: field of"), "{out}");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(asset.join("asset.json")).unwrap()).unwrap();
    assert_eq!(
        manifest["stages"],
        serde_json::json!(["static", "rig", "rigid", "nonrigid"])
    );
    assert_eq!(
        manifest["loss_history"]["nonrigid"]
            .as_array()
            .unwrap()
            .len(),
        30
    );
    assert_eq!(manifest["deformation"]["input"], "posed");
    let file = std::fs::read(asset.join("deform.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&file).unwrap();
    // 4 frames, 2 frames per time cell: 3 time samples; 16 features at resolution 32.
    assert_eq!(st.tensor("planes.0.xt").unwrap().shape(), &[3, 32, 16]);
    assert_eq!(st.tensor("heads.weight").unwrap().shape(), &[10, 64]);
    assert_eq!(
        manifest["loss_history"]["rigid"].as_array().unwrap().len(),
        40
    );
    let joints = manifest["skeleton"]["joints"].as_array().unwrap().len();
    let file = std::fs::read(asset.join("rig.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&file).unwrap();
    assert_eq!(st.tensor("poses").unwrap().shape(), &[4, joints, 4]);
    assert_eq!(st.tensor("root_translation").unwrap().shape(), &[4, 3]);

    // Eval covers every frame now.
    let json = tmp.path().join("eval.json");
    run_ok(
        skelgs()
            .arg("eval")
            .arg(&asset)
            .arg(&data)
            .arg("--json")
            .arg(&json),
    );
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(report["frames"], serde_json::json!([0, 1, 2, 3]));

    let png = tmp.path().join("f2.png");
    run_ok(
        skelgs()
            .arg("render")
            .arg(&asset)
            .args(["--frame", "2", "--skeleton", "--size", "48x48", "--out"])
            .arg(&png),
    );
    assert!(image::open(&png).is_ok());
    let err = run_err(
        skelgs()
            .arg("render")
            .arg(&asset)
            .args(["--frame", "9", "--out"])
            .arg(&png),
    );
    assert!(err.contains("--frame 9 is out of range"), "{err}");
    let gif = tmp.path().join("clip.gif");
    run_ok(
        skelgs()
            .arg("render")
            .arg(&asset)
            .args(["--frames", "all", "--beside"])
            .arg(&data)
            .arg("--out")
            .arg(&gif),
    );
    use image::AnimationDecoder;
    let decoder = image::codecs::gif::GifDecoder::new(std::io::BufReader::new(
        std::fs::File::open(&gif).unwrap(),
    ))
    .unwrap();
    let frames: Vec<_> = decoder.into_frames().collect::<Result<_, _>>().unwrap();
    assert_eq!(frames.len(), 4);
    assert_eq!(
        frames[0].buffer().width(),
        3 * 48,
        "truth | reference view | eval view"
    );

    // Re-rigging drops the motion, which no longer fits the new skeleton.
    run_ok(skelgs().arg("rig").arg(&asset).args(["--max-joints", "6"]));
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(asset.join("asset.json")).unwrap()).unwrap();
    assert_eq!(manifest["stages"], serde_json::json!(["static", "rig"]));
    assert!(manifest["loss_history"].get("rigid").is_none());
    assert!(manifest["loss_history"].get("nonrigid").is_none());
    assert!(manifest.get("deformation").is_none());
    // The rigid stage alone continues from the rigged asset.
    run_ok(
        skelgs()
            .arg("fit")
            .arg(&data)
            .args(["--preset", "quick", "--stages", "rigid", "--config"])
            .arg(&config)
            .arg("--out")
            .arg(&asset),
    );
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(asset.join("asset.json")).unwrap()).unwrap();
    assert_eq!(
        manifest["stages"],
        serde_json::json!(["static", "rig", "rigid"])
    );

    // Zero rigid steps: the static model held still (identity poses); the asset still
    // reads back (its final loss is NaN, JSON null).
    std::fs::write(&config, "[rigid]\nsteps = 0\n").unwrap();
    run_ok(
        skelgs()
            .arg("fit")
            .arg(&data)
            .args(["--preset", "quick", "--stages", "rigid", "--config"])
            .arg(&config)
            .arg("--out")
            .arg(&asset),
    );
    run_ok(skelgs().arg("eval").arg(&asset).arg(&data));
}

#[test]
fn ablate_fits_three_modes_from_one_static_stage() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("worm");
    run_ok(
        skelgs()
            .args(["synth", "worm", "--frames", "4", "--size", "48", "--out"])
            .arg(&data),
    );
    let config = tmp.path().join("short.toml");
    std::fs::write(
        &config,
        "[static]\nsteps = 40\nnum_points = 600\n[rigid]\nsteps = 20\n[nonrigid]\nsteps = 20\n",
    )
    .unwrap();
    let out_dir = tmp.path().join("ablation");
    let ablate = || {
        let mut c = skelgs();
        c.arg("ablate")
            .arg(&data)
            .args(["--preset", "quick", "--config"])
            .arg(&config)
            .arg("--out")
            .arg(&out_dir);
        // Table 3's LPIPS column, from the fixture network.
        if cfg!(feature = "metrics") {
            c.arg("--lpips")
                .arg(testdata("metrics/lpips_alex/safetensors"));
        }
        c
    };
    let out = run_ok(&mut ablate());
    assert!(
        out.contains("| full |") && out.contains("| rigid |") && out.contains("| nonrigid |"),
        "{out}"
    );
    let table: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out_dir.join("ablation.json")).unwrap()).unwrap();
    let rows = table["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 3);
    let row = |mode: &str| rows.iter().find(|r| r["mode"] == mode).unwrap();
    // Rigid has no field, non-rigid no skeleton, full both.
    assert_eq!(row("rigid")["field_parameters"], 0);
    assert_eq!(row("nonrigid")["motion_parameters"], 0);
    assert!(row("full")["field_parameters"].as_u64().unwrap() > 0);
    assert!(row("full")["motion_parameters"].as_u64().unwrap() > 0);
    // The static stage is shared: every mode starts from the same canonical model.
    let statics: Vec<f64> = rows
        .iter()
        .map(|r| r["seconds"][0][1].as_f64().unwrap())
        .collect();
    assert!(statics.iter().all(|s| *s == statics[0]), "{statics:?}");
    let manifest = |mode: &str| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(out_dir.join(mode).join("asset.json")).unwrap())
            .unwrap()
    };
    assert!(manifest("nonrigid").get("skeleton").is_none());
    assert_eq!(manifest("nonrigid")["deformation"]["input"], "canonical");
    assert!(std::path::Path::new(&out_dir.join("ablation.md")).is_file());
    // The synth dataset's true motion scores the modes with a skeleton, and only those.
    for mode in ["rigid", "full"] {
        let e = row(mode)["joint_error"].as_array().unwrap();
        let (mean, max) = (e[0].as_f64().unwrap(), e[1].as_f64().unwrap());
        assert!(mean.is_finite() && mean <= max, "{mode}: {e:?}");
    }
    assert!(row("nonrigid")["joint_error"].is_null());
    if cfg!(feature = "metrics") {
        assert!(out.contains("| LPIPS |"), "{out}");
        for mode in ["rigid", "nonrigid", "full"] {
            let l = row(mode)["lpips"].as_f64().unwrap();
            assert!(l > 0.0 && l < 1.0, "{mode}: {l}");
        }
    }
    let json = tmp.path().join("eval.json");
    let sheet = tmp.path().join("eval.png");
    let out = run_ok(
        skelgs()
            .arg("eval")
            .arg(out_dir.join("rigid"))
            .arg(&data)
            .arg("--json")
            .arg(&json)
            .arg("--sheet")
            .arg(&sheet)
            .arg("--tracks")
            .arg(tmp.path().join("tracks.png")),
    );
    assert!(out.contains("motion vs ground truth"), "{out}");
    let tracks = image::open(tmp.path().join("tracks.png"))
        .unwrap()
        .to_rgb8();
    // One panel per tracked joint (up to six), the fitted curve drawn in red.
    assert!(tracks.height() > 200, "{}", tracks.height());
    assert!(tracks.pixels().any(|p| p.0 == [200, 60, 30]));
    // A dataset without true motion is refused by name.
    let truth = data.join("ground_truth.json");
    std::fs::rename(&truth, tmp.path().join("truth.json")).unwrap();
    let err = run_err(
        skelgs()
            .arg("eval")
            .arg(out_dir.join("rigid"))
            .arg(&data)
            .arg("--tracks")
            .arg(tmp.path().join("no.png")),
    );
    std::fs::rename(tmp.path().join("truth.json"), &truth).unwrap();
    assert!(err.contains("has no ground_truth.json"), "{err}");
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let motion = &report["motion"];
    assert_eq!(motion["matched_by"], "distance");
    assert!(motion["matched"].as_u64().unwrap() >= 1, "{motion}");
    assert_eq!(motion["frames"].as_array().unwrap().len(), 4);
    assert_eq!(
        motion["mean_error"].as_f64().unwrap(),
        row("rigid")["joint_error"][0].as_f64().unwrap()
    );
    assert!(image::open(&sheet).is_ok());

    // Resuming a finished ablation runs no stage again: the five stages are kept.
    let again = run_ok(ablate().arg("--resume"));
    assert_eq!(
        again.matches(": kept (the asset has it").count(),
        5,
        "{again}"
    );
    assert!(!again.contains("Gaussians (cloned"), "{again}");

    // A field-only asset renders at any frame.
    let png = tmp.path().join("n.png");
    run_ok(
        skelgs()
            .arg("render")
            .arg(out_dir.join("nonrigid"))
            .args(["--frame", "3", "--size", "48x48", "--out"])
            .arg(&png),
    );
    assert!(image::open(&png).is_ok());
}

#[test]
fn print_config_reads_back_through_config() {
    let tmp = tempfile::tempdir().unwrap();
    let printed =
        run_ok(skelgs().args(["fit", "--print-config", "--preset", "quick", "--seed", "5"]));
    assert!(
        printed.contains("[rig]") && printed.contains("[static.loss]"),
        "{printed}"
    );
    let file = tmp.path().join("c.toml");
    std::fs::write(&file, &printed).unwrap();
    // Over the other preset, the printed file gives back the same configuration.
    let again = run_ok(
        skelgs()
            .args(["fit", "--print-config", "--preset", "paper", "--config"])
            .arg(&file),
    );
    assert_eq!(again, printed);
    let err = run_err(skelgs().args(["fit", "--preset", "fast", "--print-config"]));
    assert!(err.contains("possible values: paper, quick"), "{err}");
}

#[test]
fn cpu_prior_preset_prints_its_schedule_and_expected_time() {
    let printed = run_ok(skelgs().args(["fit", "--print-config", "--preset", "cpu-prior"]));
    assert!(printed.contains("dynamic_every = 10"), "{printed}");
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("worm");
    run_ok(
        skelgs()
            .args(["synth", "worm", "--frames", "4", "--size", "32", "--out"])
            .arg(&data),
    );
    // The estimate comes before the fit; the weights (missing here) load only when the
    // first stage needs them, so the fit then fails.
    let fit = |extra: &[&str]| {
        skelgs()
            .arg("fit")
            .arg(&data)
            .arg("--out")
            .arg(tmp.path().join("asset"))
            .args(["--preset", "cpu-prior", "--prior", "zero123", "--zero123"])
            .arg(tmp.path().join("no_weights"))
            .args(extra)
            .output()
            .unwrap()
    };
    let out = fit(&["--mode", "full"]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(!out.status.success());
    assert!(
        stdout.contains("expected wall time of the prior: 580 SDS evaluations × 6.8 s (a stated per-step estimate"),
        "{stdout}"
    );
    let out = fit(&["--stages", "static", "--sds-seconds", "6"]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("500 SDS evaluations × 6.0 s (--sds-seconds, as measured) ≈ 50 min"),
        "{stdout}"
    );
}

#[test]
fn edit_export_import_and_check_an_asset() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, asset, _) = fitted_worm(
        tmp.path(),
        6,
        "[static]\nsteps = 40\nnum_points = 600\n[rigid]\nsteps = 20\n[nonrigid]\nsteps = 10\n",
        &["--preset", "quick"],
    );
    let out = run_ok(skelgs().args(["asset", "check"]).arg(&asset));
    assert!(out.contains("valid asset"), "{out}");
    let manifest = |dir: &std::path::Path| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(dir.join("asset.json")).unwrap()).unwrap()
    };
    // By default the rigid stage simplifies the extracted skeleton (a 20-step fit
    // barely bends, so chain joints merge) and records what it did.
    let simplified = &manifest(&asset)["simplified"];
    assert_eq!(simplified["kept"], true, "{simplified}");
    assert_eq!(
        simplified["joints_after"].as_u64().unwrap() as usize,
        manifest(&asset)["skeleton"]["joints"]
            .as_array()
            .unwrap()
            .len()
    );
    assert!(simplified["joints_after"].as_u64() < simplified["joints_before"].as_u64());
    let joint = manifest(&asset)["skeleton"]["joints"][1]["name"]
        .as_str()
        .unwrap()
        .to_string();

    // The export resampled to another rate: the same duration, a key on every frame.
    let bvh = tmp.path().join("m.bvh");
    run_ok(
        skelgs()
            .arg("export")
            .arg(&asset)
            .args(["--fps", "24", "--bvh"])
            .arg(&bvh),
    );
    let text = std::fs::read_to_string(&bvh).unwrap();
    let fps = manifest(&asset)["fps"].as_f64().unwrap();
    let frames = (5.0 / fps * 24.0 - 1e-6).ceil() as usize + 1;
    assert!(
        text.contains(&format!("Frames: {frames}")),
        "{frames} frames expected"
    );
    assert!(text.contains("Frame Time: 0.041666"), "1/24 s per frame");
    // Bad outputs and inputs are refused before anything is written.
    let jpg = tmp.path().join("still.jpg");
    let err = run_err(skelgs().arg("render").arg(&asset).arg("--out").arg(&jpg));
    assert!(err.contains("a still is written as .png"), "{err}");
    assert!(!jpg.exists());
    let failed = tmp.path().join("failed_edit");
    let err = run_err(
        skelgs()
            .arg("edit")
            .arg(&asset)
            .args(["--rotate", "no_such_joint@3=40,0,0", "--out"])
            .arg(&failed),
    );
    assert!(err.contains("no_such_joint"), "{err}");
    assert!(!failed.exists(), "a failed edit leaves no folder");

    // An edit: exact at the key, written as a new asset that checks and renders.
    let edited = tmp.path().join("edited");
    let out = run_ok(
        skelgs()
            .arg("edit")
            .arg(&asset)
            .args([
                "--rotate",
                &format!("{joint}@3=40,0,0"),
                "--window",
                "2",
                "--out",
            ])
            .arg(&edited),
    );
    assert!(out.contains("1 edit(s)"), "{out}");
    run_ok(skelgs().args(["asset", "check"]).arg(&edited));
    assert_eq!(manifest(&edited)["motion"]["window"], 0);
    let file = std::fs::read(edited.join("rig.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&file).unwrap();
    let poses: Vec<f32> = st
        .tensor("poses")
        .unwrap()
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let joints = poses.len() / 4 / 6;
    let q = &poses[4 * (3 * joints + 1)..4 * (3 * joints + 1) + 4];
    let half = 20f32.to_radians();
    assert!(
        (q[0] - half.cos()).abs() < 1e-5 && (q[1] - half.sin()).abs() < 1e-5,
        "{q:?}"
    );
    let png = tmp.path().join("e.png");
    run_ok(
        skelgs()
            .arg("render")
            .arg(&edited)
            .args(["--frame", "3", "--skeleton", "--size", "48x48", "--out"])
            .arg(&png),
    );
    // Retiming: twice as fast halves the clip.
    let fast = tmp.path().join("fast");
    run_ok(
        skelgs()
            .arg("edit")
            .arg(&edited)
            .args(["--speed", "2", "--out"])
            .arg(&fast),
    );
    assert_eq!(manifest(&fast)["frames"], 3);
    run_ok(skelgs().args(["asset", "check"]).arg(&fast));

    // Export, and the GLB's motion back onto the asset equals the edited motion.
    let glb = tmp.path().join("a.glb");
    let bvh = tmp.path().join("a.bvh");
    let plys = tmp.path().join("plys");
    let out = run_ok(
        skelgs()
            .arg("export")
            .arg(&edited)
            .arg("--glb")
            .arg(&glb)
            .arg("--bvh")
            .arg(&bvh)
            .arg("--ply-frames")
            .arg(&plys),
    );
    assert!(out.contains("6 frames of animation"), "{out}");
    assert_eq!(std::fs::read_dir(&plys).unwrap().count(), 6);
    for (source, name) in [(&glb, "from_glb"), (&bvh, "from_bvh")] {
        let back = tmp.path().join(name);
        run_ok(
            skelgs()
                .arg("import-motion")
                .arg(&asset)
                .arg(source)
                .arg("--out")
                .arg(&back),
        );
        let file = std::fs::read(back.join("rig.safetensors")).unwrap();
        let st = safetensors::SafeTensors::deserialize(&file).unwrap();
        let got: Vec<f32> = st
            .tensor("poses")
            .unwrap()
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        for (a, b) in got.chunks(4).zip(poses.chunks(4)) {
            let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
            assert!(dot.abs() > 1.0 - 1e-5, "{name}: {a:?} vs {b:?}");
        }
    }

    // Corruptions are named.
    let broken = tmp.path().join("broken");
    run_ok(
        skelgs()
            .arg("edit")
            .arg(&asset)
            .args(["--reverse", "--out"])
            .arg(&broken),
    );
    let good = manifest(&broken);
    let mut m = good.clone();
    m["stages"] = serde_json::json!(["rig", "static"]);
    std::fs::write(broken.join("asset.json"), m.to_string()).unwrap();
    let err = run_err(skelgs().args(["asset", "check"]).arg(&broken));
    assert!(err.contains("out of order"), "{err}");
    // The canonical model is one of the asset's own files, never a path elsewhere.
    let mut m = good.clone();
    m["canonical"] = serde_json::json!("../elsewhere.ply");
    std::fs::write(broken.join("asset.json"), m.to_string()).unwrap();
    let err = run_err(skelgs().args(["asset", "check"]).arg(&broken));
    assert!(
        err.contains("asset.json") && err.contains("canonical is \"../elsewhere.ply\""),
        "{err}"
    );
    std::fs::write(broken.join("asset.json"), good.to_string()).unwrap();
    run_ok(skelgs().args(["asset", "check"]).arg(&broken));
    // A rig file with poses of the wrong shape, then with weights that do not sum to 1.
    let rig = broken.join("rig.safetensors");
    let good_rig = std::fs::read(&rig).unwrap();
    let rewrite = |edit: &TensorEdit| {
        let st = safetensors::SafeTensors::deserialize(&good_rig).unwrap();
        let mut out: Vec<(String, Vec<usize>, Vec<u8>, safetensors::Dtype)> = Vec::new();
        for (name, t) in st.tensors() {
            let (shape, bytes) = if t.dtype() == safetensors::Dtype::F32 {
                let v: Vec<f32> = t
                    .data()
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect();
                let (shape, v) = edit(&name, v);
                let shape = if shape.is_empty() {
                    t.shape().to_vec()
                } else {
                    shape
                };
                (shape, v.iter().flat_map(|x| x.to_le_bytes()).collect())
            } else {
                (t.shape().to_vec(), t.data().to_vec())
            };
            out.push((name, shape, bytes, t.dtype()));
        }
        let views: Vec<(String, safetensors::tensor::TensorView)> = out
            .iter()
            .map(|(n, shape, bytes, dtype)| {
                (
                    n.clone(),
                    safetensors::tensor::TensorView::new(*dtype, shape.clone(), bytes).unwrap(),
                )
            })
            .collect();
        std::fs::write(&rig, safetensors::serialize(views, None).unwrap()).unwrap();
    };
    rewrite(&|name, v| {
        if name == "poses" {
            let n = v.len() / 4;
            (vec![n, 4, 1], v)
        } else {
            (vec![], v)
        }
    });
    let err = run_err(skelgs().args(["asset", "check"]).arg(&broken));
    assert!(
        err.contains("rig.safetensors") && err.contains("'poses'"),
        "{err}"
    );
    rewrite(&|name, v| {
        if name == "skin_weights" {
            (vec![], v.iter().map(|_| 0.5).collect())
        } else {
            (vec![], v)
        }
    });
    let err = run_err(skelgs().args(["asset", "check"]).arg(&broken));
    assert!(err.contains("not ≥ 0 with sum 1"), "{err}");
    std::fs::write(&rig, &good_rig).unwrap();
    std::fs::write(broken.join("deform.safetensors"), b"junk").unwrap();
    let err = run_err(skelgs().args(["asset", "check"]).arg(&broken));
    assert!(err.contains("deform.safetensors"), "{err}");
    let err = run_err(
        skelgs()
            .arg("edit")
            .arg(&asset)
            .args(["--rotate", "nosuchjoint@1=1,2,3", "--out"])
            .arg(&broken),
    );
    assert!(err.contains("no joint \"nosuchjoint\""), "{err}");
}

/// A change of a float tensor (name, values) → (new shape, or empty to keep it; values).
type TensorEdit = dyn Fn(&str, Vec<f32>) -> (Vec<usize>, Vec<f32>);

/// Float32 tensor `name` of a safetensors file.
fn tensor_f32(path: &std::path::Path, name: &str) -> Vec<f32> {
    let file = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&file).unwrap();
    st.tensor(name)
        .unwrap()
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

#[test]
fn blender_imports_the_export_and_its_edit_comes_back() {
    let has_blender = Command::new("blender")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !has_blender {
        eprintln!("skipping: blender is not installed (apt-get install blender python3-numpy)");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let (_, asset, _) = fitted_worm(
        tmp.path(),
        6,
        "[static]\nsteps = 40\nnum_points = 600\n[rigid]\nsteps = 20\n",
        &["--mode", "rigid", "--preset", "quick", "--simplify", "off"],
    );
    let (glb, bvh) = (tmp.path().join("a.glb"), tmp.path().join("a.bvh"));
    run_ok(
        skelgs()
            .arg("export")
            .arg(&asset)
            .arg("--glb")
            .arg(&glb)
            .arg("--bvh")
            .arg(&bvh),
    );
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(asset.join("asset.json")).unwrap()).unwrap();
    let joints = manifest["skeleton"]["joints"].as_array().unwrap();
    // --simplify off: the extracted skeleton stays whole.
    assert!(manifest.get("simplified").is_none(), "{manifest}");
    assert_eq!(manifest["config"]["rigid"]["simplify"]["enabled"], false);
    assert_eq!(
        joints.len(),
        manifest["rig"]["joints"].as_u64().unwrap() as usize
    );
    let bone = joints[1]["name"].as_str().unwrap();
    let (edited_glb, report) = (tmp.path().join("b.glb"), tmp.path().join("report.json"));
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tools/blender_roundtrip.py");
    let out = Command::new("blender")
        .args(["-b", "--factory-startup", "--python-exit-code", "1", "-P"])
        .arg(&script)
        .arg("--")
        .arg(&glb)
        .arg(&bvh)
        .arg(&edited_glb)
        .arg(&report)
        .args(["16", bone, "2", "30"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "blender failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    eprintln!("blender import: {r}");
    assert_eq!(r["bones"], joints.len());
    assert_eq!(r["frames"], 6);
    assert!(!r["skinned_meshes"].as_array().unwrap().is_empty(), "{r}");
    assert_eq!(r["bvh_bones"], joints.len());
    assert_eq!(r["bvh_frames"], 6);

    // The Blender edit comes back: 30° at (frame 2, that bone), nothing else changed.
    let (plain, back) = (tmp.path().join("plain"), tmp.path().join("back"));
    for (file, dir) in [(&glb, &plain), (&edited_glb, &back)] {
        run_ok(
            skelgs()
                .arg("import-motion")
                .arg(&asset)
                .arg(file)
                .arg("--out")
                .arg(dir),
        );
    }
    let a = tensor_f32(&plain.join("rig.safetensors"), "poses");
    let b = tensor_f32(&back.join("rig.safetensors"), "poses");
    assert_eq!(a.len(), b.len());
    let n = joints.len();
    for (i, (qa, qb)) in a.chunks(4).zip(b.chunks(4)).enumerate() {
        let dot: f32 = qa.iter().zip(qb).map(|(x, y)| x * y).sum();
        let sign = dot.signum();
        let err = qa
            .iter()
            .zip(qb)
            .map(|(x, y)| (x - sign * y).abs())
            .fold(0.0f32, f32::max);
        if i == 2 * n + 1 {
            let angle = 2.0 * dot.abs().min(1.0).acos();
            assert!(
                (angle.to_degrees() - 30.0).abs() < 0.1,
                "edited by {}°",
                angle.to_degrees()
            );
        } else {
            assert!(err < 1e-4, "frame {} joint {}: error {err}", i / n, i % n);
        }
    }
}

#[test]
fn prior_verify_checks_a_fixture_folder() {
    let folder = testdata("zero123/tiny_ashawkey");
    let mut cmd = skelgs();
    cmd.args(["prior", "verify"]).arg(&folder);
    if cfg!(feature = "zero123") {
        let out = run_ok(&mut cmd);
        assert!(
            out.contains("within tolerance") && out.contains("sds.grad_image"),
            "{out}"
        );
        // A folder that is not a model is named.
        let err = run_err(skelgs().args(["prior", "verify"]).arg(testdata_dir()));
        assert!(err.contains("not a zero123 folder"), "{err}");
        // A Zero123++ fixture, told by its case.json.
        let out = run_ok(
            skelgs()
                .args(["prior", "verify"])
                .arg(testdata("zero123pp")),
        );
        assert!(
            out.contains("within tolerance") && out.contains("step0.reference.mid_block"),
            "{out}"
        );
    } else {
        let err = run_err(&mut cmd);
        assert!(err.contains("without the zero123 feature"), "{err}");
    }
}

#[test]
fn fit_with_the_zero123_prior() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("worm");
    run_ok(
        skelgs()
            .args(["synth", "worm", "--frames", "2", "--size", "48", "--out"])
            .arg(&data),
    );
    let config = tmp.path().join("short.toml");
    std::fs::write(
        &config,
        "[static]\nsteps = 12\nnum_points = 400\n[rigid]\nsteps = 6\n[nonrigid]\nsteps = 5\n\
         [prior]\nviews_per_step = 1\n",
    )
    .unwrap();
    let asset = tmp.path().join("asset");
    let mut cmd = skelgs();
    // Every stage is guided: one SDS view per step of each.
    cmd.arg("fit")
        .arg(&data)
        .args(["--preset", "quick", "--prior", "zero123", "--zero123"])
        .arg(testdata("zero123/tiny_ashawkey"))
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(&asset);
    if cfg!(feature = "zero123") {
        let out = run_ok(&mut cmd);
        for steps in ["12 steps", "rigid: ", "6 steps", "nonrigid: ", "5 steps"] {
            assert!(out.contains(steps), "{steps}: {out}");
        }
        run_ok(skelgs().args(["asset", "check"]).arg(&asset));
    } else {
        let err = run_err(&mut cmd);
        assert!(err.contains("zero123 feature"), "{err}");
    }
    // --prior needs its weights.
    let err = run_err(
        skelgs()
            .arg("fit")
            .arg(&data)
            .args(["--prior", "zero123", "--out"])
            .arg(&asset),
    );
    assert!(err.contains("--zero123"), "{err}");
}

#[test]
fn prepare_a_video_into_a_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let video = tmp.path().join("video");
    std::fs::create_dir_all(&video).unwrap();
    // Three 40x30 RGBA frames of a square moving right, transparent around it.
    for k in 0..3u32 {
        let img = image::RgbaImage::from_fn(40, 30, |x, y| {
            if (8 + 4 * k..18 + 4 * k).contains(&x) && (10..20).contains(&y) {
                image::Rgba([200, 40, 40, 255])
            } else {
                image::Rgba([0, 0, 0, 0])
            }
        });
        img.save(video.join(format!("{k}.png"))).unwrap();
    }
    let data = tmp.path().join("data");
    run_ok(
        skelgs()
            .arg("prepare")
            .arg(&video)
            .args(["--size", "32", "--out"])
            .arg(&data),
    );
    let out = run_ok(skelgs().args(["dataset", "check"]).arg(&data));
    assert!(out.contains("valid"), "{out}");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("dataset.json")).unwrap()).unwrap();
    assert_eq!(manifest["frames"], 3);
    // One crop for the whole clip: the square still moves across the frames.
    let centre_x = |k: usize| {
        let img = image::open(data.join(format!("ref/{k:04}.png")))
            .unwrap()
            .to_rgba8();
        let xs: Vec<u32> = img
            .enumerate_pixels()
            .filter(|p| p.2[3] > 127)
            .map(|p| p.0)
            .collect();
        xs.iter().sum::<u32>() as f32 / xs.len() as f32
    };
    assert!(
        centre_x(2) > centre_x(0) + 3.0,
        "{} vs {}",
        centre_x(2),
        centre_x(0)
    );
    // A gap in the numbering is named.
    std::fs::rename(video.join("1.png"), video.join("7.png")).unwrap();
    let err = run_err(
        skelgs()
            .arg("prepare")
            .arg(&video)
            .arg("--out")
            .arg(tmp.path().join("gap")),
    );
    assert!(err.contains("frame 1 is missing"), "{err}");
    std::fs::rename(video.join("7.png"), video.join("1.png")).unwrap();

    // Six Zero-1-to-3 anchors per frame (the tiny model: the plumbing, not the pictures).
    let mut cmd = skelgs();
    cmd.arg("prepare")
        .arg(&video)
        .args(["--size", "32", "--steps", "3", "--anchors-zero123"])
        .arg(testdata("zero123/tiny_ashawkey"))
        .arg("--out")
        .arg(tmp.path().join("anchored"));
    if cfg!(feature = "zero123") {
        run_ok(&mut cmd);
        let m: serde_json::Value = serde_json::from_slice(
            &std::fs::read(tmp.path().join("anchored/dataset.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(m["views"].as_array().unwrap().len(), 7);
        let anchor = tmp.path().join("anchored/anchor_5/0002.png");
        let views = std::fs::read(&anchor).unwrap();
        // Each frame's six views are kept; a rerun without one of them makes only it,
        // and the same views.
        let cache = tmp.path().join("anchored.zero123");
        let mut kept: Vec<PathBuf> = std::fs::read_dir(&cache)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        kept.sort();
        let frames = kept.len();
        assert!(frames >= 3, "{kept:?}");
        std::fs::remove_file(&kept[2]).unwrap();
        std::fs::remove_dir_all(tmp.path().join("anchored")).unwrap();
        let out = cmd.output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{err}");
        assert!(
            err.contains(&format!(
                "{} of {frames} frames' views already made",
                frames - 1
            )),
            "{err}"
        );
        assert_eq!(std::fs::read(&anchor).unwrap(), views);
    } else {
        let err = run_err(&mut cmd);
        assert!(err.contains("zero123 feature"), "{err}");
    }
}

/// Zero123++ anchors (the tiny model: the plumbing, not the pictures), each frame's grid
/// kept beside the dataset; a run killed after its first grid, started again, makes
/// only the second and ends with the same dataset as a run never stopped.
#[test]
fn prepare_makes_zero123pp_anchors_and_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("jay");
    let cache = tmp.path().join("jay.zero123pp");
    let prepare = || {
        let mut cmd = skelgs();
        cmd.arg("prepare")
            .arg(testdata("real/pecking_blue_jay"))
            .args([
                "--size",
                "32",
                "--frames",
                "2",
                "--steps",
                "1",
                "--anchors-zero123pp",
            ])
            .arg(testdata("zero123pp/model"))
            .arg("--out")
            .arg(&out);
        cmd
    };
    if !cfg!(feature = "zero123") {
        let err = run_err(&mut prepare());
        assert!(err.contains("zero123 feature"), "{err}");
        return;
    }
    let files = |dir: &Path| -> Vec<(PathBuf, Vec<u8>)> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        v.sort();
        v.into_iter()
            .map(|p| (p.clone(), std::fs::read(&p).unwrap()))
            .collect()
    };
    run_ok(&mut prepare());
    let m = manifest(&out);
    assert_eq!(m["views"].as_array().unwrap().len(), 7);
    assert!(
        m["source"].as_str().unwrap().contains("Zero123++ v1.2"),
        "{m}"
    );
    let grids = files(&cache);
    assert_eq!(
        grids.len(),
        2,
        "{:?}",
        grids.iter().map(|g| &g.0).collect::<Vec<_>>()
    );
    assert_eq!(image::image_dimensions(&grids[0].0).unwrap(), (640, 960));
    let anchors: Vec<_> = (0..6)
        .map(|i| files(&out.join(format!("anchor_{i}"))))
        .collect();
    assert_eq!(anchors[5].len(), 2);

    // Killed once its first grid is written.
    std::fs::remove_dir_all(&out).unwrap();
    std::fs::remove_dir_all(&cache).unwrap();
    let mut child = prepare()
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let started = std::time::Instant::now();
    let grid_count = || {
        std::fs::read_dir(&cache).map_or(0, |d| {
            d.filter(|e| {
                e.as_ref()
                    .unwrap()
                    .path()
                    .extension()
                    .is_some_and(|x| x == "png")
            })
            .count()
        })
    };
    while grid_count() == 0 {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before its first grid"
        );
        assert!(started.elapsed().as_secs() < 300, "no grid after 300 s");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert_eq!(grid_count(), 1, "killed after the first grid");
    assert!(!out.join("dataset.json").exists());

    let run = prepare().output().unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{err}");
    assert!(err.contains("1 of 2 grids already made"), "{err}");
    assert_eq!(
        files(&cache),
        grids,
        "the resumed grids equal the uninterrupted run's"
    );
    for (i, a) in anchors.iter().enumerate() {
        assert_eq!(&files(&out.join(format!("anchor_{i}"))), a, "anchor_{i}");
    }
}

/// A red square moving right over a plain grey background, frame `k` of 64x48 (no
/// alpha: the masks must be found).
fn moving_square(k: u32) -> image::RgbaImage {
    image::RgbaImage::from_fn(64, 48, |x, y| {
        if (12 + 3 * k..26 + 3 * k).contains(&x) && (14..30).contains(&y) {
            image::Rgba([210, 30, 30, 255])
        } else {
            image::Rgba([120, 122, 125, 255])
        }
    })
}

/// The mean x of the mask (alpha > 127) of a written frame.
fn mask_centre_x(path: &Path) -> f32 {
    let img = image::open(path).unwrap().to_rgba8();
    let xs: Vec<u32> = img
        .enumerate_pixels()
        .filter(|p| p.2[3] > 127)
        .map(|p| p.0)
        .collect();
    assert!(!xs.is_empty(), "{}: empty mask", path.display());
    xs.iter().sum::<u32>() as f32 / xs.len() as f32
}

fn manifest(data: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(data.join("dataset.json")).unwrap()).unwrap()
}

#[test]
fn prepare_reads_folders_gifs_videos_masks_and_grids() {
    // Masks by the order of preference, without an ISNet the environment may name.
    let prepare = || {
        let mut cmd = skelgs();
        cmd.env_remove("SKELGS_ISNET").arg("prepare");
        cmd
    };
    let tmp = tempfile::tempdir().unwrap();
    // Frames f1.png … f10.png: natural order puts f10 last.
    let folder = tmp.path().join("frames");
    std::fs::create_dir_all(&folder).unwrap();
    for k in 0..10u32 {
        moving_square(k)
            .save(folder.join(format!("f{}.png", k + 1)))
            .unwrap();
    }
    let data = tmp.path().join("from_folder");
    let err_text = run_ok(
        prepare()
            .arg(&folder)
            .args(["--size", "32", "--out"])
            .arg(&data),
    );
    assert!(err_text.contains("plain-background"), "{err_text}");
    let m = manifest(&data);
    assert_eq!(m["frames"], 10);
    assert!(
        m["source"].as_str().unwrap().contains("plain-background"),
        "{m}"
    );
    let xs: Vec<f32> = (0..10)
        .map(|k| mask_centre_x(&data.join(format!("ref/{k:04}.png"))))
        .collect();
    assert!(
        xs.windows(2).all(|w| w[1] > w[0]),
        "natural order keeps the motion: {xs:?}"
    );

    // The same frames as a GIF at 10 fps, every other frame kept (--fps 5).
    let gif = tmp.path().join("clip.gif");
    {
        use image::codecs::gif::{GifEncoder, Repeat};
        let mut bytes = Vec::new();
        let mut enc = GifEncoder::new(&mut bytes);
        enc.set_repeat(Repeat::Infinite).unwrap();
        for k in 0..10 {
            enc.encode_frame(image::Frame::from_parts(
                moving_square(k),
                0,
                0,
                image::Delay::from_numer_denom_ms(100, 1),
            ))
            .unwrap();
        }
        drop(enc);
        std::fs::write(&gif, bytes).unwrap();
    }
    let data = tmp.path().join("from_gif");
    run_ok(
        prepare()
            .arg(&gif)
            .args(["--size", "32", "--fps", "5", "--out"])
            .arg(&data),
    );
    let m = manifest(&data);
    assert_eq!(m["frames"], 5);
    assert!((m["fps"].as_f64().unwrap() - 5.0).abs() < 1e-3, "{m}");

    // An MP4 made with ffmpeg: 4 frames kept evenly from 1 s to the end.
    let has_ffmpeg = Command::new("ffmpeg").arg("-version").output().is_ok();
    if std::env::var_os("CI").is_some() {
        assert!(has_ffmpeg, "CI must install ffmpeg (.ci/run)");
    }
    if has_ffmpeg {
        let mp4 = tmp.path().join("clip.mp4");
        let status = Command::new("ffmpeg")
            .args([
                "-v",
                "error",
                "-y",
                "-framerate",
                "10",
                "-start_number",
                "1",
                "-i",
            ])
            .arg(folder.join("f%d.png"))
            .args([
                "-c:v",
                "libx264",
                "-pix_fmt",
                "yuv420p",
                "-vf",
                "scale=64:48",
            ])
            .arg(&mp4)
            .status()
            .unwrap();
        assert!(status.success());
        let data = tmp.path().join("from_mp4");
        run_ok(
            prepare()
                .arg(&mp4)
                .args(["--size", "32", "--start", "0.2", "--frames", "4", "--out"])
                .arg(&data),
        );
        assert_eq!(manifest(&data)["frames"], 4);
        let xs: Vec<f32> = (0..4)
            .map(|k| mask_centre_x(&data.join(format!("ref/{k:04}.png"))))
            .collect();
        assert!(xs.windows(2).all(|w| w[1] > w[0]), "{xs:?}");
        // Without ffmpeg on the PATH the message says how to install it.
        let err = run_err(
            prepare()
                .env("PATH", tmp.path())
                .arg(&mp4)
                .arg("--out")
                .arg(tmp.path().join("none")),
        );
        assert!(err.contains("apt install ffmpeg"), "{err}");
    }

    // --masks: files named as the frames; only the left half of each square is object.
    let masks = tmp.path().join("masks");
    std::fs::create_dir_all(&masks).unwrap();
    for k in 0..10u32 {
        image::GrayImage::from_fn(64, 48, |x, y| {
            image::Luma([
                if (12 + 3 * k..19 + 3 * k).contains(&x) && (14..30).contains(&y) {
                    255
                } else {
                    0
                },
            ])
        })
        .save(masks.join(format!("f{}.png", k + 1)))
        .unwrap();
    }
    let data = tmp.path().join("from_masks");
    run_ok(
        prepare()
            .arg(&folder)
            .args(["--size", "32", "--border", "0.1", "--masks"])
            .arg(&masks)
            .arg("--out")
            .arg(&data),
    );
    assert!(manifest(&data)["source"]
        .as_str()
        .unwrap()
        .contains("mask files"));
    // The object is the left half: red under the mask, its right half outside.
    let f0 = image::open(data.join("ref/0000.png")).unwrap().to_rgba8();
    let red_opaque = f0.pixels().filter(|p| p[3] > 200 && p[0] > 150).count();
    let red_clear = f0
        .pixels()
        .filter(|p| p[3] < 50 && p[0] > 150 && p[1] < 90)
        .count();
    assert!(
        red_opaque > 20 && red_clear > 20,
        "{red_opaque} {red_clear}"
    );

    // Zero123++ grids named as the frames: tile i's square is coloured by i.
    let grids = tmp.path().join("grids");
    std::fs::create_dir_all(&grids).unwrap();
    for k in 0..10u32 {
        image::RgbaImage::from_fn(640, 960, |x, y| {
            let i = (y / 320) * 2 + x / 320;
            let (u, v) = (x % 320, y % 320);
            if (110..210).contains(&u) && (80..240).contains(&v) {
                image::Rgba([(40 * i) as u8, 250 - (40 * i) as u8, 30, 255])
            } else {
                image::Rgba([128, 128, 128, 255])
            }
        })
        .save(grids.join(format!("f{}.png", k + 1)))
        .unwrap();
    }
    let data = tmp.path().join("with_grids");
    run_ok(
        prepare()
            .arg(&folder)
            .args(["--size", "32", "--anchors-grid"])
            .arg(&grids)
            .arg("--out")
            .arg(&data),
    );
    let m = manifest(&data);
    assert_eq!(m["views"].as_array().unwrap().len(), 7);
    assert!(
        m["source"].as_str().unwrap().contains("Zero123++ v1.2"),
        "{m}"
    );
    for i in 0..6usize {
        let tile = image::open(data.join(format!("anchor_{i}/0003.png")))
            .unwrap()
            .to_rgba8();
        let centre = tile.get_pixel(16, 16);
        assert_eq!(centre[3], 255, "anchor {i}");
        assert!(
            (centre[0] as i32 - 40 * i as i32).abs() <= 3,
            "anchor {i}: {centre:?}"
        );
        assert_eq!(
            tile.get_pixel(1, 1)[3],
            0,
            "anchor {i}: the grey is background"
        );
    }
    let camera = &m["views"][4]["camera"];
    assert!(camera.is_object(), "{m}");

    // Bad inputs, each named.
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let out = tmp.path().join("bad");
    let err = run_err(prepare().arg(&empty).arg("--out").arg(&out));
    assert!(err.contains("no PNG or JPEG frames"), "{err}");
    let mixed = tmp.path().join("mixed");
    std::fs::create_dir_all(&mixed).unwrap();
    moving_square(0).save(mixed.join("0.png")).unwrap();
    image::RgbaImage::new(32, 32)
        .save(mixed.join("1.png"))
        .unwrap();
    let err = run_err(prepare().arg(&mixed).arg("--out").arg(&out));
    assert!(
        err.contains("1.png is 32x32") && err.contains("same size"),
        "{err}"
    );
    std::fs::write(mixed.join("1.png"), b"not a png").unwrap();
    let err = run_err(prepare().arg(&mixed).arg("--out").arg(&out));
    assert!(
        err.contains("1.png") && err.contains("not a readable image"),
        "{err}"
    );
    let black = tmp.path().join("black_masks");
    std::fs::create_dir_all(&black).unwrap();
    for k in 0..10 {
        image::GrayImage::new(64, 48)
            .save(black.join(format!("f{}.png", k + 1)))
            .unwrap();
    }
    let err = run_err(
        prepare()
            .arg(&folder)
            .arg("--masks")
            .arg(&black)
            .arg("--out")
            .arg(&out),
    );
    assert!(
        err.contains("f1.png") && err.contains("mask of this frame is empty"),
        "{err}"
    );
    image::RgbaImage::new(320, 320)
        .save(grids.join("f4.png"))
        .unwrap();
    let err = run_err(
        prepare()
            .arg(&folder)
            .arg("--anchors-grid")
            .arg(&grids)
            .arg("--out")
            .arg(&out),
    );
    assert!(err.contains("f4.png") && err.contains("640x960"), "{err}");
    let err = run_err(
        prepare()
            .arg(&folder)
            .args(["--segment", "isnet", "--segment-model"])
            .arg(tmp.path().join("nowhere"))
            .arg("--out")
            .arg(&out),
    );
    assert!(
        err.contains("npm install @imgly/background-removal-data"),
        "{err}"
    );
    assert!(!out.exists(), "no half-written dataset");
}

/// ISNet through `skelgs prepare` on two frames of a real clip over a busy background
/// (the package from `$SKELGS_ISNET`, which CI installs).
#[test]
fn prepare_segments_a_real_clip_with_isnet() {
    let Some(model) = std::env::var_os("SKELGS_ISNET") else {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI must set SKELGS_ISNET (.ci/run)"
        );
        eprintln!("skipped: set SKELGS_ISNET to an @imgly/background-removal-data folder");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let frames = tmp.path().join("jay");
    std::fs::create_dir_all(&frames).unwrap();
    for (k, source) in ["0", "2"].iter().enumerate() {
        let rgba = image::open(testdata_dir().join(format!("real/pecking_blue_jay/{source}.png")))
            .unwrap()
            .to_rgba8();
        // Over horizontal stripes of two greens: no alpha left, no plain border.
        let mut rgb = image::RgbaImage::from_fn(rgba.width(), rgba.height(), |_, y| {
            if (y / 24) % 2 == 0 {
                image::Rgba([60, 110, 50, 255])
            } else {
                image::Rgba([90, 140, 70, 255])
            }
        });
        for (o, f) in rgb.pixels_mut().zip(rgba.pixels()) {
            let a = f[3] as f32 / 255.0;
            for c in 0..3 {
                o[c] = (f[c] as f32 * a + o[c] as f32 * (1.0 - a)).round() as u8;
            }
        }
        image::DynamicImage::ImageRgba8(rgb)
            .to_rgb8()
            .save(frames.join(format!("{k}.jpg")))
            .unwrap();
    }
    let data = tmp.path().join("data");
    run_ok(
        skelgs()
            .arg("prepare")
            .arg(&frames)
            .args(["--size", "64", "--segment", "isnet", "--segment-model"])
            .arg(&model)
            .arg("--out")
            .arg(&data),
    );
    let m = manifest(&data);
    assert_eq!(m["frames"], 2);
    assert!(m["source"].as_str().unwrap().contains("ISNet"), "{m}");
}

/// A fit killed (SIGKILL) at many points, inside every stage and during its writes,
/// leaves a folder that either fails `asset check` or passes it with the stages its files
/// hold; `--resume` then completes, keeps the finished stages' files byte for byte, and
/// ends equal to an uninterrupted run.
#[test]
fn a_fit_killed_anywhere_resumes_to_the_uninterrupted_result() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("worm");
    run_ok(
        skelgs()
            .args(["synth", "worm", "--frames", "4", "--size", "40", "--out"])
            .arg(&data),
    );
    let config = tmp.path().join("c.toml");
    std::fs::write(
        &config,
        "[static]\nsteps = 60\nnum_points = 500\ncheckpoint_every = 7\n\
         [rig]\nresolution = 48\n\
         [rigid]\nsteps = 40\ncheckpoint_every = 7\n[nonrigid]\nsteps = 40\ncheckpoint_every = 7\n",
    )
    .unwrap();
    let fit = |out: &Path| {
        let mut c = skelgs();
        c.arg("fit")
            .arg(&data)
            .args(["--preset", "quick", "--config"])
            .arg(&config)
            .arg("--out")
            .arg(out);
        c
    };
    let whole = tmp.path().join("whole");
    let start = std::time::Instant::now();
    run_ok(&mut fit(&whole));
    let seconds = start.elapsed().as_secs_f64();
    let reference = computed_files(&whole);

    let mut stages_seen = std::collections::BTreeSet::new();
    for (i, fraction) in [0.05, 0.2, 0.35, 0.5, 0.62, 0.75, 0.88, 0.97]
        .iter()
        .enumerate()
    {
        let out = tmp.path().join(format!("killed{i}"));
        let mut child = fit(&out)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(std::time::Duration::from_secs_f64(fraction * seconds));
        let _ = child.kill();
        child.wait().unwrap();
        // What survived is either refused by the check or whole for its stages.
        let check = skelgs()
            .args(["asset", "check"])
            .arg(&out)
            .output()
            .unwrap();
        let finished: Vec<String> = if check.status.success() {
            let m: serde_json::Value =
                serde_json::from_slice(&std::fs::read(out.join("asset.json")).unwrap()).unwrap();
            let stages: Vec<String> = m["stages"]
                .as_array()
                .unwrap()
                .iter()
                .map(|s| s.as_str().unwrap().to_string())
                .collect();
            for (stage, file) in [
                ("static", "canonical.ply"),
                ("rig", "surface.ply"),
                ("nonrigid", "deform.safetensors"),
            ] {
                if stages.iter().any(|s| s == stage) {
                    assert!(
                        out.join(file).is_file(),
                        "killed{i}: {stage} without {file}"
                    );
                }
            }
            stages
        } else {
            Vec::new()
        };
        stages_seen.insert(finished.len());
        let kept: Vec<(String, Vec<u8>)> = computed_files(&out)
            .into_iter()
            .filter(|(name, _)| {
                (name == "canonical.ply" && finished.iter().any(|s| s == "static"))
                    || (name == "surface.ply" && finished.iter().any(|s| s == "rig"))
            })
            .collect();
        run_ok(fit(&out).arg("--resume"));
        let resumed = computed_files(&out);
        for (name, bytes) in &kept {
            let now = resumed.iter().find(|(n, _)| n == name).unwrap();
            assert_eq!(
                &now.1, bytes,
                "killed{i}: the finished {name} changed on resume"
            );
        }
        assert_eq!(
            resumed.iter().map(|f| &f.0).collect::<Vec<_>>(),
            reference.iter().map(|f| &f.0).collect::<Vec<_>>(),
            "killed{i}"
        );
        for ((name, a), (_, b)) in resumed.iter().zip(&reference) {
            assert!(
                a == b,
                "killed{i} at {:.0}%: {name} differs from the uninterrupted run",
                100.0 * fraction
            );
        }
        run_ok(skelgs().args(["asset", "check"]).arg(&out));
    }
    eprintln!("kill points left assets with these numbers of finished stages: {stages_seen:?}");
}

/// `skelgs eval --lpips/--clip/--fvd` on the fixture networks; the Consistent4D
/// protocol on ground truth rendered from the asset itself at the protocol's cameras
/// (so every metric must say "identical"); named errors for missing weights and a
/// wrong ground-truth folder.
#[test]
fn eval_with_the_papers_metrics_and_the_consistent4d_protocol() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, asset, _) = fitted_worm(
        tmp.path(),
        3,
        "seed = 3\n[static]\nsteps = 40\nnum_points = 600\n",
        &["--preset", "quick", "--stages", "static"],
    );
    let m = testdata("metrics");
    let weights = |cmd: &mut std::process::Command| {
        cmd.arg("--lpips")
            .arg(m.join("lpips_alex/zip"))
            .arg("--clip")
            .arg(m.join("clip_vision/safetensors"))
            .arg("--fvd")
            .arg(m.join("i3d/legacy/i3d_pretrained_400.pt"));
    };
    let json = tmp.path().join("eval.json");
    let mut cmd = skelgs();
    cmd.arg("eval")
        .arg(&asset)
        .arg(&data)
        .arg("--json")
        .arg(&json);
    weights(&mut cmd);
    if !cfg!(feature = "metrics") {
        let err = run_err(&mut cmd);
        assert!(err.contains("`metrics` feature"), "{err}");
        return;
    }
    let out = run_ok(&mut cmd);
    assert!(out.contains("LPIPS") && out.contains("FVD"), "{out}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let lpips = report["lpips"].as_f64().unwrap();
    let clip = report["clip"].as_f64().unwrap();
    let fvd = report["fvd"].as_f64().unwrap();
    assert!(
        lpips > 0.0 && lpips < 1.0 && clip > 0.0 && clip <= 1.0 + 1e-9 && fvd >= 0.0,
        "{report}"
    );
    let view = &report["views"][0];
    assert!(
        view["lpips"].is_number() && view["frames"][0]["clip"].is_number(),
        "{view}"
    );
    // Missing weights are named, with what to download.
    let err = run_err(
        skelgs()
            .arg("eval")
            .arg(&asset)
            .arg(&data)
            .arg("--lpips")
            .arg(tmp.path().join("nowhere")),
    );
    assert!(
        err.contains("nowhere") && err.contains("alexnet-owt-7be5be79.pth"),
        "{err}"
    );

    // The protocol's ground truth: the asset rendered at −75, 15, 105 and 195° from the
    // reference camera (azimuth 0, radius 2, fy 52.5 at 48 px: 49.1° of view).
    let gt = tmp.path().join("gt");
    for (k, az) in [-75, 15, 105, 195].iter().enumerate() {
        let dir = gt.join(format!("eval_{k}"));
        std::fs::create_dir_all(&dir).unwrap();
        run_ok(
            skelgs()
                .arg("render")
                .arg(&asset)
                .args(["--frame", "1", "--size", "48x48", "--fov"])
                .arg(format!("{}", 2.0 * (24.0f64 / 52.5).atan().to_degrees()))
                .arg(format!("--orbit={az},0,2"))
                .arg("--out")
                .arg(dir.join("0.png")),
        );
    }
    // The protocol's LPIPS is VGG (the default under it).
    let json = tmp.path().join("c4d.json");
    let mut cmd = skelgs();
    cmd.arg("eval")
        .arg(&asset)
        .arg(&gt)
        .args(["--protocol", "consistent4d", "--json"])
        .arg(&json)
        .arg("--lpips")
        .arg(m.join("lpips_vgg/safetensors"))
        .arg("--clip")
        .arg(m.join("clip_full/safetensors"));
    let out = run_ok(&mut cmd);
    assert!(out.contains("eval_3"), "{out}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert!(report["psnr"].as_f64().unwrap() > 45.0, "{report}");
    assert!(report["lpips"].as_f64().unwrap() < 1e-3, "{report}");
    assert!(report["clip"].as_f64().unwrap() > 0.9999, "{report}");
    // A missing view is named.
    std::fs::remove_dir_all(gt.join("eval_3")).unwrap();
    let err = run_err(
        skelgs()
            .arg("eval")
            .arg(&asset)
            .arg(&gt)
            .args(["--protocol", "consistent4d"]),
    );
    assert!(
        err.contains("4 eval views") && err.contains("found 3"),
        "{err}"
    );
}

#[test]
fn metrics_verify_checks_a_fixture_folder() {
    let tmp = tempfile::tempdir().unwrap();
    // The LPIPS part of the fixtures (the whole folder is the crate's own test).
    let m = testdata("metrics");
    let copy = |rel: &str| {
        let (src, dst) = (m.join(rel), tmp.path().join(rel));
        std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
        std::fs::copy(src, dst).unwrap();
    };
    copy("lpips_expected.safetensors");
    for net in [
        ("alex", "alexnet.safetensors"),
        ("vgg", "vgg16.safetensors"),
    ] {
        copy(&format!("lpips_{}/safetensors/{}", net.0, net.1));
        copy(&format!("lpips_{0}/safetensors/{0}.safetensors", net.0));
    }
    let mut cmd = skelgs();
    cmd.args(["metrics", "verify"]).arg(tmp.path());
    if cfg!(feature = "metrics") {
        let out = run_ok(&mut cmd);
        assert!(
            out.contains("within tolerance") && out.contains("lpips vgg safetensors: distances"),
            "{out}"
        );
        let err = run_err(skelgs().args(["metrics", "verify"]).arg(testdata_dir()));
        assert!(err.contains("not a metrics fixture folder"), "{err}");
    } else {
        let err = run_err(&mut cmd);
        assert!(err.contains("without the metrics feature"), "{err}");
    }
}
