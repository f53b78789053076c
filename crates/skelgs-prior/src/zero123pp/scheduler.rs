//! diffusers' `EulerAncestralDiscreteScheduler`, as Zero123++ configures it
//! (`scaled_linear` betas, `v_prediction`, usually `trailing` spacing), in float64.
//!
//! σ_t = √((1 − ᾱ_t)/ᾱ_t). The inference timesteps come from the spacing, their σ by
//! linear interpolation in t, with a final σ = 0. A step from σ to σ' predicts x₀
//! (v-prediction: `x₀ = −σ/√(σ²+1)·v + x/(σ²+1)`), moves to σ_down along the ODE
//! direction `(x − x₀)/σ`, and adds fresh noise of size σ_up, where
//! `σ_up = √(σ'²(σ² − σ'²)/σ²)` and `σ_down = √(σ'² − σ_up²)`.

use std::path::Path;

use serde::Deserialize;

use crate::weights::load_err;
use crate::zero123::load::alphas_cumprod_of;
use crate::PriorError;

fn beta_start() -> f64 {
    0.0001
}
fn beta_end() -> f64 {
    0.02
}
fn linear() -> String {
    "linear".into()
}
fn train_steps() -> usize {
    1000
}
fn epsilon() -> String {
    "epsilon".into()
}
fn linspace() -> String {
    "linspace".into()
}

/// `scheduler_config.json`, with the class's own defaults for absent keys.
#[derive(Clone, Debug, Deserialize)]
pub struct EulerConfig {
    #[serde(default = "beta_start")]
    pub beta_start: f64,
    #[serde(default = "beta_end")]
    pub beta_end: f64,
    #[serde(default = "linear")]
    pub beta_schedule: String,
    #[serde(default = "train_steps")]
    pub num_train_timesteps: usize,
    #[serde(default = "epsilon")]
    pub prediction_type: String,
    #[serde(default = "linspace")]
    pub timestep_spacing: String,
    #[serde(default)]
    pub steps_offset: usize,
    #[serde(default)]
    pub rescale_betas_zero_snr: bool,
    #[serde(default)]
    pub trained_betas: Option<serde_json::Value>,
}

/// What the model predicts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Prediction {
    Epsilon,
    V,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Spacing {
    Linspace,
    Leading,
    Trailing,
}

/// The scheduler's fixed part: σ of every training timestep.
#[derive(Clone, Debug)]
pub struct EulerAncestral {
    pub prediction: Prediction,
    pub spacing: Spacing,
    steps_offset: usize,
    /// σ_t for t = 0…T−1.
    sigmas: Vec<f64>,
}

/// One inference schedule: timesteps and their σ, with σ = 0 appended.
#[derive(Clone, Debug, PartialEq)]
pub struct Schedule {
    pub timesteps: Vec<f64>,
    pub sigmas: Vec<f64>,
    /// The initial latent's standard deviation.
    pub init_noise_sigma: f64,
}

impl EulerAncestral {
    /// From a `scheduler_config.json` (`path` names it in errors).
    pub fn new(cfg: &EulerConfig, path: &Path) -> Result<EulerAncestral, PriorError> {
        if cfg.rescale_betas_zero_snr {
            return Err(load_err(path, "rescale_betas_zero_snr is not supported"));
        }
        if cfg.trained_betas.as_ref().is_some_and(|b| !b.is_null()) {
            return Err(load_err(path, "trained_betas is not supported"));
        }
        let alphas_cumprod = alphas_cumprod_of(
            &cfg.beta_schedule,
            (cfg.beta_start, cfg.beta_end),
            cfg.num_train_timesteps,
            path,
        )?;
        let prediction = match cfg.prediction_type.as_str() {
            "v_prediction" => Prediction::V,
            "epsilon" => Prediction::Epsilon,
            other => {
                return Err(load_err(
                    path,
                    format!("prediction_type \"{other}\" is not supported"),
                ))
            }
        };
        let spacing = match cfg.timestep_spacing.as_str() {
            "linspace" => Spacing::Linspace,
            "leading" => Spacing::Leading,
            "trailing" => Spacing::Trailing,
            other => {
                return Err(load_err(
                    path,
                    format!("timestep_spacing \"{other}\" is not supported"),
                ))
            }
        };
        let sigmas = alphas_cumprod
            .iter()
            .map(|a| ((1.0 - a) / a).sqrt())
            .collect();
        Ok(EulerAncestral {
            prediction,
            spacing,
            steps_offset: cfg.steps_offset,
            sigmas,
        })
    }

