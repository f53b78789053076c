//! What the zero123 tests share.

use std::path::{Path, PathBuf};

use skelgs_prior::zero123::verify::Check;

/// A zero123 fixture folder of the repository's `testdata/zero123/`; panics, naming the
/// path, when it is missing.
pub fn fixture(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .nth(2)
        .expect("crates/<name> is two levels below the repository root")
        .join("testdata/zero123")
        .join(name);
    assert!(
        dir.is_dir(),
        "the zero123 test fixture {} is missing (it is part of the repository)",
        dir.display()
    );
    dir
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
