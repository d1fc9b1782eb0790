// higoc dashboard: every page reads the JSON API under /api/v1 (the numbers the CLI shows) and
// draws with plotly.js, served from the installed plotly package. Text from the store is set
// with textContent only, and goes into a chart through plotText (plotly reads markup there).
// Writes send the token typed into this tab (sessionStorage), never in a URL, and only to this
// origin.
"use strict";

const API = "/api/v1";
const DATA = JSON.parse(document.getElementById("page-data").textContent);
const TOKEN_KEY = "higoc-token";
const STATUSES = ["queued", "running", "succeeded", "failed", "cancelled"];
const DIGITS = { normalized_score: 1, mean_return: 1, collision_rate: 3, off_road_rate: 3, success_rate: 3 };
const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"];
const REFRESH_MS = 3000;
const PAGE_REPS = 2000;  // bootstrap resamples on the page, so that it answers fast under big sweeps (the CLI and API default to 10,000)

// -- small DOM helpers ---------------------------------------------------------------------

function el(tag, attrs, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k === "class") node.className = v;
    else if (k === "text") node.textContent = v;
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v === true ? "" : String(v));
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined) continue;
    node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return node;
}

function clear(node) { while (node.firstChild) node.removeChild(node.firstChild); return node; }
// replace node's children; null and undefined are skipped (Element.append would write "null")
function put(node, ...children) { clear(node).append(...children.flat().filter((c) => c !== null && c !== undefined)); return node; }
function label(v) { return v === null || v === undefined ? "-" : String(v); }
function fmt(x, d) { return x === null || x === undefined ? "-" : Number(x).toFixed(d); }
function when(iso) { return iso ? iso.slice(0, 19).replace("T", " ") : "-"; }
function link(href, text) { return el("a", { href }, text); }

