// ParkingTwin dashboard: a top-down view of the floor built from the tiles' images, redrawn as tile updates arrive;
// robots and their trails, worker status, parking-space occupancy. Everything comes from this page's own server.
"use strict";
const state = { grid: null, tiles: {}, images: {}, fresh: {}, robots: {}, occupancy: null, redraws: {}, updates: 0,
  coverage: false };
window.dashboard = state;  // for tests and for the curious
const canvas = document.getElementById("map");
const ctx = canvas.getContext("2d");

function extent() {
  const g = state.grid;
  if (g) return [0, 0, g.ni * g.size_m, g.nj * g.size_m];
  const b = Object.values(state.tiles).map(t => t.bounds).filter(Boolean);
  if (!b.length) return [0, 0, 16, 16];
  return [Math.min(...b.map(x => x[0])), Math.min(...b.map(x => x[1])), Math.max(...b.map(x => x[2])), Math.max(...b.map(x => x[3]))];
}

function view() {  // world metres -> canvas pixels, y up
  const [x0, y0, x1, y1] = extent();
  const pad = 20, s = Math.min((canvas.width - 2 * pad) / (x1 - x0), (canvas.height - 2 * pad) / (y1 - y0));
  return { s, px: x => pad + (x - x0) * s, py: y => canvas.height - pad - (y - y0) * s };
}

function draw() {
  const v = view(), now = performance.now();
  ctx.fillStyle = "#0d0e11";
  ctx.fillRect(0, 0, canvas.width, canvas.height);
  for (const [key, t] of Object.entries(state.tiles)) {
    if (!t.bounds) continue;
    const [x0, y0, x1, y1] = t.bounds, w = (x1 - x0) * v.s, h = (y1 - y0) * v.s;
    const img = state.images[key];
    // beyond the lot (no floor, no structure) the tile image is transparent: the cell's own grey shows
    ctx.fillStyle = "#262a31";
    ctx.fillRect(v.px(x0), v.py(y1), w, h);
    if (img && img.complete && img.naturalWidth) ctx.drawImage(img, v.px(x0), v.py(y1), w, h);
    const fresh = now - (state.fresh[key] || -1e9) < 2500;
    ctx.strokeStyle = fresh ? "#4aa3ff" : "rgba(255,255,255,.15)";
    ctx.lineWidth = fresh ? 3 : 1;
    ctx.strokeRect(v.px(x0) + 0.5, v.py(y1) + 0.5, w - 1, h - 1);
    if (t.version) {
      ctx.fillStyle = "rgba(0,0,0,.55)";
      ctx.fillRect(v.px(x0) + 2, v.py(y1) + 2, 64, 16);
      ctx.fillStyle = fresh ? "#8cc8ff" : "#ddd";
      ctx.font = "11px system-ui";
      ctx.fillText(`${key} v${t.version}`, v.px(x0) + 5, v.py(y1) + 14);
    }
  }
  const occ = state.occupancy;
  if (occ && occ.polygons) {
    for (const [id, ring] of Object.entries(occ.polygons)) {
      const st = (occ.spaces[id] || {}).state || "unknown";
      ctx.fillStyle = st === "occupied" ? "rgba(230,70,60,.45)" : st === "free" ? "rgba(60,200,90,.35)" : "rgba(150,150,150,.18)";
      ctx.beginPath();
      ring.forEach(([x, y], i) => (i ? ctx.lineTo(v.px(x), v.py(y)) : ctx.moveTo(v.px(x), v.py(y))));
      ctx.closePath();
      ctx.fill();
    }
  }
  for (const [id, r] of Object.entries(state.robots)) {
    ctx.strokeStyle = "rgba(255,210,63,.7)";
    ctx.lineWidth = 2;
    ctx.beginPath();
    r.trail.forEach(([x, y], i) => (i ? ctx.lineTo(v.px(x), v.py(y)) : ctx.moveTo(v.px(x), v.py(y))));
    ctx.stroke();
    const x = v.px(r.x), y = v.py(r.y), a = (r.yaw_deg || 0) * Math.PI / 180;
    ctx.fillStyle = "#ffd23f";
    ctx.beginPath(); ctx.arc(x, y, 6, 0, 2 * Math.PI); ctx.fill();
    ctx.beginPath(); ctx.moveTo(x, y); ctx.lineTo(x + 16 * Math.cos(a), y - 16 * Math.sin(a)); ctx.stroke();
    ctx.fillStyle = "#fff"; ctx.font = "12px system-ui"; ctx.fillText(id, x + 8, y - 8);
  }
}

