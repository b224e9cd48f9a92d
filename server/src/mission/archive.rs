//! The maps of every past step of a mission, for replay (`?step=k` on the map routes).
//!
//! The kept snapshots hold the last [`super::lockstep::KEPT_STEPS`] steps exactly; the archive holds
//! every step as f32, which is what a dashboard draws, with where each agent was, the plans it
//! had committed to (the replay's drones and the mission's Rerun recording), and its battery, state
//! and counters (the fleet's series, `GET .../agents/series`). The variance is not stored: it is
//! 1/clarity − 1. When an archive outgrows its byte budget it drops every other step (oldest
//! first stays), so a long mission keeps an evenly thinned history instead of failing; a query for a
//! dropped step answers the nearest earlier one, and says which.

use crate::api::AgentStatus;

/// One archived step.
#[derive(Debug, Clone, PartialEq)]
pub struct ArchivedStep {
    pub step: u64,
    pub time_s: f64,
    pub clarity: Box<[f32]>,
    /// One map per component.
    pub mean: Vec<Box<[f32]>>,
    /// The truth, once posted (simulated missions).
    pub truth: Option<Vec<Box<[f32]>>>,
    /// Every agent, by id.
    pub agents: Vec<ArchivedAgent>,
}

/// An agent's counters at an archived step, as [`super::lockstep::AgentRecord`] had them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AgentCounts {
    pub commits: u64,
    pub holds: u64,
    pub readings: u64,
    pub readings_refused: u64,
    pub readings_late: u64,
}

/// An agent at an archived step.
#[derive(Debug, Clone, PartialEq)]
pub struct ArchivedAgent {
    /// Its last reported reading position (m), the drone's place at the step's time.
    pub position: Option<[f32; 2]>,
    /// Reference positions of its committed plan, every [`PLAN_STRIDE`]-th.
    pub committed: Box<[[f32; 2]]>,
    /// The nominal plan of its last heartbeat.
    pub nominal: Box<[[f32; 2]]>,
    /// The state of charge of its latest telemetry at the step, if it had sent any.
    pub battery: Option<f32>,
    pub status: AgentStatus,
    pub counts: AgentCounts,
}

/// Every how many of a plan's reference positions are archived: enough to draw it.
pub const PLAN_STRIDE: usize = 2;

impl ArchivedAgent {
    /// An agent's archived form; plans keep every [`PLAN_STRIDE`]-th point and their last.
    pub fn new(
        position: Option<[f64; 2]>,
        committed: &[[f64; 2]],
        nominal: &[[f64; 2]],
        battery: Option<f64>,
        status: AgentStatus,
        counts: AgentCounts,
    ) -> Self {
        let thin = |p: &[[f64; 2]]| -> Box<[[f32; 2]]> {
            let last = p.len().saturating_sub(1);
            p.iter()
                .enumerate()
                .filter(|(i, _)| i % PLAN_STRIDE == 0 || *i == last)
                .map(|(_, q)| [q[0] as f32, q[1] as f32])
                .collect()
        };
        Self {
            position: position.map(|p| [p[0] as f32, p[1] as f32]),
            committed: thin(committed),
            nominal: thin(nominal),
            battery: battery.map(|b| b as f32),
            status,
            counts,
        }
    }

    /// The agent in f64, as the trajectories route and the recording give it.
    #[cfg(feature = "recording")]
    pub fn trace(&self) -> crate::recording::DroneTrace {
        let widen = |v: &[[f32; 2]]| v.iter().map(|p| [p[0] as f64, p[1] as f64]).collect();
        crate::recording::DroneTrace {
            position: self.position.map(|p| [p[0] as f64, p[1] as f64]),
            committed: widen(&self.committed),
            nominal: widen(&self.nominal),
        }
    }

    /// What it holds: the position and the plans' points (f32 pairs), the battery, the state and
    /// the counters.
    fn bytes(&self) -> usize {
        use std::mem::size_of;
        8 * (1 + self.committed.len() + self.nominal.len())
            + size_of::<Option<f32>>()
            + size_of::<AgentStatus>()
            + size_of::<AgentCounts>()
    }
}

impl ArchivedStep {
    fn bytes(&self) -> usize {
        let maps = 1 + self.mean.len() + self.truth.as_ref().map_or(0, Vec::len);
        maps * self.clarity.len() * 4 + self.agents.iter().map(ArchivedAgent::bytes).sum::<usize>()
    }

    /// The variance map, 1/q − 1.
    pub fn variance(&self) -> Vec<f64> {
        self.clarity.iter().map(|q| 1.0 / *q as f64 - 1.0).collect()
    }
}

/// Default byte budget of one mission's archive: a 2 h, 1600-cell, 2-component simulated mission
/// takes 46 MB.
pub const ARCHIVE_BUDGET: usize = 256 << 20;

