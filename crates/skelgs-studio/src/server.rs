//! The HTTP and WebSocket server (axum on tokio: the well-kept stack whose WebSocket
//! support is built in, and what the Rust web ecosystem standardises on).

use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Path as UrlPath, Query, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use futures_util::{SinkExt, StreamExt};
use glam::Vec3;
use skelgs_core::Dataset;
use skelgs_fit::asset::Asset;
use tokio::net::TcpListener;
use tokio::time::Instant;

use crate::protocol::{
    frame_message, EditState, JointInfo, Reply, Request, View, MAX_MESSAGES_PER_SECOND,
    MAX_MESSAGE_BYTES,
};
use crate::render::{bounds, FrameRenderer, Scene};
use crate::session::{Current, Session};

const INDEX_HTML: &str = include_str!("page/index.html");
const STUDIO_JS: &str = include_str!("page/studio.js");
const STUDIO_CSS: &str = include_str!("page/studio.css");

/// How the studio was started.
#[derive(Clone, Debug)]
pub struct Options {
    pub asset: PathBuf,
    pub dataset: Option<PathBuf>,
    pub host: IpAddr,
    pub port: u16,
    /// Where `save` writes (default: `ASSET-edited` beside the asset).
    pub out: Option<PathBuf>,
}

/// Everything the server holds: fixed at start, but for the session's edits.
pub struct Studio {
    pub scene: Scene,
    /// `None` when the asset has no skeletal motion to edit (it can still be viewed).
    pub session: Option<Mutex<Session>>,
    /// Without a session, what renders show: the asset's frames in the rest pose, for
    /// viewing the field (or the static model).
    still: Arc<Current>,
    pub dataset: Option<Dataset>,
    pub out: PathBuf,
    /// Required in every request's `token` query parameter when serving off loopback.
    pub token: Option<String>,
}

fn random_token() -> Result<String> {
    let mut bytes = [0u8; 16];
    getrandom::fill(&mut bytes).map_err(|e| anyhow::anyhow!("no random token: {e}"))?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// Opens the asset (and dataset) the studio serves; refuses bad inputs before serving.
pub fn open(options: &Options) -> Result<Studio> {
    let asset: &'static Asset = Box::leak(Box::new(Asset::open(&options.asset)?));
    let animator = asset.animator()?;
    let skeleton = asset.skeleton()?;
    let session = match (&skeleton, &animator.motion) {
        (Some(s), Some(m)) => Some(Mutex::new(Session::new(asset, s.clone(), m))),
        _ => None,
    };
    let dataset = options.dataset.as_deref().map(Dataset::open).transpose()?;
    if let Some(ds) = &dataset {
        let fitted = asset.manifest.source_frames();
        if ds.info.frames != fitted {
            bail!(
                "--dataset {}: {} frames, but the asset was fitted on {fitted} (give the dataset it was fitted to: {})",
                ds.dir.display(),
                ds.info.frames,
                asset.manifest.dataset.path
            );
        }
    }
    let out = match &options.out {
        Some(o) => o.clone(),
        None => {
            let name = options
                .asset
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "asset".into());
            options.asset.with_file_name(format!("{name}-edited"))
        }
    };
    skelgs_fit::pipeline::check_dir(&out)?;
    let token = if options.host.is_loopback() {
        None
    } else {
        Some(random_token()?)
    };
    let background = dataset.as_ref().map_or(Vec3::ONE, |d| d.info.background);
    let frames = asset.manifest.frames.max(1);
    let still = Arc::new(Current {
        version: 0,
        motion: skelgs_rig::motion::Motion::rest(frames, 0),
        field_time: (0..frames).map(|f| asset.manifest.source_time(f)).collect(),
        times: None,
        keys: Vec::new(),
    });
    Ok(Studio {
        scene: Scene {
            asset,
            animator,
            skeleton,
            background,
        },
        session,
        still,
        dataset,
        out,
        token,
    })
}

