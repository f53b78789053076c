//! The studio server through its own WebSocket and HTTP endpoints, as the page uses them:
//! frames of the asked size, edits that move only the edited joint's subtree, undo that
//! restores a frame exactly, saving, bad messages, and the token off loopback.

mod common;

use std::io::{Read, Write};
use std::net::TcpStream;

use futures_util::{SinkExt, StreamExt};
use skelgs_fit::asset::Asset;
use skelgs_studio::protocol::{
    parse_frame_message, FrameHeader, OrbitView, Reply, View, MAX_MESSAGE_BYTES,
};
use tokio_tungstenite::tungstenite::Message;

type Socket =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

struct Client {
    ws: Socket,
    /// Text replies received while waiting for frames.
    replies: Vec<Reply>,
}

impl Client {
    async fn connect(url: &str) -> Client {
        let (ws, _) = tokio_tungstenite::connect_async(url).await.unwrap();
        let mut c = Client {
            ws,
            replies: Vec::new(),
        };
        match c.reply().await {
            Reply::Hello { .. } => {}
            other => panic!("expected hello first, got {other:?}"),
        }
        c
    }

    async fn send(&mut self, v: serde_json::Value) {
        self.ws
            .send(Message::Text(v.to_string().into()))
            .await
            .unwrap();
    }

    async fn next(&mut self) -> Message {
        tokio::time::timeout(std::time::Duration::from_secs(30), self.ws.next())
            .await
            .expect("the studio answers within 30 s")
            .expect("connection open")
            .unwrap()
    }

    /// The next text reply (frames before it are skipped).
    async fn reply(&mut self) -> Reply {
        loop {
            if let Message::Text(t) = self.next().await {
                return serde_json::from_str(&t).unwrap();
            }
        }
    }

    /// The next frame, keeping the text replies before it.
    async fn frame(&mut self) -> (FrameHeader, Vec<u8>) {
        loop {
            match self.next().await {
                Message::Binary(b) => {
                    let (h, jpeg) = parse_frame_message(&b).unwrap();
                    return (h, jpeg.to_vec());
                }
                Message::Text(t) => self.replies.push(serde_json::from_str(&t).unwrap()),
                _ => {}
            }
        }
    }

    async fn view(&mut self, v: &View) -> (FrameHeader, Vec<u8>) {
        self.send(serde_json::json!({"type": "view", "view": v}))
            .await;
        self.frame().await
    }

    fn errors(&self) -> Vec<String> {
        self.replies
            .iter()
            .filter_map(|r| match r {
                Reply::Error { message } => Some(message.clone()),
                _ => None,
            })
            .collect()
    }
}

fn view(width: u32, height: u32, frame: usize) -> View {
    View {
        frame,
        camera: OrbitView {
            azimuth: 0.0,
            elevation: 0.0,
            distance: 2.2,
            target: [0.0, 0.0, 0.0],
            fov: 40.0,
        },
        width,
        height,
        nonrigid: true,
        joint: Some(1),
    }
}

fn decode(jpeg: &[u8]) -> image::RgbImage {
    image::load_from_memory_with_format(jpeg, image::ImageFormat::Jpeg)
        .unwrap()
        .to_rgb8()
}

/// Joints in the subtree of `j` (itself included).
fn subtree(parents: &[i32], j: usize) -> Vec<bool> {
    let mut inside = vec![false; parents.len()];
    inside[j] = true;
    for k in 0..parents.len() {
        if parents[k] >= 0 && inside[parents[k] as usize] {
            inside[k] = true;
        }
    }
    inside
}

