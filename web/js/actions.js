// The actions that change a mission: launch a fleet, pause / resume, stop the fleet, each after a
// confirmation that lists what it affects.

import * as api from './api.js';
import { droneColour } from './colors.js';
import { clock, km, escapeHtml } from './format.js';
import { message } from './messages.js';
import { mission, applyView } from './mission.js';
import { timeline } from './timeline.js';
import { fleet, agentCount } from './fleet.js';
import { noteProcesses, pollSoon } from './polls.js';

const $ = (id) => document.getElementById(id);

/** Asks for confirmation: `items` (HTML strings) list what the action affects. */

export function confirmAction(title, intro, items, ok) {
  return new Promise((resolve) => {
    $('confirm-title').textContent = title;
    $('confirm-body').innerHTML = `<p>${intro}</p><ul>${items.map((i) => `<li>${i}</li>`).join('')}</ul>`;
    $('confirm-ok').textContent = ok;
    $('confirm').hidden = false;
    const done = (answer) => {
      $('confirm').hidden = true;
      $('confirm-ok').onclick = null;
      $('confirm-cancel').onclick = null;
      resolve(answer);
    };
    $('confirm-ok').onclick = () => done(true);
    $('confirm-cancel').onclick = () => done(false);
    $('confirm-ok').focus();
  });
}

function needMission() {
  if (mission.id === null || !mission.view) {
    message('Choose or create a mission first.', 'error');
    return false;
  }
  if (!api.token()) {
    message('Enter the admin token (top right) first.', 'error');
    $('token').focus();
    return false;
  }
  return true;
}

function agentItems(n) {
  const items = [];
  for (let i = 0; i < n; i++) {
    const status = (fleet.briefs[i] && fleet.briefs[i].status) || (fleet.agents[i] && fleet.agents[i].status) || '?';
    items.push(`<span class="swatch" style="background:${droneColour(i)}"></span> agent #${i} (${status})`);
  }
  return items;
}

/** Listens to the fleet form and the Pause / Resume and Stop buttons (once, at start). */
export function initActions() {
  $('fleet-form').addEventListener('submit', async (ev) => {
    ev.preventDefault();
    if (!needMission()) return;
    const count = Number($('fleet-count').value);
    const robot = $('fleet-robot').value;
    const controller = $('fleet-controller').value;
    const first = agentCount();
    const sp = mission.spec;
    const items = [];
    for (let i = 0; i < Math.min(count, 64); i++) {
      items.push(`<span class="swatch" style="background:${droneColour(first + i)}"></span> new agent #${first + i}: ${robot.replace('_', ' ')}, ${controller}`);
    }
    const ok = await confirmAction(
      'Launch a fleet',
      `Registers and starts ${count} agent process${count === 1 ? '' : 'es'} on mission #${mission.id} “${escapeHtml(sp.name)}”, from the base at (${km(sp.safety.base[0])}, ${km(sp.safety.base[1])}) km:`,
      items, `Launch ${count}`,
    );
    if (!ok) return;
    try {
      const r = await api.send('POST', `/api/missions/${mission.id}/fleet`, { count, robot, controller, start: 'from_base' });
      message(`Launched ${r.processes.length}: ${r.processes.map((p) => `#${p.agent} (pid ${p.pid})`).join(', ')}`, 'ok');
      pollSoon('agents', 'fleet');
    } catch (e) {
      message(`Launch refused: ${e.field ? `${e.field}: ` : ''}${e.message}`, 'error');
    }
  });
  $('pause-resume').addEventListener('click', async () => {
    if (!needMission()) return;
    const pausing = mission.view.status !== 'paused';
    const ok = await confirmAction(
      pausing ? 'Pause the mission' : 'Resume the mission',
      `${pausing ? 'Stops' : 'Restarts'} the clock of mission #${mission.id} “${escapeHtml(mission.spec.name)}” (step ${timeline.latest.step}, t = ${clock(timeline.latest.time_s)}) for every agent:`,
      agentItems(agentCount()).length ? agentItems(agentCount()) : ['no agents yet'], pausing ? 'Pause' : 'Resume',
    );
    if (!ok) return;
    try {
      const view = await api.send('POST', `/api/missions/${mission.id}/${pausing ? 'pause' : 'resume'}`);
      applyView(view);
      message(pausing ? 'Paused.' : 'Resumed.', 'ok');
    } catch (e) {
      message(`${pausing ? 'Pause' : 'Resume'} refused: ${e.message}`, 'error');
    }
  });
  $('fleet-stop').addEventListener('click', async () => {
    if (!needMission()) return;
    let launched;
    try {
      launched = await api.getJson(`/api/missions/${mission.id}/fleet`);
    } catch (e) {
      message(`fleet: ${e.message}`, 'error');
      return;
    }
    const running = launched.processes.filter((p) => p.state === 'running');
    if (!running.length) {
      message('No launched process is running.', '');
      return;
    }
    const ok = await confirmAction(
      'Stop the fleet',
      `Stops (SIGTERM, then SIGKILL after 5 s) the ${running.length} running process${running.length === 1 ? '' : 'es'} the server launched for mission #${mission.id}; the mission goes on without them:`,
      running.map((p) => `<span class="swatch" style="background:${droneColour(p.agent)}"></span> agent #${p.agent}, pid ${p.pid}`),
      `Stop ${running.length}`,
    );
    if (!ok) return;
    fleet.stopping = true;
    try {
      const r = await api.send('DELETE', `/api/missions/${mission.id}/fleet`);
      // The table says "stopped" at once, not "active" until the server marks them lost.
      noteProcesses(r.processes);
      message(`Stopped: ${r.processes.map((p) => `#${p.agent}`).join(', ')}`, 'ok');
    } catch (e) {
      message(`Stop refused: ${e.message}`, 'error');
    } finally {
      fleet.stopping = false;
    }
  });
}

