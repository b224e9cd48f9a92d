//! The Rerun recorder: a run's frames become an `.rrd` file holding the documented entities on the
//! `mission_time` timeline.
//!
//! These tests decode the file with the SDK's own decoder. Independently of this crate,
//! `pip install rerun-sdk==0.36.3 && rerun rrd verify FILE.rrd` checks a recording (and `rerun
//! FILE.rrd` shows it); the tests do not require that CLI.

use clarity_server::api::ControllerKind;
use clarity_server::api::NoFlyZone;
use clarity_server::model::grid::{Domain, Grid};
use clarity_server::thesis;
use clarity_sim::record::{Recorder, RecorderOptions, TIMELINE};
use clarity_sim::runner::{DroneFrame, FleetConfig, Frame, Observer, RunOptions, StepRecord, run};
use clarity_sim::scenario::{Scenario, Truth};
use rerun::external::re_log_encoding::DecoderApp;
use rerun::log::{Chunk, LogMsg};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("clarity-record-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// Synthetic but valid maps and drones at step k, owned so a `Frame` can borrow them.
struct World {
    grid: Grid,
    clarity: Vec<f64>,
    variance: Vec<f64>,
    mean: [Vec<f64>; 2],
    truth: [Vec<f64>; 2],
    drones: Vec<DroneFrame>,
    zones: Vec<NoFlyZone>,
    record: StepRecord,
}

impl World {
    fn new(width: f64, height: f64, dx: f64, dy: f64, drones: usize) -> Self {
        let grid = Grid::regular(Domain::from_size(width, height).unwrap(), dx, dy).unwrap();
        let n = grid.len();
        let mut w = World {
            grid,
            clarity: vec![0.0; n],
            variance: vec![0.0; n],
            mean: [vec![0.0; n], vec![0.0; n]],
            truth: [vec![0.0; n], vec![0.0; n]],
            drones: Vec::new(),
            zones: vec![NoFlyZone::Circle {
                center: [0.5 * width, 0.5 * height],
                radius_m: 0.1 * width,
            }],
            record: StepRecord {
                t: 0.0,
                mean_clarity: 0.0,
                p5_clarity: 0.0,
                min_clarity: 0.0,
                fraction_at_target: 0.0,
                rmse_u: 0.0,
                rmse_v: 0.0,
                rmse: 0.0,
                rmse_speed: 0.0,
                commits: 0,
                holds: 0,
                refused: 0,
                min_separation: f64::INFINITY,
                filter_ms: 0.0,
                agents_ms: 0.0,
                world_ms: 0.0,
                step_ms: 0.0,
            },
        };
        w.drones = (0..drones)
            .map(|i| DroneFrame {
                position: [0.0; 2],
                velocity: [0.0; 2],
                battery: 1.0,
                committed: Vec::new(),
                committed_t0: 0.0,
                plan_dt: 5.0,
                switch_at: 0.0,
                nominal: Vec::new(),
                commits: i as u64,
                holds: 0,
            })
            .collect();
        w
    }

    /// Advances the fake mission to step k (ΔT = 5 s): clarity grows, the estimate approaches the
    /// truth, the drones circle.
    fn step(&mut self, k: usize) {
        let t = 5.0 * k as f64;
        let [w, h] = self.grid.domain().size();
        for (c, p) in self.grid.points().iter().enumerate() {
            let (x, y) = (p[0] / w, p[1] / h);
            let u = 5.0 + 3.0 * (6.0 * x + 0.001 * t).sin();
            let v = 2.0 * (4.0 * y).cos();
            let q = (1.0 - (-0.02 * t * (0.5 + x)).exp()).clamp(0.0, 1.0);
            self.truth[0][c] = u;
            self.truth[1][c] = v;
            self.mean[0][c] = q * u;
            self.mean[1][c] = q * v;
            self.clarity[c] = q;
            self.variance[c] = 4.45 * (1.0 - q);
        }
        let n = self.drones.len();
        for (i, d) in self.drones.iter_mut().enumerate() {
            let a = 0.01 * t + std::f64::consts::TAU * i as f64 / n as f64;
            let at = |a: f64| [0.5 * w + 0.3 * w * a.cos(), 0.5 * h + 0.3 * h * a.sin()];
            d.position = at(a);
            d.velocity = [-0.3 * w * 0.01 * a.sin(), 0.3 * h * 0.01 * a.cos()];
            d.committed = (0..7).map(|j| at(a + 0.05 * j as f64)).collect();
            d.committed_t0 = t;
            d.switch_at = t + 25.0;
            d.nominal = (0..7).map(|j| at(a + 0.06 * j as f64)).collect();
        }
        let mean = self.clarity.iter().sum::<f64>() / self.clarity.len() as f64;
        self.record.t = t;
        self.record.mean_clarity = mean;
        self.record.p5_clarity = 0.9 * mean;
        self.record.min_clarity = 0.8 * mean;
        self.record.rmse = 3.0 * (1.0 - mean);
        self.record.rmse_speed = 2.0 * (1.0 - mean);
        self.record.min_separation = if n > 1 { 0.3 * w } else { f64::INFINITY };
    }

    fn frame(&self, step: usize, steps: usize) -> Frame<'_> {
        Frame {
            step,
            steps,
            record: &self.record,
            grid: &self.grid,
            clarity: &self.clarity,
            variance: &self.variance,
            mean: [&self.mean[0], &self.mean[1]],
            truth: [&self.truth[0], &self.truth[1]],
            drones: &self.drones,
            zones: &self.zones,
            elapsed: Duration::ZERO,
        }
    }
}

