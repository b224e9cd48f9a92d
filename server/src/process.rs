//! Starting a `clarity-server` process: the workspace's one launcher of a server, shared by the
//! server's own HTTP tests (server/tests/http_support), the sim's demo and the end-to-end tests
//! (through `clarity_sim::launch`, which adds its typed API client).
//!
//! The server is a child process that reports its address and generated admin token on stdout (see
//! server/docs/api.md); it prints its address only once it listens, and it is ready once it also
//! answers `/healthz` (checked here with one plain `GET` over a [`TcpStream`]: this crate has no
//! HTTP client). On Linux it is asked to receive SIGTERM if this process dies
//! (`PR_SET_PDEATHSIG`), and it does the same for the agents it launches, so no process outlives
//! the launcher. Dropped, it is stopped: SIGTERM (it stops its fleet and removes a temporary
//! database), then SIGKILL after 10 s.
//!
//! The server's stderr (its log, and that of every agent it launches, which inherit it) is read
//! here and written to this stderr one whole line at a time, so that lines of different processes
//! never mix within a line. Until the server reports its address its lines are held: if it exits
//! first, they become the error (`cannot listen on ADDR: ...`) instead of being printed twice.

use std::io::{self, BufRead, BufReader, Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Why a server process did not start, or could not be waited for or stopped.
#[derive(Debug, thiserror::Error)]
pub enum ProcessError {
    /// The binary did not start (not found, not executable).
    #[error("starting {}: {source}", bin.display())]
    Spawn { bin: PathBuf, source: io::Error },
    /// A standard stream asked for as a pipe came without one.
    #[error("no {which} pipe")]
    MissingPipe { which: &'static str },
    /// Reading the server's stdout failed.
    #[error("reading the server's stdout: {source}")]
    Stdout { source: io::Error },
    /// It exited before it reported its address; `why` is its own `error: ...` line, else its
    /// last lines on stderr.
    #[error("{} exited ({status}) before reporting its address: {why}", bin.display())]
    ExitedBeforeAddress {
        bin: PathBuf,
        status: ExitStatus,
        why: String,
    },
    /// Its first (`listening on ADDR`) or second (`admin token: T`) line was something else.
    #[error("unexpected {which} line from the server: {line:?}")]
    UnexpectedLine { which: &'static str, line: String },
    /// It exited after it reported its address but before `/healthz` answered.
    #[error("the server exited ({status}) before it answered /healthz: {last}")]
    ExitedBeforeHealthy { status: ExitStatus, last: String },
    /// `/healthz` did not answer 200 in time; `last` is what the last attempt got.
    #[error("the server did not answer /healthz within {:.0} s: {last}", timeout.as_secs_f64())]
    NotHealthy { timeout: Duration, last: String },
    /// Waiting for the process, or killing it, failed.
    #[error("{action} the server: {source}")]
    Wait {
        action: &'static str,
        source: io::Error,
    },
}

/// Where the lines of a server's stderr go: held until it reports its address, then written to
/// this stderr (or dropped, quiet).
#[derive(Default)]
struct LogState {
    live: bool,
    quiet: bool,
    held: Vec<String>,
}

/// One line, written with one `write` call (a pipe or terminal then never splits it).
fn write_line(line: &str) {
    let mut buf = String::with_capacity(line.len() + 1);
    buf.push_str(line);
    buf.push('\n');
    let _ = std::io::stderr().lock().write_all(buf.as_bytes());
}

/// Reads `from` line by line into `state` until every writer has closed it.
fn forward_lines(from: impl Read + Send + 'static, state: Arc<Mutex<LogState>>) -> JoinHandle<()> {
    std::thread::spawn(move || {
        let mut reader = BufReader::new(from);
        let mut raw = Vec::new();
        loop {
            raw.clear();
            match reader.read_until(b'\n', &mut raw) {
                Ok(0) | Err(_) => return,
                Ok(_) => {}
            }
            let line = String::from_utf8_lossy(&raw);
            let line = line.trim_end_matches(['\n', '\r']);
            let mut s = state.lock().unwrap_or_else(|e| e.into_inner());
            if !s.live {
                s.held.push(line.to_string());
            } else if !s.quiet {
                drop(s);
                write_line(line);
            }
        }
    })
}

/// What a server that exited before reporting its address said: its `error: ...` line (the
/// reason it stopped), else its last lines.
fn why_it_stopped(held: &[String]) -> String {
    if let Some(e) = held.iter().rev().find_map(|l| l.strip_prefix("error: ")) {
        return e.to_string();
    }
    let tail: Vec<&str> = held
        .iter()
        .rev()
        .filter(|l| !l.trim().is_empty())
        .take(3)
        .map(String::as_str)
        .collect();
    if tail.is_empty() {
        "it printed nothing".to_string()
    } else {
        tail.into_iter().rev().collect::<Vec<_>>().join("; ")
    }
}

/// A running `clarity-server`, stopped on drop.
pub struct ServerProcess {
    child: Child,
    /// `http://ADDR` as the server reported it.
    pub url: String,
    pub admin_token: String,
    /// What it wrote on stderr before it reported its address (the database, restored missions,
    /// the dashboard it serves).
    pub startup_log: Vec<String>,
}

impl ServerProcess {
    /// Starts `bin` with `args` (`--bind` among them; port 0 for an ephemeral one) and waits until it
    /// reports its address (a restored database is replayed before that) and answers `/healthz`. Its log (stderr) then
    /// goes to this stderr line by line, or nowhere when `quiet`. If it exits before, the error
    /// says why in its own words (an address in use, a database it cannot open).
    pub fn start(bin: &Path, args: &[String], quiet: bool) -> Result<Self, ProcessError> {
        let mut cmd = Command::new(bin);
        cmd.args(args)
            .env_remove("CLARITY_ADMIN_TOKEN")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        die_with_parent(&mut cmd);
        let mut child = cmd.spawn().map_err(|source| ProcessError::Spawn {
            bin: bin.to_path_buf(),
            source,
        })?;
        let stdout = child
            .stdout
            .take()
            .ok_or(ProcessError::MissingPipe { which: "stdout" })?;
        let stderr = child
            .stderr
            .take()
            .ok_or(ProcessError::MissingPipe { which: "stderr" })?;
        let log = Arc::new(Mutex::new(LogState {
            quiet,
            ..LogState::default()
        }));
        let mut log_thread = Some(forward_lines(stderr, log.clone()));
        let mut lines = BufReader::new(stdout).lines();
        let mut next = |child: &mut Child| -> Result<String, ProcessError> {
            if let Some(line) = lines.next() {
                return line.map_err(|source| ProcessError::Stdout { source });
            }
            // Its stdout closed: it exited. Its stderr ends too (no agent was launched yet).
            let status = child.wait().map_err(|source| ProcessError::Wait {
                action: "waiting for",
                source,
            })?;
            if let Some(t) = log_thread.take() {
                let _ = t.join();
            }
            let held = std::mem::take(&mut log.lock().unwrap_or_else(|e| e.into_inner()).held);
            Err(ProcessError::ExitedBeforeAddress {
                bin: bin.to_path_buf(),
                status,
                why: why_it_stopped(&held),
            })
        };
        let first = next(&mut child)?;
        let url = first
            .strip_prefix("listening on ")
            .ok_or_else(|| ProcessError::UnexpectedLine {
                which: "first",
                line: first.clone(),
            })?
            .trim()
            .to_string();
        // A token given with --admin-token is not printed; a generated one is, on the next line.
        let given = args
            .iter()
            .position(|a| a == "--admin-token")
            .and_then(|i| args.get(i + 1));
        let admin_token = match given {
            Some(t) => t.clone(),
            None => {
                let second = next(&mut child)?;
                second
                    .strip_prefix("admin token: ")
                    .ok_or_else(|| ProcessError::UnexpectedLine {
                        which: "second",
                        line: second.clone(),
                    })?
                    .trim()
                    .to_string()
            }
        };
        // Keep draining stdout so the server never blocks on a full pipe.
        std::thread::spawn(move || for _ in lines {});
        // From now on its log is written as it comes, after what it said while starting.
        let startup_log = {
            // Under the lock: a line the server writes meanwhile comes after these.
            let mut s = log.lock().unwrap_or_else(|e| e.into_inner());
            let held = std::mem::take(&mut s.held);
            if !quiet {
                for line in &held {
                    write_line(line);
                }
            }
            s.live = true;
            held
        };
        let mut server = Self {
            child,
            url,
            admin_token,
            startup_log,
        };
        server.wait_healthy(Duration::from_secs(30))?;
        Ok(server)
    }

    /// Waits until `/healthz` answers 200 (at once, normally: the server prints its address once
    /// it listens, and `/healthz` always answers `{"status":"ok"}` with 200), or fails if the
    /// server exits or `timeout` passes.
    fn wait_healthy(&mut self, timeout: Duration) -> Result<(), ProcessError> {
        let addr = self
            .url
            .strip_prefix("http://")
            .unwrap_or(&self.url)
            .to_string();
        let until = Instant::now() + timeout;
        loop {
            let last = match healthz(&addr) {
                Ok(line) if line.split_whitespace().nth(1) == Some("200") => return Ok(()),
                Ok(line) => format!("answered {line:?}"),
                Err(e) => e.to_string(),
            };
            if let Some(status) = self.try_wait()? {
                return Err(ProcessError::ExitedBeforeHealthy { status, last });
            }
            if Instant::now() >= until {
                return Err(ProcessError::NotHealthy { timeout, last });
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// The server's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Asks the server to stop (SIGTERM: it stops its fleet first) and waits up to `grace`, then
    /// kills it.
    pub fn stop(&mut self, grace: Duration) -> Result<ExitStatus, ProcessError> {
        if let Some(status) = self.try_wait()? {
            return Ok(status);
        }
        terminate(self.child.id());
        let until = Instant::now() + grace;
        while Instant::now() < until {
            if let Some(status) = self.try_wait()? {
                return Ok(status);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        self.kill()
    }

    /// SIGKILL, as a crash would.
    pub fn kill(&mut self) -> Result<ExitStatus, ProcessError> {
        self.child.kill().map_err(|source| ProcessError::Wait {
            action: "killing",
            source,
        })?;
        self.child.wait().map_err(|source| ProcessError::Wait {
            action: "waiting for",
            source,
        })
    }

    /// Whether it has exited (and how).
    pub fn try_wait(&mut self) -> Result<Option<ExitStatus>, ProcessError> {
        self.child.try_wait().map_err(|source| ProcessError::Wait {
            action: "waiting for",
            source,
        })
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        let _ = self.stop(Duration::from_secs(10));
    }
}

/// `GET /healthz` on a fresh connection to `addr` (`HOST:PORT`): the status line of the answer
/// (`HTTP/1.1 200 OK`).
fn healthz(addr: &str) -> io::Result<String> {
    let to = addr
        .to_socket_addrs()?
        .next()
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, format!("no address {addr}")))?;
    let mut stream = TcpStream::connect_timeout(&to, Duration::from_secs(5))?;
    stream.set_read_timeout(Some(Duration::from_secs(5)))?;
    stream.set_write_timeout(Some(Duration::from_secs(5)))?;
    stream.write_all(
        format!("GET /healthz HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").as_bytes(),
    )?;
    let mut line = String::new();
    BufReader::new(stream).read_line(&mut line)?;
    Ok(line.trim_end().to_string())
}

#[cfg(target_os = "linux")]
fn die_with_parent(cmd: &mut Command) {
    use std::os::unix::process::CommandExt;
    let parent = std::process::id() as libc::pid_t;
    // SAFETY: only async-signal-safe calls (prctl(2), getppid(2), _exit(2)) between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            if libc::getppid() != parent {
                libc::_exit(1);
            }
            Ok(())
        });
    }
}

#[cfg(not(target_os = "linux"))]
fn die_with_parent(_cmd: &mut Command) {}

#[cfg(unix)]
fn terminate(pid: u32) {
    // SAFETY: kill(2) on our own child's pid.
    unsafe {
        libc::kill(pid as libc::pid_t, libc::SIGTERM);
    }
}

#[cfg(not(unix))]
fn terminate(_pid: u32) {}
