//! Dataset IO: write → read round trip, and every corruption that `check` must name.

use std::path::{Path, PathBuf};

use glam::Vec3;
use serde_json::Value;
use skelgs_core::dataset::{self, DatasetWriter, Severity};
use skelgs_core::ground_truth::{GroundTruth, GroundTruthJoints, GROUND_TRUTH_FORMAT};
use skelgs_core::{Camera, Dataset, DatasetInfo, Orbit, Role, View};

const W: u32 = 8;
const H: u32 = 6;
const FRAMES: usize = 3;

fn view(name: &str, role: Role, az: f32) -> View {
    View {
        name: name.into(),
        role,
        camera: Camera::orbit(
            Orbit {
                azimuth_deg: az,
                elevation_deg: 10.0,
                radius: 2.0,
            },
            W,
            H,
            49.1,
        ),
    }
}

fn info() -> DatasetInfo {
    DatasetInfo {
        name: "tiny".into(),
        frames: FRAMES,
        fps: 12.0,
        background: Vec3::new(1.0, 0.5, 0.0),
        views: vec![
            view("ref", Role::Reference, 0.0),
            view("anchor_0", Role::Anchor, 30.0),
            view("eval_0", Role::Eval, -75.0),
        ],
        source: "made by a test".into(),
    }
}

/// A frame whose bytes encode the view and the frame, with a partial, non-empty mask.
fn pixels(view: usize, frame: usize) -> Vec<u8> {
    (0..W * H)
        .flat_map(|p| {
            let a = if p % 3 == 0 { 0 } else { (40 * p % 256) as u8 };
            [p as u8, (17 * view) as u8, (31 * frame) as u8, a]
        })
        .collect()
}

fn write_valid(dir: &Path) -> Dataset {
    let w = DatasetWriter::create(dir, info()).unwrap();
    for v in 0..3 {
        for f in 0..FRAMES {
            w.write_frame(v, f, &pixels(v, f)).unwrap();
        }
    }
    w.finish().unwrap()
}

fn temp_dataset() -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    write_valid(&dir);
    (tmp, dir)
}

fn manifest(dir: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(dir.join("dataset.json")).unwrap()).unwrap()
}

fn set_manifest(dir: &Path, v: &Value) {
    std::fs::write(
        dir.join("dataset.json"),
        serde_json::to_vec_pretty(v).unwrap(),
    )
    .unwrap();
}

/// Runs `check` and asserts that some error names `path_end` and contains `needle`.
fn assert_error(dir: &Path, path_end: &str, needle: &str) -> dataset::Report {
    let report = dataset::check(dir);
    assert!(
        !report.is_valid(),
        "expected an error containing {needle:?}"
    );
    assert!(
        report.problems.iter().any(|p| p.severity == Severity::Error
            && p.path.ends_with(path_end)
            && p.message.contains(needle)),
        "no error at {path_end} containing {needle:?}; got:\n{}",
        report
            .problems
            .iter()
            .map(|p| p.to_string())
            .collect::<Vec<_>>()
            .join("\n")
    );
    report
}

fn write_png(path: &Path, img: image::DynamicImage) {
    img.save_with_format(path, image::ImageFormat::Png).unwrap();
}

#[test]
fn round_trip_write_then_read() {
    let (_tmp, dir) = temp_dataset();
    let ds = Dataset::open(&dir).unwrap();
    assert_eq!(ds.info, info());
    assert_eq!(ds.info.reference(), 0);
    assert_eq!(ds.info.views_with_role(Role::Anchor), vec![1]);
    assert_eq!(ds.info.views_with_role(Role::Eval), vec![2]);
    for v in 0..3 {
        for f in 0..FRAMES {
            let img = ds.load_rgba(v, f).unwrap();
            assert_eq!((img.width, img.height), (W, H));
            let expected: Vec<f32> = pixels(v, f).iter().map(|&b| b as f32 / 255.0).collect();
            assert_eq!(img.rgba, expected);
        }
    }
    // Compositing: c a + b (1 − a) over the orange background.
    let t = ds.load(1, 2).unwrap();
    let raw = pixels(1, 2);
    for p in 0..(W * H) as usize {
        let a = raw[4 * p + 3] as f32 / 255.0;
        for c in 0..3 {
            let expected = raw[4 * p + c] as f32 / 255.0 * a + [1.0, 0.5, 0.0][c] * (1.0 - a);
            assert!((t.rgb[3 * p + c] - expected).abs() < 1e-6);
        }
        assert_eq!(t.alpha[p], a);
    }
    let report = dataset::check(&dir);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    assert_eq!(report.frames_checked, 3 * FRAMES);
    // Nothing but the dataset is left beside it: the staging folder is gone.
    let siblings: Vec<_> = std::fs::read_dir(dir.parent().unwrap()).unwrap().collect();
    assert_eq!(siblings.len(), 1);
}

