//! Honest clarity (server/docs/estimator.md): off the grid, the exact assimilation equals an
//! independent dense batch GP, the conservative default never reports less variance than it, and
//! the white update is over-confident, as its name warns.

#![allow(clippy::needless_range_loop)] // parallel arrays indexed by point read clearest by index

mod common;

use clarity_server::ModelError;
use clarity_server::model::estimator::{
    Assimilation, Estimator, EstimatorConfig, FieldModel, Measurement,
};
use clarity_server::model::grid::{Domain, Grid};
use clarity_server::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};
use clarity_server::thesis;
use common::batch_gp::{self, Kernel, Obs, Space, Time};
use proptest::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

const W: f64 = 1200.0;
const H: f64 = 900.0;

fn grid() -> Grid {
    Grid::regular(Domain::from_size(W, H).unwrap(), 200.0, 180.0).unwrap() // 6 × 5
}

#[derive(Debug, Clone, Copy)]
struct Model {
    nu: Matern,
    shape: SpatialShape,
    sigma: f64,
    ell_t: f64,
    ell_s: f64,
    noise: f64,
}

impl Model {
    fn field(&self) -> FieldModel {
        FieldModel::new(
            TemporalKernel::new(self.nu, self.sigma, self.ell_t).unwrap(),
            SpatialKernel::new(self.shape, self.ell_s).unwrap(),
            self.noise,
            2,
        )
        .unwrap()
    }

    fn oracle(&self) -> Kernel {
        Kernel {
            time: match self.nu {
                Matern::Half => Time::M12,
                Matern::ThreeHalves => Time::M32,
                Matern::FiveHalves => Time::M52,
            },
            space: match self.shape {
                SpatialShape::Matern12 => Space::M12,
                SpatialShape::Matern32 => Space::M32,
                SpatialShape::Matern52 => Space::M52,
                SpatialShape::SquaredExponential => Space::Se,
            },
            sigma: self.sigma,
            ell_t: self.ell_t,
            ell_s: self.ell_s,
        }
    }
}

/// The thesis kernel's shape, σ and σ_m on the small grid: a residual variance above the noise.
fn rough() -> Model {
    Model {
        nu: thesis::TEMPORAL_SMOOTHNESS,
        shape: thesis::SPATIAL_SHAPE,
        sigma: thesis::SIGMA_M_S,
        ell_t: 3.0 * 3600.0,
        ell_s: 600.0,
        noise: thesis::NOISE_STD_M_S,
    }
}

/// How the drones move: each returns the positions of `drones` drones at step `k`.
#[derive(Debug, Clone, Copy)]
enum Flight {
    /// Straight lines reflected at the edges, headings from the seed.
    Lines,
    /// Random waypoints: crossings and revisits.
    Waypoints,
    /// Every drone holds still off the grid.
    Hover,
    /// Back and forth over the same short segment: revisits of the same few positions.
    Revisit,
    /// Back and forth between two places a step apart, a few tens of metres off each time: what
    /// a controller stuck at an edge does (the thesis mission's most over-cautious place before
    /// the revisits counted innovations, server/docs/estimator.md).
    Chatter,
    /// Every drone on the first one's straight line, this many steps behind the one ahead of it:
    /// each place is read again by every drone, after the clone pool has dropped the reading
    /// before (server/docs/estimator.md, "Places read again after their clones are gone").
    Trail(usize),
}

