//! Skinned triangle meshes built from capsules and ellipsoids around the bones.

use std::f32::consts::{FRAC_PI_2, PI, TAU};

use glam::{Quat, Vec3};

use crate::pattern::Style;
use crate::skeleton::{Pose, Skeleton};

/// Textured triangles in the rest pose.
#[derive(Clone, Debug, Default)]
pub struct Mesh {
    /// Rest-pose vertex positions; the patterns are evaluated here.
    pub rest: Vec<Vec3>,
    pub triangles: Vec<[u32; 3]>,
    /// Index into `styles` per triangle.
    pub triangle_style: Vec<u16>,
    pub styles: Vec<Style>,
}

/// How many joints may move one vertex.
pub const MAX_INFLUENCES: usize = 4;

/// A mesh bound to a skeleton by linear blend skinning weights.
#[derive(Clone, Debug, Default)]
pub struct SkinnedMesh {
    pub mesh: Mesh,
    /// Per vertex: up to four (joint, weight) pairs, weights summing to 1.
    pub skin: Vec<[(u16, f32); MAX_INFLUENCES]>,
    /// Per vertex while building: the joint its part hangs on and the blend width.
    attach: Vec<(u16, f32)>,
}

impl Mesh {
    fn add_style(&mut self, style: Style) -> u16 {
        self.styles.push(style);
        (self.styles.len() - 1) as u16
    }

    /// Adds a closed surface of rings of `segments` points between two poles.
    fn add_rings(&mut self, poles: [Vec3; 2], rings: &[Vec<Vec3>], style: u16) -> usize {
        let first = self.rest.len() as u32;
        let segments = rings[0].len() as u32;
        self.rest.push(poles[0]);
        for ring in rings {
            assert_eq!(ring.len() as u32, segments);
            self.rest.extend_from_slice(ring);
        }
        self.rest.push(poles[1]);
        let ring_start = |r: u32| first + 1 + r * segments;
        let last_pole = first + 1 + rings.len() as u32 * segments;
        let mut tri = |t: [u32; 3]| {
            self.triangles.push(t);
            self.triangle_style.push(style);
        };
        for k in 0..segments {
            let k1 = (k + 1) % segments;
            tri([first, ring_start(0) + k1, ring_start(0) + k]);
            for r in 0..rings.len() as u32 - 1 {
                let (a, b) = (ring_start(r), ring_start(r + 1));
                tri([a + k, a + k1, b + k1]);
                tri([a + k, b + k1, b + k]);
            }
            let l = ring_start(rings.len() as u32 - 1);
            tri([l + k, l + k1, last_pole]);
        }
        self.rest.len() - first as usize
    }

    /// A capsule (a cone with hemispherical caps) from `a` (radius `ra`) to `b` (`rb`).
    pub fn add_capsule(&mut self, a: Vec3, b: Vec3, ra: f32, rb: f32, style: Style) -> usize {
        let axis = (b - a).normalize();
        let (u, v) = axis.any_orthonormal_pair();
        let v = axis.cross(u).normalize_or(v);
        let segments = 32;
        let cap_rings = 8;
        let length = (b - a).length();
        let body_rings = ((length / (0.5 * ra.max(rb))).ceil() as usize).max(2);
        let ring = |centre: Vec3, r: f32| -> Vec<Vec3> {
            (0..segments)
                .map(|k| {
                    let phi = TAU * k as f32 / segments as f32;
                    centre + r * (phi.cos() * u + phi.sin() * v)
                })
                .collect()
        };
        let mut rings = Vec::new();
        for i in 1..=cap_rings {
            let theta = FRAC_PI_2 * i as f32 / cap_rings as f32;
            rings.push(ring(a - ra * theta.cos() * axis, ra * theta.sin()));
        }
        for i in 1..body_rings {
            let s = i as f32 / body_rings as f32;
            rings.push(ring(a.lerp(b, s), ra + (rb - ra) * s));
        }
        for i in 0..cap_rings {
            let theta = FRAC_PI_2 * (1.0 - i as f32 / cap_rings as f32);
            rings.push(ring(b + rb * theta.cos() * axis, rb * theta.sin()));
        }
        let style = self.add_style(style);
        self.add_rings([a - ra * axis, b + rb * axis], &rings, style)
    }

