//! An independent triangle rasterizer for the synthetic datasets: z-buffer, Lambert plus
//! ambient shading from lights fixed in the world, supersampled antialiasing, and alpha
//! equal to the covered fraction of each pixel. It shares nothing with the Gaussian
//! rasterizer, so a fit of its images has to approximate a real surface.

use glam::{Vec2, Vec3};
use skelgs_core::dataset::RgbaImage;
use skelgs_core::Camera;

use crate::mesh::Mesh;

/// Points closer to the camera plane than this are clipped away.
const NEAR: f32 = 1e-3;

/// Lights fixed in the world, so every view sees the same shading (a view-independent
/// appearance, which the fit's colour model can represent).
#[derive(Clone, Debug, PartialEq)]
pub struct Lighting {
    pub ambient: f32,
    /// Unit direction towards each light, and its intensity.
    pub lights: Vec<(Vec3, f32)>,
}

impl Default for Lighting {
    fn default() -> Self {
        Lighting {
            ambient: 0.35,
            lights: vec![
                (Vec3::new(0.35, 0.8, 0.5).normalize(), 0.55),
                (Vec3::new(-0.6, 0.25, -0.45).normalize(), 0.3),
            ],
        }
    }
}

/// How to render.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderOptions {
    /// Samples per pixel along each axis (4 → 16 samples per pixel).
    pub supersample: u32,
    pub lighting: Lighting,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            supersample: 4,
            lighting: Lighting::default(),
        }
    }
}

/// The visible surface at each sample: depth, triangle and barycentrics (of vertices 1
/// and 2 of the original, unclipped triangle).
struct SampleBuffer {
    width: usize,
    height: usize,
    depth: Vec<f32>,
    triangle: Vec<u32>,
    bary: Vec<[f32; 2]>,
}

/// A polygon corner after clipping: camera-space position and its barycentric
/// coordinates in the original triangle.
#[derive(Clone, Copy)]
struct Corner {
    p: Vec3,
    b: Vec3,
}

/// Cuts a triangle against the plane `z = NEAR`, keeping the part in front.
fn clip_near(corners: [Corner; 3]) -> Vec<Corner> {
    let mut out = Vec::with_capacity(4);
    for i in 0..3 {
        let (a, b) = (corners[i], corners[(i + 1) % 3]);
        let (ina, inb) = (a.p.z >= NEAR, b.p.z >= NEAR);
        if ina {
            out.push(a);
        }
        if ina != inb {
            let t = (NEAR - a.p.z) / (b.p.z - a.p.z);
            out.push(Corner {
                p: a.p.lerp(b.p, t),
                b: a.b.lerp(b.b, t),
            });
        }
    }
    out
}

fn edge(a: Vec2, b: Vec2, p: Vec2) -> f32 {
    (b - a).perp_dot(p - a)
}

impl SampleBuffer {
    fn new(width: usize, height: usize) -> SampleBuffer {
        let n = width * height;
        SampleBuffer {
            width,
            height,
            depth: vec![f32::INFINITY; n],
            triangle: vec![u32::MAX; n],
            bary: vec![[0.0; 2]; n],
        }
    }

