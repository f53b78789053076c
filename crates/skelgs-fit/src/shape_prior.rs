//! A weights-free single-view shape prior: the reference silhouette inflated into a
//! closed volume, as classic single-image modelling does it (Teddy, Monster Mash,
//! Photo Wake-Up): a height field from the silhouette's distance transform with a
//! rounded profile, mirrored so the back has the front's shape. It is a guess, not a
//! measurement: it only says "the object is about as deep as it is wide, and closed".
//!
//! The fit uses it where a dataset has nothing else behind the reference view:
//!
//! - the static stage starts from Gaussians inside the inflated volume;
//! - the inflated volume is rendered from the six anchor cameras of the synthetic
//!   datasets ([`ANCHOR_VIEWS`]) as pseudo views: masks, and colours (each point of
//!   the volume takes the reference colour of the pixel it lies behind, so the back
//!   mirrors the front);
//! - the stages train on a few of them per step with their own, lower weights (a
//!   fraction of the reference view's, [`ShapePriorConfig`]); the dynamic stages see
//!   every frame's inflated silhouette as a mask only.

use glam::Vec3;
use rand::Rng;
use rayon::prelude::*;
use skelgs_core::dataset::{Dataset, Target, ANCHOR_VIEWS};
use skelgs_core::{Camera, Gaussians, Orbit};
use skelgs_render::{Gradients, Rasterizer};

use crate::config::{GaussianLr, Losses, ShapePriorConfig, ShapePriorFrames};
use crate::loss::{view_loss, LossBuffers};
use crate::model::GaussianModel;
use crate::FitError;

/// A pixel is inside the silhouette when its alpha is above this.
const INSIDE: f32 = 0.5;

/// Stands for an infinite squared distance in the distance transform (above any real
/// one: images are at most 32768 pixels on a side).
const FAR: f64 = 1e12;

/// The squared distance of every sample to the nearest sample where `f` is 0, with
/// `f = FAR` elsewhere: the lower envelope of the parabolas `(q − p)² + f(p)`
/// (Felzenszwalb and Huttenlocher's one-dimensional pass).
fn squared_distance_1d(f: &[f64], out: &mut [f64]) {
    let n = f.len();
    let mut v = vec![0usize; n];
    let mut z = vec![0f64; n + 1];
    let (mut k, inf) = (0usize, f64::INFINITY);
    z[0] = -inf;
    z[1] = inf;
    let meet = |q: usize, p: usize| {
        let (q2, p2) = ((q * q) as f64, (p * p) as f64);
        ((f[q] + q2) - (f[p] + p2)) / (2.0 * (q as f64 - p as f64))
    };
    for q in 1..n {
        let mut s = meet(q, v[k]);
        while s <= z[k] {
            k -= 1;
            s = meet(q, v[k]);
        }
        k += 1;
        v[k] = q;
        z[k] = s;
        z[k + 1] = inf;
    }
    k = 0;
    for (q, o) in out.iter_mut().enumerate() {
        while z[k + 1] < q as f64 {
            k += 1;
        }
        let d = q as f64 - v[k] as f64;
        *o = d * d + f[v[k]];
    }
}

/// The Euclidean distance (pixels) from each inside pixel's centre to the nearest
/// outside pixel's centre, the image being surrounded by outside pixels; 0 outside.
pub fn distance_transform(inside: &[bool], width: usize, height: usize) -> Vec<f32> {
    assert_eq!(inside.len(), width * height, "mask size");
    // Padded by one outside pixel on every side, so every row and column has a zero.
    let (pw, ph) = (width + 2, height + 2);
    let mut grid = vec![0f64; pw * ph];
    for y in 0..height {
        for x in 0..width {
            if inside[y * width + x] {
                grid[(y + 1) * pw + x + 1] = FAR;
            }
        }
    }
    let mut rows = vec![0f64; pw * ph];
    rows.par_chunks_mut(pw)
        .zip(grid.par_chunks(pw))
        .for_each(|(o, f)| squared_distance_1d(f, o));
    let columns: Vec<Vec<f64>> = (0..pw)
        .into_par_iter()
        .map(|x| {
            let f: Vec<f64> = (0..ph).map(|y| rows[y * pw + x]).collect();
            let mut o = vec![0f64; ph];
            squared_distance_1d(&f, &mut o);
            o
        })
        .collect();
    let mut out = vec![0f32; width * height];
    for y in 0..height {
        for x in 0..width {
            out[y * width + x] = columns[x + 1][y + 1].sqrt() as f32;
        }
    }
    out
}

