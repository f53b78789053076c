//! What the `skelgs` command's end-to-end tests share: running the binary, the
//! repository's test data, and the files a fit computes.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

pub fn skelgs() -> Command {
    Command::new(env!("CARGO_BIN_EXE_skelgs"))
}

pub fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).to_string()
}

pub fn run_err(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    assert!(!out.status.success(), "expected failure");
    String::from_utf8_lossy(&out.stderr).to_string()
}

/// Runs `cmd`: whether it succeeded, and its stdout and stderr together (the logs are
/// on stderr). A panic is never an answer.
pub fn output(cmd: &mut Command) -> (bool, String) {
    let out = cmd.output().unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(!text.contains("panicked"), "a panic: {text}");
    (out.status.success(), text)
}

/// The repository's `testdata/` folder.
pub fn testdata_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .nth(2)
        .expect("crates/<name> is two levels below the repository root")
        .join("testdata")
}

/// `testdata/<rel>` of the repository; panics, naming the path, when it is missing.
pub fn testdata(rel: &str) -> PathBuf {
    let path = testdata_dir().join(rel);
    assert!(
        path.exists(),
        "the test data {} is missing (it is part of the repository)",
        path.display()
    );
    path
}

/// The files a fit computes, by name, for comparing two assets (the manifest's times
/// differ from run to run and are left out).
pub fn computed_files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            let name = p.file_name().unwrap().to_string_lossy().to_string();
            name.ends_with(".ply")
                || (name.ends_with(".safetensors") && !name.starts_with("checkpoint_"))
        })
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().to_string(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect();
    files.sort();
    files
}
