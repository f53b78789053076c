//! Novel-view evaluation: PSNR, SSIM and mask IoU on the dataset's eval views (never
//! trained on), composited on the dataset background, for the frames an asset covers.

use serde::{Deserialize, Serialize};
use skelgs_core::dataset::Dataset;
use skelgs_core::{Gaussians, Role};
use skelgs_render::loss::{mask_iou, mse, psnr, ssim};
use skelgs_render::Rasterizer;

use crate::FitError;

/// Scores of one view at one frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameScore {
    pub frame: usize,
    pub psnr: f64,
    pub ssim: f64,
    pub mask_iou: f64,
    /// LPIPS and CLIP similarity, where their weights were given (`skelgs eval
    /// --lpips/--clip`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lpips: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clip: Option<f64>,
}

/// Scores of one eval view over the frames.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewScores {
    pub view: String,
    pub psnr: f64,
    pub ssim: f64,
    pub mask_iou: f64,
    #[serde(default, flatten)]
    pub perceptual: Perceptual,
    pub frames: Vec<FrameScore>,
}

/// The paper's metrics (LPIPS ↓, CLIP similarity ↑, FVD ↓), each present where its
/// weights were given.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Perceptual {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lpips: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clip: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fvd: Option<f64>,
}

/// The report of `skelgs eval`: means over eval views and frames, then the details, and
/// where the dataset's true motion is known, the skeleton's error against it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub psnr: f64,
    pub ssim: f64,
    pub mask_iou: f64,
    #[serde(default, flatten)]
    pub perceptual: Perceptual,
    pub frames: Vec<usize>,
    pub views: Vec<ViewScores>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub motion: Option<crate::motion_accuracy::MotionAccuracy>,
}

impl FrameScore {
    /// PSNR, SSIM and mask IoU of one render at `frame` against its target (the
    /// perceptual metrics are filled in later, where computed).
    pub fn measure(
        frame: usize,
        rendered_rgb: &[f32],
        rendered_alpha: &[f32],
        target: &skelgs_core::dataset::Target,
    ) -> FrameScore {
        let (psnr, ssim, mask_iou) = score(rendered_rgb, rendered_alpha, target);
        FrameScore {
            frame,
            psnr,
            ssim,
            mask_iou,
            lpips: None,
            clip: None,
        }
    }
}

impl ViewScores {
    /// A view with no frames scored yet.
    pub fn new(view: String) -> ViewScores {
        ViewScores {
            view,
            psnr: 0.0,
            ssim: 0.0,
            mask_iou: 0.0,
            perceptual: Perceptual::default(),
            frames: Vec::new(),
        }
    }
}

/// Scores one rendered image against its target.
pub fn score(
    rendered_rgb: &[f32],
    rendered_alpha: &[f32],
    target: &skelgs_core::dataset::Target,
) -> (f64, f64, f64) {
    let (w, h) = (target.width as usize, target.height as usize);
    (
        psnr(mse(rendered_rgb, &target.rgb, 0.0, None)),
        ssim(rendered_rgb, &target.rgb, w, h, 3, None),
        mask_iou(rendered_alpha, &target.alpha),
    )
}

/// Evaluates `gaussians_at(frame)` on every eval view of `dataset` at `frames`.
pub fn evaluate(
    dataset: &Dataset,
    frames: &[usize],
    gaussians_at: impl FnMut(usize) -> Gaussians,
) -> Result<EvalReport, FitError> {
    evaluate_observed(dataset, frames, gaussians_at, |_, _, _, _| {})
}

/// [`evaluate`], handing each render and its target to `observe(row, frame, rendered
/// rgb, target)` (`row` indexes the report's views), for the metrics computed outside
/// this crate.
pub fn evaluate_observed(
    dataset: &Dataset,
    frames: &[usize],
    gaussians_at: impl FnMut(usize) -> Gaussians,
    observe: impl FnMut(usize, usize, &[f32], &skelgs_core::dataset::Target),
) -> Result<EvalReport, FitError> {
    let eval_views = dataset.info.views_with_role(Role::Eval);
    if eval_views.is_empty() {
        return Err(FitError::Asset {
            path: dataset.dir.clone(),
            message: "the dataset has no eval views to evaluate on".into(),
        });
    }
    score_views(dataset, &eval_views, frames, gaussians_at, observe)
}

/// The scores on the views a dynamic stage trains on (the reference and the anchors),
/// at `frames`: what a fit can measure of itself without its held-out views.
pub fn evaluate_training_views(
    dataset: &Dataset,
    frames: &[usize],
    gaussians_at: impl FnMut(usize) -> Gaussians,
) -> Result<EvalReport, FitError> {
    let mut views = vec![dataset.info.reference()];
    views.extend(dataset.info.views_with_role(Role::Anchor));
    score_views(dataset, &views, frames, gaussians_at, |_, _, _, _| {})
}

fn score_views(
    dataset: &Dataset,
    view_ids: &[usize],
    frames: &[usize],
    mut gaussians_at: impl FnMut(usize) -> Gaussians,
    mut observe: impl FnMut(usize, usize, &[f32], &skelgs_core::dataset::Target),
) -> Result<EvalReport, FitError> {
    let mut raster = Rasterizer::new();
    let mut views: Vec<ViewScores> = view_ids
        .iter()
        .map(|&v| ViewScores::new(dataset.info.views[v].name.clone()))
        .collect();
    for &frame in frames {
        let g = gaussians_at(frame);
        for (row, (scores, &v)) in views.iter_mut().zip(view_ids).enumerate() {
            let target = dataset.load(v, frame)?;
            let out = raster.forward(&g, &dataset.info.views[v].camera, dataset.info.background);
            observe(row, frame, &out.image, &target);
            scores
                .frames
                .push(FrameScore::measure(frame, &out.image, &out.alpha, &target));
        }
    }
    Ok(summarise(views, frames))
}

/// The report of per-view frame scores: each view's means, then the means over all.
pub fn summarise(mut views: Vec<ViewScores>, frames: &[usize]) -> EvalReport {
    let mean = |xs: &mut dyn Iterator<Item = f64>| {
        let v: Vec<f64> = xs.collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    };
    for s in &mut views {
        s.psnr = mean(&mut s.frames.iter().map(|f| f.psnr));
        s.ssim = mean(&mut s.frames.iter().map(|f| f.ssim));
        s.mask_iou = mean(&mut s.frames.iter().map(|f| f.mask_iou));
    }
    let all = || views.iter().flat_map(|v| v.frames.iter());
    EvalReport {
        psnr: mean(&mut all().map(|f| f.psnr)),
        ssim: mean(&mut all().map(|f| f.ssim)),
        mask_iou: mean(&mut all().map(|f| f.mask_iou)),
        perceptual: Perceptual::default(),
        frames: frames.to_vec(),
        views,
        motion: None,
    }
}
