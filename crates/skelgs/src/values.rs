//! Parsers of numeric option values that refuse, while clap parses, what a command cannot
//! use: NaN, infinities, and numbers outside the option's stated range. Clap's error then
//! names the option and the value (`invalid value '1e-30' for '--fps <FPS>': 1e-30 is
//! outside [0.001, 10000]`), before any work is done.
//!
//! Options whose values may start with a minus also set `allow_negative_numbers` (one
//! number) or `allow_hyphen_values` (a list such as `-30,10,2`): without it clap reads
//! `--fov -5` as an unknown flag `-5` and suggests `-- -5`, which does not work for an
//! option.

use std::fmt;
use std::str::FromStr;

use glam::Vec3;

/// Largest |angle| in degrees that an option takes (as the motion edits and BVH reader
/// do): beyond it f32 keeps no precision for the angle's remainder.
pub const MAX_DEGREES: f64 = skelgs_rig::limits::MAX_ANGLE_DEGREES as f64;

/// Largest |coordinate| or distance in world units that an option takes (as cameras do).
pub const MAX_WORLD: f64 = skelgs_core::limits::MAX_WORLD_COORDINATE as f64;

/// An interval of numbers, each end open or closed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Interval {
    pub lo: f64,
    pub hi: f64,
    pub lo_open: bool,
    pub hi_open: bool,
}

impl Interval {
    /// `[lo, hi]`.
    pub const fn closed(lo: f64, hi: f64) -> Interval {
        Interval {
            lo,
            hi,
            lo_open: false,
            hi_open: false,
        }
    }

    /// `(lo, hi]`: e.g. a positive size up to a bound.
    pub const fn above(lo: f64, hi: f64) -> Interval {
        Interval {
            lo,
            hi,
            lo_open: true,
            hi_open: false,
        }
    }

    /// `(lo, hi)`.
    pub const fn open(lo: f64, hi: f64) -> Interval {
        Interval {
            lo,
            hi,
            lo_open: true,
            hi_open: true,
        }
    }

    /// `[-max, max]`.
    pub const fn symmetric(max: f64) -> Interval {
        Interval::closed(-max, max)
    }

    pub fn contains(&self, v: f64) -> bool {
        let above = if self.lo_open {
            v > self.lo
        } else {
            v >= self.lo
        };
        let below = if self.hi_open {
            v < self.hi
        } else {
            v <= self.hi
        };
        above && below
    }

    /// Why `v` is not inside (NaN and infinities never are), as a predicate to follow
    /// the value: "is outside [0, 1]".
    pub fn check(&self, v: f64) -> Result<(), String> {
        if !v.is_finite() {
            return Err("is not a finite number".into());
        }
        if !self.contains(v) {
            return Err(format!("is outside {self}"));
        }
        Ok(())
    }
}

/// `v` as written: a bound taken from an f32 constant (0.1f32 is 0.10000000149011612 as
/// f64) shows as that f32.
fn shortest(v: f64) -> String {
    if (v as f32) as f64 == v {
        (v as f32).to_string()
    } else {
        v.to_string()
    }
}

impl fmt::Display for Interval {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}{}, {}{}",
            if self.lo_open { '(' } else { '[' },
            shortest(self.lo),
            shortest(self.hi),
            if self.hi_open { ')' } else { ']' }
        )
    }
}

/// One number of type `T` (f32, f64) from `s`; errors start with `what` (`R = `, or
/// nothing when clap's message names the value already).
fn parse_number<T>(s: &str, what: &str, range: Interval) -> Result<T, String>
where
    T: FromStr + Into<f64> + Copy,
{
    let text = s.trim();
    let v: T = text
        .parse()
        .map_err(|_| format!("{what}'{text}' is not a number"))?;
    range
        .check(v.into())
        .map_err(|why| format!("{what}{text} {why}"))?;
    Ok(v)
}

/// Clap's value parser of one number in `range`.
pub fn number<T>(range: Interval) -> impl Fn(&str) -> Result<T, String> + Clone + Send + Sync
where
    T: FromStr + Into<f64> + Copy + Send + Sync + Clone + 'static,
{
    move |s: &str| parse_number(s, "", range)
}

/// Clap's value parser of a count (frames, iterations, pixels) in `lo..=hi`.
pub fn count(lo: usize, hi: usize) -> impl Fn(&str) -> Result<usize, String> + Clone + Send + Sync {
    move |s: &str| {
        let v: usize = s
            .trim()
            .parse()
            .map_err(|_| format!("'{}' is not a whole number", s.trim()))?;
        if !(lo..=hi).contains(&v) {
            return Err(format!("{v} is outside {lo}..={hi}"));
        }
        Ok(v)
    }
}

/// Clap's value parser of `A,B,C`, each component named (`names`) and in its range.
pub fn triple(
    names: [&'static str; 3],
    ranges: [Interval; 3],
) -> impl Fn(&str) -> Result<Vec3, String> + Clone + Send + Sync {
    move |s: &str| {
        let parts: Vec<&str> = s.split(',').collect();
        if parts.len() != 3 {
            return Err(format!(
                "'{s}' is not three comma-separated numbers {}",
                names.join(",")
            ));
        }
        let mut v = [0.0f32; 3];
        for k in 0..3 {
            v[k] = parse_number(parts[k], &format!("{} = ", names[k]), ranges[k])?;
        }
        Ok(Vec3::from_array(v))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_outside_their_range_or_not_finite_are_named() {
        let fps = number::<f32>(Interval::closed(0.1, 1000.0));
        assert_eq!(fps("16"), Ok(16.0));
        assert_eq!(fps("1e-30").unwrap_err(), "1e-30 is outside [0.1, 1000]");
        assert_eq!(fps("nan").unwrap_err(), "nan is not a finite number");
        assert_eq!(fps("1e39").unwrap_err(), "1e39 is not a finite number");
        assert_eq!(fps("x").unwrap_err(), "'x' is not a number");
        let from_f32 = Interval::closed(0.1f32 as f64, 1e6);
        assert_eq!(from_f32.to_string(), "[0.1, 1000000]");
        let fov = number::<f32>(Interval::open(0.0, 180.0));
        assert!(fov("0").is_err() && fov("180").is_err() && fov("179.9").is_ok());
        assert_eq!(fov("-5").unwrap_err(), "-5 is outside (0, 180)");
    }

    #[test]
    fn a_triple_names_the_component_out_of_range() {
        let unit = Interval::closed(0.0, 1.0);
        let rgb = triple(["R", "G", "B"], [unit; 3]);
        assert_eq!(rgb("1, 0.5,0"), Ok(Vec3::new(1.0, 0.5, 0.0)));
        assert_eq!(rgb("2,0,0").unwrap_err(), "R = 2 is outside [0, 1]");
        assert_eq!(rgb("0,0,-1").unwrap_err(), "B = -1 is outside [0, 1]");
        assert_eq!(
            rgb("0,NaN,0").unwrap_err(),
            "G = NaN is not a finite number"
        );
        assert_eq!(rgb("0,x,0").unwrap_err(), "G = 'x' is not a number");
        assert!(rgb("0,0").unwrap_err().contains("three comma-separated"));
    }

    #[test]
    fn counts_are_whole_and_inside() {
        let c = count(1, 10);
        assert_eq!(c("10"), Ok(10));
        assert_eq!(c("0").unwrap_err(), "0 is outside 1..=10");
        assert!(c("-1").is_err() && c("1.5").is_err());
    }
}