impl Studio {
    /// The page's address (with the token when one is needed).
    pub fn url(&self, addr: SocketAddr) -> String {
        match &self.token {
            Some(t) => format!("http://{addr}/?token={t}"),
            None => format!("http://{addr}/"),
        }
    }

    fn edit_state(&self) -> EditState {
        match &self.session {
            Some(s) => {
                let s = s.lock().expect("session lock");
                let c = s.current();
                EditState {
                    frames: c.motion.frames,
                    edits: s.edit_lines(),
                    draft: s.draft_line(),
                    can_undo: s.can_undo(),
                    can_redo: s.can_redo(),
                    keys: c.keys.clone(),
                }
            }
            None => EditState {
                frames: self.scene.asset.manifest.frames,
                edits: Vec::new(),
                draft: None,
                can_undo: false,
                can_redo: false,
                keys: Vec::new(),
            },
        }
    }

    fn hello(&self) -> Reply {
        let asset = self.scene.asset;
        let joints = self.scene.skeleton.as_ref().map_or(Vec::new(), |s| {
            (0..s.len())
                .map(|j| JointInfo {
                    name: s.names[j].clone(),
                    parent: (s.parents[j] >= 0).then_some(s.parents[j] as usize),
                })
                .collect()
        });
        let (centre, radius) = bounds(&asset.canonical);
        Reply::Hello {
            asset: asset.dir.display().to_string(),
            joints,
            fps: asset.manifest.fps,
            gaussians: asset.canonical.len(),
            editable: self.session.is_some(),
            nonrigid: self.scene.animator.deformation.is_some(),
            dataset: self.dataset.is_some(),
            centre,
            radius,
            out: self.out.display().to_string(),
            state: self.edit_state(),
        }
    }

    /// The motion as the session has it now, or the asset's still frames.
    fn current(&self) -> Arc<Current> {
        match &self.session {
            Some(s) => s.lock().expect("session lock").current(),
            None => self.still.clone(),
        }
    }

    fn save(&self, overwrite: bool) -> Result<Reply> {
        let Some(session) = &self.session else {
            bail!("this asset has no skeletal motion to edit or save");
        };
        let input = &self.scene.asset.dir;
        if skelgs_fit::edited::same_folder(&self.out, input) && !overwrite {
            return Ok(Reply::Confirm {
                message: format!(
                    "saving overwrites the input asset {}; save again to confirm",
                    input.display()
                ),
            });
        }
        let session = session.lock().expect("session lock");
        let path = session.save(self.scene.asset, &self.out)?;
        Ok(Reply::Saved {
            path: path.display().to_string(),
            message: format!(
                "saved {} edit(s) to {}",
                session.edit_lines().len(),
                path.display()
            ),
        })
    }
}

fn authorised(studio: &Studio, query: &HashMap<String, String>) -> bool {
    match &studio.token {
        None => true,
        Some(t) => query.get("token") == Some(t),
    }
}

type Shared = Arc<Studio>;
type Q = Query<HashMap<String, String>>;

fn forbidden() -> Response {
    (
        StatusCode::FORBIDDEN,
        "this studio needs the token printed when it started: open the URL it printed",
    )
        .into_response()
}

fn file(kind: &'static str, body: impl IntoResponse) -> Response {
    let mut r = body.into_response();
    r.headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(kind));
    r.headers_mut()
        .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    r
}

async fn index(State(s): State<Shared>, Query(q): Q) -> Response {
    if !authorised(&s, &q) {
        return forbidden();
    }
    file("text/html; charset=utf-8", INDEX_HTML)
}

async fn script(State(s): State<Shared>, Query(q): Q) -> Response {
    if !authorised(&s, &q) {
        return forbidden();
    }
    file("text/javascript; charset=utf-8", STUDIO_JS)
}

