/* coaegis monitor dashboard: renders the monitor's snapshots (Server-Sent Events from /api/events).
   Every frame is a complete snapshot, so a dropped frame costs nothing. Loads nothing but
   this server's own files. */
"use strict";

const PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
                 "#bcbd22", "#17becf"];
const VIRIDIS = [[68, 1, 84], [72, 40, 120], [62, 74, 137], [49, 104, 142], [38, 130, 142], [31, 158, 137],
                 [53, 183, 121], [109, 205, 89], [180, 222, 44], [253, 231, 37]];
const PHASE_CLASS = {freeze: "freeze", codesign: "codesign", final: "final", evaluating: "evaluating",
                     finished: "finished"};

const monitor = {snapshot: null, frames: 0, pairCharts: [], pairKey: null, rewardChart: null};
window.coaegisMonitor = monitor;

const $ = (id) => document.getElementById(id);
const fmt = (x, digits = 0) => (x === null || x === undefined || Number.isNaN(x)) ? "–"
  : Number(x).toLocaleString("en-US", {maximumFractionDigits: digits, minimumFractionDigits: digits});

function hexToRgb(hex) {
  const n = parseInt(hex.slice(1), 16);
  return [(n >> 16) & 255, (n >> 8) & 255, n & 255];
}
function compColor(id, alpha) {
  const [r, g, b] = hexToRgb(PALETTE[((id % PALETTE.length) + PALETTE.length) % PALETTE.length]);
  return `rgba(${r},${g},${b},${alpha})`;
}
function viridis(t) {
  t = Math.min(Math.max(t, 0), 1) * (VIRIDIS.length - 1);
  const i = Math.min(Math.floor(t), VIRIDIS.length - 2), f = t - i;
  const c = VIRIDIS[i].map((v, k) => Math.round(v + f * (VIRIDIS[i + 1][k] - v)));
  return `rgb(${c[0]},${c[1]},${c[2]})`;
}
const axisTitle = (name, unit) => unit ? `${name} [${unit}]` : name;

/* Component ids beside their means, "pruned @ step" beside pruned ones. */
const labelPlugin = {
  id: "componentLabels",
  afterDatasetsDraw(chart) {
    const ctx = chart.ctx;
    ctx.save();
    ctx.font = "11px sans-serif";
    chart.data.datasets.forEach((ds, i) => {
      if (ds.kind !== "mean" || !chart.isDatasetVisible(i)) return;
      const el = chart.getDatasetMeta(i).data[0];
      if (!el) return;
      ctx.fillStyle = ds.live ? compColor(ds.component, 1) : "rgba(90,90,90,0.7)";
      ctx.fillText(ds.tag, el.x + 6, el.y - 6);
    });
    ctx.restore();
  },
};

function pairDatasets(pair, snap) {
  const sets = [];
  for (const c of pair.components) {
    const alpha = c.live ? 1 : 0.25;
    const dash = c.live ? [] : [5, 4];
    const common = {component: c.id, live: c.live, type: "scatter", showLine: true, pointRadius: 0,
                    borderDash: dash, fill: false, tension: 0, order: 1};
    const tag = c.live ? `c${c.id}` : `c${c.id} pruned @ ${fmt(c.pruned_at)}`;
    sets.push({...common, kind: "sigma2", label: `${tag} 2σ`, data: c.sigma2.map(([x, y]) => ({x, y})),
               borderColor: compColor(c.id, 0.55 * alpha), borderWidth: 1});
    sets.push({...common, kind: "sigma1", label: `${tag} 1σ`, data: c.sigma1.map(([x, y]) => ({x, y})),
               borderColor: compColor(c.id, alpha), borderWidth: 2});
    sets.push({kind: "mean", component: c.id, live: c.live, tag, label: `${tag} mean`, type: "scatter",
               data: [{x: c.mean[0], y: c.mean[1]}], pointStyle: c.live ? "crossRot" : "cross", pointRadius: 7,
               borderWidth: 2, borderColor: compColor(c.id, alpha), backgroundColor: compColor(c.id, alpha), order: 0});
  }
  if (snap.final_design) {  // the final phase's one design: a star over everything else
    const f = snap.final_design;
    sets.push({kind: "final", label: `final design (${f.source_label})`, type: "scatter", order: -1,
               data: [{x: f.design[pair.x], y: f.design[pair.y]}], pointStyle: "star", pointRadius: 10,
               borderWidth: 2, borderColor: "#111827", backgroundColor: "#111827"});
  }
  const [lo, hi] = snap.return_range || [0, 1];
  const span = hi - lo || 1;
  const designs = snap.designs || [];
  sets.push({kind: "designs", label: "sampled designs", type: "scatter", order: 5, pointRadius: 2.5,
             borderWidth: 0,
             data: designs.map((d) => ({x: d.design[pair.x], y: d.design[pair.y]})),
             pointBackgroundColor: designs.map((d) => viridis((d.return - lo) / span))});
  return sets;
}

