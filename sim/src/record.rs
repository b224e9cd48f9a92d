//! Rerun recordings of headless runs: the server's [`Recorder`] (clarity_server::recording, where
//! the recording's layout is documented) as an [`Observer`] of the runner's frames, so a headless
//! run and a served mission record the same entities. Open a file with `rerun FILE.rrd`
//! (`pip install rerun-sdk==0.36.3` ships the viewer; `rerun rrd verify FILE.rrd` checks one
//! without a display).

use crate::runner::{Frame, Observer, ObserverError};
pub use clarity_server::recording::{
    DroneTrace, RecordError, RecordFrame, Recorder, RecorderOptions, SeriesPoint, TIMELINE,
};

impl Observer for Recorder {
    fn observe(&mut self, f: &Frame<'_>) -> Result<(), ObserverError> {
        let drones: Vec<DroneTrace> = f
            .drones
            .iter()
            .map(|d| DroneTrace {
                position: Some(d.position),
                committed: d.committed.clone(),
                nominal: d.nominal.clone(),
            })
            .collect();
        let r = f.record;
        self.record(&RecordFrame {
            time_s: r.t,
            grid: f.grid,
            clarity: f.clarity,
            variance: f.variance,
            mean: &f.mean,
            truth: Some(&f.truth),
            drones: &drones,
            zones: f.zones,
            series: SeriesPoint {
                mean_clarity: r.mean_clarity,
                p5_clarity: r.p5_clarity,
                min_clarity: r.min_clarity,
                rmse: r.rmse,
                rmse_speed: r.rmse_speed,
                min_separation: r.min_separation,
            },
        })
        .map_err(Into::into)
    }
}
