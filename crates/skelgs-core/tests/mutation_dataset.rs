//! Mutation test of the dataset folder reader (`dataset::check`, `Dataset::open`,
//! `Dataset::load_rgba`): a valid dataset written by `DatasetWriter`, then its manifest
//! truncated, byte-flipped, numbers set to NaN/±inf/0/−1/1e30 and huge counts, keys
//! dropped and duplicated; and its files removed, replaced by folders, added, truncated
//! and corrupted. No case may panic, allocate above the bound, or pass when it must be
//! refused; every error names a file inside the dataset.

mod common;

use std::path::Path;

use common::{Case, Verdict};
use glam::Vec3;
use serde_json::{json, Value};
use skelgs_core::dataset::{self, DatasetWriter, Severity};
use skelgs_core::{Camera, Dataset, DatasetInfo, Orbit, Role, View};

const DIR: &str = "mutated_dataset";
const W: u32 = 8;
const H: u32 = 6;
const FRAMES: usize = 3;

fn info() -> DatasetInfo {
    let view = |name: &str, role, az| View {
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
    };
    DatasetInfo {
        name: "tiny".into(),
        frames: FRAMES,
        fps: 12.0,
        background: Vec3::new(1.0, 0.5, 0.0),
        views: vec![
            view("ref", Role::Reference, 0.0),
            view("eval_0", Role::Eval, -75.0),
        ],
        source: "made by a test".into(),
    }
}

fn pixels(view: usize, frame: usize) -> Vec<u8> {
    (0..W * H)
        .flat_map(|p| {
            let a = if p % 3 == 0 { 0 } else { (40 * p % 256) as u8 };
            [p as u8, (17 * view) as u8, (31 * frame) as u8, a]
        })
        .collect()
}

/// A mutation of the files of a dataset folder.
type Mutation = Box<dyn Fn(&Path)>;

fn write_base(dir: &Path) {
    let w = DatasetWriter::create(dir, info()).unwrap();
    for v in 0..2 {
        for f in 0..FRAMES {
            w.write_frame(v, f, &pixels(v, f)).unwrap();
        }
    }
    w.finish().unwrap();
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}

fn manifest_text(text: String) -> Mutation {
    Box::new(move |dir: &Path| std::fs::write(dir.join("dataset.json"), &text).unwrap())
}

fn replace_with_dir(rel: &'static str) -> Mutation {
    Box::new(move |dir: &Path| {
        let p = dir.join(rel);
        let _ = std::fs::remove_file(&p);
        std::fs::create_dir_all(&p).unwrap();
    })
}

/// PNG bytes with the IHDR size replaced and its CRC fixed.
fn png_with_size(png: &[u8], w: u32, h: u32) -> Vec<u8> {
    let mut b = png.to_vec();
    // Signature (8), length (4), "IHDR" (4), then width and height.
    b[16..20].copy_from_slice(&w.to_be_bytes());
    b[20..24].copy_from_slice(&h.to_be_bytes());
    let crc = crc32(&b[12..29]);
    b[29..33].copy_from_slice(&crc.to_be_bytes());
    b
}