function loadImage(key, version) {
  const img = new Image();
  img.onload = () => { state.redraws[key] = (state.redraws[key] || 0) + 1; draw(); };
  img.src = `/api/tiles/${key}.${state.coverage ? "coverage.png" : "png"}?v=${version}`;
  state.images[key] = img;
}

// the coverage view: each tile's floor by where its colour comes from (seen, grazing views only, inferred, the map)
document.getElementById("coverage").addEventListener("change", e => {
  state.coverage = e.target.checked;
  document.getElementById("coverage-legend").hidden = !state.coverage;
  for (const [k, t] of Object.entries(state.tiles)) if (t.version) loadImage(k, t.version);
});

function renderTable() {
  const keys = Object.keys(state.tiles).filter(k => state.tiles[k].version).sort();
  document.getElementById("tiles-count").textContent = `${keys.length} tiles`;
  const now = performance.now();
  document.getElementById("tile-list").innerHTML = keys.map(k => {
    const t = state.tiles[k], fresh = now - (state.fresh[k] || -1e9) < 2500 ? "fresh" : "";
    return `<tr class="${fresh}" data-tile="${k}"><td>${k}</td><td>${t.version}</td><td>${t.frames || 0}</td></tr>`;
  }).join("");
}

function renderStatus(s) {
  const sum = o => Object.values(o || {}).reduce((a, b) => a + b, 0);
  const drops = sum(s.drops), rejects = sum(s.rejects);
  const num = (x, d = 1) => (typeof x === "number" ? x.toFixed(d) : "–");
  const lat = s.latency_ms && s.latency_ms.p50 != null ? `${(s.latency_ms.p50 / 1000).toFixed(1)} s` : "–";
  const load = Array.isArray(s.load_average) ? s.load_average[0].toFixed(1) : "–";
  state.status = s;
  state.statusAt = performance.now();
  document.getElementById("status").innerHTML = [
    `<span class="chip ${s.state && s.state !== "normal" ? "bad" : ""}" id="worker-state">${s.worker}: ${s.state || "running"}</span>`,
    `<span class="chip">${num(s.fps)} frames/s</span>`,
    `<span class="chip">${s.frames_fused ?? 0} fused</span>`,
    `<span class="chip">queue ${s.queue ?? "–"}/${s.queue_max ?? "–"}</span>`,
    `<span class="chip ${drops ? "bad" : ""}">drops ${drops}</span>`,
    `<span class="chip ${rejects ? "bad" : ""}" title="${(s.last_reject || "").replace(/"/g, "'")}">rejects ${rejects}</span>`,
    `<span class="chip">update latency p50 ${lat}</span>`,
    `<span class="chip">load ${load}</span>`,
  ].join("");
  for (const [id, r] of Object.entries(s.robots || {})) {
    const rob = state.robots[id] || (state.robots[id] = { trail: [] });
    Object.assign(rob, r);
    const last = rob.trail[rob.trail.length - 1];
    if (!last || Math.hypot(last[0] - r.x, last[1] - r.y) > 0.2) rob.trail.push([r.x, r.y]);
    if (rob.trail.length > 2000) rob.trail.shift();
  }
}

function watchStatus() {  // a worker that stops sending status is said to be silent, not shown as live
  const age = (performance.now() - (state.statusAt || 0)) / 1000;
  if (state.statusAt && age > 10) {
    const chip = document.getElementById("worker-state");
    if (chip) { chip.textContent = `${state.status.worker}: silent for ${age.toFixed(0)} s`; chip.className = "chip bad"; }
  }
}

