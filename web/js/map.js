// The map of the mission domain in metres, north up: two stacked canvases, the field layer (a
// heat map on the grid, plus wind arrows and their key) and the overlay (axes in km, scale bar,
// geofence, no-fly zones, target regions, base, drones with trails, plans and T_S rings, labels
// placed so that they do not overlap, the pinned point). Each is redrawn only when what it shows
// changed. The view is the whole domain (zoom 1) or a zoomed window around `center`; everything
// but the axes is clipped to the plot.

import { lutCss } from './colors.js';

const MARGIN = { left: 50, right: 12, top: 10, bottom: 32 };
/** Narrow maps (a phone) give the y axis less room. */
const NARROW_MARGIN = { left: 38, right: 8, top: 8, bottom: 30 };
export const MAX_ZOOM = 64;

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
    /** The offscreen canvases the field is painted through: the overview's and the window's. */
    this.slots = {};
    this.cssW = 0;
    this.cssH = 0;
    this.dpr = 1;
    this.onResize = null;
    /** 1: the whole domain; above: a window of 1/zoom of it around `center` ([x, y] m). */
    this.zoom = 1;
    this.center = null;
    /** The drawn labels' boxes and the drones' markers of the last overlay (for tests). */
    this.labels = [];
    this.markers = [];
    /** The wind arrows' key of the last field draw: {px, value} (px long for value m/s), or null. */
    this.arrowKey = null;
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
    const M = this.cssW < 420 ? NARROW_MARGIN : MARGIN;
    const W = Math.max(1, this.cssW - M.left - M.right);
    const H = Math.max(1, this.cssH - M.top - M.bottom);
    this.plot = { x: M.left, y: M.top, w: W, h: H };
    this.zoom = Math.min(MAX_ZOOM, Math.max(1, this.zoom));
    this.s = Math.max(1e-9, Math.min(W / d.w, H / d.h) * this.zoom);
    // The centre stays inside the domain, so the view never loses it entirely.
    const c = this.center || [d.x0 + d.w / 2, d.y0 + d.h / 2];
    const cx = Math.min(d.x0 + d.w, Math.max(d.x0, c[0]));
    const cy = Math.min(d.y0 + d.h, Math.max(d.y0, c[1]));
    if (this.center) this.center = [cx, cy];
    this.ox = M.left + W / 2 - (cx - d.x0) * this.s;
    this.oy = M.top + H / 2 - (d.y0 + d.h - cy) * this.s;
  }

  /** Zooms by `factor` keeping the map point under (px, py) (CSS px; default the plot's centre) in place. */
  zoomBy(factor, px = null, py = null) {
    const d = this.domain;
    if (!d) return;
    const P = this.plot;
    const x = px === null ? P.x + P.w / 2 : px;
    const y = py === null ? P.y + P.h / 2 : py;
    const before = this.unclamped(x, y);
    this.zoom = Math.min(MAX_ZOOM, Math.max(1, this.zoom * factor));
    if (this.zoom === 1) {
      this.center = null;
    } else {
      this.center = this.center || [d.x0 + d.w / 2, d.y0 + d.h / 2];
      this.layout();
      const after = this.unclamped(x, y);
      this.center = [this.center[0] + before[0] - after[0], this.center[1] + before[1] - after[1]];
    }
    this.layout();
  }

  /** Moves the view by (dx, dy) CSS px (a drag). */
  panBy(dx, dy) {
    const d = this.domain;
    if (!d) return;
    const c = this.center || [d.x0 + d.w / 2, d.y0 + d.h / 2];
    this.center = [c[0] - dx / this.s, c[1] + dy / this.s];
    this.layout();
  }

  /** Centres the view on (x, y) m, keeping the zoom. */
  centreOn(p) {
    this.center = [p[0], p[1]];
    this.layout();
  }

  /** The whole domain again. */
  fit() {
    this.zoom = 1;
    this.center = null;
    this.layout();
  }

  /** The map point (m) under (px, py) CSS px, inside the domain or not. */
  unclamped(px, py) {
    const d = this.domain;
    return [(px - this.ox) / this.s + d.x0, d.y0 + d.h - (py - this.oy) / this.s];
  }

  /** Clips `c` to the plot rectangle (call inside save/restore). */
  clipPlot(c) {
    const P = this.plot;
    c.beginPath();
    c.rect(P.x, P.y, P.w, P.h);
    c.clip();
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
    const P = this.plot;
    if (px < P.x || px > P.x + P.w || py < P.y || py > P.y + P.h) return null;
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
   * `table` over the fixed `range`; `part` {grid, values}, a window of finer cells drawn over it;
   * optional `arrows` {at(x, y) → [u, v] m/s or null, max} sampled on the finest grid drawn.
   */
  drawField({ grid, values, table, range, arrows, part = null }) {
    const c = this.ctx(this.fieldCanvas);
    const d = this.domain;
    this.arrowKey = null;
    if (!d) return;
    c.save();
    this.clipPlot(c);
    this.fieldInPlot(c, { grid, values, table, range, arrows, part });
    c.restore();
    if (this.arrowKey) this.drawArrowKey(c);
  }

  fieldInPlot(c, { grid, values, table, range, arrows, part }) {
    const d = this.domain;
    c.fillStyle = '#22262d';
    c.fillRect(this.sx(d.x0), this.sy(d.y0 + d.h), d.w * this.s, d.h * this.s);
    if (!grid || !values) return;
    this.paint(c, 'overview', grid, values, table, range);
    if (part) this.paint(c, 'window', part.grid, part.values, table, range);
    if (arrows) this.drawArrows(c, part ? part.grid : grid, arrows);
  }

  /** Draws `values` on `grid` through the offscreen canvas `slot` (one per grid, kept between draws). */
  paint(c, slot, grid, values, table, range) {
    const { nx, ny } = grid;
    const o = this.slots[slot] || (this.slots[slot] = { canvas: document.createElement('canvas'), image: null });
    if (o.canvas.width !== nx || o.canvas.height !== ny || !o.image) {
      o.canvas.width = nx;
      o.canvas.height = ny;
      o.image = o.canvas.getContext('2d').createImageData(nx, ny);
    }
    const px = o.image.data;
    const [lo, hi] = range;
    const scale = 255 / (hi - lo);
    for (let j = 0; j < ny; j++) {
      const row = (ny - 1 - j) * nx;
      for (let i = 0; i < nx; i++) {
        const v = values[j * nx + i];
        const q = 4 * (row + i);
        if (!Number.isFinite(v)) {
          px[q + 3] = 0;
          continue;
        }
        const k = Math.max(0, Math.min(255, Math.round((v - lo) * scale))) * 4;
        px[q] = table[k];
        px[q + 1] = table[k + 1];
        px[q + 2] = table[k + 2];
        px[q + 3] = 255;
      }
    }
    o.canvas.getContext('2d').putImageData(o.image, 0, 0);
    c.imageSmoothingEnabled = false;
    const x = this.sx(grid.x0_m);
    const y = this.sy(grid.y0_m + ny * grid.dy_m);
    c.drawImage(o.canvas, x, y, nx * grid.dx_m * this.s, ny * grid.dy_m * this.s);
  }

  /**
   * Arrows of the wind at(x, y) = [u, v] m/s, every `stride`-th cell of `grid`'s lattice (extended
   * past a window's edges) over the visible domain; `max` m/s is drawn `stride` cells long (longer
   * ones are capped).
   */
  drawArrows(c, grid, { at, max }) {
    const { dx_m, dy_m } = grid;
    const d = this.domain;
    const cell = Math.min(dx_m, dy_m) * this.s;
    const stride = Math.max(1, Math.ceil(26 / Math.max(cell, 1e-6)));
    const len = stride * cell * 0.9;
    this.arrowKey = { px: len, value: max };
    // Arrows centred just outside the visible part still reach into it.
    const pad = len / this.s;
    const [vx0, vx1, vy0, vy1] = this.visible().map((v, k) => v + (k % 2 ? pad : -pad));
    const half = Math.floor(stride / 2);
    // The first lattice index ≥ the visible part's edge that is `half` past a multiple of stride.
    const first = (v0, o, dd) => {
      const k = Math.ceil((v0 - o) / dd - 0.5);
      return k + ((((half - k) % stride) + stride) % stride);
    };
    c.lineCap = 'round';
    for (const pass of [0, 1]) {
      c.strokeStyle = pass === 0 ? 'rgba(0,0,0,0.55)' : 'rgba(255,255,255,0.9)';
      c.lineWidth = pass === 0 ? 3 : 1.3;
      c.beginPath();
      for (let j = first(vy0, grid.y0_m, dy_m); grid.y0_m + (j + 0.5) * dy_m <= vy1; j += stride) {
        const py = grid.y0_m + (j + 0.5) * dy_m;
        if (py < d.y0 || py > d.y0 + d.h) continue;
        for (let i = first(vx0, grid.x0_m, dx_m); grid.x0_m + (i + 0.5) * dx_m <= vx1; i += stride) {
          const pxm = grid.x0_m + (i + 0.5) * dx_m;
          if (pxm < d.x0 || pxm > d.x0 + d.w) continue;
          const w = at(pxm, py);
          if (!w) continue;
          const [su, sv] = w;
          const speed = Math.hypot(su, sv);
          if (!(speed > 0)) continue;
          const l = Math.min(speed / max, 1) * len;
          const cx = this.sx(pxm);
          const cy = this.sy(py);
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

  /**
   * The arrows' magnitude key, bottom right of the plot: the full-length arrow is `max` m/s (the
   * longest drawn; faster wind is capped at it), the half-length one `max / 2`.
   */
  drawArrowKey(c) {
    const { px, value } = this.arrowKey;
    const P = this.plot;
    const [, vx1, vy0] = this.visible();
    const L = Math.max(px, 12);
    const w = L + 64;
    // Inside the domain's bottom right corner as shown (the plot may be wider than the domain).
    const x = Math.min(P.x + P.w, this.sx(vx1)) - w - 6;
    const y = Math.min(P.y + P.h, this.sy(vy0)) - 42;
    c.fillStyle = 'rgba(20,23,28,0.8)';
    c.fillRect(x, y, w, 36);
    c.font = '11px system-ui, sans-serif';
    c.textBaseline = 'middle';
    const fmt = (v) => (v >= 10 || Number.isInteger(v) ? v.toFixed(0) : v.toFixed(1));
    [[L, value, y + 11], [L / 2, value / 2, y + 26]].forEach(([l, v, yy]) => {
      c.strokeStyle = '#fff';
      c.fillStyle = '#fff';
      c.lineWidth = 1.3;
      c.beginPath();
      c.moveTo(x + 6, yy);
      c.lineTo(x + 6 + l, yy);
      const h = Math.min(5, 0.4 * l);
      c.moveTo(x + 6 + l, yy);
      c.lineTo(x + 6 + l - h, yy - h * 0.5);
      c.moveTo(x + 6 + l, yy);
      c.lineTo(x + 6 + l - h, yy + h * 0.5);
      c.stroke();
      c.fillText(`${fmt(v)} m/s`, x + 12 + L, yy);
    });
    c.textBaseline = 'alphabetic';
  }

  /** The overlay: see the module comment. `scene` is built by main.js. */
  drawOverlay(scene) {
    const c = this.ctx(this.overlayCanvas);
    const d = this.domain;
    if (!d) return;
    this.drawAxes(c);
    const spec = scene.spec;
    c.save();
    this.clipPlot(c);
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

    const dim = scene.highlight !== null && scene.highlight !== undefined;
    const order = [...scene.drones].sort((a, b) => (a.i === scene.highlight) - (b.i === scene.highlight));
    for (const dr of order) {
      c.globalAlpha = dim && dr.i !== scene.highlight ? 0.3 : 1;
      this.drawDrone(c, dr, dr.i === scene.highlight);
    }
    c.globalAlpha = 1;
    this.drawLabels(c, order, scene.highlight);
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
    c.restore();
    this.drawScaleBar(c);
  }

  /** Each drone's number, placed beside its marker where it overlaps no other label or marker. */
  drawLabels(c, drones, highlight) {
    const shown = drones.filter((dr) => dr.pos);
    const markers = shown.map((dr) => ({
      i: dr.i, x: this.sx(dr.pos[0]), y: this.sy(dr.pos[1]), r: dr.i === highlight ? 8 : 6,
      pos: dr.pos,
    }));
    c.font = 'bold 10px system-ui, sans-serif';
    const sizes = markers.map((m) => ({ w: c.measureText(String(m.i)).width + 2, h: 11 }));
    const boxes = placeLabels(markers, sizes);
    const P = this.plot;
    c.textBaseline = 'top';
    boxes.forEach((b, k) => {
      const m = markers[k];
      if (m.x < P.x || m.x > P.x + P.w || m.y < P.y || m.y > P.y + P.h) return;
      c.globalAlpha = highlight !== null && highlight !== undefined && m.i !== highlight ? 0.45 : 1;
      if (b.leader) {
        c.strokeStyle = 'rgba(255,255,255,0.6)';
        c.lineWidth = 1;
        c.beginPath();
        c.moveTo(m.x, m.y);
        c.lineTo(b.x + b.w / 2, b.y + b.h / 2);
        c.stroke();
      }
      c.fillStyle = 'rgba(20,23,28,0.75)';
      c.fillRect(b.x, b.y, b.w, b.h);
      c.fillStyle = '#fff';
      c.fillText(String(m.i), b.x + 1, b.y + 1);
    });
    c.globalAlpha = 1;
    c.textBaseline = 'alphabetic';
    this.labels = boxes.map((b, k) => ({ i: markers[k].i, x: b.x, y: b.y, w: b.w, h: b.h }));
    this.markers = markers.map((m) => ({ i: m.i, x: m.pos[0], y: m.pos[1], px: m.x, py: m.y }));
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
      // A hollow ring, as in the legend: a filled dot would read as a second drone.
      const x = this.sx(dr.ts[0]);
      const y = this.sy(dr.ts[1]);
      c.beginPath();
      c.arc(x, y, 5, 0, 2 * Math.PI);
      c.lineWidth = 3.5;
      c.strokeStyle = 'rgba(0,0,0,0.6)';
      c.stroke();
      c.lineWidth = 2;
      c.strokeStyle = '#fff';
      c.stroke();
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
  }

  /** The visible part of the domain: [x0, x1, y0, y1] (m). */
  visible() {
    const d = this.domain;
    const P = this.plot;
    const [ax, ay] = this.unclamped(P.x, P.y + P.h);
    const [bx, by] = this.unclamped(P.x + P.w, P.y);
    return [Math.max(d.x0, ax), Math.min(d.x0 + d.w, bx), Math.max(d.y0, ay), Math.min(d.y0 + d.h, by)];
  }

  drawAxes(c) {
    const [vx0, vx1, vy0, vy1] = this.visible();
    const P = this.plot;
    const step = niceStep(70 / this.s);
    c.fillStyle = '#8d96a3';
    c.strokeStyle = '#3a414c';
    c.lineWidth = 1;
    c.font = '11px system-ui, sans-serif';
    c.textAlign = 'center';
    c.textBaseline = 'top';
    const yb = Math.min(this.sy(vy0), P.y + P.h);
    for (let x = Math.ceil(vx0 / step) * step; x <= vx1 + 1e-6; x += step) {
      const sx = this.sx(x);
      c.beginPath();
      c.moveTo(sx, yb);
      c.lineTo(sx, yb + 4);
      c.stroke();
      c.fillText(fmtKm(x, step), sx, yb + 6);
    }
    c.fillText('x (km)', this.sx((vx0 + vx1) / 2), yb + 18);
    c.textAlign = 'right';
    c.textBaseline = 'middle';
    const xl = Math.max(this.sx(vx0), P.x);
    for (let y = Math.ceil(vy0 / step) * step; y <= vy1 + 1e-6; y += step) {
      const sy = this.sy(y);
      c.beginPath();
      c.moveTo(xl - 4, sy);
      c.lineTo(xl, sy);
      c.stroke();
      c.fillText(fmtKm(y, step), xl - 6, sy);
    }
    c.save();
    c.translate(10, this.sy((vy0 + vy1) / 2));
    c.rotate(-Math.PI / 2);
    c.textAlign = 'center';
    c.fillText('y (km)', 0, 0);
    c.restore();
    c.textAlign = 'left';
    c.textBaseline = 'alphabetic';
  }

  drawScaleBar(c) {
    const [vx0, vx1, vy0] = this.visible();
    const P = this.plot;
    const len = niceStep(((vx1 - vx0) / 5) * 0.8);
    const px = len * this.s;
    const x = Math.max(this.sx(vx0), P.x) + 12;
    const y = Math.min(this.sy(vy0), P.y + P.h) - 14;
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

/** Whether boxes {x, y, w, h} overlap. */
function overlaps(a, b) {
  return a.x < b.x + b.w && b.x < a.x + a.w && a.y < b.y + b.h && b.y < a.y + a.h;
}

/**
 * Places one label of size `sizes[k]` {w, h} beside each marker `markers[k]` {x, y, r} (CSS px)
 * so that no two labels overlap and no label covers a marker: greedily, in order, at the first
 * free one of eight places around the marker, then on rings farther out (with `leader: true`, a
 * line to the marker is drawn). Returns the boxes {x, y, w, h, leader}.
 */
export function placeLabels(markers, sizes) {
  const placed = [];
  const discs = markers.map((m) => ({ x: m.x - m.r, y: m.y - m.r, w: 2 * m.r, h: 2 * m.r }));
  const free = (b) => !placed.some((p) => overlaps(p, b)) && !discs.some((d) => overlaps(d, b));
  markers.forEach((m, k) => {
    const { w, h } = sizes[k];
    let best = null;
    for (let ring = 0; ring < 6 && !best; ring++) {
      const g = m.r + 2 + ring * 12;
      const spots = [
        [g, g - h / 2 + 4], [g, -g - h / 2 + 4], [-g - w, g - h / 2 + 4], [-g - w, -g - h / 2 + 4],
        [g, -h / 2], [-g - w, -h / 2], [-w / 2, g], [-w / 2, -g - h],
      ];
      for (const [dx, dy] of spots) {
        const b = { x: m.x + dx, y: m.y + dy, w, h, leader: ring > 0 };
        if (free(b)) {
          best = b;
          break;
        }
      }
    }
    // Crowded beyond every ring: stack below the last placed label.
    if (!best) {
      const low = placed.reduce((y, p) => Math.max(y, p.y + p.h), m.y);
      best = { x: m.x + m.r + 2, y: low + 1, w, h, leader: true };
    }
    placed.push(best);
  });
  return placed;
}

/**
 * A colour bar of `table` over `range`, with ticks: vertical (low at the bottom), or horizontal
 * (low on the left) when the canvas is wider than tall (the narrow layout).
 */
export function drawColorbar(canvas, table, range, ticks, format) {
  const dpr = window.devicePixelRatio || 1;
  const W = canvas.clientWidth || 70;
  const H = canvas.clientHeight || 300;
  canvas.width = Math.round(W * dpr);
  canvas.height = Math.round(H * dpr);
  const c = canvas.getContext('2d');
  c.setTransform(dpr, 0, 0, dpr, 0, 0);
  c.clearRect(0, 0, W, H);
  const [lo, hi] = range;
  c.font = '11px system-ui, sans-serif';
  c.strokeStyle = '#8d96a3';
  c.fillStyle = '#e4e7eb';
  const bw = 16;
  if (W > H) {
    const left = 10;
    const right = W - 10;
    for (let x = left; x < right; x++) {
      c.fillStyle = lutCss(table, Math.round(((x - left) / (right - left)) * 255));
      c.fillRect(x, 2, 1, bw);
    }
    c.strokeRect(left, 2, right - left, bw);
    c.fillStyle = '#e4e7eb';
    c.textAlign = 'center';
    c.textBaseline = 'top';
    for (const t of ticks) {
      const x = left + ((t - lo) / (hi - lo)) * (right - left);
      c.beginPath();
      c.moveTo(x, 2 + bw);
      c.lineTo(x, 6 + bw);
      c.stroke();
      c.fillText(format(t), x, 8 + bw);
    }
    c.textAlign = 'left';
    return;
  }
  const top = 8;
  const bottom = H - 8;
  for (let y = top; y < bottom; y++) {
    const f = 1 - (y - top) / (bottom - top);
    c.fillStyle = lutCss(table, Math.round(f * 255));
    c.fillRect(4, y, bw, 1);
  }
  c.strokeRect(4, top, bw, bottom - top);
  c.fillStyle = '#e4e7eb';
  c.textBaseline = 'middle';
  for (const t of ticks) {
    const y = bottom - ((t - lo) / (hi - lo)) * (bottom - top);
    c.beginPath();
    c.moveTo(4 + bw, y);
    c.lineTo(8 + bw, y);
    c.stroke();
    c.fillText(format(t), 11 + bw, y);
  }
}
