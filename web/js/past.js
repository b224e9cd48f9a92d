// What the server keeps of the fleet's past (`GET .../trajectories?step=k`, server/docs/api.md):
// every agent's position and plans at a step, from the mission's archive, so that a replay shows
// every drone at the replayed step whatever the page happened to receive before. A bounded cache,
// one request at a time: the replayed step first, then the steps of the trail before it.

import { getJson } from './api.js';

const CACHE = 64;
/** At most this many steps fetched for the trail before a replayed step. */
const BACKFILL = 24;

export class Past {
  /** `onFleet(k, fleet)`: a step's answer arrived; `onError(e)`. */
  constructor({ onFleet, onError }) {
    this.onFleet = onFleet;
    this.onError = onError;
    this.reset(null);
  }

  reset(mission) {
    this.mission = mission;
    this.cache = new Map();
    this.queue = [];
    this.busy = false;
    this.failed = new Map(); // step → when it last failed (ms): not asked again for 5 s
  }

  /** The fleet at step k if fetched; else null, and k is fetched next. */
  at(k) {
    const f = this.cache.get(k);
    if (f) return f;
    if (performance.now() - (this.failed.get(k) ?? -Infinity) < 5000) return null;
    this.queue = [k, ...this.queue.filter((q) => q !== k)];
    this.pump();
    return null;
  }

  /**
   * Fetches up to BACKFILL steps of the `length` steps before k (evenly spread, newest first) that
   * `known(step)` says the page lacks; steps queued for an earlier replayed moment are dropped.
   */
  backfill(k, length, known) {
    const stride = Math.max(1, Math.ceil(length / BACKFILL));
    const want = [];
    for (let s = k - 1; s >= Math.max(0, k - length); s -= stride) {
      if (!known(s) && !this.cache.has(s)) want.push(s);
    }
    const head = this.queue.filter((q) => q >= k - length && q <= k && !want.includes(q));
    this.queue = [...head, ...want];
    this.pump();
  }

  async pump() {
    if (this.busy || this.mission === null) return;
    this.busy = true;
    const mission = this.mission;
    try {
      while (this.queue.length && mission === this.mission) {
        const k = this.queue.shift();
        if (this.cache.has(k)) continue;
        let fleet;
        try {
          fleet = await getJson(`/api/missions/${mission}/trajectories?step=${k}`);
        } catch (e) {
          this.failed.set(k, performance.now());
          if (this.failed.size > CACHE) this.failed.delete(this.failed.keys().next().value);
          throw e;
        }
        if (mission !== this.mission) break;
        this.cache.set(k, fleet);
        // A bounded cache: the oldest fetched step goes first.
        if (this.cache.size > CACHE) this.cache.delete(this.cache.keys().next().value);
        this.onFleet(k, fleet);
      }
    } catch (e) {
      this.onError(e);
    } finally {
      if (mission === this.mission) this.busy = false;
    }
  }
}
