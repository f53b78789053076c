// skelgs studio page: sends the view and edits over one WebSocket, draws the frames the
// server renders, and the skeleton and the ring gizmo over them. No build step.
"use strict";

const $ = (id) => document.getElementById(id);
const q = (path) => path + "?token=" + encodeURIComponent(window.TOKEN);

// What the page shows; the whole view is sent on every change.
const st = {
  hello: null,
  frames: 1,
  frame: 0,
  camera: { azimuth: 0, elevation: 0, distance: 3, target: [0, 0, 0], fov: 40 },
  nonrigid: true,
  joint: null,
  playing: false,
  header: null,
  showSkeleton: true,
};
// For tests and the curious: counters of what arrived.
window.studio = { framesReceived: 0, lastHeader: null, state: null, messages: [] };

const canvas = $("canvas");
const overlay = $("overlay");
const ctx = canvas.getContext("2d");
const octx = overlay.getContext("2d");
const ws = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") + location.host + q("/ws"));
ws.binaryType = "arraybuffer";

function status(text, isError) {
  $("status").textContent = text;
  $("status").style.color = isError ? "#ff8a7a" : "";
}

function send(msg) {
  if (ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(msg));
}

// Device-pixel size of the stage.
function stageSize() {
  const r = $("stage").getBoundingClientRect();
  const dpr = window.devicePixelRatio || 1;
  return [Math.max(16, Math.min(4096, Math.round(r.width * dpr))),
          Math.max(16, Math.min(4096, Math.round(r.height * dpr)))];
}

let viewQueued = false;
function sendView() {
  if (viewQueued) return;
  viewQueued = true;
  requestAnimationFrame(() => {
    viewQueued = false;
    const [width, height] = stageSize();
    send({ type: "view", view: { frame: st.frame, camera: st.camera, width, height,
                                 nonrigid: st.nonrigid, joint: st.joint } });
  });
}

// Camera axes (world): forward from the camera into the scene, right, and screen-down.
function axes() {
  const az = st.camera.azimuth * Math.PI / 180, el = st.camera.elevation * Math.PI / 180;
  const forward = [-Math.cos(el) * Math.sin(az), -Math.sin(el), -Math.cos(el) * Math.cos(az)];
  const right = [Math.cos(az), 0, -Math.sin(az)];
  const down = [forward[1] * right[2] - forward[2] * right[1],
                forward[2] * right[0] - forward[0] * right[2],
                forward[0] * right[1] - forward[1] * right[0]];
  return { forward, right, down };
}

function frameObject() {
  if (!st.hello) return;
  const half = st.camera.fov * Math.PI / 360;
  st.camera.target = st.hello.centre.slice();
  st.camera.distance = 1.15 * st.hello.radius / Math.sin(half);
  sendView();
}

// ---- frames ---------------------------------------------------------------------
let fpsCount = 0, fpsShown = 0, fpsStart = performance.now();
ws.onmessage = (ev) => {
  if (typeof ev.data === "string") return onReply(JSON.parse(ev.data));
  const bytes = new Uint8Array(ev.data);
  const len = new DataView(ev.data).getUint32(0, true);
  const header = JSON.parse(new TextDecoder().decode(bytes.subarray(4, 4 + len)));
  const blob = new Blob([bytes.subarray(4 + len)], { type: "image/jpeg" });
  createImageBitmap(blob).then((bitmap) => {
    canvas.width = header.width; canvas.height = header.height;
    ctx.drawImage(bitmap, 0, 0);
    bitmap.close();
    st.header = header;
    if (header.playing) setFrame(header.frame, false);
    drawOverlay();
    showRotation();
    fpsCount++;
    const now = performance.now();
    if (now - fpsStart > 1000) { fpsShown = fpsCount * 1000 / (now - fpsStart); fpsCount = 0; fpsStart = now; }
    $("stats").textContent = `${fpsShown.toFixed(1)} fps · pose ${header.pose_ms.toFixed(1)} + render ${header.render_ms.toFixed(1)} + jpeg ${header.encode_ms.toFixed(1)} ms · ${(header.jpeg_bytes / 1024).toFixed(0)} KiB · ${header.width}×${header.height}`;
    window.studio.framesReceived++;
    window.studio.lastHeader = header;
  });
};
ws.onclose = () => status("disconnected from the studio server: restart it and reload", true);

