//! A subject rendered into a dataset (`docs/formats.md`, "Datasets") with its ground truth.

use std::path::Path;

use glam::Vec3;
use rayon::prelude::*;
use serde_json::json;
use skelgs_core::dataset::{Dataset, DatasetInfo, DatasetWriter};
use skelgs_core::ground_truth::{
    GroundTruth, GroundTruthJoints, GROUND_TRUTH, GROUND_TRUTH_FORMAT,
};
use skelgs_core::image_io::to_u8;
use skelgs_core::{Camera, Orbit, Result, Role, View};

use crate::mesh::vertex_normals;
use crate::raster::{render, RenderOptions};
use crate::subjects::Subject;

/// Orbit radius of every view, as in the shared datasets and Zero-1-to-3.
pub const CAMERA_RADIUS: f32 = 2.0;
/// Focal length in pixels at 256 px (49.1° field of view), scaled with the image size.
pub const FOCAL_AT_256: f32 = 280.0;
/// Held-out views of the Consistent4D protocol: elevation 0.
pub const EVAL_AZIMUTHS: [f32; 4] = [-75.0, 15.0, 105.0, 195.0];

/// Frame rates a synthetic clip may have, those every dataset may have: the motion is
/// defined in seconds, so a rate near zero samples it at absurd times (1e-30 fps puts
/// frame 1 at 1e30 s) and a huge one makes every frame the same.
pub use skelgs_core::limits::{MAX_FPS, MIN_FPS};

/// What `skelgs synth` makes.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthOptions {
    pub frames: usize,
    /// Width and height of every view.
    pub size: u32,
    pub fps: f32,
    pub seed: u64,
    pub render: RenderOptions,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            frames: 32,
            size: 256,
            fps: 16.0,
            seed: 0,
            render: RenderOptions::default(),
        }
    }
}

/// An orbit camera of the dataset layout at `size` pixels.
pub fn orbit_camera(azimuth_deg: f32, elevation_deg: f32, size: u32) -> Camera {
    let focal = FOCAL_AT_256 * size as f32 / 256.0;
    let fov = 2.0 * (0.5 * size as f32 / focal).atan().to_degrees();
    let mut camera = Camera::orbit(
        Orbit {
            azimuth_deg,
            elevation_deg,
            radius: CAMERA_RADIUS,
        },
        size,
        size,
        fov,
    );
    camera.fx = focal;
    camera.fy = focal;
    camera
}

/// `ref` (azimuth 0, elevation 0), `anchor_0..5` and `eval_0..3`.
pub fn dataset_views(size: u32) -> Vec<View> {
    let mut views = vec![View {
        name: "ref".into(),
        role: Role::Reference,
        camera: orbit_camera(0.0, 0.0, size),
    }];
    for (i, &(az, el)) in skelgs_core::dataset::ANCHOR_VIEWS.iter().enumerate() {
        views.push(View {
            name: format!("anchor_{i}"),
            role: Role::Anchor,
            camera: orbit_camera(az, el, size),
        });
    }
    for (i, &az) in EVAL_AZIMUTHS.iter().enumerate() {
        views.push(View {
            name: format!("eval_{i}"),
            role: Role::Eval,
            camera: orbit_camera(az, 0.0, size),
        });
    }
    views
}

/// The map `p ↦ scale (p − centre)` that puts the clip inside the sphere of radius 0.5:
/// the bounding box over all frames is centred at the origin and the farthest vertex of
/// any frame lands at 0.5 (the rule of the shared datasets).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Normalisation {
    pub centre: Vec3,
    pub scale: f32,
}

impl Normalisation {
    pub fn apply(&self, p: Vec3) -> Vec3 {
        self.scale * (p - self.centre)
    }

    fn of(subject: &Subject, options: &SynthOptions) -> Normalisation {
        let frames: Vec<Vec<Vec3>> = (0..options.frames)
            .into_par_iter()
            .map(|k| {
                subject
                    .body
                    .pose(&subject.skeleton, &pose_of(subject, options, k))
            })
            .collect();
        let (mut lo, mut hi) = (Vec3::INFINITY, Vec3::NEG_INFINITY);
        for p in frames.iter().flatten() {
            lo = lo.min(*p);
            hi = hi.max(*p);
        }
        let centre = 0.5 * (lo + hi);
        let radius = frames
            .iter()
            .flatten()
            .map(|p| (*p - centre).length())
            .fold(0.0f32, f32::max);
        Normalisation {
            centre,
            scale: 0.5 / radius,
        }
    }
}

fn pose_of(subject: &Subject, options: &SynthOptions, frame: usize) -> crate::Pose {
    subject.pose_at(frame as f32 / options.fps)
}

/// Per frame: the world joint positions and the mesh's bounding box `[min, max]`.
type FrameTruth = (Vec<[f32; 3]>, [[f32; 3]; 2]);

