//! Mission scenarios: geometry, field model, fleet and the true wind, as named presets or built from
//! any CF netCDF wind file.
//!
//! - `thesis`: the mission of thesis Ch. 5.2.5 (12.7 × 6.3 km, 320 × 160 m grid, Matérn-1/2 ×
//!   Matérn-1/2 with σ = 2.11 m/s, ℓ_t = 183 min, ℓ_s = 1.61 km, σ_m = 0.5 m/s, ΔT = 5 s, 15 m/s
//!   drones, 2 h, target clarity 0.7: the server's preset [`clarity_server::thesis`]). Its truth is
//!   drawn exactly from that GP, so the model is right.
//! - `demo`: the same geometry flown through the real January 1996 blizzard, laid onto the domain by
//!   [`DEMO_PLACEMENT`], with the kernel fitted to the data by variogram (thesis appendix) and one
//!   no-fly zone.
//! - `large`: the blizzard over 100 × 100 km at 250 m (160 000 points), 50 drones, the filter in
//!   tiles ([`Scenario::large`]).

use crate::synthetic::sample_gp_wind;
use crate::variogram::{EmpiricalVariogram, KernelFit, fit_all, preferred};
use crate::wind::{GriddedWind, WindDataset, WindError, WindField, blizzard_1996_path};
use clarity_server::ModelError;
use clarity_server::api::{
    ClockSpec, GridSpacing, MissionSpec, NoFlyZone, Placement, SafetySpec, SimulationSource,
    TargetSpec, TilesSpec,
};
use clarity_server::model::estimator::{Assimilation, FieldModel};
use clarity_server::model::grid::{Domain, Grid};
use clarity_server::model::kernel::{SpatialKernel, TemporalKernel};
use clarity_server::thesis;
use serde::Serialize;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Why a scenario could not be built.
#[derive(Debug, Error)]
pub enum ScenarioError {
    #[error("unknown scenario {0:?} (known: thesis, demo, large)")]
    Unknown(String),
    #[error(transparent)]
    Wind(#[from] WindError),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error("no kernel pair could be fitted to {0}")]
    NoFit(String),
    #[error("{field}: {reason}")]
    Invalid { field: &'static str, reason: String },
    #[error(transparent)]
    Misfit(#[from] Misfit),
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

/// The side of the `large` scenario's square domain (m).
pub const LARGE_SIDE_M: f64 = 100_000.0;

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

/// The largest factors at which a dataset holds a mission, for a placement's centre and start
/// ([`DataPlacement::largest_scales`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScaleLimits {
    /// The largest spatial scale at which the domain, centred where the placement centres it,
    /// lies inside the data's x and y extent.
    pub spatial_scale: f64,
    /// The largest time scale at which the mission, from the placement's start, ends inside the
    /// data's time span; `None` when the start itself lies outside it.
    pub time_scale: Option<f64>,
    /// The largest time scale from the data's first step (start 0).
    pub time_scale_from_first_step: f64,
}

/// A placement that does not fit its dataset: which factor, by how much, and the largest values
/// that would fit.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum Misfit {
    #[error(
        "spatial scale {scale} does not fit {path}: the mission's {w_km:.1} × {h_km:.1} km domain \
         becomes {dw_km:.0} × {dh_km:.0} km of data, but the data cover {data_w_km:.0} × \
         {data_h_km:.0} km; the largest spatial scale that fits is {largest:.3}"
    )]
    Spatial {
        path: String,
        scale: f64,
        w_km: f64,
        h_km: f64,
        dw_km: f64,
        dh_km: f64,
        data_w_km: f64,
        data_h_km: f64,
        largest: f64,
    },
    #[error(
        "start {start_h} h lies outside {path}, whose steps span 0 to {span_h:.2} h after its \
         first; from 0 h, time scales up to {from_first:.3} fit"
    )]
    Start {
        path: String,
        start_h: f64,
        span_h: f64,
        from_first: f64,
    },
    #[error(
        "time scale {scale} from {start_h} h does not fit {path}: {duration_min:.0} min of mission \
         need {need_h:.2} h of data, and {left_h:.2} h are left after {start_h} h; the largest time \
         scale that fits from {start_h} h is {largest:.3}{}",
        if *start_h > 0.0 { format!(" ({from_first:.3} from 0 h)") } else { String::new() }
    )]
    Time {
        path: String,
        scale: f64,
        start_h: f64,
        duration_min: f64,
        need_h: f64,
        left_h: f64,
        largest: f64,
        from_first: f64,
    },
}

