"use strict";
// Verification on the console, apart from app.js: the banner when an interim check is out of
// control, the check's button and the control chart on the lab page (GET /api/checks, POST
// /api/check), and the seating of the tip in a calibrated bar's end (POST /api/seat).

(() => {
  const TOKEN = document.querySelector('meta[name="armcal-token"]').content;
  const $ = (id) => document.getElementById(id);
  const NS = "http://www.w3.org/2000/svg";
  const sv = (tag, attrs) => {
    const e = document.createElementNS(NS, tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    return e;
  };

  async function call(path, body) {
    const opts = body === undefined ? {} : {
      method: "POST", body: JSON.stringify(body),
      headers: { "content-type": "application/json", "x-armcal-token": TOKEN } };
    const r = await fetch(path, opts);
    let data = null;
    try { data = await r.json(); } catch (e) { data = null; }
    return { ok: r.ok, body: data };
  }

  function showBanner(lines) {
    const b = $("check-banner");
    b.hidden = !lines.length;
    b.textContent = lines.length
      ? `Interim check OUT OF CONTROL: ${lines.join("; ")}. A person decides on recalibration.` : "";
  }

  function drawChart(checks, svgId = "checks-chart") {
    const svg = $(svgId);
    const W = svg.clientWidth || 500, H = svg.clientHeight || 200, L = 44, R = 10, T = 14, B = 24;
    svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
    svg.replaceChildren();
    if (!checks.length) {
      const tx = sv("text", { class: "axis", x: W / 2, y: H / 2, "text-anchor": "middle" });
      tx.textContent = "no interim check with the calibration in service";
      svg.append(tx);
      return;
    }
    const v = checks.map((c) => c.verdict);
    const ref = v.filter((x) => x.limits).pop();
    const ys = v.map((x) => x.value_mm).concat(ref ? [ref.ucl_mm, ref.lcl_mm, ref.ewma_ucl_mm] : []);
    const top = Math.max(...ys) * 1.1 || 1, bottom = Math.min(0, ...ys);
    const X = (i) => L + (checks.length === 1 ? 0.5 : i / (checks.length - 1)) * (W - L - R);
    const Y = (y) => T + (1 - (y - bottom) / (top - bottom)) * (H - T - B);
    if (ref) {
      for (const [y, cls] of [[ref.ucl_mm, "limit"], [ref.lcl_mm, "limit"], [ref.centre_mm, "centre"],
                              [ref.ewma_ucl_mm, "ewma-limit"], [ref.ewma_lcl_mm, "ewma-limit"]]) {
        svg.append(sv("line", { class: `chk-${cls}`, x1: L, x2: W - R, y1: Y(y), y2: Y(y) }));
      }
      const e = v.map((x, i) => [i, x]).filter(([, x]) => x.limits);
      svg.append(sv("polyline", { class: "chk-ewma", points: e.map(([i, x]) => `${X(i)},${Y(x.ewma_mm)}`).join(" ") }));
    }
    svg.append(sv("polyline", { class: "chk-value", points: v.map((x, i) => `${X(i)},${Y(x.value_mm)}`).join(" ") }));
    v.forEach((x, i) => svg.append(sv("circle", {
      class: x.in_control ? "chk-in" : "chk-out", cx: X(i), cy: Y(x.value_mm), r: x.in_control ? 3 : 5,
      "data-testid": x.in_control ? "check-in" : "check-out" })));
    const mm = sv("text", { class: "axis", x: L - 4, y: 10, "text-anchor": "end" });
    mm.textContent = "mm";
    svg.append(mm);
  }

  function showBars(bars) {
    $("seat-row").hidden = !bars.length;
    $("bar-check-row").hidden = !bars.length;
    const sel = $("seat-artefact");
    if (!bars.length || sel.options.length) return;
    for (const b of bars) sel.append(new Option(`${b.name} (${b.length_mm} mm)`, b.name));
    const positions = () => {
      const bar = bars.find((b) => b.name === sel.value) || bars[0];
      $("seat-position").replaceChildren(...bar.positions.map((p) => new Option(p, p)));
    };
    sel.addEventListener("change", positions);
    positions();
  }

  async function seat() {
    const out = $("seat-result");
    let operator = null;
    try { operator = localStorage.getItem("armcal.operator"); } catch (e) { operator = null; }
    out.textContent = "seating: hold the tip still in the end…";
    const body = { artefact: $("seat-artefact").value, position: $("seat-position").value, end: $("seat-end").value };
    if (operator) body.operator = operator;
    const res = await call("/api/seat", body);
    out.textContent = res.ok ? `stored pose ${res.body.pose.id}: ${body.artefact} in ${body.position}, end ${body.end} `
      + `(${res.body.distance_mm.toFixed(1)} mm from the drawn end)`
      : (res.body && res.body.error ? res.body.error.message : "the seating was not stored");
    out.className = res.ok ? "small pass" : "small fail";
  }

  async function refresh() {
    const res = await call("/api/checks");
    if (!res.ok || !res.body) return;
    showBanner(res.body.out_of_control);
    showBars(res.body.artefacts || []);
    const where = res.body.locations.map((l) => `${l.hole} @ ${l.height_mm} mm`).join(", ");
    $("check-where").textContent = `check locations: ${where} (take them as verification poses, then run the check)`;
    drawChart(res.body.checks);
    if ((res.body.artefacts || []).length) drawChart(res.body.bar_checks || [], "bar-checks-chart");
  }

  async function runCheck(body) {
    const out = $("check-result");
    out.textContent = "checking…";
    const res = await call("/api/check", body);
    if (!res.ok) {
      out.textContent = res.body && res.body.error ? res.body.error.message : "the check could not run";
      out.className = "small fail";
      return;
    }
    out.textContent = res.body.verdict.words;
    out.className = res.body.verdict.in_control ? "small pass" : "small fail";
    refresh();
  }

  document.addEventListener("DOMContentLoaded", () => {
    $("run-check").addEventListener("click", () => runCheck({}));
    $("run-bar-check").addEventListener("click", () => runCheck({ artefact: $("seat-artefact").value }));
    $("seat").addEventListener("click", seat);
    refresh();
    setInterval(refresh, 30000);
  });
})();
