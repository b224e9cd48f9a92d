//! The lockstep protocol through the real server with scripted agent clients (threads): the
//! clarity map after N steps equals, bit for bit, an in-process estimator fed the same readings
//! with the headless runner's semantics; arbitration never accepts two crossing plans; duplicate
//! and out-of-order batches change nothing; a silent agent is marked lost after the deadline while
//! the others go on, and rejoins.

mod http_support;

use std::time::{Duration, Instant};

use clarity_server::api::StepState;
use clarity_server::mission::step::{Reading, assimilate_batch};
use clarity_server::model::estimator::{Assimilation, Estimator, EstimatorConfig, FieldModel};
use clarity_server::model::filter::Filter;
use clarity_server::model::grid::{Domain, Grid};
use clarity_server::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};
use clarity_server::model::tiles::TileLayout;
use http_support::{AgentClient, Server, floats, line_plan, spec};
use serde_json::{Value, json};

const DT: f64 = 5.0;

/// The estimator of `http_support::spec`, in process.
fn reference_estimator() -> Filter {
    let model = FieldModel::new(
        TemporalKernel::new(Matern::Half, 2.0, 600.0).unwrap(),
        SpatialKernel::new(SpatialShape::Matern12, 300.0).unwrap(),
        0.5,
        2,
    )
    .unwrap();
    let grid = Grid::regular(Domain::new(0.0, 0.0, 1000.0, 800.0).unwrap(), 100.0, 100.0).unwrap();
    Estimator::new(grid, model, EstimatorConfig::default(), 0.0)
        .unwrap()
        .into()
}

/// Agent `i`'s reading at step `k` (time t_k), deterministic and inside the domain.
fn reading(i: u32, k: u64) -> (u64, f64, [f64; 2], [f64; 2]) {
    let x = 80.0 + ((k as f64 * 137.0 + i as f64 * 311.0) % 840.0);
    let y = 60.0 + ((k as f64 * 71.0 + i as f64 * 199.0) % 680.0);
    let u = (k as f64 * 0.37 + i as f64).sin() * 1.5;
    let v = (k as f64 * 0.21 - i as f64).cos();
    (k, k as f64 * DT, [x, y], [u, v])
}

fn as_reading(i: u32, r: (u64, f64, [f64; 2], [f64; 2])) -> Reading {
    Reading {
        agent: i,
        sequence: r.0,
        time: r.1,
        position: r.2,
        values: r.3.to_vec(),
    }
}

/// One scripted agent for `steps` steps: waits for step k, proposes (a hover plan at its own
/// spot, or holds on odd steps), then reports step k+1 with one reading at t_{k+1}.
fn fly(agent: AgentClient, steps: u64) -> Vec<Value> {
    let mut states = Vec::new();
    for k in 0..steps {
        let state = agent.step(k);
        assert_eq!(state["step"], k);
        states.push(state);
        let spot = [100.0 + 400.0 * agent.agent as f64, 400.0];
        let plan = if k % 2 == 0 {
            line_plan(k as f64 * DT, spot, spot, 5, 1.0)
        } else {
            Value::Null
        };
        let outcome = agent.propose(k, plan.clone()).ok();
        assert_eq!(outcome["accepted"], k % 2 == 0, "{outcome}");
        let ack = agent
            .measure(Some(k + 1), &[reading(agent.agent, k + 1)])
            .ok();
        assert_eq!(ack["accepted"], 1);
    }
    states.push(agent.step(steps));
    states
}

#[test]
fn the_clarity_map_after_lockstep_steps_equals_the_in_process_runner_bit_for_bit() {
    lockstep_maps_equal(spec(20.0), reference_estimator());
}

