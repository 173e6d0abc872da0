// paravol dashboard: renders the server's PageView (see dashboard/src/view.rs)
// and keeps it live through server-sent events. Plain DOM calls, textContent
// only (job names and failure reasons are user input), no libraries.
"use strict";

const $ = (sel) => document.querySelector(sel);

function el(tag, attrs, text) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (text !== undefined && text !== null) e.textContent = text;
  return e;
}

const RATE_UNITS = ["B/s", "kB/s", "MB/s", "GB/s"];

// The power of 1000 that suits x (0 for B/s, 1 for kB/s, ...).
function rateScale(x) {
  let i = 0;
  while (x >= 1000 && i < RATE_UNITS.length - 1) { x /= 1000; i++; }
  return i;
}

function fmtIn(x, scale) {
  const v = x / Math.pow(1000, scale);
  return v >= 100 || scale === 0 ? v.toFixed(0) : v.toFixed(1);
}

function fmtBytesPerS(x) {
  const scale = rateScale(x);
  return fmtIn(x, scale) + " " + RATE_UNITS[scale];
}

function fmtDuration(s) {
  if (s === null || s === undefined) return "";
  if (s < 60) return s.toFixed(0) + " s";
  if (s < 3600) return Math.floor(s / 60) + " min " + Math.round(s % 60) + " s";
  return Math.floor(s / 3600) + " h " + Math.round((s % 3600) / 60) + " min";
}

function pct(x) { return x === null || x === undefined ? "" : (100 * x).toFixed(0) + "%"; }

// The legend's gradient stops, light (no traffic) to dark (the maximum).
const STOPS = [[241, 243, 245], [255, 204, 128], [230, 81, 0], [74, 20, 140]];

function heat(t) {
  t = Math.max(0, Math.min(1, t)) * (STOPS.length - 1);
  const i = Math.min(Math.floor(t), STOPS.length - 2);
  const f = t - i;
  const c = STOPS[i].map((a, k) => Math.round(a + f * (STOPS[i + 1][k] - a)));
  return "rgb(" + c.join(",") + ")";
}

function authHeaders() {
  const token = $("#token").value;
  return token ? { Authorization: "Bearer " + token } : {};
}

function renderJobs(jobs) {
  const body = $("#jobs tbody");
  body.replaceChildren();
  for (const j of jobs) {
    const tr = el("tr", { id: "job-" + j.id, "data-state": j.state });
    tr.append(el("td", { class: "num" }, String(j.id)), el("td", { class: "name" }, j.name),
      el("td", { class: "state" }, j.state));
    const prog = el("td", { class: "progress", "data-done": j.frames_done, "data-total": j.frames_total,
      "data-progress": j.progress.toFixed(4) });
    const bar = el("span", { class: "bar" });
    const fill = el("span");
    fill.style.width = (100 * j.progress).toFixed(1) + "%";
    bar.append(fill);
    prog.append(bar, document.createTextNode(j.frames_done + "/" + j.frames_total));
    tr.append(prog, el("td", { class: "eta num" }, fmtDuration(j.eta_s)),
      el("td", { class: "fps num" }, j.frames_per_s === null ? "" : j.frames_per_s.toFixed(2)),
      el("td", { class: "failure" }, j.failure || ""));
    const act = el("td");
    if (j.cancellable) {
      const b = el("button", { id: "cancel-" + j.id, type: "button" }, "Cancel");
      b.addEventListener("click", () => cancelJob(j.id));
      act.append(b);
    }
    tr.append(act);
    body.append(tr);
  }
}

function renderWorkers(workers) {
  const body = $("#workers tbody");
  body.replaceChildren();
  for (const w of workers) {
    const tr = el("tr", { id: "worker-" + w.id, "data-state": w.state });
    tr.append(el("td", {}, w.name + " (" + w.id + ")"), el("td", { class: "version" }, w.version || "?"),
      el("td", { class: "state" }, w.state),
      el("td", { class: "num" }, String(w.threads)),
      el("td", { class: "hit-rate num", title: w.cache_hits + " hits, " + w.cache_misses + " misses, " +
        w.cache_evictions + " evictions" }, pct(w.cache_hit_rate)),
      el("td", { class: "blocked num" }, pct(w.blocked_share)),
      el("td", { class: "cells-per-s num" }, w.cells_per_s.toFixed(0)),
      el("td", { class: "refused num", title: "peer messages refused" }, String(w.refused)));
    body.append(tr);
  }
}

