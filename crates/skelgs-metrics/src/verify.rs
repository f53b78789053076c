//! `skelgs metrics verify FOLDER`: every metric against the reference outputs of a
//! fixture folder written by `tools/make_metrics_fixtures.py` (the repository's own is
//! `testdata/metrics`), in every weight layout the folder holds.
//!
//! Errors are relative to the reference's largest magnitude: `max |ours − ref| /
//! max |ref|`. Tolerances: feature maps, pixels and embeddings 1e-5 (float32 through
//! a different order of sums), LPIPS distances and CLIP similarities 1e-5, FVD 1e-4.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

use crate::{
    frechet, load_err, run_err, ClipSimilarity, I3d, Lpips, LpipsNet, MetricsError, RgbU8,
};

pub const FEATURE_TOL: f64 = 1e-5;
pub const SCORE_TOL: f64 = 1e-5;
pub const FVD_TOL: f64 = 1e-4;

/// One comparison.
#[derive(Clone, Debug)]
pub struct Check {
    pub name: String,
    pub error: f64,
    pub tolerance: f64,
}

impl Check {
    pub fn passed(&self) -> bool {
        self.error <= self.tolerance
    }
}

fn rel_error(ours: &[f32], reference: &[f32]) -> f64 {
    if ours.len() != reference.len() {
        return f64::INFINITY;
    }
    let scale = reference
        .iter()
        .fold(0f64, |m, x| m.max(x.abs() as f64))
        .max(1e-30);
    let diff = ours
        .iter()
        .zip(reference)
        .fold(0f64, |m, (a, b)| m.max((*a as f64 - *b as f64).abs()));
    diff / scale
}

struct Expected {
    path: std::path::PathBuf,
    tensors: HashMap<String, Tensor>,
}

impl Expected {
    fn open(path: &Path) -> Result<Self, MetricsError> {
        let tensors = candle_core::safetensors::load(path, &Device::Cpu)
            .map_err(|e| load_err(path, format!("not a readable safetensors file: {e}")))?;
        Ok(Self {
            path: path.to_path_buf(),
            tensors,
        })
    }

    fn get(&self, name: &str) -> Result<&Tensor, MetricsError> {
        self.tensors
            .get(name)
            .ok_or_else(|| load_err(&self.path, format!("has no tensor {name}")))
    }

    fn f32s(&self, name: &str) -> Result<Vec<f32>, MetricsError> {
        self.get(name)?
            .to_dtype(DType::F32)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(run_err)
    }

    /// `[N, H, W, 3]` or `[H, W, 3]` uint8 as images.
    fn images(&self, name: &str) -> Result<Vec<RgbU8>, MetricsError> {
        let t = self.get(name)?;
        let dims = t.dims().to_vec();
        let (n, h, w) = match dims.as_slice() {
            [h, w, 3] => (1, *h, *w),
            [n, h, w, 3] => (*n, *h, *w),
            _ => return Err(load_err(&self.path, format!("{name} is not [N,] H, W, 3"))),
        };
        let bytes = t
            .flatten_all()
            .and_then(|t| t.to_vec1::<u8>())
            .map_err(run_err)?;
        bytes
            .chunks_exact(h * w * 3)
            .take(n)
            .map(|c| RgbU8::new(w, h, c.to_vec()))
            .collect()
    }
}

/// The layout subfolders (`zip`, `legacy`, `safetensors`, `bin`) of a network's folder.
fn layouts(dir: &Path) -> Vec<(String, std::path::PathBuf)> {
    ["safetensors", "zip", "legacy", "bin"]
        .iter()
        .map(|l| (l.to_string(), dir.join(l)))
        .filter(|(_, p)| p.is_dir())
        .collect()
}

fn tensor_f32(t: &Tensor) -> Result<Vec<f32>, MetricsError> {
    t.flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .map_err(run_err)
}

