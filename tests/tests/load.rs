//! The bounded loopback load test: 10 real `clarity-agent` processes stepping a lockstep
//! mission while 50 reader threads hammer the clarity queries (`/maps/clarity`, `?format=f32`,
//! `/point`, `/stats`) for 60 s (`CLARITY_LOAD_SECONDS` changes it). Every answer must be a 2xx and
//! no measurement may be lost: when the mission is paused at the end, each agent's `readings`
//! count equals the steps its process says it flew (its last heartbeat), the arbiter's decisions on
//! its proposals, and the steps the barrier closed; every kept step assimilated one reading per
//! agent, and the server's measurement counter is the sum. It prints the throughput (readings/s,
//! steps/s, queries/s) and the query latency (p50, p99, max).

use clarity_server::api::{AgentStatus, AgentView, ClockSpec, MissionStatus, MissionView, Phase};
use clarity_sim::client::{Client, MapKind, Method};
use clarity_tests::{register_agent, small_scenario, spawn_agent, start_server};
use std::process::Child;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

const AGENTS: u32 = 10;
const READERS: usize = 50;
/// Long enough that the mission never finishes during the run (2 × 10⁴ steps of 5 s).
const DURATION_S: f64 = 100_000.0;

/// What one reader thread saw.
#[derive(Default)]
struct ReaderLog {
    /// Latency of each answered query (µs), by kind.
    latencies: [Vec<u32>; 4],
    errors: Vec<String>,
}

const KINDS: [&str; 4] = ["clarity JSON", "clarity f32", "point", "stats"];

fn percentile(sorted: &[u32], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[i] as f64 / 1000.0
}

fn reader(url: String, id: u64, me: usize, cells: usize, stop: Arc<AtomicBool>) -> ReaderLog {
    let mut log = ReaderLog::default();
    let http = match Client::builder(&url)
        .timeout(Duration::from_secs(30))
        .build()
    {
        Ok(c) => c,
        Err(e) => {
            log.errors.push(format!("client: {e}"));
            return log;
        }
    };
    let m = format!("/api/missions/{id}");
    let mut i = me;
    while !stop.load(Ordering::Relaxed) {
        let kind = i % 4;
        // Points and rectangles wander over the 4 × 3 km domain.
        let (x, y) = (
            (i * 137 % 3_990) as f64 + 5.0,
            (i * 89 % 2_990) as f64 + 5.0,
        );
        let path = match kind {
            0 => format!("{m}/maps/clarity"),
            1 => format!("{m}/maps/clarity?format=f32"),
            2 => format!("{m}/point?x={x}&y={y}"),
            _ => format!(
                "{m}/stats?x0={}&y0={}&x1={}&y1={}",
                x * 0.5,
                y * 0.5,
                x * 0.5 + 2_000.0,
                y * 0.5 + 1_500.0
            ),
        };
        let t = Instant::now();
        let answer = http
            .raw(Method::GET, &path, None, None)
            .map(|r| (r.status, r.body));
        let elapsed = t.elapsed();
        match answer {
            Ok((status, body)) if status.is_success() => {
                let ok = match kind {
                    1 => body.len() == cells * 4,
                    _ => body.first() == Some(&b'{'),
                };
                if ok {
                    log.latencies[kind].push(elapsed.as_micros().min(u32::MAX as u128) as u32);
                } else if log.errors.len() < 20 {
                    log.errors.push(format!(
                        "{path}: {status} with a malformed body ({} bytes)",
                        body.len()
                    ));
                }
            }
            Ok((status, body)) => {
                if log.errors.len() < 20 {
                    log.errors.push(format!(
                        "{path}: {status}: {}",
                        String::from_utf8_lossy(&body[..body.len().min(300)])
                    ));
                }
            }
            Err(e) => {
                if log.errors.len() < 20 {
                    log.errors.push(format!("{path}: {e}"));
                }
            }
        }
        i += 1;
    }
    log
}

fn metric(text: &str, name: &str, mission: u64) -> Option<f64> {
    let prefix = format!("{name}{{mission=\"{mission}\"}} ");
    text.lines()
        .find_map(|l| l.strip_prefix(&prefix))
        .and_then(|v| v.trim().parse().ok())
}

struct Fleet(Vec<Child>);

