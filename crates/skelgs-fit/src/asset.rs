//! The asset folder (`docs/formats.md`, "Asset folder"): the manifest `asset.json`
//! (stages done, configuration, statistics, skeleton), `canonical.ply`, the rig's
//! `rig.safetensors` (skinning weights, then the fitted poses), the field's
//! `deform.safetensors`, and the stage checkpoints; which files each stage writes
//! ([`StageId::files`]) and what a replaced stage makes stale ([`Asset::forget_later`]);
//! and the [`Animator`], which poses the Gaussians at any frame.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use skelgs_core::{io, ply, Gaussians};

use crate::config::FitConfig;
use crate::FitError;

/// The `format` string of `asset.json`.
pub const ASSET_FORMAT: &str = "skelgs-asset/1";
pub const MANIFEST: &str = "asset.json";
pub const CANONICAL: &str = "canonical.ply";
/// The canonical model as the non-rigid stage refined it; `canonical.ply` keeps the
/// static stage's, which the rigid and non-rigid stages start from, so either can be
/// rerun or resumed on the same input.
pub const CANONICAL_REFINED: &str = "canonical_nonrigid.ply";
/// The canonical model trained with the motion in `rigid` mode (`rigid.refine_gaussians`).
pub const CANONICAL_RIGID: &str = "canonical_rigid.ply";
pub const RIG_TENSORS: &str = "rig.safetensors";
pub const SURFACE: &str = "surface.ply";
pub const DEFORM: &str = "deform.safetensors";

pub use crate::stage_id::StageId;

/// What each stage writes into the asset folder.
impl StageId {
    /// The files this stage alone writes into the asset folder (besides `asset.json`;
    /// the rigid stage's motion joins the rig's weights in `rig.safetensors`).
    pub fn files(self) -> Vec<String> {
        let trained = |name: &str| {
            vec![
                crate::checkpoint::checkpoint_file(name),
                format!("loss_{name}.png"),
            ]
        };
        match self {
            StageId::Static => [vec![CANONICAL.to_string()], trained("static")].concat(),
            StageId::Rig => vec![RIG_TENSORS.into(), SURFACE.into()],
            StageId::Rigid => [
                vec![CANONICAL_RIGID.to_string()],
                trained("rigid"),
                crate::stage_id::RIGID_REFITS
                    .iter()
                    .chain(&crate::stage_id::RIGID_FINISH)
                    .map(|n| crate::checkpoint::checkpoint_file(n))
                    .collect(),
            ]
            .concat(),
            StageId::Nonrigid => [
                vec![DEFORM.to_string(), CANONICAL_REFINED.to_string()],
                trained("nonrigid"),
            ]
            .concat(),
        }
    }
}

/// Which dataset an asset was fitted to.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetRef {
    pub path: String,
    pub name: String,
}

/// One line of a loss history.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct HistoryEntry {
    pub step: u32,
    pub loss: f64,
    /// PSNR of the reference view at this step (dB).
    pub psnr: f64,
    pub gaussians: usize,
}

/// What a stage's run measured.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StageStatistics {
    pub steps: u32,
    pub seconds: f64,
    pub gaussians: usize,
    /// NaN (JSON null) when the stage ran no step.
    #[serde(deserialize_with = "nan_when_null")]
    pub final_loss: f64,
    #[serde(deserialize_with = "nan_when_null")]
    pub final_psnr_reference: f64,
    /// Radius of the initial sphere (world units).
    pub init_radius: f32,
    pub cloned: usize,
    pub split: usize,
    pub pruned: usize,
    /// Nearly transparent Gaussians no training view needed, removed before the model
    /// was written (`STAGE.prune_opacity`; 0 in assets written before).
    #[serde(default)]
    pub pruned_floaters: usize,
}

