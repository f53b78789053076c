//! The motion GLB reader (`motion_import::import_motion` on `.glb`) under deterministic
//! mutations of valid files (the crate's own export with an animation, and the
//! repository's animated `testdata/assets/CesiumMan.glb`): no panic, no single
//! allocation above `common::CASE_BOUND`, and either an error naming the file or a
//! usable motion.

mod common;

use common::*;
use skelgs_rig::gltf_export::{to_glb, Export};
use skelgs_rig::gltf_io::import_rig;
use skelgs_rig::motion_import::import_motion;

#[test]
fn motion_glb_mutations() {
    let dir = tempfile::tempdir().unwrap();
    let sk = four_joints();
    let m = small_motion(5);
    let export = to_glb(&Export {
        skeleton: &sk,
        motion: Some((&m, 8.0)),
        mesh: None,
        gaussians: None,
    })
    .unwrap();
    let mut sources = vec![("export.glb", export, sk.clone(), 250)];
    let cesium = testdata("assets/CesiumMan.glb");
    if cesium.exists() {
        let rig = import_rig(&cesium).unwrap();
        sources.push(("CesiumMan.glb", std::fs::read(&cesium).unwrap(), rig, 50));
    }
    quiet_panics();
    let mut tally = Tally::new("motion GLB (import_motion)");
    let path = dir.path().join("case.glb");
    for (name, bytes, skeleton, leaves) in sources {
        std::fs::write(&path, &bytes).unwrap();
        check_motion(
            &import_motion(&path, &skeleton, 8.0).unwrap(),
            skeleton.len(),
        )
        .unwrap();
        for (label, mutated) in glb_mutations(name, &bytes, leaves) {
            std::fs::write(&path, &mutated).unwrap();
            tally.case(
                &label,
                "case.glb",
                || import_motion(&path, &skeleton, 8.0),
                |m| check_motion(m, skeleton.len()),
            );
        }
    }
    let _ = std::panic::take_hook();
    tally.finish();
}