#[test]
fn frames_come_at_the_asked_size_and_edits_move_only_the_subtree() {
    let tmp = tempfile::tempdir().unwrap();
    let asset = common::asset_copy(tmp.path());
    let served = common::serve(common::options(&asset, &tmp.path().join("edited")));
    let parents = served
        .studio
        .scene
        .skeleton
        .as_ref()
        .unwrap()
        .parents
        .clone();
    // A joint with a parent, children and joints outside its subtree.
    let joint = (1..parents.len())
        .find(|&j| {
            let s = subtree(&parents, j);
            s.iter().filter(|&&x| x).count() >= 3 && s.iter().filter(|&&x| !x).count() >= 3
        })
        .expect("a joint with a subtree");
    let inside = subtree(&parents, joint);
    served.runtime.block_on(async {
        let mut c = Client::connect(&served.ws_url()).await;
        for (w, h) in [(96, 64), (33, 120)] {
            let (header, jpeg) = c.view(&view(w, h, 2)).await;
            let img = decode(&jpeg);
            assert_eq!((img.width(), img.height()), (w, h));
            assert_eq!((header.width, header.height, header.frame), (w, h, 2));
            assert_eq!(header.jpeg_bytes, jpeg.len());
        }
        let mut v = view(160, 160, 2);
        v.joint = Some(joint);
        let (before, jpeg_before) = c.view(&v).await;
        let rotation = before.rotation.expect("the picked joint's rotation");
        c.send(serde_json::json!({"type": "edit", "edit": {
            "kind": "rotate", "joint": joint, "frames": [2, 2],
            "degrees": [rotation[0] + 35.0, rotation[1], rotation[2] - 20.0], "window": 0}}))
            .await;
        let (after, jpeg_after) = c.frame().await;
        assert!(c.errors().is_empty(), "{:?}", c.errors());
        // The joints: those of the subtree moved (but the edited joint itself, which
        // turns about its own position), no other did.
        for k in 0..parents.len() {
            let d = ((after.joints[k].x - before.joints[k].x).powi(2)
                + (after.joints[k].y - before.joints[k].y).powi(2))
            .sqrt();
            if inside[k] && k != joint && parents[k] as usize != joint {
                assert!(d > 0.05, "joint {k} of the subtree stayed at {d} px");
            }
            if !inside[k] || k == joint {
                assert_eq!(d, 0.0, "joint {k} outside the subtree moved {d} px");
            }
        }
        let r = after.rotation.unwrap();
        assert!(
            (r[0] - rotation[0] - 35.0).abs() < 0.01 && (r[2] - rotation[2] + 20.0).abs() < 0.01
        );
        assert_ne!(jpeg_before, jpeg_after, "the picture did not change");
        // Another frame is untouched by a window-0 edit.
        let (_, other_before) = c.view(&view(160, 160, 4)).await;
        // Undo restores the frame exactly (same render, same encoder).
        c.send(serde_json::json!({"type": "undo"})).await;
        c.frame().await;
        let (_, undone) = c.view(&v).await;
        assert_eq!(undone, jpeg_before, "undo did not restore the frame");
        c.send(serde_json::json!({"type": "redo"})).await;
        c.frame().await;
        let (_, redone) = c.view(&v).await;
        assert_eq!(redone, jpeg_after, "redo did not bring the edit back");
        let (_, other_after) = c.view(&view(160, 160, 4)).await;
        assert_eq!(other_before, other_after);
        let states: Vec<_> = c
            .replies
            .iter()
            .filter_map(|r| match r {
                Reply::State { state } => Some(state.clone()),
                _ => None,
            })
            .collect();
        let last = states.last().unwrap();
        assert_eq!(last.edits.len(), 1);
        assert!(last.edits[0].starts_with("--rotate "), "{:?}", last.edits);
        assert_eq!(last.keys, vec![2]);
    });
}

