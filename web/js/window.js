// The zoomed window over a decimated overview (pump.js): when the visible part of a large grid
// would show more detail than the overview has, the visible nodes plus a margin, of the active
// layer at the shown step, through the map routes' `i0, j0, ni, nj` and the finest stride that
// keeps it within OVERVIEW_CELLS (1 once zoomed in far enough). scene.js asks for it at every
// field draw (windowFor) and draws it over the overview; the point readout, the range of the data
// and the wind arrows read it where it covers a point (sampler). A grid drawn whole never has one.

import * as api from './api.js';
import { markDirty, stats } from './redraw.js';
import { mapMessage } from './messages.js';
import { mission } from './mission.js';
import { timeline } from './timeline.js';
import { frames, OVERVIEW_CELLS } from './pump.js';
import { map } from './scene.js';

/** A pan or zoom is fetched once the view has not left what was asked for this long. */
const SETTLE_MS = 200;
/** The margin around the visible part, as a fraction of its size on each side. */
const MARGIN = 0.125;

export const win = {
  frame: null, // the window fetched: {layer, step, steps, i0, j0, ni, nj, stride, grid, maps}
  asked: null, // the target of the request under way
  next: null, // the target to ask for next (after SETTLE_MS, or after the request under way)
  done: '', // the key of the last target answered (or refused): not asked again until it changes
  timer: 0,
  ctrl: null,
  seq: 0, // the newest request; an answer to an older one is dropped
  fetches: 0, // map requests made for windows since the page loaded (clarity.debug())
};

/** A newly selected mission, or a view the overview suffices for: no window, nothing asked. */
export function resetWindow() {
  clearTimeout(win.timer);
  if (win.ctrl) win.ctrl.abort();
  const fetches = win.fetches;
  Object.assign(win, { frame: null, asked: null, next: null, done: '', timer: 0, ctrl: null, fetches });
  win.seq++;
}

/** The mission's whole grid (nodes), from the overview's (its first node is the grid's first). */
export function fullGrid() {
  const g = mission.grid;
  const s = mission.stride;
  const d = mission.spec.domain;
  const dx = g.dx_m / s;
  const dy = g.dy_m / s;
  return {
    nx: Math.round(d.width_m / dx), ny: Math.round(d.height_m / dy),
    x0_m: g.x0_m + 0.5 * g.dx_m - 0.5 * dx, y0_m: g.y0_m + 0.5 * g.dy_m - 0.5 * dy, dx_m: dx, dy_m: dy,
  };
}

const clamp = (v, lo, hi) => Math.min(hi, Math.max(lo, v));

/** The nodes of `g` whose cells meet [x0, x1] × [y0, y1] (m). */
function nodesOf(g, [x0, x1, y0, y1]) {
  const i0 = clamp(Math.floor((x0 - g.x0_m) / g.dx_m), 0, g.nx - 1);
  const j0 = clamp(Math.floor((y0 - g.y0_m) / g.dy_m), 0, g.ny - 1);
  const i1 = clamp(Math.ceil((x1 - g.x0_m) / g.dx_m), i0 + 1, g.nx);
  const j1 = clamp(Math.ceil((y1 - g.y0_m) / g.dy_m), j0 + 1, g.ny);
  return { i0, j0, ni: i1 - i0, nj: j1 - j0 };
}

const cells = (w, s) => Math.ceil(w.ni / s) * Math.ceil(w.nj / s);

/** The least stride that keeps window `w` within OVERVIEW_CELLS. */
function strideFor(w) {
  let s = 1;
  while (cells(w, s) > OVERVIEW_CELLS) s++;
  return s;
}

/** Whether window `a` holds the nodes of `need` at least as finely as `stride`. */
function covers(a, need, stride) {
  return !!a && a.stride <= stride && a.i0 <= need.i0 && a.j0 <= need.j0
    && a.i0 + a.ni >= need.i0 + need.ni && a.j0 + a.nj >= need.j0 + need.nj;
}

const sameData = (a, b) => a.layer === b.layer && a.steps.join() === b.steps.join();
const sameGeometry = (a, b) => !!a && !!b && a.i0 === b.i0 && a.j0 === b.j0 && a.ni === b.ni && a.nj === b.nj && a.stride === b.stride;
const keyOf = (t) => `${t.layer}|${t.steps}|${t.i0},${t.j0},${t.ni},${t.nj},${t.stride}`;

/**
 * The window the view wants for overview frame `f` of layer `def`, or null when the overview
 * suffices: the geometry of what is held or asked while it still fits the view (a new step or
 * layer keeps it), else the visible nodes with a margin, at the least stride within OVERVIEW_CELLS.
 */
