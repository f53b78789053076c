//! One regression test per named case of the reliability issue: each bad input is a
//! named error (file, element, field, what was expected, the limit by name), never a
//! panic, an unbounded allocation or a silently accepted value.

mod common;

use std::path::{Path, PathBuf};

use common::*;
use glam::{Quat, Vec3};
use serde_json::{json, Value};
use skelgs_rig::bvh;
use skelgs_rig::gltf_export::{to_glb, Export};
use skelgs_rig::gltf_io::{glb, import_rig};
use skelgs_rig::limits::{MAX_COORDINATE, MAX_FRAMES};
use skelgs_rig::motion::{euler_degrees, Motion, Retime};
use skelgs_rig::motion_import::import_motion;
use skelgs_rig::skeleton::Skeleton;

/// The crate's own GLB (skin + animation) with `edit` applied to its JSON and BIN.
/// Accessor 0 holds the inverse bind matrices, 1 the key times, 2..=5 the joints'
/// rotations; channel/sampler j rotates node j.
fn glb_with(dir: &Path, edit: impl FnOnce(&mut Value, &mut Vec<u8>)) -> PathBuf {
    let sk = four_joints();
    let m = small_motion(5);
    let bytes = to_glb(&Export {
        skeleton: &sk,
        motion: Some((&m, 8.0)),
        mesh: None,
        gaussians: None,
    })
    .unwrap();
    let (mut doc, mut bin) = split_glb(&bytes);
    edit(&mut doc, &mut bin);
    let path = dir.join("bad.glb");
    std::fs::write(&path, glb(&serde_json::to_vec(&doc).unwrap(), &bin)).unwrap();
    path
}

/// Byte offset in BIN of element `k` of accessor `a` (tightly packed floats).
fn element(doc: &Value, a: usize, k: usize) -> usize {
    let acc = &doc["accessors"][a];
    let view = &doc["bufferViews"][acc["bufferView"].as_u64().unwrap() as usize];
    let width = match acc["type"].as_str().unwrap() {
        "SCALAR" => 1,
        "VEC3" => 3,
        "VEC4" => 4,
        "MAT4" => 16,
        t => panic!("{t}"),
    };
    view["byteOffset"].as_u64().unwrap_or(0) as usize + 4 * width * k
}

fn put(bin: &mut [u8], at: usize, values: &[f32]) {
    for (i, v) in values.iter().enumerate() {
        bin[at + 4 * i..at + 4 * i + 4].copy_from_slice(&v.to_le_bytes());
    }
}

fn rig_error(path: &Path) -> String {
    let e = import_rig(path).expect_err("must be refused").to_string();
    assert!(e.contains("bad.glb") || e.contains("bad.json"), "{e}");
    e
}

fn motion_error(path: &Path) -> String {
    let e = import_motion(path, &four_joints(), 8.0)
        .expect_err("must be refused")
        .to_string();
    assert!(
        e.contains(&*path.file_name().unwrap().to_string_lossy()),
        "{e}"
    );
    e
}

fn has(e: &str, parts: &[&str]) {
    for p in parts {
        assert!(e.contains(p), "expected \"{p}\" in: {e}");
    }
}

#[test]
fn rig_glb_bad_indices_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let p = glb_with(d, |j, _| j["skins"][0]["inverseBindMatrices"] = json!(999));
    has(
        &rig_error(&p),
        &["skins[0].inverseBindMatrices is 999", "accessors"],
    );
    let p = glb_with(d, |j, _| j["skins"][0]["joints"][1] = json!(999));
    has(&rig_error(&p), &["skins[0].joints[1] is 999", "nodes"]);
    let p = glb_with(d, |j, _| j["nodes"][0]["children"][0] = json!(999));
    has(&rig_error(&p), &["nodes[0].children[0] is 999"]);
    let p = glb_with(d, |j, _| j["accessors"][0]["bufferView"] = json!(999));
    has(
        &rig_error(&p),
        &["accessors[0] (skins[0].inverseBindMatrices).bufferView is 999"],
    );
    let p = glb_with(d, |j, _| j["bufferViews"][0]["buffer"] = json!(999));
    has(&rig_error(&p), &["bufferViews[0].buffer is 999"]);
    let p = glb_with(d, |j, _| j["nodes"][3]["children"] = json!([0]));
    has(&rig_error(&p), &["cycle"]);
    let p = glb_with(d, |j, _| j["nodes"][3]["children"] = json!([1]));
    has(&rig_error(&p), &["already a child of nodes[0]"]);
}