function onReply(r) {
  window.studio.messages.push(r);
  if (r.type === "hello") {
    st.hello = r;
    $("asset-name").textContent = `${r.asset} · ${r.gaussians} Gaussians · ${r.joints.length} joints`;
    $("export-glb").href = q("/export/motion.glb");
    $("export-bvh").href = q("/export/motion.bvh");
    $("nonrigid").disabled = !r.nonrigid;
    $("reference-box").hidden = !r.dataset;
    buildTree(r.joints);
    onState(r.state);
    frameObject();
    loadReference();
    status(r.editable ? `ready · saves to ${r.out}` : "this asset has no skeletal motion: view only");
  } else if (r.type === "state") {
    onState(r.state);
  } else if (r.type === "saved") {
    status(r.message);
    $("save").textContent = "Save"; $("save").classList.remove("warn");
  } else if (r.type === "confirm") {
    status(r.message, true);
    $("save").textContent = "Confirm overwrite"; $("save").classList.add("warn");
    $("save").dataset.confirm = "1";
  } else if (r.type === "error") {
    status(r.message, true);
  }
}

function onState(s) {
  window.studio.state = s;
  st.frames = s.frames;
  $("time").max = String(s.frames - 1);
  if (st.frame > s.frames - 1) setFrame(s.frames - 1);
  $("undo").disabled = !s.can_undo;
  $("redo").disabled = !s.can_redo;
  const list = $("edits");
  list.replaceChildren(...s.edits.map((e) => { const li = document.createElement("li"); li.textContent = e; return li; }));
  $("draft").textContent = s.draft ? "dragging: " + s.draft : "";
  $("keys").replaceChildren(...s.keys.map((k) => {
    const i = document.createElement("i");
    i.style.left = (s.frames > 1 ? 100 * k / (s.frames - 1) : 0) + "%";
    i.title = "key at frame " + k;
    return i;
  }));
  updateFrameLabel();
}

// ---- skeleton and gizmo -----------------------------------------------------------
const RING = 48; // CSS pixels
function dpr() { return canvas.width / Math.max(1, overlay.getBoundingClientRect().width); }

function jointPixel(j) {
  const p = st.header && st.header.joints[j];
  return p && p.depth > 0 ? p : null;
}

function drawOverlay() {
  const r = overlay.getBoundingClientRect();
  const scale = window.devicePixelRatio || 1;
  overlay.width = Math.round(r.width * scale); overlay.height = Math.round(r.height * scale);
  octx.clearRect(0, 0, overlay.width, overlay.height);
  if (!st.header || !st.hello) return;
  // The frame fills the stage; map its pixels onto the overlay's.
  const k = overlay.width / st.header.width;
  octx.save();
  octx.scale(k, k);
  const line = Math.max(1, st.header.width / 400);
  if (st.showSkeleton) {
    // Farther first, so nearer bones and joints are drawn over them.
    const order = st.hello.joints.map((_, j) => j).filter((j) => jointPixel(j))
      .sort((a, b) => jointPixel(b).depth - jointPixel(a).depth);
    for (const j of order) {
      const parent = st.hello.joints[j].parent;
      const a = jointPixel(j), b = parent === null ? null : jointPixel(parent);
      if (b) {
        octx.strokeStyle = "#000a"; octx.lineWidth = 3 * line;
        octx.beginPath(); octx.moveTo(a.x, a.y); octx.lineTo(b.x, b.y); octx.stroke();
        octx.strokeStyle = "#7fd4ff"; octx.lineWidth = 1.5 * line;
        octx.beginPath(); octx.moveTo(a.x, a.y); octx.lineTo(b.x, b.y); octx.stroke();
      }
    }
    for (const j of order) {
      const a = jointPixel(j);
      octx.fillStyle = j === st.joint ? "#f0a030" : (st.hello.joints[j].parent === null ? "#ff5a5a" : "#ffffff");
      octx.strokeStyle = "#000"; octx.lineWidth = line;
      octx.beginPath(); octx.arc(a.x, a.y, 4 * line, 0, 2 * Math.PI); octx.fill(); octx.stroke();
    }
  }
  const g = st.joint !== null && jointPixel(st.joint);
  if (g) {
    octx.strokeStyle = gizmo ? "#ffd070" : "#f0a030c0"; octx.lineWidth = 2.5 * line;
    octx.beginPath(); octx.arc(g.x, g.y, RING * dpr(), 0, 2 * Math.PI); octx.stroke();
    if (gizmo) {
      octx.beginPath(); octx.moveTo(g.x, g.y);
      octx.arc(g.x, g.y, RING * dpr(), gizmo.start, gizmo.start + gizmo.angle, gizmo.angle < 0);
      octx.closePath(); octx.fillStyle = "#f0a03040"; octx.fill();
    }
  }
  octx.restore();
}

