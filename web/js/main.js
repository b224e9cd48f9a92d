// The Clarity dashboard: one mission at a time, live by default, any past moment on the scrubber.
//
// Data flow: `GET /api/missions/{id}` for the spec; the SSE `step` events for the latest step, the
// clarity statistics and the agents' positions (kept per step in `Tracks` for trails and replay);
// the binary f32 maps of the active layer (and, while the server cannot answer `?step=k`, of
// every layer, kept in the bounded `FrameStore` for replay); `GET .../agents` for plans, nominal
// plans and telemetry, `GET .../trajectories?step=k` for every drone's position and plans at a
// replayed step (`Past`); `GET .../agents/series` once on load (and after missed events) for every
// drone's battery, state and counters at every archived step (the battery chart and the replayed
// table), and `?from=k&to=k` of it for a replayed step; `GET .../history` for the RMSE and the
// steps that have a truth; `GET .../fleet` for the launched processes. Drawing happens in one
// requestAnimationFrame loop, only for what changed. The fleet table is fleet.js, alerts
// alerts.js, keys keys.js, moving around the map navigate.js.

import * as api from './api.js';
import { lut, droneColour } from './colors.js';
import { MapView, drawColorbar } from './map.js';
import { layerOf, layerRange, ticks } from './layers.js';
import { clock, km, escapeHtml } from './format.js';
import { initPointQuery } from './point.js';
import { initActions } from './actions.js';
import { drawChart } from './charts.js';
import { FrameStore, Tracks } from './frames.js';
import { initSetup, openSetup } from './setup.js';
import * as feasibility from './feasibility.js';
import { Past, putSeries } from './past.js';
import { Alerts, Watch } from './alerts.js';
import { initKeys } from './keys.js';
import { drawFleet, liveStatus, batteryClass, BATTERY_LOW } from './fleet.js';
import { initNavigate } from './navigate.js';

const $ = (id) => document.getElementById(id);

/** Replay buffer while the server cannot answer `?step=k` (bytes of f32 maps). */
const BUFFER_BUDGET = 24 << 20;
/** Frames kept as a cache once it can. */
const CACHE_FRAMES = 48;
const AGENTS_PERIOD_MS = 1000;
const HISTORY_PERIOD_MS = 3000;
const MISSION_PERIOD_MS = 2000;
const LIST_PERIOD_MS = 10000;
const FLEET_PERIOD_MS = 2000;
/** A failed probe of `?step=` is repeated after this long (the first is made at once). */
const PROBE_PERIOD_MS = 10000;
/** `?replay=buffer`: replay from the page's own buffer even if the server answers `?step=`. */
const FORCE_BUFFER = new URL(window.location.href).searchParams.get('replay') === 'buffer';

const S = {
  id: null,
  view: null,
  spec: null,
  grid: null,
  latest: { step: -1, time_s: 0 },
  hist: [], // HistoryPoint by step
  agents: [], // AgentView by index
  briefs: [], // the latest SSE AgentBrief by index
  tracks: new Tracks(),
  frames: new FrameStore(BUFFER_BUDGET),
  serverSteps: false,
  probing: false,
  probed: false,
  processes: [], // the server's launched process of each agent, by index
  stopping: false, // a Stop is under way: the exits it causes raise no alert
  seen: new Map(), // agent → {time_s, wall, first}: when the page saw its telemetry change
  mode: 'live',
  replayStep: 0,
  replayTime: 0,
  playing: false,
  layer: 'clarity',
  highlight: null,
  pin: null,
  hover: null,
  shown: null, // {step, mapStep, layer} of the drawn field
  stop: null, // ends the SSE subscription
  dirty: { field: true, overlay: true, charts: true, table: true },
  stats: { events: 0, lagged: 0, mapsFetched: 0, fieldDraws: 0, overlayDraws: 0, drawnStep: -1, errors: 0, mapMs: 0 },
  live: { fetching: false, fetched: -1 },
  replay: { fetching: false },
  timers: { agents: 0, history: 0, mission: 0, list: 0, probe: -Infinity, fleet: 0 },
  inflight: { agents: false, history: false, mission: false, list: false, point: false, fleet: false, series: false },
  seriesLoaded: false, // the server's fleet series has filled `tracks` up to when the page loaded
};

const map = new MapView($('map-field'), $('map-overlay'));
map.onResize = () => markDirty('field', 'overlay', 'charts');
const alerts = new Alerts($('alerts'));
const watch = new Watch();
const past = new Past({
  onFleet: (k, fleet) => {
    // The archive's positions join the page's tracks: trails and the table's speed use them.
    for (const a of fleet.agents) {
      if (a.position) S.tracks.put(fleet.step, fleet.time_s, a.agent, { pos: a.position });
    }
    if (S.mode === 'replay') markDirty('overlay', 'table');
  },
  onSeries: (k, series) => {
    // The replayed step's batteries, states and counters as the server archived them.
    putSeries(S.tracks, series);
    markDirty('charts', 'table');
  },
  onError: (e) => {
    S.stats.errors++;
    mapMessage(`fleet at a past step: ${e.message}`);
  },
});
const nav = initNavigate(map, $('map-overlay'), { onChange: () => markDirty('field', 'overlay') });

function markDirty(...what) {
  for (const w of what) S.dirty[w] = true;
}