impl StageStatistics {
    /// The statistics of a stage that neither initialises nor densifies the model.
    pub fn of_history(history: &[HistoryEntry], seconds: f64, gaussians: usize) -> Self {
        let last = history.last();
        StageStatistics {
            steps: history.len() as u32,
            seconds,
            gaussians,
            final_loss: last.map_or(f64::NAN, |h| h.loss),
            final_psnr_reference: last.map_or(f64::NAN, |h| h.psnr),
            init_radius: 0.0,
            cloned: 0,
            split: 0,
            pruned: 0,
            pruned_floaters: 0,
        }
    }
}

/// One entry per stage that has run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PerStage<T> {
    #[serde(
        rename = "static",
        default = "none",
        skip_serializing_if = "Option::is_none"
    )]
    pub static_stage: Option<T>,
    #[serde(default = "none", skip_serializing_if = "Option::is_none")]
    pub rigid: Option<T>,
    #[serde(default = "none", skip_serializing_if = "Option::is_none")]
    pub nonrigid: Option<T>,
}

/// JSON has no NaN: serde_json writes it as null, and this reads null back as NaN.
fn nan_when_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

fn none<T>() -> Option<T> {
    None
}

/// What constrains an asset's model away from the reference camera (`constraints` in
/// `asset.json`): the strongest of the fit's inputs about the unseen sides.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Constraints {
    /// The reference view alone: the unseen sides are whatever fitted it.
    ReferenceOnly,
    /// The dataset's anchor views (true renders or a multi-view model's samples).
    Anchors,
    /// Score distillation from the diffusion prior.
    Prior,
    /// The inflated reference silhouette's pseudo views (a guess, not a measurement).
    ShapePrior,
}

impl Constraints {
    pub fn name(self) -> &'static str {
        match self {
            Constraints::ReferenceOnly => "reference-only",
            Constraints::Anchors => "anchors",
            Constraints::Prior => "prior",
            Constraints::ShapePrior => "shape-prior",
        }
    }

    /// One line for people, of `c` as an asset records it (`None`: an asset written
    /// before the field existed).
    pub fn describe(c: Option<Constraints>) -> String {
        match c {
            Some(Constraints::ReferenceOnly) => "reference-only: constrained only from the reference camera; other views are not to be trusted".into(),
            Some(Constraints::Anchors) => "anchors: the dataset's anchor views".into(),
            Some(Constraints::Prior) => "prior: score distillation from the diffusion prior".into(),
            Some(Constraints::ShapePrior) => "shape-prior: the reference view, and the inflated reference silhouette (a guess) from the other sides".into(),
            None => "unknown (the asset was written before skelgs recorded its constraints)".into(),
        }
    }
}

/// `asset.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AssetManifest {
    pub format: String,
    pub dataset: DatasetRef,
    pub frames: usize,
    pub fps: f32,
    /// The dataset frame the canonical model was fitted to.
    pub canonical_frame: usize,
    /// The stages that have completed, in order.
    pub stages: Vec<String>,
    /// What constrains the model away from the reference camera (written by the static
    /// stage; absent in assets written before it was recorded: unknown).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub constraints: Option<Constraints>,
    pub canonical: String,
    pub config: FitConfig,
    pub statistics: PerStage<StageStatistics>,
    pub loss_history: PerStage<Vec<HistoryEntry>>,
    /// The skeleton in the rig JSON schema of `docs/formats.md` (`{"joints": [...]}`),
    /// world space, rest pose = the canonical frame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skeleton: Option<serde_json::Value>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skinning: Option<SkinningInfo>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rig: Option<RigInfo>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deformation: Option<DeformationInfo>,
    /// Present once the fitted motion has been edited, retimed or imported.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub motion: Option<MotionInfo>,
    /// The rigid stage's skeleton simplification, when it ran.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub simplified: Option<SimplifiedInfo>,
    /// `sha256:HEX` of each data file the manifest names, as it was when the manifest
    /// was written ([`AssetManifest::save`]). The manifest is written last, so a command
    /// stopped between its writes leaves a file that does not match, which the check
    /// names and `fit --resume` redoes (absent in assets written before it was kept).
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub digests: std::collections::BTreeMap<String, String>,
}

