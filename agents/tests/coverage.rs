//! Coverage controllers (math.md §5-§6): the mathematics against independent computations (naive
//! cosine sums, finite differences), the qualitative behaviour the thesis claims, and totality
//! (bounded, finite commands for every input).

mod common;
use clarity_agents::coverage::baselines::{
    GreedyController, LawnmowerConfig, LawnmowerController, RandomWaypoints,
};
use clarity_agents::coverage::direct::{Deficit, DirectConfig, DirectController};
use clarity_agents::coverage::ergodic::{
    CELLS_PER_MODE, ErgodicConfig, ErgodicController, VisitHistory,
};
use clarity_agents::coverage::{
    ClarityView, CosineBasis, CoverageController, CoverageError, CoverageMaps, FleetContext,
};
use clarity_server::model::grid::{Domain, Grid};
use clarity_server::thesis::{self, HEIGHT_M, WIDTH_M};
use common::thesis_sensing;
use nalgebra::Vector2;
use proptest::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::f64::consts::PI;

fn thesis_grid() -> Grid {
    thesis::grid()
}

fn direct_config(modes: usize) -> DirectConfig {
    DirectConfig {
        u_max: 15.0,
        modes,
        sobolev_length: None,
        boundary_time: 5.0,
        deficit: Deficit::OneSided,
    }
}

fn ergodic_config(modes: usize) -> ErgodicConfig {
    ErgodicConfig {
        u_max: 15.0,
        modes,
        sobolev_length: None,
        boundary_time: 5.0,
        unreachable_factor: 2.0,
    }
}

fn maps<'a>(grid: &'a Grid, q: &'a [f64], target: &'a [f64]) -> CoverageMaps<'a> {
    CoverageMaps::new(
        ClarityView::new("clarity", grid, q).unwrap(),
        ClarityView::new("target clarity", grid, target).unwrap(),
    )
    .unwrap()
}

/// The basis function written out from math.md §5, independently of the tables in `CosineBasis`.
fn naive_basis(domain: &Domain, lx: usize, ly: usize, p: [f64; 2]) -> f64 {
    let [x0, y0] = domain.origin();
    let [w, h] = domain.size();
    let hx = if lx == 0 { w } else { w / 2.0 };
    let hy = if ly == 0 { h } else { h / 2.0 };
    (PI * lx as f64 * (p[0] - x0) / w).cos() * (PI * ly as f64 * (p[1] - y0) / h).cos()
        / (hx * hy).sqrt()
}

fn random_map(rng: &mut StdRng, n: usize, lo: f64, hi: f64) -> Vec<f64> {
    (0..n).map(|_| rng.random_range(lo..hi)).collect()
}

#[test]
fn cosine_basis_is_orthonormal_on_cell_centres() {
    let grid = Grid::regular(Domain::new(100.0, -50.0, 900.0, 500.0).unwrap(), 90.0, 50.0).unwrap();
    let k = 7;
    let basis = CosineBasis::new(&grid, k).unwrap();
    let mut out = vec![0.0; k * k];
    let mut scratch = Vec::new();
    for m in [0, 1, 8, 15, 48] {
        let f: Vec<f64> = grid
            .points()
            .iter()
            .map(|p| naive_basis(grid.domain(), m % k, m / k, *p))
            .collect();
        basis.project(&f, &mut out, &mut scratch);
        for (l, v) in out.iter().enumerate() {
            let want = if l == m { 1.0 } else { 0.0 };
            assert!((v - want).abs() < 1e-10, "⟨b_{m}, b_{l}⟩ = {v}");
        }
        // synthesize is the inverse on the span.
        let mut e = vec![0.0; k * k];
        e[m] = 1.0;
        let mut back = vec![0.0; grid.len()];
        basis.synthesize(&e, &mut back, &mut scratch);
        for (a, b) in back.iter().zip(&f) {
            assert!((a - b).abs() < 1e-12 * (1.0 + b.abs()) + 1e-15);
        }
    }
}

#[test]
fn sobolev_weights_follow_the_declared_length_unit() {
    let grid = thesis_grid();
    let b = CosineBasis::new(&grid, 5).unwrap();
    assert_eq!(b.weights()[0], 1.0);
    // Default ℓ = L/π with L = 12.7 km, the longer side: ℓ k is the mode index along x, and
    // 12.7/6.3 times it along y. Mode (1, 0): Λ = 2^(-3/2); mode (4, 4), index 24: (1 + 16 + 16 r²)^(-3/2).
    let r: f64 = WIDTH_M / HEIGHT_M;
    assert!((b.weights()[1] - 2f64.powf(-1.5)).abs() < 1e-12);
    let want = (1.0 + 16.0 + 16.0 * r * r).powf(-1.5);
    assert!((b.weights()[24] - want).abs() < 1e-12 * want);
    // Coarse modes count most: the weights fall with the mode index along each axis.
    assert!(b.weights().windows(2).take(4).all(|w| w[1] < w[0]));
    // ℓ = 1 m is the literal form of math.md §5, k in rad/m: nearly flat on a 12.7 km domain.
    let literal = b.clone().with_sobolev_length(1.0).unwrap();
    let (kx, ky) = (PI * 4.0 / WIDTH_M, PI * 4.0 / HEIGHT_M);
    let flat = (1.0 + kx * kx + ky * ky).powf(-1.5);
    assert!((literal.weights()[24] - flat).abs() < 1e-15 && flat > 0.999);
    assert!(matches!(
        b.with_sobolev_length(0.0),
        Err(CoverageError::Parameter {
            field: "sobolev_length",
            ..
        })
    ));
}

