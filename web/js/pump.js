// The maps of the field (`GET .../maps/{name}`, binary f32) fetched into the page's FrameStore
// (frames.js). Live: the latest step's whenever a newer step exists, one fetch at a time, newest
// wins (the active layer's maps and, while the server cannot answer `?step=k`, every layer's,
// kept in a bounded buffer for replay). Replay, with `?step=` support: the replayed step's maps of
// the active layer (a cache then). Also which frame the field draws now (scene.js). Whether the
// server answers `?step=` is probed by polls.js.

import * as api from './api.js';
import { FrameStore } from './frames.js';
import { markDirty, stats } from './redraw.js';
import { mapMessage } from './messages.js';
import { mission } from './mission.js';
import { timeline } from './timeline.js';
import { scene, layerDef } from './scene.js';

/** Replay buffer while the server cannot answer `?step=k` (bytes of f32 maps). */
const BUFFER_BUDGET = 24 << 20;
/** Frames kept as a cache once it can. */
const CACHE_FRAMES = 48;
/**
 * Most cells a map is fetched with. A larger grid (a large domain on tiles) is fetched as a
 * decimated overview, every `overviewStride()`-th node of each row and column (the map routes'
 * `?stride=`): a 400 × 400 grid as 200 × 200, a quarter of the bytes and of the drawing. Zoomed
 * in, window.js draws the part in view finer over it, also within OVERVIEW_CELLS.
 */
export const OVERVIEW_CELLS = 256 * 256;

/** The stride of the mission's overview: 1 up to OVERVIEW_CELLS grid nodes. */
export function overviewStride() {
  const n = mission.view ? mission.view.feasibility.grid_points : 0;
  return n > OVERVIEW_CELLS ? Math.ceil(Math.sqrt(n / OVERVIEW_CELLS)) : 1;
}

/** `?replay=buffer`: replay from the page's own buffer even if the server answers `?step=`. */
export const FORCE_BUFFER = new URL(window.location.href).searchParams.get('replay') === 'buffer';

export const frames = {
  store: new FrameStore(BUFFER_BUDGET), // the maps by step
  serverSteps: false, // the server answers `?step=k` (polls.js probes it)
  probing: false,
  probed: false, // a probe has been answered, either way
  live: { fetching: false, fetched: -1 }, // the live pump: the latest step fetched
  replay: { fetching: false },
};

/** A newly selected mission: no frames, and `?step=` support unknown. */
export function resetFrames() {
  Object.assign(frames, {
    store: new FrameStore(BUFFER_BUDGET), serverSteps: false, probing: false, probed: false,
    live: { fetching: false, fetched: -1 }, replay: { fetching: false },
  });
}

/** The probe found `?step=` support: the buffer becomes a cache, and a replay asks the server. */
export function serverAnswersSteps() {
  frames.serverSteps = true;
  frames.store.trim(CACHE_FRAMES, timeline.latest.step);
  if (timeline.mode === 'replay') pumpReplay();
}

const isTruthMap = (name) => name.startsWith('truth') || name.startsWith('error');

/** The latest step whose truth is known (from the history's RMSE), or -1. */
function latestTruthStep() {
  const hist = mission.hist;
  for (let k = hist.length - 1; k >= 0; k--) if (hist[k] && hist[k].rmse !== null && hist[k].rmse !== undefined) return k;
  return -1;
}

export function hasTruth(step) {
  const h = mission.hist[step];
  return !!h && h.rmse !== null && h.rmse !== undefined;
}

/** The maps fetched live: the active layer's, and while replay comes from the buffer, every layer's. */
function liveNames() {
  const names = new Set(layerDef(scene.layer).maps);
  if (!frames.serverSteps) {
    for (const l of ['clarity', 'wind', 'sigma']) for (const n of layerDef(l).maps) names.add(n);
    if (mission.spec.source) for (const l of ['truth', 'error']) for (const n of layerDef(l).maps) names.add(n);
  }
  // Truth maps only once a truth of a kept step is known (else the server answers 404).
  const t = latestTruthStep();
  const fresh = t >= 0 && (frames.serverSteps || t >= timeline.latest.step - 12);
  return [...names].filter((n) => !isTruthMap(n) || fresh);
}

/** Fetches the maps `names` of `step` (live: the latest) into the store; the step filed under, or null. */
export async function fetchInto(step, names, { live }) {
  const id = mission.id;
  // The overview's stride needs the view's grid size.
  if (!mission.view) return null;
  const truthStep = latestTruthStep();
  const stride = overviewStride();
  const got = await Promise.all(names.map(async (n) => {
    // Live truth maps come from the latest step with a truth; with `?step=` support that step
    // is asked for by number so that it is the archived one even when no kept step has a truth.
    let at = live ? null : step;
    if (live && isTruthMap(n) && frames.serverSteps) at = truthStep;
    const m = await api.getMap(id, n, { step: at, stride });
    stats.mapsFetched++;
    return [n, m];
  }));
  if (id !== mission.id) return null;
  if (!mission.grid) {
    // The grid the maps are drawn on: the overview's when decimated.
    mission.grid = got[0][1].grid;
    mission.stride = stride;
  }
  // A live frame is filed under the step of its first non-truth map.
  const main = got.find(([n]) => !isTruthMap(n)) || got[0];
  const key = live ? main[1].step : step;
  for (const [n, m] of got) frames.store.put(key, live ? main[1].time_s : m.time_s, n, m.values, m.step);
  if (frames.serverSteps) frames.store.trim(CACHE_FRAMES, timeline.mode === 'live' ? key : timeline.replayStep);
  return key;
}

/** Fetches the latest maps whenever a newer step exists; one fetch at a time, newest wins. */
export async function pumpLive() {
  if (frames.live.fetching || mission.id === null) return;
  frames.live.fetching = true;
  try {
    while (mission.id !== null && frames.live.fetched < timeline.latest.step) {
      const want = timeline.latest.step;
      const names = liveNames();
      const key = await fetchInto(want, names, { live: true });
      if (key === null) break;
      frames.live.fetched = Math.max(want, key);
      if (timeline.mode === 'live') markDirty('field');
    }
  } catch (e) {
    stats.errors++;
    mapMessage(`map: ${e.message}`);
  } finally {
    frames.live.fetching = false;
  }
}

/** With `?step=` support: fetches the replayed step's maps of the active layer if not cached. */
export async function pumpReplay() {
  if (frames.replay.fetching || !frames.serverSteps || timeline.mode !== 'replay') return;
  frames.replay.fetching = true;
  try {
    for (;;) {
      const k = timeline.replayStep;
      const def = layerDef(scene.layer);
      if (def.truth && !hasTruth(k)) break;
      if (frames.store.exact(k, def.maps)) break;
      await fetchInto(k, def.maps, { live: false });
      markDirty('field');
      if (timeline.mode !== 'replay' || timeline.replayStep === k) break;
    }
  } catch (e) {
    stats.errors++;
    mapMessage(`replay: ${e.message}`);
  } finally {
    frames.replay.fetching = false;
  }
}

/** The frame of layer `def` to draw now, or null. */
export function currentFrame(def) {
  if (timeline.mode === 'live') {
    return frames.store.atOrBefore(Number.MAX_SAFE_INTEGER, def.maps);
  }
  const k = timeline.replayStep;
  if (frames.serverSteps) return frames.store.exact(k, def.maps);
  return frames.store.atOrBefore(k, def.maps);
}