/// A value rounded down to 3 decimals, so that a printed "largest that fits" does fit.
fn floor3(x: f64) -> f64 {
    (x * 1000.0).floor() / 1000.0
}

/// A largest factor chosen for a mission: a hair inside the exact limit, so that rounding in the
/// placement's arithmetic never puts the mission's edge outside the data.
fn just_inside(x: f64) -> f64 {
    x * (1.0 - 1e-9)
}

impl DataPlacement {
    /// The largest factors at which `data` holds `domain` over `duration` s with this placement's
    /// centre and start.
    pub fn largest_scales(
        &self,
        data: &WindDataset,
        domain: &Domain,
        duration: f64,
    ) -> ScaleLimits {
        let span = |c: &[f64]| c[c.len() - 1] - c[0];
        let [w, h] = domain.size();
        // Centred at fraction f of a span, the domain may reach min(f, 1 − f) of it either side.
        let room = |f: f64, span: f64, size: f64| 2.0 * f.min(1.0 - f).max(0.0) * span / size;
        let spatial_scale = room(self.centre_fraction[0], span(&data.x), w).min(room(
            self.centre_fraction[1],
            span(&data.y),
            h,
        ));
        let span_t = span(&data.times);
        let time_scale = (self.start_s >= 0.0 && self.start_s < span_t)
            .then(|| (span_t - self.start_s) / duration);
        ScaleLimits {
            spatial_scale,
            time_scale,
            time_scale_from_first_step: span_t / duration,
        }
    }

    /// Whether `data` (read from `path`) holds `domain` over `duration` s with this placement.
    pub fn check(
        &self,
        data: &WindDataset,
        path: &Path,
        domain: &Domain,
        duration: f64,
    ) -> Result<(), Misfit> {
        let limits = self.largest_scales(data, domain, duration);
        let span = |c: &[f64]| c[c.len() - 1] - c[0];
        let path = path.display().to_string();
        let [w, h] = domain.size();
        if self.spatial_scale > limits.spatial_scale {
            return Err(Misfit::Spatial {
                path,
                scale: self.spatial_scale,
                w_km: w / 1000.0,
                h_km: h / 1000.0,
                dw_km: w * self.spatial_scale / 1000.0,
                dh_km: h * self.spatial_scale / 1000.0,
                data_w_km: span(&data.x) / 1000.0,
                data_h_km: span(&data.y) / 1000.0,
                largest: floor3(limits.spatial_scale),
            });
        }
        let span_h = span(&data.times) / 3600.0;
        let Some(largest) = limits.time_scale else {
            return Err(Misfit::Start {
                path,
                start_h: self.start_s / 3600.0,
                span_h,
                from_first: floor3(limits.time_scale_from_first_step),
            });
        };
        if self.time_scale > largest {
            return Err(Misfit::Time {
                path,
                scale: self.time_scale,
                start_h: self.start_s / 3600.0,
                duration_min: duration / 60.0,
                need_h: duration * self.time_scale / 3600.0,
                left_h: span_h - self.start_s / 3600.0,
                largest: floor3(largest),
                from_first: floor3(limits.time_scale_from_first_step),
            });
        }
        Ok(())
    }