// The nearest visible joint within `radius` CSS pixels of a pointer event.
function jointAt(ev, radius) {
  if (!st.header || !st.hello) return null;
  const r = overlay.getBoundingClientRect();
  const k = st.header.width / r.width;
  const x = (ev.clientX - r.left) * k, y = (ev.clientY - r.top) * k;
  let best = null, bestD = radius * k;
  st.hello.joints.forEach((_, j) => {
    const p = jointPixel(j);
    if (!p) return;
    const d = Math.hypot(p.x - x, p.y - y);
    if (d < bestD) { best = j; bestD = d; }
  });
  return best;
}

function buildTree(joints) {
  const root = $("tree");
  root.replaceChildren();
  const items = joints.map((j, i) => {
    const li = document.createElement("li");
    const span = document.createElement("span");
    span.textContent = j.name; span.dataset.joint = String(i);
    span.onclick = () => select(i);
    li.appendChild(span);
    return li;
  });
  joints.forEach((j, i) => {
    if (j.parent === null) { root.appendChild(items[i]); return; }
    const parent = items[j.parent];
    let ul = parent.querySelector(":scope > ul");
    if (!ul) { ul = document.createElement("ul"); parent.appendChild(ul); }
    ul.appendChild(items[i]);
  });
}

function select(j) {
  st.joint = j;
  document.querySelectorAll("#tree span").forEach((s) => s.classList.toggle("selected", Number(s.dataset.joint) === j));
  $("joint-name").textContent = j === null ? "none" : st.hello.joints[j].name;
  sendView();
  drawOverlay();
}

function showRotation() {
  const r = st.header && st.header.rotation;
  if (!r || sliderActive) return;
  ["x", "y", "z"].forEach((a, i) => {
    const v = Math.round(r[i] * 10) / 10;
    $("r" + a).value = String(v);
    if (document.activeElement !== $("n" + a)) $("n" + a).value = String(v);
  });
  const root = st.header.root;
  ["tx", "ty", "tz"].forEach((id, i) => {
    if (document.activeElement !== $(id)) $(id).value = String(Math.round(root[i] * 1000) / 1000);
  });
}

// ---- edits ------------------------------------------------------------------------
function editFrames() {
  const mode = document.querySelector("input[name=range]:checked").value;
  if (mode === "clip") return [0, st.frames - 1];
  if (mode === "span") {
    const a = Number($("span-a").value), b = Number($("span-b").value);
    return [Math.min(a, b), Math.max(a, b)];
  }
  return [st.frame, st.frame];
}
const editWindow = () => Math.max(0, Number($("window").value) || 0);

function edit(e, draft) { send({ type: "edit", edit: e, draft: !!draft }); }

let sliderActive = false;
function rotateFromSliders(draft, source) {
  if (st.joint === null) return status("pick a joint first (click it, or in the tree)", true);
  const degrees = ["x", "y", "z"].map((a) => Number($(source + a).value));
  edit({ kind: "rotate", joint: st.joint, frames: editFrames(), degrees, window: editWindow() }, draft);
}
for (const a of ["x", "y", "z"]) {
  $("r" + a).addEventListener("input", () => { sliderActive = true; $("n" + a).value = $("r" + a).value; rotateFromSliders(true, "r"); });
  $("r" + a).addEventListener("change", () => { sliderActive = false; send({ type: "commit" }); });
  $("n" + a).addEventListener("change", () => { $("r" + a).value = $("n" + a).value; rotateFromSliders(false, "n"); });
}
$("translate").onclick = () => edit({ kind: "translate", frames: editFrames(),
  offset: ["tx", "ty", "tz"].map((id) => Number($(id).value)), window: editWindow() });
