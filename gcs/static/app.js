// trackjam operator console: renders the snapshots the server pushes over /ws; commands go to /api/*.
// No build step, no libraries. All text from the wire goes through textContent (never innerHTML).
"use strict";

const NS = "http://www.w3.org/2000/svg";
const token = (new URLSearchParams(location.hash.slice(1))).get("token") || sessionStorage.getItem("tj-token") || "";
if (token) sessionStorage.setItem("tj-token", token);
let snap = null;          // the last snapshot
let snapAt = 0;           // performance.now() when it arrived: ages count up from it between snapshots
let online = false;
let live = null;          // the latest pushed snapshot while reviewing an older one
let review = null;        // {seq, step} of the snapshot shown from the timeline, null when live
const events = [];
const MAX_EVENTS = 1000;
const trails = {};        // agent id -> [[t, x, y], ...] of where the map drew it (t: mission seconds, else wall)
const TRAIL_S = 40;
const stepTimes = {};     // agent id -> Map(step -> step duration s), from the companions' status
const STEP_TIMES_KEPT = 300;
// per-agent colours, used on the map, the trails, the altitude view and the cards (no red/green: those mean interference/jamming)
const PALETTE = ["#1f77b4", "#ff7f0e", "#17a2b8", "#8c564b", "#e377c2", "#9e9d24", "#3949ab", "#f9a825", "#546e7a"];
const colour = (id) => PALETTE[(Number(id) - 1) % PALETTE.length];

function el(tag, attrs, text) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}
function svg(tag, attrs, text) {
  const e = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}
const fmt = (v, d = 1) => (v === null || v === undefined) ? "-" : Number(v).toFixed(d);
const yn = (v) => (v === null || v === undefined) ? "-" : (v ? "yes" : "no");
const since = () => (performance.now() - snapAt) / 1000;   // seconds since the snapshot arrived
const age = (v) => (v === null || v === undefined) ? null : v + since();

