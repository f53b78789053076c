//! Motion edits as values. `skelgs edit`'s flags and the studio's edit list are both a
//! list of [`Edit`]s, applied by one function ([`apply`]), so a studio session can be
//! replayed on the command line from the arguments each edit prints ([`Edit::args`]).

use std::ops::RangeInclusive;

use glam::{Quat, Vec3};

use crate::motion::{axis_angle, euler_degrees, Motion, Retime};
use crate::skeleton::Skeleton;
use crate::RigError;

/// A joint's new local rotation, in the form it was given.
#[derive(Clone, Debug, PartialEq)]
pub enum Rotation {
    /// Euler degrees about the parent's fixed axes in `order` (see [`euler_degrees`]).
    Euler { order: String, degrees: Vec3 },
    /// An axis (any length but zero) and an angle in degrees.
    AxisAngle { axis: Vec3, degrees: f32 },
    /// A quaternion (normalised when applied).
    Quat(Quat),
}

impl Rotation {
    pub fn quat(&self) -> Result<Quat, RigError> {
        match self {
            Rotation::Euler { order, degrees } => euler_degrees(order, *degrees),
            Rotation::AxisAngle { axis, degrees } => axis_angle(*axis, *degrees),
            Rotation::Quat(q) => {
                // Scaled by its largest component first, so that a long quaternion
                // (1e20, …) does not overflow its length.
                let largest = glam::Vec4::from(*q).abs().max_element();
                if !q.is_finite() || largest < 1e-6 {
                    return Err(invalid(format!("quaternion {q} is not a rotation")));
                }
                Ok(Quat::from_vec4(glam::Vec4::from(*q) / largest).normalize())
            }
        }
    }
}

/// One edit of a motion. Frames are those of the clip as it is when the edit applies
/// (after the retimes before it).
#[derive(Clone, Debug, PartialEq)]
pub enum Edit {
    /// Set `joint`'s local rotation at `frames`, fading over `window` frames each side.
    Rotate {
        joint: usize,
        frames: RangeInclusive<usize>,
        rotation: Rotation,
        window: usize,
    },
    /// Set the root translation (offset from the rest pose) at `frames`.
    Translate {
        frames: RangeInclusive<usize>,
        offset: Vec3,
        window: usize,
    },
    /// Trim, speed up, reverse or loop the clip.
    Retime(Retime),
}

fn frames_arg(frames: &RangeInclusive<usize>) -> String {
    if frames.start() == frames.end() {
        frames.start().to_string()
    } else {
        format!("{}:{}", frames.start(), frames.end())
    }
}

fn numbers(v: &[f32]) -> String {
    v.iter()
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join(",")
}

impl Edit {
    /// The `skelgs edit` arguments that make this edit (one argument per item).
    pub fn args(&self, skeleton: &Skeleton) -> Vec<String> {
        let joint_name = |j: usize| {
            skeleton
                .names
                .get(j)
                .cloned()
                .unwrap_or_else(|| j.to_string())
        };
        let window = |w: usize| ["--window".to_string(), w.to_string()];
        match self {
            Edit::Rotate {
                joint,
                frames,
                rotation,
                window: w,
            } => {
                let target = format!("{}@{}", joint_name(*joint), frames_arg(frames));
                let mut args = match rotation {
                    Rotation::Euler { order, degrees } => vec![
                        "--rotate".into(),
                        format!("{target}={}", numbers(&degrees.to_array())),
                        "--order".into(),
                        order.clone(),
                    ],
                    Rotation::AxisAngle { axis, degrees } => vec![
                        "--rotate-axis".into(),
                        format!("{target}={},{degrees}", numbers(&axis.to_array())),
                    ],
                    Rotation::Quat(q) => vec![
                        "--rotate-quat".into(),
                        format!("{target}={}", numbers(&[q.w, q.x, q.y, q.z])),
                    ],
                };
                args.extend(window(*w));
                args
            }
            Edit::Translate {
                frames,
                offset,
                window: w,
            } => {
                let mut args = vec![
                    "--translate".into(),
                    format!("{}={}", frames_arg(frames), numbers(&offset.to_array())),
                ];
                args.extend(window(*w));
                args
            }
            Edit::Retime(r) => match r {
                Retime::Trim(a, b) => vec!["--trim".into(), format!("{a}:{b}")],
                Retime::Speed(f) => vec!["--speed".into(), f.to_string()],
                Retime::Reverse => vec!["--reverse".into()],
                Retime::Loop(n) => vec!["--loop".into(), n.to_string()],
            },
        }
    }

