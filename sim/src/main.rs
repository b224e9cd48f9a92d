//! `clarity-sim`: the simulated world's command line. `--help` lists the subcommands.
//!
//! A user's mistake (a missing or wrong file, an option out of range, a busy address) is one
//! `error: ...` line naming the file, option or address, and exit code 1; never a backtrace.

use clarity_server::api::ControllerKind;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, CommandFactory, FromArgMatches, Parser, Subcommand};
use clarity_server::api::{ClockSpec, ErrorBody, MissionSpec};
use clarity_server::mission::lag::FILTER_COPIES;
use clarity_server::model::estimator::{Assimilation, DEFAULT_MEMORY_BUDGET, FieldModel};
use clarity_server::preflight::feasibility;
use clarity_server::preflight::requests::{
    self, DwellRequest, PerceivabilityRequest, RobotWire, solve_perceivability,
};
use clarity_sim::compare::markdown_table;
use clarity_sim::estimate::{self, EstimateError};
use clarity_sim::launch::ServerProcess;
use clarity_sim::plot::{plot_comparison, plot_pareto_front};
use clarity_sim::preflight;
use clarity_sim::record::Recorder;
use clarity_sim::runner::{
    self, FleetConfig, Frame, Observer, ObserverError, RunOptions, RunReport,
};
use clarity_sim::scenario::{DataPlacement, Scenario};
use clarity_sim::variogram::{
    EmpiricalVariogram, KernelName, KernelPair, Preference, fit_all, preferred,
};
use clarity_sim::wind::WindDataset;
use indicatif::{ProgressBar, ProgressStyle};
use std::time::Duration;

#[derive(Parser)]
#[command(version, about = "Clarity's simulated world")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Args, Clone)]
struct MissionArgs {
    /// A named scenario: `thesis` (synthetic truth from the thesis model), `demo` (the 1996
    /// blizzard on the thesis geometry, kernel fitted by variogram) or `large` (the blizzard over
    /// 100 × 100 km at 250 m, 50 drones, the filter in tiles).
    #[arg(long, default_value = "demo", conflicts_with = "data")]
    scenario: String,
    /// Fly through any CF netCDF-3 wind file instead, laid onto the thesis geometry.
    #[arg(long)]
    data: Option<PathBuf>,
    /// With --data: data metres per mission metre (the demo's 340 lays 4318 km of the 1996 storm
    /// onto the 12.7 km domain). Default: the demo's if it fits the file, else the largest that
    /// fits.
    #[arg(long, requires = "data", value_name = "FACTOR")]
    spatial_scale: Option<f64>,
    /// With --data: data seconds per mission second (the demo's 4.6 plays 9.2 h of data in the 2 h
    /// mission). Default: the demo's if it fits the file, else the largest that fits.
    #[arg(long, requires = "data", value_name = "FACTOR")]
    time_scale: Option<f64>,
    /// With --data: the data time at mission start, in hours after the file's first step.
    /// Default: the demo's (24) if the mission then fits the file, else 0.
    #[arg(long, requires = "data", value_name = "HOURS")]
    start_hours: Option<f64>,
    /// With --data: the field model as JSON (`FieldModel`), instead of fitting it by variogram.
    #[arg(long, requires = "data")]
    model: Option<PathBuf>,
    /// Mission length (s), a whole number of 5 s steps; default: the scenario's (2 h).
    #[arg(long, value_name = "SECONDS")]
    duration: Option<f64>,
    /// Seed of the synthetic truth, the fleet's random choices and the sensor noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Analysis idealisation: move each reading to the nearest grid node (no kriging residual, as in
    /// the thesis's results; see sim/docs/runner.md).
    #[arg(long)]
    readings_on_grid: bool,
    /// How the filter assimilates readings off the grid: exact (the exact GP; its memory grows
    /// with the positions measured), conservative (never below the exact variance) or white (the
    /// old update, over-confident off the grid). Overrides the scenario's.
    #[arg(long, default_value = "conservative", value_name = "NAME")]
    assimilation: clarity_server::model::estimator::Assimilation,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

/// `--duration`, if given: a positive number of seconds.
fn checked_duration(duration: Option<f64>) -> anyhow::Result<Option<f64>> {
    if let Some(d) = duration {
        anyhow::ensure!(
            d.is_finite() && d > 0.0,
            "--duration must be a positive number of seconds, got {d}"
        );
    }
    Ok(duration)
}

impl MissionArgs {
    fn scenario(&self) -> anyhow::Result<Scenario> {
        let mut scenario = self.scenario_as_given()?;
        scenario.assimilation = self.assimilation;
        Ok(scenario)
    }

