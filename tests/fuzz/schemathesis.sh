#!/usr/bin/env bash
# Fuzzing the mission server from its own OpenAPI document: zero 5xx over a fixed budget.
#
# - Installs schemathesis (pinned, from PyPI) into target/schemathesis-venv if it is not there.
# - Starts target/debug/clarity-server (build it first: `cargo build --workspace --bins`) on a free
#   loopback port with a fixed admin token, a 4 MiB filter budget (missions the fuzzer creates stay
#   small) and `--agent-bin /bin/true` (fleet launches start processes that exit at once).
# - Prepares missions so that {id} paths have data: 1, a simulated lockstep mission (deadline 2 s)
#   driven 3 steps by its one agent (readings, proposals, a truth); 2, the same finished after one
#   step; 3, an unsimulated mission with one agent. A generated config (target/schemathesis/
#   schemathesis.toml) makes 3 in 4 generated `id`s one of these and 3 in 4 `agent`s (path and
#   body) agent 0, and sends the admin token as bearer, except to the agent routes (measurements,
#   truth, heartbeat, proposals, rejoin), which get mission 1's agent token: the fuzzer reaches
#   the checks behind the tokens, not only the 403.
# - Runs schemathesis against /api/openapi.json, all phases (examples, coverage, fuzzing,
#   stateful), a fixed seed and --max-examples per operation, in four passes because some routes
#   wait or destroy by design:
#     pass 1: every operation but GET .../steps/{k} (long-polls 25 s for a step not ready),
#             GET .../events (an endless SSE stream; not fuzzed), POST .../pause (a proposal into
#             a paused lockstep mission waits deadline + 30 s, then answers 503 as api.md says)
#             and DELETE /api/missions/{id};
#     pass 2: POST .../pause and .../resume;
#     pass 3: GET .../steps/{k}, after every mission that is not finished was deleted, so that it
#             answers at once (200, 404, 410);
#     pass 4: DELETE /api/missions/{id}.
# - Checks `not_a_server_error` (no 5xx), counts the requests and 5xx answers in the VCR cassettes
#   (at least 2000 requests, zero 5xx), stops the server, exits non-zero on any failure.
# One worker: with two, hypothesis's lambda introspection hit CPython 3.11's "AST constructor
# recursion depth mismatch" (a thread-safety bug of the interpreter, not of the server).
# Bounded: about 2.5 min on 2 cores (each pass runs under `timeout`). Seed 6 and 60 examples per
# operation made 4353 requests against the server of 2026-12-12 (the count follows the schema).
#
# Usage: tests/fuzz/schemathesis.sh [MAX_EXAMPLES]     (default 60; env PORT, SEED, OUT)
set -euo pipefail
cd "$(dirname "$0")/../.."

VERSION=4.32.5
VENV=target/schemathesis-venv
MAX_EXAMPLES=${1:-60}
SEED=${SEED:-6}
OUT=${OUT:-target/schemathesis}
TOKEN=fuzz-admin-token-0123456789abcdef
SERVER=target/debug/clarity-server
MIN_REQUESTS=2000

if [ ! -x "$SERVER" ]; then
  echo "schemathesis.sh: $SERVER is missing: run \`cargo build --workspace --bins\` first" >&2
  exit 2
fi
if ! "$VENV/bin/schemathesis" --version 2>/dev/null | grep -q "$VERSION"; then
  echo "installing schemathesis $VERSION into $VENV"
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install --quiet --disable-pip-version-check "schemathesis==$VERSION"
fi
PY="$VENV/bin/python"

PORT=${PORT:-$("$PY" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}
URL="http://127.0.0.1:$PORT"
rm -rf "$OUT"
mkdir -p "$OUT"

"$SERVER" --bind "127.0.0.1:$PORT" --admin-token "$TOKEN" --memory-budget 4194304 \
  --agent-bin /bin/true >"$OUT/server.out" 2>"$OUT/server.err" &
SERVER_PID=$!
stop_server() {
  if kill -0 "$SERVER_PID" 2>/dev/null; then
    kill -TERM "$SERVER_PID" 2>/dev/null || true
    for _ in $(seq 50); do kill -0 "$SERVER_PID" 2>/dev/null || break; sleep 0.1; done
    kill -KILL "$SERVER_PID" 2>/dev/null || true
  fi
  wait "$SERVER_PID" 2>/dev/null || true
}
trap stop_server EXIT

for _ in $(seq 100); do
  curl -fsS "$URL/healthz" >/dev/null 2>&1 && break
  sleep 0.1
done
curl -fsS "$URL/healthz" >/dev/null

# The missions the fuzzer finds at ids 1, 2, 3.
CONFIG="$OUT/schemathesis.toml"
"$PY" - "$URL" "$TOKEN" "$CONFIG" <<'EOF'
import json, sys, threading, urllib.request

url, admin = sys.argv[1], sys.argv[2]

def call(method, path, body=None, token=admin):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url + path, data=data, method=method)
    req.add_header("Authorization", "Bearer " + token)
    req.add_header("Content-Type", "application/json")
    with urllib.request.urlopen(req, timeout=30) as r:
        text = r.read()
        return json.loads(text) if text else None

