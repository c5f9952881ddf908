// QA dashboard: sortable tables and a frame player. No network, no libraries; the pages read
// the same without this script (tables in their built order, the contact sheet as a still).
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
  document.querySelectorAll(".frame-player").forEach(player => {
    const frames = JSON.parse(player.dataset.frames || "[]");
    const fps = parseFloat(player.dataset.fps) || 30;
    const img = player.querySelector("img.frame");
    const audio = player.querySelector("audio");
    const button = player.querySelector("button.play");
    if (!frames.length || !img) return;
    const show = t => {
      const i = Math.min(frames.length - 1, Math.max(0, Math.floor(t * fps)));
      if (img.dataset.shown !== String(i)) {
        img.src = frames[i];
        img.dataset.shown = String(i);
      }
    };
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
        if (t * fps >= frames.length) { running = false; return; }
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

document.addEventListener("DOMContentLoaded", () => { initTables(); initPlayers(); });
