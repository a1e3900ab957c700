// The dagcraft dashboard page: polls /api/state once a second and draws every chart on a
// canvas with the small line-chart function below (no external library: the machines that run
// this have no internet). Each canvas gets data-points = the number of points it drew, and the
// decision log data-total = the commander's query count, so a test can read what is shown.
"use strict";

const POLL_MS = 1000;
const FRAME_MS = 200;
const PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
                 "#7f7f7f", "#bcbd22", "#17becf"];

function niceTicks(lo, hi, n) {
  const span = hi - lo || 1;
  const step0 = span / n;
  const mag = Math.pow(10, Math.floor(Math.log10(step0)));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= step0);
  const ticks = [];
  for (let t = Math.ceil(lo / step) * step; t <= hi + 1e-9 * span; t += step) ticks.push(t);
  return ticks;
}

function fmt(v) {
  const a = Math.abs(v);
  if (a >= 1e6) return (v / 1e6).toFixed(a >= 1e7 ? 0 : 1) + "M";
  if (a >= 1e3) return (v / 1e3).toFixed(a >= 1e4 ? 0 : 1) + "k";
  if (a === 0) return "0";
  if (a < 0.01) return v.toExponential(0);
  return String(Math.round(v * 1000) / 1000);
}

// series: [{name, values (parallel to x; null = gap), dash}]; opts: {hline, yMin, yMax}
function lineChart(canvas, x, series, opts = {}) {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  canvas.width = w * dpr; canvas.height = h * dpr;
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  ctx.font = "11px system-ui, sans-serif";
  const pad = {l: 46, r: 10, t: 8 + 14 * Math.ceil(series.length / 5), b: 20};
  let points = 0, ylo = Infinity, yhi = -Infinity;
  for (const s of series) for (const v of s.values) if (v !== null && isFinite(v)) {
    points++; ylo = Math.min(ylo, v); yhi = Math.max(yhi, v);
  }
  if (opts.hline !== undefined && opts.hline !== null) {
    ylo = Math.min(ylo, opts.hline); yhi = Math.max(yhi, opts.hline);
  }
  canvas.dataset.points = String(points);
  if (!points) {
    ctx.fillStyle = "#999"; ctx.fillText("no data yet", w / 2 - 25, h / 2); return;
  }
  if (opts.yMin !== undefined) ylo = Math.min(ylo, opts.yMin);
  if (opts.yMax !== undefined) yhi = Math.max(yhi, opts.yMax);
  if (yhi === ylo) { yhi += 0.5; ylo -= 0.5; }
  const xlo = Math.min(...x), xhi = Math.max(...x) === xlo ? xlo + 1 : Math.max(...x);
  const px = (v) => pad.l + (v - xlo) / (xhi - xlo) * (w - pad.l - pad.r);
  const py = (v) => h - pad.b - (v - ylo) / (yhi - ylo) * (h - pad.t - pad.b);
  ctx.strokeStyle = "#e0e0e0"; ctx.fillStyle = "#555"; ctx.lineWidth = 1;
  for (const t of niceTicks(ylo, yhi, 4)) {
    ctx.beginPath(); ctx.moveTo(pad.l, py(t)); ctx.lineTo(w - pad.r, py(t)); ctx.stroke();
    ctx.fillText(fmt(t), 2, py(t) + 4);
  }
  for (const t of niceTicks(xlo, xhi, 5)) ctx.fillText(fmt(t), px(t) - 10, h - 5);
  if (opts.hline !== undefined && opts.hline !== null) {
    ctx.strokeStyle = "#d62728"; ctx.setLineDash([6, 4]);
    ctx.beginPath(); ctx.moveTo(pad.l, py(opts.hline)); ctx.lineTo(w - pad.r, py(opts.hline));
    ctx.stroke(); ctx.setLineDash([]);
  }
  series.forEach((s, i) => {
    const color = PALETTE[i % PALETTE.length];
    ctx.strokeStyle = color; ctx.fillStyle = color; ctx.lineWidth = 1.5;
    ctx.setLineDash(s.dash ? [4, 3] : []);
    ctx.beginPath();
    let open = false;
    s.values.forEach((v, j) => {
      if (v === null || !isFinite(v)) { open = false; return; }
      if (open) ctx.lineTo(px(x[j]), py(v)); else ctx.moveTo(px(x[j]), py(v));
      open = true;
      if (s.values.length === 1) ctx.fillRect(px(x[j]) - 2, py(v) - 2, 4, 4);
    });
    ctx.stroke(); ctx.setLineDash([]);
    const lx = pad.l + (i % 5) * ((w - pad.l) / 5), ly = 10 + 14 * Math.floor(i / 5);
    ctx.fillRect(lx, ly - 7, 10, 3);
    ctx.fillStyle = "#333"; ctx.fillText(s.name, lx + 13, ly - 2);
  });
}

function el(tag, text, cls) {
  const e = document.createElement(tag);
  if (text !== undefined) e.textContent = text;
  if (cls) e.className = cls;
  return e;
}

