//! A skeletal motion (per-frame joint rotations and a root translation) and its edits
//! (paper §3.4 "Generated Motion Editing"): setting a joint's rotation at key frames with
//! a smooth falloff into the neighbouring frames, root translation edits, and retiming.
//!
//! Edits act on a *baked* motion: the rotations the skinning actually uses (the window
//! mean of the fitted poses, normalised) stored with no smoothing window, so an edited
//! key frame shows exactly the rotation asked for.

use glam::{DQuat, DVec3, Quat, Vec3};
use skelgs_core::Gaussians;

use crate::kinematics::{self, FrameKinematics};
use crate::limits::{MAX_ANGLE_DEGREES, MAX_COORDINATE, MAX_FRAMES, MAX_FRAME_JOINTS};
use crate::skeleton::Skeleton;
use crate::skinning::SkinWeights;
use crate::RigError;

/// A skeletal motion: raw poses and root translations of every frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Motion {
    pub frames: usize,
    /// `[T, B, 4]` raw joint rotations (w, x, y, z).
    pub theta: Vec<f32>,
    /// `[T, 3]`.
    pub root: Vec<f32>,
    /// Half-width of the smoothing window.
    pub window: usize,
}

/// Forward kinematics of `frame` from poses stored as f32 (`[T, B, 4]`, `[T, 3]`).
pub fn frame_kinematics(
    skeleton: &Skeleton,
    theta: &[f32],
    root: &[f32],
    frames: usize,
    frame: usize,
    window: usize,
) -> FrameKinematics {
    let t64: Vec<f64> = theta.iter().map(|&v| v as f64).collect();
    let r64: Vec<f64> = root.iter().map(|&v| v as f64).collect();
    kinematics::forward(skeleton, &t64, &r64, frames, frame, window)
}

fn to_quat(q: &[f32]) -> Quat {
    Quat::from_xyzw(q[1], q[2], q[3], q[0]).normalize()
}

fn store(q: Quat, out: &mut [f32]) {
    out.copy_from_slice(&[q.w, q.x, q.y, q.z]);
}

/// Weight of an edit `d` frames from the nearest key with falloff half-width `w`:
/// 1 at the key, 0 from `w + 1` frames on, a raised cosine between (smooth at both ends).
pub fn falloff(d: usize, w: usize) -> f32 {
    if d > w {
        0.0
    } else {
        // `w + 1` in f32 (the same value below 2²⁴): as usize it overflows at usize::MAX.
        0.5 * (1.0 + (std::f32::consts::PI * d as f32 / (w as f32 + 1.0)).cos())
    }
}

impl Motion {
    /// The identity motion (rest pose) over `frames` frames.
    pub fn rest(frames: usize, joints: usize) -> Motion {
        let (theta, root) = kinematics::identity_poses(frames, joints);
        Motion {
            frames,
            theta: theta.iter().map(|&v| v as f32).collect(),
            root: root.iter().map(|&v| v as f32).collect(),
            window: 0,
        }
    }

    pub fn joints(&self) -> usize {
        self.theta.len() / 4 / self.frames.max(1)
    }

    /// Forward kinematics at `frame` (clamped to the clip).
    pub fn kinematics(&self, skeleton: &Skeleton, frame: usize) -> FrameKinematics {
        frame_kinematics(
            skeleton,
            &self.theta,
            &self.root,
            self.frames,
            frame.min(self.frames - 1),
            self.window,
        )
    }

    /// The canonical Gaussians deformed to `frame`.
    pub fn posed(
        &self,
        canonical: &Gaussians,
        skeleton: &Skeleton,
        skin: &SkinWeights,
        frame: usize,
    ) -> Gaussians {
        let k = self.kinematics(skeleton, frame);
        let mut g = canonical.clone();
        kinematics::deform(
            &k,
            &canonical.means,
            &canonical.quats,
            skin,
            &mut g.means,
            &mut g.quats,
        );
        g
    }

