//! The iso-surface of a grid by marching cubes in its tetrahedral form: each cube is cut
//! into six tetrahedra around its main diagonal (the same cut in every cube, so faces
//! match), and each tetrahedron holds at most two triangles. There are no ambiguous
//! cases and no 256-entry tables, and vertices are shared along grid edges, so the
//! surface of a closed level set is watertight by construction.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::Path;

use glam::Vec3;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use skelgs_core::gaussians::SH_C0;
use skelgs_core::image_io::to_u8;
use skelgs_core::{io, Gaussians, Result};

use crate::grid::Grid;

/// A triangle mesh with optional per-vertex colours.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriMesh {
    pub positions: Vec<Vec3>,
    pub triangles: Vec<[u32; 3]>,
    /// Linear RGB in [0, 1], one per vertex, or empty.
    pub colours: Vec<Vec3>,
}

/// Cube corners as offsets; corner `c` is at `(c & 1, c >> 1 & 1, c >> 2 & 1)`.
const fn corner(c: usize) -> [usize; 3] {
    [c & 1, (c >> 1) & 1, (c >> 2) & 1]
}

/// The six tetrahedra of a cube: paths 0 → a → a+b → 7 along the three axes in every order.
const TETS: [[usize; 4]; 6] = [
    [0, 1, 3, 7],
    [0, 1, 5, 7],
    [0, 2, 3, 7],
    [0, 2, 6, 7],
    [0, 4, 5, 7],
    [0, 4, 6, 7],
];

/// The surface `field = iso`, oriented with normals pointing to lower values (outwards
/// for a density).
pub fn extract(field: &Grid, iso: f32) -> TriMesh {
    let [nx, ny, nz] = field.dims;
    let mut mesh = TriMesh::default();
    let mut on_edge: HashMap<(usize, usize), u32> = HashMap::new();
    for k in 0..nz.saturating_sub(1) {
        for j in 0..ny.saturating_sub(1) {
            for i in 0..nx.saturating_sub(1) {
                let ids: [usize; 8] = std::array::from_fn(|c| {
                    let [a, b, d] = corner(c);
                    field.index(i + a, j + b, k + d)
                });
                let vals = ids.map(|id| field.values[id]);
                let above = vals.iter().filter(|&&v| v >= iso).count();
                if above == 0 || above == 8 {
                    continue;
                }
                for tet in TETS {
                    polygonise(
                        field,
                        iso,
                        tet.map(|c| (ids[c], vals[c])),
                        &mut on_edge,
                        &mut mesh,
                    );
                }
            }
        }
    }
    mesh
}

/// Emits the triangles of one tetrahedron (corners as (grid index, value)).
fn polygonise(
    field: &Grid,
    iso: f32,
    corners: [(usize, f32); 4],
    on_edge: &mut HashMap<(usize, usize), u32>,
    mesh: &mut TriMesh,
) {
    let (inner, outer): (Vec<usize>, Vec<usize>) = (0..4).partition(|&c| corners[c].1 >= iso);
    if inner.is_empty() || outer.is_empty() {
        return;
    }
    let position = |id: usize| {
        let (i, rest) = (id % field.dims[0], id / field.dims[0]);
        field.point(i, rest % field.dims[1], rest / field.dims[1])
    };
    let mut vertex = |a: usize, b: usize, mesh: &mut TriMesh| -> u32 {
        let ((ia, va), (ib, vb)) = (corners[a], corners[b]);
        let key = (ia.min(ib), ia.max(ib));
        *on_edge.entry(key).or_insert_with(|| {
            let t = ((iso - va) / (vb - va)).clamp(0.0, 1.0);
            mesh.positions.push(position(ia).lerp(position(ib), t));
            (mesh.positions.len() - 1) as u32
        })
    };
    // Each cut point: its vertex, and the midpoint of its edge. The section of a
    // tetrahedron keeps its orientation for every interpolation parameter in (0, 1),
    // and the midpoint section is well shaped, so it decides the orientation robustly
    // even when the true section is a sliver.
    let mut cut_at = |a: usize, b: usize, mesh: &mut TriMesh| {
        (
            vertex(a, b, mesh),
            0.5 * (position(corners[a].0) + position(corners[b].0)),
        )
    };
    let cut: Vec<(u32, Vec3)> = match (inner.len(), outer.len()) {
        (1, 3) => outer.iter().map(|&o| cut_at(inner[0], o, mesh)).collect(),
        (3, 1) => inner.iter().map(|&i| cut_at(i, outer[0], mesh)).collect(),
        // A quad: the four crossing edges, in cyclic order.
        _ => vec![
            cut_at(inner[0], outer[0], mesh),
            cut_at(inner[0], outer[1], mesh),
            cut_at(inner[1], outer[1], mesh),
            cut_at(inner[1], outer[0], mesh),
        ],
    };
    let centre = |set: &[usize]| {
        set.iter().map(|&c| position(corners[c].0)).sum::<Vec3>() / set.len() as f32
    };
    let outward = centre(&outer) - centre(&inner);
    let mut emit = |a: (u32, Vec3), b: (u32, Vec3), c: (u32, Vec3)| {
        let n = (b.1 - a.1).cross(c.1 - a.1);
        mesh.triangles.push(if n.dot(outward) < 0.0 {
            [a.0, c.0, b.0]
        } else {
            [a.0, b.0, c.0]
        });
    };
    emit(cut[0], cut[1], cut[2]);
    if cut.len() == 4 {
        emit(cut[0], cut[2], cut[3]);
    }
}