    fn scenario_as_given(&self) -> anyhow::Result<Scenario> {
        let duration = checked_duration(self.duration)?;
        let Some(path) = &self.data else {
            return Ok(Scenario::preset(&self.scenario)?);
        };
        for (flag, v) in [
            ("--spatial-scale", self.spatial_scale),
            ("--time-scale", self.time_scale),
        ] {
            if let Some(v) = v {
                anyhow::ensure!(
                    v.is_finite() && v > 0.0,
                    "{flag} must be a number > 0, got {v}"
                );
            }
        }
        if let Some(h) = self.start_hours {
            anyhow::ensure!(
                h.is_finite() && h >= 0.0,
                "--start-hours must be a number of hours >= 0 (after the file's first step), got {h}"
            );
        }
        let model: Option<FieldModel> = match &self.model {
            Some(m) => {
                let text = std::fs::read_to_string(m)
                    .with_context(|| format!("reading the field model {}", m.display()))?;
                Some(serde_json::from_str(&text).with_context(|| {
                    format!(
                        "{} is not a valid field model (FieldModel JSON)",
                        m.display()
                    )
                })?)
            }
            None => None,
        };
        let data = WindDataset::open(path)?;
        // The geometry every --data scenario flies (Scenario::from_dataset).
        let thesis = Scenario::thesis();
        let duration = duration.unwrap_or(thesis.duration);
        let (placement, said) = DataPlacement::fitting(
            &data,
            &thesis.domain,
            duration,
            self.spatial_scale,
            self.time_scale,
            self.start_hours.map(|h| h * 3600.0),
        );
        placement.check(&data, path, &thesis.domain, duration)?;
        eprintln!("placement of {}: {said}", path.display());
        let name = path
            .file_stem()
            .map_or("data".into(), |s| s.to_string_lossy().into_owned());
        Ok(Scenario::from_opened(
            path,
            Some(&data),
            placement,
            model,
            &name,
        )?)
    }
}

#[derive(Subcommand)]
enum Command {
    /// Run one mission headless: estimator, fleet and world in one process.
    Run(RunArgs),
    /// Fly every controller with 3 and 10 drones on the demo and the thesis scenarios; print the
    /// Markdown table and write plots of mean clarity and RMSE against time.
    Compare(CompareArgs),
    /// The whole system on this machine: starts `clarity-server`, creates the scenario's mission,
    /// launches the fleet of `clarity-agent` processes and prints the dashboard's address and the
    /// admin token. Ctrl-C stops the server and every agent.
    Demo(DemoArgs),
    /// Perceivability (thesis 5.1.2): solve the HJB of thesis (5.20) for a request (the JSON body of
    /// `POST /api/analysis/perceivability`) and print the (q*, T) domain and the optimal closed loop
    /// from its start. Without a request: the thesis case of Fig. 5.3.
    Perceivability(PerceivabilityArgs),
    /// The energy-aware dwell time (thesis 5.1.3.1) for a request (the JSON body of
    /// `POST /api/analysis/dwell`): the dwell time that maximises clarity per energy and the
    /// clarity-energy Pareto front. Without a request: the thesis's Fig. 5.1 case.
    Dwell(DwellArgs),
    /// The feasibility report a mission gets when it is created (math.md §4): each target against
    /// the clarity one dwelling drone can hold, the fleet's mean-clarity bound and the warnings.
    Feasibility(FeasibilityArgs),
    /// Offline estimate: run the server's filter over a CSV of readings for a mission spec and write
    /// the posterior (mean, variance, clarity per grid node, x fastest) at the last reading's time
    /// as JSON, to score the filter against other GP code (sim/docs/runner.md, "Offline estimate").
    Estimate(EstimateArgs),
    /// Fit σ, ℓ_t, ℓ_s of every temporal × spatial kernel pair to a CF netCDF wind file by its
    /// empirical semi-variogram, and say which pair fits best.
    FitKernel(FitKernelArgs),
}

/// The options of `clarity-sim run`.
#[derive(Args)]
struct RunArgs {
    #[command(flatten)]
    mission: MissionArgs,
    /// Number of drones; default: the scenario's (10).
    #[arg(long)]
    agents: Option<usize>,
    /// direct, ergodic, lawnmower, greedy or random.
    #[arg(long, default_value = "direct")]
    controller: ControllerKind,
    /// Write series.csv, report.json, maps.json, readings.csv and spec.json here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write the run as a Rerun recording (open with `rerun FILE.rrd`).
    #[arg(long)]
    record: Option<PathBuf>,
}

/// The options of `clarity-sim compare`.
#[derive(Args)]
struct CompareArgs {
    /// Scenarios to compare on.
    #[arg(long, value_delimiter = ',', default_value = "demo,thesis")]
    scenarios: Vec<String>,
    /// Fleet sizes to fly, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "3,10")]
    agents: Vec<usize>,
    /// Controllers to fly, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "direct,ergodic,lawnmower,greedy,random"
    )]
    controllers: Vec<ControllerKind>,
    /// Mission length (s) of every run, a whole number of 5 s steps; default: each
    /// scenario's (2 h).
    #[arg(long, value_name = "SECONDS")]
    duration: Option<f64>,
    /// The seed of every run, as `run --seed`.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Move each reading to the nearest grid node, as `run --readings-on-grid`.
    #[arg(long)]
    readings_on_grid: bool,
    /// The filter's assimilation for every run, as `run --assimilation`.
    #[arg(long, default_value = "conservative", value_name = "NAME")]
    assimilation: clarity_server::model::estimator::Assimilation,
    /// Where the table (comparison.md), plots and each run's report go.
    #[arg(long, default_value = "compare-out")]
    out: PathBuf,
    /// No progress bars (the tables and plot paths are still printed).
    #[arg(long)]
    quiet: bool,
}

