//! Names that say where a joint is, for an extracted skeleton (the rules are in
//! `docs/formats.md`, "Rig JSON"): `root`; trunks, the chains from the root along the
//! object's mirror plane, of which the one with the highest tip is the spine (`spine_1`,
//! …, its tip `head`) and the others tails (`tail_1`, …) or, when one ends in a pair of
//! legs, the hips (`hips_1`, …); limbs, the chains branching off a trunk, by side and
//! numbered from the head end, then from the body out (`left_limb_1_2`); forks of a limb
//! get a letter (`left_limb_1b_1`). Without a mirror plane there are no sides. Imported
//! rigs keep their own names.

use glam::Vec3;

use crate::skeleton::Skeleton;

/// Mean distance (object radii) from each mirrored joint to its nearest joint below
/// which the skeleton counts as mirror-symmetric.
pub const MIRROR_TOLERANCE: f32 = 0.08;

/// A joint is off the mirror plane when farther from it than this share of the
/// farthest joint's distance, clamped to [`SIDE_DISTANCE`, `SIDE_DISTANCE_MAX`] object
/// radii.
pub const SIDE_SHARE: f32 = 0.35;
pub const SIDE_DISTANCE: f32 = 0.03;
pub const SIDE_DISTANCE_MAX: f32 = 0.1;

/// The mirror plane of a set of points: a point on it and its unit normal, oriented
/// toward "left".
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MirrorPlane {
    pub point: Vec3,
    pub normal: Vec3,
    /// The mean mirror error (object radii).
    pub error: f32,
}

impl MirrorPlane {
    pub fn signed_distance(&self, p: Vec3) -> f32 {
        (p - self.point).dot(self.normal)
    }
}

/// The principal axes of `points` (eigenvectors of their covariance about `centre`).
fn principal_axes(points: &[Vec3], centre: Vec3) -> [Vec3; 3] {
    let mut cov = [0f64; 9];
    for p in points {
        let d = (*p - centre).as_dvec3().to_array();
        for i in 0..3 {
            for j in 0..3 {
                cov[i * 3 + j] += d[i] * d[j];
            }
        }
    }
    let (_, v) = skelgs_core::linalg::symmetric_eigen(&cov, 3);
    std::array::from_fn(|k| {
        Vec3::new(v[k] as f32, v[3 + k] as f32, v[6 + k] as f32).normalize_or_zero()
    })
}

/// The summed distance from each of `points`, mirrored in the plane through `point`
/// with unit normal `normal`, to the nearest of `points`.
fn mirror_error(points: &[Vec3], point: Vec3, normal: Vec3) -> f32 {
    points
        .iter()
        .map(|&p| {
            let m = p - 2.0 * (p - point).dot(normal) * normal;
            points
                .iter()
                .map(|&q| (q - m).length())
                .fold(f32::INFINITY, f32::min)
        })
        .sum()
}

/// The candidate mirror planes of `points` (lengths in units of `scale`): through their
/// centre, normal to each principal axis and each coordinate axis, with their mirror
/// errors, whether or not any is good enough to call the points symmetric.
pub fn mirror_planes(points: &[Vec3], scale: f32) -> Vec<MirrorPlane> {
    if points.len() < 2 || scale <= 0.0 {
        return Vec::new();
    }
    let centre = points.iter().copied().sum::<Vec3>() / points.len() as f32;
    let mut candidates: Vec<Vec3> = principal_axes(points, centre).to_vec();
    candidates.extend([Vec3::X, Vec3::Y, Vec3::Z]);
    candidates
        .into_iter()
        .filter(|n| n.length_squared() > 0.5)
        .map(|n| {
            let error = mirror_error(points, centre, n) / points.len() as f32 / scale;
            let toward = if n.x.abs() > 0.3 { Vec3::X } else { Vec3::Z };
            let normal = if n.dot(toward) < 0.0 { -n } else { n };
            MirrorPlane {
                point: centre,
                normal,
                error,
            }
        })
        .collect()
}

