// The map of the mission domain in metres, north up: two stacked canvases, the field layer (a
// heat map on the grid, plus wind arrows) and the overlay (axes in km, scale bar, geofence,
// no-fly zones, target regions, base, drones with trails, plans and T_S marks, the pinned point).
// Each is redrawn only when what it shows changed.

import { lutCss } from './colors.js';

const MARGIN = { left: 50, right: 12, top: 10, bottom: 32 };

/** A "nice" step (1, 2 or 5 × 10^k) of at least `min`. */
export function niceStep(min) {
  const p = 10 ** Math.floor(Math.log10(min));
  for (const m of [1, 2, 5, 10]) if (m * p >= min) return m * p;
  return 10 * p;
}

function fmtKm(m, step) {
  const km = m / 1000;
  const digits = step >= 1000 ? 0 : step >= 100 ? 1 : 2;
  return km.toFixed(digits);
}

export class MapView {
  constructor(fieldCanvas, overlayCanvas) {
    this.fieldCanvas = fieldCanvas;
    this.overlayCanvas = overlayCanvas;
    this.domain = null;
    this.off = document.createElement('canvas');
    this.image = null;
    this.cssW = 0;
    this.cssH = 0;
    this.dpr = 1;
    this.onResize = null;
    new ResizeObserver(() => this.resize()).observe(fieldCanvas.parentElement);
  }

  resize() {
    const r = this.fieldCanvas.parentElement.getBoundingClientRect();
    this.dpr = window.devicePixelRatio || 1;
    this.cssW = Math.max(1, r.width);
    this.cssH = Math.max(1, r.height);
    for (const c of [this.fieldCanvas, this.overlayCanvas]) {
      c.width = Math.round(this.cssW * this.dpr);
      c.height = Math.round(this.cssH * this.dpr);
    }
    this.layout();
    if (this.onResize) this.onResize();
  }

  /** The domain rectangle {x0, y0, w, h} (m). */
  setDomain(d) {
    this.domain = d;
    this.layout();
  }

  layout() {
    const d = this.domain;
    if (!d) return;
    const W = this.cssW - MARGIN.left - MARGIN.right;
    const H = this.cssH - MARGIN.top - MARGIN.bottom;
    this.s = Math.max(1e-9, Math.min(W / d.w, H / d.h));
    this.ox = MARGIN.left + (W - d.w * this.s) / 2;
    this.oy = MARGIN.top;
  }

  sx(x) {
    return this.ox + (x - this.domain.x0) * this.s;
  }

  sy(y) {
    return this.oy + (this.domain.y0 + this.domain.h - y) * this.s;
  }

  /** World coordinates (m) of a point in CSS pixels of the canvas, or null outside the domain. */
  world(px, py) {
    const d = this.domain;
    if (!d) return null;
    const x = (px - this.ox) / this.s + d.x0;
    const y = d.y0 + d.h - (py - this.oy) / this.s;
    if (x < d.x0 || x > d.x0 + d.w || y < d.y0 || y > d.y0 + d.h) return null;
    return [x, y];
  }

  ctx(canvas) {
    const c = canvas.getContext('2d');
    c.setTransform(this.dpr, 0, 0, this.dpr, 0, 0);
    c.clearRect(0, 0, this.cssW, this.cssH);
    return c;
  }

  /**
   * The field layer: `values` (one scalar per cell, grid order, row 0 in the south) coloured by
   * `table` over the fixed `range`; optional `arrows` {u, v, max} (m/s) from the same grid.
   */
  drawField({ grid, values, table, range, arrows }) {
    const c = this.ctx(this.fieldCanvas);
    const d = this.domain;
    if (!d) return;
    c.fillStyle = '#22262d';
    c.fillRect(this.sx(d.x0), this.sy(d.y0 + d.h), d.w * this.s, d.h * this.s);
    if (!grid || !values) return;
    const { nx, ny } = grid;
    if (this.off.width !== nx || this.off.height !== ny || !this.image) {
      this.off.width = nx;
      this.off.height = ny;
      this.image = this.off.getContext('2d').createImageData(nx, ny);
    }
    const px = this.image.data;
    const [lo, hi] = range;
    const scale = 255 / (hi - lo);
    for (let j = 0; j < ny; j++) {
      const row = (ny - 1 - j) * nx;
      for (let i = 0; i < nx; i++) {
        const v = values[j * nx + i];
        const o = 4 * (row + i);
        if (!Number.isFinite(v)) {
          px[o + 3] = 0;
          continue;
        }
        const k = Math.max(0, Math.min(255, Math.round((v - lo) * scale))) * 4;
        px[o] = table[k];
        px[o + 1] = table[k + 1];
        px[o + 2] = table[k + 2];
        px[o + 3] = 255;
      }
    }
    this.off.getContext('2d').putImageData(this.image, 0, 0);
    c.imageSmoothingEnabled = false;
    const x = this.sx(grid.x0_m);
    const y = this.sy(grid.y0_m + ny * grid.dy_m);
    c.drawImage(this.off, x, y, nx * grid.dx_m * this.s, ny * grid.dy_m * this.s);
    if (arrows) this.drawArrows(c, grid, arrows);
  }