    /// The same motion with the smoothing window folded into the rotations: unit
    /// quaternions, window 0. Posing is unchanged.
    pub fn baked(&self, skeleton: &Skeleton) -> Motion {
        if self.window == 0 {
            let mut m = self.clone();
            for q in m.theta.chunks_exact_mut(4) {
                let n = to_quat(q);
                store(n, q);
            }
            return m;
        }
        let b = self.joints();
        let mut theta = vec![0.0f32; self.theta.len()];
        for t in 0..self.frames {
            let k = self.kinematics(skeleton, t);
            for j in 0..b {
                let q = k.local[j];
                theta[4 * (t * b + j)..4 * (t * b + j) + 4]
                    .copy_from_slice(&[q.w as f32, q.x as f32, q.y as f32, q.z as f32]);
            }
        }
        Motion {
            frames: self.frames,
            theta,
            root: self.root.clone(),
            window: 0,
        }
    }

    /// Joint `joint`'s local rotation at `frame` (of a baked motion: what FK uses).
    pub fn rotation(&self, frame: usize, joint: usize) -> Quat {
        let b = self.joints();
        to_quat(&self.theta[4 * (frame * b + joint)..4 * (frame * b + joint) + 4])
    }

    pub fn root_translation(&self, frame: usize) -> Vec3 {
        Vec3::from_slice(&self.root[3 * frame..3 * frame + 3])
    }

    fn check_edit(&self, keys: &std::ops::RangeInclusive<usize>) -> Result<(), RigError> {
        let bad = |message: String| {
            Err(RigError::Invalid {
                origin: "motion edit".into(),
                message,
            })
        };
        if self.window != 0 {
            return bad("edits need a baked motion (window 0)".into());
        }
        if self.frames == 0 {
            return bad("the motion has no frames".into());
        }
        if keys.start() > keys.end() || *keys.end() >= self.frames {
            return bad(format!(
                "frames {}..={} are not inside the clip's 0..={}",
                keys.start(),
                keys.end(),
                self.frames - 1
            ));
        }
        Ok(())
    }

    /// Sets joint `joint`'s local rotation to `rotation` at every key frame in `keys`,
    /// and blends the change into the `window` frames on each side with [`falloff`]: a
    /// frame there turns by `slerp(1, Δ, falloff)`, `Δ` being the change at the nearest
    /// key. Children follow through the kinematic chain.
    pub fn set_rotation(
        &mut self,
        joint: usize,
        keys: std::ops::RangeInclusive<usize>,
        rotation: Quat,
        window: usize,
    ) -> Result<(), RigError> {
        self.check_edit(&keys)?;
        if !rotation.is_finite() || rotation.length() < 1e-6 {
            return Err(RigError::Invalid {
                origin: "motion edit".into(),
                message: format!("rotation {rotation} is not a rotation (expected a finite, non-zero quaternion)"),
            });
        }
        let b = self.joints();
        if joint >= b {
            return Err(RigError::Invalid {
                origin: "motion edit".into(),
                message: format!("joint {joint} is not one of the {b} joints"),
            });
        }
        let rotation = rotation.normalize();
        let (first, last) = (*keys.start(), *keys.end());
        let delta_first = rotation * self.rotation(first, joint).inverse();
        let delta_last = rotation * self.rotation(last, joint).inverse();
        let at = |t: usize| 4 * (t * b + joint)..4 * (t * b + joint) + 4;
        for t in first.saturating_sub(window)
            ..last
                .saturating_add(window)
                .saturating_add(1)
                .min(self.frames)
        {
            let q = if keys.contains(&t) {
                rotation
            } else {
                let (delta, d) = if t < first {
                    (delta_first, first - t)
                } else {
                    (delta_last, t - last)
                };
                Quat::IDENTITY.slerp(delta, falloff(d, window)) * self.rotation(t, joint)
            };
            store(q.normalize(), &mut self.theta[at(t)]);
        }
        Ok(())
    }

