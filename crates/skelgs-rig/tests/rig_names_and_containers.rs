//! Regression tests of the second reliability round (issue 48) for the rig readers and
//! writers: joint names survive every format we write (BVH maps them, GLB and rig JSON
//! keep them) or are refused at import; a BVH joint without `OFFSET` is refused; a GLB
//! chunk of unknown type and `extras` of any JSON type are read, as glTF 2.0 says.

mod common;

use std::path::{Path, PathBuf};

use common::*;
use serde_json::{json, Value};
use skelgs_rig::bvh;
use skelgs_rig::gltf_export::{to_glb, Export};
use skelgs_rig::gltf_io::{glb, import_rig, write_skeleton_glb};
use skelgs_rig::motion::{angle_between, Motion};
use skelgs_rig::motion_import::import_motion;
use skelgs_rig::skeleton::Skeleton;

/// [`four_joints`] with its names replaced.
fn named(names: [&str; 4]) -> Skeleton {
    Skeleton {
        names: names.map(String::from).to_vec(),
        ..four_joints()
    }
}

fn same_motion(a: &Motion, b: &Motion) {
    assert_eq!(a.frames, b.frames);
    for t in 0..a.frames {
        for j in 0..a.joints() {
            let angle = angle_between(a.rotation(t, j).as_dquat(), b.rotation(t, j).as_dquat());
            assert!(angle < 1e-4, "frame {t} joint {j}: {angle}");
        }
        assert!((a.root_translation(t) - b.root_translation(t)).length() < 1e-4);
    }
}

fn has(e: &str, parts: &[&str]) {
    for p in parts {
        assert!(e.contains(p), "expected \"{p}\" in: {e}");
    }
}

/// A rig named as Blender names bones (`Left Arm`), next to one whose name is what a
/// space maps to in BVH (`Left_Arm`): our BVH reads back onto the same joints, and the
/// GLB and rig JSON keep the names as they are.
#[test]
fn joint_names_with_spaces_survive_bvh_glb_and_rig_json() {
    let dir = tempfile::tempdir().unwrap();
    // Parents first, as the importers order joints, so the round trips compare whole.
    let s = named(["hips", "Left Arm", "Left_Arm", "Left\u{a0}Arm"]);
    let sk = Skeleton::from_unordered(s.names, s.parents, s.positions, "test").unwrap();
    let m = small_motion(5);

    let path = dir.path().join("ours.bvh");
    bvh::write(&sk, &m, 8.0, &path).unwrap();
    let text = std::fs::read_to_string(&path).unwrap();
    // A name that needs no mapping keeps its own; the others get the first free suffix.
    let mapped = bvh::names(&sk);
    assert_eq!(mapped, ["hips", "Left_Arm_2", "Left_Arm_3", "Left_Arm"]);
    let mut read = bvh::read(&path).unwrap().names;
    read.sort();
    let mut expected = mapped.clone();
    expected.sort();
    assert_eq!(read, expected, "{text}");
    let back = import_motion(&path, &sk, 8.0).unwrap();
    same_motion(&back, &m);

    let glb_path = dir.path().join("ours.glb");
    std::fs::write(
        &glb_path,
        to_glb(&Export {
            skeleton: &sk,
            motion: Some((&m, 8.0)),
            mesh: None,
            gaussians: None,
        })
        .unwrap(),
    )
    .unwrap();
    assert_eq!(import_rig(&glb_path).unwrap().names, sk.names);
    same_motion(&import_motion(&glb_path, &sk, 8.0).unwrap(), &m);
    let rig = dir.path().join("rig.glb");
    write_skeleton_glb(&sk, &rig).unwrap();
    assert_eq!(import_rig(&rig).unwrap().names, sk.names);
    let json = dir.path().join("rig.json");
    sk.save_json(&json).unwrap();
    assert_eq!(import_rig(&json).unwrap(), sk);
}

