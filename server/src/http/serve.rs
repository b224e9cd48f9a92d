//! The accept loop: HTTP/1.1 connections with timeouts and a limit, so that no
//! client can hold the server's connections or file descriptors.
//!
//! - **Header and idle timeout** ([`Timeouts::header`]): a connection that has not sent a whole
//!   request head that long after it opened, or after its previous answer, is closed (hyper's
//!   `header_read_timeout`, which runs while the connection waits for a head, first or next).
//! - **Body timeout** ([`Timeouts::body`]): a request body must arrive whole within it (408),
//!   enforced where bodies are read ([`super::error::Body`]).
//! - **Write stall** ([`Timeouts::write_stall`]): a connection that accepts none of an answer's
//!   bytes that long (a client that stopped reading) is closed.
//! - **Connection limit** ([`connection_limit`]): below the process's file descriptor limit. When
//!   every slot is taken, a new connection asks the idle ones (waiting for a request head) to close
//!   (they do at once; connections in the middle of an exchange finish it first) and takes the first
//!   slot freed; so `/healthz` and every real client are answered however many idle or slow
//!   connections are held open. If no slot frees within a second the new connection is closed.
//!
//! It also holds the dashboard built into the binary ([`Dashboard`]): web/ embedded at
//! build time, so a copied or `cargo install`ed server serves it without the source tree. The
//! server unpacks it into a private folder at start ([`UnpackedDashboard`]) and serves that folder
//! like a `--web DIR`, through the same guard (only regular files inside the folder, no dotfiles,
//! no symbolic links). (Serving it from memory would need the router, `http::router`, to take the
//! embedded files instead of a folder.)

use std::future::Future;
use std::io;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll, ready};
use std::time::Duration;

use axum::Router;
use axum::body::Body;
use axum::extract::ConnectInfo;
use axum::extract::Request;
use hyper::body::Frame;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Semaphore, watch};

/// The timeouts of every connection.
#[derive(Debug, Clone, Copy)]
pub struct Timeouts {
    /// From a connection's opening, or its previous answer, to the end of its next request head.
    pub header: Duration,
    /// From the end of a request head to the end of its body.
    pub body: Duration,
    /// The longest a connection may accept none of an answer's bytes.
    pub write_stall: Duration,
}

impl Default for Timeouts {
    fn default() -> Self {
        Self {
            header: Duration::from_secs(10),
            body: Duration::from_secs(30),
            write_stall: Duration::from_secs(30),
        }
    }
}

/// File descriptors kept for everything but connections: the database and its WAL, agent
/// processes' pipes, the dashboard's files, the recording's temporary files.
pub const RESERVED_FDS: u64 = 128;

/// The most connections at once: the soft file descriptor limit less [`RESERVED_FDS`] or an
/// eighth of it, whichever is more (896 for the usual 1024), at least 16, at most `cap`.
pub fn connection_limit(cap: usize) -> usize {
    let soft = fd_limit().unwrap_or(1024);
    let reserve = RESERVED_FDS.max(soft / 8);
    let by_fds = soft.saturating_sub(reserve).max(16);
    usize::try_from(by_fds)
        .unwrap_or(usize::MAX)
        .min(cap)
        .max(1)
}

/// The soft limit of open files (RLIMIT_NOFILE).
fn fd_limit() -> Option<u64> {
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit(2) writes the struct we pass.
    let ok = unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) } == 0;
    (ok && lim.rlim_cur != libc::RLIM_INFINITY).then_some(lim.rlim_cur)
}

