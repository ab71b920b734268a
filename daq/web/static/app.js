// armcal station console. Written by hand, no build step; every text shown goes through
// textContent (never innerHTML), so nothing the daemon or the database says can run.
"use strict";

const TOKEN = document.querySelector('meta[name="armcal-token"]').content;
const SVGNS = "http://www.w3.org/2000/svg";
const WEDGE_IN = 4.2, WEDGE_OUT = 8.6, BORE = 3.2;  // mm, around each hole

const S = {
  station: null, reading: null, readingAt: 0, freshMs: 500, board: null, status: null,
  slots: [], posesNext: null, plan: null, pending: null, likely: null, heightChoice: "auto",
  verify: false, operator: null, lastPoseCount: null, holes: new Map(), drawn: null, me: null,
};

// ------------------------------------------------------------------ helpers

function $(id) { return document.getElementById(id); }

function el(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k === "class") e.className = v; else e.setAttribute(k, String(v));
  }
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}

function sv(tag, attrs) {
  const e = document.createElementNS(SVGNS, tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, String(v));
  return e;
}

function fmt(v, digits) { return v === null || v === undefined ? "–" : Number(v).toFixed(digits); }

function store(key, value) {
  try { if (value === null) localStorage.removeItem(key); else localStorage.setItem(key, value); } catch (e) { /* private mode */ }
}
function stored(key) { try { return localStorage.getItem(key); } catch (e) { return null; } }

async function api(path, body) {
  const opts = { credentials: "same-origin", headers: {} };
  if (body !== undefined) {
    opts.method = "POST";
    opts.headers = { "content-type": "application/json", "x-armcal-token": TOKEN };
    opts.body = JSON.stringify(body);
  }
  let res;
  try {
    res = await fetch(path, opts);
  } catch (err) {
    return { ok: false, status: 0, body: { error: { message: "the console is not reachable" } } };
  }
  let data = null;
  try { data = await res.json(); } catch (err) { data = null; }
  return { ok: res.ok, status: res.status, body: data || {} };
}

function slotKey(hole, height, elbow) { return `${hole}|${Number(height)}|${elbow}`; }

// ------------------------------------------------------------------ the plate

function arcPath(r1, r2, a0deg, a1deg) {
  const rad = (a) => (a * Math.PI) / 180;
  const p = (r, a) => `${(r * Math.cos(rad(a))).toFixed(3)} ${(r * Math.sin(rad(a))).toFixed(3)}`;
  const large = Math.abs(a1deg - a0deg) > 180 ? 1 : 0;
  return `M ${p(r2, a0deg)} A ${r2} ${r2} 0 ${large} 1 ${p(r2, a1deg)} L ${p(r1, a1deg)} ` +
         `A ${r1} ${r1} 0 ${large} 0 ${p(r1, a0deg)} Z`;
}

// wedge angles (degrees, SVG: clockwise from +x, y down): elbow up on top, down below,
// heights left to right
function wedgeAngles(hi, nh, elbow) {
  const gap = 3, span = 180 / nh;
  if (elbow === "up") return [180 + hi * span + gap / 2, 180 + (hi + 1) * span - gap / 2];
  return [180 - hi * span - gap / 2, 180 - (hi + 1) * span + gap / 2].reverse();
}