#[test]
fn a_tiled_mission_serves_the_maps_of_its_tiled_filter_bit_for_bit() {
    // 10 × 8 nodes in tiles of 4 × 3 with a 150 m halo: 3 × 3 tiles, the last ones narrower.
    let mut tiled = spec(20.0);
    tiled["tiles"] = json!({"nodes_x": 4, "nodes_y": 3, "halo_m": 150.0});
    let dense = reference_estimator();
    let layout = TileLayout::new([4, 3], 150.0).unwrap();
    let reference = Filter::new(
        dense.grid().clone(),
        *dense.model(),
        EstimatorConfig::default(),
        0.0,
        Some(layout),
    )
    .unwrap();
    assert!(matches!(reference, Filter::Tiled(ref t) if t.tile_count() == 9));
    lockstep_maps_equal(tiled, reference);
}

/// Three scripted agents fly six lockstep steps of a mission of `spec`; every step's clarity, and
/// the served maps after them, equal those of `est` fed the same readings as the headless runner.
fn lockstep_maps_equal(spec: Value, mut est: Filter) {
    let server = Server::start(&[]);
    let id = server.mission(&spec);
    let agents: Vec<AgentClient> = (0..3).map(|_| server.agent(id)).collect();
    let steps = 6;
    let handles: Vec<_> = agents
        .iter()
        .cloned()
        .map(|a| std::thread::spawn(move || fly(a, steps)))
        .collect();
    let states: Vec<Vec<Value>> = handles.into_iter().map(|h| h.join().unwrap()).collect();

    // The runner's loop: predict to t_{k+1}, then the step's readings in one canonical batch.
    for k in 0..steps {
        let t = (k + 1) as f64 * DT;
        let mut batch: Vec<Reading> = (0..3u32)
            .map(|i| as_reading(i, reading(i, k + 1)))
            .collect();
        batch.reverse();
        est.predict_to(t).unwrap();
        assimilate_batch(&mut est, &mut batch).unwrap();
        // Every agent saw the same step state, with the step's visits in canonical order.
        let s = &states[0][(k + 1) as usize];
        for other in &states[1..] {
            assert_eq!(&other[(k + 1) as usize], s);
        }
        let visits: Vec<[f64; 2]> = serde_json::from_value(s["visits"].clone()).unwrap();
        assert_eq!(visits, batch.iter().map(|r| r.position).collect::<Vec<_>>());
        assert_eq!(
            floats(&s["clarity"]),
            est.clarity_map().unwrap(),
            "step {}",
            k + 1
        );
    }
    let map = server.get(&format!("/api/missions/{id}/maps/clarity")).ok();
    assert_eq!(map["step"], steps);
    let served = floats(&map["values"]);
    let expected = est.clarity_map().unwrap();
    assert!(
        served
            .iter()
            .zip(&expected)
            .all(|(a, b)| a.to_bits() == b.to_bits()),
        "clarity differs"
    );
    for c in 0..2 {
        let mean = server
            .get(&format!("/api/missions/{id}/maps/mean?component={c}"))
            .ok();
        assert_eq!(floats(&mean["values"]), est.mean_map(c).unwrap());
    }
    // The plans after the arbitration of step k-1 are in step k's state.
    let last = &states[0][steps as usize];
    assert_eq!(last["plans"].as_array().unwrap().len(), 3);
    assert!(
        last["plans"]
            .as_array()
            .unwrap()
            .iter()
            .all(|p| p.is_object())
    );
    assert_eq!(last["statuses"], json!(["active", "active", "active"]));

    // The f64 form of a step (what `clarity-agent` reads) is its JSON form, bit for bit.
    let answer = server.get_raw(&format!("/api/missions/{id}/steps/{steps}?format=f64"));
    assert_eq!(answer.status(), 200);
    assert_eq!(answer.headers()["content-type"], "application/octet-stream");
    let binary = StepState::from_f64_body(&answer.bytes().unwrap()).unwrap();
    let text: StepState = serde_json::from_value(last.clone()).unwrap();
    let bits = |s: &StepState| -> Vec<u64> {
        std::iter::once(&s.clarity)
            .chain(&s.mean)
            .flatten()
            .map(|v| v.to_bits())
            .collect()
    };
    assert_eq!(bits(&binary), bits(&text));
    assert_eq!(binary.clarity.len(), expected.len());
    assert_eq!(binary, text);
}