fn to_f32(v: &[f64]) -> Box<[f32]> {
    v.iter().map(|x| *x as f32).collect()
}

/// Archived f32 values back as f64.
pub fn widen(v: &[f32]) -> Vec<f64> {
    v.iter().map(|x| *x as f64).collect()
}

/// Every step's maps, in step order.
#[derive(Debug, Clone, Default)]
pub struct Archive {
    steps: Vec<ArchivedStep>,
    bytes: usize,
    budget: usize,
}

impl Archive {
    pub fn new(budget: usize) -> Self {
        Self {
            steps: Vec::new(),
            bytes: 0,
            budget,
        }
    }

    /// Archives a published step (steps arrive in order).
    pub fn push(
        &mut self,
        step: u64,
        time_s: f64,
        clarity: &[f64],
        mean: &[Vec<f64>],
        agents: Vec<ArchivedAgent>,
    ) {
        let entry = ArchivedStep {
            step,
            time_s,
            clarity: to_f32(clarity),
            mean: mean.iter().map(|m| to_f32(m)).collect(),
            truth: None,
            agents,
        };
        self.bytes += entry.bytes();
        self.steps.push(entry);
        self.thin();
    }

    /// Adds the truth of an archived step (ignored if the step was thinned away).
    pub fn put_truth(&mut self, step: u64, components: &[Vec<f64>]) {
        if let Ok(i) = self.steps.binary_search_by_key(&step, |s| s.step) {
            let s = &mut self.steps[i];
            self.bytes -= s.bytes();
            s.truth = Some(components.iter().map(|c| to_f32(c)).collect());
            self.bytes += s.bytes();
            self.thin();
        }
    }

    /// The archived step k, or the nearest earlier one kept.
    pub fn at(&self, k: u64) -> Option<&ArchivedStep> {
        match self.steps.binary_search_by_key(&k, |s| s.step) {
            Ok(i) => Some(&self.steps[i]),
            Err(0) => None,
            Err(i) => Some(&self.steps[i - 1]),
        }
    }

    pub fn len(&self) -> usize {
        self.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    pub fn bytes(&self) -> usize {
        self.bytes
    }

    /// Every archived step, in order.
    pub fn steps(&self) -> &[ArchivedStep] {
        &self.steps
    }

    /// Drops every other step but the newest until the archive fits its budget.
    fn thin(&mut self) {
        while self.bytes > self.budget && self.steps.len() > 2 {
            let last = self.steps.len() - 1;
            let mut i = 0;
            self.steps.retain(|_| {
                let keep = i % 2 == 0 || i == last;
                i += 1;
                keep
            });
            self.bytes = self.steps.iter().map(ArchivedStep::bytes).sum();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn answers_the_nearest_earlier_step_and_thins_within_budget() {
        let cells = 10;
        let one = (1 + 2) * cells * 4;
        let mut a = Archive::new(20 * one);
        for k in 0..100u64 {
            a.push(
                k,
                k as f64 * 5.0,
                &vec![0.5; cells],
                &[vec![k as f64; cells], vec![0.0; cells]],
                Vec::new(),
            );
            assert!(a.bytes() <= 20 * one, "step {k}: {} bytes", a.bytes());
        }
        // The newest step is always kept, and every answer is at or before the asked step.
        assert_eq!(a.at(99).map(|s| s.step), Some(99));
        for k in 0..100 {
            let s = a.at(k).expect("step 0 is kept");
            assert!(s.step <= k);
            assert_eq!(s.mean[0][0], s.step as f32);
        }
        assert!(a.len() >= 10, "thinned to {}", a.len());
        a.put_truth(99, &[vec![1.0; cells], vec![2.0; cells]]);
        assert!(a.at(99).and_then(|s| s.truth.as_ref()).is_some());
        assert!((a.at(5).map_or(0.0, |s| s.variance()[0]) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn an_agents_battery_state_and_counters_count_in_the_budget() {
        let agent = |commits| {
            ArchivedAgent::new(
                Some([1.0, 2.0]),
                &[[0.0, 0.0]; 3],
                &[],
                Some(0.5),
                AgentStatus::Active,
                AgentCounts {
                    commits,
                    ..AgentCounts::default()
                },
            )
        };
        let mut a = Archive::new(ARCHIVE_BUDGET);
        a.push(0, 0.0, &[0.5], &[vec![0.0]], Vec::new());
        let bare = a.bytes();
        a.push(1, 5.0, &[0.5], &[vec![0.0]], vec![agent(1), agent(2)]);
        // Two agents: their position and plan points (8 bytes each), battery, state and 5 counters.
        let each = 8 * (1 + 2) + 8 + 1 + 5 * 8;
        assert_eq!(a.bytes(), 2 * bare + 2 * each);
        let s = a.at(1).expect("kept");
        assert_eq!(s.agents[1].counts.commits, 2);
        assert_eq!(s.agents[0].battery, Some(0.5));
    }
}