/// A name with a newline (or another control character) is refused when the rig is
/// imported, naming the file and the joint; the BVH writer, given such a skeleton
/// anyway, writes no extra hierarchy lines.
#[test]
fn joint_names_with_control_characters_are_refused_at_import() {
    let dir = tempfile::tempdir().unwrap();
    let json_path = dir.path().join("bad.json");
    let mut doc = four_joints().to_json();
    doc["joints"][1]["name"] = json!("spine\n  JOINT evil");
    std::fs::write(&json_path, serde_json::to_vec(&doc).unwrap()).unwrap();
    let e = import_rig(&json_path).unwrap_err().to_string();
    has(
        &e,
        &[
            "bad.json",
            "joint 1 \"spine\\n  JOINT evil\"",
            "control character U+000A",
        ],
    );

    let glb_path = dir.path().join("bad.glb");
    write_skeleton_glb(&named(["hips", "spine", "head", "le\tg"]), &glb_path).unwrap();
    let e = import_rig(&glb_path).unwrap_err().to_string();
    has(&e, &["bad.glb", "joint 3 \"le\\tg\"", "U+0009"]);

    // A motion GLB's node names are only matched, and shown escaped when they miss.
    let motion_glb = dir.path().join("motion.glb");
    std::fs::write(
        &motion_glb,
        to_glb(&Export {
            skeleton: &named(["hips", "spi\nne", "head", "leg"]),
            motion: Some((&small_motion(2), 8.0)),
            mesh: None,
            gaussians: None,
        })
        .unwrap(),
    )
    .unwrap();
    let e = import_motion(&motion_glb, &four_joints(), 8.0)
        .unwrap_err()
        .to_string();
    has(
        &e,
        &["not in the file: spine;", "not in the asset: spi\\nne"],
    );
    assert!(!e.contains('\n'), "{e}");

    let sk = named(["hips", "spine\nJOINT evil\n{", "head", "leg"]);
    let b = bvh::parse(&bvh::to_string(&sk, &small_motion(2), 8.0)).unwrap();
    assert_eq!(b.names.len(), 4, "{:?}", b.names);
    assert_eq!(b.names[1], "spine_JOINT_evil_{");
}

/// The crate's BVH of [`four_joints`] with `edit` applied to its text.
fn bvh_error(dir: &Path, edit: impl FnOnce(String) -> String) -> String {
    let text = bvh::to_string(&four_joints(), &small_motion(3), 8.0);
    let edited = edit(text.clone());
    assert_ne!(edited, text, "the edit changed nothing");
    let path = dir.join("bad.bvh");
    std::fs::write(&path, edited).unwrap();
    let e = bvh::read(&path).unwrap_err().to_string();
    has(&e, &["bad.bvh"]);
    let m = import_motion(&path, &four_joints(), 8.0)
        .unwrap_err()
        .to_string();
    assert_eq!(m, e);
    e
}

/// Removes the `k`-th line (0-based) that starts with `OFFSET`.
fn without_offset(text: String, k: usize) -> String {
    let mut seen = 0;
    let mut out = String::new();
    for line in text.lines() {
        if line.trim_start().starts_with("OFFSET") {
            seen += 1;
            if seen == k + 1 {
                continue;
            }
        }
        out += line;
        out += "\n";
    }
    out
}

#[test]
fn a_bvh_joint_without_offset_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // Offsets in file order: hips, spine, head, head's End Site, leg, leg's End Site.
    let e = bvh_error(d, |t| without_offset(t, 1));
    has(
        &e,
        &["line 6: joint spine has no OFFSET (its block closes on line 18)"],
    );
    let e = bvh_error(d, |t| without_offset(t, 0));
    has(&e, &["line 2: joint hips has no OFFSET"]);
    let e = bvh_error(d, |t| without_offset(t, 3));
    has(&e, &["line 14: the End Site of joint head has no OFFSET"]);
    let e = bvh_error(d, |t| {
        t.replacen(
            "  OFFSET 0.000000 0.200000 0.000000",
            "  OFFSET 0 0.2 0\n  OFFSET 0 0.2 0",
            1,
        )
    });
    has(
        &e,
        &[
            "line 9",
            "joint spine has a second OFFSET (the first on line 8)",
        ],
    );
}

/// The JSON and BIN of the crate's GLB (skin + animation).
fn glb_parts() -> (Value, Vec<u8>) {
    let bytes = to_glb(&Export {
        skeleton: &four_joints(),
        motion: Some((&small_motion(4), 8.0)),
        mesh: None,
        gaussians: None,
    })
    .unwrap();
    split_glb(&bytes)
}

/// A GLB of `chunks` (data, type), each padded to 4 bytes, at `dir/chunks.glb`.
fn write_chunks(dir: &Path, chunks: &[(&[u8], &[u8; 4])]) -> PathBuf {
    let mut body = Vec::new();
    for (data, kind) in chunks {
        let mut data = data.to_vec();
        let pad = if *kind == b"JSON" { b' ' } else { 0 };
        while data.len() % 4 != 0 {
            data.push(pad);
        }
        body.extend_from_slice(&(data.len() as u32).to_le_bytes());
        body.extend_from_slice(*kind);
        body.extend_from_slice(&data);
    }
    let mut file = b"glTF".to_vec();
    file.extend_from_slice(&2u32.to_le_bytes());
    file.extend_from_slice(&(12 + body.len() as u32).to_le_bytes());
    file.extend_from_slice(&body);
    let path = dir.join("chunks.glb");
    std::fs::write(&path, file).unwrap();
    path
}

