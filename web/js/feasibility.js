// A mission's feasibility report (server/docs/perceivability.md, "Feasibility"): what its targets
// ask against what its drones can hold (math.md §4). The setup form shows it when a created mission
// has warnings; the mission panel always does.

function fixed(v, digits) {
  return Number.isFinite(v) ? v.toFixed(digits) : '–';
}

/** One sentence: q∞, the fleet bound with 3 and 10 drones, and the drones the mean target needs. */
export function summary(f) {
  if (!f) return '';
  if (f.hold_limit === null) return 'Feasibility: targets not checked (the bounds need a matern12 temporal kernel).';
  const parts = [`one drone dwelling at a point holds clarity ≤ ${fixed(f.hold_limit, 3)} (q∞)`];
  const row = (n) => f.fleet.find((r) => r.agents === n);
  const [r3, r10] = [row(3), row(10)];
  if (r3 && r10) {
    parts.push(`the mean clarity is ≤ ${fixed(r3.mean_clarity_bound, 3)} with 3 drones, ≤ ${fixed(r10.mean_clarity_bound, 3)} with 10`);
  }
  const mean = fixed(f.mean_target, 2);
  if (f.min_agents === null) parts.push(`no fleet holds the mean target ${mean}`);
  else if (f.min_agents > 0) parts.push(`the mean target ${mean} needs at least ${f.min_agents} drone${f.min_agents > 1 ? 's' : ''}`);
  return `Feasibility (server/docs/math.md §4): ${parts.join('; ')}.`;
}

/**
 * Fills `el` with the summary and one `.feasibility-warning` per warning (`data-field`: its path),
 * but for those whose field is in `shownElsewhere` (the form shows them next to the field).
 */
export function render(el, f, shownElsewhere = new Set()) {
  el.replaceChildren();
  el.hidden = !f;
  if (!f) return;
  const line = document.createElement('div');
  line.className = 'muted';
  line.textContent = summary(f);
  el.append(line);
  for (const w of f.warnings.filter((w) => !shownElsewhere.has(w.field))) {
    const d = document.createElement('div');
    d.className = 'feasibility-warning';
    d.dataset.field = w.field;
    d.textContent = `⚠ ${w.field}: ${w.message}`;
    el.append(d);
  }
}

/** Why `count` drones cannot hold the mean target, or '' when the bound allows it. */
export function fleetNote(f, count) {
  if (!f || f.hold_limit === null || !(count > 0)) return '';
  const mean = fixed(f.mean_target, 2);
  if (f.min_agents === null) return `No fleet can hold the mean target ${mean} (server/docs/math.md §4).`;
  if (count < f.min_agents) return `Fewer than ${f.min_agents} drones can never hold the mean target ${mean} (server/docs/math.md §4).`;
  return '';
}
