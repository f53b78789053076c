//! Option values as a careless or hostile user gives them: numbers that are not finite,
//! beyond what a command can use (a 1e9° rotation, 1e-30 fps, loss weights of 1e38),
//! negative values written after a space, and options that a run would ignore. Each
//! is refused with an error that names the option and the value, before anything is
//! written; valid ones (a negative azimuth, a long quaternion) are taken.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use skelgs_core::tensors::{self, NamedTensor, TensorFile};

mod common;
use common::{output, run_ok, skelgs};

/// The error of a command that must fail, which must contain `expected`.
fn refused(cmd: &mut Command, expected: &str) -> String {
    let (ok, text) = output(cmd);
    assert!(!ok, "expected a failure with {expected:?}, got: {text}");
    assert!(text.contains(expected), "expected {expected:?} in: {text}");
    text
}

/// A worm of 3 frames at 40 px fitted briefly (full mode), made once per test binary:
/// (dataset, asset). Tests that change an asset work on a copy.
fn fitted() -> (&'static Path, &'static Path) {
    static FITTED: OnceLock<(tempfile::TempDir, PathBuf, PathBuf)> = OnceLock::new();
    let f = FITTED.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let (data, asset) = (tmp.path().join("worm"), tmp.path().join("asset"));
        run_ok(
            skelgs()
                .args(["synth", "worm", "--frames", "3", "--size", "40", "--out"])
                .arg(&data),
        );
        let config = tmp.path().join("short.toml");
        std::fs::write(
            &config,
            "[static]\nsteps = 40\nnum_points = 400\n[rig]\nresolution = 40\n\
             [rigid]\nsteps = 12\n[nonrigid]\nsteps = 12\n",
        )
        .unwrap();
        run_ok(
            skelgs()
                .arg("fit")
                .arg(&data)
                .arg("--out")
                .arg(&asset)
                .args(["--preset", "quick", "--config"])
                .arg(&config),
        );
        (tmp, data, asset)
    });
    (&f.1, &f.2)
}

/// A copy of the fitted asset in `into`.
fn asset_copy(into: &Path) -> PathBuf {
    let to = into.join("asset");
    std::fs::create_dir_all(&to).unwrap();
    for e in std::fs::read_dir(fitted().1).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
    to
}

/// Loss weights for a `size`² render, every one `value`.
fn weights(path: &Path, size: usize, value: f32) {
    tensors::write(
        path,
        &[
            NamedTensor::f32("w_image", &[size, size, 3], &vec![value; size * size * 3]),
            NamedTensor::f32("w_alpha", &[size, size], &vec![value; size * size]),
        ],
    )
    .unwrap();
}

#[test]
fn loss_weights_that_overflow_the_gradients_are_refused_and_nothing_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let (png, grads) = (tmp.path().join("r.png"), tmp.path().join("g.safetensors"));
    let render = |w: &Path| {
        let mut c = skelgs();
        c.args([
            "render",
            "--random",
            "200",
            "--size",
            "16x16",
            "--loss-weights",
        ])
        .arg(w)
        .arg("--grads-out")
        .arg(&grads)
        .arg("--out")
        .arg(&png);
        c
    };
    // 1e38 wrote NaN and infinite gradients with exit 0 (NaN itself the tensor reader
    // refuses).
    for (value, shown) in [(1e38f32, "1e38"), (1e7, "1e7"), (-2e6, "-2e6")] {
        let w = tmp.path().join("w.safetensors");
        weights(&w, 16, value);
        let e = refused(
            &mut render(&w),
            &format!("w_image[0] = {shown} is not a finite number of magnitude at most 1e6"),
        );
        assert!(e.contains("--loss-weights"), "{e}");
        assert!(!png.exists() && !grads.exists(), "{value}: wrote output");
    }
    // Weights at the bound give finite gradients.
    let w = tmp.path().join("ok.safetensors");
    weights(&w, 16, 1e6);
    run_ok(&mut render(&w));
    let file = TensorFile::open(&grads).unwrap();
    for (name, shape) in [("grad_means", [200usize, 3]), ("grad_log_scales", [200, 3])] {
        let g = file.f32(name, &shape).unwrap();
        assert!(g.iter().all(|v| v.is_finite()), "{name} is not finite");
    }
    let help = run_ok(skelgs().args(["render", "--help"]));
    assert!(
        help.contains("at most 1e6 in"),
        "--help does not state the bound"
    );
}

