//! The whole extraction: density grid → solid → surface → medial balls → tree.

use std::time::Instant;

use glam::Vec3;
use serde::{Deserialize, Serialize};
use skelgs_core::Gaussians;

use crate::grid::{density, Occupancy};
use crate::joints::{self, JointOptions};
use crate::skeleton::Skeleton;
use crate::surface::{self, TriMesh};
use crate::tree::{self, TreeOptions};
use crate::RigError;

/// Everything the extraction is configured by.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RigOptions {
    /// Grid cells along the longest side of the Gaussians' bounds.
    pub resolution: usize,
    /// Density iso-level of the surface.
    pub iso: f32,
    /// Gaps in a shell of Gaussians up to about twice this many voxels are closed
    /// before the cavity is filled (at most `grid::MARGIN − 1`).
    pub closing: usize,
    /// At most this many joints: crowded balls are merged further until it holds.
    pub max_joints: usize,
    pub joints: JointOptions,
    pub tree: TreeOptions,
}

impl Default for RigOptions {
    fn default() -> Self {
        RigOptions {
            resolution: 128,
            iso: 0.5,
            closing: 2,
            max_joints: 40,
            joints: JointOptions::default(),
            tree: TreeOptions::default(),
        }
    }
}

/// The products of the extraction and the time of each step.
pub struct Extraction {
    pub occupancy: Occupancy,
    /// The largest connected component of the surface, coloured from the Gaussians.
    pub surface: TriMesh,
    /// The object radius the relative options were scaled by.
    pub scale: f32,
    pub skeleton: Skeleton,
    pub timings: Vec<(&'static str, f64)>,
}

/// The solid and the outer surface of a model.
pub struct Surface {
    pub occupancy: Occupancy,
    pub mesh: TriMesh,
    /// The object radius: the farthest surface point from the surface's box centre.
    pub scale: f32,
    pub timings: Vec<(&'static str, f64)>,
}

/// The solid and the outer surface of `g`, with the time of each step.
pub fn surface_of(g: &Gaussians, opts: &RigOptions) -> Result<Surface, RigError> {
    let mut timings = Vec::new();
    let mut clock = Instant::now();
    let invalid = |message: String| RigError::Invalid {
        origin: "canonical Gaussians".into(),
        message,
    };
    let grid = density(g, opts.resolution);
    timings.push(("density grid", clock.elapsed().as_secs_f64()));
    clock = Instant::now();
    let occupancy = Occupancy::new(&grid, opts.iso, opts.closing.min(crate::grid::MARGIN - 1));
    if !occupancy.inside.iter().any(|&b| b) {
        return Err(invalid(format!(
            "no grid point reaches density {}: nothing to rig (lower the iso level?)",
            opts.iso
        )));
    }
    timings.push(("solid", clock.elapsed().as_secs_f64()));
    clock = Instant::now();
    let all = surface::extract(&occupancy.surface_field(opts.iso), opts.iso);
    let mut mesh = all.largest_component();
    tracing::debug!(
        "surface: {} of {} triangles in the largest component, area {:.4}, enclosed volume {:.5}, solid volume {:.5}",
        mesh.triangles.len(),
        all.triangles.len(),
        mesh.area(),
        mesh.volume(),
        occupancy.volume()
    );
    mesh.colour_from(g);
    timings.push(("surface", clock.elapsed().as_secs_f64()));
    let (lo, hi) = mesh
        .positions
        .iter()
        .fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), p| {
            (lo.min(*p), hi.max(*p))
        });
    let centre = 0.5 * (lo + hi);
    let scale = mesh
        .positions
        .iter()
        .map(|p| (*p - centre).length())
        .fold(0.0f32, f32::max);
    if scale.is_nan() || scale <= 0.0 {
        return Err(invalid("the surface is empty".into()));
    }
    Ok(Surface {
        occupancy,
        mesh,
        scale,
        timings,
    })
}

/// Surface and skeleton of `g`.
pub fn extract(g: &Gaussians, opts: &RigOptions) -> Result<Extraction, RigError> {
    let Surface {
        occupancy,
        mesh,
        scale,
        mut timings,
    } = surface_of(g, opts)?;
    let mut clock = Instant::now();
    let mut balls = joints::select(&mesh, &occupancy, scale, &opts.joints);
    let mut distance = opts.joints.merge_distance * scale;
    while balls.len() > opts.max_joints.max(1) {
        distance *= 1.25;
        balls = joints::merge(balls, distance, &occupancy);
    }
    timings.push(("joints", clock.elapsed().as_secs_f64()));
    clock = Instant::now();
    let mut skeleton = tree::build(balls, &occupancy, scale, &opts.tree, opts.max_joints);
    skeleton.names = crate::naming::structural_names(&skeleton, scale, &mesh.positions);
    timings.push(("tree", clock.elapsed().as_secs_f64()));
    if skeleton.is_empty() {
        return Err(RigError::Invalid {
            origin: "canonical Gaussians".into(),
            message: "no joint could be placed inside the surface".into(),
        });
    }
    Ok(Extraction {
        occupancy,
        surface: mesh,
        scale,
        skeleton,
        timings,
    })
}