    /// The schedule of `steps` inference steps (1 ≤ steps ≤ T).
    pub fn schedule(&self, steps: usize) -> Result<Schedule, PriorError> {
        let t_max = self.sigmas.len();
        if steps == 0 || steps > t_max {
            return Err(PriorError::Run(format!(
                "{steps} steps: the scheduler takes 1 to {t_max}"
            )));
        }
        // Timesteps are float32 in diffusers; rounding here keeps the same values.
        let round32 = |x: f64| x as f32 as f64;
        let timesteps: Vec<f64> = match self.spacing {
            Spacing::Linspace => (0..steps)
                .rev()
                .map(|i| {
                    let t = if steps == 1 {
                        0.0
                    } else {
                        (t_max - 1) as f64 * i as f64 / (steps - 1) as f64
                    };
                    round32(t)
                })
                .collect(),
            Spacing::Leading => {
                let ratio = t_max / steps;
                (0..steps)
                    .rev()
                    .map(|i| (i * ratio + self.steps_offset) as f64)
                    .collect()
            }
            Spacing::Trailing => {
                let ratio = t_max as f64 / steps as f64;
                // numpy's arange(T, 0, −ratio), rounded half to even, minus one.
                (0..steps)
                    .map(|i| (t_max as f64 - i as f64 * ratio).round_ties_even() - 1.0)
                    .collect()
            }
        };
        let mut sigmas: Vec<f64> = timesteps.iter().map(|&t| self.sigma_at(t)).collect();
        let max = sigmas.iter().cloned().fold(0.0, f64::max);
        sigmas.push(0.0);
        let init_noise_sigma = match self.spacing {
            Spacing::Linspace | Spacing::Trailing => max,
            Spacing::Leading => (max * max + 1.0).sqrt(),
        };
        Ok(Schedule {
            timesteps,
            sigmas,
            init_noise_sigma,
        })
    }

    /// σ at a (possibly fractional) timestep, linear between integers, clamped.
    fn sigma_at(&self, t: f64) -> f64 {
        let last = self.sigmas.len() - 1;
        let t = t.clamp(0.0, last as f64);
        let i = (t.floor() as usize).min(last);
        let f = t - i as f64;
        if i == last {
            self.sigmas[last]
        } else {
            self.sigmas[i] * (1.0 - f) + self.sigmas[i + 1] * f
        }
    }

    /// The coefficients of one step from σ to σ': `x' = a·x + b·model_output + σ_up·z`.
    pub fn step_coefficients(&self, sigma: f64, sigma_next: f64) -> (f64, f64, f64) {
        let s2 = sigma * sigma;
        let up = (sigma_next * sigma_next * (s2 - sigma_next * sigma_next) / s2).sqrt();
        let down = (sigma_next * sigma_next - up * up).max(0.0).sqrt();
        let dt = down - sigma;
        // x₀ = c_out·m + c_skip·x; x' = x + (x − x₀)/σ·dt.
        let (c_out, c_skip) = match self.prediction {
            Prediction::V => (-sigma / (s2 + 1.0).sqrt(), 1.0 / (s2 + 1.0)),
            Prediction::Epsilon => (-sigma, 1.0),
        };
        let a = 1.0 + (1.0 - c_skip) / sigma * dt;
        let b = -c_out / sigma * dt;
        (a, b, up)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scheduler(spacing: &str) -> EulerAncestral {
        let cfg: EulerConfig = serde_json::from_value(serde_json::json!({
            "beta_start": 0.00085, "beta_end": 0.012, "beta_schedule": "scaled_linear",
            "prediction_type": "v_prediction", "timestep_spacing": spacing, "steps_offset": 1
        }))
        .unwrap();
        EulerAncestral::new(&cfg, Path::new("test")).unwrap()
    }

    #[test]
    fn timesteps_follow_each_spacing() {
        // diffusers' values for 4 steps of 1000.
        let ts = |s: &str| scheduler(s).schedule(4).unwrap().timesteps;
        assert_eq!(ts("trailing"), vec![999.0, 749.0, 499.0, 249.0]);
        assert_eq!(ts("leading"), vec![751.0, 501.0, 251.0, 1.0]);
        assert_eq!(ts("linspace"), vec![999.0, 666.0, 333.0, 0.0]);
    }

    #[test]
    fn a_step_to_sigma_zero_lands_on_the_prediction() {
        // σ' = 0: no noise, and x' = x₀ = c_out·m + c_skip·x.
        let s = scheduler("trailing");
        let sigma = 2.0f64;
        let (a, b, up) = s.step_coefficients(sigma, 0.0);
        assert_eq!(up, 0.0);
        let c_skip = 1.0 / (sigma * sigma + 1.0);
        let c_out = -sigma / (sigma * sigma + 1.0).sqrt();
        assert!((a - c_skip).abs() < 1e-12 && (b - c_out).abs() < 1e-12);
    }

    #[test]
    fn bad_configs_are_named() {
        let bad = |v: serde_json::Value| {
            let cfg: EulerConfig = serde_json::from_value(v).unwrap();
            EulerAncestral::new(&cfg, Path::new("sched.json"))
                .err()
                .unwrap()
                .to_string()
        };
        assert!(bad(serde_json::json!({"prediction_type": "sample"})).contains("sample"));
        assert!(bad(serde_json::json!({"timestep_spacing": "karras"})).contains("karras"));
        assert!(bad(serde_json::json!({"rescale_betas_zero_snr": true})).contains("zero_snr"));
        assert!(scheduler("trailing").schedule(0).is_err());
    }
}