#[test]
fn basis_values_and_gradients_match_the_formula_and_finite_differences() {
    let grid = Grid::regular(
        Domain::new(-300.0, 40.0, 1_300.0, 700.0).unwrap(),
        65.0,
        35.0,
    )
    .unwrap();
    let k = 9;
    let basis = CosineBasis::new(&grid, k).unwrap();
    let mut rng = StdRng::seed_from_u64(3);
    let mut vals = vec![0.0; k * k];
    let mut scratch = Vec::new();
    for _ in 0..20 {
        let p = Vector2::new(
            rng.random_range(-300.0..1_000.0),
            rng.random_range(40.0..740.0),
        );
        basis.evaluate(p, &mut vals, &mut scratch);
        for (l, v) in vals.iter().enumerate() {
            let want = naive_basis(grid.domain(), l % k, l / k, [p.x, p.y]);
            assert!((v - want).abs() < 1e-13, "b_{l}");
        }
        let a: Vec<f64> = (0..k * k).map(|_| rng.random_range(-1.0..1.0)).collect();
        let g = basis.gradient_sum(&a, p, &mut scratch);
        let f = |q: Vector2<f64>| -> f64 {
            (0..k * k)
                .map(|l| a[l] * naive_basis(grid.domain(), l % k, l / k, [q.x, q.y]))
                .sum()
        };
        let h = 1e-3;
        let fd = Vector2::new(
            (f(p + Vector2::new(h, 0.0)) - f(p - Vector2::new(h, 0.0))) / (2.0 * h),
            (f(p + Vector2::new(0.0, h)) - f(p - Vector2::new(0.0, h))) / (2.0 * h),
        );
        assert!(
            (g - fd).norm() <= 1e-6 * (1.0 + fd.norm()) + 1e-9,
            "{g} vs {fd}"
        );
    }
}

#[test]
fn sensing_gradient_matches_finite_differences() {
    let s = thesis_sensing();
    let mut rng = StdRng::seed_from_u64(5);
    for _ in 0..50 {
        let r = [
            rng.random_range(0.0..WIDTH_M),
            rng.random_range(0.0..HEIGHT_M),
        ];
        let p = [
            rng.random_range(0.0..WIDTH_M),
            rng.random_range(0.0..HEIGHT_M),
        ];
        let g = s.sensing_gradient(r, p);
        let h = 1e-2;
        let fx = (s.sensing([r[0] + h, r[1]], p) - s.sensing([r[0] - h, r[1]], p)) / (2.0 * h);
        let fy = (s.sensing([r[0], r[1] + h], p) - s.sensing([r[0], r[1] - h], p)) / (2.0 * h);
        let scale = g[0].hypot(g[1]) + 1e-300;
        assert!((g[0] - fx).abs() <= 1e-5 * scale && (g[1] - fy).abs() <= 1e-5 * scale);
    }
}

/// Clarity and target maps with some structure, for the direct-method checks.
fn structured_maps(grid: &Grid, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = StdRng::seed_from_u64(seed);
    let q = random_map(&mut rng, grid.len(), 0.05, 0.9);
    let t = random_map(&mut rng, grid.len(), 0.3, 0.95);
    (q, t)
}

#[test]
fn direct_dct_terms_match_finite_differences_of_the_sensing_projection() {
    let grid = Grid::regular(Domain::from_size(4_000.0, 3_000.0).unwrap(), 400.0, 300.0).unwrap();
    let s = thesis_sensing();
    let (q, t) = structured_maps(&grid, 11);
    let m = maps(&grid, &q, &t);
    let k = 6;
    let ctl = DirectController::new(s, &grid, direct_config(k)).unwrap();
    let r = Vector2::new(1_234.5, 987.6); // off every cell centre: S is smooth in r here
    let mut terms = vec![[0.0; 2]; k * k];
    ctl.dct_terms(r, &m, &mut terms);
    // ⟨(1 − q)² S(r, ·), b_l⟩ by a naive midpoint sum, then differentiated numerically in r.
    let da = 400.0 * 300.0;
    let proj = |r: Vector2<f64>, l: usize| -> f64 {
        grid.points()
            .iter()
            .zip(&q)
            .map(|(p, qc)| {
                (1.0 - qc).powi(2)
                    * s.sensing([r.x, r.y], *p)
                    * naive_basis(grid.domain(), l % k, l / k, *p)
                    * da
            })
            .sum()
    };
    let h = 1e-2;
    for (l, b) in terms.iter().enumerate() {
        let fx =
            (proj(r + Vector2::new(h, 0.0), l) - proj(r - Vector2::new(h, 0.0), l)) / (2.0 * h);
        let fy =
            (proj(r + Vector2::new(0.0, h), l) - proj(r - Vector2::new(0.0, h), l)) / (2.0 * h);
        let scale = fx.hypot(fy) + b[0].hypot(b[1]) + 1e-300;
        assert!(
            (b[0] - fx).abs() <= 1e-5 * scale && (b[1] - fy).abs() <= 1e-5 * scale,
            "B_{l} = {b:?}, fd = ({fx}, {fy})"
        );
    }
}

