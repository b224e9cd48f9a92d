//! The thesis's numbers, in one place: the wind mission of thesis 5.2.5 (its field model, domain,
//! grid, sensor and fleet) and the energy-aware dwell case of thesis 5.1.3.1 (Fig. 5.1), as named
//! constants and the model values built from them (math.md §9 lists them with the tests that check
//! them).
//!
//! Everything in the workspace that means the thesis scenario takes its numbers from here: the
//! sim's `thesis` scenario, the dwell presets (`EnergyModel::thesis`, `Dwell::thesis`,
//! `DwellRequest::thesis`), and the benches, examples and tests that run on the thesis mission. A
//! test that deliberately uses other values spells its own.
//!
//! The perceivability case of thesis Fig. 5.3 is the preset
//! [`crate::preflight::perceivability::fig_5_3`], next to the solver it parameterises.
//!
//! Units as in math.md: m, s, the wind in m/s.

use crate::model::clarity::SensingModel;
use crate::model::estimator::FieldModel;
use crate::model::grid::{Domain, Grid};
use crate::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};

// ---------------------------------------------------------------------------------------------
// The wind mission (thesis 5.2.5, math.md §9)
// ---------------------------------------------------------------------------------------------

/// The temporal kernel's smoothness: Matérn-1/2 (thesis 5.2.5; math.md §3: "The thesis's wind
/// kernel is Matérn-1/2 × Matérn-1/2").
pub const TEMPORAL_SMOOTHNESS: Matern = Matern::Half;

/// σ (m/s): the wind's standard deviation, the temporal kernel's (thesis 5.2.5, math.md §9). Its
/// prior clarity 1/(1 + σ²) is 0.183 (math.md §1).
pub const SIGMA_M_S: f64 = 2.11;

/// ℓ_t = 183 min (s): the temporal lengthscale (thesis 5.2.5, math.md §9).
pub const TEMPORAL_LENGTHSCALE_S: f64 = 183.0 * 60.0;

/// The spatial correlation's shape: Matérn-1/2 (thesis 5.2.5, math.md §3).
pub const SPATIAL_SHAPE: SpatialShape = SpatialShape::Matern12;

/// ℓ_s = 1.61 km (m): the spatial lengthscale (thesis 5.2.5, math.md §9).
pub const SPATIAL_LENGTHSCALE_M: f64 = 1610.0;

/// σ_m (m/s): the standard deviation of a reading's noise (thesis 5.2.5, math.md §3 and §9).
pub const NOISE_STD_M_S: f64 = 0.5;

/// Field components measured together: the wind's u and v, one covariance for both (math.md §3,
/// "Vector fields").
pub const COMPONENTS: usize = 2;

/// The domain's width (x, m): 12.7 km (thesis 5.2.5, math.md §9).
pub const WIDTH_M: f64 = 12_700.0;

/// The domain's height (y, m): 6.3 km (thesis 5.2.5, math.md §9).
pub const HEIGHT_M: f64 = 6_300.0;

/// The grid spacing (dx, dy) in m: 320 × 160 m, which [`Grid::regular`] makes 40 × 40 cells of
/// 317.5 × 157.5 m (thesis 5.2.5, math.md §9).
pub const CELL_M: [f64; 2] = [320.0, 160.0];

/// ΔT (s): the sensor period, also the mission step (thesis 5.2.5, math.md §4 and §9).
pub const SAMPLE_PERIOD_S: f64 = 5.0;

/// The mission's length (s): 2 h (thesis 5.2.5, math.md §9).
pub const DURATION_S: f64 = 7_200.0;

/// The fleet: 10 drones (thesis 5.2.5, math.md §9; the thesis also flies 3).
pub const AGENTS: usize = 10;

/// The drones' speed (m/s): 15 m/s single integrators (thesis 5.2.5, math.md §9).
pub const SPEED_M_S: f64 = 15.0;

/// q̄: the target clarity, uniform over the domain (thesis 5.2.5, math.md §9).
pub const TARGET_CLARITY: f64 = 0.7;

/// The temporal kernel: Matérn-1/2 with σ = [`SIGMA_M_S`], ℓ_t = [`TEMPORAL_LENGTHSCALE_S`].
pub fn temporal_kernel() -> TemporalKernel {
    temporal_kernel_with(TEMPORAL_SMOOTHNESS)
}

