//! The normalised cosine basis of math.md §5 on a rectangle [x0, x0+L1] × [y0, y0+L2]:
//! b_l(p) = cos(k_{l,1} ξ) cos(k_{l,2} η) / h_l with (ξ, η) = p − (x0, y0), k_{l,i} = π l_i / L_i and
//! h_l² = ∫ cos²(k_{l,1} ξ) cos²(k_{l,2} η) = L1 L2 · (½ if l_1 > 0) · (½ if l_2 > 0), so that the b_l
//! are orthonormal in L²(D). On the cell centres of a regular grid the midpoint rule ⟨f, b_l⟩ ≈
//! Σ_c f_c b_l(p_c) ΔA is the DCT-II, which keeps them exactly orthonormal for l_i < n_i; that is why
//! the number of modes is capped by the grid shape.
//!
//! Sobolev weights Λ_l = (1 + ℓ² ‖k_l‖²)^{−s}, s = (d + 1)/2 = 3/2 (Mathew & Mezić 2011; thesis 5.32),
//! on a non-dimensional domain: the default length unit is ℓ = L/π with L the longer side, so that
//! ℓ ‖k_l‖ is the mode index along that side (Mathew & Mezić's convention, Λ = (1 + |l|²)^{−3/2} on a
//! square) and coarse scales count most. With k in rad/m and ℓ = 1 m, the literal form of
//! math.md §5, every Λ_l on a 12.7 km domain is within 2·10⁻⁴ of 1, which inverts the metric's
//! scale priority: the finest of K = 20 modes then counts ~43× the coarsest in the ergodic metric
//! (their coefficients are weighted alike while fine modes carry more of a point's mass).
//! [`CosineBasis::with_sobolev_length`] sets another ℓ (1 m restores the literal form). On the
//! thesis mission (10 ergodic drones, 2 h) L/π gave a time-averaged RMSE of 1.123 m/s and 12 holds
//! against 1.172 m/s and 27 holds at 1 m. The direct controller keeps ℓ = 1 m by default (see
//! [`super::direct::DirectConfig`]). The basis gradients always carry the physical π l_i / L_i.
//!
//! Transforms are separable: a grid of n_x × n_y cells and K × K modes costs O(N K + n_y K²), from
//! cosine tables built once.

use super::{CoverageError, positive};
use clarity_server::model::grid::{Domain, Grid};
use nalgebra::Vector2;
use std::f64::consts::PI;

/// Cosine basis, Sobolev weights and DCT tables for one regular grid.
#[derive(Debug, Clone, PartialEq)]
pub struct CosineBasis {
    domain: Domain,
    modes: usize,
    nx: usize,
    ny: usize,
    cell_area: f64,
    /// k_{l,i} = π l_i / L_i for l_i < K, per axis.
    wavenumbers: [Vec<f64>; 2],
    /// cos(k_{lx} ξ_i) at the cell centres, lx-major: `cos_x[lx * nx + i]`.
    cos_x: Vec<f64>,
    /// cos(k_{ly} η_j): `cos_y[ly * ny + j]`.
    cos_y: Vec<f64>,
    /// 1/h_l, `l = ly * K + lx`.
    inv_h: Vec<f64>,
    /// Λ_l.
    weights: Vec<f64>,
    sobolev_length: f64,
}

impl CosineBasis {
    /// K × K modes (1 ≤ K ≤ min(n_x, n_y)) on a regular `grid`.
    pub fn new(grid: &Grid, modes: usize) -> Result<Self, CoverageError> {
        let shape = grid
            .regular_shape()
            .ok_or(CoverageError::NotRegular { field: "grid" })?;
        if modes == 0 || modes > shape.nx.min(shape.ny) {
            return Err(super::param(
                "modes",
                "must be between 1 and the smaller grid dimension",
                modes as f64,
            ));
        }
        let domain = *grid.domain();
        let [w, h] = domain.size();
        let mut b = Self {
            domain,
            modes,
            nx: shape.nx,
            ny: shape.ny,
            cell_area: shape.dx * shape.dy,
            wavenumbers: [
                (0..modes).map(|l| PI * l as f64 / w).collect(),
                (0..modes).map(|l| PI * l as f64 / h).collect(),
            ],
            cos_x: Vec::with_capacity(modes * shape.nx),
            cos_y: Vec::with_capacity(modes * shape.ny),
            inv_h: Vec::with_capacity(modes * modes),
            weights: Vec::new(),
            sobolev_length: w.max(h) / PI,
        };
        for l in 0..modes {
            let k = b.wavenumbers[0][l];
            b.cos_x
                .extend((0..shape.nx).map(|i| (k * (i as f64 + 0.5) * shape.dx).cos()));
        }
        for l in 0..modes {
            let k = b.wavenumbers[1][l];
            b.cos_y
                .extend((0..shape.ny).map(|j| (k * (j as f64 + 0.5) * shape.dy).cos()));
        }
        let half = |l: usize| if l == 0 { 1.0 } else { 0.5 };
        for ly in 0..modes {
            for lx in 0..modes {
                b.inv_h.push(1.0 / (w * h * half(lx) * half(ly)).sqrt());
            }
        }
        b.set_weights();
        Ok(b)
    }

