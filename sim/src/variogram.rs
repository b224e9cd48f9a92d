//! Kernel hyperparameters from data by the empirical spatiotemporal semi-variogram (thesis appendix,
//! Def. 5.9-5.10, Corollary 5.6): γ(d_t, d_s) = σ²(1 − k_t(d_t) ρ(d_s)) for a separable kernel with
//! unit-variance factors, fitted by weighted least squares for every kernel pair.

use std::fmt;

use clarity_server::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::wind::WindDataset;

/// Binned ½ E[(z(t,p) − z(t',p'))²] over pairs with |t − t'| and ‖p − p'‖ in each bin, both wind
/// components pooled (they share the kernel).
#[derive(Debug, Clone)]
pub struct EmpiricalVariogram {
    /// Bin centres: time lag (s) and distance (m).
    pub time_lags: Vec<f64>,
    pub distances: Vec<f64>,
    /// γ per bin, [time bin][distance bin], and the number of pairs in it.
    pub gamma: Vec<f64>,
    pub counts: Vec<u64>,
}

impl EmpiricalVariogram {
    /// From `pairs` random pairs of samples of the dataset's lattice (seeded), with time lags up to
    /// `max_lag_t` s and distances up to `max_lag_s` m in `bins_t` × `bins_s` uniform bins.
    pub fn from_dataset(
        data: &WindDataset,
        max_lag_t: f64,
        max_lag_s: f64,
        (bins_t, bins_s): (usize, usize),
        pairs: usize,
        seed: u64,
    ) -> Self {
        let (nt, ny, nx) = (data.times.len(), data.y.len(), data.x.len());
        let mut rng = StdRng::seed_from_u64(seed);
        let mut sum = vec![0.0; bins_t * bins_s];
        let mut counts = vec![0u64; bins_t * bins_s];
        // Offsets are drawn in index space over a window covering the lags asked for.
        let step = |c: &[f64]| (c[c.len() - 1] - c[0]) / (c.len() - 1) as f64;
        let win =
            |max: f64, c: &[f64], n: usize| ((max / step(c)).ceil() as i64).clamp(0, n as i64 - 1);
        let (wt, wy, wx) = (
            win(max_lag_t, &data.times, nt),
            win(max_lag_s, &data.y, ny),
            win(max_lag_s, &data.x, nx),
        );
        let at = |f: &[f32], t: usize, y: usize, x: usize| f[(t * ny + y) * nx + x] as f64;
        let mut drawn = 0;
        let mut tries = 0;
        while drawn < pairs && tries < pairs * 20 {
            tries += 1;
            let (t1, y1, x1) = (
                rng.random_range(0..nt),
                rng.random_range(0..ny),
                rng.random_range(0..nx),
            );
            let t2 = t1 as i64 + rng.random_range(0..=wt);
            let y2 = y1 as i64 + rng.random_range(-wy..=wy);
            let x2 = x1 as i64 + rng.random_range(-wx..=wx);
            if t2 >= nt as i64 || y2 < 0 || y2 >= ny as i64 || x2 < 0 || x2 >= nx as i64 {
                continue;
            }
            let (t2, y2, x2) = (t2 as usize, y2 as usize, x2 as usize);
            let lag_t = data.times[t2] - data.times[t1];
            let lag_s = (data.x[x2] - data.x[x1]).hypot(data.y[y2] - data.y[y1]);
            if lag_t > max_lag_t || lag_s > max_lag_s {
                continue;
            }
            let bt = ((lag_t / max_lag_t * bins_t as f64) as usize).min(bins_t - 1);
            let bs = ((lag_s / max_lag_s * bins_s as f64) as usize).min(bins_s - 1);
            let du = at(&data.u, t2, y2, x2) - at(&data.u, t1, y1, x1);
            let dv = at(&data.v, t2, y2, x2) - at(&data.v, t1, y1, x1);
            sum[bt * bins_s + bs] += 0.25 * (du * du + dv * dv);
            counts[bt * bins_s + bs] += 1;
            drawn += 1;
        }
        EmpiricalVariogram {
            time_lags: (0..bins_t)
                .map(|b| (b as f64 + 0.5) * max_lag_t / bins_t as f64)
                .collect(),
            distances: (0..bins_s)
                .map(|b| (b as f64 + 0.5) * max_lag_s / bins_s as f64)
                .collect(),
            gamma: sum
                .iter()
                .zip(&counts)
                .map(|(s, c)| if *c > 0 { s / *c as f64 } else { 0.0 })
                .collect(),
            counts,
        }
    }
}

/// One kernel pair's least-squares fit.
#[derive(Debug, Clone, Copy)]
pub struct KernelFit {
    pub temporal: TemporalKernel,
    pub spatial: SpatialKernel,
    /// √(Σ w (γ − γ̂)² / Σ w γ²), w = pairs per bin: the fit's relative RMS residual.
    pub residual: f64,
}

