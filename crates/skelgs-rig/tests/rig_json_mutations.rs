//! The rig JSON reader (`Skeleton::load_json`, and `import_rig` on `.json`) under
//! deterministic mutations of a file written by `Skeleton::save_json`: truncations,
//! byte flips, every leaf set to odd numbers and other types, every key dropped and
//! duplicated, joints duplicated, and joints moved onto their parents. No panic, no
//! single allocation above `common::CASE_BOUND`, and either an error naming the file or
//! a usable skeleton.

mod common;

use common::*;
use serde_json::json;
use skelgs_rig::gltf_io::import_rig;

#[test]
fn rig_json_mutations() {
    let dir = tempfile::tempdir().unwrap();
    let sk = four_joints();
    let doc = sk.to_json();
    let text = serde_json::to_string_pretty(&doc).unwrap();
    let path = dir.path().join("case.json");
    sk.save_json(&path).unwrap();
    let back = import_rig(&path).unwrap();
    check_skeleton(&back).unwrap();
    assert_eq!(back.len(), sk.len());

    let mut cases: Vec<(String, Vec<u8>)> = Vec::new();
    for n in truncation_points(text.len(), 60) {
        cases.push((format!("truncated to {n}"), text.as_bytes()[..n].to_vec()));
    }
    let mut rng = Rng::new(99);
    for _ in 0..40 {
        let at = rng.below(text.len());
        let mut b = text.as_bytes().to_vec();
        b[at] ^= 0xff;
        cases.push((format!("byte {at} flipped"), b));
    }
    let values = [
        json!(0),
        json!(-1),
        json!(-2),
        json!(1),
        json!(3),
        json!(999),
        json!(2147483648u64),
        json!(1e30),
        json!(-1e30),
        json!(0.5),
        json!("NaN"),
        json!(null),
        json!(true),
        json!("hips"),
        json!(""),
        json!([]),
    ];
    for p in leaf_paths(&doc) {
        for v in &values {
            let mut d = doc.clone();
            *get_mut(&mut d, &p).unwrap() = v.clone();
            cases.push((
                format!("{} = {v}", path_text(&p)),
                serde_json::to_vec(&d).unwrap(),
            ));
        }
    }
    // Non-finite numbers are not JSON, but a hand-edited file may hold them.
    for token in ["NaN", "Infinity", "-Infinity", "1e999", "-1e999"] {
        let t = text
            .replacen("0.30000001192092896", token, 1)
            .replacen("0.3", token, 1);
        cases.push((format!("a position = {token}"), t.into_bytes()));
    }
    for p in key_paths(&doc) {
        cases.push((
            format!("{} dropped", path_text(&p)),
            serde_json::to_vec(&drop_key(&doc, &p)).unwrap(),
        ));
        let mut at = doc.clone();
        let second = get_mut(&mut at, &p).unwrap().clone();
        cases.push((
            format!("{} duplicated", path_text(&p)),
            duplicate_key_text(&doc, &p, &second).into_bytes(),
        ));
        let mut d = doc.clone();
        if let (Some(Step::Key(k)), Some(parent)) = (p.last(), get_mut(&mut d, &p[..p.len() - 1])) {
            if let Some(o) = parent.as_object_mut() {
                o.insert(format!("{k}_extra"), json!(1));
            }
        }
        cases.push((
            format!("{} with an unknown sibling key", path_text(&p)),
            serde_json::to_vec(&d).unwrap(),
        ));
    }
    let joints = doc["joints"].as_array().unwrap().clone();
    for j in 0..joints.len() {
        let mut d = doc.clone();
        d["joints"].as_array_mut().unwrap().push(joints[j].clone());
        cases.push((
            format!("joint {j} duplicated"),
            serde_json::to_vec(&d).unwrap(),
        ));
        let mut d = doc.clone();
        d["joints"].as_array_mut().unwrap().remove(j);
        cases.push((
            format!("joint {j} removed"),
            serde_json::to_vec(&d).unwrap(),
        ));
        if let Some(p) = joints[j]["parent"].as_u64() {
            let mut d = doc.clone();
            d["joints"][j]["position"] = joints[p as usize]["position"].clone();
            cases.push((
                format!("joint {j} on its parent"),
                serde_json::to_vec(&d).unwrap(),
            ));
        }
    }
    for v in [
        json!({}),
        json!([]),
        json!(null),
        json!({"joints": {}}),
        json!({"joints": []}),
        json!({"joints": [1, 2]}),
    ] {
        cases.push((format!("document {v}"), serde_json::to_vec(&v).unwrap()));
    }

    quiet_panics();
    let mut tally = Tally::new("rig JSON (import_rig .json)");
    for (label, bytes) in &cases {
        std::fs::write(&path, bytes).unwrap();
        tally.case(label, "case.json", || import_rig(&path), check_skeleton);
    }
    let _ = std::panic::take_hook();
    tally.finish();
}