    /// Sets the root translation to `translation` at the key frames, blending the change
    /// into `window` frames on each side like [`Motion::set_rotation`].
    pub fn set_root_translation(
        &mut self,
        keys: std::ops::RangeInclusive<usize>,
        translation: Vec3,
        window: usize,
    ) -> Result<(), RigError> {
        self.check_edit(&keys)?;
        if !translation.is_finite() || translation.abs().max_element() > MAX_COORDINATE {
            return Err(RigError::Invalid {
                origin: "motion edit".into(),
                message: format!(
                    "root translation {translation} is not finite or beyond {}",
                    crate::limit!(MAX_COORDINATE)
                ),
            });
        }
        let (first, last) = (*keys.start(), *keys.end());
        let delta_first = translation - self.root_translation(first);
        let delta_last = translation - self.root_translation(last);
        for t in first.saturating_sub(window)
            ..last
                .saturating_add(window)
                .saturating_add(1)
                .min(self.frames)
        {
            let p = if keys.contains(&t) {
                translation
            } else if t < first {
                self.root_translation(t) + falloff(first - t, window) * delta_first
            } else {
                self.root_translation(t) + falloff(t - last, window) * delta_last
            };
            self.root[3 * t..3 * t + 3].copy_from_slice(&p.to_array());
        }
        Ok(())
    }

    /// [`Motion::resample`], refusing (before allocating) a result of more than
    /// `MAX_FRAMES` frames or `MAX_FRAME_JOINTS` frames × joints, an empty one, and
    /// times that are not finite.
    pub fn try_resample(&self, times: &[f32]) -> Result<Motion, RigError> {
        let bad = |message: String| {
            Err(RigError::Invalid {
                origin: "retime".into(),
                message,
            })
        };
        if self.frames == 0 || times.is_empty() {
            return bad("no frames to resample".into());
        }
        if times.len() > MAX_FRAMES || times.len().saturating_mul(self.joints()) > MAX_FRAME_JOINTS
        {
            return bad(format!(
                "{} frames of {} joints are more than {} or {}",
                times.len(),
                self.joints(),
                crate::limit!(MAX_FRAMES),
                crate::limit!(MAX_FRAME_JOINTS)
            ));
        }
        if let Some(t) = times.iter().find(|t| !t.is_finite()) {
            return bad(format!("source time {t} is not finite"));
        }
        Ok(self.resample(times))
    }

    /// The motion sampled at fractional source frames (`times`, in `0..=frames − 1`):
    /// rotations by slerp, translations linearly. Retiming builds on this. `times`
    /// should come from [`Retime::apply`] (which bounds it by `MAX_FRAMES`); see
    /// [`Motion::try_resample`] for the checked form.
    pub fn resample(&self, times: &[f32]) -> Motion {
        if self.frames == 0 {
            return self.clone();
        }
        let b = self.joints();
        let mut theta = Vec::with_capacity(times.len() * b * 4);
        let mut root = Vec::with_capacity(times.len() * 3);
        let last = (self.frames - 1) as f32;
        for &s in times {
            let s = s.clamp(0.0, last);
            let i = (s.floor() as usize).min(self.frames - 1);
            let j = (i + 1).min(self.frames - 1);
            let f = s - i as f32;
            for joint in 0..b {
                let q = self.rotation(i, joint).slerp(self.rotation(j, joint), f);
                theta.extend_from_slice(&[q.w, q.x, q.y, q.z]);
            }
            let p = self.root_translation(i).lerp(self.root_translation(j), f);
            root.extend_from_slice(&p.to_array());
        }
        Motion {
            frames: times.len(),
            theta,
            root,
            window: 0,
        }
    }
}

/// A retiming: which source frame (fractional) each new frame shows.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Retime {
    /// Keep frames `a..=b`.
    Trim(usize, usize),
    /// Play `factor` times as fast (2 = half the frames).
    Speed(f32),
    /// Play backwards.
    Reverse,
    /// Play `n` times in a row.
    Loop(usize),
}

