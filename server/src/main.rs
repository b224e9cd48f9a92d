//! `clarity-server`: serves the mission API and the dashboard. `--help` lists the options.
//!
//! At start it prints `listening on http://ADDR` and, when it generated the admin token,
//! `admin token: TOKEN` on the next line (launchers and tests read both). Ctrl-C or SIGTERM stops
//! every launched agent process before the server exits.
//!
//! A mistake in how it was started (an option out of range, an address in use, a database it
//! cannot open) is one `error: ...` line on stderr and exit code 1, never a backtrace.

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::{CommandFactory, FromArgMatches, Parser};
use clarity_server::http::auth::new_token;
use clarity_server::http::runtime::{AGENT_RATE, DEFAULT_TOTAL_BUDGET, RestoreReport};
use clarity_server::http::serve::{Timeouts, UnpackedDashboard, connection_limit, serve};
use clarity_server::http::store::Store;
use clarity_server::http::{App, ServerConfig, router};

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Clarity's mission server: estimator, API and dashboard"
)]
struct Args {
    /// Address to listen on, HOST:PORT (port 0: any free one; 0.0.0.0 or [::]: every interface).
    #[arg(long, default_value = "127.0.0.1:8080", value_name = "ADDR")]
    bind: SocketAddr,
    /// The admin token (mission setup, fleet launch); default: $CLARITY_ADMIN_TOKEN, else a
    /// random one printed at start.
    #[arg(long, env = "CLARITY_ADMIN_TOKEN", hide_env_values = true)]
    admin_token: Option<String>,
    /// The agent binary the fleet launcher runs; default: `clarity-agent` next to this binary.
    #[arg(long)]
    agent_bin: Option<PathBuf>,
    /// Serve the dashboard from this folder (for work on web/: edits show on reload) instead of
    /// the copy built into this binary.
    #[arg(long, value_name = "DIR")]
    web: Option<PathBuf>,
    /// Answer read-only GETs without a token from any address (default: only from loopback).
    #[arg(long)]
    open_reads: bool,
    /// Bytes of filter memory all missions may take together.
    #[arg(long, default_value_t = DEFAULT_TOTAL_BUDGET)]
    memory_budget: u64,
    /// Bytes of filter memory one mission may take (its filter and the two copies kept for late
    /// readings), at most `--memory-budget`. A large domain in tiles may need more than the default.
    #[arg(long, default_value_t = clarity_server::model::estimator::DEFAULT_MEMORY_BUDGET)]
    mission_budget: u64,
    /// The SQLite database missions are journaled to; its missions are restored at start. Default:
    /// a fresh temporary file (missions then last as long as the server).
    #[arg(long)]
    db: Option<PathBuf>,
    /// Each agent's rate limit: requests per second its token may make (writes under
    /// /api/missions/{id}/; beyond it 429); 0 for none.
    #[arg(long, default_value_t = AGENT_RATE.0, value_name = "REQ_PER_S")]
    agent_rate: f64,
    /// The burst of requests an agent may make at once before its rate applies.
    #[arg(long, default_value_t = AGENT_RATE.1, value_name = "REQUESTS")]
    agent_burst: f64,
    /// Seconds a connection may take to send a whole request head, after it opened or after its
    /// previous answer (also the idle timeout of kept-alive connections).
    #[arg(long, default_value_t = 10.0, value_name = "SECONDS")]
    header_timeout: f64,
    /// Seconds a request body may take to arrive whole (beyond: 408).
    #[arg(long, default_value_t = 30.0, value_name = "SECONDS")]
    body_timeout: f64,
    /// Seconds a connection may accept none of an answer's bytes before it is closed.
    #[arg(long, default_value_t = 30.0, value_name = "SECONDS")]
    write_timeout: f64,
    /// Most connections at once; never more than the file descriptor limit allows (that limit
    /// less max(128, a eighth of it)).
    #[arg(long, default_value_t = 10_000)]
    max_connections: usize,
}

/// The temporary database of a server started without `--db`, removed with its WAL and
/// shared-memory files when the server exits (not after SIGKILL: nothing runs then).
struct TempDb(PathBuf);

