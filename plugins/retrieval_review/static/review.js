// Top-k retrieval review page (docs/review.md). Form (a): a folder of distances_<epoch>.npz with
// data.json, reviewed epoch by epoch; form (b): a top-k the server computed from descriptors.
// URL: ?folder=<data-root folder>[&epoch=N], ?job=<job id>[&set=val|test][&epoch=N] or ?review=<id>.
// The folder box holds a data-root folder or "job:<id>" / "job:<id>/test" (a job's review set).

import { drawMap, fmt, recallChart, trendChart } from "./review_charts.js";
import { caption, isFailure, renderStrip, renderTable, showImage } from "./review_view.js";

const API = "/api/plugins/retrieval_review";
const TABLE_ROWS = 400;
const JOB_POLL_MS = 5000;
const JOB = /^job:([0-9a-f]{32})(?:\/(val|test))?$/;
const $ = (id) => document.getElementById(id);
const state = {
  mode: null, folder: null, epochs: [], epochIndex: 0, K: 25, k: 5, keepTwins: true, failures: false,
  rows: [], anchor: 0, match: 0, metrics: [], review: null, tables: new Map(), query: "", poll: null,
};

/** The API query naming what the folder box holds: a data-root folder, or a job's review set. */
function sourceQuery(text) {
  const job = JOB.exec(text);
  return job ? `job=${job[1]}&set=${job[2] || "val"}` : `folder=${encodeURIComponent(text)}`;
}

/** The folder box's text for a job's review set (what its entry in the folder list holds). */
const jobText = (id, set) => `job:${id}${set && set !== "val" ? `/${set}` : ""}`;

async function getJSON(url, options) {
  const response = await fetch(url, options);
  const body = await response.json();
  if (!response.ok) throw new Error(body.message || response.statusText);
  return body;
}

function status(text, error = false) {
  $("status").textContent = text;
  $("status").className = error ? "error" : "";
}

const fail = (error) => status(error.message, true);

function visibleRows() {
  return state.failures ? state.rows.filter((row) => isFailure(row, state.k)) : state.rows;
}

// -- form (a) ------------------------------------------------------------------------------------
async function openFolder(folder, epoch) {
  status(`Opening ${folder}…`);
  clearTimeout(state.poll);
  const query = sourceQuery(folder);
  const info = await getJSON(`${API}/folder?${query}`);
  Object.assign(state, { mode: "a", folder, query, epochs: info.epochs, K: info.max_k, review: null,
    tables: new Map() });
  const wanted = info.epochs.findIndex((e) => e.epoch === epoch);
  // A folder opens at its first epoch; a job at its newest evaluation (what a user watching it wants).
  state.epochIndex = wanted >= 0 ? wanted : info.job_record ? info.epochs.length - 1 : 0;
  $("folder").value = folder;
  $("epoch").max = String(info.epochs.length - 1);
  $("epoch").value = String(state.epochIndex);
  $("epoch-box").hidden = $("twins-box").hidden = false;
  history.replaceState(null, "", `?${query}`);
  await loadMetrics();
  await showEpoch();
  folderStatus(info);
  if (info.job_record) followJob(folder, info);
}

function folderStatus(info) {
  const job = info.job_record;
  const what = job ? `job ${info.job.slice(0, 8)} (${job.kind}, ${job.status}${job.status === "running" ?
    ` ${Math.round(100 * job.progress)} %: ${job.message}` : ""}), ${info.set}` : info.folder;
  status(`${what}: ${info.epochs.length} epochs, B = ${info.epochs[0].batch_size}` +
    (info.has_data_json ? "" : " (no data.json: no images)"));
}

/** While a job runs, look for new evaluations every JOB_POLL_MS and add them to the slider. */
function followJob(folder, info) {
  if (!["queued", "running"].includes(info.job_record.status)) return;
  state.poll = setTimeout(async () => {
    if (state.mode !== "a" || state.folder !== folder) return;
    try {
      const now = await getJSON(`${API}/folder?${state.query}`);
      if (state.folder !== folder) return;
      if (now.epochs.length !== state.epochs.length) {
        const atLast = state.epochIndex === state.epochs.length - 1;
        state.epochs = now.epochs;
        $("epoch").max = String(now.epochs.length - 1);
        if (atLast) state.epochIndex = now.epochs.length - 1;  // follow the newest evaluation
        $("epoch").value = String(state.epochIndex);
        await loadMetrics();
        await showEpoch();
      }
      folderStatus(now);
      followJob(folder, now);
    } catch (error) { fail(error); }
  }, JOB_POLL_MS);
}

async function loadMetrics() {
  const url = `${API}/metrics?${state.query}&k_max=${state.K}&keep_twins=${state.keepTwins}`;
  state.metrics = (await getJSON(url)).epochs;
}

async function epochTable(epoch) {
  const key = `${epoch}|${state.keepTwins}`;
  if (!state.tables.has(key)) {
    const url = `${API}/table?${state.query}&epoch=${epoch}&k=${state.K}` +
      `&keep_twins=${state.keepTwins}`;
    state.tables.set(key, getJSON(url));
  }
  return state.tables.get(key);
}

