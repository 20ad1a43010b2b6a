// pservo view: the live run (server-sent events from /api/live) and the runs folder.
// Everything this page loads comes from the server it was opened from (uPlot is vendored).
"use strict";
(function () {
  const token = new URLSearchParams(location.search).get("token") || "";
  const api = (path, extra) => path + (path.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token) + (extra || "");
  const $ = (id) => document.getElementById(id);
  const FIELDS = ["t", "reference", "position", "valve", "p1", "p2", "lateness", "age"];
  const fmt = (x, d) => (x === null || x === undefined || !isFinite(x)) ? "-" : Number(x).toFixed(d);

  // ---- state --------------------------------------------------------------------
  const view = {
    hello: null, end: null, k: 0, lateMax: null, overruns: 0, lateBatch: null,
    raw: null, updates: 0, events: 0, mode: "live", whole: null,
  };
  window.pservoView = view;  // for people poking at it and for the browser test
  function emptyRaw() { const r = {}; FIELDS.forEach((f) => { r[f] = []; }); return r; }
  view.raw = emptyRaw();

  // ---- charts -------------------------------------------------------------------
  const mm = (a) => a.map((x) => (x === null ? null : x * 1e3));
  const bar = (a) => a.map((x) => (x === null ? null : x * 1e-5));
  const specs = [
    { title: "position (mm)", series: [["reference", "#000", [6, 4]], ["position", "#1565c0"]],
      data: (r) => [mm(r.reference), mm(r.position)] },
    { title: "error = reference - position (mm)", series: [["error", "#c62828"]],
      data: (r) => [r.reference.map((x, i) => (x === null || r.position[i] === null) ? null : (x - r.position[i]) * 1e3)] },
    { title: "valve command (V)", series: [["valve", "#2e7d32"]], data: (r) => [r.valve] },
    { title: "pressures (bar, absolute)", series: [["p1", "#6a1b9a"], ["p2", "#ef6c00"]], data: (r) => [bar(r.p1), bar(r.p2)] },
  ];
  const charts = [];
  function width() {
    const w = document.getElementById("charts").clientWidth;
    return Math.max(360, (w > 900 ? w / 2 : w) - 12);
  }
  specs.forEach((spec) => {
    const el = document.createElement("div");
    $("charts").appendChild(el);
    const opts = {
      title: spec.title, width: width(), height: 200, pxAlign: false,
      cursor: { drag: { x: true, y: false } },
      legend: { live: false },  // no DOM work per redraw: the page redraws 25 times a second
      scales: { x: { time: false } },
      axes: [{ label: "t (s)" }, { size: 60 }],
      series: [{ label: "t (s)" }].concat(spec.series.map(([label, stroke, dash]) => ({ label, stroke, width: 1.3, dash, spanGaps: false }))),
    };
    charts.push(new uPlot(opts, [[]].concat(spec.series.map(() => [])), el));
  });
  view.charts = charts;
  window.addEventListener("resize", () => charts.forEach((c) => c.setSize({ width: width(), height: 200 })));

  function lowerBound(a, x) { let lo = 0, hi = a.length; while (lo < hi) { const m = (lo + hi) >> 1; if (a[m] < x) lo = m + 1; else hi = m; } return lo; }
  function slice(r, i0) { const out = {}; FIELDS.forEach((f) => { out[f] = r[f].slice(i0); }); return out; }

  let pending = false, lastStatus = 0;
  function redraw() {
    if (pending) return;
    pending = true;
    requestAnimationFrame(() => {
      pending = false;
      let r;
      if (view.mode === "whole" && view.whole) r = view.whole;
      else {
        const w = Math.max(1, Number($("window").value) || 10);
        const t = view.raw.t;
        r = t.length ? slice(view.raw, lowerBound(t, t[t.length - 1] - w)) : view.raw;
      }
      charts.forEach((c, i) => c.setData([r.t].concat(specs[i].data(r))));
      view.updates += 1;
      const now = performance.now();
      if (now - lastStatus > 200 || view.end) { lastStatus = now; status(); }  // text 5 times a second: layout costs
    });
  }

  // ---- the status line ----------------------------------------------------------
  function phaseAt(k) {
    const ph = (view.hello && view.hello.phases) || [];
    for (const [name, a, b] of ph) if (a <= k && k < b) return name;
    return ph.length ? ph[ph.length - 1][0] : "";
  }
  function put(id, text, cls) {
    const el = $(id);
    if (el.textContent !== text) el.textContent = text;
    if (cls !== undefined && el.className !== cls) el.className = cls;
  }
  function setState(text, cls) { const s = $("state"); s.textContent = text; s.className = "badge " + cls; }
  function status() {
    const h = view.hello;
    if (!h) return;
    put("file", h.file + "  (" + h.kind + (h.ref ? " " + h.ref : "") + ", " + h.controller + ")");
    const t = view.k * h.ts;
    put("phase", "phase " + phaseAt(Math.max(0, view.k - 1)));
    put("clock", "t " + fmt(t, 1) + " / " + fmt(h.duration_s, 1) + " s, left " + fmt(Math.max(0, h.duration_s - t), 1) + " s");
    const r = view.raw, n = r.t.length;
    const lim = h.limits || {};
    if (n) {
      const x = r.position[n - 1], ref = r.reference[n - 1], age = r.age[n - 1];
      if (x !== null && lim.position_min_m !== undefined) {
        const margin = Math.min(x - lim.position_min_m, lim.position_max_m - x);
        put("s-limits", fmt(x * 1e3, 2) + " mm in " + fmt(lim.position_min_m * 1e3, 0) + ".." + fmt(lim.position_max_m * 1e3, 0) + " (margin " + fmt(margin * 1e3, 1) + " mm)",
            "mono" + (margin < 0.01 ? " warn" : ""));
      }
      if (x !== null && ref !== null && lim.max_error_m) {
        const e = Math.abs(ref - x);
        put("s-error", fmt(e * 1e3, 2) + " / " + fmt(lim.max_error_m * 1e3, 0) + " mm", "mono" + (e > 0.5 * lim.max_error_m ? " warn" : ""));
      }
      if (age !== null && lim.watchdog_s) {
        put("s-age", fmt(age * 1e3, 1) + " / " + fmt(lim.watchdog_s * 1e3, 0) + " ms", "mono" + (age > 0.5 * lim.watchdog_s ? " warn" : ""));
      }
    }
    const shown = h.paced ? "" : "none";
    if ($("timing").style.display !== shown) $("timing").style.display = shown;
    if (h.paced) {
      put("t-late", fmt(view.lateBatch === null ? null : view.lateBatch * 1e6, 0) + " / " + fmt(view.lateMax === null ? null : view.lateMax * 1e6, 0) + " us");
      put("t-over", String(view.overruns), "mono" + (view.overruns ? " warn" : ""));
    }
  }

  // ---- the live stream ----------------------------------------------------------
  function onHello(h) {
    if (!view.hello || view.hello.run !== h.run) {
      view.hello = h; view.end = null; view.k = 0; view.lateMax = null; view.overruns = 0; view.lateBatch = null;
      view.raw = emptyRaw(); view.whole = null; view.mode = "live";
      $("whole").disabled = true; $("follow").disabled = true; $("message").textContent = "";
    }
    view.hello = h;
    if (!view.end) { setState("live", "live"); $("stop").disabled = false; }
    redraw();
  }
  function onData(d) {
    if (!view.hello || d.run !== view.hello.run) return;
    FIELDS.forEach((f) => { const a = view.raw[f], b = d.cols[f]; for (let i = 0; i < b.length; i++) a.push(b[i]); });
    view.k = d.k; view.lateMax = d.late_max; view.overruns = d.overruns;
    if (d.late_batch !== null) view.lateBatch = d.late_batch;
    view.events += 1;
    redraw();
  }
  function onEnd(e) {
    if (!view.hello || e.run !== view.hello.run) return;
    view.end = e; view.k = e.samples;
    setState(e.status, e.status);
    $("stop").disabled = true; $("whole").disabled = false;
    $("message").textContent = e.reason || "";
    refreshRuns();
    redraw();
  }
  function connect() {
    const es = new EventSource(api("/api/live"));
    es.addEventListener("hello", (ev) => onHello(JSON.parse(ev.data)));
    es.addEventListener("data", (ev) => onData(JSON.parse(ev.data)));
    es.addEventListener("end", (ev) => onEnd(JSON.parse(ev.data)));
    es.onerror = () => { if (!view.end && view.hello) $("message").textContent = "connection to pservo view lost; retrying"; };
    es.onopen = () => { if (!view.end) $("message").textContent = ""; };
    view.source = es;
  }

  $("stop").addEventListener("click", async () => {
    $("stop").disabled = true;
    const res = await fetch(api("/api/stop"), { method: "POST" });
    const body = await res.json().catch(() => ({}));
    $("message").textContent = res.ok ? "stop sent (Ctrl-C to process " + body.pid + ")" : "stop refused: " + (body.error || res.status);
    view.stopAnswer = { ok: res.ok, body };
  });
  $("window").addEventListener("change", redraw);
  $("whole").addEventListener("click", async () => {
    if (!view.hello) return;
    const res = await fetch(api("/api/runs/" + encodeURIComponent(view.hello.file) + "/signals"));
    if (!res.ok) { $("message").textContent = "cannot read the run file yet"; return; }
    const body = await res.json();
    view.whole = body.cols; view.mode = "whole"; $("follow").disabled = false;
    $("message").textContent = "whole run from its file: " + body.samples + " samples" + (body.step > 1 ? ", every " + body.step + "th shown" : "");
    redraw();
  });
  $("follow").addEventListener("click", () => { view.mode = "live"; $("follow").disabled = true; redraw(); });

  // ---- tabs ---------------------------------------------------------------------
  document.querySelectorAll(".tab").forEach((b) => b.addEventListener("click", () => {
    document.querySelectorAll(".tab").forEach((x) => x.classList.toggle("active", x === b));
    document.querySelectorAll(".panel").forEach((p) => p.classList.toggle("hidden", p.id !== b.dataset.tab));
    if (b.dataset.tab === "runs") refreshRuns();
    else charts.forEach((c) => c.setSize({ width: width(), height: 200 }));
  }));

  // ---- the runs folder ----------------------------------------------------------
  const selected = new Set();
  function cell(tr, text, cls) { const td = document.createElement("td"); td.textContent = text; if (cls) td.className = cls; tr.appendChild(td); return td; }
  async function refreshRuns() {
    const res = await fetch(api("/api/runs"));
    if (!res.ok) return;
    const rows = await res.json();
    view.runs = rows;
    const tb = document.querySelector("#runs-table tbody");
    tb.textContent = "";
    rows.forEach((r) => {
      const tr = document.createElement("tr");
      tr.dataset.name = r.name;
      if (selected.has(r.name)) tr.classList.add("selected");
      const cb = document.createElement("input"); cb.type = "checkbox"; cb.checked = selected.has(r.name);
      cb.addEventListener("change", () => { if (cb.checked) selected.add(r.name); else selected.delete(r.name); tr.classList.toggle("selected", cb.checked); $("report-btn").disabled = !selected.size; });
      const td0 = document.createElement("td"); td0.appendChild(cb); tr.appendChild(td0);
      const a = document.createElement("a"); a.className = "file"; a.textContent = r.name; a.addEventListener("click", () => detail(r));
      const td1 = document.createElement("td"); td1.appendChild(a); tr.appendChild(td1);
      cell(tr, r.kind || "?"); cell(tr, r.ref || ""); cell(tr, r.controller || ""); cell(tr, r.plant || "");
      const st = cell(tr, r.status + (r.status === "interrupted" ? " (writer died)" : ""), "status-" + r.status);
      if (r.reason) st.title = r.reason;
      cell(tr, r.ise === null || r.ise === undefined ? "-" : Number(r.ise).toPrecision(3), "num");
      cell(tr, r.duration === null || r.duration === undefined ? "-" : Number(r.duration).toFixed(2), "num");
      cell(tr, (r.started || "").replace("T", " ").replace("Z", ""));
      tb.appendChild(tr);
    });
    $("runs-count").textContent = rows.length + " run file(s)";
    $("report-btn").disabled = !selected.size;
  }
  $("refresh").addEventListener("click", refreshRuns);
  $("report-btn").addEventListener("click", async () => {
    const q = Array.from(selected).map((n) => "run=" + encodeURIComponent(n)).join("&");
    const res = await fetch(api("/api/report?" + q));
    const box = $("report"); box.textContent = "";
    const body = await res.json();
    if (!res.ok) { box.textContent = body.error || "report failed"; return; }
    body.forEach((t) => {
      const h = document.createElement("h3"); h.textContent = t.title; box.appendChild(h);
      const table = document.createElement("table"); table.className = "grid report";
      const hr = document.createElement("tr"); t.columns.forEach((c) => { const th = document.createElement("th"); th.textContent = c; hr.appendChild(th); });
      table.appendChild(hr);
      t.rows.forEach((row) => { const tr = document.createElement("tr"); row.forEach((c, i) => cell(tr, String(c), i ? "num" : "")); table.appendChild(tr); });
      box.appendChild(table);
    });
  });
  async function detail(r) {
    $("detail").classList.remove("hidden");
    $("detail-name").textContent = r.name;
    const base = "/api/runs/" + encodeURIComponent(r.name);
    const dl = $("downloads"); dl.textContent = "download: ";
    [["run file (.h5)", "/file"], ["csv", "/export/csv"], ["events csv", "/export/events.csv"], ["mat", "/export/mat"]].forEach(([label, p]) => {
      const a = document.createElement("a"); a.href = api(base + p); a.textContent = label; a.setAttribute("download", ""); dl.appendChild(a); dl.appendChild(document.createTextNode("  "));
    });
    $("figure").src = api(base + "/figure.png");
    const tb = document.querySelector("#meta tbody"); tb.textContent = "";
    const res = await fetch(api(base + "/meta"));
    if (!res.ok) { const tr = document.createElement("tr"); cell(tr, "metadata: " + ((await res.json()).error || res.status)); tb.appendChild(tr); return; }
    const body = await res.json();
    Object.entries(body.metadata).forEach(([k, v]) => { const tr = document.createElement("tr"); cell(tr, k); cell(tr, v); tb.appendChild(tr); });
  }

  fetch(api("/api/status")).then((r) => r.json()).then((s) => { $("folder").textContent = "runs folder " + s.runs_dir; }).catch(() => {});
  connect();
})();