def spec(name, steps, simulated=True):
    s = {
        "name": name,
        "domain": {"x0_m": 0, "y0_m": 0, "width_m": 2000, "height_m": 1500},
        "geo": {"lat_deg": 40.7, "lon_deg": -74.0},
        "grid": {"dx_m": 250, "dy_m": 250},
        "model": {"temporal": {"kind": "matern12", "sigma": 2.11, "lengthscale_s": 10980},
                  "spatial": {"kind": "matern12", "lengthscale_m": 1610},
                  "noise_std": 0.5, "components": 2},
        "sample_period_s": 5,
        "target": {"default": 0.7, "regions": [{"x0_m": 0, "y0_m": 0, "width_m": 500,
                                                "height_m": 500, "target": 0.9}]},
        "safety": {"no_fly": [{"kind": "circle", "center": [1000, 800], "radius_m": 200}],
                   "separation_m": 50, "base": [200, 150]},
        "source": {"scenario": "thesis", "seed": 1},
        # A short deadline: agents the fuzzer registers (or launches as /bin/true) never propose,
        # and a proposal must not wait longer than the request timeout for them.
        "clock": {"mode": "lockstep", "deadline_s": 2},
        "duration_s": 5 * steps,
    }
    if not simulated:
        del s["source"]
    return s

def drive(mid, tokens, steps):
    for k in range(steps):
        call("GET", f"/api/missions/{mid}/steps/{k}")
        errors = []
        def propose(i, t):
            try:
                call("POST", f"/api/missions/{mid}/agents/{i}/proposals", {"step": k, "plan": None}, t)
            except Exception as e:  # noqa: BLE001
                errors.append(e)
        threads = [threading.Thread(target=propose, args=(i, t)) for i, t in enumerate(tokens)]
        [t.start() for t in threads]
        [t.join() for t in threads]
        if errors:
            raise errors[0]
        for i, t in enumerate(tokens):
            r = {"sequence": k + 1, "time": 5.0 * (k + 1), "position": [300.0 + 400 * i + 50 * k, 400.0],
                 "values": [0.1 * k, -0.2 * i]}
            call("POST", f"/api/missions/{mid}/measurements", {"agent": i, "step": k + 1, "readings": [r]}, t)
    call("GET", f"/api/missions/{mid}/steps/{steps}")  # ready (the last step finishes the mission)

ids = []
m = call("POST", "/api/missions", spec("fuzz-running", 1000))
tokens = [call("POST", f"/api/missions/{m['id']}/agents", {"name": "a0"})["token"]]
agent_token = tokens[0]
drive(m["id"], tokens, 3)
state = call("GET", f"/api/missions/{m['id']}/steps/3")
cells = len(state["clarity"])
call("PUT", f"/api/missions/{m['id']}/truth", {"step": 3, "components": [[0.5] * cells, [-0.5] * cells]}, tokens[0])
ids.append(m["id"])
m = call("POST", "/api/missions", spec("fuzz-finished", 1))
tokens = [call("POST", f"/api/missions/{m['id']}/agents", {})["token"]]
drive(m["id"], tokens, 1)
assert call("GET", f"/api/missions/{m['id']}")["status"] == "finished"
ids.append(m["id"])
m = call("POST", "/api/missions", spec("fuzz-unsimulated", 1000, simulated=False))
call("POST", f"/api/missions/{m['id']}/agents", {})
ids.append(m["id"])
print("prepared missions", ids)
with open(sys.argv[3], "w") as f:
    f.write(f"""# Generated by tests/fuzz/schemathesis.sh for one run.
headers = {{ Authorization = "Bearer {admin}" }}

# No state kept between runs (it would live in .schemathesis/ at the repository's root).
[cache]
enabled = false

[dictionaries.missions]
values = {ids}

[dictionaries.agent0]
values = [0]

[dictionaries.steps]
values = [0, 1, 2, 3]

[parameters]
"path.id" = {{ dictionary = "missions", probability = 0.75 }}
"path.agent" = {{ dictionary = "agent0", probability = 0.75 }}
"path.k" = {{ dictionary = "steps", probability = 0.5 }}

[[operations]]
include-path-regex = '^/api/missions/[{{]id[}}]/(measurements|truth|agents/[{{]agent[}}]/(heartbeat|proposals|rejoin))$'
headers = {{ Authorization = "Bearer {agent_token}" }}
parameters = {{ "body.agent" = {{ dictionary = "agent0", probability = 0.75 }} }}
""")
EOF

