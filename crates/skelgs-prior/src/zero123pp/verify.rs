//! `skelgs prior verify` on a Zero123++ fixture folder (`model/`, `input.png`,
//! `case.json`, `expected.safetensors`, as `tools/make_zero123pp_fixture.py` writes):
//! the pipeline is run on the input with the reference run's recorded noise, and every
//! traced intermediate is compared as `max|got − expected| / max|expected|`.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

use super::{composite_on_grey, Generate, Noise, Trace, Zero123pp};
use crate::weights::load_err;
use crate::zero123::verify::{relative_error, Check};
use crate::{run_err, PriorError};

/// Tolerances (relative to the largest expected magnitude) of our f32 run against the
/// float64 reference, about ten times the errors measured: the processors are exact up
/// to f32 rounding (measured 0); the towers and VAE latents carry f32 accumulation
/// (≤ 5e-7); the UNet adds diffusers' f32 timestep embedding (≤ 1.2e-6 at step 0); the
/// steps and the decoder add the scheduler's f32 arithmetic (≤ 6e-6 on the grid).
fn tolerance(key: &str) -> f64 {
    match key {
        "token_ids" => 0.0,
        k if k.starts_with("pixels.") => 1e-6,
        k if k.starts_with("schedule.") || k == "sigmas" || k == "timesteps" => 2e-6,
        "cond_lat" | "negative_lat" | "image_embeds" | "text_embeds" => 5e-6,
        k if k.starts_with("step0.") => 1e-5,
        _ => 2e-5,
    }
}

/// The recorded draws, replayed in order; a draw of another shape is an error (the
/// pipeline's order differs from the reference's).
struct Recorded {
    draws: Vec<Tensor>,
    next: usize,
}

impl Noise for Recorded {
    fn normal(&mut self, shape: &[usize], _: &Device) -> Result<Tensor, PriorError> {
        let t = self.draws.get(self.next).ok_or_else(|| {
            PriorError::Run(format!(
                "draw {} of {shape:?}: the reference made only {}",
                self.next,
                self.draws.len()
            ))
        })?;
        if t.dims() != shape {
            return Err(PriorError::Run(format!(
                "draw {} is {shape:?} here and {:?} in the reference",
                self.next,
                t.dims()
            )));
        }
        self.next += 1;
        Ok(t.clone())
    }
}

/// Runs the fixture's case; returns one check per compared tensor. The model is loaded in
/// f32 on every device, as in [`crate::zero123::verify::verify`].
pub fn verify(folder: &Path, device: &Device) -> Result<Vec<Check>, PriorError> {
    let model: Zero123pp = super::load::load(&folder.join("model"), device, DType::F32)?;
    let case_path = folder.join("case.json");
    let case: serde_json::Value = crate::zero123::load::read_config(&case_path)?;
    let expected_path = folder.join("expected.safetensors");
    let expected: HashMap<String, Tensor> = candle_core::safetensors::load(&expected_path, device)
        .map_err(|e| load_err(&expected_path, e))?;
    let num = |k: &str| {
        case[k]
            .as_f64()
            .ok_or_else(|| load_err(&case_path, format!("has no number \"{k}\"")))
    };
    let opts = Generate {
        steps: num("steps")? as usize,
        guidance: num("guidance")?,
        width: num("width")? as usize,
        height: num("height")? as usize,
    };
    let n_draws = case["noise_draws"].as_array().map_or(0, |a| a.len());
    let draws = (0..n_draws)
        .map(|i| {
            expected
                .get(&format!("noise.{i}"))
                .cloned()
                .ok_or_else(|| load_err(&expected_path, format!("tensor noise.{i} is missing")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let input = expected
        .get("input_rgba")
        .ok_or_else(|| load_err(&expected_path, "tensor input_rgba is missing"))?;
    let (h, w, _) = input.dims3().map_err(run_err)?;
    let rgba: Vec<u8> = input
        .flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .map_err(run_err)?
        .iter()
        .map(|&v| v as u8)
        .collect();
    let rgb = composite_on_grey(&rgba);
    let mut trace = Trace::new();
    let mut noise = Recorded { draws, next: 0 };
    model.generate(
        (&rgb, w, h),
        &opts,
        &mut noise,
        Some(&mut trace),
        &mut |_, _| {},
    )?;
    if noise.next != n_draws {
        return Err(PriorError::Run(format!(
            "the run made {} draws, the reference {n_draws}",
            noise.next
        )));
    }

    // The schedules of the three spacings (the scheduler alone).
    let mut checks = Vec::new();
    let sched_path = folder.join("model/scheduler/scheduler_config.json");
    let mut cfg: super::scheduler::EulerConfig = crate::zero123::load::read_config(&sched_path)?;
    for spacing in ["linspace", "leading", "trailing"] {
        let key = format!("schedule.{spacing}.timesteps");
        if !expected.contains_key(&key) {
            continue;
        }
        cfg.timestep_spacing = spacing.into();
        let s = super::EulerAncestral::new(&cfg, &sched_path)?.schedule(7)?;
        let as_tensor = |v: &[f64]| Tensor::new(v, device).map_err(run_err);
        trace.insert(key, as_tensor(&s.timesteps)?);
        trace.insert(format!("schedule.{spacing}.sigmas"), as_tensor(&s.sigmas)?);
        trace.insert(
            format!("schedule.{spacing}.init_noise_sigma"),
            as_tensor(&[s.init_noise_sigma])?,
        );
    }
    let as_f32 = |v: Vec<f32>| Tensor::new(v, device).map_err(run_err);
    trace.insert(
        "token_ids".into(),
        as_f32(model.tokens.iter().map(|&t| t as f32).collect())?,
    );
    let s = model.scheduler.schedule(opts.steps)?;
    trace.insert(
        "timesteps".into(),
        as_f32(s.timesteps.iter().map(|&t| t as f32).collect())?,
    );
    trace.insert(
        "sigmas".into(),
        as_f32(s.sigmas.iter().map(|&t| t as f32).collect())?,
    );
    let mut keys: Vec<&String> = expected
        .keys()
        .filter(|k| !k.starts_with("noise.") && k.as_str() != "input_rgba")
        .collect();
    keys.sort();
    for key in keys {
        let got = trace.get(key.as_str()).ok_or_else(|| {
            PriorError::Run(format!(
                "the run did not produce {key}, which the fixture has"
            ))
        })?;
        let want = &expected[key.as_str()];
        if got.elem_count() != want.elem_count() {
            return Err(PriorError::Run(format!(
                "{key}: {:?} here, {:?} in the fixture",
                got.dims(),
                want.dims()
            )));
        }
        checks.push(Check {
            name: key.clone(),
            rel: relative_error(got, want)?,
            tolerance: tolerance(key),
        });
    }
    Ok(checks)
}
