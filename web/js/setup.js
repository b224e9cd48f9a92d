// The mission setup form: builds a MissionSpec (server/docs/api.md, "The mission spec"), posts it
// with the admin token and shows a refusal next to the field its `field` (a JSON path) names. A
// mission created with feasibility warnings (targets beyond what its drones can hold) keeps the
// form open with each warning next to its field, to open the mission anyway or delete it and edit.

import { send } from './api.js';
import { render as renderFeasibility } from './feasibility.js';

const $ = (id) => document.getElementById(id);

function num(id) {
  const el = $(id);
  const s = el.value.trim();
  // An empty or unreadable number is sent as NaN → null, which the server names as the field.
  return s === '' ? null : Number(s);
}

/** Rounds unit conversions (231 min → 13860 s) so that 1.61 km is 1610 m, not 1610.0000000000002. */
function scaled(v, f) {
  return v === null ? null : Math.round(v * f * 1e6) / 1e6;
}

function rowInput(label, path, value, cls = '') {
  const l = document.createElement('label');
  l.textContent = label;
  const i = document.createElement('input');
  if (cls) i.className = cls;
  i.dataset.path = path;
  i.value = value;
  if (!cls) {
    i.type = 'number';
    i.step = 'any';
  }
  l.append(' ', i);
  return l;
}

function removeButton(row, renumber) {
  const b = document.createElement('button');
  b.type = 'button';
  b.textContent = 'remove';
  b.addEventListener('click', () => {
    row.remove();
    renumber();
  });
  return b;
}

function renumber(container, prefix) {
  [...container.children].forEach((row, i) => {
    row.dataset.path = `${prefix}[${i}]`;
    for (const input of row.querySelectorAll('[data-path]')) {
      input.dataset.path = input.dataset.path.replace(/^[^\]]*\[\d+\]/, `${prefix}[${i}]`);
    }
  });
}

export function addRegion(r = { x0_m: 0, y0_m: 0, width_m: 2000, height_m: 2000, target: 0.9 }) {
  const box = $('f-regions');
  const i = box.children.length;
  const p = `target.regions[${i}]`;
  const row = document.createElement('div');
  row.className = 'row region';
  row.dataset.path = p;
  row.append(
    rowInput('x₀ (m)', `${p}.x0_m`, r.x0_m),
    rowInput('y₀ (m)', `${p}.y0_m`, r.y0_m),
    rowInput('width (m)', `${p}.width_m`, r.width_m),
    rowInput('height (m)', `${p}.height_m`, r.height_m),
    rowInput('target', `${p}.target`, r.target),
  );
  row.append(removeButton(row, () => renumber(box, 'target.regions')));
  box.append(row);
}

export function addZone(z) {
  const box = $('f-zones');
  const i = box.children.length;
  const p = `safety.no_fly[${i}]`;
  const row = document.createElement('div');
  row.className = 'row zone';
  row.dataset.path = p;
  row.dataset.kind = z.kind;
  if (z.kind === 'circle') {
    row.append(
      document.createTextNode('circle'),
      rowInput('centre x (m)', `${p}.center`, z.center[0]),
      rowInput('centre y (m)', `${p}.center`, z.center[1]),
      rowInput('radius (m)', `${p}.radius_m`, z.radius_m),
    );
  } else {
    row.append(
      document.createTextNode('polygon'),
      rowInput('vertices (m): x y, x y, …', `${p}.vertices`,
        z.vertices.map((v) => `${v[0]} ${v[1]}`).join(', '), 'vertices'),
    );
  }
  row.append(removeButton(row, () => renumber(box, 'safety.no_fly')));
  box.append(row);
}

