//! Mutation tests of the fit's own readers, with the core readers' harness (a counting
//! allocator, `catch_unwind`, a summary table): the configuration TOML
//! (`FitConfig::from_toml`) and the asset folder (`Asset::open`, then what every command
//! does with an opened asset: pose and offset the Gaussians at every frame, render them,
//! read the skeleton). No case may panic or allocate above the bound; a refused input
//! names its file; an accepted one must be usable.

#[path = "../../skelgs-core/tests/common/mod.rs"]
mod common;

use std::path::Path;

use common::{Case, Verdict};
use skelgs_core::Camera;
use skelgs_fit::asset::Asset;
use skelgs_fit::config::{FitConfig, Preset};
use skelgs_fit::pipeline::{Mode, Pipeline, Quiet};
use skelgs_render::Rasterizer;
use skelgs_synth::dataset::{synthesize, SynthOptions};
use skelgs_synth::subjects::Subject;

const TOML_NAME: &str = "mutated.toml";

fn config_cases() -> Vec<Case<String>> {
    let text = Preset::Quick.config().to_toml();
    let mut cases = vec![Case::new("as printed", text.clone(), false)];
    for (cut, b) in common::truncations(text.as_bytes(), 7) {
        let s = String::from_utf8_lossy(&b).to_string();
        cases.push(Case::new(format!("truncated at {cut}"), s, false));
    }
    for (label, b) in common::flips(text.as_bytes(), 5) {
        cases.push(Case::new(
            label,
            String::from_utf8_lossy(&b).to_string(),
            false,
        ));
    }
    // Every number of the file set to values that must be refused or are harmless.
    let spans = common::json_number_spans(&text);
    for &(a, b) in &spans {
        for v in [
            "nan",
            "inf",
            "-inf",
            "0",
            "-1",
            "1e30",
            "4000000000",
            "18446744073709551615",
        ] {
            let s = format!("{}{v}{}", &text[..a], &text[b..]);
            cases.push(Case::new(format!("{} = {v}", &text[a..b]), s, false));
        }
    }
    // Each line dropped and duplicated.
    let lines: Vec<&str> = text.lines().collect();
    for i in 0..lines.len() {
        let dropped: Vec<&str> = lines
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != i)
            .map(|(_, l)| *l)
            .collect();
        cases.push(Case::new(
            format!("line {i} dropped"),
            dropped.join("\n"),
            false,
        ));
        if lines[i].contains('=') {
            let mut dup = lines.clone();
            dup.insert(i, lines[i]);
            cases.push(Case::new(
                format!("line {i} duplicated"),
                dup.join("\n"),
                true,
            ));
        }
    }
    cases.push(Case::new(
        "unknown key",
        format!("{text}\n[static]\nstesp = 3\n"),
        true,
    ));
    cases
}

#[test]
fn config_reader_survives_mutations() {
    let _serial = common::serial();
    let cases = config_cases();
    let tally = common::run_cases(
        "config TOML",
        "config_reader_survives_mutations",
        TOML_NAME,
        &cases,
        &|text: &String| match FitConfig::from_toml(Preset::Quick, text, TOML_NAME) {
            Err(e) => Verdict::Error(e.to_string()),
            Ok(c) => Verdict::Accepted {
                valid: c.validate().is_ok(),
            },
        },
    );
    common::assert_clean(&tally);
}

/// A small full asset (static, rig, rigid, nonrigid), made once.
fn asset(dir: &Path) -> std::path::PathBuf {
    let data = dir.join("data");
    let ds = synthesize(
        &Subject::build("worm", 0).unwrap(),
        &SynthOptions {
            frames: 3,
            size: 32,
            ..SynthOptions::default()
        },
        &data,
        &|| {},
    )
    .unwrap();
    let mut config = Preset::Quick.config();
    config.static_stage.steps = 20;
    config.static_stage.num_points = 200;
    config.rig.resolution = 32;
    config.rigid.steps = Some(4);
    config.nonrigid.steps = 4;
    config.nonrigid.resolution = 4;
    let out = dir.join("asset");
    Pipeline::new(&data, &ds, &out, &config, Mode::Full, None, false)
        .unwrap()
        .run(&[], &mut Quiet)
        .unwrap();
    out
}

/// What a command does with an opened asset: every frame posed and offset, rendered.
fn use_asset(asset: &Asset) -> Result<(), String> {
    let animator = asset.animator().map_err(|e| e.to_string())?;
    let skeleton = asset.skeleton().map_err(|e| e.to_string())?;
    let camera = Camera::orbit(
        skelgs_core::Orbit {
            azimuth_deg: 30.0,
            elevation_deg: 10.0,
            radius: 2.0,
        },
        24,
        24,
        50.0,
    );
    let mut r = Rasterizer::new();
    for frame in asset.frames().map_err(|e| e.to_string())? {
        let g = animator.gaussians_at(frame);
        r.forward(&g, &camera, glam::Vec3::ONE);
        if let Some(s) = &skeleton {
            let _ = animator.joints_at(s, frame);
        }
    }
    Ok(())
}

