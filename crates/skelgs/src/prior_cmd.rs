//! `skelgs prior`: the diffusion prior's tools.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};

#[derive(Subcommand, Debug)]
pub enum PriorCommand {
    /// Recompute every case of a fixture-layout folder and print each output's relative
    /// error; exit 1 when one is above its tolerance. Proves a port or a converted
    /// checkpoint. Two layouts: a zero123 model plus cases.json and
    /// expected.safetensors, or a Zero123++ fixture (model/, case.json,
    /// expected.safetensors, as tools/make_zero123pp_fixture.py writes).
    Verify(VerifyArgs),
}

#[derive(Args, Debug)]
pub struct VerifyArgs {
    /// The folder.
    pub folder: PathBuf,
    /// Where to run: cpu, or cuda (a build with the `cuda` feature). The model runs in
    /// f32 on either, whose tolerances the fixtures state (a fit on CUDA uses f16).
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
    let checks = if args.folder.join("case.json").is_file() {
        skelgs_prior::zero123pp::verify::verify(&args.folder, &device)?
    } else {
        verify(&args.folder, &device)?
    };
    let rows: Vec<(&str, f64, f64)> = checks
        .iter()
        .map(|c| (c.name.as_str(), c.rel, c.tolerance))
        .collect();
    print_checks(&rows)
}

/// The table of a `verify` command: each output's relative error against its
/// tolerance; an error when one is above it (or not a number).
#[cfg(any(feature = "zero123", feature = "metrics"))]
pub fn print_checks(rows: &[(&str, f64, f64)]) -> Result<()> {
    let width = rows
        .iter()
        .map(|r| r.0.chars().count())
        .max()
        .unwrap_or(0)
        .max(6);
    println!(
        "{:<width$} {:>10} {:>10}",
        "output", "rel error", "tolerance"
    );
    let mut failed = 0;
    for &(name, error, tolerance) in rows {
        let passed = error <= tolerance;
        failed += usize::from(!passed);
        let verdict = if passed { "ok" } else { "FAIL" };
        println!("{name:<width$} {error:>10.2e} {tolerance:>10.0e} {verdict}");
    }
    if failed > 0 {
        anyhow::bail!(
            "{failed} of {} outputs are above their tolerance",
            rows.len()
        );
    }
    println!("all {} outputs within tolerance", rows.len());
    Ok(())
}

#[cfg(not(feature = "zero123"))]
fn verify(_: &VerifyArgs) -> Result<()> {
    anyhow::bail!("this skelgs was built without the zero123 feature: cargo build --release --features zero123")
}