fn trajectories(flight: Flight, drones: usize, steps: usize, seed: u64) -> Vec<Vec<[f64; 2]>> {
    let mut rng = StdRng::seed_from_u64(seed);
    let fold = |x: f64, len: f64| {
        let m = x.rem_euclid(2.0 * len);
        if m > len { 2.0 * len - m } else { m }
    };
    let mut state: Vec<([f64; 2], [f64; 2])> = (0..drones)
        .map(|_| {
            let p = [rng.random_range(0.0..W), rng.random_range(0.0..H)];
            let h: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            (p, [h.cos(), h.sin()])
        })
        .collect();
    let speed = 75.0; // 15 m/s over 5 s
    if let Flight::Trail(gap) = flight {
        let (p, v) = state[0];
        return (0..steps)
            .map(|k| {
                (0..drones)
                    .map(|d| {
                        let s = speed * (k + gap * d) as f64;
                        [fold(p[0] + s * v[0], W), fold(p[1] + s * v[1], H)]
                    })
                    .collect()
            })
            .collect();
    }
    (0..steps)
        .map(|k| {
            state
                .iter_mut()
                .map(|(p, v)| match flight {
                    Flight::Lines => [
                        fold(p[0] + speed * k as f64 * v[0], W),
                        fold(p[1] + speed * k as f64 * v[1], H),
                    ],
                    Flight::Hover => *p,
                    Flight::Trail(_) => unreachable!("flown above"),
                    Flight::Chatter => {
                        let s = if k % 2 == 0 { 0.0 } else { speed };
                        let jitter = [rng.random_range(-20.0..20.0), rng.random_range(-20.0..20.0)];
                        [
                            fold(p[0] + s * v[0] + jitter[0], W),
                            fold(p[1] + s * v[1] + jitter[1], H),
                        ]
                    }
                    Flight::Revisit => {
                        let s = [0.0, 40.0, 80.0, 40.0][k % 4];
                        [fold(p[0] + s * v[0], W), fold(p[1] + s * v[1], H)]
                    }
                    Flight::Waypoints => {
                        // v holds the waypoint.
                        let d = [v[0] - p[0], v[1] - p[1]];
                        let dist = (d[0] * d[0] + d[1] * d[1]).sqrt();
                        if dist <= speed || k == 0 {
                            *v = [rng.random_range(0.0..W), rng.random_range(0.0..H)];
                            if k > 0 {
                                *p = [p[0] + d[0], p[1] + d[1]];
                            }
                        } else {
                            *p = [p[0] + d[0] * speed / dist, p[1] + d[1] * speed / dist];
                        }
                        *p
                    }
                })
                .collect()
        })
        .collect()
}

struct Run {
    est: Estimator,
    obs: Vec<Obs>,
    time: f64,
}

/// Flies the trajectories, assimilating one batch per 5-s step with values drawn at random
/// (the comparison is of two posteriors given the same readings, whatever their values).
fn fly(model: &Model, assimilation: Assimilation, flights: &[Vec<[f64; 2]>], seed: u64) -> Run {
    let config = EstimatorConfig::for_model(&model.field(), assimilation);
    let mut est = Estimator::new(grid(), model.field(), config, 0.0).unwrap();
    let mut rng = StdRng::seed_from_u64(seed);
    let mut obs = Vec::new();
    let mut time = 0.0;
    for positions in flights {
        time += 5.0;
        let batch: Vec<Measurement> = positions
            .iter()
            .map(|&position| Measurement {
                position,
                values: vec![rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0)],
            })
            .collect();
        for b in &batch {
            obs.push(Obs {
                t: time,
                p: b.position,
                y: b.values.clone(),
            });
        }
        est.assimilate(time, &batch).unwrap();
    }
    Run { est, obs, time }
}

/// Off-grid query points, fixed by the seed.
fn query_points(seed: u64, count: usize) -> Vec<[f64; 2]> {
    let mut rng = StdRng::seed_from_u64(seed);
    (0..count)
        .map(|_| [rng.random_range(0.0..W), rng.random_range(0.0..H)])
        .collect()
}

