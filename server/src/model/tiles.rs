//! Tiles with halos: the field over a large regular grid kept as independent dense filters over
//! overlapping windows, so that memory and step cost grow with the area rather than its square
//! (server/docs/estimator.md, "Large domains").
//!
//! The grid is cut into tiles of `tile` nodes per axis. Each tile's filter is an [`Estimator`] over
//! its nodes and a halo of `halo_m` metres on every side (clipped at the grid's edge): its window. A
//! reading is assimilated by every tile whose window holds it; a node's value, and a point query,
//! come from the tile whose interior holds it. A tile's filter is the same GP restricted to its
//! window's nodes, fed a subset of the readings, and a GP's posterior variance only falls as readings
//! are added: a tile is conservative for its nodes, and with a halo of a few spatial length scales it
//! is close to the dense filter (the halo table in the docs).

use rayon::prelude::*;

use crate::error::{ModelError, Result, finite, positive};
use crate::model::estimator::{
    Estimator, EstimatorConfig, FieldModel, FilterBytes, Measurement, PointEstimate, check_batch,
    check_time,
};
use crate::model::grid::{Domain, Grid, RegularGrid};

/// How a grid is cut: interior nodes per tile along x and y, and the halo's width in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TileLayout {
    tile: [usize; 2],
    halo_m: f64,
}

impl TileLayout {
    pub fn new(tile: [usize; 2], halo_m: f64) -> Result<Self> {
        for n in tile {
            if n == 0 {
                return Err(ModelError::NotPositive {
                    field: "tiles.nodes",
                    value: 0.0,
                });
            }
        }
        finite("tiles.halo_m", halo_m)?;
        if halo_m < 0.0 {
            return Err(ModelError::OutOfRange {
                field: "tiles.halo_m",
                value: halo_m,
                range: "[0, ∞)",
            });
        }
        Ok(TileLayout { tile, halo_m })
    }

    /// Interior nodes per tile along x and y.
    pub fn tile(&self) -> [usize; 2] {
        self.tile
    }

    pub fn halo_m(&self) -> f64 {
        self.halo_m
    }
}

/// A half-open range of grid columns [i0, i1) and rows [j0, j1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct CellRange {
    i: [usize; 2],
    j: [usize; 2],
}

impl CellRange {
    fn nx(&self) -> usize {
        self.i[1] - self.i[0]
    }

    fn len(&self) -> usize {
        self.nx() * (self.j[1] - self.j[0])
    }

    /// Whether the closed rectangle of these cells holds a point given in cell coordinates.
    fn holds(&self, [u, v]: [f64; 2]) -> bool {
        let within = |c: f64, [a, b]: [usize; 2]| c >= a as f64 && c <= b as f64;
        within(u, self.i) && within(v, self.j)
    }
}

/// `p` moved into `domain`: a tile's window and the grid's domain share their edges up to rounding.
fn clamp_into(domain: &Domain, p: [f64; 2]) -> [f64; 2] {
    let ([x0, y0], [w, h]) = (domain.origin(), domain.size());
    [p[0].clamp(x0, x0 + w), p[1].clamp(y0, y0 + h)]
}

/// One tile: its filter over the window, and where its interior sits in the window and the grid.
#[derive(Clone)]
struct Tile {
    filter: Estimator,
    window: CellRange,
    interior: CellRange,
}

impl Tile {
    /// (index in the grid, index in the window) of each interior node, x fastest.
    fn interior_nodes(&self, grid_nx: usize) -> impl Iterator<Item = (usize, usize)> + '_ {
        let (w, int) = (self.window, self.interior);
        (int.j[0]..int.j[1]).flat_map(move |j| {
            (int.i[0]..int.i[1])
                .map(move |i| (j * grid_nx + i, (j - w.j[0]) * w.nx() + (i - w.i[0])))
        })
    }
}

/// The filter of a mission whose grid is cut into tiles with halos. A clone copies every tile, as
/// the server's fixed-lag buffer copies a dense filter.
pub struct TiledEstimator {
    grid: Grid,
    shape: RegularGrid,
    model: FieldModel,
    layout: TileLayout,
    /// Row-major over the tiles, x fastest.
    tiles: Vec<Tile>,
    tiles_x: usize,
    time: f64,
}

