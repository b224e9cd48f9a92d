// The page's two message lines: `#action-message` under the actions (what an action, a poll or a
// mission's selection had to say) and `#map-message` over the map (why the field shows what it
// shows, or nothing).

const $ = (id) => document.getElementById(id);

/** `kind`: '' | 'ok' | 'error' (the line's CSS class). */
export function message(text, kind = '') {
  const el = $('action-message');
  el.textContent = text;
  el.className = `message ${kind}`;
}

/** Empty text hides the line. */
export function mapMessage(text) {
  const el = $('map-message');
  el.hidden = !text;
  el.textContent = text || '';
}