impl KernelFit {
    /// The pair's name, `temporal × spatial` in the mission spec's spelling.
    pub fn name(&self) -> KernelPair {
        KernelPair {
            temporal: self.temporal.smoothness(),
            spatial: self.spatial.shape(),
        }
    }
}

/// A kernel's name as the mission spec's JSON spells it (`model.temporal.kind`,
/// `model.spatial.kind`): `matern12`, `matern32`, `matern52`, `squared_exponential`. The command
/// line prints these names only, so that what it says can be pasted into a spec, the API answers
/// with the same words and the dashboard's setup form submits them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KernelName {
    Temporal(Matern),
    Spatial(SpatialShape),
}

impl fmt::Display for KernelName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // The serde names of clarity_server::model::kernel (a test checks them against serde).
        f.write_str(match self {
            KernelName::Temporal(Matern::Half) => "matern12",
            KernelName::Temporal(Matern::ThreeHalves) => "matern32",
            KernelName::Temporal(Matern::FiveHalves) => "matern52",
            KernelName::Spatial(SpatialShape::Matern12) => "matern12",
            KernelName::Spatial(SpatialShape::Matern32) => "matern32",
            KernelName::Spatial(SpatialShape::Matern52) => "matern52",
            KernelName::Spatial(SpatialShape::SquaredExponential) => "squared_exponential",
        })
    }
}

/// A separable kernel's two names, printed `temporal × spatial` (`matern12 × matern32`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KernelPair {
    pub temporal: Matern,
    pub spatial: SpatialShape,
}

impl KernelPair {
    /// The names of a field model's kernels.
    pub fn of(temporal: &TemporalKernel, spatial: &SpatialKernel) -> Self {
        Self {
            temporal: temporal.smoothness(),
            spatial: spatial.shape(),
        }
    }
}

impl fmt::Display for KernelPair {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} × {}",
            KernelName::Temporal(self.temporal),
            KernelName::Spatial(self.spatial)
        )
    }
}

/// How much worse than the best residual a pair with a Matérn-1/2 temporal kernel may fit and
/// still be preferred: 10 %.
pub const HALF_PREFERENCE: f64 = 1.1;

/// Why [`preferred`] picked its pair.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preference {
    /// The best fit already has a Matérn-1/2 temporal kernel.
    BestIsHalf,
    /// A Matérn-1/2 temporal pair within 10 % of the best residual, instead of the best.
    HalfWithinTenPercent,
    /// No Matérn-1/2 temporal pair fits within 10 %: the best.
    Best,
}

/// The pair a scenario flies with among `fits` (best first, as [`fit_all`] returns them): the
/// best-fitting pair whose temporal kernel is Matérn-1/2, if its residual is within 10 % of the
/// best ([`HALF_PREFERENCE`]), else the best. A ν = 1/2 filter has one state per grid node instead
/// of two or three: 4-9× less filter work (math.md §3) for a fit barely worse.
pub fn preferred(fits: &[KernelFit]) -> Option<(&KernelFit, Preference)> {
    let best = fits.first()?;
    if best.temporal.smoothness() == Matern::Half {
        return Some((best, Preference::BestIsHalf));
    }
    Some(
        fits.iter()
            .find(|f| {
                f.temporal.smoothness() == Matern::Half
                    && f.residual <= HALF_PREFERENCE * best.residual
            })
            .map_or((best, Preference::Best), |f| {
                (f, Preference::HalfWithinTenPercent)
            }),
    )
}

/// The temporal and spatial shapes a fit tries, every pair of them.
pub const TEMPORAL_SHAPES: [Matern; 3] = [Matern::Half, Matern::ThreeHalves, Matern::FiveHalves];
pub const SPATIAL_SHAPES: [SpatialShape; 4] = [
    SpatialShape::Matern12,
    SpatialShape::Matern32,
    SpatialShape::Matern52,
    SpatialShape::SquaredExponential,
];