/// The exact picture: pixels change only where the subtree's Gaussians are (before or
/// after the edit), nowhere else; this is the frame renderer the server streams.
#[test]
fn an_edit_changes_pixels_only_where_the_subtree_is() {
    use skelgs_studio::protocol::EditRequest;
    let tmp = tempfile::tempdir().unwrap();
    let asset = common::asset_copy(tmp.path());
    let studio = skelgs_studio::open(&common::options(&asset, &tmp.path().join("o"))).unwrap();
    let session = studio.session.as_ref().unwrap();
    let skeleton = studio.scene.skeleton.clone().unwrap();
    // The joint with the largest subtree that is at most half the skeleton, so that the
    // rest of the body (skinned to joints outside it) stays put whichever end the
    // extraction rooted the skeleton at.
    let joint = (1..skeleton.len())
        .max_by_key(|&j| {
            let size = subtree(&skeleton.parents, j).iter().filter(|&&x| x).count();
            size * (2 * size <= skeleton.len()) as usize
        })
        .unwrap();
    let v = view(128, 128, 3);
    let mut r = skelgs_studio::render::FrameRenderer::default();
    let before_motion = session.lock().unwrap().current();
    r.draw(&studio.scene, &before_motion, &v).unwrap();
    let before = r.rendered().to_vec();
    session
        .lock()
        .unwrap()
        .edit(
            &EditRequest::Turn {
                joint,
                frames: [3, 3],
                at: 3,
                axis: [0.0, 0.0, 1.0],
                degrees: 40.0,
                window: 0,
            },
            false,
        )
        .unwrap();
    let after_motion = session.lock().unwrap().current();
    r.draw(&studio.scene, &after_motion, &v).unwrap();
    let after = r.rendered().to_vec();
    // Where the Gaussians that moved are, before and after: render only them.
    let moved = |a: &skelgs_core::Gaussians, b: &skelgs_core::Gaussians| -> Vec<usize> {
        (0..a.len())
            .filter(|&i| a.means[3 * i..3 * i + 3] != b.means[3 * i..3 * i + 3])
            .collect()
    };
    let field = |c: &skelgs_studio::session::Current| Some(c.field_time[3]);
    let ga = studio
        .scene
        .animator
        .posed(Some(&before_motion.motion), 3, field(&before_motion));
    let gb = studio
        .scene
        .animator
        .posed(Some(&after_motion.motion), 3, field(&after_motion));
    let which = moved(&ga, &gb);
    assert!(
        !which.is_empty() && which.len() < ga.len(),
        "{} of {} moved",
        which.len(),
        ga.len()
    );
    let cam = skelgs_studio::render::camera_of(&v.camera, v.width, v.height).unwrap();
    let mut footprint = vec![false; 128 * 128];
    for g in [&ga, &gb] {
        let mut only = g.clone();
        for i in 0..g.len() {
            if !which.contains(&i) {
                only.opacity_logits[i] = -30.0;
            }
        }
        let mut rr = skelgs_render::Rasterizer::new();
        rr.forward(&only, &cam, glam::Vec3::ONE);
        for (f, &a) in footprint.iter_mut().zip(&rr.rendered.alpha) {
            *f |= a > 1e-4;
        }
    }
    let mut changed_inside = 0;
    for p in 0..128 * 128 {
        let d = (0..3)
            .map(|c| (after[3 * p + c] - before[3 * p + c]).abs())
            .fold(0.0, f32::max);
        if footprint[p] {
            changed_inside += (d > 0.05) as usize;
        } else {
            assert!(d < 1e-3, "pixel {p} outside the subtree changed by {d}");
        }
    }
    assert!(changed_inside > 20, "only {changed_inside} pixels changed");
}

#[test]
fn save_writes_a_checked_asset_changed_only_at_the_edited_joint_and_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let asset = common::asset_copy(tmp.path());
    let out = tmp.path().join("edited");
    let served = common::serve(common::options(&asset, &out));
    served.runtime.block_on(async {
        let mut c = Client::connect(&served.ws_url()).await;
        c.view(&view(64, 64, 1)).await;
        // A drag: drafts, then a commit; the drafts leave no edit behind.
        for deg in [5.0, 10.0, 25.0] {
            c.send(serde_json::json!({"type": "edit", "draft": true, "edit": {
                "kind": "turn", "joint": 2, "frames": [1, 3], "at": 1,
                "axis": [0.0, 1.0, 0.0], "degrees": deg, "window": 1}}))
                .await;
        }
        c.send(serde_json::json!({"type": "commit"})).await;
        c.send(serde_json::json!({"type": "save"})).await;
        loop {
            match c.reply().await {
                Reply::Saved { path, .. } => {
                    assert_eq!(std::path::Path::new(&path), out);
                    break;
                }
                Reply::Error { message } => panic!("{message}"),
                _ => {}
            }
        }
    });
    let original = Asset::open(&asset).unwrap();
    let edited = Asset::open(&out).unwrap();
    let (m0, m1) = (
        original.motion().unwrap().unwrap(),
        edited.motion().unwrap().unwrap(),
    );
    let skeleton = original.skeleton().unwrap().unwrap();
    let m0 = m0.baked(&skeleton);
    assert_eq!(m0.frames, m1.frames);
    for t in 0..m0.frames {
        for j in 0..skeleton.len() {
            let same = m0.rotation(t, j).dot(m1.rotation(t, j)).abs() > 1.0 - 1e-6;
            let edited_here = j == 2 && (0..=4).contains(&t);
            assert_eq!(!same, edited_here, "frame {t}, joint {j}");
        }
    }
    let info = edited.manifest.motion.unwrap();
    assert_eq!(info.edits.len(), 1, "{:?}", info.edits);
    assert!(info.edits[0].contains("--window 1"), "{:?}", info.edits);
    // The input is untouched.
    assert_eq!(
        std::fs::read(asset.join("asset.json")).unwrap(),
        std::fs::read(common::fitted().1.join("asset.json")).unwrap()
    );
}