async fn style(State(s): State<Shared>, Query(q): Q) -> Response {
    if !authorised(&s, &q) {
        return forbidden();
    }
    file("text/css; charset=utf-8", STUDIO_CSS)
}

fn failed(e: impl std::fmt::Display) -> Response {
    (StatusCode::BAD_REQUEST, e.to_string()).into_response()
}

/// The dataset's reference video at the clip's frame (the fitted clip's nearest frame).
async fn reference(
    State(s): State<Shared>,
    Query(q): Q,
    UrlPath(frame): UrlPath<usize>,
) -> Response {
    if !authorised(&s, &q) {
        return forbidden();
    }
    let made = tokio::task::spawn_blocking(move || -> Result<Vec<u8>> {
        let Some(ds) = &s.dataset else {
            bail!("the studio was started without --dataset");
        };
        let c = s.current();
        let source = c.field_time[frame.min(c.field_time.len() - 1)];
        let f = (source.round().max(0.0) as usize).min(ds.info.frames - 1);
        let reference = ds.info.reference();
        let target = ds.load(reference, f)?;
        let cam = &ds.info.views[reference].camera;
        crate::render::jpeg(&target.rgb, cam.width, cam.height)
    })
    .await;
    match made {
        Ok(Ok(jpeg)) => file("image/jpeg", jpeg),
        Ok(Err(e)) => failed(e),
        Err(e) => failed(e),
    }
}

/// The edited motion (committed edits) as a GLB or BVH download.
async fn export(State(s): State<Shared>, Query(q): Q, UrlPath(name): UrlPath<String>) -> Response {
    if !authorised(&s, &q) {
        return forbidden();
    }
    let glb = match name.as_str() {
        "motion.glb" => true,
        "motion.bvh" => false,
        _ => return (StatusCode::NOT_FOUND, "export motion.glb or motion.bvh").into_response(),
    };
    let made = tokio::task::spawn_blocking(move || -> Result<Vec<u8>> {
        let (Some(session), Some(skeleton)) = (&s.session, &s.scene.skeleton) else {
            bail!("this asset has no skeletal motion to export");
        };
        let edited = session.lock().expect("session lock").committed().clone();
        let fps = s.scene.asset.manifest.fps;
        Ok(if glb {
            skelgs_fit::export::glb(s.scene.asset, skeleton, Some((&edited, fps)), true, true)?.0
        } else {
            skelgs_rig::bvh::to_string(skeleton, &edited, fps).into_bytes()
        })
    })
    .await;
    let kind = if glb {
        "model/gltf-binary"
    } else {
        "application/octet-stream"
    };
    match made {
        Ok(Ok(bytes)) => {
            let mut r = file(kind, bytes);
            let disposition = format!("attachment; filename=\"{name}\"");
            r.headers_mut().insert(
                header::CONTENT_DISPOSITION,
                HeaderValue::from_str(&disposition).expect("ascii"),
            );
            r
        }
        Ok(Err(e)) => failed(e),
        Err(e) => failed(e),
    }
}

async fn websocket(
    State(s): State<Shared>,
    Query(q): Q,
    ws: Result<WebSocketUpgrade, axum::extract::ws::rejection::WebSocketUpgradeRejection>,
) -> Response {
    // The token first: a stranger learns nothing, not even whether the upgrade was valid.
    if !authorised(&s, &q) {
        return forbidden();
    }
    let ws = match ws {
        Ok(ws) => ws,
        Err(e) => return e.into_response(),
    };
    // Frames above this are refused by the WebSocket layer itself (and close the
    // connection); smaller ones above MAX_MESSAGE_BYTES get an error reply.
    ws.max_message_size(64 * MAX_MESSAGE_BYTES)
        .on_upgrade(move |socket| connection(socket, s))
}

