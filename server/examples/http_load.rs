//! Loopback figures (server/docs/api.md, "Measured on loopback"): measurement ingest throughput,
//! clarity-map query latency under concurrent readers, and the wall time of lockstep steps with
//! scripted agents, against the real `clarity-server` binary. Bounded in count and time; prints the
//! figures.
//!
//! `cargo build --release -p clarity-server && cargo run --release -p clarity-server --example
//! http_load`: it runs the `clarity-server` of its own profile (target/release/), or the one
//! `CLARITY_SERVER_BIN` names.

// The tests' helpers start the server at `env!("CARGO_BIN_EXE_clarity-server")`, which Cargo sets
// for tests only: here the name is shadowed to find the binary at run time instead.
macro_rules! env {
    ("CARGO_BIN_EXE_clarity-server") => {
        crate::server_bin()
    };
}

#[path = "../tests/http_support/mod.rs"]
mod http_support;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use http_support::{Server, spec};
use serde_json::Value;

/// `$CLARITY_SERVER_BIN`, else `clarity-server` in this example's profile folder.
fn server_bin() -> PathBuf {
    if let Some(p) = std::env::var_os("CLARITY_SERVER_BIN") {
        return PathBuf::from(p);
    }
    let exe = std::env::current_exe().expect("this example's path");
    let bin = exe
        .parent()
        .and_then(|examples| examples.parent())
        .expect("target/<profile>/examples/")
        .join("clarity-server");
    assert!(
        bin.exists(),
        "{} is missing: build it first (cargo build [--release] -p clarity-server) or set CLARITY_SERVER_BIN",
        bin.display()
    );
    bin
}

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    let i = ((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[i]
}

fn main() {
    let server = Server::start(&[]);
    let id = server.mission(&spec(30.0));
    let agents: Vec<_> = (0..10).map(|_| server.agent(id)).collect();

    // Ingest: 10 agents, 10 batches of 100 readings each, inside step 1's window (never assimilated):
    // each agent's and the mission's limit of pending readings (1,000 and 10,000), exactly.
    let started = Instant::now();
    let threads: Vec<_> = agents
        .iter()
        .cloned()
        .map(|a| {
            std::thread::spawn(move || {
                for b in 0..10u64 {
                    let readings: Vec<(u64, f64, [f64; 2], [f64; 2])> = (0..100u64)
                        .map(|i| {
                            let s = b * 100 + i;
                            (
                                s,
                                0.001 * (s + 1) as f64,
                                [10.0 + (s % 900) as f64, 400.0],
                                [0.1, 0.2],
                            )
                        })
                        .collect();
                    let ack = a.measure(None, &readings).ok();
                    assert_eq!(ack["accepted"], 100);
                }
            })
        })
        .collect();
    for t in threads {
        t.join().unwrap();
    }
    let ingest = started.elapsed();
    let readings = 10.0 * 10.0 * 100.0;
    println!(
        "ingest: {readings} readings in 100 batches of 100 over 10 clients: {:.0} readings/s, {:.0} requests/s",
        readings / ingest.as_secs_f64(),
        100.0 / ingest.as_secs_f64()
    );

    // Query latency: 20 readers, 200 clarity maps each (JSON, 80 cells).
    let path = server.url(&format!("/api/missions/{id}/maps/clarity"));
    let readers: Vec<_> = (0..20)
        .map(|_| {
            let client = server.client.clone();
            let path = path.clone();
            std::thread::spawn(move || {
                let mut lat = Vec::with_capacity(200);
                for _ in 0..200 {
                    let t = Instant::now();
                    let r = client.get(&path).send().unwrap();
                    assert_eq!(r.status(), 200);
                    let _ = r.bytes().unwrap();
                    lat.push(t.elapsed());
                }
                lat
            })
        })
        .collect();
    let started = Instant::now();
    let mut lat: Vec<Duration> = readers
        .into_iter()
        .flat_map(|t| t.join().unwrap())
        .collect();
    let wall = started.elapsed();
    lat.sort();
    println!(
        "clarity map queries: {} over 20 clients, {:.0}/s, p50 {:?}, p99 {:?}",
        lat.len(),
        lat.len() as f64 / wall.as_secs_f64(),
        percentile(&lat, 0.5),
        percentile(&lat, 0.99)
    );

    // Lockstep: a fresh mission, 3 agents, 40 steps of propose (hold) + one reading each.
    let id = server.mission(&spec(30.0));
    let agents: Vec<_> = (0..3).map(|_| server.agent(id)).collect();
    let steps = 40u64;
    let started = Instant::now();
    let threads: Vec<_> = agents
        .iter()
        .cloned()
        .map(|a| {
            std::thread::spawn(move || {
                for k in 0..steps {
                    a.step(k);
                    a.propose(k, Value::Null).ok();
                    let t = (k + 1) as f64 * 5.0;
                    let x = 100.0 + 300.0 * a.agent as f64;
                    a.measure(Some(k + 1), &[(k, t, [x, 400.0], [0.0, 0.0])])
                        .ok();
                }
                a.step(steps);
            })
        })
        .collect();
    for t in threads {
        t.join().unwrap();
    }
    let wall = started.elapsed();
    println!(
        "lockstep: {steps} steps with 3 agents in {wall:?}: {:.2} ms per step",
        wall.as_secs_f64() * 1e3 / steps as f64
    );
    let metrics = server.get_raw("/metrics").text().unwrap();
    let line = metrics
        .lines()
        .find(|l| {
            l.starts_with(&format!(
                "clarity_assimilation_seconds_sum{{mission=\"{id}\"}}"
            ))
        })
        .unwrap()
        .to_string();
    println!("{line}");
}
