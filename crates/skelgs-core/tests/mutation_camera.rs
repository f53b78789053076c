//! Mutation test of the camera JSON reader (`Camera::load`): a valid file written by
//! `Camera::save`, then truncated, byte-flipped, every number set to NaN/±inf/0/−1/1e30
//! and friends, sizes and focal lengths out of range, keys dropped, duplicated and
//! added. No case may panic, allocate above the bound, or be accepted when it must be
//! refused; every error names the file.

mod common;

use common::{Case, Verdict};
use serde_json::{json, Value};
use skelgs_core::{Camera, Orbit};

const NAME: &str = "mutated_camera.json";

fn base_text() -> String {
    let cam = Camera::orbit(
        Orbit {
            azimuth_deg: 30.0,
            elevation_deg: 10.0,
            radius: 2.0,
        },
        64,
        48,
        49.1,
    );
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("c.json");
    cam.save(&path).unwrap();
    std::fs::read_to_string(&path).unwrap()
}

fn cases() -> Vec<Case<Vec<u8>>> {
    let text = base_text();
    let value: Value = serde_json::from_str(&text).unwrap();
    let mut cases = Vec::new();
    cases.push(Case::new("as written", text.clone().into_bytes(), false));
    let body_len = text.trim_end().len();
    for (cut, b) in common::truncations(text.as_bytes(), 3) {
        cases.push(Case::new(format!("truncated at {cut}"), b, cut < body_len));
    }
    for (label, b) in common::flips(text.as_bytes(), 3) {
        cases.push(Case::new(label, b, false));
    }
    for (k, (s, e)) in common::json_number_spans(&text).into_iter().enumerate() {
        for special in common::JSON_NUMBER_SPECIALS {
            let mutated = format!("{}{special}{}", &text[..s], &text[e..]);
            let must = matches!(special, "NaN" | "Infinity" | "-Infinity" | "1e400" | "null");
            cases.push(Case::new(
                format!("number {k} ({}) = {special}", &text[s..e]),
                mutated.into_bytes(),
                must,
            ));
        }
    }
    // Out-of-range sizes and intrinsics.
    let set = |pairs: &[(&str, Value)]| {
        let mut v = value.clone();
        for (k, x) in pairs {
            v[*k] = x.clone();
        }
        serde_json::to_vec_pretty(&v).unwrap()
    };
    for (label, pairs, must) in [
        (
            "20000x20000",
            vec![
                ("width", json!(20000)),
                ("height", json!(20000)),
                ("cx", json!(10000)),
                ("cy", json!(10000)),
            ],
            true,
        ),
        (
            "32768x32768",
            vec![("width", json!(32768)), ("height", json!(32768))],
            true,
        ),
        (
            "65536x1",
            vec![("width", json!(65536)), ("height", json!(1))],
            true,
        ),
        (
            "1x1",
            vec![
                ("width", json!(1)),
                ("height", json!(1)),
                ("cx", json!(0.5)),
                ("cy", json!(0.5)),
                ("fx", json!(1.0)),
                ("fy", json!(1.0)),
            ],
            false,
        ),
        ("0x48", vec![("width", json!(0))], true),
        ("width -64", vec![("width", json!(-64))], true),
        ("width 64.5", vec![("width", json!(64.5))], true),
        ("width as string", vec![("width", json!("64"))], true),
        ("fx 1e-30", vec![("fx", json!(1e-30))], true),
        ("fy 1e-30", vec![("fy", json!(1e-30))], true),
        ("fx 1e30", vec![("fx", json!(1e30))], true),
        ("fx 1e-3", vec![("fx", json!(1e-3))], true),
        ("fx 0", vec![("fx", json!(0.0))], true),
        ("fx -55", vec![("fx", json!(-55.0))], true),
        ("cx 1e30", vec![("cx", json!(1e30))], true),
        ("cy -1e30", vec![("cy", json!(-1e30))], true),
        ("cx 1e39 (inf as f32)", vec![("cx", json!(1e39))], true),
        (
            "orbit radius 1e39",
            vec![(
                "orbit",
                json!({"azimuth_deg": 0, "elevation_deg": 0, "radius": 1e39}),
            )],
            true,
        ),
        ("orbit null", vec![("orbit", Value::Null)], false),
        (
            "world_to_camera 3 rows",
            vec![(
                "world_to_camera",
                json!([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2]]),
            )],
            true,
        ),
        (
            "world_to_camera 5 rows",
            vec![(
                "world_to_camera",
                json!([
                    [1, 0, 0, 0],
                    [0, 1, 0, 0],
                    [0, 0, 1, 2],
                    [0, 0, 0, 1],
                    [0, 0, 0, 1]
                ]),
            )],
            true,
        ),
        (
            "world_to_camera row of 3",
            vec![(
                "world_to_camera",
                json!([[1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2], [0, 0, 0, 1]]),
            )],
            true,
        ),
        (
            "world_to_camera translation 1e30",
            vec![(
                "world_to_camera",
                json!([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 1e30], [0, 0, 0, 1]]),
            )],
            true,
        ),
        (
            "world_to_camera scaled",
            vec![(
                "world_to_camera",
                json!([
                    [1e-3, 0, 0, 0],
                    [0, 1e-3, 0, 0],
                    [0, 0, 1e-3, 2],
                    [0, 0, 0, 1]
                ]),
            )],
            true,
        ),
        (
            "world_to_camera zero",
            vec![(
                "world_to_camera",
                json!([[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 2], [0, 0, 0, 1]]),
            )],
            true,
        ),
    ] {
        cases.push(Case::new(label, set(&pairs), must));
    }
    // Keys: drop, duplicate (with another value first, and with the same value), add.
    for path in common::json_key_paths(&value) {
        let optional = path == ["orbit"];
        cases.push(Case::new(
            format!("drop {}", path.join(".")),
            serde_json::to_vec_pretty(&common::json_drop(&value, &path)).unwrap(),
            !optional,
        ));
        cases.push(Case::new(
            format!("duplicate {} (other value first)", path.join(".")),
            common::json_duplicate_text(&value, &path, "1e30").into_bytes(),
            true,
        ));
        cases.push(Case::new(
            format!("duplicate {} (same value)", path.join(".")),
            common::json_duplicate_text(&value, &path, "0").into_bytes(),
            true,
        ));
    }
    let mut extra = value.clone();
    extra["focal"] = json!(1.0);
    cases.push(Case::new(
        "unknown key",
        serde_json::to_vec(&extra).unwrap(),
        true,
    ));
    for top in [
        "[]",
        "null",
        "1",
        "\"camera\"",
        "{}",
        "",
        "{\"width\": 64",
        "\u{feff}{}",
    ] {
        cases.push(Case::new(
            format!("top level {top:?}"),
            top.as_bytes().to_vec(),
            true,
        ));
    }
    let mut deep = String::new();
    for _ in 0..100_000 {
        deep.push('[');
    }
    cases.push(Case::new("100000 nested arrays", deep.into_bytes(), true));
    cases
}

fn run(bytes: &Vec<u8>) -> Verdict {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(NAME);
    std::fs::write(&path, bytes).unwrap();
    match Camera::load(&path) {
        Ok(c) => Verdict::Accepted {
            valid: c.validate().is_ok(),
        },
        Err(e) => Verdict::Error(e.to_string()),
    }
}

#[test]
fn camera_reader_survives_mutations() {
    let _guard = common::serial();
    let cases = cases();
    let tally = common::run_cases(
        "camera JSON",
        "camera_reader_survives_mutations",
        NAME,
        &cases,
        &run,
    );
    assert!(tally.cases >= 300, "only {} cases", tally.cases);
    common::assert_clean(&tally);
}