function ensurePairCharts(snap) {
  const pairs = snap.pairs || [];
  const key = pairs.map((p) => `${p.x_name}/${p.y_name}`).join(",");
  if (key === monitor.pairKey) return;
  monitor.pairCharts.forEach((c) => c.destroy());
  monitor.pairCharts = [];
  monitor.pairKey = key;
  const box = $("pairs");
  box.innerHTML = "";
  const d = snap.space ? snap.space.names.length : 2;
  const cols = Math.max(d - 1, 1);
  box.style.gridTemplateColumns = `repeat(${cols}, minmax(0, 1fr))`;
  for (const p of pairs) {
    const cell = document.createElement("div");
    cell.className = "chart-box pair";
    if (d > 2) {  // lower triangle of the pairwise grid: row = y parameter, column = x parameter
      cell.style.gridRow = String(p.y);
      cell.style.gridColumn = String(p.x + 1);
    }
    const canvas = document.createElement("canvas");
    canvas.className = "pair";
    cell.appendChild(canvas);
    box.appendChild(cell);
    const chart = new Chart(canvas, {
      type: "scatter",
      data: {datasets: []},
      options: {
        animation: false, responsive: true, maintainAspectRatio: false, parsing: false,
        plugins: {legend: {display: false}, tooltip: {enabled: true}},
        scales: {
          x: {type: "linear", min: p.x_range[0], max: p.x_range[1], title: {display: true, text: axisTitle(p.x_name, p.x_unit)}},
          y: {type: "linear", min: p.y_range[0], max: p.y_range[1], title: {display: true, text: axisTitle(p.y_name, p.y_unit)}},
        },
      },
      plugins: [labelPlugin],
    });
    chart.pair = p;
    monitor.pairCharts.push(chart);
  }
}

function ensureRewardChart() {
  if (monitor.rewardChart) return monitor.rewardChart;
  monitor.rewardChart = new Chart($("reward"), {
    type: "scatter",
    data: {datasets: [{kind: "reward", label: "mean episode return (last 100)", data: [], showLine: true,
                       pointRadius: 0, borderColor: "#1f77b4", borderWidth: 2}]},
    options: {
      animation: false, responsive: true, maintainAspectRatio: false, parsing: false,
      plugins: {legend: {display: false}},
      scales: {x: {type: "linear", title: {display: true, text: "environment steps"}},
               y: {type: "linear", title: {display: true, text: "mean episode return"}}},
    },
  });
  return monitor.rewardChart;
}

function renderStatus(s) {
  const st = s.status;
  $("run").textContent = s.run || "–";
  const state = $("state");
  state.textContent = s.state;
  state.className = `badge ${s.state}`;
  $("source").textContent = s.source;
  $("note").textContent = s.note || "";
  $("step").textContent = fmt(st.step);
  $("total").textContent = st.total_steps ? ` / ${fmt(st.total_steps)}` : "";
  $("progress").style.width = st.progress === null ? "0%" : `${(100 * st.progress).toFixed(1)}%`;
  $("sps").textContent = fmt(st.steps_per_s);
  $("version").textContent = fmt(st.version);
  const phase = $("phase");
  phase.textContent = st.phase_label;
  phase.className = `value phase ${PHASE_CLASS[st.phase] || ""}`;
  $("n-live").textContent = String(st.n_live);
  $("n-components").textContent = String(st.n_components);
  $("mean-return").textContent = fmt(st.mean_return_100, 2);
  const up = (v) => v ? "up" : (v === false ? "gone" : "?");
  $("services").textContent = s.source === "replay" ? "(not recorded in a replay)"
    : `optimiser ${up(s.services.optimiser)} · learner ${up(s.services.learner)} · ` +
      `${s.workers.length} worker${s.workers.length === 1 ? "" : "s"}`;
  const ul = $("workers");
  ul.innerHTML = "";
  for (const w of s.workers) {
    const li = document.createElement("li");
    li.textContent = `${w.id}: ${w.slots} slot${w.slots === 1 ? "" : "s"}`;
    ul.appendChild(li);
  }
  $("updated").textContent = s.updated_at ? `last update ${new Date(s.updated_at * 1000).toLocaleTimeString()}` : "";
  const rej = Object.entries(s.rejected || {});
  $("rejected").textContent = rej.length ? `rejected messages: ${rej.map(([k, v]) => `${k} ${v}`).join(", ")}` : "";
  const [lo, hi] = s.return_range || [null, null];
  $("ret-lo").textContent = fmt(lo, 1);
  $("ret-hi").textContent = fmt(hi, 1);
  const f = s.final_design;
  $("final-design").textContent = f ? `Final phase: trains on ${f.source_label} (` +
    Object.entries(f.named).map(([n, v]) => `${n} ${v.toPrecision(4)}`).join(", ") +
    `) alone since step ${fmt(f.since_step)}.` : "";
  $("design-caption").textContent = s.designs && s.designs.length
    ? `(${s.designs.length} recent designs, ${st.mode || ""})` : (st.mode ? `(${st.mode})` : "");
}