function drawPlate() {
  const st = S.station, svg = $("plate");
  const xs = st.holes.map((h) => h.x_mm), ys = st.holes.map((h) => h.y_mm);
  const pad = st.pitch_mm;
  const x0 = Math.min(...xs) - pad, x1 = Math.max(...xs) + pad;
  const y0 = -Math.max(...ys) - pad, y1 = -Math.min(...ys) + pad;
  svg.setAttribute("viewBox", `${x0} ${y0} ${x1 - x0} ${y1 - y0}`);
  svg.setAttribute("preserveAspectRatio", "xMidYMid meet");
  svg.style.aspectRatio = `${x1 - x0} / ${y1 - y0}`;
  svg.replaceChildren();
  svg.append(sv("rect", { class: "plate-bg", x: x0 + 2, y: y0 + 2, width: x1 - x0 - 4, height: y1 - y0 - 4, rx: 3 }));
  const cols = st.columns, rows = st.rows;
  for (let ci = 0; ci < cols.length; ci++) {
    const h = st.holes.find((q) => q.hole === `${cols[ci]}1`);
    for (const y of [y0 + pad * 0.32, y1 - pad * 0.32]) {
      const t = sv("text", { class: "axis-label", x: h.x_mm, y: y });
      t.textContent = cols[ci];
      svg.append(t);
    }
  }
  for (let r = 1; r <= rows; r++) {
    const h = st.holes.find((q) => q.hole === `${cols[0]}${r}`);
    for (const x of [x0 + pad * 0.32, x1 - pad * 0.32]) {
      const t = sv("text", { class: "axis-label", x: x, y: -h.y_mm });
      t.textContent = String(r);
      svg.append(t);
    }
  }
  const nh = st.heights_mm.length;
  for (const h of st.holes) {
    const g = sv("g", { class: "hole", "data-hole": h.hole, transform: `translate(${h.x_mm} ${-h.y_mm})` });
    const title = sv("title", {});
    title.textContent = h.hole;
    g.append(title);
    g.append(sv("circle", { class: "hit", r: WEDGE_OUT + 1 }));
    const slots = new Map();
    st.heights_mm.forEach((height, hi) => {
      for (const elbow of st.elbows) {
        const [a0, a1] = wedgeAngles(hi, nh, elbow);
        const w = sv("path", { class: "slot", d: arcPath(WEDGE_IN, WEDGE_OUT, a0, a1),
                               "data-slot": `${height}-${elbow}`, "data-state": "" });
        slots.set(slotKey(h.hole, height, elbow), w);
        g.append(w);
      }
    });
    g.append(sv("circle", { class: "bore", r: BORE }));
    const num = sv("text", { class: "num", x: 0, y: 0.2 });
    g.append(num);
    g.addEventListener("click", () => captureAt(h.hole));
    svg.append(g);
    S.holes.set(h.hole, { g, slots, num, x: h.x_mm, y: -h.y_mm });
  }
  svg.append(sv("circle", { id: "nearest-ring", class: "ring", r: WEDGE_OUT + 1.6, visibility: "hidden" }));
  svg.append(sv("circle", { id: "likely-ring", class: "ring", r: WEDGE_OUT + 2.8, visibility: "hidden" }));
  const tip = sv("g", { id: "tip", "data-testid": "tip", visibility: "hidden" });
  tip.append(sv("circle", { class: "u", r: 0.5 }));
  tip.append(sv("path", { class: "cross", d: "M -6 0 H -1.5 M 1.5 0 H 6 M 0 -6 V -1.5 M 0 1.5 V 6" }));
  tip.append(sv("circle", { class: "dot", r: 0.7 }));
  svg.append(tip);
}

function paintSlots() {
  const state = new Map();  // one row a slot from /api/slots: counted by the server, never every pose
  for (const s of S.slots) {
    state.set(slotKey(s.hole, s.height_mm, s.elbow),
              { calibration: s.calibration > 0, verification: s.verification > 0, excluded: s.excluded > 0 });
  }
  const planned = new Map();
  const planPoses = (S.plan && S.plan.plan) || [];
  planPoses.forEach((p, i) => { const k = slotKey(p.hole, p.height_mm, p.elbow); if (!planned.has(k)) planned.set(k, i + 1); });
  for (const [hole, h] of S.holes) {
    let first = null;
    for (const [k, w] of h.slots) {
      const s = state.get(k) || {};
      const name = s.calibration ? "calibration" : s.verification ? "verification" : s.excluded ? "excluded" : "";
      const n = planned.get(k);
      w.setAttribute("class", `slot ${name}${n ? " planned" : ""}`);
      w.setAttribute("data-state", name);
      if (n && (first === null || n < first)) first = n;
    }
    h.num.textContent = first === null ? "" : String(first);
    h.g.toggleAttribute("data-planned", first !== null);
  }
}

function ring(id, hole) {
  const r = $(id), h = hole && S.holes.get(hole);
  if (!h) { r.setAttribute("visibility", "hidden"); return; }
  r.setAttribute("cx", h.x); r.setAttribute("cy", h.y); r.setAttribute("visibility", "visible");
}

// ------------------------------------------------------------------ live

// a reading is stale past the daemon's own freshness limit (reading_fresh_s, sent with each reading
// as fresh_s), its age counted from when the daemon read it (age_s), never a limit of the page's own
function readingStale() {
  return !S.reading || Date.now() - S.readingAt > S.freshMs;
}

function boardOk() { return S.board !== null && S.board.state === "ok"; }

function suggested() {
  const r = S.reading;
  if (!r || !r.nearest || readingStale()) return null;
  const height = S.heightChoice === "auto" ? r.nearest.height_mm : Number(S.heightChoice);
  return { hole: r.nearest.hole, height_mm: height, elbow: r.elbow };
}