impl TriMesh {
    /// Total area.
    pub fn area(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|v| self.positions[v as usize].as_dvec3());
                0.5 * (b - a).cross(c - a).length()
            })
            .sum()
    }

    /// Enclosed volume by the divergence theorem (positive for outward orientation).
    pub fn volume(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|v| self.positions[v as usize].as_dvec3());
                a.dot(b.cross(c)) / 6.0
            })
            .sum()
    }

    /// True when every edge is shared by exactly two triangles with opposite directions.
    pub fn is_watertight(&self) -> bool {
        let mut directed: HashMap<(u32, u32), u32> = HashMap::new();
        for t in &self.triangles {
            for e in 0..3 {
                *directed.entry((t[e], t[(e + 1) % 3])).or_default() += 1;
            }
        }
        directed
            .iter()
            .all(|(&(a, b), &n)| n == 1 && directed.get(&(b, a)) == Some(&1))
    }

    /// The connected component (through shared vertices) with the most triangles.
    pub fn largest_component(&self) -> TriMesh {
        let n = self.positions.len();
        let mut parent: Vec<u32> = (0..n as u32).collect();
        fn find(p: &mut [u32], mut x: u32) -> u32 {
            while p[x as usize] != x {
                p[x as usize] = p[p[x as usize] as usize];
                x = p[x as usize];
            }
            x
        }
        for t in &self.triangles {
            let r = find(&mut parent, t[0]);
            for &v in &t[1..] {
                let s = find(&mut parent, v);
                parent[s as usize] = r;
            }
        }
        let mut count: HashMap<u32, usize> = HashMap::new();
        for t in &self.triangles {
            *count.entry(find(&mut parent, t[0])).or_default() += 1;
        }
        let Some((&best, _)) = count
            .iter()
            .max_by_key(|(&root, &c)| (c, std::cmp::Reverse(root)))
        else {
            return TriMesh::default();
        };
        let mut remap = vec![u32::MAX; n];
        let mut out = TriMesh::default();
        for t in &self.triangles {
            if find(&mut parent, t[0]) != best {
                continue;
            }
            let tri = t.map(|v| {
                if remap[v as usize] == u32::MAX {
                    remap[v as usize] = out.positions.len() as u32;
                    out.positions.push(self.positions[v as usize]);
                    if !self.colours.is_empty() {
                        out.colours.push(self.colours[v as usize]);
                    }
                }
                remap[v as usize]
            });
            out.triangles.push(tri);
        }
        out
    }

    /// Colours every vertex with the base colour of the nearest Gaussian.
    pub fn colour_from(&mut self, g: &Gaussians) {
        if g.is_empty() {
            return;
        }
        let means: Vec<[f32; 3]> = (0..g.len()).map(|i| g.mean(i).to_array()).collect();
        let tree: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice(&means);
        self.colours = self
            .positions
            .iter()
            .map(|p| {
                let i = tree.nearest_one::<SquaredEuclidean>(&p.to_array()).item as usize;
                let sh = g.sh_of(i);
                Vec3::new(sh[0], sh[1], sh[2])
                    .mul_add(Vec3::splat(SH_C0), Vec3::splat(0.5))
                    .clamp(Vec3::ZERO, Vec3::ONE)
            })
            .collect();
    }

    /// Writes ASCII PLY (vertices with colours when present, faces), atomically.
    pub fn write_ply(&self, path: &Path) -> Result<()> {
        let mut s = String::new();
        let colour = !self.colours.is_empty();
        let _ = write!(s, "ply\nformat ascii 1.0\ncomment skelgs surface\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\n", self.positions.len());
        if colour {
            s.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
        }
        let _ = write!(
            s,
            "element face {}\nproperty list uchar int vertex_indices\nend_header\n",
            self.triangles.len()
        );
        for (v, p) in self.positions.iter().enumerate() {
            let _ = write!(s, "{} {} {}", p.x, p.y, p.z);
            if colour {
                let c = self.colours[v].to_array().map(to_u8);
                let _ = write!(s, " {} {} {}", c[0], c[1], c[2]);
            }
            s.push('\n');
        }
        for t in &self.triangles {
            let _ = writeln!(s, "3 {} {} {}", t[0], t[1], t[2]);
        }
        io::write_atomic(path, s.as_bytes())
    }

    /// Writes Wavefront OBJ (colours as the common `v x y z r g b` extension), atomically.
    pub fn write_obj(&self, path: &Path) -> Result<()> {
        let mut s = String::from("# skelgs surface\n");
        for (v, p) in self.positions.iter().enumerate() {
            let _ = write!(s, "v {} {} {}", p.x, p.y, p.z);
            if let Some(c) = self.colours.get(v) {
                let _ = write!(s, " {:.4} {:.4} {:.4}", c.x, c.y, c.z);
            }
            s.push('\n');
        }
        for t in &self.triangles {
            let _ = writeln!(s, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1);
        }
        io::write_atomic(path, s.as_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn check(mesh: &TriMesh, area: f64, volume: f64, what: &str) {
        assert!(mesh.is_watertight(), "{what}: not watertight");
        let (a, v) = (mesh.area(), mesh.volume());
        eprintln!("{what}: area {a:.5} (analytic {area:.5}), volume {v:.5} (analytic {volume:.5})");
        assert!((a - area).abs() / area < 0.02, "{what}: area {a} vs {area}");
        assert!(
            (v - volume).abs() / volume < 0.02,
            "{what}: volume {v} vs {volume}"
        );
    }

    #[test]
    fn sphere_is_watertight_with_the_analytic_area_and_volume() {
        let r = 0.3f64;
        let g = Grid::from_fn(Vec3::splat(-0.4), 0.8 / 48.0, [49; 3], |p| {
            1.0 - p.length() / r as f32
        });
        check(
            &extract(&g, 0.0),
            4.0 * PI * r * r,
            4.0 / 3.0 * PI * r.powi(3),
            "sphere",
        );
    }

    #[test]
    fn torus_is_watertight_with_the_analytic_area_and_volume() {
        let (big, small) = (0.3f64, 0.1f64);
        let g = Grid::from_fn(
            Vec3::new(-0.45, -0.2, -0.45),
            0.9 / 72.0,
            [73, 33, 73],
            |p| {
                let q = (p.x * p.x + p.z * p.z).sqrt() - big as f32;
                small as f32 - (q * q + p.y * p.y).sqrt()
            },
        );
        let mesh = extract(&g, 0.0);
        check(
            &mesh,
            4.0 * PI * PI * big * small,
            2.0 * PI * PI * big * small * small,
            "torus",
        );
        assert_eq!(
            mesh.largest_component().triangles.len(),
            mesh.triangles.len()
        );
    }

    #[test]
    fn largest_component_drops_floaters() {
        let g = Grid::from_fn(Vec3::splat(-0.5), 0.02, [51; 3], |p| {
            let a = 0.25 - p.length();
            let b = 0.05 - (p - Vec3::splat(0.38)).length();
            a.max(b)
        });
        let all = extract(&g, 0.0);
        let main = all.largest_component();
        assert!(main.triangles.len() < all.triangles.len());
        assert!(main.positions.iter().all(|p| p.length() < 0.3));
        assert!(main.is_watertight());
    }
}
