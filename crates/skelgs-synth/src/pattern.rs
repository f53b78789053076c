//! Surface patterns. Photometric fitting needs texture, and motion is only observable
//! where the surface shows it: rings show a limb sliding, a seam shows it twisting, a
//! checker shows a body turning. Patterns are solid textures evaluated at the rest-pose
//! position of the surface point, so they stick to the skin and stay sharp at any
//! tessellation.

use glam::Vec3;

/// How a part's surface is coloured.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Pattern {
    /// One colour.
    Plain,
    /// Bands across `axis` every `period`, plus a seam of the third colour on the side
    /// facing `seam` (perpendicular to the axis), so twisting is visible too.
    Rings { axis: Vec3, period: f32, seam: Vec3 },
    /// A 3-D checker of cube size `cell`.
    Checker { cell: f32 },
}

/// A pattern with its origin and colours (linear RGB albedo in [0, 1]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Style {
    pub pattern: Pattern,
    pub origin: Vec3,
    pub colours: [Vec3; 3],
}

impl Style {
    pub fn plain(colour: Vec3) -> Style {
        Style {
            pattern: Pattern::Plain,
            origin: Vec3::ZERO,
            colours: [colour; 3],
        }
    }

    /// The albedo at rest-pose position `p`.
    pub fn albedo(&self, p: Vec3) -> Vec3 {
        let d = p - self.origin;
        match self.pattern {
            Pattern::Plain => self.colours[0],
            Pattern::Rings { axis, period, seam } => {
                let along = d.dot(axis);
                let across = (d - along * axis).normalize_or_zero();
                if across.dot(seam) > 0.85 {
                    self.colours[2]
                } else if (along / period).rem_euclid(1.0) < 0.5 {
                    self.colours[0]
                } else {
                    self.colours[1]
                }
            }
            Pattern::Checker { cell } => {
                let c = (d / cell).floor();
                let parity = (c.x + c.y + c.z).rem_euclid(3.0) as usize;
                self.colours[parity.min(2)]
            }
        }
    }
}

/// A saturated colour from a hue in turns (HSV with the given saturation and value).
pub fn hue(turns: f32, saturation: f32, value: f32) -> Vec3 {
    let h = turns.rem_euclid(1.0) * 6.0;
    let k = |n: f32| {
        let x = (n + h).rem_euclid(6.0);
        value - value * saturation * (x.min(4.0 - x)).clamp(0.0, 1.0)
    };
    Vec3::new(k(5.0), k(3.0), k(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hue_hits_the_primaries() {
        assert!((hue(0.0, 1.0, 1.0) - Vec3::X).length() < 1e-6);
        assert!((hue(1.0 / 3.0, 1.0, 1.0) - Vec3::Y).length() < 1e-6);
        assert!((hue(2.0 / 3.0, 1.0, 1.0) - Vec3::Z).length() < 1e-6);
        assert!((hue(0.5, 0.0, 0.7) - Vec3::splat(0.7)).length() < 1e-6);
    }

    #[test]
    fn rings_alternate_and_the_seam_shows() {
        let s = Style {
            pattern: Pattern::Rings {
                axis: Vec3::X,
                period: 1.0,
                seam: Vec3::Y,
            },
            origin: Vec3::ZERO,
            colours: [Vec3::X, Vec3::Y, Vec3::Z],
        };
        assert_eq!(s.albedo(Vec3::new(0.25, 0.0, 1.0)), Vec3::X);
        assert_eq!(s.albedo(Vec3::new(0.75, 0.0, 1.0)), Vec3::Y);
        assert_eq!(s.albedo(Vec3::new(0.75, 1.0, 0.0)), Vec3::Z);
    }
}
