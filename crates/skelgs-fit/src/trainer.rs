//! One training loop for every stage. A [`Stage`] says what it trains (its parameter
//! groups and any extra state) and how one step computes the loss and gradients; [`run`]
//! owns everything around the steps: resuming from the stage's checkpoint, the
//! non-finite guard, the loss history, periodic checkpoints, progress reports and
//! interruption. A new stage costs only its step.

use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::path::Path;
use std::time::Instant;

use skelgs_core::tensors::NamedTensor;
use skelgs_render::loss::psnr;

use crate::asset::HistoryEntry;
use crate::checkpoint::{self, checkpoint_file, value, Checkpoint};
use crate::config::FitConfig;
use crate::optim::{Adam, ParamGroup};
use crate::FitError;

/// What one step measured.
#[derive(Clone, Copy, Debug)]
pub struct StepLoss {
    /// The step's weighted total loss.
    pub loss: f64,
    /// The reference view's RGB mean squared error (its PSNR is what is reported).
    pub reference_mse: f64,
}

/// Progress of one step, for the caller's progress bar.
#[derive(Clone, Copy, Debug)]
pub struct StepReport {
    /// Steps done.
    pub step: u32,
    pub steps: u32,
    pub loss: f64,
    pub psnr_reference: f64,
    pub gaussians: usize,
}

/// A training stage, as [`run`] drives it.
pub trait Stage {
    /// The stage's name: its checkpoint's file name and metadata, and in the logs.
    fn name(&self) -> &'static str;

    /// Steps of the whole stage.
    fn steps(&self) -> u32;

    /// Checkpoint interval in steps (a checkpoint is also written at the end).
    fn checkpoint_every(&self) -> u32;

    /// The trainable groups, saved with their Adam moments in the checkpoint.
    fn groups(&self) -> Vec<&ParamGroup>;

    /// Computes the loss of step `step` and the gradients of every group; moves nothing.
    fn step(&mut self, step: u32) -> Result<StepLoss, FitError>;

    /// The first non-finite gradient, described for the user ("the gradient of …").
    fn first_non_finite_grad(&self) -> Option<String>;

    /// Applies the gradients (an Adam step at `step`) and whatever follows a step.
    fn update(&mut self, step: u32, adam: &Adam);

    /// Gaussians in the model now.
    fn gaussians(&self) -> usize;

    /// State beyond the groups that a checkpoint keeps: tensors and metadata fields.
    fn extra_state(&self) -> (Vec<NamedTensor>, Vec<(&'static str, serde_json::Value)>) {
        (Vec::new(), Vec::new())
    }

    /// Restores the groups (see [`restore_groups`]) and any extra state from `c`.
    fn restore(
        &mut self,
        c: &Checkpoint,
        group_steps: &BTreeMap<String, u32>,
    ) -> Result<(), FitError>;
}

/// Restores each group of `groups` (values, moments, step count) from `c`; each must
/// have the rows it has now (a stage whose size comes from the checkpoint reshapes its
/// groups first).
pub fn restore_groups(
    c: &Checkpoint,
    groups: Vec<&mut ParamGroup>,
    group_steps: &BTreeMap<String, u32>,
) -> Result<(), FitError> {
    for g in groups {
        let steps = *group_steps
            .get(&g.name)
            .ok_or_else(|| c.error(format!("no step count for {}", g.name)))?;
        let rows = g.rows();
        g.restore(&c.file, rows, steps)?;
    }
    Ok(())
}

/// Where a stage runs and who watches it.
pub struct RunOptions<'a> {
    /// The asset folder: the checkpoint goes here.
    pub dir: &'a Path,
    /// Continue from the checkpoint there, if there is one.
    pub resume: bool,
    /// The configuration a checkpoint must have been written with.
    pub config: &'a FitConfig,
    /// Sees every step; `ControlFlow::Break` stops the run (the last checkpoint stays
    /// valid for `--resume`).
    pub progress: &'a mut dyn FnMut(&StepReport) -> ControlFlow<()>,
}

impl RunOptions<'_> {
    /// The same options for one of several runs in a row (a stage's re-fits, the
    /// rigid-mode finish).
    pub fn reborrow(&mut self) -> RunOptions<'_> {
        RunOptions {
            dir: self.dir,
            resume: self.resume,
            config: self.config,
            progress: &mut *self.progress,
        }
    }
}

