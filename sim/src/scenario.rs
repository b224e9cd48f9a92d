//! Mission scenarios: geometry, field model, fleet and the true wind, as named presets or built from
//! any CF netCDF wind file.
//!
//! - `thesis`: the mission of thesis Ch. 5.2.5 (12.7 × 6.3 km, 320 × 160 m grid, Matérn-1/2 ×
//!   Matérn-1/2 with σ = 2.11 m/s, ℓ_t = 183 min, ℓ_s = 1.61 km, σ_m = 0.5 m/s, ΔT = 5 s, 15 m/s
//!   drones, 2 h, target clarity 0.7). Its truth is drawn exactly from that GP, so the model is right.
//! - `demo`: the same geometry flown through the real January 1996 blizzard, laid onto the domain by
//!   [`DEMO_PLACEMENT`], with the kernel fitted to the data by variogram (thesis appendix) and one
//!   no-fly zone.

use crate::synthetic::sample_gp_wind;
use crate::variogram::{EmpiricalVariogram, KernelFit, fit_all};
use crate::wind::{GriddedWind, WindDataset, WindError, WindField, blizzard_1996_path};
use clarity_server::ModelError;
use clarity_server::api::{
    ClockSpec, GridSpacing, MissionSpec, Placement, SafetySpec, SimulationSource, TargetSpec,
};
use clarity_server::estimator::{Assimilation, FieldModel};
use clarity_server::grid::{Domain, Grid};
use clarity_server::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};
use serde::Serialize;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Why a scenario could not be built.
#[derive(Debug, Error)]
pub enum ScenarioError {
    #[error("unknown scenario {0:?} (known: thesis, demo)")]
    Unknown(String),
    #[error(transparent)]
    Wind(#[from] WindError),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error("no kernel pair could be fitted to {0}")]
    NoFit(String),
    #[error("{field}: {reason}")]
    Invalid { field: &'static str, reason: String },
}

/// How a dataset is laid onto the mission: its centre (fraction of the data's x and y extent), data
/// metres per mission metre and data seconds per mission second, and the data time (s from its first
/// step) at mission time 0.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DataPlacement {
    pub centre_fraction: [f64; 2],
    pub spatial_scale: f64,
    pub time_scale: f64,
    pub start_s: f64,
}

/// The demo lays 4318 × 2142 km of the storm (nearly the data's whole width) onto the 12.7 × 6.3 km domain
/// (× 340) and plays 9.2 h of it, from 6 January 1996 00 UTC (the blizzard's first day), in the 2 h
/// mission (× 4.6). These factors map the storm's fitted scales to roughly the thesis's (ℓ_s ≈ 1.6 km,
/// ℓ_t ≈ 3 h), so the same fleet faces a comparable problem with real, non-Gaussian weather.
pub const DEMO_PLACEMENT: DataPlacement = DataPlacement {
    centre_fraction: [0.5, 0.5],
    spatial_scale: 340.0,
    time_scale: 4.6,
    start_s: 24.0 * 3600.0,
};

/// Where the truth comes from.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Truth {
    /// Drawn from the scenario's own field model on a lattice of `spacing` m every `dt` s.
    Synthetic { spacing: f64, dt: f64 },
    /// A CF netCDF wind file laid onto the domain.
    Dataset {
        path: PathBuf,
        placement: DataPlacement,
    },
}

/// A no-fly zone (m): the server's wire type, so a mission's zones reach the agents unchanged.
pub use clarity_server::api::NoFlyZone as Zone;

/// Everything that defines a mission apart from the controller and the seed.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Scenario {
    pub name: String,
    pub domain: Domain,
    /// Grid spacing (m) in x and y.
    pub cell: [f64; 2],
    pub model: FieldModel,
    /// Sensor period ΔT (s), also the mission step.
    pub sample_period: f64,
    /// Mission length (s).
    pub duration: f64,
    pub agents: usize,
    /// Drone speed (m/s).
    pub speed: f64,
    /// Uniform target clarity.
    pub target: f64,
    pub zones: Vec<Zone>,
    pub truth: Truth,
    /// How the kernel was obtained, for reports ("thesis", or the variogram fit and its residual).
    pub kernel_source: String,
    /// How the filter assimilates readings off the grid (the mission spec's `assimilation`).
    pub assimilation: Assimilation,
}

/// The thesis mission's field model (σ = 2.11 m/s, ℓ_t = 183 min, ℓ_s = 1.61 km, σ_m = 0.5 m/s).
pub fn thesis_model() -> FieldModel {
    // Constants known to be valid; the constructors only refuse non-positive values.
    let temporal = TemporalKernel::new(Matern::Half, 2.11, 183.0 * 60.0).expect("valid constant");
    let spatial = SpatialKernel::new(SpatialShape::Matern12, 1610.0).expect("valid constant");
    FieldModel::new(temporal, spatial, 0.5, 2).expect("valid constant")
}

