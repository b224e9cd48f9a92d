// Live or replay, and the header that says which: the latest step the page knows of, the
// replayed step (the scrubber, ← / →, Space, playing at the chosen speed), entering and leaving
// replay, and what the server keeps of the fleet's past (past.js) for the drones at a replayed
// step. main.js wires the controls and calls advance() each frame; the other modules read the
// mode and the steps from `timeline`.

import { clock } from './format.js';
import { Past, putSeries } from './past.js';
import { markDirty, stats } from './redraw.js';
import { mapMessage } from './messages.js';
import { mission } from './mission.js';
import { fleet, agentCount } from './fleet.js';
import { frames, pumpLive, pumpReplay } from './pump.js';
import { probeSteps } from './polls.js';
import { trailLength } from './scene.js';

const $ = (id) => document.getElementById(id);

export const timeline = {
  latest: { step: -1, time_s: 0 }, // the latest step of the mission the page knows of
  mode: 'live', // 'live' | 'replay'
  replayStep: 0,
  replayTime: 0, // mission time (s) of a playing replay, between steps
  playing: false,
};

/** The fleet at a replayed step, from the server's archive (past.js). */
export const past = new Past({
  onFleet: (k, archived) => {
    // The archive's positions join the page's tracks: trails and the table's speed use them.
    for (const a of archived.agents) {
      if (a.position) fleet.tracks.put(archived.step, archived.time_s, a.agent, { pos: a.position });
    }
    if (timeline.mode === 'replay') markDirty('overlay', 'table');
  },
  onSeries: (k, series) => {
    // The replayed step's batteries, states and counters as the server archived them.
    putSeries(fleet.tracks, series);
    markDirty('charts', 'table');
  },
  onError: (e) => {
    stats.errors++;
    mapMessage(`fleet at a past step: ${e.message}`);
  },
});

/** A newly selected mission (id, or null) starts live, with no step known yet. */
export function resetTimeline(id) {
  Object.assign(timeline, { latest: { step: -1, time_s: 0 }, mode: 'live', playing: false });
  past.reset(id);
}

export function drawHeader() {
  const v = mission.view;
  const status = v ? v.status : '–';
  const chip = $('mission-status');
  chip.textContent = status;
  chip.className = `chip ${status}`;
  const { latest } = timeline;
  $('mission-clock').textContent = latest.step >= 0 ? `step ${latest.step} · ${clock(latest.time_s)}` : '–';
  const badge = $('mode-badge');
  badge.textContent = timeline.mode === 'live' ? 'LIVE' : 'REPLAY';
  badge.className = `badge ${timeline.mode}`;
  document.body.classList.toggle('replay', timeline.mode === 'replay');
  const scrub = $('scrub');
  scrub.max = String(Math.max(0, latest.step));
  if (timeline.mode === 'live') scrub.value = scrub.max;
  else if (document.activeElement !== scrub) scrub.value = String(timeline.replayStep);
  const dt = mission.spec ? mission.spec.sample_period_s : 0;
  $('time-label').textContent = timeline.mode === 'live'
    ? `live · step ${latest.step} · t = ${clock(latest.time_s)}`
    : `replay · step ${timeline.replayStep} · t = ${clock(timeline.replayStep * dt)}  (live: ${clock(latest.time_s)})`;
  $('play').textContent = timeline.playing ? '❚❚' : '▶';
  $('play').disabled = timeline.mode === 'live';
  $('go-live').disabled = timeline.mode === 'live';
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
export function enterReplay(step, { hold = false } = {}) {
  if (!mission.spec) return;
  const k = Math.max(0, Math.min(step, timeline.latest.step));
  if (k >= timeline.latest.step && !hold) {
    goLive();
    return;
  }
  const jumped = timeline.mode !== 'replay' || Math.abs(k - timeline.replayStep) > 1;
  timeline.mode = 'replay';
  timeline.replayStep = k;
  timeline.replayTime = k * mission.spec.sample_period_s;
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
  const T = fleet.tracks;
  const known = (step) => {
    const r = T.row(step);
    if (r < 0) return false;
    for (let a = 0; a < Math.min(n, T.agents); a++) if (!Number.isFinite(T.x[r * T.agents + a])) return false;
    return true;
  };
  past.backfill(k, trailLength(), known);
}

/** Space: plays or pauses the replay; live, freezes the view at the latest step. */
export function togglePlay() {
  if (!mission.spec) return;
  if (timeline.mode === 'live') {
    enterReplay(timeline.latest.step, { hold: true });
    timeline.playing = false;
  } else {
    timeline.playing = !timeline.playing;
    timeline.replayTime = timeline.replayStep * mission.spec.sample_period_s;
  }
  drawHeader();
}

/** ← / →: n steps from the shown one (past the latest: live), the replay paused. */
export function stepBy(n) {
  if (!mission.spec || timeline.latest.step < 0) return;
  const from = timeline.mode === 'live' ? timeline.latest.step : timeline.replayStep;
  const k = from + n;
  timeline.playing = false;
  if (k >= timeline.latest.step && n > 0) goLive();
  else enterReplay(Math.max(0, k), { hold: true });
}

export function goLive() {
  timeline.mode = 'live';
  timeline.playing = false;
  markDirty('field', 'overlay', 'charts');
  drawHeader();
  frames.live.fetched = Math.min(frames.live.fetched, timeline.latest.step - 1);
  pumpLive();
}

/** Each frame: a playing replay moves on `dtWall` wall seconds at the chosen speed (at the latest step: live). */
export function advance(dtWall) {
  if (timeline.mode !== 'replay' || !timeline.playing || !mission.spec) return;
  timeline.replayTime += dtWall * Number($('speed').value);
  const k = Math.floor(timeline.replayTime / mission.spec.sample_period_s + 1e-9);
  if (k >= timeline.latest.step) goLive();
  else if (k !== timeline.replayStep) {
    timeline.replayStep = k;
    markDirty('field', 'overlay', 'charts', 'table');
    pumpReplay();
    past.at(k);
  }
}
