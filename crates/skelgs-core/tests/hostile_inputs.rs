//! Regression tests of the core readers' cases of issue 48 ("Reliability, second
//! round"): valid PNG frames that were refused (a large tEXt chunk) and malformed ones
//! that were accepted (palette indices past the palette), frame entries that are not
//! files named as what they are, surplus frame files reported, PLY means beyond the
//! world's bound, a PLY cloud that does not fit in memory as a named error, an io error
//! said once, and no untrue "no reference view" after a refused view list.

mod common;
use common::{ply_join as join, ply_split as split};

use std::path::Path;

use serde_json::{json, Value};
use skelgs_core::dataset::{self, DatasetWriter, Severity};
use skelgs_core::{ply, scene, Camera, Dataset, DatasetInfo, Orbit, Role, View};

// ---- helpers ----

/// A 2-frame dataset with one 4x4 reference view.
fn write_dataset(dir: &Path) {
    let camera = Camera::orbit(
        Orbit {
            azimuth_deg: 0.0,
            elevation_deg: 0.0,
            radius: 2.0,
        },
        4,
        4,
        49.1,
    );
    let info = DatasetInfo {
        name: "hostile".into(),
        frames: 2,
        fps: 10.0,
        background: glam::Vec3::ONE,
        views: vec![View {
            name: "ref".into(),
            role: Role::Reference,
            camera,
        }],
        source: String::new(),
    };
    let w = DatasetWriter::create(dir, info).unwrap();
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

fn problems(report: &dataset::Report) -> Vec<String> {
    report.problems.iter().map(|p| p.to_string()).collect()
}

/// A 4x4 PNG from the png encoder: `colour` with `pixels` (raw samples), an optional
/// palette and tRNS, and an optional tEXt chunk.
fn png_bytes(
    colour: png::ColorType,
    depth: png::BitDepth,
    pixels: &[u8],
    palette: Option<(&[u8], &[u8])>,
    text: Option<&str>,
) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut e = png::Encoder::new(&mut out, 4, 4);
        e.set_color(colour);
        e.set_depth(depth);
        if let Some((plte, trns)) = palette {
            e.set_palette(plte.to_vec());
            e.set_trns(trns.to_vec());
        }
        if let Some(t) = text {
            e.add_text_chunk("Comment".into(), t.into()).unwrap();
        }
        let mut w = e.write_header().unwrap();
        w.write_image_data(pixels).unwrap();
    }
    out
}

/// 4x4 straight RGBA, opaque with a transparent corner (so the mask is a mask).
fn rgba_pixels() -> Vec<u8> {
    let mut px = vec![100u8; 64];
    px[3] = 0;
    px
}

// ---- PNG frames ----

#[test]
fn png_frame_with_a_large_text_chunk_is_read() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    write_dataset(&dir);
    // 2 MiB of text: above the pixel budget of a 4x4 frame (16 · 16 bytes + 1 MiB).
    let text = "x".repeat(2 << 20);
    let bytes = png_bytes(
        png::ColorType::Rgba,
        png::BitDepth::Eight,
        &rgba_pixels(),
        None,
        Some(&text),
    );
    std::fs::write(dir.join("ref/0000.png"), bytes).unwrap();
    let report = dataset::check(&dir);
    assert!(report.is_valid(), "{:?}", problems(&report));
    let frame = Dataset::open(&dir).unwrap().load_rgba(0, 0).unwrap();
    assert_eq!((frame.width, frame.height), (4, 4));
    assert_eq!(frame.rgba[3], 0.0);
}

