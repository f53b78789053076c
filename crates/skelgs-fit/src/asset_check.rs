//! `skelgs asset check`: everything an asset folder promises, verified, with every
//! problem named by file.

use std::path::Path;

use crate::asset::{Asset, StageId, MANIFEST};
use crate::FitError;

/// What a valid asset holds.
#[derive(Clone, Debug, PartialEq)]
pub struct Summary {
    pub gaussians: usize,
    pub joints: usize,
    pub frames: usize,
    pub stages: Vec<String>,
    pub field_parameters: usize,
}

/// The stages in pipeline order; an asset's stages are an ordered subset starting with
/// `static`, and each needs the ones before it (the field alone needs only `static`).
const ORDER: [&str; 4] = ["static", "rig", "rigid", "nonrigid"];

/// Checks the asset at `dir`: the manifest, the canonical PLY, the skeleton's tree, the
/// shapes, ranges and finiteness of every tensor, and that the stages agree with the
/// files. Returns the problems (empty when valid) and, when it could be read, a summary.
pub fn check(dir: &Path) -> (Vec<String>, Option<Summary>) {
    match Asset::load(dir) {
        Ok(asset) => {
            let (problems, summary) = check_loaded(&asset, &[]);
            (problems, Some(summary))
        }
        Err(e) => (vec![e.to_string()], None),
    }
}

impl Asset {
    /// Reads the asset at `dir` and checks it as [`check`] does; every command that
    /// reads an asset opens it this way, so none works on (or copies) a corrupt one.
    pub fn open(dir: &Path) -> Result<Asset, FitError> {
        let asset = Asset::load(dir)?;
        let (problems, _) = check_loaded(&asset, &[]);
        if problems.is_empty() {
            Ok(asset)
        } else {
            Err(invalid(dir, &problems))
        }
    }

    /// Opens the asset for `stage` to run on it again: checked as [`Asset::open`] does,
    /// except for the files that `stage` and the later stages write, which the run
    /// replaces (a command stopped while writing them leaves them unlike the manifest's
    /// record, and a rerun must be able to mend that). The manifest comes back as the
    /// stage before left it: for the rig stage, without a skeleton; for the rigid stage,
    /// with the rig's ([`Asset::back_to_rig_stage`]), whose weights it remakes rather
    /// than reads, since it rewrites `rig.safetensors` with its motion.
    pub fn open_to_redo(dir: &Path, stage: StageId) -> Result<Asset, FitError> {
        let mut asset = Asset::load(dir)?;
        let mut replaced: Vec<String> = StageId::ALL
            .into_iter()
            .filter(|s| *s >= stage)
            .flat_map(|s| s.files())
            .collect();
        match stage {
            StageId::Static => {}
            StageId::Rig => {
                asset.forget_later(StageId::Static);
            }
            StageId::Rigid => {
                asset.back_to_rig_stage();
                replaced.push(crate::asset::RIG_TENSORS.into());
            }
            StageId::Nonrigid => {}
        }
        asset
            .manifest
            .digests
            .retain(|name, _| !replaced.contains(name));
        let (problems, _) = check_loaded(&asset, &replaced);
        if problems.is_empty() {
            Ok(asset)
        } else {
            Err(invalid(dir, &problems))
        }
    }
}

fn invalid(dir: &Path, problems: &[String]) -> FitError {
    FitError::Asset {
        path: dir.to_path_buf(),
        message: format!(
            "is not a valid asset (see `skelgs asset check`):\n{}",
            problems.join("\n")
        ),
    }
}

