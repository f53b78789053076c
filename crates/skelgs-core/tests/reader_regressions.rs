//! Regression tests of the named examples of the reader reliability issue, one or more
//! per reader: PLY, camera JSON, dataset folder, safetensors. Each asserts a named error
//! (file, element or field, what was expected) or, for ±inf opacity logits, the stated
//! mapping; the allocation checks use the counting allocator of `common`.

mod common;
use common::{ply_join as join, ply_split as split};

use std::path::Path;

use serde_json::{json, Value};
use skelgs_core::dataset::{self, DatasetWriter, Severity};
use skelgs_core::tensors::{self, NamedTensor, TensorFile};
use skelgs_core::{ply, scene, Camera, Dataset, DatasetInfo, Gaussians, Orbit, Role, View};

// ---- PLY ----

const NAME: &str = "regression.ply";

fn base() -> Gaussians {
    scene::random_ball(6, 1, 3)
}

fn property_names(lines: &[String]) -> Vec<String> {
    lines
        .iter()
        .filter_map(|l| l.strip_prefix("property float "))
        .map(str::to_string)
        .collect()
}

fn expect_error(bytes: &[u8], needles: &[&str]) {
    let e = ply::parse_ply(Path::new(NAME), bytes)
        .unwrap_err()
        .to_string();
    assert!(e.contains(NAME), "{e}");
    for needle in needles {
        assert!(e.contains(needle), "expected {needle:?} in: {e}");
    }
}

#[test]
fn ply_huge_vertex_count_is_refused_before_allocating() {
    let _guard = common::serial();
    let (mut lines, body) = split(&ply::encode_ply(&base()).unwrap());
    let at = lines
        .iter()
        .position(|l| l.starts_with("element vertex"))
        .unwrap();
    lines[at] = "element vertex 4000000000".into();
    common::largest_reset();
    let e = ply::parse_ply(Path::new(NAME), &join(&lines, &body))
        .unwrap_err()
        .to_string();
    let largest = common::largest_reset();
    assert!(largest < 1 << 20, "allocated {largest} bytes");
    assert!(
        e.contains(NAME) && e.contains("4000000000") && e.contains("vertex"),
        "{e}"
    );
}

#[test]
fn ply_trailing_bytes_are_refused() {
    let (mut lines, body) = split(&ply::encode_ply(&base()).unwrap());
    let at = lines
        .iter()
        .position(|l| l.starts_with("element vertex"))
        .unwrap();
    lines[at] = "element vertex 5".into();
    expect_error(&join(&lines, &body), &["trailing", "bytes"]);
}

#[test]
fn ply_integer_gaussian_property_names_the_type() {
    let (mut lines, body) = split(&ply::encode_ply(&base()).unwrap());
    let at = lines.iter().position(|l| l == "property float x").unwrap();
    lines[at] = "property uchar x".into();
    expect_error(&join(&lines, &body), &["'x'", "uchar", "float"]);
}

