// The mission server's HTTP API (server/docs/api.md) as the dashboard uses it: JSON requests with
// the admin token when one is set, maps in the binary f32 form, and the SSE event stream read
// through fetch (so that it can carry the token, which EventSource cannot).

const TOKEN_KEY = 'clarity.adminToken';

/** The admin token of this tab (sessionStorage: it ends with the tab). */
export function token() {
  return sessionStorage.getItem(TOKEN_KEY) || '';
}

export function setToken(t) {
  if (t) sessionStorage.setItem(TOKEN_KEY, t);
  else sessionStorage.removeItem(TOKEN_KEY);
}

/** A refused request: the status and the server's `{error, field}`. */
export class ApiError extends Error {
  constructor(status, body, path) {
    super(body && body.error ? body.error : `HTTP ${status} on ${path}`);
    this.status = status;
    this.field = body && body.field ? body.field : null;
  }
}

function headers(extra = {}) {
  const h = { ...extra };
  const t = token();
  if (t) h.Authorization = `Bearer ${t}`;
  return h;
}

async function failure(resp, path) {
  let body = null;
  try {
    body = await resp.json();
  } catch {
    body = null;
  }
  return new ApiError(resp.status, body, path);
}

export async function getJson(path, { signal } = {}) {
  const r = await fetch(path, { headers: headers(), signal });
  if (!r.ok) throw await failure(r, path);
  return r.json();
}

/** A write (POST, DELETE): the answer's JSON, or null for 204. */
export async function send(method, path, body) {
  const init = { method, headers: headers() };
  if (body !== undefined) {
    init.headers['Content-Type'] = 'application/json';
    init.body = JSON.stringify(body);
  }
  const r = await fetch(path, init);
  if (!r.ok) throw await failure(r, path);
  if (r.status === 204) return null;
  const text = await r.text();
  return text ? JSON.parse(text) : null;
}

const LITTLE_ENDIAN = new Uint8Array(new Uint16Array([1]).buffer)[0] === 1;

/**
 * The route of a map name: clarity, variance, mean0, mean1, truth0, error1, ...; `stride` > 1
 * asks for every stride-th node of each row and column (a decimated view); `win` {i0, j0, ni, nj}
 * (grid nodes) for a window of the grid, whose stride is then always said.
 */
export function mapPath(mission, name, step, stride = 1, win = null) {
  const m = /^(clarity|variance|mean|truth|error)(\d*)$/.exec(name);
  if (!m) throw new Error(`unknown map ${name}`);
  const q = ['format=f32'];
  if (m[2] !== '') q.push(`component=${m[2]}`);
  if (step !== null && step !== undefined) q.push(`step=${step}`);
  if (win) q.push(`i0=${win.i0}`, `j0=${win.j0}`, `ni=${win.ni}`, `nj=${win.nj}`);
  if (stride > 1 || win) q.push(`stride=${stride}`);
  return `/api/missions/${mission}/maps/${m[1]}?${q.join('&')}`;
}

/**
 * One map in the f32 form: `{grid, step, time_s, values: Float32Array}`, the grid (of the nodes
 * returned: with a stride, cells `stride` times as wide; of a window, from its first node) and
 * step read from the `x-grid-*`, `x-step` and `x-time-s` headers.
 */
export async function getMap(mission, name, { step = null, stride = 1, win = null, signal } = {}) {
  const path = mapPath(mission, name, step, stride, win);
  const r = await fetch(path, { headers: headers(), signal });
  if (!r.ok) throw await failure(r, path);
  const h = (k) => Number(r.headers.get(k));
  const grid = {
    nx: h('x-grid-nx'), ny: h('x-grid-ny'), x0_m: h('x-grid-x0'), y0_m: h('x-grid-y0'),
    dx_m: h('x-grid-dx'), dy_m: h('x-grid-dy'),
  };
  const buf = await r.arrayBuffer();
  let values;
  if (LITTLE_ENDIAN) {
    values = new Float32Array(buf);
  } else {
    const view = new DataView(buf);
    values = new Float32Array(buf.byteLength / 4);
    for (let i = 0; i < values.length; i++) values[i] = view.getFloat32(4 * i, true);
  }
  if (values.length !== grid.nx * grid.ny) {
    throw new Error(`${path}: ${values.length} values for a ${grid.nx} × ${grid.ny} grid`);
  }
  return { grid, step: h('x-step'), time_s: h('x-time-s'), values };
}

const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

/**
 * Follows `GET /api/missions/{id}/events`: calls `onEvent(name, data)` for each event and
 * `onState(state)` with 'open', 'reconnecting' or 'gone'. Reconnects with backoff; a 404 (the
 * mission was deleted) ends it. Returns a function that stops it.
 */
export function subscribe(mission, onEvent, onState) {
  let stopped = false;
  let ctrl = null;
  (async () => {
    let backoff = 500;
    while (!stopped) {
      ctrl = new AbortController();
      try {
        const path = `/api/missions/${mission}/events`;
        const r = await fetch(path, {
          headers: headers({ Accept: 'text/event-stream' }), signal: ctrl.signal, cache: 'no-store',
        });
        if (r.status === 404) {
          onState('gone');
          return;
        }
        if (!r.ok) throw await failure(r, path);
        onState('open');
        backoff = 500;
        const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
        let buf = '';
        for (;;) {
          const { value, done } = await reader.read();
          if (done) break;
          buf += value.replace(/\r\n?/g, '\n');
          let end;
          while ((end = buf.indexOf('\n\n')) >= 0) {
            const block = buf.slice(0, end);
            buf = buf.slice(end + 2);
            let name = 'message';
            const data = [];
            for (const line of block.split('\n')) {
              if (line.startsWith(':')) continue;
              const colon = line.indexOf(':');
              const field = colon < 0 ? line : line.slice(0, colon);
              let v = colon < 0 ? '' : line.slice(colon + 1);
              if (v.startsWith(' ')) v = v.slice(1);
              if (field === 'event') name = v;
              else if (field === 'data') data.push(v);
            }
            if (data.length) {
              let parsed;
              try {
                parsed = JSON.parse(data.join('\n'));
              } catch {
                continue;
              }
              onEvent(name, parsed);
            }
          }
        }
      } catch (e) {
        if (stopped || (e && e.name === 'AbortError')) return;
      }
      if (stopped) return;
      onState('reconnecting');
      await sleep(backoff);
      backoff = Math.min(2 * backoff, 5000);
    }
  })();
  return () => {
    stopped = true;
    if (ctrl) ctrl.abort();
  };
}
