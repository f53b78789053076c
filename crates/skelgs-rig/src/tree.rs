//! The kinematic tree over the joints: a minimum spanning tree whose edges stay inside
//! the solid, components joined through the shortest inside path, the root at the
//! thickest joint near the centre, parents by breadth-first search, and short spurious
//! leaf branches pruned.

use std::collections::{BinaryHeap, VecDeque};

use glam::Vec3;
use serde::{Deserialize, Serialize};

use crate::grid::Occupancy;
use crate::joints::Ball;
use crate::skeleton::Skeleton;

/// Parameters of the tree (lengths in object radii).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TreeOptions {
    /// A leaf branch shorter than this many radii of the joint it hangs from is pruned.
    pub prune_factor: f32,
    /// … and never one longer than this (object radii).
    pub prune_max: f32,
}

impl Default for TreeOptions {
    fn default() -> Self {
        TreeOptions {
            prune_factor: 1.0,
            prune_max: 0.15,
        }
    }
}

fn find(p: &mut [usize], mut x: usize) -> usize {
    while p[x] != x {
        p[x] = p[p[x]];
        x = p[x];
    }
    x
}

/// Builds the skeleton over `balls`. `scale` is the object radius; junction joints are
/// added only while there are fewer than `max_joints`.
pub fn build(
    mut balls: Vec<Ball>,
    occ: &Occupancy,
    scale: f32,
    opts: &TreeOptions,
    max_joints: usize,
) -> Skeleton {
    if balls.is_empty() {
        return Skeleton {
            names: vec![],
            parents: vec![],
            positions: vec![],
        };
    }
    // Kruskal over the edges that stay inside.
    let mut edges: Vec<(f32, usize, usize)> = Vec::new();
    for i in 0..balls.len() {
        for j in i + 1..balls.len() {
            if occ.segment_inside(balls[i].centre, balls[j].centre) {
                edges.push(((balls[i].centre - balls[j].centre).length(), i, j));
            }
        }
    }
    edges.sort_by(|a, b| a.0.total_cmp(&b.0).then((a.1, a.2).cmp(&(b.1, b.2))));
    let mut comp: Vec<usize> = (0..balls.len()).collect();
    let mut adjacency: Vec<Vec<usize>> = vec![Vec::new(); balls.len()];
    for &(_, i, j) in &edges {
        let (a, b) = (find(&mut comp, i), find(&mut comp, j));
        if a != b {
            comp[a] = b;
            adjacency[i].push(j);
            adjacency[j].push(i);
        }
    }
    connect_components(&mut balls, &mut adjacency, occ);
    let adjacency = add_junction_joints(&mut balls, &mut adjacency, max_joints);

    // Root: the thickest joint near the centre of the joints.
    let centroid = balls.iter().map(|b| b.centre).sum::<Vec3>() / balls.len() as f32;
    let root = (0..balls.len())
        .max_by(|&a, &b| {
            let s = |i: usize| balls[i].radius - 0.25 * (balls[i].centre - centroid).length();
            s(a).total_cmp(&s(b)).then(b.cmp(&a))
        })
        .expect("non-empty");
    let mut parent = vec![usize::MAX; balls.len()];
    let mut order = vec![root];
    let mut seen = vec![false; balls.len()];
    seen[root] = true;
    let mut head = 0;
    while head < order.len() {
        let j = order[head];
        head += 1;
        let mut next: Vec<usize> = adjacency[j].iter().copied().filter(|&c| !seen[c]).collect();
        next.sort_unstable();
        for c in next {
            seen[c] = true;
            parent[c] = j;
            order.push(c);
        }
    }
    let keep = prune_leaves(&balls, &parent, &order, scale, opts);
    let kept: Vec<usize> = order.iter().copied().filter(|&j| keep[j]).collect();
    let mut index = vec![usize::MAX; balls.len()];
    for (n, &j) in kept.iter().enumerate() {
        index[j] = n;
    }
    Skeleton {
        names: (0..kept.len()).map(|n| format!("joint_{n}")).collect(),
        parents: kept
            .iter()
            .map(|&j| {
                if parent[j] == usize::MAX {
                    -1
                } else {
                    index[parent[j]] as i32
                }
            })
            .collect(),
        positions: kept.iter().map(|&j| balls[j].centre).collect(),
    }
}

