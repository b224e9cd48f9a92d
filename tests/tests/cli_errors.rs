//! Mistakes in how `clarity-server` and `clarity-sim demo` are started are one line that
//! names the address, option or file, exit code 1, and no stack backtrace even with RUST_BACKTRACE
//! set. (clarity-sim's own file and option errors: sim/tests/cli_errors.rs.)

use clarity_sim::launch::sibling_binary;
use std::net::TcpListener;
use std::process::Command;

/// `bin args` with RUST_BACKTRACE=1: must exit 1 with one `error: ` line; its stderr.
fn refused(bin: &str, args: &[&str]) -> anyhow::Result<String> {
    let out = Command::new(sibling_binary(bin)?)
        .args(args)
        .env("RUST_BACKTRACE", "1")
        .env_remove("CLARITY_ADMIN_TOKEN")
        .output()?;
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(1), "{bin} {args:?}: {stderr}");
    assert!(
        !stderr.to_lowercase().contains("backtrace"),
        "{bin} {args:?}: {stderr}"
    );
    let errors = stderr.lines().filter(|l| l.starts_with("error: ")).count();
    assert_eq!(errors, 1, "{bin} {args:?}: {stderr}");
    Ok(stderr)
}

fn assert_says(stderr: &str, pieces: &[&str]) {
    for p in pieces {
        assert!(stderr.contains(p), "{p:?} not in {stderr}");
    }
}

#[test]
fn a_busy_address_is_named_with_the_option_that_changes_it() -> anyhow::Result<()> {
    let held = TcpListener::bind("127.0.0.1:0")?;
    let addr = held.local_addr()?.to_string();
    let stderr = refused("clarity-server", &["--bind", &addr])?;
    assert_says(
        &stderr,
        &[&format!("cannot listen on {addr}"), "in use", "--bind"],
    );
    // The demo starts that server: its one error line says the same, in the server's words.
    let stderr = refused(
        "clarity-sim",
        &["demo", "--scenario", "thesis", "--bind", &addr],
    )?;
    assert_says(
        &stderr,
        &[&format!("cannot listen on {addr}"), "in use", "--bind"],
    );
    assert!(
        !stderr.contains("exited before reporting its address:\n"),
        "{stderr}"
    );
    drop(held);
    Ok(())
}

#[test]
fn server_options_out_of_range_and_missing_paths_are_named() -> anyhow::Result<()> {
    for (args, says) in [
        (
            vec!["--agent-rate", "-1"],
            "--agent-rate must be a number >= 0, got -1",
        ),
        (
            vec!["--header-timeout", "-5"],
            "--header-timeout must be a number of seconds in (0, 86400], got -5",
        ),
        (
            vec!["--web", "/nonexistent-clarity-dir"],
            "--web /nonexistent-clarity-dir: no such folder",
        ),
        (
            vec!["--db", "/nonexistent-clarity-dir/missions.sqlite"],
            "/nonexistent-clarity-dir/missions.sqlite",
        ),
    ] {
        let mut all = vec!["--bind", "127.0.0.1:0"];
        all.extend(args);
        assert_says(&refused("clarity-server", &all)?, &[says]);
    }
    Ok(())
}
