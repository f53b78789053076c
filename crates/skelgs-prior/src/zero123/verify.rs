//! `skelgs prior verify`: recompute every case of a fixture folder (a model plus
//! `cases.json` and `expected.safetensors`) from its stored inputs and compare each
//! output with `rel = max|got − expected| / max|expected|` against the fixture
//! README's tolerances. UNet-dependent outputs are checked tightly against their
//! `.tanh_gelu` variant (candle's GEGLU uses the tanh GELU) and loosely against the
//! exact value.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use serde_json::Value;

use super::{Conditioning, LoadOptions, Zero123};
use crate::{run_err, PriorError, RelativeCamera};

/// One compared output.
#[derive(Clone, Debug)]
pub struct Check {
    pub name: String,
    pub rel: f64,
    pub tolerance: f64,
}

impl Check {
    pub fn passed(&self) -> bool {
        self.rel <= self.tolerance
    }
}

/// `max|a − b| / max|b|`.
pub fn relative_error(got: &Tensor, expected: &Tensor) -> Result<f64, PriorError> {
    let f = || -> candle_core::Result<f64> {
        let g = got.to_dtype(DType::F64)?.flatten_all()?;
        let e = expected.to_dtype(DType::F64)?.flatten_all()?;
        let diff = (g - &e)?.abs()?.max(0)?.to_scalar::<f64>()?;
        let scale = e.abs()?.max(0)?.to_scalar::<f64>()?;
        Ok(if scale > 0.0 { diff / scale } else { diff })
    };
    f().map_err(run_err)
}

struct Cases {
    expected: HashMap<String, Tensor>,
    cases: Value,
    path: String,
}

impl Cases {
    fn get(&self, key: &str) -> Result<&Tensor, PriorError> {
        self.expected.get(key).ok_or_else(|| PriorError::Load {
            path: self.path.clone(),
            message: format!("tensor {key} is missing"),
        })
    }

    fn field(&self, case: &str, key: &str) -> Result<&Value, PriorError> {
        self.cases["cases"][case]
            .get(key)
            .ok_or_else(|| PriorError::Load {
                path: self.path.clone(),
                message: format!("cases.{case} has no \"{key}\""),
            })
    }

    fn camera(&self, v: &Value) -> RelativeCamera {
        let f = |k: &str| v[k].as_f64().unwrap_or(0.0) as f32;
        RelativeCamera {
            d_polar_deg: f("d_polar_deg"),
            d_azimuth_deg: f("d_azimuth_deg"),
            d_radius: f("d_radius"),
        }
    }
}

/// Runs every case in `folder`; returns the checks (pass or not). The model is loaded in
/// f32 on every device (the tolerances are f32's; a fit on CUDA runs in f16), so on a GPU
/// this checks candle's CUDA kernels against the same references as the CPU.
pub fn verify(folder: &Path, device: &Device) -> Result<Vec<Check>, PriorError> {
    let options = LoadOptions {
        dtype: DType::F32,
        ..LoadOptions::for_device(device)
    };
    verify_model(
        &Zero123::load_with(folder, device, options)?,
        folder,
        device,
    )
}