/// Entity path → number of rows logged, and the timelines seen, of the recording store of `path`.
fn decode(path: &Path) -> (BTreeMap<String, usize>, BTreeSet<String>) {
    let reader = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let mut rows = BTreeMap::new();
    let mut timelines = BTreeSet::new();
    for msg in DecoderApp::decode_lazy(reader) {
        let msg = msg.expect("decodable message");
        if let LogMsg::ArrowMsg(store, arrow) = &msg {
            if store.kind() != rerun::StoreKind::Recording {
                continue;
            }
            let chunk = Chunk::from_arrow_msg(arrow).expect("a valid chunk");
            *rows.entry(chunk.entity_path().to_string()).or_insert(0) += chunk.num_rows();
            timelines.extend(chunk.timelines().keys().map(|t| t.to_string()));
        }
    }
    (rows, timelines)
}

#[test]
fn recording_of_a_run_holds_the_documented_entities_on_mission_time() {
    let path = scratch("synthetic.rrd");
    let mut world = World::new(3000.0, 2000.0, 300.0, 250.0, 2);
    assert_eq!(world.grid.regular_shape().unwrap().nx, 10);
    assert_eq!(world.grid.regular_shape().unwrap().ny, 8);
    let mut recorder = Recorder::create(&path, "clarity_sim_test").unwrap();
    let steps = 12;
    for k in 0..=steps {
        world.step(k);
        let observer: &mut dyn Observer = &mut recorder;
        observer.observe(&world.frame(k, steps)).unwrap();
    }
    assert_eq!(recorder.frames(), steps + 1);
    recorder.finish().unwrap();

    let bytes = std::fs::read(&path).unwrap();
    assert!(bytes.len() > 10_000, "only {} bytes", bytes.len());
    assert_eq!(&bytes[..4], b"RRF2", "not an RRD file");

    let (rows, timelines) = decode(&path);
    assert!(timelines.contains(TIMELINE), "{timelines:?}");
    let frames = steps + 1;
    for map in [
        "/maps/clarity",
        "/maps/speed_estimate",
        "/maps/speed_error",
        "/maps/sigma",
    ] {
        // Every frame's image, plus the static placement transform.
        assert_eq!(rows.get(map), Some(&(frames + 1)), "{map}: {rows:?}");
    }
    for entity in ["/world/drones", "/series/mean_clarity", "/series/rmse"] {
        assert_eq!(rows.get(entity), Some(&frames), "{entity}: {rows:?}");
    }
    for i in 0..2 {
        for kind in ["trails", "committed", "nominal"] {
            let entity = format!("/world/{kind}/{i}");
            assert_eq!(rows.get(&entity), Some(&frames), "{entity}: {rows:?}");
        }
    }
    for entity in ["/world/domain", "/world/zones", "/maps/legend"] {
        assert_eq!(rows.get(entity), Some(&1), "{entity}: {rows:?}");
    }
    assert!(rows.contains_key("/series/min_separation"));
}

