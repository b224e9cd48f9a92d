//! The fleet: launching agent processes for a mission and their views.

use crate::model::grid::Domain;
use serde::Deserialize;
use serde::Serialize;
use utoipa::ToSchema;

use super::{Check, FieldError, inside};

/// The robot model of a launched agent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum RobotKind {
    SingleIntegrator,
}

/// The coverage controllers a fleet can fly (a launched agent's, the headless runner's).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ControllerKind {
    Direct,
    Ergodic,
    Lawnmower,
    Greedy,
    Random,
}

impl ControllerKind {
    pub const ALL: [ControllerKind; 5] = [
        ControllerKind::Direct,
        ControllerKind::Ergodic,
        ControllerKind::Lawnmower,
        ControllerKind::Greedy,
        ControllerKind::Random,
    ];

    /// The name on the wire and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            ControllerKind::Direct => "direct",
            ControllerKind::Ergodic => "ergodic",
            ControllerKind::Lawnmower => "lawnmower",
            ControllerKind::Greedy => "greedy",
            ControllerKind::Random => "random",
        }
    }
}

/// A name that is none of [`ControllerKind::ALL`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("unknown controller {name:?} (direct, ergodic, lawnmower, greedy, random)")]
pub struct UnknownController {
    pub name: String,
}

impl std::str::FromStr for ControllerKind {
    type Err = UnknownController;
    fn from_str(s: &str) -> Result<Self, UnknownController> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| UnknownController { name: s.into() })
    }
}

/// Where launched agents start: `"from_base"` or `{"positions": [[x, y], ...]}` (one per agent).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum FleetStart {
    FromBase,
    Positions(Vec<[f64; 2]>),
}

/// `POST /api/missions/{id}/fleet`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FleetRequest {
    pub count: u32,
    pub robot: RobotKind,
    pub controller: ControllerKind,
    pub start: FleetStart,
}

/// The most agents one fleet request launches.
pub const MAX_FLEET: u32 = 64;

impl FleetRequest {
    pub fn validate(&self, domain: &Domain) -> Check {
        if !(1..=MAX_FLEET).contains(&self.count) {
            return Err(FieldError::new(
                "count",
                format!("must be in [1, {MAX_FLEET}], got {}", self.count),
            ));
        }
        if let FleetStart::Positions(ps) = &self.start {
            if ps.len() != self.count as usize {
                return Err(FieldError::new(
                    "start.positions",
                    format!("expected {} positions, got {}", self.count, ps.len()),
                ));
            }
            for (i, p) in ps.iter().enumerate() {
                inside(&format!("start.positions[{i}]"), domain, *p)?;
            }
        }
        Ok(())
    }
}

/// A launched agent process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FleetProcess {
    pub agent: u32,
    pub pid: Option<u32>,
    pub state: ProcessState,
    /// Exit code, once exited (none when killed by a signal).
    pub code: Option<i32>,
}

/// A launched process's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ProcessState {
    Running,
    Exited,
}

/// `GET /api/missions/{id}/fleet`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FleetView {
    pub processes: Vec<FleetProcess>,
}