/// Chunks of a type other than JSON and BIN are skipped wherever they stand after the
/// JSON chunk: between JSON and BIN, last, or second in a GLB whose buffer is a `.bin`.
#[test]
fn a_glb_chunk_of_unknown_type_is_skipped() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (doc, bin) = glb_parts();
    let json = serde_json::to_vec(&doc).unwrap();
    let plain = write_chunks(d, &[(&json, b"JSON"), (&bin, b"BIN\0")]);
    let (rig, motion) = (
        import_rig(&plain).unwrap(),
        import_motion(&plain, &four_joints(), 8.0).unwrap(),
    );
    let reads = |p: &Path, label: &str| {
        let r = import_rig(p).unwrap_or_else(|e| panic!("{label}: {e}"));
        assert_eq!(r, rig, "{label}");
        let m = import_motion(p, &four_joints(), 8.0).unwrap_or_else(|e| panic!("{label}: {e}"));
        same_motion(&m, &motion);
    };
    let xtra: &[u8] = &[1, 2, 3, 4, 5];
    let p = write_chunks(d, &[(&json, b"JSON"), (xtra, b"XTRA"), (&bin, b"BIN\0")]);
    reads(&p, "XTRA between JSON and BIN");
    let p = write_chunks(
        d,
        &[
            (&json, b"JSON"),
            (&bin, b"BIN\0"),
            (&[], b"\0\0\0\0"),
            (&[7; 64], b"KHRx"),
        ],
    );
    reads(&p, "two after BIN");
    let mut external = doc.clone();
    external["buffers"][0]["uri"] = json!("buffer.bin");
    std::fs::write(d.join("buffer.bin"), &bin).unwrap();
    let p = write_chunks(
        d,
        &[
            (&serde_json::to_vec(&external).unwrap(), b"JSON"),
            (xtra, b"XTRA"),
        ],
    );
    reads(&p, "XTRA second, the buffer external");

    // What the spec does not allow is still named: JSON not first, a second BIN chunk, a
    // chunk running past the end, a header length that is not the file's.
    let refused = |p: &Path, parts: &[&str]| {
        let e = import_rig(p).unwrap_err().to_string();
        has(
            &e,
            &[&["chunks.glb", "not a readable glTF"], parts].concat(),
        );
    };
    let p = write_chunks(d, &[(&bin, b"BIN\0"), (&json, b"JSON")]);
    refused(
        &p,
        &["GLB chunk 0 is of type BIN; the first chunk must be JSON"],
    );
    let p = write_chunks(d, &[(&json, b"JSON"), (&bin, b"BIN\0"), (&bin, b"BIN\0")]);
    refused(&p, &["GLB chunk 2 is a second BIN chunk"]);
    let p = write_chunks(d, &[(&json, b"JSON"), (&bin, b"BIN\0")]);
    let mut bytes = std::fs::read(&p).unwrap();
    let n = bytes.len();
    bytes.extend_from_slice(&[0; 8]);
    std::fs::write(&p, &bytes).unwrap();
    refused(
        &p,
        &[&format!(
            "the GLB header says the file has {n} bytes, but it has {}",
            n + 8
        )],
    );
    bytes.truncate(n - 4);
    bytes[8..12].copy_from_slice(&((n - 4) as u32).to_le_bytes());
    std::fs::write(&p, &bytes).unwrap();
    refused(&p, &["GLB chunk 1 (BIN)", "runs past the end of the file"]);
}

/// `extras` may be any JSON value (glTF 2.0, "extras"): an array at the top level, a
/// string, number or null on the objects the importers read.
#[test]
fn extras_of_any_json_type_are_read() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = to_glb(&Export {
        skeleton: &four_joints(),
        motion: Some((&small_motion(4), 8.0)),
        mesh: None,
        gaussians: None,
    })
    .unwrap();
    let (doc, bin) = split_glb(&bytes);
    let path = dir.path().join("extras.glb");
    let expected = import_motion(
        &{
            std::fs::write(&path, &bytes).unwrap();
            path.clone()
        },
        &four_joints(),
        8.0,
    )
    .unwrap();
    let cases: Vec<(&str, Value)> = vec![
        ("", json!([1, 2, {"a": 3}])),
        ("", json!("a string")),
        ("", json!(6)),
        ("", Value::Null),
        ("nodes", json!(["x"])),
        ("skins", json!(7.5)),
        ("accessors", json!(true)),
        ("animations", json!([])),
        ("asset", json!("made by hand")),
    ];
    for (at, extras) in cases {
        let mut d = doc.clone();
        match at {
            "" => d["extras"] = extras.clone(),
            "asset" => d["asset"]["extras"] = extras.clone(),
            array => {
                for element in d[array].as_array_mut().unwrap() {
                    element["extras"] = extras.clone();
                }
            }
        }
        std::fs::write(&path, glb(&serde_json::to_vec(&d).unwrap(), &bin)).unwrap();
        let label = format!("extras {extras} on {at:?}");
        let sk = import_rig(&path).unwrap_or_else(|e| panic!("{label}: {e}"));
        assert_eq!(sk, import_rig(&path).unwrap(), "{label}");
        let m =
            import_motion(&path, &four_joints(), 8.0).unwrap_or_else(|e| panic!("{label}: {e}"));
        same_motion(&m, &expected);
    }
}