/// The mirror plane of `points` with the least error.
pub fn mirror_plane(points: &[Vec3], scale: f32) -> Option<MirrorPlane> {
    mirror_planes(points, scale)
        .into_iter()
        .min_by(|a, b| a.error.total_cmp(&b.error))
}

/// The direction an object faces, up to sign: the longer horizontal extent of `points`
/// when it exceeds their height by a quarter (a quadruped, a lying worm), else +Z.
fn forward_axis(points: &[Vec3]) -> Vec3 {
    let extent = |d: Vec3| {
        let (lo, hi) = points
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(p.dot(d)), hi.max(p.dot(d)))
            });
        hi - lo
    };
    let flat: Vec<Vec3> = points.iter().map(|p| Vec3::new(p.x, 0.0, p.z)).collect();
    let centre = flat.iter().copied().sum::<Vec3>() / flat.len().max(1) as f32;
    let longest = principal_axes(&flat, centre)
        .into_iter()
        .filter(|a| a.y.abs() < 0.5 && a.length_squared() > 0.5)
        .max_by(|a, b| extent(*a).total_cmp(&extent(*b)));
    match longest {
        Some(a) if extent(a) > 1.25 * extent(Vec3::Y) => a,
        _ => Vec3::Z,
    }
}

/// Structural names for `skeleton` (object radius `scale`), in its joint order. The
/// mirror plane is sought among `shape` (points of the object, such as its surface;
/// the joints themselves when empty), which show the symmetry better than a few joints.
pub fn structural_names(skeleton: &Skeleton, scale: f32, shape: &[Vec3]) -> Vec<String> {
    let n = skeleton.len();
    if n == 0 {
        return Vec::new();
    }
    let pos = &skeleton.positions;
    let root = (0..n).find(|&j| skeleton.parents[j] < 0).unwrap_or(0);
    // At most ~1000 shape points (the mirror error is quadratic in their number).
    let step = shape.len().div_ceil(1000).max(1);
    let sample: Vec<Vec3> = shape.iter().step_by(step).copied().collect();
    // A flat figure (a biped in the image plane) is also symmetric front to back, and a
    // long animal may be nearly symmetric head to tail: of the symmetric planes with
    // joints off them and the root on them, the sides are across the one that contains
    // the object's forward direction (docs/formats.md): the longer horizontal axis of a
    // shape longer than it is tall, else +Z (an upright object faces the camera).
    let points: &[Vec3] = if sample.is_empty() { pos } else { &sample };
    let forward = forward_axis(points);
    let across = |p: &MirrorPlane| p.normal.dot(forward).abs() + p.normal.y.abs();
    let plane = mirror_planes(points, scale)
        .into_iter()
        .map(|p| {
            // The surface gives the plane's direction; the skeleton places it where its
            // joints mirror best (within 0.1 radii of the surface's centre), as the
            // extracted joints may sit off the surface's centre and a median of their
            // distances leans toward whichever side has the longer chains.
            let placed = |k: i32| {
                let point = p.point + (k as f32 * 0.005 * scale) * p.normal;
                (mirror_error(pos, point, p.normal), point)
            };
            let (_, point) = (-20..=20)
                .map(placed)
                .min_by(|a, b| a.0.total_cmp(&b.0))
                .unwrap();
            MirrorPlane { point, ..p }
        })
        .inspect(|p| {
            tracing::debug!(
                normal = ?p.normal,
                error = p.error,
                root = p.signed_distance(pos[root]) / scale,
                "naming: candidate mirror plane (object radii)"
            )
        })
        .filter(|p| {
            p.error < MIRROR_TOLERANCE
                && pos
                    .iter()
                    .any(|&q| p.signed_distance(q).abs() > SIDE_DISTANCE * scale)
                && p.signed_distance(pos[root]).abs() <= SIDE_DISTANCE_MAX * scale
        })
        .min_by(|a, b| across(a).total_cmp(&across(b)));
    tracing::debug!(?plane, "naming: mirror plane");
    let children: Vec<Vec<usize>> = (0..n).map(|j| skeleton.children(j).collect()).collect();

    // How far a joint may be from the plane and still be on it.
    let widest = plane.map_or(0.0, |p| {
        pos.iter()
            .map(|&q| p.signed_distance(q).abs())
            .fold(0.0, f32::max)
    });
    let threshold = (SIDE_SHARE * widest)
        .min(SIDE_DISTANCE_MAX * scale)
        .max(SIDE_DISTANCE * scale);
    let distance = |j: usize| plane.map_or(0.0, |p| p.signed_distance(pos[j]));
    let on_plane = |j: usize| distance(j).abs() <= threshold;
    // The range of distances over each joint's subtree: a trunk goes on into a joint
    // that is on the plane or whose subtree reaches both sides (a chest between arms).
    let mut reach: Vec<(f32, f32)> = (0..n).map(|j| (distance(j), distance(j))).collect();
    for j in (0..n).rev() {
        if let Ok(p) = usize::try_from(skeleton.parents[j]) {
            reach[p] = (reach[p].0.min(reach[j].0), reach[p].1.max(reach[j].1));
        }
    }
    // Joints in each joint's subtree (itself included).
    let mut size = vec![1usize; n];
    for j in (0..n).rev() {
        if let Ok(p) = usize::try_from(skeleton.parents[j]) {
            size[p] += size[j];
        }
    }
    let along_plane = |j: usize| on_plane(j) || (reach[j].0 < -threshold && reach[j].1 > threshold);
    // The highest joint on the plane in each joint's subtree: at a fork a trunk goes on
    // toward it, so a spine passes a shoulder that sits near the midline (an arm may
    // have more joints than the neck) and even a neck that hangs off a shoulder.
    let mut top: Vec<f32> = (0..n)
        .map(|j| {
            if on_plane(j) {
                pos[j].y
            } else {
                f32::NEG_INFINITY
            }
        })
        .collect();
    for j in (0..n).rev() {
        if let Ok(p) = usize::try_from(skeleton.parents[j]) {
            top[p] = top[p].max(top[j]);
        }
    }

    // Chains: one starts at each child of the root, where a branch leaves a chain, and
    // where a trunk (a chain from the root along the plane) would leave the plane. At a
    // fork the chain goes on along the child with the larger subtree, then the one that
    // turns least (a trunk: among those along the plane, toward the highest joint on it).
    struct Chain {
        joints: Vec<usize>,
        /// The chain it branches from (None: from the root).
        parent: Option<usize>,
        trunk: bool,
    }
    let mut chains: Vec<Chain> = Vec::new();
    let mut chain_of = vec![usize::MAX; n];
    let mut stack: Vec<(usize, Option<usize>)> =
        children[root].iter().rev().map(|&c| (c, None)).collect();
    while let Some((j, continuing)) = stack.pop() {
        let c = continuing.unwrap_or_else(|| {
            let parent = skeleton.parents[j] as usize;
            chains.push(Chain {
                joints: Vec::new(),
                parent: (parent != root).then(|| chain_of[parent]),
                trunk: parent == root && along_plane(j),
            });
            chains.len() - 1
        });
        chains[c].joints.push(j);
        chain_of[j] = c;
        let heading = (pos[j] - pos[skeleton.parents[j].max(0) as usize]).normalize_or_zero();
        let turn = |k: usize| -(pos[k] - pos[j]).normalize_or_zero().dot(heading);
        let trunk = chains[c].trunk;
        let next = children[j]
            .iter()
            .copied()
            // A trunk goes on along the plane, or toward a joint on it above this one
            // (a neck that the extraction hung off a shoulder).
            .filter(|&k| !trunk || along_plane(k) || top[k] > pos[j].y)
            .min_by(|&a, &b| {
                let height = if trunk {
                    top[b].total_cmp(&top[a])
                } else {
                    std::cmp::Ordering::Equal
                };
                height
                    .then(size[b].cmp(&size[a]))
                    .then(turn(a).total_cmp(&turn(b)))
                    .then(a.cmp(&b))
            });
        // The others start chains (pushed first, so they are numbered after it).
        for &k in children[j].iter().rev() {
            if Some(k) != next {
                stack.push((k, None));
            }
        }
        if let Some(k) = next {
            stack.push((k, Some(c)));
        }
    }
    // A limb's side is that of its joint farthest from the plane.
    let side = |c: &Chain| -> i8 {
        let far = c.joints.iter().map(|&j| distance(j)).fold(0.0f32, |a, d| {
            if d.abs() > a.abs() {
                d
            } else {
                a
            }
        });
        if plane.is_none() || c.trunk || far.abs() <= threshold {
            0
        } else if far > 0.0 {
            1
        } else {
            -1
        }
    };
    // The spine is the trunk whose tip is highest.
    let highest = |chains: &[Chain]| {
        (0..chains.len())
            .filter(|&c| chains[c].trunk)
            .max_by(|&a, &b| {
                pos[*chains[a].joints.last().unwrap()]
                    .y
                    .total_cmp(&pos[*chains[b].joints.last().unwrap()].y)
            })
    };
    // Another trunk whose tip goes on into one chain, at least as long, to one side is
    // the start of that limb (a leg whose hip the extraction put on the midline; a tail
    // that only curls aside at its tip stays a tail): its joints join the limb, and the
    // chain left empty names nothing.
    // Whether chain `k` branches from the tip of chain `c`.
    let from_tip = |chains: &[Chain], c: usize, k: usize| {
        chains[k].parent == Some(c)
            && !chains[k].joints.is_empty()
            && chains[c].joints.last().map(|&t| t as i32)
                == Some(skeleton.parents[chains[k].joints[0]])
    };
    if plane.is_some() {
        let spine = highest(&chains);
        for c in 0..chains.len() {
            if !chains[c].trunk || Some(c) == spine {
                continue;
            }
            let on: Vec<usize> = (0..chains.len())
                .filter(|&k| from_tip(&chains, c, k))
                .collect();
            if let [k] = on[..] {
                if side(&chains[k]) != 0 && chains[k].joints.len() >= chains[c].joints.len() {
                    let mut joints = std::mem::take(&mut chains[c].joints);
                    joints.append(&mut chains[k].joints);
                    chains[k].joints = joints;
                    chains[k].parent = chains[c].parent;
                    chains[c].trunk = false;
                    for other in chains.iter_mut().filter(|o| o.parent == Some(c)) {
                        other.parent = Some(k);
                    }
                }
            }
        }
    }
    let trunk: Vec<bool> = chains.iter().map(|c| c.trunk).collect();
    let spine = highest(&chains);
    let head = spine.map(|c| *chains[c].joints.last().unwrap());
    // Left is the object's own: up × forward, with forward the spine's horizontal
    // direction when it leans (a quadruped's), else +Z (an upright object faces the
    // reference camera, docs/formats.md). Where the plane's normal is nearly
    // perpendicular to it, the normal's own orientation stands.
    let left = {
        let spine_dir = head.map_or(Vec3::ZERO, |h| pos[h] - pos[root]);
        let horizontal = Vec3::new(spine_dir.x, 0.0, spine_dir.z);
        let forward = if horizontal.length() > 0.5 * spine_dir.length() && horizontal.length() > 0.0
        {
            horizontal.normalize()
        } else {
            Vec3::Z
        };
        Vec3::Y.cross(forward)
    };
    let flip = plane.is_some_and(|p| p.normal.dot(left) < -0.3);
    let sides: Vec<i8> = chains
        .iter()
        .map(|c| if flip { -side(c) } else { side(c) })
        .collect();
    // Limbs: the other chains from the root or a trunk; a chain from a limb is that
    // limb's fork. Limbs per side are numbered from the head end: by their first
    // joint's distance to the head (without a spine, from the top down).
    // A chain that leaves its limb for another side is a limb of its own.
    let limb_parent = |c: usize| {
        chains[c]
            .parent
            .filter(|&p| !trunk[p] && sides[p] == sides[c])
    };
    let order_key = |c: usize| {
        let start = pos[chains[c].joints[0]];
        match head {
            Some(h) => (start - pos[h]).length(),
            None => -start.y,
        }
    };
    let mut base: Vec<String> = vec![String::new(); chains.len()];
    let mut top: Vec<usize> = (0..chains.len())
        .filter(|&c| !chains[c].joints.is_empty() && limb_parent(c).is_none())
        .collect();
    top.sort_by(|&a, &b| order_key(a).total_cmp(&order_key(b)).then(a.cmp(&b)));
    // A trunk other than the spine from which chains branch to both sides and whose tip
    // goes on into such a chain (a trunk only stops where no child is on the plane)
    // carries the legs and nothing beyond them: the hips, not a tail (a tail runs on
    // past the legs to a free tip).
    let hips = |c: usize| {
        let branch = |k: usize| chains[k].parent == Some(c) && !chains[k].joints.is_empty();
        let to = |side: i8| (0..chains.len()).any(|k| branch(k) && sides[k] == side);
        let at_tip = (0..chains.len()).any(|k| from_tip(&chains, c, k) && sides[k] != 0);
        to(1) && to(-1) && at_tip
    };
    let (mut tails, mut hip_chains, mut limbs) = (0usize, 0usize, [0usize; 3]);
    let numbered = |name: &str, k: usize| -> String {
        if k == 1 {
            name.into()
        } else {
            format!("{name}{}", letter(k - 1))
        }
    };
    for &c in &top {
        base[c] = if Some(c) == spine {
            "spine".into()
        } else if trunk[c] && plane.is_some() && hips(c) {
            hip_chains += 1;
            numbered("hips", hip_chains)
        } else if trunk[c] && plane.is_some() {
            tails += 1;
            numbered("tail", tails)
        } else {
            let k = (sides[c] + 1) as usize;
            limbs[k] += 1;
            let prefix = match sides[c] {
                1 => "left_",
                -1 => "right_",
                _ => "",
            };
            format!("{prefix}limb_{}", limbs[k])
        };
    }
    // Forks after their parents (chains are made parents first).
    let mut forks = vec![0usize; chains.len()];
    for c in (0..chains.len()).filter(|&c| !chains[c].joints.is_empty()) {
        if let Some(p) = limb_parent(c) {
            forks[p] += 1;
            base[c] = format!("{}{}", base[p], letter(forks[p]));
        }
    }
    let mut names = vec![String::new(); n];
    names[root] = "root".into();
    for (c, chain) in chains.iter().enumerate() {
        for (i, &j) in chain.joints.iter().enumerate() {
            names[j] = if Some(j) == head {
                "head".into()
            } else {
                format!("{}_{}", base[c], i + 1)
            };
        }
    }
    dedupe(names)
}

