// The panels beside the map: the clarity, RMSE and battery charts (drawn by charts.js) with the
// battery legend under them, and the fleet table (drawn by fleet.js). main.js's frame loop calls
// drawCharts() and drawTable() when they are dirty, at most four times a second.

import { droneColour } from './colors.js';
import { drawChart } from './charts.js';
import { mission } from './mission.js';
import { timeline } from './timeline.js';
import { fleet, agentCount, select, drawFleet, batteryClass } from './fleet.js';
import { nav } from './scene.js';

const $ = (id) => document.getElementById(id);

export function drawCharts() {
  const spec = mission.spec;
  if (!spec) return;
  const xs = [];
  const mean = [];
  const p5 = [];
  const rmse = [];
  for (const h of mission.hist) {
    if (!h) continue;
    xs.push(h.time_s);
    mean.push(h.mean);
    p5.push(h.p5);
    rmse.push(h.rmse === undefined ? null : h.rmse);
  }
  const end = spec.duration_s || Math.max(timeline.latest.time_s, spec.sample_period_s * 10);
  const x = [0, end];
  const cursor = timeline.mode === 'replay' ? timeline.replayStep * spec.sample_period_s : null;
  drawChart($('chart-clarity'), {
    series: [
      { xs, ys: mean, colour: '#4fa3ff', label: 'mean', width: 2 },
      { xs, ys: p5, colour: '#9ad0ff', dash: [4, 3], label: '5th percentile' },
    ],
    lines: [{ y: spec.target.default, colour: '#f2f2f2', label: `target ${spec.target.default}` }],
    x, y: [0, 1], cursor, units: 'clarity',
  });
  drawChart($('chart-rmse'), {
    series: [{ xs, ys: rmse, colour: '#f28e2b', label: spec.source ? 'RMSE' : 'no truth', width: 2 }],
    x, y: null, cursor, units: 'm/s',
  });
  const T = fleet.tracks;
  const series = [];
  const txs = Array.from(T.time.subarray(0, T.n));
  let first = null;
  for (let a = 0; a < T.agents; a++) {
    const ys = new Array(T.n);
    for (let r = 0; r < T.n; r++) {
      ys[r] = T.battery[r * T.agents + a] * 100;
      if (Number.isFinite(ys[r]) && (first === null || T.step[r] < first)) first = T.step[r];
    }
    series.push({ xs: txs, ys, colour: droneColour(a), width: a === fleet.highlight ? 3 : 1.4 });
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
    if (timeline.mode === 'replay') {
      const rec = fleet.tracks.record(i, timeline.replayStep);
      battery = rec ? rec.battery : null;
    } else {
      const v = fleet.agents[i];
      const brief = fleet.briefs[i];
      battery = brief && Number.isFinite(brief.battery) ? brief.battery : v && v.telemetry ? v.telemetry.battery : null;
    }
    const text = `#${i} ${battery === null ? '–' : `${Math.round(battery * 100)}%`}`;
    const t = b.querySelector('.legend-text');
    if (t.textContent !== text) t.textContent = text;
    b.className = `legend-item ${batteryClass(battery)}${fleet.highlight === i ? ' selected' : ''}`;
  }
  const note = !fleet.seriesLoaded && first !== null && first > 0 && timeline.latest.step > 0
    ? `from step ${first}, when this page began receiving them (the server's series did not load)`
    : '';
  if ($('battery-note').textContent !== note) $('battery-note').textContent = note;
}

/** The fleet table, and the follow menu's drones. */
export function drawTable() {
  const n = agentCount();
  drawFleet({ count: n, now: performance.now() });
  nav.syncDrones(n);
}