#[test]
fn non_finite_scalars_are_not_logged_and_map_stride_thins_images() {
    let path = scratch("stride.rrd");
    let mut world = World::new(3000.0, 2000.0, 300.0, 250.0, 1);
    let options = RecorderOptions {
        every: 4,
        ..RecorderOptions::default()
    };
    let mut recorder = Recorder::with_options(&path, "clarity_sim_test", options).unwrap();
    for k in 0..=8 {
        world.step(k);
        world.record.p5_clarity = f64::NAN;
        recorder.observe(&world.frame(k, 8)).unwrap();
    }
    recorder.finish().unwrap();
    let (rows, _) = decode(&path);
    // One drone: the separation is ∞ every frame, and p5 was NaN.
    assert!(!rows.contains_key("/series/min_separation"), "{rows:?}");
    assert!(!rows.contains_key("/series/p5_clarity"), "{rows:?}");
    // Frames 0, 4 and 8, plus the static transform.
    assert_eq!(rows.get("/maps/clarity"), Some(&4), "{rows:?}");
    assert_eq!(rows.get("/world/drones"), Some(&9));
}

#[test]
fn an_irregular_grid_is_refused() {
    let path = scratch("irregular.rrd");
    let mut world = World::new(3000.0, 2000.0, 300.0, 250.0, 1);
    world.step(0);
    world.grid = Grid::from_points(
        Domain::from_size(3000.0, 2000.0).unwrap(),
        world.grid.points().to_vec(),
    )
    .unwrap();
    let mut recorder = Recorder::create(&path, "clarity_sim_test").unwrap();
    assert!(recorder.observe(&world.frame(0, 1)).is_err());
}

/// The recorder's cost per frame on the thesis grid (40 × 40) with four drones; prints it.
#[test]
fn recording_costs_a_few_milliseconds_per_frame_on_a_40_by_40_grid() {
    let path = scratch("timing.rrd");
    let [dx, dy] = thesis::CELL_M;
    let mut world = World::new(thesis::WIDTH_M, thesis::HEIGHT_M, dx, dy, 4);
    assert_eq!(world.grid.len(), 1600);
    let mut recorder = Recorder::create(&path, "clarity_sim_test").unwrap();
    let frames = 240;
    let mut spent = Duration::ZERO;
    for k in 0..frames {
        world.step(k);
        let frame = world.frame(k, frames);
        let start = Instant::now();
        recorder.observe(&frame).unwrap();
        spent += start.elapsed();
    }
    let start = Instant::now();
    recorder.finish().unwrap();
    let flush = start.elapsed();
    let per_frame_ms = spent.as_secs_f64() * 1e3 / frames as f64;
    let size = std::fs::metadata(&path).unwrap().len();
    println!(
        "recorder: {per_frame_ms:.3} ms/frame over {frames} frames, final flush {:.1} ms, {:.1} kB/frame",
        flush.as_secs_f64() * 1e3,
        size as f64 / 1e3 / frames as f64
    );
    // Generous against loaded CI machines; typically well under a millisecond.
    assert!(per_frame_ms < 20.0, "{per_frame_ms} ms per frame");
}

/// A short real mission through the runner: the recorder is an ordinary observer of it.
#[test]
fn a_real_mission_records_every_step() {
    let mut scenario = Scenario::thesis();
    scenario.domain = Domain::from_size(4_000.0, 2_500.0).unwrap();
    scenario.cell = [400.0, 250.0];
    scenario.truth = Truth::Synthetic {
        spacing: 400.0,
        dt: 60.0,
    };
    scenario.zones = vec![NoFlyZone::Circle {
        center: [3_000.0, 1_500.0],
        radius_m: 300.0,
    }];
    let options = RunOptions {
        agents: 2,
        controller: ControllerKind::Direct,
        duration: 60.0,
        seed: 3,
        fleet: FleetConfig::default(),
    };
    let path = scratch("mission.rrd");
    let mut recorder = Recorder::create(&path, "clarity_sim_test").unwrap();
    let report = run(&scenario, &options, &mut recorder).unwrap();
    assert_eq!(recorder.frames(), report.series.len());
    recorder.finish().unwrap();
    let (rows, timelines) = decode(&path);
    assert!(timelines.contains(TIMELINE));
    assert_eq!(rows.get("/world/drones"), Some(&report.series.len()));
    assert_eq!(rows.get("/maps/clarity"), Some(&(report.series.len() + 1)));
    assert_eq!(rows.get("/series/mean_clarity"), Some(&report.series.len()));
}