function drawCharts(st) {
  const u = st.updates;
  const completion = st.world.subtasks.map((name) => ({name, values: u.completion[name] || []}));
  completion.push({name: "goal", values: u.goal, dash: true});
  lineChart(document.getElementById("chart-completion"), u.env_steps, completion,
            {yMin: 0, yMax: 1});
  lineChart(document.getElementById("chart-reward"), u.env_steps,
            [{name: "mean return", values: u.reward}]);
  const wv = st.weights;
  lineChart(document.getElementById("chart-weights"), wv.update,
            wv.targets.map((name, j) => ({name, values: wv.values.map((row) => row[j])})),
            {yMin: 0});
  lineChart(document.getElementById("chart-kl"), u.update,
            [{name: "approx KL max", values: u.kl_max}], {hline: st.kl_target, yMin: 0});
  lineChart(document.getElementById("chart-td"), u.update,
            u.td_var.map((values, a) => ({name: "agent " + a, values})), {yMin: 0});
  lineChart(document.getElementById("chart-sps"), u.update,
            [{name: "env steps/s", values: u.sps}], {yMin: 0});
}

function drawTables(st) {
  const head = document.querySelector("#options thead tr");
  head.replaceChildren(el("th", "env"));
  for (let a = 0; a < st.world.n_agents; a++) head.appendChild(el("th", "agent " + a));
  const body = document.querySelector("#options tbody");
  body.replaceChildren(...st.options.map((o) => {
    const tr = el("tr");
    tr.appendChild(el("td", String(o.env_id)));
    o.options.forEach((name) => tr.appendChild(el("td", name)));
    return tr;
  }));
  const log = document.getElementById("decisions");
  log.dataset.total = String(st.decisions.total);
  document.getElementById("decisions-total").textContent = "(" + st.decisions.total + ")";
  log.replaceChildren(...st.decisions.entries.map((d) => {
    const tr = el("tr");
    tr.appendChild(el("td", String(d.n)));
    tr.appendChild(el("td", d.stamp_ns ? new Date(d.stamp_ns / 1e6).toLocaleTimeString() : ""));
    tr.appendChild(el("td", d.kind));
    tr.appendChild(el("td", d.backend + (d.model ? " (" + d.model + ")" : "")));
    tr.appendChild(el("td", (d.latency_s * 1000).toFixed(1) + " ms"));
    tr.appendChild(el("td", String(d.n_envs)));
    const flags = el("td");
    if (d.cache_hit) flags.appendChild(el("span", "cache", "flag cache"));
    if (d.repaired) flags.appendChild(el("span", "repaired", "flag repaired"));
    if (d.fallback) flags.appendChild(el("span", "fallback", "flag fallback"));
    if (d.error) flags.appendChild(el("span", "error: " + d.error, "flag error"));
    tr.appendChild(flags);
    tr.appendChild(el("td", d.reasoning || d.decision, "reason"));
    return tr;
  }));
}

function drawHeader(st) {
  document.getElementById("run-id").textContent = st.run_id ? "— " + st.run_id : "";
  const u = st.updates, n = u.update.length;
  const ep = st.episodes;
  document.getElementById("summary").textContent = n
    ? `update ${u.update[n - 1]} · ${fmt(u.env_steps[n - 1])} env steps · goal ` +
      `${(100 * u.goal[n - 1]).toFixed(0)}% · episodes ${ep.total || 0}`
    : `waiting for the first update · episodes ${ep.total || 0}`;
  const services = document.getElementById("services");
  services.replaceChildren(...Object.entries(st.services).map(([name, s]) => {
    const state = s.age_s > 5 && s.state !== "stopping" ? "stale" : s.state;
    return el("span", `${name}: ${state}`, state);
  }));
}

// Env 0's frames arrive a rollout at a time: play them back at FRAME_MS a frame, one request
// at a time, jumping ahead when more than the kept frames behind.
let nextSeq = 0, latest = null, loading = false;
function stepFrame() {
  if (!latest || loading) return;
  if (nextSeq < latest.first_seq) nextSeq = latest.first_seq;
  if (nextSeq > latest.seq) return;
  const img = document.getElementById("frame");
  loading = true;
  img.onload = img.onerror = () => { loading = false; };
  img.src = "/api/frame.png?seq=" + nextSeq;
  document.getElementById("frame-info").textContent = `(frame ${nextSeq})`;
  nextSeq++;
}

async function poll() {
  try {
    const resp = await fetch("/api/state", {cache: "no-store"});
    const st = await resp.json();
    drawHeader(st);
    drawCharts(st);
    drawTables(st);
    latest = st.frame;
    document.body.dataset.polls = String(Number(document.body.dataset.polls || 0) + 1);
  } catch (err) {
    document.getElementById("summary").textContent = "dashboard unreachable: " + err;
  }
  setTimeout(poll, POLL_MS);
}

setInterval(stepFrame, FRAME_MS);
poll();
