// What the server keeps of the fleet's past (server/docs/api.md): every agent's position and plans
// at a step (`GET .../trajectories?step=k`), and its battery, state and counters
// (`GET .../agents/series?from=k&to=k`), from the mission's archive, so that a replay shows every
// drone at the replayed step, and its row in the fleet table, whatever the page happened to
// receive before. A bounded cache, one request at a time: the replayed step first (both answers),
// then the steps of the trail before it (positions only).

import { getJson } from './api.js';

const CACHE = 64;
/** At most this many steps fetched for the trail before a replayed step. */
const BACKFILL = 24;

/**
 * Puts the fleet's series (`[{step, time_s, agents: [...]}]` of `GET .../agents/series`) in the
 * page's per-step `Tracks`.
 */
export function putSeries(tracks, series) {
  for (const s of series) {
    for (const a of s.agents) {
      tracks.put(s.step, s.time_s, a.agent, {
        pos: a.position, battery: a.battery, status: a.status, commits: a.commits, holds: a.holds,
        readings: a.readings, refused: a.readings_refused, late: a.readings_late,
      });
    }
  }
}

export class Past {
  /** `onFleet(k, fleet)`, `onSeries(k, series)`: a step's answer arrived; `onError(e)`. */
  constructor({ onFleet, onSeries, onError }) {
    this.onFleet = onFleet;
    this.onSeries = onSeries;
    this.onError = onError;
    this.reset(null);
  }

  reset(mission) {
    this.mission = mission;
    this.cache = new Map();
    this.described = new Set(); // steps whose series (battery, state, counters) was fetched
    this.wanted = new Set(); // replayed steps whose series is still to fetch
    this.queue = [];
    this.busy = false;
    this.failed = new Map(); // step → when it last failed (ms): not asked again for 5 s
  }

  /** The fleet at step k if fetched, else null; what is missing of k (fleet, series) is fetched next. */
  at(k) {
    const f = this.cache.get(k) || null;
    if (f && this.described.has(k)) return f;
    if (performance.now() - (this.failed.get(k) ?? -Infinity) < 5000) return f;
    if (!this.described.has(k)) this.wanted.add(k);
    this.queue = [k, ...this.queue.filter((q) => q !== k)];
    this.pump();
    return f;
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
        const needFleet = !this.cache.has(k);
        const needSeries = this.wanted.has(k) && !this.described.has(k);
        if (!needFleet && !needSeries) continue;
        let fleet;
        let series;
        try {
          [fleet, series] = await Promise.all([
            needFleet ? getJson(`/api/missions/${mission}/trajectories?step=${k}`) : null,
            needSeries ? getJson(`/api/missions/${mission}/agents/series?from=${k}&to=${k}`) : null,
          ]);
        } catch (e) {
          this.failed.set(k, performance.now());
          if (this.failed.size > CACHE) this.failed.delete(this.failed.keys().next().value);
          throw e;
        }
        if (mission !== this.mission) break;
        if (fleet) {
          this.cache.set(k, fleet);
          // A bounded cache: the oldest fetched step goes first.
          if (this.cache.size > CACHE) this.cache.delete(this.cache.keys().next().value);
          this.onFleet(k, fleet);
        }
        if (series) {
          this.wanted.delete(k);
          this.described.add(k);
          if (this.described.size > CACHE) this.described.delete(this.described.values().next().value);
          this.onSeries(k, series);
        }
      }
    } catch (e) {
      this.onError(e);
    } finally {
      if (mission === this.mission) this.busy = false;
    }
  }
}
