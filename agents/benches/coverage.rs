//! Coverage controllers on the thesis mission (Ch. 5.2.5): 12.7 × 6.3 km at 320 × 160 m (40 × 40
//! cells), Matérn-1/2 in time and space, σ = 2.11 m/s, ℓ_t = 183 min, ℓ_s = 1.61 km, σ_m = 0.5 m/s,
//! ΔT = 5 s, u_max = 15 m/s, 10 agents.
//!
//! `*/new_map/K`: one mission step — a new clarity map arrives, and each of the 10 agents computes its
//! command (the controller re-derives everything that depends on the map: DCTs, W, TSD, φ). The
//! figure is per fleet step; divide by 10 for the time per agent step (printed after criterion).
//! `*/same_map/K`: one more command on a map already prepared (what each step of a gatekeeper
//! rollout costs). `agent_step/*`: one gatekeeper iteration (T_H = 60 s at dt = 5 s, N = 10) with the
//! controller as its nominal policy, on a new map.

use clarity_agents::backup::HoverSingle;
use clarity_agents::coverage::direct::{Deficit, DirectConfig, DirectController};
use clarity_agents::coverage::ergodic::{ErgodicConfig, ErgodicController, VisitHistory};
use clarity_agents::coverage::policy::CoveragePolicy;
use clarity_agents::coverage::{
    ClarityView, CoverageController, CoverageMaps, FleetContext, SafeCommand,
};
use clarity_agents::gatekeeper::{Gatekeeper, GatekeeperConfig, RobustMargins};
use clarity_agents::model::SingleIntegrator;
use clarity_agents::safe_set::{
    Boundary, CircularZone, Geofence, PolygonZone, SafeRegion, ZoneGeometry,
};
use clarity_server::model::clarity::SensingModel;
use clarity_server::model::grid::Grid;
use clarity_server::thesis::{self, HEIGHT_M, SAMPLE_PERIOD_S, SPEED_M_S, TARGET_CLARITY, WIDTH_M};
use criterion::{Criterion, criterion_group};
use nalgebra::Vector2;
use std::hint::black_box;
use std::time::{Duration, Instant};

const AGENTS: usize = thesis::AGENTS;

fn sensing() -> SensingModel {
    thesis::sensing_model()
}

fn grid() -> Grid {
    thesis::grid()
}

/// Two clarity maps mid-mission (prior 0.18 far from the agents, higher near their tracks).
fn clarity_maps(grid: &Grid, positions: &[Vector2<f64>]) -> [Vec<f64>; 2] {
    let s = sensing();
    let mk = |shift: f64| -> Vec<f64> {
        grid.points()
            .iter()
            .map(|p| {
                let gain: f64 = positions
                    .iter()
                    .map(|r| s.spatial().correlation([r.x + shift, r.y], *p))
                    .sum();
                (s.prior_clarity() + 0.6 * gain.min(1.0)).min(0.95)
            })
            .collect()
    };
    [mk(0.0), mk(150.0)]
}

fn positions() -> Vec<Vector2<f64>> {
    (0..AGENTS)
        .map(|i| {
            let a = i as f64 / AGENTS as f64;
            Vector2::new(600.0 + 11_500.0 * a, 800.0 + 4_700.0 * ((7.0 * a) % 1.0))
        })
        .collect()
}

fn direct(grid: &Grid, modes: usize) -> DirectController {
    DirectController::new(
        sensing(),
        grid,
        DirectConfig {
            u_max: SPEED_M_S,
            modes,
            sobolev_length: None,
            boundary_time: 5.0,
            deficit: Deficit::OneSided,
        },
    )
    .expect("direct controller")
}

fn ergodic(grid: &Grid, modes: usize) -> ErgodicController {
    ErgodicController::new(
        sensing(),
        grid,
        ErgodicConfig {
            u_max: SPEED_M_S,
            modes,
            sobolev_length: None,
            boundary_time: 5.0,
            unreachable_factor: 2.0,
        },
    )
    .expect("ergodic controller")
}

