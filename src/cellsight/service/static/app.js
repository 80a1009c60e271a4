// cellsight operator page: plain JS, no build step, no external URLs.
// Polls GET v1/results every 2 s and re-renders only when the list changes (newest id or a status); the type library
// is refreshed with it, after each rename/merge, and every few polls (names given from the CLI show up too).
// A bearer token (server started with --token) comes from the URL fragment #token=... (then kept in localStorage and
// dropped from the address bar) and goes on every request; images are then fetched and shown as blob URLs.
"use strict";

(() => {
  const POLL_MS = 2000;
  const TYPES_EVERY = 5; // polls between type-library refreshes when nothing else changed
  const RECENT_LIMIT = 20;
  const CELLS = ["tuberack", "depalletize", "disassembly"];
  const TOKEN_KEY = "cellsight.token";
  const ACTION_MSG_MS = 8000; // how long a rename/merge message outlives successful polls

  // ---- token ---------------------------------------------------------------------------------------------------
  function readToken() {
    const m = /(?:^#|&)token=([^&]*)/.exec(location.hash);
    if (m) {
      const t = decodeURIComponent(m[1]);
      try {
        if (t) localStorage.setItem(TOKEN_KEY, t);
        else localStorage.removeItem(TOKEN_KEY);
      } catch (_) { /* storage disabled: keep it in memory */ }
      history.replaceState(null, "", location.pathname + location.search);
      return t;
    }
    try { return localStorage.getItem(TOKEN_KEY) || ""; } catch (_) { return ""; }
  }
  let token = readToken();
  // A token pasted into the address bar of the open page (#token=...) is a same-document navigation: no reload.
  window.addEventListener("hashchange", () => {
    if (!/(?:^#|&)token=/.test(location.hash)) return;
    token = readToken();
    for (const img of document.querySelectorAll("img")) clearImage(img);
    state.listKey = null;
    state.typesKey = null;
    state.rendered = {};
    state.docs.clear();
    poll().then(pollOk, (e) => setStatus(e.message, "error"));
  });

  // ---- HTTP ----------------------------------------------------------------------------------------------------
  class ApiError extends Error {
    constructor(message, status) { super(message); this.status = status; }
  }

  async function request(path, opts = {}) {
    const headers = Object.assign({}, opts.headers || {});
    if (token) headers["Authorization"] = "Bearer " + token;
    let resp;
    try {
      resp = await fetch(path, Object.assign({}, opts, { headers, cache: "no-store" }));
    } catch (e) {
      throw new ApiError("server unreachable (" + (e && e.message ? e.message : e) + ")", 0);
    }
    if (!resp.ok) {
      let msg = resp.status + " " + resp.statusText;
      try {
        const body = await resp.json();
        if (body && body.error) msg = String(body.error);
        else if (body && body.detail) msg = typeof body.detail === "string" ? body.detail : JSON.stringify(body.detail);
      } catch (_) { /* not JSON */ }
      if (resp.status === 401) msg += token ? " (token rejected)" : " (open the page as /#token=YOUR_TOKEN)";
      throw new ApiError(path.split("?")[0] + ": " + msg, resp.status);
    }
    return resp;
  }

  async function api(path, opts) { return (await request(path, opts)).json(); }

  function sendJson(method, path, body) {
    return api(path, { method, headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
  }

  // ---- status line ---------------------------------------------------------------------------------------------
  const statusEl = document.getElementById("status");
  let statusHoldUntil = 0;

  function setStatus(msg, kind, hold) {
    statusEl.textContent = msg;
    statusEl.className = "status " + (kind || "");
    statusEl.title = msg;
    statusHoldUntil = hold ? Date.now() + ACTION_MSG_MS : 0;
  }

  function pollOk() {
    if (Date.now() >= statusHoldUntil) setStatus("live", "ok");
    document.getElementById("updated").textContent = "updated " + new Date().toLocaleTimeString();
  }

  // ---- small DOM helpers ---------------------------------------------------------------------------------------
  // h("td", {class: "x", dataset: {row: 1}}, "text", childNode): never innerHTML, names come from users.
  function h(tag, attrs, ...children) {
    const el = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (v === null || v === undefined || v === false) continue;
      if (k === "class") el.className = v;
      else if (k === "dataset") for (const [dk, dv] of Object.entries(v)) el.dataset[dk] = String(dv);
      else if (k.startsWith("on")) el.addEventListener(k.slice(2), v);
      else el.setAttribute(k, v === true ? "" : String(v));
    }
    for (const c of children.flat()) {
      if (c === null || c === undefined || c === false) continue;
      el.append(c instanceof Node ? c : String(c));
    }
    return el;
  }

  function fmt(x, digits) {
    return typeof x === "number" && isFinite(x) ? x.toFixed(digits) : "—";
  }

  function fmtTime(iso) {
    const d = new Date(iso);
    if (!iso || isNaN(d)) return iso || "";
    const sameDay = d.toDateString() === new Date().toDateString();
    return sameDay ? d.toLocaleTimeString() : d.toLocaleString();
  }

  function shortId(id) { return String(id).slice(0, 8); }

  function typeColor(id) { return "hsl(" + ((Number(id) * 137.508) % 360).toFixed(0) + " 60% 82%)"; }

  // Images: a plain src without a token; with one, fetch + blob URL (an <img> cannot send headers).
  async function setImage(img, url, onMissing) {
    if (img.dataset.src === url) return;
    img.dataset.src = url;
    if (!token) {
      img.onerror = () => { img.classList.add("hidden"); if (onMissing) onMissing(); };
      img.onload = () => img.classList.remove("hidden");
      img.src = url;
      return;
    }
    try {
      const blob = await (await request(url)).blob();
      if (img.dataset.src !== url) return; // a newer image was asked for meanwhile
      if (img.dataset.blob) URL.revokeObjectURL(img.dataset.blob);
      const obj = URL.createObjectURL(blob);
      img.dataset.blob = obj;
      img.src = obj;
      img.classList.remove("hidden");
    } catch (_) {
      if (img.dataset.src === url) { img.classList.add("hidden"); if (onMissing) onMissing(); }
    }
  }

  function clearImage(img) {
    delete img.dataset.src;
    if (img.dataset.blob) { URL.revokeObjectURL(img.dataset.blob); delete img.dataset.blob; }
    img.removeAttribute("src");
    img.classList.add("hidden");
  }

  // ---- state ---------------------------------------------------------------------------------------------------
  const state = {
    listKey: null,        // ids + statuses of the recent list: re-render when it changes
    results: [],          // GET v1/results rows, newest first
    latest: {},           // cell -> newest row of that cell
    pinned: {},           // cell -> id picked in the recent list (null: follow the newest)
    rendered: {},         // cell -> what the panel shows now (id:status|typesKey)
    docs: new Map(),      // "id:status" -> result document
    types: [],
    typesKey: null,
    typeNames: new Map(), // type id -> name (from the library: renames show in old scans too)
    polls: 0,
  };

  // ---- results -------------------------------------------------------------------------------------------------
  async function refreshResults() {
    const { results } = await api("v1/results?limit=" + RECENT_LIMIT);
    const key = results.map((r) => r.id + ":" + r.status).join(",");
    if (key === state.listKey) return false;
    state.listKey = key;
    state.results = results;
    const latest = {};
    for (const r of results) if (!latest[r.cell]) latest[r.cell] = r;
    if (results.length >= RECENT_LIMIT) {
      // A quiet cell may have dropped out of the recent list: ask for its newest result on its own.
      await Promise.all(CELLS.filter((c) => !latest[c]).map(async (c) => {
        const res = await api("v1/results?cell=" + c + "&limit=1");
        if (res.results.length) latest[c] = res.results[0];
      }));
    }
    state.latest = latest;
    renderRecent();
    return true;
  }

  async function getDoc(id, status) {
    const key = id + ":" + status;
    if (!state.docs.has(key)) {
      const doc = await api("v1/results/" + encodeURIComponent(id));
      state.docs.set(key, doc);
      if (state.docs.size > 60) state.docs.delete(state.docs.keys().next().value);
    }
    return state.docs.get(key);
  }

  function shownId(cell) {
    return state.pinned[cell] || (state.latest[cell] && state.latest[cell].id) || null;
  }

  function rowFor(id) { return state.results.find((r) => r.id === id) || null; }

  async function renderCells() {
    await Promise.all(CELLS.map((cell) => renderCell(cell).catch((e) => {
      setStatus(cell + ": " + e.message, "error");
    })));
    for (const li of document.querySelectorAll("#recent li")) {
      li.classList.toggle("shown", CELLS.some((c) => shownId(c) === li.dataset.resultId));
    }
  }

  async function renderCell(cell) {
    const panel = document.getElementById("latest-" + cell);
    const id = shownId(cell);
    const pinned = Boolean(state.pinned[cell]) && !(state.latest[cell] && state.latest[cell].id === id);
    panel.querySelector(".which").textContent = pinned ? "selected" : "latest";
    panel.querySelector(".follow").classList.toggle("hidden", !pinned);
    panel.dataset.pinned = String(pinned);
    if (!id) {
      state.rendered[cell] = null;
      panel.dataset.resultId = "";
      return;
    }
    const row = rowFor(id) || (state.latest[cell] && state.latest[cell].id === id ? state.latest[cell] : null);
    const status = row ? row.status : "";
    const key = id + ":" + status + (cell === "tuberack" ? "|" + state.typesKey : "");
    if (state.rendered[cell] === key) return;
    const doc = await getDoc(id, status);
    if (shownId(cell) !== id) return; // changed while fetching
    state.rendered[cell] = key;

    const st = String((row && row.status) || doc.status || "ok");
    panel.dataset.resultId = id;
    panel.dataset.status = st;
    const badge = panel.querySelector(".status-badge");
    badge.textContent = st;
    badge.className = "status-badge " + (st === "ok" ? "st-ok" : "st-warn");
    panel.querySelector(".kind").textContent = (row && row.kind) || doc.kind || "";
    const rid = panel.querySelector(".result-id");
    rid.textContent = shortId(id);
    rid.title = id;
    rid.dataset.resultId = id;
    const created = (row && row.created) || doc.created;
    const t = panel.querySelector(".created");
    t.textContent = fmtTime(created);
    t.dateTime = created || "";
    panel.querySelector(".summary").textContent = (row && row.summary) || doc.summary || doc.message || "";
    const img = panel.querySelector("img.overlay");
    setImage(img, "v1/results/" + encodeURIComponent(id) + "/overlay.png");

    const target = panel.querySelector(".detail");
    const render = { tuberack: renderRack, depalletize: renderPlan, disassembly: renderPredicates }[cell];
    target.replaceChildren(...render(doc));
  }

  function renderRecent() {
    const ol = document.getElementById("recent");
    if (!state.results.length) {
      ol.replaceChildren(h("li", { class: "muted empty" }, "no results yet"));
      return;
    }
    ol.replaceChildren(...state.results.map((r) => h("li", {
      dataset: { resultId: r.id, cell: r.cell, kind: r.kind },
      class: CELLS.some((c) => shownId(c) === r.id) ? "shown" : "",
    }, h("button", { type: "button", class: "open", title: r.id, onclick: () => pick(r) },
      h("span", { class: "cell-tag tag-" + r.cell }, r.cell),
      h("span", { class: "kind" }, r.kind),
      h("code", { class: "rid" }, shortId(r.id)),
      h("span", { class: "status-badge " + (r.status === "ok" ? "st-ok" : "st-warn") }, r.status),
      h("time", { class: "muted", datetime: r.created }, fmtTime(r.created)),
      h("span", { class: "summary" }, r.summary || "")))));
  }

  function pick(row) {
    const latest = state.latest[row.cell];
    state.pinned[row.cell] = latest && latest.id === row.id ? null : row.id;
    renderCells();
    const panel = document.getElementById("latest-" + row.cell);
    if (panel && panel.scrollIntoView) panel.scrollIntoView({ block: "nearest", behavior: "smooth" });
  }

  for (const btn of document.querySelectorAll(".cell .follow")) {
    btn.addEventListener("click", () => {
      state.pinned[btn.closest(".cell").dataset.cell] = null;
      renderCells();
    });
  }
  for (const img of document.querySelectorAll("img.overlay")) {
    img.addEventListener("click", () => img.classList.toggle("zoom"));
  }

  // ---- tube rack -----------------------------------------------------------------------------------------------
  function typeLabel(id, fallbackName) {
    const name = state.typeNames.has(id) ? state.typeNames.get(id) : fallbackName;
    return name || null;
  }

  function renderRack(doc) {
    const rows = Number(doc.rows), cols = Number(doc.cols);
    if (!rows || !cols) return [h("p", { class: "muted" }, doc.message || "no rack grid in this result")];
    const slots = new Map();
    for (const s of doc.slots || []) slots.set(s.row + "," + s.col, s);
    const occ = doc.occupancy || [];
    const perType = new Map();
    let nOcc = 0;
    const head = h("tr", {}, h("th", { class: "corner" }, ""),
      Array.from({ length: cols }, (_, c) => h("th", { scope: "col" }, c)));
    const body = Array.from({ length: rows }, (_, r) => h("tr", {}, h("th", { scope: "row" }, r),
      Array.from({ length: cols }, (_, c) => {
        const s = slots.get(r + "," + c) || {};
        const occupied = occ[r] ? Boolean(occ[r][c]) : Boolean(s.occupied);
        const tid = s.type_id === undefined || s.type_id === null ? null : s.type_id;
        const name = tid === null ? null : typeLabel(tid, s.type_name);
        const tip = ["row " + r + ", col " + c, occupied ? "occupied" : "empty"];
        if (typeof s.confidence === "number") tip.push("confidence " + fmt(s.confidence, 2));
        if (tid !== null) tip.push("type " + tid + (name ? " (" + name + ")" : "") + (s.new_type ? ", new" : ""));
        if (typeof s.cap_diameter_mm === "number") tip.push("cap " + fmt(s.cap_diameter_mm, 1) + " mm");
        if (occupied) {
          nOcc++;
          if (tid !== null) perType.set(tid, (perType.get(tid) || 0) + 1);
        }
        const td = h("td", {
          class: (occupied ? "occupied" : "empty") + (s.new_type ? " new-type" : ""),
          title: tip.join(" · "),
          dataset: { row: r, col: c, occupied: occupied ? 1 : 0 },
        });
        if (tid !== null) {
          td.dataset.typeId = tid;
          td.style.background = typeColor(tid);
          td.append(h("span", { class: "tid" }, tid));
          if (name) td.append(h("span", { class: "tname" }, name));
        } else if (occupied) {
          td.append(h("span", { class: "dot" }, "●"));
        }
        return td;
      })));
    const out = [h("table", { class: "grid" }, h("thead", {}, head), h("tbody", {}, body))];
    const legend = h("p", { class: "legend" }, nOcc + "/" + rows * cols + " occupied");
    for (const [tid, n] of [...perType.entries()].sort((a, b) => a[0] - b[0])) {
      const name = typeLabel(tid, null);
      legend.append(" ", h("span", { class: "chip", style: "background:" + typeColor(tid), dataset: { typeId: tid } },
        "type " + tid + (name ? " · " + name : "") + " × " + n));
    }
    out.push(legend);
    return out;
  }

  // ---- pick plan -----------------------------------------------------------------------------------------------
  function vec(v, digits) { return Array.isArray(v) ? v.map((x) => fmt(x, digits)).join(", ") : "—"; }

  function renderPlan(doc) {
    const instances = new Map((doc.instances || []).map((i) => [i.id, i]));
    const order = doc.pick_order || [];
    const out = [];
    if (!order.length) {
      out.push(h("p", { class: "muted" }, "nothing to pick (status " + (doc.status || "?") + ")"));
    } else {
      const rows = order.map((id, k) => {
        const inst = instances.get(id) || {};
        const robot = Array.isArray(inst.grasp_robot_m);
        return h("tr", { dataset: { instanceId: id, frame: robot ? "robot" : "camera" } },
          h("td", {}, k + 1), h("td", {}, id),
          h("td", { class: "num" }, vec(robot ? inst.grasp_robot_m : inst.grasp_camera_m, 3)),
          h("td", {}, robot ? "robot" : "camera"),
          h("td", { class: "num" }, fmt(inst.angle_deg, 1)),
          h("td", { class: "num" }, fmt(inst.score, 2)));
      });
      out.push(h("table", { class: "data" },
        h("thead", {}, h("tr", {}, h("th", {}, "#"), h("th", {}, "id"), h("th", {}, "grasp x, y, z (m)"),
          h("th", {}, "frame"), h("th", {}, "angle °"), h("th", {}, "score"))),
        h("tbody", {}, rows)));
    }
    const skipped = (doc.instances || []).filter((i) => !order.includes(i.id));
    if (skipped.length) {
      out.push(h("p", { class: "legend" }, "not picked: ",
        skipped.map((i, k) => [k ? "; " : "", h("span", { dataset: { instanceId: i.id } },
          "id " + i.id + (i.reason ? " (" + i.reason + ")" : ""))])));
    }
    return out;
  }

  // ---- disassembly ---------------------------------------------------------------------------------------------
  function renderPredicates(doc) {
    const out = [];
    const section = (name, ...content) => h("div", { class: "pred", dataset: { pred: name } },
      h("h4", {}, name), ...content);
    if (Array.isArray(doc.gaps)) {
      out.push(section("gaps", doc.gaps.length ? h("table", { class: "data" },
        h("thead", {}, h("tr", {}, h("th", {}, "id"), h("th", {}, "volume cm³"), h("th", {}, "depth mm"),
          h("th", {}, "area mm²"))),
        h("tbody", {}, doc.gaps.map((g, k) => h("tr", { dataset: { gapId: g.id === undefined ? k : g.id } },
          h("td", {}, g.id === undefined ? k : g.id), h("td", { class: "num volume" }, fmt(g.volume_cm3, 2)),
          h("td", { class: "num" }, fmt(g.depth_mm, 1)), h("td", { class: "num" }, fmt(g.area_mm2, 0))))))
        : h("p", { class: "muted" }, "no gaps")));
    }
    if (Array.isArray(doc.screws)) {
      const d = doc.screws.map((s) => s.diameter_mm).filter((x) => typeof x === "number");
      out.push(section("screws", h("p", {}, h("span", { class: "screw-count" }, doc.screws.length), " screw(s)",
        doc.screws_image ? " in the " + doc.screws_image + " image" : "",
        d.length ? " · Ø " + d.map((x) => fmt(x, 1)).join(", ") + " mm" : "")));
    }
    if ("parts" in doc) {
      const parts = doc.parts;
      out.push(section("parts", parts === null ? h("p", { class: "muted" }, "not run")
        : parts.length ? h("ul", { class: "parts" }, parts.map((p) => h("li", { dataset: { class: p.class } },
          p.class, " ", h("span", { class: "muted" }, fmt(p.score, 2)))))
          : h("p", { class: "muted" }, "no parts")));
    }
    if (Array.isArray(doc.absent)) {
      out.push(section("absent", h("p", { class: "absent" },
        doc.absent.length ? doc.absent.join(", ") : "— (everything expected was found)")));
    }
    if (doc.surface && typeof doc.surface === "object") {
      out.push(section("surface", h("p", {}, typeof doc.surface.height_m === "number"
        ? fmt(doc.surface.height_m * 1000, 1) + " mm above the support plane" : "—")));
    }
    if (!out.length) out.push(h("p", { class: "muted" }, doc.message || "nothing to show"));
    return out;
  }

  // ---- type library --------------------------------------------------------------------------------------------
  async function refreshTypes(force) {
    const { types } = await api("v1/types");
    const key = JSON.stringify(types);
    if (!force && key === state.typesKey) return false;
    state.typesKey = key;
    state.types = types;
    state.typeNames = new Map(types.map((t) => [t.id, t.name]));
    renderTypes();
    return true;
  }

  function renderTypes() {
    const box = document.getElementById("types");
    // Keep what the operator is typing across re-renders.
    const typed = new Map();
    let focusId = null;
    for (const inp of box.querySelectorAll("input.rename")) {
      const id = inp.closest("[data-type-id]").dataset.typeId;
      if (inp.value) typed.set(id, inp.value);
      if (document.activeElement === inp) focusId = id;
    }
    document.getElementById("types-count").textContent = state.types.length + " type(s)";
    if (!state.types.length) {
      box.replaceChildren(h("p", { class: "muted" }, "no tube types yet (a scan fills the library)"));
    } else {
      const rows = state.types.map((t) => {
        const img = h("img", { class: "thumb hidden", alt: "cap of type " + t.id, width: 40, height: 40 });
        if (t.thumbnail) setImage(img, "v1/types/" + t.id + "/thumbnail.png?n=" + t.n_observations);
        const input = h("input", { class: "rename", type: "text", placeholder: "new name", "aria-label":
          "new name for type " + t.id, maxlength: 80, value: typed.get(String(t.id)) || "" });
        input.addEventListener("keydown", (e) => { if (e.key === "Enter") { e.preventDefault(); rename(t.id, input); } });
        return h("tr", { dataset: { typeId: t.id } },
          h("td", { class: "thumb-cell", style: "border-left: 6px solid " + typeColor(t.id) }, img),
          h("td", { class: "tid" }, t.id),
          h("td", { class: "name" + (t.name ? "" : " muted") }, t.name || "(unnamed)"),
          h("td", { class: "num obs", title: "observations" }, t.n_observations),
          h("td", { class: "rename-cell" }, h("div", { class: "rename-row" }, input,
            h("button", { type: "button", class: "rename", onclick: () => rename(t.id, input) }, "rename"))));
      });
      box.replaceChildren(h("table", { class: "data types" },
        h("thead", {}, h("tr", {}, h("th", {}, ""), h("th", {}, "id"), h("th", {}, "name"), h("th", {}, "obs"),
          h("th", {}, ""))), h("tbody", {}, rows)));
      if (focusId !== null) {
        const inp = box.querySelector('[data-type-id="' + focusId + '"] input.rename');
        if (inp) { inp.focus(); inp.setSelectionRange(inp.value.length, inp.value.length); }
      }
    }
    for (const [sel, pickIdx] of [["merge-keep", 0], ["merge-drop", 1]]) {
      const el = document.getElementById(sel);
      const prev = el.value;
      el.replaceChildren(...state.types.map((t) => h("option", { value: t.id },
        t.id + (t.name ? " · " + t.name : "") + " (" + t.n_observations + ")")));
      if (state.types.some((t) => String(t.id) === prev)) el.value = prev;
      else if (state.types[pickIdx]) el.value = String(state.types[pickIdx].id);
    }
    document.getElementById("merge-btn").disabled = state.types.length < 2;
  }

  async function rename(id, input) {
    const name = input.value.trim();
    if (!name) { setStatus("type " + id + ": type a name first", "error", true); input.focus(); return; }
    const btn = input.closest("[data-type-id]").querySelector("button.rename");
    btn.disabled = true;
    try {
      await sendJson("PATCH", "v1/types/" + id, { name });
      input.value = "";
      await refreshTypes(true);
      await renderCells();
      setStatus("type " + id + " named “" + name + "”", "ok", true);
    } catch (e) {
      setStatus(e.message, "error", true);
    } finally {
      btn.disabled = false;
    }
  }

  document.getElementById("merge").addEventListener("submit", async (e) => {
    e.preventDefault();
    const keep = Number(document.getElementById("merge-keep").value);
    const drop = Number(document.getElementById("merge-drop").value);
    if (!keep && keep !== 0) return;
    if (keep === drop) { setStatus("merge: keep and drop are the same type", "error", true); return; }
    const btn = document.getElementById("merge-btn");
    btn.disabled = true;
    try {
      await sendJson("POST", "v1/types/merge", { keep, drop });
      await refreshTypes(true);
      await renderCells();
      setStatus("type " + drop + " merged into " + keep, "ok", true);
    } catch (err) {
      setStatus(err.message, "error", true);
    } finally {
      btn.disabled = state.types.length < 2;
    }
  });

  // ---- loop ----------------------------------------------------------------------------------------------------
  async function poll() {
    const changed = await refreshResults();
    const typesChanged = changed || state.polls % TYPES_EVERY === 0 ? await refreshTypes(false) : false;
    if (changed || typesChanged) await renderCells();
    state.polls++;
  }

  async function tick() {
    try {
      await poll();
      pollOk();
      document.body.dataset.ready = "true";
    } catch (e) {
      setStatus(e.message, "error");
    } finally {
      setTimeout(tick, POLL_MS);
    }
  }

  api("healthz").then((r) => {
    document.getElementById("version").textContent = r.version ? "v" + r.version : "";
  }).catch(() => { /* the poll reports it */ });
  tick();

  // For tests and the console.
  window.cellsight = { state, refresh: () => { state.listKey = null; state.typesKey = null; return poll(); } };
})();