#[test]
fn out_of_range_frame_and_bad_buffer_are_errors() {
    let (_tmp, dir) = temp_dataset();
    let ds = Dataset::open(&dir).unwrap();
    let e = ds.load(0, FRAMES).unwrap_err().to_string();
    assert!(e.contains("out of range"), "{e}");
    let w = DatasetWriter::create(&dir.with_file_name("other"), info()).unwrap();
    let e = w.write_frame(0, 0, &[0u8; 7]).unwrap_err().to_string();
    assert!(e.contains("7 bytes"), "{e}");
    let e = w.finish().unwrap_err().to_string();
    assert!(e.contains("never written"), "{e}");
    assert!(!dir.with_file_name("other").exists());
}

#[test]
fn writer_replaces_a_dataset_but_never_other_folders() {
    let (tmp, dir) = temp_dataset();
    write_valid(&dir); // replacing a dataset is fine
    let precious = tmp.path().join("precious");
    std::fs::create_dir(&precious).unwrap();
    std::fs::write(precious.join("notes.txt"), "keep me").unwrap();
    let e = DatasetWriter::create(&precious, info())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("refusing to replace"), "{e}");
    assert!(precious.join("notes.txt").exists());
}

#[test]
fn interrupted_write_leaves_nothing_under_the_final_name() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    {
        let w = DatasetWriter::create(&dir, info()).unwrap();
        w.write_frame(0, 0, &pixels(0, 0)).unwrap();
    } // dropped without finish
    assert!(!dir.exists());
    assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 0);
}

#[test]
fn missing_or_unreadable_manifest() {
    let (_tmp, dir) = temp_dataset();
    std::fs::write(dir.join("dataset.json"), "{ not json").unwrap();
    assert_error(&dir, "dataset.json", "invalid JSON");
    std::fs::remove_file(dir.join("dataset.json")).unwrap();
    assert_error(&dir, "dataset.json", "missing");
    let e = Dataset::open(&dir).unwrap_err().to_string();
    assert!(e.contains("dataset.json") && e.contains("missing"), "{e}");
    assert_error(&dir.join("nowhere"), "nowhere", "is not a folder");
}

#[test]
fn wrong_format() {
    let (_tmp, dir) = temp_dataset();
    let mut m = manifest(&dir);
    m["format"] = "skelgs-dataset/9".into();
    set_manifest(&dir, &m);
    assert_error(&dir, "dataset.json", "format is \"skelgs-dataset/9\"");
}

#[test]
fn no_reference_or_several_references() {
    let (_tmp, dir) = temp_dataset();
    let mut m = manifest(&dir);
    m["views"][0]["role"] = "anchor".into();
    set_manifest(&dir, &m);
    assert_error(&dir, "dataset.json", "no view has role \"reference\"");
    m["views"][0]["role"] = "reference".into();
    m["views"][2]["role"] = "reference".into();
    set_manifest(&dir, &m);
    assert_error(
        &dir,
        "dataset.json",
        "2 views have role \"reference\" (ref, eval_0)",
    );
}

#[test]
fn duplicate_view_names() {
    let (_tmp, dir) = temp_dataset();
    let mut m = manifest(&dir);
    m["views"][2]["name"] = "anchor_0".into();
    set_manifest(&dir, &m);
    assert_error(&dir, "dataset.json", "view name \"anchor_0\" is used twice");
}

