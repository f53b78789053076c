//! Joint candidates on the medial axis, selected in the manner of Coverage Axis++:
//! inner points with balls reaching to the surface, chosen greedily to cover surface
//! samples while staying spread out, then merged where they crowd.

use glam::Vec3;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

use crate::grid::Occupancy;
use crate::surface::TriMesh;

/// A medial ball: an inner point and its distance to the surface.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ball {
    pub centre: Vec3,
    pub radius: f32,
}

/// Parameters of the selection (lengths in units of the object radius, so that they
/// hold for any scale).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JointOptions {
    pub surface_samples: usize,
    pub candidates: usize,
    /// A ball covers the samples within its radius plus this dilation.
    pub dilation: f32,
    /// Weight of the spread term (distance to the nearest chosen ball).
    pub spread: f32,
    /// Balls thinner than this are penalised.
    pub min_radius: f32,
    /// At most this many balls are chosen before merging.
    pub max_candidates: usize,
    /// Selection stops once this fraction of the surface samples is covered (the last
    /// few percent would only add thin balls at the surface).
    pub coverage: f32,
    /// A candidate is kept only if its radius is at least this fraction of the largest
    /// radius within half its radius: this keeps the points near the medial axis.
    pub medial_ratio: f32,
    /// Chosen balls closer than this are merged.
    pub merge_distance: f32,
    pub seed: u64,
}

impl Default for JointOptions {
    fn default() -> Self {
        JointOptions {
            surface_samples: 1500,
            candidates: 30_000,
            dilation: 0.04,
            spread: 0.5,
            min_radius: 0.02,
            max_candidates: 70,
            coverage: 0.97,
            medial_ratio: 0.85,
            merge_distance: 0.1,
            seed: 0,
        }
    }
}

/// `n` points uniformly distributed over the mesh surface (area-weighted).
pub fn sample_surface(mesh: &TriMesh, n: usize, rng: &mut impl Rng) -> Vec<Vec3> {
    let mut cumulative = Vec::with_capacity(mesh.triangles.len());
    let mut total = 0.0f64;
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|v| mesh.positions[v as usize]);
        total += 0.5 * (b - a).cross(c - a).length() as f64;
        cumulative.push(total);
    }
    if total <= 0.0 {
        return Vec::new();
    }
    (0..n)
        .map(|_| {
            let x = rng.random::<f64>() * total;
            let t = cumulative
                .partition_point(|&c| c < x)
                .min(mesh.triangles.len() - 1);
            let [a, b, c] = mesh.triangles[t].map(|v| mesh.positions[v as usize]);
            let (mut u, mut v) = (rng.random::<f32>(), rng.random::<f32>());
            if u + v > 1.0 {
                (u, v) = (1.0 - u, 1.0 - v);
            }
            a + u * (b - a) + v * (c - a)
        })
        .collect()
}

/// Random points in the solid: a random solid grid point, jittered within its voxel.
fn sample_inside(occ: &Occupancy, n: usize, rng: &mut impl Rng) -> Vec<Vec3> {
    let inside: Vec<usize> = (0..occ.inside.len()).filter(|&i| occ.inside[i]).collect();
    if inside.is_empty() {
        return Vec::new();
    }
    let g = &occ.grid;
    let mut out = Vec::with_capacity(n);
    for _ in 0..n * 4 {
        if out.len() == n {
            break;
        }
        let id = inside[rng.random_range(0..inside.len())];
        let (i, rest) = (id % g.dims[0], id / g.dims[0]);
        let jitter = Vec3::new(rng.random(), rng.random(), rng.random()) - 0.5;
        let p = g.point(i, rest % g.dims[1], rest / g.dims[1]) + g.voxel * jitter;
        if occ.contains(p) {
            out.push(p);
        }
    }
    out
}