/// Joins the forest into one tree: from the component of joint 0, a breadth-first
/// search over solid grid points finds the nearest joint of another component; the path
/// is pulled taut into inside segments whose corners become new joints. Components the
/// solid cannot reach are dropped.
fn connect_components(balls: &mut Vec<Ball>, adjacency: &mut Vec<Vec<usize>>, occ: &Occupancy) {
    let g = &occ.grid;
    loop {
        let n = balls.len();
        let mut in_main = vec![false; n];
        let mut queue = VecDeque::from([0usize]);
        in_main[0] = true;
        while let Some(j) = queue.pop_front() {
            for &c in &adjacency[j] {
                if !in_main[c] {
                    in_main[c] = true;
                    queue.push_back(c);
                }
            }
        }
        if in_main.iter().all(|&m| m) {
            return;
        }
        // Dijkstra over solid grid points (26-neighbourhood), from the main component.
        let total = g.values.len();
        let mut dist = vec![f32::INFINITY; total];
        let mut from = vec![u32::MAX; total];
        let mut target_of = vec![u32::MAX; total];
        let mut heap = BinaryHeap::new();
        for j in 0..n {
            if let Some([i, jj, k]) = g.nearest(balls[j].centre) {
                let id = g.index(i, jj, k);
                if in_main[j] {
                    dist[id] = 0.0;
                    heap.push((std::cmp::Reverse(OrdF32(0.0)), id));
                } else {
                    target_of[id] = j as u32;
                }
            }
        }
        let mut reached = None;
        while let Some((std::cmp::Reverse(OrdF32(d)), id)) = heap.pop() {
            if d > dist[id] {
                continue;
            }
            if target_of[id] != u32::MAX {
                reached = Some(id);
                break;
            }
            let (i, rest) = (id % g.dims[0], id / g.dims[0]);
            let (j, k) = (rest % g.dims[1], rest / g.dims[1]);
            for dz in -1i64..=1 {
                for dy in -1i64..=1 {
                    for dx in -1i64..=1 {
                        let (a, b, c) = (i as i64 + dx, j as i64 + dy, k as i64 + dz);
                        if (dx, dy, dz) == (0, 0, 0)
                            || a < 0
                            || b < 0
                            || c < 0
                            || a >= g.dims[0] as i64
                            || b >= g.dims[1] as i64
                            || c >= g.dims[2] as i64
                        {
                            continue;
                        }
                        let nid = g.index(a as usize, b as usize, c as usize);
                        if !occ.inside[nid] && target_of[nid] == u32::MAX {
                            continue;
                        }
                        let nd = d + ((dx * dx + dy * dy + dz * dz) as f32).sqrt();
                        if nd < dist[nid] {
                            dist[nid] = nd;
                            from[nid] = id as u32;
                            heap.push((std::cmp::Reverse(OrdF32(nd)), nid));
                        }
                    }
                }
            }
        }
        let Some(end) = reached else {
            // Unreachable components: keep only the main one.
            let keep: Vec<usize> = (0..n).filter(|&j| in_main[j]).collect();
            tracing::warn!(
                "dropping {} joints the solid does not connect to the rest",
                n - keep.len()
            );
            let mut index = vec![usize::MAX; n];
            for (new, &old) in keep.iter().enumerate() {
                index[old] = new;
            }
            *adjacency = keep
                .iter()
                .map(|&j| {
                    adjacency[j]
                        .iter()
                        .filter(|&&c| in_main[c])
                        .map(|&c| index[c])
                        .collect()
                })
                .collect();
            *balls = keep.iter().map(|&j| balls[j]).collect();
            return;
        };
        // The path from the reached joint back to the main component, as points.
        let mut path = vec![balls[target_of[end] as usize].centre];
        let mut id = from[end];
        while id != u32::MAX {
            let (i, rest) = (id as usize % g.dims[0], id as usize / g.dims[0]);
            path.push(g.point(i, rest % g.dims[1], rest / g.dims[1]));
            id = from[id as usize];
        }
        let start_joint = (0..n)
            .filter(|&j| in_main[j])
            .min_by(|&a, &b| {
                (balls[a].centre - *path.last().unwrap())
                    .length()
                    .total_cmp(&(balls[b].centre - *path.last().unwrap()).length())
            })
            .expect("main component is non-empty");
        path.push(balls[start_joint].centre);
        // Pull the path taut: from each corner, jump to the farthest point still in view.
        let mut prev = target_of[end] as usize;
        let mut at = 0;
        while at < path.len() - 1 {
            let mut next = at + 1;
            for cand in (at + 1..path.len()).rev() {
                if occ.segment_inside(path[at], path[cand]) {
                    next = cand;
                    break;
                }
            }
            let node = if next == path.len() - 1 {
                start_joint
            } else {
                balls.push(Ball {
                    centre: path[next],
                    radius: balls[prev].radius.min(balls[start_joint].radius),
                });
                adjacency.push(Vec::new());
                balls.len() - 1
            };
            adjacency[prev].push(node);
            adjacency[node].push(prev);
            prev = node;
            at = next;
        }
    }
}

