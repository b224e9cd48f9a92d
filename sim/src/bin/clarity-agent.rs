//! `clarity-agent`: one simulated drone of a mission served by `clarity-server`, joined by URL and
//! token; the fleet launcher (`POST /api/missions/{id}/fleet`) starts these. `--help` lists the
//! options. Exit code 0 when the mission finished, 1 on an error (printed).
//!
//! Its log lines go to stderr, each written whole with one `write` call: the agents of a fleet
//! share the server's stderr, and a line written in pieces would mix with theirs.

use std::io::Write;

use clap::{CommandFactory, FromArgMatches, Parser};
use clarity_server::api::ControllerKind;
use clarity_sim::remote::{RemoteConfig, run};
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(version, about = "One simulated agent of a Clarity mission")]
struct Args {
    /// The server's base URL.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    server: String,
    /// The mission's id.
    #[arg(long)]
    mission: u64,
    /// This agent's index in the mission (from its registration).
    #[arg(long)]
    agent: u32,
    /// The agent's token (from its registration); default: $CLARITY_AGENT_TOKEN.
    #[arg(long, env = "CLARITY_AGENT_TOKEN", hide_env_values = true)]
    token: String,
    /// Coverage controller: direct, ergodic, lawnmower, greedy or random.
    #[arg(long, default_value = "direct")]
    controller: ControllerKind,
    /// Start position "X,Y" in metres; default: the fleet's line "from base".
    #[arg(long, value_parser = parse_point)]
    start: Option<[f64; 2]>,
    /// Fleet size the controllers split work by; default: the agents registered so far.
    #[arg(long)]
    fleet_size: Option<usize>,
    /// Drone speed (m/s); default: the scenario's.
    #[arg(long)]
    speed: Option<f64>,
    /// Seconds to keep retrying a server that does not answer.
    #[arg(long, default_value_t = 120.0)]
    give_up_s: f64,
}

fn parse_point(s: &str) -> Result<[f64; 2], String> {
    let parts: Vec<&str> = s.split(',').collect();
    let [x, y] = parts.as_slice() else {
        return Err(format!("expected X,Y, got {s:?}"));
    };
    let num = |v: &str| {
        v.trim()
            .parse::<f64>()
            .ok()
            .filter(|f| f.is_finite())
            .ok_or_else(|| format!("{v:?} is not a finite number"))
    };
    Ok([num(x)?, num(y)?])
}

/// Every option that takes a value also takes a negative number (`--speed -5`), so that the
/// option's own check answers instead of clap's "unexpected argument '-5'".
fn negative_numbers_are_values(cmd: clap::Command) -> clap::Command {
    cmd.mut_args(|a| {
        let takes = a.get_action().takes_values();
        a.allow_negative_numbers(takes)
    })
}

/// `text` and a newline on stderr in one `write` (errors ignored: a closed stderr must not stop
/// the drone).
fn line(text: &str) {
    let mut buf = String::with_capacity(text.len() + 1);
    buf.push_str(text);
    buf.push('\n');
    let _ = std::io::stderr().lock().write_all(buf.as_bytes());
}

fn main() -> std::process::ExitCode {
    let matches = negative_numbers_are_values(Args::command()).get_matches();
    let args = Args::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    if !(args.give_up_s.is_finite() && args.give_up_s >= 0.0) {
        line(&format!(
            "clarity-agent: --give-up-s must be a non-negative number, got {}",
            args.give_up_s
        ));
        return std::process::ExitCode::FAILURE;
    }
    if let Some(v) = args.speed.filter(|v| !(v.is_finite() && *v > 0.0)) {
        line(&format!(
            "clarity-agent: --speed must be a positive number of m/s, got {v}"
        ));
        return std::process::ExitCode::FAILURE;
    }
    let config = RemoteConfig {
        server: args.server,
        mission: args.mission,
        agent: args.agent,
        token: args.token,
        controller: args.controller,
        start: args.start,
        fleet_size: args.fleet_size,
        speed: args.speed,
        give_up: Duration::from_secs_f64(args.give_up_s),
    };
    let tag = format!("agent {}", config.agent);
    let mut log = |text: &str| line(&format!("[{tag}] {text}"));
    match run(&config, &mut log) {
        Ok(s) => {
            log(&format!(
                "mission over: {} steps, {} commits, {} holds, {} refused, {} readings",
                s.steps, s.commits, s.holds, s.refused, s.readings
            ));
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            log(&format!("stopped: {e}"));
            std::process::ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_option_has_a_help_text() {
        let cmd = Args::command();
        cmd.clone().debug_assert();
        let missing: Vec<_> = cmd
            .get_arguments()
            .filter(|a| a.get_help().is_none_or(|h| h.to_string().trim().is_empty()))
            .map(|a| a.get_id().to_string())
            .collect();
        assert!(missing.is_empty(), "no help text: {missing:?}");
    }
}