#[test]
fn saving_over_the_input_asks_twice() {
    let tmp = tempfile::tempdir().unwrap();
    let asset = common::asset_copy(tmp.path());
    let served = common::serve(common::options(&asset, &asset));
    let before = std::fs::read(asset.join("asset.json")).unwrap();
    served.runtime.block_on(async {
        let mut c = Client::connect(&served.ws_url()).await;
        c.send(serde_json::json!({"type": "edit", "edit": {
            "kind": "translate", "frames": [0, 5], "offset": [0.1, 0.0, 0.0], "window": 0}}))
            .await;
        c.send(serde_json::json!({"type": "save"})).await;
        loop {
            match c.reply().await {
                Reply::Confirm { message } => {
                    assert!(message.contains("overwrites the input"), "{message}");
                    break;
                }
                Reply::Saved { .. } => panic!("saved over the input without confirmation"),
                _ => {}
            }
        }
        assert_eq!(std::fs::read(asset.join("asset.json")).unwrap(), before);
        c.send(serde_json::json!({"type": "save", "overwrite": true}))
            .await;
        loop {
            if let Reply::Saved { .. } = c.reply().await {
                break;
            }
        }
    });
    let saved = Asset::open(&asset).unwrap();
    assert_eq!(saved.motion().unwrap().unwrap().root_translation(3).x, 0.1);
}