impl Drop for TempDb {
    fn drop(&mut self) {
        for suffix in ["", "-wal", "-shm", "-journal"] {
            let mut path = self.0.clone().into_os_string();
            path.push(suffix);
            // Absent files (no WAL yet) are fine.
            let _ = std::fs::remove_file(path);
        }
    }
}

/// Every option that takes a value also takes a negative number (`--agent-rate -1`), so that the
/// option's own check answers instead of clap's "unexpected argument '-1'".
fn negative_numbers_are_values(cmd: clap::Command) -> clap::Command {
    cmd.mut_args(|a| {
        let takes = a.get_action().takes_values();
        a.allow_negative_numbers(takes)
    })
    .mut_subcommands(negative_numbers_are_values)
}

/// Why the server cannot listen on `addr`, and what to do about it.
fn cannot_listen(addr: SocketAddr, e: std::io::Error) -> anyhow::Error {
    use std::io::ErrorKind;
    let what = match e.kind() {
        ErrorKind::AddrInUse => format!(
            "the address is in use (another clarity-server, or another program, is listening on \
             port {}): stop it, or choose another address with --bind, e.g. --bind 127.0.0.1:0 \
             for any free port",
            addr.port()
        ),
        ErrorKind::AddrNotAvailable => "no interface of this machine has that address: choose \
             another with --bind (127.0.0.1:PORT for this machine only, 0.0.0.0:PORT for every \
             interface)"
            .to_string(),
        ErrorKind::PermissionDenied => format!(
            "permission denied ({e}; ports below 1024 need privileges): choose another port with \
             --bind"
        ),
        _ => format!("{e}: choose another address with --bind"),
    };
    anyhow::anyhow!("cannot listen on {addr}: {what}")
}

/// A line on stderr; a closed stderr is not a reason to stop.
fn note(line: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "{line}");
}

/// Ctrl-C (SIGINT) and SIGTERM, listened for from the moment this is made: one that arrives while
/// the server is still starting (a launcher that stops it at once) is delivered when
/// [`Termination::recv`] is first awaited, so the server still stops cleanly (its temporary
/// database and unpacked dashboard removed) instead of dying by the signal's default action.
struct Termination {
    #[cfg(unix)]
    signals: Option<(tokio::signal::unix::Signal, tokio::signal::unix::Signal)>,
}

impl Termination {
    fn listen() -> Self {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            let signals = signal(SignalKind::terminate())
                .and_then(|t| Ok((t, signal(SignalKind::interrupt())?)))
                .ok();
            Self { signals }
        }
        #[cfg(not(unix))]
        Self {}
    }

    async fn recv(&mut self) {
        #[cfg(unix)]
        if let Some((term, int)) = &mut self.signals {
            tokio::select! {
                _ = term.recv() => {},
                _ = int.recv() => {},
            }
            return;
        }
        let _ = tokio::signal::ctrl_c().await;
    }
}

impl Args {
    /// The connection timeouts, once every number option is checked.
    fn timeouts(&self) -> anyhow::Result<Timeouts> {
        anyhow::ensure!(
            self.agent_rate.is_finite() && self.agent_rate >= 0.0,
            "--agent-rate must be a number >= 0, got {}",
            self.agent_rate
        );
        anyhow::ensure!(
            self.agent_burst.is_finite() && self.agent_burst >= 1.0,
            "--agent-burst must be a number >= 1, got {}",
            self.agent_burst
        );
        for (name, v) in [
            ("--header-timeout", self.header_timeout),
            ("--body-timeout", self.body_timeout),
            ("--write-timeout", self.write_timeout),
        ] {
            anyhow::ensure!(
                v.is_finite() && v > 0.0 && v <= 86_400.0,
                "{name} must be a number of seconds in (0, 86400], got {v}"
            );
        }
        anyhow::ensure!(
            self.max_connections >= 1,
            "--max-connections must be at least 1"
        );
        Ok(Timeouts {
            header: Duration::from_secs_f64(self.header_timeout),
            body: Duration::from_secs_f64(self.body_timeout),
            write_stall: Duration::from_secs_f64(self.write_timeout),
        })
    }
}

