//! How each assimilation compares with the exact GP off the grid (server/docs/estimator.md, the
//! pessimism table): drones flying straight lines across the thesis grid, or one drone hovering
//! between four grid points, measure a field drawn from the model itself; the filter's variance is
//! compared with the exact dense batch GP over all measurements at every grid point and at random
//! off-grid points.
//!
//! `cargo run --release -p clarity-server --example offgrid_accuracy [METHOD] [mission]`: `mission`
//! flies the whole 2 h thesis mission (10 drones, 14 400 readings; the dense oracle then needs
//! about 5 GB and some minutes) instead of the three short flights; `trail` flies drones one
//! behind the other on one line, 30, 120 or 300 s apart (server/docs/estimator.md, "Places read
//! again after their clones are gone").
//!
//! `... offgrid_accuracy certificate [mission|trail]`: instead of comparing, checks on the same flights
//! whether the conservative assimilation's model of the residuals dominates the truth
//! ([`Estimator::conditioning_certificate`]; server/docs/estimator.md, "When the default is
//! provably conservative"). For the whole mission it needs about 3.5 GB and some minutes.
//!
//! `... offgrid_accuracy run DIR`: scores a logged run (`clarity-sim run --out DIR`: its
//! `spec.json` and `readings.csv`) the same way, on the run's own grid, kernel and trajectories:
//! the white and conservative filters against the exact dense batch GP over every reading, at the
//! grid points at the last reading's time (the whole 2 h thesis mission: about 5 GB, some minutes).

#[path = "../tests/common/batch_gp.rs"]
mod batch_gp;

use std::path::Path;
use std::time::Instant;

use batch_gp::{Kernel, Space, Time};
use clarity_server::model::estimator::{Assimilation, Estimator, EstimatorConfig, Measurement};
use clarity_server::thesis::{self, SAMPLE_PERIOD_S, SPEED_M_S};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

const W: f64 = thesis::WIDTH_M;
const H: f64 = thesis::HEIGHT_M;

/// Drone k's position at time t: a straight line at 15 m/s reflected at the domain's edges.
fn drone(k: usize, drones: usize, t: f64) -> [f64; 2] {
    let heading = 0.35 + 2.4 * k as f64 / drones as f64;
    let start = [W * (k as f64 + 0.5) / drones as f64, H * 0.5];
    let fold = |x: f64, len: f64| {
        let m = x.rem_euclid(2.0 * len);
        if m > len { 2.0 * len - m } else { m }
    };
    [
        fold(start[0] + SPEED_M_S * t * heading.cos(), W),
        fold(start[1] + SPEED_M_S * t * heading.sin(), H),
    ]
}

/// The oracle's observations as one batch of the filter's readings.
fn measurements(obs: &[batch_gp::Obs]) -> Vec<Measurement> {
    obs.iter()
        .map(|o| Measurement {
            position: o.p,
            values: o.y.clone(),
        })
        .collect()
}

/// Assimilates the readings, one 5-s step of `drones` readings at a time.
fn fly(est: &mut Estimator, obs: &[batch_gp::Obs], drones: usize) {
    for (s, chunk) in obs.chunks(drones).enumerate() {
        est.assimilate(SAMPLE_PERIOD_S * (s + 1) as f64, &measurements(chunk))
            .unwrap();
    }
}

/// The run's readings, parsed from its `t,x,y,value0,…` CSV (the example trusts a file the
/// runner wrote, so a bad row is a panic naming it).
fn run_readings(path: &Path) -> Vec<batch_gp::Obs> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .enumerate()
        .skip(1)
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, line)| {
            let v: Vec<f64> = line
                .split(',')
                .map(|c| {
                    c.trim()
                        .parse()
                        .unwrap_or_else(|e| panic!("line {}: {c:?}: {e}", i + 1))
                })
                .collect();
            assert!(v.len() >= 4, "line {}: t,x,y and a value", i + 1);
            batch_gp::Obs {
                t: v[0],
                p: [v[1], v[2]],
                y: v[3..].to_vec(),
            }
        })
        .collect()
}