/// Fits σ, ℓ_t, ℓ_s of one kernel pair. σ² enters γ linearly, so for each (ℓ_t, ℓ_s) it has a
/// closed-form weighted least-squares value (variable projection); (log ℓ_t, log ℓ_s) is searched
/// on a coarse grid and then refined by a shrinking pattern search.
pub fn fit_pair(v: &EmpiricalVariogram, nu: Matern, shape: SpatialShape) -> Option<KernelFit> {
    let bins_s = v.distances.len();
    let eval = |lt: f64, ls: f64| -> Option<(f64, f64)> {
        let kt = TemporalKernel::new(nu, 1.0, lt).ok()?;
        let ks = SpatialKernel::new(shape, ls).ok()?;
        let (mut num, mut den) = (0.0, 0.0);
        let g = |b: usize| {
            1.0 - kt.covariance(v.time_lags[b / bins_s])
                * ks.correlation_at(v.distances[b % bins_s])
        };
        for (b, (&gamma, &c)) in v.gamma.iter().zip(&v.counts).enumerate() {
            let (w, g) = (c as f64, g(b));
            num += w * gamma * g;
            den += w * g * g;
        }
        if den <= 0.0 {
            return None;
        }
        let s2 = (num / den).max(1e-12);
        let res: f64 = v
            .gamma
            .iter()
            .zip(&v.counts)
            .enumerate()
            .map(|(b, (&gamma, &c))| c as f64 * (gamma - s2 * g(b)).powi(2))
            .sum();
        Some((res, s2))
    };
    let (t_hi, s_hi) = (v.time_lags[v.time_lags.len() - 1], v.distances[bins_s - 1]);
    let (t_range, s_range) = (
        (t_hi / 50.0).ln()..=(t_hi * 20.0).ln(),
        (s_hi / 50.0).ln()..=(s_hi * 20.0).ln(),
    );
    let mut best: Option<(f64, f64, f64, f64)> = None;
    let n = 40;
    for i in 0..=n {
        for j in 0..=n {
            let a = t_range.start() + (t_range.end() - t_range.start()) * i as f64 / n as f64;
            let b = s_range.start() + (s_range.end() - s_range.start()) * j as f64 / n as f64;
            if let Some((r, s2)) = eval(a.exp(), b.exp())
                && best.is_none_or(|bb| r < bb.0)
            {
                best = Some((r, a, b, s2));
            }
        }
    }
    let (mut r, mut a, mut b, mut s2) = best?;
    let mut step = (t_range.end() - t_range.start()) / n as f64;
    while step > 1e-4 {
        let mut improved = false;
        for (da, db) in [(step, 0.0), (-step, 0.0), (0.0, step), (0.0, -step)] {
            if let Some((r2, s22)) = eval((a + da).exp(), (b + db).exp())
                && r2 < r
            {
                (r, a, b, s2) = (r2, a + da, b + db, s22);
                improved = true;
            }
        }
        if !improved {
            step *= 0.5;
        }
    }
    let total: f64 = v
        .gamma
        .iter()
        .zip(&v.counts)
        .map(|(g, c)| *c as f64 * g * g)
        .sum();
    Some(KernelFit {
        temporal: TemporalKernel::new(nu, s2.sqrt(), a.exp()).ok()?,
        spatial: SpatialKernel::new(shape, b.exp()).ok()?,
        residual: (r / total.max(f64::MIN_POSITIVE)).sqrt(),
    })
}

/// Every kernel pair's fit, best (smallest residual) first.
pub fn fit_all(v: &EmpiricalVariogram) -> Vec<KernelFit> {
    let mut fits: Vec<KernelFit> = TEMPORAL_SHAPES
        .iter()
        .flat_map(|nu| {
            SPATIAL_SHAPES
                .iter()
                .filter_map(move |s| fit_pair(v, *nu, *s))
        })
        .collect();
    fits.sort_by(|a, b| a.residual.total_cmp(&b.residual));
    fits
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernel_names_are_the_mission_spec_s() {
        for nu in TEMPORAL_SHAPES {
            assert_eq!(
                serde_json::to_value(nu).unwrap(),
                KernelName::Temporal(nu).to_string()
            );
        }
        for shape in SPATIAL_SHAPES {
            assert_eq!(
                serde_json::to_value(shape).unwrap(),
                KernelName::Spatial(shape).to_string()
            );
        }
        let pair = KernelPair {
            temporal: Matern::FiveHalves,
            spatial: SpatialShape::SquaredExponential,
        };
        assert_eq!(pair.to_string(), "matern52 × squared_exponential");
    }

    fn fit(nu: Matern, residual: f64) -> KernelFit {
        KernelFit {
            temporal: TemporalKernel::new(nu, 1.0, 1.0).unwrap(),
            spatial: SpatialKernel::new(SpatialShape::Matern12, 1.0).unwrap(),
            residual,
        }
    }

    #[test]
    fn a_matern12_temporal_pair_within_ten_percent_of_the_best_is_preferred() {
        let within = [fit(Matern::FiveHalves, 0.10), fit(Matern::Half, 0.109)];
        let (f, why) = preferred(&within).unwrap();
        assert_eq!(
            (f.temporal.smoothness(), why),
            (Matern::Half, Preference::HalfWithinTenPercent)
        );
        let beyond = [fit(Matern::FiveHalves, 0.10), fit(Matern::Half, 0.111)];
        let (f, why) = preferred(&beyond).unwrap();
        assert_eq!(
            (f.temporal.smoothness(), why),
            (Matern::FiveHalves, Preference::Best)
        );
        let (_, why) = preferred(&[fit(Matern::Half, 0.2)]).unwrap();
        assert_eq!(why, Preference::BestIsHalf);
        assert!(preferred(&[]).is_none());
    }
}