#[test]
fn a_background_component_outside_0_1_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let png = tmp.path().join("r.png");
    for (value, expected) in [
        (
            "--background 2,0,0",
            "invalid value '2,0,0' for '--background <R,G,B>': R = 2 is outside [0, 1]",
        ),
        ("--background=0,0,-1", "B = -1 is outside [0, 1]"),
        ("--background -1,0,0", "R = -1 is outside [0, 1]"),
        ("--background 0,nan,0", "G = nan is not a finite number"),
        (
            "--background 1,1",
            "is not three comma-separated numbers R,G,B",
        ),
    ] {
        refused(
            skelgs()
                .args(["render", "--random", "20", "--size", "16x16"])
                .args(value.split(' '))
                .arg("--out")
                .arg(&png),
            expected,
        );
        assert!(!png.exists(), "{value}: wrote {}", png.display());
    }
}

#[test]
fn negative_values_after_a_space_are_values_not_flags() {
    let tmp = tempfile::tempdir().unwrap();
    let png = tmp.path().join("r.png");
    // Clap read `-30,10,2` as a flag and suggested `-- -30,10,2`, which does not work
    // for an option.
    run_ok(
        skelgs()
            .args([
                "render",
                "--random",
                "20",
                "--size",
                "16x16",
                "--orbit",
                "-30,-10,2",
            ])
            .arg("--out")
            .arg(&png),
    );
    assert!(png.exists());
    for (args, expected) in [
        (
            vec!["render", "--random", "20", "--fov", "-5", "--out", "x.png"],
            "invalid value '-5' for '--fov <FOV>': -5 is outside (0, 180)",
        ),
        (
            vec!["synth", "worm", "--fps", "-1", "--out", "d"],
            "invalid value '-1' for '--fps <FPS>': -1 is outside [0.001, 10000]",
        ),
        (
            vec!["rig", "nowhere", "--iso", "-1"],
            "invalid value '-1' for '--iso <ISO>': -1 is outside (0, 1000000]",
        ),
        (
            vec!["edit", "nowhere", "--out", "e", "--speed", "-2"],
            "invalid value '-2' for '--speed <F>': -2 is outside (0, 1000000]",
        ),
        (
            vec!["export", "nowhere", "--glb", "x.glb", "--fps", "-1"],
            "invalid value '-1' for '--fps <FPS>': -1 is outside 1..=240",
        ),
        (
            vec!["eval", "nowhere", "gt", "--c4d-fov", "-40"],
            "invalid value '-40' for '--c4d-fov <C4D_FOV>': -40 is outside (0, 180)",
        ),
    ] {
        let e = refused(skelgs().current_dir(tmp.path()).args(&args), expected);
        assert!(!e.contains("to pass '-"), "{args:?}: {e}");
    }
}

#[test]
fn orbit_and_camera_numbers_beyond_their_range_are_named() {
    for (args, expected) in [
        (
            vec!["--orbit", "0,1e9,2"],
            "invalid value '0,1e9,2' for '--orbit <AZ,EL,R>': elevation = 1e9 is outside [-90, 90]",
        ),
        (
            vec!["--orbit", "1e9,0,2"],
            "azimuth = 1e9 is outside [-1000000, 1000000]",
        ),
        (
            vec!["--orbit", "0,0,0"],
            "radius = 0 is outside (0, 1000000]",
        ),
        (vec!["--fov", "nan"], "nan is not a finite number"),
        (vec!["--fov", "180"], "180 is outside (0, 180)"),
    ] {
        refused(
            skelgs()
                .args(["render", "--random", "20", "--out", "never.png"])
                .args(&args),
            expected,
        );
    }
    assert!(!Path::new("never.png").exists());
}