/// The options of `clarity-sim demo`.
#[derive(Args)]
struct DemoArgs {
    /// Preset: demo (the 1996 blizzard), thesis (synthetic GP truth) or large (the blizzard over
    /// 100 × 100 km on tiles, 50 drones; its filter is budgeted 13.2 GB, the server peaks near 6.7 GB).
    #[arg(long, default_value = "demo")]
    scenario: String,
    /// The server's address, HOST:PORT (port 0: any free one).
    #[arg(long, default_value = "127.0.0.1:8080", value_name = "ADDR")]
    bind: SocketAddr,
    /// Number of drones (agent processes).
    #[arg(long, default_value_t = 10)]
    agents: usize,
    /// direct, ergodic, lawnmower, greedy or random.
    #[arg(long, default_value = "direct")]
    controller: ControllerKind,
    /// Mission seconds per wall second.
    #[arg(long, default_value_t = 30.0, conflicts_with = "lockstep")]
    speedup: f64,
    /// Step as fast as the fleet computes (lockstep clock) instead of a timed one.
    #[arg(long)]
    lockstep: bool,
    /// The mission's seed (its synthetic truth and sensor noise).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The server binary; default: `clarity-server` next to this one.
    #[arg(long)]
    server_bin: Option<PathBuf>,
    /// Stop when the mission finishes and print its wall time (a benchmark of the whole system).
    #[arg(long)]
    until_finished: bool,
    /// The mission's assimilation (its spec's `assimilation`), as `run --assimilation`.
    #[arg(long, default_value = "conservative", value_name = "NAME")]
    assimilation: clarity_server::model::estimator::Assimilation,
}

/// The options of `clarity-sim perceivability`.
#[derive(Args)]
struct PerceivabilityArgs {
    /// The request as JSON: a file, or `-` for stdin.
    request: Option<PathBuf>,
    /// Without a request: the robot of the Fig. 5.3 case.
    #[arg(long, value_enum, default_value = "single-integrator")]
    robot: ThesisRobot,
    /// Without a request: grid nodes per metre in x₁ and x₂ (default 8, the boat 4).
    #[arg(long)]
    nodes_per_m: Option<f64>,
    /// Without a request: the Dubins boat's heading nodes.
    #[arg(long, default_value_t = 24)]
    headings: usize,
    /// Print the request instead of solving it (a template to edit).
    #[arg(long)]
    print_request: bool,
    /// Print the API's exact JSON answer (or error body) instead of the summary.
    #[arg(long)]
    json: bool,
}

/// The options of `clarity-sim dwell`.
#[derive(Args)]
struct DwellArgs {
    /// The request as JSON: a file, or `-` for stdin.
    request: Option<PathBuf>,
    /// Also draw the Pareto front (clarity against energy) as an SVG here.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Print the request instead of answering it (a template to edit).
    #[arg(long)]
    print_request: bool,
    /// Print the API's exact JSON answer (or error body) instead of the summary.
    #[arg(long)]
    json: bool,
}

/// The options of `clarity-sim feasibility`.
#[derive(Args)]
struct FeasibilityArgs {
    /// A mission spec as JSON (the body of `POST /api/missions`): a file, or `-` for stdin.
    spec: Option<PathBuf>,
    /// Without a spec: the mission of this preset (thesis, demo or large).
    #[arg(long, default_value = "thesis")]
    scenario: String,
    /// Print the report's exact JSON (the mission view's `feasibility`) instead of the summary.
    #[arg(long)]
    json: bool,
}

/// The options of `clarity-sim estimate`.
#[derive(Args)]
struct EstimateArgs {
    /// A mission spec as JSON (the body of `POST /api/missions`).
    #[arg(long)]
    spec: PathBuf,
    /// Readings as CSV: header `t,x,y,value` (one component) or `t,x,y,value0,value1,…`;
    /// mission time (s) from 0, metres in the spec's frame, rows in non-decreasing time.
    #[arg(long)]
    readings: PathBuf,
    /// Where to write the posterior JSON.
    #[arg(long)]
    out: PathBuf,
    /// How off-grid readings are assimilated; default: the spec's `assimilation`
    /// (`conservative` when the spec does not say).
    #[arg(long, value_name = "exact|conservative|white")]
    method: Option<Assimilation>,
}

/// The options of `clarity-sim fit-kernel`.
#[derive(Args)]
struct FitKernelArgs {
    /// A CF-convention netCDF-3 wind file.
    file: PathBuf,
    /// Largest time lag, hours (default: a third of the file's time span).
    #[arg(long)]
    max_lag_hours: Option<f64>,
    /// Largest distance, km (default: a third of the file's smaller extent).
    #[arg(long)]
    max_lag_km: Option<f64>,
    /// Random sample pairs.
    #[arg(long, default_value_t = 2_000_000)]
    pairs: usize,
    /// Seed of the sample pairs.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Also print the lengthscales on a mission that lays the data down with these factors
    /// (data metres per mission metre, data seconds per mission second).
    #[arg(long, num_args = 2, value_names = ["SPATIAL", "TIME"])]
    placement: Option<Vec<f64>>,
}

/// The robots of the thesis's Fig. 5.3 case.
#[derive(Clone, Copy, clap::ValueEnum)]
enum ThesisRobot {
    /// |u_i| ≤ 2 m/s.
    SingleIntegrator,
    /// v = 2 m/s, |ω| ≤ 1 rad/s.
    DubinsBoat,
}

