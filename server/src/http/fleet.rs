//! Agent processes launched by the server (`POST /api/missions/{id}/fleet`), each supervised by a
//! task that records its exit and stops it cleanly on request: SIGTERM, then SIGKILL after
//! [`GRACE`].
//!
//! No orphans: every child is stopped when its mission is deleted and when the server shuts down;
//! `kill_on_drop` covers a supervisor that is dropped, and on Linux each child also asks the kernel
//! for SIGTERM when the server dies (`PR_SET_PDEATHSIG`). The kernel sends that signal when the
//! *thread* that forked the child exits, so children are forked by one spawner thread that lives as
//! long as the server: a runtime thread will not do, since one that ran `block_in_place` (the
//! journal flush) ends up in the blocking pool and exits after 10 idle seconds, taking its children
//! with it.

use std::net::SocketAddr;
use std::path::Path;
use std::process::Stdio;
use std::sync::mpsc;
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

use tokio::process::{Child, Command};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

use crate::api::{ControllerKind, FleetProcess, ProcessState};

/// Time between SIGTERM and SIGKILL.
pub const GRACE: Duration = Duration::from_secs(5);

/// The niceness of launched agent processes (Linux): below the server's priority.
#[cfg(target_os = "linux")]
const AGENT_NICENESS: libc::c_int = 5;

#[derive(Debug, Clone, Copy)]
struct Exit {
    state: ProcessState,
    code: Option<i32>,
}

struct Proc {
    agent: u32,
    pid: Option<u32>,
    exit: Arc<Mutex<Exit>>,
    stop: Option<oneshot::Sender<()>>,
    task: Option<JoinHandle<()>>,
}

/// A mission's launched processes.
#[derive(Default)]
pub struct Fleet {
    procs: Mutex<Vec<Proc>>,
}

/// What one launched agent is told.
#[derive(Debug, Clone)]
pub struct Launch {
    pub server: SocketAddr,
    pub mission: u64,
    pub agent: u32,
    pub token: String,
    pub controller: ControllerKind,
    pub start: Option<[f64; 2]>,
    /// Agents in the mission once the whole fleet is registered (controllers split work by it).
    pub fleet_size: usize,
}

impl Launch {
    /// The command line (without the binary).
    pub fn args(&self) -> Vec<String> {
        let mut args = vec![
            "--server".into(),
            format!("http://{}", self.server),
            "--mission".into(),
            self.mission.to_string(),
            "--agent".into(),
            self.agent.to_string(),
            "--controller".into(),
            self.controller.name().into(),
            "--fleet-size".into(),
            self.fleet_size.to_string(),
        ];
        if let Some([x, y]) = self.start {
            args.push("--start".into());
            args.push(format!("{x},{y}"));
        }
        args
    }
}

