//! Starting the real system: a `clarity-server` process, a simulated mission on it and a fleet of
//! `clarity-agent` processes. The one-command demo (`clarity-sim demo`) and the end-to-end tests
//! (tests/) both start servers through here.
//!
//! The process itself is started, read (its address and admin token), watched and stopped by the
//! server crate's launcher, [`clarity_server::process::ServerProcess`], the one every launcher and
//! test of the workspace uses (its docs say how: readiness, the log on stderr, die-with-parent,
//! SIGTERM then SIGKILL on drop). This module adds what needs this crate: the typed API client
//! ([`ServerProcess::admin`], [`ServerProcess::client`]) and finding the workspace's binaries
//! ([`sibling_binary`]).

use crate::client::{Client, ClientError};
use anyhow::{Context, anyhow};
use clarity_server::process;
use std::ops::{Deref, DerefMut};
use std::path::{Path, PathBuf};

pub use clarity_server::process::ProcessError;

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

/// A running `clarity-server` ([`process::ServerProcess`]: its `url`, `admin_token`,
/// `startup_log`, `pid`, `stop`, `kill` and `try_wait` through `Deref`), with clients of it.
/// Stopped on drop.
pub struct ServerProcess(process::ServerProcess);

impl ServerProcess {
    /// Starts `bin` with `args` (`--bind` among them) as [`process::ServerProcess::start`] does:
    /// it has reported its address and admin token and answers `/healthz`; its log goes to this
    /// stderr, or nowhere when `quiet`.
    pub fn start(bin: &Path, args: &[String], quiet: bool) -> Result<Self, ProcessError> {
        process::ServerProcess::start(bin, args, quiet).map(Self)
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

impl Deref for ServerProcess {
    type Target = process::ServerProcess;

    fn deref(&self) -> &Self::Target {
        &self.0
    }
}

impl DerefMut for ServerProcess {
    fn deref_mut(&mut self) -> &mut Self::Target {
        &mut self.0
    }
}
