// racetree's web viewer: polls the viewer server's JSON API and draws the tree (SVG), the map
// (canvas), the details of the clicked node, the events and the timeline. No library: a tidy
// top-down layout is thirty lines, and every asset is served by `racetree view` itself.
"use strict";

const W = 150, H = 40, GX = 12, GY = 34;  // node box and gaps, px
const STATUS_MARK = { SUCCESS: "\u2714", FAILURE: "\u2718", RUNNING: "\u25B6", INVALID: "\u00B7" };
const state = {
  service: null, live: true, index: -1, frame: null, scene: null, sceneTries: 0, mapImage: null,
  collapsed: new Set(), selected: null, drawnKey: null, busy: false,
};
const $ = (id) => document.getElementById(id);
const esc = (s) => String(s).replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c]));
const fmt = (v, n = 2) => (typeof v === "number" ? v.toFixed(n) : "-");
// Simulated time is seconds since the run began; wall time is seconds since the epoch: a clock time.
const when = (t) => (typeof t !== "number" ? "-" : t > 1e8 ? new Date(t * 1000).toLocaleTimeString() : `${t.toFixed(2)} s`);
const short = (v, n = 160) => { const s = JSON.stringify(v); return s && s.length > n ? s.slice(0, n) + "\u2026" : s; };

async function getJSON(url) {
  const r = await fetch(url, { cache: "no-store" });
  if (!r.ok) throw new Error(`${url}: ${r.status}`);
  return r.json();
}

// --- services ---------------------------------------------------------------------------------
async function pollServices() {
  let list;
  try { list = await getJSON("/api/services"); } catch (e) { return; }
  const nav = $("services");
  if (!list.length) return;
  nav.innerHTML = list.map((s) => `<button type="button" data-id="${esc(s.id)}" class="${s.id === state.service ? "on" : ""}"
    title="${esc(s.tree)}">${esc(s.id)}</button>`).join("");
  if (!state.service || !list.some((s) => s.id === state.service)) selectService(list[0].id);
}

function selectService(id) {
  state.service = id; state.live = true; state.scene = null; state.sceneTries = 0; state.mapImage = null;
  state.selected = null; state.drawnKey = null; state.collapsed.clear();
  for (const b of $("services").querySelectorAll("button")) b.classList.toggle("on", b.dataset.id === id);
  loadScene();
  refresh();
}

async function loadScene() {
  const id = state.service;
  let scene;
  try { scene = await getJSON(`/api/scene?service=${encodeURIComponent(id)}`); } catch (e) { return; }
  if (id !== state.service) return;
  state.scene = scene;
  state.sceneTries += 1;
  if (scene.map) {
    const img = new Image();
    img.onload = () => { state.mapImage = img; drawMap(); };
    img.src = "data:image/png;base64," + scene.map.png;
  } else if (state.sceneTries < 10) {
    setTimeout(loadScene, 1500);  // the service answers its scene once it has loaded it
  }
}

// --- frames -------------------------------------------------------------------------------------
async function refresh() {
  if (!state.service) return;
  if (state.busy) { state.again = true; return; }  // a poll is in flight: fetch again when it is back
  state.busy = true; state.again = false;
  try {
    const q = state.live ? "" : `&index=${state.index}`;
    const frame = await getJSON(`/api/frame?service=${encodeURIComponent(state.service)}${q}`);
    if (frame.service === state.service) { state.frame = frame; render(); }
  } catch (e) { /* the server restarts or the service is gone: the next poll tries again */ }
  finally { state.busy = false; if (state.again) refresh(); }
}

function render() {
  const f = state.frame;
  renderBanner(f.status);
  if (!f.snapshot) { $("drive").textContent = "waiting for the first snapshot on racetree/tree"; return; }
  const snap = f.snapshot;
  $("clock").textContent = `t ${when(snap.time)} \u00B7 tick ${snap.tick}`;
  renderDrive(snap.decision, f.status);
  const key = `${f.index}/${f.count}/${snap.tick}/${[...state.collapsed].join(",")}/${state.selected}`;
  if (key !== state.drawnKey) { renderTree(snap); state.drawnKey = key; }
  renderDetails();
  renderEvents(f.events);
  renderTimeline();
  drawMap();
}

function renderBanner(status) {
  const b = $("banner");
  const text = status && status.waiting_for ? `Waiting for ${status.waiting_for}: ${status.hint}` : "";
  b.hidden = !text;
  b.textContent = text;
}