$("trim").onclick = () => edit({ kind: "trim", first: Number($("trim-a").value), last: Number($("trim-b").value) });
$("speed-apply").onclick = () => edit({ kind: "speed", factor: Number($("speed").value) });
$("loop-apply").onclick = () => edit({ kind: "loop", count: Number($("loop").value) });
$("reverse").onclick = () => edit({ kind: "reverse" });
$("undo").onclick = () => send({ type: "undo" });
$("redo").onclick = () => send({ type: "redo" });
$("save").onclick = () => {
  const overwrite = $("save").dataset.confirm === "1";
  delete $("save").dataset.confirm;
  send({ type: "save", overwrite });
};
$("copy-script").onclick = () => {
  const s = window.studio.state;
  if (!s || !st.hello) return;
  // One `skelgs edit` per edit keeps each edit's frames those of the clip it applied to.
  const lines = s.edits.map((e, i) => `skelgs edit ${i ? "edit_" + i : st.hello.asset} --out edit_${i + 1} ${e}`);
  navigator.clipboard?.writeText(lines.join("\n"));
  status("copied " + lines.length + " command(s)");
};
$("nonrigid").onchange = () => { st.nonrigid = $("nonrigid").checked; sendView(); };
$("show-skeleton").onchange = () => { st.showSkeleton = $("show-skeleton").checked; drawOverlay(); };

// ---- time ---------------------------------------------------------------------------
function updateFrameLabel() { $("frame-label").textContent = `${st.frame} / ${st.frames - 1}`; }
let referenceBusy = false, referenceWanted = -1;
function loadReference() {
  if (!st.hello || !st.hello.dataset || referenceBusy || referenceWanted === st.frame) return;
  referenceBusy = true; referenceWanted = st.frame;
  const img = $("reference");
  img.onload = img.onerror = () => { referenceBusy = false; loadReference(); };
  img.src = q("/reference/" + st.frame);
}
function setFrame(f, send) {
  st.frame = Math.max(0, Math.min(st.frames - 1, f));
  $("time").value = String(st.frame);
  updateFrameLabel();
  loadReference();
  if (send !== false) sendView();
}
$("time").addEventListener("input", () => setFrame(Number($("time").value)));
function togglePlay() {
  st.playing = !st.playing;
  $("play").textContent = st.playing ? "❚❚" : "▶";
  if (!st.playing) sendView();
  send({ type: "play", playing: st.playing });
}
$("play").onclick = togglePlay;