    /// A placement of `data` for `domain` over `duration` s from what a user gave (`None`: not
    /// given), and a sentence saying what was chosen and why. Each factor not given is the demo's
    /// when that fits, else the largest that fits: the domain spans the data's whole width or
    /// height, the mission plays the data to its last step. A start not given is the demo's when
    /// the mission then fits, else the data's first step. Given factors are kept as they are
    /// (check them with [`DataPlacement::check`]).
    pub fn fitting(
        data: &WindDataset,
        domain: &Domain,
        duration: f64,
        spatial_scale: Option<f64>,
        time_scale: Option<f64>,
        start_s: Option<f64>,
    ) -> (Self, String) {
        let mut p = DataPlacement {
            spatial_scale: spatial_scale.unwrap_or(DEMO_PLACEMENT.spatial_scale),
            time_scale: time_scale.unwrap_or(DEMO_PLACEMENT.time_scale),
            start_s: start_s.unwrap_or(DEMO_PLACEMENT.start_s),
            ..DEMO_PLACEMENT
        };
        let mut chosen = Vec::new();
        let limits = p.largest_scales(data, domain, duration);
        if spatial_scale.is_none() {
            if p.spatial_scale <= limits.spatial_scale {
                chosen.push(format!("spatial scale {} (the demo's)", p.spatial_scale));
            } else {
                p.spatial_scale = just_inside(limits.spatial_scale);
                chosen.push(format!(
                    "spatial scale {:.3} (the largest that fits: the demo's {} does not)",
                    p.spatial_scale, DEMO_PLACEMENT.spatial_scale
                ));
            }
        }
        if start_s.is_none()
            && limits
                .time_scale
                .is_none_or(|largest| p.time_scale > largest)
        {
            // The demo's start leaves too little data: start at the first step instead.
            p.start_s = 0.0;
        }
        if start_s.is_none() {
            chosen.push(if p.start_s == DEMO_PLACEMENT.start_s {
                format!("start {} h (the demo's)", p.start_s / 3600.0)
            } else {
                "start 0 h (the data's first step)".to_string()
            });
        }
        if time_scale.is_none() {
            let largest = p.largest_scales(data, domain, duration).time_scale;
            match largest {
                Some(l) if p.time_scale > l => {
                    p.time_scale = just_inside(l);
                    chosen.push(format!(
                        "time scale {:.3} (the largest that fits: the demo's {} does not)",
                        p.time_scale, DEMO_PLACEMENT.time_scale
                    ));
                }
                _ => chosen.push(format!("time scale {} (the demo's)", p.time_scale)),
            }
        }
        let said = if chosen.is_empty() {
            "as given".to_string()
        } else {
            format!(
                "{}; --spatial-scale, --time-scale and --start-hours choose others",
                chosen.join(", ")
            )
        };
        (p, said)
    }
}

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
    pub zones: Vec<NoFlyZone>,
    pub truth: Truth,
    /// How the kernel was obtained, for reports ("thesis", or the variogram fit and its residual).
    pub kernel_source: String,
    /// How the filter assimilates readings off the grid (the mission spec's `assimilation`).
    pub assimilation: Assimilation,
    /// The filter's tiles (the mission spec's `tiles`); none: one dense filter.
    pub tiles: Option<TilesSpec>,
}

/// The thesis mission's field model (σ = 2.11 m/s, ℓ_t = 183 min, ℓ_s = 1.61 km, σ_m = 0.5 m/s):
/// the server's preset, [`thesis::field_model`].
pub fn thesis_model() -> FieldModel {
    thesis::field_model()
}

impl Scenario {
    /// A named preset.
    pub fn preset(name: &str) -> Result<Self, ScenarioError> {
        match name {
            "thesis" => Ok(Self::thesis()),
            "demo" => Self::from_dataset(&blizzard_1996_path(), DEMO_PLACEMENT, None, "demo"),
            "large" => Self::large(),
            other => Err(ScenarioError::Unknown(other.to_string())),
        }
    }

    /// The thesis mission with a synthetic truth drawn from its own model; every number but the
    /// truth's lattice is the server's preset ([`clarity_server::thesis`]).
    pub fn thesis() -> Self {
        Self {
            name: "thesis".into(),
            domain: thesis::domain(),
            cell: thesis::CELL_M,
            model: thesis::field_model(),
            sample_period: thesis::SAMPLE_PERIOD_S,
            duration: thesis::DURATION_S,
            agents: thesis::AGENTS,
            speed: thesis::SPEED_M_S,
            target: thesis::TARGET_CLARITY,
            zones: Vec::new(),
            truth: Truth::Synthetic {
                spacing: 150.0,
                dt: 60.0,
            },
            kernel_source: "thesis Ch. 5.2.5".into(),
            assimilation: Assimilation::default(),
            tiles: None,
        }
    }