#[test]
fn direct_lead_is_the_weighted_sum_of_dct_terms_and_the_gradient_of_the_sensing_gain() {
    for deficit in [Deficit::Signed, Deficit::OneSided] {
        direct_lead_matches_its_definition(deficit);
    }
}

#[test]
fn on_a_grid_wider_than_the_gradients_reach_the_lead_is_still_the_whole_sum() {
    // 60 × 60 km at 500 m: the thesis kernel's gradient reach (about 27 km) leaves most cells
    // out around a robot near a corner or on an edge, and some around one in the middle.
    let grid = Grid::regular(Domain::from_size(60_000.0, 60_000.0).unwrap(), 500.0, 500.0).unwrap();
    let s = thesis_sensing();
    let reach = s.gradient_reach(clarity_agents::coverage::direct::GRADIENT_REACH);
    assert!(reach > 10.0 * 1610.0 && reach < 30_000.0, "{reach}");
    let (q, t) = structured_maps(&grid, 13);
    let m = maps(&grid, &q, &t);
    let k = 6;
    let mut ctl = DirectController::new(s, &grid, direct_config(k)).unwrap();
    for r in [[1_234.5, 987.6], [30_111.1, 2_503.3], [31_000.7, 29_000.2]] {
        let r = Vector2::new(r[0], r[1]);
        let lead = ctl.lead(r, &m);
        // The definition, L = Σ_l Λ_l d_l B̂_l, sums every cell.
        let mut terms = vec![[0.0; 2]; k * k];
        ctl.dct_terms(r, &m, &mut terms);
        let mut coef = vec![0.0; k * k];
        let positive: Vec<f64> = t.iter().zip(&q).map(|(a, b)| (a - b).max(0.0)).collect();
        for (l, c) in coef.iter_mut().enumerate() {
            *c = grid
                .points()
                .iter()
                .zip(&positive)
                .map(|(p, v)| v * naive_basis(grid.domain(), l % k, l / k, *p) * 500.0 * 500.0)
                .sum();
        }
        let want = terms
            .iter()
            .zip(&coef)
            .enumerate()
            .fold(Vector2::zeros(), |acc, (l, (b, d))| {
                acc + Vector2::new(b[0], b[1]) * (ctl.basis().weights()[l] * d)
            });
        assert!(
            (lead - want).norm() <= 1e-9 * want.norm(),
            "at {r}: {lead} vs {want}"
        );
    }
}

fn direct_lead_matches_its_definition(deficit: Deficit) {
    let grid = Grid::regular(Domain::from_size(4_000.0, 3_000.0).unwrap(), 400.0, 300.0).unwrap();
    let s = thesis_sensing();
    let (q, t) = structured_maps(&grid, 12);
    let m = maps(&grid, &q, &t);
    let k = 6;
    let mut config = direct_config(k);
    config.deficit = deficit;
    let mut ctl = DirectController::new(s, &grid, config).unwrap();
    let r = Vector2::new(2_711.1, 1_503.3);
    let lead = ctl.lead(r, &m);
    // L = Σ_l Λ_l d_l B̂_l with d_l from naive projections: d = q̄ − q (the thesis's signed form,
    // math.md §5) or its positive part.
    let positive: Vec<f64> = t.iter().zip(&q).map(|(a, b)| (a - b).max(0.0)).collect();
    let da = 400.0 * 300.0;
    let coef = |f: &[f64], l: usize| -> f64 {
        grid.points()
            .iter()
            .zip(f)
            .map(|(p, v)| v * naive_basis(grid.domain(), l % k, l / k, *p) * da)
            .sum()
    };
    let mut terms = vec![[0.0; 2]; k * k];
    ctl.dct_terms(r, &m, &mut terms);
    let mut want = Vector2::zeros();
    for (l, b) in terms.iter().enumerate() {
        let d = match deficit {
            Deficit::Signed => coef(&t, l) - coef(&q, l),
            Deficit::OneSided => coef(&positive, l),
        };
        let w = ctl.basis().weights()[l] * d;
        want += Vector2::new(b[0], b[1]) * w;
    }
    assert!(
        (lead - want).norm() <= 1e-9 * want.norm(),
        "{lead} vs {want}"
    );
    let h = 1e-2;
    let fd = Vector2::new(
        (ctl.sensing_gain(r + Vector2::new(h, 0.0), &m)
            - ctl.sensing_gain(r - Vector2::new(h, 0.0), &m))
            / (2.0 * h),
        (ctl.sensing_gain(r + Vector2::new(0.0, h), &m)
            - ctl.sensing_gain(r - Vector2::new(0.0, h), &m))
            / (2.0 * h),
    );
    assert!((lead - fd).norm() <= 1e-5 * lead.norm(), "{lead} vs {fd}");
}