/// `b`, `c`, … for the first, second, … extra branch (`z` then `z2`, … past 25).
fn letter(k: usize) -> String {
    if k <= 25 {
        ((b'a' + k as u8) as char).to_string()
    } else {
        format!("z{}", k - 24)
    }
}

fn dedupe(mut names: Vec<String>) -> Vec<String> {
    let mut seen = std::collections::HashSet::new();
    for name in names.iter_mut() {
        if !seen.insert(name.clone()) {
            let mut k = 2;
            while !seen.insert(format!("{name}_{k}")) {
                k += 1;
            }
            *name = format!("{name}_{k}");
        }
    }
    names
}

#[cfg(test)]
mod tests {
    use super::*;

    fn skeleton(joints: &[(&str, i32, [f32; 3])]) -> Skeleton {
        Skeleton {
            names: joints.iter().map(|j| j.0.to_string()).collect(),
            parents: joints.iter().map(|j| j.1).collect(),
            positions: joints.iter().map(|j| Vec3::from(j.2)).collect(),
        }
    }

    /// A quadruped along Z (head at +Z, up +Y), legs at ±X.
    fn quadruped() -> Skeleton {
        skeleton(&[
            ("body", -1, [0.0, 0.0, 0.0]),
            ("neck", 0, [0.0, 0.1, 0.4]),
            ("skull", 1, [0.0, 0.3, 0.7]),
            ("tail1", 0, [0.0, 0.0, -0.5]),
            ("tail2", 3, [0.0, -0.05, -0.8]),
            ("front_l_top", 1, [0.3, -0.1, 0.4]),
            ("front_l_foot", 5, [0.3, -0.6, 0.4]),
            ("front_r_top", 1, [-0.3, -0.1, 0.4]),
            ("front_r_foot", 7, [-0.3, -0.6, 0.4]),
            ("hind_l_top", 0, [0.3, -0.1, -0.3]),
            ("hind_l_foot", 9, [0.3, -0.6, -0.3]),
            ("hind_r_top", 0, [-0.3, -0.1, -0.3]),
            ("hind_r_foot", 11, [-0.3, -0.6, -0.3]),
        ])
    }

