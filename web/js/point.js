// The point readout: hovering the map reads clarity, the estimate ± σ and the truth at the cursor
// (live from `GET .../point`, the filter's kriging off the grid; in replay from the nearest cell of
// that step's maps), and a click pins the point with its readout under the map.

import * as api from './api.js';
import { clock, km, f2 } from './format.js';
import { markDirty, stats } from './redraw.js';
import { mission } from './mission.js';
import { timeline } from './timeline.js';
import { frames, fetchInto, hasTruth } from './pump.js';
import { map, scene } from './scene.js';
import { win, cellIndex } from './window.js';

const $ = (id) => document.getElementById(id);

/** Listens to the map's overlay canvas (once, at start). */
export function initPointQuery() {

  /** The nearest grid cell of a point. */
  function cellOf(p) {
    const g = mission.grid;
    const i = Math.min(g.nx - 1, Math.max(0, Math.floor((p[0] - g.x0_m) / g.dx_m)));
    const j = Math.min(g.ny - 1, Math.max(0, Math.floor((p[1] - g.y0_m) / g.dy_m)));
    return j * g.nx + i;
  }

  function pointText(p, r) {
    const lines = [`(${km(p[0])}, ${km(p[1])}) km   step ${r.step} · t = ${clock(r.time_s)}${r.source ? `   (${r.source})` : ''}`];
    if (r.clarity !== null) lines.push(`clarity   ${r.clarity.toFixed(3)}`);
    if (r.mean) {
      const names = r.mean.length === 2 ? ['u', 'v'] : r.mean.map((_, c) => `c${c}`);
      lines.push(`estimate  ${r.mean.map((m, c) => `${names[c]} = ${f2(m)}${r.std ? ` ± ${f2(r.std[c])}` : ''}`).join(',  ')} m/s`);
    }
    if (r.truth) {
      const names = r.truth.length === 2 ? ['u', 'v'] : r.truth.map((_, c) => `c${c}`);
      lines.push(`truth     ${r.truth.map((m, c) => `${names[c]} = ${f2(m)}`).join(',  ')} m/s`);
    } else if (mission.spec && mission.spec.source) {
      lines.push('truth     – (not known yet)');
    }
    return lines.join('\n');
  }

  /**
   * The readout at `p` from the maps of the replayed step (whatever of them the page has): of the
   * zoomed window where it covers `p` and holds that map of that step, else of the overview.
   */
  function replayReadout(p) {
    const k = timeline.replayStep;
    const names = ['clarity', 'mean0', 'mean1', 'variance', 'truth0', 'truth1'];
    const i = cellOf(p);
    const w = win.frame;
    const iw = w && w.step === k ? cellIndex(w.grid, p[0], p[1]) : -1;
    const val = (n) => {
      if (iw >= 0 && w.maps[n]) return w.maps[n].values[iw];
      const f = frames.store.atOrBefore(k, [n]);
      return f && (frames.serverSteps ? f.step === k : true) ? f.maps[n].values[i] : null;
    };
    const v = Object.fromEntries(names.map((n) => [n, val(n)]));
    const comps = mission.spec.model.components >= 2 ? [0, 1] : [0];
    const mean = comps.map((c) => v[`mean${c}`]);
    const sd = v.variance === null ? null : Math.sqrt(Math.max(0, v.variance));
    return {
      step: k, time_s: k * mission.spec.sample_period_s, clarity: v.clarity,
      mean: mean.every((m) => m !== null) ? mean : null, std: sd === null ? null : comps.map(() => sd),
      truth: comps.every((c) => v[`truth${c}`] !== null) ? comps.map((c) => v[`truth${c}`]) : null,
      source: 'from the maps of the nearest cell',
    };
  }

  async function readPoint(p, target) {
    if (timeline.mode === 'replay') {
      if (frames.serverSteps) {
        const k = timeline.replayStep;
        const want = ['clarity', 'variance', ...(mission.spec.model.components >= 2 ? ['mean0', 'mean1'] : ['mean0'])];
        if (hasTruth(k)) want.push(...(mission.spec.model.components >= 2 ? ['truth0', 'truth1'] : ['truth0']));
        const missing = want.filter((n) => !frames.store.exact(k, [n]));
        if (missing.length) await fetchInto(k, missing, { live: false });
      }
      target(pointText(p, replayReadout(p)));
      return;
    }
    const r = await api.getJson(`/api/missions/${mission.id}/point?x=${p[0]}&y=${p[1]}`);
    target(pointText(p, r));
  }

  let hoverWanted = null;
  /** A readout of the hovered point is under way. */
  let reading = false;

  async function hoverPump() {
    if (reading) return;
    reading = true;
    try {
      while (hoverWanted) {
        const { p, px, py } = hoverWanted;
        hoverWanted = null;
        const box = $('hover-readout');
        await readPoint(p, (text) => {
          if (!scene.hover) return;
          box.textContent = text;
          box.hidden = false;
          const W = map.cssW;
          box.style.left = `${Math.min(px + 14, W - box.offsetWidth - 4)}px`;
          box.style.top = `${py + 14}px`;
        });
        await new Promise((r) => setTimeout(r, 120));
      }
    } catch (e) {
      $('hover-readout').hidden = true;
      stats.errors++;
    } finally {
      reading = false;
    }
  }

  function listen() {
    const canvas = $('map-overlay');
    const at = (ev) => {
      const r = canvas.getBoundingClientRect();
      const px = ev.clientX - r.left;
      const py = ev.clientY - r.top;
      return { p: map.world(px, py), px, py };
    };
    canvas.addEventListener('mousemove', (ev) => {
      if (mission.id === null || !mission.grid) return;
      const { p, px, py } = at(ev);
      scene.hover = p;
      markDirty('overlay');
      if (!p) {
        $('hover-readout').hidden = true;
        return;
      }
      hoverWanted = { p, px, py };
      hoverPump();
    });
    canvas.addEventListener('mouseleave', () => {
      scene.hover = null;
      hoverWanted = null;
      $('hover-readout').hidden = true;
      markDirty('overlay');
    });
    canvas.addEventListener('click', async (ev) => {
      // The end of a drag is not a click.
      if (map.dragged) {
        map.dragged = false;
        return;
      }
      if (mission.id === null || !mission.grid) return;
      const { p } = at(ev);
      if (!p) return;
      scene.pin = p;
      markDirty('overlay');
      try {
        await readPoint(p, (text) => {
          $('point-panel').textContent = text;
        });
      } catch (e) {
        $('point-panel').textContent = `point: ${e.message}`;
      }
    });
  }

  listen();
}