    /// Scan-converts one projected triangle. Sample centres sit at half-integers; a
    /// sample on an edge belongs to both triangles (the depth test picks one), so shared
    /// edges never leave cracks. Both windings are drawn.
    fn draw(&mut self, s: [Vec2; 3], inv_z: [f32; 3], b: [Vec3; 3], triangle: u32) {
        let area = edge(s[0], s[1], s[2]);
        if area.abs() < 1e-12 {
            return;
        }
        let min = s[0].min(s[1]).min(s[2]);
        let max = s[0].max(s[1]).max(s[2]);
        let x0 = ((min.x - 0.5).ceil().max(0.0)) as usize;
        let y0 = ((min.y - 0.5).ceil().max(0.0)) as usize;
        let x1 = (max.x - 0.5).floor().min(self.width as f32 - 1.0);
        let y1 = (max.y - 0.5).floor().min(self.height as f32 - 1.0);
        if x1 < x0 as f32 || y1 < y0 as f32 {
            return;
        }
        let inv_area = 1.0 / area;
        for y in y0..=y1 as usize {
            for x in x0..=x1 as usize {
                let p = Vec2::new(x as f32 + 0.5, y as f32 + 0.5);
                let w0 = edge(s[1], s[2], p) * inv_area;
                let w1 = edge(s[2], s[0], p) * inv_area;
                let w2 = 1.0 - w0 - w1;
                if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                    continue;
                }
                let iz = w0 * inv_z[0] + w1 * inv_z[1] + w2 * inv_z[2];
                let z = 1.0 / iz;
                let i = y * self.width + x;
                if z >= self.depth[i] {
                    continue;
                }
                // Screen-space weights → perspective-correct ones.
                let q = Vec3::new(w0 * inv_z[0], w1 * inv_z[1], w2 * inv_z[2]) / iz;
                let bc = q.x * b[0] + q.y * b[1] + q.z * b[2];
                self.depth[i] = z;
                self.triangle[i] = triangle;
                self.bary[i] = [bc.y, bc.z];
            }
        }
    }
}

