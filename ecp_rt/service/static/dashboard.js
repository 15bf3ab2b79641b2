// The ecp-rt dashboard: live plots from /ws, commands to /api/command/<cmd> with the token.
"use strict";

const $ = (id) => document.getElementById(id);
const TOKEN_KEY = "ecp-rt-token";
const FIELDS = ["t_host_s", "q1_m", "q2_m", "r1_m", "r2_m", "e2_m", "tau_cmd_n", "tau_n",
  "tau_d_n", "u_n", "xi1", "xi2", "xi3", "xi4", "xi5", "lateness_us", "status"];
const MAX_POINTS = 30 * 200; // 30 s at up to 200 samples/s
const buffer = Object.fromEntries(FIELDS.map((f) => [f, []]));
let received = 0;
let paused = false;
let windowS = 10;
let status = {};
let charts = [];

// ---- the token -------------------------------------------------------------------------------

function takeTokenFromUrl() {
  const params = new URLSearchParams(location.search);
  const token = params.get("token");
  if (token) {
    sessionStorage.setItem(TOKEN_KEY, token);
    params.delete("token");
    const rest = params.toString();
    history.replaceState(null, "", location.pathname + (rest ? "?" + rest : ""));
  }
}

function token() {
  return sessionStorage.getItem(TOKEN_KEY);
}

function showTokenBox(show) {
  $("token-box").hidden = !show;
}

// ---- messages and commands -------------------------------------------------------------------

function say(text, isError) {
  const box = $("message");
  box.textContent = text;
  box.className = "message" + (isError ? " error" : "");
  box.hidden = !text;
}

async function command(cmd, args) {
  if (!token()) {
    showTokenBox(true);
    say(`${cmd}: commands need the dashboard's token (printed by ecp-rt serve, and in its ` +
        `token file${status.token_file ? " " + status.token_file : ""})`, true);
    return null;
  }
  let reply;
  try {
    const r = await fetch(`/api/command/${cmd}`, {
      method: "POST",
      headers: {"Content-Type": "application/json", "X-ECP-Token": token()},
      body: JSON.stringify(args || {}),
    });
    reply = await r.json();
  } catch (e) {
    say(`${cmd}: no answer from the service (${e})`, true);
    return null;
  }
  if (!reply.ok) {
    const err = reply.error || {};
    if (err.code === "forbidden") showTokenBox(true);
    say(`${cmd} refused (${err.code}): ${err.message}`, true);
    return null;
  }
  say("");
  return reply.result;
}

// ---- state -----------------------------------------------------------------------------------

function fmt(v, digits, unit) {
  return (v === null || v === undefined || Number.isNaN(v)) ? "-" : `${v.toFixed(digits)} ${unit}`;
}

function showStatus(s) {
  status = s;
  const st = s.state || "starting";
  const badge = $("state");
  badge.textContent = st;
  badge.dataset.state = st;
  $("board").textContent = s.board ? `${s.board} (firmware ${s.firmware})` : "";
  const fault = $("fault");
  fault.hidden = !s.fault;
  fault.textContent = s.fault ? `fault: ${s.fault}` : "";
  $("fault-detail").textContent = s.fault || "none";
  const names = s.status_names || [];
  $("status-bits").textContent = names.length ? names.join(", ") : "none";
  $("now-status").textContent = names.length ? names.join(", ") : "none";
  $("last-result").textContent = s.last_result ? JSON.stringify(s.last_result, null, 2) : "-";
  if (document.activeElement !== $("setpoint") && typeof s.setpoint_qdo_m === "number") {
    $("setpoint").value = s.setpoint_qdo_m.toFixed(4);
  }
}

// ---- the live stream -------------------------------------------------------------------------

function takeSamples(data) {
  const n = data.t_host_s.length;
  received += n;
  for (const f of FIELDS) {
    const col = buffer[f];
    for (const v of data[f]) col.push(v);
    if (col.length > MAX_POINTS) col.splice(0, col.length - MAX_POINTS);
  }
  const last = n - 1;
  $("now-q1").textContent = fmt(data.q1_m[last] * 1e3, 2, "mm");
  $("now-q2").textContent = fmt(data.q2_m[last] * 1e3, 2, "mm");
  $("now-r2").textContent = fmt(data.r2_m[last] === null ? null : data.r2_m[last] * 1e3, 2, "mm");
  $("now-e2").textContent = fmt(data.e2_m[last] === null ? null : data.e2_m[last] * 1e3, 3, "mm");
  $("now-tau").textContent = fmt(data.tau_n[last], 3, "N");
  $("now-tau-cmd").textContent = fmt(data.tau_cmd_n[last], 3, "N");
  $("now-late").textContent = fmt(data.lateness_us[last], 0, "us");
  $("received").textContent = String(received);
}