#[test]
fn asset_reader_survives_mutations() {
    let _serial = common::serial();
    let tmp = tempfile::tempdir().unwrap();
    let good = asset(tmp.path());
    let files = [
        "asset.json",
        "rig.safetensors",
        "deform.safetensors",
        "canonical_nonrigid.ply",
    ];
    // Each case is one file of the asset replaced by a mutated version.
    let mut cases: Vec<Case<(String, Vec<u8>)>> = Vec::new();
    for file in files {
        let bytes = std::fs::read(good.join(file)).unwrap();
        cases.push(Case::new(
            format!("{file} as written"),
            (file.to_string(), bytes.clone()),
            false,
        ));
        let step = (bytes.len() / 40).max(1);
        for (cut, b) in common::truncations(&bytes, step) {
            cases.push(Case::new(
                format!("{file} truncated at {cut}"),
                (file.to_string(), b),
                true,
            ));
        }
        for (label, b) in common::flips(&bytes, step) {
            cases.push(Case::new(
                format!("{file} {label}"),
                (file.to_string(), b),
                false,
            ));
        }
    }
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(good.join("asset.json")).unwrap()).unwrap();
    let text = serde_json::to_string_pretty(&manifest).unwrap();
    for (a, b) in common::json_number_spans(&text).into_iter().step_by(3) {
        for v in ["-1", "0", "999", "1e30", "4000000000"] {
            let s = format!("{}{v}{}", &text[..a], &text[b..]);
            cases.push(Case::new(
                format!("asset.json {} = {v}", &text[a..b]),
                ("asset.json".to_string(), s.into_bytes()),
                false,
            ));
        }
    }
    for path in common::json_key_paths(&manifest).into_iter().step_by(2) {
        let dropped = common::json_drop(&manifest, &path);
        cases.push(Case::new(
            format!("asset.json without {}", path.join(".")),
            (
                "asset.json".to_string(),
                serde_json::to_vec(&dropped).unwrap(),
            ),
            false,
        ));
    }
    // Every file name the manifest holds, pointed outside the folder: refused, never
    // read nor written.
    for key in [
        &["skinning", "file"][..],
        &["deformation", "file"],
        &["rig", "surface"],
        &["canonical"],
    ] {
        for name in [
            "/etc/passwd",
            "../rig.safetensors",
            "sub/../../rig.safetensors",
            "",
            "./rig.safetensors",
        ] {
            let mut m = manifest.clone();
            let mut at = &mut m;
            for k in key {
                at = &mut at[*k];
            }
            *at = serde_json::json!(name);
            cases.push(Case::new(
                format!("asset.json {} = {name:?}", key.join(".")),
                ("asset.json".to_string(), serde_json::to_vec(&m).unwrap()),
                true,
            ));
        }
    }
    {
        let mut m = manifest.clone();
        m["digests"]["../victim"] = serde_json::json!("sha256:00");
        cases.push(Case::new(
            "asset.json digests of ../victim",
            ("asset.json".to_string(), serde_json::to_vec(&m).unwrap()),
            true,
        ));
    }
    for stages in [
        serde_json::json!(["static", "rigid"]),
        serde_json::json!(["rig", "static"]),
        serde_json::json!(["static", "rig", "rigid", "nonrigid", "wobble"]),
    ] {
        let mut m = manifest.clone();
        m["stages"] = stages.clone();
        cases.push(Case::new(
            format!("stages {stages}"),
            ("asset.json".to_string(), serde_json::to_vec(&m).unwrap()),
            true,
        ));
    }

    let work = tmp.path().join("work");
    let tally = common::run_cases(
        "asset folder",
        "asset_reader_survives_mutations",
        "work",
        &cases,
        &|(file, bytes): &(String, Vec<u8>)| {
            let _ = std::fs::remove_dir_all(&work);
            std::fs::create_dir_all(&work).unwrap();
            for entry in std::fs::read_dir(&good).unwrap() {
                let p = entry.unwrap().path();
                std::fs::copy(&p, work.join(p.file_name().unwrap())).unwrap();
            }
            std::fs::write(work.join(file), bytes).unwrap();
            match Asset::open(&work) {
                Err(e) => Verdict::Error(e.to_string()),
                Ok(asset) => Verdict::Accepted {
                    valid: use_asset(&asset).is_ok(),
                },
            }
        },
    );
    common::assert_clean(&tally);
}
