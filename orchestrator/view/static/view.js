// The live view of a clusterslam run: asks the orchestrator for /state.json a few times a
// second and draws it on canvases. Poses are (x m, y m, theta rad); T_a_b maps frame b into a.
"use strict";

const KIND_COLOURS = {
  exchange: "#1f77b4", attempt: "#7f7f7f", accepted: "#17becf", verified: "#17becf",
  committed: "#2ca02c", rejected: "#ff7f0e", rechecked: "#9467bd", undone: "#d62728",
  veto: "#8c564b", killed: "#000", died: "#000", restarted: "#bcbd22",
};
const view = {
  world: null, state: null, since: 0, timeline: [], images: {}, loading: {}, requested: {}, chosen: null,
  box: null, boxFrame: null,
};
window.viewUpdates = []; // performance.now() of every state applied (the tests read the rate)
window.viewDrawn = { frame: null, map: null, mapWidth: 0, mapHeight: 0 }; // what the map canvas shows

// ---------------------------------------------------------------- SE(2)
function compose(a, b) {
  const c = Math.cos(a[2]), s = Math.sin(a[2]);
  return [a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2]];
}
function inverse(a) {
  const c = Math.cos(a[2]), s = Math.sin(a[2]);
  return [-(c * a[0] + s * a[1]), s * a[0] - c * a[1], -a[2]];
}
const IDENTITY = [0, 0, 0];

// ---------------------------------------------------------------- frames
function frameOf(value) {
  const [kind, name] = value.split(":");
  return { kind, name };
}
function robotById(id) {
  return view.state.robots.find((r) => r.id === id);
}
// T_frame_world of the frame drawn, or null when its place in the world is unknown
function frameFromWorld(frame) {
  if (frame.kind === "world") return IDENTITY;
  const r = robotById(frame.name);
  return r && r.T_world_map ? inverse(r.T_world_map) : null;
}
// T_frame_map of robot r's map frame: its own belief where it is the frame or of its cluster
function frameFromMap(frame, r, T_frame_world) {
  if (frame.kind !== "world" && r.id === frame.name) return IDENTITY;
  if (frame.kind === "cluster" && r.cluster_frame === frame.name && r.T_frame_robot) return r.T_frame_robot;
  if (!T_frame_world || !r.T_world_map) return null;
  return compose(T_frame_world, r.T_world_map);
}

// ---------------------------------------------------------------- drawing the map panel
function lossColour(loss) {
  const l = loss === null || loss === undefined ? 1 : Math.max(0, Math.min(1, loss));
  return `hsl(${Math.round(120 * (1 - l))}, 85%, 42%)`;
}

function screen(canvas, box) {
  const pad = 12;
  const scale = Math.min((canvas.width - 2 * pad) / (box[2] - box[0]), (canvas.height - 2 * pad) / (box[3] - box[1]));
  return {
    scale,
    x: (x) => pad + (x - box[0]) * scale,
    y: (y) => canvas.height - pad - (y - box[1]) * scale,
  };
}

function grow(box, x, y) {
  if (!isFinite(x) || !isFinite(y)) return box;
  if (!box) return [x - 1, y - 1, x + 1, y + 1];
  return [Math.min(box[0], x), Math.min(box[1], y), Math.max(box[2], x), Math.max(box[3], y)];
}

function neededImage(frame) {
  if (frame.kind === "robot") {
    const r = robotById(frame.name);
    return r && r.map_version ? { key: `map/${frame.name}`, version: String(r.map_version) } : null;
  }
  if (frame.kind === "cluster") {
    const c = view.state.clusters.find((c) => c.frame === frame.name);
    return c ? { key: `cluster/${frame.name}`, version: c.version } : null;
  }
  return null;
}

async function loadImage(need) {
  if (view.loading[need.key]) return;
  view.loading[need.key] = true;
  view.requested[need.key] = need.version; // the server may answer with a slightly older one
  try {
    const r = await fetch(`/${need.key}.png?v=${need.version}`, { cache: "no-store" });
    if (!r.ok) {
      delete view.requested[need.key]; // asked again at the next draw
      return;
    }
    const h = (name) => parseFloat(r.headers.get(name));
    const bitmap = await createImageBitmap(await r.blob());
    view.images[need.key] = {
      bitmap, version: r.headers.get("X-Version"), ox: h("X-Origin-X"), oy: h("X-Origin-Y"),
      res: h("X-Resolution"), rows: h("X-Rows"), cols: h("X-Cols"),
    };
    draw();
  } catch (e) {
    delete view.requested[need.key];
  } finally {
    view.loading[need.key] = false;
  }
}