/** The spec the form describes. */
export function readSpec() {
  const regions = [...$('f-regions').children].map((row) => {
    const v = [...row.querySelectorAll('input')].map((i) => (i.value.trim() === '' ? null : Number(i.value)));
    return { x0_m: v[0], y0_m: v[1], width_m: v[2], height_m: v[3], target: v[4] };
  });
  const zones = [...$('f-zones').children].map((row) => {
    const inputs = [...row.querySelectorAll('input')];
    if (row.dataset.kind === 'circle') {
      const v = inputs.map((i) => (i.value.trim() === '' ? null : Number(i.value)));
      return { kind: 'circle', center: [v[0], v[1]], radius_m: v[2] };
    }
    const vertices = inputs[0].value
      .split(/[,;]/)
      .map((s) => s.trim())
      .filter((s) => s)
      .map((s) => s.split(/\s+/).map(Number));
    return { kind: 'polygon', vertices };
  });
  const scenario = $('f-scenario').value;
  let source = null;
  if (scenario) {
    source = { scenario, seed: num('f-seed') };
    if (scenario !== 'thesis') {
      source.placement = {
        spatial_scale: num('f-pl-spatial'),
        time_scale: num('f-pl-time'),
        start_s: num('f-pl-start'),
        centre_fraction: [num('f-pl-cx'), num('f-pl-cy')],
      };
    }
  }
  const mode = $('f-clock').value;
  const clock = { mode };
  if (mode === 'lockstep') clock.deadline_s = num('f-deadline');
  if (mode === 'accelerated') clock.factor = num('f-factor');
  const spec = {
    name: $('f-name').value,
    domain: { x0_m: num('f-x0'), y0_m: num('f-y0'), width_m: num('f-width'), height_m: num('f-height') },
    grid: { dx_m: num('f-dx'), dy_m: num('f-dy') },
    model: {
      temporal: { kind: $('f-tkind').value, sigma: num('f-sigma'), lengthscale_s: scaled(num('f-lt'), 60) },
      spatial: { kind: $('f-skind').value, lengthscale_m: scaled(num('f-ls'), 1000) },
      noise_std: num('f-noise'),
      components: num('f-components'),
    },
    sample_period_s: num('f-dt'),
    target: { default: num('f-target'), regions },
    safety: { no_fly: zones, separation_m: num('f-separation'), base: [num('f-base-x'), num('f-base-y')] },
    source,
    clock,
    duration_s: num('f-duration'),
    assimilation: $('f-assimilation').value,
    // No tiles when the field is empty (undefined: left out of the JSON).
    tiles: $('f-tiles').value.trim() === ''
      ? undefined
      : { nodes_x: num('f-tiles'), nodes_y: num('f-tiles'), halo_m: scaled(num('f-halo'), 1000) },
  };
  return spec;
}

export function clearErrors() {
  for (const el of document.querySelectorAll('#setup-form .field-error:not(.form-error)')) el.remove();
  for (const el of document.querySelectorAll('#setup-form .field-warning')) el.remove();
  for (const el of document.querySelectorAll('#setup-form .invalid')) el.classList.remove('invalid');
  for (const el of document.querySelectorAll('#setup-form .warned')) el.classList.remove('warned');
  $('setup-error').hidden = true;
  $('setup-error').textContent = '';
  $('setup-feasibility').hidden = true;
}

/**
 * The form controls a JSON path names: the exact path, else its longest prefix
 * (`safety.no_fly[0].vertices[3]` → the vertices input, `target.regions[0]` → the region row).
 */
export function controlsOf(field) {
  let path = field;
  while (path) {
    const found = [...document.querySelectorAll('#setup-form [data-path]')].filter((e) => e.dataset.path === path);
    if (found.length) return found;
    const cut = Math.max(path.lastIndexOf('.'), path.lastIndexOf('['));
    path = cut > 0 ? path.slice(0, cut) : '';
  }
  return [];
}

/** Shows `message` next to the control(s) of `field`, or at the top of the form. */
export function showError(field, message) {
  const controls = field ? controlsOf(field) : [];
  if (!controls.length) {
    $('setup-error').hidden = false;
    $('setup-error').textContent = field ? `${field}: ${message}` : message;
    return;
  }
  for (const c of controls) c.classList.add('invalid');
  const last = controls[controls.length - 1];
  const note = document.createElement('div');
  note.className = 'field-error';
  note.dataset.for = field;
  note.textContent = message;
  const anchor = last.closest('label') || last;
  anchor.after(note);
  last.focus();
}

/** Shows a feasibility warning next to the control(s) of `field` (inside a fieldset it names). */
export function showWarning(field, message) {
  const controls = controlsOf(field);
  if (!controls.length) return false;
  for (const c of controls) c.classList.add('warned');
  const last = controls[controls.length - 1];
  const note = document.createElement('div');
  note.className = 'field-warning';
  note.dataset.for = field;
  note.textContent = message;
  if (last.tagName === 'FIELDSET') last.append(note);
  else (last.closest('label') || last).after(note);
  return true;
}