    #[test]
    fn a_quadruped_gets_spine_head_tail_and_sided_limbs() {
        let s = quadruped();
        let names = structural_names(&s, 1.0, &[]);
        let by = |old: &str| names[s.names.iter().position(|n| n == old).unwrap()].as_str();
        assert_eq!(by("body"), "root");
        assert_eq!(by("neck"), "spine_1");
        assert_eq!(by("skull"), "head");
        assert_eq!(by("tail1"), "tail_1");
        assert_eq!(by("tail2"), "tail_2");
        // Front limbs are nearer the head, so they are limb 1; +X is left.
        assert_eq!(by("front_l_top"), "left_limb_1_1");
        assert_eq!(by("front_l_foot"), "left_limb_1_2");
        assert_eq!(by("front_r_foot"), "right_limb_1_2");
        assert_eq!(by("hind_l_top"), "left_limb_2_1");
        assert_eq!(by("hind_r_foot"), "right_limb_2_2");
        let plane = mirror_plane(&s.positions, 1.0).unwrap();
        assert!(plane.normal.x > 0.99 && plane.error < 1e-5, "{plane:?}");
    }

    /// The same quadruped turned to face +X: its left legs are now at −Z.
    #[test]
    fn left_is_the_objects_own_left() {
        let mut s = quadruped();
        for p in s.positions.iter_mut() {
            *p = Vec3::new(p.z, p.y, -p.x);
        }
        let names = structural_names(&s, 1.0, &[]);
        let by = |old: &str| names[s.names.iter().position(|n| n == old).unwrap()].as_str();
        assert_eq!(by("front_l_foot"), "left_limb_1_2");
        assert_eq!(by("hind_r_foot"), "right_limb_2_2");
        assert!(s.positions[6].z < 0.0, "front_l_foot is at -Z now");
    }

