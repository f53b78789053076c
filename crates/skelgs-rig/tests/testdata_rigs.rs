//! The rigs of the test assets (`testdata/assets/`) import with the joints of their
//! datasets' ground truth (`testdata/{rigged_simple,cesium_man}/ground_truth.json`).

use std::path::{Path, PathBuf};

use glam::Vec3;
use skelgs_core::ground_truth::GroundTruth;
use skelgs_rig::gltf_io::import_rig;

/// `testdata/<rel>` of the repository; panics, naming the path, when it is missing.
fn testdata(rel: &str) -> PathBuf {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .nth(2)
        .expect("crates/<name> is two levels below the repository root")
        .join("testdata")
        .join(rel);
    assert!(
        path.exists(),
        "the test data {} is missing (it is part of the repository)",
        path.display()
    );
    path
}

#[test]
fn testdata_glb_rigs_match_their_ground_truth() {
    for (glb, dataset) in [
        ("RiggedSimple.glb", "rigged_simple"),
        ("CesiumMan.glb", "cesium_man"),
    ] {
        let rig = import_rig(&testdata(&format!("assets/{glb}"))).unwrap();
        let gt = GroundTruth::load(&testdata(&format!("{dataset}/ground_truth.json"))).unwrap();
        assert_eq!(rig.len(), gt.joints.names.len(), "{glb}");
        // The datasets are normalised in Blender's frame: ours = s (p − (cx, cz, −cy)).
        let n = &gt.extra["normalisation"];
        let s = n["scale"].as_f64().unwrap() as f32;
        let c: Vec<f32> = n["bbox_centre_blender_before_scale"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        let centre = Vec3::new(c[0], c[2], -c[1]);
        let mut worst = 0.0f32;
        for (j, name) in gt.joints.names.iter().enumerate() {
            let k = rig
                .names
                .iter()
                .position(|r| r == name)
                .unwrap_or_else(|| panic!("{glb}: no joint {name}"));
            let ours = s * (rig.positions[k] - centre);
            worst = worst.max((ours - Vec3::from(gt.joints.rest_positions[j])).length());
            let parent = gt.joints.parents[j];
            let rig_parent = rig.parents[k];
            if parent >= 0 {
                assert_eq!(
                    rig.names[rig_parent as usize], gt.joints.names[parent as usize],
                    "{glb}: parent of {name}"
                );
            }
        }
        eprintln!(
            "{glb}: {} joints, worst rest-position difference {worst:.2e} (normalised units)",
            rig.len()
        );
        assert!(worst < 1e-3, "{glb}: {worst}");
    }
}