#[test]
fn bad_messages_get_an_error_and_the_session_survives() {
    let tmp = tempfile::tempdir().unwrap();
    let asset = common::asset_copy(tmp.path());
    let served = common::serve(common::options(&asset, &tmp.path().join("o")));
    served.runtime.block_on(async {
        let mut c = Client::connect(&served.ws_url()).await;
        let bad = [
            "not json".to_string(),
            r#"{"type": "explode"}"#.to_string(),
            r#"{"type": "view", "view": {"frame": 0}}"#.to_string(),
            serde_json::json!({"type": "view", "view": view(1, 64, 0)}).to_string(),
            serde_json::json!({"type": "view", "view": view(100000, 64, 0)}).to_string(),
            r#"{"type": "edit", "edit": {"kind": "rotate", "joint": 999, "frames": [0, 0], "degrees": [1, 2, 3], "window": 0}}"#.to_string(),
            r#"{"type": "edit", "edit": {"kind": "rotate", "joint": 1, "frames": [0, 99], "degrees": [1, 2, 3], "window": 0}}"#.to_string(),
            r#"{"type": "edit", "edit": {"kind": "rotate", "joint": 1, "frames": [0, 0], "degrees": [1e30, 2, 3], "window": 0}}"#.to_string(),
            r#"{"type": "edit", "edit": {"kind": "speed", "factor": -1}}"#.to_string(),
            r#"{"type": "edit", "edit": {"kind": "loop", "count": 1000000000}}"#.to_string(),
            r#"{"type": "edit", "edit": {"kind": "translate", "frames": [0, 0], "offset": [0, 0, 0], "window": 99999999}}"#.to_string(),
            format!(r#"{{"type": "commit", "pad": "{}"}}"#, "x".repeat(MAX_MESSAGE_BYTES)),
        ];
        for b in &bad {
            c.ws.send(Message::Text(b.clone().into())).await.unwrap();
            loop {
                match c.reply().await {
                    Reply::Error { .. } => break,
                    Reply::State { state } => {
                        assert!(state.edits.is_empty(), "a bad edit was kept: {b}");
                    }
                    other => panic!("{b}: expected an error, got {other:?}"),
                }
            }
        }
        c.ws.send(Message::Binary(vec![1, 2, 3].into())).await.unwrap();
        assert!(matches!(c.reply().await, Reply::Error { .. }));
        // Still serving, with no edit made.
        let (h, jpeg) = c.view(&view(48, 40, 1)).await;
        assert_eq!((h.width, h.height), (48, 40));
        assert_eq!(decode(&jpeg).dimensions(), (48, 40));
    });
}

/// A joint the skeleton lacks and a field no message of its type has are answered with
/// an error naming them (they were ignored: a `reverse` edit with `joint: 9999` reversed
/// the clip, a view picking joint 9999 rendered with none picked), and change nothing.
#[test]
fn a_joint_or_field_that_does_not_exist_is_named_in_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let asset = common::asset_copy(tmp.path());
    let served = common::serve(common::options(&asset, &tmp.path().join("o")));
    let joints = served.studio.scene.skeleton.as_ref().unwrap().len();
    let mut picked = serde_json::to_value(view(48, 40, 1)).unwrap();
    picked["joint"] = 9999.into();
    let mut zoom = serde_json::to_value(view(48, 40, 1)).unwrap();
    zoom["zoom"] = 2.into();
    let cases = [
        (
            serde_json::json!({"type": "view", "view": picked}),
            format!("view: joint 9999 is not one of the skeleton's {joints}"),
        ),
        (
            serde_json::json!({"type": "edit", "edit": {"kind": "rotate", "joint": 9999,
                "frames": [0, 0], "degrees": [1, 2, 3], "window": 0}}),
            format!("joint 9999 is not one of the skeleton's {joints}"),
        ),
        (
            serde_json::json!({"type": "edit", "edit": {"kind": "reverse", "joint": 9999}}),
            "unknown field `joint`".to_string(),
        ),
        (
            serde_json::json!({"type": "edit", "edit": {"kind": "speed", "factor": 2,
                "joint": 9999}}),
            "unknown field `joint`".to_string(),
        ),
        (
            serde_json::json!({"type": "edit", "edit": {"kind": "reverse"}, "joint": 9999}),
            "unknown field `joint`".to_string(),
        ),
        (
            serde_json::json!({"type": "view", "view": zoom}),
            "unknown field `zoom`".to_string(),
        ),
        (
            serde_json::json!({"type": "undo", "steps": 3}),
            "unknown field `steps`".to_string(),
        ),
    ];
    served.runtime.block_on(async {
        let mut c = Client::connect(&served.ws_url()).await;
        for (message, expected) in &cases {
            c.send(message.clone()).await;
            loop {
                match c.reply().await {
                    Reply::Error { message: m } => {
                        assert!(m.contains(expected.as_str()), "{message}: {m}");
                        break;
                    }
                    Reply::State { state } => {
                        assert!(state.edits.is_empty(), "{message} made an edit");
                    }
                    other => panic!("{message}: expected an error, got {other:?}"),
                }
            }
        }
        // A key given twice is refused too (serde_json alone keeps the last).
        c.ws.send(Message::Text(
            r#"{"type": "edit", "edit": {"kind": "speed", "factor": 2, "factor": 0.5}}"#.into(),
        ))
        .await
        .unwrap();
        match c.reply().await {
            Reply::Error { message } => assert!(message.contains("factor"), "{message}"),
            other => panic!("a duplicated key: expected an error, got {other:?}"),
        }
        // The session is as it was: no edit, the clip's length, frames still come.
        let (h, _) = c.view(&view(48, 40, 1)).await;
        assert_eq!((h.frames, h.width), (common::FRAMES, 48));
        assert!(h.rotation.is_some(), "the valid view's joint is picked");
    });
}

fn http_status(addr: std::net::SocketAddr, path: &str) -> u16 {
    let mut s = TcpStream::connect(addr).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nConnection: Upgrade\r\n\r\n"
    )
    .unwrap();
    // A WebSocket upgrade stays open: read the status line, then stop.
    s.set_read_timeout(Some(std::time::Duration::from_secs(5)))
        .unwrap();
    let mut bytes = Vec::new();
    let mut buf = [0u8; 256];
    while !bytes.windows(2).any(|w| w == b"\r\n") {
        match s.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => bytes.extend_from_slice(&buf[..n]),
        }
    }
    String::from_utf8_lossy(&bytes)
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0)
}

