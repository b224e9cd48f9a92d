// The fleet table: one row per agent in its colour. Live, each row is the agent as the server
// has it now (`GET .../agents`, polled every second, and the SSE events between polls), with its
// link: the heartbeat's age as this page saw it, the process the server launched for it (exited
// at once after Stop, before the server marks the agent lost for its silence). In replay, each row
// is the agent at the replayed step, from what the page holds of that step (positions from the
// server's archive; batteries, states and counters from the events the page received): what it
// does not hold is "–".
//
// Owns what the page knows of the fleet (`fleet`: the polled views, the events' briefs, the
// launched processes, the per-step tracks) and the highlighted drone; polls.js, mission.js and
// timeline.js fill it, panels.js draws the table each time it is dirty.

import { droneColour } from './colors.js';
import { clock } from './format.js';
import { Tracks } from './frames.js';
import { markDirty } from './redraw.js';
import { mission } from './mission.js';
import { timeline } from './timeline.js';

/** Battery fractions below which the battery shows amber and red. */
export const BATTERY_LOW = 0.2;
export const BATTERY_WARN = 0.35;
/** A heartbeat older than this (wall seconds, as the page saw it) is "silent". */
export const SILENT_S = 3;

/** The fleet of the selected mission, as the page knows it. */
export const fleet = {
  agents: [], // AgentView by index (`GET .../agents`)
  briefs: [], // the latest SSE AgentBrief by index
  processes: [], // the server's launched process of each agent, by index
  seen: new Map(), // agent → {time_s, wall, first}: when the page saw its telemetry change
  stopping: false, // a Stop is under way: the exits it causes raise no alert
  tracks: new Tracks(), // every agent's position, battery, state and counters by step
  prefilled: false, // the first poll's trails are in `tracks`
  seriesLoaded: false, // the server's fleet series has filled `tracks` up to when the page loaded
  highlight: null, // the drone highlighted everywhere, or null
};

/** A newly selected mission: no agents known yet. */
export function resetFleet() {
  Object.assign(fleet, {
    agents: [], briefs: [], processes: [], seen: new Map(), highlight: null, prefilled: false, seriesLoaded: false,
  });
  fleet.tracks.clear(0);
}

/** The number of agents the page knows of. */
export function agentCount() {
  return Math.max(fleet.agents.length, fleet.briefs.length, fleet.tracks.agents);
}

/** Highlights drone i everywhere (again: clears it). */
export function select(i) {
  fleet.highlight = fleet.highlight === i ? null : i;
  markDirty('overlay', 'table', 'charts');
}

export function batteryClass(b) {
  if (b === null || b === undefined || !Number.isFinite(b)) return '';
  return b < BATTERY_LOW ? 'low' : b < BATTERY_WARN ? 'warn' : '';
}

/** Agent i's server state now: the polled view's (fresher after the last event), else the event's. */
export function liveStatus(i) {
  const v = fleet.agents[i];
  const b = fleet.briefs[i];
  return (v && v.status) || (b && b.status) || null;
}

/** The link of agent i now: {text, cls, title}. */
export function linkOf(i, now) {
  const status = liveStatus(i);
  const proc = fleet.processes[i];
  const v = fleet.agents[i];
  const tel = v && v.telemetry;
  const seen = fleet.seen.get(i);
  const procText = proc ? `process pid ${proc.pid}: ${proc.state}${proc.code !== null && proc.code !== undefined ? ` (exit code ${proc.code})` : ''}` : 'no process launched by the server';
  const telText = tel ? `last heartbeat at mission time ${clock(tel.time_s)}` : 'no heartbeat yet';
  const ageText = seen ? `; it changed ${((now - seen.wall) / 1000).toFixed(1)} s ago${seen.first ? ' (or earlier: this page saw it first then)' : ''}` : '';
  const title = `${telText}${ageText}; ${procText}`;
  if (proc && proc.state !== 'running') return { text: 'exited', cls: 'bad', title };
  if (status === 'lost') return { text: 'lost', cls: 'bad', title };
  if (status === 'finished' || (mission.view && mission.view.status === 'finished')) return { text: '–', cls: '', title };
  if (!tel || !seen) return { text: 'no heartbeat', cls: 'warn', title };
  if (mission.view && mission.view.status === 'paused') return { text: 'paused', cls: '', title };
  const age = (now - seen.wall) / 1000;
  if (age < SILENT_S) return { text: `${age < 1 ? '<1' : Math.round(age)} s`, cls: 'ok', title };
  return { text: `silent ${Math.round(age)} s`, cls: 'warn', title };
}

/** The shown state of agent i now: the server's, or "stopped" once its process has exited. */
function shownStatus(i) {
  const status = liveStatus(i);
  const proc = fleet.processes[i];
  if (status === 'active' && proc && proc.state !== 'running') {
    return {
      status: 'stopped',
      title: 'its process has exited; the server marks it lost when it has been silent for its deadline',
    };
  }
  return { status: status || '–', title: '' };
}