/// JSON from a file, or from stdin for `-`.
fn read_json<T: serde::de::DeserializeOwned>(path: &Path, what: &str) -> anyhow::Result<T> {
    let text = if path.as_os_str() == "-" {
        std::io::read_to_string(std::io::stdin()).context("reading stdin")?
    } else {
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?
    };
    serde_json::from_str(&text).with_context(|| format!("{} is not a valid {what}", path.display()))
}

fn print_json<T: serde::Serialize>(value: &T) -> anyhow::Result<()> {
    println!("{}", serde_json::to_string_pretty(value)?);
    Ok(())
}

/// A refusal as the API gives it: with `--json` its error body on stdout; always an error.
fn refuse(json: bool, field: &str, message: String) -> anyhow::Result<()> {
    if json {
        print_json(&ErrorBody {
            error: message.clone(),
            field: Some(field.to_string()),
        })?;
    }
    anyhow::bail!("{field}: {message}")
}

fn perceivability(
    request: Option<PathBuf>,
    robot: ThesisRobot,
    nodes_per_m: Option<f64>,
    headings: usize,
    print_request: bool,
    json: bool,
) -> anyhow::Result<()> {
    let req: PerceivabilityRequest = match &request {
        Some(p) => read_json(p, "perceivability request")?,
        None => match robot {
            ThesisRobot::SingleIntegrator => PerceivabilityRequest::fig_5_3(
                RobotWire::SingleIntegrator { u_max_m_s: 2.0 },
                nodes_per_m.unwrap_or(8.0),
                headings,
            ),
            ThesisRobot::DubinsBoat => PerceivabilityRequest::fig_5_3(
                RobotWire::DubinsBoat {
                    speed_m_s: 2.0,
                    omega_max_rad_s: 1.0,
                },
                nodes_per_m.unwrap_or(4.0),
                headings,
            ),
        },
    };
    if print_request {
        return print_json(&req);
    }
    let answer = req
        .validate()
        .and_then(|problem| solve_perceivability(&problem, req.start_state()));
    match answer {
        Ok(view) if json => print_json(&view),
        Ok(view) => {
            print!("{}", preflight::perceivability_summary(&req, &view));
            Ok(())
        }
        Err(e) => refuse(json, e.field(), e.to_string()),
    }
}

fn dwell(
    request: Option<PathBuf>,
    plot: Option<PathBuf>,
    print_request: bool,
    json: bool,
) -> anyhow::Result<()> {
    let req: DwellRequest = match &request {
        Some(p) => read_json(p, "dwell request")?,
        None => DwellRequest::thesis(),
    };
    if print_request {
        return print_json(&req);
    }
    let view = match requests::dwell(&req) {
        Ok(v) => v,
        Err(e) => return refuse(json, requests::model_field(&e), e.to_string()),
    };
    if let Some(path) = &plot {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        plot_pareto_front(path, &view, req.start_clarity)
            .with_context(|| format!("writing the plot {}", path.display()))?;
    }
    if json {
        print_json(&view)?;
    } else {
        print!("{}", preflight::dwell_summary(&req, &view));
        if let Some(path) = &plot {
            println!("plot: {}", path.display());
        }
    }
    Ok(())
}

fn feasibility(spec: Option<PathBuf>, scenario: &str, json: bool) -> anyhow::Result<()> {
    let spec: MissionSpec = match &spec {
        Some(p) => read_json(p, "mission spec")?,
        None => Scenario::preset(scenario)?.mission_spec(
            1,
            FleetConfig::default().separation,
            ClockSpec::Lockstep { deadline_s: 30.0 },
        ),
    };
    let report = spec
        .validate()
        .and_then(|_| spec.grid(DEFAULT_MEMORY_BUDGET, FILTER_COPIES))
        .and_then(|grid| feasibility::report(&spec, &grid));
    match report {
        Ok(r) if json => print_json(&r),
        Ok(r) => {
            print!("{}", preflight::feasibility_summary(&spec.name, &r));
            Ok(())
        }
        Err(e) => refuse(json, &e.field, e.message),
    }
}

/// `estimate`: the spec and the readings in, the posterior out. Errors name the file, and for the
/// readings the line and column.
fn estimate(
    spec_path: &Path,
    readings: &Path,
    out: &Path,
    method: Option<Assimilation>,
) -> anyhow::Result<()> {
    let spec: MissionSpec = read_json(spec_path, "mission spec")?;
    let method = method.unwrap_or(spec.assimilation);
    let csv = std::fs::read_to_string(readings)
        .with_context(|| format!("reading {}", readings.display()))?;
    let posterior = estimate::estimate(&spec, &csv, method).map_err(|e| match e {
        EstimateError::Csv(e) => anyhow::anyhow!("{}: {e}", readings.display()),
        e => anyhow::anyhow!("{}: {e}", spec_path.display()),
    })?;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let json = serde_json::to_string(&posterior)?;
    std::fs::write(out, json + "\n").with_context(|| format!("writing {}", out.display()))?;
    let g = &posterior.grid;
    println!(
        "wrote {}: the {} posterior at t = {} s on {} x {} nodes",
        out.display(),
        method.name(),
        posterior.time_s,
        g.nx,
        g.ny
    );
    Ok(())
}

