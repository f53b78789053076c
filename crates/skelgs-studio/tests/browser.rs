//! The studio page in a real browser: Debian's Chromium, headless, driven over WebDriver
//! (chromedriver + fantoccini). The page loads and shows a frame; clicking a joint picks
//! it; dragging a slider changes the picture where the joint's subtree is; undo restores
//! it exactly; redo (keyboard) and the ring gizmo edit it again; save writes an asset whose
//! pose changed at that joint and frame only.
//! Screenshots of each step go to `target/tmp/studio/` (and one is docs/studio.png).
//!
//! Runs wherever chromium and chromedriver are installed; skips with a printed reason
//! where they are not, except under CI (`CI` set), where it fails instead.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fantoccini::actions::{InputSource, MouseActions, PointerAction, MOUSE_BUTTON_LEFT};
use fantoccini::{Client, ClientBuilder, Locator};
use serde_json::{json, Value};
use skelgs_fit::asset::Asset;

const CHROMIUM: &str = "/usr/bin/chromium";
const CHROMEDRIVER: &str = "/usr/bin/chromedriver";

struct Driver(Child);
impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// chromedriver on a free port, once it accepts connections.
fn start_driver() -> (Driver, u16) {
    let port = free_port();
    let child = Command::new(CHROMEDRIVER)
        .arg(format!("--port={port}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("chromedriver starts");
    let driver = Driver(child);
    let start = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "chromedriver did not listen"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    (driver, port)
}

async fn js(c: &Client, script: &str) -> Value {
    c.execute(script, vec![]).await.unwrap()
}

/// Waits (up to 30 s) until `script` returns true.
async fn until(c: &Client, script: &str, what: &str) {
    let start = Instant::now();
    loop {
        if js(c, script).await == Value::Bool(true) {
            return;
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "timed out waiting for {what}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Waits for a frame newer than the ones counted so far, then for the page to settle
/// (no frame for 300 ms).
async fn settle(c: &Client) {
    let start = Instant::now();
    let mut last = js(c, "return window.studio.framesReceived").await;
    let mut still = Instant::now();
    while still.elapsed() < Duration::from_millis(300) {
        tokio::time::sleep(Duration::from_millis(50)).await;
        let now = js(c, "return window.studio.framesReceived").await;
        if now != last {
            last = now;
            still = Instant::now();
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "frames never settled"
        );
    }
}

async fn screenshot(c: &Client, dir: &Path, name: &str) -> PathBuf {
    let png = c.screenshot().await.unwrap();
    let path = dir.join(name);
    std::fs::write(&path, png).unwrap();
    path
}

/// Keeps the canvas's pixels under `name` (in the page).
async fn snapshot(c: &Client, name: &str) {
    js(
        c,
        &format!(
            "const k = document.getElementById('canvas');
             window.snaps = window.snaps || {{}};
             window.snaps['{name}'] = k.getContext('2d').getImageData(0, 0, k.width, k.height);
             return true;"
        ),
    )
    .await;
}

/// Pixels (channel difference over 24) that differ between two snapshots, inside and
/// outside the device-pixel box `[x0, y0, x1, y1]`.
async fn changed(c: &Client, a: &str, b: &str, bbox: [f64; 4]) -> (u64, u64) {
    let v = js(
        c,
        &format!(
            "const a = window.snaps['{a}'], b = window.snaps['{b}'];
             if (a.width !== b.width || a.height !== b.height) return [-1, -1];
             let inside = 0, outside = 0;
             for (let p = 0; p < a.width * a.height; p++) {{
               let d = 0;
               for (let ch = 0; ch < 3; ch++) d = Math.max(d, Math.abs(a.data[4 * p + ch] - b.data[4 * p + ch]));
               if (d <= 24) continue;
               const x = p % a.width, y = Math.floor(p / a.width);
               if (x >= {} && x <= {} && y >= {} && y <= {}) inside++; else outside++;
             }}
             return [inside, outside];",
            bbox[0], bbox[2], bbox[1], bbox[3]
        ),
    )
    .await;
    (v[0].as_u64().unwrap(), v[1].as_u64().unwrap())
}

#[test]
fn the_page_edits_a_joint_in_a_real_browser() {
    if !Path::new(CHROMIUM).exists() || !Path::new(CHROMEDRIVER).exists() {
        let reason = format!(
            "{CHROMIUM} or {CHROMEDRIVER} is missing (apt install chromium chromium-driver)"
        );
        if std::env::var_os("CI").is_some() {
            panic!("under CI the browser test must run: {reason}");
        }
        eprintln!("skipping the browser test: {reason}");
        return;
    }
    let shots = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("studio");
    std::fs::create_dir_all(&shots).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let asset = common::asset_copy(tmp.path());
    let out = tmp.path().join("edited");
    let served = common::serve(common::options(&asset, &out));
    let skeleton = served.studio.scene.skeleton.clone().unwrap();
    let (_driver, port) = start_driver();
    let profile = tmp.path().join("chromium-profile");
    let url = served.url();
    let (joint, frame) = served.runtime.block_on(async {
        let mut caps = serde_json::Map::new();
        caps.insert(
            "goog:chromeOptions".into(),
            json!({
                "binary": CHROMIUM,
                "args": [
                    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                    "--disable-background-networking", "--disable-component-update",
                    "--disable-sync", "--no-first-run", "--window-size=1400,850",
                    // Containers often have a small /dev/shm.
                    "--disable-dev-shm-usage",
                    "--force-device-scale-factor=1",
                    format!("--user-data-dir={}", profile.display()),
                ],
            }),
        );
        let c = ClientBuilder::new(hyper_util::client::legacy::connect::HttpConnector::new())
            .capabilities(caps)
            .connect(&format!("http://127.0.0.1:{port}"))
            .await
            .expect("a Chromium session");
        c.goto(&url).await.unwrap();
        until(&c, "return !!window.studio && window.studio.framesReceived > 0", "the first frame").await;
        settle(&c).await;
        screenshot(&c, &shots, "1-loaded.png").await;
        snapshot(&c, "loaded").await;
        let lit = js(&c, "const k = document.getElementById('canvas');
            const d = k.getContext('2d').getImageData(0, 0, k.width, k.height).data;
            let n = 0; for (let i = 0; i < d.length; i += 4) if (d[i] < 200 || d[i+1] < 200 || d[i+2] < 200) n++;
            return n;").await;
        assert!(lit.as_u64().unwrap() > 500, "the frame shows almost nothing: {lit} object pixels");

        // Click a joint with a subtree of its own, where the page draws it.
        let header = js(&c, "return window.studio.lastHeader").await;
        let joints = header["joints"].as_array().unwrap().clone();
        let frame = header["frame"].as_u64().unwrap() as usize;
        let n = skeleton.len();
        let mut subtree = vec![vec![false; n]; n];
        for j in 0..n {
            subtree[j][j] = true;
            for k in j + 1..n {
                let p = skeleton.parents[k];
                if p >= 0 && subtree[j][p as usize] {
                    subtree[j][k] = true;
                }
            }
        }
        let joint = (1..n)
            .filter(|&j| joints[j]["depth"].as_f64().unwrap() > 0.0)
            .max_by_key(|&j| {
                let size = subtree[j].iter().filter(|&&x| x).count();
                size.min(n - size)
            })
            .unwrap();
        let overlay = c.find(Locator::Css("#overlay")).await.unwrap();
        // The overlay's CSS size, and device pixels of the frame per CSS pixel.
        let (w, h, k) = {
            let r = js(&c, "const r = document.getElementById('overlay').getBoundingClientRect(); return [r.width, r.height, document.getElementById('canvas').width];").await;
            let w = r[0].as_f64().unwrap();
            (w, r[1].as_f64().unwrap(), r[2].as_f64().unwrap() / w)
        };
        let (jx, jy) = (joints[joint]["x"].as_f64().unwrap() / k, joints[joint]["y"].as_f64().unwrap() / k);
        let click = MouseActions::new("mouse".into())
            .then(PointerAction::MoveToElement {
                element: overlay.clone(),
                duration: None,
                x: (jx - w / 2.0).round() as i64,
                y: (jy - h / 2.0).round() as i64,
            })
            .then(PointerAction::Down { button: MOUSE_BUTTON_LEFT })
            .then(PointerAction::Up { button: MOUSE_BUTTON_LEFT });
        c.perform_actions(click).await.unwrap();
        let name = &skeleton.names[joint];
        until(&c, &format!("return document.getElementById('joint-name').textContent === {}", json!(name)), "the picked joint's name").await;
        until(&c, &format!("return document.querySelector('#tree span.selected')?.textContent === {}", json!(name)), "the tree to show the pick").await;
        settle(&c).await;
        screenshot(&c, &shots, "2-picked.png").await;

        // Drag the X slider: a draft while dragging, one edit on release.
        let slider = c.find(Locator::Css("#rx")).await.unwrap();
        let drag = MouseActions::new("mouse".into())
            .then(PointerAction::MoveToElement { element: slider.clone(), duration: None, x: 0, y: 0 })
            .then(PointerAction::Down { button: MOUSE_BUTTON_LEFT })
            .then(PointerAction::MoveBy { duration: Some(Duration::from_millis(300)), x: 40, y: 0 })
            .then(PointerAction::MoveBy { duration: Some(Duration::from_millis(300)), x: 30, y: 0 })
            .then(PointerAction::Up { button: MOUSE_BUTTON_LEFT });
        c.perform_actions(drag).await.unwrap();
        until(&c, "return window.studio.state && window.studio.state.edits.length === 1 && !window.studio.state.draft", "one committed edit").await;
        settle(&c).await;
        screenshot(&c, &shots, "3-rotated.png").await;
        snapshot(&c, "rotated").await;
        // Where the subtree is: its joints' box before and after, with a margin.
        let margin = 0.12 * k * w.max(h);
        let subtree_box = |before: &[Value], after: &[Value]| {
            let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
            for j in (0..n).filter(|&j| subtree[joint][j]) {
                for p in [&before[j], &after[j]] {
                    let (x, y) = (p["x"].as_f64().unwrap(), p["y"].as_f64().unwrap());
                    x0 = x0.min(x);
                    y0 = y0.min(y);
                    x1 = x1.max(x);
                    y1 = y1.max(y);
                }
            }
            [x0 - margin, y0 - margin, x1 + margin, y1 + margin]
        };
        let rotated = js(&c, "return window.studio.lastHeader.joints").await;
        let rotated = rotated.as_array().unwrap().clone();
        let bbox = subtree_box(&joints, &rotated);
        let (inside, outside) = changed(&c, "loaded", "rotated", bbox).await;
        assert!(inside > 200, "the drag changed only {inside} pixels near the subtree");
        assert!(outside * 20 <= inside, "{outside} pixels changed away from the subtree (and {inside} near it)");
        let edit = js(&c, "return window.studio.state.edits[0]").await;
        assert!(edit.as_str().unwrap().starts_with(&format!("--rotate {name}@{frame}=")), "{edit}");

        // Undo restores the picture exactly; redo brings the edit back; save writes it.
        c.find(Locator::Css("#undo")).await.unwrap().click().await.unwrap();
        until(&c, "return window.studio.state.edits.length === 0", "undo").await;
        settle(&c).await;
        snapshot(&c, "undone").await;
        screenshot(&c, &shots, "4-undone.png").await;
        assert_eq!(changed(&c, "loaded", "undone", [0.0; 4]).await, (0, 0), "undo left a difference");
        js(&c, "window.dispatchEvent(new KeyboardEvent('keydown', {key: 'Z', ctrlKey: true, shiftKey: true})); return true;").await;
        until(&c, "return window.studio.state.edits.length === 1", "redo from the keyboard").await;
        // The ring gizmo: drag along the ring around the picked joint (48 CSS px).
        settle(&c).await;
        snapshot(&c, "redone").await;
        let ring = MouseActions::new("mouse".into())
            .then(PointerAction::MoveToElement {
                element: overlay.clone(),
                duration: None,
                x: (jx + 48.0 - w / 2.0).round() as i64,
                y: (jy - h / 2.0).round() as i64,
            })
            .then(PointerAction::Down { button: MOUSE_BUTTON_LEFT })
            .then(PointerAction::MoveBy { duration: Some(Duration::from_millis(300)), x: -4, y: 20 })
            .then(PointerAction::MoveBy { duration: Some(Duration::from_millis(300)), x: -10, y: 20 })
            .then(PointerAction::Up { button: MOUSE_BUTTON_LEFT });
        c.perform_actions(ring).await.unwrap();
        until(&c, "return window.studio.state.edits.length === 2 && !window.studio.state.draft", "the gizmo's edit").await;
        settle(&c).await;
        snapshot(&c, "turned").await;
        let turned = js(&c, "return window.studio.lastHeader.joints").await;
        let bbox = subtree_box(&rotated, turned.as_array().unwrap());
        let (inside, outside) = changed(&c, "redone", "turned", bbox).await;
        assert!(inside > 100 && outside * 10 <= inside, "the gizmo changed {inside} pixels near the subtree, {outside} away");
        screenshot(&c, &shots, "5-gizmo.png").await;
        assert!(js(&c, "return document.getElementById('reference').naturalWidth > 0").await == Value::Bool(true), "the reference frame is not shown");
        c.find(Locator::Css("#save")).await.unwrap().click().await.unwrap();
        until(&c, "return document.getElementById('status').textContent.startsWith('saved')", "the save").await;
        settle(&c).await;
        screenshot(&c, &shots, "6-saved.png").await;
        c.close().await.unwrap();
        (joint, frame)
    });
    let original = Asset::open(&asset).unwrap();
    let edited = Asset::open(&out).unwrap();
    let m0 = original.motion().unwrap().unwrap().baked(&skeleton);
    let m1 = edited.motion().unwrap().unwrap();
    let info = edited.manifest.motion.as_ref().unwrap();
    assert_eq!(info.edits.len(), 2, "{:?}", info.edits);
    for t in 0..m0.frames {
        for j in 0..skeleton.len() {
            let same = m0.rotation(t, j).dot(m1.rotation(t, j)).abs() > 1.0 - 1e-6;
            if j != joint {
                assert!(same, "joint {j} changed at frame {t}");
            } else if t == frame {
                assert!(!same, "the edited joint did not change at frame {t}");
            }
        }
    }
}
