// The live arm: state snapshots from /events (Server-Sent Events, ~30 per second), drawn at
// screen rate on a 2D canvas with a hand-made perspective projection (no library: the lab
// laptop may be offline). World frame of the tare: z up, metres; the shoulder at the origin.
// window.armcapdView exposes what the page shows (for tests and the curious).
"use strict";

const view = window.armcapdView = {
  sse: "connecting", connected: false, seq: null, t: null, elbow_deg: null, elbowText: "—",
  flags: [], frames: 0, drawn: 0, snapshots: 0,
};
const $ = (id) => document.getElementById(id);
const canvas = $("scene"), ctx = canvas.getContext("2d");
const cam = { yaw: -2.2, pitch: 0.3, zoom: 1 };   // the distance: 2.8 arm lengths times zoom
let prev = null, cur = null;          // the two newest snapshots, with their arrival (ms)
const trail = [];                     // recent wrist positions, shoulder-relative
const TRAIL = 45;

// --- the feed ------------------------------------------------------------------------------
function connect() {
  const es = new EventSource("events");
  es.onopen = () => { view.sse = "open"; };
  es.onmessage = (ev) => {
    const s = JSON.parse(ev.data);
    s.at = performance.now();
    prev = cur; cur = s;
    view.snapshots++;
    update(s);
  };
  es.onerror = () => {            // the view server went away: EventSource retries by itself
    view.sse = "error";
    view.connected = false;
    banner("gone", "the view server is not reachable — retrying…");
  };
}

function banner(cls, text) {
  const b = $("banner");
  b.className = cls;
  b.textContent = text;
}

function fmt(x, digits) { return x === null || x === undefined ? "—" : x.toFixed(digits); }

function chips(s) {
  const B = s.flag_bits, p = s.pose, out = [];
  if (!p) return out;
  const now = p.flags, seen = s.recent_flags;
  const has = (bits, mask) => (bits & mask) !== 0;
  if (has(seen, B.ACC_HIGH_SAT | B.GYRO_HIGH_SAT | B.INVALID)) out.push(["bad", "SATURATED: pose invalid"]);
  else if (has(seen, B.ACC_LOW_SAT | B.GYRO_LOW_SAT)) out.push(["warn", "high range in use"]);
  if (has(now, B.NO_TARE)) out.push(["bad", "no tare: hold the arm still"]);
  else if (has(now, B.IN_TARE)) out.push(["warn", "taring…"]);
  else out.push(["ok", "tared"]);
  if (has(seen, B.RECONNECTED)) out.push(["bad", "reconnected: re-tare"]);
  if (has(seen, B.GAP)) out.push(["warn", "samples missing"]);
  if (has(now, B.STILL)) out.push(["info", "still"]);
  else if (!has(now, B.NO_TARE)) out.push(["info", "moving"]);
  if (has(now, B.HEADING_FALLBACK)) out.push(["warn", "heading fallback"]);
  const st = s.status;
  if (st && st.calibration) out.push(st.calibration.source ? ["ok", "calibrated"] : ["bad", "uncalibrated"]);
  return out;
}