#[test]
fn direct_control_points_towards_a_single_low_clarity_spot() {
    // The rest of the map sits at its target; one cell is far below it. The direct method is local
    // (its pull is ∂S/∂r, thesis 5.2.5), so the robot starts within a few ℓ_s of the spot, in
    // several directions, including near the walls.
    let grid = thesis_grid();
    let s = thesis_sensing();
    let mut ctl = DirectController::new(s, &grid, direct_config(20)).unwrap();
    let target = vec![0.9; grid.len()];
    for (spot_xy, starts) in [
        (
            [3_000.0, 2_000.0],
            [
                [5_000.0, 3_000.0],
                [500.0, 3_800.0],
                [3_900.0, 300.0],
                [1_800.0, 1_900.0],
            ],
        ),
        (
            [11_000.0, 5_500.0],
            [
                [9_000.0, 5_900.0],
                [12_500.0, 3_500.0],
                [9_500.0, 4_000.0],
                [11_200.0, 5_600.0],
            ],
        ),
    ] {
        let mut q = target.clone();
        let mut idx = Vec::new();
        grid.nearest(spot_xy, 1, &mut idx);
        q[idx[0]] = 0.1;
        let m = maps(&grid, &q, &target);
        let c = grid.points()[idx[0]];
        for r in starts {
            let r = Vector2::new(r[0], r[1]);
            let u = ctl.command(0.0, r, &m, &FleetContext::single());
            let to = (Vector2::new(c[0], c[1]) - r).normalize();
            assert!((u.norm() - 15.0).abs() < 1e-9, "{u}");
            let cos = u.normalize().dot(&to);
            assert!(cos > 0.98, "from {r}: cos = {cos}");
        }
    }
}

#[test]
fn direct_control_falls_back_to_greedy_then_holds_when_nothing_is_left() {
    let grid = Grid::regular(Domain::from_size(2_000.0, 2_000.0).unwrap(), 200.0, 200.0).unwrap();
    let mut ctl = DirectController::new(thesis_sensing(), &grid, direct_config(5)).unwrap();
    let q = vec![0.7; grid.len()];
    let centre = Vector2::new(1_000.0, 1_000.0);
    // A uniform deficit seen from the centre of a symmetric grid: L vanishes by symmetry (up to
    // rounding), so the command is the greedy one, towards the first cell of largest deficit (index 0).
    let t = vec![0.9; grid.len()];
    let m = maps(&grid, &q, &t);
    let (lead, bound) = ctl.lead_with_bound(centre, &m);
    assert!(lead.norm() <= 1e-12 * bound, "{lead} vs {bound}");
    let u = ctl.command(0.0, centre, &m, &FleetContext::single());
    let to = (Vector2::new(100.0, 100.0) - centre).normalize();
    assert!(
        (u.norm() - 15.0).abs() < 1e-9 && u.normalize().dot(&to) > 1.0 - 1e-12,
        "{u}"
    );
    // Target met everywhere: no deficit, L = 0, nothing to fly to.
    let m = maps(&grid, &q, &q);
    let u = ctl.command(0.0, centre, &m, &FleetContext::single());
    assert_eq!(u, Vector2::zeros());
}

#[test]
fn clarity_views_reject_bad_maps_naming_the_field() {
    let grid = thesis_grid();
    let short = vec![0.5; 3];
    assert!(matches!(
        ClarityView::new("clarity", &grid, &short),
        Err(CoverageError::WrongLength {
            field: "clarity",
            ..
        })
    ));
    let mut bad = vec![0.5; grid.len()];
    bad[7] = f64::NAN;
    assert!(matches!(
        ClarityView::new("target clarity", &grid, &bad),
        Err(CoverageError::NotClarity {
            field: "target clarity",
            index: 7,
            ..
        })
    ));
    let scattered = Grid::from_points(*grid.domain(), vec![[1.0, 1.0]]).unwrap();
    assert!(matches!(
        ClarityView::new("clarity", &scattered, &[0.5]),
        Err(CoverageError::NotRegular { .. })
    ));
    let other = Grid::regular(Domain::from_size(1_000.0, 1_000.0).unwrap(), 100.0, 100.0).unwrap();
    let a = vec![0.5; grid.len()];
    let b = vec![0.5; other.len()];
    assert!(matches!(
        CoverageMaps::new(
            ClarityView::new("clarity", &grid, &a).unwrap(),
            ClarityView::new("target clarity", &other, &b).unwrap()
        ),
        Err(CoverageError::Mismatch { .. })
    ));
    // A visit history on another basis is refused, and the command holds.
    let e = ErgodicController::new(thesis_sensing(), &grid, ergodic_config(3)).unwrap();
    let h = VisitHistory::new(&CosineBasis::new(&grid, 4).unwrap(), None).unwrap();
    let q = vec![0.5; grid.len()];
    let m = maps(&grid, &q, &q);
    let fleet = FleetContext::new(0, 1, Some(&h)).unwrap();
    assert!(matches!(
        e.check(&m, &fleet),
        Err(CoverageError::Mismatch {
            field: "visit history basis"
        })
    ));
    let mut e = e;
    assert_eq!(
        e.command(0.0, Vector2::new(10.0, 10.0), &m, &fleet),
        Vector2::zeros()
    );
    assert!(FleetContext::new(3, 3, None).is_err());
    assert!(matches!(
        DirectController::new(thesis_sensing(), &grid, direct_config(41)),
        Err(CoverageError::Parameter { field: "modes", .. })
    ));
}