    #[test]
    fn without_a_mirror_plane_limbs_have_no_side_and_forks_get_letters() {
        // A plant: a stem up from the root (the larger branch), a leaf low on it and a
        // forked leaf higher up, all to one side.
        let s = skeleton(&[
            ("base", -1, [0.0, 0.0, 0.0]),
            ("stem1", 0, [0.0, 0.4, 0.0]),
            ("stem2", 1, [0.05, 0.8, 0.0]),
            ("stem3", 2, [0.05, 1.2, 0.0]),
            ("stem4", 3, [0.0, 1.6, 0.0]),
            ("stem5", 4, [0.0, 2.0, 0.0]),
            ("leaf_low", 0, [0.6, 0.2, 0.1]),
            ("leaf_high", 1, [0.5, 0.7, 0.3]),
            ("leaf_high_tip", 7, [0.8, 0.8, 0.4]),
            ("leaf_high_tip2", 8, [1.0, 0.85, 0.45]),
            ("leaf_high_fork", 7, [0.7, 0.5, 0.6]),
        ]);
        let names = structural_names(&s, 1.0, &[]);
        assert_eq!(
            &names[..6],
            &["root", "spine_1", "spine_2", "spine_3", "spine_4", "head"]
        );
        assert!(
            names
                .iter()
                .all(|n| !n.starts_with("left") && !n.starts_with("right")),
            "{names:?}"
        );
        // The high leaf is nearer the head: limb 1; it goes on along its larger branch
        // and the smaller one is its fork, limb_1b.
        assert_eq!(
            &names[7..],
            &["limb_1_1", "limb_1_2", "limb_1_3", "limb_1b_1"]
        );
        assert_eq!(names[6], "limb_2_1");
        let unique: std::collections::HashSet<&String> = names.iter().collect();
        assert_eq!(unique.len(), names.len());
    }

