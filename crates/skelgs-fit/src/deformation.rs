//! The fitted non-rigid field of an asset, `deform.safetensors`: the HexPlane planes and
//! MLP weights as named tensors, with the field's shape, its box and the clip length in
//! the header.

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use skelgs_core::tensors::{self, NamedTensor, TensorFile};
use skelgs_core::Gaussians;
use skelgs_deform::apply::{self, time_coordinate, Bounds};
use skelgs_deform::field::{Field, FieldConfig};
use skelgs_deform::hexplane::PLANES;

use crate::FitError;

/// The `format` of `deform.safetensors`.
pub const DEFORM_FORMAT: &str = "skelgs-deform/1";

/// What the field deforms: the skeleton-posed Gaussians (`full` mode) or the canonical
/// ones (`nonrigid` mode, no skeleton).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FieldInput {
    Posed,
    Canonical,
}

/// A field with everything needed to evaluate it at a frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Deformation {
    pub config: FieldConfig,
    pub bounds: Bounds,
    /// Clip length: frame `f` is time `2 f / (frames − 1) − 1`.
    pub frames: usize,
    pub input: FieldInput,
    pub field: Field,
}

/// Tensor name of plane `p` of scale `s`, e.g. `planes.1.xt`.
fn plane_name(s: usize, p: usize) -> String {
    const AXES: [char; 4] = ['x', 'y', 'z', 't'];
    let (a, b) = PLANES[p];
    format!("planes.{s}.{}{}", AXES[a], AXES[b])
}

/// Whether every tensor the field's configuration asks for is in `file` with that
/// shape: the header's sizes are input, and the field is allocated from them only once
/// the file is known to hold that much.
fn check_sizes(file: &TensorFile, config: &FieldConfig) -> Result<(), String> {
    let h = &config.hexplane;
    let too_large = || {
        format!(
            "the field config's sizes overflow (features {}, resolution {}, multires {:?})",
            h.features, h.resolution, h.multires
        )
    };
    let mut wanted = Vec::new();
    for (s, &m) in h.multires.iter().enumerate() {
        for p in 0..PLANES.len() {
            let (w, ht) = h.plane_size(p, m).ok_or_else(too_large)?;
            wanted.push((plane_name(s, p), vec![ht, w, h.features]));
        }
    }
    let inputs = h
        .features
        .checked_mul(h.multires.len())
        .ok_or_else(too_large)?;
    let outputs = skelgs_deform::field::OUTPUTS;
    wanted.push(("hidden.weight".into(), vec![config.hidden, inputs]));
    wanted.push(("hidden.bias".into(), vec![config.hidden]));
    wanted.push(("heads.weight".into(), vec![outputs, config.hidden]));
    wanted.push(("heads.bias".into(), vec![outputs]));
    for (name, shape) in wanted {
        match file.shape(&name) {
            Some(found) if found == shape => {}
            Some(found) => {
                return Err(format!(
                    "tensor {name} has shape {found:?}, but the field config asks for {shape:?}"
                ))
            }
            None => {
                return Err(format!(
                    "has no tensor {name}, which the field config asks for"
                ))
            }
        }
    }
    Ok(())
}

impl Deformation {
    /// Offsets `g` (already posed, or canonical for `FieldInput::Canonical`) by the field
    /// at `frame`.
    pub fn apply(&self, g: &mut Gaussians, frame: usize) {
        self.apply_at(g, frame as f32);
    }

    /// Offsets `g` by the field at the fractional frame `frame` of the fitted clip
    /// (a retimed motion shows frames between the fitted ones).
    pub fn apply_at(&self, g: &mut Gaussians, frame: f32) {
        let last = self.frames.saturating_sub(1);
        let t = if last == 0 {
            time_coordinate(0, 1)
        } else {
            2.0 * frame.clamp(0.0, last as f32) / last as f32 - 1.0
        };
        apply::apply(
            &self.field,
            &self.bounds,
            t,
            &mut g.means,
            &mut g.quats,
            &mut g.log_scales,
        );
    }

    /// The field's parameters as named tensors: planes `[H, W, C]`, dense layers
    /// `[out, in]` and `[out]`.
    pub fn tensors(&self) -> Vec<NamedTensor> {
        let f = &self.field;
        let c = f.planes.features;
        let mut t = Vec::new();
        for (s, planes) in f.planes.planes.iter().enumerate() {
            for (p, plane) in planes.iter().enumerate() {
                t.push(NamedTensor::f32(
                    &plane_name(s, p),
                    &[plane.height, plane.width, c],
                    &plane.data,
                ));
            }
        }
        for (name, d) in [("hidden", &f.hidden), ("heads", &f.heads)] {
            t.push(NamedTensor::f32(
                &format!("{name}.weight"),
                &[d.outputs, d.inputs],
                &d.weight,
            ));
            t.push(NamedTensor::f32(
                &format!("{name}.bias"),
                &[d.outputs],
                &d.bias,
            ));
        }
        t
    }

    fn header(&self) -> HashMap<String, String> {
        let json = |v: serde_json::Value| v.to_string();
        HashMap::from([
            ("format".to_string(), DEFORM_FORMAT.to_string()),
            ("field".into(), json(serde_json::json!(self.config))),
            ("bounds".into(), json(serde_json::json!(self.bounds))),
            ("frames".into(), self.frames.to_string()),
            ("input".into(), json(serde_json::json!(self.input))),
        ])
    }

