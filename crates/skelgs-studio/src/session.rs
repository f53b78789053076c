//! The editing session: the asset's motion, the list of edits made on it (the same
//! [`Edit`] values `skelgs edit` applies), undo/redo as replaying that list, a draft edit
//! while a slider or the gizmo is dragged, and saving.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use glam::{DQuat, Quat, Vec3};
use skelgs_fit::asset::Asset;
use skelgs_rig::edit::{self, Edit, Rotation};
use skelgs_rig::motion::{Motion, Retime};
use skelgs_rig::skeleton::Skeleton;

use crate::protocol::EditRequest;

/// At most this many edits in a session (each is replayed on every change).
pub const MAX_EDITS: usize = 10_000;

/// The motion as edited so far: what a render uses.
pub struct Current {
    /// Counts changes, so renders can tell a posed frame is stale.
    pub version: u64,
    pub motion: Motion,
    /// The fitted clip's (fractional) frame each frame shows, where the field is read.
    pub field_time: Vec<f32>,
    /// Source times of the session's retimes (relative to the asset's clip), if any.
    pub times: Option<Vec<f32>>,
    /// Frames set by a pose edit since the last retime: the timeline's key markers.
    pub keys: Vec<usize>,
}

pub struct Session {
    skeleton: Skeleton,
    /// The asset's motion, baked.
    base: Motion,
    /// The asset's own field times per frame (after any retime made before the studio).
    base_field_time: Vec<f32>,
    edits: Vec<Edit>,
    redo: Vec<Edit>,
    draft: Option<Edit>,
    /// The motion of the committed edits, and what renders show (it, or with the draft).
    committed: Arc<Current>,
    current: Arc<Current>,
    /// The last [`Current::version`] given out.
    versions: u64,
}

impl Session {
    pub fn new(asset: &Asset, skeleton: Skeleton, motion: &Motion) -> Session {
        let base = motion.baked(&skeleton);
        let base_field_time = (0..base.frames)
            .map(|f| asset.manifest.source_time(f))
            .collect();
        let empty = Arc::new(Current {
            version: 0,
            motion: base.clone(),
            field_time: Vec::new(),
            times: None,
            keys: Vec::new(),
        });
        let mut s = Session {
            skeleton,
            committed: empty.clone(),
            current: empty,
            versions: 0,
            base,
            base_field_time,
            edits: Vec::new(),
            redo: Vec::new(),
            draft: None,
        };
        s.replay(true).expect("the asset's own motion replays");
        s
    }

    pub fn skeleton(&self) -> &Skeleton {
        &self.skeleton
    }

    pub fn current(&self) -> Arc<Current> {
        self.current.clone()
    }

    pub fn can_undo(&self) -> bool {
        !self.edits.is_empty()
    }

    pub fn can_redo(&self) -> bool {
        !self.redo.is_empty()
    }

    /// Each committed edit as `skelgs edit` arguments.
    pub fn edit_lines(&self) -> Vec<String> {
        self.edits
            .iter()
            .map(|e| e.describe(&self.skeleton))
            .collect()
    }

    pub fn draft_line(&self) -> Option<String> {
        self.draft.as_ref().map(|e| e.describe(&self.skeleton))
    }

    /// The motion made by `edits` on the base, with its field times and key frames.
    fn state_of(&mut self, edits: &[Edit]) -> Result<Current> {
        let edited = edit::apply(&self.skeleton, &self.base, edits)?;
        let field_time = match &edited.times {
            Some(t) => edit::compose(Some(&self.base_field_time), t),
            None => self.base_field_time.clone(),
        };
        let last_retime = edits
            .iter()
            .rposition(|e| matches!(e, Edit::Retime(_)))
            .map_or(0, |i| i + 1);
        let mut keys: Vec<usize> = edits[last_retime..]
            .iter()
            .filter_map(|e| match e {
                Edit::Rotate { frames, .. } | Edit::Translate { frames, .. } => {
                    Some(frames.clone())
                }
                Edit::Retime(_) => None,
            })
            .flatten()
            .filter(|&f| f < edited.motion.frames)
            .collect();
        keys.sort_unstable();
        keys.dedup();
        self.versions += 1;
        Ok(Current {
            version: self.versions,
            motion: edited.motion,
            field_time,
            times: edited.times,
            keys,
        })
    }

    /// Recomputes the committed motion (when the edits changed) and the current one
    /// (the committed one, or it with the draft), so a drag replays the list once.
    fn replay(&mut self, edits_changed: bool) -> Result<()> {
        if edits_changed {
            let edits = self.edits.clone();
            self.committed = Arc::new(self.state_of(&edits)?);
        }
        self.current = match self.draft.clone() {
            None => self.committed.clone(),
            Some(d) => {
                let all: Vec<Edit> = self.edits.iter().cloned().chain([d]).collect();
                Arc::new(self.state_of(&all)?)
            }
        };
        Ok(())
    }

    /// The committed motion (without the draft): what a gizmo drag turns from, what
    /// exports and saves write.
    pub fn committed(&self) -> &Motion {
        &self.committed.motion
    }

