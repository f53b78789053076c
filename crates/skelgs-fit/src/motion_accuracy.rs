//! How well a fitted skeleton follows the true motion of a dataset whose motion is known
//! (`ground_truth.json`): the asset's joints are paired with the true joints at the
//! canonical frame (by name for an imported rig, otherwise by a one-to-one assignment on
//! distance), then each pair's distance is measured at every frame, in object radii.

use glam::Vec3;
use pathfinding::prelude::{kuhn_munkres_min, Matrix};
use serde::{Deserialize, Serialize};
use skelgs_core::dataset::Dataset;
use skelgs_core::ground_truth::{GroundTruth, GROUND_TRUTH};

use crate::asset::{Animator, Asset};
use crate::FitError;

/// Pairs farther apart than this at the canonical frame (in object radii) are not a
/// match: the two joints stand for different parts of the body.
pub const MATCH_DISTANCE: f64 = 0.25;

/// One paired joint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JointPair {
    pub joint: String,
    pub true_joint: String,
    /// Distance at the canonical frame, then the mean and the largest over the frames,
    /// in object radii.
    pub canonical_error: f64,
    pub mean_error: f64,
    pub max_error: f64,
}

/// The paired joints' distances at one frame, in object radii.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameError {
    pub frame: usize,
    pub mean: f64,
    pub max: f64,
}

/// Motion accuracy of an asset against the ground truth (the `motion` of `skelgs eval`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MotionAccuracy {
    /// `"name"` (every joint of the asset has a true joint of its name) or `"distance"`.
    pub matched_by: String,
    pub joints: usize,
    pub true_joints: usize,
    pub matched: usize,
    /// Asset joints and true joints left without a partner.
    pub unmatched_joints: usize,
    pub unmatched_true_joints: usize,
    /// The unit of the errors, in world units: the 99th percentile of the canonical
    /// Gaussians' distances from their centroid.
    pub object_radius: f64,
    /// Mean and largest distance of the pairs over every frame and pair (NaN, written
    /// as null, when nothing matched).
    pub mean_error: f64,
    pub max_error: f64,
    pub frames: Vec<FrameError>,
    pub pairs: Vec<JointPair>,
}

/// The motion accuracy of `asset` (evaluated through its `animator`) against the ground
/// truth of `dataset` over `frames`: None when the dataset has no `ground_truth.json` or
/// the asset no skeletal motion (a skeleton that never moves says nothing of motion).
pub fn of_asset(
    asset: &Asset,
    animator: &Animator,
    dataset: &Dataset,
    frames: &[usize],
) -> Result<Option<MotionAccuracy>, FitError> {
    if animator.motion.is_none() {
        return Ok(None);
    }
    let (Some(truth), Some(skeleton)) = (dataset.ground_truth()?, asset.skeleton()?) else {
        return Ok(None);
    };
    measure(
        &skeleton.names,
        |t| animator.joints_at(&skeleton, t),
        frames,
        asset.manifest.canonical_frame,
        &truth,
        object_radius(&asset.canonical.means),
    )
    .map(Some)
    .map_err(|message| FitError::Asset {
        path: dataset.dir.join(GROUND_TRUTH),
        message,
    })
}

/// One paired joint's distance from where it stands at the canonical frame, fitted and
/// true, per frame (object radii): how far and when the joint moves, which a picture
/// shows at a glance.
#[derive(Clone, Debug, PartialEq)]
pub struct Track {
    pub joint: String,
    pub true_joint: String,
    pub fitted: Vec<(usize, f64)>,
    pub truth: Vec<(usize, f64)>,
}

impl Track {
    /// The range of the true track: how much the joint moves.
    pub fn true_range(&self) -> f64 {
        let (lo, hi) = self
            .truth
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
        (hi - lo).max(0.0)
    }
}