/// The inflated silhouette as a height field: the half-depth (pixels) of every pixel,
/// and the depth scale `R` it was made with.
#[derive(Clone, Debug, PartialEq)]
pub struct Inflation {
    pub half_depth: Vec<f32>,
    pub radius: f32,
}

/// Inflates a silhouette. With `d` the smoothed distance to the silhouette's edge, the
/// half-depth is the circular profile `sqrt(2 R d − d²)` for `d ≤ R` and `R` beyond:
/// vertical at the edge (so front and back meet there and the volume is closed), flat
/// on top (C¹ at `d = R`). `R` is `depth_scale` times twice the mean of `d` over the
/// silhouette: for a strip of half-width `w` that is `w`, a round cross-section. `None`
/// for an empty silhouette.
pub fn inflate(
    inside: &[bool],
    width: usize,
    height: usize,
    depth_scale: f32,
) -> Option<Inflation> {
    let count = inside.iter().filter(|&&i| i).count();
    if count == 0 {
        return None;
    }
    // The edge lies half a pixel beyond the outermost inside centres.
    let mut d: Vec<f32> = distance_transform(inside, width, height)
        .iter()
        .zip(inside)
        .map(|(&t, &i)| if i { t - 0.5 } else { 0.0 })
        .collect();
    // Two 3×3 box passes round the distance's crease along the medial axis.
    for _ in 0..2 {
        d = box_blur_inside(&d, inside, width, height);
    }
    let mean = d.iter().sum::<f32>() / count as f32;
    let radius = (depth_scale * 2.0 * mean).max(0.5);
    let half_depth = d
        .iter()
        .zip(inside)
        .map(|(&d, &i)| {
            if !i {
                return 0.0;
            }
            let d = d.clamp(0.25, radius);
            (2.0 * radius * d - d * d).sqrt()
        })
        .collect();
    Some(Inflation { half_depth, radius })
}

/// The mean of each inside pixel's 3×3 neighbourhood (outside pixels count as 0).
fn box_blur_inside(v: &[f32], inside: &[bool], width: usize, height: usize) -> Vec<f32> {
    let mut out = vec![0f32; v.len()];
    for y in 0..height {
        for x in 0..width {
            if !inside[y * width + x] {
                continue;
            }
            let mut sum = 0.0;
            for yy in y.saturating_sub(1)..(y + 2).min(height) {
                for xx in x.saturating_sub(1)..(x + 2).min(width) {
                    sum += v[yy * width + xx];
                }
            }
            out[y * width + x] = sum / 9.0;
        }
    }
    out
}

/// The six pseudo anchor cameras about `reference`: its distance to the origin, its
/// intrinsics and size, at [`ANCHOR_VIEWS`] relative to where it looks from.
pub fn anchor_cameras(reference: &Camera) -> Vec<Camera> {
    let o = reference.orbit_of_centre();
    let fov = 2.0
        * (0.5 * reference.height as f32 / reference.fy)
            .atan()
            .to_degrees();
    ANCHOR_VIEWS
        .iter()
        .map(|&(az, el)| {
            let mut c = Camera::orbit(
                Orbit {
                    azimuth_deg: o.azimuth_deg + az,
                    elevation_deg: (o.elevation_deg + el).clamp(-89.0, 89.0),
                    radius: o.radius,
                },
                reference.width,
                reference.height,
                fov,
            );
            (c.fx, c.fy, c.cx, c.cy) = (reference.fx, reference.fy, reference.cx, reference.cy);
            c
        })
        .collect()
}