/// Largest relative differences (mean over the largest |mean|, variance pointwise) between the
/// filter and the batch GP at the grid points and at `queries`.
fn compare_with_batch(model: &Model, run: &Run, queries: &[[f64; 2]]) -> (f64, f64) {
    let g = grid();
    let mut points = g.points().to_vec();
    points.extend_from_slice(queries);
    let post = batch_gp::posterior(&model.oracle(), model.noise, &run.obs, run.time, &points);
    let scale = post.mean_scale();
    let (mut dm, mut dv) = (0.0f64, 0.0f64);
    for (k, p) in points.iter().enumerate() {
        let e = run.est.estimate_at(*p).unwrap();
        for c in 0..2 {
            dm = dm.max((e.mean[c] - post.mean[k][c]).abs() / scale);
        }
        dv = dv.max((e.variance - post.variance[k]).abs() / post.variance[k]);
    }
    (dm, dv)
}

#[test]
fn exact_assimilation_equals_the_batch_gp_off_the_grid() {
    let queries = query_points(3, 20);
    for nu in [Matern::Half, Matern::ThreeHalves] {
        for flight in [
            Flight::Lines,
            Flight::Waypoints,
            Flight::Hover,
            Flight::Revisit,
        ] {
            let model = Model {
                nu,
                ell_t: 600.0,
                ..rough()
            };
            let flights = trajectories(flight, 3, 30, 5);
            let run = fly(&model, Assimilation::Exact, &flights, 9);
            let (dm, dv) = compare_with_batch(&model, &run, &queries);
            assert!(
                dm < 1e-9 && dv < 1e-9,
                "{nu:?} {flight:?}: mean differs by {dm:e}, variance by {dv:e} (relative)"
            );
        }
    }
}

#[test]
fn exact_assimilation_gives_repeated_positions_one_node_and_refuses_past_its_budget() {
    let model = rough();
    let budget = 64 * 1024; // 30 grid points + a few dozen positions at 8 bytes each
    let config = EstimatorConfig {
        assimilation: Assimilation::Exact,
        memory_budget: budget,
        ..EstimatorConfig::default()
    };
    let mut est = Estimator::new(grid(), model.field(), config, 0.0).unwrap();
    let hover = Measurement {
        position: [333.0, 444.0],
        values: vec![1.0, -1.0],
    };
    for k in 1..=50 {
        est.assimilate(5.0 * k as f64, std::slice::from_ref(&hover))
            .unwrap();
    }
    let after_hover = est.dense_bytes();
    let mut t = 250.0;
    let mut rng = StdRng::seed_from_u64(1);
    let err = loop {
        t += 5.0;
        let m = Measurement {
            position: [rng.random_range(0.0..W), rng.random_range(0.0..H)],
            values: vec![0.5, 0.5],
        };
        let before = (est.variance_map(), est.mean_map(0).unwrap(), est.time());
        match est.assimilate(t, &[m]) {
            Ok(()) => assert!(t < 1e5, "the budget never filled"),
            Err(e) => {
                // A refused batch changes nothing (the prediction to its time aside, which the
                // filter does before it looks at the readings' positions: the time is the same).
                assert_eq!(est.variance_map(), before.0);
                assert_eq!(est.mean_map(0).unwrap(), before.1);
                break e;
            }
        }
    };
    assert!(after_hover > 0);
    match err {
        ModelError::ExactStateFull {
            capacity, needed, ..
        } => {
            assert!(needed > capacity && capacity > 10, "{err}");
            assert!(err.to_string().contains("measured positions"), "{err}");
        }
        e => panic!("expected ExactStateFull, got {e}"),
    }
}