#[test]
fn ply_infinite_opacity_logits_are_accepted_as_large_finite_logits() {
    let g = base();
    let bytes = ply::encode_ply(&g).unwrap();
    let (lines, mut body) = split(&bytes);
    let names = property_names(&lines);
    let np = names.len();
    let op = names.iter().position(|n| n == "opacity").unwrap();
    body[4 * op..4 * op + 4].copy_from_slice(&f32::INFINITY.to_le_bytes());
    body[4 * (np + op)..4 * (np + op) + 4].copy_from_slice(&f32::NEG_INFINITY.to_le_bytes());
    let back = ply::parse_ply(Path::new(NAME), &join(&lines, &body)).unwrap();
    let limit = skelgs_core::limits::OPACITY_LOGIT_INFINITY;
    assert_eq!(back.opacity_logits[0], limit);
    assert_eq!(back.opacity_logits[1], -limit);
    assert_eq!(back.opacity_logits[2..], g.opacity_logits[2..]);
    back.validate().unwrap();
    // Other non-finite values stay errors, NaN opacity included.
    body[4 * op..4 * op + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    expect_error(
        &join(&lines, &body),
        &["vertex 0", "'opacity'", "not finite"],
    );
    let mut body2 = split(&bytes).1;
    body2[0..4].copy_from_slice(&f32::INFINITY.to_le_bytes());
    expect_error(&join(&lines, &body2), &["vertex 0", "'x'", "not finite"]);
}

#[test]
fn ply_double_out_of_float32_range_is_named() {
    let (mut lines, body) = split(&ply::encode_ply(&base()).unwrap());
    for l in lines
        .iter_mut()
        .filter(|l| l.starts_with("property float "))
    {
        *l = l.replace("float", "double");
    }
    let mut values: Vec<u8> = body
        .chunks_exact(4)
        .flat_map(|b| (f32::from_le_bytes(b.try_into().unwrap()) as f64).to_le_bytes())
        .collect();
    values[..8].copy_from_slice(&1e300f64.to_le_bytes());
    expect_error(
        &join(&lines, &values),
        &["vertex 0", "'x'", "float32 range"],
    );
}

// ---- camera JSON ----

fn camera_file(dir: &Path, edit: impl Fn(&mut Value)) -> std::path::PathBuf {
    let cam = Camera::orbit(
        Orbit {
            azimuth_deg: 0.0,
            elevation_deg: 0.0,
            radius: 2.0,
        },
        256,
        256,
        49.1,
    );
    let mut v = cam.to_json_value();
    edit(&mut v);
    let path = dir.join("cam.json");
    std::fs::write(&path, serde_json::to_vec(&v).unwrap()).unwrap();
    path
}

fn camera_error(edit: impl Fn(&mut Value)) -> String {
    let dir = tempfile::tempdir().unwrap();
    let path = camera_file(dir.path(), edit);
    let e = Camera::load(&path).unwrap_err().to_string();
    assert!(e.contains("cam.json"), "{e}");
    e
}

#[test]
fn camera_pixel_count_is_limited_not_only_each_side() {
    let e = camera_error(|v| {
        v["width"] = json!(20000);
        v["height"] = json!(20000);
        v["cx"] = json!(10000);
        v["cy"] = json!(10000);
        v["fx"] = json!(20000);
        v["fy"] = json!(20000);
    });
    assert!(
        e.contains("20000x20000") && e.contains("MAX_IMAGE_PIXELS"),
        "{e}"
    );
    // The largest allowed image still passes.
    let side = 1u32 << 12;
    let cam = Camera::from_fov_y(
        side,
        side,
        50.0,
        glam::Mat3::IDENTITY,
        glam::Vec3::new(0.0, 0.0, 2.0),
    );
    assert_eq!(
        cam.pixel_count() as u64,
        skelgs_core::limits::MAX_IMAGE_PIXELS / 2
    );
    cam.validate().unwrap();
}

#[test]
fn camera_focal_length_must_be_sane_for_the_image() {
    for (key, value) in [("fx", 1e-30), ("fy", 1e-30), ("fx", 1e30), ("fy", 1e-2)] {
        let e = camera_error(|v| v[key] = json!(value));
        assert!(
            e.contains(key) && e.contains("MIN_FOCAL_RATIO"),
            "{key} = {value}: {e}"
        );
    }
    // 1e39 overflows float32 to +inf.
    let e = camera_error(|v| v["fx"] = json!(1e39));
    assert!(e.contains("fx = inf") && e.contains("finite"), "{e}");
    let e = camera_error(|v| v["cx"] = json!(1e30));
    assert!(
        e.contains("cx") && e.contains("PRINCIPAL_POINT_MARGIN"),
        "{e}"
    );
}

#[test]
fn camera_duplicate_key_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = camera_file(dir.path(), |_| {});
    let text = std::fs::read_to_string(&path).unwrap();
    let text = text.replacen("\"fx\":", "\"fx\":1e-30,\"fx\":", 1);
    std::fs::write(&path, text).unwrap();
    let e = Camera::load(&path).unwrap_err().to_string();
    assert!(
        e.contains("cam.json") && e.contains("\"fx\" appears twice"),
        "{e}"
    );
}

// ---- dataset folder ----

fn dataset_info() -> DatasetInfo {
    DatasetInfo {
        name: "regression".into(),
        frames: 2,
        fps: 10.0,
        background: glam::Vec3::ONE,
        views: vec![View {
            name: "ref".into(),
            role: Role::Reference,
            camera: Camera::orbit(
                Orbit {
                    azimuth_deg: 0.0,
                    elevation_deg: 0.0,
                    radius: 2.0,
                },
                4,
                4,
                49.1,
            ),
        }],
        source: String::new(),
    }
}

fn write_dataset(dir: &Path) {
    let w = DatasetWriter::create(dir, dataset_info()).unwrap();
    for f in 0..2 {
        w.write_frame(0, f, &[100u8; 64]).unwrap();
    }
    w.finish().unwrap();
}