/// Selects medial balls for `mesh` enclosing the solid `occ`. `scale` is the object
/// radius; the option lengths are multiplied by it.
pub fn select(mesh: &TriMesh, occ: &Occupancy, scale: f32, opts: &JointOptions) -> Vec<Ball> {
    let mut rng = Pcg64Mcg::seed_from_u64(opts.seed);
    let samples = sample_surface(mesh, opts.surface_samples, &mut rng);
    let candidates = sample_inside(occ, opts.candidates, &mut rng);
    if samples.is_empty() || candidates.is_empty() {
        return Vec::new();
    }
    let coords: Vec<[f32; 3]> = samples.iter().map(|p| p.to_array()).collect();
    let tree: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice(&coords);
    let dilation = opts.dilation * scale;
    let balls: Vec<Ball> = candidates
        .iter()
        .map(|c| Ball {
            centre: *c,
            radius: tree
                .nearest_one::<SquaredEuclidean>(&c.to_array())
                .distance
                .sqrt(),
        })
        .collect();
    // Keep the candidates near the medial axis: locally (nearly) the largest balls.
    let centres: Vec<[f32; 3]> = balls.iter().map(|b| b.centre.to_array()).collect();
    let ctree: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice(&centres);
    let balls: Vec<Ball> = balls
        .iter()
        .filter(|b| {
            let half = 0.5 * b.radius;
            let local_max = ctree
                .within_unsorted::<SquaredEuclidean>(&b.centre.to_array(), half * half)
                .into_iter()
                .map(|n| balls[n.item as usize].radius)
                .fold(b.radius, f32::max);
            b.radius >= opts.medial_ratio * local_max
        })
        .copied()
        .collect();
    let covers: Vec<Vec<u32>> = balls
        .iter()
        .map(|b| {
            let reach = b.radius + dilation;
            let mut hits: Vec<u32> = tree
                .within_unsorted::<SquaredEuclidean>(&b.centre.to_array(), reach * reach)
                .into_iter()
                .map(|n| n.item as u32)
                .collect();
            hits.sort_unstable();
            hits
        })
        .collect();

    // Greedy cover with a spread term: score = new coverage (fraction of the samples)
    // + spread · distance to the nearest chosen ball (in object radii), minus a penalty
    // for balls thinner than `min_radius`.
    let mut covered = vec![false; samples.len()];
    let mut uncovered = samples.len();
    let mut nearest_chosen = vec![f32::INFINITY; balls.len()];
    let mut chosen: Vec<usize> = Vec::new();
    let target_uncovered = ((1.0 - opts.coverage.clamp(0.0, 1.0)) * samples.len() as f32) as usize;
    while chosen.len() < opts.max_candidates && uncovered > target_uncovered {
        let mut best = None;
        let mut best_score = f32::NEG_INFINITY;
        for (c, ball) in balls.iter().enumerate() {
            let gain = covers[c].iter().filter(|&&s| !covered[s as usize]).count();
            if gain == 0 {
                continue;
            }
            let spread = if chosen.is_empty() {
                0.0
            } else {
                nearest_chosen[c].min(2.0 * scale) / scale
            };
            let thin = if ball.radius < opts.min_radius * scale {
                0.5
            } else {
                0.0
            };
            let score = gain as f32 / samples.len() as f32
                + opts.spread * spread * (gain as f32 / samples.len() as f32).sqrt()
                - thin;
            if score > best_score {
                best_score = score;
                best = Some(c);
            }
        }
        let Some(c) = best else { break };
        for &s in &covers[c] {
            if !covered[s as usize] {
                covered[s as usize] = true;
                uncovered -= 1;
            }
        }
        for (d, b) in nearest_chosen.iter_mut().zip(&balls) {
            *d = d.min((b.centre - balls[c].centre).length());
        }
        chosen.push(c);
    }
    tracing::debug!(
        "joints: {} balls cover {:.1}% of {} surface samples",
        chosen.len(),
        100.0 * (samples.len() - uncovered) as f32 / samples.len() as f32,
        samples.len()
    );
    merge(
        chosen.iter().map(|&c| balls[c]).collect(),
        opts.merge_distance * scale,
        occ,
    )
}

/// Merges balls closer than `distance` (single linkage) into their radius-weighted
/// centre, or, when that falls outside the solid, into the member nearest to it.
pub fn merge(balls: Vec<Ball>, distance: f32, occ: &Occupancy) -> Vec<Ball> {
    let n = balls.len();
    let mut group: Vec<usize> = (0..n).collect();
    fn root(g: &mut [usize], mut x: usize) -> usize {
        while g[x] != x {
            g[x] = g[g[x]];
            x = g[x];
        }
        x
    }
    for i in 0..n {
        for j in i + 1..n {
            if (balls[i].centre - balls[j].centre).length() < distance {
                let (a, b) = (root(&mut group, i), root(&mut group, j));
                group[a.max(b)] = a.min(b);
            }
        }
    }
    let mut out = Vec::new();
    for r in 0..n {
        if root(&mut group, r) != r {
            continue;
        }
        let members: Vec<&Ball> = (0..n)
            .filter(|&i| root(&mut group, i) == r)
            .map(|i| &balls[i])
            .collect();
        let weight: f32 = members.iter().map(|b| b.radius).sum::<f32>().max(1e-12);
        let centre = members.iter().map(|b| b.radius * b.centre).sum::<Vec3>() / weight;
        let radius = members.iter().map(|b| b.radius).fold(0.0, f32::max);
        let centre = if occ.contains(centre) {
            centre
        } else {
            members
                .iter()
                .min_by(|a, b| {
                    (a.centre - centre)
                        .length()
                        .total_cmp(&(b.centre - centre).length())
                })
                .expect("a group has members")
                .centre
        };
        out.push(Ball { centre, radius });
    }
    out
}