#[test]
fn readings_inside_a_step_are_assimilated_at_their_times_then_predicted_to_the_step() {
    let server = Server::start(&[]);
    let id = server.mission(&spec(20.0));
    let a = server.agent(id);
    a.step(0);
    a.propose(0, Value::Null).ok();
    let readings = [
        (0, 1.5, [120.0, 330.0], [0.3, -0.2]),
        (1, 3.25, [410.0, 250.0], [0.1, 0.9]),
        (2, 5.0, [640.0, 610.0], [-1.0, 0.4]),
    ];
    a.measure(Some(1), &readings).ok();
    let s = a.step(1);
    let mut est = reference_estimator();
    let mut batch: Vec<Reading> = readings.iter().map(|r| as_reading(0, *r)).collect();
    assimilate_batch(&mut est, &mut batch).unwrap();
    est.predict_to(DT).unwrap();
    assert_eq!(floats(&s["clarity"]), est.clarity_map().unwrap());
}

#[test]
fn two_crossing_plans_are_never_both_accepted_and_proposals_are_idempotent() {
    let server = Server::start(&[]);
    let id = server.mission(&spec(20.0));
    let a = server.agent(id);
    let b = server.agent(id);
    // Both cross the domain's centre at t = 4 s (b diagonally, clear of the no-fly zone at (500, 700)).
    let pa = line_plan(0.0, [100.0, 400.0], [900.0, 400.0], 8, 5.0);
    let pb = line_plan(0.0, [300.0, 0.0], [700.0, 800.0], 8, 5.0);
    let (a2, pa2) = (a.clone(), pa.clone());
    let ta = std::thread::spawn(move || a2.propose(0, pa2).ok());
    let (b2, pb2) = (b.clone(), pb.clone());
    let tb = std::thread::spawn(move || b2.propose(0, pb2).ok());
    let (oa, ob) = (ta.join().unwrap(), tb.join().unwrap());
    // Arbitration in agent order: a first, so b is refused, whatever order they arrived in.
    assert_eq!(oa["accepted"], true, "{oa}");
    assert_eq!(ob["accepted"], false, "{ob}");
    assert!(ob["reason"].as_str().unwrap().contains("agent 0"), "{ob}");
    // The same proposal again: the same answer; a different one for the same step: 409.
    assert_eq!(b.propose(0, pb.clone()).ok(), ob);
    assert_eq!(a.propose(0, pa.clone()).ok(), oa);
    b.propose(0, Value::Null).refused(409, None);
    let agents = server.get(&format!("/api/missions/{id}/agents")).ok();
    assert!(agents[0]["plan"].is_object());
    assert!(agents[1]["plan"].is_null());
    assert_eq!(agents[1]["refusals"], 1);
}