/// One frame's inflated volume in the world: the points along each silhouette pixel's
/// reference ray whose depth is within the half-depth of the volume's middle (the world
/// origin's depth plus `shape_prior.depth_offset`).
pub struct Volume {
    camera: Camera,
    /// Camera-space depth of the volume's middle: the world origin's, where the object
    /// is assumed centred, plus the configured offset.
    centre_depth: f32,
    inside: Vec<bool>,
    /// Half-depth along the camera's z in world units (0 outside).
    half_depth: Vec<f32>,
    /// The reference colour of every pixel, un-composited from the background.
    colour: Vec<Vec3>,
}

/// Why a frame has no inflated volume.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum NoVolume {
    EmptyMask,
    BehindCamera { depth_offset: f32 },
}

impl std::fmt::Display for NoVolume {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            NoVolume::EmptyMask => {
                write!(f, "the mask is empty, so the shape prior has no silhouette to inflate")
            }
            NoVolume::BehindCamera { depth_offset } => write!(
                f,
                "shape_prior.depth_offset ({depth_offset}) puts the inflated volume's middle behind the camera"
            ),
        }
    }
}

impl Volume {
    /// The volume of the reference view's `target`, its middle `depth_offset` behind
    /// the world origin; none when its mask is empty or that middle is not in front of
    /// the camera.
    pub fn new(
        camera: &Camera,
        target: &Target,
        background: Vec3,
        depth_scale: f32,
        depth_offset: f32,
    ) -> Result<Volume, NoVolume> {
        let (w, h) = (target.width as usize, target.height as usize);
        let inside: Vec<bool> = target.alpha.iter().map(|&a| a > INSIDE).collect();
        let inflation = inflate(&inside, w, h, depth_scale).ok_or(NoVolume::EmptyMask)?;
        let centre_depth = camera.to_camera(Vec3::ZERO).z + depth_offset;
        if !(centre_depth > 0.0) {
            return Err(NoVolume::BehindCamera { depth_offset });
        }
        // A pixel at the centre's depth spans centre_depth / fx world units.
        let world_per_pixel = centre_depth / camera.fx;
        let colour = (0..w * h)
            .map(|i| {
                let a = target.alpha[i];
                let rgb = Vec3::from_slice(&target.rgb[3 * i..3 * i + 3]);
                if a > INSIDE {
                    ((rgb - background * (1.0 - a)) / a).clamp(Vec3::ZERO, Vec3::ONE)
                } else {
                    rgb
                }
            })
            .collect();
        Ok(Volume {
            camera: camera.clone(),
            centre_depth,
            inside,
            half_depth: inflation
                .half_depth
                .iter()
                .map(|&d| d * world_per_pixel)
                .collect(),
            colour,
        })
    }

    /// The world point at pixel `(x, y)` (fractional) of the reference camera at
    /// camera-space depth `z`.
    fn point(&self, x: f32, y: f32, z: f32) -> Vec3 {
        let c = &self.camera;
        let p = Vec3::new((x - c.cx) / c.fx * z, (y - c.cy) / c.fy * z, z);
        c.rotation.transpose() * (p - c.translation)
    }

    /// Whether the world point `p` is inside the volume.
    pub fn contains(&self, p: Vec3) -> bool {
        let c = &self.camera;
        let q = c.to_camera(p);
        if q.z <= 0.0 {
            return false;
        }
        let (u, v) = (c.fx * q.x / q.z + c.cx, c.fy * q.y / q.z + c.cy);
        let (w, h) = (c.width as f32, c.height as f32);
        if !(u >= 0.0 && v >= 0.0 && u < w && v < h) {
            return false;
        }
        let i = v as usize * c.width as usize + u as usize;
        self.inside[i] && (q.z - self.centre_depth).abs() <= self.half_depth[i]
    }

    /// Samples filling the volume: every silhouette pixel's centre ray at depth steps of
    /// half a pixel, as (world point, pixel).
    fn samples(&self) -> Vec<(Vec3, usize)> {
        let c = &self.camera;
        let w = c.width as usize;
        let step = 0.5 * self.centre_depth / c.fx;
        let mut out = Vec::new();
        for (i, &hd) in self.half_depth.iter().enumerate() {
            if !self.inside[i] {
                continue;
            }
            let (x, y) = ((i % w) as f32 + 0.5, (i / w) as f32 + 0.5);
            let n = (2.0 * hd / step).ceil().max(1.0) as usize;
            for s in 0..=n {
                let z = self.centre_depth - hd + 2.0 * hd * s as f32 / n as f32;
                out.push((self.point(x, y, z), i));
            }
        }
        out
    }