function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type === "samples") takeSamples(msg.data);
    else if (msg.type === "state") showStatus(msg.status);
    else if (msg.type === "event" && msg.kind === "refused") say(`refused: ${JSON.stringify(msg.detail)}`, true);
  };
  ws.onclose = () => setTimeout(connect, 1000);
}

// ---- charts ----------------------------------------------------------------------------------

const CHARTS = [
  {id: "chart-positions", title: "positions [mm]", scale: 1e3,
   series: [["q1_m", "cart 1", "#1565c0"], ["q2_m", "cart 2", "#c62828"],
            ["r1_m", "cart 1 set point", "#90caf9"], ["r2_m", "cart 2 set point", "#ef9a9a"]]},
  {id: "chart-error", title: "cart 2 error [mm]", scale: 1e3, series: [["e2_m", "q2 - r2", "#c62828"]]},
  {id: "chart-force", title: "force [N]", scale: 1,
   series: [["tau_cmd_n", "commanded", "#6a1b9a"], ["tau_n", "sent", "#000"],
            ["tau_d_n", "regulator tau_d", "#2e7d32"], ["u_n", "attenuator u", "#ef6c00"]]},
  {id: "chart-estimates", title: "filter estimates x1..x5", scale: 1,
   series: [["xi1", "x1", "#1565c0"], ["xi2", "x2", "#c62828"], ["xi3", "x3", "#2e7d32"],
            ["xi4", "x4", "#6a1b9a"], ["xi5", "x5", "#ef6c00"]]},
  {id: "chart-lateness", title: "loop lateness [us]", scale: 1, series: [["lateness_us", "lateness", "#444"]]},
];

function makeCharts() {
  charts = CHARTS.map((c) => {
    const el = $(c.id);
    const width = Math.max(300, el.clientWidth - 10);
    const opts = {
      title: c.title, width, height: 220,
      scales: {x: {time: false}},
      axes: [{label: "t [s]"}, {}],
      series: [{label: "t [s]"}, ...c.series.map(([, label, stroke]) => ({label, stroke, width: 1.5}))],
    };
    return {spec: c, plot: new uPlot(opts, [[], ...c.series.map(() => [])], el)};
  });
}

function fitCharts() {
  for (const {spec, plot} of charts) {
    plot.setSize({width: Math.max(300, $(spec.id).clientWidth - 10), height: 220});
  }
}

function redraw() {
  if (!paused && buffer.t_host_s.length) {
    const t = buffer.t_host_s;
    const tEnd = t[t.length - 1];
    let i0 = t.length - 1;
    while (i0 > 0 && t[i0 - 1] >= tEnd - windowS) i0 -= 1;
    const x = t.slice(i0).map((v) => v - tEnd);
    for (const {spec, plot} of charts) {
      const ys = spec.series.map(([f]) => buffer[f].slice(i0).map((v) => (v === null ? null : v * spec.scale)));
      plot.setData([x, ...ys]);
    }
  }
  setTimeout(() => requestAnimationFrame(redraw), 100);
}

// ---- experiments -----------------------------------------------------------------------------

async function loadExperiments() {
  const r = await fetch("/api/experiments");
  const body = await r.json();
  $("log-dir").textContent = `logs in ${body.log_dir}`;
  const rows = $("experiments");
  rows.replaceChildren();
  for (const e of body.experiments) {
    const tr = document.createElement("tr");
    const started = e.started_utc ? e.started_utc.replace(/\.\d+/, "").replace("+00:00", "Z").replace("T", " ") : e.name;
    const cells = [started, e.controller || "-", e.request || "-",
      e.duration_s === undefined ? "-" : `${e.duration_s.toFixed(1)} s`,
      e.problem || e.ended || (e.truncated ? "cut short" : "-")];
    for (const text of cells) {
      const td = document.createElement("td");
      td.textContent = text;
      tr.appendChild(td);
    }
    const td = document.createElement("td");
    for (const f of ["mcap", "csv", "parquet", "mat", "ecp"]) {
      const a = document.createElement("a");
      a.href = `/api/experiments/${encodeURIComponent(e.name)}/${f}`;
      a.textContent = f;
      a.setAttribute("download", "");
      td.appendChild(a);
    }
    tr.appendChild(td);
    const look = document.createElement("td");
    for (const [label, kind] of [["figures", "figures"], ["replay", "replay"]]) {
      const b = document.createElement("button");
      b.type = "button";
      b.textContent = label;
      b.className = `look-${kind}`;
      b.onclick = () => (kind === "figures" ? showFigures(e.name) : showReplay(e.name));
      look.appendChild(b);
    }
    tr.appendChild(look);
    rows.appendChild(tr);
  }
}

// ---- an experiment's figures and replay (made by the service, as ecp-rt plot and replay) -----

function showDetail(title, summary, urls) {
  $("experiment-detail").hidden = false;
  $("detail-title").textContent = title;
  $("detail-summary").textContent = summary;
  const box = $("detail-figures");
  box.replaceChildren();
  for (const url of urls) {
    const img = document.createElement("img");
    img.src = url;
    img.alt = url.split("/").pop().replace(".png", "").replaceAll("_", " ");
    box.appendChild(img);
  }
}

