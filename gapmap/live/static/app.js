"use strict";
// The gapmap live page: draws /state.json, then every Server-Sent Event from /events (gapmap/live/_server.py).
const $ = (id) => document.getElementById(id);
const PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#bcbd22",
                 "#17becf", "#7f7f7f"];
const colour = (c) => c < PALETTE.length ? PALETTE[c] : `hsl(${(c * 137.5) % 360}, 70%, 55%)`;
const tiles = new Map();  // "i_j" -> <img>
let last = null;

function fmtMs(v) { return v == null ? "-" : `${v.toFixed(0)} ms`; }

function layout(s) {
  const T = s.tile_px, [i0, j0, i1, j1] = s.bounds;
  const x0 = i0 * T, y0 = j0 * T, W = (i1 - i0 + 1) * T, H = (j1 - j0 + 1) * T;
  const map = $("map"), f = Math.min(map.clientWidth / W, map.clientHeight / H);
  const world = $("world");
  world.style.width = `${W}px`; world.style.height = `${H}px`;
  world.style.transform = `translate(${(map.clientWidth - W * f) / 2}px, ${(map.clientHeight - H * f) / 2}px) scale(${f})`;
  return { x0, y0, W, H, f };
}

function drawTiles(s, g) {
  const box = $("tiles"), T = s.tile_px;
  for (const [i, j, v] of s.tiles) {
    const key = `${i}_${j}`;
    let img = tiles.get(key);
    if (!img) { img = document.createElement("img"); img.alt = ""; img.className = "tile"; box.appendChild(img); tiles.set(key, img); }
    img.style.left = `${i * T - g.x0}px`; img.style.top = `${j * T - g.y0}px`;
    img.style.width = img.style.height = `${T + 0.5}px`;  // a half-pixel overlap: no seams when scaled
    if (img.dataset.v !== String(v)) { img.dataset.v = String(v); img.src = `/tile/${key}.jpg?v=${v}`; }
  }
  box.hidden = !$("show-mosaic").checked;
}

function drawCoverage(s, g) {
  const img = $("coverage-layer"), c = s.coverage;
  img.hidden = !$("show-coverage").checked || !c;
  if (!c) return;
  img.style.left = `${c.origin_px[0] - g.x0}px`; img.style.top = `${c.origin_px[1] - g.y0}px`;
  img.style.width = `${c.size_px[0]}px`; img.style.height = `${c.size_px[1]}px`;
  const src = `/coverage.png?v=${s.coverage_version}`;
  if (img.dataset.src !== src) { img.dataset.src = src; img.src = src; }
}

function drawOverlay(s, g) {
  const svg = $("overlay"), C = s.centres, k = 1 / g.f, parts = [];
  svg.setAttribute("viewBox", `${g.x0} ${g.y0} ${g.W} ${g.H}`);
  svg.setAttribute("width", g.W); svg.setAttribute("height", g.H);
  const line = (a, b, st) => (C[a] && C[b]) ? `<line x1="${C[a][0]}" y1="${C[a][1]}" x2="${C[b][0]}" y2="${C[b][1]}" ${st}/>` : "";
  if ($("show-links").checked) {
    const open = new Set(s.virtual_open.map(([i, j]) => `${i}_${j}`));
    for (const [i, j, kind] of s.links)
      parts.push(line(i, j, kind === "consecutive" ? `stroke="#bbb" stroke-width="${1.2 * k}"`
                                                  : `stroke="#4aa3ff" stroke-width="${k}" stroke-dasharray="${2 * k}"`));
    for (const [i, j] of s.virtual)
      parts.push(line(i, j, open.has(`${i}_${j}`) ? `stroke="#ff4d4d" stroke-width="${2 * k}" stroke-dasharray="${6 * k}"`
                                                  : `stroke="#804040" stroke-width="${k}" stroke-dasharray="${4 * k}"`));
  }
  if ($("show-ellipses").checked)
    s.ellipses.forEach(([rx, ry, a], n) => {
      if (C[n] && rx > 0) parts.push(`<ellipse cx="${C[n][0]}" cy="${C[n][1]}" rx="${rx}" ry="${ry}" transform="rotate(${a} ${C[n][0]} ${C[n][1]})" fill="none" stroke="#3fd17a" stroke-opacity="0.75" stroke-width="${k}"/>`);
    });
  if ($("show-trajectory").checked)
    C.forEach(([x, y], n) => parts.push(`<circle cx="${x}" cy="${y}" r="${3 * k}" fill="${colour(s.components[n] || 0)}" stroke="#000" stroke-width="${0.5 * k}"/>`));
  if (s.coverage && s.coverage.outlines)
    for (const o of s.coverage.outlines)
      parts.push(`<polygon points="${o.map((p) => p.join(",")).join(" ")}" fill="none" stroke="#e62828" stroke-width="${2 * k}"/>`);
  svg.innerHTML = parts.join("");
}