/// Where an edited motion came from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MotionInfo {
    /// Smoothing window of the stored poses: 0, since edits and imports store the
    /// rotations the skinning uses.
    pub window: usize,
    /// Frames of the fitted clip (the field's time axis).
    pub source_frames: usize,
    /// For a retimed clip, the fitted clip's (fractional) frame each frame shows: where
    /// the field is evaluated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_time: Option<Vec<f32>>,
    /// What was done, in order.
    pub edits: Vec<String>,
}

/// The non-rigid field of the asset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DeformationInfo {
    /// Holds the planes and MLP weights (see [`crate::deformation`]).
    pub file: String,
    pub input: crate::deformation::FieldInput,
    pub parameters: usize,
    pub memory_mib: f64,
    pub time_resolution: usize,
}

/// How the skinning weights were made and where they are.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SkinningInfo {
    pub k: usize,
    pub mode: skelgs_rig::skinning::SkinningMode,
    /// Holds `skin_indices` `[N, K]` (i32) and `skin_weights` `[N, K]` (f32).
    pub file: String,
    /// Set when the rigid stage refined the weights (`rigid.refine_skin`): their mean
    /// change per Gaussian, `Σ_k |w_k − w⁰_k|`. The rig's own weights are then remade
    /// from the skeleton for a rerun.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refined: Option<f64>,
}

/// Where the skeleton came from and what making it cost.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RigInfo {
    /// `extracted`, or `imported from PATH`.
    pub source: String,
    pub joints: usize,
    /// The extraction options, when extracted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub options: Option<skelgs_rig::extract::RigOptions>,
    /// The surface mesh file inside the asset, when extracted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub surface: Option<String>,
    /// Seconds per step.
    pub timings: Vec<(String, f64)>,
}

/// What the rigid stage's skeleton simplification did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SimplifiedInfo {
    /// Whether the simplified skeleton replaced the rig's (false: it lost more quality
    /// than `rigid.simplify.max_loss_db` allows, and the rig's skeleton stayed).
    pub kept: bool,
    /// The merge angle of the simplification (the last one tried when none was kept).
    pub merge_degrees: f32,
    pub joints_before: usize,
    pub joints_after: usize,
    /// Joints merged into their parents, and leaves dropped, by name.
    pub merged: Vec<String>,
    pub dropped: Vec<String>,
    /// The training views' PSNR over the clip (dB) with the rig's skeleton, and with the
    /// simplified one after its re-fit.
    pub psnr_before: f64,
    pub psnr_after: f64,
    /// Re-fit steps over every attempt.
    pub refit_steps: u32,
    pub seconds: f64,
    /// The rig stage's skeleton and skinning (its weights are remade from these), which
    /// a rerun of the rigid stage starts from again.
    pub rig_skeleton: serde_json::Value,
    pub rig_skinning: SkinningInfo,
}

/// Deletes the stale files `files` (see [`Asset::forget_later`]); absent ones are fine.
pub fn remove_stale(files: &[PathBuf]) -> Result<(), FitError> {
    for path in files {
        match std::fs::remove_file(path) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                return Err(FitError::Asset {
                    path: path.clone(),
                    message: format!("could not remove this stale file: {e}"),
                })
            }
        }
    }
    Ok(())
}

/// An asset read back: its manifest and canonical Gaussians.
#[derive(Clone, Debug)]
pub struct Asset {
    pub dir: PathBuf,
    pub manifest: AssetManifest,
    pub canonical: Gaussians,
}

impl AssetManifest {
    /// Whether the asset's stages were fitted on the dataset `info`: its name and the
    /// fitted clip's frame count (a later stage's tensors are per frame of the clip).
    pub fn fitted_on(&self, info: &skelgs_core::DatasetInfo) -> bool {
        self.dataset.name == info.name && self.source_frames() == info.frames
    }

    /// Frames of the clip the asset was fitted on (the field's time axis).
    pub fn source_frames(&self) -> usize {
        self.motion
            .as_ref()
            .map_or(self.frames, |m| m.source_frames)
    }

