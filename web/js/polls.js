// The periodic GETs, each at most one at a time (a failure is a message; the next period asks
// again): of the selected mission its agents every second, its view and its launched processes
// every 2 s, its history (the RMSE, the steps with a truth) every 3 s, and whether the server
// answers `?step=k` (asked once there is a step 1, again every 10 s while it fails); the list of
// missions every 10 s; the fleet's series once per mission (and after missed events). main.js's
// loop calls poll(now) each frame. What a poll tells beyond the data (a drone lost or low on
// battery, a process exited, the mission finished) raises an alert (alerts.js).

import * as api from './api.js';
import { escapeHtml } from './format.js';
import { putSeries } from './past.js';
import { Alerts, Watch } from './alerts.js';
import { markDirty, stats } from './redraw.js';
import { message } from './messages.js';
import { mission, applyView } from './mission.js';
import { timeline } from './timeline.js';
import { fleet, BATTERY_LOW } from './fleet.js';
import { frames, pumpLive, serverAnswersSteps, overviewStride, FORCE_BUFFER } from './pump.js';

const $ = (id) => document.getElementById(id);

const AGENTS_PERIOD_MS = 1000;
const HISTORY_PERIOD_MS = 3000;
const MISSION_PERIOD_MS = 2000;
const LIST_PERIOD_MS = 10000;
const FLEET_PERIOD_MS = 2000;
/** A failed probe of `?step=` is repeated after this long (the first is made at once). */
const PROBE_PERIOD_MS = 10000;

export const alerts = new Alerts($('alerts'));
/** The last value of what raises an alert when it changes. */
export const watch = new Watch();

/** When each poll was last asked (performance.now() ms). */
export const timers = { agents: 0, history: 0, mission: 0, list: 0, probe: -Infinity, fleet: 0 };
/** The polls under way. */
export const inflight = { agents: false, history: false, mission: false, list: false, fleet: false, series: false };

/** A newly selected mission: its polls are due at once (its view after a period). */
export function restartPolls() {
  Object.assign(timers, { agents: 0, history: 0, mission: performance.now(), probe: -Infinity, fleet: 0 });
}

/** The polls `names` are asked at the next frame. */
export function pollSoon(...names) {
  for (const n of names) timers[n] = 0;
}

/** Each frame: the polls whose period has passed. */
export function poll(now) {
  const t = timers;
  if (mission.id !== null) {
    if (now - t.agents > AGENTS_PERIOD_MS) { t.agents = now; pollAgents(); }
    if (now - t.history > HISTORY_PERIOD_MS) { t.history = now; pollHistory(); }
    if (now - t.mission > MISSION_PERIOD_MS) { t.mission = now; pollMission(); }
    if (now - t.fleet > FLEET_PERIOD_MS) { t.fleet = now; pollFleet(); }
    if (!frames.serverSteps && now - t.probe > PROBE_PERIOD_MS) probeSteps();
  }
  if (now - t.list > LIST_PERIOD_MS) { t.list = now; pollList(); }
}

async function guarded(name, fn) {
  if (inflight[name]) return;
  inflight[name] = true;
  try {
    await fn();
  } catch (e) {
    stats.errors++;
    message(`${name}: ${e.message}`, 'error');
  } finally {
    inflight[name] = false;
  }
}

export function pollAgents() {
  return guarded('agents', async () => {
    const id = mission.id;
    const agents = await api.getJson(`/api/missions/${id}/agents`);
    if (id !== mission.id) return;
    fleet.agents = agents;
    noteAgents(agents);
    // Before the first events: the trails (one reading a step, the newest at the latest step).
    if (!fleet.prefilled && timeline.latest.step >= 0) {
      fleet.prefilled = true;
      const dt = mission.spec.sample_period_s;
      agents.forEach((a, i) => {
        const L = a.trail.length;
        a.trail.forEach((p, j) => {
          const k = timeline.latest.step - (L - 1 - j);
          if (k >= 0 && !fleet.tracks.has(k, i)) fleet.tracks.put(k, k * dt, i, { pos: p });
        });
      });
    }
    markDirty('table', 'charts');
    if (timeline.mode === 'live') markDirty('overlay');
  });
}