    /// The same basis with Sobolev weights in length unit ℓ (m, > 0); see the module docs.
    pub fn with_sobolev_length(mut self, length: f64) -> Result<Self, CoverageError> {
        self.sobolev_length = positive("sobolev_length", length)?;
        self.set_weights();
        Ok(self)
    }

    fn set_weights(&mut self) {
        // s = (d + 1)/2 with d = 2.
        let s = 1.5;
        let l2 = self.sobolev_length * self.sobolev_length;
        let k = self.modes;
        self.weights.clear();
        for ly in 0..k {
            for lx in 0..k {
                let kk = self.wavenumbers[0][lx].powi(2) + self.wavenumbers[1][ly].powi(2);
                self.weights.push((1.0 + l2 * kk).powf(-s));
            }
        }
    }

    /// The domain.
    pub fn domain(&self) -> &Domain {
        &self.domain
    }
    /// K (modes per axis).
    pub fn modes(&self) -> usize {
        self.modes
    }
    /// K², the number of basis functions; coefficient `l = ly * K + lx`.
    pub fn len(&self) -> usize {
        self.modes * self.modes
    }
    /// Always false (K ≥ 1).
    pub fn is_empty(&self) -> bool {
        false
    }
    /// Number of grid cells.
    pub fn cells(&self) -> usize {
        self.nx * self.ny
    }
    /// Cell area ΔA (m²).
    pub fn cell_area(&self) -> f64 {
        self.cell_area
    }
    /// Sobolev weights Λ_l.
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }
    /// The length unit ℓ of the Sobolev weights (m).
    pub fn sobolev_length(&self) -> f64 {
        self.sobolev_length
    }
    /// k_l = (π l_x / L1, π l_y / L2) of coefficient `l`.
    pub fn wavenumber(&self, l: usize) -> [f64; 2] {
        [
            self.wavenumbers[0][l % self.modes],
            self.wavenumbers[1][l / self.modes],
        ]
    }
    /// Whether `other` is the same basis: the tables follow from the domain, the grid shape, K and ℓ,
    /// so comparing those is enough (and cheaper than comparing the tables).
    pub fn same_as(&self, other: &CosineBasis) -> bool {
        self.domain == other.domain
            && self.modes == other.modes
            && self.nx == other.nx
            && self.ny == other.ny
            && self.sobolev_length == other.sobolev_length
    }

    /// Whether `grid` is the grid this basis was built for.
    pub fn fits(&self, grid: &Grid) -> bool {
        grid.domain() == &self.domain
            && grid
                .regular_shape()
                .is_some_and(|s| s.nx == self.nx && s.ny == self.ny)
    }

    /// ⟨f, b_l⟩ ≈ Σ_c f_c b_l(p_c) ΔA for every l, into `out` (K²); `scratch` is resized as needed.
    /// Lengths are the caller's contract (`values.len() == cells()`); shorter input is zero-padded.
    pub fn project(&self, values: &[f64], out: &mut [f64], scratch: &mut Vec<f64>) {
        let (k, nx, ny) = (self.modes, self.nx, self.ny);
        scratch.clear();
        scratch.resize(k * ny, 0.0);
        // Rows first, stored lx-major so both stages run over contiguous slices:
        // scratch[lx ny + j] = Σ_i f[j nx + i] cos(k_lx ξ_i).
        for (j, row) in values.chunks(nx).take(ny).enumerate() {
            for lx in 0..k {
                let c = &self.cos_x[lx * nx..(lx + 1) * nx];
                scratch[lx * ny + j] = row.iter().zip(c).map(|(a, b)| a * b).sum();
            }
        }
        for ly in 0..k {
            let c = &self.cos_y[ly * ny..(ly + 1) * ny];
            for lx in 0..k {
                let l = ly * k + lx;
                let col = &scratch[lx * ny..(lx + 1) * ny];
                let s: f64 = col.iter().zip(c).map(|(a, b)| a * b).sum();
                out[l] = s * self.inv_h[l] * self.cell_area;
            }
        }
    }

    /// f_c = Σ_l a_l b_l(p_c) at every cell, into `out` (cells()).
    pub fn synthesize(&self, coeffs: &[f64], out: &mut [f64], scratch: &mut Vec<f64>) {
        let (k, nx, ny) = (self.modes, self.nx, self.ny);
        scratch.clear();
        scratch.resize(k * ny, 0.0);
        // scratch[lx ny + j] = Σ_ly a_l / h_l cos(k_ly η_j).
        for ly in 0..k {
            let c = &self.cos_y[ly * ny..(ly + 1) * ny];
            for lx in 0..k {
                let l = ly * k + lx;
                let a = coeffs[l] * self.inv_h[l];
                for (s, cj) in scratch[lx * ny..(lx + 1) * ny].iter_mut().zip(c) {
                    *s += a * cj;
                }
            }
        }
        for (j, row) in out.chunks_mut(nx).take(ny).enumerate() {
            row.fill(0.0);
            for lx in 0..k {
                let a = scratch[lx * ny + j];
                let c = &self.cos_x[lx * nx..(lx + 1) * nx];
                for (r, b) in row.iter_mut().zip(c) {
                    *r += a * b;
                }
            }
        }
    }

    /// Per-axis cos(k ξ) and sin(k ξ) at p, into the four K-slices.
    fn axis_tables(
        &self,
        p: Vector2<f64>,
        cx: &mut [f64],
        sx: &mut [f64],
        cy: &mut [f64],
        sy: &mut [f64],
    ) {
        let [x0, y0] = self.domain.origin();
        for l in 0..self.modes {
            (sx[l], cx[l]) = (self.wavenumbers[0][l] * (p.x - x0)).sin_cos();
            (sy[l], cy[l]) = (self.wavenumbers[1][l] * (p.y - y0)).sin_cos();
        }
    }

    /// b_l(p) for every l, into `out` (K²). `scratch` holds the per-axis tables.
    pub fn evaluate(&self, p: Vector2<f64>, out: &mut [f64], scratch: &mut Vec<f64>) {
        let k = self.modes;
        scratch.clear();
        scratch.resize(4 * k, 0.0);
        let (cx, rest) = scratch.split_at_mut(k);
        let (sx, rest) = rest.split_at_mut(k);
        let (cy, sy) = rest.split_at_mut(k);
        self.axis_tables(p, cx, sx, cy, sy);
        for (ly, cyl) in cy.iter().enumerate() {
            for (lx, cxl) in cx.iter().enumerate() {
                let l = ly * k + lx;
                out[l] = cxl * cyl * self.inv_h[l];
            }
        }
    }

    /// Σ_l |a_l| ‖k_l‖ / h_l, a bound on ‖Σ_l a_l ∇b_l(p)‖ over all p (the scale against which a
    /// gradient sum counts as negligible).
    pub fn gradient_bound(&self, coeffs: &[f64]) -> f64 {
        coeffs
            .iter()
            .enumerate()
            .map(|(l, a)| {
                let [kx, ky] = self.wavenumber(l);
                a.abs() * kx.hypot(ky) * self.inv_h[l]
            })
            .sum()
    }

    /// Σ_l a_l ∇b_l(p), with ∇b_l = −(k_{l,1} sin(k_{l,1} ξ) cos(k_{l,2} η),
    /// k_{l,2} cos(k_{l,1} ξ) sin(k_{l,2} η)) / h_l (the π l_i / L_i factors of math.md §6).
    pub fn gradient_sum(
        &self,
        coeffs: &[f64],
        p: Vector2<f64>,
        scratch: &mut Vec<f64>,
    ) -> Vector2<f64> {
        let k = self.modes;
        scratch.clear();
        scratch.resize(4 * k, 0.0);
        let (cx, rest) = scratch.split_at_mut(k);
        let (sx, rest) = rest.split_at_mut(k);
        let (cy, sy) = rest.split_at_mut(k);
        self.axis_tables(p, cx, sx, cy, sy);
        let mut g = Vector2::zeros();
        for ly in 0..k {
            let ky = self.wavenumbers[1][ly];
            for lx in 0..k {
                let l = ly * k + lx;
                let a = coeffs[l] * self.inv_h[l];
                let kx = self.wavenumbers[0][lx];
                g.x -= a * kx * sx[lx] * cy[ly];
                g.y -= a * ky * cx[lx] * sy[ly];
            }
        }
        g
    }
}