#[test]
fn rig_glb_bad_inverse_bind_matrices_and_scales_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let p = glb_with(d, |j, _| j["accessors"][0]["type"] = json!("VEC4"));
    has(
        &rig_error(&p),
        &[
            "skins[0].inverseBindMatrices",
            "type is VEC4; expected MAT4",
        ],
    );
    let p = glb_with(d, |j, _| j["accessors"][0]["componentType"] = json!(5123));
    has(
        &rig_error(&p),
        &["componentType is UNSIGNED_SHORT; expected FLOAT"],
    );
    let p = glb_with(d, |j, _| j["accessors"][0]["count"] = json!(4000));
    has(
        &rig_error(&p),
        &["count 4000", "does not fit bufferViews[0]"],
    );
    let p = glb_with(d, |j, _| j["accessors"][0]["count"] = json!(3));
    has(&rig_error(&p), &["has 3 matrices; the skin has 4 joints"]);
    let p = glb_with(d, |j, b| put(b, element(j, 0, 1), &[0.0; 16]));
    has(&rig_error(&p), &["matrix 1 is singular", "MIN_DETERMINANT"]);
    let p = glb_with(d, |j, b| put(b, element(j, 0, 2), &[f32::NAN]));
    has(&rig_error(&p), &["matrix 2 has a non-finite value NaN"]);
    // Without inverse bind matrices the rest pose comes from the node transforms.
    let p = glb_with(d, |j, _| {
        j["skins"][0]
            .as_object_mut()
            .unwrap()
            .remove("inverseBindMatrices");
        j["nodes"][1]["scale"] = json!([0.0, 1.0, 1.0]);
    });
    has(
        &rig_error(&p),
        &["nodes[1] (\"spine\").scale", "zero scale"],
    );
    let p = glb_with(d, |j, _| {
        j["skins"][0]
            .as_object_mut()
            .unwrap()
            .remove("inverseBindMatrices");
        j["nodes"][2]["scale"] = json!([1e30, 1.0, 1.0]);
    });
    has(
        &rig_error(&p),
        &["nodes[2] (\"head\").scale", "MAX_COORDINATE"],
    );
    let p = glb_with(d, |j, _| {
        j["skins"][0]
            .as_object_mut()
            .unwrap()
            .remove("inverseBindMatrices");
        j["nodes"][1]["rotation"] = json!([0.0, 0.0, 0.0, 0.0]);
    });
    has(
        &rig_error(&p),
        &["nodes[1] (\"spine\").rotation", "not a rotation"],
    );
}

#[test]
fn motion_glb_bad_channels_and_samplers_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let p = glb_with(d, |j, _| {
        j["animations"][0]["channels"][0]["target"]["node"] = json!(999)
    });
    has(
        &motion_error(&p),
        &["animations[0].channels[0].target.node is 999"],
    );
    let p = glb_with(d, |j, _| {
        j["animations"][0]["channels"][0]["sampler"] = json!(999)
    });
    has(
        &motion_error(&p),
        &["animations[0].channels[0].sampler is 999"],
    );
    let p = glb_with(d, |j, _| {
        j["animations"][0]["samplers"][0]["output"] = json!(999)
    });
    has(
        &motion_error(&p),
        &["animations[0].samplers[0].output is 999"],
    );
    let p = glb_with(d, |j, _| {
        j["animations"][0]["samplers"][0]["input"] = json!(999)
    });
    has(
        &motion_error(&p),
        &["animations[0].samplers[0].input is 999"],
    );
    // CUBICSPLINE on data laid out for LINEAR: 5 key times, 5 values (15 needed).
    let p = glb_with(d, |j, _| {
        j["animations"][0]["samplers"][0]["interpolation"] = json!("CUBICSPLINE")
    });
    has(
        &motion_error(&p),
        &["animations[0].channels[0]", "CUBICSPLINE", "expects 15"],
    );
    let p = glb_with(d, |j, _| j["accessors"][2]["type"] = json!("VEC3"));
    has(
        &motion_error(&p),
        &["accessors[2]", "type is VEC3; expected VEC4"],
    );
}

