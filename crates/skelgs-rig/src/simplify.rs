//! A skeleton a person would edit: an extracted skeleton has tens of joints, many of
//! which never bend over the clip. After a fit, [`simplify`] merges each joint inside a
//! chain (one child) whose local rotation stays near the rest pose into its parent (its
//! child then hangs from that parent) and drops the leaf joints that carry almost none
//! of the Gaussians' skinning weight; the caller re-skins and briefly re-fits on what is
//! left. Branch points stay, so every limb keeps a joint to pose it by, even on a clip
//! where it never moves.

use glam::{DQuat, Vec3};

use crate::motion::{angle_between, Motion};
use crate::skeleton::Skeleton;
use crate::skinning::{skin, SkinWeights, SkinningMode};

/// When a joint goes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SimplifyOptions {
    /// A joint inside a chain (not the root, one child) whose local rotation stays
    /// within this angle (degrees) of the rest pose at every frame merges into its
    /// parent.
    pub merge_degrees: f32,
    /// A leaf joint carrying less than this fraction of the total skinning weight (of
    /// the re-skinned model) is dropped.
    pub min_weight: f32,
}

/// A simplified skeleton and where its joints came from.
#[derive(Clone, Debug, PartialEq)]
pub struct Simplified {
    pub skeleton: Skeleton,
    /// For each joint of `skeleton`, its index in the original skeleton.
    pub kept: Vec<usize>,
    /// The joints merged into their parents, and the leaves dropped, by name.
    pub merged: Vec<String>,
    pub dropped: Vec<String>,
    /// The re-skinned weights of `points` on `skeleton`.
    pub weights: SkinWeights,
}

impl Simplified {
    /// `motion` (on the original skeleton) on the simplified one: the kept joints' raw
    /// rotations with the same window, so each kept joint turns as it did; the merged
    /// joints' small rotations are what the re-fit makes up for.
    pub fn motion(&self, motion: &Motion) -> Motion {
        let (b, b2) = (motion.joints(), self.kept.len());
        let mut theta = Vec::with_capacity(motion.frames * b2 * 4);
        for t in 0..motion.frames {
            for &j in &self.kept {
                theta.extend_from_slice(&motion.theta[4 * (t * b + j)..][..4]);
            }
        }
        Motion {
            frames: motion.frames,
            theta,
            root: motion.root.clone(),
            window: motion.window,
        }
    }
}

/// The largest angle (degrees) of each joint's local rotation from the rest pose over
/// the clip of `motion` (as posing uses it, after the smoothing window).
pub fn largest_rotations(skeleton: &Skeleton, motion: &Motion) -> Vec<f64> {
    let mut largest = vec![0.0f64; skeleton.len()];
    for t in 0..motion.frames {
        let k = motion.kinematics(skeleton, t);
        for (j, a) in largest.iter_mut().enumerate() {
            *a = a.max(angle_between(DQuat::IDENTITY, k.local[j]).to_degrees());
        }
    }
    largest
}

/// Simplifies `skeleton` after fitting `motion`, re-skinning `points` (the canonical
/// Gaussians' centres) with `k` joints in `mode` as the rig stage does.
pub fn simplify(
    skeleton: &Skeleton,
    motion: &Motion,
    points: &[Vec3],
    k: usize,
    mode: SkinningMode,
    opts: &SimplifyOptions,
) -> Simplified {
    let largest = largest_rotations(skeleton, motion);
    let mut keep: Vec<bool> = (0..skeleton.len())
        .map(|j| {
            skeleton.parents[j] < 0
                || skeleton.children(j).count() != 1
                || largest[j] >= opts.merge_degrees as f64
        })
        .collect();
    let merged: Vec<String> = (0..skeleton.len())
        .filter(|&j| !keep[j])
        .map(|j| skeleton.names[j].clone())
        .collect();
    let mut dropped = Vec::new();
    loop {
        let (reduced, kept) = restrict(skeleton, &keep);
        let weights = skin(points, &reduced, k, mode);
        let mut mass = vec![0.0f64; reduced.len()];
        for (&j, &w) in weights.indices.iter().zip(&weights.weights) {
            mass[j as usize] += w as f64;
        }
        let total: f64 = mass.iter().sum();
        // The lightest leaf below the limit goes, one at a time: its weight moves to
        // its neighbours, which may lift another leaf above the limit.
        let light = (0..reduced.len())
            .filter(|&j| reduced.parents[j] >= 0 && reduced.children(j).next().is_none())
            .filter(|&j| mass[j] < opts.min_weight as f64 * total)
            .min_by(|&a, &b| mass[a].total_cmp(&mass[b]).then(a.cmp(&b)));
        match light {
            Some(j) => {
                keep[kept[j]] = false;
                dropped.push(reduced.names[j].clone());
            }
            None => {
                return Simplified {
                    skeleton: reduced,
                    kept,
                    merged,
                    dropped,
                    weights,
                }
            }
        }
    }
}

