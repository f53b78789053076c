//! What the zero123 tests share.

use std::path::{Path, PathBuf};

use skelgs_prior::zero123::verify::Check;

/// A zero123 fixture folder of `../shared` (or `$SKELGS_SHARED`), or `None`, saying so,
/// when it is absent.
pub fn fixture(name: &str) -> Option<PathBuf> {
    let shared = std::env::var("SKELGS_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|_| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared")));
    let dir = shared.join("fixtures/zero123").join(name);
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("skipping: {} is absent", dir.display());
        None
    }
}

/// A copy of folder `from` at `to`.
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), &target).unwrap();
        }
    }
}

/// The largest relative error of the checks that are not exact by construction (the
/// Pillow resize and ᾱ), and its output's name.
pub fn worst(checks: &[Check]) -> (f64, String) {
    checks
        .iter()
        .filter(|c| !c.name.contains("Pillow") && !c.name.contains("alphas"))
        .map(|c| (c.rel, c.name.clone()))
        .fold((0.0, String::new()), |a, b| if b.0 > a.0 { b } else { a })
}