    /// An upright biped (facing +Z) whose shoulders sit within the side threshold of the
    /// midline and whose arms have more joints than its neck.
    fn long_armed_biped() -> Skeleton {
        skeleton(&[
            ("pelvis", -1, [0.0, 0.0, 0.0]),
            ("chest", 0, [0.0, 0.5, 0.0]),
            ("hip_l", 0, [0.15, -0.1, 0.0]),
            ("hip_r", 0, [-0.15, -0.1, 0.0]),
            ("neck", 1, [0.0, 0.7, 0.0]),
            ("shoulder_l", 1, [0.05, 0.55, 0.0]),
            ("shoulder_r", 1, [-0.05, 0.55, 0.0]),
            ("knee_l", 2, [0.15, -0.5, 0.0]),
            ("knee_r", 3, [-0.15, -0.5, 0.0]),
            ("skull", 4, [0.0, 0.9, 0.0]),
            ("elbow_l", 5, [0.3, 0.55, 0.0]),
            ("elbow_r", 6, [-0.3, 0.55, 0.0]),
            ("wrist_l", 10, [0.5, 0.55, 0.0]),
            ("wrist_r", 11, [-0.5, 0.55, 0.0]),
            ("hand_l", 12, [0.6, 0.55, 0.0]),
            ("hand_r", 13, [-0.6, 0.55, 0.0]),
        ])
    }