impl TiledEstimator {
    /// A tiled filter at time `t0` in its prior state. The grid must be regular; the memory budget
    /// of `config` is for all the tiles together.
    pub fn new(
        grid: Grid,
        model: FieldModel,
        config: EstimatorConfig,
        t0: f64,
        layout: TileLayout,
    ) -> Result<Self> {
        let shape = grid.regular_shape().ok_or(ModelError::NotApplicable {
            field: "grid",
            reason: "tiles need a regular grid",
        })?;
        let bytes = tiled_filter_bytes(shape, layout, &model, &config).total(1);
        if bytes > config.memory_budget as u128 {
            let [xs, ys] = axis_ranges(shape, layout);
            let width = |r: &[([usize; 2], [usize; 2])]| -> u128 {
                r.iter().map(|(w, _)| (w[1] - w[0]) as u128).sum()
            };
            return Err(ModelError::OverMemoryBudget {
                points: width(&xs) * width(&ys),
                states: model.temporal.order(),
                bytes_needed: bytes,
                budget: config.memory_budget,
            });
        }
        let ranges = tile_ranges(shape, layout);
        // Every window has the grid's spacing, so the revisits' reach of the largest holds for all.
        let reach = match ranges.iter().max_by_key(|(w, _)| w.len()) {
            Some(&(largest, _)) => {
                Estimator::new(window_grid(&grid, shape, largest)?, model, config, t0)?
                    .revisit_reach()
            }
            None => None,
        };
        let mut tiles = ranges
            .into_par_iter()
            .map(|(window, interior)| {
                let window_grid = window_grid(&grid, shape, window)?;
                let filter = Estimator::with_reach(window_grid, model, config, t0, reach)?;
                Ok(Tile {
                    filter,
                    window,
                    interior,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        // One pool of spare Ẽ buffers for all the tiles: most windows have one size.
        if let Some((first, rest)) = tiles.split_first_mut() {
            for tile in rest {
                tile.filter.share_spare_buffers(&first.filter);
            }
        }
        Ok(TiledEstimator {
            tiles_x: shape.nx.div_ceil(layout.tile[0]),
            grid,
            shape,
            model,
            layout,
            tiles,
            time: t0,
        })
    }

    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    pub fn model(&self) -> &FieldModel {
        &self.model
    }

    pub fn layout(&self) -> TileLayout {
        self.layout
    }

    pub fn tile_count(&self) -> usize {
        self.tiles.len()
    }

    /// The filter time, in seconds.
    pub fn time(&self) -> f64 {
        self.time
    }

    /// Bytes held by all the tiles' dense matrices.
    pub fn dense_bytes(&self) -> usize {
        self.tiles.iter().map(|t| t.filter.dense_bytes()).sum()
    }

    /// Advances every tile to time `t` ≥ the filter time.
    pub fn predict_to(&mut self, t: f64) -> Result<()> {
        check_time(t, self.time)?;
        self.tiles
            .par_iter_mut()
            .try_for_each(|tile| tile.filter.predict_to(t))?;
        self.time = t;
        Ok(())
    }

    /// Assimilates m simultaneous measurements taken at time `t`: each tile takes those inside its
    /// window, in parallel. A batch with an invalid time, position or value is refused before any
    /// tile changes. A tile that refuses its share (a covariance that failed) keeps its last good
    /// state, predicted to `t`, while the others keep theirs: a tile that misses readings only
    /// reports more variance. The first such refusal is returned.
    pub fn assimilate(&mut self, t: f64, batch: &[Measurement]) -> Result<()> {
        check_time(t, self.time)?;
        check_batch(self.grid.domain(), self.model.components, batch)?;
        let cells: Vec<[f64; 2]> = batch
            .iter()
            .map(|m| self.cell_coordinates(m.position))
            .collect();
        let outcome: Vec<Result<()>> = self
            .tiles
            .par_iter_mut()
            .map(|tile| {
                let (w, domain) = (tile.window, *tile.filter.grid().domain());
                let share: Vec<Measurement> = batch
                    .iter()
                    .zip(&cells)
                    .filter(|(_, c)| w.holds(**c))
                    .map(|(m, _)| Measurement {
                        position: clamp_into(&domain, m.position),
                        values: m.values.clone(),
                    })
                    .collect();
                let stepped = tile.filter.assimilate(t, &share);
                if stepped.is_err() {
                    tile.filter.predict_to(t)?;
                }
                stepped
            })
            .collect();
        self.time = t;
        outcome.into_iter().collect()
    }

    /// Posterior variance at every grid point, in the grid's order.
    pub fn variance_map_into(&self, out: &mut [f64]) -> Result<()> {
        self.gather(out, Estimator::variance_map_into)
    }

    /// Clarity 1/(1 + variance) at every grid point, in the grid's order.
    pub fn clarity_map_into(&self, out: &mut [f64]) -> Result<()> {
        self.gather(out, Estimator::clarity_map_into)
    }

    /// Posterior mean of one component at every grid point, in the grid's order.
    pub fn mean_map_into(&self, component: usize, out: &mut [f64]) -> Result<()> {
        self.gather(out, |f, buf| f.mean_map_into(component, buf))
    }

    pub fn variance_map(&self) -> Result<Vec<f64>> {
        let mut out = vec![0.0; self.grid.len()];
        self.variance_map_into(&mut out)?;
        Ok(out)
    }

    /// Mean, variance and clarity at any point of the domain, from the tile whose interior holds it.
    pub fn estimate_at(&self, r: [f64; 2]) -> Result<PointEstimate> {
        self.grid.domain().check("position", r)?;
        let [u, v] = self.cell_coordinates(r);
        let cell = |c: f64, n: usize| (c.floor().max(0.0) as usize).min(n - 1);
        let (i, j) = (cell(u, self.shape.nx), cell(v, self.shape.ny));
        let tile = &self.tiles[(j / self.layout.tile[1]) * self.tiles_x + i / self.layout.tile[0]];
        tile.filter
            .estimate_at(clamp_into(tile.filter.grid().domain(), r))
    }

    /// `p` in units of cells from the grid's origin.
    fn cell_coordinates(&self, p: [f64; 2]) -> [f64; 2] {
        let [x0, y0] = self.grid.domain().origin();
        [(p[0] - x0) / self.shape.dx, (p[1] - y0) / self.shape.dy]
    }

    /// Fills `out` (one value per grid point) from each tile's map of its window, interior nodes only.
    fn gather(
        &self,
        out: &mut [f64],
        map: impl Fn(&Estimator, &mut [f64]) -> Result<()> + Sync,
    ) -> Result<()> {
        if out.len() != self.grid.len() {
            return Err(ModelError::WrongLength {
                field: "map",
                expected: self.grid.len(),
                got: out.len(),
            });
        }
        let nx = self.shape.nx;
        let parts = self
            .tiles
            .par_iter()
            .map(|tile| {
                let mut buf = vec![0.0; tile.window.len()];
                map(&tile.filter, &mut buf)?;
                Ok(tile
                    .interior_nodes(nx)
                    .map(|(g, w)| (g, buf[w]))
                    .collect::<Vec<_>>())
            })
            .collect::<Result<Vec<_>>>()?;
        for (g, v) in parts.into_iter().flatten() {
            out[g] = v;
        }
        Ok(())
    }
}

/// `clone_from` copies tile by tile into the buffers already held ([`Estimator`]'s own), as the
/// fixed-lag buffer refreshes its kept copies.
impl Clone for TiledEstimator {
    fn clone(&self) -> Self {
        TiledEstimator {
            grid: self.grid.clone(),
            shape: self.shape,
            model: self.model,
            layout: self.layout,
            tiles: self.tiles.clone(),
            tiles_x: self.tiles_x,
            time: self.time,
        }
    }

    fn clone_from(&mut self, source: &Self) {
        if self.tiles.len() != source.tiles.len() || self.layout != source.layout {
            *self = source.clone();
            return;
        }
        self.tiles
            .par_iter_mut()
            .zip(&source.tiles)
            .for_each(|(to, from)| to.filter.clone_from(&from.filter));
        self.grid.clone_from(&source.grid);
        self.time = source.time;
    }
}

/// Each tile's (window, interior), row-major over the tiles, x fastest.
fn tile_ranges(shape: RegularGrid, layout: TileLayout) -> Vec<(CellRange, CellRange)> {
    let [xs, ys] = axis_ranges(shape, layout);
    ys.iter()
        .flat_map(|&(wj, j)| {
            xs.iter()
                .map(move |&(wi, i)| (CellRange { i: wi, j: wj }, CellRange { i, j }))
        })
        .collect()
}

/// Along x and along y: each tile's (window, interior) node range, the interiors `layout.tile`
/// nodes wide and the windows wider by the halo on both sides, clipped at the grid's edge.
fn axis_ranges(shape: RegularGrid, layout: TileLayout) -> [Vec<([usize; 2], [usize; 2])>; 2] {
    let axis = |n: usize, step: usize, d: f64| {
        let halo = (layout.halo_m / d * (1.0 - 1e-12)).ceil() as usize;
        (0..n)
            .step_by(step)
            .map(|a| {
                let i = [a, (a + step).min(n)];
                ([i[0].saturating_sub(halo), (i[1] + halo).min(n)], i)
            })
            .collect()
    };
    [
        axis(shape.nx, layout.tile[0], shape.dx),
        axis(shape.ny, layout.tile[1], shape.dy),
    ]
}

/// What the tiles of `layout` hold on a regular grid of `shape` before any reading
/// ([`FilterBytes::of`] of every window, summed), in O(nx + ny): a window's node count is the
/// product of its two axis widths, so Σ N² and Σ N over the windows are products of sums per axis.
pub fn tiled_filter_bytes(
    shape: RegularGrid,
    layout: TileLayout,
    model: &FieldModel,
    config: &EstimatorConfig,
) -> FilterBytes {
    let [xs, ys] = axis_ranges(shape, layout);
    let sum = |r: &[([usize; 2], [usize; 2])], power: u32| -> u128 {
        r.iter()
            .map(|(w, _)| ((w[1] - w[0]) as u128).pow(power))
            .sum()
    };
    FilterBytes::over(
        sum(&xs, 2) * sum(&ys, 2),
        sum(&xs, 1) * sum(&ys, 1),
        (xs.len() * ys.len()) as u128,
        model,
        config,
    )
}

/// The tiles of `layout` on a regular grid of `shape`, and the node counts along x and y of the
/// largest window.
pub fn tile_extent(shape: RegularGrid, layout: TileLayout) -> (usize, [usize; 2]) {
    let [xs, ys] = axis_ranges(shape, layout);
    let widest = |r: &[([usize; 2], [usize; 2])]| r.iter().map(|(w, _)| w[1] - w[0]).max();
    (
        xs.len() * ys.len(),
        [widest(&xs).unwrap_or(0), widest(&ys).unwrap_or(0)],
    )
}

/// The regular grid over a window's cells: the same points as the full grid's there.
fn window_grid(grid: &Grid, shape: RegularGrid, w: CellRange) -> Result<Grid> {
    let [x0, y0] = grid.domain().origin();
    let domain = Domain::new(
        x0 + w.i[0] as f64 * shape.dx,
        y0 + w.j[0] as f64 * shape.dy,
        positive("tile width", w.nx() as f64 * shape.dx)?,
        positive("tile height", (w.j[1] - w.j[0]) as f64 * shape.dy)?,
    )?;
    let sub = Grid::regular(domain, shape.dx, shape.dy)?;
    let fits = sub
        .regular_shape()
        .is_some_and(|s| s.nx == w.nx() && s.ny == w.j[1] - w.j[0]);
    if !fits {
        return Err(ModelError::NotApplicable {
            field: "tiles",
            reason: "a tile's window does not fall on the grid's cells",
        });
    }
    Ok(sub)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::estimator::{Assimilation, Kriging};
    use crate::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};

    #[test]
    fn the_budget_counts_every_window_as_the_tiles_are_built() {
        let model = |nu| {
            FieldModel::new(
                TemporalKernel::new(nu, 1.0, 600.0).unwrap(),
                SpatialKernel::new(SpatialShape::Matern12, 300.0).unwrap(),
                0.5,
                2,
            )
            .unwrap()
        };
        let shapes = [
            (37, 23, 100.0, 150.0),
            (5, 40, 250.0, 250.0),
            (1, 1, 10.0, 10.0),
        ];
        let layouts = [
            ([4, 3], 0.0),
            ([7, 7], 320.0),
            ([40, 2], 1e5),
            ([1, 1], 90.0),
        ];
        for (nx, ny, dx, dy) in shapes {
            let shape = RegularGrid { nx, ny, dx, dy };
            for (tile, halo) in layouts {
                let layout = TileLayout::new(tile, halo).unwrap();
                let ranges = tile_ranges(shape, layout);
                // Interiors cover every node once.
                let interior: usize = ranges.iter().map(|(_, i)| i.len()).sum();
                assert_eq!(interior, nx * ny);
                assert_eq!(tile_extent(shape, layout).0, ranges.len());
                for (nu, kriging) in [
                    (Matern::Half, Kriging::Local { neighbours: 16 }),
                    (Matern::ThreeHalves, Kriging::Exact),
                ] {
                    let m = model(nu);
                    let config = EstimatorConfig {
                        kriging,
                        ..EstimatorConfig::for_model(&m, Assimilation::Conservative)
                    };
                    let each: FilterBytes = ranges
                        .iter()
                        .map(|(w, _)| FilterBytes::of(w.len(), &m, &config))
                        .sum();
                    assert_eq!(tiled_filter_bytes(shape, layout, &m, &config), each);
                }
            }
        }
    }
}