impl Retime {
    /// The new clip's source times, given the current ones (`times[f]` = source frame of
    /// frame `f`). Composing retimes composes these maps.
    pub fn apply(self, times: &[f32]) -> Result<Vec<f32>, RigError> {
        let bad = |message: String| {
            Err(RigError::Invalid {
                origin: "retime".into(),
                message,
            })
        };
        let n = times.len();
        if n == 0 {
            return bad("the clip has no frames".into());
        }
        if let Some(t) = times.iter().find(|t| !t.is_finite()) {
            return bad(format!("source time {t} is not finite"));
        }
        let too_long = |what: String, frames: f64| {
            bad(format!(
                "{what} makes {frames} frames, more than {}",
                crate::limit!(MAX_FRAMES)
            ))
        };
        Ok(match self {
            Retime::Trim(a, b) => {
                if a > b || b >= n {
                    return bad(format!("trim {a}:{b} is not inside frames 0..={}", n - 1));
                }
                times[a..=b].to_vec()
            }
            Retime::Speed(factor) => {
                if !(factor.is_finite() && factor > 0.0) {
                    return bad(format!("speed {factor} must be positive"));
                }
                // Whole source frames only: no sample past the last one.
                let count = ((n - 1) as f64 / factor as f64 + 1e-4).floor() + 1.0;
                if count > MAX_FRAMES as f64 {
                    return too_long(format!("speed {factor} on {n} frames"), count);
                }
                let count = count as usize;
                (0..count)
                    .map(|f| {
                        let s = (f as f32 * factor).min((n - 1) as f32);
                        let (i, frac) = (s.floor() as usize, s.fract());
                        let j = (i + 1).min(n - 1);
                        times[i] + frac * (times[j] - times[i])
                    })
                    .collect()
            }
            Retime::Reverse => times.iter().rev().copied().collect(),
            Retime::Loop(k) => {
                if k == 0 {
                    return bad("loop 0 leaves no frame".into());
                }
                if n.saturating_mul(k) > MAX_FRAMES {
                    return too_long(format!("loop {k} of {n} frames"), n as f64 * k as f64);
                }
                times.repeat(k)
            }
        })
    }
}

/// Euler angles in degrees (one per axis letter of `order`, in that order), applied in
/// `order` about the parent's fixed axes: `XYZ` turns about X first, then Y, then Z, so
/// `R = Rz · Ry · Rx`, as Blender's XYZ Euler mode.
pub fn euler_degrees(order: &str, angles: Vec3) -> Result<Quat, RigError> {
    let axis = |c: char| match c {
        'X' | 'x' => Some(Vec3::X),
        'Y' | 'y' => Some(Vec3::Y),
        'Z' | 'z' => Some(Vec3::Z),
        _ => None,
    };
    let chars: Vec<char> = order.chars().collect();
    let upper: Vec<char> = chars.iter().map(|c| c.to_ascii_uppercase()).collect();
    if upper.len() == 3 && (upper[0] == upper[1] || upper[1] == upper[2] || upper[0] == upper[2]) {
        return Err(RigError::Invalid {
            origin: "euler order".into(),
            message: format!(
                "\"{order}\" repeats an axis; expected each of X, Y, Z once (e.g. XYZ)"
            ),
        });
    }
    if let Some(a) = angles
        .to_array()
        .iter()
        .find(|a| !a.is_finite() || a.abs() > MAX_ANGLE_DEGREES)
    {
        return Err(RigError::Invalid {
            origin: "euler angles".into(),
            message: format!(
                "angle {a}° is not finite or beyond {}",
                crate::limit!(MAX_ANGLE_DEGREES)
            ),
        });
    }
    let axes: Option<Vec<Vec3>> = chars.iter().map(|&c| axis(c)).collect();
    match axes {
        Some(axes) if axes.len() == 3 => {
            let a = angles.to_array();
            Ok(axes
                .iter()
                .zip(a)
                .map(|(ax, deg)| Quat::from_axis_angle(*ax, deg.to_radians()))
                .fold(Quat::IDENTITY, |acc, q| q * acc))
        }
        _ => Err(RigError::Invalid {
            origin: "euler order".into(),
            message: format!("\"{order}\" is not three of X, Y, Z (e.g. XYZ)"),
        }),
    }
}