  drawArrows(c, grid, { u, v, max }) {
    const { nx, ny, dx_m, dy_m } = grid;
    const cell = Math.min(dx_m, dy_m) * this.s;
    const stride = Math.max(1, Math.ceil(26 / Math.max(cell, 1e-6)));
    const len = stride * cell * 0.9;
    c.lineCap = 'round';
    for (const pass of [0, 1]) {
      c.strokeStyle = pass === 0 ? 'rgba(0,0,0,0.55)' : 'rgba(255,255,255,0.9)';
      c.lineWidth = pass === 0 ? 3 : 1.3;
      c.beginPath();
      for (let j = Math.floor(stride / 2); j < ny; j += stride) {
        for (let i = Math.floor(stride / 2); i < nx; i += stride) {
          const k = j * nx + i;
          const su = u[k];
          const sv = v[k];
          const speed = Math.hypot(su, sv);
          if (!(speed > 0)) continue;
          const l = Math.min(speed / max, 1) * len;
          const cx = this.sx(grid.x0_m + (i + 0.5) * dx_m);
          const cy = this.sy(grid.y0_m + (j + 0.5) * dy_m);
          const ex = (su / speed) * l;
          const ey = (-sv / speed) * l;
          const x0 = cx - ex / 2;
          const y0 = cy - ey / 2;
          const x1 = cx + ex / 2;
          const y1 = cy + ey / 2;
          c.moveTo(x0, y0);
          c.lineTo(x1, y1);
          const h = Math.min(5, 0.4 * l);
          const a = Math.atan2(ey, ex);
          c.moveTo(x1, y1);
          c.lineTo(x1 - h * Math.cos(a - 0.45), y1 - h * Math.sin(a - 0.45));
          c.moveTo(x1, y1);
          c.lineTo(x1 - h * Math.cos(a + 0.45), y1 - h * Math.sin(a + 0.45));
        }
      }
      c.stroke();
    }
  }

  /** The overlay: see the module comment. `scene` is built by main.js. */
  drawOverlay(scene) {
    const c = this.ctx(this.overlayCanvas);
    const d = this.domain;
    if (!d) return;
    this.drawAxes(c);
    const spec = scene.spec;
    // Target regions (dotted), no-fly zones, geofence, base.
    c.save();
    c.setLineDash([2, 3]);
    c.strokeStyle = 'rgba(255,255,255,0.7)';
    c.fillStyle = 'rgba(255,255,255,0.85)';
    c.font = '11px system-ui, sans-serif';
    for (const r of spec.target.regions || []) {
      const x = this.sx(r.x0_m);
      const y = this.sy(r.y0_m + r.height_m);
      c.strokeRect(x, y, r.width_m * this.s, r.height_m * this.s);
      c.fillText(`q* ${r.target}`, x + 3, y + 12);
    }
    c.restore();
    for (const z of spec.safety.no_fly || []) {
      c.beginPath();
      if (z.kind === 'circle') {
        c.arc(this.sx(z.center[0]), this.sy(z.center[1]), z.radius_m * this.s, 0, 2 * Math.PI);
      } else {
        z.vertices.forEach((p, k) => (k ? c.lineTo : c.moveTo).call(c, this.sx(p[0]), this.sy(p[1])));
        c.closePath();
      }
      c.fillStyle = 'rgba(224,82,79,0.35)';
      c.fill();
      c.lineWidth = 1.5;
      c.strokeStyle = '#e0524f';
      c.stroke();
    }
    c.lineWidth = 2;
    c.strokeStyle = '#f2f2f2';
    c.setLineDash([]);
    c.strokeRect(this.sx(d.x0), this.sy(d.y0 + d.h), d.w * this.s, d.h * this.s);
    const [bx, by] = [this.sx(spec.safety.base[0]), this.sy(spec.safety.base[1])];
    c.save();
    c.translate(bx, by);
    c.rotate(Math.PI / 4);
    c.fillStyle = '#fff';
    c.strokeStyle = '#000';
    c.lineWidth = 1;
    c.fillRect(-5, -5, 10, 10);
    c.strokeRect(-5, -5, 10, 10);
    c.restore();
    this.drawScaleBar(c);

    const dim = scene.highlight !== null && scene.highlight !== undefined;
    const order = [...scene.drones].sort((a, b) => (a.i === scene.highlight) - (b.i === scene.highlight));
    for (const dr of order) {
      c.globalAlpha = dim && dr.i !== scene.highlight ? 0.3 : 1;
      this.drawDrone(c, dr, dr.i === scene.highlight);
    }
    c.globalAlpha = 1;
    for (const [p, colour] of [[scene.pin, '#fff'], [scene.hover, 'rgba(255,255,255,0.6)']]) {
      if (!p) continue;
      const x = this.sx(p[0]);
      const y = this.sy(p[1]);
      c.strokeStyle = colour;
      c.lineWidth = 1.5;
      c.beginPath();
      c.moveTo(x - 8, y);
      c.lineTo(x + 8, y);
      c.moveTo(x, y - 8);
      c.lineTo(x, y + 8);
      c.stroke();
    }
  }

