//! Readings that arrive after their step closed, assimilated at their own time (a fixed-lag
//! re-filter; server/docs/estimator.md, "Late readings").
//!
//! The filter's state is Markov in time, so a reading of an earlier time can be assimilated
//! exactly by going back: [`FixedLag`] keeps copies of the filter at the times of recent steps and
//! the readings of every step since the oldest copy. A step whose readings include some of an
//! earlier step restarts the filter from the newest copy before them and replays the steps since,
//! each with the late readings of its interval merged in: the result is the filter that had them on
//! time, bit for bit ([`crate::mission::step::filter_step`] puts every step's readings in one canonical
//! order). Copies are taken every [`CHECKPOINT_PERIOD`] steps and the two newest are kept, so a
//! reading is accepted if it is later than [`horizon_step`] of the last closed step: at least
//! [`CHECKPOINT_PERIOD`] steps back. A step with late readings costs up to
//! 2 × [`CHECKPOINT_PERIOD`] filter steps; one without costs nothing more.

use std::collections::VecDeque;

use crate::mission::step::{Reading, StepRefused, filter_step};
use crate::model::filter::Filter;

/// Steps between two kept copies of the filter.
pub const CHECKPOINT_PERIOD: u64 = 4;

/// Copies of the filter's state a mission holds: the live one and two kept copies. The memory
/// budget counts all of them in full, although a copy shares the covariance (of each tile) that
/// has not changed since it was taken (server/docs/estimator.md, "Late readings").
pub const FILTER_COPIES: u64 = 3;

/// The oldest step the filter can go back to once step `k` is assimilated (the step of its oldest
/// kept copy): a reading must be later than this step's time.
pub fn horizon_step(k: u64) -> u64 {
    (k / CHECKPOINT_PERIOD * CHECKPOINT_PERIOD).saturating_sub(CHECKPOINT_PERIOD)
}

/// A copy of the filter as it was at a step time, after that step's readings.
struct Kept {
    step: u64,
    time: f64,
    filter: Filter,
}

/// A step the filter went through since the oldest copy: its time and its readings, in the
/// canonical order they were assimilated in.
struct Passed {
    step: u64,
    time: f64,
    readings: Vec<Reading>,
}

/// What one step did.
#[derive(Debug, Default, PartialEq)]
pub struct Stepped {
    /// Why (part of) an update was refused, in order; the filter then went on from its last good
    /// state.
    pub refused: Vec<StepRefused>,
    /// The readings of earlier steps that were assimilated at their own times.
    pub late: usize,
}

/// Kept copies of one mission's filter and the readings since the oldest.
pub struct FixedLag {
    kept: VecDeque<Kept>,
    passed: VecDeque<Passed>,
}

impl FixedLag {
    /// The buffer of a filter at `step` (its time is the filter's).
    pub fn new(filter: &Filter, step: u64) -> Self {
        Self {
            kept: VecDeque::from([Kept {
                step,
                time: filter.time(),
                filter: filter.clone(),
            }]),
            passed: VecDeque::new(),
        }
    }

    /// The time of the last step the filter went through.
    fn last_time(&self) -> f64 {
        self.passed
            .back()
            .map(|p| p.time)
            .or_else(|| self.kept.back().map(|k| k.time))
            .unwrap_or(f64::NEG_INFINITY)
    }

    /// Steps `live` (the filter after the previous step) to `step` at `time` with `readings`:
    /// those of this step's interval as [`filter_step`] does, those of earlier intervals at their own
    /// times by the replay described in the module docs.
    pub fn step(
        &mut self,
        live: &mut Filter,
        step: u64,
        time: f64,
        readings: Vec<Reading>,
    ) -> Stepped {
        let previous = self.last_time();
        let (mut late, mut current): (Vec<Reading>, Vec<Reading>) =
            readings.into_iter().partition(|r| r.time <= previous);
        let mut refusals = Vec::new();
        let mut placed = 0;
        if !late.is_empty() {
            let earliest = late.iter().map(|r| r.time).fold(f64::INFINITY, f64::min);
            let before = late.len();
            if let Some(from) = self.kept.iter().rposition(|k| k.time < earliest) {
                self.replay(live, from, &mut late, &mut refusals);
            }
            placed = before - late.len();
            // What the replay could not place (none, when the core's horizon held) is dropped.
            if !late.is_empty() {
                refusals.push(StepRefused::TooLate {
                    count: late.len(),
                    oldest_s: self.kept.front().map_or(f64::NAN, |k| k.time),
                });
            }
        }
        refusals.extend(filter_step(live, &mut current, time));
        self.passed.push_back(Passed {
            step,
            time,
            readings: current,
        });
        if step.is_multiple_of(CHECKPOINT_PERIOD) {
            self.keep(live, step, time);
        }
        Stepped {
            refused: refusals,
            late: placed,
        }
    }

    /// Restarts `live` from kept copy `from` and replays every step since, placing each late
    /// reading in the step of its interval (it is taken out of `late`); later kept copies are
    /// refreshed on the way.
    fn replay(
        &mut self,
        live: &mut Filter,
        from: usize,
        late: &mut Vec<Reading>,
        refusals: &mut Vec<StepRefused>,
    ) {
        let start = &self.kept[from];
        let (start_step, mut previous) = (start.step, start.time);
        live.clone_from(&start.filter);
        for p in self.passed.iter_mut().filter(|p| p.step > start_step) {
            let (mine, rest): (Vec<Reading>, Vec<Reading>) = std::mem::take(late)
                .into_iter()
                .partition(|r| r.time > previous && r.time <= p.time);
            *late = rest;
            p.readings.extend(mine);
            // The step's readings as first assimilated, or with late ones added: either way the
            // same function on the same state gives the same numbers.
            let step = p.step;
            refusals.extend(
                filter_step(live, &mut p.readings, p.time)
                    .into_iter()
                    .map(|cause| StepRefused::Replay {
                        step,
                        cause: Box::new(cause),
                    }),
            );
            previous = p.time;
            if let Some(k) = self.kept.iter_mut().find(|k| k.step == p.step) {
                k.filter.clone_from(live);
            }
        }
    }