/// The app, for [`serve`] and for tests that serve it themselves.
pub fn router(studio: Shared) -> Router {
    Router::new()
        .route("/", get(index))
        .route("/studio.js", get(script))
        .route("/studio.css", get(style))
        .route("/ws", get(websocket))
        .route("/reference/{frame}", get(reference))
        .route("/export/{name}", get(export))
        .with_state(studio)
}

/// Serves `studio` on `listener` until the process ends.
pub async fn serve(listener: TcpListener, studio: Shared) -> Result<()> {
    use axum::serve::ListenerExt;
    // A frame follows its state reply at once: no waiting on Nagle's algorithm.
    let listener = listener.tap_io(|tcp| {
        let _ = tcp.set_nodelay(true);
    });
    axum::serve(listener, router(studio))
        .await
        .context("serving the studio")
}

/// Binds the address of `options` (port 0: any free port).
pub async fn bind(options: &Options) -> Result<TcpListener> {
    let addr = SocketAddr::new(options.host, options.port);
    TcpListener::bind(addr)
        .await
        .with_context(|| format!("listening on {addr}"))
}

fn reply(r: &Reply) -> Message {
    Message::Text(serde_json::to_string(r).expect("serialisable").into())
}

fn error(message: impl std::fmt::Display) -> Message {
    reply(&Reply::Error {
        message: message.to_string(),
    })
}

/// What a connection is doing: the view to render and playback.
struct Connection {
    view: Option<View>,
    /// A render is wanted for the current view.
    dirty: bool,
    playing: bool,
    seq: u64,
    window_start: Instant,
    in_window: u32,
}

impl Connection {
    /// Counts a message; false when the connection is over its rate.
    fn admit(&mut self) -> bool {
        let now = Instant::now();
        if now - self.window_start >= Duration::from_secs(1) {
            self.window_start = now;
            self.in_window = 0;
        }
        self.in_window += 1;
        self.in_window <= MAX_MESSAGES_PER_SECOND
    }
}

/// Handles one message; returns the replies to send.
fn handle(studio: &Studio, c: &mut Connection, text: &str) -> Vec<Message> {
    if text.len() > MAX_MESSAGE_BYTES {
        return vec![error(format!(
            "message of {} bytes is more than {MAX_MESSAGE_BYTES}",
            text.len()
        ))];
    }
    let request = match Request::parse(text) {
        Ok(r) => r,
        Err(e) => return vec![error(format!("bad message: {e}"))],
    };
    let edits = |f: &dyn Fn(&mut Session) -> Result<()>| -> Vec<Message> {
        let Some(session) = &studio.session else {
            return vec![error("this asset has no skeletal motion to edit")];
        };
        let done = f(&mut session.lock().expect("session lock"));
        let mut out = Vec::new();
        if let Err(e) = done {
            out.push(error(format!("{e:#}")));
        }
        out.push(reply(&Reply::State {
            state: studio.edit_state(),
        }));
        out
    };
    match request {
        Request::View { view } => {
            if let Err(e) = crate::render::camera_of(&view.camera, view.width, view.height) {
                return vec![error(e)];
            }
            // A picked joint the skeleton lacks is refused, not shown as none picked.
            if let Some(j) = view.joint {
                match &studio.scene.skeleton {
                    Some(s) if j < s.len() => {}
                    Some(s) => {
                        return vec![error(format!(
                            "view: joint {j} is not one of the skeleton's {}",
                            s.len()
                        ))]
                    }
                    None => {
                        return vec![error(format!(
                            "view: joint {j}, but the asset has no skeleton"
                        ))]
                    }
                }
            }
            c.view = Some(view);
            c.dirty = true;
            Vec::new()
        }
        Request::Play { playing } => {
            c.playing = playing;
            c.dirty = true;
            Vec::new()
        }
        Request::Edit { edit, draft } => {
            if let Err(e) = edit.check() {
                return vec![error(e)];
            }
            c.dirty = true;
            edits(&|s| s.edit(&edit, draft))
        }
        Request::Commit {} => {
            c.dirty = true;
            edits(&|s| {
                s.commit();
                Ok(())
            })
        }
        Request::Cancel {} => {
            c.dirty = true;
            edits(&|s| {
                s.cancel();
                Ok(())
            })
        }
        Request::Undo {} => {
            c.dirty = true;
            edits(&|s| s.undo().map(|_| ()))
        }
        Request::Redo {} => {
            c.dirty = true;
            edits(&|s| s.redo().map(|_| ()))
        }
        Request::Save { overwrite } => match studio.save(overwrite) {
            Ok(r) => vec![reply(&r)],
            Err(e) => vec![error(format!("{e:#}"))],
        },
    }
}

