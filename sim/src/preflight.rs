//! Human summaries of the pre-flight answers that `clarity-sim perceivability`, `dwell` and
//! `feasibility` print (the API's own answers, from `clarity_server::preflight::requests` and
//! `clarity_server::preflight::feasibility`; `--json` prints those unchanged).

use std::fmt::Write as _;

use clarity_server::api::FeasibilityReport;
use clarity_server::preflight::requests::{
    DwellRequest, DwellView, PerceivabilityRequest, PerceivabilityView, RegionWire, RobotWire,
};

fn robot_text(r: &RobotWire) -> String {
    match r {
        RobotWire::SingleIntegrator { u_max_m_s } => {
            format!("single integrator, |u_i| ≤ {u_max_m_s} m/s")
        }
        RobotWire::DubinsBoat {
            speed_m_s,
            omega_max_rad_s,
        } => format!("Dubins boat, v = {speed_m_s} m/s, |ω| ≤ {omega_max_rad_s} rad/s"),
    }
}

fn percent(part: usize, whole: usize) -> f64 {
    100.0 * part as f64 / whole.max(1) as f64
}

/// What a perceivability answer says: the grid and the solve, the size of the (q*, T) domain,
/// and the outcome from the start state.
pub fn perceivability_summary(req: &PerceivabilityRequest, v: &PerceivabilityView) -> String {
    let mut s = String::new();
    let region = match &req.region {
        RegionWire::Rectangle { min_m, max_m } => format!(
            "the rectangle [{}, {}] × [{}, {}] m",
            min_m[0], max_m[0], min_m[1], max_m[1]
        ),
        RegionWire::Polygon { vertices_m } => format!("a polygon of {} vertices", vertices_m.len()),
    };
    let _ = writeln!(
        s,
        "perceivability (thesis 5.1.2): {}; measurable in {region}; R = {}, Q = {}; q* = {}, T = {} s",
        robot_text(&req.robot),
        req.measurement_noise,
        req.process_noise,
        req.target_clarity,
        req.horizon_s
    );
    let headings = if v.heading_rad.is_empty() {
        String::new()
    } else {
        format!(" × {} headings", v.heading_rad.len())
    };
    let _ = writeln!(
        s,
        "grid {} × {}{headings} × {} clarity nodes; {} steps of {:.4} s; solved in {:.2} s",
        v.x_m.len(),
        v.y_m.len(),
        v.clarity.len(),
        v.steps,
        v.time_step_s,
        v.solve_s
    );
    let nodes = v.required_clarity.len();
    let never = v.required_clarity.iter().filter(|q| q.is_none()).count();
    let mut needed: Vec<f64> = v
        .required_clarity
        .iter()
        .flatten()
        .copied()
        .filter(|q| *q > 0.0)
        .collect();
    needed.sort_by(f64::total_cmp);
    let from_zero = nodes - never - needed.len();
    let _ = write!(
        s,
        "(q*, T) domain: from clarity 0, q* is reachable at {from_zero} of {nodes} state nodes ({:.0}%)",
        percent(from_zero, nodes)
    );
    if let (Some(mid), Some(most)) = (needed.get(needed.len() / 2), needed.last()) {
        let _ = write!(
            s,
            "; at {} more from a start clarity of at most {most:.3} (median {mid:.3})",
            needed.len()
        );
    }
    let _ = writeln!(s, "; from none at {never}");
    if let (Some(start), Some(st)) = (&req.start, &v.start) {
        let heading = start
            .heading_rad
            .map_or(String::new(), |h| format!(", heading {h} rad"));
        let _ = writeln!(
            s,
            "from ({}, {}) m{heading}, q₀ = {}: V = {:.3} {} q* = {}: {}; the optimal closed loop \
             reaches q(T) = {:.3} ({})",
            start.position_m[0],
            start.position_m[1],
            start.clarity,
            st.value,
            if st.perceivable { "≥" } else { "<" },
            req.target_clarity,
            if st.perceivable {
                "perceivable"
            } else {
                "not perceivable"
            },
            st.final_clarity,
            if st.reaches_target {
                "reaches the target"
            } else {
                "short of the target"
            }
        );
    }
    s
}