/// Rotation of `angle_deg` about `axis` (need not be unit length).
pub fn axis_angle(axis: Vec3, angle_deg: f32) -> Result<Quat, RigError> {
    if !axis.is_finite()
        || !axis.length().is_finite()
        || axis.length() <= 1e-8
        || !angle_deg.is_finite()
        || angle_deg.abs() > MAX_ANGLE_DEGREES
    {
        return Err(RigError::Invalid {
            origin: "axis-angle".into(),
            message: format!("axis {axis} with angle {angle_deg}° is not a rotation"),
        });
    }
    Ok(Quat::from_axis_angle(
        axis.normalize(),
        angle_deg.to_radians(),
    ))
}

/// The world positions of the joints at `frame`.
pub fn joint_world_positions(motion: &Motion, skeleton: &Skeleton, frame: usize) -> Vec<DVec3> {
    kinematics::joint_positions(skeleton, &motion.kinematics(skeleton, frame))
}

/// Angle of the rotation between two rotations (radians), sign-insensitive and accurate
/// near zero (from the relative rotation's vector part, not an arc cosine).
pub fn angle_between(a: DQuat, b: DQuat) -> f64 {
    let r = a.conjugate() * b;
    2.0 * r.xyz().length().atan2(r.w.abs())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn chain() -> Skeleton {
        Skeleton {
            names: vec!["root".into(), "mid".into(), "tip".into()],
            parents: vec![-1, 0, 1],
            positions: vec![
                Vec3::ZERO,
                Vec3::new(0.0, 0.3, 0.0),
                Vec3::new(0.0, 0.6, 0.0),
            ],
        }
    }

    fn random_motion(frames: usize, window: usize) -> Motion {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(3);
        let mut m = Motion::rest(frames, 3);
        for v in m.theta.iter_mut() {
            *v += rng.random_range(-0.2..0.2);
        }
        for v in m.root.iter_mut() {
            *v = rng.random_range(-0.1..0.1);
        }
        m.window = window;
        m
    }

    fn close(a: Quat, b: Quat, tol: f64) -> bool {
        angle_between(a.as_dquat(), b.as_dquat()) < tol
    }

    #[test]
    fn baking_keeps_the_pose() {
        let s = chain();
        let m = random_motion(6, 1);
        let baked = m.baked(&s);
        assert_eq!(baked.window, 0);
        for t in 0..6 {
            let (a, b) = (
                joint_world_positions(&m, &s, t),
                joint_world_positions(&baked, &s, t),
            );
            for (p, q) in a.iter().zip(&b) {
                assert!((*p - *q).length() < 1e-6, "frame {t}");
            }
        }
    }

    #[test]
    fn the_widest_window_reaches_the_clip_s_ends_without_overflow() {
        let s = chain();
        let mut m = random_motion(6, 0).baked(&s);
        let target = euler_degrees("XYZ", Vec3::new(30.0, 0.0, 0.0)).unwrap();
        m.set_rotation(1, 4..=4, target, usize::MAX).unwrap();
        m.set_root_translation(4..=4, Vec3::X, usize::MAX).unwrap();
        assert!(m.theta.iter().chain(&m.root).all(|v| v.is_finite()));
        assert!(close(m.rotation(4, 1), target, 1e-6));
    }

    #[test]
    fn a_key_is_exact_and_the_change_decays_over_the_window() {
        let s = chain();
        let original = random_motion(12, 1).baked(&s);
        let target = euler_degrees("XYZ", Vec3::new(30.0, 0.0, 10.0)).unwrap();
        let mut m = original.clone();
        m.set_rotation(1, 5..=5, target, 3).unwrap();
        assert!(close(m.rotation(5, 1), target, 1e-6));
        // The change shrinks with the distance and vanishes beyond the window.
        let change = |t: usize| {
            angle_between(
                m.rotation(t, 1).as_dquat(),
                original.rotation(t, 1).as_dquat(),
            )
        };
        assert!(change(4) > change(3) && change(3) > change(2) && change(2) > 1e-4);
        assert!(change(6) > change(7) && change(7) > change(8) && change(8) > 1e-4);
        for t in [0, 1, 9, 10, 11] {
            assert!(change(t) < 1e-6, "frame {t} changed by {}", change(t));
        }
        // Other joints are untouched, but the child follows its parent in the world.
        for t in 0..12 {
            assert!(close(m.rotation(t, 2), original.rotation(t, 2), 1e-7));
            assert!(close(m.rotation(t, 0), original.rotation(t, 0), 1e-7));
        }
        let tip_before = joint_world_positions(&original, &s, 5)[2];
        let tip_after = joint_world_positions(&m, &s, 5)[2];
        assert!((tip_before - tip_after).length() > 0.05);
        // The identity edit (a key set to its own rotation) changes nothing.
        let mut id = original.clone();
        id.set_rotation(1, 4..=4, original.rotation(4, 1), 3)
            .unwrap();
        for t in 0..12 {
            assert!(close(id.rotation(t, 1), original.rotation(t, 1), 1e-6));
        }
    }

    #[test]
    fn range_edits_root_edits_and_errors() {
        let s = chain();
        let mut m = random_motion(10, 0).baked(&s);
        let q = axis_angle(Vec3::Z, 45.0).unwrap();
        m.set_rotation(0, 2..=6, q, 0).unwrap();
        for t in 2..=6 {
            assert!(close(m.rotation(t, 0), q, 1e-6));
        }
        m.set_root_translation(4..=4, Vec3::new(0.5, 0.0, 0.0), 2)
            .unwrap();
        assert_eq!(m.root_translation(4), Vec3::new(0.5, 0.0, 0.0));
        assert!(m.set_rotation(3, 0..=0, q, 0).is_err(), "no joint 3");
        assert!(m.set_rotation(0, 8..=12, q, 0).is_err(), "past the clip");
        let mut unbaked = random_motion(10, 1);
        assert!(unbaked.set_rotation(0, 1..=1, q, 0).is_err());
        assert!(euler_degrees("XYW", Vec3::ZERO).is_err());
        assert!(axis_angle(Vec3::ZERO, 10.0).is_err());
    }

    #[test]
    fn retimes_compose() {
        let times: Vec<f32> = (0..9).map(|f| f as f32).collect();
        assert_eq!(
            Retime::Trim(2, 4).apply(&times).unwrap(),
            vec![2.0, 3.0, 4.0]
        );
        assert_eq!(Retime::Reverse.apply(&times).unwrap()[0], 8.0);
        assert_eq!(
            Retime::Speed(2.0).apply(&times).unwrap(),
            vec![0.0, 2.0, 4.0, 6.0, 8.0]
        );
        let slow = Retime::Speed(0.5).apply(&times).unwrap();
        assert_eq!(slow.len(), 17);
        assert_eq!(slow[3], 1.5);
        assert_eq!(Retime::Loop(2).apply(&times).unwrap().len(), 18);
        assert!(Retime::Trim(5, 9).apply(&times).is_err());
        assert!(Retime::Speed(0.0).apply(&times).is_err());
        // Resampling at whole frames gives the frames back.
        let s = chain();
        let m = random_motion(9, 0).baked(&s);
        let back = m.resample(&times);
        for t in 0..9 {
            for j in 0..3 {
                assert!(close(back.rotation(t, j), m.rotation(t, j), 1e-6));
            }
        }
    }
}