#[test]
fn duplicate_and_out_of_order_batches_change_nothing() {
    let server = Server::start(&[]);
    let id = server.mission(&spec(20.0));
    let a = server.agent(id);
    let b = server.agent(id);
    let proposals: Vec<_> = [a.clone(), b.clone()]
        .into_iter()
        .map(|ag| std::thread::spawn(move || ag.propose(0, Value::Null).ok()))
        .collect();
    for p in proposals {
        p.join().unwrap();
    }
    let ra = [
        (0, 2.0, [150.0, 150.0], [0.5, 0.1]),
        (1, 4.0, [250.0, 350.0], [0.4, 0.0]),
        (2, 5.0, [300.0, 500.0], [0.2, -0.3]),
    ];
    let rb = [(7, 5.0, [700.0, 300.0], [-0.5, 0.6])];
    // Out of order, split in two batches, one reading repeated across them.
    let ack = a.measure(None, &[ra[2], ra[0]]).ok();
    assert_eq!(ack, json!({"accepted": 2, "duplicates": 0}));
    let ack = a.measure(None, &[ra[1], ra[0]]).ok();
    assert_eq!(ack, json!({"accepted": 1, "duplicates": 1}));
    // Refusals change nothing: other content under a known sequence, another agent's reading,
    // outside the domain, wrong number of values, a string for a number, the far future.
    a.measure(None, &[(1, 4.0, [250.0, 350.0], [9.0, 9.0])])
        .refused(409, Some("readings[0].sequence"));
    a.send(
        "POST",
        "/measurements",
        &json!({"agent": 0, "readings": [{"agent": 1, "sequence": 9, "time": 5.0,
                 "position": [1.0, 1.0], "values": [0.0, 0.0]}]}),
    )
    .refused(422, Some("readings[0].agent"));
    a.measure(None, &[(9, 5.0, [1e5, 1.0], [0.0, 0.0])])
        .refused(422, Some("readings[0].position"));
    a.send(
        "POST",
        "/measurements",
        &json!({"agent": 0, "readings": [{"sequence": 9, "time": 5.0,
                 "position": [1.0, 1.0], "values": [0.0]}]}),
    )
    .refused(422, Some("readings[0].values"));
    a.send(
        "POST",
        "/measurements",
        &json!({"agent": 0, "readings": [{"sequence": 9, "time": "NaN",
                 "position": [1.0, 1.0], "values": [0.0, 0.0]}]}),
    )
    .refused(422, Some("readings[0].time"));
    a.measure(None, &[(9, 1e6, [1.0, 1.0], [0.0, 0.0])])
        .refused(422, Some("readings[0].time"));
    // The whole batch is refused when one reading is bad: its good reading was not kept.
    a.measure(
        None,
        &[
            (10, 5.0, [1.0, 1.0], [0.0, 0.0]),
            (11, -1.0, [1.0, 1.0], [0.0, 0.0]),
        ],
    )
    .refused(422, Some("readings[1].time"));
    let agents = server.get(&format!("/api/missions/{id}/agents")).ok();
    assert_eq!(agents[0]["readings"], 3);

    // Report the step: agent a with an empty batch, b with its reading (twice).
    a.measure(Some(1), &[]).ok();
    b.measure(Some(1), &rb).ok();
    let again = b.measure(Some(1), &rb).ok();
    assert_eq!(again, json!({"accepted": 0, "duplicates": 1}));
    let s1 = a.step(1);
    let mut est = reference_estimator();
    let mut batch: Vec<Reading> = ra
        .iter()
        .map(|r| as_reading(0, *r))
        .chain(rb.iter().map(|r| as_reading(1, *r)))
        .collect();
    assimilate_batch(&mut est, &mut batch).unwrap();
    est.predict_to(DT).unwrap();
    assert_eq!(floats(&s1["clarity"]), est.clarity_map().unwrap());
    // After the step, duplicates are still duplicates; a new reading of the closed step is late
    // but within the horizon (server/src/mission/lag.rs): accepted for the next step, which assimilates
    // it at its own time; one at the horizon (time 0) is too late.
    let late = a.measure(Some(1), &ra).ok();
    assert_eq!(late, json!({"accepted": 0, "duplicates": 3}));
    let accepted = a.measure(None, &[(20, 4.5, [1.0, 1.0], [0.0, 0.0])]).ok();
    assert_eq!(accepted, json!({"accepted": 1, "duplicates": 0}));
    a.measure(None, &[(21, 0.0, [1.0, 1.0], [0.0, 0.0])])
        .refused(422, Some("readings[0].time"));
    let map = server.get(&format!("/api/missions/{id}/maps/clarity")).ok();
    assert_eq!(floats(&map["values"]), est.clarity_map().unwrap());
}

