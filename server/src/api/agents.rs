//! Agents: registration, credentials, status, telemetry and the views of an agent.

use crate::mission::plan::Plan;
use serde::Deserialize;
use serde::Serialize;
use utoipa::ToSchema;

use super::{Check, FieldError, finite, text, unit};

/// An agent's state in its mission.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum AgentStatus {
    Active,
    /// Missed a lockstep deadline (or went silent): no longer waited for; its plan stays reserved.
    Lost,
    Finished,
}

/// `POST /api/missions/{id}/agents`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RegisterAgent {
    #[serde(default)]
    pub name: Option<String>,
}

/// A registered agent's identity: its index (registration order) and its token, scoped to this
/// mission and this agent. The token is shown only here.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AgentCredentials {
    pub agent: u32,
    pub token: String,
    /// The first step the agent takes part in (it proposes for it).
    pub first_step: u64,
}

/// `POST .../agents/{agent}/rejoin`: the step from which the agent is waited for again.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Rejoined {
    pub agent: u32,
    pub first_step: u64,
}

/// What an agent reports about itself (`POST .../heartbeat`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Telemetry {
    pub time_s: f64,
    pub position: [f64; 2],
    pub velocity: [f64; 2],
    /// State of charge in [0, 1].
    pub battery: f64,
    /// The last nominal plan's positions.
    #[serde(default)]
    pub nominal: Vec<[f64; 2]>,
    pub controller: String,
    pub commits: u64,
    pub holds: u64,
    /// Mission time T_S at which the committed trajectory switches from the nominal to the backup.
    #[serde(default)]
    pub switch_time_s: Option<f64>,
}

/// The most nominal positions a heartbeat may carry.
pub const MAX_NOMINAL: usize = 10_000;

impl Telemetry {
    pub fn validate(&self) -> Check {
        finite("time_s", self.time_s)?;
        finite("position[0]", self.position[0])?;
        finite("position[1]", self.position[1])?;
        finite("velocity[0]", self.velocity[0])?;
        finite("velocity[1]", self.velocity[1])?;
        unit("battery", self.battery)?;
        if self.nominal.len() > MAX_NOMINAL {
            return Err(FieldError::new(
                "nominal",
                format!("at most {MAX_NOMINAL} positions"),
            ));
        }
        for (i, p) in self.nominal.iter().enumerate() {
            finite(&format!("nominal[{i}][0]"), p[0])?;
            finite(&format!("nominal[{i}][1]"), p[1])?;
        }
        if let Some(t) = self.switch_time_s {
            finite("switch_time_s", t)?;
        }
        text("controller", &self.controller, 64, true)
    }
}

/// One agent in a [`MissionView`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AgentSummary {
    pub agent: u32,
    pub name: Option<String>,
    pub status: AgentStatus,
    /// The first step the agent takes part in (after registering or rejoining).
    pub first_step: u64,
}

/// One agent in `GET .../agents`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AgentView {
    pub agent: u32,
    pub name: Option<String>,
    pub status: AgentStatus,
    pub first_step: u64,
    pub telemetry: Option<Telemetry>,
    /// The agent's committed plan as the arbiter holds it.
    pub plan: Option<Plan>,
    /// The positions of its last (at most 200) accepted readings, oldest first.
    pub trail: Vec<[f64; 2]>,
    pub readings: u64,
    pub commits: u64,
    pub refusals: u64,
    pub holds: u64,
    /// Readings of this agent the server refused (every reading of a refused batch: invalid, too
    /// late, past a limit), over the mission (journaled with the next step close, so a restart
    /// keeps them).
    #[serde(default)]
    pub readings_refused: u64,
    /// Of those, the ones that arrived after their step had closed (too late).
    #[serde(default)]
    pub readings_late: u64,
}