/// Where a thin part leaves a thick one (a leg from a body), the pivot sits near the
/// thick part's surface, not at either ball centre: an edge between a ball and one of
/// less than 0.6 times its radius, longer than both radii together, gets a joint at the
/// thick ball's radius from its centre.
fn add_junction_joints(
    balls: &mut Vec<Ball>,
    adjacency: &mut [Vec<usize>],
    max_joints: usize,
) -> Vec<Vec<usize>> {
    let mut adj: Vec<Vec<usize>> = adjacency.to_vec();
    let n = balls.len();
    for a in 0..n {
        for b in adj[a].clone() {
            if b >= n || a >= b || balls.len() >= max_joints {
                continue;
            }
            let (thick, thin) = if balls[a].radius >= balls[b].radius {
                (a, b)
            } else {
                (b, a)
            };
            let (t, s) = (balls[thick], balls[thin]);
            let length = (s.centre - t.centre).length();
            if s.radius < 0.6 * t.radius && length > t.radius + s.radius {
                let at = t.centre + (s.centre - t.centre) * (t.radius / length);
                balls.push(Ball {
                    centre: at,
                    radius: s.radius,
                });
                let new = balls.len() - 1;
                adj[thick].retain(|&x| x != thin);
                adj[thin].retain(|&x| x != thick);
                adj[thick].push(new);
                adj[thin].push(new);
                adj.push(vec![thick, thin]);
            }
        }
    }
    adj
}

/// Marks joints to keep: a leaf branch (up to the first joint with several children)
/// shorter than `prune_factor` radii of that joint, and than `prune_max`, is dropped.
fn prune_leaves(
    balls: &[Ball],
    parent: &[usize],
    order: &[usize],
    scale: f32,
    opts: &TreeOptions,
) -> Vec<bool> {
    let n = balls.len();
    let mut keep = vec![true; n];
    let mut children = vec![0usize; n];
    for &j in order {
        if parent[j] != usize::MAX {
            children[parent[j]] += 1;
        }
    }
    for &leaf in order.iter().rev() {
        if children[leaf] != 0 || parent[leaf] == usize::MAX {
            continue;
        }
        let mut branch = vec![leaf];
        let mut length = 0.0;
        let mut j = leaf;
        while parent[j] != usize::MAX && children[parent[j]] == 1 {
            length += (balls[j].centre - balls[parent[j]].centre).length();
            j = parent[j];
            branch.push(j);
        }
        let Some(&junction) = parent.get(j).filter(|&&p| p != usize::MAX) else {
            continue; // the branch reaches the root: the tree is a chain
        };
        length += (balls[j].centre - balls[junction].centre).length();
        if length < (opts.prune_factor * balls[junction].radius).min(opts.prune_max * scale) {
            for &b in &branch {
                keep[b] = false;
            }
            children[junction] -= 1;
        }
    }
    keep
}

/// A float that orders totally, for the Dijkstra heap.
#[derive(Clone, Copy, PartialEq)]
struct OrdF32(f32);

impl Eq for OrdF32 {}

impl PartialOrd for OrdF32 {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for OrdF32 {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&other.0)
    }
}