/// Checks that `assimilation`'s variance is at least the exact posterior's, to 1e-9 relative
/// (1e-5 for smooth spatial kernels, the exact assimilation's own numerical floor there), at every
/// grid point and at `queries`.
fn assert_not_over_confident(
    model: &Model,
    assimilation: Assimilation,
    flights: &[Vec<[f64; 2]>],
    queries: &[[f64; 2]],
) -> Result<(), String> {
    let run = fly(model, assimilation, flights, 2);
    let g = grid();
    let mut points = g.points().to_vec();
    points.extend_from_slice(queries);
    let post = batch_gp::posterior(&model.oracle(), model.noise, &run.obs, run.time, &points);
    // Smooth spatial kernels carry the estimator's 1e-10·N jitter on R, which a near-singular R
    // amplifies: the exact assimilation itself differs from the oracle by up to 1.2e-6 relative
    // there (squared exponential, ℓ_s = 3 grid spacings), ~1e-8 σ² where the variance is tiny.
    let (relative, absolute) = if model.shape.is_smooth() {
        (1e-5, 1e-8 * model.sigma * model.sigma)
    } else {
        (1e-9, 0.0)
    };
    for (k, p) in points.iter().enumerate() {
        let v = run.est.estimate_at(*p).unwrap().variance;
        let exact = post.variance[k];
        if v < exact * (1.0 - relative) - absolute {
            return Err(format!(
                "{assimilation:?} at {p:?}: variance {v} below the exact {exact} ({:+.2}%)",
                100.0 * (v / exact - 1.0)
            ));
        }
    }
    Ok(())
}

fn any_flight() -> impl Strategy<Value = Flight> {
    prop_oneof![
        Just(Flight::Lines),
        Just(Flight::Waypoints),
        Just(Flight::Hover),
        Just(Flight::Revisit),
        Just(Flight::Chatter),
        (8usize..16).prop_map(Flight::Trail),
    ]
}

fn any_model() -> impl Strategy<Value = Model> {
    (
        prop_oneof![Just(Matern::Half), Just(Matern::ThreeHalves)],
        prop_oneof![
            Just(SpatialShape::Matern12),
            Just(SpatialShape::Matern32),
            Just(SpatialShape::SquaredExponential)
        ],
        prop_oneof![Just(300.0), Just(3600.0), Just(3.0 * 3600.0)],
        prop_oneof![Just(300.0), Just(600.0), Just(1500.0)],
        prop_oneof![Just(0.2), Just(0.5)],
    )
        .prop_map(|(nu, shape, ell_t, ell_s, noise)| Model {
            nu,
            shape,
            sigma: thesis::SIGMA_M_S,
            ell_t,
            ell_s,
            noise,
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, ..ProptestConfig::default() })]

    #[test]
    fn conservative_variance_is_never_below_the_exact_posterior(
        model in any_model(),
        flight in any_flight(),
        drones in 1usize..4,
        steps in 5usize..40,
        seed in 0u64..1000,
    ) {
        let flights = trajectories(flight, drones, steps, seed);
        let queries = query_points(seed + 1, 12);
        if let Err(e) = assert_not_over_confident(&model, Assimilation::Conservative, &flights, &queries) {
            return Err(TestCaseError::fail(format!("{model:?} {flight:?} {drones} drones {steps} steps: {e}")));
        }
    }
}

#[test]
fn drones_in_trail_past_the_clone_pool_never_get_more_clarity_than_exact() {
    // Six drones 15 steps apart: the 32 clones hold about five steps of six drones' readings, so
    // each drone reaches a place after the clone of the reading ahead of it there is gone. Without
    // the revisits the default fell 3.8 % below exact here (36 % on the thesis grid's ten-drone
    // trail, estimator.md).
    let model = rough();
    let flights = trajectories(Flight::Trail(15), 6, 80, 5);
    let queries = query_points(6, 40);
    assert_not_over_confident(&model, Assimilation::Conservative, &flights, &queries).unwrap();
    // The flight is one that over-confidence shows on: the white update falls below exact.
    assert!(assert_not_over_confident(&model, Assimilation::White, &flights, &queries).is_err());
}