// ------------------------------------------------------------------ live feed
function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/ws` + (token ? `?token=${encodeURIComponent(token)}` : ""));
  ws.onopen = () => { online = true; };
  ws.onclose = () => { online = false; setTimeout(connect, 1000); };
  ws.onmessage = (m) => {
    const s = JSON.parse(m.data);
    if (review) {   // reviewing: keep the events, show the old picture
      for (const e of s.events) events.push(e);
      live = s;
      return;
    }
    snap = s;
    snapAt = performance.now();
    for (const e of snap.events) events.push(e);
    if (events.length > MAX_EVENTS) events.splice(0, events.length - MAX_EVENTS);
    for (const a of snap.agents) {
      if (a.last_step === null || a.last_step_duration_s === null) continue;
      const m = stepTimes[a.id] || (stepTimes[a.id] = new Map());
      m.set(a.last_step, a.last_step_duration_s);
      if (m.size > STEP_TIMES_KEPT) m.delete(m.keys().next().value);
    }
    const t = snap.clock ? snap.clock.time_s : snapAt / 1000;   // lock-step runs faster than the wall clock
    for (const a of snap.agents) {
      const p = a.card.position;
      if (!p) continue;
      const tr = trails[a.id] || (trails[a.id] = []);
      const last = tr[tr.length - 1];
      if (last && t < last[0]) tr.length = 0;   // a new run
      if (!last || Math.hypot(last[1] - p[0], last[2] - p[1]) > 0.5) tr.push([t, p[0], p[1]]);
      while (tr.length && t - tr[0][0] > TRAIL_S) tr.shift();
    }
    render();
  };
}

// ------------------------------------------------------------------ map view: centre (m) and scale (px per m), zoom and pan
const W = 600, H = 600;
const view = { cx: 150, cy: 150, s: 1.8, mode: "team" };   // mode: area / team follow the data; manual stays put

function fitBox(x0, y0, x1, y1) {
  view.cx = (x0 + x1) / 2; view.cy = (y0 + y1) / 2;
  view.s = Math.min(W / Math.max(x1 - x0, 1), H / Math.max(y1 - y0, 1)) * 0.9;
}
function fitArea() {
  const g = snap.geometry;
  fitBox(g.area_min[0], g.area_min[1], g.area_max[0], g.area_max[1]);
}
function fitTeam() {
  const pts = snap.agents.filter((a) => a.card.position).map((a) => a.card.position);
  if (snap.estimate) pts.push(snap.estimate.mean);
  if (snap.truth) pts.push(snap.truth.target);
  if (!pts.length) { fitArea(); return; }
  const R = snap.geometry.radius_m * 1.6;
  const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
  let x0 = Math.min(...xs) - R, x1 = Math.max(...xs) + R, y0 = Math.min(...ys) - R, y1 = Math.max(...ys) + R;
  const span = Math.max(x1 - x0, y1 - y0, 80);   // never closer than 80 m across
  const mx = (x0 + x1) / 2, my = (y0 + y1) / 2;
  fitBox(mx - span / 2, my - span / 2, mx + span / 2, my + span / 2);
}
const X = (x) => W / 2 + (x - view.cx) * view.s;
const Y = (y) => H / 2 - (y - view.cy) * view.s;

function niceStep(metres) {   // 1, 2, 5 x 10^k not above `metres`
  const p = Math.pow(10, Math.floor(Math.log10(metres)));
  for (const m of [5, 2, 1]) if (m * p <= metres) return m * p;
  return p;
}

let k = 1;   // text and marker size factor: the map is drawn in 600 units whatever its width on screen
function renderMap() {
  const m = document.getElementById("map");
  k = Math.min(2, Math.max(1, 0.9 * W / Math.max(1, m.getBoundingClientRect().width)));
  if (view.mode === "area") fitArea();
  else if (view.mode === "team") fitTeam();
  document.getElementById("view-mode").textContent =
    `view: ${view.mode === "manual" ? "manual (drag to pan, wheel to zoom)" : "fit " + view.mode}`;
  m.replaceChildren();
  const g = snap.geometry, s = view.s;
  // grid, labelled in mission metres
  const step = niceStep(120 / s);
  const gx0 = view.cx - W / 2 / s, gx1 = view.cx + W / 2 / s, gy0 = view.cy - H / 2 / s, gy1 = view.cy + H / 2 / s;
  const grid = svg("g", { id: "grid" });
  for (let x = Math.ceil(gx0 / step) * step; x <= gx1; x += step) {
    grid.append(svg("line", { x1: X(x), x2: X(x), y1: 0, y2: H, stroke: "#eceff1" }));
    grid.append(svg("text", { x: X(x) + 2, y: H - 4, "font-size": 9 * k, fill: "#90a4ae" }, `${Math.round(x)}`));
  }
  for (let y = Math.ceil(gy0 / step) * step; y <= gy1; y += step) {
    grid.append(svg("line", { x1: 0, x2: W, y1: Y(y), y2: Y(y), stroke: "#eceff1" }));
    grid.append(svg("text", { x: 2, y: Y(y) - 2, "font-size": 9 * k, fill: "#90a4ae" }, `${Math.round(y)}`));
  }
  m.append(grid);
  m.append(svg("rect", { id: "geofence", x: X(g.area_min[0]), y: Y(g.area_max[1]), width: (g.area_max[0] - g.area_min[0]) * s,
    height: (g.area_max[1] - g.area_min[1]) * s, fill: "none", stroke: "#555", "stroke-dasharray": "6 3" }));
  m.append(svg("text", { x: X(g.area_min[0]) + 3, y: Y(g.area_max[1]) + 12, "font-size": 10 * k, fill: "#555" },
    `geofence ${fmt(g.area_max[0] - g.area_min[0], 0)} x ${fmt(g.area_max[1] - g.area_min[1], 0)} m, ceiling ${fmt(g.area_max[2], 0)} m`));
  const zTop = Math.max(g.area_max[2], 1);
  for (const [lo, hi] of g.obstacles) {
    const shade = Math.round(200 - 120 * Math.min(1, hi[2] / zTop));   // taller: darker
    m.append(svg("rect", { class: "obstacle", x: X(lo[0]), y: Y(hi[1]), width: (hi[0] - lo[0]) * s, height: (hi[1] - lo[1]) * s,
      fill: `rgb(${shade},${shade + 10},${shade + 18})`, stroke: "#37474f" }));
    m.append(svg("text", { class: "obstacle-height", x: X((lo[0] + hi[0]) / 2), y: Y((lo[1] + hi[1]) / 2) + 4, "font-size": 11 * k,
      "text-anchor": "middle", fill: shade < 140 ? "#fff" : "#263238", "font-weight": 700 }, `${fmt(hi[2], 0)} m`));
  }
  if (g.goal) {
    const [gx, gy] = g.goal, [sx, sy] = g.goal_size;
    m.append(svg("rect", { id: "goal", "data-source": g.goal_source, x: X(gx - sx / 2), y: Y(gy + sy / 2), width: sx * s,
      height: sy * s, fill: "rgba(255,193,7,0.3)", stroke: "#ff8f00" }));
    const right = X(gx) > W * 0.6;
    m.append(svg("text", { id: "goal-label", x: right ? X(gx + sx / 2) : X(gx - sx / 2), y: Y(gy - sy / 2) + 12 * k,
      "font-size": 10 * k, fill: "#e65100", "text-anchor": right ? "end" : "start", stroke: "#fff", "stroke-width": 3,
      "paint-order": "stroke" }, `target's assumed goal (${g.goal_source})`));
  }
  // trails, then plans, in each agent's colour
  for (const a of snap.agents) {
    const tr = trails[a.id];
    if (tr && tr.length > 1) {
      m.append(svg("polyline", { class: "trail", "data-agent": a.id, points: tr.map(([, x, y]) => `${X(x)},${Y(y)}`).join(" "),
        fill: "none", stroke: colour(a.id), "stroke-opacity": 0.45, "stroke-width": 2 }));
    }
  }
  const est = snap.estimate;
  if (est) {
    const [ex, ey] = est.mean;
    const deg = -est.ellipse.angle * 180 / Math.PI;
    m.append(svg("ellipse", { id: "est-ellipse", cx: X(ex), cy: Y(ey), rx: Math.max(1, est.ellipse.a * s), ry: Math.max(1, est.ellipse.b * s),
      transform: `rotate(${deg} ${X(ex)} ${Y(ey)})`, fill: "rgba(106,27,154,0.15)", stroke: "#6a1b9a",
      "stroke-dasharray": est.stale ? "3 3" : "" }));
    if (est.predicted.length) {
      const pts = [[ex, ey], ...est.predicted].map(([x, y]) => `${X(x)},${Y(y)}`).join(" ");
      m.append(svg("polyline", { id: "est-track", points: pts, fill: "none", stroke: "#6a1b9a", "stroke-dasharray": "4 2" }));
    }
  }
  const pos = {};
  for (const a of snap.agents) if (a.card.position) pos[a.id] = a.card.position;
  // the jamming graph: who jams the target (line to the estimate), which pairs interfere (red line, labelled)
  const tgt = est ? est.mean : (snap.truth ? snap.truth.target : null);
  for (const [i] of snap.pairs.jamming) {
    if (!pos[i] || !tgt) continue;
    m.append(svg("line", { class: "jam-edge", "data-agent": i, x1: X(pos[i][0]), y1: Y(pos[i][1]), x2: X(tgt[0]), y2: Y(tgt[1]),
      stroke: "#2e7d32", "stroke-width": 2.5 }));
  }
  const drawn = new Set();
  for (const [i, j] of snap.pairs.interference) {
    const key = [Math.min(i, j), Math.max(i, j)].join("-");
    if (drawn.has(key) || !pos[i] || !pos[j]) continue;
    drawn.add(key);
    m.append(svg("line", { class: "intf-edge", "data-pair": key, x1: X(pos[i][0]), y1: Y(pos[i][1]), x2: X(pos[j][0]), y2: Y(pos[j][1]),
      stroke: "#c62828", "stroke-width": 3, "stroke-dasharray": "5 3" }));
    m.append(svg("text", { x: (X(pos[i][0]) + X(pos[j][0])) / 2 + 4, y: (Y(pos[i][1]) + Y(pos[j][1])) / 2 - 4, "font-size": 11 * k,
      fill: "#c62828", "font-weight": 700 }, `${Math.min(i, j)}\u2194${Math.max(i, j)} interfere`));
  }
  if (est) m.append(svg("circle", { id: "est-mean", cx: X(est.mean[0]), cy: Y(est.mean[1]), r: 4, fill: "#6a1b9a" }));
  if (snap.truth) {
    const [tx, ty] = snap.truth.target;
    m.append(svg("path", { id: "truth-target", d: `M${X(tx) - 5},${Y(ty) - 5}L${X(tx) + 5},${Y(ty) + 5}M${X(tx) - 5},${Y(ty) + 5}L${X(tx) + 5},${Y(ty) - 5}`,
      stroke: "#000", "stroke-width": 2 }));
  }
  for (const a of snap.agents) {
    const p = a.card.position;
    if (!p) continue;
    const [ax, ay] = p;
    const c = colour(a.id), fromMav = a.card.position_source === "mavlink";
    const off = a.state !== "ok" && !(fromMav && a.vehicle && a.vehicle.state === "ok");
    if (a.plan.length && a.state === "ok") {
      const pts = [[ax, ay], ...a.plan].map(([x, y]) => `${X(x)},${Y(y)}`).join(" ");
      m.append(svg("polyline", { class: "plan", "data-agent": a.id, points: pts, fill: "none", stroke: c, "stroke-width": 1.5,
        "stroke-dasharray": "2 2" }));
    }
    m.append(svg("circle", { class: "sensing", "data-agent": a.id, "data-jamming": a.jamming, "data-interfering": a.interfering,
      cx: X(ax), cy: Y(ay), r: g.radius_m * s, fill: a.jamming ? "rgba(46,125,50,0.18)" : "rgba(0,0,0,0.02)",
      stroke: a.interfering ? "#c62828" : c, "stroke-width": a.interfering ? 2.5 : 1.2, "stroke-dasharray": off ? "4 3" : "" }));
    const hd = a.heading_rad === null ? Math.PI / 2 : a.heading_rad;
    const co = Math.cos(hd), sn = Math.sin(hd), L = 10 * k, Wd = 6 * k;
    const tip = [X(ax) + L * co, Y(ay) - L * sn];
    const l = [X(ax) - Wd * co - Wd * sn, Y(ay) + Wd * sn - Wd * co];
    const r = [X(ax) - Wd * co + Wd * sn, Y(ay) + Wd * sn + Wd * co];
    m.append(svg("polygon", { class: "agent", "data-agent": a.id, "data-source": a.card.position_source, points: `${tip} ${l} ${r}`,
      fill: fromMav ? "#fff" : (off ? "#bbb" : c), stroke: off ? "#999" : c, "stroke-width": fromMav ? 2.5 : 1 }));
    const label = `${a.id}${fromMav ? " (MAVLink)" : ""}${a.card.severity === "alarm" ? " !" : ""}`;
    m.append(svg("text", { x: X(ax) + 9, y: Y(ay) + 13, "font-size": 12 * k, "font-weight": 700, fill: off ? "#999" : c,
      stroke: "#fff", "stroke-width": 3, "paint-order": "stroke" }, label));
  }
  // scale bar (bottom left) and north arrow (top right), on top of everything
  const bar = niceStep(150 / s);
  const bx = 14, by = H - 22;
  m.append(svg("rect", { x: bx - 4, y: by - 16 * k, width: bar * s + 40 * k, height: 26 * k, fill: "rgba(255,255,255,0.85)" }));
  m.append(svg("path", { id: "scale-bar", d: `M${bx},${by - 5}V${by}H${bx + bar * s}V${by - 5}`, fill: "none", stroke: "#000", "stroke-width": 2 }));
  m.append(svg("text", { id: "scale-label", x: bx + bar * s + 4, y: by + 1, "font-size": 12 * k }, `${bar} m`));
  const nx = W - 24, ny = H - 60 * k;   // bottom right, clear of the labels along the top
  m.append(svg("rect", { x: nx - 14 * k, y: ny - 16 * k, width: 28 * k, height: 56 * k, fill: "rgba(255,255,255,0.85)" }));
  m.append(svg("text", { x: nx, y: ny, "font-size": 12 * k, "text-anchor": "middle", "font-weight": 700 }, "N"));
  m.append(svg("path", { id: "north-arrow", d: `M${nx},${ny + 4 * k}l${7 * k},${22 * k}l${-7 * k},${-6 * k}l${-7 * k},${6 * k}z`, fill: "#000" }));
}