/// Renders `mesh` with vertices at `positions` (world space) and shading normals
/// `normals` as straight RGBA in [0, 1].
pub fn render(
    camera: &Camera,
    mesh: &Mesh,
    positions: &[Vec3],
    normals: &[Vec3],
    options: &RenderOptions,
) -> RgbaImage {
    assert_eq!(positions.len(), mesh.rest.len());
    assert_eq!(normals.len(), mesh.rest.len());
    let ss = options.supersample.max(1) as usize;
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut buf = SampleBuffer::new(w * ss, h * ss);
    let cam: Vec<Vec3> = positions.iter().map(|&p| camera.to_camera(p)).collect();
    let project = |p: Vec3| {
        Vec2::new(
            (camera.fx * p.x / p.z + camera.cx) * ss as f32,
            (camera.fy * p.y / p.z + camera.cy) * ss as f32,
        )
    };
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let corners = [0, 1, 2].map(|k| Corner {
            p: cam[tri[k] as usize],
            b: Vec3::AXES[k],
        });
        let polygon = if corners.iter().all(|c| c.p.z >= NEAR) {
            corners.to_vec()
        } else {
            clip_near(corners)
        };
        for k in 1..polygon.len().saturating_sub(1) {
            let fan = [polygon[0], polygon[k], polygon[k + 1]];
            buf.draw(
                fan.map(|c| project(c.p)),
                fan.map(|c| 1.0 / c.p.z),
                fan.map(|c| c.b),
                t as u32,
            );
        }
    }

    // Shade each visible sample, then average the samples of each pixel.
    let light = &options.lighting;
    let mut rgba = vec![0.0f32; 4 * w * h];
    let per_pixel = (ss * ss) as f32;
    for py in 0..h {
        for px in 0..w {
            let mut colour = Vec3::ZERO;
            let mut covered = 0u32;
            for sy in 0..ss {
                for sx in 0..ss {
                    let i = (py * ss + sy) * buf.width + px * ss + sx;
                    let t = buf.triangle[i];
                    if t == u32::MAX {
                        continue;
                    }
                    let tri = mesh.triangles[t as usize];
                    let [b1, b2] = buf.bary[i];
                    let bw = [1.0 - b1 - b2, b1, b2];
                    let mix =
                        |v: &[Vec3]| -> Vec3 { (0..3).map(|k| bw[k] * v[tri[k] as usize]).sum() };
                    let n = mix(normals).normalize_or_zero();
                    let albedo = mesh.styles[mesh.triangle_style[t as usize] as usize]
                        .albedo(mix(&mesh.rest));
                    let shade = light.ambient
                        + light
                            .lights
                            .iter()
                            .map(|&(l, intensity)| intensity * n.dot(l).max(0.0))
                            .sum::<f32>();
                    colour += (albedo * shade).min(Vec3::ONE);
                    covered += 1;
                }
            }
            let o = 4 * (py * w + px);
            if covered > 0 {
                let c = colour / covered as f32;
                rgba[o..o + 3].copy_from_slice(&c.to_array());
                rgba[o + 3] = covered as f32 / per_pixel;
            }
        }
    }
    RgbaImage {
        width: camera.width,
        height: camera.height,
        rgba,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::vertex_normals;
    use crate::pattern::Style;
    use glam::{Mat3, Quat};

    fn camera(size: u32) -> Camera {
        // Looking down +z from the origin; OpenCV axes.
        Camera::from_fov_y(size, size, 50.0, Mat3::IDENTITY, Vec3::ZERO)
    }

    #[test]
    fn nearer_triangle_wins_and_alpha_is_coverage() {
        let m = Mesh {
            styles: vec![Style::plain(Vec3::X), Style::plain(Vec3::Z)],
            rest: vec![
                Vec3::new(-5.0, 0.0, 3.0),
                Vec3::new(5.0, 0.0, 3.0),
                Vec3::new(0.0, 5.0, 3.0),
                Vec3::new(-0.2, -0.2, 2.0),
                Vec3::new(0.2, -0.2, 2.0),
                Vec3::new(0.0, 0.2, 2.0),
            ],
            triangles: vec![[0, 1, 2], [3, 4, 5]],
            triangle_style: vec![0, 1],
        };
        let normals = vec![-Vec3::Z; 6];
        let opts = RenderOptions {
            supersample: 2,
            lighting: Lighting {
                ambient: 1.0,
                lights: vec![],
            },
        };
        let img = render(&camera(32), &m, &m.rest, &normals, &opts);
        let px = |x: usize, y: usize| &img.rgba[4 * (y * 32 + x)..4 * (y * 32 + x) + 4];
        assert_eq!(px(16, 16), &[0.0, 0.0, 1.0, 1.0], "the near blue triangle");
        assert_eq!(px(2, 28), &[1.0, 0.0, 0.0, 1.0], "the far red one");
        assert_eq!(px(0, 0)[3], 0.0, "nothing covers the corner");
    }

    #[test]
    fn triangles_crossing_the_near_plane_are_clipped_not_dropped() {
        // A floor from behind the camera to far ahead.
        let m = Mesh {
            styles: vec![Style::plain(Vec3::ONE)],
            rest: vec![
                Vec3::new(-1.0, 0.5, -1.0),
                Vec3::new(1.0, 0.5, -1.0),
                Vec3::new(0.0, 0.5, 10.0),
            ],
            triangles: vec![[0, 1, 2]],
            triangle_style: vec![0],
        };
        let n = vec![-Vec3::Y; 3];
        let img = render(&camera(32), &m, &m.rest, &n, &RenderOptions::default());
        let covered: f32 = img.rgba.chunks(4).map(|p| p[3]).sum();
        assert!(covered > 50.0, "the visible part is drawn ({covered} px)");
        let bottom = &img.rgba[4 * (31 * 32 + 16)..];
        assert_eq!(bottom[3], 1.0, "the floor fills the bottom centre");
    }

    #[test]
    fn sphere_silhouette_matches_the_analytic_area() {
        // A sphere of radius r at distance d on the optical axis projects to a disc of
        // radius f r / sqrt(d² − r²).
        for (r, d, size) in [(0.5f32, 2.0f32, 256u32), (0.3, 1.2, 128)] {
            let mut m = Mesh::default();
            m.add_ellipsoid(
                Vec3::new(0.0, 0.0, d),
                Vec3::splat(r),
                Quat::from_rotation_x(0.3),
                Style::plain(Vec3::ONE),
            );
            let cam = camera(size);
            let normals = vertex_normals(&m.rest, &m.triangles);
            let img = render(&cam, &m, &m.rest, &normals, &RenderOptions::default());
            let area: f64 = img.rgba.chunks(4).map(|p| p[3] as f64).sum();
            let radius = cam.fy as f64 * r as f64 / ((d * d - r * r) as f64).sqrt();
            let expected = std::f64::consts::PI * radius * radius;
            let rel = (area - expected).abs() / expected;
            eprintln!("sphere r {r} at d {d}, {size} px: area {area:.1} px, analytic {expected:.1} px, relative error {rel:.2e}");
            assert!(rel < 0.01, "area {area:.1} vs {expected:.1} ({rel:.4})");
        }
    }
}