// ---- camera, picking and the gizmo --------------------------------------------------
let drag = null, gizmo = null;
const pointers = new Map();
overlay.addEventListener("pointerdown", (ev) => {
  overlay.setPointerCapture(ev.pointerId);
  pointers.set(ev.pointerId, { x: ev.clientX, y: ev.clientY });
  const g = st.joint !== null && jointPixel(st.joint);
  if (g && pointers.size === 1) {
    const r = overlay.getBoundingClientRect(), k = st.header.width / r.width;
    const x = (ev.clientX - r.left) * k, y = (ev.clientY - r.top) * k;
    const d = Math.hypot(x - g.x, y - g.y) / k;
    if (Math.abs(d - RING) < 10) {
      gizmo = { start: Math.atan2(y - g.y, x - g.x), angle: 0, centre: g, k, frames: editFrames(), at: st.frame,
                axis: axes().forward };
      return;
    }
  }
  drag = { x: ev.clientX, y: ev.clientY, moved: 0, pan: ev.button === 2 || ev.shiftKey,
           camera: JSON.parse(JSON.stringify(st.camera)) };
});
overlay.addEventListener("contextmenu", (ev) => ev.preventDefault());
overlay.addEventListener("pointermove", (ev) => {
  const prev = pointers.get(ev.pointerId);
  if (prev) pointers.set(ev.pointerId, { x: ev.clientX, y: ev.clientY });
  if (gizmo) {
    const r = overlay.getBoundingClientRect();
    const x = (ev.clientX - r.left) * gizmo.k, y = (ev.clientY - r.top) * gizmo.k;
    let a = Math.atan2(y - gizmo.centre.y, x - gizmo.centre.x) - gizmo.start;
    a = Math.atan2(Math.sin(a), Math.cos(a));
    gizmo.angle = a;
    // Screen angles grow clockwise (y down), as does a turn about the forward axis.
    edit({ kind: "turn", joint: st.joint, frames: gizmo.frames, at: gizmo.at, axis: gizmo.axis,
           degrees: a * 180 / Math.PI, window: editWindow() }, true);
    drawOverlay();
    return;
  }
  if (pointers.size === 2 && prev) {
    // Pinch: zoom by the change of finger distance, pan by the midpoint's motion.
    const [p, o] = [...pointers.values()];
    const other = o === pointers.get(ev.pointerId) ? p : o;
    const before = Math.hypot(prev.x - other.x, prev.y - other.y);
    const after = Math.hypot(ev.clientX - other.x, ev.clientY - other.y);
    if (before > 0 && after > 0) st.camera.distance *= before / after;
    pan((ev.clientX - prev.x) / 2, (ev.clientY - prev.y) / 2);
    if (drag) drag.moved = 99;
    sendView();
    return;
  }
  if (drag) {
    const dx = ev.clientX - drag.x, dy = ev.clientY - drag.y;
    drag.moved = Math.max(drag.moved, Math.hypot(dx, dy));
    if (drag.pan) {
      st.camera.target = drag.camera.target.slice();
      pan(dx, dy);
    } else {
      st.camera.azimuth = drag.camera.azimuth - 0.4 * dx;
      st.camera.elevation = Math.max(-89, Math.min(89, drag.camera.elevation + 0.4 * dy));
    }
    sendView();
    return;
  }
  const j = jointAt(ev, 10);
  const tip = $("tooltip");
  if (j !== null && st.showSkeleton) {
    const r = overlay.getBoundingClientRect();
    tip.hidden = false; tip.textContent = st.hello.joints[j].name;
    tip.style.left = (ev.clientX - r.left + 12) + "px"; tip.style.top = (ev.clientY - r.top + 12) + "px";
  } else tip.hidden = true;
});
function pan(dx, dy) {
  // A pixel at the target's depth is distance · 2 tan(fov/2) / height world units.
  const h = overlay.getBoundingClientRect().height;
  const s = st.camera.distance * 2 * Math.tan(st.camera.fov * Math.PI / 360) / h;
  const { right, down } = axes();
  for (let i = 0; i < 3; i++) st.camera.target[i] -= s * (dx * right[i] + dy * down[i]);
}
function endPointer(ev) {
  pointers.delete(ev.pointerId);
  if (gizmo) {
    gizmo = null;
    send({ type: "commit" });
    drawOverlay();
    return;
  }
  if (drag && drag.moved < 4) {
    const j = jointAt(ev, 12);
    if (j !== null) select(j);
  }
  if (pointers.size === 0) drag = null;
}
overlay.addEventListener("pointerup", endPointer);
overlay.addEventListener("pointercancel", endPointer);
overlay.addEventListener("wheel", (ev) => {
  ev.preventDefault();
  st.camera.distance *= Math.exp(0.0015 * ev.deltaY);
  sendView();
}, { passive: false });

window.addEventListener("keydown", (ev) => {
  const key = ev.key.toLowerCase();
  // Inputs keep their own keys (arrows move a slider); only undo/redo reach through.
  if (ev.target instanceof HTMLInputElement && !(ev.ctrlKey || ev.metaKey)) return;
  if ((ev.ctrlKey || ev.metaKey) && key === "z") { ev.preventDefault(); send({ type: ev.shiftKey ? "redo" : "undo" }); }
  else if ((ev.ctrlKey || ev.metaKey) && key === "y") { ev.preventDefault(); send({ type: "redo" }); }
  else if (key === " ") { ev.preventDefault(); togglePlay(); }
  else if (ev.key === "ArrowLeft") { ev.preventDefault(); setFrame(st.frame - 1); }
  else if (ev.key === "ArrowRight") { ev.preventDefault(); setFrame(st.frame + 1); }
  else if (key === "f" && !ev.ctrlKey) frameObject();
});
window.addEventListener("resize", sendView);
ws.onopen = () => status("connected");
