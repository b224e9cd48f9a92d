//! The soak benchmark (not a timed test): 10 `clarity-agent` processes stepping a lockstep
//! mission as fast as the server lets them, while 250 silent connections and 250 sending
//! a request head a byte at a time keep coming back (each reopens as soon as the server closes it),
//! for `CLARITY_SOAK_SECONDS` (default 600). It samples the server's RSS every second and
//! `GET /healthz` on a fresh connection every 100 ms, and at the end checks that no reading was
//! lost: every agent's readings are one per step it flew and none was refused.
//!
//! ```sh
//! cargo build --release --bins && cargo run --release -p clarity-tests --example soak
//! ```
//! (the binaries are found next to the example: build the same profile).

use clarity_server::api::{AgentCredentials, AgentView, ClockSpec, MissionView};
use clarity_tests::{small_scenario, spawn_agent, start_server};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::process::Child;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

const AGENTS: u32 = 10;
const SILENT: usize = 250;
const SLOW: usize = 250;

struct Fleet(Vec<Child>);

impl Drop for Fleet {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
}

fn healthz(at: SocketAddr) -> Option<Duration> {
    let t = Instant::now();
    let mut s = TcpStream::connect_timeout(&at, Duration::from_secs(5)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
        .ok()?;
    let mut answer = String::new();
    s.read_to_string(&mut answer).ok()?;
    answer.starts_with("HTTP/1.1 200").then(|| t.elapsed())
}

/// One nuisance connection, reopened whenever the server closes it: silent, or a head a byte
/// every 500 ms. Returns how many times the server closed it.
fn nuisance(at: SocketAddr, slow: bool, stop: Arc<AtomicBool>, closed: Arc<AtomicU64>) {
    let head = b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa";
    while !stop.load(Ordering::Relaxed) {
        let Ok(mut s) = TcpStream::connect_timeout(&at, Duration::from_secs(5)) else {
            std::thread::sleep(Duration::from_millis(200));
            continue;
        };
        let _ = s.set_read_timeout(Some(Duration::from_millis(500)));
        let mut i = 0;
        let mut buf = [0u8; 512];
        loop {
            if stop.load(Ordering::Relaxed) {
                return;
            }
            if slow {
                if s.write_all(&head[i % head.len()..i % head.len() + 1])
                    .is_err()
                {
                    break;
                }
                i += 1;
            }
            match s.read(&mut buf) {
                Ok(0) => break,
                Ok(_) => {}
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) => {}
                Err(_) => break,
            }
        }
        closed.fetch_add(1, Ordering::Relaxed);
    }
}

fn percentile(sorted: &[Duration], q: f64) -> Duration {
    if sorted.is_empty() {
        return Duration::ZERO;
    }
    sorted[((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1]
}

fn main() -> anyhow::Result<()> {
    let seconds: f64 = std::env::var("CLARITY_SOAK_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(600.0);
    let server = start_server()?;
    let at: SocketAddr = server.url.trim_start_matches("http://").parse()?;
    let admin = server.admin()?;
    let scenario = small_scenario(1e6, false)?;
    let mission = admin.create_mission(
        &scenario,
        11,
        50.0,
        ClockSpec::Lockstep { deadline_s: 300.0 },
    )?;
    let id = mission.id;
    let mut fleet = Fleet(Vec::new());
    for _ in 0..AGENTS {
        let c: AgentCredentials = admin.post(
            &format!("/api/missions/{id}/agents"),
            &serde_json::json!({}),
        )?;
        fleet.0.push(spawn_agent(
            &server.url,
            id,
            c.agent,
            &c.token,
            &["--fleet-size", &AGENTS.to_string()],
        )?);
    }
    let stop = Arc::new(AtomicBool::new(false));
    let closed = Arc::new(AtomicU64::new(0));
    let nuisances: Vec<_> = (0..SILENT + SLOW)
        .map(|i| {
            let (stop, closed) = (stop.clone(), closed.clone());
            std::thread::spawn(move || nuisance(at, i >= SILENT, stop, closed))
        })
        .collect();

    let started = Instant::now();
    let mut rss = Vec::new();
    let mut latencies = Vec::new();
    let mut unanswered = 0u64;
    let mut next_rss = Instant::now();
    while started.elapsed().as_secs_f64() < seconds {
        match healthz(at) {
            Some(d) => latencies.push(d),
            None => unanswered += 1,
        }
        if Instant::now() >= next_rss {
            if let Some(k) = rss_kib(server.pid()) {
                rss.push(k);
            }
            next_rss += Duration::from_secs(1);
        }
        for (i, c) in fleet.0.iter_mut().enumerate() {
            anyhow::ensure!(c.try_wait()?.is_none(), "agent {i} exited during the soak");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    stop.store(true, Ordering::Relaxed);
    for n in nuisances {
        let _ = n.join();
    }
    let view: MissionView =
        admin.post(&format!("/api/missions/{id}/pause"), &serde_json::json!({}))?;
    std::thread::sleep(Duration::from_secs(2));
    let agents: Vec<AgentView> = admin.get(&format!("/api/missions/{id}/agents"))?;
    let view_after: MissionView = admin.get(&format!("/api/missions/{id}"))?;
    latencies.sort();
    let steps = view_after.step.max(view.step);
    let lost: Vec<String> = agents
        .iter()
        .filter(|a| a.readings + 1 < steps || a.readings_refused > 0)
        .map(|a| {
            format!(
                "agent {}: {} readings over {steps} steps, {} refused",
                a.agent, a.readings, a.readings_refused
            )
        })
        .collect();
    let first = rss.first().copied().unwrap_or(0);
    let max = rss.iter().copied().max().unwrap_or(0);
    let last = rss.last().copied().unwrap_or(0);
    println!(
        "soak {:.0} s: {steps} lockstep steps of {AGENTS} agents ({:.1} steps/s), {} readings; \
         {} nuisance connections ({SILENT} silent, {SLOW} slow heads) closed and reopened {} times",
        started.elapsed().as_secs_f64(),
        steps as f64 / started.elapsed().as_secs_f64(),
        agents.iter().map(|a| a.readings).sum::<u64>(),
        SILENT + SLOW,
        closed.load(Ordering::Relaxed)
    );
    println!(
        "/healthz: {} answered, {unanswered} not; p50 {:?}, p99 {:?}, max {:?}",
        latencies.len(),
        percentile(&latencies, 0.5),
        percentile(&latencies, 0.99),
        latencies.last().copied().unwrap_or_default()
    );
    println!(
        "server RSS: {:.1} MiB at start, {:.1} MiB max, {:.1} MiB at the end",
        first as f64 / 1024.0,
        max as f64 / 1024.0,
        last as f64 / 1024.0
    );
    let every_30s: Vec<String> = rss
        .iter()
        .step_by(30)
        .map(|k| format!("{:.0}", *k as f64 / 1024.0))
        .collect();
    println!("server RSS every 30 s (MiB): {}", every_30s.join(" "));
    println!(
        "remembered for idempotency: {} readings whole, {} intervals of older sequences",
        view_after.remembered_readings, view_after.remembered_intervals
    );
    if lost.is_empty() {
        println!("readings lost: none");
    } else {
        println!("readings lost or refused: {lost:?}");
    }
    Ok(())
}