function renderDrive(d, status) {
  if (!d) return;
  const stopped = status && status.stopped_for ? ` \u00B7 stopped for <b>${esc(short(status.stopped_for, 80))}</b>` : "";
  $("drive").className = "drive";
  $("drive").innerHTML = `Drive <b>${fmt(d.speed)} m/s</b>, steering <b>${fmt(d.steering_angle, 3)} rad</b>
    \u2190 <b>${esc(d.source)}</b>: ${esc(d.reason)} <span class="muted">(priority ${d.priority})</span>${stopped}`;
}

// --- the tree -------------------------------------------------------------------------------------
function layout(snap) {
  const B = snap.behaviours, pos = {};
  let nextX = 0, maxDepth = 0;
  const place = (id, depth) => {
    const b = B[id];
    const kids = state.collapsed.has(id) ? [] : b.children.filter((k) => B[k]);
    let x;
    if (!kids.length) { x = nextX; nextX += W + GX; }
    else { const xs = kids.map((k) => place(k, depth + 1)); x = (xs[0] + xs[xs.length - 1]) / 2; }
    pos[id] = { x, y: depth * (H + GY), kids };
    maxDepth = Math.max(maxDepth, depth);
    return x;
  };
  place(snap.root || "1", 0);
  return { pos, width: nextX + 20, height: (maxDepth + 1) * (H + GY) + 20 };
}

function renderTree(snap) {
  const { pos, width, height } = layout(snap);
  const B = snap.behaviours, visited = new Set(snap.visited_path);
  const parts = [`<svg xmlns="http://www.w3.org/2000/svg" width="${width}" height="${height}" id="tree-svg">`];
  for (const [id, p] of Object.entries(pos)) {
    for (const k of p.kids) {
      const c = pos[k], cls = visited.has(id) && visited.has(k) ? "edge visited" : "edge";
      parts.push(`<path class="${cls}" d="M${p.x + W / 2 + 10},${p.y + H + 10} C${p.x + W / 2 + 10},${p.y + H + 26}
        ${c.x + W / 2 + 10},${c.y - 6} ${c.x + W / 2 + 10},${c.y + 10}"/>`);
    }
  }
  for (const [id, p] of Object.entries(pos)) {
    const b = B[id], data = b.data || {};
    const type = (data.Type || "").split(".").pop();
    const cls = `node ${b.status}${visited.has(id) ? " visited" : ""}${state.selected === id ? " selected" : ""}`;
    const sub = data.Feedback ? data.Feedback : type;
    parts.push(`<g class="${cls}" data-id="${id}" data-name="${esc(b.name)}" data-status="${b.status}"
      transform="translate(${p.x + 10},${p.y + 10})"><title>${esc(b.name)} (${esc(type)}): ${b.status}${data.Feedback ? " - " + esc(data.Feedback) : ""}</title>
      <rect width="${W}" height="${H}"/>
      <text x="6" y="15">${STATUS_MARK[b.status] || ""} ${esc(b.name.slice(0, 21))}</text>
      <text class="sub" x="6" y="31">${esc(sub.slice(0, 26))}</text></g>`);
    if (b.children.length) {
      const folded = state.collapsed.has(id);
      parts.push(`<g class="toggle" data-toggle="${id}" transform="translate(${p.x + 10 + W - 2},${p.y + 10 + H / 2})">
        <circle r="7"/><text y="4">${folded ? "+" : "\u2212"}</text></g>`);
    }
  }
  parts.push("</svg>");
  const box = $("tree");
  box.innerHTML = parts.join("");
  // Fit a wide tree to the panel while its labels stay readable; past that, scroll.
  const scale = Math.min(1, Math.max(0.55, (box.clientWidth - 4) / width));
  const svg = box.firstChild;
  svg.setAttribute("viewBox", `0 0 ${width} ${height}`);
  svg.setAttribute("width", String(Math.round(width * scale)));
  svg.setAttribute("height", String(Math.round(height * scale)));
}

$("tree").addEventListener("click", (ev) => {
  const toggle = ev.target.closest("[data-toggle]");
  if (toggle) {
    const id = toggle.dataset.toggle;
    if (state.collapsed.has(id)) state.collapsed.delete(id); else state.collapsed.add(id);
    state.drawnKey = null; render(); return;
  }
  const node = ev.target.closest(".node");
  if (node) { state.selected = node.dataset.id; state.drawnKey = null; render(); }
});