/// [`verify`] with the model already loaded (in any precision).
pub fn verify_model(
    model: &Zero123,
    folder: &Path,
    device: &Device,
) -> Result<Vec<Check>, PriorError> {
    let expected_path = folder.join("expected.safetensors");
    let cases_path = folder.join("cases.json");
    let load_err = |p: &Path, m: String| PriorError::Load {
        path: p.display().to_string(),
        message: m,
    };
    let expected = candle_core::safetensors::load(&expected_path, device)
        .map_err(|e| load_err(&expected_path, e.to_string()))?;
    let cases: Value = serde_json::from_str(
        &std::fs::read_to_string(&cases_path).map_err(|e| load_err(&cases_path, e.to_string()))?,
    )
    .map_err(|e| load_err(&cases_path, e.to_string()))?;
    let c = Cases {
        expected,
        cases,
        path: folder.display().to_string(),
    };
    let mut checks = Vec::new();
    let mut check =
        |name: &str, got: &Tensor, key: &str, tolerance: f64| -> Result<(), PriorError> {
            let rel = relative_error(got, c.get(key)?)?;
            checks.push(Check {
                name: name.to_string(),
                rel,
                tolerance,
            });
            Ok(())
        };
    // Checks an output against the exact reference and, where it exists, its tanh-GELU
    // variant.
    let u8_image = |t: &Tensor| -> Result<(Vec<u8>, usize, usize), PriorError> {
        let (h, w, _) = t.dims3().map_err(run_err)?;
        Ok((
            t.flatten_all()
                .and_then(|t| t.to_vec1::<u8>())
                .map_err(run_err)?,
            w,
            h,
        ))
    };

    // CLIP.
    let (img, w, h) = u8_image(c.get("clip_a.image_u8_hwc")?)?;
    let (pooled, embeds) = model.clip_embed(&model.clip_pixels(&img, w, h)?)?;
    check("clip_a.pooled", &pooled, "clip_a.pooled", 1e-5)?;
    check("clip_a.image_embeds", &embeds, "clip_a.image_embeds", 1e-5)?;
    let (img, w, h) = u8_image(c.get("clip_b.image_u8_hwc")?)?;
    let resized = crate::pil::resize_bicubic_u8(&img, w, h, 3, model.clip_size, model.clip_size);
    let resized_t = Tensor::from_vec(resized, (model.clip_size, model.clip_size, 3), device)
        .map_err(run_err)?;
    check(
        "clip_b.resized_u8_hwc (Pillow-exact)",
        &resized_t,
        "clip_b.resized_u8_hwc",
        0.0,
    )?;
    let (_, embeds_b) = model.clip_embed(&model.clip_pixels(&img, w, h)?)?;
    check(
        "clip_b.image_embeds",
        &embeds_b,
        "clip_b.image_embeds",
        1e-5,
    )?;

    // Camera projection of the stored embedding.
    let cams: Vec<RelativeCamera> = c
        .field("ccp", "cameras")?
        .as_array()
        .map(|a| a.iter().map(|v| c.camera(v)).collect())
        .unwrap_or_default();
    let stored_embeds = c.get("clip_a.image_embeds")?;
    check("ccp.T", &model.camera_tensor(&cams)?, "ccp.T", 1e-6)?;
    check(
        "ccp.output",
        &model.project(stored_embeds, &cams)?,
        "ccp.output",
        1e-6,
    )?;

    // VAE.
    let mean = model.encode_mean(c.get("vae_enc.image")?)?;
    check("vae_enc.mean", &mean, "vae_enc.mean", 1e-5)?;
    let scaled = (&mean * super::LATENT_SCALE).map_err(run_err)?;
    check(
        "vae_enc.latent_scaled",
        &scaled,
        "vae_enc.latent_scaled",
        1e-5,
    )?;
    let raw = model.decode_raw(c.get("vae_dec.latent_scaled")?)?;
    check("vae_dec.image_raw", &raw, "vae_dec.image_raw", 2e-5)?;

    // UNet, [cond, uncond].
    let t = c.field("unet", "timestep")?.as_u64().unwrap_or(0) as usize;
    let cond = Conditioning {
        image_embeds: stored_embeds.clone(),
        latent: c.get("unet.cond_latent")?.clone(),
    };
    let (ec, eu) = model.eps(c.get("unet.x_noisy")?, &cond, c.get("unet.ehs_cond")?, t)?;
    let eps = Tensor::cat(&[&ec, &eu], 0).map_err(run_err)?;
    check("unet.eps (tanh GELU)", &eps, "unet.eps.tanh_gelu", 2e-5)?;
    check("unet.eps (exact GELU)", &eps, "unet.eps", 1e-4)?;

    // SDS, end to end from the images.
    let sds_cam = c.camera(c.field("sds", "camera")?);
    let t = c.field("sds", "t")?.as_u64().unwrap_or(0) as usize;
    let guidance = c.field("sds", "guidance_scale")?.as_f64().unwrap_or(5.0);
    let cond = Conditioning {
        image_embeds: c.get("sds.image_embeds")?.clone(),
        latent: model.encode_mean(c.get("vae_enc.image")?)?,
    };
    check("sds.cond_latent", &cond.latent, "sds.cond_latent", 1e-5)?;
    check(
        "sds.ehs_cond",
        &model.project(&cond.image_embeds, &[sds_cam])?,
        "sds.ehs_cond",
        1e-6,
    )?;
    let p = model.sds_parts(
        c.get("sds.rendered_image")?,
        &cond,
        sds_cam,
        t,
        c.get("sds.noise")?,
        guidance,
    )?;
    check("sds.latent", &p.latent, "sds.latent", 1e-5)?;
    check(
        "sds.latent_noisy",
        &p.latent_noisy,
        "sds.latent_noisy",
        1e-5,
    )?;
    let loss = Tensor::new(&[p.loss as f32], device).map_err(run_err)?;
    for (name, got, tanh_tol, exact_tol) in [
        ("sds.eps_cond", &p.eps_cond, 2e-5, 1e-4),
        ("sds.eps_uncond", &p.eps_uncond, 2e-5, 1e-4),
        ("sds.eps_cfg", &p.eps_cfg, 2e-5, 3e-4),
        ("sds.grad_latent", &p.grad_latent, 2e-5, 3e-4),
        ("sds.grad_image", &p.grad_image, 2e-5, 3e-4),
        ("sds.loss", &loss, 5e-6, 5e-5),
    ] {
        check(
            &format!("{name} (tanh GELU)"),
            got,
            &format!("{name}.tanh_gelu"),
            tanh_tol,
        )?;
        check(&format!("{name} (exact GELU)"), got, name, exact_tol)?;
    }

    // DDIM from the stored noise.
    let cam = c.camera(c.field("ddim", "camera")?);
    let steps = c.field("ddim", "steps")?.as_u64().unwrap_or(5) as usize;
    let guidance = c.field("ddim", "guidance_scale")?.as_f64().unwrap_or(3.0);
    let (trajectory, eps_rows) =
        model.ddim(&cond, cam, c.get("ddim.initial_noise")?, steps, guidance)?;
    let traj = Tensor::cat(&trajectory, 0).map_err(run_err)?;
    let eps = Tensor::cat(&eps_rows, 0).map_err(run_err)?;
    let last = trajectory.last().expect("steps + 1 rows");
    for (name, got) in [
        ("ddim.trajectory", &traj),
        ("ddim.eps_cfg", &eps),
        ("ddim.final_latent", last),
    ] {
        check(
            &format!("{name} (tanh GELU)"),
            got,
            &format!("{name}.tanh_gelu"),
            2e-5,
        )?;
        check(&format!("{name} (exact GELU)"), got, name, 1e-4)?;
    }
    check(
        "ddim.image_raw",
        &model.decode_raw(last)?,
        "ddim.image_raw",
        1e-4,
    )?;

    let alphas = Tensor::new(model.alphas_cumprod.as_slice(), device).map_err(run_err)?;
    check(
        "scheduler.alphas_cumprod",
        &alphas,
        "scheduler.alphas_cumprod",
        1e-6,
    )?;
    Ok(checks)
}