    /// The volume seen from `camera`: a binary mask, and (with `colour`) each covered
    /// pixel's colour from the nearest sample, composited over `background`. Samples are
    /// splatted to the pixel they fall in, and a 3×3 closing fills the pinholes between
    /// them (a filled pixel takes the colour of a covered neighbour).
    pub fn render(&self, camera: &Camera, colour: bool, background: Vec3) -> Target {
        self.render_samples(&self.samples(), camera, colour, background)
    }

    fn render_samples(
        &self,
        samples: &[(Vec3, usize)],
        camera: &Camera,
        colour: bool,
        background: Vec3,
    ) -> Target {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let mut depth = vec![f32::INFINITY; w * h];
        let mut source = vec![usize::MAX; w * h];
        for &(p, pixel) in samples {
            let q = camera.to_camera(p);
            if q.z <= 0.01 {
                continue;
            }
            let (u, v) = (
                camera.fx * q.x / q.z + camera.cx,
                camera.fy * q.y / q.z + camera.cy,
            );
            if !(u >= 0.0 && v >= 0.0 && u < w as f32 && v < h as f32) {
                continue;
            }
            let i = v as usize * w + u as usize;
            if q.z < depth[i] {
                depth[i] = q.z;
                source[i] = pixel;
            }
        }
        let covered: Vec<bool> = source.iter().map(|&s| s != usize::MAX).collect();
        let closed = erode(&dilate(&covered, w, h), w, h);
        let mut rgb = Vec::with_capacity(3 * w * h);
        let mut alpha = Vec::with_capacity(w * h);
        for i in 0..w * h {
            if !closed[i] {
                rgb.extend_from_slice(&background.to_array());
                alpha.push(0.0);
                continue;
            }
            alpha.push(1.0);
            let c = if !colour {
                background
            } else if covered[i] {
                self.colour[source[i]]
            } else {
                neighbour(&source, i, w, h).map_or(background, |s| self.colour[s])
            };
            rgb.extend_from_slice(&c.to_array());
        }
        Target {
            width: w as u32,
            height: h as u32,
            rgb,
            alpha,
        }
    }

    /// `n` random points inside the volume (a silhouette pixel with probability ∝ its
    /// depth, a point within it, a depth within its extent) and their reference colours.
    pub fn random_points(&self, n: usize, rng: &mut impl Rng) -> (Vec<Vec3>, Vec<Vec3>) {
        let w = self.camera.width as usize;
        let pixels: Vec<usize> = (0..self.inside.len()).filter(|&i| self.inside[i]).collect();
        let mut cumulative = Vec::with_capacity(pixels.len());
        let mut total = 0.0f64;
        for &i in &pixels {
            total += self.half_depth[i] as f64;
            cumulative.push(total);
        }
        let (mut points, mut colours) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for _ in 0..n {
            let u = rng.random::<f64>() * total;
            let k = cumulative
                .partition_point(|&c| c <= u)
                .min(pixels.len() - 1);
            let i = pixels[k];
            let x = (i % w) as f32 + rng.random::<f32>();
            let y = (i / w) as f32 + rng.random::<f32>();
            let z = self.centre_depth + self.half_depth[i] * rng.random_range(-1.0f32..=1.0);
            points.push(self.point(x, y, z));
            colours.push(self.colour[i]);
        }
        (points, colours)
    }
}

fn dilate(m: &[bool], w: usize, h: usize) -> Vec<bool> {
    morph(m, w, h, true)
}

fn erode(m: &[bool], w: usize, h: usize) -> Vec<bool> {
    morph(m, w, h, false)
}

/// 3×3 dilation (`any`) or erosion (not `any`: all neighbours inside the image set).
fn morph(m: &[bool], w: usize, h: usize, any: bool) -> Vec<bool> {
    let mut out = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut hit = !any;
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                    let v = xx >= 0
                        && yy >= 0
                        && (xx as usize) < w
                        && (yy as usize) < h
                        && m[yy as usize * w + xx as usize];
                    if any {
                        hit |= v;
                    } else {
                        hit &= v || xx < 0 || yy < 0 || xx as usize >= w || yy as usize >= h;
                    }
                }
            }
            out[y * w + x] = hit;
        }
    }
    out
}

