//! Pinhole cameras with OpenCV axes (x right, y down, z forward): `docs/formats.md`,
//! "World frame" and "Cameras".

use std::path::Path;

use glam::{Mat3, Vec3};
use serde::{Deserialize, Serialize};

use crate::error::{CoreError, Result};
use crate::io;

/// Optional metadata: the orbit a camera was made from (degrees, world units).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Orbit {
    pub azimuth_deg: f32,
    pub elevation_deg: f32,
    pub radius: f32,
}

/// A pinhole camera. `rotation` and `translation` map world to camera space:
/// `p_cam = rotation * p_world + translation` (the `world_to_camera` matrix of
/// `docs/formats.md`, "Camera JSON").
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    pub rotation: Mat3,
    pub translation: Vec3,
    pub orbit: Option<Orbit>,
}

/// The camera JSON object exactly as `docs/formats.md` ("Camera JSON") writes it.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraJson {
    width: u32,
    height: u32,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    world_to_camera: [[f32; 4]; 4],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    orbit: Option<Orbit>,
}

/// How far `RᵀR` may be from the identity before a rotation is rejected.
const ORTHONORMAL_TOLERANCE: f32 = 1e-4;

impl Camera {
    /// The orbit camera of `docs/formats.md` ("Orbit cameras"): centre
    /// `r (cos el sin az, sin el, cos el cos az)`, looking at the origin with world +Y up;
    /// square pixels from a vertical field of view and the principal point at the image
    /// centre.
    pub fn orbit(orbit: Orbit, width: u32, height: u32, fov_y_deg: f32) -> Camera {
        let (az, el) = (
            orbit.azimuth_deg.to_radians(),
            orbit.elevation_deg.to_radians(),
        );
        let centre = orbit.radius * Vec3::new(el.cos() * az.sin(), el.sin(), el.cos() * az.cos());
        let forward = -centre.normalize();
        // The limit of forward × up as cos(el) → 0 is the same vector, so straight-down
        // and straight-up views are well defined.
        let right = Vec3::new(az.cos(), 0.0, -az.sin());
        let down = forward.cross(right);
        let rotation = Mat3::from_cols(right, down, forward).transpose();
        let mut camera =
            Camera::from_fov_y(width, height, fov_y_deg, rotation, -(rotation * centre));
        camera.orbit = Some(orbit);
        camera
    }

    /// A camera with square pixels, focal length from the vertical field of view and the
    /// principal point at the image centre.
    pub fn from_fov_y(
        width: u32,
        height: u32,
        fov_y_deg: f32,
        rotation: Mat3,
        translation: Vec3,
    ) -> Camera {
        let fy = 0.5 * height as f32 / (0.5 * fov_y_deg.to_radians()).tan();
        Camera {
            width,
            height,
            fx: fy,
            fy,
            cx: 0.5 * width as f32,
            cy: 0.5 * height as f32,
            rotation,
            translation,
            orbit: None,
        }
    }

    /// The azimuth, elevation (degrees) and distance of the camera centre about the
    /// world origin, inverting the orbit formula of `docs/formats.md`.
    pub fn orbit_of_centre(&self) -> Orbit {
        let c = self.centre();
        let radius = c.length();
        Orbit {
            azimuth_deg: c.x.atan2(c.z).to_degrees(),
            elevation_deg: (c.y / radius.max(1e-12))
                .clamp(-1.0, 1.0)
                .asin()
                .to_degrees(),
            radius,
        }
    }

    /// The camera centre in world space, `-Rᵀ t`.
    pub fn centre(&self) -> Vec3 {
        -(self.rotation.transpose() * self.translation)
    }

    /// World point to camera space.
    pub fn to_camera(&self, p: Vec3) -> Vec3 {
        self.rotation * p + self.translation
    }

