#![allow(dead_code)]
//! What the fit tests share.

/// `skelgs synth SUBJECT --seed SEED --frames FRAMES --size SIZE` into `dir`.
pub fn synth(
    subject: &str,
    seed: u64,
    frames: usize,
    size: u32,
    dir: &std::path::Path,
) -> skelgs_core::dataset::Dataset {
    let options = skelgs_synth::dataset::SynthOptions {
        frames,
        size,
        ..skelgs_synth::dataset::SynthOptions::default()
    };
    let subject = skelgs_synth::subjects::Subject::build(subject, seed).unwrap();
    skelgs_synth::dataset::synthesize(&subject, &options, dir, &|| {}).unwrap()
}

/// A stand-in prior whose SDS gradient is the image itself (it pulls every SDS view
/// towards black) and which records what it was conditioned on and shown.
pub struct Darken {
    pub size: usize,
    pub conditioned: Vec<(skelgs_prior::InputKey, skelgs_prior::ViewAngles, usize)>,
    pub calls: Vec<(skelgs_prior::ViewAngles, skelgs_prior::InputKey)>,
    pub fail_at: Option<usize>,
}

impl Darken {
    pub fn new(size: usize) -> Darken {
        Darken {
            size,
            conditioned: Vec::new(),
            calls: Vec::new(),
            fail_at: None,
        }
    }
}

impl skelgs_prior::Guidance for Darken {
    fn image_size(&self) -> usize {
        self.size
    }

    fn is_conditioned(&self, input: skelgs_prior::InputKey) -> bool {
        self.conditioned.iter().any(|c| c.0 == input)
    }

    fn condition(
        &mut self,
        input: skelgs_prior::InputKey,
        angles: skelgs_prior::ViewAngles,
        rgb_u8: &[u8],
        width: usize,
        height: usize,
    ) -> Result<(), skelgs_prior::PriorError> {
        assert_eq!(rgb_u8.len(), 3 * width * height);
        self.conditioned.push((input, angles, width));
        Ok(())
    }

    fn sds(
        &mut self,
        rendered: &skelgs_prior::Image,
        camera: skelgs_prior::ViewAngles,
        input: skelgs_prior::InputKey,
        _progress: f32,
        _seed: u64,
    ) -> Result<skelgs_prior::SdsGradient, skelgs_prior::PriorError> {
        assert_eq!((rendered.width, rendered.height), (self.size, self.size));
        assert!(
            self.is_conditioned(input),
            "{input:?} was not conditioned on"
        );
        self.calls.push((camera, input));
        if Some(self.calls.len()) == self.fail_at {
            return Err(skelgs_prior::PriorError::Run("out of memory".into()));
        }
        Ok(skelgs_prior::SdsGradient {
            image: rendered.data.iter().map(|v| 1e3 * v).collect(),
            loss: 0.0,
            timestep: 500,
        })
    }
}

/// Stops a fit at `step` of `stage`; otherwise watches quietly.
pub struct StopAt {
    pub stage: Option<skelgs_fit::asset::StageId>,
    pub step: u32,
    current: Option<skelgs_fit::asset::StageId>,
    /// Times `step` of `stage` is let pass before stopping (a stage may train more
    /// than once: the rigid stage's re-fits count their steps from 0 again).
    pass: u32,
}

impl StopAt {
    pub fn new(stage: Option<skelgs_fit::asset::StageId>, step: u32) -> StopAt {
        StopAt::nth(stage, step, 0)
    }

    /// Stops at the `pass + 1`-th time `stage` reaches `step`.
    #[allow(dead_code)]
    pub fn nth(stage: Option<skelgs_fit::asset::StageId>, step: u32, pass: u32) -> StopAt {
        StopAt {
            stage,
            step,
            current: None,
            pass,
        }
    }
}

impl skelgs_fit::pipeline::Observer for StopAt {
    fn stage_started(&mut self, stage: skelgs_fit::asset::StageId, _steps: u32) {
        self.current = Some(stage);
    }

    fn step(&mut self, r: &skelgs_fit::trainer::StepReport) -> std::ops::ControlFlow<()> {
        if self.current.is_some() && self.current == self.stage && r.step == self.step {
            if self.pass == 0 {
                return std::ops::ControlFlow::Break(());
            }
            self.pass -= 1;
        }
        std::ops::ControlFlow::Continue(())
    }
}

/// Fits `dataset` (at `data`) into `dir` with `mode`'s stages through the library
/// pipeline, canonical frame `frame`, stopping where `stop` says.
#[allow(dead_code)]
pub fn fit_asset(
    data: &std::path::Path,
    dataset: &skelgs_core::dataset::Dataset,
    dir: &std::path::Path,
    config: &skelgs_fit::config::FitConfig,
    mode: skelgs_fit::pipeline::Mode,
    frame: usize,
    resume: bool,
    stop: &mut StopAt,
) -> Result<skelgs_fit::asset::Asset, skelgs_fit::FitError> {
    skelgs_fit::pipeline::Pipeline::new(data, dataset, dir, config, mode, Some(frame), resume)?
        .run(&[], stop)?;
    skelgs_fit::asset::Asset::load(dir)
}