async function showEpoch() {
  const epoch = state.epochs[state.epochIndex].epoch;
  $("epoch-label").textContent = String(epoch);
  const table = await epochTable(epoch);
  if (state.epochs[state.epochIndex].epoch !== epoch) return; // the slider moved on
  state.rows = table.rows;
  render();
}

// -- form (b) ------------------------------------------------------------------------------------
async function openReview(id) {
  status(`Loading review ${id}…`);
  let rows = [], first = null;
  for (let offset = 0; first === null || offset < first.num_queries; offset += 1000) {
    const page = await getJSON(`${API}/reviews/${id}?k=25&offset=${offset}&limit=1000`);
    first = first ?? page;
    rows = rows.concat(page.rows);
  }
  clearTimeout(state.poll);
  Object.assign(state, { mode: "b", review: first, rows, K: Math.min(first.k, 25), folder: null, epochs: [] });
  state.metrics = first.metrics ? [first.metrics] : [];
  $("epoch-box").hidden = $("twins-box").hidden = true;
  $("reviews").value = id;
  history.replaceState(null, "", `?review=${id}`);
  render();
  status(`Review ${id}: ${first.num_queries} queries against ${first.num_database} (${first.metric}, ` +
    `${first.seconds.toFixed(2)} s)` + (first.has_positions ? "" : "; no positions: no recall, no map"));
}

async function refreshReviews() {
  const reviews = await getJSON(`${API}/reviews`);
  const select = $("reviews");
  select.replaceChildren(new Option("(none)", ""));
  for (const r of reviews) select.append(new Option(`${r.id.slice(0, 8)} ${r.query} → ${r.database}`, r.id));
  if (state.review) select.value = state.review.id;
}

async function compute(event) {
  event.preventDefault();
  const form = new FormData(event.target);
  const body = { query: form.get("query"), database: form.get("database"), k: Number(form.get("k")),
    metric: form.get("metric"), threshold_m: Number(form.get("threshold_m")) };
  for (const name of ["trajectory", "database_trajectory"]) if (form.get(name)) body[name] = form.get(name);
  status("Computing the top-k…");
  const summary = await getJSON(`${API}/reviews`, { method: "POST", headers: { "Content-Type": "application/json" },
    body: JSON.stringify(body) });
  await refreshReviews();
  await openReview(summary.id);
}

// -- rendering -----------------------------------------------------------------------------------
function render() {
  $("controls").hidden = $("review").hidden = false;
  state.k = Math.min(state.k, state.K);
  $("k").max = String(state.K);
  $("k").value = String(state.k);
  $("k-label").textContent = String(state.k);
  state.match = Math.min(state.match, state.k - 1);
  const rows = visibleRows();
  if (rows.length && !rows.some((r) => r.anchor === state.anchor)) state.anchor = rows[0].anchor;
  $("shown").textContent = `${rows.length} of ${state.rows.length} anchors` +
    (state.mode === "a" ? (state.keepTwins ? " · twins kept" : " · twins dropped") : "");
  renderTable($("anchors"), around(rows, state.anchor), state.k, state.anchor, state.match, pick);
  renderSelection();
  renderMetrics();
}

/** At most TABLE_ROWS rows around the selected anchor (a form (b) review may have 10,000 queries). */
function around(rows, anchor) {
  if (rows.length <= TABLE_ROWS) return rows;
  const at = Math.max(0, rows.findIndex((r) => r.anchor === anchor));
  const start = Math.max(0, Math.min(rows.length - TABLE_ROWS, at - TABLE_ROWS / 2));
  return rows.slice(start, start + TABLE_ROWS);
}

