// swarmd dashboard: follows /ws and draws the map, the distance plot and the node table.
// Plain browser JavaScript, no libraries: the page must work offline on a field laptop.
"use strict";

const PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd",
                 "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"];
const colour = (node) => PALETTE[node % PALETTE.length];

const view = {
  swarm: null,
  nodes: [],            // rows of the node table, as the server sends them
  estimates: [],        // {node, peer, x, y, yaw, world}
  history: new Map(),   // "a-b" (a ranging b) -> [[t, d, truth], ...], oldest first
  historyS: 30,
  lastUpdate: 0,
  updates: 0,
};
// For tests and the console: what the page holds now.
window.swarmdDashboard = view;

function pairKey(a, b) { return `${a}-${b}`; }

function addRanges(rows) {
  for (const [t, node, peer, d, truth] of rows) {
    const key = pairKey(node, peer);
    let list = view.history.get(key);
    if (!list) view.history.set(key, list = []);
    list.push([t, d, truth]);
  }
  const horizon = view.lastUpdate - view.historyS;  // the server's clock, not the browser's
  for (const list of view.history.values()) {
    let drop = 0;
    while (drop < list.length && list[drop][0] < horizon) drop++;
    if (drop) list.splice(0, drop);
  }
}

// -- the pair selector -------------------------------------------------------------------------

const pairSelect = document.getElementById("pair");

function updatePairs() {
  const pairs = new Set();
  for (const key of view.history.keys()) {
    const [a, b] = key.split("-").map(Number);
    pairs.add(a < b ? `${a}-${b}` : `${b}-${a}`);
  }
  const sorted = [...pairs].sort((p, q) => {
    const [a1, b1] = p.split("-").map(Number), [a2, b2] = q.split("-").map(Number);
    return a1 - a2 || b1 - b2;
  });
  const have = [...pairSelect.options].map((o) => o.value);
  if (sorted.join() === have.join()) return;
  const chosen = pairSelect.value;
  pairSelect.replaceChildren(...sorted.map((p) => {
    const option = document.createElement("option");
    option.value = p;
    option.textContent = p.replace("-", " – ");
    return option;
  }));
  if (sorted.includes(chosen)) pairSelect.value = chosen;
}
pairSelect.addEventListener("change", () => drawPlot());

// -- drawing -----------------------------------------------------------------------------------

function canvasContext(canvas) {
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  ctx.font = "12px system-ui, sans-serif";
  return ctx;
}

const textColour = () => getComputedStyle(document.body).color;