/// The dashboard's folder: `--web DIR`, or the built-in one unpacked into a temporary folder that
/// is removed when the returned guard drops.
fn dashboard(web: Option<PathBuf>) -> anyhow::Result<(PathBuf, Option<UnpackedDashboard>)> {
    Ok(match web {
        Some(dir) => {
            anyhow::ensure!(dir.is_dir(), "--web {}: no such folder", dir.display());
            if !dir.join("index.html").is_file() {
                note(&format!(
                    "warning: no dashboard at {}/index.html (--web DIR)",
                    dir.display()
                ));
            }
            note(&format!("dashboard: {} (--web)", dir.display()));
            (dir, None)
        }
        None => {
            let tmp = std::env::temp_dir();
            let unpacked = UnpackedDashboard::new_in(&tmp).with_context(|| {
                format!(
                    "unpacking the built-in dashboard into {} (or serve web/ with --web DIR)",
                    tmp.display()
                )
            })?;
            note(&format!(
                "dashboard: built in ({} files, unpacked in {}; --web DIR serves a folder instead)",
                unpacked.files(),
                unpacked.dir().display()
            ));
            (unpacked.dir().to_path_buf(), Some(unpacked))
        }
    })
}

/// The `clarity-agent` binary fleets launch: `--agent-bin`, or the one next to this binary (a
/// missing one is a warning: only fleet launches need it).
fn agent_binary(agent_bin: Option<PathBuf>) -> anyhow::Result<PathBuf> {
    let agent_bin = match agent_bin {
        Some(p) => p,
        None => std::env::current_exe()
            .context("locating this binary (to find clarity-agent next to it; or --agent-bin)")?
            .with_file_name("clarity-agent"),
    };
    if !agent_bin.is_file() {
        note(&format!(
            "warning: no agent binary at {} (--agent-bin PATH): fleet launches will fail",
            agent_bin.display()
        ));
    }
    Ok(agent_bin)
}

/// A fresh database path in the temporary folder, for a server started without `--db`.
fn temporary_database() -> PathBuf {
    std::env::temp_dir().join(format!(
        "clarity-{}-{}.sqlite",
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos())
    ))
}

/// What the restore from the database did, on stderr.
fn note_restore(report: &RestoreReport) {
    if report.restored > 0 {
        note(&format!(
            "restored {} mission(s) from the database",
            report.restored
        ));
    }
    for (id, reason) in &report.skipped {
        note(&format!(
            "warning: mission {id} not restored (it stays in the database): {reason}"
        ));
    }
    for (id, seq, reason) in &report.quarantined {
        note(&format!(
            "warning: mission {id}: journal entry {seq} quarantined: {reason}"
        ));
    }
}

/// The two start lines on stdout: the bound address, and the admin token when it was generated.
/// Tests and launchers read the address (the port may be ephemeral) from the first, printed once
/// the restore is done (requests before it wait in the listener's backlog). A reader that stops
/// reading (a closed pipe) must not stop the server: errors are ignored.
fn announce(local: SocketAddr, generated_token: Option<&str>) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "listening on http://{local}");
    if let Some(token) = generated_token {
        let _ = writeln!(out, "admin token: {token}");
    }
    let _ = out.flush();
}

/// jemalloc, not glibc's malloc: a step frees large buffers on rayon's threads while tokio's
/// threads allocate the next step's maps and bodies, and glibc kept what each thread freed in that
/// thread's arena, so resident memory grew far past the live heap (even capped at two arenas). On
/// the large mission through the server (server/docs/estimator.md, "Large domains"), at step 265 of
/// two 200-s runs, 4.9 GB resident against 5.6 GB with glibc's two arenas, stepping as fast; at
/// the whole mission's peak 6.7 GB against 9.55 GB.
#[global_allocator]
static ALLOCATOR: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

fn main() -> ExitCode {
    let matches = negative_numbers_are_values(Args::command()).get_matches();
    let args = match Args::from_arg_matches(&matches) {
        Ok(a) => a,
        Err(e) => e.exit(),
    };
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            note(&format!("error: cannot start the async runtime: {e}"));
            return ExitCode::FAILURE;
        }
    };
    // `{:#}`: the error and its causes on one line. Returned from main, anyhow would print a
    // backtrace when RUST_BACKTRACE is set; those are for panics, not for how a server was started.
    match runtime.block_on(run(args)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            note(&format!("error: {e:#}"));
            ExitCode::FAILURE
        }
    }
}