  drawDrone(c, dr, selected) {
    const colour = dr.colour;
    const path = (pts) => {
      c.beginPath();
      pts.forEach((p, k) => (k ? c.lineTo : c.moveTo).call(c, this.sx(p[0]), this.sy(p[1])));
    };
    if (dr.plan && dr.plan.positions.length > 1) {
      const tube = 2 * dr.plan.tube * this.s;
      if (tube > 3) {
        c.save();
        c.globalAlpha *= 0.18;
        c.strokeStyle = colour;
        c.lineWidth = tube;
        c.lineCap = 'round';
        c.lineJoin = 'round';
        path(dr.plan.positions);
        c.stroke();
        c.restore();
      }
      c.strokeStyle = colour;
      c.lineWidth = selected ? 3 : 2;
      c.setLineDash([]);
      path(dr.plan.positions);
      c.stroke();
    }
    if (dr.nominal && dr.nominal.length > 1) {
      c.strokeStyle = colour;
      c.lineWidth = selected ? 2 : 1.3;
      c.setLineDash([6, 4]);
      path(dr.nominal);
      c.stroke();
      c.setLineDash([]);
    }
    if (dr.ts) {
      const x = this.sx(dr.ts[0]);
      const y = this.sy(dr.ts[1]);
      c.beginPath();
      c.arc(x, y, 5, 0, 2 * Math.PI);
      c.lineWidth = 2;
      c.strokeStyle = '#fff';
      c.stroke();
      c.fillStyle = colour;
      c.fill();
      c.fillStyle = '#fff';
      c.font = '10px system-ui, sans-serif';
      c.fillText('Tₛ', x + 7, y - 5);
    }
    // The trail fades from transparent (oldest) to opaque (newest).
    const t = dr.trail;
    if (t.length > 1) {
      const alpha = c.globalAlpha;
      c.strokeStyle = colour;
      c.lineWidth = selected ? 2.5 : 1.6;
      for (let k = 1; k < t.length; k++) {
        c.globalAlpha = alpha * (k / t.length);
        c.beginPath();
        c.moveTo(this.sx(t[k - 1][0]), this.sy(t[k - 1][1]));
        c.lineTo(this.sx(t[k][0]), this.sy(t[k][1]));
        c.stroke();
      }
      c.globalAlpha = alpha;
    }
    if (!dr.pos) return;
    const x = this.sx(dr.pos[0]);
    const y = this.sy(dr.pos[1]);
    const r = selected ? 8 : 6;
    if (dr.heading) {
      const [hx, hy] = dr.heading;
      const n = Math.hypot(hx, hy);
      if (n > 0) {
        const ux = hx / n;
        const uy = -hy / n;
        const L = r + 12;
        c.strokeStyle = '#fff';
        c.fillStyle = '#fff';
        c.lineWidth = 2;
        c.beginPath();
        c.moveTo(x, y);
        c.lineTo(x + ux * L, y + uy * L);
        c.stroke();
        const a = Math.atan2(uy, ux);
        c.beginPath();
        c.moveTo(x + ux * (L + 4), y + uy * (L + 4));
        c.lineTo(x + ux * L - 5 * Math.cos(a - 0.6), y + uy * L - 5 * Math.sin(a - 0.6));
        c.lineTo(x + ux * L - 5 * Math.cos(a + 0.6), y + uy * L - 5 * Math.sin(a + 0.6));
        c.closePath();
        c.fill();
      }
    }
    c.beginPath();
    c.arc(x, y, r, 0, 2 * Math.PI);
    c.fillStyle = dr.status === 'active' ? colour : '#555';
    c.fill();
    c.lineWidth = 2;
    c.strokeStyle = dr.status === 'lost' ? '#e0524f' : '#fff';
    c.stroke();
    c.fillStyle = '#fff';
    c.font = 'bold 10px system-ui, sans-serif';
    c.fillText(String(dr.i), x + r + 2, y + r + 8);
  }

