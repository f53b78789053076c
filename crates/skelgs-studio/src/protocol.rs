//! The messages between the page and the server, over one WebSocket (docs/studio.md).
//!
//! The page sends JSON text messages ([`Request`]); the server answers with JSON text
//! messages ([`Reply`]) and, for each rendered frame, one binary message: a 4-byte
//! little-endian length, that many bytes of JSON ([`FrameHeader`]), then the JPEG.

use serde::{Deserialize, Serialize};

/// The largest message the server reads (bytes).
pub const MAX_MESSAGE_BYTES: usize = 16 * 1024;
/// Messages per second a connection may send; more are answered with an error.
pub const MAX_MESSAGES_PER_SECOND: u32 = 400;
/// The largest picture the server renders, per side (device pixels).
pub const MAX_SIDE: u32 = 4096;
/// The smallest.
pub const MIN_SIDE: u32 = 16;
/// The largest edit window (frames) a request may ask for.
pub const MAX_WINDOW: usize = 10_000;

/// An orbit camera about `target`: azimuth and elevation in degrees, distance in world
/// units, vertical field of view in degrees.
#[derive(Clone, Copy, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct OrbitView {
    pub azimuth: f32,
    pub elevation: f32,
    pub distance: f32,
    pub target: [f32; 3],
    pub fov: f32,
}

/// What the page shows: everything a render needs, sent whole on every change.
#[derive(Clone, Copy, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct View {
    pub frame: usize,
    pub camera: OrbitView,
    /// Canvas size in device pixels (CSS size × devicePixelRatio).
    pub width: u32,
    pub height: u32,
    /// Whether the non-rigid field is applied.
    pub nonrigid: bool,
    /// The picked joint: its local rotation comes back in the frame header.
    pub joint: Option<usize>,
}

/// An edit as the page asks for it. Frames are inclusive `[first, last]`.
#[derive(Clone, Copy, Debug, PartialEq, Deserialize, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum EditRequest {
    /// Set a joint's local rotation to XYZ Euler degrees (the sliders).
    Rotate {
        joint: usize,
        frames: [usize; 2],
        degrees: [f32; 3],
        window: usize,
    },
    /// Turn a joint about a world axis by `degrees`, from its committed rotation at
    /// frame `at` (the ring gizmo: the axis is the view direction).
    Turn {
        joint: usize,
        frames: [usize; 2],
        at: usize,
        axis: [f32; 3],
        degrees: f32,
        window: usize,
    },
    /// Set the root translation (offset from the rest pose).
    Translate {
        frames: [usize; 2],
        offset: [f32; 3],
        window: usize,
    },
    Trim {
        first: usize,
        last: usize,
    },
    Speed {
        factor: f32,
    },
    /// (An empty struct, like the requests without fields: serde's internally tagged unit
    /// variants ignore unknown fields, which `deny_unknown_fields` refuses on structs.)
    Reverse {},
    Loop {
        count: usize,
    },
}

impl EditRequest {
    /// Bounds that hold whatever the clip: an edit window no larger than [`MAX_WINDOW`].
    pub fn check(&self) -> Result<(), String> {
        let window = match self {
            EditRequest::Rotate { window, .. }
            | EditRequest::Turn { window, .. }
            | EditRequest::Translate { window, .. } => *window,
            _ => 0,
        };
        if window > MAX_WINDOW {
            return Err(format!("window {window} is more than {MAX_WINDOW} frames"));
        }
        Ok(())
    }
}

#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum Request {
    /// Render this view (supersedes any view not yet rendered).
    View {
        view: View,
    },
    /// Start or stop playback at the clip's frame rate, from the view's frame.
    Play {
        playing: bool,
    },
    /// An edit; `draft` replaces the previous draft (a drag in progress) and is not
    /// committed until `commit`.
    Edit {
        edit: EditRequest,
        #[serde(default)]
        draft: bool,
    },
    // Empty structs rather than unit variants, as `EditRequest::Reverse`.
    Commit {},
    Cancel {},
    Undo {},
    Redo {},
    /// Save the edited asset to the output folder fixed at start. When that is the
    /// input asset, the first request is answered with `confirm` and only a second one
    /// with `overwrite: true` writes.
    Save {
        #[serde(default)]
        overwrite: bool,
    },
}

impl Request {
    /// A message from the page, read strictly: a key given twice, a field no request of
    /// its type has (a `joint` on a `reverse` edit) and nesting deeper than the manifests
    /// allow are errors, not ignored.
    pub fn parse(text: &str) -> Result<Request, String> {
        let value = skelgs_core::json::parse(text.as_bytes()).map_err(|e| e.to_string())?;
        serde_json::from_value(value).map_err(|e| e.to_string())
    }
}

/// A joint of the skeleton, for the tree list.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct JointInfo {
    pub name: String,
    pub parent: Option<usize>,
}

