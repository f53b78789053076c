//! `skelgs bench studio`: a studio served on loopback and driven by a WebSocket client,
//! as the page drives it: latency from a message to its frame, playback rate, bytes.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use futures_util::{SinkExt, StreamExt};
use tokio_tungstenite::tungstenite::Message;

use crate::protocol::{parse_frame_message, FrameHeader, OrbitView, Reply, View};
use crate::server::{bind, open, serve, Options};

pub struct BenchReport {
    pub gaussians: usize,
    pub width: u32,
    pub height: u32,
    /// Milliseconds from a message to its frame arriving, sorted.
    pub orbit_ms: Vec<f64>,
    pub rotate_ms: Vec<f64>,
    pub playback_fps: f64,
    pub clip_fps: f32,
    /// Frames per second when every message asks for the next frame of the clip (what
    /// playback could reach at a faster clip rate, or scrubbing the timeline).
    pub scrub_fps: f64,
    pub mean_bytes: f64,
    /// Server-side times of the last frames: pose, render, encode (ms, medians).
    pub server_ms: [f64; 3],
}

pub fn median(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v[v.len() / 2]
}

type Socket =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn next_frame(ws: &mut Socket) -> Result<FrameHeader> {
    loop {
        match ws
            .next()
            .await
            .context("the studio closed the connection")??
        {
            Message::Binary(b) => {
                let (h, _) = parse_frame_message(&b).map_err(anyhow::Error::msg)?;
                return Ok(h);
            }
            Message::Text(t) => {
                if let Ok(Reply::Error { message }) = serde_json::from_str::<Reply>(&t) {
                    bail!("the studio answered: {message}");
                }
            }
            _ => {}
        }
    }
}

async fn send(ws: &mut Socket, v: serde_json::Value) -> Result<()> {
    ws.send(Message::Text(v.to_string().into())).await?;
    Ok(())
}

/// Serves `asset` on a free loopback port and measures it at `width`×`height`.
pub fn run(asset: &std::path::Path, width: u32, height: u32, rounds: usize) -> Result<BenchReport> {
    let options = Options {
        asset: asset.to_path_buf(),
        dataset: None,
        host: std::net::Ipv4Addr::LOCALHOST.into(),
        port: 0,
        out: Some(std::env::temp_dir().join(format!("skelgs-bench-studio-{}", std::process::id()))),
    };
    let studio = Arc::new(open(&options)?);
    let runtime = tokio::runtime::Runtime::new()?;
    runtime.block_on(async move {
        let listener = bind(&options).await?;
        let addr = listener.local_addr()?;
        let editable = studio.session.is_some();
        let joints = studio.scene.skeleton.as_ref().map_or(0, |s| s.len());
        let gaussians = studio.scene.asset.canonical.len();
        let clip_fps = studio.scene.asset.manifest.fps;
        let frames = studio.scene.asset.manifest.frames.max(1);
        let (centre, radius) = crate::render::bounds(&studio.scene.asset.canonical);
        tokio::spawn(serve(listener, studio));
        let (mut ws, _) =
            tokio_tungstenite::connect_async_with_config(format!("ws://{addr}/ws"), None, true)
                .await?;
        let mut view = View {
            frame: 0,
            camera: OrbitView {
                azimuth: 0.0,
                elevation: 10.0,
                distance: 1.15 * radius / 20f32.to_radians().sin(),
                target: centre,
                fov: 40.0,
            },
            width,
            height,
            nonrigid: true,
            joint: (joints > 1).then_some(1),
        };
        let mut headers = Vec::new();
        // Orbit: each message waits for its frame (what a drag feels like at worst).
        let mut orbit_ms = Vec::new();
        for i in 0..rounds + 2 {
            view.camera.azimuth = 3.0 * i as f32;
            let t = Instant::now();
            send(&mut ws, serde_json::json!({"type": "view", "view": view})).await?;
            headers.push(next_frame(&mut ws).await?);
            if i >= 2 {
                orbit_ms.push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
        // Scrub: each message the next frame (posing and the field every time).
        let t = Instant::now();
        for i in 0..rounds {
            view.frame = (i + 1) % frames;
            send(&mut ws, serde_json::json!({"type": "view", "view": view})).await?;
            headers.push(next_frame(&mut ws).await?);
        }
        let scrub_fps = rounds as f64 / t.elapsed().as_secs_f64();
        // Rotate a joint with the gizmo's draft edits.
        let mut rotate_ms = Vec::new();
        if editable && joints > 1 {
            for i in 0..rounds {
                let t = Instant::now();
                let edit = serde_json::json!({"type": "edit", "draft": true, "edit": {
                    "kind": "turn", "joint": 1, "frames": [0, 0], "at": 0,
                    "axis": [0.0, 0.0, -1.0], "degrees": 2.0 * (i % 30) as f32, "window": 4}});
                send(&mut ws, edit).await?;
                headers.push(next_frame(&mut ws).await?);
                rotate_ms.push(t.elapsed().as_secs_f64() * 1e3);
            }
            send(&mut ws, serde_json::json!({"type": "cancel"})).await?;
            next_frame(&mut ws).await?;
        }
        // Playback for a few seconds.
        send(
            &mut ws,
            serde_json::json!({"type": "play", "playing": true}),
        )
        .await?;
        next_frame(&mut ws).await?;
        let t = Instant::now();
        let mut played = 0;
        while t.elapsed() < Duration::from_secs(3) {
            headers.push(next_frame(&mut ws).await?);
            played += 1;
        }
        let playback_fps = played as f64 / t.elapsed().as_secs_f64();
        send(
            &mut ws,
            serde_json::json!({"type": "play", "playing": false}),
        )
        .await?;
        orbit_ms.sort_by(f64::total_cmp);
        rotate_ms.sort_by(f64::total_cmp);
        let mut server = [Vec::new(), Vec::new(), Vec::new()];
        for h in &headers {
            server[0].push(h.pose_ms);
            server[1].push(h.render_ms);
            server[2].push(h.encode_ms);
        }
        server.iter_mut().for_each(|v| v.sort_by(f64::total_cmp));
        let mean_bytes =
            headers.iter().map(|h| h.jpeg_bytes as f64).sum::<f64>() / headers.len() as f64;
        Ok(BenchReport {
            gaussians,
            width,
            height,
            orbit_ms,
            rotate_ms,
            playback_fps,
            clip_fps,
            scrub_fps,
            mean_bytes,
            server_ms: [median(&server[0]), median(&server[1]), median(&server[2])],
        })
    })
}
