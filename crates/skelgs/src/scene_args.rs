//! Command-line arguments shared by the commands that take a Gaussian scene and a camera.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use glam::Vec3;
use skelgs_core::{ply, scene, Camera, Gaussians, Orbit};

use crate::values::{self, Interval};

/// A scene and the camera to look at it with.
#[derive(Args, Debug, Clone)]
pub struct SceneArgs {
    #[command(flatten)]
    pub source: SceneSource,
    #[command(flatten)]
    pub random: RandomOptions,
    #[command(flatten)]
    pub camera: CameraArgs,
}

impl SceneArgs {
    /// The Gaussians of the scene.
    pub fn gaussians(&self) -> Result<Gaussians> {
        self.source.load(&self.random)
    }
}

/// Where the Gaussians come from.
#[derive(Args, Debug, Clone)]
#[group(required = true, multiple = false)]
pub struct SceneSource {
    /// An asset folder written by `skelgs fit` (its canonical model).
    #[arg(value_name = "ASSET")]
    pub asset: Option<PathBuf>,
    /// A standard 3DGS PLY file.
    #[arg(long, value_name = "FILE")]
    pub ply: Option<PathBuf>,
    /// N seeded random Gaussians in a ball of radius 0.5 (scales 0.005–0.03, opacity 0.3–0.9).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..=20_000_000))]
    pub random: Option<u32>,
}

/// Options of the generated scene.
#[derive(Args, Debug, Clone)]
pub struct RandomOptions {
    /// Seed of `--random`.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// SH degree of `--random` (0–3).
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u32).range(0..=3))]
    pub sh_degree: u32,
}

impl SceneSource {
    pub fn load(&self, options: &RandomOptions) -> Result<Gaussians> {
        if let Some(dir) = &self.asset {
            return Ok(skelgs_fit::asset::Asset::open(dir)?.canonical);
        }
        match (&self.ply, self.random) {
            (Some(path), _) => Ok(ply::read_ply(path)?),
            (None, Some(n)) => Ok(scene::random_ball(
                n as usize,
                options.sh_degree,
                options.seed,
            )),
            (None, None) => bail!("give an ASSET folder, --ply FILE or --random N"),
        }
    }
}

/// The ranges of `--orbit`'s azimuth, elevation and radius.
const ORBIT: [Interval; 3] = [
    Interval::symmetric(values::MAX_DEGREES),
    Interval::closed(-90.0, 90.0),
    Interval::above(0.0, values::MAX_WORLD),
];

/// The camera: a camera JSON (`docs/formats.md`), or an orbit around the origin.
#[derive(Args, Debug, Clone)]
pub struct CameraArgs {
    /// A camera JSON file, as in docs/formats.md (overrides the orbit options).
    #[arg(long, value_name = "CAM.json")]
    pub camera: Option<PathBuf>,
    /// Orbit camera `AZIMUTH,ELEVATION,RADIUS` (degrees, degrees, world units): |azimuth|
    /// ≤ 1e6, elevation in [-90, 90], radius in (0, 1e6]. Negative values as they are
    /// (`--orbit -30,10,2`).
    #[arg(long, value_name = "AZ,EL,R", default_value = "0,0,2", allow_hyphen_values = true,
          value_parser = values::triple(["azimuth", "elevation", "radius"], ORBIT))]
    pub orbit: Vec3,
    /// Image size of the orbit camera.
    #[arg(long, value_name = "WxH", default_value = "512x512", value_parser = parse_size)]
    pub size: (u32, u32),
    /// Vertical field of view of the orbit camera, degrees in (0, 180) (Zero-1-to-3's is
    /// 49.1).
    #[arg(long, default_value_t = 49.1, allow_negative_numbers = true,
          value_parser = values::number::<f32>(Interval::open(0.0, 180.0)))]
    pub fov: f32,
}

impl CameraArgs {
    /// The camera, or the orbit camera turned by `extra_azimuth_deg`.
    pub fn camera(&self, extra_azimuth_deg: f32) -> Result<Camera> {
        if let Some(path) = &self.camera {
            return Ok(Camera::load(path)?);
        }
        let orbit = Orbit {
            azimuth_deg: self.orbit.x + extra_azimuth_deg,
            elevation_deg: self.orbit.y,
            radius: self.orbit.z,
        };
        let cam = Camera::orbit(orbit, self.size.0, self.size.1, self.fov);
        cam.validate()
            .map_err(anyhow::Error::msg)
            .context("orbit camera")?;
        Ok(cam)
    }
}

/// Parses `WxH`.
pub fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let bad = || format!("'{s}' is not a size like 512x512");
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    let (w, h): (u32, u32) = (
        w.trim().parse().map_err(|_| bad())?,
        h.trim().parse().map_err(|_| bad())?,
    );
    if w == 0 || h == 0 || w > 16384 || h > 16384 {
        return Err(format!("size {w}x{h} must be between 1x1 and 16384x16384"));
    }
    Ok((w, h))
}