// altitude view: east (the map's horizontal axis, same zoom) against height, obstacles drawn to their height
function renderSide() {
  const m = document.getElementById("side");
  m.replaceChildren();
  const g = snap.geometry, Hs = 150, pad = 16;
  const z0 = g.area_min[2], z1 = Math.max(g.area_max[2], z0 + 1);
  const Z = (z) => Hs - pad - (z - z0) / (z1 - z0) * (Hs - 2 * pad);
  for (const z of [z0, (z0 + z1) / 2, z1]) {
    m.append(svg("line", { x1: 0, x2: W, y1: Z(z), y2: Z(z), stroke: z === z1 ? "#555" : "#eceff1", "stroke-dasharray": z === z1 ? "6 3" : "" }));
    m.append(svg("text", { x: 2, y: Z(z) - 2, "font-size": 9 * k, fill: "#607d8b" }, `${Math.round(z)} m`));
  }
  m.append(svg("text", { x: W - 4, y: 11, "font-size": 10 * k, fill: "#555", "text-anchor": "end" }, "altitude view (looking north): east vs height"));
  for (const [lo, hi] of g.obstacles) {
    m.append(svg("rect", { class: "side-obstacle", x: X(lo[0]), y: Z(hi[2]), width: (hi[0] - lo[0]) * view.s, height: Z(lo[2]) - Z(hi[2]),
      fill: "#b0bec5", stroke: "#546e7a" }));
  }
  if (snap.estimate) {
    const e = snap.estimate;
    m.append(svg("rect", { id: "side-est", x: X(e.mean[0]) - 3, y: Z(e.mean[2] + 2 * e.sigma_z), width: 6,
      height: Math.max(2, Z(e.mean[2] - 2 * e.sigma_z) - Z(e.mean[2] + 2 * e.sigma_z)), fill: "rgba(106,27,154,0.5)" }));
  }
  if (snap.truth) m.append(svg("text", { x: X(snap.truth.target[0]) - 4, y: Z(snap.truth.target[2]) + 4, "font-size": 12 * k }, "x"));
  for (const a of snap.agents) {
    const p = a.card.position;
    if (!p) continue;
    m.append(svg("circle", { class: "alt-agent", "data-agent": a.id, cx: X(p[0]), cy: Z(p[2]), r: 5,
      fill: a.card.position_source === "mavlink" ? "#fff" : colour(a.id), stroke: colour(a.id), "stroke-width": 2 }));
    m.append(svg("text", { x: X(p[0]) + 7, y: Z(p[2]) + 4, "font-size": 10 * k, fill: colour(a.id) }, `${a.id}: ${fmt(p[2], 0)} m`));
  }
}

