//! The controller comparison: the same scenario and seed flown by every controller and fleet size, and
//! the Markdown table of the figures the thesis reports (Ch. 5.2.5).

use crate::runner::RunReport;
use std::fmt::Write;

/// One Markdown table, a row per run: time-averaged mean clarity, mean clarity at 30/60/120 min,
/// time-averaged and final RMSE of the wind vector, commits / holds, closest approach and wall time.
pub fn markdown_table(reports: &[&RunReport]) -> String {
    let mut s = String::from(
        "| controller | drones | time-avg clarity | clarity 30 min | 60 min | 120 min | time-avg RMSE (m/s) | final RMSE (m/s) | commits / holds | closest (m) | wall (s) |\n\
         |---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let f3 = |x: f64| {
        if x.is_finite() {
            format!("{x:.3}")
        } else {
            "—".into()
        }
    };
    for r in reports {
        let m = &r.summary;
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} / {} | {} | {:.1} |",
            r.options.controller.name(),
            r.options.agents,
            f3(m.time_avg_mean_clarity),
            f3(m.mean_clarity_30min),
            f3(m.mean_clarity_60min),
            f3(m.mean_clarity_120min),
            f3(m.time_avg_rmse),
            f3(m.final_rmse),
            m.commits,
            m.holds,
            if m.min_separation.is_finite() {
                format!("{:.0}", m.min_separation)
            } else {
                "—".into()
            },
            m.wall_s,
        );
    }
    s
}