#[test]
fn a_silent_agent_is_lost_after_the_deadline_the_others_go_on_and_it_can_rejoin() {
    let server = Server::start(&[]);
    let id = server.mission(&spec(1.0));
    let agents: Vec<AgentClient> = (0..3).map(|_| server.agent(id)).collect();
    let (a, b, c) = (&agents[0], &agents[1], &agents[2]);

    // Step 0: c never proposes; the others are answered once the deadline has passed.
    let started = Instant::now();
    let (a2, b2) = (a.clone(), b.clone());
    let ta = std::thread::spawn(move || a2.propose(0, Value::Null).ok());
    let tb = std::thread::spawn(move || b2.propose(0, Value::Null).ok());
    ta.join().unwrap();
    tb.join().unwrap();
    let waited = started.elapsed();
    assert!(waited >= Duration::from_millis(900), "{waited:?}");
    assert!(waited < Duration::from_secs(10), "{waited:?}");
    let view = server.get(&format!("/api/missions/{id}")).ok();
    assert_eq!(view["agents"][2]["status"], "lost");
    // A lost agent cannot propose; its readings still count as data but not for the barrier.
    c.propose(0, Value::Null).refused(409, None);
    a.measure(Some(1), &[reading(0, 1)]).ok();
    b.measure(Some(1), &[reading(1, 1)]).ok();
    let s1 = a.step(1);
    assert_eq!(s1["statuses"], json!(["active", "active", "lost"]));

    // c rejoins while step 1's proposals are collected: it takes part from step 1.
    let rejoined = c.rejoin().ok();
    assert_eq!(rejoined["first_step"], 1);
    let ts: Vec<_> = agents
        .iter()
        .cloned()
        .map(|ag| std::thread::spawn(move || ag.propose(1, Value::Null).ok()))
        .collect();
    let started = Instant::now();
    for t in ts {
        t.join().unwrap();
    }
    // Everyone proposed: no deadline was waited for.
    assert!(started.elapsed() < Duration::from_millis(900));

    // Step 2: b falls silent after proposing; a and c go on.
    a.measure(Some(2), &[reading(0, 2)]).ok();
    c.measure(Some(2), &[reading(2, 2)]).ok();
    let s2 = a.step(2);
    assert_eq!(s2["statuses"], json!(["active", "lost", "active"]));
    assert_eq!(s2["visits"].as_array().unwrap().len(), 2);
    let view = server.get(&format!("/api/missions/{id}")).ok();
    assert_eq!(view["step"], 2);
    assert_eq!(view["agents"][1]["status"], "lost");
}

#[test]
fn a_mission_with_a_duration_finishes_and_later_steps_are_gone() {
    let server = Server::start(&[]);
    let mut s = spec(20.0);
    s["duration_s"] = json!(10.0);
    let id = server.mission(&s);
    let a = server.agent(id);
    for k in 0..2 {
        a.step(k);
        a.propose(k, Value::Null).ok();
        a.measure(Some(k + 1), &[reading(0, k + 1)]).ok();
    }
    a.step(2);
    let view = server.get(&format!("/api/missions/{id}")).ok();
    assert_eq!(view["status"], "finished");
    assert_eq!(view["agents"][0]["status"], "finished");
    server
        .get(&format!("/api/missions/{id}/steps/3"))
        .refused(410, None);
    a.propose(2, Value::Null).refused(409, None);
}