function target(f, def, layer) {
  if (mission.stride <= 1 || !mission.grid || !map.domain || !f) return null;
  // Past steps need `?step=`; without it only the live window.
  if (timeline.mode === 'replay' && !frames.serverSteps) return null;
  const g = fullGrid();
  const need = nodesOf(g, map.visible());
  const stride = strideFor(need);
  if (stride >= mission.stride) return null;
  const data = { layer, names: def.maps, steps: def.maps.map((n) => f.maps[n].step), step: f.step };
  const [x0, x1, y0, y1] = map.visible();
  const mx = MARGIN * (x1 - x0);
  const my = MARGIN * (y1 - y0);
  const wide = nodesOf(g, [x0 - mx, x1 + mx, y0 - my, y1 + my]);
  const fresh = cells(wide, stride) <= OVERVIEW_CELLS ? wide : need;
  // What is held or asked serves on while it covers the view and is not much larger (zoomed in
  // far, each new step would fetch it all again).
  const fits = (w) => covers(w, need, stride) && cells(w, w.stride) <= 2 * cells(fresh, stride);
  const w = [win.frame, win.asked, win.next].find(fits) || { ...fresh, stride };
  return { ...data, i0: w.i0, j0: w.j0, ni: w.ni, nj: w.nj, stride: w.stride };
}

/** Asks for target `t` now: what is under way is superseded. */
async function start(t) {
  clearTimeout(win.timer);
  win.timer = 0;
  if (win.ctrl) win.ctrl.abort();
  const ctrl = new AbortController();
  const seq = ++win.seq;
  const id = mission.id;
  // The newest wish: anything waiting is superseded.
  Object.assign(win, { ctrl, asked: t, next: null });
  try {
    const box = { i0: t.i0, j0: t.j0, ni: t.ni, nj: t.nj };
    const got = await Promise.all(t.names.map((n, k) => {
      win.fetches++;
      const step = frames.serverSteps ? t.steps[k] : null;
      return api.getMap(id, n, { step, stride: t.stride, win: box, signal: ctrl.signal });
    }));
    if (seq !== win.seq || id !== mission.id) return;
    const maps = {};
    t.names.forEach((n, k) => { maps[n] = { values: got[k].values, step: got[k].step }; });
    win.frame = {
      layer: t.layer, step: t.step, steps: got.map((m) => m.step), i0: t.i0, j0: t.j0, ni: t.ni, nj: t.nj,
      stride: t.stride, grid: got[0].grid, maps,
    };
    markDirty('field');
  } catch (e) {
    if (seq !== win.seq || (e && e.name === 'AbortError')) return;
    stats.errors++;
    mapMessage(`window: ${e.message}`);
  } finally {
    if (seq === win.seq) {
      win.done = keyOf(t);
      win.asked = null;
      win.ctrl = null;
      // A new step or layer waited for this answer; a moved view waits for its timer.
      if (win.next && !win.timer) start(win.next);
    }
  }
}

/** Asks for `t` unless it is answered, under way or waiting; a moved view waits until it settles. */
function request(t) {
  const key = keyOf(t);
  if (win.done === key || (win.asked && keyOf(win.asked) === key) || (win.next && keyOf(win.next) === key)) return;
  const was = win.next || win.asked || win.frame;
  if (!sameGeometry(t, was)) {
    // A moved view: what is under way is for a view no longer shown.
    if (win.ctrl) win.ctrl.abort();
    win.seq++;
    win.asked = null;
    win.ctrl = null;
    win.next = t;
    clearTimeout(win.timer);
    win.timer = setTimeout(() => {
      win.timer = 0;
      if (win.next) start(win.next);
    }, SETTLE_MS);
  } else if (win.asked && win.asked.layer === t.layer) {
    win.next = t; // a newer step: after the answer under way
  } else if (!win.timer) {
    start(t);
  } else {
    win.next = t;
  }
}

/**
 * At each field draw, for overview frame `f` of layer `def` (scene.layer `layer`): asks for what
 * the view wants, and returns the window to draw over `f`, or null. Until the window of a new
 * step or view arrives, the last one of the layer stays (no flicker).
 */
export function windowFor(f, def, layer) {
  const t = target(f, def, layer);
  if (!t) {
    if (win.frame || win.asked || win.next) resetWindow();
    return null;
  }
  const w = win.frame;
  if (w && sameData(w, t) && sameGeometry(w, t)) {
    // What is held is what is wanted: anything waiting is for a view or step gone by.
    if (win.asked || win.next) {
      clearTimeout(win.timer);
      if (win.ctrl) win.ctrl.abort();
      Object.assign(win, { asked: null, next: null, timer: 0, ctrl: null });
      win.seq++;
    }
    return w;
  }
  request(t);
  if (!w || w.layer !== layer) return null;
  if (sameData(w, t)) return w;
  return [win.asked, win.next].some((a) => a && sameData(a, t)) ? w : null;
}

/** The nearest cell of grid `g` to (x, y) m, or -1 outside it. */
export function cellIndex(g, x, y) {
  const i = Math.floor((x - g.x0_m) / g.dx_m);
  const j = Math.floor((y - g.y0_m) / g.dy_m);
  return i < 0 || j < 0 || i >= g.nx || j >= g.ny ? -1 : j * g.nx + i;
}

/**
 * Values at points from `part` {grid, values} (the window) where it covers them, else from
 * `overview` {grid, values}: `(x, y) => [value, ...]` of each array of `values` (both hold the
 * same maps, in the same order), or null outside both.
 */
export function sampler(overview, part) {
  return (x, y) => {
    if (part) {
      const k = cellIndex(part.grid, x, y);
      if (k >= 0) return part.values.map((v) => v[k]);
    }
    const k = cellIndex(overview.grid, x, y);
    return k >= 0 ? overview.values.map((v) => v[k]) : null;
  };
}