fn crc32(data: &[u8]) -> u32 {
    let mut c = 0xffff_ffffu32;
    for &byte in data {
        c ^= byte as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xedb8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

fn cases(base: &Path) -> Vec<Case<Mutation>> {
    let text = std::fs::read_to_string(base.join("dataset.json")).unwrap();
    let value: Value = serde_json::from_str(&text).unwrap();
    let png = std::fs::read(base.join("ref/0001.png")).unwrap();
    let mut cases: Vec<Case<Mutation>> = Vec::new();
    cases.push(Case::new("as written", Box::new(|_: &Path| {}), false));
    let body_len = text.trim_end().len();
    for (cut, b) in common::truncations(text.as_bytes(), 23) {
        let t = String::from_utf8_lossy(&b).into_owned();
        cases.push(Case::new(
            format!("manifest truncated at {cut}"),
            manifest_text(t),
            cut < body_len,
        ));
    }
    for (label, b) in common::flips(text.as_bytes(), 17) {
        cases.push(Case::new(
            format!("manifest {label}"),
            Box::new(move |dir: &Path| std::fs::write(dir.join("dataset.json"), &b).unwrap()),
            false,
        ));
    }
    let specials = common::JSON_NUMBER_SPECIALS;
    for (k, (s, e)) in common::json_number_spans(&text).into_iter().enumerate() {
        for (j, special) in specials.iter().enumerate() {
            // Every special for the first numbers (frames, fps, background), a rotating
            // third of them for the camera numbers.
            if k >= 6 && (j + k) % 3 != 0 {
                continue;
            }
            let mutated = format!("{}{special}{}", &text[..s], &text[e..]);
            let must = matches!(
                *special,
                "NaN" | "Infinity" | "-Infinity" | "1e400" | "null"
            );
            cases.push(Case::new(
                format!("manifest number {k} ({}) = {special}", &text[s..e]),
                manifest_text(mutated),
                must,
            ));
        }
    }
    let with = |key: &str, x: Value| {
        let mut v = value.clone();
        v[key] = x;
        serde_json::to_string_pretty(&v).unwrap()
    };
    for frames in [
        json!(0),
        json!(-1),
        json!(2),
        json!(4),
        json!(99999),
        json!(100001),
        json!(4000000000u64),
        json!(1e9),
        json!(18446744073709551615u64),
        json!(1.5),
        json!(3.0),
        json!("3"),
        json!(null),
    ] {
        let must = frames != json!(3.0);
        cases.push(Case::new(
            format!("frames = {frames}"),
            manifest_text(with("frames", frames)),
            must,
        ));
    }
    for fps in [json!(0), json!(-12), json!(1e30), json!(1e-30), json!("12")] {
        let must = fps != json!(1e30) && fps != json!(1e-30);
        cases.push(Case::new(
            format!("fps = {fps}"),
            manifest_text(with("fps", fps)),
            must,
        ));
    }
    {
        let views = value["views"].as_array().unwrap().clone();
        let mut many = Vec::new();
        for i in 0..5000 {
            let mut v = views[1].clone();
            v["name"] = json!(format!("eval_{i}"));
            many.push(v);
        }
        many.insert(0, views[0].clone());
        cases.push(Case::new(
            "5001 views",
            manifest_text(with("views", json!(many))),
            true,
        ));
        let dup: Vec<Value> = std::iter::repeat_n(views[1].clone(), 3000)
            .chain([views[0].clone()])
            .collect();
        cases.push(Case::new(
            "3000 copies of a view",
            manifest_text(with("views", json!(dup))),
            true,
        ));
        cases.push(Case::new(
            "views empty",
            manifest_text(with("views", json!([]))),
            true,
        ));
        cases.push(Case::new(
            "views an object",
            manifest_text(with("views", json!({}))),
            true,
        ));
        let mut big = views.clone();
        big[1]["camera"]["width"] = json!(20000);
        big[1]["camera"]["height"] = json!(20000);
        big[1]["camera"]["cx"] = json!(10000);
        big[1]["camera"]["cy"] = json!(10000);
        cases.push(Case::new(
            "view camera 20000x20000",
            manifest_text(with("views", json!(big))),
            true,
        ));
        let mut nul = views.clone();
        nul[1]["name"] = json!("eval\u{0}x");
        cases.push(Case::new(
            "view name with NUL",
            manifest_text(with("views", json!(nul))),
            true,
        ));
        let mut up = views.clone();
        up[1]["name"] = json!("../ref");
        cases.push(Case::new(
            "view name ../ref",
            manifest_text(with("views", json!(up))),
            true,
        ));
        let mut long = views.clone();
        long[1]["name"] = json!("e".repeat(5000));
        cases.push(Case::new(
            "view name of 5000 chars",
            manifest_text(with("views", json!(long))),
            true,
        ));
    }
    for path in common::json_key_paths(&value) {
        let last = path.last().unwrap().as_str();
        let optional = path.len() == 1 && matches!(last, "name" | "source" | "background")
            || path.len() == 4 && last == "orbit";
        let dropped = serde_json::to_string_pretty(&common::json_drop(&value, &path)).unwrap();
        cases.push(Case::new(
            format!("drop {}", path.join(".")),
            manifest_text(dropped),
            !optional,
        ));
        let dup = common::json_duplicate_text(&value, &path, "0");
        cases.push(Case::new(
            format!("duplicate {}", path.join(".")),
            manifest_text(dup),
            true,
        ));
    }
    for top in ["[]", "null", "", "{}", "\"dataset\""] {
        cases.push(Case::new(
            format!("manifest {top:?}"),
            manifest_text(top.into()),
            true,
        ));
    }
    // Files.
    cases.push(Case::new(
        "manifest removed",
        Box::new(|d: &Path| std::fs::remove_file(d.join("dataset.json")).unwrap()),
        true,
    ));
    cases.push(Case::new(
        "manifest is a folder",
        replace_with_dir("dataset.json"),
        true,
    ));
    cases.push(Case::new(
        "frame removed",
        Box::new(|d: &Path| std::fs::remove_file(d.join("ref/0001.png")).unwrap()),
        true,
    ));
    cases.push(Case::new(
        "frame is a folder",
        replace_with_dir("ref/0001.png"),
        true,
    ));
    cases.push(Case::new(
        "folder named like the next frame",
        replace_with_dir("eval_0/0003.png"),
        true,
    ));
    cases.push(Case::new(
        "folder named like a far frame",
        replace_with_dir("eval_0/9999.png"),
        true,
    ));
    cases.push(Case::new(
        "extra frame file",
        Box::new(|d: &Path| {
            std::fs::copy(d.join("ref/0000.png"), d.join("ref/0003.png"))
                .map(|_| ())
                .unwrap()
        }),
        true,
    ));
    cases.push(Case::new(
        "view folder is a file",
        Box::new(|d: &Path| {
            std::fs::remove_dir_all(d.join("eval_0")).unwrap();
            std::fs::write(d.join("eval_0"), b"x").unwrap();
        }),
        true,
    ));
    cases.push(Case::new(
        "view folder removed",
        Box::new(|d: &Path| std::fs::remove_dir_all(d.join("eval_0")).unwrap()),
        true,
    ));
    cases.push(Case::new(
        "ground_truth.json garbage",
        Box::new(|d: &Path| {
            std::fs::write(d.join("ground_truth.json"), b"{\"format\": 1").unwrap()
        }),
        true,
    ));
    cases.push(Case::new("ground_truth.json huge frames", Box::new(|d: &Path| std::fs::write(d.join("ground_truth.json"), br#"{"format": "skelgs-groundtruth/1", "frames": 4000000000, "joints": {"names": ["a"], "parents": [-1], "rest_positions": [[0,0,0]]}, "positions": []}"#).unwrap()), true));
    cases.push(Case::new(
        "ground_truth.json is a folder",
        replace_with_dir("ground_truth.json"),
        true,
    ));
    for (cut, b) in common::truncations(&png, 11) {
        // Decoders stop at the image data: a cut inside the final 12-byte IEND chunk
        // leaves a complete image.
        cases.push(Case::new(
            format!("frame truncated at {cut}"),
            Box::new(move |d: &Path| std::fs::write(d.join("ref/0001.png"), &b).unwrap()),
            cut + 12 <= png.len(),
        ));
    }
    for (label, b) in common::flips(&png, 7) {
        cases.push(Case::new(
            format!("frame {label}"),
            Box::new(move |d: &Path| std::fs::write(d.join("ref/0001.png"), &b).unwrap()),
            false,
        ));
    }
    for (w, h) in [
        (9, 6),
        (8, 7),
        (30000, 30000),
        (1 << 31, 1 << 31),
        (0, 6),
        (100000, 1),
    ] {
        let b = png_with_size(&png, w, h);
        cases.push(Case::new(
            format!("frame header says {w}x{h}"),
            Box::new(move |d: &Path| std::fs::write(d.join("ref/0001.png"), &b).unwrap()),
            true,
        ));
    }
    cases
}

fn run(m: &Mutation, base: &Path) -> Verdict {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join(DIR);
    copy_dir(base, &dir);
    m(&dir);
    let report = dataset::check(&dir);
    let errors: Vec<String> = report
        .problems
        .iter()
        .filter(|p| p.severity == Severity::Error)
        .map(|p| {
            if p.path.starts_with(&dir) {
                p.to_string()
            } else {
                format!("(outside the dataset) {}: {}", p.path.display(), p.message)
                    .replace(DIR, "<dir>")
            }
        })
        .collect();
    let opened = Dataset::open(&dir);
    let mut loads_ok = true;
    let mut load_errors = Vec::new();
    if let Ok(ds) = &opened {
        for v in 0..ds.info.views.len().min(4) {
            for f in 0..ds.info.frames.min(4) {
                if let Err(e) = ds.load_rgba(v, f) {
                    loads_ok = false;
                    load_errors.push(e.to_string());
                }
            }
        }
        if let Err(e) = ds.ground_truth() {
            loads_ok = false;
            load_errors.push(e.to_string());
        }
    }
    if let Some(unnamed) = errors
        .iter()
        .chain(&load_errors)
        .chain(opened.as_ref().err().map(|e| e.to_string()).as_ref())
        .find(|m| !m.contains(DIR))
    {
        return Verdict::Error(
            format!("does not name the dataset: {unnamed}").replace(DIR, "<dir>"),
        );
    }
    if errors.is_empty() {
        if opened.is_err() || !loads_ok {
            // check passed but reading fails: check missed something.
            return Verdict::Accepted { valid: false };
        }
        Verdict::Accepted { valid: true }
    } else {
        Verdict::Error(errors.join("\n"))
    }
}

#[test]
fn dataset_reader_survives_mutations() {
    let _guard = common::serial();
    let tmp = tempfile::tempdir().unwrap();
    let base = tmp.path().join("base");
    write_base(&base);
    let cases = cases(&base);
    let run = |m: &Mutation| run(m, &base);
    let tally = common::run_cases(
        "dataset folder",
        "dataset_reader_survives_mutations",
        DIR,
        &cases,
        &run,
    );
    assert!(tally.cases >= 300, "only {} cases", tally.cases);
    common::assert_clean(&tally);
}