function renderMetrics() {
  const m = document.getElementById("metrics");
  m.replaceChildren();
  const rows = snap.metrics, Wm = 690, Hm = 170, pad = 28;
  if (!rows.length) return;
  const k0 = rows[0].step, k1 = Math.max(rows[rows.length - 1].step, k0 + 1);
  const yMax = Math.max(3, ...rows.map((r) => Math.max(r.detections, r.interference)));
  const eMax = Math.max(5, ...rows.map((r) => r.tracking_error_m || 0));
  const Xm = (k) => pad + (k - k0) / (k1 - k0) * (Wm - 2 * pad);
  const Ym = (v) => Hm - pad - v / yMax * (Hm - 2 * pad);
  const YE = (v) => Hm - pad - v / eMax * (Hm - 2 * pad);
  m.append(svg("line", { x1: pad, x2: Wm - pad, y1: Hm - pad, y2: Hm - pad, stroke: "#555" }));
  m.append(svg("text", { x: pad, y: Hm - 8, "font-size": 10 }, `step ${k0}`));
  m.append(svg("text", { x: Wm - pad - 40, y: Hm - 8, "font-size": 10 }, `step ${k1}`));
  m.append(svg("text", { x: 2, y: Ym(yMax) + 4, "font-size": 10 }, `${yMax}`));
  m.append(svg("text", { x: Wm - pad + 2, y: YE(eMax) + 4, "font-size": 10, fill: "#1565c0" }, `${fmt(eMax, 0)}`));
  const line = (id, f, Yf, color) => {
    const pts = rows.filter((r) => f(r) !== null && f(r) !== undefined).map((r) => `${Xm(r.step)},${Yf(f(r))}`).join(" ");
    if (pts) m.append(svg("polyline", { id, points: pts, fill: "none", stroke: color, "stroke-width": 1.5 }));
  };
  line("m-detections", (r) => r.detections, Ym, "#2e7d32");
  line("m-interference", (r) => r.interference, Ym, "#c62828");
  line("m-error", (r) => r.tracking_error_m, YE, "#1565c0");
}

