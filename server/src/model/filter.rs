//! The filter of a mission: one dense [`Estimator`] over the whole grid, or a [`TiledEstimator`]
//! for a domain too large for one (server/docs/estimator.md, "Large domains"). The step, the
//! fixed-lag buffer, the maps and the queries take a [`Filter`] and never ask which it is.

use crate::error::Result;
use crate::model::estimator::{Estimator, EstimatorConfig, FieldModel, Measurement, PointEstimate};
use crate::model::grid::Grid;
use crate::model::tiles::{TileLayout, TiledEstimator};

/// A mission's filter, dense or tiled.
// A mission holds three (the live filter and two kept copies), each owning megabytes: the
// variants' inline sizes do not matter.
#[allow(clippy::large_enum_variant)]
pub enum Filter {
    Dense(Estimator),
    Tiled(TiledEstimator),
}

/// `$body` with `$f` bound to the filter inside, whichever it is.
macro_rules! either {
    ($filter:expr, $f:ident => $body:expr) => {
        match $filter {
            Filter::Dense($f) => $body,
            Filter::Tiled($f) => $body,
        }
    };
}

impl Filter {
    /// A filter at time `t0` in its prior state: dense, or cut into tiles by `tiles` (the grid
    /// must then be regular). The memory budget of `config` is for the whole filter.
    pub fn new(
        grid: Grid,
        model: FieldModel,
        config: EstimatorConfig,
        t0: f64,
        tiles: Option<TileLayout>,
    ) -> Result<Self> {
        Ok(match tiles {
            None => Filter::Dense(Estimator::new(grid, model, config, t0)?),
            Some(layout) => Filter::Tiled(TiledEstimator::new(grid, model, config, t0, layout)?),
        })
    }

    pub fn grid(&self) -> &Grid {
        either!(self, f => f.grid())
    }

    pub fn model(&self) -> &FieldModel {
        either!(self, f => f.model())
    }

    /// The filter time, in seconds.
    pub fn time(&self) -> f64 {
        either!(self, f => f.time())
    }

    /// Bytes held by the filter's dense matrices.
    pub fn dense_bytes(&self) -> usize {
        either!(self, f => f.dense_bytes())
    }

    /// Advances the filter to time `t` ≥ the filter time.
    pub fn predict_to(&mut self, t: f64) -> Result<()> {
        either!(self, f => f.predict_to(t))
    }

    /// Assimilates simultaneous measurements taken at time `t` ([`Estimator::assimilate`],
    /// [`TiledEstimator::assimilate`]).
    pub fn assimilate(&mut self, t: f64, batch: &[Measurement]) -> Result<()> {
        either!(self, f => f.assimilate(t, batch))
    }

    /// Posterior variance at every grid point, in the grid's order.
    pub fn variance_map_into(&self, out: &mut [f64]) -> Result<()> {
        either!(self, f => f.variance_map_into(out))
    }

    /// Clarity 1/(1 + variance) at every grid point, in the grid's order.
    pub fn clarity_map_into(&self, out: &mut [f64]) -> Result<()> {
        either!(self, f => f.clarity_map_into(out))
    }

    /// Posterior mean of one component at every grid point, in the grid's order.
    pub fn mean_map_into(&self, component: usize, out: &mut [f64]) -> Result<()> {
        either!(self, f => f.mean_map_into(component, out))
    }

    /// Posterior variance at every grid point.
    pub fn variance_map(&self) -> Result<Vec<f64>> {
        let mut out = vec![0.0; self.grid().len()];
        self.variance_map_into(&mut out)?;
        Ok(out)
    }

    /// Clarity at every grid point.
    pub fn clarity_map(&self) -> Result<Vec<f64>> {
        let mut out = vec![0.0; self.grid().len()];
        self.clarity_map_into(&mut out)?;
        Ok(out)
    }

    /// Posterior mean of one component at every grid point.
    pub fn mean_map(&self, component: usize) -> Result<Vec<f64>> {
        let mut out = vec![0.0; self.grid().len()];
        self.mean_map_into(component, &mut out)?;
        Ok(out)
    }

    /// Mean, variance and clarity at any point of the domain.
    pub fn estimate_at(&self, r: [f64; 2]) -> Result<PointEstimate> {
        either!(self, f => f.estimate_at(r))
    }
}

/// `clone_from` reuses the buffers of a filter of the same kind: the fixed-lag buffer refreshes
/// its kept copies every few steps.
impl Clone for Filter {
    fn clone(&self) -> Self {
        either!(self, f => f.clone().into())
    }

    fn clone_from(&mut self, source: &Self) {
        match (self, source) {
            (Filter::Dense(to), Filter::Dense(from)) => to.clone_from(from),
            (Filter::Tiled(to), Filter::Tiled(from)) => to.clone_from(from),
            (to, from) => *to = from.clone(),
        }
    }
}

impl From<Estimator> for Filter {
    fn from(f: Estimator) -> Self {
        Filter::Dense(f)
    }
}

impl From<TiledEstimator> for Filter {
    fn from(f: TiledEstimator) -> Self {
        Filter::Tiled(f)
    }
}