#[test]
fn tsd_is_time_to_target_where_short_zero_where_met_and_finite_where_unreachable() {
    let grid = Grid::regular(Domain::from_size(1_000.0, 1_000.0).unwrap(), 500.0, 500.0).unwrap();
    let s = thesis_sensing();
    let q_inf = s.dwell_limit().unwrap();
    let q = [0.2, 0.5, 0.9, 0.3];
    let t = [0.6, 0.5, 0.5, (q_inf + 1.0) / 2.0]; // short, met, exceeded, unreachable
    let m = maps(&grid, &q, &t);
    let mut ctl = ErgodicController::new(s, &grid, ergodic_config(2)).unwrap();
    let tsd = ctl.tsd(&m).to_vec();
    let t0 = s.time_to_target(0.2, 0.6).unwrap().unwrap();
    let total = t0 + 2.0 * t0;
    let want = [t0 / total, 0.0, 0.0, 2.0 * t0 / total];
    for (a, b) in tsd.iter().zip(&want) {
        assert!((a - b).abs() < 1e-12, "{tsd:?} vs {want:?}");
    }
    // All met: uniform.
    let m = maps(&grid, &q, &q);
    assert!(ctl.tsd(&m).iter().all(|v| (v - 0.25).abs() < 1e-15));
    // φ_0 = 1/h_0 for any probability mass.
    assert!((ctl.target_coefficients(&m)[0] - 1.0 / 1_000.0).abs() < 1e-15);
}

/// On a grid finer than CELLS_PER_MODE × K cells along an axis the TSD is taken on a coarsening of
/// it (ergodic.rs, `Blocks`): its target coefficients stay within 1 % (Sobolev-weighted) of the
/// full-resolution ones computed here from their definition, and a grid at the limit is not
/// coarsened at all (bit for bit the definition).
#[test]
fn a_large_grid_s_tsd_is_taken_on_a_coarsening_that_keeps_its_modes() {
    let s = thesis_sensing();
    let k = 6;
    let at_limit = CELLS_PER_MODE * k;
    for (cells, coarsened) in [(at_limit, false), (5 * at_limit / 2 + 3, true)] {
        let grid = Grid::regular(
            Domain::from_size(12_000.0, 9_000.0).unwrap(),
            12_000.0 / cells as f64,
            9_000.0 / cells as f64,
        )
        .unwrap();
        let (q, _) = structured_maps(&grid, 7);
        let target = vec![0.8; grid.len()];
        let m = maps(&grid, &q, &target);
        let mut ctl = ErgodicController::new(s, &grid, ergodic_config(k)).unwrap();
        assert_eq!(ctl.tsd(&m).len() < grid.len(), coarsened, "{cells} cells");
        let phi = ctl.target_coefficients(&m).to_vec();
        // The definition on every cell: TSD_c ∝ T(q_c, q̄_c), φ = ⟨TSD/ΔA, b_l⟩.
        let basis = CosineBasis::new(&grid, k).unwrap();
        let t: Vec<f64> = q
            .iter()
            .zip(&target)
            .map(|(a, b)| {
                if a < b {
                    s.time_to_target(*a, *b).unwrap().unwrap()
                } else {
                    0.0
                }
            })
            .collect();
        let total: f64 = t.iter().sum();
        let density: Vec<f64> = t.iter().map(|v| v / total / basis.cell_area()).collect();
        let mut want = vec![0.0; basis.len()];
        basis.project(&density, &mut want, &mut Vec::new());
        let w = basis.weights();
        let norm = |v: &[f64]| v.iter().zip(w).map(|(a, w)| w * a * a).sum::<f64>().sqrt();
        let diff: Vec<f64> = phi.iter().zip(&want).map(|(a, b)| a - b).collect();
        let rel = norm(&diff) / norm(&want);
        if coarsened {
            assert!(rel < 0.01, "{cells} cells: φ off by {rel:.2e}");
            assert!(rel > 0.0);
        } else {
            assert!(rel < 1e-14, "{cells} cells: φ off by {rel:.2e}");
        }
    }
}