    /// [`Edit::args`] as one line.
    pub fn describe(&self, skeleton: &Skeleton) -> String {
        self.args(skeleton).join(" ")
    }
}

/// An edited motion, and when retimed, the source frame (fractional) each new frame shows.
pub struct Edited {
    pub motion: Motion,
    pub times: Option<Vec<f32>>,
}

/// `motion` (baked first) with `edits` applied in order. Consecutive retimes are composed
/// and resampled once, so `--trim`, `--speed` … of one `skelgs edit` resample once.
pub fn apply(skeleton: &Skeleton, motion: &Motion, edits: &[Edit]) -> Result<Edited, RigError> {
    let mut m = motion.baked(skeleton);
    // Source times of the clip as edited so far, and of the retimes not yet resampled.
    let mut times: Option<Vec<f32>> = None;
    let mut pending: Option<Vec<f32>> = None;
    for edit in edits {
        if let Edit::Retime(r) = edit {
            let base = pending
                .take()
                .unwrap_or_else(|| (0..m.frames).map(|f| f as f32).collect());
            pending = Some(r.apply(&base)?);
            continue;
        }
        if let Some(p) = pending.take() {
            m = m.try_resample(&p)?;
            times = Some(compose(times.as_deref(), &p));
        }
        match edit {
            Edit::Rotate {
                joint,
                frames,
                rotation,
                window,
            } => {
                if *joint >= skeleton.len() {
                    return Err(invalid(format!(
                        "joint {joint} is not one of the skeleton's {} joints",
                        skeleton.len()
                    )));
                }
                m.set_rotation(*joint, frames.clone(), rotation.quat()?, *window)?
            }
            Edit::Translate {
                frames,
                offset,
                window,
            } => m.set_root_translation(frames.clone(), *offset, *window)?,
            Edit::Retime(_) => unreachable!("handled above"),
        }
    }
    if let Some(p) = pending {
        m = m.try_resample(&p)?;
        times = Some(compose(times.as_deref(), &p));
    }
    Ok(Edited { motion: m, times })
}

/// The source times of `later` (times into a clip whose own source times are
/// `earlier`), interpolating `earlier` at fractional frames.
pub fn compose(earlier: Option<&[f32]>, later: &[f32]) -> Vec<f32> {
    match earlier {
        None => later.to_vec(),
        Some(before) if before.is_empty() => later.to_vec(),
        Some(before) => later
            .iter()
            .map(|&s| {
                let s = s.max(0.0);
                let i = (s.floor() as usize).min(before.len() - 1);
                let j = (i + 1).min(before.len() - 1);
                before[i] + s.fract() * (before[j] - before[i])
            })
            .collect(),
    }
}

fn invalid(message: String) -> RigError {
    RigError::Invalid {
        origin: "motion edit".into(),
        message,
    }
}

/// `K` or `A:B` → an inclusive range of frames.
pub fn parse_frames(s: &str) -> Result<RangeInclusive<usize>, RigError> {
    let num = |t: &str| {
        t.trim()
            .parse::<usize>()
            .map_err(|_| invalid(format!("\"{t}\" is not a frame number")))
    };
    Ok(match s.split_once(':') {
        Some((a, b)) => num(a)?..=num(b)?,
        None => {
            let k = num(s)?;
            k..=k
        }
    })
}

/// A joint by name, or by index.
pub fn joint_index(skeleton: &Skeleton, s: &str) -> Result<usize, RigError> {
    if let Some(j) = skeleton.names.iter().position(|n| n == s) {
        return Ok(j);
    }
    match s.parse::<usize>() {
        Ok(j) if j < skeleton.len() => Ok(j),
        _ => Err(invalid(format!(
            "no joint \"{s}\": the skeleton's joints are {} (or an index below {})",
            skeleton.names.join(", "),
            skeleton.len()
        ))),
    }
}

