// tasai live view: applies the server's snapshot and messages (server-sent events) and redraws with Plotly.
"use strict";
(function () {
  const S = { points: [], queue: [], batch: { points: [] }, posterior: [], params: {}, decision: {}, status: {},
              map: null, final: null, window: null, colours: {}, symbols: {}, run_id: null };
  // what a test reads: when each point reached the screen (epoch ms), the first full render, message count
  // (and, per point, when the server read it and when its message arrived here, to split the latency)
  const view = window.tasaiView = { shownAt: {}, seenAt: {}, recvAt: {}, firstRenderMs: null, messages: 0,
                                    renders: 0, connected: false };
  let pending = [];           // seqs of points applied but not yet drawn
  let dirty = false;
  const stale = { map: true, post: true, params: true };   // which plots need a redraw
  const $ = (id) => document.getElementById(id);
  const now = () => performance.timeOrigin + performance.now();
  const fmt = (v, d = 4) => (v === null || v === undefined || !isFinite(v)) ? "-" :
    (Math.abs(v) >= 1e4 || (Math.abs(v) < 1e-3 && v !== 0) ? Number(v).toExponential(2) : Number(v).toPrecision(d));
  const hours = (s) => (s / 3600).toFixed(2) + " h";

  function apply(m) {
    view.messages += 1;
    switch (m.type) {
      case "snapshot":
        S.points = m.points; S.queue = m.queue; S.posterior = m.posterior; S.params = m.params || {};
        S.decision = m.decision || {}; S.status = m.status || {}; S.map = m.map; S.final = m.final;
        S.window = m.window; S.colours = m.phase_colours || {}; S.symbols = m.phase_symbols || {};
        S.run_id = m.run_id; S.batch = m.batch || { points: [] };
        pending = pending.concat(m.points.map((p) => p.seq));
        break;
      case "point": S.points.push(m.point); S.queue = m.queue; S.batch = m.batch || S.batch; S.status = m.status;
        pending.push(m.point.seq);
        view.seenAt[m.point.seq] = 1000 * m.seen; view.recvAt[m.point.seq] = now(); stale.map = true; break;
      case "queue": S.queue = m.queue; S.batch = m.batch || S.batch; S.decision = m.decision; S.status = m.status;
        stale.map = true; break;
      case "decision": S.decision = m.decision; break;
      case "posterior": S.posterior = S.posterior.concat(m.posterior); S.params = m.params; S.decision = m.decision;
        S.status = m.status; stale.post = stale.params = true; break;
      case "final": S.final = m.final; S.params = m.params; S.status = m.status; stale.post = stale.params = true; break;
      case "status": S.status = m.status; break;
      case "map": S.map = m.map; stale.map = true; break;
    }
    if (m.type === "snapshot") stale.map = stale.post = stale.params = true;
    if (!dirty) { dirty = true; requestAnimationFrame(render); }
  }

  const axisH = { title: { text: "H (r.l.u. along the cut)" }, zeroline: false };
  const axisE = { title: { text: "E (meV)" }, zeroline: false };

  // the measured points are coloured by their measured intensity on the map's own colour axis (log10 I): a
  // point that agrees with the prediction blends into the map; the phase is the marker shape
  const LOG_FLOOR = 1e-3;
  const logI = (v) => (v === null || v === undefined || !isFinite(v)) ? null : Math.log10(Math.max(v, LOG_FLOOR));
  function colourRange() {
    const zs = [];
    if (S.map) for (const row of S.map.z) for (const v of row) if (v !== null) zs.push(v);
    for (const p of S.points) { const v = logI(p.I); if (v !== null) zs.push(v); }
    if (!zs.length) return [0, 1];
    let lo = Infinity, hi = -Infinity;
    for (const v of zs) { if (v < lo) lo = v; if (v > hi) hi = v; }
    return hi > lo ? [lo, hi] : [lo - 0.5, hi + 0.5];
  }

  function mapTraces() {
    const tr = [];
    if (S.map) {
      tr.push({ type: "heatmap", x: S.map.H, y: S.map.E, z: S.map.z, coloraxis: "coloraxis", hoverinfo: "skip",
                name: "map", showlegend: false, opacity: 0.85 });
    }
    const byPhase = {};
    for (const p of S.points) (byPhase[p.phase || "?"] = byPhase[p.phase || "?"] || []).push(p);
    for (const [ph, ps] of Object.entries(byPhase)) {
      tr.push({ type: "scatter", mode: "markers", name: ph, meta: "measured", x: ps.map((p) => p.H), y: ps.map((p) => p.E),
                text: ps.map((p) => `#${p.seq} ${ph}: I=${fmt(p.I)}±${fmt(p.sigma, 2)} counts/s`), hoverinfo: "text+x+y",
                marker: { size: 10, symbol: S.symbols[ph] || "circle", color: ps.map((p) => logI(p.I)),
                          coloraxis: "coloraxis", line: { color: "#ffffff", width: 1.2 } } });
    }
    const probes = S.points.filter((p) => p.probe);
    tr.push({ type: "scatter", mode: "markers", name: "audit probe", meta: "probe", x: probes.map((p) => p.H),
              y: probes.map((p) => p.E), text: probes.map((p) => p.menu_id || "falsification probe"), hoverinfo: "text",
              marker: { size: 18, symbol: "star-open", color: "#ff2fd0", line: { width: 2 } } });
    tr.push({ type: "scatter", mode: "markers", name: "queued", meta: "queued", x: S.queue.map((q) => q.H),
              y: S.queue.map((q) => q.E), text: S.queue.map((q) => q.menu_id ? `queued ${q.menu_id}` : `queued ${q.phase}`),
              hoverinfo: "text",
              marker: { size: 13, symbol: S.queue.map((q) => q.menu_id ? "diamond-open" : "circle-open"),
                        color: "#ff2fd0", line: { width: 2.5, color: "#ff2fd0" } } });
    return tr;
  }

  function posteriorTraces() {
    const models = new Set();
    for (const r of S.posterior) Object.keys(r.posterior).forEach((k) => models.add(k));
    if (S.final) Object.keys(S.final.posterior).forEach((k) => models.add(k));
    return [...models].sort().map((name) => {
      const x = S.posterior.map((r) => r.n), y = S.posterior.map((r) => r.posterior[name] ?? null);
      if (S.final && S.final.n !== null && !(x.length && x[x.length - 1] === S.final.n)) {
        x.push(S.final.n); y.push(S.final.posterior[name] ?? null);
      }
      return { type: "scatter", mode: "lines+markers", name, x, y, marker: { size: 4 } };
    });
  }

  function paramPanels() {
    // |value| with its error bar on a log axis, one panel per unit (meV beside counts/s would share one axis
    // otherwise); a value within one stderr of zero is drawn as an upper bound (a down triangle at the
    // stderr), so it cannot stretch the axis to 1e-11
    const ps = Object.entries((S.params && S.params.params) || {}).filter(([, v]) => v && v.free !== false);
    const units = [...new Set(ps.map(([, v]) => v.unit || ""))];
    const traces = [], layout = { margin: { l: 50, r: 10, t: 8, b: 42 }, uirevision: "q", showlegend: false };
    const gap = 0.08, w = (1 - gap * (units.length - 1)) / Math.max(units.length, 1);
    units.forEach((u, j) => {
      const mine = ps.filter(([, v]) => (v.unit || "") === u);
      const zero = mine.map(([, v]) => v.stderr != null && Math.abs(v.value) < v.stderr);
      const ax = j === 0 ? "" : String(j + 1);
      traces.push({ type: "scatter", mode: "markers", x: mine.map(([k]) => k), xaxis: "x" + ax, yaxis: "y" + ax,
                    y: mine.map(([, v], i) => zero[i] ? v.stderr : Math.abs(v.value)),
                    error_y: { type: "data", array: mine.map(([, v], i) => zero[i] ? 0 : (v.stderr ?? 0)), visible: true,
                               thickness: 1.5, width: 6 },
                    marker: { size: 9, color: "#d62728", symbol: zero.map((z) => z ? "triangle-down" : "circle") },
                    name: u || "dimensionless", meta: u, hoverinfo: "text",
                    hovertext: mine.map(([k, v], i) => `${k} = ${fmt(v.value)} ± ${fmt(v.stderr, 2)} ${u}` +
                                                       (zero[i] ? " (consistent with 0)" : "")) });
      layout["xaxis" + ax] = { domain: [j * (w + gap), j * (w + gap) + w], anchor: "y" + ax, title: { text: u || "(no unit)" } };
      layout["yaxis" + ax] = { type: "log", anchor: "x" + ax };
    });
    return { traces, layout };
  }

  function tables() {
    const st = S.status || {};
    $("run-id").textContent = st.run_id || S.run_id || "-";
    $("phase").textContent = st.phase || "-";
    $("batch").textContent = st.batch ?? "-";
    $("n-points").textContent = String(S.points.length);
    $("budget").textContent = st.budget ?? "-";
    $("beam-time").textContent = st.clock_s !== undefined ?
      `${hours(st.clock_s)} (counting ${hours(st.count_s || 0)}, moving ${hours(st.move_s || 0)})` : "-";
    $("leader").textContent = st.leader || "-";
    $("ratio").textContent = fmt(st.evidence_ratio, 3);
    $("status").dataset.finished = String(!!st.finished);
    $("state").textContent = st.finished ? "finished" : (view.connected ? "live" : "connecting");
    const alive = Object.entries(st.alive || {}).map(([c, up]) => `${c}:${up ? "up" : "DOWN"}`).join(" ");
    $("source").textContent = `source: ${st.source || "-"}` + (alive ? `  hosts: ${alive}` : "") +
      (st.invalid ? `  (${st.invalid} invalid payloads ignored)` : "") + (st.refused ? `  refused: ${st.refused}` : "");
    // posterior: the final figures (summary.json) when the run has ended, else the last batch's
    const last = S.final ? S.final.posterior : (S.posterior.length ? S.posterior[S.posterior.length - 1].posterior : {});
    const tb = $("posterior-table").tBodies[0];
    tb.replaceChildren(...Object.entries(last).sort((a, b) => b[1] - a[1]).map(([k, v]) => {
      const tr = document.createElement("tr");
      if (k === st.leader) tr.className = "lead";
      tr.innerHTML = `<td></td><td></td>`;
      tr.children[0].textContent = k;
      tr.children[1].textContent = fmt(v, 4);
      tr.dataset.model = k; tr.dataset.value = String(v);
      return tr;
    }));
    $("posterior-source").textContent = S.final ? `final (${S.final.source})` :
      (S.posterior.length ? `after ${S.posterior[S.posterior.length - 1].n} measurements` : "");
    $("params-model").textContent = S.params && S.params.model ? `(${S.params.model}, ${S.params.n} points)` : "";
    const pb = $("params-table").tBodies[0];
    pb.replaceChildren(...Object.entries((S.params && S.params.params) || {}).map(([k, v]) => {
      const tr = document.createElement("tr");
      tr.innerHTML = "<td></td><td></td><td></td><td></td>";
      tr.children[0].textContent = k + (v.free === false ? " (fixed)" : "");
      tr.children[1].textContent = fmt(v.value, 4);
      tr.children[2].textContent = v.free === false ? "" : fmt(v.stderr, 2);
      tr.children[3].textContent = v.unit || "";
      tr.children[3].className = "unit";
      tr.dataset.param = k; tr.dataset.value = String(v.value);
      return tr;
    }));
    const d = S.decision || {}, a = d.audit || null;
    const rows = [["batch", d.batch], ["mode", d.mode], ["injected menu ids", (d.injected || d.queued_menu_ids || []).join(", ") || "none"]];
    if (a) {
      rows.push(["auditor", a.auditor + (a.provider ? ` (${a.provider}/${a.model})` : "")]);
      rows.push(["audit choice", `${a.mode}` + ((a.inject_ids || []).length ? `: ${a.inject_ids.join(", ")}` : "")]);
      if (a.fallback) rows.push(["fallback", a.fallback_reason || "yes"]);
      if (a.reason) rows.push(["reason", a.reason]);
    }
    for (const c of d.llm_calls || []) rows.push(["LLM call", (c.role ? c.role + " " : "") +
      `${c.provider}/${c.model} ${c.valid ? "valid" : "INVALID"}` +
      (c.latency_s != null ? ` ${fmt(c.latency_s, 3)} s` : "") + (c.problem ? ` - ${c.problem}` : "")]);
    for (const c of d.llm_calls || []) if (c.role === "decider" && c.rule_choice) rows.push(["rule's choice",
      `${c.rule_choice.mode}` + ((c.rule_choice.inject_ids || []).length ? `: ${c.rule_choice.inject_ids.join(", ")}` : "") +
      (c.agrees_with_rule == null ? "" : (c.agrees_with_rule ? " (the committee chose the same)" : " (the committee chose differently)"))]);
    $("decision-list").replaceChildren(...rows.flatMap(([k, v]) => {
      const dt = document.createElement("dt"), dd = document.createElement("dd");
      dt.textContent = k; dd.textContent = v ?? "-";
      if (k === "reason") dd.className = "reason";
      if (k === "fallback") dd.className = "fallback";
      return [dt, dd];
    }));
    // the current batch, point by point: measured (with its intensity) or waiting for the instrument
    const bp = (S.batch && S.batch.points) || [];
    const nDone = bp.filter((q) => q.measured).length;
    $("queue-title").textContent = S.batch && S.batch.batch !== null && S.batch.batch !== undefined ?
      `batch ${S.batch.batch} (${S.batch.mode || "-"}): ${nDone} of ${bp.length} measured` : "no batch yet";
    $("queue-list").replaceChildren(...bp.map((q) => {
      const li = document.createElement("li");
      li.className = q.measured ? "measured" : "pending";
      li.textContent = `H=${fmt(q.H)} E=${fmt(q.E, 3)} meV ${q.phase || ""}${q.menu_id ? " " + q.menu_id : ""}` +
        (q.measured ? ` - I=${fmt(q.I)}±${fmt(q.sigma, 2)} counts/s` : " - waiting");
      return li;
    }));
  }

  const cfgPlot = { displaylogo: false, responsive: true };
  async function render() {
    dirty = false;
    const drawn = pending; pending = [];
    tables();
    const w = S.window || {};
    $("map-label").textContent = S.map ? `map: ${S.map.label}` : "map: none (no candidate models known to this view)";
    const redraw = { ...stale };
    stale.map = stale.post = stale.params = false;
    await Promise.all([
      !redraw.map ? null : Plotly.react("map", mapTraces(), { margin: { l: 55, r: 10, t: 8, b: 45 }, uirevision: "map",
        xaxis: { ...axisH, range: w.H }, yaxis: { ...axisE, range: w.E },
        coloraxis: { colorscale: "Viridis", cmin: colourRange()[0], cmax: colourRange()[1],
                     colorbar: { title: { text: "log10 I (counts/s)", side: "right" }, thickness: 12 } },
        legend: { orientation: "h", y: -0.15, bgcolor: "#1d2b3a", font: { color: "#ffffff" } } }, cfgPlot),
      !redraw.post ? null : Plotly.react("posterior-plot", posteriorTraces(), { margin: { l: 45, r: 10, t: 8, b: 38 }, uirevision: "p",
        xaxis: { title: { text: "measurements" } }, yaxis: { range: [-0.02, 1.02], title: { text: "P" } } }, cfgPlot),
      !redraw.params ? null : (() => { const pp = paramPanels(); return Plotly.react("params-plot", pp.traces, pp.layout, cfgPlot); })(),
    ]);
    const t = now();
    for (const s of drawn) if (!(s in view.shownAt)) view.shownAt[s] = t;
    view.renders += 1;
    if (view.firstRenderMs === null) view.firstRenderMs = performance.now();
  }

  function connect() {
    const tok = new URLSearchParams(location.search).get("token");
    const es = new EventSource("/events" + (tok ? "?token=" + encodeURIComponent(tok) : ""));
    es.onopen = () => { view.connected = true; };
    es.onmessage = (e) => apply(JSON.parse(e.data));
    es.onerror = () => { view.connected = false; $("state").textContent = S.status.finished ? "finished" : "reconnecting"; };
  }
  connect();
})();