#[test]
fn synth_refuses_a_frame_rate_outside_its_range() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("d");
    // 1e-30 wrote a dataset whose frames are 1e30 s apart.
    for (fps, expected) in [
        (
            "1e-30",
            "invalid value '1e-30' for '--fps <FPS>': 1e-30 is outside [0.001, 10000]",
        ),
        ("1e9", "1e9 is outside [0.001, 10000]"),
        ("inf", "inf is not a finite number"),
    ] {
        refused(
            skelgs()
                .args([
                    "synth", "worm", "--frames", "2", "--size", "16", "--fps", fps, "--out",
                ])
                .arg(&out),
            expected,
        );
        assert!(!out.exists(), "{fps}: wrote {}", out.display());
    }
    run_ok(
        skelgs()
            .args([
                "synth", "worm", "--frames", "2", "--size", "16", "--fps", "0.1", "--out",
            ])
            .arg(&out),
    );
}

#[test]
fn a_rig_transform_beyond_its_bounds_is_refused_by_component() {
    let tmp = tempfile::tempdir().unwrap();
    let asset = asset_copy(tmp.path());
    let before = std::fs::read(asset.join("asset.json")).unwrap();
    let rig = tmp.path().join("rig.json");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(asset.join("asset.json")).unwrap()).unwrap();
    std::fs::write(&rig, manifest["skeleton"].to_string()).unwrap();
    // 1e9° was applied (f32 keeps no precision for its remainder).
    for (transform, expected) in [
        (
            "1,0,0,0,1e9,0,0",
            "invalid value '1,0,0,0,1e9,0,0' for '--rig-transform <S,TX,TY,TZ[,RX,RY,RZ]>': RX = 1e9 is outside [-1000000, 1000000]",
        ),
        ("1,0,0,0,0,0,-2e6", "RZ = -2e6 is outside [-1000000, 1000000]"),
        ("1e-30,0,0,0", "S = 1e-30 is outside [0.000001, 1000000]"),
        ("1,0,5e6,0", "TY = 5e6 is outside [-1000000, 1000000]"),
        ("-1,0,0,0", "is not S,TX,TY,TZ or S,TX,TY,TZ,RX,RY,RZ"),
    ] {
        refused(
            skelgs()
                .arg("rig")
                .arg(&asset)
                .arg("--import")
                .arg(&rig)
                .args(["--rig-transform", transform]),
            expected,
        );
        assert_eq!(std::fs::read(asset.join("asset.json")).unwrap(), before);
    }
    // A negative angle written after a space is taken.
    run_ok(
        skelgs()
            .arg("rig")
            .arg(&asset)
            .arg("--import")
            .arg(&rig)
            .args(["--rig-transform", "1,0,0,0,-360,0,0"]),
    );
}

#[test]
fn fit_refuses_a_canonical_frame_that_its_stages_would_ignore() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, _) = fitted();
    let asset = asset_copy(tmp.path());
    let before = std::fs::read(asset.join("asset.json")).unwrap();
    let manifest: serde_json::Value = serde_json::from_slice(&before).unwrap();
    assert_eq!(manifest["canonical_frame"], 1, "the middle of 3 frames");
    // --frame 0 with --stages rigid fitted the motion around frame 1 and exited 0.
    refused(
        skelgs()
            .arg("fit")
            .arg(data)
            .arg("--out")
            .arg(&asset)
            .args(["--preset", "quick", "--stages", "rigid", "--frame", "0"]),
        "--frame 0 sets the canonical frame, which only the static stage fits, and --stages rigid leaves it out: the asset's canonical frame 1 would be kept; add static to --stages to refit at frame 0, or drop --frame",
    );
    assert_eq!(std::fs::read(asset.join("asset.json")).unwrap(), before);
    // Without an asset there is no canonical model to keep either.
    refused(
        skelgs()
            .arg("fit")
            .arg(data)
            .arg("--out")
            .arg(tmp.path().join("new"))
            .args(["--stages", "rig,rigid", "--frame", "2"]),
        "--stages rig,rigid leaves it out: the asset's canonical model would be kept",
    );
}