impl Drop for Fleet {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

#[test]
fn ten_agents_in_lockstep_and_fifty_readers_lose_nothing() -> anyhow::Result<()> {
    let seconds: f64 = std::env::var("CLARITY_LOAD_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(60.0);
    let server = start_server()?;
    let admin = server.admin()?;
    let scenario = small_scenario(DURATION_S, false)?;
    let dt = scenario.sample_period;
    // A deadline far beyond any step's wall time here: an agent marked lost would be a failure.
    let clock = ClockSpec::Lockstep { deadline_s: 300.0 };
    let mission = admin.create_mission(&scenario, 11, 50.0, clock)?;
    let id = mission.id;
    let mut creds = Vec::new();
    for _ in 0..AGENTS {
        creds.push(register_agent(&admin, id)?);
    }
    let mut fleet = Fleet(Vec::new());
    for c in &creds {
        fleet.0.push(spawn_agent(
            &server.url,
            id,
            c.agent,
            &c.token,
            &["--fleet-size", &AGENTS.to_string()],
        )?);
    }
    let view = |admin: &Client| -> anyhow::Result<MissionView> { Ok(admin.mission(id)?) };
    let agents = |admin: &Client| -> anyhow::Result<Vec<AgentView>> { Ok(admin.agents(id)?) };
    let readings = |a: &[AgentView]| a.iter().map(|v| v.readings).sum::<u64>();

    // Every process has built its world and the fleet is stepping.
    let until = Instant::now() + Duration::from_secs(60);
    while view(&admin)?.step < 2 {
        for (i, c) in fleet.0.iter_mut().enumerate() {
            anyhow::ensure!(c.try_wait()?.is_none(), "agent {i} exited before stepping");
        }
        anyhow::ensure!(Instant::now() < until, "the fleet did not start stepping");
        std::thread::sleep(Duration::from_millis(50));
    }
    let cells = admin.map(id, MapKind::Clarity, None)?.values.len();

    // The load: 50 readers for `seconds`, the fleet stepping all along.
    let start_view = view(&admin)?;
    let start_readings = readings(&agents(&admin)?);
    let stop = Arc::new(AtomicBool::new(false));
    let started = Instant::now();
    let handles: Vec<_> = (0..READERS)
        .map(|r| {
            let (url, stop) = (server.url.clone(), stop.clone());
            std::thread::spawn(move || reader(url, id, r, cells, stop))
        })
        .collect();
    let mut problems = Vec::new();
    while started.elapsed().as_secs_f64() < seconds {
        std::thread::sleep(Duration::from_millis(500));
        for (i, c) in fleet.0.iter_mut().enumerate() {
            if let Some(status) = c.try_wait()? {
                problems.push(format!(
                    "agent process {i} exited during the load: {status}"
                ));
            }
        }
        if !problems.is_empty() {
            break;
        }
    }
    stop.store(true, Ordering::Relaxed);
    let logs: Vec<ReaderLog> = handles
        .into_iter()
        .map(|h| h.join().expect("a reader thread panicked"))
        .collect();
    let load_s = started.elapsed().as_secs_f64();

    // Freeze the mission and let every agent finish what it was doing: then the counts are final.
    admin.pause(id)?;
    let paused_at = Instant::now();
    let mut last: Option<Vec<(u64, f64)>> = None;
    let mut stable_since = Instant::now();
    let final_agents = loop {
        let a = agents(&admin)?;
        let now: Vec<(u64, f64)> = a
            .iter()
            .map(|v| (v.readings, v.telemetry.as_ref().map_or(-1.0, |t| t.time_s)))
            .collect();
        let consistent = now
            .iter()
            .all(|(r, t)| (*t / dt).round() as i64 == *r as i64);
        if last.as_ref() != Some(&now) {
            stable_since = Instant::now();
            last = Some(now);
        } else if consistent && stable_since.elapsed() > Duration::from_millis(1_500) {
            break a;
        }
        anyhow::ensure!(
            paused_at.elapsed() < Duration::from_secs(20),
            "the paused mission's agents did not settle: {last:?}"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    let end = view(&admin)?;
    let metrics = server.client()?.metrics()?;
    let history = admin.history(id)?;
    let mut kept = Vec::new();
    for k in end.step.saturating_sub(15).max(1)..=end.step {
        let s = admin
            .step(id, k)?
            .ok_or_else(|| anyhow::anyhow!("step {k} was not ready within the long poll"))?;
        kept.push((k, s.visits.len()));
    }
    for (i, c) in fleet.0.iter_mut().enumerate() {
        if let Some(status) = c.try_wait()? {
            problems.push(format!("agent process {i} exited: {status}"));
        }
    }
    drop(fleet);

    // --- figures -----------------------------------------------------------------------------
    let mut all: Vec<u32> = Vec::new();
    let mut errors: Vec<String> = Vec::new();
    let mut per_kind: [Vec<u32>; 4] = Default::default();
    for l in &logs {
        for (k, v) in l.latencies.iter().enumerate() {
            per_kind[k].extend_from_slice(v);
            all.extend_from_slice(v);
        }
        errors.extend(l.errors.iter().cloned());
    }
    all.sort_unstable();
    let queries = all.len();
    let total_readings = readings(&final_agents);
    let window_readings = total_readings.saturating_sub(start_readings);
    let steps = end.step.saturating_sub(start_view.step);
    println!(
        "load: {AGENTS} agent processes in lockstep and {READERS} readers for {load_s:.1} s on loopback"
    );
    println!(
        "  fleet: {steps} steps ({:.1} steps/s), {window_readings} readings ({:.1} readings/s); \
         mission at step {} ({} readings in all)",
        steps as f64 / load_s,
        window_readings as f64 / load_s,
        end.step,
        total_readings
    );
    println!(
        "  queries: {queries} answered ({:.0} queries/s), {} errors; latency p50 {:.2} ms, \
         p99 {:.2} ms, max {:.2} ms",
        queries as f64 / load_s,
        errors.len(),
        percentile(&all, 0.50),
        percentile(&all, 0.99),
        percentile(&all, 1.0)
    );
    for (k, v) in per_kind.iter_mut().enumerate() {
        v.sort_unstable();
        println!(
            "    {:<12} {:>7} queries, p50 {:>7.2} ms, p99 {:>7.2} ms",
            KINDS[k],
            v.len(),
            percentile(v, 0.50),
            percentile(v, 0.99)
        );
    }

    // --- checks ------------------------------------------------------------------------------
    assert!(problems.is_empty(), "{}", problems.join("\n"));
    assert!(
        errors.is_empty(),
        "{} reader errors, the first: {:#?}",
        errors.len(),
        &errors[..errors.len().min(10)]
    );
    assert!(queries > 0, "no query was answered");
    assert_eq!(end.status, MissionStatus::Paused, "{:?}", end.error);
    assert!(steps >= 5, "the fleet made only {steps} steps under load");
    let s = end.step;
    for a in &final_agents {
        let i = a.agent;
        assert_eq!(a.status, AgentStatus::Active, "agent {i} is {:?}", a.status);
        let t = a
            .telemetry
            .as_ref()
            .unwrap_or_else(|| panic!("agent {i} sent no heartbeat"));
        // The process's own account: it heartbeats t_{k+1} after reporting step k+1, and counts
        // every step it settled but the one it joined at.
        let flown = (t.time_s / dt).round() as u64;
        assert_eq!(
            a.readings, flown,
            "agent {i}: readings vs the steps its process flew"
        );
        assert_eq!(
            a.readings,
            t.commits + t.holds + 1,
            "agent {i}: readings vs its process's commits + holds + the joining step"
        );
        // The server's account: one arbitrated proposal and one reading per step.
        assert_eq!(
            a.readings,
            a.commits + a.refusals + a.holds,
            "agent {i}: readings vs the decisions on its proposals"
        );
        // The barrier closed step s only with every agent's report of it.
        let expected: &[u64] = match end.phase {
            Phase::Proposing => &[s],
            _ => &[s, s + 1],
        };
        assert!(
            expected.contains(&a.readings),
            "agent {i}: {} readings at step {s} ({:?})",
            a.readings,
            end.phase
        );
        assert_eq!(
            a.trail.len() as u64,
            a.readings.min(200),
            "agent {i}'s trail"
        );
    }
    let pending = metric(&metrics, "clarity_pending_measurements", id).unwrap_or(f64::NAN);
    let counted = metric(&metrics, "clarity_measurements_total", id).unwrap_or(f64::NAN);
    assert_eq!(counted, total_readings as f64, "clarity_measurements_total");
    assert_eq!(
        total_readings,
        u64::from(AGENTS) * s + pending as u64,
        "assimilated (one per agent per step) + pending"
    );
    for (k, visits) in &kept {
        assert_eq!(
            *visits, AGENTS as usize,
            "step {k} assimilated {visits} readings"
        );
    }
    assert_eq!(history.len() as u64, s + 1, "one history point per step");
    Ok(())
}
