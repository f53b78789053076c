//! Atomic file output: write to a temporary file beside the target, then rename, so a
//! crash or a full disk never leaves a half-written file under the final name.

use std::fs;
use std::io::Write;
use std::path::Path;

use crate::error::{CoreError, Result};

/// Writes `bytes` to `path` atomically (temporary file in the same folder + rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let file_name = path
        .file_name()
        .ok_or_else(|| CoreError::io(path, std::io::Error::other("path has no file name")))?;
    let tmp = dir.join(format!(
        ".{}.{}.tmp",
        file_name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| {
        let mut file = fs::File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = fs::remove_file(&tmp);
        return Err(CoreError::io(path, e));
    }
    Ok(())
}

/// Reads a whole file, naming it in the error.
pub fn read_file(path: &Path) -> Result<Vec<u8>> {
    fs::read(path).map_err(|e| CoreError::io(path, e))
}

/// Reads a whole file of at most `max` bytes; a larger file is refused before it is read,
/// naming the limit.
pub fn read_file_limited(path: &Path, max: u64) -> Result<Vec<u8>> {
    use std::io::Read;
    let file = fs::File::open(path).map_err(|e| CoreError::io(path, e))?;
    let len = file.metadata().map_err(|e| CoreError::io(path, e))?.len();
    let too_large = |len: u64| {
        CoreError::io(
            path,
            std::io::Error::other(format!(
                "the file has {len} bytes, more than the limit of {max} bytes (skelgs_core::limits)"
            )),
        )
    };
    if len > max {
        return Err(too_large(len));
    }
    let mut bytes = Vec::with_capacity(len as usize);
    file.take(max + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| CoreError::io(path, e))?;
    if bytes.len() as u64 > max {
        return Err(too_large(bytes.len() as u64));
    }
    Ok(bytes)
}

/// The file a manifest names by `name`, inside `dir`: a relative path of plain
/// components (no root, no `..`, nothing empty) that, where it exists, resolves inside
/// `dir` after symbolic links are followed. Manifests are input: a name that points
/// elsewhere would make a reader read, or a writer overwrite, a file outside the folder.
/// The error says what is wrong with the name, for the caller to attach to its key.
pub fn file_inside(dir: &Path, name: &str) -> std::result::Result<std::path::PathBuf, String> {
    use std::path::Component;
    let rel = Path::new(name);
    if name.is_empty() {
        return Err("is empty".into());
    }
    if let Some(c) = rel
        .components()
        .find(|c| !matches!(c, Component::Normal(_)))
    {
        return Err(match c {
            Component::ParentDir => format!("\"{name}\" leaves the folder (\"..\")"),
            Component::RootDir | Component::Prefix(_) => {
                format!("\"{name}\" is an absolute path, not a name inside the folder")
            }
            _ => format!("\"{name}\" is not a plain file name"),
        });
    }
    let path = dir.join(rel);
    // Only a path that exists can escape through a link; a missing one is the
    // reader's "missing file" to report.
    if fs::symlink_metadata(&path).is_ok() {
        let (Ok(inside), Ok(folder)) = (fs::canonicalize(&path), fs::canonicalize(dir)) else {
            return Err(format!("\"{name}\" is a link that does not resolve"));
        };
        if !inside.starts_with(&folder) {
            return Err(format!(
                "\"{name}\" is a link to {}, outside the folder",
                inside.display()
            ));
        }
    }
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::file_inside;

    #[test]
    fn a_manifest_name_must_stay_inside_its_folder() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("asset");
        std::fs::create_dir(&dir).unwrap();
        std::fs::write(dir.join("rig.safetensors"), b"x").unwrap();
        std::fs::write(tmp.path().join("victim"), b"x").unwrap();
        assert_eq!(
            file_inside(&dir, "rig.safetensors").unwrap(),
            dir.join("rig.safetensors")
        );
        // Absent files are the reader's to report.
        assert!(file_inside(&dir, "sub/new.ply").is_ok());
        for (name, why) in [
            ("", "empty"),
            ("../victim", "leaves the folder"),
            ("a/../../victim", "leaves the folder"),
            ("/etc/passwd", "absolute"),
            ("./rig.safetensors", "plain file name"),
        ] {
            let err = file_inside(&dir, name).unwrap_err();
            assert!(err.contains(why), "{name}: {err}");
        }
        #[cfg(unix)]
        {
            std::os::unix::fs::symlink(tmp.path().join("victim"), dir.join("link")).unwrap();
            let err = file_inside(&dir, "link").unwrap_err();
            assert!(err.contains("outside the folder"), "{err}");
            std::os::unix::fs::symlink("rig.safetensors", dir.join("inner")).unwrap();
            assert!(file_inside(&dir, "inner").is_ok());
            std::os::unix::fs::symlink("nowhere", dir.join("dangling")).unwrap();
            assert!(file_inside(&dir, "dangling")
                .unwrap_err()
                .contains("does not resolve"));
        }
    }
}