function renderComponents(s) {
  const table = $("components");
  const names = s.space ? s.space.names : [];
  const units = s.space ? s.space.units : [];
  table.tHead.innerHTML = "<tr><th>id</th><th>live</th>" +
    names.map((n, i) => `<th>${axisTitle(n, units[i])}</th>`).join("") + "<th>pruned at</th></tr>";
  const body = table.tBodies[0];
  body.innerHTML = "";
  for (const c of s.components) {
    const tr = document.createElement("tr");
    if (!c.live) tr.className = "pruned";
    const cells = [`<span class="swatch" style="background:${compColor(c.id, c.live ? 1 : 0.3)}"></span>${c.id}`,
                   c.live ? "yes" : "no"];
    c.mean.forEach((m, i) => cells.push(`${m.toPrecision(4)}${c.std[i] !== undefined ? ` ± ${c.std[i].toPrecision(3)}` : ""}`));
    cells.push(c.pruned_at === null || c.pruned_at === undefined ? "" : fmt(c.pruned_at));
    tr.innerHTML = cells.map((x) => `<td>${x}</td>`).join("");
    body.appendChild(tr);
  }
}

function pruneTable(e) {
  // One row per evaluated component, best first: mean ± s.e. of its N_eval returns and its paired
  // difference against the best (the j-th episode of every component shares seed j).
  const table = document.createElement("table");
  table.className = "prune-table";
  table.innerHTML = "<thead><tr><th>component</th><th>mean ± s.e.</th><th>vs best ± s.e.</th>" +
    "<th>episodes</th><th>decision</th></tr></thead>";
  const body = document.createElement("tbody");
  for (const c of e.components) {
    const tr = document.createElement("tr");
    tr.className = `prune-row ${c.decision}`;
    const pm = (m, se) => `${fmt(m, 1)}${se === null || se === undefined ? "" : ` ± ${fmt(se, 1)}`}`;
    const cells = [`<span class="swatch" style="background:${compColor(c.id, 1)}"></span>c${c.id}`,
                   pm(c.mean, c.sem), c.decision === "best" ? "–" : pm(c.diff_mean, c.diff_sem),
                   `${c.returns.length}`, c.decision];
    tr.innerHTML = cells.map((x) => `<td>${x}</td>`).join("");
    body.appendChild(tr);
  }
  table.appendChild(body);
  return table;
}

/* A prune that waited for the policy (prune_min_length, prune_min_return): nothing dropped.
   Runs made before prune_min_return recorded no reason: their only rule was the length. */
function postponedEntry(p) {
  const li = document.createElement("li");
  li.className = "postponed";
  const reason = p.reason || `evaluation episodes lasted at most ${Math.round(100 * p.best_length_share)}% ` +
    `of the limit on average, ${Math.round(100 * p.needed)}% needed`;
  li.textContent = `step ${fmt(p.step)} (v${p.version}): prune postponed · ${reason}`;
  return li;
}

function renderPrunes(s) {
  const ol = $("prune-log");
  ol.innerHTML = "";
  const entries = [...(s.prune_events || []).map((e) => [e.step, 1, e]),
    ...(s.postponed_prunes || []).map((p) => [p.step, 0, p])];
  entries.sort((a, b) => b[0] - a[0] || b[1] - a[1]);  // latest first
  for (const [, isPrune, e] of entries) {
    if (!isPrune) {
      ol.appendChild(postponedEntry(e));
      continue;
    }
    const li = document.createElement("li");
    const head = document.createElement("div");
    head.textContent = `step ${fmt(e.step)} (v${e.version}): pruned ${e.pruned.join(", ") || "none"} → ` +
      `survivors ${e.survivors.join(", ")}`;
    li.appendChild(head);
    if (e.components && e.components.length) {
      li.appendChild(pruneTable(e));
    } else {  // runs made before the per-component record: the means alone
      const rets = Object.entries(e.eval_returns || {}).map(([c, r]) => `c${c} ${fmt(r, 1)}`).join(", ");
      if (rets) head.textContent += ` · evaluation returns ${rets}`;
    }
    ol.appendChild(li);
  }
  if (!ol.children.length) {
    const li = document.createElement("li");
    li.className = "muted";
    li.textContent = "none yet";
    ol.appendChild(li);
  }
}

function render(s) {
  monitor.snapshot = s;
  monitor.frames += 1;
  renderStatus(s);
  ensurePairCharts(s);
  monitor.pairCharts.forEach((chart, i) => {
    chart.pair = s.pairs[i];
    chart.data.datasets = pairDatasets(s.pairs[i], s);
    chart.update("none");
  });
  const reward = ensureRewardChart();
  reward.data.datasets[0].data = s.curve.step.map((x, i) => ({x, y: s.curve.mean_return_100[i]}));
  reward.update("none");
  renderComponents(s);
  renderPrunes(s);
}

function connect() {
  const source = new EventSource("/api/events");
  source.addEventListener("snapshot", (ev) => {
    try { render(JSON.parse(ev.data)); } catch (err) { console.error(err); }
  });
  source.onopen = () => { $("conn").textContent = "connected"; $("conn").className = "badge ok"; };
  source.onerror = () => { $("conn").textContent = "reconnecting"; $("conn").className = "badge warn"; };
}

connect();
