// What the page remembers of the past, within fixed budgets so that a long mission never grows
// its memory: map frames by step (the replay buffer, or a cache once the server answers
// `?step=k`), and every step's agent positions, batteries, states and counters from the SSE
// `step` events, the server's archive (`GET .../trajectories?step=k`) and the agents' polls.

/** Maps by step: `{step, time_s, maps: {name: {values, step}}}`, thinned to fit `budget` bytes. */
export class FrameStore {
  constructor(budget) {
    this.budget = budget;
    this.steps = []; // sorted
    this.frames = new Map();
    this.bytes = 0;
  }

  clear() {
    this.steps = [];
    this.frames.clear();
    this.bytes = 0;
  }

  /** Stores map `name` of `step` (the map may be of an earlier step, `mapStep`: the truth lags). */
  put(step, time_s, name, values, mapStep = step) {
    let f = this.frames.get(step);
    if (!f) {
      f = { step, time_s, maps: {} };
      this.frames.set(step, f);
      const i = this.index(step);
      this.steps.splice(i, 0, step);
    }
    const old = f.maps[name];
    if (old) this.bytes -= old.values.byteLength;
    f.maps[name] = { values, step: mapStep };
    this.bytes += values.byteLength;
    this.thin(step);
  }

  /** The first index whose step is ≥ `step`. */
  index(step) {
    let lo = 0;
    let hi = this.steps.length;
    while (lo < hi) {
      const mid = (lo + hi) >> 1;
      if (this.steps[mid] < step) lo = mid + 1;
      else hi = mid;
    }
    return lo;
  }

  /** The frame of `step` exactly, if it has every map of `names`. */
  exact(step, names) {
    const f = this.frames.get(step);
    return f && names.every((n) => f.maps[n]) ? f : null;
  }

  /** The latest frame at or before `step` that has every map of `names`. */
  atOrBefore(step, names) {
    for (let i = this.index(step + 1) - 1; i >= 0; i--) {
      const f = this.frames.get(this.steps[i]);
      if (names.every((n) => f.maps[n])) return f;
    }
    return null;
  }

  /** Drops every other frame, oldest first, but the newest (`keep`), until within budget. */
  thin(keep) {
    while (this.bytes > this.budget && this.steps.length > 2) {
      const next = [];
      this.steps.forEach((s, i) => {
        if (i % 2 === 0 || s === keep || i === this.steps.length - 1) next.push(s);
        else this.drop(s);
      });
      this.steps = next;
    }
  }

  /** As a cache: keeps at most `n` frames, dropping those farthest from `near`. */
  trim(n, near) {
    while (this.steps.length > n) {
      const first = this.steps[0];
      const last = this.steps[this.steps.length - 1];
      if (Math.abs(first - near) >= Math.abs(last - near)) {
        this.drop(first);
        this.steps.shift();
      } else {
        this.drop(last);
        this.steps.pop();
      }
    }
  }

  drop(step) {
    const f = this.frames.get(step);
    if (!f) return;
    for (const m of Object.values(f.maps)) this.bytes -= m.values.byteLength;
    this.frames.delete(step);
  }
}

/** The agent states a step can record, by code (0: not known). */
export const STATES = ['', 'active', 'lost', 'finished'];

/** What one step can record of an agent: every field is optional (null: not known). */
const FIELDS = ['x', 'y', 'battery', 'status', 'commits', 'holds', 'readings', 'refused', 'late'];

/**
 * Per step and agent, in flat typed arrays of `capacity` steps × `agents` slots (NaN where not
 * known): position, battery, state (a code of `STATES`), gatekeeper commits and holds, and the
 * readings accepted and refused (of them late) so far. When full, the older half is thinned to
 * every other step.
 */
export class Tracks {
  constructor(capacity = 8192) {
    this.capacity = capacity;
    this.clear(0);
  }

  clear(agents) {
    this.agents = agents;
    this.n = 0;
    this.step = new Float64Array(this.capacity);
    this.time = new Float64Array(this.capacity);
    for (const k of FIELDS) this[k] = new Float32Array(this.capacity * agents).fill(NaN);
  }

  grow(agents) {
    if (agents <= this.agents) return;
    const a = this.agents;
    this.agents = agents;
    for (const k of FIELDS) {
      const old = this[k];
      const next = new Float32Array(this.capacity * agents).fill(NaN);
      for (let r = 0; r < this.n; r++) next.set(old.subarray(r * a, (r + 1) * a), r * agents);
      this[k] = next;
    }
  }

  /** The row of `step`, or -1. */
  row(step) {
    let lo = 0;
    let hi = this.n;
    while (lo < hi) {
      const mid = (lo + hi) >> 1;
      if (this.step[mid] < step) lo = mid + 1;
      else hi = mid;
    }
    return lo < this.n && this.step[lo] === step ? lo : -1;
  }

