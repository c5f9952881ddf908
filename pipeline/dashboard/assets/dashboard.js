// QA dashboard: sortable tables, a frame player, and on a take's page its findings and trend
// across runs, drawn from data/<character>.js (window.QA_DATA, written by the dashboard stage
// every run; the page itself is cached). No network, no libraries; without this script tables
// keep their built order, the contact sheet is a still and a take page links to the index.
"use strict";

function sortTable(th) {
  const table = th.closest("table");
  const body = table.tBodies[0];
  const col = Array.prototype.indexOf.call(th.parentNode.children, th);
  const numeric = th.dataset.sort === "number";
  const dir = th.getAttribute("aria-sort") === "ascending" ? "descending" : "ascending";
  table.querySelectorAll("th[data-sort]").forEach(h => h.setAttribute("aria-sort", "none"));
  th.setAttribute("aria-sort", dir);
  const sign = dir === "ascending" ? 1 : -1;
  const key = row => {
    const cell = row.cells[col];
    const v = cell.dataset.value !== undefined ? cell.dataset.value : cell.textContent.trim();
    return numeric ? parseFloat(v) : v;
  };
  const rows = Array.from(body.rows);
  rows.sort((a, b) => {
    const ka = key(a), kb = key(b);
    const ma = numeric ? isNaN(ka) : ka === "", mb = numeric ? isNaN(kb) : kb === "";
    if (ma || mb) {  // missing values last in either direction
      return ma === mb ? a.dataset.index - b.dataset.index : (ma ? 1 : -1);
    }
    const c = numeric ? ka - kb : ka.localeCompare(kb);
    return c !== 0 ? sign * c : a.dataset.index - b.dataset.index;
  });
  rows.forEach(r => body.appendChild(r));
}

function initTables() {
  document.querySelectorAll("table").forEach(table => {
    Array.from(table.tBodies[0] ? table.tBodies[0].rows : []).forEach((r, i) => {
      r.dataset.index = i;
    });
  });
  document.querySelectorAll("th[data-sort] button").forEach(button => {
    button.addEventListener("click", () => sortTable(button.closest("th")));
  });
}

function initPlayers() {
  // preview.jpg holds every rendered frame as a tile (data-columns per row): show the tile of
  // the audio's current time, or of the elapsed time when there is no audio.
  document.querySelectorAll(".frame-player").forEach(player => {
    const count = parseInt(player.dataset.count, 10) || 0;
    const columns = parseInt(player.dataset.columns, 10) || 1;
    const tw = parseFloat(player.dataset.tileWidth), th = parseFloat(player.dataset.tileHeight);
    const fps = parseFloat(player.dataset.fps) || 25;
    const img = player.querySelector("img.frame");
    const audio = player.querySelector("audio");
    const button = player.querySelector("button.play");
    if (!count || !img) return;
    const show = t => {
      const i = Math.min(count - 1, Math.max(0, Math.floor(t * fps)));
      if (img.dataset.shown !== String(i)) {
        img.style.left = `${-(i % columns) * tw}px`;
        img.style.top = `${-Math.floor(i / columns) * th}px`;
        img.dataset.shown = String(i);
      }
    };
    show(0);
    let start = null, running = false;
    const tick = now => {
      if (!running) return;
      if (audio) {
        show(audio.currentTime);
        if (audio.ended || audio.paused) { running = false; return; }
      } else {
        if (start === null) start = now;
        const t = (now - start) / 1000;
        show(t);
        if (t * fps >= count) { running = false; return; }
      }
      requestAnimationFrame(tick);
    };
    const run = () => { running = true; start = null; requestAnimationFrame(tick); };
    if (audio) {
      audio.addEventListener("play", run);
      audio.addEventListener("seeked", () => show(audio.currentTime));
    }
    if (button) {
      button.hidden = false;
      button.addEventListener("click", () => {
        if (audio) { audio.currentTime = 0; audio.play(); } else { run(); }
      });
    }
  });
}

const SVG_NS = "http://www.w3.org/2000/svg";

function el(tag, attrs, text) {
  const node = tag.startsWith("svg:") ? document.createElementNS(SVG_NS, tag.slice(4))
                                      : document.createElement(tag);
  Object.entries(attrs || {}).forEach(([k, v]) => node.setAttribute(k, v));
  if (text !== undefined) node.textContent = text;
  return node;
}

function fmt(v, digits) {
  return v === null || v === undefined || !isFinite(v) ? "\u2013" : String(Number(v.toPrecision(digits || 4)));
}

function niceTicks(lo, hi) {
  if (!(hi > lo)) { const d = Math.abs(lo) * 0.1 || 1; lo -= d; hi += d; }
  const raw = (hi - lo) / 5, mag = Math.pow(10, Math.floor(Math.log10(raw)));
  const step = [1, 2, 5, 10].map(m => m * mag).find(s => s >= raw * (1 - 1e-9));
  const first = Math.floor(lo / step + 1e-9), last = Math.ceil(hi / step - 1e-9);
  const ticks = [];
  for (let i = first; i <= last; i++) ticks.push(i * step);
  return ticks;
}