function drawPanel(s) {
  $("frames").textContent = String(s.frames);
  $("pieces").textContent = String(s.piece_count);
  $("latency").textContent = s.latency_ms ? `${fmtMs(s.last_latency_ms)} (p95 ${fmtMs(s.latency_ms.p95)})` : "-";
  $("delay").textContent = s.view_delay_ms ? fmtMs(s.view_delay_ms.median) : "-";
  $("dropped").textContent = String(s.counters.dropped ?? 0);
  const c = s.coverage;
  $("coverage").textContent = c ? `${(c.area_px / 1e6).toFixed(2)} Mpx², ${c.holes} hole${c.holes === 1 ? "" : "s"}` : "-";
  $("status").textContent = s.done ? (s.done.complete ? "run complete: final map" : "run ended") :
                            s.final ? "final correction done, writing outputs" : "mapping";
  if (s.latest_version) { const src = `/latest.jpg?v=${s.latest_version}`; if ($("latest").dataset.src !== src) { $("latest").dataset.src = src; $("latest").src = src; } }
  $("latest-name").textContent = s.name ? `frame ${s.frame}: ${s.name}` : "";
  $("piece-list").innerHTML = s.pieces.map((n, c) =>
    `<li><span class="sw" style="background:${colour(c)}"></span>piece ${c}: <b>${n}</b> frame${n === 1 ? "" : "s"}</li>`).join("");
  const rows = Object.entries(s.counters).map(([k, v]) => `<tr><td>${k.replaceAll("_", " ")}</td><td>${v}</td></tr>`);
  $("counters").innerHTML = rows.join("");
}

function render(s) {
  last = s;
  drawPanel(s);
  $("empty").hidden = !!s.bounds;
  if (!s.bounds) return;
  const g = layout(s);
  drawTiles(s, g); drawCoverage(s, g); drawOverlay(s, g);
}

function connect() {
  const es = new EventSource("/events");
  es.addEventListener("state", (e) => render(JSON.parse(e.data)));
  es.onerror = () => { if (last && last.done) es.close(); else $("status").textContent = "reconnecting"; };
}

// ?show=mosaic,coverage,... picks the layers (a bookmark, a screenshot); by default all but the coverage
const asked = new URLSearchParams(location.search).get("show");
for (const id of ["show-mosaic", "show-coverage", "show-trajectory", "show-ellipses", "show-links"]) {
  if (asked !== null) $(id).checked = asked.split(",").includes(id.slice(5));
  $(id).addEventListener("change", () => last && render(last));
}
window.addEventListener("resize", () => last && render(last));
// ?once: draw the state once and follow no events (a headless browser's virtual time never ends while a stream
// is open); otherwise follow the event stream
const once = new URLSearchParams(location.search).has("once");
fetch("/state.json").then((r) => r.json()).then(render).catch(() => {}).finally(() => { if (!once) connect(); });