function drawMap() {
  const canvas = document.getElementById("map");
  const ctx = canvasContext(canvas);
  const placed = view.nodes.filter((n) => n.position);
  const truth = new Map(placed.map((n) => [n.node, n.position]));
  const marks = [];  // [x, y, node, filled, observer]
  for (const n of placed) marks.push([n.position[0], n.position[1], n.node, true, null]);
  for (const e of view.estimates) {
    const origin = truth.get(e.node);  // e.world: the estimate in world axes (server-side)
    if (origin && e.world) marks.push([e.world[0], e.world[1], e.peer, false, origin]);
  }
  canvas.dataset.nodes = String(placed.length);
  if (!marks.length) {
    ctx.fillStyle = textColour();
    ctx.fillText("no positions yet (a virtual world publishes them)", 12, 20);
    return;
  }
  const xs = marks.map((m) => m[0]), ys = marks.map((m) => m[1]);
  let [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  const span = Math.max(x1 - x0, y1 - y0, 1) * 1.2;
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  const scale = Math.min(canvas.width, canvas.height) / span;
  const px = (x) => canvas.width / 2 + (x - cx) * scale;
  const py = (y) => canvas.height / 2 - (y - cy) * scale;
  // A grid of 1 m, or of a power of ten once that would be more than 40 lines (an
  // estimate gone far off must not make the page draw billions of them).
  const step = Math.pow(10, Math.max(0, Math.ceil(Math.log10(2 * span / 40))));
  ctx.strokeStyle = "rgba(128,128,128,0.2)";
  ctx.lineWidth = 1;
  if (Number.isFinite(step)) {
    for (let k = Math.floor((cx - span) / step); k * step <= cx + span; k++) {
      const gx = k * step;
      ctx.beginPath(); ctx.moveTo(px(gx), 0); ctx.lineTo(px(gx), canvas.height); ctx.stroke();
    }
    for (let k = Math.floor((cy - span) / step); k * step <= cy + span; k++) {
      const gy = k * step;
      ctx.beginPath(); ctx.moveTo(0, py(gy)); ctx.lineTo(canvas.width, py(gy)); ctx.stroke();
    }
  }
  const alive = new Map(view.nodes.map((n) => [n.node, n.alive]));
  for (const [x, y, node, filled, origin] of marks) {
    ctx.beginPath();
    if (filled) {
      ctx.fillStyle = alive.get(node) === false ? "#999" : colour(node);
      ctx.arc(px(x), py(y), 9, 0, 2 * Math.PI);
      ctx.fill();
      ctx.fillStyle = textColour();
      ctx.fillText(String(node), px(x) + 12, py(y) - 8);
    } else {
      ctx.strokeStyle = colour(node);
      ctx.lineWidth = 2;
      ctx.arc(px(x), py(y), 6, 0, 2 * Math.PI);
      ctx.stroke();
      ctx.beginPath();
      ctx.setLineDash([4, 4]);
      ctx.lineWidth = 1;
      ctx.moveTo(px(origin[0]), py(origin[1]));
      ctx.lineTo(px(x), py(y));
      ctx.stroke();
      ctx.setLineDash([]);
    }
  }
  ctx.fillStyle = textColour();
  ctx.fillText("1 m grid", 8, canvas.height - 8);
}

function drawPlot() {
  const canvas = document.getElementById("plot");
  const ctx = canvasContext(canvas);
  const pair = pairSelect.value;
  const latest = document.getElementById("pair-latest");
  if (!pair) {
    canvas.dataset.points = "0";
    latest.textContent = "-";
    ctx.fillStyle = textColour();
    ctx.fillText("no distance yet", 12, 20);
    return;
  }
  const [a, b] = pair.split("-").map(Number);
  const series = [[a, b], [b, a]].map(([p, q]) => ({
    from: p, to: q, points: view.history.get(pairKey(p, q)) || [],
  }));
  const all = series.flatMap((s) => s.points);
  canvas.dataset.points = String(all.length);
  const newest = all.reduce((m, p) => (p[0] > m[0] ? p : m), [0, NaN, null]);
  latest.textContent = Number.isNaN(newest[1])
    ? "-" : `${newest[1].toFixed(3)} m` + (newest[2] == null ? "" : ` (truth ${newest[2].toFixed(3)} m)`);
  latest.dataset.t = String(newest[0]);
  const t0 = view.lastUpdate - view.historyS;
  const values = all.flatMap((p) => (p[2] == null ? [p[1]] : [p[1], p[2]]));
  let lo = Math.min(...values, Infinity), hi = Math.max(...values, -Infinity);
  if (!Number.isFinite(lo)) { lo = 0; hi = 1; }
  const pad = Math.max(0.1, (hi - lo) * 0.15);
  lo -= pad; hi += pad;
  const left = 48, bottom = 24, w = canvas.width - left - 8, h = canvas.height - bottom - 8;
  const px = (t) => left + ((t - t0) / view.historyS) * w;
  const py = (d) => 8 + (1 - (d - lo) / (hi - lo)) * h;
  ctx.strokeStyle = "rgba(128,128,128,0.4)";
  ctx.strokeRect(left, 8, w, h);
  ctx.fillStyle = textColour();
  for (let i = 0; i <= 4; i++) {
    const d = lo + ((hi - lo) * i) / 4;
    ctx.fillText(d.toFixed(2), 4, py(d) + 4);
  }
  for (let s = 0; s <= view.historyS; s += 10) {
    const label = s === view.historyS ? "now" : `-${view.historyS - s} s`;
    ctx.fillText(label, px(t0 + s) - 14, canvas.height - 6);
  }
  // Truth as a line, each direction's distances as dots.
  const truth = all.filter((p) => p[2] != null).sort((p, q) => p[0] - q[0]);
  if (truth.length) {
    ctx.strokeStyle = textColour();
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    truth.forEach((p, i) => (i ? ctx.lineTo(px(p[0]), py(p[2])) : ctx.moveTo(px(p[0]), py(p[2]))));
    ctx.stroke();
  }
  series.forEach((s, i) => {
    ctx.fillStyle = colour(s.from);
    for (const [t, d] of s.points) ctx.fillRect(px(t) - 1.5, py(d) - 1.5, 3, 3);
    ctx.fillText(`${s.from} ranging ${s.to}`, left + 8 + i * 120, 22);
  });
  if (truth.length) {
    ctx.fillStyle = textColour();
    ctx.fillText("— truth", left + 248, 22);
  }
}

function cell(value, digits) {
  if (value === null || value === undefined) return "-";
  return typeof value === "number" && digits !== undefined ? value.toFixed(digits) : String(value);
}

function drawTable() {
  const body = document.querySelector("#health tbody");
  body.replaceChildren(...view.nodes.map((n) => {
    const tr = document.createElement("tr");
    tr.dataset.node = String(n.node);
    tr.dataset.alive = String(n.alive);
    const alive = n.alive === true ? "yes" : n.alive === false ? "LOST" : "?";
    for (const text of [n.node, alive, cell(n.backend), cell(n.uptime_s, 0), cell(n.frames_sent),
                        cell(n.frames_received), cell(n.dropped), cell(n.late_tx),
                        cell(n.distances_per_s, 1), cell(n.loop_lag_ms, 1),
                        cell(n.health_age_s, 1)]) {
      const td = document.createElement("td");
      td.textContent = String(text);
      tr.appendChild(td);
    }
    tr.firstChild.style.borderLeft = `4px solid ${colour(n.node)}`;
    return tr;
  }));
}

// -- the feed ----------------------------------------------------------------------------------

const status = document.getElementById("status");

function setStatus(state, text) {
  status.dataset.state = state;
  status.textContent = text;
}

function onMessage(event) {
  let msg;
  try {
    msg = JSON.parse(event.data);
  } catch (err) {  // one bad update must not stop the page: the next one may be fine
    console.error("swarmd dashboard: an update that is not JSON", err);
    return;
  }
  view.swarm = msg.swarm;
  view.nodes = msg.nodes;
  view.estimates = msg.estimates;
  view.historyS = msg.history_s;
  view.lastUpdate = msg.t;
  view.updates += 1;
  addRanges(msg.ranges);
  document.getElementById("swarm").textContent = msg.swarm;
  const alive = msg.nodes.filter((n) => n.alive).length;
  const rate = msg.nodes.reduce((sum, n) => sum + n.distances_per_s, 0);
  setStatus(msg.zenoh === "connected" ? "live" : "connecting",
            `${msg.zenoh} · ${msg.nodes.length} nodes, ${alive} alive · ${rate.toFixed(0)} distances/s`
            + (msg.world_alive === false ? " · world LOST" : ""));
  updatePairs();
  drawMap();
  drawPlot();
  drawTable();
}

function connect() {
  const url = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`;
  const ws = new WebSocket(url);
  ws.onmessage = onMessage;
  ws.onclose = () => {
    setStatus("lost", "disconnected from the dashboard server; retrying…");
    view.history.clear();  // a new connection starts with the full history again
    setTimeout(connect, 1000);
  };
}

connect();
drawMap();
drawPlot();
