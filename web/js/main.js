// The Clarity dashboard: one mission at a time, live by default, any past moment on the scrubber.
// This is the entry point: it wires the page's controls to the modules and runs the one
// requestAnimationFrame loop that polls, moves a playing replay on, and draws only what changed.
//
// Data flow: `GET /api/missions/{id}` for the spec, and the SSE `step` events for the latest step,
// the clarity statistics and the agents' positions (mission.js; kept per step in the fleet's
// `Tracks` for trails and replay, fleet.js); the binary f32 maps of the active layer (and, while
// the server cannot answer `?step=k`, of every layer, kept in the bounded `FrameStore` for replay:
// pump.js); `GET .../agents` for plans, nominal plans and telemetry, `GET .../agents/series` once
// on load (and after missed events) for every drone's battery, state and counters at every
// archived step, `GET .../history` for the RMSE and the steps that have a truth, `GET .../fleet`
// for the launched processes (polls.js); `GET .../trajectories?step=k` for every drone's position
// and plans at a replayed step, and `?from=k&to=k` of the series for its table (past.js, used by
// timeline.js).
//
// The modules: mission.js (the selected mission), timeline.js (live or replay, the header),
// pump.js (the maps), window.js (a large grid's zoomed window), polls.js (the periodic GETs and
// their alerts), scene.js (the map: field and drones), panels.js (charts, battery legend, fleet
// table), fleet.js (the fleet and its table), redraw.js (the dirty flags and counters),
// messages.js, debug.js (`window.clarity`); and
// point.js, actions.js, setup.js, keys.js, navigate.js for the point readout, the actions, the
// new-mission form, the keys and moving around the map. Each owns its part of the state and
// exports it to the others; none reads another's at load time, so their import cycles are
// harmless.

import * as api from './api.js';
import { initPointQuery } from './point.js';
import { initActions } from './actions.js';
import { initSetup, openSetup } from './setup.js';
import { initKeys } from './keys.js';
import { dirty, markDirty } from './redraw.js';
import { message } from './messages.js';
import { mission, selectMission, updateFleetNote } from './mission.js';
import { timeline, drawHeader, enterReplay, togglePlay, stepBy, goLive, advance } from './timeline.js';
import { poll, pollList, timers, alerts } from './polls.js';
import { drawMap, setLayer, nav } from './scene.js';
import { drawCharts, drawTable } from './panels.js';
import './debug.js';

const $ = (id) => document.getElementById(id);

let lastFrame = performance.now();
let lastCharts = 0;
let lastTable = 0;

function loop(now) {
  const dtWall = Math.min(0.5, (now - lastFrame) / 1000);
  lastFrame = now;
  poll(now);
  advance(dtWall);
  drawMap();
  if (dirty.charts && now - lastCharts > 250) {
    dirty.charts = false;
    lastCharts = now;
    drawCharts();
  }
  // The link's age moves on without any news: the table is redrawn every second at least.
  if ((dirty.table || now - lastTable > 1000) && now - lastTable > 250) {
    dirty.table = false;
    lastTable = now;
    drawTable();
    drawHeader();
  }
  requestAnimationFrame(loop);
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
  initActions();
  initPointQuery();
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
    if (mission.id === null) return;
    enterReplay(Number(ev.target.value));
  });
  $('play').addEventListener('click', () => {
    if (timeline.mode === 'replay') togglePlay();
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
      if (timeline.mode !== 'live') goLive();
    },
    zoom: (f) => nav.zoom(f),
    fit: () => nav.fit(),
  });
  timers.list = performance.now();
  await pollList();
  const missions = mission.list || [];
  const asked = new URL(window.location.href).searchParams.get('mission');
  let id = asked === null ? NaN : Number(asked);
  if (!missions.some((m) => m.id === id)) id = missions.length ? missions[missions.length - 1].id : null;
  await selectMission(id);
  requestAnimationFrame(loop);
}

start();