/**
 * What a poll of the agents tells beyond their views: when each one's telemetry last changed (its
 * link), the counters at the latest step (for the per-drone CSV), and the alerts for a drone lost
 * or low on battery.
 */
function noteAgents(agents) {
  const now = performance.now();
  const k = timeline.latest.step;
  agents.forEach((a, i) => {
    const tel = a.telemetry;
    const seen = fleet.seen.get(i);
    if (tel && (!seen || seen.time_s !== tel.time_s)) fleet.seen.set(i, { time_s: tel.time_s, wall: now, first: !seen });
    if (k >= 0) {
      fleet.tracks.put(k, timeline.latest.time_s, i, {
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
export function pollFleet() {
  return guarded('fleet', async () => {
    const id = mission.id;
    const launched = await api.getJson(`/api/missions/${id}/fleet`);
    if (id !== mission.id) return;
    noteProcesses(launched.processes);
  });
}

export function noteProcesses(processes) {
  const byAgent = [];
  for (const p of processes) {
    byAgent[p.agent] = p;
    const exited = p.state !== 'running';
    if (watch.changed(`process ${p.agent} ${p.pid}`, exited) && exited && !fleet.stopping) {
      alerts.raise(`process ${p.agent}`, `The process of drone #${p.agent} (pid ${p.pid}) exited${p.code !== null && p.code !== undefined ? ` with code ${p.code}` : ''}.`, 'bad');
    }
  }
  fleet.processes = byAgent;
  markDirty('table');
}

export function pollHistory() {
  return guarded('history', async () => {
    const id = mission.id;
    const hist = await api.getJson(`/api/missions/${id}/history`);
    if (id !== mission.id) return;
    for (const h of hist) mission.hist[h.step] = h;
    const last = hist[hist.length - 1];
    if (last && last.step > timeline.latest.step) timeline.latest = { step: last.step, time_s: last.time_s };
    markDirty('charts');
    pumpLive();
  });
}

/**
 * Every drone's position, battery, state and counters at every archived step (the server's fleet
 * series): the battery chart from the mission's start, and the table of any replayed step, after a
 * reload too.
 */
export function loadSeries() {
  return guarded('series', async () => {
    const id = mission.id;
    const series = await api.getJson(`/api/missions/${id}/agents/series`);
    if (id !== mission.id) return;
    putSeries(fleet.tracks, series);
    fleet.seriesLoaded = true;
    markDirty('charts', 'table');
  });
}

function pollMission() {
  return guarded('mission', async () => {
    const id = mission.id;
    const view = await api.getJson(`/api/missions/${id}`);
    if (id !== mission.id) return;
    applyView(view);
    pumpLive();
  });
}

export function pollList() {
  return guarded('list', async () => {
    const list = await api.getJson('/api/missions');
    mission.list = list;
    const sel = $('mission-select');
    const want = list.map((m) => `${m.id}:${m.spec.name}:${m.status}`).join('|');
    if (sel.dataset.list !== want) {
      sel.dataset.list = want;
      sel.innerHTML = '<option value="">(none)</option>' + list
        .map((m) => `<option value="${m.id}">#${m.id} ${escapeHtml(m.spec.name)} (${m.status})</option>`).join('');
    }
    sel.value = mission.id === null ? '' : String(mission.id);
  });
}

/**
 * Whether the server answers `?step=k` with the maps of step k (an older one ignores it): asked
 * as soon as the mission has a step 1 (step 0 is then told apart from the latest), again every
 * 10 s while it fails.
 */
export async function probeSteps() {
  if (frames.serverSteps || frames.probing || timeline.latest.step < 1 || mission.id === null || FORCE_BUFFER) return;
  const id = mission.id;
  frames.probing = true;
  timers.probe = performance.now();
  try {
    const m = await api.getMap(id, 'clarity', { step: 0, stride: overviewStride() });
    if (id === mission.id && m.step === 0) serverAnswersSteps();
  } catch {
    // Not supported (or not now): ask again later.
  } finally {
    if (id === mission.id) {
      frames.probing = false;
      frames.probed = true;
      markDirty('field');
    }
  }
}