/// A rotation that is not one is shown as numbers, not Rust's Debug form.
#[test]
fn rotations_in_errors_are_shown_as_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = write_rotation(dir.path(), [0.0, 0.0, 0.0, 0.0]);
    let e = import_rig(&bytes).unwrap_err().to_string();
    has(&e, &["rotation 0, 0, 0, 0 is not a rotation"]);
    assert!(!e.contains("0.0,"), "{e}");
}

fn write_rotation(dir: &Path, q: [f32; 4]) -> std::path::PathBuf {
    let bytes = to_glb(&Export {
        skeleton: &four_joints(),
        motion: None,
        mesh: None,
        gaussians: None,
    })
    .unwrap();
    let (mut doc, bin) = split_glb(&bytes);
    doc["nodes"][1]["rotation"] = json!(q);
    // Without inverse bind matrices the importer needs every joint's rest transform.
    doc["skins"][0]
        .as_object_mut()
        .unwrap()
        .remove("inverseBindMatrices");
    let path = dir.join("rotation.glb");
    std::fs::write(&path, glb(&serde_json::to_vec(&doc).unwrap(), &bin)).unwrap();
    path
}

/// Every name a rig JSON is imported with survives a BVH round trip onto the imported
/// rig, in any joint and beside names it could clash with; a name that is refused is
/// refused naming the file.
#[test]
fn every_imported_name_comes_back_through_bvh() {
    let dir = tempfile::tempdir().unwrap();
    let rig = dir.path().join("names.json");
    let bvh_path = dir.path().join("names.bvh");
    let hostile = [
        " ",
        "   ",
        "a b",
        "a_b",
        "a  b",
        "a_b_2",
        "\u{a0}",
        "\u{2028}",
        "\u{3000}x",
        "{",
        "}",
        "ROOT",
        "JOINT",
        "End",
        "OFFSET",
        "MOTION",
        "Frames:",
        "_",
        "__",
        "ümlaut 骨",
        "🦴 bone",
        "a\nb",
        "a\rb",
        "\t",
        "\u{0}",
        "\u{85}",
    ];
    let m = small_motion(3);
    let mut accepted = 0;
    for (i, &name) in hostile.iter().enumerate() {
        // The name in joint i % 4, the others the neighbouring hostile names.
        let names: [&str; 4] =
            std::array::from_fn(|k| hostile[(i + k + 4 - i % 4) % hostile.len()]);
        if names.iter().collect::<std::collections::HashSet<_>>().len() < 4 {
            continue;
        }
        let mut doc = four_joints().to_json();
        for (k, n) in names.iter().enumerate() {
            doc["joints"][k]["name"] = json!(n);
        }
        std::fs::write(&rig, serde_json::to_vec(&doc).unwrap()).unwrap();
        let sk = match import_rig(&rig) {
            Ok(sk) => sk,
            Err(e) => {
                let e = e.to_string();
                has(&e, &["names.json", "control character"]);
                assert!(names.iter().any(|n| n.chars().any(char::is_control)), "{e}");
                continue;
            }
        };
        accepted += 1;
        bvh::write(&sk, &m, 8.0, &bvh_path).unwrap();
        let back = import_motion(&bvh_path, &sk, 8.0).unwrap_or_else(|e| {
            panic!(
                "{names:?}: {e}\n{}",
                std::fs::read_to_string(&bvh_path).unwrap()
            )
        });
        same_motion(&back, &m);
    }
    assert!(accepted > 10, "{accepted}");
}

/// A rig JSON of the wrong shape names the joint (`joints[1]`), not only the field.
#[test]
fn rig_json_errors_name_the_joint() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.json");
    let error = |doc: Value| {
        std::fs::write(&path, serde_json::to_vec(&doc).unwrap()).unwrap();
        import_rig(&path).unwrap_err().to_string()
    };
    let mut doc = four_joints().to_json();
    doc["joints"][1]["name"] = json!(6);
    has(
        &error(doc),
        &[
            "bad.json",
            "not a rig JSON: joints[1]: invalid type: integer `6`, expected a string",
        ],
    );
    let mut doc = four_joints().to_json();
    doc["joints"][2]["position"] = json!([0, 1]);
    has(&error(doc), &["joints[2]: invalid length 2"]);
    has(
        &error(json!({"joints": "many"})),
        &["\"joints\" is a string, not a list"],
    );
    has(
        &error(json!([1, 2])),
        &["expected an object with a \"joints\" list"],
    );
}
