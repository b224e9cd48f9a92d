//! The whole system as separate processes: a real `clarity-server` on loopback and fleets of real
//! `clarity-agent` processes, against the headless runner that is the reference.

use clarity_server::api::{
    AgentStatus, AgentView, ClockSpec, ControllerKind, FleetRequest, FleetStart, MeasurementBatch,
    MissionStatus, ProcessState, Proposal, ReadingIn, RobotKind,
};
use clarity_sim::client::{Client, MapKind};
use clarity_sim::runner::{FleetConfig, Frame, RunOptions, run};
use clarity_tests::{register_agent, small_scenario, spawn_agent, start_server};
use std::time::{Duration, Instant};

const LOCKSTEP: ClockSpec = ClockSpec::Lockstep { deadline_s: 30.0 };

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// A fleet of 3 processes launched through the API flies exactly the headless mission (10 simulated
/// minutes, lockstep): the same maps.
#[test]
fn a_fleet_of_processes_reproduces_the_headless_run() -> anyhow::Result<()> {
    let server = start_server()?;
    let admin = server.admin()?;
    for controller in [ControllerKind::Direct, ControllerKind::Ergodic] {
        let scenario = small_scenario(600.0, true)?;
        let seed = 7;
        let separation = FleetConfig::default().separation;
        let mission = admin.create_mission(&scenario, seed, separation, LOCKSTEP)?;
        let id = mission.id;
        let launched = admin.launch_fleet(id, 3, controller)?;
        assert_eq!(launched.processes.len(), 3);
        let done = admin.wait_finished(id, Duration::from_secs(120))?;
        assert_eq!(done.step, 120, "{controller:?}: {:?}", done.error);

        let options = RunOptions {
            agents: 3,
            controller,
            duration: scenario.duration,
            seed,
            fleet: FleetConfig::default(),
        };
        let headless = run(&scenario, &options, &mut |_: &Frame<'_>| {
            Ok::<(), String>(())
        })?;
        let clarity = admin.map(id, MapKind::Clarity, None)?;
        let mean_u = admin.map(id, MapKind::Mean(0), None)?;
        let mean_v = admin.map(id, MapKind::Mean(1), None)?;
        let truth_u = admin.map(id, MapKind::Truth(0), None)?;
        assert_eq!(clarity.step, 120);
        let d = [
            max_abs_diff(&clarity.values, &headless.maps.clarity),
            max_abs_diff(&mean_u.values, &headless.maps.mean_u),
            max_abs_diff(&mean_v.values, &headless.maps.mean_v),
            max_abs_diff(&truth_u.values, &headless.maps.truth_u),
        ];
        assert!(
            d.iter().all(|x| *x <= 1e-9),
            "{controller:?}: processes vs headless differ by {d:?} (clarity, u, v, truth)"
        );
        // The maps changed: the comparison is not between two priors.
        let prior = headless
            .maps
            .clarity
            .iter()
            .cloned()
            .fold(f64::INFINITY, f64::min);
        let best = headless.maps.clarity.iter().cloned().fold(0.0, f64::max);
        assert!(best > prior + 0.2, "{controller:?}: clarity barely moved");

        // Every process exited cleanly once the mission finished.
        let until = Instant::now() + Duration::from_secs(20);
        loop {
            let fleet = admin.fleet(id)?;
            if fleet
                .processes
                .iter()
                .all(|p| p.state == ProcessState::Exited)
            {
                assert!(
                    fleet.processes.iter().all(|p| p.code == Some(0)),
                    "{controller:?}: {:?}",
                    fleet.processes
                );
                break;
            }
            assert!(Instant::now() < until, "agents still running: {fleet:?}");
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    Ok(())
}

fn agents(admin: &Client, id: u64) -> anyhow::Result<Vec<AgentView>> {
    Ok(admin.agents(id)?)
}

fn wait_until(
    what: &str,
    timeout: Duration,
    mut ok: impl FnMut() -> anyhow::Result<bool>,
) -> anyhow::Result<()> {
    let until = Instant::now() + timeout;
    while !ok()? {
        anyhow::ensure!(Instant::now() < until, "timed out waiting until {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(())
}

/// An agent process killed mid-mission is marked lost at the deadline, the mission goes on without
/// it, and a new process with the same token rejoins from where its drone was and finishes.
#[test]
fn a_killed_agent_is_lost_then_rejoins_and_the_mission_finishes() -> anyhow::Result<()> {
    let server = start_server()?;
    let admin = server.admin()?;
    let scenario = small_scenario(6_000.0, false)?;
    let clock = ClockSpec::Lockstep { deadline_s: 0.5 };
    let mission = admin.create_mission(&scenario, 3, 50.0, clock)?;
    let id = mission.id;
    let mut creds = Vec::new();
    for _ in 0..2 {
        creds.push(register_agent(&admin, id)?);
    }
    let mut first = Vec::new();
    for c in &creds {
        first.push(spawn_agent(
            &server.url,
            id,
            c.agent,
            &c.token,
            &["--fleet-size", "2"],
        )?);
    }
    wait_until("step 40", Duration::from_secs(60), || {
        let m = admin.mission(id)?;
        Ok(m.step >= 40)
    })?;
    first[1].kill()?;
    first[1].wait()?;
    wait_until("agent 1 is lost", Duration::from_secs(30), || {
        Ok(agents(&admin, id)?[1].status == AgentStatus::Lost)
    })?;
    let lost_at = admin.mission(id)?;
    let readings_before = agents(&admin, id)?[1].readings;
    // The mission went on with agent 0 alone.
    wait_until("the mission goes on", Duration::from_secs(30), || {
        let m = admin.mission(id)?;
        Ok(m.step >= lost_at.step + 5 || m.status == MissionStatus::Finished)
    })?;
    let mut second = spawn_agent(
        &server.url,
        id,
        creds[1].agent,
        &creds[1].token,
        &["--fleet-size", "2"],
    )?;
    let done = admin.wait_finished(id, Duration::from_secs(120))?;
    assert_eq!(done.step, 1_200, "{:?}", done.error);
    let status0 = first[0].wait()?;
    let status1 = second.wait()?;
    assert!(
        status0.success() && status1.success(),
        "{status0} {status1}"
    );
    let end = agents(&admin, id)?;
    assert!(
        end[1].readings > readings_before + 100,
        "agent 1 read {} before the kill and {} in all",
        readings_before,
        end[1].readings
    );
    assert!(end.iter().all(|a| a.status == AgentStatus::Finished));
    Ok(())
}

/// An agent process suspended (SIGSTOP) under a timed clock for longer than the server keeps steps,
/// and long enough to be marked lost, finds its step gone when it wakes: it flies on along its
/// committed plan to the current step, rejoins and takes part to the end, instead of stopping.
/// It is launched through the fleet API and lives 30 s, past the 10 s after which an idle tokio
/// blocking thread exits: a child whose `PR_SET_PDEATHSIG` parent was such a thread died then.
#[cfg(unix)]
#[test]
fn an_agent_left_behind_by_a_timed_clock_catches_up() -> anyhow::Result<()> {
    let server = start_server()?;
    let admin = server.admin()?;
    // 240 steps of 5 s at 40x: 8 steps per wall second, 30 s in all.
    let scenario = small_scenario(1_200.0, false)?;
    let clock = ClockSpec::Accelerated { factor: 40.0 };
    let mission = admin.create_mission(&scenario, 4, 50.0, clock)?;
    let id = mission.id;
    let fleet = admin.launch_fleet(id, 1, ControllerKind::Direct)?;
    let pid = fleet.processes[0]
        .pid
        .ok_or_else(|| anyhow::anyhow!("no pid"))?;
    wait_until(
        "the agent's first readings",
        Duration::from_secs(30),
        || Ok(agents(&admin, id)?[0].readings >= 5),
    )?;
    let signal = |sig: &str| {
        std::process::Command::new("kill")
            .args([sig, &pid.to_string()])
            .status()
    };
    assert!(signal("-STOP")?.success());
    let stopped = admin.mission(id)?;
    // More than the 16 kept steps go by, and the server's 10 s of silence mark the agent lost.
    wait_until("the agent is marked lost", Duration::from_secs(30), || {
        Ok(agents(&admin, id)?[0].status == AgentStatus::Lost)
    })?;
    let m = admin.mission(id)?;
    assert!(m.step >= stopped.step + 30, "{} → {}", stopped.step, m.step);
    let readings_stopped = agents(&admin, id)?[0].readings;
    assert!(signal("-CONT")?.success());
    let done = admin.wait_finished(id, Duration::from_secs(60))?;
    assert_eq!(done.step, 240, "{:?}", done.error);
    wait_until("the agent exits", Duration::from_secs(30), || {
        let f = admin.fleet(id)?;
        Ok(f.processes[0].state == ProcessState::Exited)
    })?;
    let f = admin.fleet(id)?;
    assert_eq!(f.processes[0].code, Some(0), "{:?}", f.processes[0]);
    let end = agents(&admin, id)?;
    assert!(
        end[0].readings > readings_stopped + 20,
        "{} readings when it was stopped, {} at the end",
        readings_stopped,
        end[0].readings
    );
    Ok(())
}

/// Two drones started on a head-on course (each one's lawnmower strip is on the other's side) cross
/// without ever coming closer than the separation: gatekeeper and the server's arbiter hold them
/// apart. Their readings, one per step, are where they were.
#[test]
fn drones_on_a_collision_course_keep_their_separation() -> anyhow::Result<()> {
    let server = start_server()?;
    let admin = server.admin()?;
    let scenario = small_scenario(300.0, false)?;
    let separation = 120.0;
    let mission = admin.create_mission(&scenario, 5, separation, LOCKSTEP)?;
    let id = mission.id;
    admin.launch(
        id,
        &FleetRequest {
            count: 2,
            robot: RobotKind::SingleIntegrator,
            controller: ControllerKind::Lawnmower,
            start: FleetStart::Positions(vec![[2000.0, 2850.0], [2000.0, 150.0]]),
        },
    )?;
    let done = admin.wait_finished(id, Duration::from_secs(120))?;
    assert_eq!(done.step, 60, "{:?}", done.error);
    let a = agents(&admin, id)?;
    let (t0, t1) = (&a[0].trail, &a[1].trail);
    assert_eq!(t0.len(), 60);
    assert_eq!(t1.len(), 60);
    let closest = t0
        .iter()
        .zip(t1)
        .map(|(p, q)| (p[0] - q[0]).hypot(p[1] - q[1]))
        .fold(f64::INFINITY, f64::min);
    let start_gap = 2_700.0;
    assert!(
        closest >= separation,
        "closest approach {closest:.1} m < separation {separation} m"
    );
    // They did meet: each crossed the other's start row, so the guarantee was exercised.
    assert!(closest < start_gap / 2.0, "closest approach {closest:.1} m");
    assert!(
        t0.last().is_some_and(|p| p[1] < 1_500.0) && t1.last().is_some_and(|p| p[1] > 1_500.0),
        "the drones did not swap sides: {:?} {:?}",
        t0.last(),
        t1.last()
    );
    Ok(())
}

/// One hand-driven agent's report of a step: (sequence, time, position, values).
type Report = Vec<(u64, f64, [f64; 2], [f64; 2])>;

fn readings_of(agent: u32, k: u64, dt: f64) -> Report {
    let t = (k + 1) as f64 * dt;
    let p = |s: f64| {
        [
            500.0 + 900.0 * agent as f64 + 60.0 * k as f64 + s,
            700.0 + 40.0 * k as f64,
        ]
    };
    let v = |s: f64| [(k as f64 + s).sin() * 3.0, (agent as f64 - s).cos()];
    // Agent 1 reads twice a step: mid-step and at its end.
    match agent {
        0 => vec![(k + 1, t, p(0.0), v(0.0))],
        _ => vec![
            (2 * k + 1, t - 0.5 * dt, p(-30.0), v(0.5)),
            (2 * k + 2, t, p(0.0), v(0.0)),
        ],
    }
}

fn batch(
    agent: u32,
    step: Option<u64>,
    readings: &[(u64, f64, [f64; 2], [f64; 2])],
) -> MeasurementBatch {
    MeasurementBatch {
        agent,
        step,
        readings: readings
            .iter()
            .map(|(seq, t, p, v)| ReadingIn {
                agent: None,
                sequence: *seq,
                time: *t,
                position: *p,
                values: v.to_vec(),
            })
            .collect(),
    }
}

/// Measurements posted twice, split, reordered, or again long after their step was assimilated
/// change nothing: two missions fed the same readings, one cleanly and one messily, end with the
/// same maps bit for bit.
#[test]
fn duplicate_and_reordered_batches_change_nothing() -> anyhow::Result<()> {
    let server = start_server()?;
    let admin = server.admin()?;
    let scenario = small_scenario(50.0, false)?;
    let dt = scenario.sample_period;
    let steps = 10;
    let mut missions = Vec::new();
    for _ in 0..2 {
        let m = admin.create_mission(&scenario, 1, 50.0, LOCKSTEP)?;
        let mut creds = Vec::new();
        for _ in 0..2 {
            let c = register_agent(&admin, m.id)?;
            creds.push((c.agent, admin.with_token(&c.token)));
        }
        missions.push((m.id, creds));
    }
    for k in 0..steps {
        for (mi, (id, creds)) in missions.iter().enumerate() {
            admin
                .step(*id, k)?
                .ok_or_else(|| anyhow::anyhow!("step {k} was not ready within the long poll"))?;
            // Both agents hold (no plan); a proposal waits for the other, so propose concurrently.
            std::thread::scope(|s| -> anyhow::Result<()> {
                let handles: Vec<_> = creds
                    .iter()
                    .map(|(agent, c)| {
                        s.spawn(|| {
                            c.propose(
                                *id,
                                *agent,
                                &Proposal {
                                    step: k,
                                    plan: None,
                                },
                            )
                        })
                    })
                    .collect();
                for h in handles {
                    h.join()
                        .map_err(|_| anyhow::anyhow!("proposal thread panicked"))??;
                }
                Ok(())
            })?;
            let (r0, r1) = (readings_of(0, k, dt), readings_of(1, k, dt));
            let (a0, a1) = (&creds[0].1, &creds[1].1);
            if mi == 0 {
                a0.post_measurements(*id, &batch(0, Some(k + 1), &r0))?;
                a1.post_measurements(*id, &batch(1, Some(k + 1), &r1))?;
            } else {
                // Agent 1 first, its later reading before its earlier one, in two batches; agent 0
                // twice; and a batch of step 1 again, long assimilated.
                a1.post_measurements(*id, &batch(1, None, &r1[1..]))?;
                let ack = a1.post_measurements(*id, &batch(1, None, &r1[1..]))?;
                assert_eq!(ack.duplicates, 1, "{ack:?}");
                a0.post_measurements(*id, &batch(0, None, &r0))?;
                let ack = a0.post_measurements(*id, &batch(0, None, &r0))?;
                assert_eq!((ack.accepted, ack.duplicates), (0, 1));
                if k > 2 {
                    let old = a0.post_measurements(*id, &batch(0, None, &readings_of(0, 1, dt)))?;
                    assert_eq!(old.duplicates, 1, "{old:?}");
                }
                a0.post_measurements(*id, &batch(0, Some(k + 1), &[]))?;
                a1.post_measurements(*id, &batch(1, Some(k + 1), &r1[..1]))?;
            }
        }
    }
    let mut maps = Vec::new();
    for (id, _) in &missions {
        admin.wait_finished(*id, Duration::from_secs(30))?;
        let c = admin.map(*id, MapKind::Clarity, None)?;
        let u = admin.map(*id, MapKind::Mean(0), None)?;
        let v = admin.map(*id, MapKind::Mean(1), None)?;
        assert_eq!(c.step, steps);
        maps.push((c.values, u.values, v.values));
    }
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let (a, b) = (&maps[0], &maps[1]);
    assert_eq!(bits(&a.0), bits(&b.0), "clarity differs");
    assert_eq!(bits(&a.1), bits(&b.1), "mean u differs");
    assert_eq!(bits(&a.2), bits(&b.2), "mean v differs");
    // The readings did something.
    let prior = 1.0 / (1.0 + scenario.model.temporal.variance());
    assert!(a.0.iter().any(|q| *q > prior + 0.2));
    Ok(())
}