fn edit_manifest(dir: &Path, edit: impl Fn(&mut Value)) {
    let path = dir.join("dataset.json");
    let mut v: Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&path, serde_json::to_vec(&v).unwrap()).unwrap();
}

fn assert_check_error(dir: &Path, path_end: &str, needles: &[&str]) {
    let report = dataset::check(dir);
    let found = report.problems.iter().any(|p| {
        p.severity == Severity::Error
            && p.path.ends_with(path_end)
            && needles.iter().all(|n| p.message.contains(n))
    });
    assert!(
        found,
        "no error at {path_end} with {needles:?}: {:?}",
        report
            .problems
            .iter()
            .map(|p| p.to_string())
            .collect::<Vec<_>>()
    );
}

#[test]
fn dataset_huge_frames_is_refused_without_allocating() {
    let _guard = common::serial();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    write_dataset(&dir);
    edit_manifest(&dir, |v| v["frames"] = json!(4_000_000_000u64));
    common::largest_reset();
    assert_check_error(
        &dir,
        "dataset.json",
        &["\"frames\" = 4000000000", "MAX_FRAMES"],
    );
    let e = Dataset::open(&dir).unwrap_err().to_string();
    assert!(
        e.contains("dataset.json") && e.contains("MAX_FRAMES"),
        "{e}"
    );
    assert!(common::largest_reset() < 1 << 20);
}

#[test]
fn dataset_folder_named_like_a_frame_is_reported() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    write_dataset(&dir);
    std::fs::remove_file(dir.join("ref/0001.png")).unwrap();
    std::fs::create_dir(dir.join("ref/0001.png")).unwrap();
    assert_check_error(&dir, "ref/0001.png", &["not a file"]);
    let e = Dataset::open(&dir)
        .unwrap()
        .load(0, 1)
        .unwrap_err()
        .to_string();
    assert!(e.contains("ref/0001.png") && e.contains("folder"), "{e}");
    // Beyond the last frame too.
    let tmp2 = tempfile::tempdir().unwrap();
    let dir2 = tmp2.path().join("ds");
    write_dataset(&dir2);
    std::fs::create_dir(dir2.join("ref/0002.png")).unwrap();
    assert_check_error(&dir2, "ref/0002.png", &["not a file"]);
}

#[test]
fn dataset_view_count_and_frame_images_are_limited() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    write_dataset(&dir);
    edit_manifest(&dir, |v| {
        let view = v["views"][0].clone();
        let mut views = vec![view.clone()];
        for i in 0..2000 {
            let mut e = view.clone();
            e["name"] = json!(format!("eval_{i}"));
            e["role"] = json!("eval");
            views.push(e);
        }
        v["views"] = json!(views);
    });
    assert_check_error(&dir, "dataset.json", &["2001 entries", "MAX_VIEWS"]);
    edit_manifest(&dir, |v| {
        let view = v["views"][0].clone();
        let mut views = vec![view.clone()];
        for i in 0..200 {
            let mut e = view.clone();
            e["name"] = json!(format!("eval_{i}"));
            e["role"] = json!("eval");
            views.push(e);
        }
        v["views"] = json!(views);
        v["frames"] = json!(9000);
    });
    assert_check_error(&dir, "dataset.json", &["MAX_DATASET_IMAGES"]);
}

#[test]
fn dataset_frame_header_size_is_checked_before_decoding() {
    let _guard = common::serial();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    write_dataset(&dir);
    let path = dir.join("ref/0000.png");
    let mut png = std::fs::read(&path).unwrap();
    png[16..20].copy_from_slice(&30000u32.to_be_bytes());
    png[20..24].copy_from_slice(&30000u32.to_be_bytes());
    let crc = {
        let mut c = 0xffff_ffffu32;
        for &b in &png[12..29] {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xedb8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
        }
        !c
    };
    png[29..33].copy_from_slice(&crc.to_be_bytes());
    std::fs::write(&path, png).unwrap();
    common::largest_reset();
    assert_check_error(&dir, "ref/0000.png", &["30000x30000", "is 4x4"]);
    assert!(common::largest_reset() < 1 << 20);
}

#[test]
fn dataset_duplicate_key_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    write_dataset(&dir);
    let path = dir.join("dataset.json");
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(
        &path,
        text.replacen("\"frames\":", "\"frames\": 9, \"frames\":", 1),
    )
    .unwrap();
    assert_check_error(&dir, "dataset.json", &["\"frames\" appears twice"]);
}