function renderSelection() {
  const row = state.rows.find((r) => r.anchor === state.anchor);
  if (!row) return;
  const items = row.items.slice(0, state.k);
  const item = items[state.match];
  showImage($("anchor-img"), row.src, 480, row.path);
  caption($("anchor-caption"), `anchor ${row.label !== null ? `slot ${row.anchor}, label ${row.label}` : `#${row.anchor}`}:`, row);
  const matchFig = $("match-img").parentElement;
  matchFig.classList.toggle("tp", Boolean(item?.is_match));
  if (item) {
    showImage($("match-img"), item.src, 480, item.path);
    caption($("match-caption"), `match ${item.rank}${item.is_match ? " (true positive)" : ""}:`, item,
      ` · distance ${item.distance.toFixed(4)}`);
  }
  const key = [state.mode, state.folder, state.epochIndex, state.keepTwins, state.review?.id, row.anchor, state.k].join("|");
  renderStrip($("strip"), items, state.match, (j) => pick(state.anchor, j), key);
  const map = state.review?.map;
  $("map").hidden = !map;
  $("map-note").textContent = map ? "map: database grey, anchor yellow, top-k blue (lines green = within the threshold)"
    : "No positions in this input: no map, nothing in the 3D view (docs/review.md).";
  if (map) drawMap($("map"), map, row, items, state.review.threshold_m);
}

function renderMetrics() {
  const box = $("metrics");
  box.replaceChildren();
  const m = state.mode === "a" ? state.metrics[state.epochIndex] : state.metrics[0];
  if (!m) { box.textContent = "No metrics (no positions for this review)."; return; }
  const k = Math.min(state.k, m.k.length);
  const numbers = document.createElement("div");
  numbers.className = "numbers";
  numbers.id = "metric-numbers";
  numbers.innerHTML = [
    `${state.mode === "a" ? `epoch <b>${m.epoch}</b>` : `${m.num_queries} queries, ${m.threshold_m} m`}`,
    `recall@${k} <b>${fmt(m.recall_at_k[k - 1])}</b> · precision@${k} <b>${fmt(m.precision_at_k[k - 1])}</b>`,
    `ROC AUC <b>${fmt(m.roc_auc)}</b> · AP <b>${fmt(m.average_precision)}</b>` +
      (m.nmi !== undefined ? ` · NMI <b>${fmt(m.nmi)}</b>` : ""),
  ].join("<br>");
  box.append(recallChart(m, k), numbers);
  if (state.mode === "a" && state.metrics.length > 1) box.append(trendChart(state.metrics, state.epochIndex, k));
}

// -- interaction ---------------------------------------------------------------------------------
function pick(anchor, match) {
  state.anchor = anchor;
  if (match !== null) state.match = match;
  render();
}

function stepAnchor(delta) {
  const rows = visibleRows();
  const at = rows.findIndex((r) => r.anchor === state.anchor);
  const next = rows[Math.max(0, Math.min(rows.length - 1, at + delta))];
  if (next) pick(next.anchor, null);
  document.querySelector("#anchors tr.current")?.scrollIntoView({ block: "nearest" });
}

function stepEpoch(delta) {
  if (state.mode !== "a") return;
  const next = Math.max(0, Math.min(state.epochs.length - 1, state.epochIndex + delta));
  if (next === state.epochIndex) return;
  state.epochIndex = next;
  $("epoch").value = String(next);
  showEpoch().catch(fail);
}

const KEYS = {
  ArrowUp: () => stepAnchor(-1), ArrowDown: () => stepAnchor(1),
  ArrowLeft: () => pick(state.anchor, Math.max(0, state.match - 1)),
  ArrowRight: () => pick(state.anchor, Math.min(state.k - 1, state.match + 1)),
  PageUp: () => stepEpoch(-1), PageDown: () => stepEpoch(1), "[": () => stepEpoch(-1), "]": () => stepEpoch(1),
};

document.addEventListener("keydown", (event) => {
  const target = event.target;
  const typing = target instanceof HTMLInputElement && target.type !== "range" && target.type !== "checkbox";
  if (typing || target instanceof HTMLSelectElement || !state.mode || !KEYS[event.key]) return;
  event.preventDefault();
  KEYS[event.key]();
});

$("epoch").addEventListener("input", () => { state.epochIndex = Number($("epoch").value); showEpoch().catch(fail); });
$("k").addEventListener("input", () => { state.k = Number($("k").value); render(); });
$("failures").addEventListener("change", () => { state.failures = $("failures").checked; render(); });
$("twins").addEventListener("change", async () => {
  state.keepTwins = $("twins").checked;
  try { await loadMetrics(); await showEpoch(); } catch (error) { fail(error); }
});
$("folder-form").addEventListener("submit", (event) => {
  event.preventDefault();
  openFolder($("folder").value.trim()).catch(fail);
});
$("descriptor-form").addEventListener("submit", (event) => compute(event).catch(fail));
$("reviews").addEventListener("change", () => { if ($("reviews").value) openReview($("reviews").value).catch(fail); });

async function start() {
  const params = new URLSearchParams(location.search);
  // Data-root folders first, then the jobs' review sets (newest first), labelled by kind and state.
  const found = getJSON(`${API}/discover`).then((d) => {
    const entries = [...d.folders.map((f) => ({ text: f.folder, label: `${f.epoch_files} epochs` })),
      ...d.jobs.map((j) => ({ text: jobText(j.job, j.set), label: j.label }))];
    $("folders").replaceChildren(...entries.map((e) => new Option(e.label, e.text)));
    $("folder").placeholder = entries.length ? entries[0].text : "no distances_*.npz found; type a folder";
    return entries;
  });
  refreshReviews().catch(fail);
  if (params.get("review")) return openReview(params.get("review"));
  const folder = params.get("folder") || (params.get("job") && jobText(params.get("job"), params.get("set"))) ||
    (await found)[0]?.text;
  if (folder) return openFolder(folder, params.has("epoch") ? Number(params.get("epoch")) : undefined);
  status("No review folder found under the data root or in the jobs; type one, or compute a top-k from descriptors.");
}

start().catch(fail);
