// DOM of the review page: the anchors table, the anchor / match images and the top-k strip.
// Images come from GET /api/images/<data-root path>; a missing file answers a placeholder JPEG with
// the header X-Odoviz-Placeholder: 1, which is mirrored on the <img> as data-placeholder="1".

export function encodePath(path) {
  return path.split("/").map(encodeURIComponent).join("/");
}

/** Text of an item or anchor in the table: its location label (form a) or "#row" (form b). */
export function itemText(item) {
  return item.label !== null && item.label !== undefined ? String(item.label) : `#${item.index ?? item.anchor}`;
}

export function isFailure(row, k) {
  return !row.items.slice(0, k).some((item) => item.is_match === true);
}

/**
 * Fill the table: one row per anchor (visible rows only), its first k labels; ground truth yellow
 * (class gt), the selected match of the selected anchor blue (class sel).
 */
export function renderTable(table, rows, k, selected, match, onPick) {
  const head = table.tHead, body = table.tBodies[0];
  head.replaceChildren();
  const hr = head.insertRow();
  for (const text of ["anchor", ...Array.from({ length: k }, (_, i) => `${i + 1}`)]) {
    const th = document.createElement("th");
    th.textContent = text;
    hr.append(th);
  }
  body.replaceChildren();
  for (const row of rows) {
    const tr = body.insertRow();
    tr.dataset.anchor = String(row.anchor);
    if (row.anchor === selected) tr.className = "current";
    const first = tr.insertCell();
    first.textContent = row.label !== null ? `${row.anchor} · ${row.label}` : `#${row.anchor}`;
    if (isFailure(row, k) && row.items.some((i) => i.is_match !== null)) first.className = "fail";
    row.items.slice(0, k).forEach((item, j) => {
      const td = tr.insertCell();
      td.textContent = itemText(item);
      td.title = `rank ${item.rank}, distance ${item.distance.toFixed(4)}`;
      const classes = [];
      if (item.is_match) classes.push("gt");
      if (row.anchor === selected && j === match) classes.push("sel");
      td.className = classes.join(" ");
      td.addEventListener("click", (event) => { event.stopPropagation(); onPick(row.anchor, j); });
    });
    tr.addEventListener("click", () => onPick(row.anchor, null));
  }
}

const tokens = new WeakMap();

/**
 * Show the image at data-root path ``src`` in ``img`` (thumbnail of ``maxSize`` px). Sets
 * data-src (what was asked) and data-placeholder ("1" placeholder, "0" real, "none" no path).
 */
export async function showImage(img, src, maxSize, stored) {
  if (img.dataset.src === (src ?? "") && img.dataset.placeholder) return; // already shown
  const token = {};
  tokens.set(img, token);
  img.dataset.src = src ?? "";
  delete img.dataset.placeholder;
  if (!src) {
    img.dataset.placeholder = "none";
    if (img.src.startsWith("blob:")) URL.revokeObjectURL(img.src);
    img.removeAttribute("src");
    img.alt = stored ? `refused path: ${stored}` : "no image path";
    return;
  }
  try {
    const response = await fetch(`/api/images/${encodePath(src)}?max_size=${maxSize}`);
    const blob = await response.blob();
    if (tokens.get(img) !== token) return; // a newer image was asked for meanwhile
    if (img.src.startsWith("blob:")) URL.revokeObjectURL(img.src);
    img.src = URL.createObjectURL(blob);
    img.dataset.placeholder = response.headers.get("X-Odoviz-Placeholder") === "1" ? "1" : "0";
    img.alt = src;
  } catch (error) {
    if (tokens.get(img) === token) img.dataset.placeholder = "error";
  }
}

export function caption(node, what, entry, extra = "") {
  const missing = entry.src ? "" : " (no image path)";
  node.textContent = `${what} ${entry.path ?? ""}${missing}${extra}`;
}

/** The top-k strip: one thumbnail per item, click selects it; ``key`` names its content (the same
 * key only moves the selection, no image is fetched again). */
export function renderStrip(strip, items, match, onPick, key) {
  if (strip.dataset.key === key) {
    [...strip.children].forEach((fig, j) => fig.classList.toggle("sel", j === match));
    strip.children[match]?.scrollIntoView({ block: "nearest", inline: "nearest" });
    return;
  }
  strip.dataset.key = key;
  strip.replaceChildren();
  items.forEach((item, j) => {
    const fig = document.createElement("figure");
    fig.className = [item.is_match ? "gt" : "", j === match ? "sel" : ""].join(" ").trim();
    fig.dataset.rank = String(item.rank);
    const img = document.createElement("img");
    const cap = document.createElement("figcaption");
    cap.textContent = `${item.rank}: ${itemText(item)} · ${item.distance.toFixed(3)}`;
    fig.append(img, cap);
    fig.addEventListener("click", () => onPick(j));
    strip.append(fig);
    showImage(img, item.src, 160, item.path);
  });
  strip.children[match]?.scrollIntoView({ block: "nearest", inline: "nearest" });
}
