//! `skelgs synth`: a procedural rigged subject rendered into a dataset with ground truth.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use skelgs_synth::dataset::{synthesize, SynthOptions, MAX_FPS, MIN_FPS};
use skelgs_synth::raster::RenderOptions;
use skelgs_synth::subjects::{Subject, SUBJECTS};

use crate::values::{self, Interval};

#[derive(Args, Debug)]
pub struct SynthArgs {
    /// The subject.
    #[arg(value_parser = clap::builder::PossibleValuesParser::new(SUBJECTS))]
    pub subject: String,
    /// Output dataset folder (replaced if it is an earlier dataset).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Number of frames.
    #[arg(long, default_value_t = 32, value_parser = clap::value_parser!(u32).range(1..=10000))]
    pub frames: u32,
    /// Width and height of every view in pixels.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u32).range(16..=4096))]
    pub size: u32,
    /// Frames per second, in [0.001, 10000] (every dataset's range): the motion is
    /// defined in seconds.
    #[arg(long, default_value_t = 16.0, allow_negative_numbers = true,
          value_parser = values::number::<f32>(Interval::closed(MIN_FPS as f64, MAX_FPS as f64)))]
    pub fps: f32,
    /// Seed of the colours, girth and motion variation.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Antialiasing samples per pixel along each axis.
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..=16))]
    pub supersample: u32,
}

pub fn run(args: &SynthArgs) -> Result<()> {
    let subject = Subject::build(&args.subject, args.seed).expect("clap checked the name");
    let options = SynthOptions {
        frames: args.frames as usize,
        size: args.size,
        fps: args.fps,
        seed: args.seed,
        render: RenderOptions {
            supersample: args.supersample,
            ..RenderOptions::default()
        },
    };
    let views = skelgs_synth::dataset::dataset_views(args.size).len();
    let images = views * options.frames;
    let bar = crate::progress::bar(images as u64, &format!("synth {}", subject.name), "images");
    let start = Instant::now();
    let dataset = synthesize(&subject, &options, &args.out, &|| bar.inc(1))
        .with_context(|| format!("writing the {} dataset", subject.name))?;
    bar.finish_and_clear();
    let seconds = start.elapsed().as_secs_f64();
    println!(
        "wrote {}: {} ({} joints, {} triangles), {} frames x {} views at {}x{} in {:.2} s ({:.1} ms per image)",
        dataset.dir.display(),
        subject.name,
        subject.skeleton.len(),
        subject.body.mesh.triangles.len(),
        options.frames,
        views,
        args.size,
        args.size,
        seconds,
        1e3 * seconds / images as f64
    );
    Ok(())
}
