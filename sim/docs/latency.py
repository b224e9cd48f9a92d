# Clarity-map latency while a fleet steps and 20 SSE clients are subscribed (sim/docs/agents.md).
# Usage: python3 latency.py HOST PORT MISSION QUERIES
import http.client, sys, time, subprocess, json
host, port, mission, n = sys.argv[1], int(sys.argv[2]), sys.argv[3], int(sys.argv[4])
subs = [subprocess.Popen(["curl", "-sN", f"http://{host}:{port}/api/missions/{mission}/events"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for _ in range(20)]
time.sleep(2)
res = {}
for fmt in ["", "?format=f32"]:
    c = http.client.HTTPConnection(host, port)
    lat = []
    steps = set()
    for i in range(n):
        t0 = time.perf_counter()
        c.request("GET", f"/api/missions/{mission}/maps/clarity{fmt}")
        r = c.getresponse(); body = r.read()
        lat.append((time.perf_counter() - t0) * 1e3)
        assert r.status == 200, r.status
        steps.add(r.getheader("x-step") or json.loads(body)["step"])
    lat.sort()
    res[fmt or "json"] = dict(p50=lat[len(lat)//2], p99=lat[int(0.99*len(lat))-1], max=lat[-1], n=n, steps_seen=len(steps), bytes=len(body))
for s in subs: s.terminate()
print(json.dumps(res, indent=1))