/// LPIPS, both backbones, every layout.
pub fn lpips(folder: &Path, checks: &mut Vec<Check>) -> Result<(), MetricsError> {
    let exp = Expected::open(&folder.join("lpips_expected.safetensors"))?;
    let imgs = exp.images("images_u8_hwc")?;
    for net in [LpipsNet::Alex, LpipsNet::Vgg] {
        for (layout, dir) in layouts(&folder.join(format!("lpips_{}", net.name()))) {
            let model = Lpips::load(&dir, net)?;
            let tag = format!("lpips {} {layout}", net.name());
            let a = model.input(&[&imgs[0], &imgs[1], &imgs[2]])?;
            let b = model.input(&[&imgs[3], &imgs[4], &imgs[2]])?;
            for (i, f) in model.features(&a)?.iter().enumerate() {
                let first = f.get(0).map_err(run_err)?;
                checks.push(Check {
                    name: format!("{tag}: feature map {i}"),
                    error: rel_error(
                        &tensor_f32(&first)?,
                        &exp.f32s(&format!("{}.feature{i}", net.name()))?,
                    ),
                    tolerance: FEATURE_TOL,
                });
            }
            let terms = model.layer_terms(&a, &b)?;
            let flat: Vec<f32> = terms.iter().flatten().map(|&x| x as f32).collect();
            checks.push(Check {
                name: format!("{tag}: per-layer terms"),
                error: rel_error(&flat, &exp.f32s(&format!("{}.per_layer", net.name()))?),
                tolerance: SCORE_TOL,
            });
            let d: Vec<f32> = terms.iter().map(|t| t.iter().sum::<f64>() as f32).collect();
            checks.push(Check {
                name: format!("{tag}: distances"),
                error: rel_error(&d, &exp.f32s(&format!("{}.distance", net.name()))?),
                tolerance: SCORE_TOL,
            });
        }
    }
    Ok(())
}

/// CLIP: preprocessing, embeddings and similarities, both checkpoint classes.
pub fn clip(folder: &Path, checks: &mut Vec<Check>) -> Result<(), MetricsError> {
    let exp = Expected::open(&folder.join("clip_expected.safetensors"))?;
    let imgs: Vec<RgbU8> = (0..4)
        .map(|i| {
            exp.images(&format!("image{i}_u8_hwc"))
                .map(|mut v| v.remove(0))
        })
        .collect::<Result<_, _>>()?;
    let sims = exp.f32s("similarity_0_to_123")?;
    for (row, class) in ["vision", "full"].iter().enumerate() {
        for (layout, dir) in layouts(&folder.join(format!("clip_{class}"))) {
            let model = ClipSimilarity::load(&dir)?;
            let tag = format!("clip {class} {layout}");
            for i in [0, 3] {
                let (px, _, _) =
                    model
                        .preprocess
                        .pixels(&imgs[i].data, imgs[i].width, imgs[i].height);
                checks.push(Check {
                    name: format!(
                        "{tag}: pixels of image {i} ({}×{})",
                        imgs[i].width, imgs[i].height
                    ),
                    error: rel_error(&px, &exp.f32s(&format!("image{i}_pixels"))?),
                    tolerance: FEATURE_TOL,
                });
            }
            let embeds: Vec<Vec<f32>> = imgs
                .iter()
                .map(|i| model.embed(i))
                .collect::<Result<_, _>>()?;
            for (i, e) in embeds.iter().enumerate() {
                checks.push(Check {
                    name: format!("{tag}: embedding of image {i}"),
                    error: rel_error(e, &exp.f32s(&format!("image{i}_embeds_{class}"))?),
                    tolerance: FEATURE_TOL,
                });
            }
            let ours: Vec<f32> = (1..4)
                .map(|j| crate::clip::cosine(&embeds[0], &embeds[j]) as f32)
                .collect();
            checks.push(Check {
                name: format!("{tag}: similarities"),
                error: rel_error(&ours, &sims[row * 3..row * 3 + 3]),
                tolerance: SCORE_TOL,
            });
        }
    }
    Ok(())
}