    /// The fitted clip's frame that frame `frame` shows (itself unless retimed).
    pub fn source_time(&self, frame: usize) -> f32 {
        match self.motion.as_ref().and_then(|m| m.source_time.as_ref()) {
            Some(times) => times[frame.min(times.len() - 1)],
            None => frame as f32,
        }
    }

    /// Removes `stage` and what it recorded (a rig's stage is `rig`: its skeleton and
    /// weights are replaced by whoever calls this, not removed).
    pub fn forget(&mut self, stage: &str) {
        self.stages.retain(|s| s != stage);
        match stage {
            "rigid" => {
                self.statistics.rigid = None;
                self.loss_history.rigid = None;
                self.simplified = None;
                if self.canonical == CANONICAL_RIGID {
                    self.canonical = CANONICAL.into();
                }
            }
            "nonrigid" => {
                self.statistics.nonrigid = None;
                self.loss_history.nonrigid = None;
                self.deformation = None;
                if self.canonical == CANONICAL_REFINED {
                    self.canonical = CANONICAL.into();
                }
            }
            _ => {}
        }
    }

    /// Whether `stage` has completed.
    pub fn has(&self, stage: StageId) -> bool {
        self.stages.iter().any(|s| s == stage.name())
    }

    /// Records `stage` as the last completed one.
    pub fn push_stage(&mut self, stage: StageId) {
        self.stages.retain(|s| s != stage.name());
        self.stages.push(stage.name().into());
    }

    /// The data files the manifest names: the static model, the current model, the
    /// rig's tensors and surface, the field.
    pub fn data_files(&self) -> Vec<&str> {
        let mut names = vec![CANONICAL, self.canonical.as_str()];
        names.extend(self.skinning.as_ref().map(|s| s.file.as_str()));
        names.extend(self.rig.as_ref().and_then(|r| r.surface.as_deref()));
        names.extend(self.deformation.as_ref().map(|d| d.file.as_str()));
        names.sort_unstable();
        names.dedup();
        names
    }

    /// Writes `asset.json` into `dir`, recording the digest of every data file it names
    /// as the folder holds it now: callers write their data files first.
    pub fn save(&mut self, dir: &Path) -> Result<(), FitError> {
        let mut digests = std::collections::BTreeMap::new();
        for name in self.data_files() {
            let path = contained(dir, name, "a data file")?;
            if path.is_file() {
                digests.insert(name.to_string(), digest_of(&path)?);
            }
        }
        self.digests = digests;
        let text = serde_json::to_string_pretty(self).expect("serialisable");
        io::write_atomic(&dir.join(MANIFEST), text.as_bytes())?;
        Ok(())
    }
}

/// `sha256:HEX` of the file at `path`, read as a stream (a model can be large).
pub fn digest_of(path: &Path) -> Result<String, FitError> {
    use sha2::Digest;
    let mut hasher = sha2::Sha256::new();
    std::fs::File::open(path)
        .and_then(|mut f| std::io::copy(&mut f, &mut hasher))
        .map_err(|e| FitError::Asset {
            path: path.to_path_buf(),
            message: format!("unreadable: {e}"),
        })?;
    let hash = hasher.finalize();
    let hex: String = hash.iter().map(|b| format!("{b:02x}")).collect();
    Ok(format!("sha256:{hex}"))
}

/// The file `name` (from `asset.json`'s `key`) inside the asset folder `dir`, refused
/// when it would lead outside it ([`io::file_inside`]).
fn contained(dir: &Path, name: &str, key: &str) -> Result<PathBuf, FitError> {
    io::file_inside(dir, name).map_err(|why| FitError::Asset {
        path: dir.join(MANIFEST),
        message: format!("{key} {why}"),
    })
}

