//! The procedural subjects: a worm, a quadruped and a biped, each a skeleton, a skinned
//! mesh with a pattern, and a motion defined in seconds (so a longer clip is a longer
//! performance, not a slower one). The seed varies colours, girth and the motion's
//! amplitude, speed and phase.

use std::f32::consts::{PI, TAU};

use glam::{Quat, Vec3};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

use crate::mesh::SkinnedMesh;
use crate::pattern::{hue, Pattern, Style};
use crate::skeleton::{Pose, Skeleton};

/// The subjects `skelgs synth` knows.
pub const SUBJECTS: [&str; 3] = ["worm", "quadruped", "biped"];

/// A rigged, textured, animated subject (before normalisation to the unit sphere).
#[derive(Clone, Debug)]
pub struct Subject {
    pub name: &'static str,
    pub skeleton: Skeleton,
    pub body: SkinnedMesh,
    motion: Motion,
}

/// Seed-dependent variation shared by every subject.
#[derive(Clone, Copy, Debug)]
struct Variation {
    /// Multiplies every joint angle.
    amplitude: f32,
    /// Seconds per cycle, as a multiple of the subject's own period.
    period: f32,
    /// Radians added to every cycle.
    phase: f32,
}

#[derive(Clone, Debug)]
enum Motion {
    Worm(Variation),
    Quadruped(Variation),
    Biped(Variation),
}

/// Seeded colours: hues spread by the golden ratio from a random start.
struct Palette {
    start: f32,
    next: usize,
}

impl Palette {
    fn colour(&mut self) -> Vec3 {
        self.next += 1;
        hue(self.start + 0.618_034 * self.next as f32, 0.75, 0.95)
    }

    fn rings(&mut self, from: Vec3, to: Vec3, period: f32, seam: Vec3) -> Style {
        let axis = (to - from).normalize();
        Style {
            pattern: Pattern::Rings {
                axis,
                period,
                seam: (seam - seam.dot(axis) * axis).normalize(),
            },
            origin: from,
            colours: [self.colour(), self.colour(), Vec3::splat(0.1)],
        }
    }

    fn checker(&mut self, cell: f32) -> Style {
        Style {
            pattern: Pattern::Checker { cell },
            origin: Vec3::ZERO,
            colours: [self.colour(), self.colour(), self.colour()],
        }
    }

    fn plain(&mut self) -> Style {
        Style::plain(self.colour())
    }
}

impl Subject {
    /// Builds subject `name` (one of [`SUBJECTS`]) for `seed`.
    pub fn build(name: &str, seed: u64) -> Option<Subject> {
        let mut rng = Pcg64Mcg::seed_from_u64(seed ^ 0x5eed_5eed);
        let mut palette = Palette {
            start: rng.random(),
            next: 0,
        };
        let girth = rng.random_range(0.9..1.1f32);
        let variation = Variation {
            amplitude: rng.random_range(0.85..1.15),
            period: rng.random_range(0.9..1.1),
            phase: rng.random_range(0.0..TAU),
        };
        let (name, skeleton, mut body, motion) = match name {
            "worm" => {
                let (s, b) = worm(&mut palette, girth);
                ("worm", s, b, Motion::Worm(variation))
            }
            "quadruped" => {
                let (s, b) = quadruped(&mut palette, girth);
                ("quadruped", s, b, Motion::Quadruped(variation))
            }
            "biped" => {
                let (s, b) = biped(&mut palette, girth);
                ("biped", s, b, Motion::Biped(variation))
            }
            _ => return None,
        };
        body.bind(&skeleton);
        Some(Subject {
            name,
            skeleton,
            body,
            motion,
        })
    }

    /// The pose at `t` seconds.
    pub fn pose_at(&self, t: f32) -> Pose {
        let mut pose = self.skeleton.rest_pose();
        match &self.motion {
            Motion::Worm(v) => animate_worm(&self.skeleton, v, t, &mut pose),
            Motion::Quadruped(v) => animate_quadruped(&self.skeleton, v, t, &mut pose),
            Motion::Biped(v) => animate_biped(&self.skeleton, v, t, &mut pose),
        }
        pose
    }
}