    /// Keeps a copy of `live` at `step`, reusing the buffers of the copy it retires.
    fn keep(&mut self, live: &Filter, step: u64, time: f64) {
        let horizon = horizon_step(step);
        let mut retired = None;
        while self.kept.front().is_some_and(|k| k.step < horizon) {
            retired = self.kept.pop_front();
        }
        let filter = match retired {
            Some(mut k) => {
                k.filter.clone_from(live);
                k.filter
            }
            None => live.clone(),
        };
        self.kept.push_back(Kept { step, time, filter });
        if let Some(oldest) = self.kept.front().map(|k| k.step) {
            self.passed.retain(|p| p.step > oldest);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::estimator::{Assimilation, Estimator, EstimatorConfig, FieldModel};
    use crate::model::grid::{Domain, Grid};
    use crate::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};

    fn filter(assimilation: Assimilation, shape: SpatialShape) -> Filter {
        let grid =
            Grid::regular(Domain::new(0.0, 0.0, 800.0, 600.0).unwrap(), 100.0, 100.0).unwrap();
        let model = FieldModel {
            temporal: TemporalKernel::new(Matern::Half, 2.0, 3600.0).unwrap(),
            spatial: SpatialKernel::new(shape, 500.0).unwrap(),
            noise_std: 0.5,
            components: 1,
        };
        let config = EstimatorConfig::for_model(&model, assimilation);
        Estimator::new(grid, model, config, 0.0).unwrap().into()
    }

    /// Agent `a`'s reading `k` (every 5 s, off the grid, a value that varies).
    fn reading(a: u32, k: u64) -> Reading {
        let t = 5.0 * k as f64 - 1.0 * f64::from(a);
        Reading {
            agent: a,
            sequence: k,
            time: t,
            position: [
                (37.0 + 29.0 * k as f64 + 200.0 * f64::from(a)) % 760.0 + 20.0,
                143.0 + 17.0 * f64::from(a),
            ],
            values: vec![(0.01 * t).sin() + 0.1 * f64::from(a)],
        }
    }

    fn bits(e: &Filter) -> Vec<u64> {
        let mut v = vec![0.0; e.grid().len()];
        e.variance_map_into(&mut v).unwrap();
        let mut out: Vec<u64> = v.iter().map(|x| x.to_bits()).collect();
        out.extend(e.mean_map(0).unwrap().iter().map(|x| x.to_bits()));
        out
    }

    /// Runs 20 steps of two agents; the readings in `delay` (agent, step) arrive `by` steps late.
    fn run(
        (assimilation, shape): (Assimilation, SpatialShape),
        delay: &[(u32, u64)],
        by: u64,
    ) -> (Filter, usize) {
        let mut live = filter(assimilation, shape);
        let mut lag = FixedLag::new(&live, 0);
        let mut late = 0;
        for k in 1..=20u64 {
            let mut batch = Vec::new();
            for a in 0..2 {
                if !delay.contains(&(a, k)) {
                    batch.push(reading(a, k));
                }
                if k > by && delay.contains(&(a, k - by)) {
                    batch.push(reading(a, k - by));
                }
            }
            let s = lag.step(&mut live, k, 5.0 * k as f64, batch);
            assert_eq!(s.refused, [], "step {k}");
            late += s.late;
        }
        (live, late)
    }

    #[test]
    fn late_readings_give_the_filter_that_had_them_on_time_bit_for_bit() {
        let methods = [
            Assimilation::Conservative,
            Assimilation::White,
            Assimilation::Exact,
        ];
        // Local kriging (Matérn-1/2) and exact kriging (a smooth kernel).
        let shapes = [SpatialShape::Matern12, SpatialShape::SquaredExponential];
        for case in methods.into_iter().flat_map(|m| shapes.map(|s| (m, s))) {
            let (on_time, none) = run(case, &[], 0);
            assert_eq!(none, 0);
            // Late by 1 to 4 steps (4 = CHECKPOINT_PERIOD, the least the horizon allows), across
            // the steps where copies are taken.
            for by in 1..=CHECKPOINT_PERIOD {
                let delayed = [(0, 3), (1, 4), (0, 8), (1, 9), (0, 13)];
                let (late, n) = run(case, &delayed, by);
                assert_eq!(n, delayed.len(), "{case:?} by {by}");
                assert_eq!(bits(&late), bits(&on_time), "{case:?}, {by} steps late");
            }
        }
    }

    #[test]
    fn the_horizon_is_at_least_a_period_back_and_the_buffer_has_its_copy() {
        let mut live = filter(Assimilation::Conservative, SpatialShape::Matern12);
        let mut lag = FixedLag::new(&live, 0);
        for k in 1..=30u64 {
            let h = horizon_step(k);
            assert!(
                h + CHECKPOINT_PERIOD <= k.max(CHECKPOINT_PERIOD),
                "step {k}: {h}"
            );
            lag.step(&mut live, k, 5.0 * k as f64, vec![reading(0, k)]);
            assert_eq!(lag.kept.front().map(|c| c.step), Some(h), "step {k}");
            assert!(lag.kept.len() <= 2, "{} copies", lag.kept.len());
        }
        // A reading at or before the horizon cannot be placed: it is dropped and said so.
        let s = lag.step(&mut live, 31, 155.0, vec![reading(1, 1)]);
        assert!(matches!(s.refused[..], [StepRefused::TooLate { .. }]));
    }
}