// The take's standard deviation per run: an SVG line with a marker per run, as the index draws.
function trendPlot(runs, values, units) {
  const W = 720, H = 220, L = 64, R = 16, T = 12, B = 48;
  const finite = values.filter(v => v !== null && isFinite(v));
  const ticks = niceTicks(Math.min(...finite), Math.max(...finite));
  const lo = ticks[0], hi = ticks[ticks.length - 1];
  const n = Math.max(runs.length - 1, 1);
  const px = i => L + (runs.length > 1 ? i / n : 0.5) * (W - L - R);
  const py = v => T + (hi - v) / (hi - lo) * (H - T - B);
  const svg = el("svg:svg", {class: "plot line-plot trend", width: W, height: H,
                             viewBox: `0 0 ${W} ${H}`, role: "img"});
  svg.appendChild(el("svg:title", {}, "mouth std (the paper's) per run"));
  svg.appendChild(el("svg:rect", {class: "plot-area", x: L, y: T, width: W - L - R, height: H - T - B}));
  ticks.forEach(t => {
    svg.appendChild(el("svg:line", {class: "grid", x1: L, x2: W - R, y1: py(t), y2: py(t)}));
    svg.appendChild(el("svg:text", {x: L - 6, y: py(t) + 4, "text-anchor": "end"}, fmt(t)));
  });
  const every = Math.max(1, Math.ceil(runs.length / 8));
  runs.forEach((r, i) => {
    if (i % every === 0 || i === runs.length - 1) {
      const label = String(r.started_at || r.run_id).slice(0, 16).replace("T", " ");
      svg.appendChild(el("svg:text", {x: px(i), y: H - B + 16, "text-anchor": "middle"}, label));
    }
  });
  svg.appendChild(el("svg:text", {class: "label", x: L + (W - L - R) / 2, y: H - 8,
                                  "text-anchor": "middle"}, "run"));
  svg.appendChild(el("svg:text", {class: "label", x: 14, y: T + (H - T - B) / 2, "text-anchor": "middle",
                                  transform: `rotate(-90 14 ${T + (H - T - B) / 2})`},
                     "mouth std of |d|" + (units ? ` (${units})` : "")));
  const g = el("svg:g", {class: "series", "data-name": "std"});
  const points = [];
  values.forEach((v, i) => { if (v !== null && isFinite(v)) points.push(`${px(i).toFixed(2)},${py(v).toFixed(2)}`); });
  g.appendChild(el("svg:polyline", {fill: "none", stroke: "#0072b2", points: points.join(" ")}));
  values.forEach((v, i) => {
    if (v === null || !isFinite(v)) return;
    const dot = el("svg:circle", {cx: px(i).toFixed(2), cy: py(v).toFixed(2), r: 3, fill: "#0072b2"});
    dot.appendChild(el("svg:title", {}, `${runs[i].run_id}: ${fmt(v, 6)}`));
    g.appendChild(dot);
  });
  svg.appendChild(g);
  return svg;
}

function initLive() {
  const holder = document.querySelector("[data-live-take]");
  const data = window.QA_DATA;
  if (!holder || !data) return;
  const take = data.takes[holder.dataset.liveTake];
  const findings = document.getElementById("take-findings");
  const trend = document.getElementById("trend");
  findings.querySelectorAll(".live").forEach(n => n.remove());
  trend.querySelectorAll(".live").forEach(n => n.remove());
  if (!take) {
    findings.appendChild(el("p", {class: "muted"}, `Not in the latest run (${data.run_id}).`));
    return;
  }
  if (take.findings.length) {
    const list = el("ul");
    take.findings.forEach(f => {
      const li = el("li");
      li.appendChild(el("span", {class: `badge ${f.severity}`}, f.check));
      li.appendChild(document.createTextNode(" " + f.message));
      list.appendChild(li);
    });
    findings.appendChild(list);
  } else {
    findings.appendChild(el("p", {class: "muted"}, `No findings in run ${data.run_id}.`));
  }
  const rows = data.runs.map((r, i) => [r, take.std[i]]).filter(([, v]) => v !== null);
  if (!rows.length) {
    trend.appendChild(el("p", {class: "muted"}, "No runs in the statistics database."));
    return;
  }
  trend.appendChild(trendPlot(data.runs, take.std, data.units));
  const table = el("table", {class: "runs"});
  const head = el("tr");
  ["Run", "Started", "mouth std"].forEach(h => head.appendChild(el("th", {}, h)));
  table.appendChild(el("thead")).appendChild(head);
  const body = table.appendChild(el("tbody"));
  rows.forEach(([r, v]) => {
    const tr = el("tr");
    tr.appendChild(el("td")).appendChild(el("code", {}, r.run_id));
    tr.appendChild(el("td", {}, r.started_at || "\u2013"));
    tr.appendChild(el("td", {class: "right", "data-value": String(v)}, fmt(v, 6)));
    body.appendChild(tr);
  });
  trend.appendChild(table);
}

document.addEventListener("DOMContentLoaded", () => { initLive(); initTables(); initPlayers(); });