/// The joints of `skeleton` marked in `keep` (the root always is), each hung from its
/// nearest kept ancestor, breadth-first from the root as every skeleton is stored (so a
/// rig JSON round trip keeps the indices); with each one's original index.
fn restrict(skeleton: &Skeleton, keep: &[bool]) -> (Skeleton, Vec<usize>) {
    let kept_ancestor = |j: usize| {
        let mut p = skeleton.parents[j];
        while p >= 0 && !keep[p as usize] && skeleton.parents[p as usize] >= 0 {
            p = skeleton.parents[p as usize];
        }
        p
    };
    let root = (0..skeleton.len())
        .find(|&j| skeleton.parents[j] < 0)
        .expect("a skeleton has a root");
    let mut kept = vec![root];
    let mut parents = vec![-1i32];
    let mut head = 0;
    while head < kept.len() {
        let j = kept[head];
        for c in 0..skeleton.len() {
            if keep[c] && skeleton.parents[c] >= 0 && kept_ancestor(c) == j as i32 {
                kept.push(c);
                parents.push(head as i32);
            }
        }
        head += 1;
    }
    let reduced = Skeleton {
        names: kept.iter().map(|&j| skeleton.names[j].clone()).collect(),
        parents,
        positions: kept.iter().map(|&j| skeleton.positions[j]).collect(),
    };
    (reduced, kept)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Quat;

    /// root → a → b → c along x, and root → d along y.
    fn tree() -> Skeleton {
        Skeleton {
            names: ["root", "a", "b", "c", "d"].map(String::from).to_vec(),
            parents: vec![-1, 0, 1, 2, 0],
            positions: vec![
                Vec3::ZERO,
                Vec3::X * 0.25,
                Vec3::X * 0.5,
                Vec3::X * 0.75,
                Vec3::Y * 0.3,
            ],
        }
    }

    /// `degrees[j]` about z for every joint, scaled by a swing over `frames` frames.
    fn swinging(degrees: [f32; 5], frames: usize) -> Motion {
        let mut m = Motion::rest(frames, 5);
        for t in 0..frames {
            let s = (t as f32 / (frames - 1) as f32 * std::f32::consts::PI).sin();
            for (j, d) in degrees.iter().enumerate() {
                let q = Quat::from_rotation_z((d * s).to_radians());
                m.theta[4 * (t * 5 + j)..][..4].copy_from_slice(&[q.w, q.x, q.y, q.z]);
            }
        }
        m
    }

    fn along(skeleton: &Skeleton, n: usize) -> Vec<Vec3> {
        // Points along every bone, and a few near the root.
        let mut p = Vec::new();
        for (c, pa) in skeleton.bones() {
            for i in 0..n {
                let t = i as f32 / n as f32;
                p.push(skeleton.positions[pa].lerp(skeleton.positions[c], t) + Vec3::Z * 0.01);
            }
        }
        p
    }

    #[test]
    fn still_joints_merge_and_their_children_hang_from_the_parent() {
        let s = tree();
        let opts = SimplifyOptions {
            merge_degrees: 5.0,
            min_weight: 0.0,
        };
        // b barely turns (3°, under 5°): it merges, c hangs from a.
        let m = swinging([0.0, 30.0, 3.0, 20.0, 40.0], 9);
        let largest = largest_rotations(&s, &m);
        assert!((largest[2] - 3.0).abs() < 1e-3, "{largest:?}");
        let out = simplify(&s, &m, &along(&s, 20), 4, SkinningMode::Idw, &opts);
        // Breadth-first: root, its children a and d, then c (now a's child).
        assert_eq!(out.kept, vec![0, 1, 4, 3]);
        assert_eq!(out.merged, vec!["b".to_string()]);
        assert!(out.dropped.is_empty());
        assert_eq!(out.skeleton.names, ["root", "a", "d", "c"]);
        assert_eq!(out.skeleton.parents, vec![-1, 0, 0, 1]);
        assert_eq!(out.skeleton.positions[3], s.positions[3]);
        // Stored breadth-first, as a rig JSON round trip keeps it.
        let round = Skeleton::from_json(&out.skeleton.to_json(), "test").unwrap();
        assert_eq!(round, out.skeleton);
        // The kept joints keep their rotations, frame by frame.
        let moved = out.motion(&m);
        assert_eq!(moved.joints(), 4);
        for t in 0..9 {
            for (i, &j) in out.kept.iter().enumerate() {
                assert_eq!(moved.rotation(t, i), m.rotation(t, j));
            }
        }
        // The weights are the re-skinned ones.
        assert_eq!(
            out.weights,
            skin(&along(&s, 20), &out.skeleton, 4, SkinningMode::Idw)
        );
    }

    #[test]
    fn light_leaves_are_dropped_and_the_root_stays() {
        let s = tree();
        let m = swinging([0.0, 30.0, 30.0, 30.0, 30.0], 5);
        // Points only along root → c: the leaf d carries almost nothing.
        let points: Vec<Vec3> = (0..60)
            .map(|i| Vec3::new(0.75 * i as f32 / 60.0, 0.0, 0.01))
            .collect();
        let opts = SimplifyOptions {
            merge_degrees: 1.0,
            min_weight: 0.05,
        };
        let out = simplify(&s, &m, &points, 2, SkinningMode::Bone, &opts);
        assert_eq!(out.dropped, vec!["d".to_string()]);
        assert_eq!(out.skeleton.names, ["root", "a", "b", "c"]);
        // Nothing moves: the chain's inner joints a and b merge; the root and the
        // leaves c and d stay, each limb keeping a joint to pose it by.
        let still = Motion::rest(5, 5);
        let opts = SimplifyOptions {
            merge_degrees: 1.0,
            min_weight: 0.0,
        };
        let out = simplify(&s, &still, &along(&s, 20), 4, SkinningMode::Idw, &opts);
        assert_eq!(out.merged, vec!["a".to_string(), "b".to_string()]);
        assert_eq!(out.skeleton.names, ["root", "c", "d"]);
        assert_eq!(out.skeleton.parents, vec![-1, 0, 0]);
        assert_eq!(out.weights.k, 3);
    }
}
