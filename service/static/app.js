// strm operator page: plain JS + SVG, no build step, no CDN. Talks to the service's own /v1 API.
"use strict";

const SVGNS = "http://www.w3.org/2000/svg";
const W = 800, H = 600, PAD = 24;
// A session is "active" while its last fix is this recent; older ones are idle (resumable until
// the server's idle TTL drops them) and are drawn faded, not listed. `/?active_s=N` overrides it.
const ACTIVE_S = Number(new URLSearchParams(location.search).get("active_s")) || 30;
const state = { models: [], previews: {}, sessions: [], upload: null, selected: null, picked: false, replica: "",
                colors: {}, nColors: 0, auth: "unknown" };

// One colour per session for as long as the page is open, and no two alike: hues a golden angle
// apart never repeat, where a fixed palette cycles after a handful of sessions.
function colorOf(sessionId) {
  if (!(sessionId in state.colors)) {
    const n = state.nColors++;
    state.colors[sessionId] = `hsl(${((n * 137.508) % 360).toFixed(1)}, 80%, ${n % 2 ? 55 : 65}%)`;
  }
  return state.colors[sessionId];
}

const isActive = (s) => s.age_s <= ACTIVE_S;

// ---------------------------------------------------------------- API key and requests

// The key is typed into the page and sent only as an Authorization header, never in a URL (where
// server logs, browser history and Referer headers would keep it). It lives in sessionStorage: gone
// with the tab.
const keyInput = document.getElementById("api-key");
keyInput.value = sessionStorage.getItem("strm-api-key") || "";
keyInput.addEventListener("change", () => { sessionStorage.setItem("strm-api-key", keyInput.value.trim()); refreshAll(); });

function headers() {
  const k = (keyInput.value || "").trim();
  return k ? { Authorization: "Bearer " + k } : {};
}

// What the data calls say of the key: "ok", "missing" (none typed) or "refused" (401/403). The
// status badge reads it too: a ready service is no use to a page whose every call is refused.
function noteAuth(status) {
  const now = status === 401 || status === 403 ? (headers().Authorization ? "refused" : "missing") : "ok";
  if (now === state.auth) return;
  state.auth = now;
  document.getElementById("key-note").hidden = now === "ok";
  refreshStatus();
}

async function api(path, opts = {}) {
  const r = await fetch(path, { ...opts, headers: { ...headers(), ...(opts.headers || {}) } });
  if (r.status === 401 || r.status === 403 || path.startsWith("/v1/models")) noteAuth(r.ok ? 200 : r.status);
  if (!r.ok) {
    let msg = r.status + "";
    try { msg += ": " + (await r.json()).message; } catch (e) { /* not JSON */ }
    throw new Error(msg);
  }
  return r;
}

async function blobUrl(path) {
  const r = await api(path, { cache: "no-store" });
  return URL.createObjectURL(await r.blob());
}

// ---------------------------------------------------------------- projection

function bounds() {
  let b = null;
  const add = (lat, lon) => {
    if (!isFinite(lat) || !isFinite(lon)) return;
    if (!b) b = { minLat: lat, maxLat: lat, minLon: lon, maxLon: lon };
    b.minLat = Math.min(b.minLat, lat); b.maxLat = Math.max(b.maxLat, lat);
    b.minLon = Math.min(b.minLon, lon); b.maxLon = Math.max(b.maxLon, lon);
  };
  for (const m of state.models) { const r = m.manifest.region_bbox; add(r.min_lat, r.min_lon); add(r.max_lat, r.max_lon); }
  for (const s of state.sessions) for (const p of s.points) add(p[1], p[2]);
  if (state.upload) for (const p of state.upload) add(p[1], p[2]);
  return b;
}

function projection(b) {
  const k = Math.cos(((b.minLat + b.maxLat) / 2) * Math.PI / 180);
  const spanX = Math.max((b.maxLon - b.minLon) * k, 1e-9), spanY = Math.max(b.maxLat - b.minLat, 1e-9);
  const s = Math.min((W - 2 * PAD) / spanX, (H - 2 * PAD) / spanY);
  const ox = (W - spanX * s) / 2, oy = (H - spanY * s) / 2;
  return (lat, lon) => [ox + (lon - b.minLon) * k * s, oy + (b.maxLat - lat) * s];
}

function el(name, attrs, parent) {
  const e = document.createElementNS(SVGNS, name);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}

function clear(id) { const g = document.getElementById(id); while (g.firstChild) g.removeChild(g.firstChild); return g; }

