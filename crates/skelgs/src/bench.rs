//! `skelgs bench`: speed measurements (never asserted in tests).

use std::time::Instant;

use anyhow::Result;
use clap::{Args, Subcommand};
use glam::Vec3;
use rayon::prelude::*;
use skelgs_render::{Gradients, Rasterizer};

use crate::scene_args::SceneArgs;

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Forward and backward time of the rasterizer: V views per step, rendered in parallel.
    Render(BenchRenderArgs),
}

#[derive(Args, Debug)]
pub struct BenchRenderArgs {
    #[command(flatten)]
    pub scene: SceneArgs,
    /// Views per step, on an orbit evenly spaced in azimuth (a training step of a later
    /// stage renders the reference and anchor views together).
    #[arg(long, default_value_t = 1)]
    pub views: usize,
    /// Timed steps (after two warm-up steps).
    #[arg(long, default_value_t = 20)]
    pub iters: usize,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

pub fn run(cmd: &BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Render(args) => bench_render(args),
    }
}

fn bench_render(args: &BenchRenderArgs) -> Result<()> {
    anyhow::ensure!(
        args.views >= 1 && args.iters >= 1,
        "--views and --iters must be at least 1"
    );
    let g = args.scene.gaussians()?;
    let cameras = (0..args.views)
        .map(|v| {
            args.scene
                .camera
                .camera(360.0 * v as f32 / args.views as f32)
        })
        .collect::<Result<Vec<_>>>()?;
    let mut views: Vec<(Rasterizer, Gradients)> = cameras
        .iter()
        .map(|_| (Rasterizer::new(), Gradients::zeros_like(&g)))
        .collect();
    // A dense upstream gradient, like an L2 loss's.
    let d: Vec<(Vec<f32>, Vec<f32>)> = cameras
        .iter()
        .map(|c| {
            let n = c.pixel_count();
            (
                (0..3 * n).map(|i| ((i % 7) as f32 - 3.0) * 0.1).collect(),
                (0..n).map(|i| ((i % 5) as f32 - 2.0) * 0.1).collect(),
            )
        })
        .collect();
    let bg = Vec3::ONE;
    let mut total = Gradients::zeros_like(&g);
    let (mut fwd, mut bwd, mut intersections) = (0.0f64, 0.0f64, 0usize);
    for iter in 0..args.iters + 2 {
        let t0 = Instant::now();
        views
            .par_iter_mut()
            .zip(&cameras)
            .for_each(|((r, _), cam)| {
                r.forward(&g, cam, bg);
            });
        let t1 = Instant::now();
        views
            .par_iter_mut()
            .zip(&d)
            .for_each(|((r, grads), (di, da))| {
                grads.reset(&g);
                r.backward(&g, di, da, grads);
            });
        total.reset(&g);
        for (_, grads) in &views {
            total.add(grads);
        }
        let t2 = Instant::now();
        if iter >= 2 {
            fwd += (t1 - t0).as_secs_f64() * 1e3;
            bwd += (t2 - t1).as_secs_f64() * 1e3;
            intersections += views
                .iter()
                .map(|(r, _)| r.bins.intersections())
                .sum::<usize>();
        }
    }
    let iters = args.iters as f64;
    let (forward_ms, backward_ms) = (fwd / iters, bwd / iters);
    let fps = 1e3 * args.views as f64 / forward_ms;
    let per_frame = intersections as f64 / (iters * args.views as f64);
    let (w, h) = (cameras[0].width, cameras[0].height);
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "forward_ms": forward_ms, "backward_ms": backward_ms, "fps": fps,
                "gaussians": g.len(), "intersections": per_frame.round() as u64,
                "views": args.views, "width": w, "height": h, "iters": args.iters,
                "threads": rayon::current_num_threads(),
            })
        );
    } else {
        println!(
            "{} Gaussians, {w}x{h}, {} view(s) per step, {} threads, {} steps",
            g.len(),
            args.views,
            rayon::current_num_threads(),
            args.iters
        );
        println!("forward   {forward_ms:9.2} ms per step  ({fps:.1} frames/s)");
        println!("backward  {backward_ms:9.2} ms per step");
        println!("total     {:9.2} ms per step", forward_ms + backward_ms);
        println!("tile intersections per frame: {}", per_frame.round());
    }
    Ok(())
}