#[test]
fn a_chattering_drone_is_never_over_confident_and_its_repetitions_count_as_innovations() {
    // Three drones, each back and forth between two places for 20 minutes: hundreds of readings
    // a few metres apart, whose clones are long gone. Each new reading's innovation (its residual
    // less its own last readings' share) repeats almost nothing of theirs, so counting every
    // remembered reading there as a full repetition made the spot 3-4 times more uncertain than
    // exact on the thesis mission; counted by innovation it stays honest and near exact.
    let model = Model {
        ell_t: thesis::TEMPORAL_LENGTHSCALE_S,
        ..rough()
    };
    let flights = trajectories(Flight::Chatter, 3, 240, 9);
    let queries = query_points(10, 40);
    assert_not_over_confident(&model, Assimilation::Conservative, &flights, &queries).unwrap();
    let run = fly(&model, Assimilation::Conservative, &flights, 2);
    let g = grid();
    let post = batch_gp::posterior(&model.oracle(), model.noise, &run.obs, run.time, g.points());
    let variance = run.est.variance_map();
    let worst = variance
        .iter()
        .zip(&post.variance)
        .map(|(v, e)| v / e - 1.0)
        .fold(f64::NEG_INFINITY, f64::max);
    assert!(worst < 0.5, "a node {:.0} % above exact", 100.0 * worst);
}

#[test]
fn a_drone_hovering_off_the_grid_for_30_minutes_never_gets_more_clarity_than_exact() {
    // Between four grid points; the thesis temporal lengthscale.
    let model = Model {
        ell_t: thesis::TEMPORAL_LENGTHSCALE_S,
        ..rough()
    };
    let hover = [[300.0 + 37.0, 270.0 + 41.0]];
    let g = grid();
    let mut found = Vec::new();
    g.nearest(hover[0], 1, &mut found);
    let nearest = found[0];
    let mut conservative =
        Estimator::new(g.clone(), model.field(), EstimatorConfig::default(), 0.0).unwrap();
    let mut white = Estimator::new(
        g.clone(),
        model.field(),
        EstimatorConfig {
            assimilation: Assimilation::White,
            ..EstimatorConfig::default()
        },
        0.0,
    )
    .unwrap();
    let mut obs = Vec::new();
    let mut white_was_over_confident = false;
    for k in 1..=360 {
        let t = 5.0 * k as f64;
        let m = Measurement {
            position: hover[0],
            values: vec![0.3, -0.2],
        };
        obs.push(Obs {
            t,
            p: m.position,
            y: m.values.clone(),
        });
        conservative
            .assimilate(t, std::slice::from_ref(&m))
            .unwrap();
        white.assimilate(t, std::slice::from_ref(&m)).unwrap();
        if k % 30 == 0 {
            let node = g.points()[nearest];
            let exact =
                batch_gp::posterior(&model.oracle(), model.noise, &obs, t, &[node, hover[0]]);
            let q = conservative.clarity_map()[nearest];
            let q_exact = 1.0 / (1.0 + exact.variance[0]);
            assert!(
                q <= q_exact * (1.0 + 1e-9),
                "minute {}: clarity {q} at the nearest node above the exact {q_exact}",
                k / 12
            );
            let at = conservative.estimate_at(hover[0]).unwrap();
            assert!(at.variance >= exact.variance[1] * (1.0 - 1e-9));
            white_was_over_confident |= white.clarity_map()[nearest] > q_exact * (1.0 + 1e-3);
        }
    }
    assert!(
        white_was_over_confident,
        "the white update was expected to claim more clarity than the exact posterior here"
    );
}

#[test]
fn on_the_grid_every_assimilation_is_the_batch_gp() {
    let model = rough();
    let g = grid();
    let mut rng = StdRng::seed_from_u64(4);
    let flights: Vec<Vec<[f64; 2]>> = (0..20)
        .map(|_| {
            (0..3)
                .map(|_| g.points()[rng.random_range(0..g.len())])
                .collect()
        })
        .collect();
    for assimilation in Assimilation::ALL {
        let run = fly(&model, assimilation, &flights, 6);
        let (dm, dv) = compare_with_batch(&model, &run, &[]);
        assert!(dm < 1e-9 && dv < 1e-9, "{assimilation:?}: {dm:e} {dv:e}");
    }
}