impl Asset {
    /// Forgets every stage after `stage` (they were made from the result that `stage`
    /// is replacing) and returns the files only they wrote, for [`remove_stale`] once
    /// the manifest with `stage`'s new result is saved.
    pub fn forget_later(&mut self, stage: StageId) -> Vec<PathBuf> {
        let mut files = Vec::new();
        for later in StageId::ALL.into_iter().filter(|s| *s > stage) {
            self.manifest.forget(later.name());
            if later == StageId::Rig {
                let m = &mut self.manifest;
                m.skeleton = None;
                m.skinning = None;
                m.rig = None;
                m.motion = None;
            }
            files.extend(later.files().iter().map(|f| self.dir.join(f)));
        }
        files
    }

    /// Puts the manifest back to what the rig stage made, the rigid stage's start: the
    /// rig's skeleton and skinning (from `simplified` when the rigid stage simplified
    /// them), the rigid and non-rigid stages forgotten.
    pub fn back_to_rig_stage(&mut self) {
        let m = &mut self.manifest;
        if let Some(s) = m.simplified.take() {
            m.skeleton = Some(s.rig_skeleton);
            m.skinning = Some(s.rig_skinning);
        }
        if let Some(info) = &mut m.skinning {
            info.refined = None;
        }
        self.forget_later(StageId::Rig);
    }

    /// The data file `name` of the manifest, inside the folder (checked again at each
    /// use: a link can appear after the asset was loaded).
    pub fn file(&self, name: &str) -> Result<PathBuf, FitError> {
        contained(&self.dir, name, "a data file")
    }

    /// The data files whose content is not what `asset.json` recorded (see
    /// [`AssetManifest::digests`]), each with what is wrong.
    pub fn unrecorded_changes(&self) -> Vec<(String, String)> {
        let mut changed = Vec::new();
        for (name, want) in &self.manifest.digests {
            let found = self.file(name).and_then(|p| {
                if p.is_file() {
                    digest_of(&p).map(Some)
                } else {
                    Ok(None)
                }
            });
            let why = match found {
                Ok(Some(d)) if &d == want => continue,
                Ok(Some(_)) => format!(
                    "{}: its content is not what {MANIFEST} recorded (a command was stopped between writing it and writing the manifest): rerun that command, or `skelgs fit DATASET --out ASSET --resume`, which redoes the stages whose files changed",
                    self.dir.join(name).display()
                ),
                Ok(None) => format!(
                    "{}: missing or not a file, but {MANIFEST} records it",
                    self.dir.join(name).display()
                ),
                Err(e) => e.to_string(),
            };
            changed.push((name.clone(), why));
        }
        changed
    }

    /// The static stage's canonical model (`canonical.ply`), which the dynamic stages
    /// start from; [`Asset::canonical`] is the asset's current one (refined by the
    /// non-rigid stage once it has run, or in `rigid` mode by the rigid stage).
    ///
    /// Read from the file: a stage forgotten in this session may have reset the manifest's
    /// `canonical` while [`Asset::canonical`] still holds that stage's model.
    pub fn static_canonical(&self) -> Result<Gaussians, FitError> {
        Ok(ply::read_ply(&self.file(CANONICAL)?)?)
    }

    /// The radius the static stage started from, which scales the dynamic stages'
    /// position rates (0.5, DreamGaussian's, for an asset without the record).
    pub fn init_radius(&self) -> f32 {
        let stats = self.manifest.statistics.static_stage.as_ref();
        stats.map_or(0.5, |s| s.init_radius)
    }

    /// The skinning weights, if the asset has been rigged.
    pub fn skin(&self) -> Result<Option<skelgs_rig::skinning::SkinWeights>, FitError> {
        let Some(info) = &self.manifest.skinning else {
            return Ok(None);
        };
        let path = self.file(&info.file)?;
        let file = skelgs_core::tensors::TensorFile::open(&path)?;
        let n = self.canonical.len();
        // Rows for another model: say which two files disagree, not only the shape.
        if let Some(rows) = file.shape("skin_weights").and_then(|s| s.first().copied()) {
            if rows != n {
                return Err(FitError::Asset {
                    path,
                    message: format!(
                        "holds skinning weights for {rows} Gaussians, but the canonical model {} has {n}: the two files do not belong together",
                        self.dir.join(&self.manifest.canonical).display()
                    ),
                });
            }
        }
        let indices = file.i32("skin_indices", &[n, info.k])?;
        if let Some(at) = indices.iter().position(|&i| i < 0) {
            return Err(FitError::Asset {
                path,
                message: format!(
                    "skin_indices[{}, {}] is {}: a joint index is at least 0",
                    at / info.k,
                    at % info.k,
                    indices[at]
                ),
            });
        }
        let weights = file.f32("skin_weights", &[n, info.k])?;
        Ok(Some(skelgs_rig::skinning::SkinWeights {
            k: info.k,
            indices: indices.into_iter().map(|i| i as u32).collect(),
            weights,
        }))
    }

