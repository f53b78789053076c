//! `skelgs asset check`: validate an asset folder.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::{Args, Subcommand};

#[derive(Subcommand, Debug)]
pub enum AssetCommand {
    /// Validate versions, shapes, finite values, the skeleton's tree and the stages;
    /// print every problem, each naming its file; exit 1 when there is one.
    Check(CheckArgs),
}

#[derive(Args, Debug)]
pub struct CheckArgs {
    /// The asset folder.
    pub asset: PathBuf,
}

pub fn run(cmd: &AssetCommand) -> Result<()> {
    match cmd {
        AssetCommand::Check(args) => {
            let (problems, summary) = skelgs_fit::asset_check::check(&args.asset);
            for p in &problems {
                eprintln!("error: {p}");
            }
            if !problems.is_empty() {
                bail!("{}: {} problem(s)", args.asset.display(), problems.len());
            }
            let s = summary.expect("a valid asset has a summary");
            println!(
                "{}: valid asset: {} Gaussians, {} joints, {} frames, field of {} parameters, stages {}",
                args.asset.display(),
                s.gaussians,
                s.joints,
                s.frames,
                s.field_parameters,
                s.stages.join(",")
            );
            Ok(())
        }
    }
}