/// A progress bar over mission steps showing the wall time left (from the steps' rate so far),
/// simulated time and the speed-up over real time.
fn progress(steps: usize, label: &str, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(steps as u64);
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} steps, {eta} left; {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_prefix(label.to_string());
    bar
}

fn tick(bar: &ProgressBar, f: &Frame<'_>) {
    bar.set_position(f.step as u64);
    let wall = f.elapsed.as_secs_f64().max(1e-9);
    bar.set_message(format!(
        "t = {:.1} min, {:.0}x real time, mean clarity {:.3}",
        f.record.t / 60.0,
        f.record.t / wall,
        f.record.mean_clarity
    ));
}

fn run_one(
    scenario: &Scenario,
    options: &RunOptions,
    record: Option<&PathBuf>,
    label: &str,
    quiet: bool,
) -> anyhow::Result<RunReport> {
    let steps = (options.duration / scenario.sample_period).round() as usize;
    let bar = progress(steps, label, quiet);
    let mut recorder = match record {
        Some(p) => {
            if let Some(dir) = p.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("creating {}", dir.display()))?;
            }
            Some(
                Recorder::create(p, "clarity-sim")
                    .with_context(|| format!("creating the recording {}", p.display()))?,
            )
        }
        None => None,
    };
    let mut observer = |f: &Frame<'_>| -> Result<(), ObserverError> {
        tick(&bar, f);
        match &mut recorder {
            Some(r) => r.observe(f),
            None => Ok(()),
        }
    };
    let report = runner::run(scenario, options, &mut observer)?;
    bar.finish_and_clear();
    Ok(report)
}

fn print_summary(r: &RunReport) {
    let m = &r.summary;
    println!(
        "{} x{} on {}, {} assimilation{}: time-averaged mean clarity {:.3}, final {:.3}; time-averaged RMSE {:.3} m/s, final {:.3}; \
         {} commits, {} holds, {} refused; {} steps refused by the filter; closest approach {:.1} m; wall {:.2} s (filter {:.2}, agents {:.2}, world {:.2})",
        r.options.controller.name(),
        r.options.agents,
        r.scenario.name,
        r.scenario.assimilation.name(),
        if r.scenario.assimilation == clarity_server::model::estimator::Assimilation::White {
            " (over-confident off the grid)"
        } else {
            ""
        },
        m.time_avg_mean_clarity,
        m.final_mean_clarity,
        m.time_avg_rmse,
        m.final_rmse,
        m.commits,
        m.holds,
        m.refused,
        m.steps_refused,
        m.min_separation,
        m.wall_s,
        m.filter_s,
        m.agents_s,
        m.world_s
    );
}

/// The server's memory budgets for `spec`: none past the defaults when its filter fits them;
/// otherwise `--mission-budget` (and `--memory-budget` if need be) of what it takes, once this
/// machine is seen to have that much memory available (a large domain on tiles).
fn budget_args(spec: &clarity_server::api::MissionSpec) -> anyhow::Result<Vec<String>> {
    use clarity_server::http::runtime::DEFAULT_TOTAL_BUDGET;
    use clarity_server::model::estimator::DEFAULT_MEMORY_BUDGET;
    let grid = spec
        .grid(u64::MAX, FILTER_COPIES)
        .map_err(|e| anyhow::anyhow!("the scenario's grid: {}", e.message))?;
    let need = u64::try_from(spec.memory_bytes(&grid, FILTER_COPIES)).unwrap_or(u64::MAX);
    if need <= DEFAULT_MEMORY_BUDGET {
        return Ok(Vec::new());
    }
    let gb = |b: u64| b as f64 / 1e9;
    if let Some(available) = available_memory() {
        anyhow::ensure!(
            need < available,
            "the scenario's filter needs {:.1} GB (with the two copies kept for late readings) and \
             this machine has {:.1} GB available",
            gb(need),
            gb(available)
        );
    }
    eprintln!(
        "the scenario's filter needs {:.1} GB: the server gets --mission-budget {need}",
        gb(need)
    );
    let mut args = vec!["--mission-budget".to_string(), need.to_string()];
    if need > DEFAULT_TOTAL_BUDGET {
        args.extend(["--memory-budget".to_string(), need.to_string()]);
    }
    Ok(args)
}