function drawnKey(r) {
  return JSON.stringify([r.tip_mm, r.u_mm, r.nearest, r.elbow, r.valid, r.model, r.warnings, S.heightChoice]);
}

function onReading(r) {
  const wasStale = readingStale();
  S.reading = r;
  S.freshMs = Number(r.fresh_s || 0.5) * 1000;
  S.readingAt = Date.now() - Number(r.age_s || 0) * 1000 - (r.stale ? S.freshMs : 0);
  if (S.pending) showSettle(r);
  // an arm at rest sends the same reading again and again: draw only what changed
  const key = drawnKey(r);
  if (key === S.drawn && !wasStale) return;
  S.drawn = key;
  const tip = $("tip");
  if (r.tip_mm) {
    const [x, y, z] = r.tip_mm;
    tip.setAttribute("transform", `translate(${x} ${-y})`);
    tip.querySelector(".u").setAttribute("r", Math.max(r.u_mm || 0, 0.05));
    tip.setAttribute("visibility", "visible");
    tip.classList.toggle("stale", readingStale());
    tip.setAttribute("data-x-mm", x.toFixed(2));
    tip.setAttribute("data-y-mm", y.toFixed(2));
    $("tip-xyz").textContent = `x ${fmt(x, 1)}  y ${fmt(y, 1)}  z ${fmt(z, 1)} mm  ± ${fmt(r.u_mm, 2)} mm (k = 1)`;
    const n = r.nearest;
    $("tip-more").textContent = `nearest ${n.hole} at ${n.height_mm} mm (${fmt(n.distance_mm, 1)} mm away) · elbow ` +
      `${r.elbow} · angles ${r.angles_deg.map((a) => fmt(a, 2)).join(" ")} deg · ${r.model} model` +
      (r.warnings && r.warnings.some(Boolean) ? " · MAGNET MOVING" : "");
    ring("nearest-ring", n.hole);
  } else {
    tip.classList.add("stale");
    const bad = (r.valid || []).map((v, j) => (v ? null : `joint ${j + 1} ${r.reasons[j] || "invalid"}`)).filter(Boolean);
    $("tip-xyz").textContent = "–";
    $("tip-more").textContent = bad.length ? `no tip: ${bad.join(", ")}` : "no tip";
  }
  refreshTag();
}

function showSettle(r) {
  const frac = Math.max(0, Math.min(1, (r.still_s || 0) / (r.settle_s || 0.3)));
  $("settle").firstElementChild.style.width = `${(frac * 100).toFixed(0)}%`;
  $("settle-text").textContent = frac >= 1 ? "still: the daemon checks the window" :
    `settling ${(r.still_s || 0).toFixed(2)} / ${r.settle_s} s still`;
}

// why Capture cannot be pressed now ("" when it can)
function captureBlocked(s) {
  if (S.pending !== null) return "busy";
  if (S.board && S.board.state !== "ok") return "gone";
  if (readingStale()) return "stale";
  if (!s) return "no-tip";
  return "";
}

function refreshTag() {
  const s = suggested();
  const why = captureBlocked(s);
  const what = S.verify ? "verification " : "";
  $("tag").textContent = s ? `${s.hole} ${s.height_mm} ${s.elbow}` : "–";
  $("tag").setAttribute("data-tag", s ? `${s.hole} ${s.height_mm} ${s.elbow}` : "");
  const c = $("capture");
  c.disabled = why !== "";
  c.setAttribute("data-why", why);
  c.textContent = why === "busy" ? "Capturing…" : why === "gone" ? "Capture: board gone" :
    why === "stale" ? "Capture: no fresh reading" : s ? `Capture ${what}${s.hole} ${s.height_mm} ${s.elbow}` : "Capture";
  $("cancel").disabled = S.pending === null;
  refreshSlotWarning(s);
}

function onBoard(b) {
  S.board = b;
  const e = $("board");
  e.className = `board ${b.state}`;
  e.setAttribute("data-state", b.state);
  e.textContent = b.text;
  e.title = b.text;
  refreshTag();
  const link = b.link || {};
  const parts = Object.entries(link).filter(([, v]) => v !== null && v !== undefined).map(([k, v]) => `${k.replace(/_/g, " ")} ${v}`);
  const age = b.last_reading_age_s;
  $("link").textContent = (b.port ? `${b.port} · ` : "") + parts.join(" · ") +
    (age !== null && age !== undefined ? ` · last reading ${Number(age).toFixed(2)} s ago` : "");
}