function renderAgentMetrics() {
  const m = document.getElementById("agent-metrics");
  m.replaceChildren();
  const Wm = 690, Hm = 120, pad = 24;
  const series = Object.entries(stepTimes).filter(([, mp]) => mp.size);
  if (!series.length) return;
  const steps = series.flatMap(([, mp]) => [...mp.keys()]);
  const k0 = Math.min(...steps), k1 = Math.max(k0 + 1, ...steps);
  const yMax = Math.max(0.1, ...series.flatMap(([, mp]) => [...mp.values()]));
  const Xm = (k) => pad + (k - k0) / (k1 - k0) * (Wm - 2 * pad);
  const Ym = (v) => Hm - pad - v / yMax * (Hm - 2 * pad);
  m.append(svg("line", { x1: pad, x2: Wm - pad, y1: Hm - pad, y2: Hm - pad, stroke: "#555" }));
  m.append(svg("text", { x: 2, y: Ym(yMax) + 4, "font-size": 10 }, `${fmt(yMax, 2)} s`));
  m.append(svg("text", { x: pad, y: Hm - 8, "font-size": 10 }, `step ${k0}`));
  m.append(svg("text", { x: Wm - pad - 40, y: Hm - 8, "font-size": 10 }, `step ${k1}`));
  for (const [id, mp] of series) {
    const pts = [...mp.entries()].sort((a, b) => a[0] - b[0]).map(([k, v]) => `${Xm(k)},${Ym(v)}`).join(" ");
    m.append(svg("polyline", { class: "agent-steptime", "data-agent": id, points: pts, fill: "none", stroke: colour(id),
      "stroke-width": 1.5 }));
  }
}

// ------------------------------------------------------------------ cards: companion | vehicle, flags, buttons
function kv(box, k, v) {
  const d = el("div");
  d.append(el("span", { class: "k" }, k + " "), document.createTextNode(v));
  box.append(d);
}
const ageText = (a, fresh) => a === null ? "never" : `${fmt(a, 1)} s ago${fresh ? "" : " (old)"}`;

function newCard(a) {
  const card = el("div", { class: "agent-card", "data-agent": a.id });
  card.style.borderLeftColor = colour(a.id);
  const title = el("div", { class: "title" });
  card.append(title, el("ul", { class: "flags" }));
  const cols = el("div", { class: "cols" });
  cols.append(el("div", { class: "src companion" }), el("div", { class: "src vehicle" }));
  card.append(cols);
  const b = el("div", { class: "buttons" });
  for (const c of ["hold", "return", "land"]) b.append(el("button", { "data-cmd": c, "data-target": a.id }, c[0].toUpperCase() + c.slice(1)));
  for (const c of ["land", "return"]) b.append(el("button", { "data-emergency": c, "data-target": a.id, class: "danger" }, `MAVLink ${c}`));
  card.append(b);
  document.getElementById("event-agent").append(el("option", { value: String(a.id) }, `agent ${a.id}`));
  return card;
}