/// The source of a covered pixel next to pixel `i` (the nearest seen colour), or none.
fn neighbour(source: &[usize], i: usize, w: usize, h: usize) -> Option<usize> {
    let (x, y) = ((i % w) as i64, (i / w) as i64);
    for r in 1..=2i64 {
        for dy in -r..=r {
            for dx in -r..=r {
                let (xx, yy) = (x + dx, y + dy);
                if xx >= 0 && yy >= 0 && (xx as usize) < w && (yy as usize) < h {
                    let s = source[yy as usize * w + xx as usize];
                    if s != usize::MAX {
                        return Some(s);
                    }
                }
            }
        }
    }
    None
}

/// The shape prior of a fit: the pseudo anchor cameras, the canonical frame's volume
/// and pseudo views (mask and colour), and, for the dynamic stages, every frame's
/// pseudo masks.
pub struct ShapePrior {
    pub config: ShapePriorConfig,
    pub cameras: Vec<Camera>,
    pub canonical_frame: usize,
    pub background: Vec3,
    volume: Volume,
    canonical: Vec<Target>,
    /// Per frame, per camera, the inflated silhouette (one byte per pixel, 0 or 1);
    /// `None` for a frame whose reference mask is empty. Empty until
    /// [`ShapePrior::add_frame_masks`].
    masks: Vec<Option<Vec<Vec<u8>>>>,
}

impl ShapePrior {
    /// The shape prior of `dataset`'s reference view at `frame` (the canonical frame).
    pub fn new(
        dataset: &Dataset,
        frame: usize,
        config: &ShapePriorConfig,
    ) -> Result<ShapePrior, FitError> {
        let info = &dataset.info;
        let reference = &info.views[info.reference()];
        let target = dataset.load(info.reference(), frame)?;
        let volume = Volume::new(
            &reference.camera,
            &target,
            info.background,
            config.depth_scale,
            config.depth_offset,
        )
        .map_err(|why| FitError::Asset {
            path: dataset.dir.clone(),
            message: format!(
                "view {} frame {frame}: {why} (fit with --shape-prior none)",
                reference.name
            ),
        })?;
        let cameras = anchor_cameras(&reference.camera);
        let samples = volume.samples();
        let canonical: Vec<Target> = cameras
            .par_iter()
            .map(|c| volume.render_samples(&samples, c, true, info.background))
            .collect();
        tracing::info!(
            "shape prior: the reference silhouette of frame {frame} inflated ({} volume samples), seen from {} pseudo anchor cameras",
            samples.len(),
            cameras.len()
        );
        Ok(ShapePrior {
            config: config.clone(),
            cameras,
            canonical_frame: frame,
            background: info.background,
            volume,
            canonical,
            masks: Vec::new(),
        })
    }

    /// Inflates every frame's reference silhouette for the dynamic stages (when the
    /// configuration asks for all frames; done once).
    pub fn add_frame_masks(&mut self, dataset: &Dataset) -> Result<(), FitError> {
        if self.config.frames != ShapePriorFrames::All || !self.masks.is_empty() {
            return Ok(());
        }
        let info = &dataset.info;
        let camera = &info.views[info.reference()].camera;
        let mut masks = Vec::with_capacity(info.frames);
        for frame in 0..info.frames {
            let target = dataset.load(info.reference(), frame)?;
            let volume = match Volume::new(
                camera,
                &target,
                info.background,
                self.config.depth_scale,
                self.config.depth_offset,
            ) {
                Ok(volume) => volume,
                Err(why) => {
                    tracing::warn!("shape prior: frame {frame}: {why}; no pseudo masks there");
                    masks.push(None);
                    continue;
                }
            };
            let samples = volume.samples();
            let views: Vec<Vec<u8>> = self
                .cameras
                .par_iter()
                .map(|c| {
                    let t = volume.render_samples(&samples, c, false, info.background);
                    t.alpha.iter().map(|&a| (a > 0.5) as u8).collect()
                })
                .collect();
            masks.push(Some(views));
        }
        tracing::info!("shape prior: pseudo masks of {} frames", info.frames);
        self.masks = masks;
        Ok(())
    }

