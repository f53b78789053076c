//! `skelgs prior`: the diffusion prior's tools.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};

#[derive(Subcommand, Debug)]
pub enum PriorCommand {
    /// Recompute every case of a fixture-layout folder (a zero123 model plus cases.json
    /// and expected.safetensors) and print each output's relative error; exit 1 when one
    /// is above its tolerance. Proves a port or a converted checkpoint.
    Verify(VerifyArgs),
}

#[derive(Args, Debug)]
pub struct VerifyArgs {
    /// The folder.
    pub folder: PathBuf,
    /// Where to run: cpu, or cuda (a build with the `cuda` feature).
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: crate::fit_cmd::Device,
}

pub fn run(cmd: &PriorCommand) -> Result<()> {
    match cmd {
        PriorCommand::Verify(args) => verify(args),
    }
}

#[cfg(feature = "zero123")]
fn verify(args: &VerifyArgs) -> Result<()> {
    use skelgs_prior::zero123::{device, verify::verify};
    let device = device(args.device.name())?;
    let checks = verify(&args.folder, &device)?;
    println!("{:<42} {:>10} {:>10}", "output", "rel error", "tolerance");
    for c in &checks {
        println!(
            "{:<42} {:>10.2e} {:>10.0e} {}",
            c.name,
            c.rel,
            c.tolerance,
            if c.passed() { "ok" } else { "FAIL" }
        );
    }
    let failed = checks.iter().filter(|c| !c.passed()).count();
    if failed > 0 {
        anyhow::bail!(
            "{failed} of {} outputs are above their tolerance",
            checks.len()
        );
    }
    println!("all {} outputs within tolerance", checks.len());
    Ok(())
}

#[cfg(not(feature = "zero123"))]
fn verify(_: &VerifyArgs) -> Result<()> {
    anyhow::bail!("this skelgs was built without the zero123 feature: cargo build --release --features zero123")
}
