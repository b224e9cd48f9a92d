//! Where the field is estimated: a rectangular domain in metres and a grid of points in it, either
//! regular (cell centres, row-major with x fastest) or an arbitrary point set.

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result, finite, positive};

/// An axis-aligned rectangle [x0, x0 + width] × [y0, y0 + height] in metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "DomainSpec", into = "DomainSpec")]
pub struct Domain {
    x0: f64,
    y0: f64,
    width: f64,
    height: f64,
}

/// The wire form of [`Domain`].
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DomainSpec {
    #[serde(default)]
    pub x0_m: f64,
    #[serde(default)]
    pub y0_m: f64,
    pub width_m: f64,
    pub height_m: f64,
}

impl TryFrom<DomainSpec> for Domain {
    type Error = ModelError;
    fn try_from(s: DomainSpec) -> Result<Self> {
        Domain::new(s.x0_m, s.y0_m, s.width_m, s.height_m)
    }
}

impl From<Domain> for DomainSpec {
    fn from(d: Domain) -> Self {
        DomainSpec {
            x0_m: d.x0,
            y0_m: d.y0,
            width_m: d.width,
            height_m: d.height,
        }
    }
}

impl Domain {
    pub fn new(x0: f64, y0: f64, width: f64, height: f64) -> Result<Self> {
        Ok(Domain {
            x0: finite("domain.x0_m", x0)?,
            y0: finite("domain.y0_m", y0)?,
            width: positive("domain.width_m", width)?,
            height: positive("domain.height_m", height)?,
        })
    }

    /// [0, width] × [0, height].
    pub fn from_size(width: f64, height: f64) -> Result<Self> {
        Domain::new(0.0, 0.0, width, height)
    }

    pub fn origin(&self) -> [f64; 2] {
        [self.x0, self.y0]
    }

    pub fn size(&self) -> [f64; 2] {
        [self.width, self.height]
    }

    pub fn contains(&self, p: [f64; 2]) -> bool {
        p[0] >= self.x0
            && p[0] <= self.x0 + self.width
            && p[1] >= self.y0
            && p[1] <= self.y0 + self.height
    }

    /// `p` if it is finite and inside the domain, else an error naming `field`.
    pub fn check(&self, field: &'static str, p: [f64; 2]) -> Result<[f64; 2]> {
        finite(field, p[0])?;
        finite(field, p[1])?;
        if self.contains(p) {
            Ok(p)
        } else {
            Err(ModelError::OutsideDomain {
                field,
                x: p[0],
                y: p[1],
                x0: self.x0,
                x1: self.x0 + self.width,
                y0: self.y0,
                y1: self.y0 + self.height,
            })
        }
    }
}

/// The shape of a regular grid: nx × ny cells of dx × dy metres covering the domain exactly.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RegularGrid {
    pub nx: usize,
    pub ny: usize,
    pub dx: f64,
    pub dy: f64,
}

/// The points at which the estimator keeps the field.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    domain: Domain,
    points: Vec<[f64; 2]>,
    regular: Option<RegularGrid>,
}

/// Cells of [`Grid::regular`] along an axis of length `len` at spacing at most `step`: ⌈len/step⌉,
/// at least 1, with a length that is a whole number of steps up to rounding not rounded up to one
/// more. (As f64, so that a refused grid too large for usize can still be counted.)
pub fn cell_count(len: f64, step: f64) -> f64 {
    ((len / step) * (1.0 - 1e-12)).ceil().max(1.0)
}

impl Grid {
    /// Cell centres of the coarsest regular grid over `domain` with spacing at most (dx, dy):
    /// nx = ⌈width/dx⌉ cells of width/nx each, likewise in y. The 12.7 × 6.3 km thesis domain at
    /// 320 × 160 m gives 40 × 40 cells of 317.5 × 157.5 m.
    pub fn regular(domain: Domain, dx: f64, dy: f64) -> Result<Self> {
        let dx = positive("grid.dx_m", dx)?;
        let dy = positive("grid.dy_m", dy)?;
        let [w, h] = domain.size();
        let (fx, fy) = (cell_count(w, dx), cell_count(h, dy));
        // A grid this large could never be estimated; refuse before allocating it.
        if fx * fy > 1e8 {
            return Err(ModelError::OutOfRange {
                field: "grid size (points)",
                value: fx * fy,
                range: "[1, 1e8]",
            });
        }
        let (nx, ny) = (fx as usize, fy as usize);
        let (sx, sy) = (w / nx as f64, h / ny as f64);
        let [x0, y0] = domain.origin();
        let points = (0..ny)
            .flat_map(|j| {
                (0..nx).map(move |i| [x0 + (i as f64 + 0.5) * sx, y0 + (j as f64 + 0.5) * sy])
            })
            .collect();
        Ok(Grid {
            domain,
            points,
            regular: Some(RegularGrid {
                nx,
                ny,
                dx: sx,
                dy: sy,
            }),
        })
    }

    /// An arbitrary, non-empty set of points, each inside `domain`.
    pub fn from_points(domain: Domain, points: Vec<[f64; 2]>) -> Result<Self> {
        if points.is_empty() {
            return Err(ModelError::Empty { what: "grid" });
        }
        for p in &points {
            domain.check("grid point", *p)?;
        }
        Ok(Grid {
            domain,
            points,
            regular: None,
        })
    }

    pub fn domain(&self) -> &Domain {
        &self.domain
    }

    pub fn points(&self) -> &[[f64; 2]] {
        &self.points
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    pub fn regular_shape(&self) -> Option<RegularGrid> {
        self.regular
    }

    /// The index of the grid point at exactly `p`, if any.
    pub fn index_of(&self, p: [f64; 2]) -> Option<usize> {
        let tol = |a: f64| 1e-9 * (1.0 + a.abs());
        let hit =
            |q: &[f64; 2]| (q[0] - p[0]).abs() <= tol(p[0]) && (q[1] - p[1]).abs() <= tol(p[1]);
        match self.regular {
            Some(g) => {
                let [x0, y0] = self.domain.origin();
                let i = ((p[0] - x0) / g.dx - 0.5).round();
                let j = ((p[1] - y0) / g.dy - 0.5).round();
                if i < 0.0 || j < 0.0 || i >= g.nx as f64 || j >= g.ny as f64 {
                    return None;
                }
                let k = j as usize * g.nx + i as usize;
                hit(&self.points[k]).then_some(k)
            }
            None => self.points.iter().position(hit),
        }
    }

    /// The indices of the `k` grid points nearest to `p`, nearest first.
    pub fn nearest(&self, p: [f64; 2], k: usize, out: &mut Vec<usize>) {
        out.clear();
        let mut d: Vec<(f64, usize)> = self
            .points
            .iter()
            .enumerate()
            .map(|(i, q)| ((q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2), i))
            .collect();
        let k = k.min(d.len());
        if k < d.len() {
            d.select_nth_unstable_by(k, |a, b| a.0.total_cmp(&b.0));
            d.truncate(k);
        }
        d.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        out.extend(d.into_iter().map(|(_, i)| i));
    }
}
