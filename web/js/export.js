// The per-drone CSV ("Drones (.csv)"), made in the page from what it holds of each step
// (`Tracks`): the positions (the SSE events', the server's archive for replayed steps and the
// agents' trails), and the batteries, states and gatekeeper counters of the SSE events since the
// page loaded, the accepted and refused readings at the steps the page polled the agents. A value
// the page does not hold is an empty cell, as in the series CSV.

const HEADER = 'step,time_s,agent,x_m,y_m,battery,state,commits,holds,readings,readings_refused,readings_late';

/** The CSV text: one line per (step, agent) the page knows anything of, by step then agent. */
export function dronesCsv(tracks) {
  const lines = [HEADER];
  const cell = (v) => (v === null || v === undefined || !Number.isFinite(v) ? '' : String(v));
  for (let r = 0; r < tracks.n; r++) {
    const step = tracks.step[r];
    for (let a = 0; a < tracks.agents; a++) {
      const rec = tracks.record(a, step);
      if (!rec) continue;
      const values = [rec.x, rec.y, rec.battery, rec.commits, rec.holds, rec.readings, rec.refused, rec.late];
      if (values.every((v) => v === null) && !rec.status) continue;
      // Positions are f32 in the page: 2 decimals (cm) say all they hold.
      const pos = (v) => (v === null ? '' : v.toFixed(2));
      const battery = rec.battery === null ? '' : rec.battery.toFixed(4);
      lines.push([
        step, cell(tracks.time[r]), a, pos(rec.x), pos(rec.y), battery, rec.status || '',
        cell(rec.commits), cell(rec.holds), cell(rec.readings), cell(rec.refused), cell(rec.late),
      ].join(','));
    }
  }
  return `${lines.join('\n')}\n`;
}

/** Offers `text` as a download named `name`. */
export function download(name, text, type = 'text/csv;charset=utf-8') {
  const url = URL.createObjectURL(new Blob([text], { type }));
  const a = document.createElement('a');
  a.href = url;
  a.download = name;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 1000);
}