/// What a finished run leaves besides the stage's own state.
#[derive(Clone, Debug)]
pub struct Trained {
    pub history: Vec<HistoryEntry>,
    /// Wall time of the stage, over every resumed run.
    pub seconds: f64,
    /// Whether the run continued from a checkpoint.
    pub resumed_from: Option<u32>,
}

/// Runs (or resumes) `stage` to its last step.
pub fn run<S: Stage>(stage: &mut S, options: RunOptions) -> Result<Trained, FitError> {
    let RunOptions {
        dir,
        resume,
        config,
        progress,
    } = options;
    let name = stage.name();
    let path = dir.join(checkpoint_file(name));
    let steps = stage.steps();
    let resumed = resume && path.exists();
    let (first, mut history, seconds_before) = if resumed {
        let c = Checkpoint::open(&path, name, config)?;
        let group_steps: BTreeMap<String, u32> = c.field("group_steps")?;
        stage.restore(&c, &group_steps)?;
        let step: u32 = c.field("step")?;
        if step > steps {
            return Err(c.error(format!("is at step {step} of a {steps}-step stage")));
        }
        tracing::info!(
            "resuming the {} stage at step {step} from {}",
            name,
            path.display()
        );
        (step, c.field("history")?, c.field::<f64>("seconds")?)
    } else {
        if resume {
            tracing::warn!(
                "--resume: no checkpoint at {}; the {} stage starts afresh",
                path.display(),
                name
            );
        }
        (0, Vec::new(), 0.0)
    };
    let mut last_good = resumed.then_some(first);
    let adam = Adam::default();
    let start = Instant::now();
    let seconds = |start: &Instant| seconds_before + start.elapsed().as_secs_f64();

    for step in first..steps {
        let StepLoss {
            loss,
            reference_mse,
        } = stage.step(step)?;
        let bad = if !loss.is_finite() {
            Some(format!("the loss ({loss})"))
        } else {
            stage.first_non_finite_grad()
        };
        if let Some(what) = bad {
            return Err(FitError::NonFinite {
                step,
                what,
                checkpoint: left_behind(name, last_good, &path),
            });
        }
        stage.update(step, &adam);
        let entry = HistoryEntry {
            step,
            loss,
            psnr: psnr(reference_mse),
            gaussians: stage.gaussians(),
        };
        history.push(entry);
        let done = step + 1;
        if done % stage.checkpoint_every() == 0 || done == steps {
            save(stage, &path, config, done, &history, seconds(&start))?;
            last_good = Some(done);
        }
        let report = StepReport {
            step: done,
            steps,
            loss,
            psnr_reference: entry.psnr,
            gaussians: entry.gaussians,
        };
        if progress(&report).is_break() {
            return Err(FitError::Interrupted {
                step: done,
                checkpoint: last_good,
            });
        }
    }
    Ok(Trained {
        history,
        seconds: seconds(&start),
        resumed_from: resumed.then_some(first),
    })
}

fn save<S: Stage>(
    stage: &S,
    path: &Path,
    config: &FitConfig,
    step: u32,
    history: &[HistoryEntry],
    seconds: f64,
) -> Result<(), FitError> {
    let groups = stage.groups();
    let mut tensors: Vec<NamedTensor> = groups.iter().flat_map(|g| g.to_tensors()).collect();
    let group_steps: BTreeMap<&str, u32> =
        groups.iter().map(|g| (g.name.as_str(), g.steps)).collect();
    let (extra_tensors, extra_fields) = stage.extra_state();
    tensors.extend(extra_tensors);
    let mut fields = vec![
        ("step", value(step)),
        ("group_steps", value(group_steps)),
        ("seconds", value(seconds)),
        ("history", value(history)),
    ];
    fields.extend(extra_fields);
    checkpoint::save(path, stage.name(), config, &tensors, &fields)
}

/// What a stopped stage leaves: its last good checkpoint, or that it wrote none.
fn left_behind(name: &str, last_good: Option<u32>, path: &Path) -> String {
    match last_good {
        Some(s) => format!(
            "The last good checkpoint (step {s}) is kept at {}.",
            path.display()
        ),
        None => format!(
            "No {name} checkpoint was written yet; the asset's earlier stages are untouched."
        ),
    }
}