    /// The spine goes on up the neck, toward the highest joint on the plane, so the head
    /// is the skull and the arms get their sides. When a trunk followed the larger
    /// subtree, the spine turned into an arm.
    #[test]
    fn a_spine_goes_up_the_neck_past_long_arms() {
        let s = long_armed_biped();
        let names = structural_names(&s, 1.0, &[]);
        let by = |old: &str| names[s.names.iter().position(|n| n == old).unwrap()].as_str();
        assert_eq!(by("chest"), "spine_1");
        assert_eq!(by("neck"), "spine_2");
        assert_eq!(by("skull"), "head");
        // Upright, facing +Z: the object's left is +X.
        for joint in ["shoulder_l", "elbow_l", "hand_l", "knee_l"] {
            assert!(by(joint).starts_with("left_limb_"), "{joint}: {names:?}");
        }
        for joint in ["shoulder_r", "elbow_r", "hand_r", "knee_r"] {
            assert!(by(joint).starts_with("right_limb_"), "{joint}: {names:?}");
        }
        // The arms branch nearer the head than the legs: limb 1.
        assert_eq!(by("hand_l"), "left_limb_1_4");
        assert_eq!(by("knee_r"), "right_limb_2_2");
    }

    /// The same biped, flat (every joint at z = 0) and with its left hand a little higher
    /// than its right: the plane z = 0 mirrors it exactly and x = 0 nearly. The sides are
    /// across its width, where the limbs are, not front and back.
    #[test]
    fn a_flat_biped_takes_its_sides_across_its_width() {
        let mut s = long_armed_biped();
        let hand_l = s.names.iter().position(|n| n == "hand_l").unwrap();
        s.positions[hand_l].y += 0.05;
        let exact = mirror_plane(&s.positions, 1.0).unwrap();
        assert!(
            exact.normal.z.abs() > 0.99 && exact.error < 1e-6,
            "{exact:?}"
        );
        let names = structural_names(&s, 1.0, &[]);
        let by = |old: &str| names[s.names.iter().position(|n| n == old).unwrap()].as_str();
        assert_eq!(by("skull"), "head");
        assert_eq!(by("hand_l"), "left_limb_1_4");
        assert_eq!(by("hand_r"), "right_limb_1_4");
        assert_eq!(by("knee_l"), "left_limb_2_2");
    }