/// Whether `bin` is an executable file.
pub fn is_executable(bin: &Path) -> bool {
    use std::os::unix::fs::PermissionsExt;
    std::fs::metadata(bin).is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Sends SIGTERM to `pid`.
fn terminate(pid: u32) {
    if let Ok(pid) = i32::try_from(pid) {
        // SAFETY: kill(2) has no memory-safety preconditions; the pid is our own child's, which
        // is not reaped before this (its supervisor reaps it only after this call returns).
        unsafe {
            libc::kill(pid, libc::SIGTERM);
        }
    }
}

fn record(exit: &Mutex<Exit>, status: std::io::Result<std::process::ExitStatus>) {
    let code = status.ok().and_then(|s| s.code());
    *lock(exit) = Exit {
        state: ProcessState::Exited,
        code,
    };
}

async fn supervise(
    mut child: Child,
    pid: Option<u32>,
    exit: Arc<Mutex<Exit>>,
    stop: oneshot::Receiver<()>,
) {
    // A dropped sender (the fleet is gone) also means stop.
    let exited = tokio::select! {
        status = child.wait() => Some(status),
        _ = stop => None,
    };
    match exited {
        Some(status) => record(&exit, status),
        None => {
            if let Some(pid) = pid {
                terminate(pid);
            }
            match tokio::time::timeout(GRACE, child.wait()).await {
                Ok(status) => record(&exit, status),
                Err(_) => {
                    let _ = child.start_kill();
                    record(&exit, child.wait().await);
                }
            }
        }
    }
}

/// The environment variable a launched agent finds its token in (`clarity-agent` reads it when
/// `--token` is not given).
pub const TOKEN_ENV: &str = "CLARITY_AGENT_TOKEN";

impl Fleet {
    /// Starts `bin` with `launch`'s arguments; its output goes to the server's stderr.
    pub fn spawn(&self, bin: &Path, launch: &Launch) -> std::io::Result<u32> {
        let mut cmd = Command::new(bin);
        // The token goes in the environment, never on the command line: a process's arguments
        // are readable by every local user (/proc/PID/cmdline), its environment only by its
        // owner (/proc/PID/environ, mode 0400).
        cmd.args(launch.args())
            .env(TOKEN_ENV, &launch.token)
            .stdin(Stdio::null())
            .stdout(stderr_stdio())
            .stderr(Stdio::inherit())
            .kill_on_drop(true);
        #[cfg(target_os = "linux")]
        // SAFETY: the closure runs in the forked child before exec and only calls the
        // async-signal-safe prctl(2), setpriority(2) and getppid(2).
        unsafe {
            let parent = std::process::id() as libc::pid_t;
            cmd.pre_exec(move || {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                // Launched agents share the server's machine (the simulated fleet): a lower
                // priority keeps the server's answers prompt while a lockstep fleet computes flat
                // out (sim/docs/agents.md, "Benchmarks"). Failing to lower it changes nothing else.
                libc::setpriority(libc::PRIO_PROCESS, 0, AGENT_NICENESS);
                if libc::getppid() != parent {
                    // The server died between fork and prctl.
                    libc::_exit(1);
                }
                Ok(())
            });
        }
        let child = spawn_from_spawner(cmd)?;
        let pid = child.id();
        let exit = Arc::new(Mutex::new(Exit {
            state: ProcessState::Running,
            code: None,
        }));
        let (tx, rx) = oneshot::channel();
        let task = tokio::spawn(supervise(child, pid, exit.clone(), rx));
        lock(&self.procs).push(Proc {
            agent: launch.agent,
            pid,
            exit,
            stop: Some(tx),
            task: Some(task),
        });
        Ok(pid.unwrap_or(0))
    }

    pub fn list(&self) -> Vec<FleetProcess> {
        lock(&self.procs)
            .iter()
            .map(|p| {
                let e = *lock(&p.exit);
                FleetProcess {
                    agent: p.agent,
                    pid: p.pid,
                    state: e.state,
                    code: e.code,
                }
            })
            .collect()
    }

    /// Stops every running process (SIGTERM, SIGKILL after [`GRACE`]) and waits for them.
    pub async fn stop_all(&self) {
        let tasks: Vec<JoinHandle<()>> = {
            let mut procs = lock(&self.procs);
            procs
                .iter_mut()
                .filter_map(|p| {
                    if let Some(stop) = p.stop.take() {
                        let _ = stop.send(());
                    }
                    p.task.take()
                })
                .collect()
        };
        futures_util::future::join_all(tasks).await;
    }
}

/// A command to fork and where to send the child.
type SpawnJob = (Command, mpsc::SyncSender<std::io::Result<Child>>);

/// Forks `cmd` on the spawner thread (see the module docs), which is started on first use inside
/// the runtime and enters it for every spawn (tokio's child reaper needs the runtime).
fn spawn_from_spawner(cmd: Command) -> std::io::Result<Child> {
    static SPAWNER: OnceLock<Mutex<mpsc::Sender<SpawnJob>>> = OnceLock::new();
    let tx = SPAWNER.get_or_init(|| {
        let (tx, rx) = mpsc::channel::<SpawnJob>();
        let runtime = tokio::runtime::Handle::current();
        let spawner = std::thread::Builder::new()
            .name("agent-spawner".into())
            .spawn(move || {
                let _inside = runtime.enter();
                for (mut cmd, reply) in rx {
                    let _ = reply.send(cmd.spawn());
                }
            });
        if let Err(e) = spawner {
            eprintln!("cannot start the agent spawner thread: {e}");
        }
        Mutex::new(tx)
    });
    let (reply_tx, reply_rx) = mpsc::sync_channel(1);
    let gone = || std::io::Error::other("the agent spawner thread is gone");
    lock(tx).send((cmd, reply_tx)).map_err(|_| gone())?;
    // A fork and exec: milliseconds, so waiting on the runtime thread is fine.
    reply_rx.recv().map_err(|_| gone())?
}

/// A handle to the server's stderr for a child's stdout (so the agents' output never fills a pipe
/// that nobody reads), or null if it cannot be duplicated.
fn stderr_stdio() -> Stdio {
    use std::os::fd::AsFd;
    std::io::stderr()
        .as_fd()
        .try_clone_to_owned()
        .map(Stdio::from)
        .unwrap_or_else(|_| Stdio::null())
}
