//! The pipeline: the stages of each motion model, run in order on one asset folder.
//! Each stage reads what the earlier ones stored in the asset, stores its own result
//! (manifest, files, loss curve) and makes the later stages stale. With `resume`, a
//! stage the asset already has, fitted with the same configuration, is kept as it is,
//! and a stage that was stopped continues from its checkpoint.

use std::ops::ControlFlow;
use std::path::Path;
use std::sync::Arc;

use skelgs_core::dataset::Dataset;
use skelgs_prior::Guidance;

use crate::asset::{
    self, remove_stale, Asset, AssetManifest, Constraints, DatasetRef, PerStage, StageId,
    CANONICAL, CANONICAL_RIGID, RIG_TENSORS, SURFACE,
};
use crate::checkpoint::checkpoint_path;
use crate::config::{AnchorViews, FitConfig, ShapePriorFrames, ShapePriorKind};
use crate::rigging::{rig_asset, RigSource};
use crate::shape_prior::ShapePrior;
use crate::trainer::{RunOptions, StepReport};
use crate::{plot, stage_nonrigid, stage_rigid, stage_static, FitError};

/// The motion model of a fit (paper Table 3's rows).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Mode {
    /// Skeleton (LBS of fitted joint rotations) plus the non-rigid field on top.
    Full,
    /// Skeleton only.
    Rigid,
    /// The field alone deforms the canonical Gaussians; no skeleton.
    Nonrigid,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Mode::Full => "full",
            Mode::Rigid => "rigid",
            Mode::Nonrigid => "nonrigid",
        }
    }

    /// The stages this mode runs, in order.
    pub fn stages(self) -> &'static [StageId] {
        match self {
            Mode::Full => &StageId::ALL,
            Mode::Rigid => &[StageId::Static, StageId::Rig, StageId::Rigid],
            Mode::Nonrigid => &[StageId::Static, StageId::Nonrigid],
        }
    }
}

/// Who watches a fit: told when each stage starts, of every training step (and may stop
/// the fit there), and given each stage's one-line summary.
pub trait Observer {
    fn stage_started(&mut self, _stage: StageId, _steps: u32) {}
    fn step(&mut self, _report: &StepReport) -> ControlFlow<()> {
        ControlFlow::Continue(())
    }
    fn stage_finished(&mut self, _stage: StageId, _summary: &str) {}
}

/// An observer that watches nothing.
pub struct Quiet;
impl Observer for Quiet {}

/// Loads the diffusion prior when the first stage needs it.
pub type PriorLoader<'a> = Box<dyn FnMut() -> Result<Box<dyn Guidance>, FitError> + 'a>;

/// One fit: a dataset, an asset folder, a configuration and a motion model.
pub struct Pipeline<'a> {
    /// The dataset's folder, as recorded in the asset.
    pub dataset_path: &'a Path,
    /// The dataset as the fit sees it: without its anchor views when the configuration
    /// holds them out. Shared, so a stage can read it while it borrows the pipeline.
    dataset: Arc<Dataset>,
    /// How many anchor views the configuration held out of it.
    held_out: usize,
    pub dir: &'a Path,
    pub config: &'a FitConfig,
    pub mode: Mode,
    /// The frame of the canonical model.
    pub frame: usize,
    pub resume: bool,
    prior: Option<PriorLoader<'a>>,
    /// The prior once loaded, kept (with what it has been conditioned on) for the later
    /// stages.
    guidance: Option<Box<dyn Guidance>>,
    /// The shape prior once made, when the fit uses it.
    shape: Option<ShapePrior>,
}