function renderOccupancy() {
  const c = state.occupancy && state.occupancy.counts;
  if (c) document.getElementById("occupancy-counts").textContent =
    `occupancy: ${c.occupied} occupied, ${c.free} free, ${c.unknown} unknown`;
}

function note(text) {
  const li = document.createElement("li");
  li.textContent = `${new Date().toLocaleTimeString()} ${text}`;
  const ol = document.getElementById("updates");
  ol.prepend(li);
  while (ol.children.length > 30) ol.lastChild.remove();
}

function onTile(u) {
  state.updates += 1;
  if (window.dashboard.on3d) window.dashboard.on3d(u.tile, u.version, u.removed, u.textures, u.base);
  if (u.removed) { delete state.images[u.tile]; state.tiles[u.tile] = { bounds: u.bounds, version: 0 }; note(`${u.tile} removed`); }
  else {
    state.tiles[u.tile] = { bounds: u.bounds, version: u.version, frames: u.frames };
    state.fresh[u.tile] = performance.now();
    loadImage(u.tile, u.version);
    note(`${u.tile} v${u.version} (${u.frames} frames)`);
  }
  renderTable();
}

function onOccupancy(m) {
  if (state.occupancy) for (const c of m.changes) {
    if (state.occupancy.spaces[c.space]) state.occupancy.spaces[c.space].state = c.to;
    note(`space ${c.space}: ${c.to}`);
  }
  if (state.occupancy && m.counts) state.occupancy.counts = m.counts;
  renderOccupancy();
  draw();
}

// The event stream opens first, so that status and updates show while the rest loads; tile and occupancy events
// that come before the manifest are held and applied after it (they are newer than it).
function listen() {
  const held = state.held = [];
  const es = new EventSource("/api/events");
  const later = f => e => { const m = JSON.parse(e.data); state.ready ? f(m) : held.push(() => f(m)); };
  es.addEventListener("status", e => { renderStatus(JSON.parse(e.data)); draw(); });
  es.addEventListener("tile", later(onTile));
  es.addEventListener("occupancy", later(onOccupancy));
  es.onerror = () => note("the event stream broke; reconnecting");
  return held;
}

async function fetchJson(path, what) {  // a part that cannot load is said in the updates list; the page goes on
  try {
    const r = await fetch(path);
    if (r.status === 200) return await r.json();
    if (r.status !== 404) note(`${what}: HTTP ${r.status}`);
  } catch (err) { note(`${what} did not load: ${err}`); }
  return null;
}

async function start() {
  const held = listen();
  const m = await fetchJson("/api/manifest", "the manifest");
  if (!m) throw new Error("no manifest");
  document.getElementById("where").textContent = `${m.site} / ${m.floor}`;
  state.grid = m.grid;
  for (const [k, t] of Object.entries(m.tiles)) {
    state.tiles[k] = { bounds: t.bounds, version: t.baked || 0, frames: t.frames || 0 };
    if (t.baked) loadImage(k, t.baked);
  }
  state.occupancy = await fetchJson("/api/occupancy", "the occupancy");
  renderOccupancy();
  // where the robots have been before this page opened (the workers keep a bounded trail of each)
  const tr = await fetchJson("/api/trajectories", "the robots' trails");
  for (const [id, t] of Object.entries((tr && tr.robots) || {})) {
    const n = t.x.length;
    if (!n) continue;
    const before = t.x.map((x, i) => [x, t.y[i]]), rob = state.robots[id];
    if (rob) rob.trail = before.concat(rob.trail);  // status events came first: they are the newer end
    else state.robots[id] = { trail: before, x: t.x[n - 1], y: t.y[n - 1], yaw_deg: t.yaw_deg[n - 1] };
  }
  renderTable();
  draw();
  state.ready = true;
  held.splice(0).forEach(f => f());
  window.dispatchEvent(new Event("dashboard-ready"));
  setInterval(() => { renderTable(); draw(); watchStatus(); }, 1000);  // fade the "just updated" marks
}

start().catch(err => { document.getElementById("status").textContent = `cannot reach the gateway: ${err}`; });