    /// The edit a request asks for, checked against the clip as it is now.
    fn edit_of(&self, request: &EditRequest) -> Result<Edit> {
        let frames_now = self.current.motion.frames;
        let span = |f: [usize; 2]| -> Result<std::ops::RangeInclusive<usize>> {
            if f[0] > f[1] || f[1] >= frames_now {
                bail!(
                    "frames {}:{} are not inside the clip's 0..={}",
                    f[0],
                    f[1],
                    frames_now - 1
                );
            }
            Ok(f[0]..=f[1])
        };
        let joint_ok = |j: usize| -> Result<usize> {
            if j >= self.skeleton.len() {
                bail!(
                    "joint {j} is not one of the skeleton's {}",
                    self.skeleton.len()
                );
            }
            Ok(j)
        };
        Ok(match *request {
            EditRequest::Rotate {
                joint,
                frames,
                degrees,
                window,
            } => Edit::Rotate {
                joint: joint_ok(joint)?,
                frames: span(frames)?,
                rotation: Rotation::Euler {
                    order: "XYZ".into(),
                    degrees: Vec3::from_array(degrees),
                },
                window,
            },
            EditRequest::Turn {
                joint,
                frames,
                at,
                axis,
                degrees,
                window,
            } => {
                let joint = joint_ok(joint)?;
                span([at, at])?;
                let axis = Vec3::from_array(axis);
                if !axis.is_finite() || axis.length() < 1e-6 || !degrees.is_finite() {
                    bail!("turn: axis {axis} and angle {degrees} are not a rotation");
                }
                // The new local rotation: the committed one at frame `at`, turned about the
                // world axis, expressed in the parent's frame.
                let m = self.committed();
                let k = m.kinematics(&self.skeleton, at);
                let parent = match self.skeleton.parents[joint] {
                    p if p >= 0 => k.world_q[p as usize],
                    _ => DQuat::IDENTITY,
                };
                let turn = DQuat::from_axis_angle(
                    axis.normalize().as_dvec3(),
                    (degrees as f64).to_radians(),
                );
                let local = m.rotation(at, joint).as_dquat();
                let q: Quat = (parent.inverse() * turn * parent * local)
                    .normalize()
                    .as_quat();
                Edit::Rotate {
                    joint,
                    frames: span(frames)?,
                    rotation: Rotation::Euler {
                        order: "XYZ".into(),
                        degrees: edit::xyz_degrees(q),
                    },
                    window,
                }
            }
            EditRequest::Translate {
                frames,
                offset,
                window,
            } => Edit::Translate {
                frames: span(frames)?,
                offset: Vec3::from_array(offset),
                window,
            },
            EditRequest::Trim { first, last } => Edit::Retime(Retime::Trim(first, last)),
            EditRequest::Speed { factor } => Edit::Retime(Retime::Speed(factor)),
            EditRequest::Reverse {} => Edit::Retime(Retime::Reverse),
            EditRequest::Loop { count } => Edit::Retime(Retime::Loop(count)),
        })
    }

    /// Applies `request` as the draft (replacing any draft) or as a committed edit. A
    /// failing edit changes nothing.
    pub fn edit(&mut self, request: &EditRequest, draft: bool) -> Result<()> {
        if self.edits.len() >= MAX_EDITS {
            bail!("the session has {MAX_EDITS} edits, the most it keeps: save and reopen");
        }
        let e = self.edit_of(request)?;
        let before = (self.draft.take(), self.edits.len());
        if draft {
            self.draft = Some(e);
        } else {
            self.edits.push(e);
        }
        // A failed replay leaves the motions as they were: put the lists back too.
        if let Err(err) = self.replay(!draft) {
            self.draft = before.0;
            self.edits.truncate(before.1);
            return Err(err);
        }
        if !draft {
            self.redo.clear();
        }
        Ok(())
    }

    /// Makes the draft an edit (nothing when there is none): the draft's motion is the
    /// committed one now.
    pub fn commit(&mut self) {
        if let Some(e) = self.draft.take() {
            self.edits.push(e);
            self.redo.clear();
            self.committed = self.current.clone();
        }
    }

    /// Drops the draft.
    pub fn cancel(&mut self) {
        self.draft = None;
        self.current = self.committed.clone();
    }

    pub fn undo(&mut self) -> Result<bool> {
        self.draft = None;
        let Some(e) = self.edits.pop() else {
            return Ok(false);
        };
        self.redo.push(e);
        self.replay(true)?;
        Ok(true)
    }

    pub fn redo(&mut self) -> Result<bool> {
        self.draft = None;
        let Some(e) = self.redo.pop() else {
            return Ok(false);
        };
        self.edits.push(e);
        self.replay(true)?;
        Ok(true)
    }

    /// Writes the committed edits as a new asset at `out` (atomically: see
    /// [`skelgs_fit::edited::write_edited`]).
    pub fn save(&self, asset: &Asset, out: &Path) -> Result<PathBuf> {
        if self.edits.is_empty() {
            bail!("no edit to save");
        }
        skelgs_fit::edited::write_edited(
            asset,
            out,
            &self.committed.motion,
            self.edit_lines(),
            self.committed.times.clone(),
        )
        .with_context(|| format!("saving {}", out.display()))?;
        Ok(out.to_path_buf())
    }
}
