//! No client can hold the server's connections. Silent connections, request
//! heads sent a byte at a time and bodies that trickle are closed by the header, idle and body
//! timeouts; and with more idle connections held open than the server has file descriptors,
//! `/healthz` keeps answering at once (the connection limit sits below the descriptor limit, and a
//! new connection makes idle ones close).

use clarity_sim::launch::{ServerProcess, sibling_binary};
use clarity_tests::start_server_with;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

fn addr(url: &str) -> anyhow::Result<SocketAddr> {
    Ok(url.trim_start_matches("http://").parse()?)
}

/// Reads until the server closes the connection (EOF or reset) or `until`; when it closed.
fn closed_at(mut s: TcpStream, until: Instant) -> Option<Instant> {
    let _ = s.set_read_timeout(Some(Duration::from_millis(100)));
    let mut buf = [0u8; 4096];
    while Instant::now() < until {
        match s.read(&mut buf) {
            Ok(0) => return Some(Instant::now()),
            Ok(_) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => return Some(Instant::now()),
        }
    }
    None
}

#[test]
fn silent_slow_header_and_slow_body_connections_are_closed_by_their_timeouts() -> anyhow::Result<()>
{
    let server = start_server_with(&[
        "--bind",
        "127.0.0.1:0",
        "--header-timeout",
        "2",
        "--body-timeout",
        "3",
        "--admin-token",
        "connections-admin",
    ])?;
    let at = addr(&server.url)?;
    let opened = Instant::now();
    let until = opened + Duration::from_secs(20);
    let mut threads = Vec::new();
    for kind in 0..3 {
        for _ in 0..10 {
            let mut s = TcpStream::connect(at)?;
            threads.push(std::thread::spawn(move || -> (usize, Option<Duration>) {
                let head: &[u8] = match kind {
                    // Silent.
                    0 => b"",
                    // A head one byte at a time, every 300 ms, never finished.
                    1 => b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa",
                    // A whole head, then a body that trickles.
                    _ => b"POST /api/missions HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer connections-admin\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n",
                };
                match kind {
                    1 => {
                        let _ = s.set_nonblocking(false);
                        for b in head {
                            if s.write_all(&[*b]).is_err() || Instant::now() > until {
                                break;
                            }
                            std::thread::sleep(Duration::from_millis(300));
                        }
                    }
                    2 => {
                        let _ = s.write_all(head);
                        for _ in 0..60 {
                            if s.write_all(b"{{{{").is_err() || Instant::now() > until {
                                break;
                            }
                            std::thread::sleep(Duration::from_millis(300));
                        }
                    }
                    _ => {}
                }
                (kind, closed_at(s, until).map(|t| t - opened))
            }));
        }
    }
    let mut open = Vec::new();
    for t in threads {
        let (kind, closed) = t.join().map_err(|_| anyhow::anyhow!("a client panicked"))?;
        match closed {
            Some(after) if after < Duration::from_secs(8) => {}
            other => open.push((kind, other)),
        }
    }
    assert!(
        open.is_empty(),
        "connections not closed within 8 s (kind: 0 silent, 1 slow head, 2 slow body): {open:?}"
    );
    Ok(())
}

/// `GET /healthz` on a fresh connection; its latency.
fn healthz(at: SocketAddr) -> anyhow::Result<Duration> {
    let t = Instant::now();
    let mut s = TcpStream::connect_timeout(&at, Duration::from_secs(5))?;
    s.set_read_timeout(Some(Duration::from_secs(5)))?;
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")?;
    let mut answer = String::new();
    s.read_to_string(&mut answer)?;
    anyhow::ensure!(answer.starts_with("HTTP/1.1 200"), "answer: {answer:?}");
    Ok(t.elapsed())
}

#[test]
fn healthz_answers_with_more_idle_connections_held_than_the_server_has_descriptors()
-> anyhow::Result<()> {
    // The server under a soft limit of 1024 open files, as on many machines.
    let bin = sibling_binary("clarity-server")?;
    let args: Vec<String> = [
        "-c",
        "ulimit -n 1024 && exec \"$0\" \"$@\"",
        &bin.display().to_string(),
        "--bind",
        "127.0.0.1:0",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let quiet = std::env::var_os("CLARITY_TEST_LOG").is_none();
    let server = ServerProcess::start(std::path::Path::new("/bin/sh"), &args, quiet)?;
    let at = addr(&server.url)?;
    let mut idle = Vec::new();
    for _ in 0..1_100 {
        idle.push(TcpStream::connect_timeout(&at, Duration::from_secs(5))?);
    }
    std::thread::sleep(Duration::from_millis(500));
    let mut latencies = Vec::new();
    for _ in 0..20 {
        latencies.push(healthz(at)?);
        // More idle connections keep arriving.
        for _ in 0..20 {
            idle.push(TcpStream::connect_timeout(&at, Duration::from_secs(5))?);
        }
    }
    latencies.sort();
    println!(
        "/healthz with {} idle connections held: median {:?}, max {:?}",
        idle.len(),
        latencies[latencies.len() / 2],
        latencies[latencies.len() - 1]
    );
    assert!(
        latencies[latencies.len() - 1] < Duration::from_secs(2),
        "{latencies:?}"
    );
    drop(idle);
    Ok(())
}

#[test]
fn a_body_announced_past_the_limit_is_refused_at_once_without_waiting_for_it() -> anyhow::Result<()>
{
    let server = start_server_with(&[
        "--bind",
        "127.0.0.1:0",
        "--admin-token",
        "connections-admin",
    ])?;
    let at = addr(&server.url)?;
    let t = Instant::now();
    let mut s = TcpStream::connect(at)?;
    s.set_read_timeout(Some(Duration::from_secs(10)))?;
    s.write_all(
        b"POST /api/missions HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer connections-admin\r\n\
          Content-Type: application/json\r\nContent-Length: 99999999999\r\n\r\n{",
    )?;
    let mut answer = vec![0u8; 4096];
    let n = s.read(&mut answer)?;
    let answer = String::from_utf8_lossy(&answer[..n]);
    assert!(answer.starts_with("HTTP/1.1 413"), "{answer:?}");
    assert!(answer.contains("99999999999"), "{answer:?}");
    assert!(t.elapsed() < Duration::from_secs(2), "{:?}", t.elapsed());
    Ok(())
}