  /** Whether agent `a` has a position at `step`. */
  has(step, a) {
    const r = this.row(step);
    return r >= 0 && a < this.agents && Number.isFinite(this.x[r * this.agents + a]);
  }

  /** The last row with step ≤ `step`, or -1. */
  rowAtOrBefore(step) {
    let lo = 0;
    let hi = this.n;
    while (lo < hi) {
      const mid = (lo + hi) >> 1;
      if (this.step[mid] <= step) lo = mid + 1;
      else hi = mid;
    }
    return lo - 1;
  }

  /**
   * Records agent `a` at `step` (steps arrive mostly in order; older ones are inserted): any of
   * `{pos, battery, status, commits, holds, readings, refused, late}`; what is absent or null
   * keeps what the row had.
   */
  put(step, time, a, rec) {
    this.grow(a + 1);
    let r = this.row(step);
    if (r < 0) {
      if (this.n === this.capacity) this.thin();
      r = this.rowAtOrBefore(step) + 1;
      if (r < this.n) this.shift(r);
      this.n++;
      this.step[r] = step;
      this.time[r] = time;
      const o = r * this.agents;
      for (const k of FIELDS) this[k].fill(NaN, o, o + this.agents);
    }
    const o = r * this.agents + a;
    const known = (v) => v !== null && v !== undefined && Number.isFinite(v);
    if (rec.pos) {
      this.x[o] = rec.pos[0];
      this.y[o] = rec.pos[1];
    }
    if (rec.status) this.status[o] = Math.max(0, STATES.indexOf(rec.status));
    for (const k of ['battery', 'commits', 'holds', 'readings', 'refused', 'late']) {
      if (known(rec[k])) this[k][o] = rec[k];
    }
  }

  shift(r) {
    const A = this.agents;
    this.step.copyWithin(r + 1, r, this.n);
    this.time.copyWithin(r + 1, r, this.n);
    for (const k of FIELDS) this[k].copyWithin((r + 1) * A, r * A, this.n * A);
  }

  thin() {
    // Keeps every other row of the older half.
    const A = this.agents;
    const half = this.n >> 1;
    let w = 0;
    for (let r = 0; r < this.n; r++) {
      if (r < half && r % 2 === 1) continue;
      if (w !== r) {
        this.step[w] = this.step[r];
        this.time[w] = this.time[r];
        for (const k of FIELDS) this[k].copyWithin(w * A, r * A, (r + 1) * A);
      }
      w++;
    }
    this.n = w;
  }

  /** Agent `a`'s positions of the last `count` rows up to `step`, oldest first. */
  trail(a, step, count) {
    const out = [];
    if (a >= this.agents) return out;
    const end = this.rowAtOrBefore(step);
    for (let r = Math.max(0, end - count + 1); r <= end; r++) {
      const x = this.x[r * this.agents + a];
      if (Number.isFinite(x)) out.push([x, this.y[r * this.agents + a]]);
    }
    return out;
  }

  /** Agent `a`'s position at the last row up to `step`, with its heading from the row before. */
  at(a, step) {
    if (a >= this.agents) return null;
    const end = this.rowAtOrBefore(step);
    for (let r = end; r >= 0 && r > end - 3; r--) {
      const o = r * this.agents + a;
      if (!Number.isFinite(this.x[o])) continue;
      const pos = [this.x[o], this.y[o]];
      let heading = null;
      for (let q = r - 1; q >= 0 && q > r - 4; q--) {
        const p = q * this.agents + a;
        if (Number.isFinite(this.x[p]) && (this.x[p] !== pos[0] || this.y[p] !== pos[1])) {
          heading = [pos[0] - this.x[p], pos[1] - this.y[p]];
          break;
        }
      }
      return { pos, heading };
    }
    return null;
  }

  /**
   * What is known of agent `a` at exactly `step` (the row of that step; `null` fields where not
   * known): `{step, time, battery, status, commits, holds, readings, refused, late}`, or null
   * without a row.
   */
  record(a, step) {
    const r = this.row(step);
    if (r < 0 || a >= this.agents) return null;
    const o = r * this.agents + a;
    const v = (k) => (Number.isFinite(this[k][o]) ? this[k][o] : null);
    return {
      step, time: this.time[r], x: v('x'), y: v('y'), battery: v('battery'),
      status: STATES[v('status') || 0] || null, commits: v('commits'), holds: v('holds'),
      readings: v('readings'), refused: v('refused'), late: v('late'),
    };
  }

  /** The latest known value of field `k` of agent `a` at or before `step`, within `within` rows. */
  latest(a, k, step, within = 64) {
    if (a >= this.agents) return null;
    const end = this.rowAtOrBefore(step);
    for (let r = end; r >= 0 && r > end - within; r--) {
      const v = this[k][r * this.agents + a];
      if (Number.isFinite(v)) return { value: v, step: this.step[r] };
    }
    return null;
  }
}