function polyline(points, proj, attrs, parent) {
  const pts = points.filter(p => isFinite(p[1]) && isFinite(p[2])).map(p => proj(p[1], p[2]).map(v => v.toFixed(1)).join(","));
  return el("polyline", { points: pts.join(" "), fill: "none", "stroke-linejoin": "round", ...attrs }, parent);
}

// ---------------------------------------------------------------- drawing

function draw() {
  const b = bounds();
  const gPrev = clear("previews"), gReg = clear("regions"), gTr = clear("tracks"), gUp = clear("upload-track");
  const legend = document.getElementById("legend");
  legend.innerHTML = "";
  if (!b) { document.getElementById("map-note").textContent = "no regions registered yet"; return; }
  document.getElementById("map-note").textContent =
    `${state.models.length} region(s), ${state.sessions.length} session(s)`;
  const proj = projection(b);
  for (const m of state.models) {
    const r = m.manifest.region_bbox;
    const [x0, y0] = proj(r.max_lat, r.min_lon), [x1, y1] = proj(r.min_lat, r.max_lon);
    const box = { x: x0.toFixed(1), y: y0.toFixed(1), width: (x1 - x0).toFixed(1), height: (y1 - y0).toFixed(1) };
    if (state.previews[m.ref]) {
      el("image", { ...box, href: state.previews[m.ref], preserveAspectRatio: "none", class: "preview",
                    "data-ref": m.ref }, gPrev);
    }
    el("rect", { ...box, class: "region", "data-ref": m.ref, fill: state.previews[m.ref] ? "none" : "rgba(76,194,255,.08)",
                 stroke: "#4cc2ff", "stroke-width": 2 }, gReg);
    const label = el("text", { x: x0 + 6, y: y0 + 16, class: "region-label" }, gReg);
    label.textContent = m.ref + (m.aliases.length ? " (" + m.aliases.join(", ") + ")" : "");
  }
  state.sessions.forEach((s) => {
    const color = colorOf(s.session_id);
    polyline(s.points, proj, { class: "track" + (isActive(s) ? "" : " idle"), "data-session": s.session_id, stroke: color,
                               "stroke-width": s.session_id === state.selected ? 3 : 2,
                               "stroke-opacity": isActive(s) ? 1 : 0.35 }, gTr);
    const last = s.points[s.points.length - 1];
    if (last) {
      const [x, y] = proj(last[1], last[2]);
      el("circle", { cx: x.toFixed(1), cy: y.toFixed(1), r: 5, fill: color, stroke: "#000", class: "track-head" }, gTr);
    }
    // the swatch is drawn as its track is: faded while the session is idle
    legend.insertAdjacentHTML("beforeend", `<span data-session="${s.session_id}"${isActive(s) ? "" : ' class="idle"'}>` +
      `<i style="background:${color}"></i>${s.session_id.slice(0, 8)}${isActive(s) ? "" : " (idle)"}</span>`);
  });
  if (state.upload && state.upload.length) {
    polyline(state.upload, proj, { id: "upload-polyline", class: "upload", stroke: "#ffffff", "stroke-width": 2,
                                   "stroke-dasharray": "6 4" }, gUp);
    legend.insertAdjacentHTML("beforeend", `<span><i style="background:#fff"></i>uploaded video</span>`);
  }
}

function drawSessions() {
  const tbody = document.querySelector("#sessions tbody");
  tbody.innerHTML = "";
  const active = state.sessions.filter(isActive);
  for (const s of active) {
    const last = s.points[s.points.length - 1];
    const tr = document.createElement("tr");
    tr.dataset.session = s.session_id;
    if (s.session_id === state.selected) tr.className = "selected";
    tr.innerHTML = `<td title="${s.session_id}">${s.session_id.slice(0, 10)}</td><td>${s.model}</td><td>${s.frames}</td>` +
      `<td>${last ? last[1].toFixed(6) + ", " + last[2].toFixed(6) + " ±" + last[3].toFixed(1) + " m" : "–"}</td>` +
      `<td>${s.age_s.toFixed(0)} s</td>`;
    tr.addEventListener("click", () => {
      state.selected = s.session_id; state.picked = true; drawSessions(); draw(); refreshImages();
    });
    tbody.appendChild(tr);
  }
  const idle = state.sessions.length - active.length;
  document.getElementById("replica").textContent = (state.replica ? "replica " + state.replica : "") +
    (idle ? ` · ${idle} idle (no fix for ${ACTIVE_S} s)` : "");
}

// ---------------------------------------------------------------- polling