    /// The fitted motion, if the rigid stage has run.
    pub fn motion(&self) -> Result<Option<skelgs_rig::motion::Motion>, FitError> {
        if !self.manifest.stages.iter().any(|s| s == "rigid") {
            return Ok(None);
        }
        let (Some(skeleton), Some(info)) = (self.skeleton()?, &self.manifest.skinning) else {
            return Ok(None);
        };
        let file = skelgs_core::tensors::TensorFile::open(&self.file(&info.file)?)?;
        let t = self.manifest.frames;
        Ok(Some(skelgs_rig::motion::Motion {
            frames: t,
            theta: file.f32("poses", &[t, skeleton.len(), 4])?,
            root: file.f32("root_translation", &[t, 3])?,
            window: self
                .manifest
                .motion
                .as_ref()
                .map_or(self.manifest.config.rigid.window as usize, |m| m.window),
        }))
    }

    /// Writes `motion` with the skinning weights into `rig.safetensors` (poses
    /// `[T, B, 4]`, root translation `[T, 3]`); the manifest is the caller's.
    pub fn write_motion(&self, motion: &skelgs_rig::motion::Motion) -> Result<(), FitError> {
        let skin = self.skin()?.ok_or_else(|| FitError::Asset {
            path: self.dir.clone(),
            message: "has no skinning weights: run `skelgs rig` first".into(),
        })?;
        self.write_rig(&skin, motion)
    }

    /// Writes `skin` and `motion` into the skinning file (`rig.safetensors`); the
    /// manifest is the caller's.
    pub fn write_rig(
        &self,
        skin: &skelgs_rig::skinning::SkinWeights,
        motion: &skelgs_rig::motion::Motion,
    ) -> Result<(), FitError> {
        use skelgs_core::tensors::{self, NamedTensor};
        let info = self
            .manifest
            .skinning
            .as_ref()
            .ok_or_else(|| FitError::Asset {
                path: self.dir.clone(),
                message: "has no skinning weights: run `skelgs rig` first".into(),
            })?;
        let joints = motion.joints();
        let n = self.canonical.len();
        let indices: Vec<i32> = skin.indices.iter().map(|&i| i as i32).collect();
        tensors::write(
            &self.file(&info.file)?,
            &[
                NamedTensor::i32("skin_indices", &[n, skin.k], &indices),
                NamedTensor::f32("skin_weights", &[n, skin.k], &skin.weights),
                NamedTensor::f32("poses", &[motion.frames, joints, 4], &motion.theta),
                NamedTensor::f32("root_translation", &[motion.frames, 3], &motion.root),
            ],
        )?;
        Ok(())
    }

    /// The non-rigid field, if that stage has run.
    pub fn deformation(&self) -> Result<Option<crate::deformation::Deformation>, FitError> {
        match (
            &self.manifest.deformation,
            self.manifest.stages.iter().any(|s| s == "nonrigid"),
        ) {
            (Some(info), true) => {
                let d = crate::deformation::Deformation::load(&self.file(&info.file)?)?;
                if d.frames != self.manifest.source_frames() {
                    return Err(FitError::Asset {
                        path: self.dir.join(&info.file),
                        message: format!(
                            "covers {} frames, but the asset was fitted on {}",
                            d.frames,
                            self.manifest.source_frames()
                        ),
                    });
                }
                Ok(Some(d))
            }
            _ => Ok(None),
        }
    }