#[test]
fn edit_normalises_a_long_quaternion_and_bounds_its_numbers() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, asset) = fitted();
    let edited = tmp.path().join("e");
    let edit = |args: &[&str]| {
        let mut c = skelgs();
        c.arg("edit")
            .arg(asset)
            .arg("--out")
            .arg(&edited)
            .args(args);
        c
    };
    // Components of 1e20 (squares beyond f32) were refused as "[0, 0, 0, 0] is not a
    // rotation"; the quaternion is that of 2,0,0,2: a quarter turn about X.
    let out = run_ok(&mut edit(&[
        "--rotate-quat",
        "1@1=1e20,0,0,1e20",
        "--window",
        "0",
    ]));
    assert!(out.contains("--rotate-quat"), "{out}");
    assert!(out.contains("=0.70710677,0,0,0.70710677"), "{out}");
    std::fs::remove_dir_all(&edited).unwrap();
    refused(
        &mut edit(&["--rotate-quat", "1@1=0,0,0,0"]),
        "--rotate-quat 1@1=0,0,0,0: motion edit: quaternion [0, 0, 0, 0] is not a rotation",
    );
    // A window of 2^64 - 1 overflowed the fade and wrote NaN poses.
    refused(
        &mut edit(&["--rotate", "1@1=10,0,0", "--window", "18446744073709551615"]),
        "invalid value '18446744073709551615' for '--window <WINDOW>': 18446744073709551615 is outside 0..=10000",
    );
    refused(
        &mut edit(&["--speed", "nan"]),
        "invalid value 'nan' for '--speed <F>': nan is not a finite number",
    );
    assert!(!edited.exists());
    // A negative offset after a space is a value.
    let out = run_ok(&mut edit(&["--range", "0:2", "--translate", "-0.1,0,0"]));
    assert!(out.contains("--translate 0:2=-0.1,0,0"), "{out}");
}

#[test]
fn counts_and_sizes_beyond_their_range_are_refused_without_a_panic() {
    for (args, expected) in [
        // A panic (the median of no sample).
        (
            vec!["bench", "edit", "nowhere", "--iters", "0"],
            "invalid value '0' for '--iters <ITERS>': 0 is outside 1..=1000000",
        ),
        // A panic in the tile binning.
        (
            vec!["bench", "edit", "nowhere", "--size", "0"],
            "invalid value '0' for '--size <SIZE>': 0 is not in 16..=4096",
        ),
        // An abort: 47 GB of cameras.
        (
            vec![
                "bench",
                "render",
                "--random",
                "10",
                "--views",
                "100000000000",
            ],
            "invalid value '100000000000' for '--views <VIEWS>': 100000000000 is outside 1..=1024",
        ),
        (
            vec!["demo", "--frames", "0"],
            "invalid value '0' for '--frames <FRAMES>': 0 is outside 1..=10000",
        ),
        (
            vec!["eval", "nowhere", "gt", "--c4d-radius", "nan"],
            "invalid value 'nan' for '--c4d-radius <C4D_RADIUS>': nan is not a finite number",
        ),
        (
            vec!["eval", "nowhere", "gt", "--c4d-azimuths=0,1e9"],
            "1e9 is outside [-1000000, 1000000]",
        ),
        // Printed an expected time of "NaN min".
        (
            vec![
                "fit",
                "nowhere",
                "--out",
                "a",
                "--prior",
                "zero123",
                "--zero123",
                "z",
                "--sds-seconds",
                "nan",
            ],
            "invalid value 'nan' for '--sds-seconds <S>': nan is not a finite number",
        ),
    ] {
        refused(skelgs().args(&args), expected);
    }
}

/// Logs written to a file or a pipe carry no terminal colour codes.
#[test]
fn logs_to_a_pipe_have_no_colour_codes() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("worm");
    run_ok(
        skelgs()
            .args(["synth", "worm", "--frames", "2", "--size", "32", "--out"])
            .arg(&data),
    );
    let config = tmp.path().join("c.toml");
    std::fs::write(&config, "[static]\nsteps = 5\nnum_points = 100\n").unwrap();
    let out = skelgs()
        .arg("fit")
        .arg(&data)
        .args(["--preset", "quick", "--stages", "static", "--config"])
        .arg(&config)
        .arg("--out")
        .arg(tmp.path().join("a"))
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && log.contains("INFO"), "{log}");
    assert!(!log.contains('\u{1b}'), "{log:?}");
}
