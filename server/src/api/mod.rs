//! The wire types of the HTTP API (server/docs/api.md), built without the HTTP stack so that an agent
//! process links exactly the shapes the server speaks (`default-features = false`).
//!
//! Invariants:
//! - plain data with serde and `utoipa::ToSchema` only: no I/O, no locks, no clocks;
//! - validated model types are reused, not copied: a mission's domain is a [`DomainSpec`], its field
//!   model a [`FieldModel`], a committed trajectory a [`Plan`] (validated when it is deserialised);
//! - every refusal names the JSON path of the offending field ([`FieldError`]).
//!
//! One module per resource, re-exported here so that every wire type has the one path
//! `clarity_server::api::X`: `missions` (the spec, its validation, the mission's view), `agents`
//! (registration, credentials, telemetry), `steps` (measurements, proposals, truth), `queries`
//! (maps, points, history, events), `fleet` (launched processes); `schemas` gives the OpenAPI
//! schemas of the model types that live in other modules, by wire mirrors. What every resource
//! shares, the field errors and the checks that make them, is here.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::error::ModelError;
use crate::model::grid::Domain;

mod agents;
mod fleet;
mod missions;
mod queries;
mod schemas;
mod steps;

pub use agents::*;
pub use fleet::*;
pub use missions::*;
pub use queries::*;
pub use steps::*;

/// The largest number of field components a mission may have.
pub const MAX_COMPONENTS: usize = 16;
/// The longest lockstep deadline (s).
pub const MAX_DEADLINE_S: f64 = 3600.0;
/// The most steps a mission may last.
pub const MAX_STEPS: f64 = 1e8;

/// The body of every error response: what was wrong and, for a refused input, the JSON path of the
/// field (`model.temporal.lengthscale_s`, `readings[3].time`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ErrorBody {
    pub error: String,
    pub field: Option<String>,
}

/// A refused input: the JSON path of the field and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct FieldError {
    pub field: String,
    pub message: String,
}

impl FieldError {
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            message: message.into(),
        }
    }

    /// A model error found while checking the part of a request at `path`: the model names its own
    /// field (`temporal_kernel.lengthscale_s`); its last segment is appended to `path` unless `path`
    /// already ends with it.
    pub fn model(path: &str, e: &ModelError) -> Self {
        let field = e.field();
        let leaf = field.rsplit('.').next().unwrap_or(field);
        let full = if path.is_empty() {
            leaf.to_string()
        } else if path.rsplit('.').next() == Some(leaf) || leaf.contains(' ') || leaf.is_empty() {
            path.to_string()
        } else {
            format!("{path}.{leaf}")
        };
        Self::new(full, e.to_string())
    }
}

type Check = Result<(), FieldError>;

fn finite(field: &str, v: f64) -> Check {
    if v.is_finite() {
        Ok(())
    } else {
        Err(FieldError::new(field, format!("must be finite, got {v}")))
    }
}

/// [`crate::error::positive`] for a field named by its JSON path (not a `&'static str`): a value
/// that is not finite is refused by [`finite`] first, with its message.
fn positive(field: &str, v: f64) -> Check {
    finite(field, v)?;
    crate::error::positive("", v)
        .map(drop)
        .map_err(|_| FieldError::new(field, format!("must be > 0, got {v}")))
}

fn unit(field: &str, v: f64) -> Check {
    finite(field, v)?;
    if (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        Err(FieldError::new(
            field,
            format!("must be in [0, 1], got {v}"),
        ))
    }
}

fn text(field: &str, s: &str, max: usize, allow_empty: bool) -> Check {
    if !allow_empty && s.trim().is_empty() {
        return Err(FieldError::new(field, "must not be empty"));
    }
    if s.chars().count() > max {
        return Err(FieldError::new(
            field,
            format!("longer than {max} characters"),
        ));
    }
    if s.chars().any(char::is_control) {
        return Err(FieldError::new(field, "contains control characters"));
    }
    Ok(())
}

fn inside(field: &str, domain: &Domain, p: [f64; 2]) -> Check {
    domain
        .check("position", p)
        .map(|_| ())
        .map_err(|e| FieldError::new(field, e.to_string()))
}