// ---------------------------------------------------------------------------------------------
// Messages
// ---------------------------------------------------------------------------------------------

function message(text, kind = '') {
  const el = $('action-message');
  el.textContent = text;
  el.className = `message ${kind}`;
}

function mapMessage(text) {
  const el = $('map-message');
  el.hidden = !text;
  el.textContent = text || '';
}

// ---------------------------------------------------------------------------------------------
// Layers
// ---------------------------------------------------------------------------------------------

/** What layer `name` draws (layers.js) for this mission. */
const layerDef = (name) => layerOf(S.spec, name);
/** The range of `def` for `values`, as the Range select says (layers.js). */
const rangeOf = (def, values) => layerRange(def, values, $('range').value);

const isTruthMap = (name) => name.startsWith('truth') || name.startsWith('error');

/** The latest step whose truth is known (from the history's RMSE), or -1. */
function latestTruthStep() {
  for (let k = S.hist.length - 1; k >= 0; k--) if (S.hist[k] && S.hist[k].rmse !== null && S.hist[k].rmse !== undefined) return k;
  return -1;
}

function hasTruth(step) {
  const h = S.hist[step];
  return !!h && h.rmse !== null && h.rmse !== undefined;
}

/** The maps fetched live: the active layer's, and while replay comes from the buffer, every layer's. */
function liveNames() {
  const names = new Set(layerDef(S.layer).maps);
  if (!S.serverSteps) {
    for (const l of ['clarity', 'wind', 'sigma']) for (const n of layerDef(l).maps) names.add(n);
    if (S.spec.source) for (const l of ['truth', 'error']) for (const n of layerDef(l).maps) names.add(n);
  }
  // Truth maps only once a truth of a kept step is known (else the server answers 404).
  const t = latestTruthStep();
  const fresh = t >= 0 && (S.serverSteps || t >= S.latest.step - 12);
  return [...names].filter((n) => !isTruthMap(n) || fresh);
}

// ---------------------------------------------------------------------------------------------
// Map frames: live, and replay
// ---------------------------------------------------------------------------------------------

async function fetchInto(step, names, { live }) {
  const id = S.id;
  const truthStep = latestTruthStep();
  const got = await Promise.all(names.map(async (n) => {
    // Live truth maps come from the latest step with a truth; with `?step=` support that step
    // is asked for by number so that it is the archived one even when no kept step has a truth.
    let at = live ? null : step;
    if (live && isTruthMap(n) && S.serverSteps) at = truthStep;
    const m = await api.getMap(id, n, { step: at });
    S.stats.mapsFetched++;
    return [n, m];
  }));
  if (id !== S.id) return null;
  if (!S.grid) {
    S.grid = got[0][1].grid;
  }
  // A live frame is filed under the step of its first non-truth map.
  const main = got.find(([n]) => !isTruthMap(n)) || got[0];
  const key = live ? main[1].step : step;
  for (const [n, m] of got) S.frames.put(key, live ? main[1].time_s : m.time_s, n, m.values, m.step);
  if (S.serverSteps) S.frames.trim(CACHE_FRAMES, S.mode === 'live' ? key : S.replayStep);
  return key;
}

/** Fetches the latest maps whenever a newer step exists; one fetch at a time, newest wins. */
async function pumpLive() {
  if (S.live.fetching || S.id === null) return;
  S.live.fetching = true;
  try {
    while (S.id !== null && S.live.fetched < S.latest.step) {
      const want = S.latest.step;
      const names = liveNames();
      const key = await fetchInto(want, names, { live: true });
      if (key === null) break;
      S.live.fetched = Math.max(want, key);
      if (S.mode === 'live') markDirty('field');
    }
  } catch (e) {
    S.stats.errors++;
    mapMessage(`map: ${e.message}`);
  } finally {
    S.live.fetching = false;
  }
}

/** With `?step=` support: fetches the replayed step's maps of the active layer if not cached. */
async function pumpReplay() {
  if (S.replay.fetching || !S.serverSteps || S.mode !== 'replay') return;
  S.replay.fetching = true;
  try {
    for (;;) {
      const k = S.replayStep;
      const def = layerDef(S.layer);
      if (def.truth && !hasTruth(k)) break;
      if (S.frames.exact(k, def.maps)) break;
      await fetchInto(k, def.maps, { live: false });
      markDirty('field');
      if (S.mode !== 'replay' || S.replayStep === k) break;
    }
  } catch (e) {
    S.stats.errors++;
    mapMessage(`replay: ${e.message}`);
  } finally {
    S.replay.fetching = false;
  }
}

/**
 * Whether the server answers `?step=k` with the maps of step k (an older one ignores it): asked
 * as soon as the mission has a step 1 (step 0 is then told apart from the latest), again every
 * 10 s while it fails.
 */
async function probeSteps() {
  if (S.serverSteps || S.probing || S.latest.step < 1 || S.id === null || FORCE_BUFFER) return;
  const id = S.id;
  S.probing = true;
  S.timers.probe = performance.now();
  try {
    const m = await api.getMap(id, 'clarity', { step: 0 });
    if (id === S.id && m.step === 0) {
      S.serverSteps = true;
      S.frames.trim(CACHE_FRAMES, S.latest.step);
      if (S.mode === 'replay') pumpReplay();
    }
  } catch {
    // Not supported (or not now): ask again later.
  } finally {
    if (id === S.id) {
      S.probing = false;
      S.probed = true;
      markDirty('field');
    }
  }
}