/// Bytes of memory available (Linux's `MemAvailable`), when known.
fn available_memory() -> Option<u64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let kb: u64 = info
        .lines()
        .find_map(|l| l.strip_prefix("MemAvailable:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb * 1024)
}

/// `demo`: the server, the mission and the fleet on this machine until Ctrl-C (or the mission's end
/// with `--until-finished`).
fn demo(args: DemoArgs) -> anyhow::Result<()> {
    let DemoArgs {
        scenario,
        bind,
        agents,
        controller,
        speedup,
        lockstep,
        seed,
        server_bin,
        until_finished,
        assimilation,
    } = args;
    if !(speedup.is_finite() && speedup > 0.0) {
        anyhow::bail!("--speedup must be a positive number, got {speedup}");
    }
    anyhow::ensure!(agents >= 1, "--agents must be at least 1");
    let server_bin = match server_bin {
        Some(p) => p,
        None => clarity_sim::launch::sibling_binary("clarity-server")?,
    };
    clarity_sim::launch::sibling_binary("clarity-agent")?;
    eprintln!("preparing the {scenario} scenario ...");
    let mut scenario = Scenario::preset(&scenario)?;
    scenario.assimilation = assimilation;
    let (stop_tx, stop_rx) = std::sync::mpsc::channel::<()>();
    ctrlc::set_handler(move || {
        let _ = stop_tx.send(());
    })?;
    let clock = if lockstep {
        ClockSpec::Lockstep { deadline_s: 30.0 }
    } else {
        ClockSpec::Accelerated { factor: speedup }
    };
    let separation = FleetConfig::default().separation;
    let mut server_args = vec!["--bind".to_string(), bind.to_string()];
    server_args.extend(budget_args(
        &scenario.mission_spec(seed, separation, clock),
    )?);
    let mut server =
        ServerProcess::start(&server_bin, &server_args, false).context("starting the server")?;
    let admin = server.admin()?;
    let mission = admin.create_mission(&scenario, seed, separation, clock)?;
    admin.launch_fleet(mission.id, agents, controller)?;
    let launched = std::time::Instant::now();
    println!();
    println!(
        "Clarity demo: {} drones ({}) over the {} scenario, {} assimilation",
        agents,
        controller.name(),
        scenario.name,
        scenario.assimilation.name()
    );
    println!("  dashboard:   {}/?mission={}", server.url, mission.id);
    println!("  admin token: {}", server.admin_token);
    println!(
        "  API:         {}/api/missions/{}  (server/docs/api.md)",
        server.url, mission.id
    );
    println!("Ctrl-C stops the server and the fleet.");
    let mut finished = false;
    loop {
        match stop_rx.recv_timeout(Duration::from_millis(500)) {
            Ok(()) | Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                if let Some(status) = server.try_wait()? {
                    anyhow::bail!("the server exited: {status}");
                }
                if finished {
                    continue;
                }
                // A poll that fails (the server busy for a moment) is tried again; a server that
                // died is caught above.
                let Ok(view) = admin.get::<clarity_server::api::MissionView>(&format!(
                    "/api/missions/{}",
                    mission.id
                )) else {
                    continue;
                };
                if view.status == clarity_server::api::MissionStatus::Finished {
                    finished = true;
                    println!(
                        "mission {} finished at step {}, {:.2} s of wall time after the launch",
                        mission.id,
                        view.step,
                        launched.elapsed().as_secs_f64()
                    );
                    if until_finished {
                        break;
                    }
                    println!(
                        "The dashboard still shows it (replay, downloads); Ctrl-C stops the server."
                    );
                }
            }
        }
    }
    eprintln!("stopping the server and the fleet ...");
    let status = server.stop(Duration::from_secs(15))?;
    eprintln!("server stopped ({status})");
    Ok(())
}

/// Every option that takes a value also takes a negative number (`--duration -5`), so that the
/// option's own check answers instead of clap's "unexpected argument '-5'".
fn negative_numbers_are_values(cmd: clap::Command) -> clap::Command {
    cmd.mut_args(|a| {
        let takes = a.get_action().takes_values();
        a.allow_negative_numbers(takes)
    })
    .mut_subcommands(negative_numbers_are_values)
}

fn main() -> ExitCode {
    let matches = negative_numbers_are_values(Cli::command()).get_matches();
    let cli = Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    // A user's mistake is one plain line (`{:#}`: the error and its causes). Returned from main,
    // anyhow would print it with `{:?}` and, when RUST_BACKTRACE is set, a backtrace: those are
    // for panics.
    match command(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            use std::io::Write;
            let _ = writeln!(std::io::stderr(), "error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn command(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Run(args) => run(args),
        Command::Compare(args) => compare(args),
        Command::Demo(args) => demo(args),
        Command::Estimate(a) => estimate(&a.spec, &a.readings, &a.out, a.method),
        Command::Perceivability(a) => perceivability(
            a.request,
            a.robot,
            a.nodes_per_m,
            a.headings,
            a.print_request,
            a.json,
        ),
        Command::Dwell(a) => dwell(a.request, a.plot, a.print_request, a.json),
        Command::Feasibility(a) => feasibility(a.spec, &a.scenario, a.json),
        Command::FitKernel(a) => fit_kernel(
            &a.file,
            a.max_lag_hours,
            a.max_lag_km,
            a.pairs,
            a.seed,
            a.placement.as_deref(),
        ),
    }
}

/// `run`: one headless mission, its summary, and the files asked for.
fn run(args: RunArgs) -> anyhow::Result<()> {
    let RunArgs {
        mission,
        agents,
        controller,
        out,
        record,
    } = args;
    let scenario = mission.scenario()?;
    let options = RunOptions {
        agents: agents.unwrap_or(scenario.agents),
        controller,
        duration: mission.duration.unwrap_or(scenario.duration),
        seed: mission.seed,
        fleet: FleetConfig {
            readings_on_grid: mission.readings_on_grid,
            ..Default::default()
        },
    };
    anyhow::ensure!(options.agents >= 1, "--agents must be at least 1");
    // Before the run, so that a folder that cannot be made does not waste it.
    if let Some(dir) = &out {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("creating the output folder {}", dir.display()))?;
    }
    let m = &scenario.model;
    eprintln!(
        "scenario {}: {}, σ = {:.2} m/s, ℓ_t = {:.1} min, ℓ_s = {:.2} km (kernel from {})",
        scenario.name,
        KernelPair::of(&m.temporal, &m.spatial),
        m.temporal.sigma(),
        m.temporal.lengthscale() / 60.0,
        m.spatial.lengthscale() / 1000.0,
        scenario.kernel_source
    );
    let report = run_one(
        &scenario,
        &options,
        record.as_ref(),
        controller.name(),
        mission.quiet,
    )?;
    print_summary(&report);
    if let Some(dir) = out {
        report
            .write(&dir)
            .with_context(|| format!("writing {}", dir.display()))?;
        println!("wrote {}", dir.display());
    }
    if let Some(p) = record {
        println!(
            "recorded {} (open with `rerun {}`)",
            p.display(),
            p.display()
        );
    }
    Ok(())
}