function onStatus(st) {
  S.status = st;
  const stored = st.poses ? st.poses.stored : null;
  if (stored !== S.lastPoseCount) {
    S.lastPoseCount = stored;
    refreshPoses();
    refreshPlan();
  }
}

function watchStale() {
  const age = Date.now() - S.readingAt;
  if (S.reading && readingStale()) {
    $("tip").classList.add("stale");
    if (S.board && S.board.state === "ok") {
      onBoard({ ...S.board, state: "gone", text: `board gone: no reading for ${(age / 1000).toFixed(1)} s` });
    }
    refreshTag();
  }
}

function connectEvents() {
  const es = new EventSource("/api/events");
  es.addEventListener("reading", (ev) => onReading(JSON.parse(ev.data)));
  es.addEventListener("board", (ev) => onBoard(JSON.parse(ev.data)));
  es.addEventListener("status", (ev) => onStatus(JSON.parse(ev.data)));
  es.addEventListener("board_event", () => {});
  es.onerror = () => {
    if (es.readyState === EventSource.CLOSED) setTimeout(connectEvents, 1000);
    onBoard({ state: "no-daemon", text: "console not reachable: reconnecting" });
  };
}

// ------------------------------------------------------------------ capture

function message(kind, text) {
  const m = $("message");
  m.className = `message ${kind}`;
  m.setAttribute("data-kind", kind);
  m.textContent = text;
}

function askText(dialog, inputId, okId, noId, initial) {
  return new Promise((resolve) => {
    const d = $(dialog), input = $(inputId);
    input.value = initial || "";
    d.hidden = false;
    input.focus();
    const done = (text) => {
      d.hidden = true;
      $(okId).onclick = $(noId).onclick = input.onkeydown = null;
      resolve(text);
    };
    $(okId).onclick = () => { const v = input.value.trim(); if (v) done(v); };
    $(noId).onclick = () => done(null);
    input.onkeydown = (ev) => {
      if (ev.key === "Enter") { ev.preventDefault(); const v = input.value.trim(); if (v) done(v); }
      if (ev.key === "Escape") { ev.preventDefault(); done(null); }
      ev.stopPropagation();
    };
  });
}

async function whoIsIt() {
  if (!S.operator) {
    const name = await askOperator();
    if (!name) return null;
    setOperator(name);
  }
  return S.operator;
}

async function changePose(p) {
  const excluding = !p.excluded;
  $("reason-title").textContent = `${excluding ? "Exclude" : "Include"} pose ${p.id} (${p.hole || "–"} ${p.height_mm ?? ""} ${p.elbow || ""})`;
  $("reason-help").textContent = excluding
    ? `Why? Kept with the pose and in the audit trail, with your login (${S.me ? S.me.login : "–"}); the fits leave it out from now on.`
    : `Why put it back? (excluded: ${p.excluded_reason || "no reason"}); kept in the audit trail.`;
  const reason = await askText("reason-dialog", "reason-text", "reason-ok", "reason-no", "");
  if (!reason) return;
  const res = await api(`/api/poses/${Number(p.id)}/${excluding ? "exclude" : "include"}`, { reason });
  if (!res.ok) { $("poses-count").textContent = `not changed: ${(res.body.error || {}).message || res.status}`; return; }
  await refreshPoses();
  refreshPlan();
}

function askOperator() {
  return askText("operator-dialog", "operator-name", "operator-ok", "operator-no", S.operator);
}

function setOperator(name) {
  S.operator = name;
  store("armcal.operator", name);
  const login = S.me ? S.me.login : "–";
  $("operator").textContent = name && name !== login ? `${login} (${name})` : login;
  $("operator").setAttribute("data-login", login);
}

async function captureAt(hole) {
  const s = suggested();
  const height = s ? s.height_mm : (S.heightChoice === "auto" ? null : Number(S.heightChoice));
  if (height === null) { message("error", "no reading from the arm: the height cannot be read from the tip"); return; }
  await capture({ hole, height_mm: height, elbow: s ? s.elbow : null });
}

async function captureSuggested() {
  const s = suggested();
  if (s) await capture(s);
}

