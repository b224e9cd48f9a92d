//! Readings whose residual clones the conservative filter has dropped, and how much a new reading
//! repeats them (server/docs/estimator.md, "Places read again after their clones are gone").
//!
//! The kriging residual at a place is nearly a fixed bias over a mission (ℓ_t of hours), so a
//! reading at a place read before repeats that earlier reading's residual. While the earlier
//! reading is a clone the filter conditions on it and the repetition is exact; once its clone is
//! gone, the filter can no longer tell the new residual from fresh noise. [`Revisits`] remembers
//! where and when such readings were taken, so that a new one's innovation variance can be
//! inflated by [`inflation`] for the earlier readings it repeats.

use std::collections::HashMap;
use std::sync::Arc;

use crate::model::kernel::distance;

/// A residual correlation coefficient below this no longer makes a repetition: the base
/// inflation κ covers it.
const NEGLIGIBLE_COEFFICIENT: f64 = 0.05;

/// From sampled (distance m, residual correlation coefficient) pairs: the distance from which
/// every sample is negligible, so that readings farther apart never count as repetitions (the
/// largest distance sampled if none is).
pub(crate) fn coefficient_reach(mut samples: Vec<(f64, f64)>) -> f64 {
    samples.retain(|(d, _)| d.is_finite());
    samples.sort_by(|a, b| a.0.total_cmp(&b.0));
    // A NaN coefficient counts as correlated.
    let Some(last) = samples
        .iter()
        .rposition(|(_, c)| c.is_nan() || c.abs() >= NEGLIGIBLE_COEFFICIENT)
    else {
        return 0.0;
    };
    let d = samples[last].0;
    samples[last..]
        .iter()
        .map(|s| s.0)
        .find(|&x| x > d)
        .unwrap_or(d)
}

/// κ_b for a reading that repeats n earlier readings whose clones are gone: κ while n is small,
/// then c n (n + 1) with c = κ/(κ − 1).
///
/// If readings i = 0, 1, 2, … all measure the same residual innovation (correlation 1) and the
/// filter takes them as independent with variance κ_i times the truth, the model dominates the
/// truth iff Σ 1/κ_i ≤ 1 (11ᵀ ⪯ diag(κ) iff Σ 1/κ_i ≤ 1). The first reading has κ_0 = κ; the
/// rest share what is left, 1 − 1/κ = 1/c, as Σ_{n≥1} 1/(c n (n + 1)) = 1/c, for any number of
/// repetitions, where a fixed κ = 2 pays for one. For two readings with correlation ρ the
/// condition is (κ_0 − 1)(κ_1 − 1) ≥ ρ², so a partial repetition counts as ρ² of a full one.
pub(crate) fn inflation(kappa: f64, n: f64) -> f64 {
    let c = kappa / (kappa - 1.0);
    kappa.max(c * n * (n + 1.0))
}

/// A reading whose clone was dropped, with its kriging weights `W`.
#[derive(Debug, Clone)]
pub(crate) struct Remembered<W> {
    pub(crate) position: [f64; 2],
    pub(crate) time: f64,
    /// Var η/σ²: the prior variance of its innovation, before inflation.
    pub(crate) innovation: f64,
    pub(crate) weights: W,
}

/// The remembered readings a new one's correlation is computed with; farther ones count in full.
pub(crate) const EXACT_CANDIDATES: usize = 64;

/// The readings whose clones were dropped, in buckets of the reach so that a look-up reads
/// 3 × 3 buckets. The buckets are shared between copies (the fixed-lag buffer refreshes one
/// every few steps) and copied on write, one bucket at a time.
#[derive(Debug, Clone)]
pub(crate) struct Revisits<W> {
    reach: f64,
    buckets: HashMap<(i64, i64), Arc<Vec<Remembered<W>>>>,
}

impl<W: Clone> Revisits<W> {
    /// `reach`: the distance from which two readings' residuals are no longer correlated enough
    /// to count ([`coefficient_reach`]).
    pub(crate) fn new(reach: f64) -> Self {
        Revisits {
            reach,
            buckets: HashMap::new(),
        }
    }

    /// The distance from which two readings' residuals no longer count as correlated.
    pub(crate) fn reach(&self) -> f64 {
        self.reach
    }

    fn key(&self, r: [f64; 2]) -> (i64, i64) {
        (
            (r[0] / self.reach).floor() as i64,
            (r[1] / self.reach).floor() as i64,
        )
    }

    /// Remembers a reading at `position`, taken at `time`, whose clone is dropped.
    pub(crate) fn record(&mut self, position: [f64; 2], time: f64, innovation: f64, weights: W) {
        if self.reach > 0.0 && innovation > 0.0 {
            let key = self.key(position);
            Arc::make_mut(self.buckets.entry(key).or_default()).push(Remembered {
                position,
                time,
                innovation,
                weights,
            });
        }
    }