struct Scenario {
    grid: Grid,
    maps: [Vec<f64>; 2],
    target: Vec<f64>,
    positions: Vec<Vector2<f64>>,
}

impl Scenario {
    fn new() -> Self {
        let grid = grid();
        let positions = positions();
        let maps = clarity_maps(&grid, &positions);
        let target = vec![TARGET_CLARITY; grid.len()];
        Self {
            grid,
            maps,
            target,
            positions,
        }
    }
    fn view(&self, k: usize) -> CoverageMaps<'_> {
        CoverageMaps::new(
            ClarityView::new("clarity", &self.grid, &self.maps[k % 2]).expect("map"),
            ClarityView::new("target clarity", &self.grid, &self.target).expect("target"),
        )
        .expect("maps")
    }
}

/// One fleet step on a new map: every agent's controller sees map `k` for the first time.
fn fleet_step<C: CoverageController>(
    sc: &Scenario,
    ctls: &mut [C],
    history: Option<&VisitHistory>,
    k: usize,
) -> Vector2<f64> {
    let maps = sc.view(k);
    let mut acc = Vector2::zeros();
    for (i, (c, p)) in ctls.iter_mut().zip(&sc.positions).enumerate() {
        let fleet = FleetContext::new(i, AGENTS, history).expect("fleet");
        acc += c.command(k as f64 * SAMPLE_PERIOD_S, *p, &maps, &fleet);
    }
    acc
}

fn history(basis: &clarity_agents::coverage::CosineBasis, sc: &Scenario) -> VisitHistory {
    let mut h = VisitHistory::new(basis, None).expect("history");
    for k in 0..100 {
        let ps: Vec<Vector2<f64>> = sc
            .positions
            .iter()
            .map(|p| p + Vector2::new(10.0 * k as f64, 0.0))
            .collect();
        h.record(&ps, SAMPLE_PERIOD_S);
    }
    h
}

fn bench(c: &mut Criterion) {
    let sc = Scenario::new();
    for modes in [20, 40] {
        let mut ds: Vec<_> = (0..AGENTS).map(|_| direct(&sc.grid, modes)).collect();
        let mut k = 0;
        c.bench_function(&format!("direct/new_map/{modes}"), |b| {
            b.iter(|| {
                k += 1;
                black_box(fleet_step(&sc, &mut ds, None, k))
            })
        });
        let maps = sc.view(0);
        let fleet = FleetContext::single();
        c.bench_function(&format!("direct/same_map/{modes}"), |b| {
            b.iter(|| black_box(ds[0].command(0.0, sc.positions[0], &maps, &fleet)))
        });

        let mut es: Vec<_> = (0..AGENTS).map(|_| ergodic(&sc.grid, modes)).collect();
        let hist = history(es[0].basis(), &sc);
        c.bench_function(&format!("ergodic/new_map/{modes}"), |b| {
            b.iter(|| {
                k += 1;
                black_box(fleet_step(&sc, &mut es, Some(&hist), k))
            })
        });
        let fleet = FleetContext::new(0, AGENTS, Some(&hist)).expect("fleet");
        c.bench_function(&format!("ergodic/same_map/{modes}"), |b| {
            b.iter(|| black_box(es[0].command(0.0, sc.positions[0], &maps, &fleet)))
        });
    }

    // One gatekeeper iteration with the coverage controller as nominal (on a new map each time).
    let model = SingleIntegrator::new(SPEED_M_S).expect("model");
    let cfg = GatekeeperConfig {
        horizon: 60.0,
        backup_horizon: 5.0,
        dt: 5.0,
        candidates: 10,
        margins: RobustMargins::new(10.0, 5.0).expect("margins"),
        separation: 50.0,
    };
    let region = SafeRegion::new(Boundary::Rectangle(
        Geofence::new(Vector2::zeros(), Vector2::new(WIDTH_M, HEIGHT_M)).expect("geofence"),
    ));
    let mut gk = Gatekeeper::new(
        model.clone(),
        HoverSingle::new(&model).expect("backup"),
        cfg,
    )
    .expect("gatekeeper");
    let mut d = direct(&sc.grid, 20);
    let mut k = 0;
    c.bench_function("agent_step/direct/20", |b| {
        b.iter(|| {
            k += 1;
            let mut pol =
                CoveragePolicy::new(&model, &mut d, sc.view(k), FleetContext::single(), 1.0)
                    .expect("policy");
            black_box(
                gk.step(0.0, sc.positions[0], &mut pol, &region, &[])
                    .decision,
            )
        })
    });
    let mut e = ergodic(&sc.grid, 20);
    let hist = history(e.basis(), &sc);
    c.bench_function("agent_step/ergodic/20", |b| {
        b.iter(|| {
            k += 1;
            let fleet = FleetContext::new(0, AGENTS, Some(&hist)).expect("fleet");
            let mut pol =
                CoveragePolicy::new(&model, &mut e, sc.view(k), fleet, 1.0).expect("policy");
            black_box(
                gk.step(0.0, sc.positions[0], &mut pol, &region, &[])
                    .decision,
            )
        })
    });
}