impl Scenario {
    /// A named preset.
    pub fn preset(name: &str) -> Result<Self, ScenarioError> {
        match name {
            "thesis" => Ok(Self::thesis()),
            "demo" => Self::from_dataset(&blizzard_1996_path(), DEMO_PLACEMENT, None, "demo"),
            other => Err(ScenarioError::Unknown(other.to_string())),
        }
    }

    /// The thesis mission with a synthetic truth drawn from its own model.
    pub fn thesis() -> Self {
        Self {
            name: "thesis".into(),
            domain: Domain::from_size(12_700.0, 6_300.0).expect("valid constant"),
            cell: [320.0, 160.0],
            model: thesis_model(),
            sample_period: 5.0,
            duration: 7_200.0,
            agents: 10,
            speed: 15.0,
            target: 0.7,
            zones: Vec::new(),
            truth: Truth::Synthetic {
                spacing: 150.0,
                dt: 60.0,
            },
            kernel_source: "thesis Ch. 5.2.5".into(),
            assimilation: Assimilation::default(),
        }
    }

    /// The thesis geometry flown through a wind file laid on by `placement`. The kernel is `model` if
    /// given, else the best variogram fit of the data, in mission units; one no-fly zone.
    pub fn from_dataset(
        path: &Path,
        placement: DataPlacement,
        model: Option<FieldModel>,
        name: &str,
    ) -> Result<Self, ScenarioError> {
        let mut s = Self::thesis();
        s.name = name.into();
        s.truth = Truth::Dataset {
            path: path.to_path_buf(),
            placement,
        };
        s.zones = vec![Zone::Circle {
            center: [8_500.0, 3_800.0],
            radius_m: 600.0,
        }];
        match model {
            Some(m) => {
                m.validate()?;
                s.model = m;
                s.kernel_source = "given".into();
            }
            None => {
                let data = WindDataset::open(path)?;
                let fit = fit_dataset(&data)
                    .ok_or_else(|| ScenarioError::NoFit(path.display().to_string()))?;
                let temporal = TemporalKernel::new(
                    fit.temporal.smoothness(),
                    fit.temporal.sigma(),
                    fit.temporal.lengthscale() / placement.time_scale,
                )?;
                let spatial = SpatialKernel::new(
                    fit.spatial.shape(),
                    fit.spatial.lengthscale() / placement.spatial_scale,
                )?;
                s.model = FieldModel::new(temporal, spatial, s.model.noise_std, 2)?;
                s.kernel_source = format!(
                    "variogram fit of {} (residual {:.4})",
                    path.display(),
                    fit.residual
                );
            }
        }
        Ok(s)
    }

    /// The estimation grid.
    pub fn grid(&self) -> Result<Grid, ScenarioError> {
        Ok(Grid::regular(self.domain, self.cell[0], self.cell[1])?)
    }

    /// The true wind for a run of `duration` s; `seed` draws the synthetic truth.
    pub fn wind(&self, duration: f64, seed: u64) -> Result<Box<dyn WindField>, ScenarioError> {
        match &self.truth {
            Truth::Synthetic { spacing, dt } => {
                let data = sample_gp_wind(&self.model, self.domain, *spacing, *dt, duration, seed)?;
                let placement = crate::wind::Placement {
                    origin: self.domain.origin(),
                    spatial_scale: 1.0,
                    t0: 0.0,
                    time_scale: 1.0,
                };
                Ok(Box::new(GriddedWind::new(
                    data,
                    placement,
                    self.domain,
                    duration,
                )?))
            }
            Truth::Dataset { path, placement } => {
                let data = WindDataset::open(path)?;
                let span = |c: &[f64]| c[c.len() - 1] - c[0];
                let centre = [
                    data.x[0] + placement.centre_fraction[0] * span(&data.x),
                    data.y[0] + placement.centre_fraction[1] * span(&data.y),
                ];
                let t0 = data.times[0] + placement.start_s;
                Ok(Box::new(GriddedWind::centred(
                    data,
                    centre,
                    placement.spatial_scale,
                    t0,
                    placement.time_scale,
                    self.domain,
                    duration,
                )?))
            }
        }
    }
}

/// How the demo's base sits: the middle of the line the fleet starts from "from base"
/// ([`crate::runner::start_positions`]), 5% of the height inside the southern edge.
fn base_of(domain: &Domain) -> [f64; 2] {
    let [x0, y0] = domain.origin();
    let [w, h] = domain.size();
    [x0 + 0.5 * w, y0 + 0.05 * h]
}

