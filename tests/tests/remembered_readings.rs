//! The readings a mission remembers for idempotency are bounded. The server keeps
//! whole the pending readings and those of the last 16 closed steps (as many as the step snapshots
//! it keeps), and of older steps while it remembers at most 10 000; of the readings it forgets it
//! keeps per agent the intervals of sequences accepted, at most 64 (server/docs/api.md
//! "Measurements"). A resend of a reading long assimilated is still a duplicate; a resend with
//! other content of a reading remembered whole is still a 409.
//!
//! Before: every accepted reading of a mission stayed in memory for the mission's life (here all
//! 15 300 of them; the mission's view had no count: with a count and nothing forgotten this test
//! fails at step 99), so a mission at the per-step maximum grew without bound.

use anyhow::Context;
use clarity_server::api::{MeasurementAck, MeasurementBatch, Proposal, ReadingIn};
use clarity_sim::client::{Client, ClientError, StatusCode};
use clarity_tests::{create_mission, register_agent, small_mission_spec, start_server_with};
use serde_json::{Value, json};

const ADMIN: &str = "remembered-readings-admin";
/// The documented window: readings remembered whole, whatever their age, before old steps are
/// forgotten (never the last 16 closed steps, which hold fewer here).
const WINDOW: u64 = 10_000;
/// The documented cap on intervals of older sequences, per agent.
const INTERVALS: u64 = 64;
/// Steps the test runs: far past the window, and past the cap for the sparse agent.
const STEPS: u64 = 150;
/// Readings of agent 0 a step, numbered contiguously.
const PER_STEP: u64 = 100;
/// Readings of agent 1 a step, each its own interval.
const SPARSE: u64 = 2;

/// Agent 0's readings of step `k` (times in (t_{k-1}, t_k], ΔT = 5 s), with `value`.
fn contiguous(k: u64, value: f64) -> Vec<ReadingIn> {
    (0..PER_STEP)
        .map(|i| ReadingIn {
            agent: None,
            sequence: k * PER_STEP + i,
            time: 5.0 * k as f64 - 0.04 * i as f64,
            position: [1000.0 + 10.0 * i as f64, 1000.0],
            values: vec![value],
        })
        .collect()
}

/// Agent 1's readings of step `k`, their sequences far apart (one interval each).
fn sparse(k: u64) -> Vec<ReadingIn> {
    (0..SPARSE)
        .map(|j| ReadingIn {
            agent: None,
            sequence: 1000 * k + 500 * j,
            time: 5.0 * k as f64 - j as f64,
            position: [2000.0, 1500.0],
            values: vec![0.25],
        })
        .collect()
}

/// The status of a refusal (`None` for a success).
fn status(answer: &Result<MeasurementAck, ClientError>) -> Option<StatusCode> {
    answer.as_ref().err().and_then(ClientError::status)
}