// Plotly renders a subset of HTML (<a href>, <b>, <br>, ...) in trace names, hover text and
// titles, and fills %{...} in hover templates, so every string from the store or the user goes
// into a chart as entities: plotly decodes them and shows the characters, never markup.
// (Plotly decodes &amp; &lt; &gt; by name and the rest only as numeric references.)
const PLOT_ENTITIES = { "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&#34;", "'": "&#39;", "%": "&#37;" };
function plotText(v) { return String(v).replace(/[&<>"'%]/g, (c) => PLOT_ENTITIES[c]); }

function notice(text, bad) {
  const box = document.getElementById("notice");
  const item = el("div", { class: bad ? "bad" : "" }, text);
  box.append(item);
  setTimeout(() => item.remove(), 6000);
}

// -- the API ---------------------------------------------------------------------------------

function detailText(body, status) {
  const d = body && body.detail;
  if (Array.isArray(d)) return d.map((e) => `${(e.loc || []).join(".")}: ${e.msg}`).join("; ");
  return d ? String(d) : `HTTP ${status}`;
}

async function get(path, params) {
  const url = new URL(API + path, location.origin);
  for (const [k, v] of Object.entries(params || {})) {
    if (Array.isArray(v)) v.forEach((x) => url.searchParams.append(k, x));  // a repeated parameter (where)
    else if (v !== null && v !== undefined && v !== "") url.searchParams.set(k, v);
  }
  const resp = await fetch(url, { headers: { Accept: "application/json" }, credentials: "omit" });
  const body = await resp.json().catch(() => null);
  if (!resp.ok) throw new Error(detailText(body, resp.status));
  return body;
}

function token() { return sessionStorage.getItem(TOKEN_KEY) || ""; }

async function post(path) {
  const headers = { Accept: "application/json" };
  if (token()) headers.Authorization = "Bearer " + token();
  const resp = await fetch(API + path, { method: "POST", headers, credentials: "omit", mode: "same-origin" });
  const body = await resp.json().catch(() => null);
  if (resp.status === 401) throw new Error("this service needs its token for that: type it into the token field");
  if (!resp.ok) throw new Error(detailText(body, resp.status));
  return body;
}

function writeButton(text, question, path, done, cls) {
  const button = el("button", { class: cls || "danger", type: "button" }, text);
  button.addEventListener("click", async () => {
    if (question && !window.confirm(question)) return;
    button.disabled = true;
    try { notice(done(await post(path))); } catch (err) { notice(err.message, true); } finally { button.disabled = false; }
    refreshNow();
  });
  return button;
}

function setupToken() {
  const input = document.getElementById("token");
  const state = document.getElementById("token-state");
  const show = () => { state.textContent = token() ? "token set" : "read-only"; };
  document.getElementById("token-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    if (input.value) sessionStorage.setItem(TOKEN_KEY, input.value); else sessionStorage.removeItem(TOKEN_KEY);
    input.value = "";
    show();
  });
  show();
}

// -- live refresh ----------------------------------------------------------------------------

let refresher = null;
function refreshNow() { if (refresher) refresher(); }
function every(fn) {
  refresher = fn;
  const tick = async () => {
    try { await fn(); } catch (err) { /* shown by the page's own handler */ }
    setTimeout(tick, REFRESH_MS);
  };
  setTimeout(tick, REFRESH_MS);
}

// -- pieces ----------------------------------------------------------------------------------

function progressBar(counts, total) {
  const bar = el("div", { class: "bar", title: STATUSES.map((s) => `${s} ${counts[s]}`).join(", ") });
  for (const s of STATUSES) if (counts[s]) bar.append(el("span", { class: "s-" + s, style: `width:${(100 * counts[s]) / Math.max(total, 1)}%` }));
  return bar;
}

function countCells(counts) { return STATUSES.map((s) => el("td", { class: "num", "data-status": s }, counts[s])); }

// a running stage's progress (the API's ProgressOut), as `higoc runs show` prints it
function durationText(sec) {
  if (sec < 90) return `${sec.toFixed(0)} s`;
  if (sec < 90 * 60) return `${(sec / 60).toFixed(0)} min`;
  return `${(sec / 3600).toFixed(1)} h`;
}

function progressText(p) {
  let text = `${p.stage}${p.loop > 1 ? ` loop ${p.loop}` : ""} ${p.step}/${p.steps} steps (${(100 * p.fraction).toFixed(0)} %)`;
  if (p.steps_per_s !== null) text += `, ${p.steps_per_s.toPrecision(3)} steps/s`;
  if (p.eta_s !== null) text += `, about ${durationText(p.eta_s)} left`;
  if (p.resumed_at !== null) text += ` (resumed at step ${p.resumed_at[1]})`;
  return text;
}

// the same, short, for a table cell (the whole line in its title)
function progressShort(p) {
  return `${p.stage} ${p.step}/${p.steps}` + (p.eta_s !== null ? ` · ${durationText(p.eta_s)} left` : "");
}

function stepBar(p) {
  return el("div", { class: "bar step-bar", title: progressText(p) },
    el("span", { class: "s-running", style: `width:${(100 * p.fraction).toFixed(1)}%` }));
}

// how each evaluation episode ended (ResultOut.outcomes), one small cell each
const OUTCOMES = { crash: "crash", off_road: "off-road", success: "success", time_up: "time up" };

function episodeStrip(res) {
  const counts = {};
  for (const o of res.outcomes) counts[o] = (counts[o] || 0) + 1;
  const strip = el("div", { class: "episodes", id: "run-episodes" }, res.outcomes.map((o, k) => el("span", {
    class: "ep ep-" + o, "data-outcome": o,
    title: `episode ${k}: ${OUTCOMES[o]}` + (res.returns[k] !== undefined ? `, return ${fmt(res.returns[k], 2)}` : ""),
  })));
  const key = el("p", { class: "muted episode-key", id: "run-episode-key" }, Object.keys(OUTCOMES).flatMap((o) => [
    el("span", { class: "ep ep-" + o }), ` ${OUTCOMES[o]} ${counts[o] || 0}  `]));
  return [strip, key];
}

function statusSpan(status) { return el("span", { class: "status " + status }, status); }

function finished(counts) { return counts.queued === 0 && counts.running === 0; }

function fieldInput(id, value, list) {
  return el("input", { id, value, list: list || "fields", size: 22, spellcheck: "false" });
}

function fieldList() {
  return el("datalist", { id: "fields" }, DATA.fields.map((f) => el("option", { value: f })));
}

function metricSelect(id, value) {
  return el("select", { id }, DATA.metrics.map((m) => el("option", { value: m, selected: m === value }, m)));
}

function control(text, input) { return el("label", {}, text, input); }

function bandTraces(groups, yTitle) {
  const traces = [];
  groups.forEach((g, i) => {
    const color = COLORS[i % COLORS.length];
    const hi = [], lo = [], xs = [];
    g.steps.forEach((s, j) => { if (g.std[j] !== null) { xs.push(s); hi.push(g.mean[j] + g.std[j]); lo.push(g.mean[j] - g.std[j]); } });
    if (xs.length) {
      traces.push({
        x: xs.concat(xs.slice().reverse()), y: hi.concat(lo.reverse()), fill: "toself", fillcolor: color + "33",
        line: { width: 0 }, hoverinfo: "skip", showlegend: false, legendgroup: g.label, type: "scatter", mode: "lines",
      });
    }
    traces.push({
      x: g.steps, y: g.mean, name: `${plotText(g.label)} (n=${g.seeds})`, legendgroup: g.label, type: "scatter",
      mode: g.steps.length < 30 ? "lines+markers" : "lines", line: { color, width: 2 }, marker: { size: 5 },
      customdata: g.n,
      hovertemplate: `${plotText(g.label)}<br>step %{x}<br>${plotText(yTitle)} %{y:.4g}<br>seeds %{customdata}<extra></extra>`,
    });
  });
  return traces;
}

// yTitle and title are plain text (escaped here); the traces' names and hover templates are
// already plotly markup, their strings from the store passed through plotText
function draw(div, traces, yTitle, title) {
  const layout = {
    title: { text: plotText(title), font: { size: 14 } }, margin: { l: 60, r: 20, t: 40, b: 45 },
    xaxis: { title: { text: "gradient steps" }, zeroline: false }, yaxis: { title: { text: plotText(yTitle) }, zeroline: false },
    legend: { x: 1.02, y: 1, xanchor: "left" }, hovermode: "closest",  // right of the plot: clear of the x-axis title
  };
  if (!window.Plotly) { clear(div).append(el("p", { class: "error-text" }, "plotly.js did not load")); return; }
  window.Plotly.react(div, traces, layout, { displaylogo: false, responsive: true }).then(() => {
    div.dataset.drawn = String(traces.length);
  });
}

// -- pages -----------------------------------------------------------------------------------

async function sweepsPage(main) {
  const body = el("tbody", { id: "sweeps" });
  const head = el("tr", {}, ["id", "name", "created (UTC)", "runs", "progress", ...STATUSES].map((h) => el("th", {}, h)));
  clear(main).append(el("h1", {}, "sweeps"), el("table", { id: "sweep-list" }, el("thead", {}, head), body),
                     el("p", { class: "muted", id: "sweep-total" }));
  async function load() {
    const first = await get("/sweeps", { limit: 1 });
    const page = await get("/sweeps", { limit: 1000, offset: Math.max(first.total - 1000, 0) });
    clear(body);
    for (const sw of page.items.slice().reverse()) {
      body.append(el("tr", { "data-sweep": sw.id },
        el("td", { class: "num" }, link(`/ui/sweeps/${sw.id}`, sw.id)), el("td", {}, link(`/ui/sweeps/${sw.id}`, sw.name)),
        el("td", {}, when(sw.created_at)), el("td", { class: "num" }, sw.runs), el("td", {}, progressBar(sw.counts, sw.runs)),
        countCells(sw.counts)));
    }
    document.getElementById("sweep-total").textContent =
      page.total > 1000 ? `newest 1000 of ${page.total} sweeps` : `${page.total} sweeps`;
    return page.items.some((sw) => !finished(sw.counts));
  }
  await load();
  every(load);
}

async function sweepPage(main, id) {
  const info = await get(`/sweeps/${id}`);
  const header = el("div", { id: "sweep-head" });
  const tableBox = el("div", { id: "table-box" });
  const tableNote = el("p", { class: "muted", id: "table-note" });
  const textLinks = el("span", { id: "table-links" });
  const rows = fieldInput("rows", "quality,horizon");
  const cols = fieldInput("cols", "label");
  const metric = metricSelect("metric", "normalized_score");
  const interval = el("select", { id: "interval" }, el("option", { value: "std" }, "± std"), el("option", { value: "ci" }, "95 % bootstrap interval"));
  const groupBy = fieldInput("group-by", "label");
  // field=value filters, comma-separated (label=HiGoC, policy.steps=2000): the API's where, on every view below
  const where = el("input", { id: "where", value: "", size: 40, spellcheck: "false", placeholder: "label=HiGoC, quality=medium" });
  const whereNote = el("span", { class: "muted", id: "where-note" });
  const filters = () => where.value.split(",").map((x) => x.trim()).filter((x) => x);
  const pool = el("input", { type: "checkbox", id: "cmp-pool" });
  const chartA = el("div", { class: "chart", id: "chart-score" });
  const chartB = el("div", { class: "chart", id: "chart-loss" });
  const curveA = el("select", { id: "curve-score" });
  const curveB = el("select", { id: "curve-loss" });
  const curvesNote = el("p", { class: "muted", id: "curves-note" });
  const cmpField = fieldInput("cmp-field", "label");
  const cmpA = el("select", { id: "cmp-a" });
  const cmpB = el("select", { id: "cmp-b" });
  const cmpMetric = metricSelect("cmp-metric", "normalized_score");
  const cmpOut = el("div", { id: "comparison" });
  const iqmBox = el("div", { id: "iqm" });
  const runsBox = el("div", { id: "runs" });

  const showTable = el("button", { type: "button", id: "show-table" }, "show");
  const showCurves = el("button", { type: "button", id: "show-curves" }, "show");
  const compareBtn = el("button", { type: "button", id: "compare" }, "compare");

  clear(main).append(
    fieldList(), header,
    el("div", { class: "controls" }, control("runs with", where), whereNote),
    el("h2", {}, "ablation table"),
    el("div", { class: "controls" }, control("rows", rows), control("columns", cols), control("metric", metric),
       control("spread", interval), showTable, textLinks),
    tableBox, tableNote,
    el("h2", {}, "learning curves"),
    el("div", { class: "controls" }, control("group by", groupBy), control("left chart", curveA), control("right chart", curveB), showCurves),
    el("div", { class: "charts" }, chartA, chartB), curvesNote,
    el("h2", {}, "compare two values"),
    el("div", { class: "controls" }, control("field", cmpField), control("a", cmpA), control("b", cmpB),
       control("metric", cmpMetric), control("pool labels", pool), compareBtn),
    el("div", { class: "grid2" }, cmpOut, iqmBox),
    el("h2", {}, "runs"), runsBox,
  );

  function renderHeader(sw) {
    clear(header).append(
      el("h1", {}, `sweep ${sw.id} · `, el("span", { id: "sweep-name" }, sw.name)),
      el("p", { class: "muted" }, `created ${when(sw.created_at)} UTC · ${sw.runs} runs`),
      el("table", { id: "counts" }, el("thead", {}, el("tr", {}, el("th", {}, "progress"), STATUSES.map((s) => el("th", {}, s)))),
         el("tbody", {}, el("tr", {}, el("td", {}, progressBar(sw.counts, sw.runs)), countCells(sw.counts)))),
      el("div", { class: "controls" },
        // a finished sweep has nothing left to cancel: the button only while runs are queued or running
        finished(sw.counts) ? null : writeButton("cancel sweep", `Cancel the unfinished runs of sweep ${sw.id}?`, `/sweeps/${sw.id}/cancel`,
          (r) => `${r.cancelled.length} queued runs cancelled, ${r.flagged.length} running runs flagged`),
        writeButton("retry failed and cancelled", null, `/sweeps/${sw.id}/retry`, (r) => `${r.requeued.length} runs queued again`, "plain")),
    );
  }

  function cellText(cell, iv, d) {
    if (iv === "ci" && cell.low !== undefined && cell.low !== null) return `${fmt(cell.mean, d)} [${fmt(cell.low, d)}, ${fmt(cell.high, d)}] (n=${cell.n})`;
    if (cell.std === null || iv === "ci") return `${fmt(cell.mean, d)} (n=${cell.n})`;
    return `${fmt(cell.mean, d)} ± ${fmt(cell.std, d)} (n=${cell.n})`;
  }

  async function loadTable() {
    const params = { rows: rows.value, cols: cols.value, metric: metric.value, interval: interval.value, where: filters() };
    let t;
    try { t = await get(`/sweeps/${id}/table`, params); } catch (err) {
      clear(tableBox).append(el("p", { class: "error-text", id: "table-error" }, err.message));
      return;
    }
    const d = DIGITS[t.metric] ?? 2;
    const head = el("tr", {}, t.rows.map((f) => el("th", {}, f)), t.col_values.map((c) => el("th", { class: "num" }, c.map(label).join(", "))));
    const body = el("tbody", {});
    t.row_values.forEach((r, i) => {
      const tr = el("tr", {}, r.map((v) => el("th", { scope: "row" }, label(v))));
      t.col_values.forEach((_, j) => {
        const cell = t.cells[i][j];
        if (cell === null) { tr.append(el("td", { class: "missing", "data-missing": "1", title: "no result" }, "-")); return; }
        const ci = t.intervals ? t.intervals[i][j] : null;
        const c = { ...cell, low: ci ? ci[0] : null, high: ci ? ci[1] : null };
        tr.append(el("td", { class: "num", "data-mean": cell.mean, "data-std": cell.std ?? "", "data-n": cell.n,
                             "data-low": c.low ?? "", "data-high": c.high ?? "" }, cellText(c, t.interval, d)));
      });
      body.append(tr);
    });
    clear(tableBox).append(el("table", { id: "ablation", "data-metric": t.metric }, el("thead", {}, head), body));
    tableNote.textContent = t.interval === "ci"
      ? `${t.metric}: mean [95 % percentile bootstrap interval over seeds] (n seeds); "-": no result`
      : `${t.metric}: mean ± sample std (ddof=1) over seeds (n); std missing when n = 1; "-": no result`;
    const q = new URLSearchParams();
    for (const [k, v] of Object.entries(params)) (Array.isArray(v) ? v : [v]).forEach((x) => q.append(k, x));
    clear(textLinks).append("as ", ...["csv", "markdown", "latex"].flatMap((f, k) => {
      q.set("format", f);
      return [k ? " · " : "", link(`${API}/sweeps/${id}/table?${q}`, f)];
    }));
  }

  // a newer load (another filter, another metric) wins: an older answer arriving late is dropped
  let curvesLoad = 0;
  async function loadCurves() {
    const mine = ++curvesLoad;
    const group = groupBy.value;
    let a;
    try { a = await get(`/sweeps/${id}/curves`, { group_by: group, metric: curveA.value || null, where: filters() }); } catch (err) {
      if (mine !== curvesLoad) return;
      curvesNote.textContent = err.message; curvesNote.className = "error-text"; return;
    }
    if (mine !== curvesLoad) return;
    curvesNote.className = "muted";
    if (!a.names.length) { curvesNote.textContent = "no run of this sweep has logged a learning curve yet"; return; }
    const fill = (sel, value) => {
      const keep = sel.value || value;
      clear(sel).append(...a.names.map((n) => el("option", { value: n, selected: n === keep }, n)));
    };
    const loss = a.names.find((n) => n.includes("loss")) || a.names[a.names.length - 1];
    fill(curveA, a.metric);
    fill(curveB, loss);
    const b = await get(`/sweeps/${id}/curves`, { group_by: group, metric: curveB.value, where: filters() });
    if (mine !== curvesLoad) return;
    draw(chartA, bandTraces(a.groups, a.metric), a.metric, `${a.metric} by ${a.group_by.join(", ")}`);
    draw(chartB, bandTraces(b.groups, b.metric), b.metric, `${b.metric} by ${b.group_by.join(", ")}`);
    curvesNote.textContent = "lines: mean over seeds at each gradient step; bands: ± one sample std (where two or more seeds logged the step); n: seeds"
      + [a.note, b.note].filter((x) => x).map((x) => "; " + x).slice(0, 1).join("");
  }

  let valuesOf = null;
  async function loadValues() {
    let page;
    try { page = await get(`/sweeps/${id}/iqm`, { field: cmpField.value, metric: cmpMetric.value, reps: PAGE_REPS, where: filters() }); } catch (err) {
      clear(iqmBox).append(el("p", { class: "error-text" }, err.message)); return;
    }
    const values = page.items.map((x) => x.value);
    const same = valuesOf === page.field;  // the same field again (a refresh): keep the user's picks
    valuesOf = page.field;
    const keepA = same && values.includes(cmpA.value) ? cmpA.value : null;
    const keepB = same && values.includes(cmpB.value) ? cmpB.value : null;
    clear(cmpA).append(...values.map((v, k) => el("option", { value: v, selected: keepA ? v === keepA : k === 0 }, v)));
    clear(cmpB).append(...values.map((v, k) => el("option", { value: v, selected: keepB ? v === keepB : k === Math.min(1, values.length - 1) }, v)));
    const d = DIGITS[page.metric] ?? 2;
    clear(iqmBox).append(el("table", { id: "iqm-table" },
      el("thead", {}, el("tr", {}, [page.field, "IQM", "95 % stratified bootstrap", "mean", "runs", "cells"].map((h) => el("th", {}, h)))),
      el("tbody", {}, page.items.map((x) => el("tr", {}, el("td", {}, x.value), el("td", { class: "num" }, fmt(x.iqm, d)),
        el("td", { class: "num" }, x.low === null ? "-" : `[${fmt(x.low, d)}, ${fmt(x.high, d)}]`), el("td", { class: "num" }, fmt(x.mean, d)),
        el("td", { class: "num" }, x.runs), el("td", { class: "num" }, x.strata))))),
      el("p", { class: "muted" }, "IQM: mean of the middle 50 % of the runs' scores (Agarwal et al. 2021); runs resampled within their cell"));
  }

  async function runCompare() {
    clear(cmpOut);
    if (!cmpA.value || !cmpB.value) { cmpOut.append(el("p", { class: "muted" }, "pick two values with results")); return; }
    if (cmpA.value === cmpB.value) {  // one value only (a sweep of one label), or the same one picked twice
      const n = cmpA.options.length;
      cmpOut.append(el("p", { class: "muted", id: "compare-none" }, n < 2
        ? `${cmpField.value} has one value with results in this sweep (${cmpA.value}): pick a field with two to compare`
        : "pick two different values to compare"));
      return;
    }
    let r;
    try {
      r = await get(`/sweeps/${id}/compare`, { field: cmpField.value, a: cmpA.value, b: cmpB.value, metric: cmpMetric.value,
                                               reps: PAGE_REPS, where: filters(), pool: pool.checked ? "true" : null });
    } catch (err) { cmpOut.append(el("p", { class: "error-text", id: "compare-error" }, err.message)); return; }
    const x = r.difference, d = DIGITS[r.metric] ?? 2;
    const sign = (v) => (v >= 0 ? "+" : "") + fmt(v, d);
    cmpOut.append(el("table", { class: "kv", id: "compare-table" }, el("tbody", {},
      el("tr", {}, el("td", {}, `${r.a.value} − ${r.b.value}`), el("td", { class: "num", id: "cmp-mean" }, sign(x.mean))),
      el("tr", {}, el("td", {}, "95 % bootstrap interval"), el("td", { class: "num", id: "cmp-interval" }, `[${sign(x.low)}, ${sign(x.high)}] (n = ${x.seeds})`)),
      el("tr", {}, el("td", {}, "P(improvement)"), el("td", { class: "num", id: "cmp-prob" }, fmt(x.prob_improvement, 2))),
      el("tr", {}, el("td", {}, "seeds paired"), el("td", { class: "num", id: "cmp-seeds" }, x.seeds)),
      el("tr", {}, el("td", {}, "cells paired"), el("td", { id: "cmp-cells" }, `${x.cells} (${x.labels.join(", ")})`)),
      x.differs_with.length ? el("tr", {}, el("td", {}, `changes with ${r.field} too`), el("td", {}, x.differs_with.join(", "))) : null,
      el("tr", {}, el("td", {}, "per seed"), el("td", {}, x.per_seed.map((p) => `${p.seed}: ${sign(p.difference)}`).join(", "))),
      el("tr", {}, el("td", {}, "verdict"), el("td", { class: "verdict", id: "cmp-verdict" }, x.verdict)))),
      el("p", { class: "muted" }, `${r.metric}, paired by seed within cells otherwise equal; the interval resamples seeds; P(improvement): share of seeds where ${r.a.value} beats ${r.b.value}; a verdict needs ${x.min_seeds} paired seeds`));
  }

  // the runs table: sortable by a click on a header (again: the other way), filtered by the
  // text above it (words match anywhere in a row; field=value matches that column exactly)
  const RUN_COLUMNS = [
    { key: "id", head: "run", num: true, cell: (r) => link(`/ui/runs/${r.id}`, r.id) },
    { key: "status", head: "status", cell: (r) => statusSpan(r.status) },
    { key: "progress", head: "progress", value: (r) => (r.progress ? r.progress.fraction : null),
      cell: (r) => (r.progress ? el("span", { title: progressText(r.progress) }, stepBar(r.progress), el("span", { class: "muted" }, progressShort(r.progress))) : "") },
    { key: "attempts", head: "attempts", num: true, cell: (r) => `${r.attempts}/${r.max_attempts}` },
    { key: "task", head: "task" }, { key: "quality", head: "quality" }, { key: "algo", head: "algo" },
    { key: "label", head: "label" },
    { key: "horizon", head: "H", num: true }, { key: "goal_period", head: "N", num: true }, { key: "seed", head: "seed", num: true },
    { key: "normalized_score", head: "NS", num: true, digits: 1 },
    { key: "collision_rate", head: "collision", num: true, digits: 2, title: "share of episodes with a crash, leaving the road included" },
    { key: "off_road_rate", head: "off-road", num: true, digits: 2, title: "share of episodes that left the road (a part of the collisions)" },
    { key: "success_rate", head: "success", num: true, digits: 2 },
    { key: "cause", head: "error", cls: "error-text", cell: (r) => (r.cause ? r.cause.slice(0, 160) : "") },
  ];
  const runFilter = el("input", { id: "run-filter", size: 36, spellcheck: "false", placeholder: "filter: HiGoC, label=CQL, status=failed" });
  const runsTableBox = el("div", {});
  const runsNote = el("p", { class: "muted" });
  const runsNav = el("div", { class: "controls" });
  runsBox.append(el("div", { class: "controls" }, control("filter runs", runFilter)), runsTableBox, runsNote, runsNav);
  let runsOffset = 0, runItems = [], runsTotal = 0, runSort = { key: "id", dir: 1 };
  const colValue = (c, r) => (c.value ? c.value(r) : r[c.key]);
  const colText = (c, r) => {
    const v = colValue(c, r);
    if (c.key === "progress") return r.progress ? progressText(r.progress) : "";
    return c.digits !== undefined ? fmt(v, c.digits) : label(v);
  };
  function runMatches(r) {
    const words = runFilter.value.trim().toLowerCase().split(/\s+/).filter(Boolean);
    return words.every((w) => {
      const eq = w.indexOf("=");
      if (eq > 0) {
        const c = RUN_COLUMNS.find((x) => x.key === w.slice(0, eq) || x.head.toLowerCase() === w.slice(0, eq));
        return c ? colText(c, r).toLowerCase() === w.slice(eq + 1) : false;
      }
      return RUN_COLUMNS.some((c) => colText(c, r).toLowerCase().includes(w));
    });
  }
  function compareRuns(a, b) {
    const c = RUN_COLUMNS.find((x) => x.key === runSort.key);
    const va = colValue(c, a), vb = colValue(c, b);
    if (va === null || va === undefined || va === "") return vb === null || vb === undefined || vb === "" ? a.id - b.id : 1;
    if (vb === null || vb === undefined || vb === "") return -1;  // no value (no result yet): last either way
    const d = typeof va === "number" && typeof vb === "number" ? va - vb : String(va).localeCompare(String(vb));
    return d ? d * runSort.dir : a.id - b.id;
  }
  function renderRuns() {
    const shown = runItems.filter(runMatches).sort(compareRuns);
    const head = el("tr", {}, RUN_COLUMNS.map((c) => el("th", {
      class: "sortable" + (c.num ? " num" : ""), "data-sort": c.key, title: c.title || "sort by " + c.head,
      "aria-sort": runSort.key === c.key ? (runSort.dir > 0 ? "ascending" : "descending") : null,
      onclick: () => { runSort = { key: c.key, dir: runSort.key === c.key ? -runSort.dir : 1 }; renderRuns(); },
    }, c.head, runSort.key === c.key ? (runSort.dir > 0 ? " ▲" : " ▼") : "")));
    const body = el("tbody", {}, shown.map((r) => el("tr", { "data-run": r.id }, RUN_COLUMNS.map((c) => {
      const v = colValue(c, r);
      const content = c.cell ? c.cell(r) : c.digits !== undefined ? fmt(v, c.digits) : label(v);
      return el("td", { class: [c.num ? "num" : "", c.cls || ""].join(" ").trim() || null, "data-col": c.key,
                        "data-value": v === null || v === undefined ? "" : v, "data-cause": c.key === "cause" ? r.cause || "" : null }, content);
    }))));
    put(runsTableBox, el("table", { id: "run-list" }, el("thead", {}, head), body));
    runsNote.textContent = `runs ${runsTotal ? runsOffset + 1 : 0}–${runsOffset + runItems.length} of ${runsTotal}` +
      (shown.length < runItems.length ? `; ${shown.length} match the filter` : "") +
      (runsTotal > runItems.length ? " (sorted and filtered within these)" : "");
  }
  async function loadRuns() {
    const page = await get("/runs", { sweep_id: id, limit: 200, offset: runsOffset });
    runItems = page.items; runsTotal = page.total;
    clear(runsNav);
    if (runsOffset > 0) runsNav.append(el("button", { type: "button", onclick: () => { runsOffset = Math.max(runsOffset - 200, 0); loadRuns(); } }, "previous 200"));
    if (runsOffset + page.items.length < page.total) runsNav.append(el("button", { type: "button", onclick: () => { runsOffset += 200; loadRuns(); } }, "next 200"));
    renderRuns();
    return page.items.some((r) => r.status === "running");
  }
  runFilter.addEventListener("input", renderRuns);

  showTable.addEventListener("click", loadTable);
  for (const input of [rows, cols]) input.addEventListener("keydown", (ev) => { if (ev.key === "Enter") loadTable(); });
  for (const sel of [metric, interval]) sel.addEventListener("change", loadTable);
  showCurves.addEventListener("click", loadCurves);
  groupBy.addEventListener("keydown", (ev) => { if (ev.key === "Enter") loadCurves(); });
  for (const sel of [curveA, curveB]) sel.addEventListener("change", loadCurves);
  cmpField.addEventListener("change", () => { if (cmpField.value.trim() !== valuesOf) loadValues(); });
  cmpMetric.addEventListener("change", loadValues);
  compareBtn.addEventListener("click", runCompare);
  pool.addEventListener("change", runCompare);
  async function applyWhere() {
    whereNote.textContent = filters().length ? `only runs with ${filters().join(" and ")}` : "";
    await Promise.all([loadTable(), loadCurves()]);
    await loadValues().then(runCompare);
  }
  where.addEventListener("keydown", (ev) => { if (ev.key === "Enter") applyWhere(); });
  where.addEventListener("change", applyWhere);

  renderHeader(info);
  let last = JSON.stringify(info.counts);
  // the table and the curves first: the bootstrap behind the comparison is the slowest request
  await Promise.all([loadTable(), loadCurves(), loadRuns()]);
  await loadValues().then(runCompare);
  every(async () => {
    const sw = await get(`/sweeps/${id}`);
    const now = JSON.stringify(sw.counts);
    if (now === last) {
      if (sw.counts.running) await loadRuns();  // the running stages' progress moves on
      return;
    }
    last = now;
    renderHeader(sw);
    await Promise.all([loadTable(), loadCurves(), loadValues(), loadRuns()]);
  });
}

async function runPage(main, id) {
  const box = el("div", {});
  clear(main).append(box);
  const curveSel = [el("select", { id: "run-curve-a" }), el("select", { id: "run-curve-b" })];
  const charts = [el("div", { class: "chart", id: "run-chart-a" }), el("div", { class: "chart", id: "run-chart-b" })];

  function drawCurves(r) {
    const names = Object.keys(r.curve).sort();
    if (!names.length) return;
    const defaults = [names.includes("curve/normalized_score") ? "curve/normalized_score" : names[0],
                      names.find((n) => n.includes("loss")) || names[names.length - 1]];
    curveSel.forEach((sel, k) => {
      const keep = sel.value || defaults[k];
      clear(sel).append(...names.map((n) => el("option", { value: n, selected: n === keep }, n)));
      const pts = r.curve[sel.value];
      draw(charts[k], [{ x: pts.map((p) => p[0]), y: pts.map((p) => p[1]), name: plotText(sel.value), type: "scatter",
                         mode: pts.length < 30 ? "lines+markers" : "lines", line: { color: COLORS[k], width: 2 } }],
           sel.value, sel.value);
    });
  }

  // what the run is, at the top: the fields a reader tells runs apart by
  function identity(r) {
    const cfg = r.config || {}, data = cfg.data || {}, policy = cfg.policy || {};
    const cpu = r.result && r.result.extra && r.result.extra.precision ? r.result.extra.precision.cpu : null;
    const facts = [
      ["algo", r.algo], ["label", r.label], ["task", r.task], ["data", `${label(data.behaviour)} ${r.quality}`],
      ["H", label(r.horizon)], ["N", label(r.goal_period)], ["eta", label(r.goal_noise_prob)], ["seed", r.seed],
      ["precision", label(policy.compute_dtype) + (cpu ? ` on ${cpu}` : "")], ["steps", label(policy.steps)],
      ["preset", r.preset],
    ];
    return el("dl", { class: "facts", id: "run-head" }, facts.map(([k, v]) =>
      el("div", { "data-field": k }, el("dt", {}, k), el("dd", {}, v))));
  }

  async function load() {
    const r = await get(`/runs/${id}`);
    const rows = [
      ["status", statusSpan(r.status)], ["attempts", `${r.attempts} of ${r.max_attempts}`],
      ["cancel requested", r.cancel_requested ? "yes" : "no"],
      ["lease", r.status === "running" && r.lease_owner ? `${r.lease_owner} until ${when(r.lease_expires_at)} UTC` : "-"],
      ["created", when(r.created_at)], ["started", when(r.started_at)], ["finished", when(r.finished_at)],
      ["config hash", r.config_hash], ["cell (group key)", r.group_key],
    ];
    const parts = [
      el("h1", {}, `run ${r.id} · ${r.label}`, r.sweep_id !== null ? el("span", { class: "muted" }, " · sweep ", link(`/ui/sweeps/${r.sweep_id}`, r.sweep_id)) : null),
      identity(r),
      r.progress ? el("div", { class: "progress", id: "run-progress", "data-fraction": r.progress.fraction, "data-stage": r.progress.stage },
        stepBar(r.progress), el("span", {}, progressText(r.progress))) : null,
      r.status === "queued" || r.status === "running"
        ? el("div", { class: "controls" }, writeButton("cancel run", `Cancel run ${r.id}?`, `/runs/${r.id}/cancel`, (x) => `run ${x.id}: ${x.status}`))
        : null,
    ];
    const info = el("table", { class: "kv", id: "run-info" }, el("tbody", {}, rows.map(([k, v]) => el("tr", {}, el("td", {}, k), el("td", {}, v)))));
    const resultBox = el("div", {});
    parts.push(el("div", { class: "run-top" }, info, resultBox));
    if (r.error) parts.push(el("h2", {}, "error"), el("p", { class: "error-text", id: "run-cause" }, r.cause || ""),
      el("pre", { class: "error", id: "run-error" }, r.error));
    let details = null;
    if (r.result) {
      const res = r.result;
      const shown = ["normalized_score", "mean_return", "collision_rate", "off_road_rate", "success_rate", "episodes"];
      const notes = { collision_rate: "a crash, leaving the road included", off_road_rate: "left the road (a part of the collisions)" };
      resultBox.append(el("h2", { class: "top" }, "result"), el("table", { class: "kv", id: "run-result" }, el("tbody", {},
        shown.map((k) => el("tr", {}, el("td", { title: notes[k] || null }, k),
          el("td", { class: "num", [`data-${k}`]: res[k] ?? "" }, k === "episodes" ? res[k] : fmt(res[k], DIGITS[k] ?? 3)))))));
      if (res.outcomes) resultBox.append(el("h2", {}, "episodes"), ...episodeStrip(res));
      // the rest of the result, without the per-episode lists the strip shows
      const PER_EPISODE = ["crashes", "successes", "off_roads", "lengths", "returns"];
      const rest = Object.fromEntries(Object.entries(res.extra || {}).filter(([k]) => !PER_EPISODE.includes(k)));
      if (Object.keys(rest).length) details = el("pre", { id: "run-extra" }, JSON.stringify(rest, null, 1));
    }
    parts.push(el("h2", {}, "resolved config"), el("pre", { id: "run-config" }, JSON.stringify(r.config, null, 2)));
    parts.push(el("h2", {}, "artifacts (stages)"));
    if (r.artifacts.length) {
      parts.push(el("table", { id: "run-artifacts" },
        el("thead", {}, el("tr", {}, ["stage", "key", "built by", "reused"].map((h) => el("th", {}, h)))),
        el("tbody", {}, r.artifacts.map((a) => el("tr", {}, el("td", {}, a.kind), el("td", {}, el("code", {}, a.key)),
          el("td", {}, a.built_by_run_id === null ? "-" : link(`/ui/runs/${a.built_by_run_id}`, `run ${a.built_by_run_id}`)),
          el("td", { "data-reused": a.reused ? "1" : "0" }, a.reused ? "reused" : "built here"))))));
    } else parts.push(el("p", { class: "muted" }, "none recorded yet"));
    // pictures drawn of this run from the CLI (higoc render / plot value-map / plot subgoals);
    // a listing that fails costs the pictures only, never the rest of the page
    let m = null, mediaError = null;
    try { m = await get(`/runs/${id}/media`); } catch (err) { mediaError = err.message || String(err); }
    parts.push(el("h2", {}, "episode and pictures"));
    if (mediaError !== null) {
      parts.push(el("p", { class: "muted", id: "run-media-none" }, `no pictures: the media listing failed (${mediaError})`));
    } else if (m.items.length) {
      parts.push(el("div", { class: "media", id: "run-media" }, m.items.map((x) => el("figure", { "data-name": x.name },
        x.media_type === "video/mp4" ? el("video", { src: x.url, controls: true, loop: true, muted: true })
          : x.media_type === "application/pdf" ? link(x.url, x.name)
          : el("img", { src: x.url, alt: x.name }),
        el("figcaption", {}, x.name)))));
    } else parts.push(el("p", { class: "muted", id: "run-media-none" }, "no pictures drawn yet"));
    if (m) parts.push(el("p", { class: "muted", id: "run-media-how" }, m.how));
    parts.push(el("h2", {}, "learning curves"));
    if (Object.keys(r.curve).length) {
      parts.push(el("div", { class: "controls" }, control("left chart", curveSel[0]), control("right chart", curveSel[1])),
                 el("div", { class: "charts" }, ...charts));
    } else parts.push(el("p", { class: "muted" }, "no learning curve logged"));
    if (details) parts.push(el("h2", {}, "result details"), details);
    put(box, parts);
    drawCurves(r);
    return r.status === "queued" || r.status === "running";
  }
  for (const sel of curveSel) sel.addEventListener("change", async () => drawCurves(await get(`/runs/${id}`)));
  await load();
  every(async () => { const r = await get(`/runs/${id}`); if (r.status === "queued" || r.status === "running") await load(); });
}

async function queuePage(main) {
  const box = el("div", { id: "queue" });
  clear(main).append(el("h1", {}, "queue"), box);
  async function load() {
    const q = await get("/queue");
    const total = STATUSES.reduce((n, s) => n + q.counts[s], 0);
    const age = q.oldest_queued_age_s;
    put(box,
      el("table", { id: "queue-counts" }, el("thead", {}, el("tr", {}, el("th", {}, "all runs"), STATUSES.map((s) => el("th", {}, s)))),
        el("tbody", {}, el("tr", {}, el("td", {}, progressBar(q.counts, total)), countCells(q.counts)))),
      el("p", { id: "oldest" }, age === null ? "nothing queued" : ["oldest queued: ", link(`/ui/runs/${q.oldest_queued_run_id}`, `run ${q.oldest_queued_run_id}`),
        `, waiting ${age < 120 ? age.toFixed(0) + " s" : (age / 60).toFixed(1) + " min"}`]),
      el("h2", {}, `leases held: ${q.leases_held}`),
      q.leases.length ? el("table", { id: "leases" },
        el("thead", {}, el("tr", {}, ["run", "sweep", "owner", "expires (UTC)", "attempt", "cancel requested"].map((h) => el("th", {}, h)))),
        el("tbody", {}, q.leases.map((l) => el("tr", {}, el("td", {}, link(`/ui/runs/${l.run_id}`, l.run_id)),
          el("td", {}, l.sweep_id === null ? "-" : link(`/ui/sweeps/${l.sweep_id}`, l.sweep_id)), el("td", {}, el("code", {}, l.owner || "-")),
          el("td", {}, when(l.expires_at)), el("td", { class: "num" }, l.attempts), el("td", {}, l.cancel_requested ? "yes" : "no")))))
        : el("p", { class: "muted" }, "no run is leased"),
      q.leases_held > q.leases.length ? el("p", { class: "muted" }, `the ${q.leases.length} soonest to expire are listed`) : null);
  }
  await load();
  every(load);
}

async function main() {
  setupToken();
  const root = document.getElementById("main");
  const pages = { sweeps: sweepsPage, sweep: sweepPage, run: runPage, queue: queuePage };
  try {
    await pages[DATA.page](root, DATA.id);
    document.body.dataset.ready = "1";
  } catch (err) {
    clear(root).append(el("p", { class: "error-text", id: "page-error" }, err.message));
    document.body.dataset.ready = "error";
  }
}

main();