function renderDetails() {
  const el = $("details");
  const snap = state.frame && state.frame.snapshot;
  const b = snap && state.selected && snap.behaviours[state.selected];
  if (!b) { el.className = "muted"; el.textContent = "click a node in the tree"; return; }
  const data = b.data || {}, board = (snap.blackboard && snap.blackboard.data) || {};
  const rows = [["name", esc(b.name)], ["type", esc(data.Type || "")],
    ["status", `<span class="status" style="color:var(--${b.status})">${b.status}</span>`],
    ["feedback", esc(data.Feedback || "")]];
  for (const [k, v] of Object.entries(data.Parameters || {})) rows.push([`param ${esc(k)}`, esc(short(v))]);
  const keys = data.Keys || { read: [], write: [] };
  // Sensor values change every tick and are not in snapshots (the map draws pose and scan).
  const value = (k) => (k in board ? esc(short(board[k])) : k.startsWith("/sensors/") ? '<span class="muted">sensor, live on the map</span>' : "-");
  for (const k of keys.read || []) rows.push([`reads ${esc(k)}`, value(k)]);
  for (const k of keys.write || []) rows.push([`writes ${esc(k)}`, value(k)]);
  el.className = "";
  el.innerHTML = `<table id="details-table">${rows.map(([k, v]) => `<tr><td>${k}</td><td>${v}</td></tr>`).join("")}</table>`;
}

function renderEvents(events) {
  $("events").innerHTML = (events || []).slice().reverse().map((e) => {
    const { t, wall, type, ...rest } = e;
    return `<li><b>${when(t)}</b> ${esc(type)} ${esc(short(rest, 200))}</li>`;
  }).join("");
}

// --- the timeline -------------------------------------------------------------------------------
function renderTimeline() {
  const f = state.frame, tl = $("timeline");
  tl.max = Math.max(0, f.count - 1);
  if (state.live) tl.value = tl.max;
  $("live").classList.toggle("on", state.live);
  const span = f.times ? f.times[1] - f.times[0] : 0;
  $("when").textContent = state.live ? `live \u00B7 ${f.count} snapshots over ${fmt(span, 1)} s`
    : `t ${when(f.snapshot.time)} \u00B7 snapshot ${f.index + 1}/${f.count}`;
}

$("timeline").addEventListener("input", (ev) => {
  state.live = false; state.index = Number(ev.target.value); refresh();
});
$("live").addEventListener("click", () => { state.live = true; refresh(); });
$("services").addEventListener("click", (ev) => {
  const b = ev.target.closest("button"); if (b && b.dataset.id !== state.service) selectService(b.dataset.id);
});

// --- the map --------------------------------------------------------------------------------------
// red for red_s, green for green_s, then amber for amber_s (sim/world.py TrafficLight)
function lightState(l, t) {
  const amber = l.amber_s === undefined ? 3.0 : l.amber_s, cycle = l.red_s + l.green_s + amber;
  const p = (((t + (l.phase_s || 0)) % cycle) + cycle) % cycle;
  return p < l.red_s ? "red" : p < l.red_s + l.green_s ? "green" : "amber";
}
const LIGHT_FILL = { red: "#e0302a", amber: "#f0a020", green: "#27b04b" };

function mapBounds(scene, f) {
  if (scene && scene.map) {
    const m = scene.map;
    return [m.origin[0], m.origin[1], m.origin[0] + m.width * m.resolution, m.origin[1] + m.height * m.resolution];
  }
  const pts = [...((scene && scene.centerline) || []), ...((f && f.trail) || [])];
  if (!pts.length) return [-10, -10, 10, 10];
  const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
  return [Math.min(...xs) - 3, Math.min(...ys) - 3, Math.max(...xs) + 3, Math.max(...ys) + 3];
}