/** The frame to draw now, or null and why not. */
function currentFrame(def) {
  if (S.mode === 'live') {
    return S.frames.atOrBefore(Number.MAX_SAFE_INTEGER, def.maps);
  }
  const k = S.replayStep;
  if (S.serverSteps) return S.frames.exact(k, def.maps);
  return S.frames.atOrBefore(k, def.maps);
}

function drawField() {
  if (!S.spec) return;
  const def = layerDef(S.layer);
  const f = currentFrame(def);
  const table = lut(def.lut);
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
    S.shown = null;
    if (def.truth && !S.spec.source) mapMessage('not a simulated mission: no truth');
    else if (def.truth) mapMessage(S.mode === 'replay' ? 'no truth at this step' : 'waiting for the first truth');
    else if (S.mode === 'replay' && !S.serverSteps && (S.probed || FORCE_BUFFER)) mapMessage('no frame buffered this early: the page keeps the frames received since it loaded');
    else mapMessage(S.mode === 'replay' ? 'loading…' : 'waiting for the first map…');
    return;
  }
  const m = {};
  for (const n of def.maps) m[n] = f.maps[n].values;
  const grid = S.grid;
  const values = def.value(m);
  const range = rangeOf(def, values);
  colorbar(range);
  const arrows = def.arrows ? { ...def.arrows(m), max: range[1] } : null;
  map.drawField({ grid, values, table, range, arrows });
  const mapStep = f.maps[def.maps[0]].step;
  S.shown = { step: f.step, mapStep, layer: S.layer };
  S.stats.fieldDraws++;
  S.stats.drawnStep = f.step;
  if (S.mode === 'replay' && mapStep !== S.replayStep) {
    mapMessage(`showing step ${mapStep} (the nearest kept at or before step ${S.replayStep})`);
  } else if (def.truth && mapStep !== f.step) {
    mapMessage(`truth of step ${mapStep}`);
  } else {
    mapMessage('');
  }
}

// ---------------------------------------------------------------------------------------------
// Drones
// ---------------------------------------------------------------------------------------------