/// A simple closed loop: one single integrator on a fixed map (fixed TSD), with the fleet history
/// updated every step; `ergodic` chooses the ergodic controller, else seeded random waypoints (the
/// reference: straight legs between independent points, whose metric falls like 1/t). Returns the
/// (t, ergodic metric) samples.
fn ergodic_run(steps: usize, dt: f64, ergodic: bool) -> Vec<(f64, f64)> {
    let grid = Grid::regular(Domain::from_size(1_000.0, 800.0).unwrap(), 50.0, 40.0).unwrap();
    let s = thesis_sensing();
    let mut rng = StdRng::seed_from_u64(21);
    let q = random_map(&mut rng, grid.len(), 0.1, 0.5);
    let target = vec![0.6; grid.len()];
    let m = maps(&grid, &q, &target);
    let mut cfg = ergodic_config(10);
    cfg.u_max = 10.0;
    cfg.boundary_time = dt;
    let mut ctl = ErgodicController::new(s, &grid, cfg).unwrap();
    let mut rw = RandomWaypoints::new(grid.domain(), 10.0, 60.0, 5, dt).unwrap();
    let phi = ctl.target_coefficients(&m).to_vec();
    let mut hist = VisitHistory::new(ctl.basis(), None).unwrap();
    let mut p = Vector2::new(137.0, 591.0);
    let mut out = Vec::new();
    let mut next = 10.0;
    for k in 0..steps {
        hist.record(&[p], dt);
        let t = (k + 1) as f64 * dt;
        if t >= next {
            out.push((t, hist.ergodic_metric(&phi).unwrap()));
            next *= 1.25;
        }
        let fleet = FleetContext::new(0, 1, Some(&hist)).unwrap();
        let u = if ergodic {
            ctl.command(t, p, &m, &fleet)
        } else {
            rw.command(t, p, &m, &fleet)
        };
        p += u * dt;
    }
    out
}

/// Least-squares slope of log E against log t over t ≥ t_min.
fn log_log_slope(samples: &[(f64, f64)], t_min: f64) -> f64 {
    let pts: Vec<(f64, f64)> = samples
        .iter()
        .filter(|(t, _)| *t >= t_min)
        .map(|(t, e)| (t.ln(), e.ln()))
        .collect();
    assert!(pts.len() >= 10);
    let n = pts.len() as f64;
    let (mx, my) = (
        pts.iter().map(|p| p.0).sum::<f64>() / n,
        pts.iter().map(|p| p.1).sum::<f64>() / n,
    );
    pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum::<f64>()
        / pts.iter().map(|p| (p.0 - mx).powi(2)).sum::<f64>()
}

#[test]
fn ergodic_metric_decays_like_one_over_t_for_a_fixed_tsd() {
    // math.md §6 records the expectation "roughly 1/t"; Mathew & Mezić's law gives at least that.
    // Measured here with the default weights (ℓ = L/π): the ergodic controller falls faster (slope
    // −1.82, towards the 1/t² of a bounded Σ Λ (t(c − φ))²), the random-waypoint reference at
    // −0.22, because the coarse modes that now dominate the metric are the ones random flights fill
    // slowly (with ℓ = 1 m: −1.73 and −0.53). The check is the 1/t envelope: slope in [−2.5, −0.5]
    // (decays at least about as fast as 1/t, not yet saturated) and clearly faster than the
    // reference.
    let ergodic = ergodic_run(40_000, 1.0, true);
    let random = ergodic_run(40_000, 1.0, false);
    let (se, sr) = (
        log_log_slope(&ergodic, 400.0),
        log_log_slope(&random, 400.0),
    );
    eprintln!("ergodic metric log-log slope: ergodic controller {se:.3}, random waypoints {sr:.3}");
    assert!((-2.5..=-0.5).contains(&se), "ergodic slope {se}");
    assert!((-1.5..=-0.1).contains(&sr), "reference slope {sr}");
    assert!(se < sr - 0.2, "ergodic {se} vs random {sr}");
    let (e_end, r_end) = (ergodic.last().unwrap().1, random.last().unwrap().1);
    assert!(e_end < 0.1 * r_end, "final metric {e_end} vs {r_end}");
}

#[test]
fn visit_history_forgets_with_its_time_constant() {
    let grid = Grid::regular(Domain::from_size(100.0, 100.0).unwrap(), 10.0, 10.0).unwrap();
    let b = CosineBasis::new(&grid, 3).unwrap();
    let mut h = VisitHistory::new(&b, Some(10.0)).unwrap();
    h.record(&[Vector2::new(10.0, 10.0)], 1.0);
    h.record(&[Vector2::new(90.0, 90.0)], 1.0);
    // Weight after two steps: e^{-1/10}·1 + 1.
    assert!((h.weight() - ((-0.1f64).exp() + 1.0)).abs() < 1e-12);
    let mut c = vec![0.0; 9];
    assert!(h.coefficients(&mut c));
    let mut v1 = vec![0.0; 9];
    let mut v2 = vec![0.0; 9];
    let mut s = Vec::new();
    b.evaluate(Vector2::new(10.0, 10.0), &mut v1, &mut s);
    b.evaluate(Vector2::new(90.0, 90.0), &mut v2, &mut s);
    let a = (-0.1f64).exp();
    for l in 0..9 {
        assert!((c[l] - (a * v1[l] + v2[l]) / (a + 1.0)).abs() < 1e-15);
    }
    assert!(VisitHistory::new(&b, Some(0.0)).is_err());
}

