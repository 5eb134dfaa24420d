// urbop's own small canvas plotting (no library, no network): line charts against time,
// the plate drawing and a heat map. Written for the live view; numbers null/NaN are gaps.
"use strict";
const UPlot = (() => {
  function niceStep(range, target) {
    const raw = range / Math.max(1, target);
    const p = Math.pow(10, Math.floor(Math.log10(raw)));
    const m = raw / p;
    return (m < 1.5 ? 1 : m < 3.5 ? 2 : m < 7.5 ? 5 : 10) * p;
  }
  function ticks(lo, hi, target) {
    const step = niceStep(hi - lo, target);
    const out = [];
    for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
    return out;
  }
  function fmt(v) {
    const a = Math.abs(v);
    return a >= 100 || a === 0 ? v.toFixed(0) : a >= 10 ? v.toFixed(1).replace(/\.0$/, "") : v.toPrecision(2).replace(/\.?0+$/, "");
  }
  const ok = (v) => v !== null && v !== undefined && Number.isFinite(v);

  // A chart of several series against time, the last `windowS` seconds.
  class TimeChart {
    constructor(canvas, opts) {
      this.c = canvas; this.g = canvas.getContext("2d");
      this.series = opts.series;            // [{label, color, dash}]
      this.windowS = opts.windowS || 20;
      this.minSpan = opts.minSpan || 1;     // smallest y span shown (units of the data)
      this.limits = opts.limits || null;    // [lo, hi] drawn as red lines
      this.t = []; this.ys = this.series.map(() => []);
    }
    push(t, values) {
      this.t.push(t); values.forEach((v, k) => this.ys[k].push(v));
      const cut = t - this.windowS * 1.5;
      let n = 0; while (n < this.t.length && this.t[n] < cut) n++;
      if (n > 0) { this.t.splice(0, n); this.ys.forEach((y) => y.splice(0, n)); }
    }
    draw() {
      const g = this.g, W = this.c.width, H = this.c.height, L = 48, R = 10, T = 18, B = 22;
      g.clearRect(0, 0, W, H);
      g.font = "11px sans-serif";
      const tEnd = this.t.length ? this.t[this.t.length - 1] : 0;
      const t0 = Math.max(0, tEnd - this.windowS), t1 = Math.max(t0 + this.windowS, tEnd);
      let lo = Infinity, hi = -Infinity;
      this.ys.forEach((y) => y.forEach((v, i) => { if (ok(v) && this.t[i] >= t0) { lo = Math.min(lo, v); hi = Math.max(hi, v); } }));
      if (!Number.isFinite(lo)) { lo = -this.minSpan / 2; hi = this.minSpan / 2; }
      if (hi - lo < this.minSpan) { const m = (hi + lo) / 2; lo = m - this.minSpan / 2; hi = m + this.minSpan / 2; }
      const pad = (hi - lo) * 0.08; lo -= pad; hi += pad;
      const X = (t) => L + (t - t0) / (t1 - t0) * (W - L - R);
      const Y = (v) => T + (hi - v) / (hi - lo) * (H - T - B);
      g.strokeStyle = "#e5e7eb"; g.fillStyle = "#555"; g.lineWidth = 1;
      g.textAlign = "right"; g.textBaseline = "middle";
      for (const v of ticks(lo, hi, 5)) { g.beginPath(); g.moveTo(L, Y(v)); g.lineTo(W - R, Y(v)); g.stroke(); g.fillText(fmt(v), L - 4, Y(v)); }
      g.textAlign = "center"; g.textBaseline = "top";
      for (const v of ticks(t0, t1, 10)) { g.beginPath(); g.moveTo(X(v), T); g.lineTo(X(v), H - B); g.stroke(); g.fillText(fmt(v) + " s", X(v), H - B + 4); }
      if (this.limits) {
        g.strokeStyle = "#fca5a5";
        for (const v of this.limits) if (v > lo && v < hi) { g.beginPath(); g.moveTo(L, Y(v)); g.lineTo(W - R, Y(v)); g.stroke(); }
      }
      g.save(); g.beginPath(); g.rect(L, T, W - L - R, H - T - B); g.clip();
      this.series.forEach((s, k) => {
        g.strokeStyle = s.color; g.lineWidth = s.width || 1.6; g.setLineDash(s.dash || []);
        g.beginPath(); let pen = false;
        const y = this.ys[k];
        for (let i = 0; i < this.t.length; i++) {
          if (!ok(y[i]) || this.t[i] < t0 - 1) { pen = false; continue; }
          const px = X(this.t[i]), py = Y(y[i]);
          if (pen) g.lineTo(px, py); else { g.moveTo(px, py); pen = true; }
        }
        g.stroke();
      });
      g.restore(); g.setLineDash([]);
      g.textAlign = "left"; g.textBaseline = "middle";
      let lx = L + 4;
      this.series.forEach((s) => {
        g.strokeStyle = s.color; g.lineWidth = 2; g.setLineDash(s.dash || []);
        g.beginPath(); g.moveTo(lx, 8); g.lineTo(lx + 16, 8); g.stroke(); g.setLineDash([]);
        g.fillStyle = "#333"; g.fillText(s.label, lx + 20, 8); lx += 28 + g.measureText(s.label).width;
      });
    }
  }

  // The plate seen from above (x right, y up, mm), the ball's recent path and the set-point.
  class PlatePlot {
    constructor(canvas, sizeMm, setpointMm) {
      this.c = canvas; this.g = canvas.getContext("2d");
      this.size = sizeMm; this.sp = setpointMm; this.path = [];
      this.unit = "mm";
    }
    push(t, x, y) { this.path.push([t, x, y]); const cut = t - 20; while (this.path.length && this.path[0][0] < cut) this.path.shift(); }
    draw() {
      const g = this.g, W = this.c.width, H = this.c.height, m = 24;
      g.clearRect(0, 0, W, H);
      const sx = this.size[0] / 2, sy = this.size[1] / 2;
      const k = Math.min((W - 2 * m) / (2 * sx), (H - 2 * m) / (2 * sy));
      const X = (x) => W / 2 + x * k, Y = (y) => H / 2 - y * k;
      g.fillStyle = "#eef2ff"; g.strokeStyle = "#334155"; g.lineWidth = 1.5;
      g.fillRect(X(-sx), Y(sy), 2 * sx * k, 2 * sy * k); g.strokeRect(X(-sx), Y(sy), 2 * sx * k, 2 * sy * k);
      g.font = "11px sans-serif"; g.fillStyle = "#555"; g.textAlign = "center";
      g.fillText(`${fmt(2 * sx)} x ${fmt(2 * sy)} ${this.unit}`, W / 2, H - 6);
      g.strokeStyle = "#cbd5e1"; g.lineWidth = 1;
      g.beginPath(); g.moveTo(X(-sx), Y(0)); g.lineTo(X(sx), Y(0)); g.moveTo(X(0), Y(-sy)); g.lineTo(X(0), Y(sy)); g.stroke();
      g.strokeStyle = "#dc2626"; g.lineWidth = 2;
      const [px, py] = this.sp;
      g.beginPath(); g.moveTo(X(px) - 8, Y(py)); g.lineTo(X(px) + 8, Y(py)); g.moveTo(X(px), Y(py) - 8); g.lineTo(X(px), Y(py) + 8); g.stroke();
      g.strokeStyle = "#2563eb"; g.lineWidth = 1.4; g.beginPath(); let pen = false;
      for (const [, x, y] of this.path) { if (!ok(x) || !ok(y)) { pen = false; continue; } if (pen) g.lineTo(X(x), Y(y)); else { g.moveTo(X(x), Y(y)); pen = true; } }
      g.stroke();
      const last = [...this.path].reverse().find((p) => ok(p[1]) && ok(p[2]));
      if (last) { g.fillStyle = "#f97316"; g.beginPath(); g.arc(X(last[1]), Y(last[2]), 6, 0, 2 * Math.PI); g.fill(); }
    }
  }

  // A grid of cells (rows: y values, columns: x values) coloured by value; null cells marked.
  class HeatMap {
    constructor(canvas) { this.c = canvas; this.g = canvas.getContext("2d"); }
    draw(xs, ys, cell, opts) {
      const g = this.g, W = this.c.width, H = this.c.height, L = 56, B = 40, T = 20, R = 10;
      g.clearRect(0, 0, W, H); g.font = "11px sans-serif";
      const cw = (W - L - R) / Math.max(1, xs.length), ch = (H - T - B) / Math.max(1, ys.length);
      let lo = Infinity, hi = -Infinity;
      ys.forEach((_, j) => xs.forEach((_, i) => { const v = cell(i, j); if (v && ok(v.value)) { lo = Math.min(lo, v.value); hi = Math.max(hi, v.value); } }));
      if (!(hi > lo)) { hi = lo + 1; }
      const colour = (v) => { const f = Math.max(0, Math.min(1, (v - lo) / (hi - lo))); return `hsl(${120 - 120 * f}, 70%, ${45 + 20 * (1 - f)}%)`; };
      g.textAlign = "center"; g.textBaseline = "middle";
      ys.forEach((yv, j) => xs.forEach((xv, i) => {
        const v = cell(i, j), x0 = L + i * cw, y0 = T + (ys.length - 1 - j) * ch;
        if (!v) { g.fillStyle = "#f3f4f6"; g.fillRect(x0 + 1, y0 + 1, cw - 2, ch - 2); return; }
        if (ok(v.value)) { g.fillStyle = colour(v.value); g.fillRect(x0 + 1, y0 + 1, cw - 2, ch - 2); }
        else { g.fillStyle = "#374151"; g.fillRect(x0 + 1, y0 + 1, cw - 2, ch - 2); }
        if (v.text && cw > 26 && ch > 14) { g.fillStyle = ok(v.value) ? "#111" : "#fff"; g.fillText(v.text, x0 + cw / 2, y0 + ch / 2); }
      }));
      g.fillStyle = "#333";
      xs.forEach((xv, i) => g.fillText(fmt(xv), L + (i + 0.5) * cw, H - B + 10));
      g.textAlign = "right";
      ys.forEach((yv, j) => g.fillText(fmt(yv), L - 4, T + (ys.length - 1 - j + 0.5) * ch));
      g.textAlign = "center"; g.fillText(opts.xLabel, L + (W - L - R) / 2, H - 10);
      g.save(); g.translate(12, T + (H - T - B) / 2); g.rotate(-Math.PI / 2); g.fillText(opts.yLabel, 0, 0); g.restore();
      g.textAlign = "left"; g.fillText(opts.title + (Number.isFinite(lo) ? `  (${fmt(lo)} .. ${fmt(hi)} s; dark: none settled)` : ""), L, 9);
    }
  }
  return { TimeChart, PlatePlot, HeatMap, fmt };
})();