/// The edit list and what undo/redo can do.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EditState {
    pub frames: usize,
    pub edits: Vec<String>,
    pub draft: Option<String>,
    pub can_undo: bool,
    pub can_redo: bool,
    pub keys: Vec<usize>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Reply {
    /// Sent once on connecting.
    Hello {
        asset: String,
        joints: Vec<JointInfo>,
        fps: f32,
        gaussians: usize,
        editable: bool,
        nonrigid: bool,
        dataset: bool,
        /// Centre and radius of the Gaussians at the canonical frame (for framing).
        centre: [f32; 3],
        radius: f32,
        /// Where `save` writes.
        out: String,
        state: EditState,
    },
    State {
        state: EditState,
    },
    Saved {
        path: String,
        message: String,
    },
    /// Saving would overwrite the input: ask again with `overwrite: true`.
    Confirm {
        message: String,
    },
    Error {
        message: String,
    },
}

/// A joint on the picture: pixel position, depth (camera z; negative or zero: behind).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct JointPixel {
    pub x: f32,
    pub y: f32,
    pub depth: f32,
}

/// The JSON before each frame's JPEG.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FrameHeader {
    /// Number of this frame on the connection.
    pub seq: u64,
    pub frame: usize,
    pub frames: usize,
    pub width: u32,
    pub height: u32,
    pub playing: bool,
    pub joints: Vec<JointPixel>,
    /// The picked joint's local rotation at this frame, XYZ Euler degrees.
    pub rotation: Option<[f32; 3]>,
    /// The root translation at this frame.
    pub root: [f32; 3],
    pub pose_ms: f64,
    pub render_ms: f64,
    pub encode_ms: f64,
    pub jpeg_bytes: usize,
}

/// A binary frame message: length-prefixed header JSON, then the JPEG.
pub fn frame_message(header: &FrameHeader, jpeg: &[u8]) -> Vec<u8> {
    let json = serde_json::to_vec(header).expect("serialisable");
    let mut out = Vec::with_capacity(4 + json.len() + jpeg.len());
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(jpeg);
    out
}

/// The header and JPEG of a binary frame message.
pub fn parse_frame_message(bytes: &[u8]) -> Result<(FrameHeader, &[u8]), String> {
    let len = bytes
        .get(..4)
        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
        .ok_or("frame message shorter than its length prefix")?;
    let json = bytes
        .get(4..4 + len)
        .ok_or("frame message shorter than its header")?;
    let header = serde_json::from_slice(json).map_err(|e| format!("frame header: {e}"))?;
    Ok((header, &bytes[4 + len..]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view_json() -> serde_json::Value {
        serde_json::json!({"frame": 0, "width": 64, "height": 64, "nonrigid": true,
            "joint": null, "camera": {"azimuth": 0, "elevation": 0, "distance": 2,
            "target": [0, 0, 0], "fov": 40}})
    }

    #[test]
    fn a_field_no_request_has_is_refused_not_ignored() {
        let mut view_extra = view_json();
        view_extra["zoom"] = 2.into();
        let mut camera_extra = view_json();
        camera_extra["camera"]["roll"] = 5.into();
        let bad = [
            r#"{"type": "edit", "edit": {"kind": "reverse", "joint": 9999}}"#.to_string(),
            r#"{"type": "edit", "edit": {"kind": "speed", "factor": 2, "joint": 9999}}"#.into(),
            r#"{"type": "edit", "edit": {"kind": "speed", "factor": 2}, "joint": 9999}"#.into(),
            r#"{"type": "edit", "edit": {"kind": "rotate", "joint": 1, "frames": [0, 0], "degrees": [1, 2, 3], "window": 0, "axis": [1, 0, 0]}}"#.into(),
            r#"{"type": "commit", "joint": 1}"#.into(),
            r#"{"type": "undo", "steps": 3}"#.into(),
            r#"{"type": "play", "playing": true, "speed": 2}"#.into(),
            serde_json::json!({"type": "view", "view": view_extra}).to_string(),
            serde_json::json!({"type": "view", "view": camera_extra}).to_string(),
            serde_json::json!({"type": "view", "view": view_json(), "joint": 3}).to_string(),
            // A key twice: serde_json alone would keep the last.
            r#"{"type": "edit", "edit": {"kind": "speed", "factor": 2, "factor": 0.5}}"#.into(),
            r#"{"type": "play", "type": "undo", "playing": true}"#.into(),
        ];
        let accepted: Vec<&String> = bad.iter().filter(|t| Request::parse(t).is_ok()).collect();
        assert!(accepted.is_empty(), "accepted {accepted:#?}");
        let good = [
            r#"{"type": "edit", "edit": {"kind": "reverse"}}"#.to_string(),
            r#"{"type": "edit", "edit": {"kind": "speed", "factor": 2}, "draft": true}"#.into(),
            r#"{"type": "commit"}"#.into(),
            serde_json::json!({"type": "view", "view": view_json()}).to_string(),
        ];
        for text in &good {
            Request::parse(text).unwrap_or_else(|e| panic!("{text}: {e}"));
        }
    }

    #[test]
    fn the_error_names_the_unknown_field() {
        let e = Request::parse(
            r#"{"type": "edit", "edit": {"kind": "speed", "factor": 2, "joint": 9999}}"#,
        )
        .unwrap_err();
        assert!(e.contains("joint"), "{e}");
    }
}