function renderCards() {
  const box = document.getElementById("agents");
  const want = snap.agents.map((a) => String(a.id));
  for (const card of [...box.children]) if (!want.includes(card.dataset.agent)) card.remove();
  for (const a of snap.agents) {   // the server sends them in id order; appending keeps the DOM in that order
    let card = box.querySelector(`.agent-card[data-agent="${a.id}"]`);
    if (!card) card = newCard(a);
    box.append(card);
    card.setAttribute("data-state", a.state);
    card.setAttribute("data-severity", a.card.severity);
    const v = a.vehicle;
    card.setAttribute("data-vehicle", v ? v.state : "none");
    const title = card.querySelector(".title");
    const chip = el("span", { class: "chip" });
    chip.style.background = colour(a.id);
    const name = el("span");
    name.append(chip, document.createTextNode(`Agent ${a.id}`));
    title.replaceChildren(name, el("span", { class: "sev" }, a.card.severity));
    const fl = card.querySelector(".flags");
    fl.replaceChildren(...a.card.flags.slice(0, 2).map((f) => el("li", { class: f.severity, title: f.text }, f.text)));
    if (!a.card.flags.length) fl.append(el("li", { class: "none" }, a.card.severity === "unknown" ? "not heard yet" : "both sources agree"));
    if (a.card.flags.length > 2) fl.lastChild.textContent += ` (+${a.card.flags.length - 2} more)`;
    card.title = a.card.flags.map((f) => f.text).join("\n");
    // companion column
    const c = card.querySelector(".companion");
    c.setAttribute("data-state", a.state);
    c.replaceChildren(el("h3", {}, `companion: ${a.state}`));
    kv(c, "heard", ageText(age(a.status_age_s), a.state === "ok"));
    kv(c, "mode", a.mode || "-");
    kv(c, "safety", a.safety_state || "-");
    kv(c, "armed", yn(a.armed));
    kv(c, "step", `${a.last_step ?? "-"} (${fmt(a.last_step_duration_s, 2)} s)`);
    kv(c, "solve", `${fmt(a.solve_time_s, 3)} s ${a.solve_status || ""}`);
    kv(c, "jam", `${yn(a.jamming)}${a.interfering ? ", interfering" : ""}`);
    // vehicle column: what the autopilot itself says on the console's MAVLink link
    const vc = card.querySelector(".vehicle");
    vc.setAttribute("data-state", v ? v.state : "unknown");
    vc.replaceChildren(el("h3", {}, v ? `vehicle: ${v.state}` : (a.has_link ? "vehicle: not heard" : "vehicle: no link")));
    if (v) {
      kv(vc, "heartbeat", ageText(age(v.heartbeat_age_s), v.state === "ok"));
      kv(vc, "mode", `${v.mode.toUpperCase()}${v.landed_state && v.landed_state !== "in air" ? ", " + v.landed_state : ""}`);
      kv(vc, "armed", yn(v.armed));
      kv(vc, "battery", v.battery_fraction === null ? "unknown" : `${Math.round(v.battery_fraction * 100)} %` +
        (v.battery_voltage_v ? ` ${fmt(v.battery_voltage_v, 1)} V` : ""));
      kv(vc, "GPS", v.gps_fix === null ? "-" : `${v.gps_fix >= 3 ? "3D fix" : "fix " + v.gps_fix}, ${v.gps_satellites} sats`);
      kv(vc, "link", v.link_quality === null ? "-" : `${Math.round(v.link_quality * 100)} % (${fmt(v.rate_hz, 0)} msg/s)${v.signed ? ", signed" : ""}`);
      kv(vc, "at", v.position ? v.position.map((x) => fmt(x, 0)).join(", ") + " m" : `${fmt(v.relative_alt_m, 1)} m rel.`);
    } else {
      for (const key of ["heartbeat", "mode", "armed", "battery", "GPS", "link", "at"]) kv(vc, key, "-");   // same height
    }
    // buttons: companion commands need a live companion; MAVLink ones need only the vehicle link
    const replay = snap.run.replay;
    for (const btn of card.querySelectorAll("button[data-cmd]")) {
      btn.disabled = replay || Boolean(review) || a.state === "lost" || a.state === "unknown";
    }
    for (const btn of card.querySelectorAll("button[data-emergency]")) {
      btn.disabled = replay || Boolean(review) || !v || v.state === "lost" || v.state === "unknown";
      btn.title = a.verified ? (a.verified.ok ? `verified: ${a.verified.reason}` : `will be refused: ${a.verified.reason}`) : "";
    }
  }
  const f = document.getElementById("foreign");
  f.hidden = !(snap.foreign_vehicles && snap.foreign_vehicles.length);
  if (!f.hidden) f.textContent = `Other system ids on the GCS link (not this mission's, never commanded): ${snap.foreign_vehicles.join(", ")}`;
}

function renderEvents() {
  const cat = document.getElementById("event-filter").value;
  const txt = document.getElementById("event-text").value.toLowerCase();
  const src = document.getElementById("event-agent").value;
  const ol = document.getElementById("events");
  ol.replaceChildren();
  const shown = events.filter((e) => (!cat || e.category === cat) && (!src || e.source === src)
    && (!txt || e.text.toLowerCase().includes(txt))).slice(-200).reverse();
  for (const e of shown) {
    ol.append(el("li", { class: e.severity, "data-category": e.category },
      `[${e.source}] ${e.category}${e.step !== null ? " step " + e.step : ""}: ${e.text}`));
  }
}

