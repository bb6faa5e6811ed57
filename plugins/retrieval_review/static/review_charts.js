// Small drawings of the review page: recall@k / precision@k chart, per-epoch trend (SVG), and the
// 2D map of positions (canvas). Plain ES module, no dependencies.

const SVG = "http://www.w3.org/2000/svg";

function el(name, attrs = {}, text = "") {
  const node = document.createElementNS(SVG, name);
  for (const [key, value] of Object.entries(attrs)) node.setAttribute(key, String(value));
  if (text) node.textContent = text;
  return node;
}

function polyline(points, colour, dashed = false) {
  return el("polyline", { points: points.map(([x, y]) => `${x.toFixed(1)},${y.toFixed(1)}`).join(" "),
    fill: "none", stroke: colour, "stroke-width": 2, ...(dashed ? { "stroke-dasharray": "5 3" } : {}) });
}

function frame(width, height, pad) {
  const svg = el("svg", { width, height, viewBox: `0 0 ${width} ${height}` });
  svg.append(el("line", { x1: pad, y1: height - pad, x2: width - 6, y2: height - pad, stroke: "#666" }),
    el("line", { x1: pad, y1: 6, x2: pad, y2: height - pad, stroke: "#666" }),
    el("text", { x: 2, y: 12, fill: "#999", "font-size": 10 }, "1"),
    el("text", { x: 2, y: height - pad, fill: "#999", "font-size": 10 }, "0"));
  return svg;
}

/** recall@k (solid) and precision@k (dashed) for k = 1…K, with the current k marked. */
export function recallChart(metrics, k, width = 300, height = 150) {
  const pad = 18, n = metrics.k.length;
  const x = (i) => pad + (i / Math.max(n - 1, 1)) * (width - pad - 8);
  const y = (v) => height - pad - (v ?? 0) * (height - pad - 8);
  const svg = frame(width, height, pad);
  svg.setAttribute("id", "recall-chart");
  svg.append(polyline(metrics.recall_at_k.map((v, i) => [x(i), y(v)]), "#4caf50"),
    polyline(metrics.precision_at_k.map((v, i) => [x(i), y(v)]), "#e0a030", true),
    el("line", { x1: x(k - 1), y1: 6, x2: x(k - 1), y2: height - pad, stroke: "#888", "stroke-dasharray": "2 2" }),
    el("text", { x: width - 110, y: height - pad - 6, fill: "#4caf50", "font-size": 11 }, "recall@k"),
    el("text", { x: width - 110, y: height - pad - 20, fill: "#e0a030", "font-size": 11 }, "precision@k"),
    el("text", { x: x(k - 1) + 3, y: height - 4, fill: "#bbb", "font-size": 10 }, `k=${k}`));
  return svg;
}

/** recall@1 (and recall@k) over the epochs, the current epoch marked. */
export function trendChart(all, current, k, width = 300, height = 90) {
  const pad = 18, n = all.length;
  const x = (i) => pad + (i / Math.max(n - 1, 1)) * (width - pad - 8);
  const y = (v) => height - pad - (v ?? 0) * (height - pad - 8);
  const svg = frame(width, height, pad);
  svg.setAttribute("id", "trend-chart");
  const r1 = all.map((m, i) => [x(i), y(m.recall_at_k[0])]);
  const rk = all.map((m, i) => [x(i), y(m.recall_at_k[Math.min(k, m.k.length) - 1])]);
  svg.append(polyline(rk, "#2e7d32", true), polyline(r1, "#4caf50"));
  all.forEach((m, i) => {
    const mark = el("circle", { cx: x(i), cy: y(m.recall_at_k[0]), r: i === current ? 5 : 2.5,
      fill: i === current ? "#fff" : "#4caf50" });
    mark.append(el("title", {}, `epoch ${m.epoch}: recall@1 ${fmt(m.recall_at_k[0])}`));
    svg.append(mark);
  });
  svg.append(el("text", { x: pad + 4, y: 14, fill: "#bbb", "font-size": 10 },
    `recall@1 (solid), recall@${k} (dashed) over ${n} epochs`));
  return svg;
}

export function fmt(v, digits = 3) {
  return v === null || v === undefined || Number.isNaN(v) ? "—" : Number(v).toFixed(digits);
}

/**
 * Draw the positions: database points grey, queries dim, the anchor yellow and its top-k blue
 * (a true positive ringed yellow). ``map`` is {database_xy, query_xy}; positions are [x, y, (z)] m.
 */
export function drawMap(canvas, map, anchor, items, threshold) {
  const ctx = canvas.getContext("2d");
  const { width, height } = canvas;
  ctx.clearRect(0, 0, width, height);
  const all = [...map.database_xy, ...map.query_xy];
  if (!all.length) return;
  let [x0, y0, x1, y1] = [Infinity, Infinity, -Infinity, -Infinity];
  for (const [x, y] of all) { x0 = Math.min(x0, x); y0 = Math.min(y0, y); x1 = Math.max(x1, x); y1 = Math.max(y1, y); }
  const span = Math.max(x1 - x0, y1 - y0, 1e-6), pad = 10;
  const s = Math.min(width - 2 * pad, height - 2 * pad) / span;
  const cx = (width - (x1 - x0) * s) / 2, cy = (height - (y1 - y0) * s) / 2; // centred
  const px = ([x, y]) => [cx + (x - x0) * s, height - cy - (y - y0) * s];
  const dot = (p, r, colour) => { const [u, v] = px(p); ctx.fillStyle = colour; ctx.fillRect(u - r, v - r, 2 * r, 2 * r); };
  map.database_xy.forEach((p) => dot(p, 1, "#666"));
  map.query_xy.forEach((p) => dot(p, 1, "#3a4a5a"));
  if (!anchor || !anchor.position) return;
  const [ax, ay] = px(anchor.position);
  ctx.strokeStyle = "rgba(255, 204, 0, 0.5)";
  ctx.beginPath(); ctx.arc(ax, ay, threshold * s, 0, 2 * Math.PI); ctx.stroke();
  for (const item of items) {
    if (!item.position) continue;
    const [u, v] = px(item.position);
    ctx.strokeStyle = item.is_match ? "rgba(76, 175, 80, 0.8)" : "rgba(230, 50, 50, 0.8)";
    ctx.beginPath(); ctx.moveTo(ax, ay); ctx.lineTo(u, v); ctx.stroke();
    dot(item.position, 3, "rgb(51, 153, 255)");
  }
  dot(anchor.position, 4, "rgb(255, 204, 0)");
}