/// The Euler degrees, in `XYZ` order (`R = Rz · Ry · Rx`), of a rotation: the inverse of
/// `euler_degrees("XYZ", …)`, for showing a joint's rotation on sliders.
pub fn xyz_degrees(q: Quat) -> Vec3 {
    let (z, y, x) = q.normalize().to_euler(glam::EulerRot::ZYX);
    Vec3::new(x.to_degrees(), y.to_degrees(), z.to_degrees())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn skeleton() -> Skeleton {
        Skeleton {
            positions: vec![Vec3::ZERO, Vec3::Y, 2.0 * Vec3::Y],
            parents: vec![-1, 0, 1],
            names: vec!["root".into(), "arm".into(), "hand".into()],
        }
    }

    #[test]
    fn a_long_quaternion_is_normalised_and_a_zero_one_refused() {
        let q = Rotation::Quat(Quat::from_xyzw(1e20, 0.0, 0.0, 1e20))
            .quat()
            .unwrap();
        let want = Quat::from_xyzw(1.0, 0.0, 0.0, 1.0).normalize();
        assert!(q.dot(want) > 1.0 - 1e-6, "{q}");
        for bad in [
            Quat::from_xyzw(0.0, 0.0, 0.0, 0.0),
            Quat::from_xyzw(f32::NAN, 0.0, 0.0, 1.0),
        ] {
            assert!(Rotation::Quat(bad).quat().is_err(), "{bad}");
        }
    }

    #[test]
    fn xyz_degrees_inverts_euler_degrees() {
        for angles in [
            Vec3::new(10.0, -20.0, 30.0),
            Vec3::new(-170.0, 45.0, 5.0),
            Vec3::new(0.0, 0.0, 0.0),
        ] {
            let q = euler_degrees("XYZ", angles).unwrap();
            let back = euler_degrees("XYZ", xyz_degrees(q)).unwrap();
            assert!(q.dot(back).abs() > 1.0 - 1e-6, "{angles}: {q} vs {back}");
            assert!((xyz_degrees(q) - angles).abs().max_element() < 1e-3);
        }
    }

    #[test]
    fn args_name_joints_and_frames() {
        let s = skeleton();
        let e = Edit::Rotate {
            joint: 1,
            frames: 3..=5,
            rotation: Rotation::Euler {
                order: "XYZ".into(),
                degrees: Vec3::new(10.0, 0.0, -2.5),
            },
            window: 4,
        };
        assert_eq!(
            e.describe(&s),
            "--rotate arm@3:5=10,0,-2.5 --order XYZ --window 4"
        );
        assert_eq!(Edit::Retime(Retime::Trim(1, 6)).describe(&s), "--trim 1:6");
    }

    #[test]
    fn consecutive_retimes_resample_once_and_compose_with_later_ones() {
        let s = skeleton();
        let mut m = Motion::rest(10, 3);
        m.set_rotation(1, 9..=9, Quat::from_rotation_x(1.0), 9)
            .unwrap();
        let once = apply(
            &s,
            &m,
            &[
                Edit::Retime(Retime::Trim(2, 9)),
                Edit::Retime(Retime::Speed(2.0)),
            ],
        )
        .unwrap();
        assert_eq!(once.times.as_deref(), Some(&[2.0, 4.0, 6.0, 8.0][..]));
        // A pose edit between retimes: the later retime's times are of the trimmed clip.
        let split = apply(
            &s,
            &m,
            &[
                Edit::Retime(Retime::Trim(2, 9)),
                Edit::Translate {
                    frames: 0..=0,
                    offset: Vec3::X,
                    window: 0,
                },
                Edit::Retime(Retime::Speed(2.0)),
            ],
        )
        .unwrap();
        assert_eq!(split.times, once.times);
        assert_eq!(split.motion.root_translation(0), Vec3::X);
        assert_eq!(split.motion.root_translation(1), Vec3::ZERO);
    }

    #[test]
    fn a_joint_outside_the_skeleton_is_refused() {
        let err = apply(
            &skeleton(),
            &Motion::rest(4, 3),
            &[Edit::Rotate {
                joint: 3,
                frames: 0..=0,
                rotation: Rotation::Quat(Quat::IDENTITY),
                window: 0,
            }],
        )
        .err()
        .unwrap();
        assert!(err.to_string().contains("joint 3"), "{err}");
    }
}
