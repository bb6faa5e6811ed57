// Minimal data-root browser: lists folders through /api/files, marks the files a parser recognises
// (/api/found) with a "load" button (summary through /api/trajectories) and a 3D-viewer deep link
// (/viewer/?load=<path>), lists the trajectories found under the folder; links the plugins' pages.
// No build step; plain ES module.

const listing = document.querySelector("#listing tbody");
const crumbs = document.querySelector("#crumbs");
const status = document.querySelector("#status");
const summary = document.querySelector("#summary");
const parserSelect = document.querySelector("#parser");
const foundList = document.querySelector("#found");

async function getJSON(url, options) {
  const response = await fetch(url, options);
  const body = await response.json();
  if (!response.ok) throw new Error(body.message || response.statusText);
  return body;
}

function encodePath(path) {
  return path.split("/").map(encodeURIComponent).join("/");
}

function humanSize(bytes) {
  const units = ["B", "KiB", "MiB", "GiB"];
  let i = 0;
  while (bytes >= 1024 && i < units.length - 1) { bytes /= 1024; i++; }
  return `${bytes.toFixed(i ? 1 : 0)} ${units[i]}`;
}

// The viewer's deep link opening ``paths`` (docs/viewer.md): load=<path> per file, in order.
function viewerLink(paths) {
  const query = paths.map((p) => `load=${encodeURIComponent(p).replaceAll("%2F", "/")}`).join("&");
  return `/viewer/?${query}`;
}

function cell(row, text, cls) {
  const td = row.insertCell();
  td.textContent = text;
  if (cls) td.className = cls;
  return td;
}

async function showFolder(path) {
  const [entries, found] = await Promise.all([
    getJSON(`/api/files/${encodePath(path)}`), getJSON(`/api/found/${encodePath(path)}`)]);
  const recognised = new Map(found.trajectories.map((t) => [t.path, t]));
  showFound(found);
  crumbs.textContent = "/" + path;
  listing.replaceChildren();
  if (path) entries.unshift({ name: "..", type: "directory", size: 0, mtime: "" });
  for (const entry of entries) {
    const row = listing.insertRow();
    const child = entry.name === ".." ? path.split("/").slice(0, -1).join("/")
                                      : (path ? `${path}/${entry.name}` : entry.name);
    row.className = entry.type === "directory" ? "dir" : "file";
    const name = cell(row, entry.name + (entry.type === "directory" ? "/" : ""), "name");
    cell(row, entry.type === "directory" ? "" : humanSize(entry.size), "size");
    cell(row, entry.mtime ? entry.mtime.slice(0, 19).replace("T", " ") : "");
    const actions = row.insertCell();
    if (entry.type === "directory") {
      name.addEventListener("click", () => showFolder(child).catch(fail));
    } else {
      const raw = document.createElement("a");
      raw.href = `/files/${encodePath(child)}`;
      raw.textContent = "raw";
      const trajectory = recognised.get(child);
      if (trajectory) {  // only files a parser recognises can be loaded
        row.classList.add("trajectory");
        const load = document.createElement("button");
        load.textContent = "load";
        load.title = `read with ${trajectory.parser}`;
        load.addEventListener("click", () => loadTrajectory(child).catch(fail));
        const view = document.createElement("a");
        view.href = viewerLink([child]);
        view.textContent = "3D";
        view.className = "view";
        actions.append(load, " ", view, " ", raw);
      } else {
        actions.append(raw);
      }
    }
  }
}

// The trajectories under the folder (all levels), each a viewer link; all of them in one link too.
function showFound(found) {
  foundList.replaceChildren();
  const items = found.trajectories;
  const head = document.querySelector("#found-head");
  head.textContent = items.length ? `Trajectories under /${found.folder} (${items.length}${found.truncated ? "+" : ""})`
                                  : `No trajectories found under /${found.folder}`;
  for (const t of items) {
    const li = document.createElement("li");
    const link = document.createElement("a");
    link.href = viewerLink([t.path]);
    link.textContent = t.path;
    li.append(link, ` — ${t.parser}${t.poses === null ? "" : `, ${t.poses} poses`}`);
    foundList.append(li);
  }
  const all = document.querySelector("#found-all");
  all.hidden = items.length < 2;
  all.href = viewerLink(items.slice(0, 16).map((t) => t.path));
}

async function loadTrajectory(path) {
  status.className = "";
  status.textContent = `Loading ${path} …`;
  const request = { path };
  if (parserSelect.value) request.parser = parserSelect.value;
  const result = await getJSON("/api/trajectories", {
    method: "POST", headers: { "content-type": "application/json" }, body: JSON.stringify(request),
  });
  status.textContent = `${result.poses} poses (${result.parser}); poses JSON: /api/trajectories/${result.id}/poses`;
  summary.textContent = JSON.stringify(result, null, 2);
}

function fail(error) {
  status.className = "error";
  status.textContent = error.message;
}

// Each plugin that ships a page (registry.add_static(folder, page=...)) gets a link, built-in or
// not: e.g. "retrieval review" -> /plugins/retrieval_review/review.html.
async function linkPluginPages() {
  const pages = document.querySelector("#plugin-pages");
  for (const plugin of await getJSON("/api/plugins")) {
    if (!plugin.page) continue;
    const link = document.createElement("a");
    link.href = plugin.page;
    link.textContent = plugin.name.replaceAll("_", " ");
    pages.append(" · ", link);
  }
}

async function start() {
  for (const parser of await getJSON("/api/parsers")) {
    parserSelect.add(new Option(`${parser.name} (${parser.dataset})`, parser.name));
  }
  linkPluginPages().catch(fail);
  await showFolder("");
}

start().catch(fail);