/// `run DIR`: the white and conservative filters on a logged run against the exact batch GP.
fn score_run(dir: &Path) {
    use clarity_server::api::MissionSpec;
    use clarity_server::model::kernel::{Matern, SpatialShape};
    let text = std::fs::read_to_string(dir.join("spec.json")).expect("the run's spec.json");
    let spec: MissionSpec = serde_json::from_str(&text).expect("a mission spec");
    let grid = spec.grid(u64::MAX, 1).expect("the run's grid");
    let model = spec.model;
    let oracle = Kernel {
        time: match model.temporal.smoothness() {
            Matern::Half => Time::M12,
            Matern::ThreeHalves => Time::M32,
            Matern::FiveHalves => Time::M52,
        },
        space: match model.spatial.shape() {
            SpatialShape::Matern12 => Space::M12,
            SpatialShape::Matern32 => Space::M32,
            SpatialShape::Matern52 => Space::M52,
            SpatialShape::SquaredExponential => Space::Se,
        },
        sigma: model.temporal.sigma(),
        ell_t: model.temporal.lengthscale(),
        ell_s: model.spatial.lengthscale(),
    };
    let obs = run_readings(&dir.join("readings.csv"));
    let t_end = obs.last().expect("the run has readings").t;
    let started = Instant::now();
    let post = batch_gp::posterior(&oracle, model.noise_std, &obs, t_end, grid.points());
    eprintln!("exact batch GP: {:.0} s", started.elapsed().as_secs_f64());
    println!(
        "| readings | assimilation | grid: mean excess | max excess | worst | points over-confident | step |"
    );
    println!("|---|---|---|---|---|---|---|");
    for assimilation in [Assimilation::White, Assimilation::Conservative] {
        let config = EstimatorConfig::for_model(&model, assimilation);
        let mut est = Estimator::new(grid.clone(), model, config, 0.0).unwrap();
        let started = Instant::now();
        let mut steps = 0;
        for batch in obs.chunk_by(|a, b| a.t == b.t) {
            est.assimilate(batch[0].t, &measurements(batch)).unwrap();
            steps += 1;
        }
        let step_ms = started.elapsed().as_secs_f64() * 1e3 / steps as f64;
        let rel: Vec<f64> = est
            .variance_map()
            .iter()
            .zip(&post.variance)
            .map(|(f, b)| (f - b) / b)
            .collect();
        // Where the excess is: its spread over the nodes, and the nodes most above exact.
        let mut order: Vec<usize> = (0..rel.len()).collect();
        order.sort_by(|a, b| rel[*a].total_cmp(&rel[*b]));
        let at = |q: f64| 100.0 * rel[order[((rel.len() - 1) as f64 * q) as usize]];
        eprintln!(
            "{}: excess at 10/50/90/99 % of the nodes {:+.1} / {:+.1} / {:+.1} / {:+.1} %",
            assimilation.name(),
            at(0.1),
            at(0.5),
            at(0.9),
            at(0.99)
        );
        let variance = est.variance_map();
        for &i in order.iter().rev().take(3) {
            eprintln!(
                "  node {i} at {:.0?} m: {:+.1} % (variance {:.4}, exact {:.4})",
                grid.points()[i],
                100.0 * rel[i],
                variance[i],
                post.variance[i]
            );
        }
        println!(
            "| {} | {} | {:+.1}% | {:+.1}% | {:+.1}% | {} of {} | {step_ms:.2} ms |",
            obs.len(),
            assimilation.name(),
            100.0 * rel.iter().sum::<f64>() / rel.len() as f64,
            100.0 * rel.iter().fold(f64::NEG_INFINITY, |a, r| a.max(*r)),
            100.0 * rel.iter().fold(f64::INFINITY, |a, r| a.min(*r)),
            rel.iter().filter(|r| **r < -1e-9).count(),
            rel.len(),
        );
    }
}