function renderHeader() {
  document.getElementById("mission").textContent = snap.mission;
  const conn = document.getElementById("conn");
  conn.textContent = online ? "live" : "disconnected";
  conn.className = "badge " + (online ? "good" : "bad");
  document.body.setAttribute("data-conn", online ? "online" : "offline");
  document.body.setAttribute("data-run", snap.run.state);
  document.body.setAttribute("data-replay", String(snap.run.replay));
  document.getElementById("replay-badge").hidden = !snap.run.replay;
  const c = snap.clock;
  document.getElementById("clock").textContent = c ? `step ${c.step}  t = ${fmt(c.time_s)} s  (${c.mode})` : "no clock";
  const l = snap.links, box = document.getElementById("links");
  box.replaceChildren(
    el("span", { id: "link-zenoh", class: "badge " + (l.zenoh_encrypted ? "good" : "warn") }, l.zenoh_encrypted ? "zenoh TLS" : "zenoh not encrypted"),
    el("span", { id: "link-mavlink", class: "badge " + (l.mavlink_signed ? "good" : "warn") }, l.mavlink_signed ? "MAVLink signed" : "MAVLink unsigned"),
    el("span", { id: "link-token", class: "badge " + (l.token ? "good" : "warn") }, l.token ? "token auth" : "no token"));
  const b = document.getElementById("banner");
  let kind = snap.run.replay ? "replay" : snap.run.state, text = snap.run.text || "mission live";
  if (!online) {
    kind = "offline";
    text = `CONSOLE CONNECTION LOST: the picture below is ${fmt(since(), 0)} s old`;
  } else if (snap.run.state === "silent") {
    text = `NO COMPANION HEARD for ${fmt(age(snap.run.last_heard_age_s), 0)} s`;
  }
  if (review) {
    kind = "review";
    text = `REVIEW of step ${review.step ?? "?"} (${fmt(review.age + since(), 0)} s ago): commands off; press Live to return`;
  }
  b.setAttribute("data-kind", kind);
  b.textContent = text;
  document.body.setAttribute("data-review", String(Boolean(review)));
  const r = document.getElementById("estimate-readout");
  const e = snap.estimate;
  if (e) {
    const m = e.mean;
    r.textContent = `target estimate step ${e.step} (agents ${e.agents.join(",")}, ${fmt(age(e.age_s), 1)} s ago): ` +
      `p = (${fmt(m[0])}, ${fmt(m[1])}, ${fmt(m[2])}) m, v = (${fmt(m[3])}, ${fmt(m[4])}, ${fmt(m[5])}) m/s, ` +
      `95 % ellipse ${fmt(e.ellipse.a)} x ${fmt(e.ellipse.b)} m` +
      (snap.truth ? `; true (${fmt(snap.truth.target[0])}, ${fmt(snap.truth.target[1])}, ${fmt(snap.truth.target[2])})` : "");
    r.setAttribute("data-stale", e.stale);
    r.setAttribute("data-step", e.step);
  }
  const g = snap.geometry;
  document.getElementById("goal-now").textContent = g.goal ?
    `now: (${g.goal.map((x) => fmt(x, 0)).join(", ")}) from the ${g.goal_source}` : "now: unknown (constant-velocity model)";
  for (const btn of document.querySelectorAll("#team-commands button")) btn.disabled = snap.run.replay || Boolean(review);
}

function render() {
  if (!snap) return;
  renderHeader();
  renderMap();
  renderSide();
  renderMetrics();
  renderAgentMetrics();
  renderCards();
  renderEvents();
}
setInterval(render, 500);   // ages count up and a dead feed shows, between snapshots too

// ------------------------------------------------------------------ zoom and pan
const mapEl = document.getElementById("map");
const pxPerUnit = () => mapEl.getBoundingClientRect().width / W;
function zoomAt(factor, sx, sy) {   // keep the map point under (sx, sy) (viewBox units) in place
  const wx = view.cx + (sx - W / 2) / view.s, wy = view.cy - (sy - H / 2) / view.s;
  view.s = Math.min(50, Math.max(0.05, view.s * factor));
  view.cx = wx - (sx - W / 2) / view.s; view.cy = wy + (sy - H / 2) / view.s;
  view.mode = "manual";
  render();
}
mapEl.addEventListener("wheel", (ev) => {
  ev.preventDefault();
  const r = mapEl.getBoundingClientRect();
  zoomAt(ev.deltaY < 0 ? 1.25 : 0.8, (ev.clientX - r.left) / pxPerUnit(), (ev.clientY - r.top) / pxPerUnit());
}, { passive: false });
let drag = null;
mapEl.addEventListener("pointerdown", (ev) => { drag = [ev.clientX, ev.clientY]; mapEl.setPointerCapture(ev.pointerId); });
mapEl.addEventListener("pointermove", (ev) => {
  if (!drag) return;
  const k = pxPerUnit() * view.s;
  view.cx -= (ev.clientX - drag[0]) / k; view.cy += (ev.clientY - drag[1]) / k;
  drag = [ev.clientX, ev.clientY];
  view.mode = "manual";
  render();
});
mapEl.addEventListener("pointerup", () => { drag = null; });
document.getElementById("fit-team").addEventListener("click", () => { view.mode = "team"; render(); });
document.getElementById("fit-area").addEventListener("click", () => { view.mode = "area"; render(); });
document.getElementById("zoom-in").addEventListener("click", () => zoomAt(1.5, W / 2, H / 2));
document.getElementById("zoom-out").addEventListener("click", () => zoomAt(1 / 1.5, W / 2, H / 2));