function renderTraffic(traffic, workers) {
  const names = new Map(workers.map((w) => [w.id, w.name]));
  const label = (id) => names.get(id) || "worker " + id;
  const table = $("#traffic");
  table.replaceChildren();
  const head = el("tr");
  head.append(el("th", {}, "from \\ to"));
  for (const id of traffic.workers) head.append(el("th", { scope: "col" }, label(id)));
  table.append(head);
  const max = traffic.max_bytes_per_s;
  const scale = rateScale(max);
  const byPair = new Map(traffic.cells.map((c) => [c.from + ":" + c.to, c]));
  for (const from of traffic.workers) {
    const tr = el("tr");
    tr.append(el("th", { scope: "row" }, label(from)));
    for (const to of traffic.workers) {
      const c = byPair.get(from + ":" + to) || { bytes: 0, bytes_per_s: 0 };
      const td = el("td", { "data-from": from, "data-to": to, "data-bytes": c.bytes,
        "data-bytes-per-s": c.bytes_per_s.toFixed(1),
        title: label(from) + " → " + label(to) + ": " + fmtBytesPerS(c.bytes_per_s) + ", " + c.bytes + " bytes in all" });
      const t = max > 0 ? c.bytes_per_s / max : 0;
      td.style.background = heat(t);
      td.style.color = t > 0.45 ? "#fff" : "#1d232a";
      // Every cell is written in the legend's unit, so cells compare at a glance.
      if (c.bytes_per_s > 0) td.textContent = fmtIn(c.bytes_per_s, scale);
      tr.append(td);
    }
    table.append(tr);
  }
  $("#traffic-max").textContent = fmtBytesPerS(max) + " (cells in " + RATE_UNITS[scale] + ")";
}

function renderPhases(phases) {
  const list = $("#phases");
  list.replaceChildren();
  for (const p of phases) {
    const which = p.first_phase === p.last_phase ? "phase " + p.first_phase
      : "phases " + p.first_phase + "–" + p.last_phase;
    const li = el("li", { id: "phase-" + p.job + "-" + p.first_phase });
    li.append(el("strong", { class: "algorithm" }, p.algorithm),
      document.createTextNode(" (job " + p.job + ", " + which + ", " + p.frames + " frames): "),
      el("span", { class: "reason" }, p.reason));
    list.append(li);
  }
}

let shownFrames = "";

function renderFrames(frames) {
  const key = frames ? frames.job + ":" + frames.frames.join(",") : "";
  if (key === shownFrames) return; // Unchanged: do not reload the images.
  shownFrames = key;
  const latest = $("#latest-frame");
  const strip = $("#frame-strip");
  strip.replaceChildren();
  if (!frames || frames.frames.length === 0) {
    latest.hidden = true;
    $("#frames-job").textContent = "";
    return;
  }
  const src = (n) => "/api/jobs/" + frames.job + "/frames/" + n + ".png";
  $("#frames-job").textContent = "job " + frames.job;
  latest.src = src(frames.frames[0]);
  latest.dataset.frame = frames.frames[0];
  latest.hidden = false;
  for (const n of frames.frames) {
    const fig = el("figure");
    fig.append(el("img", { src: src(n), alt: "frame " + n, "data-frame": n }), el("figcaption", {}, String(n)));
    strip.append(fig);
  }
}

function render(view) {
  renderJobs(view.jobs);
  renderWorkers(view.workers);
  renderTraffic(view.traffic, view.workers);
  renderPhases(view.phases);
  renderFrames(view.frames);
  const updated = $("#updated");
  updated.textContent = "updated " + new Date(view.at_unix_ms).toLocaleTimeString();
  updated.dataset.at = view.at_unix_ms;
}

function message(sel, text, ok) {
  const m = $(sel);
  m.textContent = text;
  m.className = "message " + (ok ? "ok" : "error");
}

async function errorText(response) {
  try {
    const body = await response.json();
    return body.error || response.statusText;
  } catch (_) {
    return response.status + " " + response.statusText;
  }
}

async function cancelJob(id) {
  const r = await fetch("/api/jobs/" + id + "/cancel", { method: "POST", headers: authHeaders() });
  if (r.ok) {
    const body = await r.json();
    message("#action-result", "job " + id + ": " + body.state, true);
  } else {
    message("#action-result", "cancel job " + id + ": " + (await errorText(r)), false);
  }
}

async function submitJob(ev) {
  ev.preventDefault();
  const file = $("#submit-file").files[0];
  if (!file) return;
  const headers = Object.assign({ "Content-Type": "text/plain; charset=utf-8" }, authHeaders());
  const r = await fetch("/api/jobs", { method: "POST", headers, body: await file.text() });
  if (r.ok) {
    const body = await r.json();
    message("#submit-result", "submitted job " + body.job_id, true);
  } else {
    message("#submit-result", file.name + ": " + (await errorText(r)), false);
  }
}

function connect() {
  const status = $("#status");
  const events = new EventSource("/api/events");
  events.addEventListener("snapshot", (e) => {
    status.textContent = "live";
    status.className = "status live";
    render(JSON.parse(e.data));
  });
  events.onerror = () => {
    status.textContent = "reconnecting";
    status.className = "status down";
  };
}

const initial = JSON.parse($("#initial").textContent);
if (initial && initial.jobs) render(initial);
$("#submit-form").addEventListener("submit", submitJob);
connect();
