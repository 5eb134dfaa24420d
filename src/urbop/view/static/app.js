// The urbop live view: one WebSocket for everything; a frame is drawn, then acknowledged
// ("drawn"), and the server sends the next one only after that, so a slow page sees fewer
// frames instead of a queue. STOP is the only request that acts (POST /stop).
"use strict";
(() => {
  const $ = (id) => document.getElementById(id);
  const view = window.urbopView = { framesShown: 0, samples: 0, lastT: null, outcome: null, kind: "", meta: {},
    chartDraws: 0, stateUpdates: 0, updates: 0 };
  const deg = 180 / Math.PI;
  let pos, tilt, plate, heat, pendingFrame = null, sweepRows = [], sweepInfo = null, meta = {};

  function setup(hello) {
    meta = view.meta = hello.meta || {};
    view.kind = hello.kind;
    $("kind").textContent = hello.kind;
    $("title").textContent = meta.title || "";
    const maxTilt = meta.max_tilt_deg || null;
    pos = new UPlot.TimeChart($("pos"), { minSpan: 10, series: [
      { label: "x measured", color: "#2563eb" }, { label: "y measured", color: "#16a34a" }] });
    tilt = new UPlot.TimeChart($("tilt"), { minSpan: 1, limits: maxTilt ? [-maxTilt, maxTilt] : null, series: [
      { label: "x commanded", color: "#2563eb", dash: [5, 3] }, { label: "y commanded", color: "#16a34a", dash: [5, 3] },
      { label: "x reported", color: "#1e3a8a" }, { label: "y reported", color: "#14532d" }] });
    plate = new UPlot.PlatePlot($("plate"), meta.plate_mm || [200, 130], meta.setpoint_mm || [0, 0]);
    if (meta.positions_unit) plate.unit = meta.positions_unit;
    heat = new UPlot.HeatMap($("heat"));
    if (hello.kind === "record") $("stop").hidden = true;
    if (hello.kind === "sweep") {
      $("sweep-box").hidden = false; $("camera-box").hidden = true;
      for (const el of document.querySelectorAll(".run-only")) el.hidden = true;
    }
  }

  // A frame is decoded off the main thread (createImageBitmap) and drawn on the next animation
  // frame, with whatever else is due; "drawn" goes back from there (the paint follows in the
  // same frame), and only then does the server send the next frame.
  let frameToDraw = null, detText = "", frameText = "";
  function drawFrame(info, blob) {
    createImageBitmap(blob).then((bmp) => {
      // (A frame not drawn yet, in a hidden page, is replaced unacknowledged: the server then
      // sends one every ACK_TIMEOUT_S only.)
      if (frameToDraw) frameToDraw.bmp.close();
      frameToDraw = { info, bmp };
      schedule();
    }).catch(() => send({ type: "drawn", seq: info.seq }));
  }
  function paintFrame(info, bmp) {
    const c = $("camera"), g = c.getContext("2d");
    if (c.width !== bmp.width || c.height !== bmp.height) { c.width = bmp.width; c.height = bmp.height; }
    g.drawImage(bmp, 0, 0);
    const o = info.overlay || {}, s = info.scale || 1;
    if (o.found && o.u_px !== null) {
      g.strokeStyle = "#22d3ee"; g.lineWidth = 2;
      g.beginPath(); g.arc(o.u_px * s, o.v_px * s, Math.max(2, (o.r_px || 0) * s), 0, 2 * Math.PI); g.stroke();
      g.strokeStyle = "#f43f5e";
      g.beginPath(); g.moveTo(o.u_px * s - 6, o.v_px * s); g.lineTo(o.u_px * s + 6, o.v_px * s);
      g.moveTo(o.u_px * s, o.v_px * s - 6); g.lineTo(o.u_px * s, o.v_px * s + 6); g.stroke();
      detText = `found: centre (${o.u_px.toFixed(1)}, ${o.v_px.toFixed(1)}) px, radius ${(o.r_px || 0).toFixed(1)} px`;
    } else if (o.found === false) detText = `not found: ${o.reason || "no reason given"}`;
    else detText = "no detection for this frame";
    frameText = `${info.width_px}x${info.height_px} shown at ${bmp.width}x${bmp.height}, frame ${info.seq}`;
    bmp.close();
    view.framesShown++;
    send({ type: "drawn", seq: info.seq });
  }
  // The texts under the picture change with every frame: they are set with the state panel, a
  // few times a second, and only when they changed (each change is a re-layout).
  function setText(id, text, cls) {
    const el = $(id);
    if (el.textContent !== text) el.textContent = text;
    if (cls !== undefined && el.className !== cls) el.className = cls;
  }

  const STATE_NAMES = [["t_s", "time (s)"], ["mailbox", "mode"], ["actuator", "arm streaming"], ["controller", "controller"],
    ["camera_hz", "camera (Hz)"], ["arm_hz", "streamer (Hz)"], ["frames", "frames"], ["dropped", "dropped"],
    ["overruns", "overruns"], ["fault", "fault"], ["progress", "progress"], ["speed", "speed"]];
  // The state panel: one row per name, made once; a value cell's text is replaced only when it
  // changed, and a row hidden while it has no value.
  const stateCells = new Map();
  function showState(st) {
    const table = $("state");
    if (!stateCells.size) {
      for (const [k, name] of STATE_NAMES) {
        const tr = table.insertRow(), a = tr.insertCell(), b = tr.insertCell();
        a.textContent = name; tr.hidden = true; stateCells.set(k, { tr, td: b });
      }
    }
    const all = Object.assign({ actuator: meta.actuator, controller: meta.controller }, st);
    for (const [k] of STATE_NAMES) {
      const v = all[k], cell = stateCells.get(k);
      const empty = v === undefined || v === null || v === "";
      if (cell.tr.hidden !== empty) cell.tr.hidden = empty;
      if (empty) continue;
      const text = typeof v === "number" ? UPlot.fmt(Math.round(v * 100) / 100) : String(v);
      if (cell.td.textContent !== text) cell.td.textContent = text;
    }
    if (detText) setText("det", detText, detText.startsWith("found") ? "det found" : detText.startsWith("not") ? "det missing" : "det");
    if (frameText) setText("frame-info", frameText);
    view.stateUpdates++;
  }

  function showSweep() {
    const info = sweepInfo || { params: [] };
    const params = info.params || [];
    $("sweep-count").textContent = `${sweepRows.length} of ${info.trials || "?"} trials`;
    const groups = new Map();
    for (const r of sweepRows) {
      const key = params.map((p) => r[p.key]).join(",");
      if (!groups.has(key)) groups.set(key, { vals: params.map((p) => r[p.key]), rows: [] });
      groups.get(key).rows.push(r);
    }
    const median = (a) => { if (!a.length) return null; const s = [...a].sort((x, y) => x - y); const m = s.length >> 1; return s.length % 2 ? s[m] : (s[m - 1] + s[m]) / 2; };
    const stat = (g) => {
      const settled = g.rows.filter((r) => r.settled === 1 || r.settled === "1" || r.settled === true);
      const times = settled.map((r) => r.settling_time_1cm_s).filter((v) => v !== null && Number.isFinite(v));
      return { n: g.rows.length, settled: settled.length, t: median(times),
               fell: g.rows.filter((r) => r.fell_off === 1 || r.fell_off === "1" || r.fell_off === true).length };
    };
    const shownOf = (p, v) => { const i = (p.values || []).indexOf(v); return i >= 0 && p.shown ? p.shown[i] : v; };
    const head = params.map((p) => `<th>${p.name}${p.unit ? " (" + p.unit + ")" : ""}</th>`).join("");
    const sorted = [...groups.values()].sort((a, b) => { for (let i = 0; i < a.vals.length; i++) if (a.vals[i] !== b.vals[i]) return a.vals[i] - b.vals[i]; return 0; });
    const body = sorted.map((g) => {
      const s = stat(g);
      return `<tr>${g.vals.map((v, i) => `<td>${UPlot.fmt(shownOf(params[i], v))}</td>`).join("")}<td>${s.settled}/${s.n}</td><td>${s.fell}</td><td>${s.t === null ? "-" : s.t.toFixed(2)}</td></tr>`;
    }).join("");
    $("sweep-table").innerHTML = `<tr>${head}<th>settled</th><th>fell off</th><th>settle 1 cm (median, s)</th></tr>${body}`;
    const multi = params.filter((p) => (p.values || []).length >= 2);
    if (multi.length >= 2) {
      const px = multi[0], py = multi[1];
      const lut = new Map();
      for (const g of groups.values()) {
        const i = px.values.indexOf(g.vals[params.indexOf(px)]), j = py.values.indexOf(g.vals[params.indexOf(py)]);
        if (i < 0 || j < 0) continue;
        const k = `${i},${j}`; if (!lut.has(k)) lut.set(k, { rows: [] }); lut.get(k).rows.push(...g.rows);
      }
      heat.draw(px.shown || px.values, py.shown || py.values, (i, j) => {
        const g = lut.get(`${i},${j}`); if (!g) return null;
        const s = stat(g); return { value: s.t, text: s.t === null ? `${s.settled}/${s.n}` : s.t.toFixed(1) };
      }, { xLabel: px.name, yLabel: py.name, title: "median settling to 1 cm" });
    }
  }

  // The browser's drawing is the view's largest CPU cost on the machine that also runs the loop,
  // so everything is drawn on requestAnimationFrame, and only what is due: a new camera frame at
  // once, the plots at most CHART_HZ times a second, the state panel and the texts STATE_HZ
  // times. No animation frame is asked for while nothing changed (an idle page costs nothing).
  const CHART_HZ = 5, STATE_HZ = 4;
  let chartsDirty = false, pendingState = null, lastCharts = -1e9, lastState = -1e9, rafPending = false, timer = null;
  function schedule() {
    if (rafPending) return;
    const now = performance.now();
    let due = frameToDraw ? now : Infinity;
    if (chartsDirty && pos) due = Math.min(due, lastCharts + 1000 / CHART_HZ);
    if (pendingState || (detText && detText !== $("det").textContent)) due = Math.min(due, lastState + 1000 / STATE_HZ);
    if (!Number.isFinite(due)) return;
    if (due > now + 1) {
      if (timer === null) timer = setTimeout(() => { timer = null; schedule(); }, due - now);
      return;
    }
    if (timer !== null) { clearTimeout(timer); timer = null; }
    rafPending = true;
    requestAnimationFrame(render);
  }
  function render() {
    rafPending = false;
    const now = performance.now();
    if (frameToDraw) { const f = frameToDraw; frameToDraw = null; paintFrame(f.info, f.bmp); }
    if (chartsDirty && pos && now >= lastCharts + 1000 / CHART_HZ - 2) {
      chartsDirty = false; lastCharts = now; pos.draw(); tilt.draw(); plate.draw(); view.chartDraws++;
    }
    if (now >= lastState + 1000 / STATE_HZ - 2 && (pendingState || detText !== $("det").textContent)) {
      lastState = now; showState(pendingState || lastStateValues); pendingState = null;
    }
    schedule();
  }
  let lastStateValues = {};

  let ws = null;
  function send(m) { if (ws && ws.readyState === 1) ws.send(JSON.stringify(m)); }

  function onUpdate(u) {
    view.updates++;
    for (const s of u.samples) {
      const [, t, x, y, cx, cy, ax, ay] = s;
      const mm = (v) => v === null ? null : v * 1000, dg = (v) => v === null ? null : v * deg;
      pos.push(t, [mm(x), mm(y)]);
      tilt.push(t, [dg(cx), dg(cy), dg(ax), dg(ay)]);
      plate.push(t, mm(x), mm(y));
      view.samples++; view.lastT = t;
    }
    if (u.samples.length) chartsDirty = true;
    if (u.state && Object.keys(u.state).length) pendingState = lastStateValues = u.state;
    const list = $("events");
    for (const e of u.events) {
      const li = document.createElement("li");
      li.textContent = `${new Date(e.time_unix * 1000).toLocaleTimeString()} ${e.kind}${e.text ? ": " + e.text : ""}`;
      list.prepend(li);
      if (list.childElementCount > 50) list.lastElementChild.remove();
    }
    if (u.sweep_info) sweepInfo = u.sweep_info;
    if (u.sweep.length || u.sweep_info) { sweepRows.push(...u.sweep); showSweep(); }
    const stop = $("stop");
    const disabled = !u.can_stop || u.stop_requested || !!u.outcome;
    if (stop.disabled !== disabled) stop.disabled = disabled;
    if (u.stop_requested && !u.outcome && stop.textContent !== "STOPPING...") stop.textContent = "STOPPING...";
    if (u.outcome && !view.outcome) {
      view.outcome = u.outcome;
      const o = $("outcome"); o.hidden = false; o.textContent = u.outcome.text; o.className = u.outcome.ok ? "" : "bad";
      o.dataset.ok = String(u.outcome.ok);
      stop.textContent = "STOP";
      const c = $("conn"); c.textContent = "ended"; c.className = "pill ended";
    }
    if (u.frame) pendingFrame = u.frame;
    schedule();
  }

  function connect() {
    ws = new WebSocket(`ws://${location.host}/ws`);
    ws.binaryType = "blob";
    ws.onopen = () => { const c = $("conn"); c.textContent = "live"; c.className = "pill live"; };
    ws.onmessage = (ev) => {
      if (typeof ev.data === "string") {
        const m = JSON.parse(ev.data);
        if (m.type === "hello") setup(m); else if (m.type === "update") onUpdate(m);
      } else if (pendingFrame) { const info = pendingFrame; pendingFrame = null; drawFrame(info, ev.data); }
    };
    ws.onclose = () => {
      const c = $("conn");
      if (view.outcome) { c.textContent = "ended (server closed)"; c.className = "pill ended"; }
      else { c.textContent = "connection lost"; c.className = "pill lost"; }
      $("stop").disabled = true;
    };
  }

  $("stop").addEventListener("click", () => {
    const b = $("stop"); b.disabled = true; b.textContent = "STOPPING...";
    fetch("/stop", { method: "POST", headers: { "X-Urbop-Stop": "1" } })
      .then((r) => r.json()).then((j) => { view.stopAnswer = j.result; })
      .catch(() => { view.stopAnswer = "no answer"; });
  });
  connect();
})();
