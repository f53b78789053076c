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
#[serde(deny_unknown_fields)]
pub struct RigOptions {
    /// Grid cells along the longest side of the Gaussians' bounds.
    pub resolution: usize,
    /// Density iso-level of the surface.
    pub iso: f32,
    pub joints: JointOptions,
    pub tree: TreeOptions,
}

impl Default for RigOptions {
    fn default() -> Self {
        RigOptions {
            resolution: 128,
            iso: 0.5,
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

/// Surface and skeleton of `g`.
pub fn extract(g: &Gaussians, opts: &RigOptions) -> Result<Extraction, RigError> {
    let mut timings = Vec::new();
    let mut clock = Instant::now();
    let mut lap = |name: &'static str, timings: &mut Vec<(&'static str, f64)>| {
        timings.push((name, clock.elapsed().as_secs_f64()));
        clock = Instant::now();
    };
    let invalid = |message: String| RigError::Invalid {
        origin: "canonical Gaussians".into(),
        message,
    };
    let grid = density(g, opts.resolution);
    lap("density grid", &mut timings);
    let occupancy = Occupancy::new(&grid, opts.iso);
    if !occupancy.inside.iter().any(|&b| b) {
        return Err(invalid(format!(
            "no grid point reaches density {}: nothing to rig (lower the iso level?)",
            opts.iso
        )));
    }
    lap("solid", &mut timings);
    let mut mesh =
        surface::extract(&occupancy.surface_field(opts.iso), opts.iso).largest_component();
    mesh.colour_from(g);
    lap("surface", &mut timings);
    let centre = {
        let (lo, hi) = mesh
            .positions
            .iter()
            .fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(*p), hi.max(*p))
            });
        0.5 * (lo + hi)
    };
    let scale = mesh
        .positions
        .iter()
        .map(|p| (*p - centre).length())
        .fold(0.0f32, f32::max);
    if scale.is_nan() || scale <= 0.0 {
        return Err(invalid("the surface is empty".into()));
    }
    let balls = joints::select(&mesh, &occupancy, scale, &opts.joints);
    lap("joints", &mut timings);
    let skeleton = tree::build(balls, &occupancy, scale, &opts.tree);
    lap("tree", &mut timings);
    if skeleton.is_empty() {
        return Err(invalid(
            "no joint could be placed inside the surface".into(),
        ));
    }
    Ok(Extraction {
        occupancy,
        surface: mesh,
        scale,
        skeleton,
        timings,
    })
}
