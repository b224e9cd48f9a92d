// Moving around the map: the wheel zooms about the cursor, a drag pans (a press that moves less
// than 4 px stays a click, which pins a point), the toolbar's − / + / Fit buttons, and Follow
// keeps the chosen drone at the centre (a drag stops following).

import { droneColour } from './colors.js';

/** `onChange()`: the view moved (redraw). */
export function initNavigate(map, canvas, { onChange }) {
  const follow = document.getElementById('follow');
  const nav = {
    /** The followed drone, or null. */
    following: null,
    setFollow(i) {
      this.following = i;
      follow.value = i === null ? '' : String(i);
      if (i !== null && map.zoom < 2) map.zoom = 4;
      onChange();
    },
    /** The follow menu lists drones 0..n-1. */
    syncDrones(n) {
      if (follow.options.length === n + 1) return;
      const keep = follow.value;
      follow.replaceChildren(new Option('none', ''));
      for (let i = 0; i < n; i++) {
        const o = new Option(`#${i}`, String(i));
        o.style.color = droneColour(i);
        follow.append(o);
      }
      follow.value = Number(keep) < n ? keep : '';
    },
    /** Centres on the followed drone at `pos` ([x, y] m); whether the view moved. */
    track(pos) {
      if (this.following === null || !pos) return false;
      const c = map.center;
      if (c && Math.abs(c[0] - pos[0]) < 1e-6 && Math.abs(c[1] - pos[1]) < 1e-6) return false;
      map.centreOn(pos);
      return true;
    },
    zoom(f) {
      map.zoomBy(f);
      onChange();
    },
    fit() {
      this.setFollow(null);
      map.fit();
      onChange();
    },
  };
  follow.addEventListener('change', () => nav.setFollow(follow.value === '' ? null : Number(follow.value)));
  document.getElementById('zoom-in').addEventListener('click', () => nav.zoom(1.5));
  document.getElementById('zoom-out').addEventListener('click', () => nav.zoom(1 / 1.5));
  document.getElementById('zoom-fit').addEventListener('click', () => nav.fit());
  canvas.addEventListener('wheel', (ev) => {
    ev.preventDefault();
    const r = canvas.getBoundingClientRect();
    const f = Math.exp(-Math.max(-300, Math.min(300, ev.deltaY)) / 300);
    if (nav.following !== null) map.zoomBy(f);
    else map.zoomBy(f, ev.clientX - r.left, ev.clientY - r.top);
    onChange();
  }, { passive: false });
  let press = null;
  canvas.addEventListener('pointerdown', (ev) => {
    if (ev.button !== 0) return;
    press = { x: ev.clientX, y: ev.clientY, moved: false, id: ev.pointerId };
  });
  canvas.addEventListener('pointermove', (ev) => {
    if (!press || ev.pointerId !== press.id) return;
    const dx = ev.clientX - press.x;
    const dy = ev.clientY - press.y;
    if (!press.moved && Math.hypot(dx, dy) < 4) return;
    if (!press.moved) {
      press.moved = true;
      canvas.setPointerCapture(ev.pointerId);
      canvas.classList.add('panning');
      if (nav.following !== null) nav.setFollow(null);
    }
    map.panBy(dx, dy);
    press.x = ev.clientX;
    press.y = ev.clientY;
    onChange();
  });
  const release = () => {
    if (press && press.moved) map.dragged = true;
    press = null;
    canvas.classList.remove('panning');
  };
  canvas.addEventListener('pointerup', release);
  canvas.addEventListener('pointercancel', release);
  return nav;
}
