//! ISNet (dichotomous image segmentation) as shipped in the npm package
//! `@imgly/background-removal-data`. The package is AGPL-3.0 and is never copied into
//! this repository: a user installs it (`npm install @imgly/background-removal-data`)
//! and points skelgs at the package folder, its `dist/` folder, or an `.onnx` file
//! assembled from it.
//!
//! `dist/resources.json` lists each model (`/models/medium`, `/models/small`) as chunks
//! named by their SHA-256, to be concatenated in order into one ONNX file. The medium
//! model (f16 weights, run here in f32) takes `[1, 3, 1024, 1024]` RGB scaled to [0, 1]
//! minus 0.5 and returns a sigmoid map, which is min–max normalised and resized back to
//! the frame. The small model is quantised (ConvInteger), which [`crate::graph`] does
//! not run; it is refused by name.

use std::path::{Path, PathBuf};

use image::RgbaImage;

use crate::graph::Graph;
use crate::mask::Mask;
use crate::onnx::{self, Tensor};
use crate::InputError;

type Result<T> = std::result::Result<T, InputError>;

/// The model of the package used by default.
pub const DEFAULT_MODEL: &str = "/models/medium";

/// The largest model file assembled from a package (bytes).
pub const MAX_MODEL_BYTES: u64 = 1 << 30;

pub struct Isnet {
    graph: Graph,
    input: String,
    /// Input side (square).
    side: usize,
    /// Where it was loaded from, for messages.
    pub source: PathBuf,
}

/// The `dist/` folder of a package folder (or the folder itself when it holds
/// `resources.json`).
fn dist_folder(path: &Path) -> Option<PathBuf> {
    [path.join("dist"), path.to_path_buf()]
        .into_iter()
        .find(|d| d.join("resources.json").is_file())
}

/// Concatenates the chunks of `model` listed in `dist/resources.json` into ONNX bytes,
/// checking every chunk's length against its listed offsets first.
pub fn assemble(dist: &Path, model: &str) -> Result<Vec<u8>> {
    let listing = dist.join("resources.json");
    let text = skelgs_core::io::read_file_limited(&listing, 1 << 20)
        .map_err(|e| InputError::new(&listing, e.to_string()))?;
    let json: serde_json::Value = serde_json::from_slice(&text)
        .map_err(|e| InputError::new(&listing, format!("not JSON: {e}")))?;
    let entry = json.get(model).ok_or_else(|| {
        let names: Vec<&str> = json
            .as_object()
            .map(|o| {
                o.keys()
                    .map(String::as_str)
                    .filter(|k| k.starts_with("/models/"))
                    .collect()
            })
            .unwrap_or_default();
        InputError::new(
            &listing,
            format!("no model \"{model}\" (it lists {})", names.join(", ")),
        )
    })?;
    let chunks = entry["chunks"]
        .as_array()
        .ok_or_else(|| InputError::new(&listing, format!("\"{model}\" has no chunks list")))?;
    let size = entry["size"].as_u64().unwrap_or(0);
    if size == 0 || size > MAX_MODEL_BYTES {
        return Err(InputError::new(
            &listing,
            format!("\"{model}\" size {size} is not in 1..MAX_MODEL_BYTES = {MAX_MODEL_BYTES}"),
        ));
    }
    let mut parts = Vec::new();
    let mut expected_offset = 0u64;
    for (i, c) in chunks.iter().enumerate() {
        let hash = c["hash"]
            .as_str()
            .filter(|h| h.chars().all(|ch| ch.is_ascii_hexdigit()) && !h.is_empty());
        let offsets = c["offsets"]
            .as_array()
            .and_then(|o| Some((o.first()?.as_u64()?, o.get(1)?.as_u64()?)));
        let (Some(hash), Some((from, to))) = (hash, offsets) else {
            return Err(InputError::new(
                &listing,
                format!("\"{model}\" chunk {i}: no hash or offsets"),
            ));
        };
        if from != expected_offset || to <= from {
            return Err(InputError::new(
                &listing,
                format!(
                    "\"{model}\" chunk {i}: offsets {from}..{to} do not follow {expected_offset}"
                ),
            ));
        }
        let file = dist.join(hash);
        let len = std::fs::metadata(&file)
            .map_err(|e| InputError::io(&file, e))?
            .len();
        if len != to - from {
            return Err(InputError::new(
                &file,
                format!(
                    "chunk {i} of \"{model}\" has {len} bytes, resources.json says {}",
                    to - from
                ),
            ));
        }
        parts.push(file);
        expected_offset = to;
    }
    if expected_offset != size {
        return Err(InputError::new(
            &listing,
            format!("\"{model}\": the chunks hold {expected_offset} bytes, its size is {size}"),
        ));
    }
    let mut bytes = Vec::with_capacity(size as usize);
    for p in parts {
        bytes.extend(std::fs::read(&p).map_err(|e| InputError::io(&p, e))?);
    }
    Ok(bytes)
}

