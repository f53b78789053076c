//! A joint hierarchy and its forward kinematics.
//!
//! Joints carry no rest orientation: in the rest pose every joint frame is aligned with
//! the world, so a joint's local rotation is a rotation about its pivot, expressed in its
//! parent's frame. That is the glTF convention with identity bind rotations.

use glam::{Affine3A, Quat, Vec3};

/// Names, parents (parents before children) and rest pivots of the joints, plus where
/// each joint's bone ends (the point the flesh around it reaches), for skinning.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Skeleton {
    pub names: Vec<String>,
    pub parents: Vec<Option<usize>>,
    pub rest: Vec<Vec3>,
    pub tips: Vec<Vec3>,
}

/// Per-joint local rotations and a translation of the whole body.
#[derive(Clone, Debug, PartialEq)]
pub struct Pose {
    pub rotations: Vec<Quat>,
    pub root_offset: Vec3,
}

impl Skeleton {
    /// Adds a joint and returns its index.
    pub fn add(&mut self, name: &str, parent: Option<usize>, rest: Vec3, tip: Vec3) -> usize {
        if let Some(p) = parent {
            assert!(p < self.names.len(), "parent of {name} must come first");
        }
        self.names.push(name.to_string());
        self.parents.push(parent);
        self.rest.push(rest);
        self.tips.push(tip);
        self.names.len() - 1
    }

    pub fn len(&self) -> usize {
        self.names.len()
    }

    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }

    /// Index of the joint called `name`.
    pub fn index(&self, name: &str) -> usize {
        self.names
            .iter()
            .position(|n| n == name)
            .unwrap_or_else(|| panic!("no joint {name}"))
    }

    pub fn children(&self, j: usize) -> impl Iterator<Item = usize> + '_ {
        (0..self.len()).filter(move |&c| self.parents[c] == Some(j))
    }

    /// The rest pose: no rotation, no offset.
    pub fn rest_pose(&self) -> Pose {
        Pose {
            rotations: vec![Quat::IDENTITY; self.len()],
            root_offset: Vec3::ZERO,
        }
    }

    /// Skinning transforms: `S_j` maps a rest-pose point rigidly attached to joint `j` to
    /// its posed world position. `S_j = S_parent · T(rest_j) · R_j · T(−rest_j)`, and a
    /// root also gets the body offset.
    pub fn skinning(&self, pose: &Pose) -> Vec<Affine3A> {
        assert_eq!(
            pose.rotations.len(),
            self.len(),
            "pose has the wrong joint count"
        );
        let mut s: Vec<Affine3A> = Vec::with_capacity(self.len());
        for j in 0..self.len() {
            let local = Affine3A::from_translation(self.rest[j])
                * Affine3A::from_quat(pose.rotations[j])
                * Affine3A::from_translation(-self.rest[j]);
            let parent = match self.parents[j] {
                Some(p) => s[p],
                None => Affine3A::from_translation(pose.root_offset),
            };
            s.push(parent * local);
        }
        s
    }

    /// World positions of the joint pivots in `pose`.
    pub fn joint_positions(&self, skinning: &[Affine3A]) -> Vec<Vec3> {
        (0..self.len())
            .map(|j| skinning[j].transform_point3(self.rest[j]))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arm() -> Skeleton {
        let mut s = Skeleton::default();
        let a = s.add("shoulder", None, Vec3::ZERO, Vec3::X);
        s.add("elbow", Some(a), Vec3::X, 2.0 * Vec3::X);
        s
    }

    #[test]
    fn rotations_compose_down_the_chain() {
        let s = arm();
        let quarter = Quat::from_rotation_z(std::f32::consts::FRAC_PI_2);
        let pose = Pose {
            rotations: vec![quarter, quarter],
            root_offset: Vec3::new(0.0, 0.0, 1.0),
        };
        let sk = s.skinning(&pose);
        let joints = s.joint_positions(&sk);
        // The shoulder turns the arm to +Y; the elbow turns the forearm on to −X.
        assert!((joints[0] - Vec3::new(0.0, 0.0, 1.0)).length() < 1e-6);
        assert!((joints[1] - Vec3::new(0.0, 1.0, 1.0)).length() < 1e-6);
        let hand = sk[1].transform_point3(2.0 * Vec3::X);
        assert!((hand - Vec3::new(-1.0, 1.0, 1.0)).length() < 1e-6);
    }

    #[test]
    fn rest_pose_is_the_identity() {
        let s = arm();
        for m in s.skinning(&s.rest_pose()) {
            assert!(m.abs_diff_eq(Affine3A::IDENTITY, 1e-7));
        }
    }
}