    /// The canonical frame's pseudo views (mask and colour), one per camera.
    pub fn canonical_views(&self) -> &[Target] {
        &self.canonical
    }

    /// The canonical frame's inflated volume.
    pub fn volume(&self) -> &Volume {
        &self.volume
    }

    /// `n` Gaussians inside the canonical volume, with the reference colours.
    pub fn initial_model(
        &self,
        n: usize,
        sh_degree: u32,
        object_radius: f32,
        lr: &GaussianLr,
        steps: u32,
        rng: &mut impl Rng,
    ) -> GaussianModel {
        let (points, colours) = self.volume.random_points(n, rng);
        GaussianModel::at_points(&points, &colours, sh_degree, object_radius, lr, steps)
    }

    /// The pseudo views of a step: `views_per_step` distinct cameras.
    pub fn draw(&self, rng: &mut impl Rng) -> Vec<usize> {
        let n = (self.config.views_per_step as usize).min(self.cameras.len());
        rand::seq::index::sample(rng, self.cameras.len(), n).into_vec()
    }

    /// The loss terms of a pseudo view for a stage whose own are `stage`: its weights
    /// times the configured fractions, and no RGB term without `colour`.
    pub fn losses(&self, stage: &Losses, colour: bool) -> Losses {
        Losses {
            lambda_rgb: if colour {
                stage.lambda_rgb * self.config.rgb_weight
            } else {
                0.0
            },
            lambda_mask: stage.lambda_mask * self.config.mask_weight,
            lambda_mask_coarse: stage.lambda_mask_coarse * self.config.mask_weight,
            ..*stage
        }
    }