function agentCount() {
  return Math.max(S.agents.length, S.briefs.length, S.tracks.agents);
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
function trailLength() {
  return Math.max(0, Number($('trail-length').value) || 0);
}

function scene() {
  const trailLen = trailLength();
  const showPlans = $('show-plans').checked;
  const replay = S.mode === 'replay';
  const step = replay ? S.replayStep : Number.MAX_SAFE_INTEGER;
  // In replay every drone is where the server's archive has it at the replayed step.
  const fleetThen = replay ? past.at(S.replayStep) : null;
  const over = S.view && S.view.status === 'finished';
  const drones = [];
  for (let i = 0; i < agentCount(); i++) {
    const view = S.agents[i];
    const brief = S.briefs[i];
    const tel = view && view.telemetry;
    const at = S.tracks.at(i, step);
    let pos = at ? at.pos : null;
    let heading = at ? at.heading : null;
    let status = liveStatus(S, i) || 'active';
    if (!replay) {
      if (brief && brief.position) pos = brief.position;
      else if (!pos && tel) pos = tel.position;
      if (tel && Math.hypot(tel.velocity[0], tel.velocity[1]) > 1e-6) heading = tel.velocity;
    } else {
      const then = fleetThen && fleetThen.agents[i];
      if (fleetThen) pos = then && then.position ? then.position : null;
      const rec = S.tracks.record(i, S.replayStep);
      status = (rec && rec.status) || 'active';
    }
    const d = {
      i,
      colour: droneColour(i),
      status,
      pos,
      heading,
      trail: trailLen > 0 ? S.tracks.trail(i, step, trailLen + 1) : [],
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
  S.plansDrawn = drones.filter((d) => d.plan || d.nominal || d.ts).length;
  const followed = nav.following !== null ? drones[nav.following] : null;
  if (followed && nav.track(followed.pos)) markDirty('field');
  return { spec: S.spec, drones, highlight: S.highlight, pin: S.pin, hover: S.hover };
}

// ---------------------------------------------------------------------------------------------
// Charts
// ---------------------------------------------------------------------------------------------

function drawCharts() {
  if (!S.spec) return;
  const xs = [];
  const mean = [];
  const p5 = [];
  const rmse = [];
  for (const h of S.hist) {
    if (!h) continue;
    xs.push(h.time_s);
    mean.push(h.mean);
    p5.push(h.p5);
    rmse.push(h.rmse === undefined ? null : h.rmse);
  }
  const end = S.spec.duration_s || Math.max(S.latest.time_s, S.spec.sample_period_s * 10);
  const x = [0, end];
  const cursor = S.mode === 'replay' ? S.replayStep * S.spec.sample_period_s : null;
  drawChart($('chart-clarity'), {
    series: [
      { xs, ys: mean, colour: '#4fa3ff', label: 'mean', width: 2 },
      { xs, ys: p5, colour: '#9ad0ff', dash: [4, 3], label: '5th percentile' },
    ],
    lines: [{ y: S.spec.target.default, colour: '#f2f2f2', label: `target ${S.spec.target.default}` }],
    x, y: [0, 1], cursor, units: 'clarity',
  });
  drawChart($('chart-rmse'), {
    series: [{ xs, ys: rmse, colour: '#f28e2b', label: S.spec.source ? 'RMSE' : 'no truth', width: 2 }],
    x, y: null, cursor, units: 'm/s',
  });
  const T = S.tracks;
  const series = [];
  const txs = Array.from(T.time.subarray(0, T.n));
  let first = null;
  for (let a = 0; a < T.agents; a++) {
    const ys = new Array(T.n);
    for (let r = 0; r < T.n; r++) {
      ys[r] = T.battery[r * T.agents + a] * 100;
      if (Number.isFinite(ys[r]) && (first === null || T.step[r] < first)) first = T.step[r];
    }
    series.push({ xs: txs, ys, colour: droneColour(a), width: a === S.highlight ? 3 : 1.4 });
  }
  drawChart($('chart-battery'), { series, x, y: [0, 100], cursor, units: '%' });
  drawBatteryLegend(first);
}

/**
 * Under the battery chart: each drone's swatch, number and battery (at the replayed step in
 * replay), a click highlights it; and, if the server's fleet series did not load, from when the
 * page holds batteries.
 */
function drawBatteryLegend(first) {
  const box = $('battery-legend');
  const n = agentCount();
  while (box.children.length > n) box.lastChild.remove();
  while (box.children.length < n) {
    const i = box.children.length;
    const b = document.createElement('button');
    b.type = 'button';
    b.className = 'legend-item';
    b.dataset.agent = String(i);
    b.innerHTML = `<span class="swatch" style="background:${droneColour(i)}"></span><span class="legend-text"></span>`;
    b.addEventListener('click', () => select(i));
    box.append(b);
  }
  for (let i = 0; i < n; i++) {
    const b = box.children[i];
    let battery = null;
    if (S.mode === 'replay') {
      const rec = S.tracks.record(i, S.replayStep);
      battery = rec ? rec.battery : null;
    } else {
      const v = S.agents[i];
      const brief = S.briefs[i];
      battery = brief && Number.isFinite(brief.battery) ? brief.battery : v && v.telemetry ? v.telemetry.battery : null;
    }
    const text = `#${i} ${battery === null ? '–' : `${Math.round(battery * 100)}%`}`;
    const t = b.querySelector('.legend-text');
    if (t.textContent !== text) t.textContent = text;
    b.className = `legend-item ${batteryClass(battery)}${S.highlight === i ? ' selected' : ''}`;
  }
  const note = !S.seriesLoaded && first !== null && first > 0 && S.latest.step > 0
    ? `from step ${first}, when this page began receiving them (the server's series did not load)`
    : '';
  if ($('battery-note').textContent !== note) $('battery-note').textContent = note;
}

// ---------------------------------------------------------------------------------------------
// Fleet table (fleet.js)
// ---------------------------------------------------------------------------------------------

/** Highlights drone i everywhere (again: clears it). */
function select(i) {
  S.highlight = S.highlight === i ? null : i;
  markDirty('overlay', 'table', 'charts');
}

function drawTable() {
  const n = agentCount();
  drawFleet(S, { count: n, onSelect: select, now: performance.now() });
  nav.syncDrones(n);
}

// ---------------------------------------------------------------------------------------------
// Header, timeline
// ---------------------------------------------------------------------------------------------

function drawHeader() {
  const v = S.view;
  const status = v ? v.status : '–';
  const chip = $('mission-status');
  chip.textContent = status;
  chip.className = `chip ${status}`;
  $('mission-clock').textContent = S.latest.step >= 0 ? `step ${S.latest.step} · ${clock(S.latest.time_s)}` : '–';
  const badge = $('mode-badge');
  badge.textContent = S.mode === 'live' ? 'LIVE' : 'REPLAY';
  badge.className = `badge ${S.mode}`;
  document.body.classList.toggle('replay', S.mode === 'replay');
  const scrub = $('scrub');
  scrub.max = String(Math.max(0, S.latest.step));
  if (S.mode === 'live') scrub.value = scrub.max;
  else if (document.activeElement !== scrub) scrub.value = String(S.replayStep);
  const dt = S.spec ? S.spec.sample_period_s : 0;
  $('time-label').textContent = S.mode === 'live'
    ? `live · step ${S.latest.step} · t = ${clock(S.latest.time_s)}`
    : `replay · step ${S.replayStep} · t = ${clock(S.replayStep * dt)}  (live: ${clock(S.latest.time_s)})`;
  $('play').textContent = S.playing ? '❚❚' : '▶';
  $('play').disabled = S.mode === 'live';
  $('go-live').disabled = S.mode === 'live';
  $('pause-resume').textContent = v && v.status === 'paused' ? 'Resume…' : 'Pause…';
  $('pause-resume').disabled = !v || v.status === 'finished';
  // A finished mission takes no new agents (the server refuses them with 409).
  const launch = $('fleet-launch');
  launch.disabled = !v || v.status === 'finished';
  launch.title = v && v.status === 'finished' ? 'The mission has finished: it takes no new drones' : '';
}

/**
 * Replays step `step` (the latest goes live, unless `hold`: Space freezes the live view there).
 * The server is asked at once whether it keeps past maps, and for the trail before the step.
 */
function enterReplay(step, { hold = false } = {}) {
  if (!S.spec) return;
  const k = Math.max(0, Math.min(step, S.latest.step));
  if (k >= S.latest.step && !hold) {
    goLive();
    return;
  }
  const jumped = S.mode !== 'replay' || Math.abs(k - S.replayStep) > 1;
  S.mode = 'replay';
  S.replayStep = k;
  S.replayTime = k * S.spec.sample_period_s;
  markDirty('field', 'overlay', 'charts', 'table');
  drawHeader();
  probeSteps();
  pumpReplay();
  past.at(k);
  if (jumped) backfillTrail(k);
}

/** Asks the server for the trail before replayed step k where the page lacks it. */
function backfillTrail(k) {
  const n = agentCount();
  const known = (step) => {
    const r = S.tracks.row(step);
    if (r < 0) return false;
    for (let a = 0; a < Math.min(n, S.tracks.agents); a++) if (!Number.isFinite(S.tracks.x[r * S.tracks.agents + a])) return false;
    return true;
  };
  past.backfill(k, trailLength(), known);
}

/** Space: plays or pauses the replay; live, freezes the view at the latest step. */
function togglePlay() {
  if (!S.spec) return;
  if (S.mode === 'live') {
    enterReplay(S.latest.step, { hold: true });
    S.playing = false;
  } else {
    S.playing = !S.playing;
    S.replayTime = S.replayStep * S.spec.sample_period_s;
  }
  drawHeader();
}

/** ← / →: n steps from the shown one (past the latest: live), the replay paused. */
function stepBy(n) {
  if (!S.spec || S.latest.step < 0) return;
  const from = S.mode === 'live' ? S.latest.step : S.replayStep;
  const k = from + n;
  S.playing = false;
  if (k >= S.latest.step && n > 0) goLive();
  else enterReplay(Math.max(0, k), { hold: true });
}

function goLive() {
  S.mode = 'live';
  S.playing = false;
  markDirty('field', 'overlay', 'charts');
  drawHeader();
  S.live.fetched = Math.min(S.live.fetched, S.latest.step - 1);
  pumpLive();
}

// ---------------------------------------------------------------------------------------------
// Mission selection, events, polling
// ---------------------------------------------------------------------------------------------

function onStepEvent(ev) {
  S.stats.events++;
  if (ev.step > S.latest.step) S.latest = { step: ev.step, time_s: ev.time_s };
  const old = S.hist[ev.step];
  S.hist[ev.step] = {
    step: ev.step, time_s: ev.time_s, mean: ev.stats.mean, p5: ev.stats.p5, min: ev.stats.min,
    fraction_at_target: ev.stats.fraction_at_target, rmse: old ? old.rmse : null,
  };
  for (const a of ev.agents) {
    S.briefs[a.agent] = a;
    S.tracks.put(ev.step, ev.time_s, a.agent, {
      pos: a.position, battery: a.battery, status: a.status, commits: a.commits, holds: a.holds,
    });
  }
  markDirty('charts', 'table');
  if (S.mode === 'live') markDirty('overlay');
  pumpLive();
}

function stopMission() {
  if (S.stop) S.stop();
  S.stop = null;
}

async function selectMission(id) {
  stopMission();
  Object.assign(S, {
    id, view: null, spec: null, grid: null, latest: { step: -1, time_s: 0 }, hist: [], agents: [],
    briefs: [], serverSteps: false, probing: false, probed: false, processes: [], seen: new Map(),
    mode: 'live', playing: false, highlight: null, pin: null, hover: null, shown: null,
  });
  S.tracks.clear(0);
  S.frames = new FrameStore(BUFFER_BUDGET);
  S.live = { fetching: false, fetched: -1 };
  S.replay = { fetching: false };
  S.prefilled = false;
  S.seriesLoaded = false;
  past.reset(id);
  watch.clear();
  nav.fit();
  $('point-panel').textContent = 'Click the map to read clarity, the estimate ± σ and the truth at a place.';
  const url = new URL(window.location.href);
  if (id === null) url.searchParams.delete('mission');
  else url.searchParams.set('mission', String(id));
  window.history.replaceState(null, '', url);
  for (const a of [$('dl-rrd'), $('dl-csv'), $('dl-drones')]) a.setAttribute('aria-disabled', String(id === null));
  if (id === null) {
    markDirty('field', 'overlay', 'charts', 'table');
    drawHeader();
    return;
  }
  $('dl-rrd').href = `/api/missions/${id}/recording.rrd`;
  $('dl-csv').href = `/api/missions/${id}/series.csv`;
  $('dl-drones').href = `/api/missions/${id}/agents/series.csv`;
  $('mission-select').value = String(id);
  try {
    const view = await api.getJson(`/api/missions/${id}`);
    if (S.id !== id) return;
    applyView(view);
    const d = view.spec.domain;
    map.setDomain({ x0: d.x0_m || 0, y0: d.y0_m || 0, w: d.width_m, h: d.height_m });
    for (const el of document.querySelectorAll('.sim-only')) el.hidden = !view.spec.source;
    if (!view.spec.source && (S.layer === 'truth' || S.layer === 'error')) setLayer('clarity');
    S.stop = api.subscribe(id, (name, data) => {
      if (S.id !== id) return;
      if (name === 'step') onStepEvent(data);
      else if (name === 'lagged') {
        S.stats.lagged += data.missed || 0;
        S.timers.history = 0;
        loadSeries();
      }
    }, () => {});
    S.timers = { agents: 0, history: 0, mission: performance.now(), list: S.timers.list, probe: -Infinity, fleet: 0 };
    await Promise.all([pollHistory(), pollAgents(), pollFleet(), loadSeries()]);
    // At once, not after the first period: a replay right after a reload needs the answer.
    probeSteps();
    pumpLive();
  } catch (e) {
    message(`mission ${id}: ${e.message}`, 'error');
  }
  markDirty('field', 'overlay', 'charts', 'table');
}

/**
 * The mission panel's assimilation line (server/docs/api.md, "The mission spec"): `white` is the old
 * update, over-confident off the grid, and says so. A view without the field (an older server) is
 * the server's default.
 */
function assimilationText(a) {
  const name = a || 'conservative';
  const help = {
    exact: 'every measured position joins the filter: the exact GP posterior; its memory grows with the positions measured',
    conservative: 'never reports less variance than the exact GP posterior',
    white: 'kriging residuals taken as white in time: the reported clarity is over-confident off the grid',
  }[name] || '';
  const warn = name === 'white' ? ' class="assimilation-warning"' : '';
  const note = name === 'white' ? ' (over-confident off the grid)' : '';
  return `<span id="mission-assimilation"${warn} title="${escapeHtml(help)}">assimilation: ${escapeHtml(name)}${note}</span>`;
}

function applyView(view) {
  if (watch.changed(`mission ${view.id}`, view.status) && view.status === 'finished') {
    alerts.raise(`finished ${view.id}`, `Mission #${view.id} “${view.spec.name}” finished at step ${view.step} (t = ${clock(view.time_s)}).`, 'info');
  }
  S.view = view;
  S.spec = view.spec;
  // The mission menu names the status too: it follows the view, not only the list's poll.
  const option = $('mission-select').querySelector(`option[value="${view.id}"]`);
  const label = `#${view.id} ${view.spec.name} (${view.status})`;
  if (option && option.textContent !== label) option.textContent = label;
  if (view.step > S.latest.step) S.latest = { step: view.step, time_s: view.time_s };
  const info = [];
  const sp = view.spec;
  info.push(`#${view.id} “${escapeHtml(sp.name)}”`);
  info.push(`${km(sp.domain.width_m)} × ${km(sp.domain.height_m)} km`);
  if (S.grid) info.push(`grid ${S.grid.nx} × ${S.grid.ny}`);
  const clockText = sp.clock.mode === 'accelerated' ? `accelerated ×${sp.clock.factor}` : sp.clock.mode;
  info.push(`clock ${clockText}`, `ΔT ${sp.sample_period_s} s`);
  info.push(sp.source ? `simulated (${escapeHtml(sp.source.scenario)}, seed ${sp.source.seed})` : 'real agents');
  info.push(assimilationText(sp.assimilation));
  if (view.steps_refused > 0) {
    const last = view.last_refusal;
    const title = last ? escapeHtml(`step ${last.step}: ${last.message}`) : '';
    info.push(`<span id="mission-refused" class="assimilation-warning" title="${title}">`
      + `${view.steps_refused} step${view.steps_refused === 1 ? '' : 's'} refused by the filter`
      + `${last ? ` (last: step ${last.step})` : ''}</span>`);
  }
  if (view.error) info.push(`<span class="message error">stopped: ${escapeHtml(view.error)}</span>`);
  const html = info.join(' · ');
  if ($('mission-info').dataset.html !== html) {
    $('mission-info').dataset.html = html;
    $('mission-info').innerHTML = html;
  }
  // The report is fixed at creation: drawn once per mission.
  const report = JSON.stringify(view.feasibility);
  if ($('feasibility').dataset.report !== report) {
    $('feasibility').dataset.report = report;
    feasibility.render($('feasibility'), view.feasibility);
  }
  updateFleetNote();
  drawHeader();
}

/** Under the fleet form: when the count chosen cannot hold the mean target (math.md §4). */
function updateFleetNote() {
  const count = agentCount() + Number($('fleet-count').value);
  $('fleet-feasibility').textContent = S.view ? feasibility.fleetNote(S.view.feasibility, count) : '';
}

async function guarded(name, fn) {
  if (S.inflight[name]) return;
  S.inflight[name] = true;
  try {
    await fn();
  } catch (e) {
    S.stats.errors++;
    message(`${name}: ${e.message}`, 'error');
  } finally {
    S.inflight[name] = false;
  }
}

function pollAgents() {
  return guarded('agents', async () => {
    const id = S.id;
    const agents = await api.getJson(`/api/missions/${id}/agents`);
    if (id !== S.id) return;
    S.agents = agents;
    noteAgents(agents);
    // Before the first events: the trails (one reading a step, the newest at the latest step).
    if (!S.prefilled && S.latest.step >= 0) {
      S.prefilled = true;
      const dt = S.spec.sample_period_s;
      agents.forEach((a, i) => {
        const L = a.trail.length;
        a.trail.forEach((p, j) => {
          const k = S.latest.step - (L - 1 - j);
          if (k >= 0 && !S.tracks.has(k, i)) S.tracks.put(k, k * dt, i, { pos: p });
        });
      });
    }
    markDirty('table', 'charts');
    if (S.mode === 'live') markDirty('overlay');
  });
}

/**
 * What a poll of the agents tells beyond their views: when each one's telemetry last changed (its
 * link), the counters at the latest step (for the per-drone CSV), and the alerts for a drone lost
 * or low on battery.
 */
function noteAgents(agents) {
  const now = performance.now();
  const k = S.latest.step;
  agents.forEach((a, i) => {
    const tel = a.telemetry;
    const seen = S.seen.get(i);
    if (tel && (!seen || seen.time_s !== tel.time_s)) S.seen.set(i, { time_s: tel.time_s, wall: now, first: !seen });
    if (k >= 0) {
      S.tracks.put(k, S.latest.time_s, i, {
        readings: a.readings, refused: a.readings_refused || 0, late: a.readings_late || 0,
      });
    }
    const name = `#${i}${a.name ? ` (${a.name})` : ''}`;
    if (watch.changed(`agent ${i}`, a.status) && a.status === 'lost') {
      alerts.raise(`lost ${i}`, `Drone ${name} is lost: it went silent at step ${k}. Its committed plan stays reserved.`, 'bad');
    }
    const low = tel ? tel.battery < BATTERY_LOW : false;
    if (watch.changed(`battery ${i}`, low) && low) {
      alerts.raise(`battery ${i}`, `Drone ${name}: battery low (${Math.round(tel.battery * 100)}%).`, 'warn');
    }
  });
}

/** The processes the server launched (`GET .../fleet`): an exit the user did not ask for is an alert. */
function pollFleet() {
  return guarded('fleet', async () => {
    const id = S.id;
    const fleet = await api.getJson(`/api/missions/${id}/fleet`);
    if (id !== S.id) return;
    noteProcesses(fleet.processes);
  });
}

function noteProcesses(processes) {
  const byAgent = [];
  for (const p of processes) {
    byAgent[p.agent] = p;
    const exited = p.state !== 'running';
    if (watch.changed(`process ${p.agent} ${p.pid}`, exited) && exited && !S.stopping) {
      alerts.raise(`process ${p.agent}`, `The process of drone #${p.agent} (pid ${p.pid}) exited${p.code !== null && p.code !== undefined ? ` with code ${p.code}` : ''}.`, 'bad');
    }
  }
  S.processes = byAgent;
  markDirty('table');
}

function pollHistory() {
  return guarded('history', async () => {
    const id = S.id;
    const hist = await api.getJson(`/api/missions/${id}/history`);
    if (id !== S.id) return;
    for (const h of hist) S.hist[h.step] = h;
    const last = hist[hist.length - 1];
    if (last && last.step > S.latest.step) S.latest = { step: last.step, time_s: last.time_s };
    markDirty('charts');
    pumpLive();
  });
}

/**
 * Every drone's position, battery, state and counters at every archived step (the server's fleet
 * series): the battery chart from the mission's start, and the table of any replayed step, after a
 * reload too.
 */
function loadSeries() {
  return guarded('series', async () => {
    const id = S.id;
    const series = await api.getJson(`/api/missions/${id}/agents/series`);
    if (id !== S.id) return;
    putSeries(S.tracks, series);
    S.seriesLoaded = true;
    markDirty('charts', 'table');
  });
}

function pollMission() {
  return guarded('mission', async () => {
    const id = S.id;
    const view = await api.getJson(`/api/missions/${id}`);
    if (id !== S.id) return;
    applyView(view);
    pumpLive();
  });
}

function pollList() {
  return guarded('list', async () => {
    const list = await api.getJson('/api/missions');
    S.missionList = list;
    const sel = $('mission-select');
    const want = list.map((m) => `${m.id}:${m.spec.name}:${m.status}`).join('|');
    if (sel.dataset.list !== want) {
      sel.dataset.list = want;
      sel.innerHTML = '<option value="">(none)</option>' + list
        .map((m) => `<option value="${m.id}">#${m.id} ${escapeHtml(m.spec.name)} (${m.status})</option>`).join('');
    }
    sel.value = S.id === null ? '' : String(S.id);
  });
}

// ---------------------------------------------------------------------------------------------
// The loop
// ---------------------------------------------------------------------------------------------

let lastFrame = performance.now();
let lastCharts = 0;
let lastTable = 0;

function loop(now) {
  const dtWall = Math.min(0.5, (now - lastFrame) / 1000);
  lastFrame = now;
  const t = S.timers;
  if (S.id !== null) {
    if (now - t.agents > AGENTS_PERIOD_MS) { t.agents = now; pollAgents(); }
    if (now - t.history > HISTORY_PERIOD_MS) { t.history = now; pollHistory(); }
    if (now - t.mission > MISSION_PERIOD_MS) { t.mission = now; pollMission(); }
    if (now - t.fleet > FLEET_PERIOD_MS) { t.fleet = now; pollFleet(); }
    if (!S.serverSteps && now - t.probe > PROBE_PERIOD_MS) probeSteps();
  }
  if (now - t.list > LIST_PERIOD_MS) { t.list = now; pollList(); }
  if (S.mode === 'replay' && S.playing && S.spec) {
    S.replayTime += dtWall * Number($('speed').value);
    const k = Math.floor(S.replayTime / S.spec.sample_period_s + 1e-9);
    if (k >= S.latest.step) goLive();
    else if (k !== S.replayStep) {
      S.replayStep = k;
      markDirty('field', 'overlay', 'charts', 'table');
      pumpReplay();
      past.at(k);
    }
  }
  const t0 = performance.now();
  // The scene first: following a drone moves the view, which the field must be drawn in.
  const sc = S.dirty.overlay && S.spec ? scene() : null;
  if (S.dirty.field) {
    S.dirty.field = false;
    drawField();
  }
  if (sc) {
    S.dirty.overlay = false;
    map.drawOverlay(sc);
    S.stats.overlayDraws++;
  }
  S.stats.mapMs += performance.now() - t0;
  if (S.dirty.charts && now - lastCharts > 250) {
    S.dirty.charts = false;
    lastCharts = now;
    drawCharts();
  }
  // The link's age moves on without any news: the table is redrawn every second at least.
  if ((S.dirty.table || now - lastTable > 1000) && now - lastTable > 250) {
    S.dirty.table = false;
    lastTable = now;
    drawTable();
    drawHeader();
  }
  requestAnimationFrame(loop);
}

// ---------------------------------------------------------------------------------------------
// Wiring
// ---------------------------------------------------------------------------------------------

function setLayer(name) {
  S.layer = name;
  for (const r of document.querySelectorAll('input[name="layer"]')) r.checked = r.value === name;
  markDirty('field');
  S.live.fetched = -1;
  if (S.id !== null) {
    pumpLive();
    pumpReplay();
  }
}

function initToken() {
  const input = $('token');
  input.value = api.token();
  const show = () => {
    $('token-state').textContent = api.token() ? '✓' : '';
  };
  const apply = () => {
    api.setToken(input.value.trim());
    show();
  };
  input.addEventListener('change', apply);
  $('token-form').addEventListener('submit', (ev) => {
    ev.preventDefault();
    apply();
  });
  show();
}

async function start() {
  initToken();
  initSetup({
    hasToken: () => !!api.token(),
    onCreated: async (view) => {
      message(`Created mission #${view.id} “${view.spec.name}”.`, 'ok');
      await pollList();
      selectMission(view.id);
    },
  });
  initActions({ S, agentCount, applyView, noteProcesses, message });
  initPointQuery({ S, map, fetchInto, hasTruth, markDirty });
  $('new-mission').addEventListener('click', openSetup);
  $('fleet-count').addEventListener('input', updateFleetNote);
  $('mission-select').addEventListener('change', (ev) => {
    const v = ev.target.value;
    selectMission(v === '' ? null : Number(v));
  });
  for (const r of document.querySelectorAll('input[name="layer"]')) {
    r.addEventListener('change', () => setLayer(r.value));
  }
  $('trail-length').addEventListener('input', () => markDirty('overlay'));
  $('show-plans').addEventListener('change', () => markDirty('overlay'));
  $('scrub').addEventListener('input', (ev) => {
    if (S.id === null) return;
    enterReplay(Number(ev.target.value));
  });
  $('play').addEventListener('click', () => {
    if (S.mode === 'replay') togglePlay();
  });
  $('go-live').addEventListener('click', goLive);
  $('range').addEventListener('change', () => markDirty('field'));
  initKeys({
    dialogOpen: () => !$('confirm').hidden || !$('setup').hidden,
    closeDialog: () => {
      // Each dialog's own way out: Cancel (a created mission is kept, as with the button).
      if (!$('confirm').hidden) $('confirm-cancel').click();
      else if (!$('setup').hidden) $('setup-cancel').click();
    },
    dismissAlerts: () => alerts.dismissAll(),
    togglePlay,
    step: stepBy,
    goLive: () => {
      if (S.mode !== 'live') goLive();
    },
    zoom: (f) => nav.zoom(f),
    fit: () => nav.fit(),
  });
  S.timers.list = performance.now();
  await pollList();
  const missions = S.missionList || [];
  const asked = new URL(window.location.href).searchParams.get('mission');
  let id = asked === null ? NaN : Number(asked);
  if (!missions.some((m) => m.id === id)) id = missions.length ? missions[missions.length - 1].id : null;
  await selectMission(id);
  requestAnimationFrame(loop);
}

// A handle for tests and for the curious: the state and counters, read-only by convention.
window.clarity = {
  state: S,
  debug() {
    return {
      mission: S.id, mode: S.mode, layer: S.layer, latestStep: S.latest.step, replayStep: S.replayStep,
      shown: S.shown, serverSteps: S.serverSteps, frames: S.frames.steps.length, frameBytes: S.frames.bytes,
      agents: agentCount(), status: S.view ? S.view.status : null, highlight: S.highlight, ...S.stats,
      playing: S.playing, probed: S.probed, plansDrawn: S.plansDrawn, zoom: map.zoom, center: map.center, following: nav.following,
      markers: map.markers, labels: map.labels, arrowKey: map.arrowKey, alerts: alerts.texts(),
    };
  },
  /** Page coordinates (CSS px) of the map point (x, y) m. */
  screenOf(x, y) {
    const r = $('map-overlay').getBoundingClientRect();
    return { x: r.left + map.sx(x), y: r.top + map.sy(y) };
  },
};

start();
