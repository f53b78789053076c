//! Writing an edited motion as a new asset, for `skelgs edit`, `skelgs import-motion`
//! and the studio: a copy of the asset with the new motion, made in a staging folder and
//! moved into place only when complete, so a failure leaves the output as it was.

use std::path::Path;

use skelgs_core::io;
use skelgs_rig::motion::Motion;

use crate::asset::{Asset, MotionInfo, MANIFEST};
use crate::pipeline::{check_dir, prepare_dir};
use crate::FitError;

fn io_error(path: &Path, what: &str) -> impl Fn(std::io::Error) -> FitError {
    let path = path.to_path_buf();
    let what = what.to_string();
    move |e| FitError::Asset {
        path: path.clone(),
        message: format!("{what}: {e}"),
    }
}

/// Whether two paths name the same existing folder.
pub fn same_folder(a: &Path, b: &Path) -> bool {
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}

/// Copies the asset's files into `to` (unless it is the same folder).
pub fn copy_asset(from: &Path, to: &Path) -> Result<(), FitError> {
    if same_folder(from, to) {
        return Ok(());
    }
    prepare_dir(to)?;
    for entry in std::fs::read_dir(from).map_err(io_error(from, "reading"))? {
        let entry = entry.map_err(io_error(from, "reading"))?;
        let path = entry.path();
        if entry
            .file_type()
            .map_err(io_error(&path, "reading"))?
            .is_file()
        {
            let bytes = std::fs::read(&path).map_err(io_error(&path, "reading"))?;
            io::write_atomic(&to.join(entry.file_name()), &bytes)?;
        }
    }
    Ok(())
}

/// Writes `motion` into the asset at `out` (a copy of `asset`), composing the source
/// times `times` (when retimed) with any earlier retime, and appending `edits` (each a
/// line of `skelgs edit` arguments, or what else made the motion) to the asset's list.
pub fn write_edited(
    asset: &Asset,
    out: &Path,
    motion: &Motion,
    edits: Vec<String>,
    times: Option<Vec<f32>>,
) -> Result<(), FitError> {
    check_dir(out)?;
    let name = out.file_name().ok_or_else(|| FitError::Asset {
        path: out.to_path_buf(),
        message: "not a folder name".into(),
    })?;
    let staging = out.with_file_name(format!(".{}.partial", name.to_string_lossy()));
    if staging.exists() {
        std::fs::remove_dir_all(&staging).map_err(io_error(&staging, "removing the stale"))?;
    }
    let made = write_edited_into(asset, &staging, motion, edits, times)
        .and_then(|()| publish(&staging, out));
    if made.is_err() {
        let _ = std::fs::remove_dir_all(&staging);
    }
    made
}

/// Moves the finished `staging` folder to `out`: renamed whole when `out` is absent,
/// else file by file (each move atomic) with `asset.json` last, so that until the
/// manifest lands the data files that moved do not match its digests and the check
/// refuses the folder; then `staging` is removed.
fn publish(staging: &Path, out: &Path) -> Result<(), FitError> {
    if !out.exists() {
        return std::fs::rename(staging, out).map_err(io_error(out, "moving the new asset in"));
    }
    let mut names = Vec::new();
    for entry in std::fs::read_dir(staging).map_err(io_error(staging, "reading"))? {
        names.push(entry.map_err(io_error(staging, "reading"))?.file_name());
    }
    // Sorted for a repeatable order, the manifest after every data file.
    names.sort_by_key(|n| (n == MANIFEST, n.clone()));
    for name in names {
        std::fs::rename(staging.join(&name), out.join(&name))
            .map_err(io_error(out, "moving a file in"))?;
    }
    std::fs::remove_dir(staging).map_err(io_error(staging, "removing"))
}

fn write_edited_into(
    asset: &Asset,
    out: &Path,
    motion: &Motion,
    edits: Vec<String>,
    times: Option<Vec<f32>>,
) -> Result<(), FitError> {
    copy_asset(&asset.dir, out)?;
    let mut edited = Asset::load(out)?;
    let m = &mut edited.manifest;
    let previous = m.motion.clone();
    let before = previous.as_ref().and_then(|p| p.source_time.clone());
    let source_time = match times {
        Some(t) => Some(skelgs_rig::edit::compose(before.as_deref(), &t)),
        None => before,
    };
    let mut all = previous.map(|p| p.edits).unwrap_or_default();
    all.extend(edits);
    m.motion = Some(MotionInfo {
        window: 0,
        source_frames: asset.manifest.source_frames(),
        source_time,
        edits: all,
    });
    m.frames = motion.frames;
    // An imported motion gives a rigged asset its rigid stage.
    if !m.stages.iter().any(|s| s == "rigid") {
        let at = m
            .stages
            .iter()
            .position(|s| s == "rig")
            .map_or(m.stages.len(), |i| i + 1);
        m.stages.insert(at, "rigid".into());
    }
    edited.write_motion(motion)?;
    edited.manifest.save(out)?;
    // What is written must pass the check every reader applies.
    Asset::open(out)?;
    Ok(())
}
