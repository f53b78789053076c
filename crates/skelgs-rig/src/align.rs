//! Checking that an imported rig sits in the model, and the transform that fixes it.

use glam::{EulerRot, Quat, Vec3};
use skelgs_core::Gaussians;

use crate::skeleton::Skeleton;

/// `p ↦ scale · R p + translation`, with R from XYZ Euler angles in degrees.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigTransform {
    pub scale: f32,
    pub translation: Vec3,
    pub rotation_deg: Vec3,
}

impl RigTransform {
    /// Parses `S,TX,TY,TZ` or `S,TX,TY,TZ,RX,RY,RZ`.
    pub fn parse(s: &str) -> Result<RigTransform, String> {
        let v: Result<Vec<f32>, _> = s.split(',').map(|p| p.trim().parse::<f32>()).collect();
        let bad = || format!("'{s}' is not S,TX,TY,TZ or S,TX,TY,TZ,RX,RY,RZ (numbers; degrees)");
        let v = v.map_err(|_| bad())?;
        if !(v.len() == 4 || v.len() == 7) || v.iter().any(|x| !x.is_finite()) || v[0] <= 0.0 {
            return Err(bad());
        }
        Ok(RigTransform {
            scale: v[0],
            translation: Vec3::new(v[1], v[2], v[3]),
            rotation_deg: if v.len() == 7 {
                Vec3::new(v[4], v[5], v[6])
            } else {
                Vec3::ZERO
            },
        })
    }

    pub fn apply(&self, skeleton: &mut Skeleton) {
        let r = self.rotation_deg.map(f32::to_radians);
        let q = Quat::from_euler(EulerRot::XYZ, r.x, r.y, r.z);
        for p in &mut skeleton.positions {
            *p = self.scale * (q * *p) + self.translation;
        }
    }
}

/// Bounds of the Gaussians that matter (opacity above 0.1).
pub fn model_bounds(g: &Gaussians) -> (Vec3, Vec3) {
    (0..g.len())
        .filter(|&i| g.opacity(i) > 0.1)
        .map(|i| g.mean(i))
        .fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), p| {
            (lo.min(p), hi.max(p))
        })
}

/// Refuses a rig whose joints do not lie within the model's bounds (10% slack) or span
/// less than a fifth of them, and suggests the scale and translation that would fit it.
pub fn check_alignment(skeleton: &Skeleton, g: &Gaussians) -> Result<(), String> {
    let (glo, ghi) = model_bounds(g);
    let (rlo, rhi) = skeleton.bounds();
    let (gd, rd) = ((ghi - glo).length(), (rhi - rlo).length());
    let slack = 0.1 * gd;
    let inside = rlo.cmpge(glo - slack).all() && rhi.cmple(ghi + slack).all();
    let spans = skeleton.len() < 2 || rd >= 0.2 * gd;
    if inside && spans {
        return Ok(());
    }
    let scale = if rd > 0.0 { gd / rd } else { 1.0 };
    let t = 0.5 * (glo + ghi) - scale * 0.5 * (rlo + rhi);
    let axis = |v: Vec3| {
        if v.x >= v.y && v.x >= v.z {
            'X'
        } else if v.y >= v.z {
            'Y'
        } else {
            'Z'
        }
    };
    let (ra, ga) = (axis(rhi - rlo), axis(ghi - glo));
    let axes = if ra != ga && skeleton.len() > 2 {
        format!(" The rig is longest along {ra} but the model along {ga}: its axes may differ (a Z-up rig needs RX = -90).")
    } else {
        String::new()
    };
    Err(format!(
        "the rig's joints span [{:.3}, {:.3}, {:.3}]..[{:.3}, {:.3}, {:.3}] but the model spans [{:.3}, {:.3}, {:.3}]..[{:.3}, {:.3}, {:.3}]: \
         different scale or placement (ratio {:.3}).{axes} To map it, pass --rig-transform {:.4},{:.4},{:.4},{:.4}",
        rlo.x, rlo.y, rlo.z, rhi.x, rhi.y, rhi.z, glo.x, glo.y, glo.z, ghi.x, ghi.y, ghi.z, rd / gd.max(1e-12), scale, t.x, t.y, t.z
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use skelgs_core::gaussians::logit;

    #[test]
    fn a_misplaced_rig_is_reported_and_the_suggestion_fixes_it() {
        let mut g = Gaussians::new(0);
        for p in [
            Vec3::new(-0.2, -0.5, -0.1),
            Vec3::new(0.2, 0.5, 0.1),
            Vec3::ZERO,
        ] {
            g.push(
                p,
                [1.0, 0.0, 0.0, 0.0],
                Vec3::splat(-4.0),
                logit(0.9),
                &[0.0; 3],
            );
        }
        let mut rig = Skeleton {
            names: vec!["a".into(), "b".into()],
            parents: vec![-1, 0],
            positions: vec![
                Vec3::new(0.0, -40.0, 0.0) + 100.0,
                Vec3::new(0.0, 40.0, 0.0) + 100.0,
            ],
        };
        let e = check_alignment(&rig, &g).unwrap_err();
        assert!(e.contains("--rig-transform"), "{e}");
        let arg = e.rsplit("--rig-transform ").next().unwrap();
        RigTransform::parse(arg).unwrap().apply(&mut rig);
        assert!(check_alignment(&rig, &g).is_ok(), "{:?}", rig.positions);
        assert!(RigTransform::parse("1,2,3").is_err());
        let t = RigTransform::parse("2,0,0,0,90,0,0").unwrap();
        let mut s = Skeleton {
            names: vec!["a".into()],
            parents: vec![-1],
            positions: vec![Vec3::Y],
        };
        t.apply(&mut s);
        assert!((s.positions[0] - Vec3::new(0.0, 0.0, 2.0)).length() < 1e-6);
    }
}