    /// The frames the asset covers: all of them once it moves, else the canonical one.
    pub fn frames(&self) -> Result<Vec<usize>, FitError> {
        Ok(
            if self.motion()?.is_some() || self.manifest.deformation.is_some() {
                (0..self.manifest.frames).collect()
            } else {
                vec![self.manifest.canonical_frame]
            },
        )
    }

    /// A reusable evaluator of the Gaussians at any frame.
    pub fn animator(&self) -> Result<Animator<'_>, FitError> {
        let motion = self.motion()?;
        let rig = match &motion {
            Some(_) => Some((
                self.skeleton()?.expect("motion needs a skeleton"),
                self.skin()?.expect("motion needs weights"),
            )),
            None => None,
        };
        Ok(Animator {
            asset: self,
            motion,
            rig,
            deformation: self.deformation()?,
        })
    }

    /// The rig stage's skeleton, skinning weights and how they were made, which the
    /// rigid stage fits: the asset's own, or, once the rigid stage has simplified or
    /// refined them, those it started from (their weights remade as the rig stage made
    /// them).
    pub fn rig_skeleton_and_skin(
        &self,
    ) -> Result<
        Option<(
            skelgs_rig::skeleton::Skeleton,
            skelgs_rig::skinning::SkinWeights,
            SkinningInfo,
        )>,
        FitError,
    > {
        let (skeleton, info) = match &self.manifest.simplified {
            Some(s) => (
                skelgs_rig::skeleton::Skeleton::from_json(
                    &s.rig_skeleton,
                    &format!(
                        "{} (simplified.rig_skeleton)",
                        self.dir.join(MANIFEST).display()
                    ),
                )?,
                s.rig_skinning.clone(),
            ),
            None => {
                let (Some(info), Some(skeleton)) =
                    (self.manifest.skinning.clone(), self.skeleton()?)
                else {
                    return Ok(None);
                };
                let info = SkinningInfo {
                    refined: None,
                    ..info
                };
                (skeleton, info)
            }
        };
        // The rig's weights are a function of the static model and the skeleton, remade
        // rather than read: the file may hold refined or simplified weights, or those of
        // a rigid stage that was stopped before its manifest.
        let points = self.static_canonical()?.centres();
        let weights = skelgs_rig::skinning::skin(&points, &skeleton, info.k, info.mode);
        Ok(Some((skeleton, weights, info)))
    }

    /// The asset's skeleton, if it has been rigged.
    pub fn skeleton(&self) -> Result<Option<skelgs_rig::skeleton::Skeleton>, FitError> {
        match &self.manifest.skeleton {
            None => Ok(None),
            Some(v) => skelgs_rig::skeleton::Skeleton::from_json(
                v,
                &self.dir.join(MANIFEST).display().to_string(),
            )
            .map(Some)
            .map_err(FitError::from),
        }
    }

    /// Reads `asset.json` and the canonical PLY, checking the format version.
    pub fn load(dir: &Path) -> Result<Asset, FitError> {
        let path = dir.join(MANIFEST);
        let err = |message: String| FitError::Asset {
            path: path.clone(),
            message,
        };
        if !dir.is_dir() {
            return Err(FitError::Asset {
                path: dir.to_path_buf(),
                message: "is not an asset folder".into(),
            });
        }
        let bytes = io::read_file_limited(&path, skelgs_core::limits::MAX_JSON_BYTES)?;
        // The strict reader of every other manifest: no duplicate key, bounded nesting.
        let value =
            skelgs_core::json::parse(&bytes).map_err(|e| err(format!("invalid JSON: {e}")))?;
        match value.get("format").and_then(|f| f.as_str()) {
            Some(ASSET_FORMAT) => {}
            Some(other) => {
                return Err(err(format!(
                    "format is \"{other}\", expected \"{ASSET_FORMAT}\""
                )))
            }
            None => return Err(err("no \"format\": not a skelgs asset".into())),
        }
        let mut value = value;
        // The configuration goes through its own reader, which upgrades older layouts.
        let config = value
            .as_object_mut()
            .and_then(|m| m.remove("config"))
            .ok_or_else(|| err("has no \"config\"".into()))?;
        let config = FitConfig::from_json(config).map_err(|e| err(format!("config: {e}")))?;
        value["config"] = serde_json::to_value(&config).expect("serialisable");
        let manifest: AssetManifest =
            serde_json::from_value(value).map_err(|e| err(e.to_string()))?;
        // Every tensor's shape is per frame: with no frame, nothing else can be checked.
        if manifest.frames == 0 {
            return Err(err("frames is 0: an asset covers at least one frame".into()));
        }
        for (key, name) in [
            ("skinning.file", manifest.skinning.as_ref().map(|s| &s.file)),
            (
                "deformation.file",
                manifest.deformation.as_ref().map(|d| &d.file),
            ),
            (
                "rig.surface",
                manifest.rig.as_ref().and_then(|r| r.surface.as_ref()),
            ),
        ]
        .into_iter()
        .chain(manifest.digests.keys().map(|k| ("digests", Some(k))))
        {
            if let Some(name) = name {
                contained(dir, name, key)?;
            }
        }
        let known = [CANONICAL, CANONICAL_RIGID, CANONICAL_REFINED];
        if !known.contains(&manifest.canonical.as_str()) {
            return Err(err(format!(
                "canonical is {:?}, expected one of {known:?}",
                manifest.canonical
            )));
        }
        let canonical = ply::read_ply(&contained(dir, &manifest.canonical, "canonical")?)?;
        Ok(Asset {
            dir: dir.to_path_buf(),
            manifest,
            canonical,
        })
    }
}

