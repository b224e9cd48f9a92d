// Keyboard shortcuts: Esc closes the open dialog (else dismisses the alerts), Space plays and
// pauses, ← / → step one step back / forward (with Shift ten), L goes live, + / − zoom the map and
// 0 shows all of it. None of them acts while a text field, number field or select has the focus
// (but Esc), nor under an open dialog, nor with Ctrl, Alt or Meta held.

/** Whether keys typed at `el` belong to it (a field that takes text or a select). */
export function typingIn(el) {
  if (!el) return false;
  if (el.isContentEditable) return true;
  const tag = el.tagName;
  if (tag === 'TEXTAREA' || tag === 'SELECT') return true;
  if (tag !== 'INPUT') return false;
  return !['range', 'checkbox', 'radio', 'button', 'submit', 'reset', 'color', 'file'].includes(el.type);
}

/**
 * `actions`: `{dialogOpen(), closeDialog(), dismissAlerts(), togglePlay(), step(n), goLive(),
 * zoom(factor), fit()}`.
 */
export function initKeys(actions) {
  const handled = (ev) => {
    if (ev.ctrlKey || ev.altKey || ev.metaKey) return null;
    if (ev.key === 'Escape') return 'escape';
    if (actions.dialogOpen() || typingIn(ev.target)) return null;
    switch (ev.key) {
      case ' ':
      case 'Spacebar':
        return 'play';
      case 'ArrowLeft':
        return 'back';
      case 'ArrowRight':
        return 'forward';
      case 'l':
      case 'L':
        return 'live';
      case '+':
      case '=':
        return 'zoom-in';
      case '-':
      case '_':
        return 'zoom-out';
      case '0':
        return 'fit';
      default:
        return null;
    }
  };
  document.addEventListener('keydown', (ev) => {
    const what = handled(ev);
    if (!what) return;
    if (what === 'escape') {
      if (actions.dialogOpen()) {
        ev.preventDefault();
        actions.closeDialog();
      } else if (actions.dismissAlerts()) {
        ev.preventDefault();
      }
      return;
    }
    // The key is the page's, not the focused control's (a focused button would click on Space,
    // a focused slider or radio button would move on the arrows as well).
    ev.preventDefault();
    const n = ev.shiftKey ? 10 : 1;
    if (what === 'play') actions.togglePlay();
    else if (what === 'back') actions.step(-n);
    else if (what === 'forward') actions.step(n);
    else if (what === 'live') actions.goLive();
    else if (what === 'zoom-in') actions.zoom(1.5);
    else if (what === 'zoom-out') actions.zoom(1 / 1.5);
    else if (what === 'fit') actions.fit();
  });
  // A focused button clicks on the release of Space: that press was the page's.
  document.addEventListener('keyup', (ev) => {
    if ((ev.key === ' ' || ev.key === 'Spacebar') && handled(ev) === 'play') ev.preventDefault();
  });
}