/// min over every linear functional a of the grid field of aᵀ P a / aᵀ P_exact a − 1: the
/// smallest eigenvalue of L⁻¹ P L⁻ᵀ (P_exact = L Lᵀ), less one.
fn worst_direction(p: &faer::Mat<f64>, exact: &faer::Mat<f64>) -> f64 {
    use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
    let l = exact
        .llt(faer::Side::Lower)
        .expect("the exact posterior covariance is positive definite");
    let mut m = p.clone();
    solve_lower_triangular_in_place(l.L(), m.as_mut(), faer::Par::Seq);
    let mut m = m.transpose().to_owned();
    solve_lower_triangular_in_place(l.L(), m.as_mut(), faer::Par::Seq);
    let sym = faer::Mat::from_fn(m.nrows(), m.ncols(), |i, j| 0.5 * (m[(i, j)] + m[(j, i)]));
    let eig = sym
        .self_adjoint_eigenvalues(faer::Side::Lower)
        .expect("a symmetric matrix has eigenvalues");
    eig.iter().copied().fold(f64::INFINITY, f64::min) - 1.0
}

/// The Loewner argument of server/docs/estimator.md ("When the default is provably
/// conservative"): where the conditioning certificate holds, the conservative filter's covariance
/// of the grid field dominates the exact posterior's in every direction, not only on its diagonal.
/// A drone hovering still (ν = 1/2) is certified with ν = 0: conditioning its residual on the
/// previous reading at the same place leaves a white innovation. Exact kriging, so that the
/// residual is independent of the grid (the argument's premise; local kriging leaves ~1e-5).
#[test]
fn where_the_conditioning_certificate_holds_the_grid_covariance_dominates_in_every_direction() {
    let model = Model {
        ell_t: thesis::TEMPORAL_LENGTHSCALE_S,
        ..rough()
    };
    let config = EstimatorConfig {
        kriging: clarity_server::model::estimator::Kriging::Exact,
        ..EstimatorConfig::for_model(&model.field(), Assimilation::Conservative)
    };
    let mut certified = Vec::new();
    for (flight, drones, seed) in [
        (Flight::Hover, 1, 1),
        (Flight::Hover, 2, 2),
        (Flight::Lines, 1, 3),
        (Flight::Lines, 2, 4),
        (Flight::Revisit, 1, 5),
        (Flight::Waypoints, 2, 6),
    ] {
        let flights = trajectories(flight, drones, 120, seed);
        let mut est = Estimator::new(grid(), model.field(), config, 0.0).unwrap();
        est.record_conditioning().unwrap();
        let mut obs = Vec::new();
        for (k, positions) in flights.iter().enumerate() {
            let t = 5.0 * (k + 1) as f64;
            let batch: Vec<Measurement> = positions
                .iter()
                .map(|&position| Measurement {
                    position,
                    values: vec![0.1, -0.2],
                })
                .collect();
            obs.extend(batch.iter().map(|b| Obs {
                t,
                p: b.position,
                y: b.values.clone(),
            }));
            est.assimilate(t, &batch).unwrap();
        }
        let c = est.conditioning_certificate().unwrap();
        let exact = batch_gp::posterior_covariance(
            &model.oracle(),
            model.noise,
            &obs,
            est.time(),
            grid().points(),
        );
        let worst = worst_direction(&est.field_covariance(), &exact);
        println!(
            "{flight:?} × {drones}: ν {:.4}, certified {}, worst direction {worst:+.2e}",
            c.nu, c.certified
        );
        if c.certified {
            assert!(
                worst >= -1e-8,
                "{flight:?} × {drones}: certified, yet {worst:e} in some direction"
            );
            certified.push(format!("{flight:?} × {drones}"));
        }
        if matches!(flight, Flight::Hover) {
            assert!(
                c.certified && c.nu.abs() < 1e-6,
                "{flight:?} × {drones}: {c:?}"
            );
        }
    }
    println!("certified: {certified:?}");
}