#[test]
fn greedy_flies_to_the_largest_deficit() {
    let grid = thesis_grid();
    let mut rng = StdRng::seed_from_u64(9);
    let q = random_map(&mut rng, grid.len(), 0.4, 0.6);
    let mut t = q.clone();
    t[777] = (q[777] + 0.3).min(1.0);
    let m = maps(&grid, &q, &t);
    let mut g = GreedyController::new(grid.domain(), 15.0, 5.0).unwrap();
    let r = Vector2::new(100.0, 100.0);
    let u = g.command(0.0, r, &m, &FleetContext::single());
    let c = grid.points()[777];
    let to = (Vector2::new(c[0], c[1]) - r).normalize();
    assert!((u.norm() - 15.0).abs() < 1e-9 && u.normalize().dot(&to) > 1.0 - 1e-12);
}

#[test]
fn lawnmower_agents_sweep_their_own_strips() {
    let domain = Domain::from_size(2_000.0, 1_200.0).unwrap();
    let grid = Grid::regular(domain, 100.0, 100.0).unwrap();
    let q = vec![0.5; grid.len()];
    let m = maps(&grid, &q, &q);
    let fleet_size = 3;
    for i in 0..fleet_size {
        let cfg = LawnmowerConfig {
            u_max: 10.0,
            lane_spacing: 100.0,
            lookahead: 30.0,
            boundary_time: 1.0,
        };
        let mut c = LawnmowerController::new(&domain, i, fleet_size, cfg).unwrap();
        let (lo, hi) = (i as f64 * 400.0, (i + 1) as f64 * 400.0);
        let mut p = c.waypoints()[0];
        let mut visited = vec![false; 20 * 4]; // 100 m cells over the strip
        let fleet = FleetContext::new(i, fleet_size, None).unwrap();
        for _ in 0..2_500 {
            let u = c.command(0.0, p, &m, &fleet);
            assert!(u.norm() <= 10.0 + 1e-9);
            p += u;
            assert!(
                p.y >= lo - 1e-9 && p.y <= hi + 1e-9,
                "agent {i} left its strip at {p}"
            );
            let (cx, cy) = ((p.x / 100.0) as usize, ((p.y - lo) / 100.0) as usize);
            visited[cy.min(3) * 20 + cx.min(19)] = true;
        }
        // One loop is 4 lanes × 1.9 km plus turns and the return leg, under 9 km: 25 km covers it.
        assert!(
            visited.iter().all(|v| *v),
            "agent {i} missed cells: {visited:?}"
        );
    }
}

#[test]
fn random_waypoints_are_seeded_and_inside_the_domain() {
    let domain = Domain::new(-500.0, 200.0, 3_000.0, 1_000.0).unwrap();
    let a = RandomWaypoints::new(&domain, 10.0, 60.0, 42, 1.0).unwrap();
    let b = RandomWaypoints::new(&domain, 10.0, 60.0, 42, 1.0).unwrap();
    let c = RandomWaypoints::new(&domain, 10.0, 60.0, 43, 1.0).unwrap();
    let mut differ = 0;
    for k in 0..200 {
        let w = a.waypoint(1, k);
        assert_eq!(w, b.waypoint(1, k));
        assert!(domain.contains([w.x, w.y]));
        differ += usize::from(w != c.waypoint(1, k));
        differ += usize::from(w != a.waypoint(2, k));
    }
    assert_eq!(differ, 400);
}

