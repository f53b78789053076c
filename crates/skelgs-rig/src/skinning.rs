//! Skinning weights (paper §3.2): each Gaussian is moved by its K nearest joints with
//! inverse-distance weights. The distance is to the joint (the paper), to the bone from
//! the joint to its parent, or to the limb the joint's rotation turns: the bones from it
//! to its children.

use glam::Vec3;
use serde::{Deserialize, Serialize};

use crate::skeleton::Skeleton;

/// How the distance to a joint is measured.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum SkinningMode {
    /// Distance to the joint position (the paper).
    Idw,
    /// Distance to the segment from the joint to its parent (the root: to its position).
    Bone,
    /// Distance to the nearest segment from the joint to a child (a leaf: to its
    /// position). A joint's rotation turns what lies beyond it about it, so the middle of
    /// an upper arm follows the shoulder, not (as by `idw`) the shoulder and elbow alike.
    Limb,
}

/// Per point, `k` joint indices and weights (non-negative, summing to 1), `[N, K]`.
#[derive(Clone, Debug, PartialEq)]
pub struct SkinWeights {
    pub k: usize,
    pub indices: Vec<u32>,
    pub weights: Vec<f32>,
}

fn segment_distance(p: Vec3, a: Vec3, b: Vec3) -> f32 {
    let ab = b - a;
    let t = ((p - a).dot(ab) / ab.length_squared().max(1e-12)).clamp(0.0, 1.0);
    (p - (a + t * ab)).length()
}

/// What joint `j`'s rotation turns, as segments: the bones from it to its children; for
/// a leaf, the ray beyond it along its bone (longer than the skeleton), so what lies past
/// the last joint of a chain follows that joint; a lone root, its position.
fn limb(skeleton: &Skeleton, j: usize) -> Vec<(Vec3, Vec3)> {
    let q = skeleton.positions[j];
    let bones: Vec<(Vec3, Vec3)> = skeleton
        .children(j)
        .map(|c| (q, skeleton.positions[c]))
        .collect();
    if !bones.is_empty() {
        return bones;
    }
    let parent = skeleton.parents[j];
    let along = if parent >= 0 {
        (q - skeleton.positions[parent as usize]).normalize_or_zero()
    } else {
        Vec3::ZERO
    };
    let (lo, hi) = skeleton.bounds();
    vec![(q, q + along * 2.0 * (hi - lo).length())]
}

/// Weights for `points`: the `k` nearest joints (fewer if the skeleton is smaller), with
/// `w_j ∝ 1 / (d_j + 1e-6)`.
pub fn skin(points: &[Vec3], skeleton: &Skeleton, k: usize, mode: SkinningMode) -> SkinWeights {
    let k = k.clamp(1, skeleton.len().max(1));
    let limbs: Vec<Vec<(Vec3, Vec3)>> = match mode {
        SkinningMode::Limb => (0..skeleton.len()).map(|j| limb(skeleton, j)).collect(),
        _ => Vec::new(),
    };
    let mut indices = Vec::with_capacity(points.len() * k);
    let mut weights = Vec::with_capacity(points.len() * k);
    let mut d: Vec<(f32, u32)> = Vec::with_capacity(skeleton.len());
    for &p in points {
        d.clear();
        for j in 0..skeleton.len() {
            let q = skeleton.positions[j];
            let dist = match (mode, skeleton.parents[j]) {
                (SkinningMode::Bone, parent) if parent >= 0 => {
                    segment_distance(p, q, skeleton.positions[parent as usize])
                }
                (SkinningMode::Limb, _) => limbs[j]
                    .iter()
                    .map(|&(a, b)| segment_distance(p, a, b))
                    .fold(f32::INFINITY, f32::min),
                _ => (p - q).length(),
            };
            d.push((dist, j as u32));
        }
        d.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let inv: Vec<f32> = d[..k].iter().map(|(dist, _)| 1.0 / (dist + 1e-6)).collect();
        let total: f32 = inv.iter().sum();
        for (w, (_, j)) in inv.iter().zip(&d[..k]) {
            indices.push(*j);
            weights.push(w / total);
        }
    }
    SkinWeights {
        k,
        indices,
        weights,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chain() -> Skeleton {
        Skeleton {
            names: (0..5).map(|i| format!("j{i}")).collect(),
            parents: vec![-1, 0, 1, 2, 3],
            positions: (0..5)
                .map(|i| Vec3::new(0.2 * i as f32, 0.0, 0.0))
                .collect(),
        }
    }

    #[test]
    fn weights_are_a_partition_of_unity_over_the_k_nearest() {
        let s = chain();
        let points: Vec<Vec3> = (0..50)
            .map(|i| Vec3::new(0.017 * i as f32 - 0.05, 0.03 * (i % 3) as f32, 0.0))
            .collect();
        for mode in [SkinningMode::Idw, SkinningMode::Bone, SkinningMode::Limb] {
            let w = skin(&points, &s, 4, mode);
            assert_eq!(w.k, 4);
            for (i, p) in points.iter().enumerate() {
                let row = &w.weights[4 * i..4 * i + 4];
                assert!(row.iter().all(|&x| x >= 0.0));
                assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
                if mode == SkinningMode::Idw {
                    // The chosen joints are the four nearest.
                    let mut all: Vec<(f32, u32)> = (0..5)
                        .map(|j| ((*p - s.positions[j]).length(), j as u32))
                        .collect();
                    all.sort_by(|a, b| a.0.total_cmp(&b.0));
                    let mut chosen = w.indices[4 * i..4 * i + 4].to_vec();
                    let mut nearest: Vec<u32> = all[..4].iter().map(|x| x.1).collect();
                    chosen.sort();
                    nearest.sort();
                    assert_eq!(chosen, nearest);
                    // Nearer joints weigh more.
                    assert!(row.windows(2).all(|x| x[0] >= x[1]));
                }
            }
        }
        // By limb distance the middle of a bone follows the joint it hangs from (its
        // rotation turns the bone), and the leaf takes what lies beyond it.
        let mid = [Vec3::new(0.33, 0.05, 0.0)];
        let w = skin(&mid, &s, 1, SkinningMode::Limb);
        assert_eq!(w.indices, vec![1]);
        let w = skin(&mid, &s, 1, SkinningMode::Bone);
        assert_eq!(w.indices, vec![2]);
        let beyond = [Vec3::new(0.95, 0.0, 0.0)];
        assert_eq!(skin(&beyond, &s, 1, SkinningMode::Limb).indices, vec![4]);
        // The next nearest is joint 2, whose bone starts at x = 0.4: √(0.07² + 0.05²)
        // away (joint 0's ends at 0.2, √(0.13² + 0.05²)).
        let w = skin(&mid, &s, 2, SkinningMode::Limb);
        assert_eq!(w.indices, vec![1, 2]);
        let d2 = (0.07f32 * 0.07 + 0.05 * 0.05).sqrt();
        let expected = (1.0 / 0.05) / (1.0 / 0.05 + 1.0 / d2);
        assert!((w.weights[0] - expected).abs() < 1e-4, "{:?}", w.weights);
        // K larger than the skeleton is clamped.
        assert_eq!(skin(&points, &s, 9, SkinningMode::Idw).k, 5);
    }
}