impl Isnet {
    /// Loads the medium ISNet from a package folder, its `dist/`, or an `.onnx` file.
    pub fn load(path: &Path) -> Result<Isnet> {
        let bytes = if path.is_file() {
            skelgs_core::io::read_file_limited(path, MAX_MODEL_BYTES)
                .map_err(|e| InputError::new(path, e.to_string()))?
        } else if let Some(dist) = dist_folder(path) {
            assemble(&dist, DEFAULT_MODEL)?
        } else if path.exists() {
            return Err(InputError::new(
                path,
                "not an ONNX file nor the @imgly/background-removal-data package (no dist/resources.json); \
                 install it with: npm install @imgly/background-removal-data",
            ));
        } else {
            return Err(InputError::new(
                path,
                "no such file or folder; install the model with: npm install @imgly/background-removal-data \
                 (then give node_modules/@imgly/background-removal-data)",
            ));
        };
        Isnet::from_onnx(&bytes, path)
    }

    /// An ISNet-like graph from ONNX bytes: one `[1, 3, S, S]` input, whose first output
    /// is the mask.
    pub fn from_onnx(bytes: &[u8], source: &Path) -> Result<Isnet> {
        let model = onnx::decode_model(bytes)
            .map_err(|e| InputError::new(source, format!("not a readable ONNX model: {e}")))?;
        let inputs: Vec<_> = model
            .inputs
            .iter()
            .filter(|i| !model.initializers.contains_key(&i.name))
            .cloned()
            .collect();
        let [input] = inputs.as_slice() else {
            return Err(InputError::new(
                source,
                format!("the model has {} inputs, ISNet has one", inputs.len()),
            ));
        };
        let side = match input.shape.as_slice() {
            [_, Some(3), Some(h), Some(w)] if h == w && *h > 0 => *h,
            [_, Some(3), None, None] => 1024,
            s => {
                return Err(InputError::new(
                    source,
                    format!(
                        "input \"{}\" has shape {s:?}, ISNet takes [1, 3, S, S]",
                        input.name
                    ),
                ))
            }
        };
        if model.outputs.is_empty() {
            return Err(InputError::new(source, "the model has no outputs"));
        }
        let name = input.name.clone();
        let graph = Graph::new(model).map_err(|e| InputError::new(source, e.to_string()))?;
        Ok(Isnet {
            graph,
            input: name,
            side,
            source: source.to_path_buf(),
        })
    }

    pub fn input_side(&self) -> usize {
        self.side
    }

    /// The object's probability at every pixel of `frame` (its RGB; alpha ignored).
    pub fn probability(&self, frame: &RgbaImage) -> Result<Mask> {
        let s = self.side as u32;
        let rgb = image::Rgb32FImage::from_fn(frame.width(), frame.height(), |x, y| {
            let p = frame.get_pixel(x, y);
            image::Rgb([0, 1, 2].map(|c| p[c] as f32 / 255.0))
        });
        let resized = image::imageops::resize(&rgb, s, s, image::imageops::FilterType::Triangle);
        let n = (s * s) as usize;
        let mut data = vec![0f32; 3 * n];
        for (i, p) in resized.pixels().enumerate() {
            for c in 0..3 {
                data[c * n + i] = p[c] - 0.5;
            }
        }
        let x = Tensor::F32 {
            shape: vec![1, 3, self.side, self.side],
            data,
        };
        let outputs = self
            .graph
            .run(vec![(self.input.clone(), x)])
            .map_err(|e| InputError::new(&self.source, e.to_string()))?;
        let (name, out) = outputs
            .into_iter()
            .next()
            .expect("checked: one output at least");
        let Tensor::F32 { shape, data } = out else {
            return Err(InputError::new(
                &self.source,
                format!("output \"{name}\" is not float"),
            ));
        };
        let [_, 1, h, w] = shape.as_slice() else {
            return Err(InputError::new(
                &self.source,
                format!("output \"{name}\" has shape {shape:?}, not [1, 1, H, W]"),
            ));
        };
        let (lo, hi) = data
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        let range = if hi > lo { hi - lo } else { 1.0 };
        let map = image::ImageBuffer::<image::Luma<f32>, Vec<f32>>::from_raw(
            *w as u32,
            *h as u32,
            data.iter().map(|&v| (v - lo) / range).collect(),
        )
        .expect("sized from the shape");
        let back = image::imageops::resize(
            &map,
            frame.width(),
            frame.height(),
            image::imageops::FilterType::Triangle,
        );
        Ok(Mask::new(
            frame.width(),
            frame.height(),
            back.into_raw()
                .into_iter()
                .map(|v| v.clamp(0.0, 1.0))
                .collect(),
        ))
    }
}