async function capture(tag) {
  if (S.pending) return;
  if (!(await whoIsIt())) { message("", "no operator: nothing captured"); return; }
  const id = `${Date.now().toString(36)}-${Math.random().toString(36).slice(2, 10)}`;
  const purpose = S.verify ? "verification" : "calibration";
  S.pending = { id, tag };
  ring("likely-ring", null);
  refreshTag();
  message("busy", `settling: hold the tip still in ${tag.hole} at ${tag.height_mm} mm (${purpose})…`);
  const body = { hole: tag.hole, height_mm: Number(tag.height_mm), purpose, operator: S.operator, capture_id: id };
  if (tag.elbow) body.elbow = tag.elbow;
  const res = await api("/api/capture", body);
  S.pending = null;
  $("settle").firstElementChild.style.width = "0";
  $("settle-text").textContent = "";
  refreshTag();
  if (res.ok) {
    const r = res.body, p = r.pose;
    const counted = p.purpose === "verification"
      ? `${r.verification_count} verification poses stored`
      : `${r.pose_count} stored${r.calibration_possible ? ", a calibration is possible" : ""}`;
    message("ok", `stored pose ${p.id}${p.forced ? " (forced)" : ""}: ${p.hole} at ${p.height_mm} mm, elbow ${p.elbow}` +
      `${p.purpose === "verification" ? " (verification)" : ""} — tip ${fmt(r.distance_mm, 1)} mm from the hole, ` +
      `${r.model} model; ${r.session_poses} in this session, ${counted}`);
    await refreshPoses();
    refreshPlan();
    return;
  }
  const e = (res.body && res.body.error) || {};
  if (e.reason === "cancelled") { message("cancelled", "cancelled: nothing stored"); return; }
  message(e.refused ? "refused" : "error", `${e.refused ? "refused" : "error"}: ${e.message || `HTTP ${res.status}`}`);
  if (e.likely && e.likely.hole) ring("likely-ring", e.likely.hole);
}

async function cancel() {
  if (!S.pending) return;
  await api("/api/cancel", { capture_id: S.pending.id });
}

// ------------------------------------------------------------------ plan and readiness

async function refreshPlan() {
  const res = await api("/api/plan?n=8");
  if (!res.ok) { $("advice").textContent = (res.body.error || {}).message || "no plan"; return; }
  S.plan = res.body;
  const p = S.plan, rd = p.readiness;
  const list = $("plan");
  list.replaceChildren(...p.plan.map((q) => el("li", { "data-hole": q.hole },
    `${q.hole} ${q.height_mm} ${q.elbow} → ${fmt(q.predicted_max_u_mm, 3)} mm`)));
  const counted = Math.min(rd.n_poses, rd.n_locations ?? rd.n_poses);
  $("poses-text").textContent = `${counted} / ${rd.needed}` + (counted < rd.n_poses ? ` (${rd.n_poses} poses)` : "");
  const pf = Math.min(1, counted / rd.needed);
  $("poses-bar").firstElementChild.style.width = `${(pf * 100).toFixed(0)}%`;
  $("poses-bar").classList.toggle("full", rd.ok);
  $("readiness-text").textContent = rd.reason;
  let goal = null;
  if (p.good_enough_at === 0) goal = p.current_max_u_mm;
  else if (p.good_enough_at !== null && p.good_enough_at <= p.plan.length) goal = p.plan[p.good_enough_at - 1].predicted_max_u_mm;
  else if (p.plan.length) goal = p.plan[p.plan.length - 1].predicted_max_u_mm;
  const uf = goal === null ? 0 : Math.min(1, goal / p.current_max_u_mm);
  $("u-bar").firstElementChild.style.width = `${(uf * 100).toFixed(0)}%`;
  $("u-bar").classList.toggle("full", p.good_enough_at === 0);
  $("u-text").textContent = `${fmt(p.current_max_u_mm, 3)} mm` + (goal !== null && p.good_enough_at !== 0 ? ` → ${fmt(goal, 3)} mm` : "");
  $("advice").textContent = p.advice;
  paintSlots();
}

async function refreshPoses() {
  const res = await api("/api/slots");
  if (res.ok) { S.slots = res.body.slots; paintSlots(); refreshTag(); }
  if (!$("lab-view").hidden) refreshLab();
}

// ------------------------------------------------------------------ the lab

function posesQuery(cursor) {
  // newest first, a page at a time: the lab shows the first page and fetches the next when asked
  const q = new URLSearchParams({ order: "newest", limit: "200" });
  if ($("f-session").value) q.set("session", $("f-session").value);
  if ($("f-purpose").value) q.set("purpose", $("f-purpose").value);
  q.set("excluded", $("f-excluded").value);
  if (cursor !== null && cursor !== undefined) q.set("cursor", cursor);
  return `/api/poses?${q}`;
}