#[cfg(test)]
pub(crate) mod tests_support {
    use super::*;
    use crate::model::estimator::{Assimilation, FieldModel};
    use crate::model::grid::DomainSpec;
    use crate::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};

    /// A small valid lockstep mission.
    pub(crate) fn example_spec() -> MissionSpec {
        MissionSpec {
            name: "test".into(),
            domain: DomainSpec {
                x0_m: 0.0,
                y0_m: 0.0,
                width_m: 1000.0,
                height_m: 800.0,
            },
            geo: None,
            grid: GridSpacing {
                dx_m: 100.0,
                dy_m: 100.0,
            },
            model: FieldModel::new(
                TemporalKernel::new(Matern::Half, 2.0, 600.0).unwrap(),
                SpatialKernel::new(SpatialShape::Matern12, 300.0).unwrap(),
                0.5,
                2,
            )
            .unwrap(),
            sample_period_s: 5.0,
            target: TargetSpec {
                default: 0.7,
                regions: vec![TargetRegion {
                    x0_m: 0.0,
                    y0_m: 0.0,
                    width_m: 200.0,
                    height_m: 200.0,
                    target: 0.9,
                }],
            },
            safety: SafetySpec {
                no_fly: vec![NoFlyZone::Circle {
                    center: [500.0, 400.0],
                    radius_m: 50.0,
                }],
                separation_m: 20.0,
                base: [50.0, 50.0],
            },
            source: None,
            clock: ClockSpec::Lockstep { deadline_s: 5.0 },
            duration_s: Some(100.0),
            assimilation: Assimilation::default(),
            tiles: None,
        }
    }

    /// [`example_spec`] as compact JSON.
    pub(crate) fn example_json() -> String {
        serde_json::to_string(&example_spec()).unwrap()
    }
}