    /// A large domain (server/docs/estimator.md, "Large domains"): the blizzard over 100 × 100 km
    /// at 250 m (160 000 points), 50 drones, the filter in tiles of 14 × 14 nodes with a halo of
    /// one spatial length scale. The storm is laid at the largest spatial scale that fits the
    /// data (× 44.5, against the demo's × 340) with the demo's start and time scale. The kernel
    /// is the thesis's (ℓ_s = 1.61 km), not fitted: at this scale the storm's own length scale is
    /// about 13 km (the demo's fitted 1.75 km × 340/44.5), which a 250 m grid could tile only with
    /// halos of 54 nodes. The filter so assumes a rougher field than the truth.
    pub fn large() -> Result<Self, ScenarioError> {
        let path = blizzard_1996_path();
        let data = WindDataset::open(&path)?;
        let domain = Domain::new(0.0, 0.0, LARGE_SIDE_M, LARGE_SIDE_M)?;
        let (placement, _) = DataPlacement::fitting(
            &data,
            &domain,
            thesis::DURATION_S,
            None,
            Some(DEMO_PLACEMENT.time_scale),
            Some(DEMO_PLACEMENT.start_s),
        );
        let mut s = Self::from_opened(
            &path,
            Some(&data),
            placement,
            Some(thesis::field_model()),
            "large",
        )?;
        s.domain = domain;
        s.cell = [250.0, 250.0];
        s.agents = 50;
        s.zones = vec![NoFlyZone::Circle {
            center: [65_000.0, 40_000.0],
            radius_m: 3_000.0,
        }];
        s.tiles = Some(TilesSpec {
            nodes_x: 14,
            nodes_y: 14,
            halo_m: thesis::SPATIAL_LENGTHSCALE_M,
        });
        Ok(s)
    }

    /// The thesis geometry flown through a wind file laid on by `placement`. The kernel is `model` if
    /// given, else the best variogram fit of the data, in mission units; one no-fly zone.
    pub fn from_dataset(
        path: &Path,
        placement: DataPlacement,
        model: Option<FieldModel>,
        name: &str,
    ) -> Result<Self, ScenarioError> {
        let data = match model {
            Some(_) => None,
            None => Some(WindDataset::open(path)?),
        };
        Self::from_opened(path, data.as_ref(), placement, model, name)
    }

    /// [`Scenario::from_dataset`] with the dataset already read (`data` is needed only to fit the
    /// kernel, when `model` is `None`).
    pub fn from_opened(
        path: &Path,
        data: Option<&WindDataset>,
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
        s.zones = vec![NoFlyZone::Circle {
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
                let opened;
                let data = match data {
                    Some(d) => d,
                    None => {
                        opened = WindDataset::open(path)?;
                        &opened
                    }
                };
                let fit = fit_dataset(data)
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
                placement.check(&data, path, &self.domain, duration)?;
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
            tiles: self.tiles,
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
        s.tiles = spec.tiles;
        Ok((s, source.seed))
    }
}

/// The variogram fit the scenarios use: lags up to a third of the data's span in time and space, a
/// fixed seed so a scenario is the same every time, and the pair [`preferred`] picks (a
/// Matérn-1/2 temporal kernel within 10 % of the best residual); the choice is reported.
pub fn fit_dataset(data: &WindDataset) -> Option<KernelFit> {
    let span = |c: &[f64]| c[c.len() - 1] - c[0];
    let max_t = span(&data.times) / 3.0;
    let max_s = span(&data.x).min(span(&data.y)) / 3.0;
    let v = EmpiricalVariogram::from_dataset(data, max_t, max_s, (12, 12), 400_000, 1);
    let fits = fit_all(&v);
    preferred(&fits).map(|(f, _)| *f)
}