/// Pauses a timed mission between two steps: its clock stops, and once the step already closing
/// (if any) is assimilated no step can close until it resumes. Returns the paused view.
fn pause_between_steps(server: &Server, id: u64) -> Value {
    let paused = server
        .admin("POST", &format!("/api/missions/{id}/pause"), None)
        .ok();
    assert_eq!(paused["status"], "paused", "{paused}");
    let until = Instant::now() + Duration::from_secs(30);
    loop {
        let view = server.get(&format!("/api/missions/{id}")).ok();
        assert_eq!(view["status"], "paused", "{view}");
        if view["phase"] != "assimilating" {
            return view;
        }
        assert!(Instant::now() < until, "step never assimilated: {view}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn resume(server: &Server, id: u64) {
    let view = server
        .admin("POST", &format!("/api/missions/{id}/resume"), None)
        .ok();
    assert_eq!(view["status"], "running", "{view}");
}

#[test]
fn an_accelerated_mission_steps_on_its_own_and_decides_proposals_on_arrival() {
    let server = Server::start(&[]);
    let mut s = spec(20.0);
    // ΔT = 5 s of mission time every 0.1 s of wall time.
    s["clock"] = json!({"mode": "accelerated", "factor": 50.0});
    let id = server.mission(&s);
    let a = server.agent(id);
    let b = server.agent(id);
    assert_eq!(a.step(0)["step"], 0);
    // Paused, the clock cannot move on between the two proposals: both are for the current step,
    // decided at once, in arrival order: a first, so b's crossing plan is refused.
    let k = pause_between_steps(&server, id)["step"].as_u64().unwrap();
    assert_eq!(a.step(k)["step"], k);
    let t0 = k as f64 * DT;
    let pa = line_plan(t0, [100.0, 400.0], [900.0, 400.0], 8, 5.0);
    let pb = line_plan(t0, [300.0, 0.0], [700.0, 800.0], 8, 5.0);
    let oa = a.propose(k, pa).ok();
    let ob = b.propose(k, pb).ok();
    assert_eq!(oa["accepted"], true, "{oa}");
    assert_eq!(ob["accepted"], false, "{ob}");
    resume(&server, id);
    // The clock advances without any report.
    let started = Instant::now();
    let s3 = a.step(k + 3);
    assert_eq!(s3["time_s"], (k + 3) as f64 * DT);
    assert!(started.elapsed() < Duration::from_secs(5));
    // A reading between two step times waits for the later one, then is assimilated there (paused
    // while it is sent, so step k+1 cannot close before it arrives).
    let view = pause_between_steps(&server, id);
    let k = view["step"].as_u64().unwrap();
    let t = (k + 1) as f64 * DT + 0.5;
    a.measure(None, &[(0, t, [300.0, 300.0], [1.0, 1.0])]).ok();
    resume(&server, id);
    let later = a.step(k + 2);
    assert_eq!(later["visits"], json!([[300.0, 300.0]]));
}

/// An `exact` mission adds every position it measures to its filter, so with a memory budget
/// that fits the grid (80 points) and some 20 measured positions besides, the filter refuses a
/// step's update once the positions outgrow it. The refused step still closes, on the last good
/// state (predicted to the step time, nothing assimilated: no cell's clarity rises), the refusal is
/// counted in the view and in /metrics, and the mission goes on: the server's maps equal at every
/// step, bit for bit, an in-process exact filter with the same budget that skips the refused
/// updates, and a later reading at an already measured position is assimilated again.
#[test]
fn an_exact_mission_over_its_memory_budget_refuses_steps_and_goes_on_from_its_last_good_state() {
    // 101² entries of (1 + n_k²) doubles: the grid's and 20 positions' Ẽ and kriging factor,
    // for the live filter; the server's budget holds it and the two copies kept for late readings.
    let budget: u64 = 101 * 101 * 16;
    let server_budget = budget * clarity_server::mission::lag::FILTER_COPIES;
    let db = std::env::temp_dir().join(format!(
        "clarity-exact-refusal-{}.sqlite",
        std::process::id()
    ));
    let args = [
        "--memory-budget".to_string(),
        server_budget.to_string(),
        "--db".to_string(),
        db.display().to_string(),
    ];
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let server = Server::start(&args);
    let mut exact = spec(20.0);
    exact["assimilation"] = json!("exact");
    let id = server.mission(&exact);
    let view = server.get(&format!("/api/missions/{id}")).ok();
    assert_eq!(view["spec"]["assimilation"], "exact");
    assert_eq!(view["steps_refused"], 0);
    let a = server.agent(id);

    let mut reference = {
        let est = reference_estimator();
        let config = EstimatorConfig {
            assimilation: Assimilation::Exact,
            memory_budget: budget,
            ..EstimatorConfig::default()
        };
        Filter::from(Estimator::new(est.grid().clone(), *est.model(), config, 0.0).unwrap())
    };
    // Off-grid positions, a new one each step (cell centres are at 50 + 100 i).
    let position = |k: u64| {
        [
            13.0 + ((k * 137) % 970) as f64,
            7.0 + ((k * 59) % 780) as f64,
        ]
    };
    let mut previous = floats(&a.step(0)["clarity"]);
    let mut refused_at: Option<u64> = None;
    let mut refusals = 0u64;
    let mut accepted_again = false;
    let mut k = 0u64;
    let last = loop {
        assert!(
            k < 150,
            "the exact filter never outgrew a budget of {budget} bytes"
        );
        a.propose(k, Value::Null).ok();
        let t = (k + 1) as f64 * DT;
        // Two steps after the first refusal: the first position again, which the filter holds.
        let p = match refused_at {
            Some(r) if k == r + 1 => position(0),
            _ => position(k),
        };
        let values = [(k as f64 * 0.3).sin(), (k as f64 * 0.2).cos()];
        a.measure(Some(k + 1), &[(k, t, p, values)]).ok();
        let state = a.step(k + 1);
        let clarity = floats(&state["clarity"]);

        let mut batch = vec![as_reading(0, (k, t, p, values))];
        let refused = assimilate_batch(&mut reference, &mut batch).is_err();
        reference.predict_to(t).unwrap();
        let expected = reference.clarity_map().unwrap();
        assert!(
            clarity
                .iter()
                .zip(&expected)
                .all(|(x, y)| x.to_bits() == y.to_bits()),
            "step {}: the server's clarity differs from the reference's",
            k + 1
        );
        let view = server.get(&format!("/api/missions/{id}")).ok();
        assert_eq!(view["status"], "running", "{view}");
        assert_eq!(view["error"], Value::Null, "{view}");
        if refused {
            refusals += 1;
            refused_at.get_or_insert(k + 1);
            // Nothing assimilated: every cell only decayed towards the prior, none reads 1.
            assert!(
                clarity
                    .iter()
                    .zip(&previous)
                    .all(|(now, before)| now <= before && *now < 1.0),
                "step {}: a refused step raised clarity",
                k + 1
            );
            assert_eq!(view["last_refusal"]["step"], k + 1, "{view}");
            let message = view["last_refusal"]["message"].as_str().unwrap_or_default();
            assert!(message.contains("budget"), "{view}");
        }
        assert_eq!(view["steps_refused"], refusals, "{view}");
        if refused_at.is_some_and(|r| k == r + 1) {
            accepted_again = !refused;
        }
        previous = clarity;
        k += 1;
        if refused_at.is_some_and(|r| k >= r + 3) {
            break view;
        }
    };
    let r = refused_at.unwrap();
    assert!(
        accepted_again,
        "a reading at a position already measured was refused: {last}"
    );
    let replay = server.get(&format!("/api/missions/{id}/maps/clarity?step={}", r + 2));
    assert_eq!(replay.ok()["step"], r + 2);
    let metrics = server.get_raw("/metrics").text().unwrap();
    let needle = format!("clarity_steps_refused_total{{mission=\"{id}\"}} {refusals}");
    assert!(metrics.contains(&needle), "{needle} not in\n{metrics}");

    // A restart replays the refusals: the same count, the same maps bit for bit.
    let before = server.get(&format!("/api/missions/{id}/maps/clarity")).ok();
    drop(server);
    let server = Server::start(&args);
    let view = server.get(&format!("/api/missions/{id}")).ok();
    assert_eq!(view["steps_refused"], refusals, "{view}");
    assert_eq!(view["last_refusal"], last["last_refusal"], "{view}");
    let after = server.get(&format!("/api/missions/{id}/maps/clarity")).ok();
    assert_eq!(after["step"], before["step"]);
    let bits =
        |v: &Value| -> Vec<u64> { floats(&v["values"]).iter().map(|x| x.to_bits()).collect() };
    assert_eq!(bits(&after), bits(&before));
    drop(server);
    for suffix in ["", "-wal", "-shm"] {
        let _ = std::fs::remove_file(format!("{}{suffix}", db.display()));
    }
}