/// What a dwell answer says: the optimum, the hold limit and the front's extent.
pub fn dwell_summary(req: &DwellRequest, v: &DwellView) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "dwell time (thesis 5.1.3.1): C = {}, R = {}, Q = {}; E(T) = {:.1} kJ + {:.3} kW · T; q₀ = {}",
        req.sensing_gain,
        req.measurement_noise,
        req.process_noise,
        req.fixed_energy_j / 1e3,
        req.hover_power_w / 1e3,
        req.start_clarity
    );
    let _ = writeln!(
        s,
        "optimal dwell T* = {:.2} s: clarity {:.4} for {:.2} kJ ({:.4e} clarity per J)",
        v.optimal_dwell_s,
        v.clarity_at_optimum,
        v.energy_at_optimum_j / 1e3,
        v.gain_per_joule
    );
    let _ = writeln!(
        s,
        "hold limit q∞ = {:.4}; 99% of the gain after {:.1} s",
        v.hold_limit, v.saturation_time_s
    );
    if let (Some(first), Some(last)) = (v.front.first(), v.front.last()) {
        let _ = writeln!(
            s,
            "Pareto front: {} points, T = {:.1} to {:.1} s, clarity {:.4} to {:.4}, energy {:.2} to {:.2} kJ",
            v.front.len(),
            first.dwell_s,
            last.dwell_s,
            first.clarity,
            last.clarity,
            first.energy_j / 1e3,
            last.energy_j / 1e3
        );
    }
    s
}

/// What a feasibility report says: each target against q∞, the fleet table and the warnings.
pub fn feasibility_summary(name: &str, f: &FeasibilityReport) -> String {
    let mut s = String::new();
    let _ = write!(
        s,
        "feasibility of \"{name}\" (server/docs/math.md §4): prior clarity {:.3}; a dwelling drone senses S₀ = {:.4} /s",
        f.prior_clarity, f.dwell_sensing_per_s
    );
    match f.hold_limit {
        Some(q) => {
            let _ = writeln!(s, " and holds at most q∞ = {q:.4}");
        }
        None => {
            let _ = writeln!(s);
        }
    }
    if !f.targets.is_empty() {
        let _ = writeln!(s, "targets:");
    }
    for t in &f.targets {
        let verdict = match (t.dwell_time_from_prior_s, t.drones_at_point_needed) {
            (Some(d), _) => format!("reachable by one drone, {d:.1} s of dwelling from the prior"),
            (None, Some(k)) => format!("UNREACHABLE by one drone; {k} sensing the point at once"),
            (None, None) => "UNREACHABLE".to_string(),
        };
        let _ = writeln!(
            s,
            "  {} = {:.3} on {} cells: {verdict}",
            t.field, t.target, t.cells
        );
    }
    if !f.fleet.is_empty() {
        let _ = writeln!(
            s,
            "fleet bound on the mean clarity over {} cells (Γ = {:.3} /s per drone), mean target {:.3}:",
            f.grid_points, f.per_agent_sensing_per_s, f.mean_target
        );
        let _ = writeln!(
            s,
            "| drones | mean clarity ≤ | cells at target ≤ | mean target holdable |"
        );
        let _ = writeln!(s, "|---|---|---|---|");
        for r in &f.fleet {
            let _ = writeln!(
                s,
                "| {} | {:.3} | {:.0}% | {} |",
                r.agents,
                r.mean_clarity_bound,
                100.0 * r.fraction_at_target_bound,
                if r.mean_target_holdable { "yes" } else { "no" }
            );
        }
        match f.min_agents {
            Some(0) => {
                let _ = writeln!(s, "the prior already meets the mean target");
            }
            Some(n) => {
                let _ = writeln!(
                    s,
                    "fewer than {n} drones can never hold the mean target (a necessary count, not a sufficient one)"
                );
            }
            None => {
                let _ = writeln!(s, "no fleet can hold the mean target");
            }
        }
    }
    if f.warnings.is_empty() {
        let _ = writeln!(s, "no warnings");
    } else {
        let _ = writeln!(s, "warnings:");
        for w in &f.warnings {
            let _ = writeln!(s, "  {}: {}", w.field, w.message);
        }
    }
    s
}
