// The selected mission: choosing it (the menu, `?mission=` of the address, a mission just
// created), which forgets what the page held of the last one, subscribes to this one's SSE events
// and asks for everything once; each `step` event (the latest step, the clarity statistics, the
// drones' briefs); and its view (`GET /api/missions/{id}`: at selection, by polls.js, after an
// action), drawn in the mission panel. The other modules read the mission from `mission`.

import * as api from './api.js';
import { clock, km, escapeHtml } from './format.js';
import * as feasibility from './feasibility.js';
import { markDirty, stats } from './redraw.js';
import { message } from './messages.js';
import { timeline, resetTimeline, drawHeader } from './timeline.js';
import { resetFrames, pumpLive } from './pump.js';
import { resetWindow } from './window.js';
import { fleet, resetFleet, agentCount } from './fleet.js';
import { scene, resetScene, setLayer, map } from './scene.js';
import {
  alerts, watch, restartPolls, pollSoon, pollHistory, pollAgents, pollFleet, loadSeries, probeSteps,
} from './polls.js';

const $ = (id) => document.getElementById(id);

/** The selected mission (id null: none). */
export const mission = {
  id: null,
  view: null, // its MissionView (`GET /api/missions/{id}`)
  spec: null, // view.spec
  grid: null, // the grid of its maps, from the first map fetched
  stride: 1, // the maps' stride over the mission's grid (pump.js: a decimated overview)
  hist: [], // HistoryPoint by step: the SSE statistics, with the RMSE of `GET .../history`
  list: null, // every mission (`GET /api/missions`, polled by polls.js)
};

/** Ends the SSE subscription of the selected mission. */
let unsubscribe = null;

function stopMission() {
  if (unsubscribe) unsubscribe();
  unsubscribe = null;
}

function onStepEvent(ev) {
  stats.events++;
  if (ev.step > timeline.latest.step) timeline.latest = { step: ev.step, time_s: ev.time_s };
  const old = mission.hist[ev.step];
  mission.hist[ev.step] = {
    step: ev.step, time_s: ev.time_s, mean: ev.stats.mean, p5: ev.stats.p5, min: ev.stats.min,
    fraction_at_target: ev.stats.fraction_at_target, rmse: old ? old.rmse : null,
  };
  for (const a of ev.agents) {
    fleet.briefs[a.agent] = a;
    fleet.tracks.put(ev.step, ev.time_s, a.agent, {
      pos: a.position, battery: a.battery, status: a.status, commits: a.commits, holds: a.holds,
    });
  }
  markDirty('charts', 'table');
  if (timeline.mode === 'live') markDirty('overlay');
  pumpLive();
}

export async function selectMission(id) {
  stopMission();
  Object.assign(mission, { id, view: null, spec: null, grid: null, stride: 1, hist: [] });
  resetTimeline(id);
  resetFrames();
  resetWindow();
  resetFleet();
  resetScene();
  watch.clear();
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
    if (mission.id !== id) return;
    applyView(view);
    const d = view.spec.domain;
    map.setDomain({ x0: d.x0_m || 0, y0: d.y0_m || 0, w: d.width_m, h: d.height_m });
    for (const el of document.querySelectorAll('.sim-only')) el.hidden = !view.spec.source;
    if (!view.spec.source && (scene.layer === 'truth' || scene.layer === 'error')) setLayer('clarity');
    unsubscribe = api.subscribe(id, (name, data) => {
      if (mission.id !== id) return;
      if (name === 'step') onStepEvent(data);
      else if (name === 'lagged') {
        stats.lagged += data.missed || 0;
        pollSoon('history');
        loadSeries();
      }
    }, () => {});
    restartPolls();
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

/**
 * The mission's grid, nodes per side; for a decimated overview also the grid drawn (each drawn
 * cell `stride` nodes wide: the grid's spacing is the domain over its nodes), and the zoomed
 * window drawn over it (`win`: its nodes and stride), if any.
 */
function gridText(drawn, stride, domain, win) {
  if (stride === 1) return `grid ${drawn.nx} × ${drawn.ny}`;
  const nx = Math.round(domain.width_m / (drawn.dx_m / stride));
  const ny = Math.round(domain.height_m / (drawn.dy_m / stride));
  const part = !win ? '' : `, window ${win.ni} × ${win.nj} ${win.stride === 1 ? 'at full resolution' : `at stride ${win.stride}`}`;
  return `<span id="mission-grid" title="a large grid is drawn from one node in ${stride} along each row and column; zoomed in, the part in view is fetched finer">`
    + `grid ${nx} × ${ny}, drawn ${drawn.nx} × ${drawn.ny}${part}</span>`;
}

/** Takes the mission's view: its status, spec and latest step, and the mission panel. */
export function applyView(view) {
  if (watch.changed(`mission ${view.id}`, view.status) && view.status === 'finished') {
    alerts.raise(`finished ${view.id}`, `Mission #${view.id} “${view.spec.name}” finished at step ${view.step} (t = ${clock(view.time_s)}).`, 'info');
  }
  mission.view = view;
  mission.spec = view.spec;
  // The mission menu names the status too: it follows the view, not only the list's poll.
  const option = $('mission-select').querySelector(`option[value="${view.id}"]`);
  const label = `#${view.id} ${view.spec.name} (${view.status})`;
  if (option && option.textContent !== label) option.textContent = label;
  if (view.step > timeline.latest.step) timeline.latest = { step: view.step, time_s: view.time_s };
  drawMissionInfo();
  // The report is fixed at creation: drawn once per mission.
  const report = JSON.stringify(view.feasibility);
  if ($('feasibility').dataset.report !== report) {
    $('feasibility').dataset.report = report;
    feasibility.render($('feasibility'), view.feasibility);
  }
  updateFleetNote();
  drawHeader();
}

/** The mission panel's details line, of the view and of what the map draws. */
export function drawMissionInfo() {
  const view = mission.view;
  if (!view) return;
  const info = [];
  const sp = view.spec;
  info.push(`#${view.id} “${escapeHtml(sp.name)}”`);
  info.push(`${km(sp.domain.width_m)} × ${km(sp.domain.height_m)} km`);
  if (mission.grid) info.push(gridText(mission.grid, mission.stride, sp.domain, scene.windowDrawn));
  const clockText = sp.clock.mode === 'accelerated' ? `accelerated ×${sp.clock.factor}` : sp.clock.mode;
  info.push(`clock ${clockText}`, `ΔT ${sp.sample_period_s} s`);
  info.push(sp.source ? `simulated (${escapeHtml(sp.source.scenario)}, seed ${sp.source.seed})` : 'real agents');
  info.push(assimilationText(sp.assimilation));
  if (sp.tiles) {
    info.push(`<span id="mission-tiles" title="each tile is its own filter over its nodes and a halo around them: memory grows with the area">`
      + `tiles ${sp.tiles.nodes_x} × ${sp.tiles.nodes_y} nodes, halo ${km(sp.tiles.halo_m)} km</span>`);
  }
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
}

/** Under the fleet form: when the count chosen cannot hold the mean target (math.md §4). */
export function updateFleetNote() {
  const count = agentCount() + Number($('fleet-count').value);
  $('fleet-feasibility').textContent = mission.view ? feasibility.fleetNote(mission.view.feasibility, count) : '';
}