function poseRows(poses) {
  return poses.map((p) => el("tr", { class: p.excluded ? "excluded" : "", "data-pose": p.id },
      el("td", {}, p.id), el("td", {}, (p.created_utc || "").slice(5, 19).replace("T", " ")), el("td", {}, p.session_id ?? "–"),
      el("td", {}, p.operator || "–"), el("td", {}, p.hole || "–"), el("td", {}, p.height_mm ?? "–"), el("td", {}, p.elbow || "–"),
      el("td", {}, p.purpose), el("td", {}, p.forced ? "forced" : p.status || ""),
      el("td", {}, p.excluded ? `excluded: ${p.excluded_reason || ""}` : ""),
      el("td", {}, poseButton(p))));
}

function showPosesCount(shown, total) {
  $("poses-count").textContent = shown < total ? `${shown} of ${total} pose(s)` : `${total} pose(s)`;
  $("poses-more").hidden = S.posesNext === null;
}

async function morePoses() {
  if (S.posesNext === null) return;
  const res = await api(posesQuery(S.posesNext));
  if (!res.ok) return;
  S.posesNext = res.body.next_cursor;
  $("poses-table").tBodies[0].append(...poseRows(res.body.poses));
  showPosesCount($("poses-table").tBodies[0].rows.length, res.body.total);
}

async function refreshLab() {
  const [poses, sessions, cals, trend] = await Promise.all([
    api(posesQuery(null)), api("/api/sessions?order=newest&limit=200"), api("/api/calibrations?order=newest&limit=200"),
    api("/api/trend")]);
  if (sessions.ok) {
    const sel = $("f-session"), keep = sel.value;
    sel.replaceChildren(el("option", { value: "" }, "all"), ...sessions.body.sessions.map((s) =>
      el("option", { value: s.id }, `${s.id} · ${s.operator || "–"} · ${s.source} · ${(s.started_utc || "").slice(0, 16)}`)));
    sel.value = keep;
  }
  if (poses.ok) {
    S.posesNext = poses.body.next_cursor;
    $("poses-table").tBodies[0].replaceChildren(...poseRows(poses.body.poses));
    showPosesCount(poses.body.count, poses.body.total);
  }
  if (cals.ok) {
    const rows = cals.body.calibrations.map((c) => {
      const v = c.last_verification;
      const link = el("a", { href: `/certificate/${Number(c.id)}`, target: "_blank", rel: "noopener" }, "open");
      return el("tr", { class: c.active ? "active" : "", "data-calibration": c.id },
        el("td", {}, c.active ? "●" : ""), el("td", {}, c.id), el("td", {}, (c.created_utc || "").slice(0, 16).replace("T", " ")),
        el("td", {}, `${c.method} ${c.params}`), el("td", {}, c.n_poses),
        el("td", {}, c.holdout_sum_rms_m === null ? "–" : fmt(c.holdout_sum_rms_m * 1000, 3)),
        el("td", {}, v ? fmt(v.e_max_mm, 2) : "–"), el("td", {}, v ? fmt(v.l_max_mm, 2) : "–"),
        el("td", { class: verificationClass(v) }, verificationWords(v)),
        el("td", {}, link), el("td", {}, releaseCell(c)), el("td", { class: "small reason" }, c.promotion_reason || ""));
    });
    $("cals-table").tBodies[0].replaceChildren(...rows);
  }
  if (trend.ok) drawTrend(trend.body);
}

// a verification's result in words: its ISO 14253-1 decision and U when it has one (checks.js: the rest of it)
function verificationWords(v) {
  if (!v) return "not verified";
  if (!v.decision) return v.passed ? "passed" : "failed";
  return `${v.decision.replace(/_/g, " ")} (U ${fmt(v.U_mm, 3)} mm, k = 2)`;
}

function verificationClass(v) {
  if (!v) return "";
  if (!v.decision) return v.passed ? "pass" : "fail";
  return { conforms: "pass", does_not_conform: "fail" }[v.decision] || "";
}

function niceStep(raw) {
  const p = Math.pow(10, Math.floor(Math.log10(raw)));
  for (const m of [1, 2, 2.5, 5, 10]) if (m * p >= raw) return m * p;
  return 10 * p;
}

function releaseCell(c) {
  if (c.released_utc && !c.revoked_utc) return `${c.released_by} ${(c.released_utc || "").slice(0, 10)}`;
  if (!S.me || !S.me.may_release) return c.revoked_utc ? `revoked by ${c.revoked_by}` : "–";
  const b = el("button", { type: "button", class: "small-button", "data-testid": "release" }, "release…");
  b.addEventListener("click", () => releaseCalibration(c));
  return b;
}