// ---- safetensors ----

fn tensor_file(dir: &Path) -> (std::path::PathBuf, Vec<u8>) {
    let path = dir.join("r.safetensors");
    tensors::write(
        &path,
        &[
            NamedTensor::f32("a", &[2, 3], &[1., 2., 3., 4., 5., 6.]),
            NamedTensor::i32("b", &[2], &[1, 2]),
        ],
    )
    .unwrap();
    let bytes = std::fs::read(&path).unwrap();
    (path, bytes)
}

fn with_header(bytes: &[u8], edit: impl Fn(&mut Value)) -> Vec<u8> {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut h: Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    edit(&mut h);
    let mut text = serde_json::to_vec(&h).unwrap();
    while text.len() % 8 != 0 {
        text.push(b' ');
    }
    let mut out = (text.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&text);
    out.extend_from_slice(&bytes[8 + n..]);
    out
}

fn tensor_error(bytes: &[u8]) -> String {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.safetensors");
    std::fs::write(&path, bytes).unwrap();
    let e = TensorFile::open(&path).err().expect("refused").to_string();
    assert!(e.contains("bad.safetensors"), "{e}");
    e
}

#[test]
fn safetensors_shape_overflow_and_byte_length_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let (_, bytes) = tensor_file(dir.path());
    let e = tensor_error(&with_header(&bytes, |h| {
        h["a"]["shape"] = json!([4294967296u64, 4294967296u64, 4294967296u64])
    }));
    assert!(e.contains("tensor 'a'") && e.contains("64-bit"), "{e}");
    let e = tensor_error(&with_header(&bytes, |h| h["a"]["shape"] = json!([3, 3])));
    assert!(
        e.contains("tensor 'a'") && e.contains("needs 36 bytes") && e.contains("hold 24"),
        "{e}"
    );
    let e = tensor_error(&with_header(&bytes, |h| h["a"]["dtype"] = json!("F64")));
    assert!(e.contains("tensor 'a'") && e.contains("F64"), "{e}");
    let e = tensor_error(&with_header(&bytes, |h| h["a"]["dtype"] = json!("Q7")));
    assert!(
        e.contains("tensor 'a'") && e.contains("\"Q7\" is not a safetensors dtype"),
        "{e}"
    );
}

#[test]
fn safetensors_dtype_mismatch_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let (path, bytes) = tensor_file(dir.path());
    // Same byte size, other dtype: the file is valid, the read asks for f32.
    std::fs::write(
        &path,
        with_header(&bytes, |h| h["a"]["dtype"] = json!("I32")),
    )
    .unwrap();
    let f = TensorFile::open(&path).unwrap();
    let e = f.f32("a", &[2, 3]).unwrap_err().to_string();
    assert!(
        e.contains("r.safetensors") && e.contains("'a'") && e.contains("dtype I32, expected F32"),
        "{e}"
    );
}

#[test]
fn safetensors_header_length_larger_than_the_file_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let (_, mut bytes) = tensor_file(dir.path());
    let len = bytes.len() as u64;
    bytes[..8].copy_from_slice(&(len + 100).to_le_bytes());
    let e = tensor_error(&bytes);
    assert!(
        e.contains("header length") && e.contains("larger than"),
        "{e}"
    );
    bytes[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    let e = tensor_error(&bytes);
    assert!(e.contains("MAX_SAFETENSORS_HEADER_BYTES"), "{e}");
    let e = tensor_error(&bytes[..5]);
    assert!(e.contains("fewer than the 8"), "{e}");
}

#[test]
fn safetensors_trailing_bytes_and_duplicate_keys_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let (_, bytes) = tensor_file(dir.path());
    let mut longer = bytes.clone();
    longer.extend_from_slice(&[0; 4]);
    let e = tensor_error(&longer);
    assert!(e.contains("4 trailing bytes"), "{e}");
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&bytes[8..8 + n])
        .unwrap()
        .trim_end()
        .to_string();
    let dup = header.replacen(
        "{",
        "{\"b\":{\"dtype\":\"I32\",\"shape\":[2],\"data_offsets\":[0,8]},",
        1,
    );
    let mut text = dup.into_bytes();
    while text.len() % 8 != 0 {
        text.push(b' ');
    }
    let mut out = (text.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&text);
    out.extend_from_slice(&bytes[8 + n..]);
    let e = tensor_error(&out);
    assert!(e.contains("\"b\" appears twice"), "{e}");
}