run_pass() {
  local name=$1 limit=$2
  shift 2
  echo "=== schemathesis pass $name ==="
  timeout "$limit" "$VENV/bin/schemathesis" --config-file "$CONFIG" run "$URL/api/openapi.json" \
    --checks not_a_server_error \
    --max-examples "$MAX_EXAMPLES" --seed "$SEED" \
    --workers 1 --request-timeout 30 --no-color \
    --suppress-health-check all \
    --generation-database none \
    --report vcr --report-vcr-path "$OUT/pass$name.yaml" \
    "$@"
}

status=0
run_pass 1 600 \
  --exclude-path '/api/missions/{id}/steps/{k}' --exclude-path '/api/missions/{id}/events' \
  --exclude-name 'DELETE /api/missions/{id}' --exclude-name 'POST /api/missions/{id}/pause' \
  || status=$?
run_pass 2 300 --include-name 'POST /api/missions/{id}/pause' \
  --include-name 'POST /api/missions/{id}/resume' || status=$?

# Pass 3 needs missions that never make it wait: delete every mission that is not finished.
"$PY" - "$URL" "$TOKEN" <<'EOF2' || status=1
import json, sys, urllib.request
url, admin = sys.argv[1], sys.argv[2]
def call(method, path):
    req = urllib.request.Request(url + path, method=method)
    req.add_header("Authorization", "Bearer " + admin)
    with urllib.request.urlopen(req, timeout=60) as r:
        text = r.read()
        return json.loads(text) if text else None
missions = call("GET", "/api/missions")
kept = [m["id"] for m in missions if m["status"] == "finished"]
for m in missions:
    if m["status"] != "finished":
        call("DELETE", f"/api/missions/{m['id']}")
print(f"{len(missions)} missions after pass 1; kept the finished ones for pass 3: {kept}")
EOF2

run_pass 3 300 --include-path '/api/missions/{id}/steps/{k}' || status=$?
run_pass 4 300 --include-name 'DELETE /api/missions/{id}' || status=$?

if ! curl -fsS "$URL/healthz" >/dev/null; then
  echo "schemathesis.sh: the server is not healthy after fuzzing" >&2
  status=1
fi

# Requests and 5xx answers, from the cassettes.
"$PY" - "$OUT" "$MIN_REQUESTS" <<'EOF' || status=1
import collections, glob, sys, yaml
out, minimum = sys.argv[1], int(sys.argv[2])
total, fivexx, by_status, first = 0, 0, collections.Counter(), []
for path in sorted(glob.glob(f"{out}/*.yaml")):
    with open(path) as f:
        doc = yaml.safe_load(f) or {}
    for i in doc.get("http_interactions", []):
        total += 1
        code = int((i.get("response") or {}).get("status", {}).get("code", 0) or 0)
        by_status[code] += 1
        if code >= 500:
            fivexx += 1
            if len(first) < 10:
                first.append(f"{i['request']['method']} {i['request']['uri']} -> {code}")
print(f"schemathesis: {total} requests, {fivexx} answered 5xx; by status: {dict(sorted(by_status.items()))}")
for line in first:
    print("  5xx:", line)
if total < minimum:
    print(f"schemathesis: only {total} requests, fewer than the budget of {minimum}", file=sys.stderr)
    sys.exit(1)
if fivexx:
    sys.exit(1)
EOF

stop_server
trap - EXIT
if grep -q "panicked" "$OUT/server.err"; then
  echo "schemathesis.sh: the server panicked:" >&2
  grep -m5 -A3 "panicked" "$OUT/server.err" >&2
  status=1
fi
if [ "$status" != 0 ]; then
  echo "schemathesis.sh: FAILED (see $OUT/)" >&2
else
  echo "schemathesis.sh: OK"
fi
exit "$status"