#[test]
fn missing_frame() {
    let (_tmp, dir) = temp_dataset();
    std::fs::remove_file(dir.join("anchor_0/0001.png")).unwrap();
    assert_error(&dir, "anchor_0", "missing frame file: 0001.png");
    let ds = Dataset::open(&dir).unwrap();
    let e = ds.load(1, 1).unwrap_err().to_string();
    assert!(
        e.contains("anchor_0/0001.png") && e.contains("missing frame"),
        "{e}"
    );
    std::fs::remove_dir_all(dir.join("eval_0")).unwrap();
    assert_error(&dir, "eval_0", "the folder of view \"eval_0\" is missing");
}

#[test]
fn frame_of_the_wrong_size() {
    let (_tmp, dir) = temp_dataset();
    write_png(
        &dir.join("ref/0002.png"),
        image::RgbaImage::from_pixel(4, 4, image::Rgba([9, 9, 9, 255])).into(),
    );
    assert_error(
        &dir,
        "ref/0002.png",
        "the frame is 4x4, but the camera of view \"ref\" is 8x6",
    );
    let e = Dataset::open(&dir)
        .unwrap()
        .load(0, 2)
        .unwrap_err()
        .to_string();
    assert!(e.contains("ref/0002.png") && e.contains("4x4"), "{e}");
}

#[test]
fn rgb_frame_is_rejected_and_16_bit_is_converted() {
    let (_tmp, dir) = temp_dataset();
    write_png(
        &dir.join("eval_0/0000.png"),
        image::RgbImage::from_pixel(W, H, image::Rgb([1, 2, 3])).into(),
    );
    assert_error(&dir, "eval_0/0000.png", "is 8-bit RGB, not RGBA: rejected");

    let (_tmp2, dir2) = temp_dataset();
    let wide = image::ImageBuffer::<image::Rgba<u16>, Vec<u16>>::from_fn(W, H, |x, _| {
        image::Rgba([65535, 0, 32768, if x == 0 { 0 } else { 65535 }])
    });
    write_png(&dir2.join("ref/0001.png"), wide.into());
    let report = dataset::check(&dir2);
    assert!(report.is_valid(), "16-bit RGBA is accepted");
    assert!(report
        .problems
        .iter()
        .any(|p| p.severity == Severity::Warning
            && p.path.ends_with("ref/0001.png")
            && p.message.contains("16-bit RGBA: converted")));
    let img = Dataset::open(&dir2).unwrap().load_rgba(0, 1).unwrap();
    assert_eq!(&img.rgba[4..8], &[1.0, 0.0, 32768.0 / 65535.0, 1.0]);
}

#[test]
fn empty_alpha_mask() {
    let (_tmp, dir) = temp_dataset();
    write_png(
        &dir.join("anchor_0/0002.png"),
        image::RgbaImage::from_pixel(W, H, image::Rgba([200, 10, 10, 0])).into(),
    );
    assert_error(&dir, "anchor_0/0002.png", "alpha mask is empty");
}

#[test]
fn camera_not_orthonormal_or_looking_away() {
    let (_tmp, dir) = temp_dataset();
    let mut m = manifest(&dir);
    m["views"][1]["camera"]["world_to_camera"][0][0] = 1.5.into();
    set_manifest(&dir, &m);
    assert_error(&dir, "dataset.json", "not orthonormal");

    let (_tmp2, dir2) = temp_dataset();
    let mut m = manifest(&dir2);
    // Flip the camera around: rotate by 180° about its y axis (rows 0 and 2 negated).
    for row in [0, 2] {
        for c in 0..4 {
            let v = m["views"][2]["camera"]["world_to_camera"][row][c]
                .as_f64()
                .unwrap();
            m["views"][2]["camera"]["world_to_camera"][row][c] = (-v).into();
        }
    }
    set_manifest(&dir2, &m);
    assert_error(
        &dir2,
        "dataset.json",
        "view \"eval_0\": the object centre (world origin) is behind the camera",
    );
}

