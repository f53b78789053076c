//! Zero123++ against the official pipeline's float64 run on a tiny random-weight model
//! (`testdata/zero123pp`, written by `tools/make_zero123pp_fixture.py`): every traced
//! intermediate, with the reference's recorded noise; and bad folders.
#![cfg(feature = "zero123")]

mod common;
use common::{copy_dir, rewritten, testdata, worst, write_fp16, write_torch_pickle, Part};

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use skelgs_prior::zero123::{Device, Tensor};
use skelgs_prior::zero123pp::{verify::verify, Zero123pp};

/// The weight files of a Zero123++ folder (transformers names its files `model`).
const PARTS: [Part; 4] = [
    (
        "model/unet",
        "diffusion_pytorch_model",
        "diffusion_pytorch_model.bin",
    ),
    (
        "model/vae",
        "diffusion_pytorch_model",
        "diffusion_pytorch_model.bin",
    ),
    ("model/text_encoder", "model", "pytorch_model.bin"),
    ("model/vision_encoder", "model", "pytorch_model.bin"),
];

fn fixture() -> PathBuf {
    testdata("zero123pp")
}

/// The token ids are exact.
const EXACT: [&str; 1] = ["token_ids"];

#[test]
fn every_intermediate_matches_the_official_pipeline() {
    let checks = verify(&fixture(), &Device::Cpu).unwrap();
    for c in &checks {
        eprintln!(
            "{:<72} rel {:.2e} (tolerance {:.0e})",
            c.name, c.rel, c.tolerance
        );
    }
    let failed: Vec<_> = checks.iter().filter(|c| !c.passed()).collect();
    assert!(failed.is_empty(), "{failed:?}");
    assert!(checks.len() >= 20, "{} checks", checks.len());
}

/// Every part as a `.bin` pickle, the text encoder with transformers 4's `text_model.`
/// names (as the published folders hold it): the same outputs within the tolerances.
#[test]
fn pickled_weights_with_published_names_give_the_same_outputs() {
    let tmp = rewritten(&fixture(), &PARTS, |tensors, dir, _, pickle| {
        let tensors: HashMap<String, Tensor> = if dir.ends_with("text_encoder") {
            tensors
                .into_iter()
                .map(|(k, t)| (format!("text_model.{k}"), t))
                .collect()
        } else {
            tensors
        };
        write_torch_pickle(&dir.join(pickle), &tensors)
    });
    let checks = verify(tmp.path(), &Device::Cpu).unwrap();
    let (rel, name) = worst(&checks, &EXACT);
    eprintln!(".bin weights: worst rel {rel:.2e} ({name})");
    assert!(
        checks.iter().all(|c| c.passed()),
        "worst {rel:.2e} ({name})"
    );
}

/// Every part only as its fp16 variant: loaded and run in f32, within a few f16
/// roundings of the reference.
#[test]
fn fp16_variant_files_load() {
    let tmp = rewritten(&fixture(), &PARTS, |tensors, dir, stem, _| {
        write_fp16(tensors, dir, stem)
    });
    let (rel, name) = worst(&verify(tmp.path(), &Device::Cpu).unwrap(), &EXACT);
    eprintln!("fp16 weights, f32 compute: worst rel {rel:.2e} ({name})");
    assert!(rel < 2e-2, "worst rel {rel:.2e} ({name})");
}

/// Broken folders give errors that name the file and the problem.
#[test]
fn bad_folders_are_named() {
    let broken = |edit: &dyn Fn(&Path)| -> String {
        let tmp = tempfile::tempdir().unwrap();
        copy_dir(&fixture().join("model"), tmp.path());
        edit(tmp.path());
        match Zero123pp::load(tmp.path(), &Device::Cpu) {
            Ok(_) => panic!("a broken folder loaded"),
            Err(e) => e.to_string(),
        }
    };
    fn edit_json<'a>(file: &'a str, f: &'a dyn Fn(&mut serde_json::Value)) -> impl Fn(&Path) + 'a {
        move |dir: &Path| {
            let path = dir.join(file);
            let mut v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
            f(&mut v);
            std::fs::write(&path, v.to_string()).unwrap();
        }
    }
    let e = broken(&|d: &Path| std::fs::remove_dir_all(d.join("vision_encoder")).unwrap());
    assert!(e.contains("has no vision_encoder/ folder"), "{e}");
    let e = broken(&edit_json("model_index.json", &|v| {
        v.as_object_mut().unwrap().remove("ramping_coefficients");
    }));
    assert!(
        e.contains("model_index.json") && e.contains("ramping_coefficients"),
        "{e}"
    );
    let e = broken(&edit_json("model_index.json", &|v| {
        v["ramping_coefficients"] = serde_json::json!([0.5, 0.5]);
    }));
    assert!(e.contains("2 ramping_coefficients for 8 tokens"), "{e}");
    let e = broken(&edit_json("scheduler/scheduler_config.json", &|v| {
        v["prediction_type"] = "sample".into();
    }));
    assert!(
        e.contains("scheduler_config.json") && e.contains("\"sample\""),
        "{e}"
    );
    let e = broken(&edit_json("tokenizer/special_tokens_map.json", &|v| {
        v["pad_token"] = "<pad>".into();
    }));
    assert!(e.contains("\"<pad>\" has no id"), "{e}");
    let e = broken(&edit_json("unet/config.json", &|v| {
        v["cross_attention_dim"] = 48.into();
    }));
    assert!(e.contains("cross_attention_dim 48 differs"), "{e}");
    let e = broken(&edit_json("unet/config.json", &|v| {
        v["class_embed_type"] = "timestep".into();
    }));
    assert!(e.contains("class_embed_type is \"timestep\""), "{e}");
    let e = broken(&|d: &Path| {
        std::fs::write(d.join("unet/diffusion_pytorch_model.safetensors"), b"junk").unwrap()
    });
    assert!(e.contains("diffusion_pytorch_model.safetensors"), "{e}");
}