#[test]
fn off_loopback_every_request_needs_the_token() {
    let tmp = tempfile::tempdir().unwrap();
    let asset = common::asset_copy(tmp.path());
    let mut options = common::options(&asset, &tmp.path().join("o"));
    options.host = std::net::Ipv4Addr::UNSPECIFIED.into();
    let served = common::serve(options);
    let token = served.studio.token.clone().expect("a token off loopback");
    assert_eq!(token.len(), 32);
    let addr = std::net::SocketAddr::from(([127, 0, 0, 1], served.addr.port()));
    for path in [
        "/",
        "/studio.js",
        "/studio.css",
        "/ws",
        "/reference/0",
        "/export/motion.bvh",
    ] {
        assert_eq!(http_status(addr, path), 403, "{path} without the token");
        assert_eq!(
            http_status(addr, &format!("{path}?token=0123")),
            403,
            "{path} with a wrong token"
        );
        let with = http_status(addr, &format!("{path}?token={token}"));
        assert!(with == 200 || with == 101, "{path} with the token: {with}");
    }
    // On loopback, no token is asked.
    let local = common::serve(common::options(&asset, &tmp.path().join("o2")));
    assert!(local.studio.token.is_none());
    assert_eq!(http_status(local.addr, "/"), 200);
}

/// A whole HTTP/1.1 GET: (status, body).
fn http_get(addr: std::net::SocketAddr, path: &str) -> (u16, Vec<u8>) {
    let mut s = TcpStream::connect(addr).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut reply = Vec::new();
    s.read_to_end(&mut reply).unwrap();
    let split = reply.windows(4).position(|w| w == b"\r\n\r\n").unwrap();
    let head = String::from_utf8_lossy(&reply[..split]).to_string();
    let status = head.split_whitespace().nth(1).unwrap().parse().unwrap();
    let mut body = reply[split + 4..].to_vec();
    if head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked")
    {
        // Undo the chunking: size line, data, CRLF, until the zero chunk.
        let (mut out, mut rest) = (Vec::new(), &body[..]);
        loop {
            let line = rest.windows(2).position(|w| w == b"\r\n").unwrap();
            let n = usize::from_str_radix(std::str::from_utf8(&rest[..line]).unwrap().trim(), 16)
                .unwrap();
            if n == 0 {
                break;
            }
            out.extend_from_slice(&rest[line + 2..line + 2 + n]);
            rest = &rest[line + 4 + n..];
        }
        body = out;
    }
    (status, body)
}

#[test]
fn the_downloads_carry_the_edited_motion() {
    let tmp = tempfile::tempdir().unwrap();
    let asset = common::asset_copy(tmp.path());
    let served = common::serve(common::options(&asset, &tmp.path().join("o")));
    let skeleton = served.studio.scene.skeleton.clone().unwrap();
    let (status, original) = http_get(served.addr, "/export/motion.bvh");
    assert_eq!(status, 200);
    served.runtime.block_on(async {
        let mut c = Client::connect(&served.ws_url()).await;
        c.send(serde_json::json!({"type": "edit", "edit": {
            "kind": "rotate", "joint": 1, "frames": [2, 2], "degrees": [0.0, 60.0, 0.0], "window": 0}}))
            .await;
        match c.reply().await {
            Reply::State { state } => assert_eq!(state.edits.len(), 1),
            other => panic!("{other:?}"),
        }
    });
    let (status, edited) = http_get(served.addr, "/export/motion.bvh");
    assert_eq!(status, 200);
    let (a, b) = (
        skelgs_rig::bvh::parse(std::str::from_utf8(&original).unwrap()).unwrap(),
        skelgs_rig::bvh::parse(std::str::from_utf8(&edited).unwrap()).unwrap(),
    );
    assert_eq!((a.frames(), b.frames()), (common::FRAMES, common::FRAMES));
    let joint = b
        .names
        .iter()
        .position(|n| *n == skeleton.names[1])
        .unwrap();
    for t in 0..common::FRAMES {
        let same = a.rotation(t, joint).dot(b.rotation(t, joint)).abs() > 1.0 - 1e-5;
        assert_eq!(same, t != 2, "frame {t}");
    }
    let (status, glb) = http_get(served.addr, "/export/motion.glb");
    assert_eq!(status, 200);
    assert_eq!(&glb[..4], b"glTF");
    assert_eq!(http_get(served.addr, "/export/other.txt").0, 404);
}
