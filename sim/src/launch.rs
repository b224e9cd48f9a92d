//! Starting the real system: a `clarity-server` process, a simulated mission on it and a fleet of
//! `clarity-agent` processes. The one-command demo (`clarity-sim demo`) and the end-to-end tests
//! (tests/) both start missions through here.
//!
//! The server is a child process that reports its address and generated admin token on stdout (see
//! server/docs/api.md); it is ready once it answers `/healthz`. Requests go through
//! [`crate::client::Client`] ([`ServerProcess::admin`]). On Linux it is asked to receive SIGTERM if this process dies
//! (`PR_SET_PDEATHSIG`), and it does the same for the agents it launches, so no process outlives
//! the launcher.
//!
//! The server's stderr (its log, and that of every agent it launches, which inherit it) is read
//! here and written to this stderr one whole line at a time, so that lines of different processes
//! never mix within a line. Until the server reports its address its lines are held: if it exits
//! first, they become the error (`cannot listen on ADDR: ...`) instead of being printed twice.

use crate::client::{Client, ClientError};
use anyhow::{Context, anyhow, bail};
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// A binary of this workspace built next to the running executable: the same folder, or its
/// parent when the executable is a test in `target/<profile>/deps`.
pub fn sibling_binary(name: &str) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the running executable")?;
    let dir = exe
        .parent()
        .ok_or_else(|| anyhow!("{} has no folder", exe.display()))?;
    let candidates = [dir.join(name), dir.join("..").join(name)];
    candidates
        .iter()
        .find(|p| p.is_file())
        .cloned()
        .ok_or_else(|| {
            anyhow!(
                "{name} is not built next to {} (run `cargo build --workspace --bins`, or \
             `cargo build --release --bins` for the release profile)",
                dir.display()
            )
        })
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

/// A running `clarity-server`.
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
    pub fn start(bin: &Path, args: &[String], quiet: bool) -> anyhow::Result<Self> {
        let mut cmd = Command::new(bin);
        cmd.args(args)
            .env_remove("CLARITY_ADMIN_TOKEN")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        die_with_parent(&mut cmd);
        let mut child = cmd
            .spawn()
            .with_context(|| format!("starting {}", bin.display()))?;
        let stdout = child
            .stdout
            .take()
            .ok_or_else(|| anyhow!("no stdout pipe"))?;
        let stderr = child
            .stderr
            .take()
            .ok_or_else(|| anyhow!("no stderr pipe"))?;
        let log = Arc::new(Mutex::new(LogState {
            quiet,
            ..LogState::default()
        }));
        let mut log_thread = Some(forward_lines(stderr, log.clone()));
        let mut lines = BufReader::new(stdout).lines();
        let mut next = |child: &mut Child| -> anyhow::Result<String> {
            if let Some(line) = lines.next() {
                return line.context("reading the server's stdout");
            }
            // Its stdout closed: it exited. Its stderr ends too (no agent was launched yet).
            let status = child.wait().context("waiting for the server")?;
            if let Some(t) = log_thread.take() {
                let _ = t.join();
            }
            let held = std::mem::take(&mut log.lock().unwrap_or_else(|e| e.into_inner()).held);
            bail!(
                "{} exited ({status}) before reporting its address: {}",
                bin.display(),
                why_it_stopped(&held)
            )
        };
        let first = next(&mut child)?;
        let url = first
            .strip_prefix("listening on ")
            .ok_or_else(|| anyhow!("unexpected first line from the server: {first:?}"))?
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
                    .ok_or_else(|| anyhow!("unexpected second line from the server: {second:?}"))?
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

    /// Waits until `/healthz` answers "ok" (at once, normally: the server prints its address once
    /// it listens), or fails if the server exits or `timeout` passes.
    fn wait_healthy(&mut self, timeout: Duration) -> anyhow::Result<()> {
        let client = Client::builder(&self.url)
            .timeout(Duration::from_secs(5))
            .build()?;
        let until = Instant::now() + timeout;
        loop {
            let last = match client.health() {
                Ok(h) if h.status == "ok" => return Ok(()),
                Ok(h) => format!("status {:?}", h.status),
                Err(e) => e.to_string(),
            };
            if let Some(status) = self.child.try_wait()? {
                bail!("the server exited ({status}) before it answered /healthz: {last}");
            }
            if Instant::now() >= until {
                bail!(
                    "the server did not answer /healthz within {:.0} s: {last}",
                    timeout.as_secs_f64()
                );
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
    pub fn stop(&mut self, grace: Duration) -> anyhow::Result<ExitStatus> {
        if let Some(status) = self.child.try_wait()? {
            return Ok(status);
        }
        terminate(self.child.id());
        let until = Instant::now() + grace;
        while Instant::now() < until {
            if let Some(status) = self.child.try_wait()? {
                return Ok(status);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        self.child.kill()?;
        Ok(self.child.wait()?)
    }

    /// SIGKILL, as a crash would.
    pub fn kill(&mut self) -> anyhow::Result<ExitStatus> {
        self.child.kill()?;
        Ok(self.child.wait()?)
    }

    /// Whether it has exited (and how).
    pub fn try_wait(&mut self) -> anyhow::Result<Option<ExitStatus>> {
        Ok(self.child.try_wait()?)
    }

    /// A client of this server holding the admin token.
    pub fn admin(&self) -> Result<Client, ClientError> {
        Ok(self.client()?.with_token(&self.admin_token))
    }

    /// A client of this server without a token (reads from loopback need none).
    pub fn client(&self) -> Result<Client, ClientError> {
        Client::new(&self.url)
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        let _ = self.stop(Duration::from_secs(10));
    }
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