/// The tracks of the pairs of `accuracy` (as [`of_asset`] measured them) over `frames`.
pub fn tracks(
    asset: &Asset,
    animator: &Animator,
    dataset: &Dataset,
    frames: &[usize],
    accuracy: &MotionAccuracy,
) -> Result<Vec<Track>, FitError> {
    let bad = |message: String| FitError::Asset {
        path: dataset.dir.join(GROUND_TRUTH),
        message,
    };
    let (Some(truth), Some(skeleton)) = (dataset.ground_truth()?, asset.skeleton()?) else {
        return Err(bad("no ground truth or no skeleton to track".into()));
    };
    let canonical = asset.manifest.canonical_frame;
    let ours: Vec<Vec<Vec3>> = frames
        .iter()
        .map(|&t| animator.joints_at(&skeleton, t))
        .collect();
    let ours_canonical = animator.joints_at(&skeleton, canonical);
    let true_at = |t: usize| -> Result<Vec<Vec3>, FitError> {
        truth
            .positions
            .get(t)
            .map(|p| p.iter().map(|&q| Vec3::from(q)).collect())
            .ok_or_else(|| bad(format!("the ground truth has no frame {t}")))
    };
    let theirs: Vec<Vec<Vec3>> = frames
        .iter()
        .map(|&t| true_at(t))
        .collect::<Result<_, _>>()?;
    let theirs_canonical = true_at(canonical)?;
    let r = accuracy.object_radius;
    accuracy
        .pairs
        .iter()
        .map(|pair| {
            let i = skeleton.names.iter().position(|n| *n == pair.joint);
            let j = truth
                .joints
                .names
                .iter()
                .position(|n| *n == pair.true_joint);
            let (Some(i), Some(j)) = (i, j) else {
                return Err(bad(format!(
                    "the pair {} / {} is not in the skeletons",
                    pair.joint, pair.true_joint
                )));
            };
            let along = |positions: &[Vec<Vec3>], k: usize, start: Vec3| -> Vec<(usize, f64)> {
                frames
                    .iter()
                    .zip(positions)
                    .map(|(&t, p)| (t, (p[k] - start).length() as f64 / r))
                    .collect()
            };
            Ok(Track {
                joint: pair.joint.clone(),
                true_joint: pair.true_joint.clone(),
                fitted: along(&ours, i, ours_canonical[i]),
                truth: along(&theirs, j, theirs_canonical[j]),
            })
        })
        .collect()
}

/// The object's size: the 99th percentile of the distances of `means` (`[N, 3]`) from
/// their centroid, so that a few stray Gaussians do not set it.
pub fn object_radius(means: &[f32]) -> f64 {
    let n = means.len() / 3;
    if n == 0 {
        return f64::NAN;
    }
    let point = |i: usize| Vec3::from_slice(&means[3 * i..3 * i + 3]).as_dvec3();
    let centroid = (0..n).map(point).sum::<glam::DVec3>() / n as f64;
    let mut d: Vec<f64> = (0..n).map(|i| (point(i) - centroid).length()).collect();
    d.sort_by(f64::total_cmp);
    d[((n - 1) as f64 * 0.99).round() as usize]
}