async fn run(args: Args) -> anyhow::Result<()> {
    let mut termination = Termination::listen();
    let timeouts = args.timeouts()?;
    let max_connections = connection_limit(args.max_connections);
    // The log (refused filter steps, failures) on stderr, beside the notes; stdout keeps the two
    // start lines launchers read.
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_max_level(tracing::Level::INFO)
        .with_target(false)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let listener = tokio::net::TcpListener::bind(args.bind)
        .await
        .map_err(|e| cannot_listen(args.bind, e))?;
    let local = listener.local_addr()?;
    let (admin_token, generated) = match args.admin_token.filter(|t| !t.trim().is_empty()) {
        Some(t) => (t, false),
        None => (new_token(), true),
    };
    // Declared before the app: removed after it, on every way out.
    let (web_dir, _unpacked) = dashboard(args.web)?;
    let agent_bin = agent_binary(args.agent_bin)?;
    // Agents are told an address they can reach: loopback when bound to every interface.
    let public_addr = if local.ip().is_unspecified() {
        SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), local.port())
    } else {
        local
    };
    let mut config = ServerConfig::new(admin_token, public_addr);
    config.agent_bin = agent_bin;
    config.web_dir = web_dir;
    config.open_reads = args.open_reads;
    config.total_budget = args.memory_budget;
    config.mission_budget = args.mission_budget.min(args.memory_budget);
    config.agent_rate = args.agent_rate;
    config.agent_burst = args.agent_burst;
    let temporary = args.db.is_none();
    let db = args.db.unwrap_or_else(temporary_database);
    // Declared before the store and the app: dropped after them, on every way out of main.
    let _temporary = temporary.then(|| TempDb(db.clone()));
    let (store, stored) = Store::open(&db)?;
    note(&format!("database: {}", db.display()));
    let app = App::new(config, store);
    let report = tokio::task::block_in_place(|| app.restore(stored));
    note_restore(&report);
    announce(local, generated.then_some(app.config.admin_token.as_str()));
    note(&format!(
        "connections: at most {max_connections}; header/idle timeout {} s, body {} s, write stall {} s",
        args.header_timeout, args.body_timeout, args.write_timeout
    ));
    let mut server = tokio::spawn(serve(
        listener,
        router(app.clone()),
        timeouts,
        max_connections,
        app.shutdown.subscribe(),
    ));
    tokio::select! {
        _ = termination.recv() => {},
        r = &mut server => {
            // The listener failed: still stop every agent process before exiting.
            app.shutdown().await;
            r??;
            return Ok(());
        }
    }
    note("stopping: agent processes first");
    // Ends long polls and event streams, stops every fleet (SIGTERM, SIGKILL after 5 s).
    app.shutdown().await;
    let _ = tokio::time::timeout(Duration::from_secs(5), server).await;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_option_has_a_help_text_and_negative_numbers_are_values() {
        let cmd = Args::command();
        cmd.clone().debug_assert();
        let missing: Vec<_> = cmd
            .get_arguments()
            .filter(|a| a.get_help().is_none_or(|h| h.to_string().trim().is_empty()))
            .map(|a| a.get_id().to_string())
            .collect();
        assert!(missing.is_empty(), "no help text: {missing:?}");
        let m = negative_numbers_are_values(cmd)
            .try_get_matches_from(["clarity-server", "--agent-rate", "-1"])
            .unwrap();
        assert_eq!(Args::from_arg_matches(&m).unwrap().agent_rate, -1.0);
    }

    #[test]
    fn a_busy_address_is_named_with_the_option_that_changes_it() {
        let addr: SocketAddr = "127.0.0.1:8080".parse().unwrap();
        let e = cannot_listen(addr, std::io::Error::from(std::io::ErrorKind::AddrInUse));
        let text = format!("{e:#}");
        assert!(
            text.contains("127.0.0.1:8080") && text.contains("--bind") && text.contains("in use"),
            "{text}"
        );
    }
}
