// `window.clarity`: a handle for tests and for the curious, read-only by convention: `state`, the
// page's state under the flat names it had when it was one object (`clarity.state.spec`,
// `.tracks`, `.pin`, …, `.window`: the zoomed window with its values), each read from the module
// that owns it now; `debug()`, the counters and what is shown; `screenOf(x, y)`, where a map point
// is on the page.

import { dirty, stats } from './redraw.js';
import { mission } from './mission.js';
import { timeline } from './timeline.js';
import { frames } from './pump.js';
import { fleet, agentCount } from './fleet.js';
import { scene, map, nav } from './scene.js';
import { win } from './window.js';
import { alerts, timers, inflight } from './polls.js';

/** The flat names, by the state object that owns each. */
const OWNED = [
  [mission, ['id', 'view', 'spec', 'grid', 'hist']],
  [timeline, ['latest', 'mode', 'replayStep', 'replayTime', 'playing']],
  [frames, ['serverSteps', 'probing', 'probed', 'live', 'replay']],
  [fleet, ['agents', 'briefs', 'processes', 'seen', 'stopping', 'tracks', 'prefilled', 'seriesLoaded', 'highlight']],
  [scene, ['layer', 'shown', 'pin', 'hover', 'plansDrawn']],
];

const state = {};
for (const [owner, names] of OWNED) {
  for (const n of names) Object.defineProperty(state, n, { get: () => owner[n], enumerable: true });
}
for (const [n, get] of Object.entries({
  frames: () => frames.store,
  missionList: () => mission.list,
  dirty: () => dirty,
  stats: () => stats,
  timers: () => timers,
  inflight: () => inflight,
  window: () => win.frame,
})) {
  Object.defineProperty(state, n, { get, enumerable: true });
}

/** The zoomed window held (window.js), without its values (`state.window` has them). */
function windowState() {
  const w = win.frame;
  if (!w) return null;
  const { i0, j0, ni, nj, stride, step, layer, grid } = w;
  return { i0, j0, ni, nj, stride, step, layer, steps: w.steps, nx: grid.nx, ny: grid.ny, drawn: !!(scene.shown && scene.shown.window) };
}

window.clarity = {
  state,
  debug() {
    return {
      mission: mission.id, mode: timeline.mode, layer: scene.layer, latestStep: timeline.latest.step, replayStep: timeline.replayStep,
      shown: scene.shown, serverSteps: frames.serverSteps, frames: frames.store.steps.length, frameBytes: frames.store.bytes,
      agents: agentCount(), status: mission.view ? mission.view.status : null, highlight: fleet.highlight, ...stats,
      playing: timeline.playing, probed: frames.probed, plansDrawn: scene.plansDrawn, zoom: map.zoom, center: map.center, following: nav.following,
      markers: map.markers, labels: map.labels, arrowKey: map.arrowKey, alerts: alerts.texts(),
      visible: map.domain ? map.visible() : null, window: windowState(), windowFetches: win.fetches,
    };
  },
  /** Page coordinates (CSS px) of the map point (x, y) m. */
  screenOf(x, y) {
    const r = document.getElementById('map-overlay').getBoundingClientRect();
    return { x: r.left + map.sx(x), y: r.top + map.sy(y) };
  },
};