/// One safe command next to a wall and a circular and a polygonal zone (the demo's region): the
/// closed-form QP of `coverage::guard`.
fn bench_safe_command(c: &mut Criterion) {
    let region = SafeRegion::new(Boundary::Rectangle(
        Geofence::new(Vector2::zeros(), Vector2::new(WIDTH_M, HEIGHT_M)).expect("geofence"),
    ))
    .with_zone(ZoneGeometry::Circle(
        CircularZone::new(Vector2::new(6_000.0, 3_000.0), 500.0).expect("circle"),
    ))
    .with_zone(ZoneGeometry::Polygon(
        PolygonZone::new(vec![
            Vector2::new(5_000.0, 2_000.0),
            Vector2::new(5_400.0, 2_000.0),
            Vector2::new(5_400.0, 2_400.0),
        ])
        .expect("polygon"),
    ));
    let mut guard = SafeCommand::new(region, 13.3, 5.0).expect("guard");
    // Between the circle and the polygon, 20 m from each, asked to fly between them.
    let p = Vector2::new(5_420.0, 2_480.0);
    c.bench_function("safe_command/two_zones", |b| {
        b.iter(|| black_box(guard.apply(0.0, black_box(p), Vector2::new(10.0, 11.0), 15.0)))
    });
    let p = Vector2::new(20.0, 3_000.0);
    c.bench_function("safe_command/wall", |b| {
        b.iter(|| black_box(guard.apply(0.0, black_box(p), Vector2::new(-10.0, 11.0), 15.0)))
    });
}

/// Median time per agent step on a new map, measured directly, for the summary line.
fn per_agent_summary() {
    let sc = Scenario::new();
    fn median(mut f: impl FnMut(usize)) -> Duration {
        let mut ts: Vec<Duration> = (0..200)
            .map(|k| {
                let t = Instant::now();
                f(k);
                t.elapsed()
            })
            .collect();
        ts.sort();
        ts[ts.len() / 2] / AGENTS as u32
    }
    for modes in [20, 40] {
        let mut ds: Vec<_> = (0..AGENTS).map(|_| direct(&sc.grid, modes)).collect();
        let sd = &sc;
        let td = median(|k| {
            black_box(fleet_step(sd, &mut ds, None, k));
        });
        let mut es: Vec<_> = (0..AGENTS).map(|_| ergodic(&sc.grid, modes)).collect();
        let hist = history(es[0].basis(), &sc);
        let te = median(|k| {
            black_box(fleet_step(sd, &mut es, Some(&hist), k));
        });
        println!(
            "per agent step, new map, K = {modes}: direct {:.1} µs, ergodic {:.1} µs (target ≤ 500 µs)",
            td.as_secs_f64() * 1e6,
            te.as_secs_f64() * 1e6
        );
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2));
    targets = bench, bench_safe_command
}

fn main() {
    benches();
    Criterion::default().configure_from_args().final_summary();
    per_agent_summary();
}