async function releaseCalibration(c) {
  $("reason-title").textContent = `Release calibration ${c.id} (${c.method} ${c.params})`;
  $("reason-help").textContent = `Put it in service as ${S.me.login}: it becomes the active calibration. Why?`;
  const reason = await askText("reason-dialog", "reason-text", "reason-ok", "reason-no", "");
  if (!reason) return;
  const res = await api(`/api/calibrations/${Number(c.id)}/release`, { reason });
  $("cals-note").textContent = res.ok ? `calibration ${c.id} released by ${res.body.released_by}`
    : `not released: ${(res.body.error || {}).message || res.status}`;
  refreshLab();
}

function poseButton(p) {
  const b = el("button", { type: "button", class: "small-button", "data-testid": p.excluded ? "include" : "exclude" },
               p.excluded ? "include…" : "exclude…");
  b.addEventListener("click", () => changePose(p));
  return b;
}

function drawTrend(t) {
  const svg = $("trend");
  const W = svg.clientWidth || 500, H = svg.clientHeight || 220, L = 44, R = 10, T = 20, B = 40;
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  svg.replaceChildren();
  const series = [
    { cls: "rms", name: "held-out ΣRMS", pts: t.calibrations.filter((c) => c.holdout_sum_rms_mm !== null).map((c) => [c.created_utc, c.holdout_sum_rms_mm]) },
    { cls: "e", name: "E max", pts: t.verifications.filter((v) => v.calibration_id !== null && v.e_max_mm !== null).map((v) => [v.created_utc, v.e_max_mm]) },
    { cls: "l", name: "L max", pts: t.verifications.filter((v) => v.calibration_id !== null && v.l_max_mm !== null).map((v) => [v.created_utc, v.l_max_mm]) },
  ];
  const all = series.flatMap((s) => s.pts);
  if (!all.length) {
    const tx = sv("text", { class: "axis", x: W / 2, y: H / 2, "text-anchor": "middle" });
    tx.textContent = "no calibration yet";
    svg.append(tx);
    return;
  }
  const times = all.map((p) => Date.parse(p[0]));
  let t0 = Math.min(...times), t1 = Math.max(...times);
  if (t1 - t0 < 1000) { t0 -= 60000; t1 += 60000; }
  const top = Math.max(...all.map((p) => p[1])) || 1;
  const step = niceStep(top / 4);
  const ymax = Math.ceil((top * 1.05) / step) * step;
  const X = (tm) => L + ((Date.parse(tm) - t0) / (t1 - t0)) * (W - L - R);
  const Y = (v) => T + (1 - v / ymax) * (H - T - B);
  for (let v = 0; v <= ymax + step / 2; v += step) {
    const y = Y(v);
    svg.append(sv("line", { class: "grid", x1: L, x2: W - R, y1: y, y2: y }));
    const tx = sv("text", { class: "axis", x: L - 4, y: y + 4, "text-anchor": "end" });
    tx.textContent = step < 0.1 ? v.toFixed(2) : step < 1 ? v.toFixed(1) : v.toFixed(0);
    svg.append(tx);
  }
  const mm = sv("text", { class: "axis", x: L - 4, y: 10, "text-anchor": "end" });
  mm.textContent = "mm";
  svg.append(mm);
  for (const [tm, anchor] of [[t0, "start"], [t1, "end"]]) {
    const tx = sv("text", { class: "axis", x: anchor === "start" ? L : W - R, y: H - B + 16, "text-anchor": anchor });
    tx.textContent = new Date(tm).toISOString().slice(0, 16).replace("T", " ");
    svg.append(tx);
  }
  let lx = L;
  for (const s of series) {
    const pts = s.pts.slice().sort((a, b) => Date.parse(a[0]) - Date.parse(b[0]));
    if (pts.length > 1) svg.append(sv("polyline", { class: `s-${s.cls}`, points: pts.map((p) => `${X(p[0])},${Y(p[1])}`).join(" ") }));
    for (const p of pts) svg.append(sv("circle", { class: `p-${s.cls}`, cx: X(p[0]), cy: Y(p[1]), r: 3.5 }));
    svg.append(sv("rect", { class: `p-${s.cls}`, x: lx, y: H - 14, width: 10, height: 10 }));
    const tx = sv("text", { class: "axis", x: lx + 14, y: H - 5 });
    tx.textContent = s.name;
    svg.append(tx);
    lx += 110;
  }
}

// ------------------------------------------------------------------ wiring

