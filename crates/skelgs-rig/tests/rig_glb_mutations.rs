//! The rig GLB reader (`gltf_io::import_rig` on `.glb`) under deterministic mutations of
//! valid files (the crate's own skeleton GLB and full export, and the repository's
//! `testdata/assets/RiggedSimple.glb`): no panic, no single allocation above
//! `common::CASE_BOUND`, and either an error naming the file or a usable skeleton.

mod common;

use common::*;
use skelgs_rig::gltf_export::{to_glb, Export};
use skelgs_rig::gltf_io::{import_rig, write_skeleton_glb};

#[test]
fn rig_glb_mutations() {
    let dir = tempfile::tempdir().unwrap();
    let sk = four_joints();
    let m = small_motion(4);
    let skeleton_glb = dir.path().join("skeleton.glb");
    write_skeleton_glb(&sk, &skeleton_glb).unwrap();
    let export = to_glb(&Export {
        skeleton: &sk,
        motion: Some((&m, 8.0)),
        mesh: None,
        gaussians: None,
    })
    .unwrap();
    let mut sources = vec![
        ("skeleton.glb", std::fs::read(&skeleton_glb).unwrap(), 200),
        ("export.glb", export, 120),
    ];
    let simple = testdata("assets/RiggedSimple.glb");
    if simple.exists() {
        sources.push(("RiggedSimple.glb", std::fs::read(&simple).unwrap(), 60));
    }
    quiet_panics();
    let mut tally = Tally::new("rig GLB (import_rig)");
    let path = dir.path().join("case.glb");
    for (name, bytes, leaves) in sources {
        // The unmutated file reads.
        std::fs::write(&path, &bytes).unwrap();
        check_skeleton(&import_rig(&path).unwrap()).unwrap();
        for (label, mutated) in glb_mutations(name, &bytes, leaves) {
            std::fs::write(&path, &mutated).unwrap();
            tally.case(&label, "case.glb", || import_rig(&path), check_skeleton);
        }
    }
    let _ = std::panic::take_hook();
    tally.finish();
}
