//! End-to-end tests of the rig and motion files of issue 48: a rig whose joint names
//! hold spaces goes through fit, check, BVH and GLB export and back through
//! `import-motion`; a name with a newline is refused at import; a BVH joint without
//! `OFFSET` is refused; GLBs with a chunk of unknown type or non-object `extras` are read.

mod common;

use std::path::{Path, PathBuf};

use common::{run_err, run_ok, skelgs};
use serde_json::{json, Value};

fn has(e: &str, parts: &[&str]) {
    for p in parts {
        assert!(e.contains(p), "expected \"{p}\" in: {e}");
    }
}

/// A 3-frame synth worm and its static asset: (dataset, asset).
fn static_worm(tmp: &Path) -> (PathBuf, PathBuf) {
    let data = tmp.join("worm");
    run_ok(
        skelgs()
            .args(["synth", "worm", "--frames", "3", "--size", "40", "--out"])
            .arg(&data),
    );
    let asset = tmp.join("asset");
    run_ok(
        skelgs()
            .arg("fit")
            .arg(&data)
            .args(["--preset", "quick", "--mode", "rigid", "--stages", "static"])
            .arg("--out")
            .arg(&asset),
    );
    (data, asset)
}

/// The worm's true joints as a rig JSON under `names`.
fn rig_json(data: &Path, names: &[&str], out: &Path) {
    let truth: Value =
        serde_json::from_slice(&std::fs::read(data.join("ground_truth.json")).unwrap()).unwrap();
    let joints = &truth["joints"];
    let list: Vec<Value> = names
        .iter()
        .enumerate()
        .map(|(j, name)| {
            json!({"name": name, "parent": joints["parents"][j], "position": joints["rest_positions"][j]})
        })
        .collect();
    std::fs::write(out, serde_json::to_vec(&json!({ "joints": list })).unwrap()).unwrap();
}

/// The rigged, fitted asset of `names` (five joints) in `tmp/name`.
fn fitted_with(tmp: &Path, names: &[&str], name: &str) -> (PathBuf, PathBuf) {
    let (data, fitted) = static_worm(tmp);
    let asset = tmp.join(name);
    std::fs::rename(&fitted, &asset).unwrap();
    let rig = tmp.join("rig.json");
    rig_json(&data, names, &rig);
    run_ok(skelgs().arg("rig").arg(&asset).arg("--import").arg(&rig));
    run_ok(
        skelgs()
            .arg("fit")
            .arg(&data)
            .args(["--preset", "quick", "--mode", "rigid", "--stages", "rigid"])
            .arg("--out")
            .arg(&asset),
    );
    run_ok(skelgs().args(["asset", "check"]).arg(&asset));
    (data, asset)
}

fn poses(asset: &Path) -> Vec<f32> {
    let bytes = std::fs::read(asset.join("rig.safetensors")).unwrap();
    let t = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    t.tensor("poses")
        .unwrap()
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

/// Rotations equal up to sign per quaternion.
fn same_poses(a: &[f32], b: &[f32]) {
    assert_eq!(a.len(), b.len());
    for (i, (p, q)) in a.chunks_exact(4).zip(b.chunks_exact(4)).enumerate() {
        let dot: f32 = p.iter().zip(q).map(|(x, y)| x * y).sum();
        assert!(dot.abs() > 1.0 - 1e-5, "pose {i}: {p:?} vs {q:?}");
    }
}

#[test]
fn a_rig_with_spaces_in_its_names_goes_through_bvh_and_glb_and_back() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, asset) = fitted_with(
        tmp.path(),
        &["root", "Left Arm", "Left_Arm", "seg 3", "seg4"],
        "spaced",
    );
    let bvh = tmp.path().join("out.bvh");
    let glb = tmp.path().join("out.glb");
    run_ok(
        skelgs()
            .arg("export")
            .arg(&asset)
            .arg("--bvh")
            .arg(&bvh)
            .arg("--glb")
            .arg(&glb),
    );
    let text = std::fs::read_to_string(&bvh).unwrap();
    // `Left_Arm` keeps its name, so `Left Arm` takes the first free suffix.
    for line in ["JOINT Left_Arm_2\n", "JOINT Left_Arm\n", "JOINT seg_3\n"] {
        assert!(text.contains(line), "{line:?} in\n{text}");
    }
    for file in [&bvh, &glb] {
        let imported = tmp.path().join(format!(
            "imported_{}",
            file.extension().unwrap().to_string_lossy()
        ));
        run_ok(
            skelgs()
                .arg("import-motion")
                .arg(&asset)
                .arg(file)
                .arg("--out")
                .arg(&imported),
        );
        let check = run_ok(skelgs().args(["asset", "check"]).arg(&imported));
        has(&check, &["valid asset", "5 joints"]);
        same_poses(&poses(&imported), &poses(&asset));
    }
}

