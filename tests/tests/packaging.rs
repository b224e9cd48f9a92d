//! Packaging: the server binary carries its dashboard. A copy in an empty folder, away
//! from the source tree and started from there, serves the dashboard's page and scripts, byte for
//! byte those of web/, from its built-in copy (its log says so).
//!
//! `cargo install --path server --root DIR` and `--path sim` build the same binaries; that check
//! is too slow for the suite and is described in README.md ("Building and installing").

use clarity_sim::client::Method;
use clarity_sim::launch::{ServerProcess, sibling_binary};
use std::path::Path;

#[test]
fn a_copied_server_binary_in_an_empty_folder_serves_the_built_in_dashboard() -> anyhow::Result<()> {
    let dir = std::env::temp_dir().join(format!("clarity-copied-server-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let bin = dir.join("clarity-server");
    std::fs::copy(sibling_binary("clarity-server")?, &bin)?;
    let args: Vec<String> = ["--bind", "127.0.0.1:0", "--admin-token", "packaging-admin"]
        .map(String::from)
        .into();
    let mut server = ServerProcess::start(&bin, &args, true)?;
    assert!(
        server
            .startup_log
            .iter()
            .any(|l| l.starts_with("dashboard: built in")),
        "{:?}",
        server.startup_log
    );
    let web = Path::new(env!("CARGO_MANIFEST_DIR")).join("../web");
    let reader = server.client()?;
    for (path, file, kind) in [
        ("/", "index.html", "text/html"),
        ("/js/main.js", "js/main.js", "javascript"),
        ("/style.css", "style.css", "text/css"),
    ] {
        let r = reader.raw(Method::GET, path, None, None)?;
        assert_eq!(r.status.as_u16(), 200, "{path}");
        let content_type = r.header("content-type").unwrap_or_default();
        assert!(content_type.contains(kind), "{path}: {content_type}");
        assert_eq!(r.body, std::fs::read(web.join(file))?, "{path}");
    }
    // The built-in copy keeps the folder's rule: no dotfiles, nothing outside.
    for path in ["/.git/config", "/%2e%2e/Cargo.toml", "/../Cargo.toml"] {
        let r = reader.raw(Method::GET, path, None, None)?;
        assert_eq!(r.status.as_u16(), 404, "{path}");
    }
    server.stop(std::time::Duration::from_secs(10))?;
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}

/// The folder a server unpacked its dashboard into, from its start-up log.
fn unpacked(server: &ServerProcess) -> std::path::PathBuf {
    let line = server
        .startup_log
        .iter()
        .find_map(|l| l.strip_prefix("dashboard: built in ("))
        .unwrap_or_else(|| panic!("{:?}", server.startup_log));
    let dir = line
        .split_once("unpacked in ")
        .and_then(|(_, rest)| rest.split_once(';'))
        .map(|(dir, _)| dir)
        .unwrap_or_else(|| panic!("{line}"));
    std::path::PathBuf::from(dir)
}

#[test]
fn the_unpacked_dashboard_goes_with_its_server_even_after_sigkill() -> anyhow::Result<()> {
    let args: Vec<String> = ["--bind", "127.0.0.1:0", "--admin-token", "packaging-admin"]
        .map(String::from)
        .into();
    let bin = sibling_binary("clarity-server")?;
    let mut killed = ServerProcess::start(&bin, &args, true)?;
    let left = unpacked(&killed);
    assert!(left.join("index.html").is_file());
    killed.kill()?;
    assert!(left.is_dir(), "SIGKILL runs no clean-up");
    // The next server removes what a killed one left, and its own folder when it stops.
    let mut next = ServerProcess::start(&bin, &args, true)?;
    assert!(!left.exists(), "{} is still there", left.display());
    let own = unpacked(&next);
    assert!(own.join("index.html").is_file());
    next.stop(std::time::Duration::from_secs(10))?;
    assert!(!own.exists());
    Ok(())
}
