//! What the zero123 tests share.

use std::path::PathBuf;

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
