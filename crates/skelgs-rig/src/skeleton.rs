//! The skeleton type and the rig JSON of `docs/formats.md` ("Rig JSON"): joints listed
//! parents first, exactly one root, positions in world space in the rest (canonical)
//! pose.

use std::path::Path;

use glam::Vec3;
use serde::{Deserialize, Serialize};
use skelgs_core::io;

use crate::limits::{MAX_COORDINATE, MAX_JOINTS, MAX_TEXT_BYTES};
use crate::RigError;

/// A kinematic tree in its rest pose.
#[derive(Clone, Debug, PartialEq)]
pub struct Skeleton {
    pub names: Vec<String>,
    /// Parent per joint, −1 for the root; parents come before their children.
    pub parents: Vec<i32>,
    pub positions: Vec<Vec3>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct JointJson {
    name: String,
    parent: i64,
    position: [f64; 3],
}

#[derive(Serialize, Deserialize)]
struct RigJson {
    joints: Vec<JointJson>,
}

impl Skeleton {
    pub fn len(&self) -> usize {
        self.names.len()
    }

    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }

    pub fn children(&self, j: usize) -> impl Iterator<Item = usize> + '_ {
        (0..self.len()).filter(move |&c| self.parents[c] == j as i32)
    }

    /// `(child, parent)` for every bone.
    pub fn bones(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        (0..self.len())
            .filter(|&j| self.parents[j] >= 0)
            .map(|j| (j, self.parents[j] as usize))
    }

    /// Builds a skeleton from joints in any order: checks parents, detects cycles and
    /// several roots, and reorders parents first.
    pub fn from_unordered(
        names: Vec<String>,
        parents: Vec<i32>,
        positions: Vec<Vec3>,
        origin: &str,
    ) -> Result<Skeleton, RigError> {
        let bad = |message: String| RigError::Invalid {
            origin: origin.to_string(),
            message,
        };
        let n = names.len();
        if n == 0 {
            return Err(bad("the rig has no joints".into()));
        }
        if parents.len() != n || positions.len() != n {
            return Err(bad(format!(
                "{n} names, {} parents and {} positions",
                parents.len(),
                positions.len()
            )));
        }
        if n > MAX_JOINTS {
            return Err(bad(format!(
                "the rig has {n} joints, more than {}",
                crate::limit!(MAX_JOINTS)
            )));
        }
        let mut seen = std::collections::HashSet::new();
        for (j, name) in names.iter().enumerate() {
            if name.is_empty() {
                return Err(bad(format!("joint {j} has an empty name")));
            }
            // A line break or other control character would break the text formats a
            // name is written into (BVH lines, logs); any other character is kept.
            if let Some(c) = name.chars().find(|c| c.is_control()) {
                return Err(bad(format!(
                    "joint {j} \"{}\" has the control character U+{:04X} in its name; joint names must be printable",
                    name.escape_debug(),
                    c as u32
                )));
            }
            if !seen.insert(name.as_str()) {
                return Err(bad(format!("joint name \"{name}\" is used twice")));
            }
        }
        for (j, p) in positions.iter().enumerate() {
            if !p.is_finite() {
                return Err(bad(format!(
                    "joint \"{}\" has a non-finite position {p}",
                    names[j]
                )));
            }
            if p.abs().max_element() > MAX_COORDINATE {
                return Err(bad(format!(
                    "joint \"{}\" has the position {p}, beyond {}",
                    names[j],
                    crate::limit!(MAX_COORDINATE)
                )));
            }
        }
        for (j, &p) in parents.iter().enumerate() {
            if p < -1 {
                return Err(bad(format!(
                    "joint \"{}\" has parent {p}: a parent is a joint index 0..={} or -1 for the root, never below -1",
                    names[j],
                    n - 1
                )));
            }
            if p >= n as i32 {
                return Err(bad(format!(
                    "joint \"{}\" has parent {p}, which does not exist (joints 0..={})",
                    names[j],
                    n - 1
                )));
            }
            if p == j as i32 {
                return Err(bad(format!("joint \"{}\" is its own parent", names[j])));
            }
        }
        let roots: Vec<&str> = (0..n)
            .filter(|&j| parents[j] == -1)
            .map(|j| names[j].as_str())
            .collect();
        if roots.len() != 1 {
            return Err(bad(match roots.len() {
                0 => "the rig has no root (every joint has a parent: there is a cycle)".into(),
                k => format!(
                    "the rig has {k} roots ({}); exactly one is required",
                    roots.join(", ")
                ),
            }));
        }
        // Parents first: breadth-first from the root; joints never reached sit on a cycle.
        let mut order = vec![(0..n).find(|&j| parents[j] == -1).expect("one root")];
        let mut head = 0;
        while head < order.len() {
            let j = order[head] as i32;
            order.extend((0..n).filter(|&c| parents[c] == j));
            head += 1;
        }
        if order.len() != n {
            let stuck: Vec<&str> = (0..n)
                .filter(|j| !order.contains(j))
                .map(|j| names[j].as_str())
                .collect();
            return Err(bad(format!(
                "the parents of {} form a cycle",
                stuck.join(", ")
            )));
        }
        for (j, &p) in parents.iter().enumerate() {
            if p >= 0 {
                let (a, b) = (positions[j], positions[p as usize]);
                if (a - b).length() <= 1e-7 * a.abs().max_element().max(1.0) {
                    return Err(bad(format!(
                        "joint \"{}\" is at the same position as its parent \"{}\" ({a}): a bone needs a length",
                        names[j], names[p as usize]
                    )));
                }
            }
        }
        let mut new_index = vec![0usize; n];
        for (new, &old) in order.iter().enumerate() {
            new_index[old] = new;
        }
        Ok(Skeleton {
            names: order.iter().map(|&j| names[j].clone()).collect(),
            parents: order
                .iter()
                .map(|&j| {
                    if parents[j] < 0 {
                        -1
                    } else {
                        new_index[parents[j] as usize] as i32
                    }
                })
                .collect(),
            positions: order.iter().map(|&j| positions[j]).collect(),
        })
    }

    /// The rig JSON value (`docs/formats.md`).
    pub fn to_json(&self) -> serde_json::Value {
        let joints: Vec<JointJson> = (0..self.len())
            .map(|j| JointJson {
                name: self.names[j].clone(),
                parent: self.parents[j] as i64,
                position: self.positions[j].as_dvec3().to_array(),
            })
            .collect();
        serde_json::to_value(RigJson { joints }).expect("serialisable")
    }

    /// Parses a rig JSON value (`docs/formats.md`; `origin` names it in errors).
    pub fn from_json(value: &serde_json::Value, origin: &str) -> Result<Skeleton, RigError> {
        let bad = |message: String| RigError::Invalid {
            origin: origin.to_string(),
            message: format!("not a rig JSON: {message}"),
        };
        // Joint by joint, so an error names the joint (serde's names only the field).
        let Some(list) = value.get("joints") else {
            return Err(bad("expected an object with a \"joints\" list".into()));
        };
        let list = list.as_array().ok_or_else(|| {
            let kind = match list {
                serde_json::Value::Object(_) => "an object",
                serde_json::Value::String(_) => "a string",
                serde_json::Value::Number(_) => "a number",
                serde_json::Value::Bool(_) => "a boolean",
                _ => "null",
            };
            bad(format!("\"joints\" is {kind}, not a list"))
        })?;
        let mut joints = Vec::with_capacity(list.len());
        for (k, j) in list.iter().enumerate() {
            joints.push(JointJson::deserialize(j).map_err(|e| bad(format!("joints[{k}]: {e}")))?);
        }
        let rig = RigJson { joints };
        let parents: Result<Vec<i32>, RigError> = rig
            .joints
            .iter()
            .map(|j| {
                i32::try_from(j.parent).map_err(|_| RigError::Invalid {
                    origin: origin.to_string(),
                    message: format!(
                        "joint \"{}\" has parent {}, which does not exist (a parent is a joint index or -1)",
                        j.name.escape_debug(),
                        j.parent
                    ),
                })
            })
            .collect();
        Skeleton::from_unordered(
            rig.joints.iter().map(|j| j.name.clone()).collect(),
            parents?,
            rig.joints
                .iter()
                .map(|j| Vec3::from_array(j.position.map(|v| v as f32)))
                .collect(),
            origin,
        )
    }

    pub fn load_json(path: &Path) -> Result<Skeleton, RigError> {
        let bytes = crate::read_limited(path, MAX_TEXT_BYTES, "MAX_TEXT_BYTES")?;
        let value: serde_json::Value =
            serde_json::from_slice(&bytes).map_err(|e| RigError::Invalid {
                origin: path.display().to_string(),
                message: format!("invalid JSON: {e}"),
            })?;
        Skeleton::from_json(&value, &path.display().to_string())
    }

    pub fn save_json(&self, path: &Path) -> Result<(), RigError> {
        let text = serde_json::to_string_pretty(&self.to_json()).expect("serialisable");
        io::write_atomic(path, text.as_bytes())?;
        Ok(())
    }

    /// Axis-aligned bounds of the joints.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        self.positions
            .iter()
            .fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(*p), hi.max(*p))
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn json_round_trip_and_reordering() {
        let s = Skeleton::from_unordered(
            names(&["hand", "root", "arm"]),
            vec![2, -1, 1],
            vec![Vec3::X * 2.0, Vec3::ZERO, Vec3::X],
            "test",
        )
        .unwrap();
        assert_eq!(s.names, names(&["root", "arm", "hand"]));
        assert_eq!(s.parents, vec![-1, 0, 1]);
        let back = Skeleton::from_json(&s.to_json(), "json").unwrap();
        assert_eq!(back, s);
    }

    #[test]
    fn bad_rigs_are_named() {
        let p = vec![Vec3::ZERO; 3];
        let err = |parents: Vec<i32>, pos: Vec<Vec3>| {
            Skeleton::from_unordered(names(&["a", "b", "c"]), parents, pos, "rig.json")
                .unwrap_err()
                .to_string()
        };
        assert!(err(vec![-1, 2, 1], p.clone()).contains("the parents of b, c form a cycle"));
        assert!(err(vec![-1, 0, 7], p.clone())
            .contains("joint \"c\" has parent 7, which does not exist"));
        assert!(err(vec![-1, -1, 0], p.clone()).contains("2 roots (a, b)"));
        assert!(err(vec![1, 2, 0], p.clone()).contains("no root"));
        assert!(err(vec![-1, 0, 0], vec![Vec3::ZERO, Vec3::NAN, Vec3::ZERO]).contains("non-finite"));
        let e = Skeleton::from_unordered(vec![], vec![], vec![], "empty.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("empty.json") && e.contains("no joints"), "{e}");
        let e = Skeleton::from_json(
            &serde_json::json!({"joints": [{"name": "a", "parent": -1}]}),
            "r.json",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("missing field `position`"), "{e}");
    }
}
