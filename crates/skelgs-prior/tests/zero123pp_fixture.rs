//! Zero123++ against the official pipeline's float64 run on a tiny random-weight model
//! (`testdata/zero123pp`, written by `tools/make_zero123pp_fixture.py`): every traced
//! intermediate, with the reference's recorded noise; and bad folders.
#![cfg(feature = "zero123")]

use std::path::{Path, PathBuf};

use skelgs_prior::zero123::Device;
use skelgs_prior::zero123pp::{verify::verify, Zero123pp};

fn fixture() -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../testdata/zero123pp");
    assert!(
        dir.is_dir(),
        "the Zero123++ fixture {} is missing (it is part of the repository)",
        dir.display()
    );
    dir
}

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