function update(s) {
  view.connected = s.connected;
  if (s.connected) {
    banner("live", `live — ${s.endpoint}` + (s.restarts ? ` (daemon restarted ${s.restarts}×)` : ""));
  } else if (s.silent_s === null) {
    banner("gone", `waiting for the daemon at ${s.endpoint}…`);
  } else {
    banner("gone", `the daemon is not answering at ${s.endpoint} (silent for ${s.silent_s.toFixed(0)} s) — reconnecting…`);
  }
  const p = s.pose;
  if (p) {
    view.seq = p.seq;
    view.t = p.t;
    view.elbow_deg = p.elbow_deg;
    view.elbowText = p.elbow_deg === null ? "—" : `${p.elbow_deg.toFixed(1)}°`;
    $("elbow").textContent = view.elbowText;
    $("seq").textContent = p.seq;
    if (p.wrist !== null && p.upper[0] !== null && s.links) {
      trail.push(wristOf(p, s.links));
      if (trail.length > TRAIL) trail.shift();
    }
  }
  const c = chips(s);
  view.flags = c.map((x) => x[1]);
  $("flags").replaceChildren(...c.map(([cls, text]) => {
    const e = document.createElement("span");
    e.className = `chip ${cls}`;
    e.textContent = text;
    return e;
  }));
  const st = s.status;
  if (st) {
    $("rate").textContent = `${fmt(st.rate_hz, 1)} Hz of ${fmt(st.nominal_rate_hz, 0)}`;
    $("lost").textContent = `${st.lost} (${st.gaps} gaps)`;
    const lag = st.publish_lag_ms || {};
    $("lag").textContent = `${fmt(lag.mean, 2)} / ${fmt(lag.max, 2)} ms`;
    $("saturations").textContent = st.saturations;
    $("driver").textContent = `${st.driver} (${st.driver_state}), ${st.reconnects} reconnects`;
    $("calibration").textContent = st.calibration.source || "none";
    $("recording").textContent = st.recording || "no";
    $("trial").textContent = st.trial ? `${st.trial.label || "(no label)"} since seq ${st.trial.seq}` : "none";
    $("marker").textContent = st.last_marker ? `${st.last_marker.label} at seq ${st.last_marker.seq}` : "none";
  }
}

// --- geometry ------------------------------------------------------------------------------
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const scale = (a, k) => [a[0] * k, a[1] * k, a[2] * k];
function unit(a) { const n = Math.hypot(a[0], a[1], a[2]) || 1; return scale(a, 1 / n); }
function lerp(a, b, t) { return add(scale(a, 1 - t), scale(b, t)); }
function elbowOf(p, L) { return scale(p.upper, L.upper_arm); }
function wristOf(p, L) { return add(elbowOf(p, L), scale(p.fore, L.forearm)); }

function armLength() {
  const L = (cur && cur.links) || { upper_arm: 0.3, forearm: 0.3 };
  return L.upper_arm + L.forearm;
}

// world point -> [screen x, screen y, depth]; the camera orbits a point just below the
// shoulder, far enough for the arm to fit in any pose
function project(q, w, h) {
  const len = armLength(), dist = 2.8 * len * cam.zoom;
  const target = [0, 0, -0.15 * len];
  const x = q[0] - target[0], y = q[1] - target[1], z = q[2] - target[2];
  const cy = Math.cos(cam.yaw), sy = Math.sin(cam.yaw), cp = Math.cos(cam.pitch), sp = Math.sin(cam.pitch);
  const x1 = cy * x + sy * y, y1 = -sy * x + cy * y;
  const depth = cp * y1 - sp * z, up = sp * y1 + cp * z;
  const f = 1.25 * Math.min(w, h) / (dist + depth);
  return [w / 2 + x1 * f, h / 2 - up * f, dist + depth];
}

function line(a, b, w, h, color, width) {
  const A = project(a, w, h), B = project(b, w, h);
  if (A[2] <= 0.05 || B[2] <= 0.05) return;
  ctx.strokeStyle = color;
  ctx.lineWidth = width;
  ctx.beginPath(); ctx.moveTo(A[0], A[1]); ctx.lineTo(B[0], B[1]); ctx.stroke();
}

function dot(q, w, h, color, r) {
  const Q = project(q, w, h);
  if (Q[2] <= 0.05) return;
  ctx.fillStyle = color;
  ctx.beginPath(); ctx.arc(Q[0], Q[1], r * 2.8 * armLength() * cam.zoom / Q[2], 0, 2 * Math.PI); ctx.fill();
}

function text(q, w, h, s, color) {
  const Q = project(q, w, h);
  ctx.fillStyle = color;
  ctx.fillText(s, Q[0] + 10, Q[1] - 10);
}