impl From<DataPlacement> for Placement {
    fn from(p: DataPlacement) -> Self {
        Placement {
            spatial_scale: p.spatial_scale,
            time_scale: p.time_scale,
            start_s: p.start_s,
            centre_fraction: p.centre_fraction,
        }
    }
}

impl From<Placement> for DataPlacement {
    fn from(p: Placement) -> Self {
        DataPlacement {
            centre_fraction: p.centre_fraction,
            spatial_scale: p.spatial_scale,
            time_scale: p.time_scale,
            start_s: p.start_s,
        }
    }
}

impl Scenario {
    /// The server's description of this scenario as a simulated mission (`POST /api/missions`):
    /// the geometry, model and zones as they are, the truth as a `source` an agent process turns
    /// back into this scenario with [`Scenario::from_mission_spec`].
    pub fn mission_spec(&self, seed: u64, separation_m: f64, clock: ClockSpec) -> MissionSpec {
        let source = match &self.truth {
            Truth::Synthetic { .. } => SimulationSource {
                scenario: "thesis".into(),
                seed,
                placement: None,
            },
            Truth::Dataset { path, placement } => SimulationSource {
                scenario: if self.name == "demo" && *path == blizzard_1996_path() {
                    "demo".into()
                } else {
                    path.display().to_string()
                },
                seed,
                placement: Some((*placement).into()),
            },
        };
        MissionSpec {
            name: self.name.clone(),
            domain: self.domain.into(),
            geo: None,
            grid: GridSpacing {
                dx_m: self.cell[0],
                dy_m: self.cell[1],
            },
            model: self.model,
            sample_period_s: self.sample_period,
            target: TargetSpec {
                default: self.target,
                regions: Vec::new(),
            },
            safety: SafetySpec {
                no_fly: self.zones.clone(),
                separation_m,
                base: base_of(&self.domain),
            },
            source: Some(source),
            clock,
            duration_s: Some(self.duration),
            assimilation: self.assimilation,
        }
    }

    /// The scenario of a simulated mission, and its seed: `source.scenario` says where the truth
    /// comes from (`thesis`: drawn from the mission's own model; `demo` or a file path: a wind
    /// dataset laid on by `source.placement`, by default the demo's), and everything else is the
    /// spec's. The kernel is the spec's, never refitted, so every agent process builds the same
    /// world. The target is the spec's default; its regions are in `MissionSpec::target_map`.
    pub fn from_mission_spec(spec: &MissionSpec) -> Result<(Self, u64), ScenarioError> {
        let invalid = |field: &'static str, reason: &str| ScenarioError::Invalid {
            field,
            reason: reason.into(),
        };
        let source = spec
            .source
            .as_ref()
            .ok_or_else(|| invalid("source", "the mission is not simulated (no source)"))?;
        let placement = source.placement.map_or(DEMO_PLACEMENT, DataPlacement::from);
        let mut s = match source.scenario.as_str() {
            "thesis" => Self::thesis(),
            "demo" => {
                Self::from_dataset(&blizzard_1996_path(), placement, Some(spec.model), "demo")?
            }
            path => Self::from_dataset(Path::new(path), placement, Some(spec.model), "dataset")?,
        };
        s.name = spec.name.clone();
        s.domain = Domain::try_from(spec.domain)?;
        s.cell = [spec.grid.dx_m, spec.grid.dy_m];
        spec.model.validate()?;
        s.model = spec.model;
        s.sample_period = spec.sample_period_s;
        s.duration = spec.duration_s.ok_or_else(|| {
            invalid(
                "duration_s",
                "a simulated mission needs a duration (its truth is made for it)",
            )
        })?;
        s.target = spec.target.default;
        s.zones = spec.safety.no_fly.clone();
        s.kernel_source = "the mission's".into();
        s.assimilation = spec.assimilation;
        Ok((s, source.seed))
    }
}

/// The variogram fit the scenarios use: lags up to a third of the data's span in time and space, a
/// fixed seed so a scenario is the same every time. Pairs whose temporal part is Matérn-1/2 are
/// preferred when they fit within 10% of the best residual, because a ν = 1/2 filter has one state
/// per grid point instead of two or three (4-9× less filter work, MATH §3); the choice is reported.
pub fn fit_dataset(data: &WindDataset) -> Option<KernelFit> {
    let span = |c: &[f64]| c[c.len() - 1] - c[0];
    let max_t = span(&data.times) / 3.0;
    let max_s = span(&data.x).min(span(&data.y)) / 3.0;
    let v = EmpiricalVariogram::from_dataset(data, max_t, max_s, (12, 12), 400_000, 1);
    let fits = fit_all(&v);
    let best = fits.first()?.residual;
    fits.iter()
        .find(|f| f.temporal.smoothness() == Matern::Half && f.residual <= 1.1 * best)
        .or(fits.first())
        .cloned()
}