/// Renders `subject` into a dataset at `out` and writes its `ground_truth.json`.
/// `progress` is called once per image written.
pub fn synthesize(
    subject: &Subject,
    options: &SynthOptions,
    out: &Path,
    progress: &(dyn Fn() + Sync),
) -> Result<Dataset> {
    if !(MIN_FPS..=MAX_FPS).contains(&options.fps) {
        return Err(skelgs_core::CoreError::Dataset {
            path: out.to_path_buf(),
            message: format!(
                "fps {} is outside [{MIN_FPS}, {MAX_FPS}] (MIN_FPS, MAX_FPS in skelgs_core::limits)",
                options.fps
            ),
        });
    }
    if options.frames == 0 {
        return Err(skelgs_core::CoreError::Dataset {
            path: out.to_path_buf(),
            message: "a dataset needs at least one frame".into(),
        });
    }
    let norm = Normalisation::of(subject, options);
    let info = DatasetInfo {
        name: format!("synth_{}", subject.name),
        frames: options.frames,
        fps: options.fps,
        background: Vec3::ONE,
        views: dataset_views(options.size),
        source: format!(
            "skelgs synth {} --seed {}: procedural subject rendered by skelgs-synth's triangle rasterizer (no third-party assets)",
            subject.name, options.seed
        ),
    };
    let writer = DatasetWriter::create(out, info)?;
    let skeleton = &subject.skeleton;
    let per_frame: Vec<FrameTruth> = (0..options.frames)
        .into_par_iter()
        .map(|k| -> Result<_> {
            let pose = pose_of(subject, options, k);
            let posed: Vec<Vec3> = subject
                .body
                .pose(skeleton, &pose)
                .into_iter()
                .map(|p| norm.apply(p))
                .collect();
            let normals = vertex_normals(&posed, &subject.body.mesh.triangles);
            for (v, view) in writer.info().views.iter().enumerate() {
                let image = render(
                    &view.camera,
                    &subject.body.mesh,
                    &posed,
                    &normals,
                    &options.render,
                );
                let bytes: Vec<u8> = image.rgba.iter().map(|&x| to_u8(x)).collect();
                writer.write_frame(v, k, &bytes)?;
                progress();
            }
            let joints = skeleton
                .joint_positions(&skeleton.skinning(&pose))
                .into_iter()
                .map(|p| norm.apply(p).to_array())
                .collect();
            let (lo, hi) = posed
                .iter()
                .fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), p| {
                    (lo.min(*p), hi.max(*p))
                });
            Ok((joints, [lo.to_array(), hi.to_array()]))
        })
        .collect::<Result<_>>()?;

    let (positions, bboxes): (Vec<_>, Vec<_>) = per_frame.into_iter().unzip();
    let mut extra = serde_json::Map::new();
    extra.insert("name".into(), json!(writer.info().name));
    extra.insert(
        "frame".into(),
        json!("our world (SPEC.md): +Y up, front +Z, after normalisation"),
    );
    extra.insert(
        "subject".into(),
        json!({"name": subject.name, "seed": options.seed, "fps": options.fps,
               "vertices": subject.body.mesh.rest.len(),
               "triangles": subject.body.mesh.triangles.len()}),
    );
    extra.insert(
        "normalisation".into(),
        json!({"rule": "bbox of the skinned vertices over all frames centred at the origin; uniform scale so the farthest vertex over all frames is at 0.5",
               "scale": norm.scale, "centre_before_scale": norm.centre.to_array()}),
    );
    extra.insert("mesh_bbox".into(), json!(bboxes));
    let gt = GroundTruth {
        format: GROUND_TRUTH_FORMAT.into(),
        frames: options.frames,
        joints: GroundTruthJoints {
            names: skeleton.names.clone(),
            parents: skeleton
                .parents
                .iter()
                .map(|p| p.map_or(-1, |p| p as i32))
                .collect(),
            rest_positions: skeleton
                .rest
                .iter()
                .map(|&p| norm.apply(p).to_array())
                .collect(),
        },
        positions,
        extra,
    };
    writer.write_file(GROUND_TRUTH, gt.to_json_string().as_bytes())?;
    writer.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_rate_outside_the_bounds_is_refused_before_anything_is_written() {
        let tmp = tempfile::tempdir().unwrap();
        let subject = Subject::build("worm", 0).unwrap();
        for fps in [1e-30, 0.0, -1.0, f32::NAN, f32::INFINITY, 1e5] {
            let out = tmp.path().join("d");
            let options = SynthOptions {
                frames: 2,
                size: 16,
                fps,
                ..SynthOptions::default()
            };
            let e = synthesize(&subject, &options, &out, &|| {}).unwrap_err();
            assert!(
                e.to_string().contains("is outside [0.001, 10000]"),
                "{fps}: {e}"
            );
            assert!(!out.exists(), "{fps}: wrote {}", out.display());
        }
    }
}