#[test]
fn palette_png_indexing_past_its_palette_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    write_dataset(&dir);
    // Two entries, transparent and red; one pixel uses index 5.
    let plte = [0u8, 0, 0, 200, 50, 50];
    let trns = [0u8, 255];
    let mut indices = vec![1u8; 16];
    indices[0] = 0;
    let good = png_bytes(
        png::ColorType::Indexed,
        png::BitDepth::Eight,
        &indices,
        Some((&plte, &trns)),
        None,
    );
    std::fs::write(dir.join("ref/0000.png"), &good).unwrap();
    let report = dataset::check(&dir);
    assert!(report.is_valid(), "{:?}", problems(&report));

    indices[6] = 5;
    let bad = png_bytes(
        png::ColorType::Indexed,
        png::BitDepth::Eight,
        &indices,
        Some((&plte, &trns)),
        None,
    );
    std::fs::write(dir.join("ref/0000.png"), &bad).unwrap();
    let report = dataset::check(&dir);
    assert!(
        report.problems.iter().any(|p| p.severity == Severity::Error
            && p.path.ends_with("ref/0000.png")
            && p.message.contains("pixel (2, 1) has palette index 5")
            && p.message.contains("2 entries")),
        "{:?}",
        problems(&report)
    );
    let e = Dataset::open(&dir)
        .unwrap()
        .load(0, 0)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("ref/0000.png") && e.contains("palette index 5"),
        "{e}"
    );

    // Packed indices (2 bits): index 3 of a 3-entry palette, in the last pixel.
    let plte3 = [0u8, 0, 0, 200, 50, 50, 1, 2, 3];
    let trns3 = [0u8, 255, 255];
    let mut packed = vec![0b0101_0101u8; 4];
    packed[3] = 0b0101_0111;
    let bad2 = png_bytes(
        png::ColorType::Indexed,
        png::BitDepth::Two,
        &packed,
        Some((&plte3, &trns3)),
        None,
    );
    std::fs::write(dir.join("ref/0001.png"), &bad2).unwrap();
    let report = dataset::check(&dir);
    assert!(
        report
            .problems
            .iter()
            .any(|p| p.path.ends_with("ref/0001.png")
                && p.message.contains("pixel (3, 3) has palette index 3")),
        "{:?}",
        problems(&report)
    );
}

// ---- frame entries that are not files ----

/// `check` names what the entry is and does not also call the frame missing; loading
/// the frame (as `fit` does) says the same.
fn assert_entry_named(dir: &Path, what: &str) {
    let report = dataset::check(dir);
    let all = problems(&report);
    assert!(
        report.problems.iter().any(|p| p.severity == Severity::Error
            && p.path.ends_with("ref/0001.png")
            && p.message.contains(what)),
        "{what}: {all:?}"
    );
    assert!(
        !all.iter().any(|p| p.contains("missing")),
        "{what}: a frame that is there is called missing: {all:?}"
    );
    let e = Dataset::open(dir)
        .unwrap()
        .load(0, 1)
        .unwrap_err()
        .to_string();
    assert!(e.contains("ref/0001.png") && e.contains(what), "{e}");
    assert!(!e.contains("missing"), "{e}");
}

#[test]
fn frame_that_is_a_folder_is_named_a_folder_not_missing() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    write_dataset(&dir);
    std::fs::remove_file(dir.join("ref/0001.png")).unwrap();
    std::fs::create_dir(dir.join("ref/0001.png")).unwrap();
    assert_entry_named(&dir, "a folder");
}

#[cfg(unix)]
#[test]
fn frame_that_is_a_fifo_or_a_link_loop_is_named_not_missing() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    write_dataset(&dir);
    let frame = dir.join("ref/0001.png");
    std::fs::remove_file(&frame).unwrap();
    // A FIFO: reading it would wait for a writer, so the loader must not open it.
    let made = std::process::Command::new("mkfifo")
        .arg(&frame)
        .status()
        .unwrap();
    assert!(made.success());
    assert_entry_named(&dir, "a FIFO");
    std::fs::remove_file(&frame).unwrap();
    std::os::unix::fs::symlink("0001.png", &frame).unwrap();
    assert_entry_named(&dir, "a symbolic link that does not resolve");
    std::fs::remove_file(&frame).unwrap();
    std::os::unix::fs::symlink("gone.png", &frame).unwrap();
    assert_entry_named(&dir, "a symbolic link that does not resolve");
}

// ---- surplus frame files ----

#[test]
fn surplus_frame_files_are_reported() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    write_dataset(&dir);
    let report = dataset::check(&dir);
    assert_eq!(report.problems.len(), 0, "{:?}", problems(&report));
    let frame = std::fs::read(dir.join("ref/0000.png")).unwrap();
    for name in ["00002.png", "0001.PNG", "frame.jpg", "10000.png"] {
        std::fs::write(dir.join("ref").join(name), &frame).unwrap();
    }
    // Not images, or hidden: not frames anyone meant.
    std::fs::write(dir.join("ref/notes.txt"), b"x").unwrap();
    std::fs::write(dir.join("ref/.0003.png.swp"), b"x").unwrap();
    let report = dataset::check(&dir);
    assert!(report.is_valid(), "{:?}", problems(&report));
    let warnings: Vec<_> = report
        .problems
        .iter()
        .filter(|p| p.severity == Severity::Warning && p.path.ends_with("ref"))
        .collect();
    assert_eq!(warnings.len(), 1, "{:?}", problems(&report));
    let m = &warnings[0].message;
    assert!(
        m.starts_with("4 image files not named as a frame of dataset.json (0000.png–0001.png)"),
        "{m}"
    );
    for name in ["00002.png", "0001.PNG", "frame.jpg", "10000.png"] {
        assert!(m.contains(name), "{name}: {m}");
    }
    assert!(!m.contains("notes.txt") && !m.contains(".swp"), "{m}");
}

