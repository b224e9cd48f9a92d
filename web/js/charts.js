// Time-series charts on canvas: series of (mission time, value) with optional horizontal lines
// (the target clarity) and a cursor at the displayed time.

import { niceStep } from './map.js';

/**
 * Draws a chart. `series`: [{xs, ys, colour, dash?, width?, label?}] (xs in s, ys may hold
 * null/NaN for gaps); `lines`: [{y, colour, label}]; `x`: [x0, x1] (s); `y`: [y0, y1] or null to
 * fit the data; `cursor`: a time (s) or null; `units`: the y label.
 */
export function drawChart(canvas, { series, lines = [], x, y, cursor = null, units = '' }) {
  const dpr = window.devicePixelRatio || 1;
  const W = canvas.clientWidth;
  const H = canvas.clientHeight;
  if (!W || !H) return;
  if (canvas.width !== Math.round(W * dpr) || canvas.height !== Math.round(H * dpr)) {
    canvas.width = Math.round(W * dpr);
    canvas.height = Math.round(H * dpr);
  }
  const c = canvas.getContext('2d');
  c.setTransform(dpr, 0, 0, dpr, 0, 0);
  c.clearRect(0, 0, W, H);
  const m = { l: 40, r: 8, t: 6, b: 18 };
  let [y0, y1] = y || [Infinity, -Infinity];
  if (!y) {
    for (const s of series) {
      for (const v of s.ys) {
        if (v === null || !Number.isFinite(v)) continue;
        y0 = Math.min(y0, v);
        y1 = Math.max(y1, v);
      }
    }
    if (!Number.isFinite(y0)) [y0, y1] = [0, 1];
    y0 = Math.min(0, y0);
    if (y1 <= y0) y1 = y0 + 1;
    y1 *= 1.08;
  }
  const [x0, x1r] = x;
  const x1 = x1r > x0 ? x1r : x0 + 1;
  const px = (t) => m.l + ((t - x0) / (x1 - x0)) * (W - m.l - m.r);
  const py = (v) => H - m.b - ((v - y0) / (y1 - y0)) * (H - m.t - m.b);
  c.font = '10px system-ui, sans-serif';
  c.fillStyle = '#8d96a3';
  c.strokeStyle = '#2e343e';
  c.lineWidth = 1;
  // Grid and labels: y in the data's units, x in minutes.
  const ys = niceStep((y1 - y0) / 4);
  c.textAlign = 'right';
  c.textBaseline = 'middle';
  for (let v = Math.ceil(y0 / ys) * ys; v <= y1 + 1e-9; v += ys) {
    c.beginPath();
    c.moveTo(m.l, py(v));
    c.lineTo(W - m.r, py(v));
    c.stroke();
    c.fillText(ys < 0.1 ? v.toFixed(2) : ys < 1 ? v.toFixed(1) : v.toFixed(0), m.l - 4, py(v));
  }
  const xs = niceStep((x1 - x0) / 60 / 6) * 60;
  c.textAlign = 'center';
  c.textBaseline = 'top';
  for (let t = Math.ceil(x0 / xs) * xs; t <= x1 + 1e-9; t += xs) {
    c.fillText(`${Math.round(t / 60)}`, px(t), H - m.b + 3);
  }
  c.textAlign = 'left';
  c.fillText('t (min)', 2, H - m.b + 3);
  c.save();
  c.translate(9, (H - m.b + m.t) / 2);
  c.rotate(-Math.PI / 2);
  c.textAlign = 'center';
  c.textBaseline = 'middle';
  c.fillText(units, 0, 0);
  c.restore();
  c.save();
  c.beginPath();
  c.rect(m.l, m.t, W - m.l - m.r, H - m.t - m.b);
  c.clip();
  for (const l of lines) {
    c.strokeStyle = l.colour;
    c.setLineDash([4, 3]);
    c.beginPath();
    c.moveTo(m.l, py(l.y));
    c.lineTo(W - m.r, py(l.y));
    c.stroke();
    c.setLineDash([]);
    if (l.label) {
      c.fillStyle = l.colour;
      c.textBaseline = 'bottom';
      c.fillText(l.label, m.l + 4, py(l.y) - 1);
    }
  }
  // Each series is decimated to about one point per pixel column.
  for (const s of series) {
    const n = s.xs.length;
    if (!n) continue;
    const stride = Math.max(1, Math.floor(n / (W - m.l - m.r)));
    c.strokeStyle = s.colour;
    c.lineWidth = s.width || 1.5;
    c.setLineDash(s.dash || []);
    c.beginPath();
    let pen = false;
    for (let k = 0; k < n; k += stride) {
      const v = s.ys[k];
      if (v === null || !Number.isFinite(v)) {
        pen = false;
        continue;
      }
      if (pen) c.lineTo(px(s.xs[k]), py(v));
      else c.moveTo(px(s.xs[k]), py(v));
      pen = true;
    }
    c.stroke();
    c.setLineDash([]);
  }
  if (cursor !== null) {
    c.strokeStyle = '#f0a020';
    c.lineWidth = 1.5;
    c.beginPath();
    c.moveTo(px(cursor), m.t);
    c.lineTo(px(cursor), H - m.b);
    c.stroke();
  }
  c.restore();
  // Legend, top right.
  let lx = W - m.r - 4;
  c.textAlign = 'right';
  c.textBaseline = 'top';
  for (const s of [...series].reverse()) {
    if (!s.label) continue;
    c.fillStyle = s.colour;
    c.fillText(s.label, lx, m.t + 2);
    lx -= c.measureText(s.label).width + 10;
  }
  c.textAlign = 'left';
}
