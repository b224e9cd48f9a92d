// What needs drawing again: the dirty flags that main.js's requestAnimationFrame loop reads (each
// part of the page is drawn only when something it shows changed; markDirty says what), and the
// page's counters of what it received, fetched and drew (clarity.debug(), debug.js).

/** The parts to draw at the next frame: the map's field and overlay, the charts, the table. */
export const dirty = { field: true, overlay: true, charts: true, table: true };

/** Counters since the page loaded (never reset). */
export const stats = { events: 0, lagged: 0, mapsFetched: 0, fieldDraws: 0, overlayDraws: 0, drawnStep: -1, errors: 0, mapMs: 0 };

export function markDirty(...what) {
  for (const w of what) dirty[w] = true;
}