/// I3D features and FVD, every layout; and the Fréchet distance of the reference logits.
pub fn fvd(folder: &Path, checks: &mut Vec<Check>) -> Result<(), MetricsError> {
    let exp = Expected::open(&folder.join("i3d_expected.safetensors"))?;
    let clips = |name: &str| -> Result<Vec<Vec<RgbU8>>, MetricsError> {
        let t = exp.get(name)?;
        let d = t.dims().to_vec();
        let [n, frames, h, w, 3] = d.as_slice() else {
            return Err(load_err(
                &exp.path,
                format!("{name} is not [N, T, H, W, 3]"),
            ));
        };
        let bytes = t
            .flatten_all()
            .and_then(|t| t.to_vec1::<u8>())
            .map_err(run_err)?;
        let per = h * w * 3;
        Ok((0..*n)
            .map(|c| {
                (0..*frames)
                    .map(|f| RgbU8 {
                        width: *w,
                        height: *h,
                        data: bytes[(c * frames + f) * per..(c * frames + f + 1) * per].to_vec(),
                    })
                    .collect()
            })
            .collect())
    };
    let real = clips("real_u8")?;
    let fake = clips("fake_u8")?;
    let want_fvd = exp.get("fvd")?.to_vec1::<f64>().map_err(run_err)?[0];
    let ref_logits = |name: &str| -> Result<Vec<Vec<f32>>, MetricsError> {
        let v = exp.f32s(name)?;
        let k = v.len() / real.len();
        Ok(v.chunks_exact(k).map(|c| c.to_vec()).collect())
    };
    let fd = |r: &[Vec<f32>], f: &[Vec<f32>]| -> Result<f64, MetricsError> {
        frechet::distance(&frechet::Moments::of(f)?, &frechet::Moments::of(r)?)
    };
    let from_ref = fd(&ref_logits("real_logits")?, &ref_logits("fake_logits")?)?;
    checks.push(Check {
        name: "fvd: Fréchet distance of the reference logits".into(),
        error: (from_ref - want_fvd).abs() / want_fvd.abs().max(1e-30),
        tolerance: FVD_TOL,
    });
    let input = I3d::input(&real[0])?;
    checks.push(Check {
        name: "i3d: input of clip 0, frame 0".into(),
        error: rel_error(
            &tensor_f32(&input.get(0).map_err(run_err)?)?,
            &exp.f32s("clip0_input_frame0")?,
        ),
        tolerance: FEATURE_TOL,
    });
    for (layout, dir) in layouts(&folder.join("i3d")) {
        let file = std::fs::read_dir(&dir)
            .map_err(|e| load_err(&dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .find(|p| p.is_file())
            .ok_or_else(|| load_err(&dir, "is empty"))?;
        let model = I3d::load(&file)?;
        let tag = format!("i3d {layout}");
        let mut taps = Vec::new();
        model.forward_with(&input, |name, t| {
            if matches!(name, "Conv3d_1a_7x7" | "Mixed_3b" | "Mixed_5c") {
                taps.push((
                    name.to_string(),
                    t.get(0)
                        .and_then(|t| t.flatten_all())
                        .and_then(|t| t.to_vec1::<f32>()),
                ));
            }
        })?;
        for (name, v) in taps {
            checks.push(Check {
                name: format!("{tag}: {name} at t = 0"),
                error: rel_error(
                    &v.map_err(run_err)?,
                    &exp.f32s(&format!("clip0_{name}_t0"))?,
                ),
                tolerance: FEATURE_TOL,
            });
        }
        let ours_real: Vec<Vec<f32>> = real
            .iter()
            .map(|c| model.logits(c))
            .collect::<Result<_, _>>()?;
        let ours_fake: Vec<Vec<f32>> = fake
            .iter()
            .map(|c| model.logits(c))
            .collect::<Result<_, _>>()?;
        checks.push(Check {
            name: format!("{tag}: logits of all clips"),
            error: rel_error(
                &ours_real
                    .iter()
                    .chain(&ours_fake)
                    .flatten()
                    .copied()
                    .collect::<Vec<_>>(),
                &[exp.f32s("real_logits")?, exp.f32s("fake_logits")?].concat(),
            ),
            tolerance: FEATURE_TOL,
        });
        let ours = fd(&ours_real, &ours_fake)?;
        checks.push(Check {
            name: format!("{tag}: FVD {ours:.6} (reference {want_fvd:.6})"),
            error: (ours - want_fvd).abs() / want_fvd.abs().max(1e-30),
            tolerance: FVD_TOL,
        });
    }
    Ok(())
}

/// Pillow's float bicubic resize.
pub fn resize(folder: &Path, checks: &mut Vec<Check>) -> Result<(), MetricsError> {
    let exp = Expected::open(&folder.join("resize_expected.safetensors"))?;
    let src = exp.f32s("src")?;
    let (h, w) = (37, 29);
    for (ow, oh) in [(224, 224), (13, 17), (29, 60)] {
        let ours = skelgs_prior::pil::resize_bicubic_f32(&src, w, h, ow, oh);
        checks.push(Check {
            name: format!("Pillow float bicubic {w}×{h} → {ow}×{oh}"),
            error: rel_error(&ours, &exp.f32s(&format!("to_{ow}x{oh}"))?),
            tolerance: 1e-6,
        });
    }
    Ok(())
}

/// Every check the folder has data for (each part runs when its expected file exists).
pub fn all(folder: &Path) -> Result<Vec<Check>, MetricsError> {
    let mut checks = Vec::new();
    type Part = fn(&Path, &mut Vec<Check>) -> Result<(), MetricsError>;
    let parts: [(&str, Part); 4] = [
        ("resize_expected.safetensors", resize),
        ("lpips_expected.safetensors", lpips),
        ("clip_expected.safetensors", clip),
        ("i3d_expected.safetensors", fvd),
    ];
    for (file, part) in parts {
        if folder.join(file).is_file() {
            part(folder, &mut checks)?;
        }
    }
    if checks.is_empty() {
        return Err(load_err(
            folder,
            "holds none of resize_/lpips_/clip_/i3d_expected.safetensors: not a metrics fixture folder (tools/make_metrics_fixtures.py writes one)",
        ));
    }
    Ok(checks)
}