/// A bending chain of five joints along +x with a head at the front.
fn worm(palette: &mut Palette, girth: f32) -> (Skeleton, SkinnedMesh) {
    let mut s = Skeleton::default();
    let mut body = SkinnedMesh::default();
    let n = 5;
    let spacing = 0.2;
    let radius = |k: usize| girth * (0.075 - 0.007 * k as f32);
    let mut parent = None;
    for k in 0..n {
        let rest = Vec3::new(-0.5 + spacing * k as f32, 0.0, 0.0);
        let tip = rest + Vec3::X * spacing;
        let j = s.add(&format!("segment_{k}"), parent, rest, tip);
        let style = palette.rings(rest, tip, 0.05, Vec3::Y);
        body.add_capsule(
            j,
            (rest, radius(k)),
            (tip, radius(k + 1)),
            style,
            0.5 * radius(k),
        );
        parent = Some(j);
    }
    let last = n - 1;
    let head = s.tips[last];
    let style = palette.checker(0.035);
    body.add_ellipsoid(
        last,
        head,
        girth * Vec3::new(0.085, 0.07, 0.07),
        Quat::IDENTITY,
        style,
        0.03,
    );
    (s, body)
}

fn animate_worm(s: &Skeleton, v: &Variation, t: f32, pose: &mut Pose) {
    let w = TAU * t / (2.0 * v.period);
    for k in 0..s.len() {
        let phase = w + v.phase - 0.9 * k as f32;
        pose.rotations[k] = Quat::from_rotation_z(0.32 * v.amplitude * phase.sin())
            * Quat::from_rotation_y(0.15 * v.amplitude * (0.5 * phase).sin());
    }
}

/// Facing +x: body, neck, head, a two-joint tail, four two-segment legs.
fn quadruped(palette: &mut Palette, girth: f32) -> (Skeleton, SkinnedMesh) {
    let mut s = Skeleton::default();
    let mut b = SkinnedMesh::default();
    let v = Vec3::new;
    let hips = s.add("hips", None, v(-0.22, 0.0, 0.0), v(0.0, 0.0, 0.0));
    let chest = s.add("chest", Some(hips), v(0.0, 0.0, 0.0), v(0.22, 0.02, 0.0));
    let neck = s.add("neck", Some(chest), v(0.22, 0.03, 0.0), v(0.32, 0.18, 0.0));
    let head = s.add("head", Some(neck), v(0.32, 0.18, 0.0), v(0.46, 0.16, 0.0));
    let tail = s.add("tail", Some(hips), v(-0.28, 0.03, 0.0), v(-0.40, 0.10, 0.0));
    let tail_tip = s.add(
        "tail_tip",
        Some(tail),
        v(-0.40, 0.10, 0.0),
        v(-0.52, 0.13, 0.0),
    );

    let coat = palette.checker(0.05);
    let r = |x: f32| girth * x;
    b.add_capsule(
        hips,
        (v(-0.22, 0.0, 0.0), r(0.095)),
        (v(0.0, 0.0, 0.0), r(0.1)),
        coat,
        0.05,
    );
    b.add_capsule(
        chest,
        (v(0.0, 0.0, 0.0), r(0.1)),
        (v(0.22, 0.02, 0.0), r(0.09)),
        coat,
        0.05,
    );
    let style = palette.rings(s.rest[neck], s.tips[neck], 0.04, Vec3::X);
    b.add_capsule(
        neck,
        (s.rest[neck], r(0.05)),
        (s.tips[neck], r(0.045)),
        style,
        0.03,
    );
    let style = palette.checker(0.03);
    b.add_ellipsoid(
        head,
        v(0.38, 0.17, 0.0),
        girth * v(0.09, 0.06, 0.055),
        Quat::from_rotation_z(-0.15),
        style,
        0.03,
    );
    let style = palette.plain();
    for side in [-1.0, 1.0] {
        // Ears, so that the head's turn is visible.
        b.add_ellipsoid(
            head,
            v(0.35, 0.235, 0.03 * side),
            girth * v(0.02, 0.035, 0.015),
            Quat::IDENTITY,
            style,
            0.02,
        );
    }
    let style = palette.rings(s.rest[tail], s.tips[tail_tip], 0.035, Vec3::Y);
    b.add_capsule(
        tail,
        (s.rest[tail], r(0.03)),
        (s.tips[tail], r(0.022)),
        style,
        0.02,
    );
    b.add_capsule(
        tail_tip,
        (s.rest[tail_tip], r(0.022)),
        (s.tips[tail_tip], r(0.012)),
        style,
        0.015,
    );

    for (end, x, parent) in [("front", 0.17, chest), ("hind", -0.17, hips)] {
        // Facing +x with +y up, the animal's right is +z.
        for (side, z) in [("left", -0.07), ("right", 0.07)] {
            let upper = s.add(
                &format!("{end}_{side}_upper"),
                Some(parent),
                v(x, -0.04, z),
                v(x, -0.17, z),
            );
            let lower = s.add(
                &format!("{end}_{side}_lower"),
                Some(upper),
                v(x, -0.17, z),
                v(x, -0.32, z),
            );
            let style = palette.rings(s.rest[upper], s.tips[lower], 0.04, Vec3::X);
            b.add_capsule(
                upper,
                (s.rest[upper], r(0.036)),
                (s.tips[upper], r(0.03)),
                style,
                0.02,
            );
            b.add_capsule(
                lower,
                (s.rest[lower], r(0.03)),
                (s.tips[lower], r(0.026)),
                style,
                0.02,
            );
        }
    }
    (s, b)
}