    /// n for a new reading at `r`: Σ ρ_p² over the remembered readings p within the reach and
    /// closer than `screened_from`, with `rho` the correlation of the new reading's innovation
    /// with each (clamped to [−1, 1]). `rho` is asked of the [`EXACT_CANDIDATES`] nearest only;
    /// each farther one counts as a full repetition (ρ² ≤ 1), so that a place read very often
    /// costs a bounded look-up and is never undercounted.
    pub(crate) fn repetitions(
        &self,
        r: [f64; 2],
        screened_from: f64,
        mut rho: impl FnMut(&Remembered<W>) -> f64,
    ) -> f64 {
        let reach = self.reach.min(screened_from);
        if reach.is_nan() || reach <= 0.0 || self.buckets.is_empty() {
            return 0.0;
        }
        let (i, j) = self.key(r);
        let mut near: Vec<(f64, &Remembered<W>)> = Vec::new();
        for di in -1..=1 {
            for dj in -1..=1 {
                for p in self
                    .buckets
                    .get(&(i + di, j + dj))
                    .into_iter()
                    .flat_map(|b| b.iter())
                {
                    let d = distance(p.position, r);
                    if d < reach {
                        near.push((d, p));
                    }
                }
            }
        }
        let exact = near.len().min(EXACT_CANDIDATES);
        if near.len() > exact {
            near.select_nth_unstable_by(exact, |a, b| a.0.total_cmp(&b.0));
        }
        let counted: f64 = near[..exact]
            .iter()
            .map(|(_, p)| rho(p).clamp(-1.0, 1.0))
            .filter(|c| c.is_finite())
            .map(|c| c * c)
            .sum();
        counted + (near.len() - exact) as f64
    }

    /// Readings remembered.
    #[cfg(test)]
    fn len(&self) -> usize {
        self.buckets.values().map(|b| b.len()).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reach_is_the_first_distance_past_the_last_correlated_sample() {
        let samples = vec![
            (0.0, 1.0),
            (10.0, 0.7),
            (20.0, 0.02),
            (30.0, -0.4),
            (40.0, 0.01),
            (50.0, 0.02),
        ];
        assert_eq!(coefficient_reach(samples), 40.0);
        // Never negligible: the whole sampled range.
        assert_eq!(coefficient_reach(vec![(0.0, 1.0), (10.0, 0.5)]), 10.0);
        assert_eq!(coefficient_reach(Vec::new()), 0.0);
    }

    #[test]
    fn the_inflation_schedule_pays_for_any_number_of_full_repetitions() {
        // Σ 1/κ_n over n = 0, 1, 2, … full repetitions reaches 1 and no more, for either base.
        for kappa in [2.0, 3.0] {
            let total: f64 = (0..100_000).map(|n| 1.0 / inflation(kappa, n as f64)).sum();
            assert!(total <= 1.0 && total > 0.9999, "κ = {kappa}: {total}");
            assert_eq!(inflation(kappa, 0.0), kappa);
            assert_eq!(inflation(kappa, 0.5), kappa);
        }
        assert_eq!(inflation(2.0, 1.0), 4.0);
    }

    #[test]
    fn readings_within_reach_count_by_their_squared_correlation_unless_screened() {
        let mut v = Revisits::new(100.0);
        v.record([1000.0, 1000.0], 0.0, 0.1, ());
        v.record([1050.0, 1000.0], 5.0, 0.1, ());
        v.record([5000.0, 1000.0], 0.0, 0.1, ());
        // Nothing to repeat: not remembered.
        v.record([1000.0, 1000.0], 0.0, 0.0, ());
        assert_eq!(v.len(), 3);
        // ρ = 1 for the one at the same time, 1/2 for the later one.
        let rho = |p: &Remembered<()>| if p.time == 0.0 { 1.0 } else { 0.5 };
        assert!((v.repetitions([1000.0, 1000.0], f64::INFINITY, rho) - 1.25).abs() < 1e-12);
        // Clamped to a correlation, and a NaN counts as nothing.
        assert_eq!(v.repetitions([1000.0, 1000.0], f64::INFINITY, |_| 3.0), 2.0);
        assert_eq!(
            v.repetitions([1000.0, 1000.0], f64::INFINITY, |_| f64::NAN),
            0.0
        );
        // A clone 10 m away screens the one at 50 m, not the one at the same place.
        assert!((v.repetitions([1000.0, 1000.0], 10.0, rho) - 1.0).abs() < 1e-12);
        assert_eq!(v.repetitions([1000.0, 1000.0], 0.0, rho), 0.0);
        // Across a bucket border, within reach; nothing beyond it.
        assert_eq!(v.repetitions([1000.0, 900.5], f64::INFINITY, |_| 1.0), 1.0);
        assert_eq!(v.repetitions([3000.0, 3000.0], f64::INFINITY, |_| 1.0), 0.0);
    }

    #[test]
    fn past_the_nearest_candidates_each_reading_counts_in_full() {
        let mut v = Revisits::new(100.0);
        for k in 0..EXACT_CANDIDATES + 3 {
            v.record([1000.0 + k as f64, 1000.0], 0.0, 0.1, k);
        }
        let mut asked = Vec::new();
        let n = v.repetitions([1000.0, 1000.0], f64::INFINITY, |p| {
            asked.push(p.weights);
            0.5
        });
        asked.sort();
        // The nearest are asked; the three farthest count as 1 each.
        assert_eq!(asked, (0..EXACT_CANDIDATES).collect::<Vec<_>>());
        assert!(
            (n - (0.25 * EXACT_CANDIDATES as f64 + 3.0)).abs() < 1e-12,
            "{n}"
        );
        // A copy shares the buckets until one of them is written.
        let mut copy = v.clone();
        copy.record([1000.0, 1000.0], 0.0, 0.1, 99);
        assert_eq!(
            (v.len(), copy.len()),
            (EXACT_CANDIDATES + 3, EXACT_CANDIDATES + 4)
        );
    }
}