/// `compare`: every controller and fleet size on each scenario, a Markdown table and plots per
/// scenario, and each run's report.
fn compare(args: CompareArgs) -> anyhow::Result<()> {
    let CompareArgs {
        scenarios,
        agents,
        controllers,
        duration,
        seed,
        readings_on_grid,
        assimilation,
        out,
        quiet,
    } = args;
    let duration = checked_duration(duration)?;
    anyhow::ensure!(
        !agents.is_empty() && agents.iter().all(|n| *n >= 1),
        "--agents must list fleet sizes of at least 1, got {agents:?}"
    );
    std::fs::create_dir_all(&out)
        .with_context(|| format!("creating the output folder {}", out.display()))?;
    let mut markdown = String::new();
    for name in &scenarios {
        let mut scenario = Scenario::preset(name)?;
        scenario.assimilation = assimilation;
        let mut reports = Vec::new();
        for &n in &agents {
            for &c in &controllers {
                let options = RunOptions {
                    agents: n,
                    controller: c,
                    duration: duration.unwrap_or(scenario.duration),
                    seed,
                    fleet: FleetConfig {
                        readings_on_grid,
                        ..Default::default()
                    },
                };
                let label = format!("{name} {} x{n}", c.name());
                let report = run_one(&scenario, &options, None, &label, quiet)?;
                let dir = out.join(format!("{name}_{}_{n}", c.name()));
                report
                    .write(&dir)
                    .with_context(|| format!("writing {}", dir.display()))?;
                reports.push(report);
            }
        }
        let refs: Vec<&RunReport> = reports.iter().collect();
        let table = markdown_table(&refs);
        let section = format!(
            "## {name} (kernel: {}, {}; {} assimilation)\n\n{table}\n",
            KernelPair::of(&scenario.model.temporal, &scenario.model.spatial),
            scenario.kernel_source,
            scenario.assimilation.name()
        );
        println!("{section}");
        markdown.push_str(&section);
        for p in plot_comparison(&out, name, &refs)? {
            println!("plot: {}", p.display());
        }
    }
    let table = out.join("comparison.md");
    std::fs::write(&table, markdown).with_context(|| format!("writing {}", table.display()))?;
    Ok(())
}

/// `fit-kernel`: the table of every pair's fit, the best, and the pair a mission built from the
/// file flies (the 10 % rule of [`preferred`]) with the reason.
fn fit_kernel(
    file: &Path,
    max_lag_hours: Option<f64>,
    max_lag_km: Option<f64>,
    pairs: usize,
    seed: u64,
    placement: Option<&[f64]>,
) -> anyhow::Result<()> {
    for (flag, v) in [
        ("--max-lag-hours", max_lag_hours),
        ("--max-lag-km", max_lag_km),
    ] {
        if let Some(v) = v {
            anyhow::ensure!(
                v.is_finite() && v > 0.0,
                "{flag} must be a number > 0, got {v}"
            );
        }
    }
    for (name, v) in ["SPATIAL", "TIME"]
        .iter()
        .zip(placement.unwrap_or_default())
    {
        anyhow::ensure!(
            v.is_finite() && *v > 0.0,
            "--placement {name} must be a number > 0, got {v}"
        );
    }
    anyhow::ensure!(pairs >= 1, "--pairs must be at least 1");
    let data = WindDataset::open(file)?;
    let span = |c: &[f64]| c[c.len() - 1] - c[0];
    let max_t = max_lag_hours.map_or(span(&data.times) / 3.0, |h| h * 3600.0);
    let max_s = max_lag_km.map_or(span(&data.x).min(span(&data.y)) / 3.0, |k| k * 1000.0);
    let v = EmpiricalVariogram::from_dataset(&data, max_t, max_s, (12, 12), pairs, seed);
    println!("{}", data.description);
    println!(
        "variogram: lags up to {:.1} h and {:.1} km, {pairs} pairs\n",
        max_t / 3600.0,
        max_s / 1000.0
    );
    let fits = fit_all(&v);
    print_fits(&fits, placement);
    print_choice(file, &data, &fits)
}