fn animate_quadruped(s: &Skeleton, v: &Variation, t: f32, pose: &mut Pose) {
    let w = TAU * t / (0.8 * v.period) + v.phase;
    let a = v.amplitude;
    let mut set = |name: &str, q: Quat| pose.rotations[s.index(name)] = q;
    // A trot: diagonal pairs in phase.
    for (leg, offset, knee_sign) in [
        ("front_left", 0.0, -1.0),
        ("hind_right", 0.0, 1.0),
        ("front_right", PI, -1.0),
        ("hind_left", PI, 1.0),
    ] {
        let phase = w + offset;
        let lift = 0.5 + 0.5 * (phase + 0.5 * PI).sin();
        set(
            &format!("{leg}_upper"),
            Quat::from_rotation_z(0.4 * a * phase.sin()),
        );
        set(
            &format!("{leg}_lower"),
            Quat::from_rotation_z(knee_sign * 0.6 * a * lift),
        );
    }
    set("hips", Quat::from_rotation_x(0.05 * a * w.sin()));
    set("chest", Quat::from_rotation_z(0.05 * a * (2.0 * w).sin()));
    set("neck", Quat::from_rotation_z(0.15 * a * (2.0 * w).sin()));
    set(
        "head",
        Quat::from_rotation_y(0.25 * a * (0.5 * w).sin())
            * Quat::from_rotation_z(-0.1 * a * (2.0 * w).sin()),
    );
    set(
        "tail",
        Quat::from_rotation_y(0.4 * a * w.sin()) * Quat::from_rotation_z(0.15),
    );
    set(
        "tail_tip",
        Quat::from_rotation_y(0.45 * a * (w - 0.8).sin()),
    );
    pose.root_offset = Vec3::new(0.0, 0.012 * a * (2.0 * w).sin(), 0.0);
}

/// Facing +z: pelvis, spine, neck, head with a nose, two-segment arms and legs.
fn biped(palette: &mut Palette, girth: f32) -> (Skeleton, SkinnedMesh) {
    let mut s = Skeleton::default();
    let mut b = SkinnedMesh::default();
    let v = Vec3::new;
    let pelvis = s.add("pelvis", None, v(0.0, 0.0, 0.0), v(0.0, 0.12, 0.0));
    let spine = s.add("spine", Some(pelvis), v(0.0, 0.12, 0.0), v(0.0, 0.32, 0.0));
    let neck = s.add("neck", Some(spine), v(0.0, 0.34, 0.0), v(0.0, 0.42, 0.0));
    let head = s.add("head", Some(neck), v(0.0, 0.42, 0.0), v(0.0, 0.56, 0.0));
    let r = |x: f32| girth * x;

    let style = palette.rings(v(0.0, -0.05, 0.0), v(0.0, 0.12, 0.0), 0.04, Vec3::Z);
    b.add_ellipsoid(
        pelvis,
        v(0.0, 0.03, 0.0),
        girth * v(0.10, 0.08, 0.07),
        Quat::IDENTITY,
        style,
        0.05,
    );
    let style = palette.checker(0.045);
    b.add_ellipsoid(
        spine,
        v(0.0, 0.23, 0.0),
        girth * v(0.12, 0.12, 0.075),
        Quat::IDENTITY,
        style,
        0.05,
    );
    let skin = palette.plain();
    b.add_capsule(
        neck,
        (s.rest[neck], r(0.035)),
        (s.tips[neck], r(0.035)),
        skin,
        0.03,
    );
    let style = palette.checker(0.03);
    b.add_ellipsoid(
        head,
        v(0.0, 0.49, 0.0),
        girth * v(0.07, 0.085, 0.075),
        Quat::IDENTITY,
        style,
        0.03,
    );
    let style = palette.plain();
    b.add_ellipsoid(
        head,
        v(0.0, 0.48, 0.075 * girth),
        v(0.02, 0.025, 0.03),
        Quat::IDENTITY,
        style,
        0.02,
    );

    // Facing +z with +y up, the left side is +x.
    for (side, sx) in [("left", 1.0f32), ("right", -1.0)] {
        let upper = s.add(
            &format!("upper_arm_{side}"),
            Some(spine),
            v(0.11 * sx, 0.30, 0.0),
            v(0.21 * sx, 0.19, 0.0),
        );
        let fore = s.add(
            &format!("forearm_{side}"),
            Some(upper),
            v(0.21 * sx, 0.19, 0.0),
            v(0.29 * sx, 0.07, 0.0),
        );
        let style = palette.rings(s.rest[upper], s.tips[fore], 0.035, Vec3::Z);
        b.add_capsule(
            upper,
            (s.rest[upper], r(0.032)),
            (s.tips[upper], r(0.028)),
            style,
            0.02,
        );
        b.add_capsule(
            fore,
            (s.rest[fore], r(0.028)),
            (s.tips[fore], r(0.024)),
            style,
            0.02,
        );
        b.add_ellipsoid(
            fore,
            s.tips[fore],
            girth * v(0.03, 0.035, 0.02),
            Quat::IDENTITY,
            skin,
            0.015,
        );

        let thigh = s.add(
            &format!("thigh_{side}"),
            Some(pelvis),
            v(0.065 * sx, -0.02, 0.0),
            v(0.07 * sx, -0.23, 0.0),
        );
        let shin = s.add(
            &format!("shin_{side}"),
            Some(thigh),
            v(0.07 * sx, -0.23, 0.0),
            v(0.07 * sx, -0.44, 0.0),
        );
        let style = palette.rings(s.rest[thigh], s.tips[shin], 0.045, Vec3::Z);
        b.add_capsule(
            thigh,
            (s.rest[thigh], r(0.05)),
            (s.tips[thigh], r(0.042)),
            style,
            0.03,
        );
        b.add_capsule(
            shin,
            (s.rest[shin], r(0.042)),
            (s.tips[shin], r(0.035)),
            style,
            0.025,
        );
        let style = palette.plain();
        b.add_ellipsoid(
            shin,
            v(0.07 * sx, -0.46, 0.03),
            girth * v(0.04, 0.025, 0.07),
            Quat::IDENTITY,
            style,
            0.02,
        );
    }
    (s, b)
}