  drawAxes(c) {
    const d = this.domain;
    const step = niceStep(70 / this.s);
    c.fillStyle = '#8d96a3';
    c.strokeStyle = '#3a414c';
    c.lineWidth = 1;
    c.font = '11px system-ui, sans-serif';
    c.textAlign = 'center';
    c.textBaseline = 'top';
    const yb = this.sy(d.y0);
    for (let x = Math.ceil(d.x0 / step) * step; x <= d.x0 + d.w + 1e-6; x += step) {
      const sx = this.sx(x);
      c.beginPath();
      c.moveTo(sx, yb);
      c.lineTo(sx, yb + 4);
      c.stroke();
      c.fillText(fmtKm(x, step), sx, yb + 6);
    }
    c.fillText('x (km)', this.sx(d.x0 + d.w / 2), yb + 18);
    c.textAlign = 'right';
    c.textBaseline = 'middle';
    const xl = this.sx(d.x0);
    for (let y = Math.ceil(d.y0 / step) * step; y <= d.y0 + d.h + 1e-6; y += step) {
      const sy = this.sy(y);
      c.beginPath();
      c.moveTo(xl - 4, sy);
      c.lineTo(xl, sy);
      c.stroke();
      c.fillText(fmtKm(y, step), xl - 6, sy);
    }
    c.save();
    c.translate(12, this.sy(d.y0 + d.h / 2));
    c.rotate(-Math.PI / 2);
    c.textAlign = 'center';
    c.fillText('y (km)', 0, 0);
    c.restore();
    c.textAlign = 'left';
    c.textBaseline = 'alphabetic';
  }

  drawScaleBar(c) {
    const d = this.domain;
    const len = niceStep((d.w / 5) * 0.8);
    const px = len * this.s;
    const x = this.sx(d.x0) + 12;
    const y = this.sy(d.y0) - 14;
    c.fillStyle = 'rgba(20,23,28,0.7)';
    c.fillRect(x - 6, y - 16, px + 12, 24);
    c.strokeStyle = '#fff';
    c.lineWidth = 2;
    c.beginPath();
    c.moveTo(x, y - 4);
    c.lineTo(x, y);
    c.lineTo(x + px, y);
    c.lineTo(x + px, y - 4);
    c.stroke();
    c.fillStyle = '#fff';
    c.font = '11px system-ui, sans-serif';
    c.textAlign = 'center';
    c.fillText(len >= 1000 ? `${len / 1000} km` : `${len} m`, x + px / 2, y - 5);
    c.textAlign = 'left';
  }
}

/** A vertical colour bar of `table` over `range`, with ticks and the units below. */
export function drawColorbar(canvas, table, range, ticks, format) {
  const dpr = window.devicePixelRatio || 1;
  const W = canvas.clientWidth || 70;
  const H = canvas.clientHeight || 300;
  canvas.width = Math.round(W * dpr);
  canvas.height = Math.round(H * dpr);
  const c = canvas.getContext('2d');
  c.setTransform(dpr, 0, 0, dpr, 0, 0);
  c.clearRect(0, 0, W, H);
  const top = 8;
  const bottom = H - 8;
  const bw = 16;
  for (let y = top; y < bottom; y++) {
    const f = 1 - (y - top) / (bottom - top);
    c.fillStyle = lutCss(table, Math.round(f * 255));
    c.fillRect(4, y, bw, 1);
  }
  c.strokeStyle = '#8d96a3';
  c.strokeRect(4, top, bw, bottom - top);
  c.fillStyle = '#e4e7eb';
  c.font = '11px system-ui, sans-serif';
  c.textBaseline = 'middle';
  const [lo, hi] = range;
  for (const t of ticks) {
    const y = bottom - ((t - lo) / (hi - lo)) * (bottom - top);
    c.beginPath();
    c.moveTo(4 + bw, y);
    c.lineTo(8 + bw, y);
    c.stroke();
    c.fillText(format(t), 11 + bw, y);
  }
}