/// Every controller on one random scenario, for the totality properties.
fn all_controllers(
    grid: &Grid,
    u_max: f64,
    tau: f64,
    seed: u64,
) -> Vec<Box<dyn CoverageController>> {
    let s = thesis_sensing();
    let modes = 3.min(
        grid.regular_shape()
            .unwrap()
            .nx
            .min(grid.regular_shape().unwrap().ny),
    );
    let mut d = direct_config(modes);
    d.u_max = u_max;
    d.boundary_time = tau;
    let mut e = ergodic_config(modes);
    e.u_max = u_max;
    e.boundary_time = tau;
    let lm = LawnmowerConfig {
        u_max,
        lane_spacing: grid.domain().size()[1] / 5.0,
        lookahead: grid.domain().size()[0] / 20.0,
        boundary_time: tau,
    };
    vec![
        Box::new(DirectController::new(s, grid, d).unwrap()),
        Box::new(ErgodicController::new(s, grid, e).unwrap()),
        Box::new(GreedyController::new(grid.domain(), u_max, tau).unwrap()),
        Box::new(LawnmowerController::new(grid.domain(), 1, 2, lm).unwrap()),
        Box::new(RandomWaypoints::new(grid.domain(), u_max, 100.0, seed, tau).unwrap()),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

    #[test]
    fn every_controller_respects_its_bound_never_returns_nan_and_never_points_out(
        seed in any::<u64>(),
        nx in 3usize..9,
        ny in 3usize..9,
        w in 100.0f64..20_000.0,
        h in 100.0f64..20_000.0,
        u_max in 0.5f64..40.0,
        tau in 0.5f64..20.0,
        special in 0usize..4,
    ) {
        let domain = Domain::new(-w / 3.0, 17.0, w, h).unwrap();
        let grid = Grid::regular(domain, w / nx as f64, h / ny as f64).unwrap();
        let mut rng = StdRng::seed_from_u64(seed);
        // Random maps, including exact 0 / 1 and all-met targets.
        let mut q = random_map(&mut rng, grid.len(), 0.0, 1.0);
        let mut t = random_map(&mut rng, grid.len(), 0.0, 1.0);
        match special {
            1 => t.clone_from(&q),
            2 => { q.iter_mut().step_by(2).for_each(|v| *v = 0.0); t.iter_mut().step_by(3).for_each(|v| *v = 1.0); }
            3 => { q.fill(1.0); t.fill(1.0); }
            _ => {}
        }
        let m = maps(&grid, &q, &t);
        let mut ctls = all_controllers(&grid, u_max, tau, seed);
        let basis = CosineBasis::new(&grid, 3.min(nx.min(ny))).unwrap();
        let mut hist = VisitHistory::new(&basis, None).unwrap();
        for _ in 0..rng.random_range(0..4) {
            let p = Vector2::new(rng.random_range(-w / 3.0..2.0 * w / 3.0), rng.random_range(17.0..17.0 + h));
            hist.record(&[p], 1.0);
        }
        let fleet = FleetContext::new(1, 2, Some(&hist)).unwrap();
        for k in 0..12 {
            // Inside, on the walls, and outside the domain.
            let p = match k % 4 {
                0 => Vector2::new(-w / 3.0, rng.random_range(17.0..17.0 + h)),
                1 => Vector2::new(rng.random_range(-w..2.0 * w), rng.random_range(-h..2.0 * h)),
                _ => Vector2::new(rng.random_range(-w / 3.0..2.0 * w / 3.0), rng.random_range(17.0..17.0 + h)),
            };
            let inside = domain.contains([p.x, p.y]);
            let t_now = rng.random_range(0.0..10_000.0);
            for (i, c) in ctls.iter_mut().enumerate() {
                let u = c.command(t_now, p, &m, &fleet);
                prop_assert!(u.iter().all(|v| v.is_finite()), "controller {} gave {}", i, u);
                prop_assert!(u.norm() <= c.u_max() * (1.0 + 1e-12), "controller {} gave {} > {}", i, u.norm(), u_max);
                if inside {
                    let next = p + u * tau;
                    let tol = 1e-9 * (w + h);
                    prop_assert!(
                        next.x >= -w / 3.0 - tol && next.x <= 2.0 * w / 3.0 + tol && next.y >= 17.0 - tol && next.y <= 17.0 + h + tol,
                        "controller {} commands out of the domain: {} + {} τ", i, p, u
                    );
                }
            }
        }
        // Non-finite positions hold.
        for c in ctls.iter_mut() {
            prop_assert_eq!(c.command(0.0, Vector2::new(f64::NAN, 0.0), &m, &fleet), Vector2::zeros());
        }
    }
}

#[test]
fn ergodic_control_heads_for_where_the_fleet_has_not_been() {
    // Every target met: the TSD falls back to uniform. The fleet's shared history is all in the left
    // half, so an agent in the middle must head right; with the history mirrored, left.
    let grid = Grid::regular(Domain::from_size(4_000.0, 2_000.0).unwrap(), 200.0, 200.0).unwrap();
    let q = vec![0.7; grid.len()];
    let m = maps(&grid, &q, &q);
    let mut ctl = ErgodicController::new(thesis_sensing(), &grid, ergodic_config(8)).unwrap();
    let phi0 = ctl.target_coefficients(&m)[0];
    assert!((phi0 - 1.0 / (4_000.0f64 * 2_000.0).sqrt()).abs() < 1e-15);
    for (side, sign) in [(0.0, 1.0), (2_000.0, -1.0)] {
        let mut h = VisitHistory::new(ctl.basis(), None).unwrap();
        let mut rng = StdRng::seed_from_u64(4);
        for _ in 0..500 {
            let ps: Vec<Vector2<f64>> = (0..3)
                .map(|_| {
                    Vector2::new(
                        side + rng.random_range(0.0..2_000.0),
                        rng.random_range(0.0..2_000.0),
                    )
                })
                .collect();
            h.record(&ps, 5.0);
        }
        let mut c = vec![0.0; 64];
        assert!(h.coefficients(&mut c));
        // A probability measure: c_0 = φ_0 = 1/h_0.
        assert!((c[0] - phi0).abs() < 1e-15);
        let fleet = FleetContext::new(2, 3, Some(&h)).unwrap();
        let u = ctl.command(0.0, Vector2::new(2_000.0, 1_000.0), &m, &fleet);
        assert!((u.norm() - 15.0).abs() < 1e-9, "{u}");
        assert!(
            sign * u.x > 0.9 * 15.0,
            "history on the {side} side: u = {u}"
        );
    }
}