/// Measures the joints `names` whose world positions at a frame are `joints_at(frame)`,
/// over `frames`, against `truth`; pairs are made at `canonical`. Errors name the
/// problem (a frame the truth lacks, a joint count that changes).
pub fn measure(
    names: &[String],
    joints_at: impl Fn(usize) -> Vec<Vec3>,
    frames: &[usize],
    canonical: usize,
    truth: &GroundTruth,
    object_radius: f64,
) -> Result<MotionAccuracy, String> {
    if !(object_radius > 0.0) {
        return Err(format!("the object radius {object_radius} is not positive"));
    }
    let true_at = |frame: usize| -> Result<Vec<Vec3>, String> {
        truth
            .positions
            .get(frame)
            .map(|p| p.iter().map(|&q| Vec3::from(q)).collect())
            .ok_or_else(|| {
                format!(
                    "the ground truth has {} frames, not frame {frame}",
                    truth.positions.len()
                )
            })
    };
    let ours_at = |frame: usize| -> Result<Vec<Vec3>, String> {
        let p = joints_at(frame);
        if p.len() != names.len() {
            return Err(format!(
                "{} joint positions at frame {frame} for {} joints",
                p.len(),
                names.len()
            ));
        }
        Ok(p)
    };
    let (ours, theirs) = (ours_at(canonical)?, true_at(canonical)?);
    let distance = |a: Vec3, b: Vec3| (a - b).length() as f64 / object_radius;
    let by_name = !names.is_empty()
        && names
            .iter()
            .all(|n| truth.joints.names.iter().any(|t| t == n));
    let pairs: Vec<(usize, usize)> = if by_name {
        names
            .iter()
            .enumerate()
            .map(|(i, n)| (i, truth.joints.names.iter().position(|t| t == n).unwrap()))
            .collect()
    } else {
        assign(&ours, &theirs, distance)
            .into_iter()
            .filter(|&(i, j)| distance(ours[i], theirs[j]) <= MATCH_DISTANCE)
            .collect()
    };
    let mut per_pair = vec![(0.0f64, 0.0f64); pairs.len()];
    let mut frame_errors = Vec::with_capacity(frames.len());
    for &frame in frames {
        let (ours, theirs) = (ours_at(frame)?, true_at(frame)?);
        let (mut sum, mut max) = (0.0, 0.0f64);
        for (acc, &(i, j)) in per_pair.iter_mut().zip(&pairs) {
            let d = distance(ours[i], theirs[j]);
            acc.0 += d;
            acc.1 = acc.1.max(d);
            sum += d;
            max = max.max(d);
        }
        let mean = sum / pairs.len() as f64;
        frame_errors.push(FrameError {
            frame,
            mean,
            max: if pairs.is_empty() { f64::NAN } else { max },
        });
    }
    let count = (pairs.len() * frames.len()) as f64;
    let total: f64 = per_pair.iter().map(|p| p.0).sum();
    Ok(MotionAccuracy {
        matched_by: if by_name { "name" } else { "distance" }.into(),
        joints: names.len(),
        true_joints: truth.joints.names.len(),
        matched: pairs.len(),
        unmatched_joints: names.len() - pairs.len(),
        unmatched_true_joints: truth.joints.names.len() - pairs.len(),
        object_radius,
        mean_error: total / count,
        max_error: if count > 0.0 {
            per_pair.iter().map(|p| p.1).fold(0.0, f64::max)
        } else {
            f64::NAN
        },
        frames: frame_errors,
        pairs: pairs
            .iter()
            .zip(&per_pair)
            .map(|(&(i, j), &(sum, max))| JointPair {
                joint: names[i].clone(),
                true_joint: truth.joints.names[j].clone(),
                canonical_error: distance(ours[i], theirs[j]),
                mean_error: sum / frames.len() as f64,
                max_error: max,
            })
            .collect(),
    })
}

/// The one-to-one pairing of `a` with `b` of least total distance (Hungarian method;
/// `min(|a|, |b|)` pairs), as `(index in a, index in b)` sorted by `a`.
fn assign(a: &[Vec3], b: &[Vec3], distance: impl Fn(Vec3, Vec3) -> f64) -> Vec<(usize, usize)> {
    if a.is_empty() || b.is_empty() {
        return Vec::new();
    }
    // The solver wants integer weights and no more rows than columns: distances in
    // millionths of the object radius, and the smaller set as the rows.
    let (rows, cols, flipped) = if a.len() <= b.len() {
        (a, b, false)
    } else {
        (b, a, true)
    };
    let weights = Matrix::from_fn(rows.len(), cols.len(), |(r, c)| {
        (distance(rows[r], cols[c]) * 1e6).round() as i64
    });
    let (_, columns) = kuhn_munkres_min(&weights);
    let mut pairs: Vec<(usize, usize)> = columns
        .into_iter()
        .enumerate()
        .map(|(r, c)| if flipped { (c, r) } else { (r, c) })
        .collect();
    pairs.sort_unstable();
    pairs
}

#[cfg(test)]
mod tests {
    use super::*;

    fn truth(positions: Vec<Vec<[f32; 3]>>, names: &[&str]) -> GroundTruth {
        GroundTruth {
            format: skelgs_core::ground_truth::GROUND_TRUTH_FORMAT.into(),
            frames: positions.len(),
            joints: skelgs_core::ground_truth::GroundTruthJoints {
                names: names.iter().map(|s| s.to_string()).collect(),
                parents: (0..names.len() as i32).map(|i| i - 1).collect(),
                rest_positions: positions[0].clone(),
            },
            positions,
            extra: Default::default(),
        }
    }