// ------------------------------------------------------------------ review timeline: one snapshot a second, kept by the console
const authHeaders = () => token ? { Authorization: `Bearer ${token}` } : {};
const slider = document.getElementById("timeline");
async function pollTimeline() {
  try {
    const r = await fetch("/api/history", { headers: authHeaders() });
    if (!r.ok) return;
    const h = await r.json();
    if (!h.n) return;
    const atEnd = !review;
    slider.min = h.first.seq; slider.max = h.last.seq;
    if (atEnd) slider.value = h.last.seq;
    document.getElementById("timeline-at").textContent = review ? `step ${review.step ?? "?"}` :
      `live (${h.n >= 120 ? Math.round(h.n / 60) + " min" : h.n + " s"} kept)`;
  } catch (err) { /* the console is gone: the banner says so */ }
}
slider.addEventListener("input", async () => {
  if (Number(slider.value) >= Number(slider.max)) { goLive(); return; }
  const r = await fetch(`/api/history/${slider.value}`, { headers: authHeaders() });
  if (!r.ok) return;
  const s = await r.json();
  if (!review) live = snap;
  review = { seq: Number(slider.value), step: s.clock ? s.clock.step : null, age: Number(r.headers.get("X-Snapshot-Age")) };
  snap = s; snapAt = performance.now();
  for (const k of Object.keys(trails)) delete trails[k];   // trails belong to the live picture
  document.getElementById("timeline-at").textContent = `step ${review.step ?? "?"}`;
  render();
});
function goLive() {
  review = null;
  if (live) { snap = live; snapAt = performance.now(); live = null; }
  slider.value = slider.max;
  render();
}
document.getElementById("go-live").addEventListener("click", goLive);
setInterval(pollTimeline, 2000);

// ------------------------------------------------------------------ commands
function confirmThen(text, action) {
  const box = document.getElementById("confirm");
  document.getElementById("confirm-text").textContent = text;
  box.hidden = false;
  const yes = document.getElementById("confirm-yes"), no = document.getElementById("confirm-no");
  const close = () => { box.hidden = true; yes.onclick = null; no.onclick = null; };
  yes.onclick = () => { close(); action(); };
  no.onclick = close;
}

async function post(path, body) {
  const res = document.getElementById("cmd-result");
  res.setAttribute("data-ok", "");
  res.textContent = `${body.command || "emergency " + body.action} ${body.target}: sent, waiting for answers...`;
  try {
    const headers = { "Content-Type": "application/json" };
    if (token) headers["Authorization"] = `Bearer ${token}`;
    if (review) throw new Error("reviewing an old picture: press Live first");
    const r = await fetch(path, { method: "POST", headers, body: JSON.stringify(body) });
    if (!r.ok) {
      res.setAttribute("data-ok", "false");
      res.textContent = `refused by the console (${r.status}): ${await r.text()}`;
      return;
    }
    const j = await r.json();
    res.setAttribute("data-ok", String(j.ok));
    res.textContent = j.text;
  } catch (err) {
    res.setAttribute("data-ok", "false");
    res.textContent = `console unreachable: ${err}`;
  }
}

function num(id) { const v = document.getElementById(id).value; return v === "" ? NaN : Number(v); }

document.addEventListener("click", (ev) => {
  const b = ev.target.closest("button");
  if (!b || b.disabled) return;
  const target = b.getAttribute("data-target");
  if (target === null) return;
  const who = target === "all" ? "every agent" : `agent ${target}`;
  if (b.hasAttribute("data-cmd")) {
    const cmd = b.getAttribute("data-cmd");
    const body = { command: cmd, target: target === "all" ? "all" : Number(target) };
    let what = cmd;
    if (cmd === "set_goal") {
      body.goal = [num("goal-e"), num("goal-n"), num("goal-u")];
      if (body.goal.some(isNaN)) { document.getElementById("cmd-result").textContent = "set target's goal: enter E, N and U"; return; }
      what = `set the target's assumed destination to (${body.goal.join(", ")}) m`;
    } else if (cmd === "set_weights") {
      body.weights = [num("w1"), num("w2"), num("w3")];
      if (body.weights.some((w) => isNaN(w) || w < 0)) { document.getElementById("cmd-result").textContent = "set weights: three numbers >= 0"; return; }
      what = `set weights to (${body.weights.join(", ")})`;
    }
    confirmThen(`Send "${what}" to ${who}?`, () => post("/api/command", body));
  } else if (b.hasAttribute("data-emergency")) {
    const act = b.getAttribute("data-emergency");
    confirmThen(`EMERGENCY: command ${who} to ${act.toUpperCase()} directly over MAVLink (bypasses the companions)?`,
      () => post("/api/emergency", { action: act, target: target === "all" ? "all" : Number(target), mission: snap ? snap.mission : undefined }));
  }
});
for (const id of ["event-filter", "event-text", "event-agent"]) {
  document.getElementById(id).addEventListener("input", () => { if (snap) renderEvents(); });
}
connect();