/// The thesis's σ and ℓ_t with another smoothness (the benches and tests of ν = 3/2).
pub fn temporal_kernel_with(smoothness: Matern) -> TemporalKernel {
    // Fixed valid constants: the constructor refuses only non-positive values.
    TemporalKernel::new(smoothness, SIGMA_M_S, TEMPORAL_LENGTHSCALE_S)
        .unwrap_or_else(|e| unreachable!("the thesis constants are valid: {e}"))
}

/// The spatial correlation: Matérn-1/2 with ℓ_s = [`SPATIAL_LENGTHSCALE_M`].
pub fn spatial_kernel() -> SpatialKernel {
    spatial_kernel_with(SPATIAL_SHAPE)
}

/// The thesis's ℓ_s with another shape.
pub fn spatial_kernel_with(shape: SpatialShape) -> SpatialKernel {
    SpatialKernel::new(shape, SPATIAL_LENGTHSCALE_M)
        .unwrap_or_else(|e| unreachable!("the thesis constants are valid: {e}"))
}

/// The field model: [`temporal_kernel`] × [`spatial_kernel`], σ_m = [`NOISE_STD_M_S`], two
/// components.
pub fn field_model() -> FieldModel {
    field_model_with(TEMPORAL_SMOOTHNESS)
}

/// [`field_model`] with the temporal kernel of another smoothness ([`temporal_kernel_with`]).
pub fn field_model_with(smoothness: Matern) -> FieldModel {
    FieldModel::new(
        temporal_kernel_with(smoothness),
        spatial_kernel(),
        NOISE_STD_M_S,
        COMPONENTS,
    )
    .unwrap_or_else(|e| unreachable!("the thesis constants are valid: {e}"))
}

/// The point model the controllers and the feasibility report plan with (math.md §4): the
/// [`field_model`] sensed every [`SAMPLE_PERIOD_S`].
pub fn sensing_model() -> SensingModel {
    field_model()
        .sensing(SAMPLE_PERIOD_S)
        .unwrap_or_else(|e| unreachable!("the thesis constants are valid: {e}"))
}

/// The domain: [0, [`WIDTH_M`]] × [0, [`HEIGHT_M`]].
pub fn domain() -> Domain {
    Domain::from_size(WIDTH_M, HEIGHT_M)
        .unwrap_or_else(|e| unreachable!("the thesis constants are valid: {e}"))
}

/// The estimation grid: [`domain`] at [`CELL_M`], 1600 points.
pub fn grid() -> Grid {
    Grid::regular(domain(), CELL_M[0], CELL_M[1])
        .unwrap_or_else(|e| unreachable!("the thesis constants are valid: {e}"))
}

// ---------------------------------------------------------------------------------------------
// The energy-aware dwell time (thesis 5.1.3.1, Fig. 5.1; math.md §9)
// ---------------------------------------------------------------------------------------------

/// The dwell case of thesis Fig. 5.1 (thesis 5.1.3.1, math.md §9): the measurement of math.md §1
/// (y = C m + v, intensities R and Q) and the sortie's energy E(T) = p₀ + p₁ T. The presets
/// `EnergyModel::thesis`, `Dwell::thesis` (server/src/preflight/dwell.rs) and
/// `DwellRequest::thesis` (server/src/preflight/requests.rs) are built from these.
pub mod fig_5_1 {
    /// C: the sensing gain (thesis 5.1.3.1).
    pub const SENSING_GAIN: f64 = 1.0;
    /// R: the measurement noise intensity (thesis 5.1.3.1).
    pub const MEASUREMENT_NOISE: f64 = 20.0;
    /// Q: the process noise intensity of the quantity (thesis 5.1.3.1).
    pub const PROCESS_NOISE: f64 = 0.001;
    /// p₀ (J): flying to the target and back, 36 kJ (thesis 5.1.3.1).
    pub const FIXED_ENERGY_J: f64 = 36_000.0;
    /// p₁ (W): the power drawn while dwelling, 0.2 kW (thesis 5.1.3.1).
    pub const HOVER_POWER_W: f64 = 200.0;
    /// q₀: the clarity the dwell starts from (thesis Fig. 5.1 starts from nothing known).
    pub const START_CLARITY: f64 = 0.0;
}
