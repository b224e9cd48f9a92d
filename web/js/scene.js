// The map: the field of the active layer (the frames pump.js fetched, and zoomed into a large
// grid the finer window of window.js over them), its colour bar, and the drones over it (each
// drone's position, heading, trail from the fleet's tracks, plans from the polled agents live or
// from the server's archive in replay), with the pinned and hovered points (point.js). Owns the
// MapView and its navigation (navigate.js) and what the map shows; main.js's frame loop calls
// drawMap() when the field or the overlay is dirty.

import { lut, droneColour } from './colors.js';
import { MapView, drawColorbar } from './map.js';
import { layerOf, layerRange, ticks } from './layers.js';
import { initNavigate } from './navigate.js';
import { dirty, markDirty, stats } from './redraw.js';
import { mapMessage } from './messages.js';
import { mission, drawMissionInfo } from './mission.js';
import { timeline, past } from './timeline.js';
import { windowFor, sampler } from './window.js';
import { fleet, agentCount, liveStatus } from './fleet.js';
import { frames, currentFrame, pumpLive, pumpReplay, FORCE_BUFFER } from './pump.js';

const $ = (id) => document.getElementById(id);

export const map = new MapView($('map-field'), $('map-overlay'));
map.onResize = () => markDirty('field', 'overlay', 'charts');
export const nav = initNavigate(map, $('map-overlay'), { onChange: () => markDirty('field', 'overlay') });

/** What the map shows. */
export const scene = {
  layer: 'clarity', // the active layer (layers.js)
  shown: null, // {step, mapStep, layer} of the drawn field
  pin: null, // the point clicked (point.js)
  hover: null, // the point under the cursor (point.js)
  plansDrawn: undefined, // how many drones' plans the overlay drew last
  windowDrawn: null, // the window drawn over a large grid's overview (window.js), or null
};

/** A newly selected mission: no field drawn, no points, all of the map in view. */
export function resetScene() {
  Object.assign(scene, { pin: null, hover: null, shown: null, windowDrawn: null });
  nav.fit();
}

/** What layer `name` draws (layers.js) for this mission. */
export const layerDef = (name) => layerOf(mission.spec, name);
/** The range of `def` for `values` (and a window's), as the Range select says (layers.js). */
const rangeOf = (def, values, more) => layerRange(def, values, $('range').value, more);

export function setLayer(name) {
  scene.layer = name;
  for (const r of document.querySelectorAll('input[name="layer"]')) r.checked = r.value === name;
  markDirty('field');
  frames.live.fetched = -1;
  if (mission.id !== null) {
    pumpLive();
    pumpReplay();
  }
}

/** The window drawn now (or null): the mission panel says what is drawn. */
function noteWindow(w) {
  if (JSON.stringify(w) === JSON.stringify(scene.windowDrawn)) return;
  scene.windowDrawn = w;
  drawMissionInfo();
}

function drawField() {
  if (!mission.spec) return;
  const def = layerDef(scene.layer);
  const f = currentFrame(def);
  const table = lut(def.lut);
  const replay = timeline.mode === 'replay';
  const colorbar = (range) => {
    const fmt = (v) => (Math.abs(v) < 10 && !Number.isInteger(v) ? v.toFixed(1) : String(v));
    drawColorbar($('colorbar'), table, range, ticks(...range), fmt);
    const follows = range !== def.range;
    $('colorbar-title').textContent = follows ? `${def.title}, range of this map` : def.title;
  };
  $('range').disabled = !def.follows;
  if (!f) {
    colorbar(def.range);
    map.drawField({ grid: null });
    scene.shown = null;
    noteWindow(null);
    if (def.truth && !mission.spec.source) mapMessage('not a simulated mission: no truth');
    else if (def.truth) mapMessage(replay ? 'no truth at this step' : 'waiting for the first truth');
    else if (replay && !frames.serverSteps && (frames.probed || FORCE_BUFFER)) mapMessage('no frame buffered this early: the page keeps the frames received since it loaded');
    else mapMessage(replay ? 'loading…' : 'waiting for the first map…');
    return;
  }
  const m = {};
  for (const n of def.maps) m[n] = f.maps[n].values;
  const grid = mission.grid;
  const values = def.value(m);
  // A large grid's finer window over the overview, where the view has one (window.js).
  const w = windowFor(f, def, scene.layer);
  const wm = {};
  if (w) for (const n of def.maps) wm[n] = w.maps[n].values;
  const part = w ? { grid: w.grid, values: def.value(wm) } : null;
  const range = rangeOf(def, values, part && part.values);
  colorbar(range);
  let arrows = null;
  if (def.arrows) {
    // Read from the window where it covers an arrow, else from the overview.
    const uv = (maps) => {
      const a = def.arrows(maps);
      return [a.u, a.v];
    };
    arrows = { at: sampler({ grid, values: uv(m) }, w && { grid: w.grid, values: uv(wm) }), max: range[1] };
  }
  map.drawField({ grid, values, table, range, arrows, part });
  const mapStep = f.maps[def.maps[0]].step;
  const shownWindow = w ? { i0: w.i0, j0: w.j0, ni: w.ni, nj: w.nj, stride: w.stride, step: w.step, mapStep: w.steps[0] } : null;
  scene.shown = { step: f.step, mapStep, layer: scene.layer, window: shownWindow };
  noteWindow(shownWindow);
  stats.fieldDraws++;
  stats.drawnStep = f.step;
  if (replay && mapStep !== timeline.replayStep) {
    mapMessage(`showing step ${mapStep} (the nearest kept at or before step ${timeline.replayStep})`);
  } else if (def.truth && mapStep !== f.step) {
    mapMessage(`truth of step ${mapStep}`);
  } else {
    mapMessage('');
  }
}