    /// Writes `deform.safetensors` atomically.
    pub fn save(&self, path: &Path) -> Result<(), FitError> {
        tensors::write_with_metadata(path, &self.tensors(), Some(self.header()))?;
        Ok(())
    }

    /// Reads a field written by [`Deformation::save`], checking the version, every shape
    /// against the stored configuration, and that all values are finite.
    pub fn load(path: &Path) -> Result<Deformation, FitError> {
        let file = TensorFile::open(path)?;
        let meta = file.metadata();
        let err = |message: String| FitError::Asset {
            path: path.to_path_buf(),
            message,
        };
        let get = |key: &str| {
            meta.get(key)
                .ok_or_else(|| err(format!("the header has no \"{key}\"")))
        };
        if get("format")? != DEFORM_FORMAT {
            return Err(err(format!(
                "format is \"{}\", expected \"{DEFORM_FORMAT}\"",
                get("format")?
            )));
        }
        fn parse<T: serde::de::DeserializeOwned>(text: &str) -> Result<T, String> {
            serde_json::from_str(text).map_err(|e| e.to_string())
        }
        let config: FieldConfig =
            parse(get("field")?).map_err(|e| err(format!("field config: {e}")))?;
        let bounds: Bounds = parse(get("bounds")?).map_err(|e| err(format!("bounds: {e}")))?;
        let frames: usize = parse(get("frames")?).map_err(|e| err(format!("frames: {e}")))?;
        let input: FieldInput = parse(get("input")?).map_err(|e| err(format!("input: {e}")))?;
        if frames == 0 {
            return Err(err("frames is 0".into()));
        }
        let limit = skelgs_core::limits::MAX_WORLD_COORDINATE;
        let box_ok = (0..3).all(|a| {
            let (lo, hi) = (bounds.lo[a], bounds.hi[a]);
            lo.abs() <= limit && hi.abs() <= limit && hi > lo
        });
        if !box_ok {
            return Err(err(format!(
                "the bounds lo {:?} hi {:?} are empty, not finite or beyond ±{}",
                bounds.lo,
                bounds.hi,
                skelgs_core::limit_text!(MAX_WORLD_COORDINATE)
            )));
        }
        let h = &config.hexplane;
        if h.features == 0 || h.resolution < 2 || h.multires.is_empty() || config.hidden == 0 {
            return Err(err(format!(
                "the field config (features {}, resolution {}, multires {:?}, hidden {}) has an empty size",
                h.features, h.resolution, h.multires, config.hidden
            )));
        }
        check_sizes(&file, &config).map_err(err)?;
        let mut field = Field::new(&config, 0);
        let c = h.features;
        for (s, planes) in field.planes.planes.iter_mut().enumerate() {
            for (p, plane) in planes.iter_mut().enumerate() {
                plane.data = file.f32(&plane_name(s, p), &[plane.height, plane.width, c])?;
            }
        }
        for (name, d) in [("hidden", &mut field.hidden), ("heads", &mut field.heads)] {
            d.weight = file.f32(&format!("{name}.weight"), &[d.outputs, d.inputs])?;
            d.bias = file.f32(&format!("{name}.bias"), &[d.outputs])?;
        }
        Ok(Deformation {
            config,
            bounds,
            frames,
            input,
            field,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use skelgs_deform::hexplane::HexPlaneConfig;

    fn small() -> Deformation {
        let config = FieldConfig {
            hexplane: HexPlaneConfig {
                features: 2,
                resolution: 3,
                time_resolution: 5,
                multires: vec![1, 2],
            },
            hidden: 4,
        };
        let mut field = Field::new(&config, 7);
        field.heads.bias[0] = 0.25;
        Deformation {
            config,
            bounds: Bounds {
                lo: [-1.0; 3],
                hi: [1.0; 3],
            },
            frames: 9,
            input: FieldInput::Posed,
            field,
        }
    }

    #[test]
    fn round_trip_and_corruptions() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("deform.safetensors");
        let d = small();
        d.save(&path).unwrap();
        assert_eq!(Deformation::load(&path).unwrap(), d);

        // A tensor of the wrong shape is named.
        let mut tensors = d.tensors();
        tensors[3] = NamedTensor::f32("planes.0.xt", &[2, 2, 2], &[0.0; 8]);
        tensors::write_with_metadata(&path, &tensors, Some(d.header())).unwrap();
        let e = Deformation::load(&path).unwrap_err().to_string();
        assert!(e.contains("planes.0.xt") && e.contains("shape"), "{e}");

        // A NaN weight is refused.
        let mut bad = d.clone();
        bad.field.hidden.weight[1] = f32::NAN;
        tensors::write_with_metadata(&path, &bad.tensors(), Some(d.header())).unwrap();
        let e = Deformation::load(&path).unwrap_err().to_string();
        assert!(
            e.contains("hidden.weight") && e.contains("non-finite"),
            "{e}"
        );

        // Another format version.
        let mut header = d.header();
        header.insert("format".into(), "skelgs-deform/9".into());
        tensors::write_with_metadata(&path, &d.tensors(), Some(header)).unwrap();
        let e = Deformation::load(&path).unwrap_err().to_string();
        assert!(e.contains("skelgs-deform/9"), "{e}");

        // The head bias offsets every position.
        let mut g = Gaussians::new(0);
        g.push(
            glam::Vec3::ZERO,
            [1.0, 0.0, 0.0, 0.0],
            glam::Vec3::splat(-3.0),
            0.0,
            &[0.0; 3],
        );
        d.apply(&mut g, 4);
        assert!((g.means[0] - 0.25).abs() < 1e-6);
    }
}