async function refreshStatus() {
  const pill = document.getElementById("status");
  try {
    const r = await fetch("/readyz");
    const body = await r.json();
    if (r.ok && state.auth !== "ok" && state.auth !== "unknown") {
      pill.textContent = body.status + (state.auth === "missing" ? " · no API key" : " · API key refused");
      pill.className = "pill warn";
    } else { pill.textContent = body.status; pill.className = "pill " + (r.ok ? "ok" : "bad"); }
  } catch (e) { pill.textContent = "unreachable"; pill.className = "pill bad"; }
}

async function refreshModels() {
  try {
    const models = [];  // the listing comes in pages: follow them all
    let token = "";
    do {
      const page = await (await api("/v1/models" + (token ? `?page_token=${encodeURIComponent(token)}` : ""))).json();
      models.push(...page.models);
      token = page.next_page_token;
    } while (token);
    state.models = models;
    const ul = document.getElementById("models");
    ul.innerHTML = "";
    for (const m of state.models) {
      const li = document.createElement("li");
      const met = m.manifest.metrics || {};
      li.textContent = `${m.ref} ${m.manifest.arch}, seq ${m.manifest.seq_len} × ${m.manifest.frame_interval_s} s` +
        (met.median_m != null ? `, median ${met.median_m.toFixed(1)} m` : "");
      ul.appendChild(li);
      if (!(m.ref in state.previews) && (m.manifest.files || {})["preview.png"]) {
        state.previews[m.ref] = null;
        blobUrl(`/v1/models/${encodeURIComponent(m.ref)}/preview.png`)
          .then(u => { state.previews[m.ref] = u; draw(); })
          .catch(() => { delete state.previews[m.ref]; });
      }
    }
    draw();
  } catch (e) { document.getElementById("map-note").textContent = "models: " + e.message; }
}

async function refreshTracks() {
  try {
    const body = await (await api("/v1/tracks?points=600")).json();
    state.sessions = body.sessions; state.replica = body.replica;
    // The latest frame follows the most recently active session, unless one was picked in the table
    // and is still there.
    const picked = state.picked && state.sessions.some(s => s.session_id === state.selected);
    const current = state.sessions.find(s => s.session_id === state.selected);
    if (!picked && (!current || !isActive(current))) {
      const freshest = [...state.sessions].sort((a, b) => a.age_s - b.age_s)[0];
      if (freshest && (!current || isActive(freshest))) state.selected = freshest.session_id;
    }
    drawSessions(); draw();
  } catch (e) { /* shown by the models refresh */ }
}

async function refreshImages() {
  const sid = state.selected;
  if (!sid) return;
  document.getElementById("selected").textContent = sid.slice(0, 10);
  for (const [id, path] of [["fpp", "frame.jpg"], ["gmp", "gmp.png"]]) {
    const img = document.getElementById(id);
    try {
      const url = await blobUrl(`/v1/tracks/${encodeURIComponent(sid)}/${path}`);
      if (img.dataset.url) URL.revokeObjectURL(img.dataset.url);
      img.onload = () => { img.hidden = false; };
      img.onerror = () => { img.hidden = true; };
      img.src = url; img.dataset.url = url;
    } catch (e) { img.hidden = img.dataset.url === undefined; /* no frame or GMP yet */ }
  }
}

function refreshAll() { refreshStatus(); refreshModels(); refreshTracks(); refreshImages(); }

// ---------------------------------------------------------------- upload a video

document.getElementById("upload-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const status = document.getElementById("upload-status");
  const file = document.getElementById("video").files[0];
  if (!file) return;
  const form = new FormData();
  form.append("video", file);
  form.append("interval_s", document.getElementById("interval").value || "1");
  const prior = document.getElementById("prior").value.trim();
  if (prior) { const [lat, lon] = prior.split(",").map(Number); form.append("lat", lat); form.append("lon", lon); }
  const model = document.getElementById("model").value.trim();
  if (model) form.append("model", model);
  status.textContent = `localising ${file.name} …`;
  try {
    const body = await (await api("/v1/localize:video", { method: "POST", body: form })).json();
    const ok = body.results.filter(r => r.fix);
    state.upload = ok.map(r => [r.t, r.fix.lat, r.fix.lon, r.fix.horizontal_accuracy_m]);
    status.textContent = `${ok.length} fixes of ${body.results.length} frames (session ${body.session_id.slice(0, 10)})`;
    status.dataset.fixes = ok.length;
    draw();
  } catch (e) { status.textContent = "failed: " + e.message; }
});

refreshAll();
setInterval(refreshStatus, 5000);
setInterval(refreshModels, 10000);
setInterval(refreshTracks, 1000);
setInterval(refreshImages, 2000);