impl<'a> Pipeline<'a> {
    /// A fit of `dataset` into the asset folder `dir` (created if needed; an existing
    /// folder must be empty or an asset). `frame` is the canonical frame (default: the
    /// middle one).
    pub fn new(
        dataset_path: &'a Path,
        dataset: &'a Dataset,
        dir: &'a Path,
        config: &'a FitConfig,
        mode: Mode,
        frame: Option<usize>,
        resume: bool,
    ) -> Result<Pipeline<'a>, FitError> {
        let frames = dataset.info.frames;
        // Resumed without --frame, a fit keeps the canonical frame it was started with.
        let started_at = || {
            let m = Asset::load(dir).ok()?.manifest;
            m.fitted_on(&dataset.info).then_some(m.canonical_frame)
        };
        let frame = frame
            .or_else(|| if resume { started_at() } else { None })
            .unwrap_or(frames / 2);
        if frame >= frames {
            return Err(FitError::Asset {
                path: dataset_path.to_path_buf(),
                message: format!(
                    "the canonical frame {frame} is out of range: the dataset has frames 0..{}",
                    frames - 1
                ),
            });
        }
        let mut dataset = dataset.clone();
        let held_out = match config.anchor_views {
            AnchorViews::Ignore => dataset
                .info
                .views_with_role(skelgs_core::Role::Anchor)
                .len(),
            AnchorViews::Use => 0,
        };
        if held_out > 0 {
            tracing::info!(
                "anchor_views = \"ignore\": holding out {}'s {held_out} anchor views; the fit trains on the reference view alone",
                dataset_path.display(),
            );
            dataset
                .info
                .views
                .retain(|v| v.role != skelgs_core::Role::Anchor);
        }
        let anchors = dataset
            .info
            .views_with_role(skelgs_core::Role::Anchor)
            .len();
        for (stage, per_step) in [
            ("static", config.static_stage.anchors_per_step),
            ("rigid", config.rigid.anchors_per_step),
            ("nonrigid", config.nonrigid.anchors_per_step),
        ] {
            if anchors > 0 && per_step as usize > anchors {
                tracing::warn!(
                    "{stage}.anchors_per_step is {per_step}, but {} has {anchors} anchor views: each step renders all of them",
                    dataset_path.display()
                );
            }
        }
        prepare_dir(dir)?;
        Ok(Pipeline {
            dataset_path,
            dataset: Arc::new(dataset),
            held_out,
            dir,
            config,
            mode,
            frame,
            resume,
            prior: None,
            guidance: None,
            shape: None,
        })
    }

    /// Whether the fit uses the shape prior: when asked to, or by default when the
    /// dataset has no anchor views and no diffusion prior is given.
    pub fn uses_shape_prior(&self) -> bool {
        match self.config.shape_prior.kind {
            ShapePriorKind::Inflate => true,
            ShapePriorKind::None => false,
            ShapePriorKind::Auto => self.anchors() == 0 && self.prior.is_none(),
        }
    }

    /// Why the fit has no anchor views: "DATASET has no anchor views", or that they are
    /// held out.
    pub fn no_anchors_reason(&self) -> String {
        match self.held_out {
            0 => format!("{} has no anchor views", self.dataset_path.display()),
            n => format!(
                "{}'s {n} anchor views are held out (anchor_views = \"ignore\")",
                self.dataset_path.display()
            ),
        }
    }

    fn anchors(&self) -> usize {
        self.dataset
            .info
            .views_with_role(skelgs_core::Role::Anchor)
            .len()
    }

    /// What constrains the model away from the reference camera: the strongest input
    /// the fit has about the unseen sides.
    pub fn constraints(&self) -> Constraints {
        if self.anchors() > 0 {
            Constraints::Anchors
        } else if self.prior.is_some() {
            Constraints::Prior
        } else if self.uses_shape_prior() {
            Constraints::ShapePrior
        } else {
            Constraints::ReferenceOnly
        }
    }

    /// Whether the rigid stage trains the Gaussians (`rigid.refine_gaussians`): in rigid
    /// mode, where no non-rigid stage follows to.
    fn trains_gaussians(&self) -> bool {
        let g = &self.config.rigid.refine_gaussians;
        let steps = g.steps_per_frame + g.again_steps_per_frame;
        self.mode == Mode::Rigid && g.enabled && steps > 0
    }

    /// The shape prior (made on first use, with every frame's pseudo masks once a
    /// dynamic stage needs them), taken out of the pipeline for a stage to borrow; the
    /// stage's caller puts it back.
    fn take_shape(&mut self, dynamic: bool) -> Result<Option<ShapePrior>, FitError> {
        if !self.uses_shape_prior()
            || (dynamic && self.config.shape_prior.frames == ShapePriorFrames::Canonical)
        {
            return Ok(None);
        }
        let mut shape = match self.shape.take() {
            Some(s) => s,
            None => ShapePrior::new(&self.dataset, self.frame, &self.config.shape_prior)?,
        };
        if dynamic {
            shape.add_frame_masks(&self.dataset)?;
        }
        Ok(Some(shape))
    }

    /// Guides every stage with the prior `load` gives (loaded on first use).
    pub fn with_prior(mut self, load: PriorLoader<'a>) -> Self {
        self.prior = Some(load);
        self
    }

    /// Runs the mode's stages, or only those of them in `only` when it is not empty.
    pub fn run(&mut self, only: &[StageId], observer: &mut dyn Observer) -> Result<(), FitError> {
        if let Some(s) = only.iter().find(|s| !self.mode.stages().contains(s)) {
            let names: Vec<&str> = self.mode.stages().iter().map(|s| s.name()).collect();
            return Err(FitError::Config {
                key: "stages".into(),
                message: format!(
                    "{s} is not a stage of mode {} (its stages: {})",
                    self.mode.name(),
                    names.join(",")
                ),
            });
        }
        match self.constraints() {
            Constraints::ReferenceOnly => tracing::warn!(
                "{} and the fit has no prior: the model is constrained only from the reference camera, and will not look right from other views (the shape prior, --shape-prior inflate, makes a plausible guess)",
                self.no_anchors_reason()
            ),
            Constraints::ShapePrior => tracing::warn!(
                "{} and the fit has no prior: the sides the reference camera does not see come from the shape prior (the inflated reference silhouette), a guess",
                self.no_anchors_reason()
            ),
            Constraints::Anchors | Constraints::Prior => {}
        }
        for &stage in self.mode.stages() {
            if only.is_empty() || only.contains(&stage) {
                self.run_stage(stage, observer)?;
            }
        }
        Ok(())
    }

    /// Runs one stage (one of the mode's), or, with `resume`, keeps it when the asset
    /// already has it from the same configuration.
    pub fn run_stage(
        &mut self,
        stage: StageId,
        observer: &mut dyn Observer,
    ) -> Result<(), FitError> {
        if self.resume && self.is_current(stage) {
            observer.stage_finished(
                stage,
                &format!("{stage}: kept (the asset has it, fitted with this configuration)"),
            );
            return Ok(());
        }
        let summary = match stage {
            StageId::Static => self.static_stage(observer)?,
            StageId::Rig => self.rig()?,
            StageId::Rigid => self.rigid(observer)?,
            StageId::Nonrigid => self.nonrigid(observer)?,
        };
        observer.stage_finished(stage, &summary);
        Ok(())
    }

    /// Whether the asset has `stage` already, made with this configuration (the seed,
    /// the stage's own section and the prior's), on the same canonical frame.
    fn is_current(&self, stage: StageId) -> bool {
        let Ok(asset) = Asset::load(self.dir) else {
            return false;
        };
        let (m, c) = (&asset.manifest, self.config);
        // The stage's own files must be the ones the manifest describes.
        let own = stage.files();
        if let Some((name, why)) = asset
            .unrecorded_changes()
            .into_iter()
            .find(|(name, _)| own.contains(name))
        {
            tracing::warn!("{stage}: redone ({name} changed): {why}");
            return false;
        }
        if !m.has(stage)
            || self.same_dataset(&asset).is_err()
            || m.canonical_frame != self.frame
            || m.config.seed != c.seed
            || m.config.anchor_views != c.anchor_views
        {
            return false;
        }
        let prior = self.prior.is_none() || m.config.prior == c.prior;
        let constraints = match m.constraints {
            Some(k) => k == self.constraints() && m.config.shape_prior == c.shape_prior,
            None => !self.uses_shape_prior(),
        };
        prior
            && constraints
            && match stage {
                StageId::Static => m.config.static_stage == c.static_stage,
                StageId::Rig => m.config.rig == c.rig,
                // Whether it trained the Gaussians depends on the mode too.
                StageId::Rigid => {
                    m.config.rigid == c.rigid
                        && (m.canonical == CANONICAL_RIGID) == self.trains_gaussians()
                }
                StageId::Nonrigid => m.config.nonrigid == c.nonrigid,
            }
    }

    /// The asset of the earlier stages, for `stage` to build on: fitted on the same
    /// views as this run (a stage must not add anchor views its static model never saw,
    /// nor drop them).
    fn load(&self, stage: StageId) -> Result<Asset, FitError> {
        let asset = Asset::open_to_redo(self.dir, stage).map_err(|e| FitError::Asset {
            path: self.dir.to_path_buf(),
            message: format!("the {stage} stage needs the asset of the earlier stages: {e}"),
        })?;
        self.same_dataset(&asset)
            .map_err(|message| FitError::Asset {
                path: self.dataset_path.to_path_buf(),
                message: format!(
                    "the {stage} stage cannot build on {}: {message}",
                    self.dir.display()
                ),
            })?;
        // Only a dataset with anchor views trains on other views with the other value.
        let (was, now) = (asset.manifest.config.anchor_views, self.config.anchor_views);
        if was != now && self.held_out + self.anchors() > 0 {
            return Err(FitError::Config {
                key: "anchor_views".into(),
                message: format!(
                    "{}'s earlier stages were fitted with anchor_views = \"{}\", this {stage} stage would run with \"{}\"; give the same --anchors, or refit from the static stage",
                    self.dir.display(),
                    was.name(),
                    now.name()
                ),
            });
        }
        Ok(asset)
    }

    /// Whether `asset`'s earlier stages were fitted on this run's dataset
    /// ([`AssetManifest::fitted_on`]), or why not.
    fn same_dataset(&self, asset: &Asset) -> Result<(), String> {
        let (m, info) = (&asset.manifest, &self.dataset.info);
        if m.fitted_on(info) {
            return Ok(());
        }
        Err(format!(
            "its earlier stages were fitted on the dataset \"{}\" ({}, {} frames), not on \"{}\" ({}, {} frames); refit it from the static stage (`--stages static,…`) or give the dataset it was fitted on",
            m.dataset.name,
            m.dataset.path,
            m.source_frames(),
            info.name,
            self.dataset_path.display(),
            info.frames
        ))
    }

    /// The prior, loaded on first use, or none.
    fn guidance(&mut self) -> Result<Option<&mut dyn Guidance>, FitError> {
        let Some(load) = self.prior.as_mut() else {
            return Ok(None);
        };
        if self.guidance.is_none() {
            self.guidance = Some(load()?);
        }
        Ok(self.guidance.as_deref_mut().map(|g| g as &mut dyn Guidance))
    }

    fn options<'o>(
        dir: &'o Path,
        resume: bool,
        config: &'o FitConfig,
        progress: &'o mut dyn FnMut(&StepReport) -> ControlFlow<()>,
    ) -> RunOptions<'o> {
        RunOptions {
            dir,
            resume,
            config,
            progress,
        }
    }

    fn static_stage(&mut self, observer: &mut dyn Observer) -> Result<String, FitError> {
        let ds = Arc::clone(&self.dataset);
        let (ds, config, frame, dir) = (&*ds, self.config, self.frame, self.dir);
        // The checkpoint of a fit on another dataset is no start for this one.
        let other = Asset::load(dir)
            .ok()
            .and_then(|a| self.same_dataset(&a).err());
        if let (true, Some(why)) = (self.resume, &other) {
            tracing::warn!(
                "--resume: the static stage starts afresh: {} {why}",
                dir.display()
            );
        }
        let resume = self.resume && other.is_none();
        let views = stage_static::training_views(ds, frame)?;
        tracing::info!(
            "static stage: frame {frame}, {} training views, {} steps",
            views.len(),
            config.static_stage.steps,
        );
        let shape = self.take_shape(false)?;
        let constraints = self.constraints();
        observer.stage_started(StageId::Static, config.static_stage.steps);
        let prior = self.guidance()?;
        let mut progress = |r: &StepReport| observer.step(r);
        let result = stage_static::fit_with_shape(
            &views,
            ds.info.background,
            frame,
            prior,
            shape.as_ref(),
            Self::options(dir, resume, config, &mut progress),
        );
        self.shape = shape;
        let result = result?;
        stage_static::write_canonical(&result.model, &dir.join(CANONICAL))?;
        let mut manifest = AssetManifest {
            format: asset::ASSET_FORMAT.into(),
            dataset: DatasetRef {
                path: self.dataset_path.display().to_string(),
                name: ds.info.name.clone(),
            },
            frames: ds.info.frames,
            fps: ds.info.fps,
            canonical_frame: frame,
            stages: vec![StageId::Static.name().into()],
            constraints: Some(constraints),
            canonical: CANONICAL.into(),
            config: config.clone(),
            statistics: PerStage {
                static_stage: Some(result.statistics.clone()),
                rigid: None,
                nonrigid: None,
            },
            loss_history: PerStage {
                static_stage: Some(result.history.clone()),
                rigid: None,
                nonrigid: None,
            },
            // A new canonical model invalidates any later stage: they are made anew.
            skeleton: None,
            skinning: None,
            rig: None,
            deformation: None,
            motion: None,
            simplified: None,
            digests: Default::default(),
        };
        manifest.save(dir)?;
        let stale: Vec<_> = StageId::ALL[1..]
            .iter()
            .flat_map(|s| s.files())
            .map(|f| dir.join(f))
            .collect();
        remove_stale(&stale)?;
        plot::history(
            &dir.join("loss_static.png"),
            "static",
            &ds.info.name,
            &result.history,
        )?;
        let s = &result.statistics;
        Ok(format!(
            "wrote {}: {} Gaussians (cloned {}, split {}, pruned {}), reference-view PSNR {:.2} dB, {} steps in {:.1} s; constraints: {}",
            dir.display(),
            s.gaussians,
            s.cloned,
            s.split,
            s.pruned,
            s.final_psnr_reference,
            s.steps,
            s.seconds,
            Constraints::describe(Some(constraints))
        ))
    }

    fn rig(&mut self) -> Result<String, FitError> {
        let mut asset = self.load(StageId::Rig)?;
        let rig = &self.config.rig;
        asset.manifest.config.rig = rig.clone();
        let rigged = rig_asset(
            &mut asset,
            RigSource::Extract(&rig.options()),
            rig.k,
            rig.skinning,
        )?;
        Ok(format!("rigged: {} joints", rigged.skeleton.len()))
    }

    fn rigid(&mut self, observer: &mut dyn Observer) -> Result<String, FitError> {
        let mut asset = self.load(StageId::Rigid)?;
        let no_rig = || FitError::Asset {
            path: self.dir.to_path_buf(),
            message: "has no skeleton and skinning weights: run the rig stage first".into(),
        };
        let (skeleton, skin, skinning) = asset.rig_skeleton_and_skin()?.ok_or_else(no_rig)?;
        // Only an extracted skeleton is simplified: an imported rig is the user's.
        let extracted = asset
            .manifest
            .rig
            .as_ref()
            .is_some_and(|r| r.source == "extracted");
        // The stage runs with the configuration of this call.
        asset.manifest.config.rigid = self.config.rigid.clone();
        let ds = Arc::clone(&self.dataset);
        let (ds, dir, resume) = (&*ds, self.dir, self.resume);
        observer.stage_started(StageId::Rigid, self.config.rigid.steps(ds.info.frames));
        let shape = self.take_shape(true)?;
        let canonical = asset.static_canonical()?;
        let result = {
            let prior = self.guidance()?;
            let mut progress = |r: &StepReport| observer.step(r);
            stage_rigid::fit_with_shape(
                ds,
                &canonical,
                asset.manifest.canonical_frame,
                &skeleton,
                &skin,
                prior,
                shape.as_ref(),
                Self::options(dir, resume, &asset.manifest.config, &mut progress),
            )
        };
        let simplified = match result {
            Ok(ref result) if extracted && self.config.rigid.simplify.enabled => {
                let prior = self.guidance()?;
                let mut progress = |r: &StepReport| observer.step(r);
                // It starts from the weights the motion was fitted with.
                let fitted_skin = result.refined_skin.as_ref().map_or(&skin, |r| &r.weights);
                Some(stage_rigid::simplify(
                    ds,
                    &canonical,
                    &skeleton,
                    fitted_skin,
                    &skinning,
                    &result.motion,
                    prior,
                    shape.as_ref(),
                    Self::options(dir, resume, &asset.manifest.config, &mut progress),
                ))
            }
            _ => None,
        };
        // In rigid mode no non-rigid stage follows to train the Gaussians: this stage
        // does, under the final motion.
        let finished = match (&result, &simplified) {
            (Ok(result), None | Some(Ok(_))) if self.trains_gaussians() => {
                let (skeleton, skin, motion) = match simplified.as_ref() {
                    Some(Ok(s)) if s.info.kept => (&s.skeleton, &s.skin, &s.motion),
                    _ => (
                        &skeleton,
                        result.refined_skin.as_ref().map_or(&skin, |r| &r.weights),
                        &result.motion,
                    ),
                };
                let radius = asset.init_radius();
                let prior = self.guidance()?;
                let mut progress = |r: &StepReport| observer.step(r);
                Some(stage_rigid::finish(
                    ds,
                    &canonical,
                    skeleton,
                    skin,
                    motion,
                    radius,
                    prior,
                    shape.as_ref(),
                    Self::options(dir, resume, &asset.manifest.config, &mut progress),
                ))
            }
            _ => None,
        };
        self.shape = shape;
        let result = result?;
        let simplified = simplified.transpose()?;
        let finished = finished.transpose()?;
        stage_rigid::store(
            &mut asset,
            &result,
            &skin,
            simplified.as_ref(),
            finished.as_ref(),
        )?;
        plot::history(
            &dir.join("loss_rigid.png"),
            "rigid",
            &ds.info.name,
            &result.history,
        )?;
        let params = result.motion.theta.len() + result.motion.root.len();
        let mut summary = format!(
            "rigid: {} frames x {} joints ({} pose parameters), reference-view PSNR {:.2} dB at the last step, {} steps in {:.1} s",
            result.motion.frames,
            skeleton.len(),
            params,
            result.history.last().map_or(f64::NAN, |h| h.psnr),
            result.history.len(),
            result.seconds
        );
        if let Some(r) = &result.refined_skin {
            summary += &format!(
                "; skinning weights refined (mean change {:.3} per Gaussian)",
                r.mean_change
            );
        }
        if let Some(f) = &finished {
            let g = &self.config.rigid.refine_gaussians;
            summary += &format!(
                "; Gaussians trained under the motion ({} + {} steps, the motion re-fitted to them in between, {} steps), {:.1} s",
                g.steps_per_frame as usize * result.motion.frames,
                g.again_steps_per_frame as usize * result.motion.frames,
                g.refit_steps_per_frame as usize * result.motion.frames,
                f.seconds
            );
        }
        if let Some(s) = &simplified {
            let i = &s.info;
            summary += &format!(
                "; simplified {} -> {} joints ({} merged, {} leaves dropped), training-view PSNR {:.2} -> {:.2} dB after {} re-fit steps, {:.1} s: {}",
                i.joints_before,
                i.joints_after,
                i.merged.len(),
                i.dropped.len(),
                i.psnr_before,
                i.psnr_after,
                i.refit_steps,
                i.seconds,
                if i.kept {
                    "kept"
                } else {
                    "the rig's skeleton stays (rigid.simplify.max_loss_db)"
                }
            );
        }
        Ok(summary)
    }

    fn nonrigid(&mut self, observer: &mut dyn Observer) -> Result<String, FitError> {
        let mut asset = self.load(StageId::Nonrigid)?;
        asset.manifest.config.nonrigid = self.config.nonrigid.clone();
        let radius = asset.init_radius();
        let dir = self.dir;
        let rigged = match self.mode {
            Mode::Full => {
                let no_motion = || FitError::Asset {
                    path: dir.to_path_buf(),
                    message:
                        "has no fitted motion: run the rigid stage first (or use mode nonrigid)"
                            .into(),
                };
                let motion = asset.motion()?.ok_or_else(no_motion)?;
                let skeleton = asset.skeleton()?.ok_or_else(no_motion)?;
                let skin = asset.skin()?.ok_or_else(no_motion)?;
                Some((skeleton, skin, motion))
            }
            Mode::Rigid | Mode::Nonrigid => {
                // The field is the whole motion: a skeleton would pose the Gaussians twice.
                if asset.manifest.skeleton.is_some() {
                    tracing::info!("nonrigid mode: dropping the asset's skeleton and motion");
                }
                let m = &mut asset.manifest;
                for stage in ["rig", "rigid"] {
                    m.forget(stage);
                }
                m.skeleton = None;
                m.skinning = None;
                m.rig = None;
                m.motion = None;
                m.save(dir)?;
                remove_stale(&[
                    dir.join(RIG_TENSORS),
                    dir.join(SURFACE),
                    checkpoint_path(dir, "rigid"),
                    dir.join("loss_rigid.png"),
                ])?;
                None
            }
        };
        let rig = rigged
            .as_ref()
            .map(|(skeleton, skin, motion)| stage_nonrigid::Rig {
                skeleton,
                skin,
                motion,
            });
        observer.stage_started(StageId::Nonrigid, self.config.nonrigid.steps);
        let ds = Arc::clone(&self.dataset);
        let (ds, resume) = (&*ds, self.resume);
        let shape = self.take_shape(true)?;
        let prior = self.guidance()?;
        let mut progress = |r: &StepReport| observer.step(r);
        let canonical = asset.static_canonical()?;
        let result = stage_nonrigid::fit_with_shape(
            ds,
            &canonical,
            radius,
            rig,
            prior,
            shape.as_ref(),
            Self::options(dir, resume, &asset.manifest.config, &mut progress),
        );
        self.shape = shape;
        let result = result?;
        stage_nonrigid::store(&mut asset, &result)?;
        plot::history(
            &dir.join("loss_nonrigid.png"),
            "nonrigid",
            &ds.info.name,
            &result.history,
        )?;
        let d = &result.deformation;
        Ok(format!(
            "nonrigid: field of {} parameters ({:.2} MiB, time resolution {}), reference-view PSNR {:.2} dB at the last step, {} steps in {:.1} s",
            d.field.parameter_count(),
            d.field.memory_mib(),
            d.config.hexplane.time_resolution,
            result.history.last().map_or(f64::NAN, |h| h.psnr),
            result.history.len(),
            result.seconds
        ))
    }
}

/// An asset folder to write into: created if absent; an existing one is used only when
/// it is empty or already an asset.
pub fn prepare_dir(dir: &Path) -> Result<(), FitError> {
    check_dir(dir)?;
    std::fs::create_dir_all(dir).map_err(|e| FitError::Asset {
        path: dir.to_path_buf(),
        message: e.to_string(),
    })
}

/// Refuses `dir` as an asset folder to write when it exists and is neither empty nor an
/// asset; creates nothing.
pub fn check_dir(dir: &Path) -> Result<(), FitError> {
    if !dir.exists() {
        return Ok(());
    }
    let io_err = |e: std::io::Error| FitError::Asset {
        path: dir.to_path_buf(),
        message: e.to_string(),
    };
    let empty = std::fs::read_dir(dir).map_err(io_err)?.next().is_none();
    let is_asset = dir.join(asset::MANIFEST).is_file()
        || checkpoint_path(dir, StageId::Static.name()).is_file();
    if !empty && !is_asset {
        return Err(FitError::Asset {
            path: dir.to_path_buf(),
            message: "refusing to write an asset into a folder that is neither empty nor an asset"
                .into(),
        });
    }
    Ok(())
}