fn main() {
    if std::env::args().nth(1).as_deref() == Some("run") {
        let dir = std::env::args().nth(2).expect("run DIR");
        return score_run(Path::new(&dir));
    }
    let (sigma, ell_t, ell_s, noise) = (
        thesis::SIGMA_M_S,
        thesis::TEMPORAL_LENGTHSCALE_S,
        thesis::SPATIAL_LENGTHSCALE_M,
        thesis::NOISE_STD_M_S,
    );
    let grid = thesis::grid();
    let model = thesis::field_model();
    let oracle = Kernel {
        time: Time::M12,
        space: Space::M12,
        sigma,
        ell_t,
        ell_s,
    };
    let certificate = std::env::args().nth(1).as_deref() == Some("certificate");
    let methods: Vec<Assimilation> = match std::env::args().nth(1) {
        _ if certificate => vec![Assimilation::Conservative],
        Some(name) => vec![
            name.parse()
                .expect("exact, conservative, white or certificate"),
        ],
        None => vec![Assimilation::White, Assimilation::Conservative],
    };
    // (flight, drones, minutes, the trail's gap between drones in s)
    let flights: &[(&str, usize, usize, f64)] = match std::env::args().nth(2).as_deref() {
        Some("mission") => &[("lines", 10, 120, 0.0)],
        Some("trail") => &[
            ("trail", 10, 20, 30.0),
            ("trail", 10, 20, 120.0),
            ("trail", 10, 20, 300.0),
            ("trail", 3, 60, 30.0),
        ],
        Some(other) => panic!("unknown flight set {other:?} (mission, trail)"),
        None => &[
            ("lines", 10, 20, 0.0),
            ("lines", 3, 60, 0.0),
            ("hover", 1, 30, 0.0),
        ],
    };
    if certificate {
        println!(
            "| flight | drones | minutes | readings | κ | ν (power iteration) | Gershgorin bound | (κ − 1) D ⪰ S_× |"
        );
        println!("|---|---|---|---|---|---|---|---|");
    } else {
        println!(
            "| flight | drones | minutes | readings | assimilation | grid: mean excess | max excess | worst | points over-confident | off-grid points: mean excess | worst | worst direction | step |"
        );
        println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    }
    // Between grid points (20, 10), (21, 10), (20, 11), (21, 11).
    let hover = [317.5 * 20.9, 157.5 * 10.4];
    for &(shape, drones, minutes, gap) in flights {
        let flight = match shape {
            "trail" => format!("trail {gap:.0} s"),
            other => other.to_string(),
        };
        let steps = (minutes as f64 * 60.0 / SAMPLE_PERIOD_S) as usize;
        let mut rng = StdRng::seed_from_u64(7);
        let points: Vec<(f64, [f64; 2])> = (1..=steps)
            .flat_map(|s| {
                (0..drones).map(move |k| {
                    let t = SAMPLE_PERIOD_S * s as f64;
                    (
                        t,
                        match shape {
                            "hover" => hover,
                            // Each drone on the first one's line, `gap` s ahead of the one before it: every
                            // place is read again by each of them, `gap` s apart.
                            _ if gap > 0.0 => drone(0, drones, t + gap * k as f64),
                            _ => drone(k, drones, t),
                        },
                    )
                })
            })
            .collect();
        let mut normal = || rng.sample::<f64, _>(StandardNormal);
        let obs = batch_gp::sample_observations(&oracle, noise, &points, 2, &mut normal);
        if certificate {
            let config = EstimatorConfig {
                assimilation: Assimilation::Conservative,
                ..Default::default()
            };
            let mut est = Estimator::new(grid.clone(), model, config, 0.0).unwrap();
            est.record_conditioning().unwrap();
            fly(&mut est, &obs, drones);
            let started = Instant::now();
            let c = est.conditioning_certificate().unwrap();
            eprintln!("certificate: {:.1} s", started.elapsed().as_secs_f64());
            println!(
                "| {flight} | {drones} | {minutes} | {} | {} | {:.3} | {:.3} | {} |",
                c.readings,
                c.kappa,
                c.nu,
                c.row_sum,
                if c.certified { "yes" } else { "no" }
            );
            continue;
        }
        let t_end = SAMPLE_PERIOD_S * steps as f64;
        let mut rng = StdRng::seed_from_u64(11);
        let off_grid: Vec<[f64; 2]> = (0..400)
            .map(|_| [rng.random_range(0.0..W), rng.random_range(0.0..H)])
            .collect();
        let post = batch_gp::posterior(&oracle, noise, &obs, t_end, grid.points());
        // The exact posterior covariance of the grid field, factored, for the worst direction.
        let exact_cov = batch_gp::posterior_covariance(&oracle, noise, &obs, t_end, grid.points());
        let exact_chol = exact_cov
            .llt(faer::Side::Lower)
            .expect("the exact posterior covariance is positive definite");
        let post_off = batch_gp::posterior(&oracle, noise, &obs, t_end, &off_grid);
        for &assimilation in &methods {
            let config = EstimatorConfig {
                assimilation,
                ..Default::default()
            };
            let mut est = Estimator::new(grid.clone(), model, config, 0.0).unwrap();
            let started = Instant::now();
            fly(&mut est, &obs, drones);
            let step_ms = started.elapsed().as_secs_f64() * 1e3 / steps as f64;
            let rel: Vec<f64> = est
                .variance_map()
                .iter()
                .zip(&post.variance)
                .map(|(f, b)| (f - b) / b)
                .collect();
            let rel_off: Vec<f64> = off_grid
                .iter()
                .zip(&post_off.variance)
                .map(|(p, b)| (est.estimate_at(*p).unwrap().variance - b) / b)
                .collect();
            // min over every linear functional a of the grid field of aᵀP a / aᵀP_exact a − 1:
            // the smallest eigenvalue of L⁻¹ P L⁻ᵀ (P_exact = L Lᵀ), less one.
            let worst_direction = {
                use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
                let mut m = est.field_covariance();
                solve_lower_triangular_in_place(exact_chol.L(), m.as_mut(), faer::Par::rayon(0));
                let mut m = m.transpose().to_owned();
                solve_lower_triangular_in_place(exact_chol.L(), m.as_mut(), faer::Par::rayon(0));
                let sym =
                    faer::Mat::from_fn(m.nrows(), m.ncols(), |i, j| 0.5 * (m[(i, j)] + m[(j, i)]));
                let eig = sym
                    .self_adjoint_eigenvalues(faer::Side::Lower)
                    .expect("a symmetric matrix has eigenvalues");
                eig.iter().copied().fold(f64::INFINITY, f64::min) - 1.0
            };
            let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
            let worst = |v: &[f64]| v.iter().fold(f64::INFINITY, |a, r| a.min(*r));
            let over = rel.iter().chain(&rel_off).filter(|r| **r < -1e-9).count();
            println!(
                "| {flight} | {drones} | {minutes} | {} | {} | {:+.1}% | {:+.1}% | {:+.1}% | {over} of {} | {:+.1}% | {:+.1}% | {:+.1}% | {step_ms:.2} ms |",
                obs.len(),
                assimilation.name(),
                100.0 * mean(&rel),
                100.0 * rel.iter().fold(f64::NEG_INFINITY, |a, r| a.max(*r)),
                100.0 * worst(&rel),
                rel.len() + rel_off.len(),
                100.0 * mean(&rel_off),
                100.0 * worst(&rel_off),
                100.0 * worst_direction,
            );
        }
    }
}