#[test]
fn motion_glb_bad_key_times_and_values_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // A last key at 1e6 s: 8e6 frames at 8 fps; refused before anything is allocated.
    let p = glb_with(d, |j, b| put(b, element(j, 1, 4), &[1e6]));
    let e = motion_error(&p);
    has(&e, &["1000000 s", &format!("MAX_FRAMES = {MAX_FRAMES}")]);
    let p = glb_with(d, |j, b| put(b, element(j, 1, 2), &[10.0]));
    has(
        &motion_error(&p),
        &[
            "animations[0].channels[0] (nodes[0] (\"hips\") rotation)",
            "key time 3",
            "must increase",
        ],
    );
    let p = glb_with(d, |j, b| put(b, element(j, 1, 0), &[f32::NAN]));
    has(&motion_error(&p), &["key time 0 is NaN"]);
    let p = glb_with(d, |j, b| put(b, element(j, 1, 0), &[-1.0]));
    has(&motion_error(&p), &["key time 0 is -1"]);
    let p = glb_with(d, |j, b| put(b, element(j, 3, 2), &[f32::NAN; 4]));
    has(
        &motion_error(&p),
        &[
            "animations[0].channels[1] (nodes[1] (\"spine\") rotation): key 2 rotation",
            "not a rotation",
        ],
    );
    let p = glb_with(d, |j, b| put(b, element(j, 3, 1), &[0.0; 4]));
    has(
        &motion_error(&p),
        &["channels[1]", "key 1 rotation 0, 0, 0, 0 is not a rotation"],
    );
    let p = glb_with(d, |j, b| put(b, element(j, 6, 0), &[1e30, 0.0, 0.0]));
    has(
        &motion_error(&p),
        &["channels[4]", "translation", "MAX_COORDINATE"],
    );
    let sk = four_joints();
    let ok = glb_with(d, |_, _| {});
    for fps in [0.0, -1.0, f32::NAN, f32::INFINITY] {
        let e = import_motion(&ok, &sk, fps).unwrap_err().to_string();
        has(&e, &["frame rate"]);
    }
}

fn bvh_text() -> String {
    bvh::to_string(&four_joints(), &small_motion(5), 24.0)
}

fn bvh_error(dir: &Path, text: &str) -> String {
    let path = dir.join("bad.bvh");
    std::fs::write(&path, text).unwrap();
    let e = bvh::read(&path).expect_err("must be refused").to_string();
    assert!(e.contains("bad.bvh"), "{e}");
    e
}

#[test]
fn bvh_frame_lines_counts_and_times_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let text = bvh_text();
    let lines: Vec<&str> = text.lines().collect();
    let first_frame = lines
        .iter()
        .position(|l| l.starts_with("Frame Time"))
        .unwrap()
        + 1;
    // An extra value on a frame line (it used to shift into the next frames).
    let mut extra: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
    extra[first_frame + 1] += " 7.0";
    let e = bvh_error(d, &(extra.join("\n") + "\n"));
    has(
        &e,
        &[
            &format!("line {}", first_frame + 2),
            "frame 1 has more than the 15 values",
        ],
    );
    // A value missing: the line, the frame, and the joint and channel.
    let mut short: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
    let cut = short[first_frame].rfind(' ').unwrap();
    short[first_frame].truncate(cut);
    let e = bvh_error(d, &(short.join("\n") + "\n"));
    has(
        &e,
        &[
            &format!("line {}", first_frame + 1),
            "frame 0 has 14 values, not 15",
            "joint leg Yrotation",
        ],
    );
    // The frame count disagrees with the lines present.
    has(
        &bvh_error(d, &text.replace("Frames: 5", "Frames: 6")),
        &["\"Frames: 6\", but 5 frame lines follow"],
    );
    has(
        &bvh_error(d, &text.replace("Frames: 5", "Frames: 4")),
        &["more frame lines than the 4"],
    );
    // Frame times.
    for (t, why) in [
        ("0", "must be positive"),
        ("-0.5", "must be positive"),
        ("nan", "not a finite number"),
        ("inf", "not a finite number"),
    ] {
        let e = bvh_error(
            d,
            &text.replace("Frame Time: 0.04166667", &format!("Frame Time: {t}")),
        );
        has(&e, &["the frame time", why]);
    }
    // A huge declared frame count is refused before anything is allocated.
    let e = bvh_error(d, &text.replace("Frames: 5", "Frames: 100000000"));
    has(
        &e,
        &[
            "the frame count 100000000",
            &format!("MAX_FRAMES = {MAX_FRAMES}"),
        ],
    );
    has(
        &bvh_error(d, &text.replace("Frames: 5", "Frames: 5.5")),
        &["not a whole number"],
    );
    // Channel counts and values.
    has(
        &bvh_error(d, &text.replacen("CHANNELS 3", "CHANNELS 99999999", 1)),
        &["channel count 99999999", "MAX_BVH_CHANNELS"],
    );
    let e = bvh_error(
        d,
        &text.replacen("OFFSET 0.000000 0.200000", "OFFSET 1e30 0.200000", 1),
    );
    has(&e, &["OFFSET x", "MAX_COORDINATE"]);
    // The BVH motion importer passes the reader's errors on.
    let path = d.join("bad.bvh");
    std::fs::write(&path, text.replace("Frames: 5", "Frames: 6")).unwrap();
    has(
        &import_motion(&path, &four_joints(), 24.0)
            .unwrap_err()
            .to_string(),
        &["bad.bvh", "5 frame lines follow"],
    );
}

