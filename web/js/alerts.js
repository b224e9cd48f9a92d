// Alerts a person should not miss (a drone lost, its process gone, a low battery, the mission
// finished): a stack of banners at the top right, each until dismissed (its ×, or Esc when no
// dialog is open). An alert is raised on a change the page saw happen, never for the state a
// mission was already in when the page opened it.

const MAX_SHOWN = 6;

/** Remembers the last value of each key, to tell a change from the first sight. */
export class Watch {
  constructor() {
    this.seen = new Map();
  }

  /** Whether `key` had another value before (not the first sight); remembers `value`. */
  changed(key, value) {
    const had = this.seen.has(key);
    const old = this.seen.get(key);
    this.seen.set(key, value);
    return had && old !== value;
  }

  clear() {
    this.seen.clear();
  }
}

export class Alerts {
  /** `box`: the element that holds the banners. */
  constructor(box) {
    this.box = box;
    this.raised = 0;
  }

  /**
   * Shows `text` (kind: 'bad', 'warn' or 'info'); an alert of the same `key` is replaced, so a
   * state that flips back and forth shows once. The oldest go first past six.
   */
  raise(key, text, kind = 'info') {
    const old = this.box.querySelector(`[data-key="${CSS.escape(key)}"]`);
    if (old) old.remove();
    const el = document.createElement('div');
    el.className = `alert ${kind}`;
    el.dataset.key = key;
    el.setAttribute('role', kind === 'info' ? 'status' : 'alert');
    const text_ = document.createElement('span');
    text_.textContent = text;
    const close = document.createElement('button');
    close.type = 'button';
    close.className = 'alert-close';
    close.title = 'Dismiss (Esc)';
    close.setAttribute('aria-label', 'Dismiss');
    close.textContent = '×';
    close.addEventListener('click', () => el.remove());
    el.append(text_, close);
    this.box.prepend(el);
    while (this.box.children.length > MAX_SHOWN) this.box.lastChild.remove();
    this.raised++;
  }

  /** Dismisses every alert; whether there was one. */
  dismissAll() {
    const any = this.box.children.length > 0;
    this.box.replaceChildren();
    return any;
  }

  /** The texts shown, newest first. */
  texts() {
    return [...this.box.children].map((e) => e.firstChild.textContent);
  }
}