function drawMap() {
  const canvas = $("map"), g = canvas.getContext("2d"), f = state.frame, scene = state.scene || {};
  g.clearRect(0, 0, canvas.width, canvas.height);
  const [x0, y0, x1, y1] = mapBounds(scene, f);
  const s = Math.min(canvas.width / (x1 - x0), canvas.height / (y1 - y0));
  const ox = (canvas.width - s * (x1 - x0)) / 2, oy = (canvas.height - s * (y1 - y0)) / 2;
  const X = (x) => ox + (x - x0) * s, Y = (y) => oy + (y1 - y) * s;
  const line = (pts, colour, width, dash) => {
    if (!pts || pts.length < 2) return;
    g.beginPath(); g.strokeStyle = colour; g.lineWidth = width; g.setLineDash(dash || []);
    pts.forEach((p, i) => (i ? g.lineTo(X(p[0]), Y(p[1])) : g.moveTo(X(p[0]), Y(p[1]))));
    g.stroke(); g.setLineDash([]);
  };
  if (state.mapImage) {
    g.imageSmoothingEnabled = false;
    g.drawImage(state.mapImage, X(x0), Y(y1), (x1 - x0) * s, (y1 - y0) * s);
  }
  line(scene.centerline, "#8a929c", 1.5, [6, 4]);
  const snap = f && f.snapshot, board = (snap && snap.blackboard && snap.blackboard.data) || {};
  const t = snap ? snap.time : 0;
  const path = board["/mission/path"];
  const goals = (f && f.status && f.status.goals && f.status.goals.length ? f.status.goals : board["/mission/goals"]) || scene.goals || [];
  const current = board["/mission/goal"];
  goals.forEach((p, i) => {
    const on = Array.isArray(current) && Math.abs(current[0] - p[0]) < 1e-6 && Math.abs(current[1] - p[1]) < 1e-6;
    g.beginPath(); g.fillStyle = on ? "#f0a202" : "#ffd37a"; g.strokeStyle = "#7a5200"; g.lineWidth = on ? 2.5 : 1;
    g.arc(X(p[0]), Y(p[1]), on ? 8 : 6, 0, 2 * Math.PI); g.fill(); g.stroke();
    g.fillStyle = "#3b2a00"; g.font = "bold 10px sans-serif"; g.textAlign = "center"; g.fillText(String(i + 1), X(p[0]), Y(p[1]) + 3.5);
  });
  const lights = (f && f.status && Array.isArray(f.status.lights) ? f.status.lights : null) || scene.lights || [];
  for (const l of lights) {
    const state = "colour" in l ? l.colour : "state" in l ? l.state : lightState(l, t);
    g.beginPath(); g.fillStyle = LIGHT_FILL[state] || LIGHT_FILL.green; g.strokeStyle = "#111"; g.lineWidth = 1.5;
    g.arc(X(l.x), Y(l.y), 6, 0, 2 * Math.PI); g.fill(); g.stroke();
  }
  for (const sgn of (f && f.status && Array.isArray(f.status.signs) ? f.status.signs : null) || scene.signs || []) {
    g.beginPath(); g.fillStyle = "#c8102e";
    for (let k = 0; k < 8; k++) { const a = Math.PI / 8 + (k * Math.PI) / 4; g.lineTo(X(sgn.x) + 7 * Math.cos(a), Y(sgn.y) + 7 * Math.sin(a)); }
    g.closePath(); g.fill();
  }
  if (f && f.trail) line(f.trail, "#2f7fd8", 2);
  if (Array.isArray(path)) line(path, "#c2188b", 2.5);
  const pose = f && f.pose;
  if (pose && f.scan && f.scan.ranges) {
    g.fillStyle = "#e4572e";
    const [, px, py, yaw] = pose;
    f.scan.ranges.forEach((r, i) => {
      if (r === null || r <= 0) return;
      const a = yaw + f.scan.angle_min + i * f.scan.increment;
      g.fillRect(X(px + r * Math.cos(a)) - 1, Y(py + r * Math.sin(a)) - 1, 2, 2);
    });
  }
  if (pose) {
    const [, px, py, yaw] = pose, L = Math.max(9, 0.5 * s), cx = X(px), cy = Y(py);
    g.beginPath(); g.fillStyle = "#111";
    g.moveTo(cx + L * Math.cos(yaw), cy - L * Math.sin(yaw));
    g.lineTo(cx + 0.6 * L * Math.cos(yaw + 2.5), cy - 0.6 * L * Math.sin(yaw + 2.5));
    g.lineTo(cx + 0.6 * L * Math.cos(yaw - 2.5), cy - 0.6 * L * Math.sin(yaw - 2.5));
    g.closePath(); g.fill();
    canvas.dataset.car = `${px},${py},${yaw}`;
    canvas.dataset.carPx = `${Math.round(cx)},${Math.round(cy)}`;
  }
  canvas.dataset.draws = String(Number(canvas.dataset.draws || 0) + 1);
}

pollServices();
setInterval(pollServices, 1000);
setInterval(() => { if (state.live) refresh(); }, 250);