    /// An ellipsoid with semi-axes `radii` (in its own frame), turned by `rotation`.
    pub fn add_ellipsoid(
        &mut self,
        centre: Vec3,
        radii: Vec3,
        rotation: Quat,
        style: Style,
    ) -> usize {
        let (lat, lon) = (32, 64);
        let point = |theta: f32, phi: f32| {
            let unit = Vec3::new(
                theta.sin() * phi.cos(),
                theta.sin() * phi.sin(),
                -theta.cos(),
            );
            centre + rotation * (radii * unit)
        };
        let rings: Vec<Vec<Vec3>> = (1..lat)
            .map(|i| {
                let theta = PI * i as f32 / lat as f32;
                (0..lon)
                    .map(|k| point(theta, TAU * k as f32 / lon as f32))
                    .collect()
            })
            .collect();
        let style = self.add_style(style);
        self.add_rings([point(0.0, 0.0), point(PI, 0.0)], &rings, style)
    }
}

/// Area-weighted vertex normals of a triangle soup over `positions`.
pub fn vertex_normals(positions: &[Vec3], triangles: &[[u32; 3]]) -> Vec<Vec3> {
    let mut n = vec![Vec3::ZERO; positions.len()];
    for t in triangles {
        let [a, b, c] = t.map(|i| positions[i as usize]);
        let face = (b - a).cross(c - a); // length = twice the area
        for &i in t {
            n[i as usize] += face;
        }
    }
    n.into_iter().map(|v| v.normalize_or(Vec3::Y)).collect()
}

/// The distance from `p` to the segment `a`–`b`.
fn segment_distance(p: Vec3, a: Vec3, b: Vec3) -> f32 {
    let ab = b - a;
    let t = ((p - a).dot(ab) / ab.length_squared().max(1e-12)).clamp(0.0, 1.0);
    (p - (a + t * ab)).length()
}

impl SkinnedMesh {
    /// Adds a capsule that hangs on `joint`; `blend` is the width (world units) over
    /// which it blends into the neighbouring bones.
    pub fn add_capsule(
        &mut self,
        joint: usize,
        (a, ra): (Vec3, f32),
        (b, rb): (Vec3, f32),
        style: Style,
        blend: f32,
    ) {
        let added = self.mesh.add_capsule(a, b, ra, rb, style);
        self.attach
            .extend(std::iter::repeat_n((joint as u16, blend), added));
    }

    /// Adds an ellipsoid that hangs on `joint`.
    pub fn add_ellipsoid(
        &mut self,
        joint: usize,
        centre: Vec3,
        radii: Vec3,
        rotation: Quat,
        style: Style,
        blend: f32,
    ) {
        let added = self.mesh.add_ellipsoid(centre, radii, rotation, style);
        self.attach
            .extend(std::iter::repeat_n((joint as u16, blend), added));
    }

    /// Computes smooth skinning weights. A vertex may be moved by its own joint and that
    /// joint's parent and children; each weighs `exp(−(d² − d_min²) / 2σ²)`, with `d` the
    /// distance to the joint's bone (pivot to tip) and `σ` the part's blend width. Far
    /// from a joint this is rigid; across it the skin bends smoothly.
    pub fn bind(&mut self, skeleton: &Skeleton) {
        self.skin = self
            .mesh
            .rest
            .iter()
            .zip(&self.attach)
            .map(|(&p, &(joint, sigma))| {
                let j = joint as usize;
                let mut candidates: Vec<usize> = vec![j];
                candidates.extend(skeleton.parents[j]);
                candidates.extend(skeleton.children(j));
                let d2: Vec<f32> = candidates
                    .iter()
                    .map(|&k| segment_distance(p, skeleton.rest[k], skeleton.tips[k]).powi(2))
                    .collect();
                let d2_min = d2.iter().copied().fold(f32::INFINITY, f32::min);
                let mut weighted: Vec<(u16, f32)> = candidates
                    .iter()
                    .zip(&d2)
                    .map(|(&k, &d)| (k as u16, (-(d - d2_min) / (2.0 * sigma * sigma)).exp()))
                    .collect();
                weighted.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
                weighted.truncate(MAX_INFLUENCES);
                let total: f32 = weighted.iter().map(|w| w.1).sum();
                let mut out = [(0u16, 0.0f32); MAX_INFLUENCES];
                for (o, (k, w)) in out.iter_mut().zip(weighted) {
                    *o = (k, w / total);
                }
                out
            })
            .collect();
    }