/** Where the committed plan is at mission time `t` (interpolated; clamped to its ends). */
function planAt(track, t) {
  const ps = track.positions;
  const f = (t - track.t0) / track.dt;
  if (f <= 0) return ps[0];
  if (f >= ps.length - 1) return ps[ps.length - 1];
  const k = Math.floor(f);
  const a = f - k;
  return [ps[k][0] * (1 - a) + ps[k + 1][0] * a, ps[k][1] * (1 - a) + ps[k + 1][1] * a];
}

/** The trail length asked for (steps). */
export function trailLength() {
  return Math.max(0, Number($('trail-length').value) || 0);
}

/** The overlay's scene now: every drone where it is (or was, in replay), its trail and plans. */
function overlayScene() {
  const trailLen = trailLength();
  const showPlans = $('show-plans').checked;
  const replay = timeline.mode === 'replay';
  const step = replay ? timeline.replayStep : Number.MAX_SAFE_INTEGER;
  // In replay every drone is where the server's archive has it at the replayed step.
  const fleetThen = replay ? past.at(timeline.replayStep) : null;
  const over = mission.view && mission.view.status === 'finished';
  const drones = [];
  for (let i = 0; i < agentCount(); i++) {
    const view = fleet.agents[i];
    const brief = fleet.briefs[i];
    const tel = view && view.telemetry;
    const at = fleet.tracks.at(i, step);
    let pos = at ? at.pos : null;
    let heading = at ? at.heading : null;
    let status = liveStatus(i) || 'active';
    if (!replay) {
      if (brief && brief.position) pos = brief.position;
      else if (!pos && tel) pos = tel.position;
      if (tel && Math.hypot(tel.velocity[0], tel.velocity[1]) > 1e-6) heading = tel.velocity;
    } else {
      const then = fleetThen && fleetThen.agents[i];
      if (fleetThen) pos = then && then.position ? then.position : null;
      const rec = fleet.tracks.record(i, timeline.replayStep);
      status = (rec && rec.status) || 'active';
    }
    const d = {
      i,
      colour: droneColour(i),
      status,
      pos,
      heading,
      trail: trailLen > 0 ? fleet.tracks.trail(i, step, trailLen + 1) : [],
      plan: null,
      nominal: null,
      ts: null,
    };
    // Plans only of drones that still fly: not of a finished mission, nor of a lost or finished
    // drone (a lost drone's committed plan stays reserved by the server: it is drawn, alone).
    const flying = !over && status === 'active';
    if (!replay && showPlans && !over && status !== 'finished') {
      if (view && view.plan) {
        d.plan = { positions: view.plan.track.positions, tube: view.plan.tube_radius };
        if (flying && tel && Number.isFinite(tel.switch_time_s)) d.ts = planAt(view.plan.track, tel.switch_time_s);
      }
      if (flying && tel && tel.nominal && tel.nominal.length) d.nominal = tel.nominal;
    } else if (replay && showPlans && fleetThen && fleetThen.agents[i]) {
      // The plans held at the replayed step; the tube radius is the mission's, T_S is not archived.
      const a = fleetThen.agents[i];
      if (a.committed.length) d.plan = { positions: a.committed, tube: view && view.plan ? view.plan.tube_radius : 0 };
      if (a.nominal.length) d.nominal = a.nominal;
    }
    drones.push(d);
  }
  scene.plansDrawn = drones.filter((d) => d.plan || d.nominal || d.ts).length;
  const followed = nav.following !== null ? drones[nav.following] : null;
  if (followed && nav.track(followed.pos)) markDirty('field');
  return { spec: mission.spec, drones, highlight: fleet.highlight, pin: scene.pin, hover: scene.hover };
}

/** Draws what is dirty of the map: the field, the overlay. */
export function drawMap() {
  const t0 = performance.now();
  // The scene first: following a drone moves the view, which the field must be drawn in.
  const sc = dirty.overlay && mission.spec ? overlayScene() : null;
  if (dirty.field) {
    dirty.field = false;
    drawField();
  }
  if (sc) {
    dirty.overlay = false;
    map.drawOverlay(sc);
    stats.overlayDraws++;
  }
  stats.mapMs += performance.now() - t0;
}