function showView(name) {
  for (const b of document.querySelectorAll(".tab")) b.classList.toggle("active", b.dataset.view === name);
  $("station-view").hidden = name !== "station";
  $("lab-view").hidden = name !== "lab";
  if (name === "lab") refreshLab();
  history.replaceState(null, "", name === "lab" ? "/lab" : "/");
}

function wire() {
  for (const b of document.querySelectorAll(".tab")) b.addEventListener("click", () => showView(b.dataset.view));
  $("capture").addEventListener("click", (ev) => { ev.preventDefault(); captureSuggested(); });
  $("cancel").addEventListener("click", (ev) => { ev.preventDefault(); cancel(); });
  for (const b of document.querySelectorAll(".mode-btn")) {
    b.addEventListener("click", () => { setMode(b.dataset.mode); b.blur(); });
  }
  $("large").addEventListener("click", () => { setLarge(!document.body.classList.contains("large")); $("large").blur(); });
  $("operator").addEventListener("click", async () => { const n = await askOperator(); if (n) setOperator(n); });
  for (const id of ["f-session", "f-purpose", "f-excluded"]) $(id).addEventListener("change", refreshLab);
  $("poses-more").addEventListener("click", morePoses);
  document.addEventListener("keydown", (ev) => {
    if (!$("operator-dialog").hidden || !$("reason-dialog").hidden || $("station-view").hidden) return;
    const t = ev.target;
    if (t && (t.tagName === "INPUT" || t.tagName === "SELECT" || t.tagName === "TEXTAREA")) return;
    if (ev.key === "Escape") { ev.preventDefault(); cancel(); return; }
    if (ev.key === " " || ev.key === "Enter") { ev.preventDefault(); captureSuggested(); }
  });
}

// verification mode: the whole panel says so (a banner, the button's words, its colour), not a checkbox
function setMode(mode) {
  S.verify = mode === "verification";
  document.body.classList.toggle("verify", S.verify);
  document.body.setAttribute("data-mode", mode);
  for (const b of document.querySelectorAll(".mode-btn")) {
    b.classList.toggle("active", b.dataset.mode === mode);
    b.setAttribute("aria-pressed", String(b.dataset.mode === mode));
  }
  $("mode-banner").hidden = !S.verify;
  refreshTag();
}

function setLarge(on) {
  document.body.classList.toggle("large", on);
  $("large").setAttribute("aria-pressed", String(on));
  store("armcal.large", on ? "1" : null);
}

// what the station holds at one slot (hole, height, elbow): its non-excluded poses by purpose (/api/slots)
function slotHolds(hole, height, elbow) {
  for (const s of S.slots) {
    if (s.hole === hole && Number(s.height_mm) === Number(height) && s.elbow === elbow) {
      return { calibration: s.calibration, verification: s.verification };
    }
  }
  return { calibration: 0, verification: 0 };
}

// a verification pose on a slot a calibration pose holds tests the fit where it was fitted: say so
function refreshSlotWarning(s) {
  const w = $("slot-warning");
  const held = S.verify && s ? slotHolds(s.hole, s.height_mm, s.elbow).calibration : 0;
  w.hidden = held === 0;
  w.textContent = held ? `${s.hole} ${s.height_mm} ${s.elbow} holds ${held} calibration pose${held > 1 ? "s" : ""}: ` +
    "a verification pose here judges the fit where it was fitted; choose a slot of its own" : "";
  w.setAttribute("data-slot", held ? `${s.hole} ${s.height_mm} ${s.elbow}` : "");
}

function heightButtons() {
  const group = document.querySelector(".heights");
  for (const h of S.station.heights_mm) group.append(el("button", { type: "button", class: "height", "data-height": h }, `${h}`));
  for (const b of group.querySelectorAll("button")) {
    b.addEventListener("click", () => {
      S.heightChoice = b.dataset.height;
      for (const o of group.querySelectorAll("button")) o.classList.toggle("active", o === b);
      b.blur();
      refreshTag();
    });
  }
}

async function main() {
  wire();
  const me = await api("/api/me");
  if (me.ok) S.me = me.body;
  setOperator(stored("armcal.operator"));
  setLarge(stored("armcal.large") === "1");
  const res = await api("/api/station");
  if (!res.ok) { message("error", "the console cannot read the station"); return; }
  S.station = res.body;
  heightButtons();
  drawPlate();
  message("", "rest the tip in a hole: the tag follows the tip; capture it, or click the hole it is in");
  connectEvents();
  setInterval(watchStale, 250);
  await refreshPoses();
  refreshPlan();
  if (location.pathname === "/lab") showView("lab");
}

main();