function showFigures(name) {
  const base = `/api/experiments/${encodeURIComponent(name)}/figures`;
  showDetail(`${name}: figures`, "",
    ["position_errors", "estimated_velocities", "control_force"].map((f) => `${base}/${f}.png`));
}

async function showReplay(name) {
  showDetail(`${name}: replay`, "replaying the controller on the log's measurements ...", []);
  const r = await fetch(`/api/experiments/${encodeURIComponent(name)}/replay`);
  const body = await r.json();
  if (!body.ok) {
    showDetail(`${name}: replay`, `cannot replay: ${body.error.message}`, []);
    return;
  }
  const res = body.result;
  const lines = [
    `${res.samples} samples replayed with ${res.controller} (${res.config_source}; design: ${res.design_source})`,
    res.exact ? "bit-exact: the replayed forces equal the logged ones"
      : `the replayed forces differ: max ${res.max_abs_force_diff_n.toPrecision(3)} N, rms ${res.rms_force_diff_n.toPrecision(3)} N`,
    `peak force logged ${res.logged_peak_force_n.toPrecision(4)} N, replayed ${res.replayed_peak_force_n.toPrecision(4)} N`,
    ...res.notes.map((n) => `note: ${n}`),
  ];
  showDetail(`${name}: replay`, lines.join("\n"), body.figures);
}

// ---- a CSV of time_s, offset_m as a pwl reference (the service reads no files) ----------------

function pwlFromCsv(text) {
  const points = [];
  const lines = text.split(/\r?\n/);
  for (let n = 0; n < lines.length; n += 1) {
    const line = lines[n].trim();
    if (!line || line.startsWith("#")) continue;
    const cells = line.split(",").map((c) => c.trim());
    const t = Number(cells[0]);
    const x = Number(cells[1]);
    if (cells.length !== 2 || cells.some((c) => c === "") || !Number.isFinite(t) || !Number.isFinite(x)) {
      if (!points.length && n === 0) continue; // a header line
      throw new Error(`line ${n + 1}: expected 'time_s, offset_m', got '${line}'`);
    }
    points.push([t, x]);
  }
  return JSON.stringify({kind: "pwl", points});
}

// ---- wiring ----------------------------------------------------------------------------------

function showView(name) {
  for (const b of document.querySelectorAll("nav button")) b.classList.toggle("active", b.dataset.view === name);
  for (const v of document.querySelectorAll(".view")) v.hidden = v.id !== `view-${name}`;
  if (name === "experiments") loadExperiments();
}

async function init() {
  takeTokenFromUrl();
  showTokenBox(!token());
  const info = await (await fetch("/api/info")).json();
  status.token_file = info.token_file;
  const select = $("controller");
  for (const name of info.controllers) {
    const o = document.createElement("option");
    o.value = o.textContent = name;
    select.appendChild(o);
  }
  $("kinds").textContent = info.reference_kinds.join(", ");
  showStatus(await (await fetch("/api/status")).json());
  makeCharts();
  window.addEventListener("resize", fitCharts);
  connect();
  redraw();

  for (const b of document.querySelectorAll("nav button")) b.onclick = () => showView(b.dataset.view);
  $("estop").onclick = () => command("estop");
  $("stop").onclick = () => command("stop");
  $("clear").onclick = () => command("clear");
  $("pause").onclick = () => { paused = !paused; $("pause").textContent = paused ? "Resume" : "Pause"; };
  $("window").onchange = () => { windowS = Number($("window").value); };
  $("refresh").onclick = loadExperiments;
  $("token-save").onclick = () => {
    sessionStorage.setItem(TOKEN_KEY, $("token-input").value.trim());
    $("token-input").value = "";
    showTokenBox(!token());
  };
  $("start-form").onsubmit = async (ev) => {
    ev.preventDefault();
    const args = {controller: $("controller").value};
    const duration = $("duration").value;
    if (duration) args.duration_s = Number(duration);
    const ref = $("reference").value.trim();
    if (ref) args.reference = ref;
    const result = await command("start", args);
    if (result) say(`experiment ${result.experiment} started`);
  };
  $("pwl-file").onchange = async () => {
    const file = $("pwl-file").files[0];
    if (!file) return;
    try {
      $("reference").value = pwlFromCsv(await file.text());
      say(`${file.name}: a pwl reference (checked by the service at Start)`);
    } catch (e) {
      say(`${file.name}: ${e.message}`, true);
    }
  };
  $("setpoint-form").onsubmit = async (ev) => {
    ev.preventDefault();
    const result = await command("set", {key: "setpoint.qdo", value: Number($("setpoint").value)});
    if (result) say(`set point ${result.value} m (${result.applied})`);
  };
}

window.addEventListener("DOMContentLoaded", init);