/** Row values of agent i, live. */
function liveRow(i, now) {
  const v = fleet.agents[i];
  const b = fleet.briefs[i];
  const tel = v && v.telemetry;
  const finished = mission.view && mission.view.status === 'finished';
  // After the last step no event comes: the polled view is the truth then.
  const fromView = finished || !b;
  const battery = !fromView && Number.isFinite(b.battery) ? b.battery : tel ? tel.battery : null;
  const { status, title } = shownStatus(i);
  return {
    status, statusTitle: title,
    controller: tel ? tel.controller : '–',
    battery,
    // A drone that no longer flies has no speed (its last telemetry's would be stale).
    speed: tel && status === 'active' ? Math.hypot(tel.velocity[0], tel.velocity[1]) : null,
    commits: fromView ? (v ? v.commits : null) : b.commits,
    holds: fromView ? (v ? v.holds : null) : b.holds,
    last: tel && v.readings > 0 ? clock(tel.time_s) : '–',
    refused: v ? (v.readings_refused || 0) : null,
    late: v ? (v.readings_late || 0) : null,
    link: linkOf(i, now),
  };
}

/** Row values of agent i at the replayed step k, from what the page holds of that step. */
function replayRow(i, k) {
  const T = fleet.tracks;
  const rec = T.record(i, k);
  const v = fleet.agents[i];
  const dt = mission.spec ? mission.spec.sample_period_s : 5;
  let speed = null;
  if (rec && rec.x !== null) {
    const before = T.rowAtOrBefore(k - 1);
    if (before >= 0 && i < T.agents) {
      const o = before * T.agents + i;
      const steps = k - T.step[before];
      if (Number.isFinite(T.x[o]) && steps > 0 && steps <= 4) {
        speed = Math.hypot(rec.x - T.x[o], rec.y - T.y[o]) / (steps * dt);
      }
    }
  }
  const counted = T.latest(i, 'refused', k, Infinity);
  const late = T.latest(i, 'late', k, Infinity);
  return {
    status: (rec && rec.status) || '–',
    statusTitle: rec && rec.status ? '' : 'not known at this step: the page did not receive it',
    controller: v && v.telemetry ? v.telemetry.controller : '–',
    battery: rec ? rec.battery : null,
    speed,
    commits: rec ? rec.commits : null,
    holds: rec ? rec.holds : null,
    last: rec && rec.x !== null ? clock(rec.time) : '–',
    refused: counted ? counted.value : null,
    late: late ? late.value : null,
    refusedTitle: counted ? `as the page saw it at step ${counted.step}` : 'not known at this step',
    link: { text: '–', cls: '', title: 'the link is shown live only' },
  };
}

/** Redraws the table (rows are made once per agent and updated in place). */
export function drawFleet({ count, now }) {
  const table = document.getElementById('fleet-table');
  const body = table.querySelector('tbody');
  const n = count;
  const replay = timeline.mode === 'replay';
  document.getElementById('fleet-empty').hidden = n > 0;
  const when = document.getElementById('fleet-when');
  const whenText = replay ? `at step ${timeline.replayStep} (replay)` : '';
  if (when.textContent !== whenText) when.textContent = whenText;
  table.classList.toggle('replay', replay);
  while (body.children.length > n) body.lastChild.remove();
  while (body.children.length < n) {
    const i = body.children.length;
    const tr = document.createElement('tr');
    tr.dataset.agent = String(i);
    tr.innerHTML = `<td><span class="swatch" style="background:${droneColour(i)}"></span></td>`
      + '<td class="c-agent"></td><td><span class="state c-state"></span></td><td class="c-ctrl"></td>'
      + '<td class="c-battery"><span class="battery"><span class="c-bar"></span></span><span class="c-batt"></span></td>'
      + '<td class="c-speed"></td><td class="c-ch"></td><td class="c-last"></td><td class="c-refused"></td>'
      + '<td class="c-link"></td>';
    tr.addEventListener('click', () => select(i));
    body.append(tr);
  }
  for (let i = 0; i < n; i++) {
    const tr = body.children[i];
    const v = fleet.agents[i];
    const r = replay ? replayRow(i, timeline.replayStep) : liveRow(i, now);
    const set = (cls, text, title) => {
      const el = tr.querySelector(cls);
      if (el.textContent !== text) el.textContent = text;
      if (title !== undefined && el.title !== title) el.title = title;
      return el;
    };
    set('.c-agent', `#${i}`);
    if (v && v.name && tr.title !== v.name) tr.title = v.name;
    const st = set('.c-state', r.status, r.statusTitle);
    st.className = `state c-state ${r.status}`;
    set('.c-ctrl', r.controller);
    const pct = r.battery === null ? null : Math.round(r.battery * 100);
    const cell = tr.querySelector('.c-battery');
    cell.className = `c-battery ${batteryClass(r.battery)}`;
    set('.c-batt', pct === null ? '–' : `${pct}%`, pct === null && replay ? 'not known at this step: the page did not receive it' : '');
    tr.querySelector('.c-bar').style.width = `${pct === null ? 0 : pct}%`;
    set('.c-speed', r.speed === null ? '–' : `${r.speed.toFixed(1)} m/s`);
    set('.c-ch', r.commits === null || r.commits === undefined ? '–' : `${r.commits} / ${r.holds}`);
    set('.c-last', r.last);
    // Every refused reading is shown, never dropped in silence: total (late).
    const refused = r.refused;
    const late = r.late || 0;
    const text = refused === null ? '–' : late > 0 ? `${refused} (${late} late)` : `${refused}`;
    set('.c-refused', text, r.refusedTitle || 'readings the server refused (of them late: older than the steps the filter can still go back to)')
      .classList.toggle('warn', refused > 0);
    const link = set('.c-link', r.link.text, r.link.title);
    link.className = `c-link ${r.link.cls}`;
    tr.classList.toggle('selected', fleet.highlight === i);
  }
}