#[test]
fn a_joint_name_with_a_newline_is_refused_at_rig_import() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, asset) = static_worm(tmp.path());
    let rig = tmp.path().join("newline.json");
    rig_json(&data, &["root", "Left\nArm", "seg2", "seg3", "seg4"], &rig);
    let e = run_err(skelgs().arg("rig").arg(&asset).arg("--import").arg(&rig));
    has(
        &e,
        &[
            "newline.json",
            "joint 1 \"Left\\nArm\" has the control character U+000A in its name",
        ],
    );
}

/// The chunks of a GLB: (type, data).
fn chunks(bytes: &[u8]) -> Vec<([u8; 4], Vec<u8>)> {
    let mut out = Vec::new();
    let mut at = 12;
    while at < bytes.len() {
        let len = u32::from_le_bytes(bytes[at..at + 4].try_into().unwrap()) as usize;
        let kind: [u8; 4] = bytes[at + 4..at + 8].try_into().unwrap();
        out.push((kind, bytes[at + 8..at + 8 + len].to_vec()));
        at += 8 + len;
    }
    out
}

fn glb_of(chunks: &[([u8; 4], Vec<u8>)]) -> Vec<u8> {
    let mut body = Vec::new();
    for (kind, data) in chunks {
        let mut data = data.clone();
        let pad = if kind == b"JSON" { b' ' } else { 0 };
        while data.len() % 4 != 0 {
            data.push(pad);
        }
        body.extend_from_slice(&(data.len() as u32).to_le_bytes());
        body.extend_from_slice(kind);
        body.extend_from_slice(&data);
    }
    let mut out = b"glTF".to_vec();
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(12 + body.len() as u32).to_le_bytes());
    out.extend_from_slice(&body);
    out
}

#[test]
fn a_bvh_without_offset_is_refused_and_valid_glbs_are_read() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let names = [
        "segment_0",
        "segment_1",
        "segment_2",
        "segment_3",
        "segment_4",
    ];
    let (_, asset) = fitted_with(t, &names, "plain");
    let (bvh, glb) = (t.join("out.bvh"), t.join("out.glb"));
    run_ok(
        skelgs()
            .arg("export")
            .arg(&asset)
            .arg("--bvh")
            .arg(&bvh)
            .arg("--glb")
            .arg(&glb),
    );

    // Without segment_1's OFFSET (the second in the file) the joint would sit on its
    // parent.
    let text = std::fs::read_to_string(&bvh).unwrap();
    let mut offsets = 0;
    let cut: String = text
        .lines()
        .filter(|l| {
            offsets += l.trim_start().starts_with("OFFSET") as usize;
            !(l.trim_start().starts_with("OFFSET") && offsets == 2)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    let bad = t.join("no_offset.bvh");
    std::fs::write(&bad, cut).unwrap();
    let e = run_err(
        skelgs()
            .arg("import-motion")
            .arg(&asset)
            .arg(&bad)
            .arg("--out")
            .arg(t.join("never")),
    );
    has(
        &e,
        &["no_offset.bvh", "line 6: joint segment_1 has no OFFSET"],
    );
    assert!(!t.join("never").exists());

    // A chunk of unknown type between JSON and BIN, and extras that are not objects.
    let parts = chunks(&std::fs::read(&glb).unwrap());
    assert_eq!(parts.len(), 2);
    let mut doc: Value = serde_json::from_slice(&parts[0].1).unwrap();
    let with_chunk = glb_of(&[
        parts[0].clone(),
        (*b"XTRA", vec![1, 2, 3]),
        parts[1].clone(),
    ]);
    doc["extras"] = json!([1, 2, 3]);
    doc["nodes"][0]["extras"] = json!(6);
    let with_extras = glb_of(&[
        (*b"JSON", serde_json::to_vec(&doc).unwrap()),
        parts[1].clone(),
    ]);
    for (name, bytes) in [("chunk.glb", with_chunk), ("extras.glb", with_extras)] {
        let file = t.join(name);
        std::fs::write(&file, bytes).unwrap();
        let imported = t.join(format!("imported_{name}"));
        run_ok(
            skelgs()
                .arg("import-motion")
                .arg(&asset)
                .arg(&file)
                .arg("--out")
                .arg(&imported),
        );
        same_poses(&poses(&imported), &poses(&asset));
        run_ok(
            skelgs()
                .arg("rig")
                .arg(&imported)
                .arg("--import")
                .arg(&file),
        );
        run_ok(skelgs().args(["asset", "check"]).arg(&imported));
    }
}