    /// Posed vertex positions: `p = Σ_k w_k S_k p_rest`.
    pub fn pose(&self, skeleton: &Skeleton, pose: &Pose) -> Vec<Vec3> {
        assert_eq!(self.skin.len(), self.mesh.rest.len(), "bind before posing");
        let s = skeleton.skinning(pose);
        self.mesh
            .rest
            .iter()
            .zip(&self.skin)
            .map(|(&p, influences)| {
                influences
                    .iter()
                    .filter(|(_, w)| *w > 0.0)
                    .map(|&(k, w)| w * s[k as usize].transform_point3(p))
                    .sum()
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn capsule_normals_point_outwards() {
        let mut m = Mesh::default();
        let (a, b) = (Vec3::new(-0.3, 0.1, 0.0), Vec3::new(0.4, 0.2, 0.1));
        m.add_capsule(a, b, 0.1, 0.05, Style::plain(Vec3::ONE));
        let n = vertex_normals(&m.rest, &m.triangles);
        for (p, n) in m.rest.iter().zip(&n) {
            let ab = b - a;
            let t = ((*p - a).dot(ab) / ab.length_squared()).clamp(0.0, 1.0);
            let out = *p - (a + t * ab);
            assert!(n.dot(out.normalize()) > 0.5, "inward normal at {p}");
        }
    }

    #[test]
    fn ellipsoid_is_closed_and_outward() {
        let mut m = Mesh::default();
        let c = Vec3::new(0.1, 0.0, -0.2);
        m.add_ellipsoid(
            c,
            Vec3::new(0.2, 0.1, 0.15),
            Quat::from_rotation_y(0.4),
            Style::plain(Vec3::ONE),
        );
        // Closed: every edge is shared by exactly two triangles, in opposite directions.
        let mut edges = std::collections::HashMap::new();
        for t in &m.triangles {
            for e in 0..3 {
                *edges.entry((t[e], t[(e + 1) % 3])).or_insert(0) += 1;
            }
        }
        for (&(a, b), &count) in &edges {
            assert_eq!(count, 1);
            assert_eq!(edges.get(&(b, a)), Some(&1), "open edge {a}-{b}");
        }
        let n = vertex_normals(&m.rest, &m.triangles);
        assert!(m.rest.iter().zip(&n).all(|(p, n)| n.dot(*p - c) > 0.0));
    }

    #[test]
    fn weights_are_rigid_far_from_joints_and_blend_across_them() {
        let mut s = Skeleton::default();
        let a = s.add("upper", None, Vec3::ZERO, Vec3::X);
        let b = s.add("lower", Some(a), Vec3::X, 2.0 * Vec3::X);
        let mut m = SkinnedMesh::default();
        let style = Style::plain(Vec3::ONE);
        m.add_capsule(a, (Vec3::ZERO, 0.1), (Vec3::X, 0.1), style, 0.06);
        m.add_capsule(b, (Vec3::X, 0.1), (2.0 * Vec3::X, 0.1), style, 0.06);
        m.bind(&s);
        for (p, w) in m.mesh.rest.iter().zip(&m.skin) {
            let total: f32 = w.iter().map(|x| x.1).sum();
            assert!((total - 1.0).abs() < 1e-5);
            let lower: f32 = w.iter().filter(|x| x.0 == b as u16).map(|x| x.1).sum();
            if p.x < 0.7 {
                assert!(lower < 1e-3, "{p}: {lower}");
            }
            if p.x > 1.3 {
                assert!(lower > 0.999, "{p}: {lower}");
            }
            if (p.x - 1.0).abs() < 1e-4 {
                assert!((lower - 0.5).abs() < 0.1, "{p}: {lower}");
            }
        }
        // Bending the elbow moves the forearm rigidly and leaves the upper arm alone.
        let mut pose = s.rest_pose();
        pose.rotations[b] = Quat::from_rotation_z(FRAC_PI_2);
        let posed = m.pose(&s, &pose);
        for (p, q) in m.mesh.rest.iter().zip(&posed) {
            if p.x < 0.7 {
                assert!((*p - *q).length() < 1e-4);
            }
            if p.x > 1.5 {
                let expected = Vec3::new(1.0 - (p.y), p.x - 1.0, p.z);
                assert!((expected - *q).length() < 1e-4, "{p} -> {q}");
            }
        }
    }
}