function draw() {
  const canvas = document.getElementById("map");
  const ctx = canvas.getContext("2d");
  const s = view.state;
  if (!s) return;
  const choice = document.getElementById("frame").value;
  const frame = frameOf(choice);
  const T_fw = frameFromWorld(frame);
  const need = neededImage(frame);
  if (need && view.requested[need.key] !== need.version) loadImage(need); // once per version
  const image = need ? view.images[need.key] : null;

  // what is drawn, in the frame: walls, image, poses and trails
  const walls = T_fw && view.world.walls ? view.world.walls.map((w) => [compose(T_fw, [w[0], w[1], 0]), compose(T_fw, [w[2], w[3], 0])]) : [];
  const robots = s.robots.map((r) => {
    const T_fm = frameFromMap(frame, r, T_fw);
    const belief = T_fm && (frame.kind === "world" || r.id === frame.name || (frame.kind === "cluster" && r.cluster_frame === frame.name));
    return {
      r, belief,
      truth: T_fw && r.truth ? compose(T_fw, r.truth) : null,
      truthTrail: T_fw ? r.truth_trail.map((p) => compose(T_fw, [p[0], p[1], 0])) : [],
      estimate: T_fm && r.estimate ? compose(T_fm, r.estimate) : null,
      estimateTrail: T_fm ? r.estimate_trail.map((p) => compose(T_fm, [p[0], p[1], 0])) : [],
    };
  });
  if (view.boxFrame !== choice) {
    view.box = null;
    view.boxFrame = choice;
  }
  let box = view.box;
  for (const [a, b] of walls) box = grow(grow(box, a[0], a[1]), b[0], b[1]);
  if (image) box = grow(grow(box, image.ox, image.oy), image.ox + image.cols * image.res, image.oy + image.rows * image.res);
  for (const d of robots) for (const p of [d.truth, d.estimate, ...d.truthTrail, ...d.estimateTrail]) if (p) box = grow(box, p[0], p[1]);
  if (!box) box = [-5, -5, 5, 5];
  view.box = box;
  const sc = screen(canvas, box);

  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (image) {
    ctx.imageSmoothingEnabled = false;
    ctx.drawImage(image.bitmap, sc.x(image.ox), sc.y(image.oy + image.rows * image.res), image.cols * image.res * sc.scale, image.rows * image.res * sc.scale);
  }
  ctx.strokeStyle = image ? "rgba(40, 90, 200, 0.55)" : "#555";
  ctx.lineWidth = image ? 1 : 2;
  ctx.beginPath();
  for (const [a, b] of walls) {
    ctx.moveTo(sc.x(a[0]), sc.y(a[1]));
    ctx.lineTo(sc.x(b[0]), sc.y(b[1]));
  }
  ctx.stroke();

  const at = Object.fromEntries(robots.map((d) => [d.r.id, d.truth]));
  for (const link of s.links) {
    const a = at[link.a], b = at[link.b];
    if (!a || !b) continue;
    const loss = Math.max(link.loss_ab ?? 1, link.loss_ba ?? 1);
    if (loss < 1) {
      ctx.strokeStyle = lossColour(loss);
      ctx.lineWidth = 2;
      ctx.setLineDash([]);
      line(ctx, sc, a, b);
    }
    if (link.in_sight) {
      ctx.strokeStyle = "#000";
      ctx.lineWidth = 1;
      ctx.setLineDash([2, 3]);
      line(ctx, sc, a, b);
    }
  }
  ctx.setLineDash([]);

  robots.forEach((d) => {
    const colour = view.world.colours[s.robots.indexOf(d.r) % view.world.colours.length];
    ctx.strokeStyle = colour;
    ctx.lineWidth = 2.5;
    polyline(ctx, sc, d.truthTrail);
    ctx.lineWidth = 1.2;
    ctx.setLineDash(d.belief ? [5, 3] : [1, 4]);
    polyline(ctx, sc, d.estimateTrail);
    ctx.setLineDash([]);
    if (d.truth) pose(ctx, sc, d.truth, colour, true);
    if (d.estimate) pose(ctx, sc, d.estimate, colour, false);
    const label = d.truth || d.estimate;
    if (label) {
      ctx.fillStyle = colour;
      ctx.font = "bold 12px sans-serif";
      ctx.fillText(d.r.id, sc.x(label[0]) + 8, sc.y(label[1]) - 8);
    }
  });
  window.viewDrawn = { frame: choice, map: image ? image.version : null, mapWidth: image ? image.bitmap.width : 0, mapHeight: image ? image.bitmap.height : 0 };
}

function line(ctx, sc, a, b) {
  ctx.beginPath();
  ctx.moveTo(sc.x(a[0]), sc.y(a[1]));
  ctx.lineTo(sc.x(b[0]), sc.y(b[1]));
  ctx.stroke();
}