type Rendered = (
    FrameRenderer,
    Result<(crate::protocol::FrameHeader, Vec<u8>)>,
);

async fn connection(socket: WebSocket, studio: Shared) {
    let (mut tx, mut rx) = socket.split();
    if tx.send(reply(&studio.hello())).await.is_err() {
        return;
    }
    let mut c = Connection {
        view: None,
        dirty: false,
        playing: false,
        seq: 0,
        window_start: Instant::now(),
        in_window: 0,
    };
    let mut renderer = Some(FrameRenderer::default());
    let mut in_flight: Option<tokio::task::JoinHandle<Rendered>> = None;
    let period = Duration::from_secs_f64(1.0 / studio.scene.asset.manifest.fps.max(1.0) as f64);
    let mut next_tick = Instant::now();
    loop {
        tokio::select! {
            message = rx.next() => {
                let text = match message {
                    Some(Ok(Message::Text(t))) => t,
                    Some(Ok(Message::Binary(_))) => {
                        if tx.send(error("the studio reads text (JSON) messages only")).await.is_err() {
                            return;
                        }
                        continue;
                    }
                    Some(Ok(_)) => continue,
                    Some(Err(_)) | None => return,
                };
                let replies = if c.admit() {
                    let was_playing = c.playing;
                    let r = handle(&studio, &mut c, text.as_str());
                    if c.playing && !was_playing {
                        next_tick = Instant::now() + period;
                    }
                    r
                } else {
                    vec![error(format!("more than {MAX_MESSAGES_PER_SECOND} messages a second; this one was dropped"))]
                };
                for r in replies {
                    if tx.send(r).await.is_err() {
                        return;
                    }
                }
            }
            done = async { in_flight.as_mut().expect("guarded").await }, if in_flight.is_some() => {
                in_flight = None;
                let message = match done {
                    Ok((r, made)) => {
                        renderer = Some(r);
                        match made {
                            Ok((header, jpeg)) => Message::Binary(frame_message(&header, &jpeg).into()),
                            Err(e) => error(format!("{e:#}")),
                        }
                    }
                    Err(e) => {
                        renderer = Some(FrameRenderer::default());
                        error(format!("the render failed: {e}"))
                    }
                };
                if tx.send(message).await.is_err() {
                    return;
                }
            }
            _ = tokio::time::sleep_until(next_tick), if c.playing && c.view.is_some() => {
                // Real time: a frame that could not be rendered in its slot is skipped.
                next_tick += period;
                if next_tick < Instant::now() {
                    next_tick = Instant::now() + period;
                }
                let frames = studio.current().motion.frames;
                if let Some(v) = &mut c.view {
                    v.frame = (v.frame + 1) % frames.max(1);
                }
                c.dirty = true;
            }
        }
        if c.dirty && in_flight.is_none() {
            if let Some(view) = c.view {
                c.dirty = false;
                c.seq += 1;
                let (s, seq, playing) = (studio.clone(), c.seq, c.playing);
                let mut r = renderer.take().unwrap_or_default();
                in_flight = Some(tokio::task::spawn_blocking(move || {
                    let made = r.render(&s.scene, &s.current(), &view, seq, playing);
                    (r, made)
                }));
            }
        }
    }
}