    /// The same biped with its hips on the midline: each leg is one limb from the hip
    /// down, not a tail that turns into a limb at the knee.
    #[test]
    fn a_leg_that_starts_on_the_midline_is_one_limb() {
        let mut s = long_armed_biped();
        for (hip, x) in [("hip_l", 0.02), ("hip_r", -0.02)] {
            let j = s.names.iter().position(|n| n == hip).unwrap();
            s.positions[j].x = x;
        }
        let names = structural_names(&s, 1.0, &[]);
        let by = |old: &str| names[s.names.iter().position(|n| n == old).unwrap()].as_str();
        assert_eq!(by("skull"), "head");
        assert_eq!(by("hip_l"), "left_limb_2_1");
        assert_eq!(by("knee_l"), "left_limb_2_2");
        assert_eq!(by("hip_r"), "right_limb_2_1");
        assert_eq!(by("knee_r"), "right_limb_2_2");
        assert!(names.iter().all(|n| !n.starts_with("tail")), "{names:?}");
    }

    /// The same biped with a pelvis joint below the root from which both hips branch: the
    /// chain down to it is the hips, not a tail, and the legs keep their sides.
    #[test]
    fn a_chain_that_ends_in_a_pair_of_legs_is_the_hips() {
        // Parents first, as skeletons are stored.
        let s = skeleton(&[
            ("pelvis", -1, [0.0, 0.0, 0.0]),
            ("chest", 0, [0.0, 0.5, 0.0]),
            ("pelvis_low", 0, [0.0, -0.15, 0.0]),
            ("neck", 1, [0.0, 0.7, 0.0]),
            ("shoulder_l", 1, [0.05, 0.55, 0.0]),
            ("shoulder_r", 1, [-0.05, 0.55, 0.0]),
            ("hip_l", 2, [0.15, -0.2, 0.0]),
            ("hip_r", 2, [-0.15, -0.2, 0.0]),
            ("skull", 3, [0.0, 0.9, 0.0]),
            ("elbow_l", 4, [0.3, 0.55, 0.0]),
            ("elbow_r", 5, [-0.3, 0.55, 0.0]),
            ("knee_l", 6, [0.15, -0.5, 0.0]),
            ("knee_r", 7, [-0.15, -0.5, 0.0]),
        ]);
        let names = structural_names(&s, 1.0, &[]);
        let by = |old: &str| names[s.names.iter().position(|n| n == old).unwrap()].as_str();
        assert_eq!(by("pelvis_low"), "hips_1");
        assert_eq!(by("skull"), "head");
        assert!(by("knee_l").starts_with("left_limb_"), "{names:?}");
        assert!(by("knee_r").starts_with("right_limb_"), "{names:?}");
        assert!(names.iter().all(|n| !n.starts_with("tail")), "{names:?}");
    }

    #[test]
    fn a_straight_chain_has_no_sides() {
        let s = skeleton(&[
            ("a", -1, [0.0, 0.0, 0.0]),
            ("b", 0, [0.0, 0.0, 0.5]),
            ("c", 1, [0.0, 0.0, 1.0]),
            ("d", 0, [0.0, 0.01, -0.5]),
        ]);
        let names = structural_names(&s, 1.0, &[]);
        assert_eq!(names, vec!["root", "limb_1_1", "limb_1_2", "head"]);
    }
}