function polyline(ctx, sc, points) {
  if (points.length < 2) return;
  ctx.beginPath();
  ctx.moveTo(sc.x(points[0][0]), sc.y(points[0][1]));
  for (const p of points.slice(1)) ctx.lineTo(sc.x(p[0]), sc.y(p[1]));
  ctx.stroke();
}

function pose(ctx, sc, p, colour, filled) {
  const x = sc.x(p[0]), y = sc.y(p[1]), r = filled ? 6 : 5;
  ctx.beginPath();
  ctx.arc(x, y, r, 0, 2 * Math.PI);
  ctx.lineWidth = 2;
  if (filled) {
    ctx.fillStyle = colour;
    ctx.fill();
  } else {
    ctx.strokeStyle = colour;
    ctx.stroke();
  }
  ctx.beginPath();
  ctx.moveTo(x, y);
  ctx.lineTo(x + 2.2 * r * Math.cos(p[2]), y - 2.2 * r * Math.sin(p[2]));
  ctx.strokeStyle = filled ? "#000" : colour;
  ctx.stroke();
}

// ---------------------------------------------------------------- the frame choice
function frameChoices(s) {
  const out = [["world", view.world.walls ? "world (truth)" : "world (the log's reference)"]];
  for (const r of s.robots) out.push([`robot:${r.id}`, `${r.id}'s map`]);
  for (const c of s.clusters) out.push([`cluster:${c.frame}`, `cluster ${c.frame} (${c.members.join("+")})`]);
  return out;
}

function updateFrames(s) {
  const select = document.getElementById("frame");
  const choices = frameChoices(s);
  const now = [...select.options].map((o) => o.value).join("|");
  if (now === choices.map((c) => c[0]).join("|")) return;
  const chosen = select.value;
  select.replaceChildren(...choices.map(([value, label]) => new Option(label, value)));
  select.value = choices.some((c) => c[0] === chosen) ? chosen : "world";
}

// ---------------------------------------------------------------- robots, coverage, timeline
function cell(text) {
  const td = document.createElement("td");
  td.textContent = text;
  return td;
}

function updateRobots(s) {
  const body = document.querySelector("#robots tbody");
  body.replaceChildren(...s.robots.map((r, i) => {
    const tr = document.createElement("tr");
    tr.className = r.alive ? "" : "gone";
    const id = cell(r.id);
    id.style.color = view.world.colours[i % view.world.colours.length];
    id.style.fontWeight = "600";
    tr.append(id, cell(r.state), cell(r.scans ?? "-"), cell(r.dropped ?? "-"), cell(r.cpu_s ?? "-"), cell(r.rss_mb ?? "-"), cell((r.members || [r.id]).join("+")));
    tr.dataset.robot = r.id;
    return tr;
  }));
}

function updateCoverage(s) {
  const canvas = document.getElementById("coverage");
  const ctx = canvas.getContext("2d");
  const { t_s, fraction } = s.coverage;
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const end = Math.max(s.sim_s, 1);
  const x = (t) => 30 + (t / end) * (canvas.width - 40), y = (f) => canvas.height - 18 - f * (canvas.height - 28);
  ctx.strokeStyle = "#ccc";
  ctx.fillStyle = "#666";
  ctx.font = "10px sans-serif";
  for (const f of [0, 0.5, 1]) {
    ctx.beginPath();
    ctx.moveTo(30, y(f));
    ctx.lineTo(canvas.width - 10, y(f));
    ctx.stroke();
    ctx.fillText(`${100 * f}%`, 2, y(f) + 3);
  }
  ctx.fillText(`sim ${end.toFixed(0)} s`, canvas.width - 60, canvas.height - 4);
  if (t_s.length) {
    ctx.strokeStyle = "#1f77b4";
    ctx.lineWidth = 2;
    ctx.beginPath();
    t_s.forEach((t, i) => (i ? ctx.lineTo(x(t), y(fraction[i])) : ctx.moveTo(x(t), y(fraction[i]))));
    ctx.stroke();
  }
  document.getElementById("coverage-now").textContent = fraction.length ? `${(100 * fraction[fraction.length - 1]).toFixed(1)} %` : "(no truth to score against)";
}

function addTimeline(entries) {
  const list = document.getElementById("timeline");
  for (const e of entries) {
    const index = view.timeline.length;
    view.timeline.push(e);
    const li = document.createElement("li");
    li.dataset.kind = e.kind;
    li.dataset.index = index;
    const kind = document.createElement("span");
    kind.className = "kind";
    kind.style.color = KIND_COLOURS[e.kind] || "#8a5";
    kind.textContent = e.kind;
    li.append(kind, document.createTextNode(` ${e.t_s.toFixed(1)} s  ${e.text}`));
    li.addEventListener("click", () => choose(index));
    list.prepend(li);
  }
  document.getElementById("timeline-count").textContent = `(${view.timeline.length})`;
}