    /// Three true joints moving over four frames; the asset has them shuffled, one
    /// off by 0.1 along x at every frame, a fourth joint far from everything, and other
    /// names: pairs by distance, the stray joint unmatched, errors exact.
    #[test]
    fn pairs_by_distance_and_measures_per_frame() {
        let base = [[0.0f32, 0.0, 0.0], [0.0, 0.3, 0.0], [0.2, 0.5, 0.0]];
        let positions: Vec<Vec<[f32; 3]>> = (0..4)
            .map(|t| {
                base.iter()
                    .map(|p| [p[0] + 0.05 * t as f32, p[1], p[2] - 0.02 * t as f32])
                    .collect()
            })
            .collect();
        let gt = truth(positions.clone(), &["hip", "spine", "head"]);
        let names: Vec<String> = ["j0", "j1", "j2", "j3"].map(String::from).to_vec();
        let joints_at = |t: usize| {
            let p = |i: usize| Vec3::from(positions[t][i]);
            vec![
                p(2),
                p(0) + Vec3::new(0.1, 0.0, 0.0),
                Vec3::new(5.0, 5.0, 5.0),
                p(1),
            ]
        };
        let m = measure(&names, joints_at, &[0, 1, 2, 3], 0, &gt, 0.5).unwrap();
        assert_eq!(m.matched_by, "distance");
        assert_eq!(
            (m.matched, m.unmatched_joints, m.unmatched_true_joints),
            (3, 1, 0)
        );
        let pairs: Vec<(&str, &str)> = m
            .pairs
            .iter()
            .map(|p| (p.joint.as_str(), p.true_joint.as_str()))
            .collect();
        assert_eq!(pairs, [("j0", "head"), ("j1", "hip"), ("j3", "spine")]);
        // 0.1 / 0.5 = 0.2 radii for one pair of three, at every frame.
        for f in &m.frames {
            assert!(
                (f.mean - 0.2 / 3.0).abs() < 1e-6 && (f.max - 0.2).abs() < 1e-6,
                "{f:?}"
            );
        }
        assert!((m.mean_error - 0.2 / 3.0).abs() < 1e-6 && (m.max_error - 0.2).abs() < 1e-6);
        assert!((m.pairs[1].canonical_error - 0.2).abs() < 1e-6);
    }

    /// An imported rig keeps the true names: pairs by name even where another true
    /// joint is nearer; a pair beyond MATCH_DISTANCE is dropped only when pairing by
    /// distance.
    #[test]
    fn pairs_an_imported_rig_by_name() {
        let positions = vec![vec![[0.0f32, 0.0, 0.0], [0.0, 1.0, 0.0]]; 2];
        let gt = truth(positions, &["a", "b"]);
        let names = vec!["b".to_string(), "a".to_string()];
        let joints_at = |_| vec![Vec3::new(0.0, 0.9, 0.0), Vec3::new(0.0, 0.8, 0.0)];
        let m = measure(&names, joints_at, &[0, 1], 0, &gt, 1.0).unwrap();
        assert_eq!(m.matched_by, "name");
        assert_eq!(m.matched, 2);
        assert!((m.pairs[0].mean_error - 0.1).abs() < 1e-6);
        assert!((m.pairs[1].mean_error - 0.8).abs() < 1e-6);
        let renamed = vec!["x".to_string(), "y".to_string()];
        let m = measure(&renamed, joints_at, &[0, 1], 0, &gt, 1.0).unwrap();
        assert_eq!((m.matched_by.as_str(), m.matched), ("distance", 1));
        assert_eq!(m.pairs[0].true_joint, "b");
    }

    #[test]
    fn bad_inputs_are_named() {
        let gt = truth(vec![vec![[0.0f32; 3]]], &["a"]);
        let names = vec!["a".to_string()];
        let err = measure(&names, |_| vec![Vec3::ZERO], &[0, 3], 0, &gt, 1.0).unwrap_err();
        assert!(err.contains("not frame 3"), "{err}");
        let err = measure(&names, |_| vec![], &[0], 0, &gt, 1.0).unwrap_err();
        assert!(err.contains("0 joint positions"), "{err}");
        let err = measure(&names, |_| vec![Vec3::ZERO], &[0], 0, &gt, 0.0).unwrap_err();
        assert!(err.contains("radius"), "{err}");
    }

    #[test]
    fn object_radius_ignores_a_few_strays() {
        let mut means = Vec::new();
        for i in 0..1000 {
            let a = i as f32 * 0.1;
            means.extend_from_slice(&[a.cos(), a.sin(), 0.0]);
        }
        means.extend_from_slice(&[100.0, 0.0, 0.0]);
        let r = object_radius(&means);
        assert!((r - 1.0).abs() < 0.2, "{r}");
    }
}