    /// Number of pixels.
    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Checks sizes, focal lengths, the principal point and that the rotation is a proper
    /// rotation, against the limits of [`crate::limits`]; the message names the field.
    pub fn validate(&self) -> std::result::Result<(), String> {
        use crate::limits::{
            MAX_FOCAL_RATIO, MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE, MAX_WORLD_COORDINATE,
            MIN_FOCAL_RATIO, PRINCIPAL_POINT_MARGIN,
        };
        if self.width == 0 || self.height == 0 {
            return Err(format!(
                "image size {}x{} is empty",
                self.width, self.height
            ));
        }
        if self.width > MAX_IMAGE_SIDE || self.height > MAX_IMAGE_SIDE {
            return Err(format!(
                "image size {}x{} is larger than {MAX_IMAGE_SIDE} on a side ({})",
                self.width,
                self.height,
                crate::limit_text!(MAX_IMAGE_SIDE)
            ));
        }
        let pixels = self.width as u64 * self.height as u64;
        if pixels > MAX_IMAGE_PIXELS {
            return Err(format!(
                "image size {}x{} has {pixels} pixels, above {}",
                self.width,
                self.height,
                crate::limit_text!(MAX_IMAGE_PIXELS)
            ));
        }
        for (name, v, size, axis) in [
            ("fx", self.fx, self.width, "width"),
            ("fy", self.fy, self.height, "height"),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} = {v} must be positive and finite"));
            }
            let (lo, hi) = (MIN_FOCAL_RATIO * size as f32, MAX_FOCAL_RATIO * size as f32);
            if !(lo..=hi).contains(&v) {
                return Err(format!(
                    "{name} = {v:e} is outside [{lo:e}, {hi:e}] pixels, {MIN_FOCAL_RATIO:e} to \
                     {MAX_FOCAL_RATIO:e} times the image {axis} {size} (limits MIN_FOCAL_RATIO, \
                     MAX_FOCAL_RATIO in skelgs_core::limits)"
                ));
            }
        }
        for (name, v, size, axis) in [
            ("cx", self.cx, self.width, "width"),
            ("cy", self.cy, self.height, "height"),
        ] {
            if !v.is_finite() {
                return Err(format!("{name} = {v} is not finite"));
            }
            let s = size as f32;
            let (lo, hi) = (
                -PRINCIPAL_POINT_MARGIN * s,
                (1.0 + PRINCIPAL_POINT_MARGIN) * s,
            );
            if !(lo..=hi).contains(&v) {
                return Err(format!(
                    "{name} = {v:e} is outside [{lo}, {hi}]: more than {PRINCIPAL_POINT_MARGIN} \
                     image {axis}s outside the image (limit PRINCIPAL_POINT_MARGIN in \
                     skelgs_core::limits)"
                ));
            }
        }
        if !self.translation.is_finite() || !self.rotation.is_finite() {
            return Err("world_to_camera has non-finite entries".into());
        }
        if let Some(t) = self
            .translation
            .to_array()
            .iter()
            .find(|t| t.abs() > MAX_WORLD_COORDINATE)
        {
            return Err(format!(
                "world_to_camera translation {t:e} is farther than {}",
                crate::limit_text!(MAX_WORLD_COORDINATE)
            ));
        }
        if let Some(o) = &self.orbit {
            for (name, v) in [
                ("azimuth_deg", o.azimuth_deg),
                ("elevation_deg", o.elevation_deg),
                ("radius", o.radius),
            ] {
                if !v.is_finite() || v.abs() > MAX_WORLD_COORDINATE {
                    return Err(format!(
                        "orbit.{name} = {v} is not finite or above {}",
                        crate::limit_text!(MAX_WORLD_COORDINATE)
                    ));
                }
            }
        }
        let gram = self.rotation.transpose() * self.rotation;
        let off = (gram - Mat3::IDENTITY)
            .to_cols_array()
            .iter()
            .fold(0.0f32, |m, v| m.max(v.abs()));
        if off > ORTHONORMAL_TOLERANCE {
            return Err(format!(
                "world_to_camera rotation is not orthonormal (max |RᵀR − I| = {off:.2e})"
            ));
        }
        if self.rotation.determinant() < 0.0 {
            return Err("world_to_camera rotation is a reflection (determinant −1)".into());
        }
        Ok(())
    }

    /// Parses and validates a camera JSON value (`docs/formats.md`); `context` names its
    /// origin in errors.
    pub fn from_json_value(value: &serde_json::Value, context: &str) -> Result<Camera> {
        let err = |message: String| CoreError::Camera {
            context: context.to_string(),
            message,
        };
        let raw: CameraJson =
            serde_json::from_value(value.clone()).map_err(|e| err(e.to_string()))?;
        let m = raw.world_to_camera;
        if m[3] != [0.0, 0.0, 0.0, 1.0] {
            return Err(err(format!(
                "world_to_camera last row is {:?}, expected [0, 0, 0, 1]",
                m[3]
            )));
        }
        // Rows of the JSON matrix are rows of R.
        let rotation = Mat3::from_cols(
            Vec3::new(m[0][0], m[1][0], m[2][0]),
            Vec3::new(m[0][1], m[1][1], m[2][1]),
            Vec3::new(m[0][2], m[1][2], m[2][2]),
        );
        let camera = Camera {
            width: raw.width,
            height: raw.height,
            fx: raw.fx,
            fy: raw.fy,
            cx: raw.cx,
            cy: raw.cy,
            rotation,
            translation: Vec3::new(m[0][3], m[1][3], m[2][3]),
            orbit: raw.orbit,
        };
        camera.validate().map_err(err)?;
        Ok(camera)
    }

    /// The camera JSON value (`docs/formats.md`).
    pub fn to_json_value(&self) -> serde_json::Value {
        let r = self.rotation;
        let t = self.translation;
        let row = |i: usize| [r.col(0)[i], r.col(1)[i], r.col(2)[i], t[i]];
        let raw = CameraJson {
            width: self.width,
            height: self.height,
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
            world_to_camera: [row(0), row(1), row(2), [0.0, 0.0, 0.0, 1.0]],
            orbit: self.orbit,
        };
        serde_json::to_value(raw).expect("camera JSON is always serialisable")
    }

    /// Reads a camera JSON file.
    pub fn load(path: &Path) -> Result<Camera> {
        let bytes = io::read_file_limited(path, crate::limits::MAX_JSON_BYTES)?;
        let value = crate::json::parse(&bytes).map_err(|error| CoreError::Json {
            path: path.into(),
            error,
        })?;
        Camera::from_json_value(&value, &path.display().to_string())
    }

    /// Writes a camera JSON file atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(&self.to_json_value()).expect("serialisable");
        io::write_atomic(path, text.as_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec_example() -> serde_json::Value {
        serde_json::json!({
            "width": 256, "height": 256,
            "fx": 280.0, "fy": 280.0, "cx": 128.0, "cy": 128.0,
            "world_to_camera": [[1,0,0,0],[0,-1,0,0],[0,0,-1,2],[0,0,0,1]],
            "orbit": {"azimuth_deg": 0, "elevation_deg": 0, "radius": 2.0}
        })
    }

    #[test]
    fn orbit_of_centre_inverts_the_orbit() {
        for (az, el, r) in [(0.0, 0.0, 2.0), (75.0, 20.0, 1.5), (-120.0, -35.0, 3.0)] {
            let c = Camera::orbit(
                Orbit {
                    azimuth_deg: az,
                    elevation_deg: el,
                    radius: r,
                },
                64,
                64,
                40.0,
            );
            let o = c.orbit_of_centre();
            assert!((o.azimuth_deg - az).abs() < 1e-3, "{o:?}");
            assert!((o.elevation_deg - el).abs() < 1e-3, "{o:?}");
            assert!((o.radius - r).abs() < 1e-5, "{o:?}");
        }
    }

    #[test]
    fn orbit_matches_spec_example() {
        let spec = Camera::from_json_value(&spec_example(), "spec").unwrap();
        let orbit = Camera::orbit(
            Orbit {
                azimuth_deg: 0.0,
                elevation_deg: 0.0,
                radius: 2.0,
            },
            256,
            256,
            49.1,
        );
        assert!((orbit.rotation - spec.rotation).abs_diff_eq(Mat3::ZERO, 1e-6));
        assert!(orbit.translation.abs_diff_eq(spec.translation, 1e-6));
        assert!(orbit.centre().abs_diff_eq(Vec3::new(0.0, 0.0, 2.0), 1e-6));
    }

    #[test]
    fn orbit_conventions() {
        // Azimuth 90 looks from +X; positive elevation is above, looking down.
        let side = Camera::orbit(
            Orbit {
                azimuth_deg: 90.0,
                elevation_deg: 0.0,
                radius: 3.0,
            },
            64,
            64,
            50.0,
        );
        assert!(side.centre().abs_diff_eq(Vec3::new(3.0, 0.0, 0.0), 1e-5));
        assert!(side
            .to_camera(Vec3::ZERO)
            .abs_diff_eq(Vec3::new(0.0, 0.0, 3.0), 1e-5));
        let top = Camera::orbit(
            Orbit {
                azimuth_deg: 30.0,
                elevation_deg: 90.0,
                radius: 2.0,
            },
            64,
            64,
            50.0,
        );
        assert!(top.validate().is_ok());
        assert!(top
            .to_camera(Vec3::ZERO)
            .abs_diff_eq(Vec3::new(0.0, 0.0, 2.0), 1e-5));
        let above = Camera::orbit(
            Orbit {
                azimuth_deg: 0.0,
                elevation_deg: 30.0,
                radius: 2.0,
            },
            64,
            64,
            50.0,
        );
        // World up projects upwards in the image (negative camera y).
        assert!((above.rotation * Vec3::Y).y < 0.0);
    }

    #[test]
    fn json_round_trip() {
        let cam = Camera::orbit(
            Orbit {
                azimuth_deg: -20.0,
                elevation_deg: 10.0,
                radius: 3.0,
            },
            64,
            48,
            40.0,
        );
        let back = Camera::from_json_value(&cam.to_json_value(), "round trip").unwrap();
        assert_eq!(back.width, 64);
        assert!((back.rotation - cam.rotation).abs_diff_eq(Mat3::ZERO, 1e-7));
        assert_eq!(back.orbit, cam.orbit);
    }

    #[test]
    fn rejects_bad_cameras() {
        let cases: [(&str, serde_json::Value, &str); 5] = [
            ("fx", serde_json::json!(-1.0), "fx"),
            ("width", serde_json::json!(0), "empty"),
            (
                "world_to_camera",
                serde_json::json!([[1, 0, 0, 0], [0, 2, 0, 0], [0, 0, 1, 2], [0, 0, 0, 1]]),
                "orthonormal",
            ),
            (
                "world_to_camera",
                serde_json::json!([[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2], [0, 0, 0, 1]]),
                "reflection",
            ),
            (
                "world_to_camera",
                serde_json::json!([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2], [0, 0, 1, 1]]),
                "last row",
            ),
        ];
        for (key, value, expect) in cases {
            let mut json = spec_example();
            json[key] = value;
            let err = Camera::from_json_value(&json, "test.json")
                .unwrap_err()
                .to_string();
            assert!(
                err.contains(expect) && err.contains("test.json"),
                "{key}: {err}"
            );
        }
        let mut json = spec_example();
        json.as_object_mut().unwrap().remove("fy");
        let err = Camera::from_json_value(&json, "x").unwrap_err().to_string();
        assert!(err.contains("fy"), "{err}");
    }
}