function choose(index) {
  view.chosen = index;
  const e = view.timeline[index];
  for (const li of document.querySelectorAll("#timeline li.chosen")) li.classList.remove("chosen");
  document.querySelector(`#timeline li[data-index="${index}"]`)?.classList.add("chosen");
  const table = document.createElement("table");
  for (const [key, value] of Object.entries(e.evidence)) {
    const tr = document.createElement("tr");
    let shown = value;
    if (key === "T_robot_peer" && Array.isArray(value)) shown = `${value[0]} m, ${value[1]} m, ${(value[2] * 180 / Math.PI).toFixed(2)} deg`;
    tr.append(cell(key), cell(shown === null ? "-" : String(shown)));
    table.append(tr);
  }
  const head = document.createElement("p");
  head.textContent = e.text;
  document.getElementById("details").replaceChildren(head, table);
  drawStrip();
}

function stripLayout(canvas) {
  const ids = view.state.robots.map((r) => r.id);
  for (const e of view.timeline) if (!ids.includes(e.who)) ids.push(e.who);
  const end = Math.max(view.state.sim_s, 1);
  const row = (who) => 12 + ids.indexOf(who) * Math.min(16, (canvas.height - 24) / Math.max(1, ids.length - 1));
  return { ids, x: (t) => 60 + (t / end) * (canvas.width - 70), row };
}

function drawStrip() {
  const canvas = document.getElementById("strip");
  const ctx = canvas.getContext("2d");
  if (!view.state) return;
  const rows = view.state.robots.length + new Set(view.timeline.map((e) => e.who)).size;
  const height = Math.min(260, 28 + 16 * Math.max(1, rows));
  if (canvas.height < height) canvas.height = height; // a row per robot (and other names), grown only
  const { ids, x, row } = stripLayout(canvas);
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  ctx.font = "11px sans-serif";
  for (const id of ids) {
    ctx.fillStyle = "#444";
    ctx.fillText(id, 4, row(id) + 4);
    ctx.strokeStyle = "#eee";
    ctx.beginPath();
    ctx.moveTo(60, row(id));
    ctx.lineTo(canvas.width - 10, row(id));
    ctx.stroke();
  }
  view.timeline.forEach((e, i) => {
    ctx.fillStyle = KIND_COLOURS[e.kind] || "#8a5";
    const big = e.kind === "committed" || e.kind === "undone" || i === view.chosen;
    ctx.beginPath();
    ctx.arc(x(e.t_s), row(e.who), big ? 5 : 3, 0, 2 * Math.PI);
    ctx.fill();
    if (i === view.chosen) {
      ctx.strokeStyle = "#000";
      ctx.stroke();
    }
  });
}

function pickOnStrip(event) {
  const canvas = document.getElementById("strip");
  const rect = canvas.getBoundingClientRect();
  const px = (event.clientX - rect.left) * (canvas.width / rect.width), py = (event.clientY - rect.top) * (canvas.height / rect.height);
  const { x, row } = stripLayout(canvas);
  let best = null, bestD = 64;
  view.timeline.forEach((e, i) => {
    const d = (x(e.t_s) - px) ** 2 + (row(e.who) - py) ** 2;
    if (d < bestD) [best, bestD] = [i, d];
  });
  if (best !== null) choose(best);
}

// ---------------------------------------------------------------- polling
function apply(s) {
  view.state = s;
  view.since = s.next;
  addTimeline(s.timeline);
  updateFrames(s);
  updateRobots(s);
  updateCoverage(s);
  drawStrip();
  draw();
  document.getElementById("clock").textContent = `sim ${s.sim_s.toFixed(1)} s`;
}

function connection(problem) {
  const el = document.getElementById("connection");
  el.textContent = problem;
  el.className = problem ? "lost" : "";
}

async function poll() {
  const started = performance.now();
  try {
    const r = await fetch(`/state.json?since=${view.since}`, { cache: "no-store" });
    if (!r.ok) throw new Error(`HTTP ${r.status}`);
    apply(await r.json());
    window.viewUpdates.push(performance.now());
    if (window.viewUpdates.length > 1000) window.viewUpdates.splice(0, 500);
    connection("");
  } catch (e) {
    connection(`no answer (${e.message}): the run may have ended`);
  }
  setTimeout(poll, Math.max(0, 1000 / view.world.poll_hz - (performance.now() - started)));
}

async function start() {
  view.world = await (await fetch("/world.json", { cache: "no-store" })).json();
  document.getElementById("run").textContent = view.world.name ? `: ${view.world.name}` : ": a log replay";
  document.getElementById("frame").addEventListener("change", draw);
  document.getElementById("strip").addEventListener("click", pickOnStrip);
  poll();
}

start();
