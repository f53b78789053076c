//! `skelgs eval`: novel-view quality of an asset on a dataset's eval views.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;
use skelgs_core::dataset::Dataset;
use skelgs_core::io;
use skelgs_fit::asset::Asset;
use skelgs_fit::eval::evaluate;

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// The asset folder.
    pub asset: PathBuf,
    /// The dataset whose eval views to score against.
    pub dataset: PathBuf,
    /// Also write the report as JSON.
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
}

pub fn run(args: &EvalArgs) -> Result<()> {
    let asset = Asset::load(&args.asset)?;
    let ds = Dataset::open(&args.dataset)?;
    let frame = asset.manifest.canonical_frame;
    if frame >= ds.info.frames {
        bail!(
            "the asset's frame {frame} is beyond {} ({} frames): is it the dataset the asset was fitted to?",
            args.dataset.display(),
            ds.info.frames
        );
    }
    let report = evaluate(&ds, &[frame], |_| asset.canonical.clone())?;
    println!(
        "{:<12} {:>8} {:>8} {:>9}",
        "view", "PSNR", "SSIM", "mask IoU"
    );
    for v in &report.views {
        println!(
            "{:<12} {:>8.2} {:>8.4} {:>9.4}",
            v.view, v.psnr, v.ssim, v.mask_iou
        );
    }
    println!(
        "{:<12} {:>8.2} {:>8.4} {:>9.4}   (frames {:?})",
        "mean", report.psnr, report.ssim, report.mask_iou, report.frames
    );
    if let Some(path) = &args.json {
        io::write_atomic(path, serde_json::to_string_pretty(&report)?.as_bytes())?;
    }
    Ok(())
}
