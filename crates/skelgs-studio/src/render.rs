//! One frame of the studio: the Gaussians posed by the session's motion (and the field),
//! rasterised from the page's orbit camera, JPEG-encoded, with the skeleton projected.

use std::time::Instant;

use anyhow::{bail, Result};
use glam::Vec3;
use skelgs_core::{image_io, Camera, Gaussians};
use skelgs_fit::asset::{Animator, Asset};
use skelgs_render::Rasterizer;
use skelgs_rig::kinematics::joint_positions;
use skelgs_rig::skeleton::Skeleton;

use crate::protocol::{FrameHeader, JointPixel, OrbitView, View, MAX_SIDE, MIN_SIDE};
use crate::session::Current;

/// JPEG quality of the frames: sharp enough for editing, about 10× smaller than RGB.
pub const JPEG_QUALITY: u8 = 85;

/// What every render reads and nothing changes: the asset and its rig.
pub struct Scene {
    pub asset: &'static Asset,
    pub animator: Animator<'static>,
    pub skeleton: Option<Skeleton>,
    pub background: Vec3,
}

/// The camera of an orbit view: `Camera::orbit` about the origin, moved to `target`.
pub fn camera_of(v: &OrbitView, width: u32, height: u32) -> Result<Camera> {
    if !(MIN_SIDE..=MAX_SIDE).contains(&width) || !(MIN_SIDE..=MAX_SIDE).contains(&height) {
        bail!("picture {width}×{height} is not between {MIN_SIDE} and {MAX_SIDE} pixels a side");
    }
    let fields = [
        ("azimuth", v.azimuth),
        ("elevation", v.elevation),
        ("distance", v.distance),
        ("fov", v.fov),
        ("target[0]", v.target[0]),
        ("target[1]", v.target[1]),
        ("target[2]", v.target[2]),
    ];
    // Beyond 1e6 (degrees or world units) f32 keeps no precision for a camera.
    let max = skelgs_core::limits::MAX_WORLD_COORDINATE;
    if let Some((name, x)) = fields.iter().find(|(_, x)| !(x.abs() <= max)) {
        bail!("camera: {name} = {x} is not a finite number of magnitude at most {max}");
    }
    if v.distance <= 0.0 {
        bail!("camera: distance = {} must be positive", v.distance);
    }
    if !(1.0..=170.0).contains(&v.fov) {
        bail!("camera: fov = {}° is outside 1..=170°", v.fov);
    }
    let orbit = skelgs_core::camera::Orbit {
        azimuth_deg: v.azimuth,
        elevation_deg: v.elevation.clamp(-89.9, 89.9),
        radius: v.distance,
    };
    let mut cam = Camera::orbit(orbit, width, height, v.fov);
    cam.translation -= cam.rotation * Vec3::from_array(v.target);
    cam.orbit = None;
    Ok(cam)
}

/// Renders frames for one connection, keeping the rasteriser's buffers and the last
/// posed Gaussians (orbiting re-renders without re-posing).
pub struct FrameRenderer {
    rasterizer: Rasterizer,
    posed: Option<((u64, usize, bool), Gaussians)>,
}

impl Default for FrameRenderer {
    fn default() -> Self {
        FrameRenderer {
            rasterizer: Rasterizer::new(),
            posed: None,
        }
    }
}

impl FrameRenderer {
    /// Poses and rasterises `view`: the camera, the frame shown, and the pose and
    /// render times (ms). The picture is in `self.rendered()`.
    pub fn draw(
        &mut self,
        scene: &Scene,
        current: &Current,
        view: &View,
    ) -> Result<(Camera, usize, f64, f64)> {
        let cam = camera_of(&view.camera, view.width, view.height)?;
        let frame = view.frame.min(current.motion.frames - 1);
        let t0 = Instant::now();
        let key = (current.version, frame, view.nonrigid);
        if self.posed.as_ref().map(|p| p.0) != Some(key) {
            let field_time = view.nonrigid.then(|| current.field_time[frame]);
            let g = scene
                .animator
                .posed(Some(&current.motion), frame, field_time);
            self.posed = Some((key, g));
        }
        let g = &self.posed.as_ref().expect("posed above").1;
        let t1 = Instant::now();
        self.rasterizer.forward(g, &cam, scene.background);
        Ok((cam, frame, ms(t1 - t0), ms(t1.elapsed())))
    }

    /// The last picture drawn, `[H,W,3]` in [0, 1].
    pub fn rendered(&self) -> &[f32] {
        &self.rasterizer.rendered.image
    }

    /// [`FrameRenderer::draw`], JPEG-encoded, with the header the page reads.
    pub fn render(
        &mut self,
        scene: &Scene,
        current: &Current,
        view: &View,
        seq: u64,
        playing: bool,
    ) -> Result<(FrameHeader, Vec<u8>)> {
        let (cam, frame, pose_ms, render_ms) = self.draw(scene, current, view)?;
        let t2 = Instant::now();
        let jpeg = jpeg(self.rendered(), cam.width, cam.height)?;
        let encode_ms = ms(t2.elapsed());
        let frames = current.motion.frames;
        let (joints, rotation) = match &scene.skeleton {
            Some(s) if current.motion.joints() == s.len() => {
                let k = current.motion.kinematics(s, frame);
                let joints = joint_positions(s, &k)
                    .iter()
                    .map(|p| {
                        let c = cam.to_camera(p.as_vec3());
                        let z = c.z.max(1e-6);
                        JointPixel {
                            x: cam.fx * c.x / z + cam.cx,
                            y: cam.fy * c.y / z + cam.cy,
                            depth: c.z,
                        }
                    })
                    .collect();
                let rotation = view.joint.filter(|&j| j < s.len()).map(|j| {
                    skelgs_rig::edit::xyz_degrees(current.motion.rotation(frame, j)).to_array()
                });
                (joints, rotation)
            }
            _ => (Vec::new(), None),
        };
        let header = FrameHeader {
            seq,
            frame,
            frames,
            width: cam.width,
            height: cam.height,
            playing,
            joints,
            rotation,
            root: current.motion.root_translation(frame).to_array(),
            pose_ms,
            render_ms,
            encode_ms,
            jpeg_bytes: jpeg.len(),
        };
        Ok((header, jpeg))
    }
}

/// An `[H,W,3]` picture in [0, 1] as JPEG.
pub fn jpeg(rgb: &[f32], width: u32, height: u32) -> Result<Vec<u8>> {
    let rgb: Vec<u8> = rgb.iter().map(|&v| image_io::to_u8(v)).collect();
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, JPEG_QUALITY).encode(
        &rgb,
        width,
        height,
        image::ExtendedColorType::Rgb8,
    )?;
    Ok(out)
}

fn ms(d: std::time::Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Centre and radius (the 99th percentile of distances: stray Gaussians aside) of the
/// Gaussians, for framing.
pub fn bounds(g: &Gaussians) -> ([f32; 3], f32) {
    let n = g.len().max(1);
    let centre = g
        .means
        .chunks_exact(3)
        .fold(Vec3::ZERO, |a, p| a + Vec3::from_slice(p))
        / n as f32;
    let mut d: Vec<f32> = g
        .means
        .chunks_exact(3)
        .map(|p| (Vec3::from_slice(p) - centre).length())
        .filter(|d| d.is_finite())
        .collect();
    d.sort_by(f32::total_cmp);
    let radius = d.get(d.len() * 99 / 100).copied().unwrap_or(1.0).max(1e-3);
    (centre.to_array(), radius)
}