#[cfg(test)]
mod tests {
    use super::tests_support::example_spec;
    use super::*;
    use crate::mission::lag::FILTER_COPIES;
    use crate::mission::plan::Plan;
    use crate::mission::plan::{Disc, PositionTrack};
    use crate::model::estimator::{Assimilation, FieldModel};
    use crate::model::grid::DomainSpec;
    use crate::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};
    use std::collections::BTreeSet;
    use utoipa::PartialSchema;
    use utoipa::openapi::RefOr;
    use utoipa::openapi::schema::Schema;

    fn keys_of_schema(s: RefOr<Schema>) -> BTreeSet<String> {
        match s {
            RefOr::T(Schema::Object(o)) => o.properties.keys().cloned().collect(),
            other => panic!(
                "not an object schema: {}",
                serde_json::to_string(&other).unwrap_or_default()
            ),
        }
    }

    fn keys_of_json<T: Serialize>(v: &T) -> BTreeSet<String> {
        match serde_json::to_value(v).unwrap() {
            serde_json::Value::Object(m) => m.keys().cloned().collect(),
            other => panic!("not an object: {other}"),
        }
    }

    #[test]
    fn schema_mirrors_list_exactly_the_serialised_keys() {
        let spec = example_spec();
        assert_eq!(
            keys_of_schema(DomainSpec::schema()),
            keys_of_json(&spec.domain)
        );
        assert_eq!(
            keys_of_schema(FieldModel::schema()),
            keys_of_json(&spec.model)
        );
        assert_eq!(
            keys_of_schema(TemporalKernel::schema()),
            keys_of_json(&spec.model.temporal)
        );
        assert_eq!(
            keys_of_schema(SpatialKernel::schema()),
            keys_of_json(&spec.model.spatial)
        );
        let track = PositionTrack::new(
            0.0,
            1.0,
            vec![nalgebra::Vector2::new(1.0, 2.0)],
            Disc::point(nalgebra::Vector2::new(1.0, 2.0)),
        )
        .unwrap();
        let plan = Plan::new(track.clone(), 1.0).unwrap();
        assert_eq!(keys_of_schema(Plan::schema()), keys_of_json(&plan));
        assert_eq!(
            keys_of_schema(PositionTrack::schema()),
            keys_of_json(&track)
        );
        assert_eq!(keys_of_schema(Disc::schema()), keys_of_json(&track.rest()));
        for (m, name) in [
            (Matern::Half, "matern12"),
            (Matern::ThreeHalves, "matern32"),
            (Matern::FiveHalves, "matern52"),
        ] {
            assert_eq!(serde_json::to_value(m).unwrap(), name);
        }
        let shapes = serde_json::to_string(&[
            SpatialShape::Matern12,
            SpatialShape::Matern32,
            SpatialShape::Matern52,
            SpatialShape::SquaredExponential,
        ])
        .unwrap();
        assert_eq!(
            shapes,
            r#"["matern12","matern32","matern52","squared_exponential"]"#
        );
    }

    #[test]
    fn a_valid_spec_passes_and_round_trips() {
        let spec = example_spec();
        spec.validate().unwrap();
        let grid = spec.grid(1 << 30, FILTER_COPIES).unwrap();
        assert_eq!(grid.len(), 80);
        let target = spec.target_map(&grid);
        assert_eq!(target[0], 0.9);
        assert_eq!(target[79], 0.7);
        let json = serde_json::to_value(&spec).unwrap();
        let back: MissionSpec = serde_json::from_value(json.clone()).unwrap();
        assert_eq!(serde_json::to_value(&back).unwrap(), json);
        assert_eq!(spec.steps(), Some(20));
    }

    #[test]
    fn the_assimilation_defaults_to_conservative_and_its_schema_lists_the_three_names() {
        let mut json = serde_json::to_value(example_spec()).unwrap();
        json.as_object_mut().unwrap().remove("assimilation");
        let spec: MissionSpec = serde_json::from_value(json.clone()).unwrap();
        assert_eq!(spec.assimilation, Assimilation::Conservative);
        for a in Assimilation::ALL {
            json["assimilation"] = a.name().into();
            let spec: MissionSpec = serde_json::from_value(json.clone()).unwrap();
            assert_eq!(spec.assimilation, a);
            assert_eq!(serde_json::to_value(a).unwrap(), a.name());
        }
        json["assimilation"] = "bogus".into();
        let e = serde_json::from_value::<MissionSpec>(json).unwrap_err();
        assert!(e.to_string().contains("unknown variant"), "{e}");
        let schema = serde_json::to_value(Assimilation::schema()).unwrap();
        let names: Vec<&str> = Assimilation::ALL.iter().map(|a| a.name()).collect();
        assert_eq!(schema["enum"], serde_json::json!(names), "{schema}");
        let text = schema["description"].as_str().unwrap_or_default();
        assert!(text.contains("over-confident off the grid"), "{schema}");
    }

    #[test]
    fn each_invalid_field_is_named() {
        type Case = (fn(&mut MissionSpec), &'static str);
        let cases: Vec<Case> = vec![
            (|s| s.name = String::new(), "name"),
            (|s| s.domain.width_m = -1.0, "domain.width_m"),
            (|s| s.grid.dx_m = f64::NAN, "grid.dx_m"),
            (|s| s.model.noise_std = -1.0, "model.noise_std"),
            (|s| s.model.components = 0, "model.components"),
            (|s| s.model.components = 100, "model.components"),
            (|s| s.sample_period_s = 0.0, "sample_period_s"),
            (|s| s.target.default = 1.5, "target.default"),
            (
                |s| s.target.regions[0].target = 2.0,
                "target.regions[0].target",
            ),
            (|s| s.target.regions[0].x0_m = 5000.0, "target.regions[0]"),
            (
                |s| {
                    s.safety.no_fly[0] = NoFlyZone::Circle {
                        center: [5000.0, 0.0],
                        radius_m: 1.0,
                    }
                },
                "safety.no_fly[0].center",
            ),
            (
                |s| {
                    s.safety.no_fly[0] = NoFlyZone::Polygon {
                        vertices: vec![[0.0, 0.0], [1.0, 1.0]],
                    }
                },
                "safety.no_fly[0].vertices",
            ),
            (|s| s.safety.separation_m = -1.0, "safety.separation_m"),
            (|s| s.safety.base = [500.0, 400.0], "safety.base"),
            (|s| s.safety.base = [-1.0, 0.0], "safety.base"),
            (
                |s| s.clock = ClockSpec::Lockstep { deadline_s: 0.0 },
                "clock.deadline_s",
            ),
            (
                |s| s.clock = ClockSpec::Accelerated { factor: 1e9 },
                "clock.factor",
            ),
            (|s| s.duration_s = Some(7.0), "duration_s"),
            (
                |s| {
                    s.geo = Some(GeoReference {
                        lat_deg: 91.0,
                        lon_deg: 0.0,
                    })
                },
                "geo.lat_deg",
            ),
        ];
        for (mutate, field) in cases {
            let mut spec = example_spec();
            mutate(&mut spec);
            let e = spec.validate().expect_err(field);
            assert_eq!(e.field, field, "{e}");
        }
    }

    /// The example mission over a square of `side_m` at `cell_m`, without its no-fly zone.
    fn square_spec(side_m: f64, cell_m: f64) -> MissionSpec {
        let mut spec = example_spec();
        spec.domain.width_m = side_m;
        spec.domain.height_m = side_m;
        spec.grid.dx_m = cell_m;
        spec.grid.dy_m = cell_m;
        spec.safety.no_fly.clear();
        spec.validate().unwrap();
        spec
    }

    #[test]
    fn a_grid_over_budget_is_refused_with_the_bytes_needed_before_allocation() {
        let mut spec = square_spec(1e7, 1.0);
        let e = spec.grid(1 << 30, FILTER_COPIES).unwrap_err();
        assert_eq!(e.field, "grid");
        assert!(e.message.contains("bytes"), "{}", e.message);
        // It says what the budget holds, and that spacing does fit.
        let (_, fits) = e.message.split_once("a spacing of ").expect(&e.message);
        let (dx, rest) = fits.split_once(" × ").unwrap();
        let dy = rest.split_once(" m").unwrap().0;
        spec.grid.dx_m = dx.parse().unwrap();
        spec.grid.dy_m = dy.parse().unwrap();
        let grid = spec
            .grid(1 << 30, FILTER_COPIES)
            .expect("the spacing the refusal names fits");
        // And it is not much coarser than it has to be: 10 % finer does not fit.
        spec.grid.dx_m *= 0.9;
        spec.grid.dy_m *= 0.9;
        assert!(
            spec.grid(1 << 30, FILTER_COPIES).is_err(),
            "{} points fit",
            grid.len()
        );
    }

    #[test]
    fn a_domain_too_large_for_one_filter_fits_in_tiles_that_the_budget_counts() {
        // 100 × 100 km at 250 m: 160 000 points.
        let mut spec = square_spec(1e5, 250.0);
        let dense = spec.grid(16 << 30, FILTER_COPIES).unwrap_err();
        assert!(dense.message.contains("tiles"), "{}", dense.message);
        spec.tiles = Some(TilesSpec {
            nodes_x: 14,
            nodes_y: 14,
            halo_m: 1610.0,
        });
        spec.validate().unwrap();
        let grid = spec
            .grid(16 << 30, FILTER_COPIES)
            .expect("tiles fit 16 GiB");
        assert_eq!(grid.len(), 160_000);
        // 2 GiB holds neither; the refusal says which interiors need least for this halo.
        let e = spec.grid(2 << 30, FILTER_COPIES).unwrap_err();
        assert_eq!(e.field, "grid");
        assert!(
            e.message.contains("841 tiles of up to 28 × 28 nodes")
                && e.message.contains("interiors of 13 × 13 nodes need least"),
            "{}",
            e.message
        );
        // The exact assimilation is one filter over every position: not tiled.
        spec.assimilation = Assimilation::Exact;
        assert_eq!(spec.validate().unwrap_err().field, "tiles");
        spec.assimilation = Assimilation::Conservative;
        spec.tiles = Some(TilesSpec {
            nodes_x: 0,
            nodes_y: 14,
            halo_m: 1610.0,
        });
        assert_eq!(spec.validate().unwrap_err().field, "tiles.nodes");
    }

    #[test]
    fn model_errors_extend_the_path_with_their_leaf() {
        let e = TemporalKernel::new(Matern::Half, 1.0, -1.0).unwrap_err();
        assert_eq!(
            FieldError::model("model.temporal", &e).field,
            "model.temporal.lengthscale_s"
        );
        let e = Domain::new(0.0, 0.0, -1.0, 1.0).unwrap_err();
        assert_eq!(FieldError::model("domain", &e).field, "domain.width_m");
    }

    #[test]
    fn polygon_contains_by_even_odd() {
        let z = NoFlyZone::Polygon {
            vertices: vec![[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]],
        };
        assert!(z.contains([5.0, 5.0]));
        assert!(!z.contains([15.0, 5.0]));
    }
}