    /// Renders `g` from the step's pseudo cameras at `frame` and adds the gradient of
    /// their mask loss (the frame's inflated silhouette) into `grads`, each weighted by
    /// `weight / views_per_step`; returns their weighted loss. Nothing for a frame with
    /// no pseudo masks.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn add_frame_views(
        &self,
        rng: &mut impl Rng,
        frame: usize,
        raster: &mut Rasterizer,
        g: &Gaussians,
        stage: &Losses,
        weight: f32,
        buf: &mut LossBuffers,
        grads: &mut Gradients,
    ) -> f64 {
        let Some(Some(masks)) = self.masks.get(frame) else {
            return 0.0;
        };
        let losses = self.losses(stage, false);
        if losses.lambda_mask <= 0.0 {
            return 0.0;
        }
        let views = self.draw(rng);
        let w = weight / views.len() as f32;
        let mut loss = 0.0;
        for v in views {
            let camera = &self.cameras[v];
            let target = Target {
                width: camera.width,
                height: camera.height,
                rgb: vec![0.0; 3 * camera.pixel_count()],
                alpha: masks[v].iter().map(|&m| m as f32).collect(),
            };
            let out = raster.forward(g, camera, self.background);
            let (l, _) = view_loss(&losses, &out.image, &out.alpha, &target, w, buf);
            loss += w as f64 * l;
            raster.backward(g, &buf.d_image, &buf.d_alpha, grads);
        }
        loss
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn disc(size: usize, radius: f32) -> Vec<bool> {
        let c = size as f32 / 2.0;
        (0..size * size)
            .map(|i| {
                let (x, y) = ((i % size) as f32 + 0.5 - c, (i / size) as f32 + 0.5 - c);
                (x * x + y * y).sqrt() < radius
            })
            .collect()
    }

    #[test]
    fn distance_transform_matches_brute_force() {
        // An irregular mask: a disc, a bar and a hole.
        let (w, h) = (23, 17);
        let mut inside = vec![false; w * h];
        for y in 0..h {
            for x in 0..w {
                let (dx, dy) = (x as f32 - 8.0, y as f32 - 8.0);
                inside[y * w + x] =
                    (dx * dx + dy * dy < 36.0 || (y == 3 && x > 10)) && !(x == 8 && y == 8);
            }
        }
        let d = distance_transform(&inside, w, h);
        for y in 0..h as i64 {
            for x in 0..w as i64 {
                let i = y as usize * w + x as usize;
                // Outside pixels, including the ring just beyond the image.
                let mut best = f32::INFINITY;
                for yy in -1..=h as i64 {
                    for xx in -1..=w as i64 {
                        let out = xx < 0
                            || yy < 0
                            || xx >= w as i64
                            || yy >= h as i64
                            || !inside[yy as usize * w + xx as usize];
                        if out {
                            let (a, b) = ((xx - x) as f32, (yy - y) as f32);
                            best = best.min((a * a + b * b).sqrt());
                        }
                    }
                }
                let want = if inside[i] { best } else { 0.0 };
                assert!((d[i] - want).abs() < 1e-5, "({x}, {y}): {} vs {want}", d[i]);
            }
        }
    }

    #[test]
    fn inflating_a_disc_gives_a_rounded_closed_height_field() {
        let (size, r) = (64, 20.0);
        let inside = disc(size, r);
        let inf = inflate(&inside, size, size, 1.0).unwrap();
        // Twice the mean distance to the edge of a disc is 2r/3.
        assert!(
            (inf.radius - 2.0 * r / 3.0).abs() < 1.5,
            "R = {}",
            inf.radius
        );
        let at = |x: usize, y: usize| inf.half_depth[y * size + x];
        let c = size / 2;
        // Flat top at R in the middle, rising steeply from the edge, zero outside.
        assert!((at(c, c) - inf.radius).abs() < 1e-3);
        assert!(at(c + 19, c) < 0.5 * inf.radius);
        assert!(at(c + 19, c) > 0.0);
        assert_eq!(at(1, 1), 0.0);
        // Monotone from the edge to the centre along a radius, and symmetric.
        for x in c..c + 19 {
            assert!(at(x, c) >= at(x + 1, c) - 1e-4, "x = {x}");
            assert!((at(x, c) - at(size - 1 - x, c)).abs() < 1e-3);
        }
        assert!(inflate(&vec![false; 16], 4, 4, 1.0).is_none());
    }

    #[test]
    fn a_strip_inflates_to_a_round_cross_section() {
        // A long horizontal strip 21 pixels high: its depth should be about its width.
        let (w, h) = (200, 41);
        let inside: Vec<bool> = (0..w * h)
            .map(|i| (10..31).contains(&(i / w)) && (5..195).contains(&(i % w)))
            .collect();
        let inf = inflate(&inside, w, h, 1.0).unwrap();
        let middle = inf.half_depth[20 * w + 100];
        assert!((middle - 10.5).abs() < 1.5, "half-depth {middle}");
        let twice = inflate(&inside, w, h, 2.0).unwrap();
        assert!(twice.half_depth[20 * w + 100] > 1.3 * middle);
    }

    fn reference(size: u32) -> Camera {
        camera_at(0.0, size)
    }

    /// A sphere of radius `r` at the origin as the reference camera sees it: a disc,
    /// red on the left half, blue on the right.
    fn sphere_target(camera: &Camera, r: f32) -> Target {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let d = camera.to_camera(Vec3::ZERO).z;
        let pixel_radius = camera.fx * r / (d * d - r * r).sqrt();
        let (mut rgb, mut alpha) = (Vec::new(), Vec::new());
        for y in 0..h {
            for x in 0..w {
                let (dx, dy) = (x as f32 + 0.5 - camera.cx, y as f32 + 0.5 - camera.cy);
                let a = ((dx * dx + dy * dy).sqrt() < pixel_radius) as u8 as f32;
                let c = if dx < 0.0 {
                    [1.0, 0.0, 0.0]
                } else {
                    [0.0, 0.0, 1.0]
                };
                rgb.extend(c.iter().map(|&c| c * a + (1.0 - a)));
                alpha.push(a);
            }
        }
        Target {
            width: w as u32,
            height: h as u32,
            rgb,
            alpha,
        }
    }

    fn iou(a: &[f32], b: &[f32]) -> f32 {
        let (mut i, mut u) = (0.0, 0.0);
        for (&x, &y) in a.iter().zip(b) {
            i += (x > 0.5 && y > 0.5) as u8 as f32;
            u += (x > 0.5 || y > 0.5) as u8 as f32;
        }
        i / u
    }

    #[test]
    fn pseudo_views_of_an_inflated_ball_look_like_a_ball() {
        let camera = reference(96);
        let r = 0.4;
        let target = sphere_target(&camera, r);
        let bg = Vec3::ONE;
        let volume = Volume::new(&camera, &target, bg, 1.5, 0.0).unwrap();
        assert!(volume.contains(Vec3::ZERO));
        assert!(!volume.contains(Vec3::new(0.0, 0.0, 0.45)));
        assert!(!volume.contains(Vec3::new(0.45, 0.0, 0.0)));
        // An offset moves the volume's middle along the reference axis: 0.3 towards the
        // camera (at +z) holds the point 0.3 in front of the origin and not the one behind.
        let nearer = Volume::new(&camera, &target, bg, 1.5, -0.3).unwrap();
        assert!(nearer.contains(Vec3::new(0.0, 0.0, 0.3)));
        assert!(!nearer.contains(Vec3::new(0.0, 0.0, -0.3)));
        assert!(volume.contains(Vec3::new(0.0, 0.0, -0.3)));
        assert!(
            Volume::new(&camera, &target, bg, 1.5, -2.5).err()
                == Some(NoVolume::BehindCamera { depth_offset: -2.5 }),
            "behind the camera"
        );
        // Depth scale 1.5 makes the disc's flat-topped profile about as deep as the
        // ball: every pseudo view is nearly the ball's own silhouette.
        for cam in anchor_cameras(&camera) {
            let seen = volume.render(&cam, true, bg);
            let ball = sphere_target(&cam, r);
            let score = iou(&seen.alpha, &ball.alpha);
            assert!(score > 0.8, "IoU {score} at {:?}", cam.orbit_of_centre());
        }
        // Mirrored colours: from behind (azimuth 180) the reference's left (red) half is
        // on the right of the image.
        let back = reference_at(180.0);
        let seen = volume.render(&back, true, bg);
        let px = |x: usize| {
            let i = 48 * 96 + x;
            Vec3::from_slice(&seen.rgb[3 * i..3 * i + 3])
        };
        assert!(
            px(60).x > 0.9 && px(60).z < 0.1,
            "right of the back view: {}",
            px(60)
        );
        assert!(
            px(36).z > 0.9 && px(36).x < 0.1,
            "left of the back view: {}",
            px(36)
        );
        // Initial points lie in the volume.
        let mut rng = crate::rng::step_rng(0, crate::rng::Purpose::ShapePriorInit, 0);
        let (points, colours) = volume.random_points(500, &mut rng);
        let inside = points.iter().filter(|p| volume.contains(**p)).count();
        assert!(inside >= 490, "{inside} of 500 inside");
        assert!(colours.iter().all(|c| c.y < 0.01));
    }

    fn reference_at(azimuth: f32) -> Camera {
        camera_at(azimuth, 96)
    }

    /// An orbit camera at radius 2 with the datasets' focal length (280 px at 256).
    fn camera_at(azimuth_deg: f32, size: u32) -> Camera {
        let mut c = Camera::orbit(
            Orbit {
                azimuth_deg,
                elevation_deg: 0.0,
                radius: 2.0,
            },
            size,
            size,
            49.1,
        );
        c.fx = 280.0 * size as f32 / 256.0;
        c.fy = c.fx;
        c
    }

    #[test]
    fn anchor_cameras_follow_the_reference() {
        let r = reference(64);
        let cams = anchor_cameras(&r);
        assert_eq!(cams.len(), 6);
        for (c, &(az, el)) in cams.iter().zip(&ANCHOR_VIEWS) {
            let o = c.orbit_of_centre();
            let daz = (o.azimuth_deg - az).rem_euclid(360.0);
            assert!(daz < 1e-2 || daz > 360.0 - 1e-2, "{o:?}");
            assert!((o.elevation_deg - el).abs() < 1e-2);
            assert!((o.radius - 2.0).abs() < 1e-4);
            assert_eq!((c.fx, c.cx, c.width), (r.fx, r.cx, r.width));
        }
    }
}