/// The problems of a loaded asset and its summary; the files `replaced` (about to be
/// written anew) are not read.
fn check_loaded(asset: &Asset, replaced: &[String]) -> (Vec<String>, Summary) {
    let mut problems = Vec::new();
    let dir = asset.dir.as_path();
    let m = &asset.manifest;
    let manifest = dir.join(MANIFEST).display().to_string();
    let mut say = |what: String| problems.push(what);

    // Files the manifest does not describe: nothing read from them can be trusted.
    for (_, why) in asset.unrecorded_changes() {
        say(why);
    }

    // Stages: known, in order, each with what it needs.
    let mut last = None;
    for s in &m.stages {
        match ORDER.iter().position(|o| o == s) {
            None => say(format!("{manifest}: unknown stage \"{s}\"")),
            Some(i) => {
                if last.is_some_and(|l| i <= l) {
                    say(format!(
                        "{manifest}: stage \"{s}\" is out of order in {:?}",
                        m.stages
                    ));
                }
                last = Some(i);
            }
        }
    }
    let has = |s: &str| m.stages.iter().any(|x| x == s);
    if m.stages.first().map(String::as_str) != Some("static") {
        say(format!(
            "{manifest}: the stages {:?} do not start with \"static\"",
            m.stages
        ));
    }
    if has("rigid") && !has("rig") {
        say(format!("{manifest}: stage \"rigid\" without \"rig\""));
    }
    if m.frames == 0 {
        say(format!("{manifest}: frames is 0"));
    }
    if !(m.fps.is_finite() && m.fps > 0.0) {
        say(format!("{manifest}: fps {} is not positive", m.fps));
    }
    if m.canonical_frame >= m.frames.max(1)
        && m.motion.as_ref().is_none_or(|mi| mi.source_time.is_none())
    {
        say(format!(
            "{manifest}: canonical_frame {} is outside the clip's {} frames",
            m.canonical_frame, m.frames
        ));
    }
    if let Err(e) = asset.canonical.validate() {
        say(format!("{}: {e}", dir.join(&m.canonical).display()));
    }

    // The rig: a tree, weights in range and normalised, finite poses.
    let skeleton = match asset.skeleton() {
        Ok(s) => s,
        Err(e) => {
            say(e.to_string());
            None
        }
    };
    // A skeleton that could not be read is reported above, not again as missing.
    if has("rig") && (m.skeleton.is_none() || m.skinning.is_none()) {
        say(format!(
            "{manifest}: stage \"rig\" but no skeleton or skinning"
        ));
    }
    // Σ_k |w_k − w⁰_k| of two weight rows that each sum to 1 is at most 2.
    if let Some(r) = m.skinning.as_ref().and_then(|s| s.refined) {
        if !(0.0..=2.0).contains(&r) {
            say(format!(
                "{manifest}: skinning.refined {r} is outside 0..=2 (the mean change of weights that sum to 1)"
            ));
        }
    }
    // A missing file name is read as nothing, and reported below.
    let read = |file: Option<&String>| file.is_none_or(|f| !replaced.contains(f));
    let skin_file = m.skinning.as_ref().map(|s| &s.file);
    if let (Some(skeleton), Some(_), true) = (&skeleton, &m.skinning, read(skin_file)) {
        match asset.skin() {
            Err(e) => say(e.to_string()),
            Ok(Some(w)) => {
                let file = dir.join(&m.skinning.as_ref().expect("checked").file);
                let b = skeleton.len();
                for (i, row) in w.indices.chunks(w.k).enumerate() {
                    if let Some(j) = row.iter().find(|&&j| j as usize >= b) {
                        say(format!(
                            "{}: Gaussian {i} is skinned to joint {j}, but the skeleton has {b}",
                            file.display()
                        ));
                        break;
                    }
                }
                for (i, row) in w.weights.chunks(w.k).enumerate() {
                    let sum: f32 = row.iter().sum();
                    if row.iter().any(|&v| v < 0.0) || (sum - 1.0).abs() > 1e-3 {
                        say(format!(
                            "{}: the weights of Gaussian {i} {row:?} are not ≥ 0 with sum 1",
                            file.display()
                        ));
                        break;
                    }
                }
            }
            Ok(None) => {}
        }
    }
    if has("rigid") && read(skin_file) {
        match asset.motion() {
            Err(e) => say(e.to_string()),
            Ok(None) => say(format!("{manifest}: stage \"rigid\" but no motion")),
            Ok(Some(motion)) => {
                let limit = skelgs_core::limits::MAX_WORLD_COORDINATE;
                if let Some(i) = motion.root.iter().position(|v| v.abs() > limit) {
                    say(format!(
                        "{}: root_translation {} at frame {} is beyond ±{} (what import and edit accept)",
                        dir.join(crate::asset::RIG_TENSORS).display(),
                        motion.root[i],
                        i / 3,
                        skelgs_core::limit_text!(MAX_WORLD_COORDINATE)
                    ));
                }
                if let Some(f) = motion
                    .theta
                    .chunks(4)
                    .position(|q| q.iter().map(|v| v * v).sum::<f32>() < 1e-12)
                {
                    let b = motion.joints();
                    say(format!(
                        "{}: the rotation of joint {} at frame {} is zero",
                        dir.join(crate::asset::RIG_TENSORS).display(),
                        f % b,
                        f / b
                    ));
                }
            }
        }
    }
    if let Some(info) = &m.motion {
        if let Some(times) = &info.source_time {
            let source = m.source_frames();
            if times.len() != m.frames {
                say(format!(
                    "{manifest}: motion.source_time has {} entries for {} frames",
                    times.len(),
                    m.frames
                ));
            }
            if let Some(t) = times
                .iter()
                .find(|t| !(t.is_finite() && **t >= 0.0 && **t <= (source.max(1) - 1) as f32))
            {
                say(format!(
                    "{manifest}: motion.source_time {t} is outside the fitted clip's 0..={}",
                    source.max(1) - 1
                ));
            }
        }
    }

    // The field.
    let mut field_parameters = 0;
    if has("nonrigid") && read(m.deformation.as_ref().map(|d| &d.file)) {
        match asset.deformation() {
            Err(e) => say(e.to_string()),
            Ok(None) => say(format!("{manifest}: stage \"nonrigid\" but no deformation")),
            Ok(Some(d)) => {
                field_parameters = d.field.parameter_count();
                let posed = d.input == crate::deformation::FieldInput::Posed;
                if posed != has("rigid") {
                    say(format!(
                        "{manifest}: the field deforms {} Gaussians, but the stages are {:?}",
                        if posed { "posed" } else { "canonical" },
                        m.stages
                    ));
                }
            }
        }
    }
    let summary = Summary {
        gaussians: asset.canonical.len(),
        joints: skeleton.as_ref().map_or(0, |s| s.len()),
        frames: m.frames,
        stages: m.stages.clone(),
        field_parameters,
    };
    (problems, summary)
}
