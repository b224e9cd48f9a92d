// Colour maps (256-entry RGBA lookup tables interpolated from matplotlib's stops) and the drones'
// fixed colours, used everywhere a drone appears (map, charts, table).

const STOPS = {
  viridis: ['#440154', '#472d7b', '#3b528b', '#2c728e', '#21918c', '#28ae80', '#5ec962', '#addc30', '#fde725'],
  plasma: ['#0d0887', '#4c02a1', '#7e03a8', '#a92395', '#cc4778', '#e56b5d', '#f89441', '#fdc328', '#f0f921'],
  magma: ['#000004', '#1c1044', '#4f127b', '#812581', '#b5367a', '#e55064', '#fb8761', '#fec287', '#fcfdbf'],
  inferno: ['#000004', '#1f0c48', '#550f6d', '#88226a', '#ba3655', '#e35933', '#f98c0a', '#f9c932', '#fcffa4'],
  coolwarm: ['#3b4cc0', '#6282ea', '#8db0fe', '#b8d0f9', '#dddddd', '#f5c4ad', '#f49a7b', '#de604d', '#b40426'],
};

function rgb(hex) {
  const n = parseInt(hex.slice(1), 16);
  return [(n >> 16) & 255, (n >> 8) & 255, n & 255];
}

const cache = new Map();

/** A Uint8ClampedArray of 256 RGBA entries for the named map. */
export function lut(name) {
  if (cache.has(name)) return cache.get(name);
  const stops = STOPS[name].map(rgb);
  const out = new Uint8ClampedArray(256 * 4);
  for (let i = 0; i < 256; i++) {
    const f = (i / 255) * (stops.length - 1);
    const k = Math.min(Math.floor(f), stops.length - 2);
    const t = f - k;
    for (let c = 0; c < 3; c++) out[4 * i + c] = Math.round(stops[k][c] * (1 - t) + stops[k + 1][c] * t);
    out[4 * i + 3] = 255;
  }
  cache.set(name, out);
  return out;
}

/** CSS colour of a LUT entry. */
export function lutCss(table, i) {
  return `rgb(${table[4 * i]},${table[4 * i + 1]},${table[4 * i + 2]})`;
}

// Distinct, readable on the dark map and on every colour map's mid-tones (Tableau 10, then more).
const DRONE_COLOURS = [
  '#4e79a7', '#f28e2b', '#e15759', '#76b7b2', '#59a14f', '#edc948', '#b07aa1', '#ff9da7', '#9c755f', '#bab0ac',
  '#1f77b4', '#2ca02c', '#d62728', '#9467bd', '#17becf', '#bcbd22',
];

/** The fixed colour of drone `i`. */
export function droneColour(i) {
  return DRONE_COLOURS[i % DRONE_COLOURS.length];
}