fn animate_biped(s: &Skeleton, v: &Variation, t: f32, pose: &mut Pose) {
    let w = TAU * t / v.period + v.phase;
    let a = v.amplitude;
    let slow = 0.5 * w;
    // The right arm rises and falls every four cycles and waves while it is up.
    let raise = 0.5 - 0.5 * (0.25 * (w - v.phase)).cos();
    let mut set = |name: &str, q: Quat| pose.rotations[s.index(name)] = q;
    set("upper_arm_right", Quat::from_rotation_z(-1.9 * raise));
    set(
        "forearm_right",
        Quat::from_rotation_z(-(0.3 + 0.55 * a * w.sin()) * raise),
    );
    set(
        "upper_arm_left",
        Quat::from_rotation_x(0.25 * a * slow.sin()),
    );
    set(
        "forearm_left",
        Quat::from_rotation_x(-0.2 * a * (0.5 + 0.5 * slow.sin())),
    );
    set("pelvis", Quat::from_rotation_z(0.05 * a * slow.sin()));
    set("spine", Quat::from_rotation_y(0.2 * a * slow.sin()));
    set(
        "head",
        Quat::from_rotation_y(0.3 * a * (slow + 0.5).sin())
            * Quat::from_rotation_x(0.1 * a * w.sin()),
    );
    // Stepping in place, legs in opposition.
    for (side, offset) in [("left", 0.0), ("right", PI)] {
        let lift = 0.5 + 0.5 * (slow + offset).sin();
        set(
            &format!("thigh_{side}"),
            Quat::from_rotation_x(-0.45 * a * lift),
        );
        set(
            &format!("shin_{side}"),
            Quat::from_rotation_x(0.8 * a * lift),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_subject_builds_and_binds() {
        for name in SUBJECTS {
            let s = Subject::build(name, 3).unwrap();
            assert_eq!(s.body.skin.len(), s.body.mesh.rest.len());
            let pose = s.pose_at(0.4);
            assert!(pose.rotations.iter().all(|q| q.is_normalized()));
            assert!(s
                .body
                .pose(&s.skeleton, &pose)
                .iter()
                .all(|p| p.is_finite()));
        }
        assert!(Subject::build("dragon", 0).is_none());
    }

    #[test]
    fn the_subjects_have_the_asked_for_anatomy() {
        let w = Subject::build("worm", 0).unwrap();
        assert!((4..=6).contains(&w.skeleton.len()));
        let q = Subject::build("quadruped", 0).unwrap();
        for j in [
            "hips",
            "neck",
            "head",
            "tail",
            "front_left_upper",
            "hind_right_lower",
        ] {
            q.skeleton.index(j);
        }
        assert_eq!(
            q.skeleton
                .names
                .iter()
                .filter(|n| n.ends_with("_lower"))
                .count(),
            4
        );
        let b = Subject::build("biped", 0).unwrap();
        for j in ["spine", "head", "forearm_right", "shin_left"] {
            b.skeleton.index(j);
        }
    }
}