/// The table of every pair's fit, with the lengthscales on the mission when a placement is given.
fn print_fits(fits: &[clarity_sim::variogram::KernelFit], placement: Option<&[f64]>) {
    println!(
        "| temporal | spatial | σ (m/s) | ℓ_t | ℓ_s | residual |{}",
        if placement.is_some() {
            " ℓ_t mission | ℓ_s mission |"
        } else {
            ""
        }
    );
    println!(
        "|---|---|---|---|---|---|{}",
        if placement.is_some() { "---|---|" } else { "" }
    );
    for f in fits {
        let mission = placement.map_or(String::new(), |p| {
            format!(
                " {:.1} min | {:.2} km |",
                f.temporal.lengthscale() / p[1] / 60.0,
                f.spatial.lengthscale() / p[0] / 1000.0
            )
        });
        println!(
            "| {} | {} | {:.3} | {:.2} h | {:.1} km | {:.4} |{mission}",
            KernelName::Temporal(f.temporal.smoothness()),
            KernelName::Spatial(f.spatial.shape()),
            f.temporal.sigma(),
            f.temporal.lengthscale() / 3600.0,
            f.spatial.lengthscale() / 1000.0,
            f.residual,
        );
    }
}

/// The best pair, the one a mission built from the file flies, and why.
fn print_choice(
    file: &Path,
    data: &WindDataset,
    fits: &[clarity_sim::variogram::KernelFit],
) -> anyhow::Result<()> {
    let Some((chosen, why)) = preferred(fits) else {
        anyhow::bail!("no kernel pair could be fitted to {}", file.display());
    };
    let best = &fits[0];
    println!("\nbest: {} (residual {:.4})", best.name(), best.residual);
    let half = KernelName::Temporal(clarity_server::model::kernel::Matern::Half);
    match why {
        Preference::BestIsHalf => println!(
            "a mission built from this file (`run --data`, the demo) flies it: its temporal \
             kernel is {half}, the cheapest to filter"
        ),
        Preference::HalfWithinTenPercent => {
            let order = best.temporal.smoothness().order();
            println!(
                "a mission built from this file (`run --data`, the demo) flies {} instead \
                 (residual {:.4}, {:.1} % above the best): a pair with a {half} temporal kernel is \
                 preferred when it fits within 10 % of the best, because its filter keeps one \
                 state per grid node instead of {order} ({}× less filter work, server/docs/math.md §3)",
                chosen.name(),
                chosen.residual,
                100.0 * (chosen.residual / best.residual - 1.0),
                order * order
            );
        }
        Preference::Best => println!(
            "a mission built from this file (`run --data`, the demo) flies it too: no pair with a \
             {half} temporal kernel (4-9× less filter work, server/docs/math.md §3) fits within 10 % of it"
        ),
    }
    // Scenarios fit with their own sample (scenario::fit_dataset): close residuals may rank
    // otherwise than in this table.
    if let Some(own) = clarity_sim::scenario::fit_dataset(data)
        && own.name() != chosen.name()
    {
        println!(
            "(`run --data` fits its own sample, 400 000 pairs at the default lags, and by the same \
             rule flies {})",
            own.name()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every option and positional argument of every subcommand, with its help text.
    fn undocumented(cmd: &clap::Command, path: &str, out: &mut Vec<String>) {
        for a in cmd.get_arguments() {
            let help = a.get_help().map(|h| h.to_string()).unwrap_or_default();
            if help.trim().is_empty() {
                out.push(format!("{path} {}", a.get_id()));
            }
        }
        for sub in cmd.get_subcommands() {
            if sub
                .get_about()
                .is_none_or(|h| h.to_string().trim().is_empty())
            {
                out.push(format!("{path} {} (no about)", sub.get_name()));
            }
            undocumented(sub, &format!("{path} {}", sub.get_name()), out);
        }
    }

    #[test]
    fn the_demo_gives_the_server_the_budget_a_large_scenario_needs() {
        let clock = ClockSpec::Lockstep { deadline_s: 30.0 };
        let thesis = Scenario::thesis().mission_spec(1, 50.0, clock);
        assert!(budget_args(&thesis).unwrap().is_empty());
        let large = Scenario::preset("large")
            .unwrap()
            .mission_spec(1, 50.0, clock);
        let grid = large.grid(u64::MAX, FILTER_COPIES).unwrap();
        let need = large.memory_bytes(&grid, FILTER_COPIES).to_string();
        match budget_args(&large) {
            Ok(args) => assert_eq!(args, ["--mission-budget", &need, "--memory-budget", &need]),
            // A machine without the 13.2 GB is told so before anything starts.
            Err(e) => assert!(e.to_string().contains("GB available"), "{e}"),
        }
    }

    #[test]
    fn every_option_of_every_subcommand_has_a_help_text() {
        let cmd = Cli::command();
        cmd.clone().debug_assert();
        let mut missing = Vec::new();
        undocumented(&cmd, "clarity-sim", &mut missing);
        assert!(missing.is_empty(), "no help text: {missing:?}");
    }

    #[test]
    fn negative_numbers_are_read_as_values() {
        let cmd = negative_numbers_are_values(Cli::command());
        let m = cmd
            .try_get_matches_from(["clarity-sim", "run", "--duration", "-5"])
            .unwrap();
        let Command::Run(RunArgs { mission, .. }) = Cli::from_arg_matches(&m).unwrap().command
        else {
            panic!("not run");
        };
        assert_eq!(mission.duration, Some(-5.0));
        let err = checked_duration(mission.duration).unwrap_err().to_string();
        assert!(err.contains("--duration") && err.contains("-5"), "{err}");
    }
}