function drawScene(w, h) {
  const L = (cur && cur.links) || { upper_arm: 0.3, forearm: 0.3 };
  const floor = -(L.upper_arm + L.forearm) - 0.1, half = Math.ceil(12 * armLength());
  for (let i = -half; i <= half; i++) {      // the floor, 0.1 m squares
    const c = i === 0 ? "#3a4552" : "#262e38";
    line([i / 10, -half / 10, floor], [i / 10, half / 10, floor], w, h, c, 1);
    line([-half / 10, i / 10, floor], [half / 10, i / 10, floor], w, h, c, 1);
  }
  line([0, 0, 0], [0.15, 0, 0], w, h, "#e5484d", 2);     // the world axes at the shoulder
  line([0, 0, 0], [0, 0.15, 0], w, h, "#3fb96b", 2);
  line([0, 0, 0], [0, 0, 0.15], w, h, "#4ea1ff", 2);
  ctx.font = "12px system-ui, sans-serif";
  text([0.15, 0, 0], w, h, "x", "#e5484d"); text([0, 0.15, 0], w, h, "y", "#3fb96b");
  text([0, 0, 0.15], w, h, "z", "#4ea1ff");
  const p = cur && cur.pose;
  if (!p || p.upper[0] === null || p.fore[0] === null) {
    ctx.fillStyle = "#8a96a3";
    ctx.font = "18px system-ui, sans-serif";
    ctx.fillText(cur && cur.connected ? "no pose yet: waiting for the tare (hold the arm still)"
                 : "no pose", 20, 34);
    return;
  }
  // between the two newest snapshots, so that the arm moves at screen rate, not in 30 Hz steps
  let up = p.upper, fo = p.fore;
  const q = prev && prev.pose;
  if (q && q.upper[0] !== null && q.fore[0] !== null && cur.at > prev.at) {
    const t = Math.min(1, (performance.now() - cur.at) / (cur.at - prev.at));
    up = unit(lerp(q.upper, p.upper, t));
    fo = unit(lerp(q.fore, p.fore, t));
  }
  const elbow = scale(up, L.upper_arm), wrist = add(elbow, scale(fo, L.forearm));
  const shadow = (a) => [a[0], a[1], floor];
  line(shadow([0, 0, 0]), shadow(elbow), w, h, "#0b0e12", 7);   // shadows on the floor
  line(shadow(elbow), shadow(wrist), w, h, "#0b0e12", 7);
  for (let i = 1; i < trail.length; i++) {                      // the wrist's recent path
    const a = (i / trail.length) * 0.8;
    line(trail[i - 1], trail[i], w, h, `rgba(255,138,61,${a.toFixed(2)})`, 2);
  }
  line([0, 0, 0], elbow, w, h, "#4ea1ff", 9);
  line(elbow, wrist, w, h, "#ff8a3d", 8);
  dot([0, 0, 0], w, h, "#dce3ea", 9);
  dot(elbow, w, h, "#dce3ea", 8);
  dot(wrist, w, h, "#ffd2b0", 7);
  ctx.font = "bold 16px system-ui, sans-serif";
  text(elbow, w, h, view.elbowText, "#dce3ea");
  text([0, 0, 0], w, h, "shoulder", "#8a96a3");
  text(wrist, w, h, "wrist", "#8a96a3");
}

function frame() {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
    canvas.width = Math.round(w * dpr);
    canvas.height = Math.round(h * dpr);
  }
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  drawScene(w, h);
  view.frames++;
  if (cur && cur.pose) view.drawn = cur.pose.seq;
  requestAnimationFrame(frame);
}

// --- turning the view ------------------------------------------------------------------------
let drag = null;
canvas.addEventListener("pointerdown", (e) => { drag = [e.clientX, e.clientY]; canvas.setPointerCapture(e.pointerId); });
canvas.addEventListener("pointerup", () => { drag = null; });
canvas.addEventListener("pointermove", (e) => {
  if (!drag) return;
  cam.yaw -= (e.clientX - drag[0]) * 0.01;
  cam.pitch = Math.max(-1.4, Math.min(1.4, cam.pitch + (e.clientY - drag[1]) * 0.01));
  drag = [e.clientX, e.clientY];
});
canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  cam.zoom = Math.max(0.3, Math.min(4, cam.zoom * Math.exp(e.deltaY * 0.001)));
}, { passive: false });

connect();
requestAnimationFrame(frame);
