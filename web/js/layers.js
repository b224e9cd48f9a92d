// The map's layers: which maps each draws, its colour map, its range (fixed by the mission's
// kernel, or following the data), its title with units, and how its values come from the maps.

import { niceStep } from './map.js';

function hypot(a, b) {
  const out = new Float32Array(a.length);
  for (let i = 0; i < a.length; i++) out[i] = Math.hypot(a[i], b[i]);
  return out;
}

function sqrt(a) {
  const out = new Float32Array(a.length);
  for (let i = 0; i < a.length; i++) out[i] = Math.sqrt(Math.max(0, a[i]));
  return out;
}

export function ticks(lo, hi) {
  const step = niceStep((hi - lo) / 5);
  const out = [];
  for (let t = Math.ceil(lo / step) * step; t <= hi + 1e-9; t += step) out.push(Math.round(t * 1e6) / 1e6);
  return out;
}

/** The smallest of 1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6, 8 × 10^k that is ≥ v (v > 0). */
function niceCeil(v) {
  const p = 10 ** Math.floor(Math.log10(v));
  for (const m of [1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6, 8, 10]) if (m * p >= v * (1 - 1e-9)) return m * p;
  return 10 * p;
}

/**
 * The range the layer is drawn over: its fixed one, or with "range of the data" (not for clarity,
 * whose 0..1 is its meaning) one that follows the values drawn (`values`, and `more`, a window's
 * drawn over them): 0 to their maximum, or ± their largest magnitude for a signed layer, rounded
 * up to a nice number.
 */
export function layerRange(def, values, mode, more = null) {
  if (!def.follows || mode !== 'data' || !values) return def.range;
  let hi = 0;
  for (const a of more ? [values, more] : [values]) {
    for (let i = 0; i < a.length; i++) {
      const v = Math.abs(a[i]);
      if (v > hi && Number.isFinite(v)) hi = v;
    }
  }
  if (!(hi > 0)) return def.range;
  const top = niceCeil(hi);
  return def.range[0] < 0 ? [-top, top] : [0, top];
}

/**
 * What layer `name` of a mission of `spec` draws: its maps, colour map, fixed range, title (with
 * units), its values from the maps, the arrows; `follows`: whether "range of the data" applies.
 */
export function layerOf(spec, name) {
  const sigma = spec.model.temporal.sigma;
  const vector = spec.model.components >= 2;
  const speedMax = Math.max(1, Math.ceil(3 * sigma));
  const errMax = Math.max(0.5, Math.ceil(4 * sigma) / 2);
  const speedLayer = (base, title) => (vector
    ? {
      follows: true,
      maps: [`${base}0`, `${base}1`], lut: 'plasma', range: [0, speedMax], title: `${title} speed (m/s)`,
      value: (m) => hypot(m[`${base}0`], m[`${base}1`]),
      arrows: (m) => ({ u: m[`${base}0`], v: m[`${base}1`], max: speedMax }),
    }
    : {
      follows: true,
      maps: [`${base}0`], lut: 'coolwarm', range: [-speedMax, speedMax], title: `${title} (m/s)`,
      value: (m) => m[`${base}0`],
    });
  switch (name) {
    case 'clarity':
      return { maps: ['clarity'], lut: 'viridis', range: [0, 1], title: 'clarity q = 1/(1+σ²) (unitless)', value: (m) => m.clarity };
    case 'wind':
      return speedLayer('mean', 'estimated wind');
    case 'truth':
      return { ...speedLayer('truth', 'true wind'), truth: true };
    case 'sigma':
      return { follows: true, maps: ['variance'], lut: 'magma', range: [0, Math.ceil(sigma * 10) / 10], title: 'uncertainty σ = √variance (m/s)', value: (m) => sqrt(m.variance) };
    case 'error':
      return vector
        ? { follows: true, maps: ['error0', 'error1'], lut: 'inferno', range: [0, errMax], title: '|estimate − truth| (m/s)', value: (m) => hypot(m.error0, m.error1), truth: true }
        : { follows: true, maps: ['error0'], lut: 'coolwarm', range: [-errMax, errMax], title: 'estimate − truth (m/s)', value: (m) => m.error0, truth: true };
    default:
      throw new Error(`unknown layer ${name}`);
  }
}