// ---- dataset manifest ----

#[test]
fn view_count_limit_is_not_followed_by_an_untrue_reference_error() {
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
    let report = dataset::check(&dir);
    let all = problems(&report);
    assert!(all.iter().any(|p| p.contains("MAX_VIEWS")), "{all:?}");
    assert_eq!(report.error_count(), 1, "{all:?}");
    // An empty list, and a reference view refused for its camera: one error each.
    edit_manifest(&dir, |v| v["views"] = json!([]));
    let report = dataset::check(&dir);
    assert_eq!(report.error_count(), 1, "{:?}", problems(&report));
    write_dataset(&dir);
    edit_manifest(&dir, |v| v["views"][0]["camera"]["fx"] = json!(-1.0));
    let report = dataset::check(&dir);
    let all = problems(&report);
    assert!(
        !all.iter().any(|p| p.contains("no view has role")),
        "{all:?}"
    );
    assert_eq!(report.error_count(), 1, "{all:?}");
}

#[test]
fn dataset_fps_outside_its_range_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    write_dataset(&dir);
    for fps in [1e-30, 1e-4, 1e5] {
        edit_manifest(&dir, |v| v["fps"] = json!(fps));
        let e = Dataset::open(&dir).unwrap_err().to_string();
        assert!(
            e.contains("dataset.json") && e.contains("\"fps\"") && e.contains("MIN_FPS"),
            "{fps}: {e}"
        );
    }
    for fps in [1e-3, 0.05, 1e4] {
        edit_manifest(&dir, |v| v["fps"] = json!(fps));
        Dataset::open(&dir).unwrap();
    }
}

// ---- PLY ----

#[test]
fn ply_mean_beyond_the_world_bound_is_refused_with_row_and_value() {
    let g = scene::random_ball(4, 0, 3);
    let bytes = ply::encode_ply(&g).unwrap();
    let (lines, mut body) = split(&bytes);
    let np = lines.iter().filter(|l| l.starts_with("property")).count();
    // Vertex 2's y (property 1).
    let at = 2 * 4 * np + 4;
    body[at..at + 4].copy_from_slice(&3e38f32.to_le_bytes());
    let e = ply::parse_ply(Path::new("far.ply"), &join(&lines, &body))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("far.ply")
            && e.contains("vertex 2")
            && e.contains("'y'")
            && e.contains("3e38")
            && e.contains("MAX_WORLD_COORDINATE"),
        "{e}"
    );
    // At the bound it is read.
    body[at..at + 4].copy_from_slice(&(-1e6f32).to_le_bytes());
    let back = ply::parse_ply(Path::new("far.ply"), &join(&lines, &body)).unwrap();
    assert_eq!(back.means[2 * 3 + 1], -1e6);
}

// ---- io errors ----

#[test]
fn an_io_error_is_said_once_in_the_error_chain() {
    let tmp = tempfile::tempdir().unwrap();
    let folder = tmp.path().join("cloud.ply");
    std::fs::create_dir(&folder).unwrap();
    let e = ply::read_ply(&folder).unwrap_err();
    // As `skelgs` prints an error: the message, then each source's.
    let mut chain = e.to_string();
    let mut source = std::error::Error::source(&e);
    while let Some(s) = source {
        chain.push_str(&format!(": {s}"));
        source = s.source();
    }
    assert!(chain.contains("cloud.ply"), "{chain}");
    assert_eq!(chain.matches("os error").count(), 1, "{chain}");
    let bad_json = tmp.path().join("camera.json");
    std::fs::write(&bad_json, b"{").unwrap();
    let e = Camera::load(&bad_json).unwrap_err();
    assert!(std::error::Error::source(&e).is_none(), "{e}");
    assert!(e.to_string().contains("invalid JSON"), "{e}");
}