/// Serves `router` on `listener` until `shutdown` turns true, then lets every connection finish
/// its exchange in progress (long polls and event streams end on the same signal).
pub async fn serve(
    listener: TcpListener,
    router: Router,
    timeouts: Timeouts,
    max_connections: usize,
    mut shutdown: watch::Receiver<bool>,
) -> io::Result<()> {
    let slots = Arc::new(Semaphore::new(max_connections));
    // Bumped to ask idle connections to close.
    let evict = Arc::new(watch::channel(0u64).0);
    loop {
        let (stream, peer) = tokio::select! {
            r = listener.accept() => match r {
                Ok(c) => c,
                Err(e) => {
                    // Out of descriptors or a connection reset before it was accepted: wait a
                    // little and go on (never a reason to stop serving).
                    tracing::warn!(error = %e, "accept failed");
                    evict.send_modify(|v| *v = v.wrapping_add(1));
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = stopped(&mut shutdown) => return Ok(()),
        };
        let permit = match slots.clone().try_acquire_owned() {
            Ok(p) => p,
            Err(_) => {
                evict.send_modify(|v| *v = v.wrapping_add(1));
                match tokio::time::timeout(Duration::from_secs(1), slots.clone().acquire_owned())
                    .await
                {
                    Ok(Ok(p)) => p,
                    // Every connection is busy: this one is closed (dropped) at once.
                    _ => continue,
                }
            }
        };
        let _ = stream.set_nodelay(true);
        let service = TowerToHyperService::new(
            router
                .clone()
                .layer(axum::middleware::map_request(drained))
                .layer(axum::Extension(timeouts))
                .layer(axum::Extension(ConnectInfo::<SocketAddr>(peer))),
        );
        let mut evicted = evict.subscribe();
        evicted.borrow_and_update();
        let mut stop = shutdown.clone();
        tokio::spawn(async move {
            let _permit = permit;
            let io = TokioIo::new(Stalling::new(stream, timeouts.write_stall));
            let conn = hyper::server::conn::http1::Builder::new()
                .timer(TokioTimer::new())
                .header_read_timeout(timeouts.header)
                .serve_connection(io, service);
            tokio::pin!(conn);
            let mut closing = false;
            loop {
                tokio::select! {
                    // Errors are the client's (a reset, a timeout): the connection just ends.
                    _ = conn.as_mut() => break,
                    r = evicted.changed(), if !closing => {
                        if r.is_ok() {
                            conn.as_mut().graceful_shutdown();
                        }
                        closing = true;
                    }
                    _ = stopped(&mut stop), if !closing => {
                        conn.as_mut().graceful_shutdown();
                        closing = true;
                    }
                }
            }
        });
    }
}

/// The most bytes of a request body the server reads and discards after answering without
/// reading it (a 401, 403 or 413 answered before the body): twice the body limit, so that a client
/// which sent a whole body up to then reads the answer instead of a connection reset. Reading is
/// cheap (nothing is kept or parsed); a body announced larger is not read at all (the connection
/// closes after the answer).
pub const DRAIN_LIMIT: u64 = 2 * super::BODY_LIMIT as u64;

/// A request body that, dropped before its end (the answer did not need it), is read to its end
/// and discarded in the background, at most [`DRAIN_LIMIT`] bytes and the body timeout: the client
/// then reads the answer, and the connection may be kept alive.
struct Drained {
    inner: Option<Body>,
    timeout: Duration,
}

/// Every request's body as a [`Drained`] one.
async fn drained(req: Request) -> Request {
    let timeout = req
        .extensions()
        .get::<Timeouts>()
        .copied()
        .unwrap_or_default()
        .body;
    req.map(|body| Body::new(Drained::new(body, timeout)))
}

impl Drained {
    fn new(inner: Body, timeout: Duration) -> Self {
        Self {
            inner: Some(inner),
            timeout,
        }
    }
}

impl http_body::Body for Drained {
    type Data = axum::body::Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        match self.inner.as_mut() {
            Some(b) => Pin::new(b).poll_frame(cx),
            None => Poll::Ready(None),
        }
    }

    fn is_end_stream(&self) -> bool {
        self.inner.as_ref().is_none_or(|b| b.is_end_stream())
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner
            .as_ref()
            .map_or_else(|| http_body::SizeHint::with_exact(0), |b| b.size_hint())
    }
}

impl Drop for Drained {
    fn drop(&mut self) {
        let Some(mut body) = self.inner.take() else {
            return;
        };
        use http_body::Body as _;
        if body.is_end_stream() || body.size_hint().upper().is_some_and(|n| n > DRAIN_LIMIT) {
            return;
        }
        let timeout = self.timeout;
        if let Ok(rt) = tokio::runtime::Handle::try_current() {
            rt.spawn(async move {
                let drain = async {
                    let mut read = 0u64;
                    while let Some(Ok(frame)) =
                        std::future::poll_fn(|cx| Pin::new(&mut body).poll_frame(cx)).await
                    {
                        read += frame.data_ref().map_or(0, |d| d.len() as u64);
                        if read > DRAIN_LIMIT {
                            break;
                        }
                    }
                };
                let _ = tokio::time::timeout(timeout, drain).await;
            });
        }
    }
}

/// Resolves once the shutdown flag is set (or its sender is gone).
async fn stopped(rx: &mut watch::Receiver<bool>) {
    let _ = rx.wait_for(|v| *v).await;
}

/// A TCP stream whose writes may stall (accept no byte) at most `limit`; after that they fail
/// with `TimedOut` and the connection closes.
struct Stalling {
    inner: TcpStream,
    limit: Duration,
    stalled: Option<Pin<Box<tokio::time::Sleep>>>,
}

impl Stalling {
    fn new(inner: TcpStream, limit: Duration) -> Self {
        Self {
            inner,
            limit,
            stalled: None,
        }
    }

    /// `poll` of a write: a pending one arms (or checks) the stall timer, a finished one clears it.
    fn guard<T>(
        &mut self,
        cx: &mut Context<'_>,
        poll: impl FnOnce(Pin<&mut TcpStream>, &mut Context<'_>) -> Poll<io::Result<T>>,
    ) -> Poll<io::Result<T>> {
        match poll(Pin::new(&mut self.inner), cx) {
            Poll::Ready(r) => {
                self.stalled = None;
                Poll::Ready(r)
            }
            Poll::Pending => {
                let limit = self.limit;
                let timer = self
                    .stalled
                    .get_or_insert_with(|| Box::pin(tokio::time::sleep(limit)));
                ready!(timer.as_mut().poll(cx));
                Poll::Ready(Err(io::Error::new(
                    io::ErrorKind::TimedOut,
                    "the client accepted no bytes of the answer for too long",
                )))
            }
        }
    }
}

impl AsyncRead for Stalling {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl AsyncWrite for Stalling {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        self.guard(cx, |s, cx| s.poll_write(cx, buf))
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        self.guard(cx, |s, cx| s.poll_write_vectored(cx, bufs))
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        self.guard(cx, |s, cx| s.poll_flush(cx))
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

/// The dashboard (the workspace's web/ folder), built into the binary in every profile. Dotfiles
/// and dot-folders are left out; the test below checks that it holds exactly web/'s regular files,
/// so a symbolic link added to web/ (which the embedding would follow) fails the build's tests.
#[derive(rust_embed::Embed)]
#[folder = "../web/"]
#[exclude = ".*"]
#[exclude = "*/.*"]
pub struct Dashboard;

/// The prefix of the folders [`UnpackedDashboard`] makes.
const UNPACKED_PREFIX: &str = "clarity-dashboard-";

/// The lock file in an unpacked folder: held (an exclusive file lock) as long as its server runs.
/// A dotfile, so it is never served.
const UNPACKED_LOCK: &str = ".lock";

/// The built-in [`Dashboard`] unpacked into a new private folder for the file service, removed
/// when dropped. A server killed with SIGKILL cannot remove its folder; the next one to start in
/// the same parent removes it, knowing it stale because its lock is free (file locks go with their
/// process, so this holds across PID namespaces and never takes a running server's folder).
pub struct UnpackedDashboard {
    dir: PathBuf,
    files: usize,
    _lock: std::fs::File,
}

impl UnpackedDashboard {
    /// Unpacks into a new folder under `parent` (the temporary directory), after removing the
    /// stale folders of servers that were killed.
    pub fn new_in(parent: &Path) -> io::Result<Self> {
        remove_stale_unpacked(parent);
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        let dir = parent.join(format!("{UNPACKED_PREFIX}{}-{nanos}", std::process::id()));
        create_private_dir(&dir)?;
        // Locked under another name first: a sweeping server never finds the lock file free.
        let making = dir.join(".lock-new");
        let lock = std::fs::File::create(&making)?;
        lock.try_lock().map_err(|e| match e {
            std::fs::TryLockError::Error(e) => e,
            std::fs::TryLockError::WouldBlock => io::Error::other("the new folder's lock is held"),
        })?;
        std::fs::rename(&making, dir.join(UNPACKED_LOCK))?;
        let files = unpack_dashboard(&dir)?;
        Ok(Self {
            dir,
            files,
            _lock: lock,
        })
    }

    /// The folder to serve.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The number of dashboard files in it.
    pub fn files(&self) -> usize {
        self.files
    }
}

impl Drop for UnpackedDashboard {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Removes the folders under `parent` that an [`UnpackedDashboard`] made and whose lock is free
/// (their server is gone). Folders without a lock file (one being made), another user's (not
/// readable) and symbolic links are left alone; failures are ignored.
fn remove_stale_unpacked(parent: &Path) {
    let Ok(entries) = std::fs::read_dir(parent) else {
        return;
    };
    for entry in entries.flatten() {
        let is_ours = entry
            .file_name()
            .to_str()
            .is_some_and(|n| n.starts_with(UNPACKED_PREFIX));
        // DirEntry::file_type does not follow a symbolic link.
        if !is_ours || !entry.file_type().is_ok_and(|t| t.is_dir()) {
            continue;
        }
        let dir = entry.path();
        let Ok(lock) = std::fs::File::open(dir.join(UNPACKED_LOCK)) else {
            continue;
        };
        if lock.try_lock().is_ok() {
            let _ = std::fs::remove_dir_all(&dir);
        }
    }
}

/// Creates `dir`, which must not exist yet, readable by this user only (0700 on Unix).
fn create_private_dir(dir: &Path) -> io::Result<()> {
    let mut builder = std::fs::DirBuilder::new();
    #[cfg(unix)]
    std::os::unix::fs::DirBuilderExt::mode(&mut builder, 0o700);
    builder.create(dir)
}

/// Writes the built-in [`Dashboard`] into `dir`, an existing folder, and returns the number of
/// files written.
fn unpack_dashboard(dir: &Path) -> io::Result<usize> {
    let mut files = 0;
    for name in <Dashboard as rust_embed::Embed>::iter() {
        // Names are web/'s own relative paths with `/` separators; never one that leaves `dir`.
        if name.split('/').any(|s| s.is_empty() || s.starts_with('.')) {
            continue;
        }
        let Some(file) = <Dashboard as rust_embed::Embed>::get(&name) else {
            continue;
        };
        let path = dir.join(name.as_ref());
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent)?;
        }
        std::fs::write(&path, &file.data)?;
        files += 1;
    }
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;
    use std::path::PathBuf;

    /// web/'s regular files (relative, `/`-separated), not following symbolic links, without any
    /// whose path has a segment starting with a dot: what the guard would serve from web/.
    fn servable(root: &Path, dir: &Path, out: &mut BTreeSet<String>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let entry = entry.unwrap();
            if entry.file_name().to_string_lossy().starts_with('.') {
                continue;
            }
            let kind = entry.file_type().unwrap();
            if kind.is_dir() {
                servable(root, &entry.path(), out);
            } else if kind.is_file() {
                let rel = entry.path().strip_prefix(root).unwrap().to_path_buf();
                let parts: Vec<String> = rel
                    .components()
                    .map(|c| c.as_os_str().to_string_lossy().into_owned())
                    .collect();
                out.insert(parts.join("/"));
            }
        }
    }

    fn web() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../web")
    }

    #[test]
    fn the_built_in_dashboard_is_exactly_the_regular_files_of_web() {
        let embedded: BTreeSet<String> = <Dashboard as rust_embed::Embed>::iter()
            .map(|n| n.into_owned())
            .collect();
        let mut expected = BTreeSet::new();
        servable(&web(), &web(), &mut expected);
        assert!(expected.contains("index.html") && expected.contains("js/main.js"));
        assert_eq!(embedded, expected);
    }

    /// A fresh parent folder for one test.
    fn parent(name: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("clarity-serve-unit-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn the_unpacked_dashboard_has_web_s_bytes_in_a_private_folder_removed_when_dropped() {
        let parent = parent("bytes");
        let unpacked = UnpackedDashboard::new_in(&parent).unwrap();
        let dir = unpacked.dir().to_path_buf();
        let mut names = BTreeSet::new();
        servable(&web(), &web(), &mut names);
        assert_eq!(unpacked.files(), names.len());
        for name in &names {
            assert_eq!(
                std::fs::read(dir.join(name)).unwrap(),
                std::fs::read(web().join(name)).unwrap(),
                "{name}"
            );
        }
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&dir).unwrap().permissions().mode();
            assert_eq!(mode & 0o777, 0o700);
        }
        // A folder that exists already (perhaps another user's) is never written into.
        assert!(create_private_dir(&dir).is_err());
        drop(unpacked);
        assert!(!dir.exists());
        std::fs::remove_dir_all(&parent).unwrap();
    }

    #[test]
    fn a_killed_server_s_folder_is_removed_by_the_next_and_a_running_one_s_kept() {
        let parent = parent("stale");
        let running = UnpackedDashboard::new_in(&parent).unwrap();
        // What a server killed with SIGKILL leaves: the folder and its lock file, unlocked.
        let stale = parent.join(format!("{UNPACKED_PREFIX}1-2"));
        create_private_dir(&stale).unwrap();
        std::fs::write(stale.join(UNPACKED_LOCK), "").unwrap();
        std::fs::write(stale.join("index.html"), "old").unwrap();
        // One being made (no lock file yet) and an unrelated folder.
        let making = parent.join(format!("{UNPACKED_PREFIX}3-4"));
        create_private_dir(&making).unwrap();
        let other = parent.join("clarity-web-5");
        std::fs::create_dir(&other).unwrap();
        std::fs::write(other.join(UNPACKED_LOCK), "").unwrap();

        let next = UnpackedDashboard::new_in(&parent).unwrap();
        assert!(!stale.exists());
        assert!(running.dir().join("index.html").is_file());
        assert!(making.exists() && other.exists());
        drop((running, next));
        std::fs::remove_dir_all(&parent).unwrap();
    }
}
