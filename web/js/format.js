// How the page writes times, distances and numbers, and text into HTML.

/** Mission time (s) as hh:mm:ss; '–' when not a number. */
export function clock(t) {
  if (!Number.isFinite(t)) return '–';
  const s = Math.round(t);
  const h = Math.floor(s / 3600);
  const m = Math.floor((s % 3600) / 60);
  const sec = s % 60;
  return `${String(h).padStart(2, '0')}:${String(m).padStart(2, '0')}:${String(sec).padStart(2, '0')}`;
}

/** Metres as km with two decimals. */
export const km = (m) => (m / 1000).toFixed(2);

/** Two decimals; '–' when not known. */
export const f2 = (v) => (v === null || v === undefined || !Number.isFinite(v) ? '–' : v.toFixed(2));

export function escapeHtml(s) {
  return String(s).replace(/[&<>"']/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;' })[c]);
}