fn rig_json_error(dir: &Path, value: Value) -> String {
    let path = dir.join("bad.json");
    std::fs::write(&path, serde_json::to_vec(&value).unwrap()).unwrap();
    rig_error(&path)
}

#[test]
fn rig_json_parents_positions_and_names_each_have_their_message() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let doc = four_joints().to_json();
    let with = |j: usize, key: &str, v: Value| {
        let mut d = doc.clone();
        d["joints"][j][key] = v;
        d
    };
    let e = rig_json_error(d, with(2, "parent", json!(-2)));
    has(&e, &["joint \"head\" has parent -2", "never below -1"]);
    assert!(!e.contains("its own parent"), "{e}");
    let e = rig_json_error(d, with(2, "position", doc["joints"][1]["position"].clone()));
    has(
        &e,
        &[
            "joint \"head\" is at the same position as its parent \"spine\"",
            "a bone needs a length",
        ],
    );
    assert!(!e.contains("its own parent"), "{e}");
    has(
        &rig_json_error(d, with(2, "parent", json!(2))),
        &["joint \"head\" is its own parent"],
    );
    has(
        &rig_json_error(d, with(2, "parent", json!(9))),
        &["joint \"head\" has parent 9, which does not exist"],
    );
    has(
        &rig_json_error(d, with(2, "parent", json!(2147483648u64))),
        &["parent 2147483648, which does not exist"],
    );
    has(
        &rig_json_error(d, with(2, "position", json!([1e300, 0.0, 0.0]))),
        &["joint \"head\" has a non-finite position"],
    );
    has(
        &rig_json_error(d, with(2, "position", json!([1e30, 0.0, 0.0]))),
        &["joint \"head\"", "MAX_COORDINATE"],
    );
    has(
        &rig_json_error(d, with(2, "name", json!("spine"))),
        &["joint name \"spine\" is used twice"],
    );
    has(
        &rig_json_error(d, with(2, "name", json!(""))),
        &["empty name"],
    );
}

#[test]
fn motion_edits_refuse_unbounded_results_and_bad_values() {
    let times: Vec<f32> = (0..10).map(|f| f as f32).collect();
    let e = Retime::Speed(1e-9).apply(&times).unwrap_err().to_string();
    has(&e, &["speed", &format!("MAX_FRAMES = {MAX_FRAMES}")]);
    let e = Retime::Loop(100_000_000)
        .apply(&times)
        .unwrap_err()
        .to_string();
    has(
        &e,
        &["loop 100000000", &format!("MAX_FRAMES = {MAX_FRAMES}")],
    );
    assert!(
        Retime::Trim(0, 0).apply(&[]).is_err(),
        "no frames: an error, not an underflow"
    );
    // The result at the limit is still allowed.
    assert_eq!(
        Retime::Loop(MAX_FRAMES / 10).apply(&times).unwrap().len(),
        MAX_FRAMES
    );
    for order in ["XXY", "XYX", "zzz", "YxY"] {
        let e = euler_degrees(order, Vec3::new(10.0, 0.0, 0.0))
            .unwrap_err()
            .to_string();
        has(&e, &[order, "repeats an axis"]);
    }
    assert!(euler_degrees("XYZ", Vec3::new(f32::NAN, 0.0, 0.0)).is_err());
    let mut m = Motion::rest(10, 4);
    let e = m
        .set_root_translation(2..=2, Vec3::new(1e30, 0.0, 0.0), 1)
        .unwrap_err()
        .to_string();
    has(&e, &[&format!("MAX_COORDINATE = {MAX_COORDINATE}")]);
    assert!(m
        .set_root_translation(2..=2, Vec3::splat(f32::NAN), 1)
        .is_err());
    assert!(m
        .set_rotation(1, 2..=2, Quat::from_xyzw(0.0, 0.0, 0.0, 0.0), 1)
        .is_err());
    assert!(m
        .set_rotation(1, 2..=2, Quat::from_xyzw(f32::NAN, 0.0, 0.0, 1.0), 1)
        .is_err());
    assert!(
        m.root.iter().all(|v| *v == 0.0),
        "a refused edit changes nothing"
    );
    let big: Vec<f32> = vec![0.0; MAX_FRAMES + 1];
    has(
        &m.try_resample(&big).unwrap_err().to_string(),
        &["MAX_FRAMES"],
    );
    assert_eq!(m.try_resample(&[0.0, 1.5]).unwrap().frames, 2);
}

#[test]
fn from_unordered_keeps_its_checks() {
    let names = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    let e = Skeleton::from_unordered(
        names(&["a", "b"]),
        vec![-1, 0],
        vec![Vec3::ZERO, Vec3::NAN],
        "x.json",
    )
    .unwrap_err()
    .to_string();
    has(&e, &["x.json", "non-finite"]);
}