#[test]
fn frames_count_mismatch() {
    let (_tmp, dir) = temp_dataset();
    let mut m = manifest(&dir);
    m["frames"] = 2.into();
    set_manifest(&dir, &m);
    assert_error(
        &dir,
        "ref",
        "frames count mismatch: dataset.json says 2 frames, but the folder holds 3 frame files (beyond the last: 0002.png)",
    );
}

#[test]
fn every_problem_is_reported_not_only_the_first() {
    let (_tmp, dir) = temp_dataset();
    std::fs::remove_file(dir.join("ref/0000.png")).unwrap();
    std::fs::remove_file(dir.join("ref/0002.png")).unwrap();
    write_png(
        &dir.join("anchor_0/0000.png"),
        image::RgbaImage::from_pixel(3, 3, image::Rgba([1, 1, 1, 255])).into(),
    );
    write_png(
        &dir.join("eval_0/0001.png"),
        image::RgbaImage::from_pixel(W, H, image::Rgba([1, 1, 1, 0])).into(),
    );
    let report = assert_error(&dir, "ref", "missing frame files: 0000.png, 0002.png");
    assert_error(&dir, "anchor_0/0000.png", "3x3");
    assert_error(&dir, "eval_0/0001.png", "alpha mask is empty");
    assert_eq!(report.error_count(), 3);
}

#[test]
fn ground_truth_is_read_and_checked() {
    let (_tmp, dir) = temp_dataset();
    let gt = GroundTruth {
        format: GROUND_TRUTH_FORMAT.into(),
        frames: FRAMES,
        joints: GroundTruthJoints {
            names: vec!["root".into(), "tip".into()],
            parents: vec![-1, 0],
            rest_positions: vec![[0.0, 0.0, 0.0], [0.0, 0.3, 0.0]],
        },
        positions: vec![vec![[0.0, 0.0, 0.0], [0.0, 0.3, 0.0]]; FRAMES],
        extra: Default::default(),
    };
    std::fs::write(dir.join("ground_truth.json"), gt.to_json_string()).unwrap();
    let report = dataset::check(&dir);
    assert!(report.is_valid());
    assert_eq!(report.ground_truth_joints, Some(2));
    assert_eq!(
        Dataset::open(&dir).unwrap().ground_truth().unwrap(),
        Some(gt.clone())
    );

    let mut short = gt.clone();
    short.frames = 2;
    short.positions.pop();
    std::fs::write(dir.join("ground_truth.json"), short.to_json_string()).unwrap();
    assert_error(
        &dir,
        "ground_truth.json",
        "has 2 frames, but dataset.json says 3",
    );

    let mut bad = gt;
    bad.joints.parents = vec![-1, 1];
    std::fs::write(dir.join("ground_truth.json"), bad.to_json_string()).unwrap();
    assert_error(&dir, "ground_truth.json", "joint 1 (\"tip\") has parent 1");
}

/// The cut-down copies of the Blender-rendered datasets in the repository's `testdata/`
/// (every 4th frame of 32, all 11 views, ground truth included; see its README).
#[test]
fn testdata_datasets_pass_the_check() {
    let testdata = Path::new(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .nth(2)
        .expect("crates/<name> is two levels below the repository root")
        .join("testdata");
    for name in ["rigged_simple", "cesium_man"] {
        let dir = testdata.join(name);
        assert!(
            dir.join("dataset.json").is_file(),
            "the test dataset {} is missing (it is part of the repository)",
            dir.display()
        );
        let report = dataset::check(&dir);
        let text: Vec<String> = report.problems.iter().map(|p| p.to_string()).collect();
        assert!(report.problems.is_empty(), "{}: {text:?}", dir.display());
        let ds = Dataset::open(&dir).unwrap();
        assert_eq!(ds.info.frames, 8, "{name}");
        assert_eq!(ds.info.views.len(), 11, "{name}");
        assert_eq!(report.frames_checked, 8 * 11, "{name}");
        let gt = ds
            .ground_truth()
            .unwrap()
            .expect("the test datasets have ground truth");
        assert_eq!(gt.frames, ds.info.frames);
    }
}
