//! Random streams. Every draw of a fit comes from a fresh generator for
//! `(seed, purpose, step)`, so a resumed run draws the same numbers as an uninterrupted
//! one without saving generator state, and no two purposes share a stream.

use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

/// What a stream is drawn for. The discriminants are part of the fit's reproducibility:
/// changing one changes every asset fitted with that seed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u64)]
pub enum Purpose {
    /// The static stage's initial Gaussians.
    StaticInit = 1,
    /// The anchors of a static step.
    StaticViews = 2,
    /// The random splits of a densification.
    Densify = 3,
    /// The SDS views and noise of a static step.
    StaticSds = 4,
    /// The frame and anchors of a rigid step.
    RigidViews = 11,
    RigidSds = 12,
    /// The frame and anchors of a non-rigid step.
    NonrigidViews = 21,
    /// The field's initial weights.
    FieldInit = 22,
    NonrigidSds = 23,
    /// The shape prior's initial Gaussians inside the inflated volume.
    ShapePriorInit = 31,
    /// The pseudo views of a static, rigid and non-rigid step.
    ShapePriorStatic = 32,
    ShapePriorRigid = 33,
    ShapePriorNonrigid = 34,
}

/// The stream of `purpose` at `step` of a fit seeded with `seed`.
pub fn step_rng(seed: u64, purpose: Purpose, step: u32) -> Pcg64Mcg {
    let mixed = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add((purpose as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F))
        .wrapping_add(step as u64);
    Pcg64Mcg::seed_from_u64(mixed)
}