/** The mission created with warnings, until the user opens it or deletes it. */
let pending = null;

function showFeasibility(view) {
  pending = view;
  const f = view.feasibility;
  const placed = new Set(f.warnings.filter((w) => showWarning(w.field, w.message)).map((w) => w.field));
  $('setup-feasibility-title').textContent = `Mission #${view.id} was created, with warnings: `
    + 'some targets are beyond what its drones can hold. Open it anyway, or delete it and edit the form.';
  renderFeasibility($('setup-feasibility-report'), f, placed);
  $('setup-feasibility').hidden = false;
  $('setup-submit').hidden = true;
  $('setup-feasibility').scrollIntoView({ block: 'nearest' });
}

function updateVisibility() {
  const mode = $('f-clock').value;
  $('f-factor-label').hidden = mode !== 'accelerated';
  $('f-deadline-label').hidden = mode !== 'lockstep';
  $('f-placement').hidden = $('f-scenario').value !== 'demo';
  $('f-seed').disabled = $('f-scenario').value === '';
  const w = num('f-width');
  const h = num('f-height');
  const dx = num('f-dx');
  const dy = num('f-dy');
  const cells = (len, step) => Math.max(1, Math.ceil((len / step) * (1 - 1e-12)));
  $('f-grid-cells').textContent = w > 0 && h > 0 && dx > 0 && dy > 0
    ? `${cells(w, dx)} × ${cells(h, dy)} cells` : '';
}

/**
 * Wires the form: `onCreated(view)` gets the new MissionView; `needToken()` says whether a token is
 * set.
 */
export function initSetup({ onCreated, hasToken }) {
  addZone({ kind: 'circle', center: [8500, 3800], radius_m: 600 });
  $('f-add-region').addEventListener('click', () => addRegion());
  $('f-add-circle').addEventListener('click', () => {
    const w = num('f-width') || 1000;
    const h = num('f-height') || 1000;
    addZone({ kind: 'circle', center: [(num('f-x0') || 0) + w / 2, (num('f-y0') || 0) + h / 2], radius_m: Math.round(w / 20) });
  });
  $('f-add-polygon').addEventListener('click', () => {
    const x = (num('f-x0') || 0) + (num('f-width') || 1000) * 0.2;
    const y = (num('f-y0') || 0) + (num('f-height') || 1000) * 0.5;
    addZone({ kind: 'polygon', vertices: [[x, y], [x + 500, y], [x + 250, y + 400]] });
  });
  for (const id of ['f-clock', 'f-scenario', 'f-width', 'f-height', 'f-dx', 'f-dy']) {
    $(id).addEventListener('input', updateVisibility);
  }
  updateVisibility();
  const keep = () => {
    const view = pending;
    pending = null;
    $('setup-submit').hidden = false;
    $('setup').hidden = true;
    if (view) onCreated(view);
  };
  // Cancelling a created mission keeps it: it exists on the server either way.
  $('setup-cancel').addEventListener('click', keep);
  $('setup-keep').addEventListener('click', keep);
  $('setup-discard').addEventListener('click', async () => {
    const view = pending;
    if (!view) return;
    try {
      await send('DELETE', `/api/missions/${view.id}`);
      pending = null;
      clearErrors();
      $('setup-submit').hidden = false;
      $('f-target').focus();
    } catch (e) {
      showError(null, `deleting mission #${view.id}: ${e.message}`);
    }
  });
  $('setup-form').addEventListener('submit', async (ev) => {
    ev.preventDefault();
    clearErrors();
    if (!hasToken()) {
      showError(null, 'Enter the admin token (top right) first: creating a mission needs it.');
      return;
    }
    const submit = $('setup-submit');
    submit.disabled = true;
    try {
      const view = await send('POST', '/api/missions', readSpec());
      if (view.feasibility && view.feasibility.warnings.length) {
        showFeasibility(view);
        return;
      }
      $('setup').hidden = true;
      onCreated(view);
    } catch (e) {
      if (e.status === 401 || e.status === 403) showError(null, `${e.message} (check the admin token)`);
      else showError(e.field, e.message);
    } finally {
      submit.disabled = false;
    }
  });
}

export function openSetup() {
  clearErrors();
  $('setup').hidden = false;
  $('f-name').focus();
}