/// The Gaussians of an asset at any frame (the canonical model when it does not move).
pub struct Animator<'a> {
    asset: &'a Asset,
    pub motion: Option<skelgs_rig::motion::Motion>,
    rig: Option<(
        skelgs_rig::skeleton::Skeleton,
        skelgs_rig::skinning::SkinWeights,
    )>,
    pub deformation: Option<crate::deformation::Deformation>,
}

impl Animator<'_> {
    /// The Gaussians at `frame`: posed by the skeleton, then offset by the field.
    pub fn gaussians_at(&self, frame: usize) -> Gaussians {
        self.gaussians_with(self.motion.as_ref(), frame)
    }

    /// The Gaussians at `frame` posed by `motion` (an edited one, say) instead of the
    /// asset's, then offset by the field at that frame's time.
    pub fn gaussians_with(
        &self,
        motion: Option<&skelgs_rig::motion::Motion>,
        frame: usize,
    ) -> Gaussians {
        let time = self.asset.manifest.source_time(frame);
        self.posed(motion, frame, Some(time))
    }

    /// The Gaussians at `frame` posed by `motion`, then offset by the field at the
    /// fitted clip's (fractional) frame `field_time`, or without the field when `None`
    /// (to see what the skeleton alone does).
    pub fn posed(
        &self,
        motion: Option<&skelgs_rig::motion::Motion>,
        frame: usize,
        field_time: Option<f32>,
    ) -> Gaussians {
        let mut g = match (motion, &self.rig) {
            (Some(m), Some((skeleton, skin))) => m.posed(
                &self.asset.canonical,
                skeleton,
                skin,
                frame.min(m.frames - 1),
            ),
            _ => self.asset.canonical.clone(),
        };
        if let (Some(d), Some(time)) = (&self.deformation, field_time) {
            d.apply_at(&mut g, time);
        }
        g
    }

    /// World joint positions at `frame` (the rest pose when it does not move).
    pub fn joints_at(
        &self,
        skeleton: &skelgs_rig::skeleton::Skeleton,
        frame: usize,
    ) -> Vec<glam::Vec3> {
        match &self.motion {
            Some(m) => {
                let k = m.kinematics(skeleton, frame);
                skelgs_rig::kinematics::joint_positions(skeleton, &k)
                    .iter()
                    .map(|p| p.as_vec3())
                    .collect()
            }
            None => skeleton.positions.clone(),
        }
    }
}
