//! The stages of a fit by name, as `asset.json` lists them and the command line takes
//! them, and the names of the rigid stage's checkpointed sub-trainings. Below both the
//! asset format and the configuration, which each name stages.

/// A stage of the pipeline, as `asset.json` lists the ones done.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, clap::ValueEnum)]
pub enum StageId {
    /// The canonical Gaussians of one frame.
    Static,
    /// The skeleton and skinning weights.
    Rig,
    /// The joint poses of every frame.
    Rigid,
    /// The non-rigid field on top.
    Nonrigid,
}

impl StageId {
    /// Every stage, in pipeline order.
    pub const ALL: [StageId; 4] = [
        StageId::Static,
        StageId::Rig,
        StageId::Rigid,
        StageId::Nonrigid,
    ];

    pub fn name(self) -> &'static str {
        match self {
            StageId::Static => "static",
            StageId::Rig => "rig",
            StageId::Rigid => "rigid",
            StageId::Nonrigid => "nonrigid",
        }
    }

    /// The stage named `name` in `asset.json`.
    pub fn parse(name: &str) -> Option<StageId> {
        StageId::ALL.into_iter().find(|s| s.name() == name)
    }
}

impl std::fmt::Display for StageId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The checkpoint names of the rigid stage's re-fits on a simplified skeleton, one per
/// attempt.
pub const RIGID_REFITS: [&str; 3] = ["rigid_refit_1", "rigid_refit_2", "rigid_refit_3"];

/// The checkpoint names of the rigid stage's three trainings of the Gaussians under the
/// motion (`rigid.refine_gaussians`).
pub const RIGID_FINISH: [&str; 3] = [
    "rigid_gaussians",
    "rigid_gaussians_refit",
    "rigid_gaussians_again",
];