#[test]
fn remembered_readings_stay_bounded_and_old_resends_are_still_duplicates() -> anyhow::Result<()> {
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--admin-token", ADMIN])?;
    let admin = server.admin()?;
    let reader = admin.without_token();
    let mut spec = small_mission_spec(
        "remembered readings",
        1,
        json!({"mode": "lockstep", "deadline_s": 30.0}),
        5.0 * (STEPS + 50) as f64,
    );
    spec["grid"] = json!({"dx_m": 500.0, "dy_m": 500.0});
    spec["safety"]["separation_m"] = json!(10.0);
    let id = create_mission(&admin, &spec)?.id;
    let agents: Vec<Client> = (0..2)
        .map(|_| Ok(admin.with_token(&register_agent(&admin, id)?.token)))
        .collect::<anyhow::Result<_>>()?;
    let post = |agent: u32, step: Option<u64>, readings: Vec<ReadingIn>| {
        agents[agent as usize].post_measurements(
            id,
            &MeasurementBatch {
                agent,
                step,
                readings,
            },
        )
    };
    let remembered = || -> anyhow::Result<(u64, u64)> {
        // As JSON: the view must have the counts (a typed view would default them to 0).
        let v: Value = reader.get(&format!("/api/missions/{id}"))?;
        let readings = v["remembered_readings"]
            .as_u64()
            .with_context(|| format!("the mission's view has no remembered_readings: {v}"))?;
        let intervals = v["remembered_intervals"]
            .as_u64()
            .with_context(|| format!("the mission's view has no remembered_intervals: {v}"))?;
        Ok((readings, intervals))
    };

    // Whole: at most WINDOW (nothing is pending once a step is ready, and 16 steps hold fewer).
    // Intervals: one for agent 0, at most the cap for agent 1.
    let bound = (WINDOW, 1 + INTERVALS);
    let mut most = (0, 0);
    for k in 0..STEPS {
        let s = reader
            .step(id, k)?
            .ok_or_else(|| anyhow::anyhow!("step {k} was not ready within the long poll"))?;
        assert_eq!(s.step, k);
        let (r, i) = remembered()?;
        assert!(
            r <= bound.0 && i <= bound.1,
            "step {k}: {r} readings and {i} intervals remembered, past the bound {bound:?}"
        );
        most = (most.0.max(r), most.1.max(i));
        // Lockstep: both proposals wait for each other.
        std::thread::scope(|scope| -> anyhow::Result<()> {
            let proposals: Vec<_> = (0u32..)
                .zip(&agents)
                .map(|(a, agent)| {
                    scope.spawn(move || -> anyhow::Result<()> {
                        agent.propose(
                            id,
                            a,
                            &Proposal {
                                step: k,
                                plan: None,
                            },
                        )?;
                        Ok(())
                    })
                })
                .collect();
            for p in proposals {
                p.join()
                    .map_err(|_| anyhow::anyhow!("a proposal panicked"))??;
            }
            Ok(())
        })?;
        let ack = post(0, Some(k + 1), contiguous(k + 1, 0.5))?;
        assert_eq!(ack.accepted as u64, PER_STEP);
        post(1, Some(k + 1), sparse(k + 1))?;
        if k == 50 {
            // Nothing forgotten yet: a resend of step 1 with other content is a 409.
            let r = post(0, None, contiguous(1, 0.75));
            assert_eq!(status(&r), Some(StatusCode::CONFLICT), "{r:?}");
        }
    }
    let total = STEPS * (PER_STEP + SPARSE);
    assert!(
        2 * total > 3 * bound.0,
        "the test sends {total} readings in all"
    );
    assert_eq!(
        most.1,
        1 + INTERVALS,
        "the sparse agent's intervals reached the cap"
    );

    // A resend of step 1's readings, long assimilated: duplicates, for both agents.
    let ack = post(0, None, contiguous(1, 0.5))?;
    assert_eq!((ack.accepted, ack.duplicates as u64), (0, PER_STEP));
    let ack = post(1, None, sparse(1))?;
    assert_eq!((ack.accepted, ack.duplicates as u64), (0, SPARSE));

    // Remembered whole: the same content is a duplicate, other content a 409.
    let recent = STEPS - 3;
    let ack = post(0, None, contiguous(recent, 0.5))?;
    assert_eq!(ack.duplicates as u64, PER_STEP);
    let r = post(0, None, contiguous(recent, 0.75));
    assert_eq!(status(&r), Some(StatusCode::CONFLICT), "{r:?}");
    let field = r
        .as_ref()
        .err()
        .and_then(|e| e.error_body()?.field.as_deref());
    assert_eq!(field, Some("readings[0].sequence"), "{r:?}");

    // An old sequence with a new time is another reading reusing the sequence: 409, not taken.
    let t = 5.0 * STEPS as f64 + 1.0;
    let reuse = ReadingIn {
        agent: None,
        sequence: PER_STEP,
        time: t,
        position: [1000.0, 1000.0],
        values: vec![0.5],
    };
    let r = post(0, None, vec![reuse]);
    assert_eq!(status(&r), Some(StatusCode::CONFLICT), "{r:?}");
    let (r, i) = remembered()?;
    assert!(r <= bound.0 && i <= bound.1, "{r} readings, {i} intervals");
    Ok(())
}
