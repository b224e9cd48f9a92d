//! The running service: the registry of missions, each with its state ([`MissionCore`]) behind
//! one lock, its estimator behind another, and a driver task that advances its clock.
//!
//! Locks: the core lock is held only for checks and changes (microseconds to a millisecond),
//! never across an `.await`. The estimator lock is taken only on the blocking pool, by the step
//! job and by point queries, so async workers never wait on the filter; every map query answers
//! from the latest published [`StepSnapshot`].

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, RwLock};
use std::time::{Duration, Instant};

use tokio::sync::{Notify, broadcast, oneshot, watch};

use crate::api::{MissionSpec, StepEvent};
use crate::error::ModelError;
use crate::mission::lag::{FILTER_COPIES, FixedLag};
use crate::mission::step::refusal_message;
use crate::model::estimator::{DEFAULT_MEMORY_BUDGET, EstimatorConfig};
use crate::model::filter::Filter;

use super::error::{ApiError, ApiResult};
use super::fleet::Fleet;
use super::store::{Store, StoreError, StoredMission};
use crate::mission::lockstep::{Change, Effect, MissionCore, Poll, StepJob, StepMaps};
use crate::mission::refusal::Checked;

/// How the server was started.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub admin_token: String,
    /// The agent binary the fleet launcher runs.
    pub agent_bin: PathBuf,
    /// The address agents are told to reach the server at.
    pub public_addr: SocketAddr,
    /// Read-only GETs need no token from anywhere (default: only from loopback).
    pub open_reads: bool,
    /// Bytes one mission's filter may take.
    pub mission_budget: u64,
    /// Bytes all missions' filters may take together.
    pub total_budget: u64,
    /// The dashboard's static files.
    pub web_dir: PathBuf,
    /// Each agent's rate limit: requests per second (0: none) and the burst it may spend at once.
    pub agent_rate: f64,
    pub agent_burst: f64,
}

/// The default budget of all missions' filters together (`--memory-budget`): four missions at the
/// default per-mission budget.
pub const DEFAULT_TOTAL_BUDGET: u64 = 4 * DEFAULT_MEMORY_BUDGET;

/// The default rate limit of one agent (requests/s, burst): over 5 times the most the fleet tests
/// ask of it (about 900 writes/s from a lone agent stepping flat out, 2 shared cores), so that no
/// mission is ever slowed by it, while a runaway client still is (server/docs/api.md).
pub const AGENT_RATE: (f64, f64) = (5000.0, 10000.0);

impl ServerConfig {
    /// Defaults for `admin_token` and `public_addr`.
    pub fn new(admin_token: String, public_addr: SocketAddr) -> Self {
        Self {
            admin_token,
            agent_bin: PathBuf::from("clarity-agent"),
            public_addr,
            open_reads: false,
            mission_budget: DEFAULT_MEMORY_BUDGET,
            total_budget: DEFAULT_TOTAL_BUDGET,
            web_dir: PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../web")),
            agent_rate: AGENT_RATE.0,
            agent_burst: AGENT_RATE.1,
        }
    }
}

/// Most missions at once.
pub const MAX_MISSIONS: usize = 64;

/// Most recordings (`GET .../recording.rrd`) built or sent at once, all missions together.
pub const MAX_RECORDINGS: usize = 2;

/// What the registered missions and those being created take: the count and the filters' bytes.
#[derive(Debug, Default)]
struct Usage {
    missions: usize,
    bytes: u64,
}

/// A place reserved for a mission being created; given back on drop unless kept.
struct Reservation<'a> {
    app: &'a App,
    bytes: u64,
    kept: bool,
}

impl Reservation<'_> {
    /// The mission is registered: its place stays taken until it is deleted.
    fn keep(mut self) {
        self.kept = true;
    }
}

impl Drop for Reservation<'_> {
    fn drop(&mut self) {
        if !self.kept {
            self.app.release(self.bytes);
        }
    }
}

/// What a restore did.
#[derive(Debug, Default)]
pub struct RestoreReport {
    pub restored: usize,
    /// Missions not restored, with the reason (they stay in the database).
    pub skipped: Vec<(u64, String)>,
    /// Journal entries moved to the quarantine: (mission, seq, reason).
    pub quarantined: Vec<(u64, i64, String)>,
}

/// Why the store did not commit what it was sent.
#[derive(Debug, thiserror::Error)]
enum Unstored {
    /// The store answered with its error.
    #[error("the store failed: {0}")]
    Failed(#[source] StoreError),
    /// The store's writer is gone: no answer will come.
    #[error("the store stopped")]
    Stopped,
}

impl Unstored {
    /// The store's reply (or its absence) as a result.
    fn of(reply: Result<Result<(), StoreError>, oneshot::error::RecvError>) -> Result<(), Self> {
        reply.map_err(|_| Self::Stopped)?.map_err(Self::Failed)
    }

    /// The store's own error (without "the store failed: ", as a quarantine not stored has
    /// always been logged), or that it stopped.
    fn cause(&self) -> &dyn std::fmt::Display {
        match self {
            Self::Failed(e) => e,
            Self::Stopped => self,
        }
    }
}

/// Waits for a store reply from blocking code.
fn blocking(written: oneshot::Receiver<Result<(), StoreError>>) -> Result<(), Unstored> {
    Unstored::of(written.blocking_recv())
}

/// The whole service's state.
pub struct App {
    pub config: ServerConfig,
    /// Where every mission is journaled.
    pub store: Arc<Store>,
    missions: RwLock<BTreeMap<u64, Arc<MissionHandle>>>,
    /// The limits' accounting (mission count, filter bytes), reserved before a mission is built.
    usage: Mutex<Usage>,
    next_id: AtomicU64,
    /// Set once when the server shuts down: ends event streams and long polls.
    pub shutdown: watch::Sender<bool>,
    /// The long polls and event streams held, per client and in total.
    pub polls: Arc<super::polls::Polls>,
    /// Places for recordings being built or sent ([`MAX_RECORDINGS`]).
    pub recordings: Arc<tokio::sync::Semaphore>,
}

/// One mission at run time.
pub struct MissionHandle {
    pub id: u64,
    core: Mutex<MissionCore>,
    pub estimator: Arc<Mutex<Filter>>,
    /// Kept copies of the filter for late readings; taken only by the step job, before the
    /// estimator.
    lag: Arc<Mutex<FixedLag>>,
    /// Bumped on every change waiters may care about (step ready, arbitration, deletion).
    changed: watch::Sender<u64>,
    /// Wakes the driver.
    wake: Notify,
    /// Step events for SSE subscribers (a slow subscriber lags; it never slows the mission).
    pub events: broadcast::Sender<Arc<StepEvent>>,
    deleted: watch::Sender<bool>,
    /// Deleted by a request (not only stopped by a shutdown): its journal has nowhere to go.
    removed: std::sync::atomic::AtomicBool,
    pub fleet: Fleet,
    pub dense_bytes: u64,
    store: Arc<Store>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic while holding a core lock cannot leave a half-applied change (changes do not
    // panic); recover the guard rather than poisoning the mission forever.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl App {
    /// The service over `store`, with no missions yet (see [`App::restore`]).
    pub fn new(config: ServerConfig, store: Store) -> Arc<Self> {
        Arc::new(Self {
            config,
            store: Arc::new(store),
            missions: RwLock::new(BTreeMap::new()),
            usage: Mutex::new(Usage::default()),
            next_id: AtomicU64::new(1),
            shutdown: watch::channel(false).0,
            polls: Arc::default(),
            recordings: Arc::new(tokio::sync::Semaphore::new(MAX_RECORDINGS)),
        })
    }

    /// Rebuilds stored missions by replaying their journals: a fresh core and estimator for each,
    /// every journaled change applied in order, and the filter run on every step the journal closed
    /// (its maps published where the journal says they were). The same readings in the same order
    /// give the same numbers, so the maps equal those before the restart. Blocking (the filter
    /// runs): call before serving.
    ///
    /// Nothing stored stops the restore: a mission that cannot be rebuilt (its spec does not read,
    /// it no longer fits the memory budgets) is skipped and reported, and stays in the file; a
    /// journal entry that cannot be applied (it does not read, or it breaks a limit a live request
    /// is held to, as readings an older server accepted past the per-step limits) is quarantined:
    /// moved to the `quarantine` table with its reason, logged, and the replay goes on without it.
    pub fn restore(self: &Arc<Self>, stored: Vec<StoredMission>) -> RestoreReport {
        let mut report = RestoreReport::default();
        for m in stored {
            let id = m.id;
            self.next_id.fetch_max(id + 1, Ordering::Relaxed);
            let built = m.spec.map_err(|e| e.to_string()).and_then(|spec| {
                self.reserve_restored(id, spec)
                    .map_err(|refused| refused.message)
            });
            let handle = match built {
                Ok(h) => h,
                Err(reason) => {
                    tracing::error!(mission = id, %reason, "mission not restored; it stays in the database");
                    report.skipped.push((id, reason));
                    continue;
                }
            };
            self.replay_journal(&handle, m.journal, &mut report);
            report.restored += 1;
            tokio::spawn(drive(handle));
        }
        report
    }

    /// Replays a restored mission's journal into its core: every entry that still checks is
    /// applied (the steps it ran are run again, a refused update refused again), the others are
    /// quarantined in the store and in `report`; the step in flight when the server stopped is
    /// published and a failed step's missing `finish` applied.
    fn replay_journal(
        &self,
        handle: &MissionHandle,
        journal: Vec<super::store::Entry>,
        report: &mut RestoreReport,
    ) {
        let id = handle.id;
        let now = Instant::now();
        let mut core = handle.core();
        let mut running: Option<StepMaps> = None;
        // A step the filter could not run at all: the driver finished the mission on it,
        // and the journal says so with the `finish` that follows.
        let mut failed: Option<String> = None;
        for entry in journal {
            let checked = entry.change.map_err(|e| e.to_string()).and_then(|c| {
                core.check_replay(&c)
                    .map(|()| c)
                    .map_err(|refusal| refusal.message)
            });
            let change = match checked {
                Ok(c) => c,
                Err(reason) => {
                    tracing::warn!(mission = id, seq = entry.seq, %reason,
                        "journal entry quarantined; the replay goes on without it");
                    if let Err(e) = blocking(self.store.quarantine(id, entry.seq, reason.clone())) {
                        tracing::error!(mission = id, seq = entry.seq, error = %e.cause(),
                            "the quarantine was not stored; the next restore meets the entry again");
                    }
                    report.quarantined.push((id, entry.seq, reason));
                    continue;
                }
            };
            if let Change::Assimilated { step } = change {
                if let Some(maps) = running.take().filter(|s| s.step == step) {
                    core.apply(Change::StepReady(maps), now);
                }
                continue;
            }
            if let Effect::Job(job) = core.apply(change, now) {
                // A refused update replays as refused (same readings, same filter).
                let step = job.step;
                let ran = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    run_step(&handle.estimator, &handle.lag, job)
                }))
                .unwrap_or(Err(StepError::Panicked));
                match ran {
                    Ok(maps) => {
                        log_refusal(id, &maps);
                        running = Some(maps);
                    }
                    Err(e) => failed = Some(step_failure(id, step, &e)),
                }
            }
        }
        // What was replayed is stored already.
        core.journal.clear();
        // A step the server was assimilating when it stopped: publish it now (its marker
        // goes to the store with the driver's first flush).
        if let Some(maps) = running {
            core.apply(Change::StepReady(maps), now);
        }
        // A failed step whose `finish` the server did not live to store.
        if let Some(error) = failed
            && core.status != crate::api::MissionStatus::Finished
        {
            core.apply(Change::Finish { error: Some(error) }, now);
        }
        core.restarted(now);
    }

    /// A stored mission rebuilt and registered, if it still fits the server's limits.
    fn reserve_restored(&self, id: u64, spec: MissionSpec) -> ApiResult<Arc<MissionHandle>> {
        let grid = spec.grid(self.config.mission_budget, FILTER_COPIES)?;
        let reservation = self.reserve(mission_bytes(&grid, &spec))?;
        let handle = self.build(id, spec)?;
        self.missions
            .write()
            .unwrap_or_else(|e| e.into_inner())
            .insert(id, handle.clone());
        reservation.keep();
        Ok(handle)
    }

    pub fn mission(&self, id: u64) -> ApiResult<Arc<MissionHandle>> {
        self.missions
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .get(&id)
            .cloned()
            .ok_or_else(|| ApiError::not_found(format!("no mission {id}")))
    }

    pub fn missions(&self) -> Vec<Arc<MissionHandle>> {
        self.missions
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .values()
            .cloned()
            .collect()
    }

    /// Validates `spec` against the per-mission and the server's memory budgets, reserves its
    /// place (the mission count and its filter's bytes, under the one lock every reservation takes,
    /// so concurrent creates cannot pass the limits together), builds its estimator and step-0 maps
    /// off the async workers, stores it, registers the mission and starts its driver. A create that
    /// fails or is abandoned gives its reservation back.
    pub async fn create(self: &Arc<Self>, spec: MissionSpec) -> ApiResult<Arc<MissionHandle>> {
        spec.validate()?;
        let grid = spec.grid(self.config.mission_budget, FILTER_COPIES)?;
        let reservation = self.reserve(mission_bytes(&grid, &spec))?;
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let app = self.clone();
        let stored_spec = spec.clone();
        let handle = tokio::task::spawn_blocking(move || app.build(id, spec))
            .await
            .map_err(|e| ApiError::internal(format!("building the estimator failed: {e}")))??;
        durable(self.store.create(id, &stored_spec)).await?;
        self.missions
            .write()
            .unwrap_or_else(|e| e.into_inner())
            .insert(id, handle.clone());
        reservation.keep();
        tokio::spawn(drive(handle.clone()));
        Ok(handle)
    }

    /// Reserves one mission and `bytes` of filter memory, or says which limit it would pass (409
    /// for the mission count, 422 `grid` for the memory budget).
    fn reserve(&self, bytes: u64) -> ApiResult<Reservation<'_>> {
        let mut usage = lock(&self.usage);
        if usage.missions >= MAX_MISSIONS {
            return Err(ApiError::conflict(format!(
                "the server already runs the maximum of {MAX_MISSIONS} missions"
            )));
        }
        if usage.bytes.saturating_add(bytes) > self.config.total_budget {
            return Err(ApiError::invalid(
                "grid",
                format!(
                    "the mission's filter needs {bytes} bytes; the server has {} of its {} bytes (--memory-budget) left",
                    self.config.total_budget.saturating_sub(usage.bytes),
                    self.config.total_budget
                ),
            ));
        }
        usage.missions += 1;
        usage.bytes += bytes;
        Ok(Reservation {
            app: self,
            bytes,
            kept: false,
        })
    }

    /// Gives back one mission's place and `bytes`.
    fn release(&self, bytes: u64) {
        let mut usage = lock(&self.usage);
        usage.missions = usage.missions.saturating_sub(1);
        usage.bytes = usage.bytes.saturating_sub(bytes);
    }

    /// A mission's handle with its step-0 state: estimator, prior maps, core. Blocking (it builds
    /// the filter). Not registered, not stored, no driver.
    fn build(&self, id: u64, spec: MissionSpec) -> ApiResult<Arc<MissionHandle>> {
        spec.validate()?;
        let grid = spec.grid(self.config.mission_budget, FILTER_COPIES)?;
        let config = EstimatorConfig {
            // The live filter and its kept copies share the mission's budget.
            memory_budget: self.config.mission_budget / FILTER_COPIES,
            ..EstimatorConfig::for_model(&spec.model, spec.assimilation)
        };
        let tiles = spec
            .tiles
            .map(|t| t.layout())
            .transpose()
            .map_err(|e| ApiError::invalid("tiles", e.to_string()))?;
        let est = Filter::new(grid.clone(), spec.model, config, 0.0, tiles)
            .map_err(|e| ApiError::invalid("grid", e.to_string()))?;
        let maps = maps_of(&est, 0, 0.0, Vec::new(), 0.0)
            .map_err(|e| ApiError::internal(e.to_string()))?;
        // O(M²), beside the filter's O(M³) Cholesky: on the blocking pool with it.
        let feasibility = crate::preflight::feasibility::report(&spec, &grid)?;
        let now = Instant::now();
        let dense_bytes = mission_bytes(&grid, &spec);
        let mut core = MissionCore::new(id, spec, grid, feasibility, now)?;
        core.apply(Change::StepReady(maps), now);
        // Step 0 is part of creation, not of the journal.
        core.journal.clear();
        Ok(Arc::new(MissionHandle {
            id,
            core: Mutex::new(core),
            lag: Arc::new(Mutex::new(FixedLag::new(&est, 0))),
            estimator: Arc::new(Mutex::new(est)),
            changed: watch::channel(0).0,
            wake: Notify::new(),
            events: broadcast::channel(64).0,
            deleted: watch::channel(false).0,
            removed: std::sync::atomic::AtomicBool::new(false),
            fleet: Fleet::default(),
            dense_bytes,
            store: self.store.clone(),
        }))
    }

    /// Removes a mission: stops its driver and its fleet, and wakes everyone waiting on it.
    pub async fn delete(&self, id: u64) -> ApiResult<()> {
        let handle = self
            .missions
            .write()
            .unwrap_or_else(|e| e.into_inner())
            .remove(&id)
            .ok_or_else(|| ApiError::not_found(format!("no mission {id}")))?;
        {
            // Under the core's lock: a flush in progress finishes first, none starts after.
            let _core = handle.core();
            handle.removed.store(true, Ordering::Release);
        }
        self.release(handle.dense_bytes);
        handle.deleted.send_replace(true);
        handle.notify();
        handle.fleet.stop_all().await;
        durable(self.store.delete(id)).await
    }

    /// Stops every fleet and ends every stream (server shutdown).
    pub async fn shutdown(&self) {
        self.shutdown.send_replace(true);
        let missions = self.missions();
        for m in &missions {
            m.deleted.send_replace(true);
            m.notify();
        }
        let stops = missions.iter().map(|m| m.fleet.stop_all());
        futures_util::future::join_all(stops).await;
    }
}

impl MissionHandle {
    /// The core, locked (briefly: never hold it across an await).
    pub fn core(&self) -> MutexGuard<'_, MissionCore> {
        lock(&self.core)
    }

    /// Watches the deletion flag.
    pub fn deleted_watch(&self) -> watch::Receiver<bool> {
        self.deleted.subscribe()
    }

    pub fn is_deleted(&self) -> bool {
        *self.deleted.borrow()
    }

    /// Applies a change and wakes the driver and the waiters (the driver's changes).
    pub fn change(&self, change: Change) -> Effect {
        let effect = {
            let mut core = self.core();
            let effect = core.apply(change, Instant::now());
            let _ = self.flush(&mut core);
            effect
        };
        self.notify();
        effect
    }

    /// Checks a request and applies the change it makes under one hold of the lock, so nothing
    /// can happen between the check and the change. A refused request changes nothing. Answers
    /// only once the change is durable in the store.
    pub async fn check_and_change(
        &self,
        check: impl FnOnce(&MissionCore) -> Checked<Change>,
    ) -> ApiResult<Effect> {
        let effect = {
            let mut core = self.core();
            let change = check(&core)?;
            let effect = core.apply(change, Instant::now());
            self.flush(&mut core)?;
            effect
        };
        self.notify();
        Ok(effect)
    }

    /// [`Self::check_and_change`] for a request that makes several changes: all are checked and
    /// applied under one hold of the lock, and answered once all are durable.
    pub async fn check_and_change_all(
        &self,
        check: impl FnOnce(&MissionCore) -> Checked<Vec<Change>>,
    ) -> ApiResult<Vec<Effect>> {
        let effects = {
            let mut core = self.core();
            let changes = check(&core)?;
            let now = Instant::now();
            let effects = changes.into_iter().map(|c| core.apply(c, now)).collect();
            self.flush(&mut core)?;
            effects
        };
        self.notify();
        Ok(effects)
    }

    /// Writes the core's new journal entries to the store and waits until they are committed,
    /// still holding the core's lock: no one sees a state the store does not hold, so a restart
    /// never goes back on an answer. A store that fails this mission's entries stops this mission
    /// alone (503 to the request; other missions' entries committed with them are not touched),
    /// and the stop is journaled too, so memory and file agree: the mission is finished in both.
    /// A deleted mission's entries have nowhere to go and are dropped.
    fn flush(&self, core: &mut MissionCore) -> ApiResult<()> {
        if core.journal.is_empty() {
            return Ok(());
        }
        if self.removed.load(Ordering::Acquire) {
            tracing::info!(
                mission = self.id,
                entries = core.journal.len(),
                "the mission was deleted: its last journal entries are dropped"
            );
            core.journal.clear();
            return Err(ApiError::not_found(format!(
                "mission {} was deleted",
                self.id
            )));
        }
        let entries = std::mem::take(&mut core.journal);
        let failure = match self.written(entries) {
            Ok(()) => return Ok(()),
            Err(e) => e,
        };
        tracing::error!(mission = self.id, error = %failure, "the store failed; the mission stops");
        core.journal.clear();
        core.apply(
            Change::Finish {
                error: Some(failure.to_string()),
            },
            Instant::now(),
        );
        let finish = std::mem::take(&mut core.journal);
        if let Err(e) = self.written(finish) {
            tracing::error!(mission = self.id, error = %e,
                "the mission's stop was not stored either: a restart restores it as it was before the failed entries");
        }
        Err(ApiError::unavailable(failure.to_string()))
    }

    /// Appends `entries` and waits until the store has committed them (blocking).
    fn written(&self, entries: Vec<Change>) -> Result<(), Unstored> {
        let written = self.store.append(self.id, entries);
        Unstored::of(match tokio::runtime::Handle::try_current() {
            Ok(_) => tokio::task::block_in_place(|| written.blocking_recv()),
            Err(_) => written.blocking_recv(),
        })
    }

    /// Wakes the driver and every waiter.
    pub fn notify(&self) {
        self.wake.notify_one();
        self.changed.send_modify(|v| *v = v.wrapping_add(1));
    }

    /// Waits until `check` answers (`Some`), the mission is deleted (404), the server shuts down
    /// (503) or `timeout` passes (`Ok(None)`).
    pub async fn wait_for<T>(
        &self,
        app: &App,
        timeout: Duration,
        mut check: impl FnMut(&MissionCore) -> Checked<Option<T>>,
    ) -> ApiResult<Option<T>> {
        let until = tokio::time::Instant::now() + timeout;
        let mut changed = self.changed.subscribe();
        let mut shutdown = app.shutdown.subscribe();
        loop {
            changed.borrow_and_update();
            if self.is_deleted() {
                return Err(ApiError::not_found(format!(
                    "mission {} was deleted",
                    self.id
                )));
            }
            if *shutdown.borrow_and_update() {
                return Err(ApiError::unavailable("the server is shutting down"));
            }
            if let Some(v) = check(&self.core())? {
                return Ok(Some(v));
            }
            tokio::select! {
                r = changed.changed() => if r.is_err() { return Ok(None) },
                _ = shutdown.changed() => {},
                _ = tokio::time::sleep_until(until) => return Ok(None),
            }
        }
    }

    fn publish(&self, effect: Effect) {
        if let Effect::Ready(_, event) = effect {
            // No subscriber is not an error.
            let _ = self.events.send(Arc::new(event));
        }
    }
}

/// What the memory budgets count of a mission on `grid` ([`MissionSpec::memory_bytes`]); `grid`
/// passed [`MissionSpec::grid`], which refuses what does not fit a u64.
fn mission_bytes(grid: &crate::model::grid::Grid, spec: &MissionSpec) -> u64 {
    u64::try_from(spec.memory_bytes(grid, FILTER_COPIES)).unwrap_or(u64::MAX)
}

/// Why a step gave no maps at all: the mission stops with it ([`step_failure`]).
#[derive(Debug, thiserror::Error)]
pub enum StepError {
    /// The estimator could not give a map.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A variance that is not finite and positive: no valid filter state gives it.
    #[error(
        "the filter's variance at grid point {point} is {value}: its covariance is not positive definite"
    )]
    NotPositiveDefinite { point: usize, value: f64 },
    /// A mean that is not finite: no valid filter state gives it.
    #[error("the filter's mean of component {component} is not finite")]
    MeanNotFinite { component: usize },
    /// A lock of the filter was poisoned by a panic in an earlier step.
    #[error("the estimator was poisoned by an earlier failure")]
    Poisoned,
    /// The step panicked (a restore catches it; the driver's blocking task reports its own).
    #[error("the filter step panicked")]
    Panicked,
}

/// The filter's maps after a step. Maps that no valid filter state gives (a variance that is not
/// finite and positive, a mean that is not finite) are an error, never published: a covariance that
/// stopped being positive definite must not show as clarity 1.
fn maps_of(
    est: &Filter,
    step: u64,
    time_s: f64,
    visits: Vec<[f64; 2]>,
    seconds: f64,
) -> Result<StepMaps, StepError> {
    let n = est.grid().len();
    let mut clarity = vec![0.0; n];
    let mut variance = vec![0.0; n];
    est.clarity_map_into(&mut clarity)?;
    est.variance_map_into(&mut variance)?;
    let mean = (0..est.model().components)
        .map(|c| est.mean_map(c))
        .collect::<Result<Vec<_>, _>>()?;
    if let Some(i) = variance.iter().position(|v| !v.is_finite() || *v <= 0.0) {
        return Err(StepError::NotPositiveDefinite {
            point: i,
            value: variance[i],
        });
    }
    if let Some(c) = mean.iter().position(|m| m.iter().any(|v| !v.is_finite())) {
        return Err(StepError::MeanNotFinite { component: c });
    }
    Ok(StepMaps {
        step,
        time_s,
        clarity,
        variance,
        mean,
        visits,
        seconds,
        refused: Vec::new(),
    })
}

/// Logs a step whose update the filter refused.
fn log_refusal(mission: u64, maps: &StepMaps) {
    if let Some(error) = refusal_message(&maps.refused) {
        tracing::warn!(
            mission,
            step = maps.step,
            %error,
            "the filter refused the step's update; the mission goes on from its last good state"
        );
    }
}

/// The error a mission finishes with when the filter could not run a step at all, logged.
fn step_failure(mission: u64, step: u64, error: &dyn std::fmt::Display) -> String {
    tracing::error!(mission, step, %error, "the filter step failed; the mission stops");
    format!("the filter failed at step {step}: {error}")
}

/// One step of the filter, on the blocking pool ([`FixedLag::step`]): the step's readings by
/// [`crate::mission::step::filter_step`], the one the headless runner takes too, and readings of earlier
/// steps (late ones the core accepted within the horizon) at their own times, by a replay from a
/// kept copy.
///
/// An update the filter refuses changes nothing in it (see `filter_step`): the maps come back with
/// `refused` set, so the step closes on the last good state and the mission goes on. `Err` only
/// when no valid maps can be given at all (see [`maps_of`]).
pub fn run_step(
    estimator: &Mutex<Filter>,
    lag: &Mutex<FixedLag>,
    job: StepJob,
) -> Result<StepMaps, StepError> {
    let started = Instant::now();
    let mut lag = lag.lock().map_err(|_| StepError::Poisoned)?;
    let mut est = estimator.lock().map_err(|_| StepError::Poisoned)?;
    // Where the agents measured, assimilated or not, in the canonical order (the ergodic history
    // of every agent records them, as the headless runner's does).
    let mut batch = job.batch;
    crate::mission::step::canonical_order(&mut batch);
    let visits = batch.iter().map(|r| r.position).collect();
    let stepped = lag.step(&mut est, job.step, job.time_s, batch);
    if stepped.late > 0 {
        tracing::debug!(
            step = job.step,
            late = stepped.late,
            "late readings assimilated at their own times"
        );
    }
    let seconds = started.elapsed().as_secs_f64();
    let mut maps = maps_of(&est, job.step, job.time_s, visits, seconds)?;
    maps.refused = stepped.refused;
    Ok(maps)
}

/// The mission's driver: advances the clock whenever the core says it can.
async fn drive(handle: Arc<MissionHandle>) {
    let mut deleted = handle.deleted.subscribe();
    loop {
        if handle.is_deleted() {
            return;
        }
        let poll = {
            let mut core = handle.core();
            let poll = core.poll(Instant::now());
            // A failed store finished the mission: the next poll waits.
            let _ = handle.flush(&mut core);
            poll
        };
        // poll may have arbitrated or marked agents lost: wake the waiters.
        handle.changed.send_modify(|v| *v = v.wrapping_add(1));
        match poll {
            Poll::Wait(until) => {
                let sleep = async {
                    match until {
                        Some(t) => tokio::time::sleep_until(t.into()).await,
                        None => std::future::pending().await,
                    }
                };
                tokio::select! {
                    _ = handle.wake.notified() => {},
                    _ = sleep => {},
                    _ = deleted.changed() => {},
                }
            }
            Poll::Run(job) => {
                let (est, lag) = (handle.estimator.clone(), handle.lag.clone());
                let step = job.step;
                let result = tokio::task::spawn_blocking(move || run_step(&est, &lag, job)).await;
                let change = match result {
                    Ok(Ok(maps)) => {
                        log_refusal(handle.id, &maps);
                        Change::StepReady(maps)
                    }
                    Ok(Err(e)) => Change::Finish {
                        error: Some(step_failure(handle.id, step, &e)),
                    },
                    Err(e) => Change::Finish {
                        error: Some(step_failure(handle.id, step, &e)),
                    },
                };
                let effect = handle.change(change);
                handle.publish(effect);
            }
        }
    }
}

/// Waits until the store has committed (503 if it failed: the request may be repeated).
async fn durable(written: oneshot::Receiver<Result<(), StoreError>>) -> ApiResult<()> {
    Unstored::of(written.await).map_err(|e| ApiError::unavailable(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::tests_support::example_spec;
    use crate::mission::step::Reading;

    fn reading(sequence: u64, time: f64, position: [f64; 2]) -> Reading {
        Reading {
            agent: 0,
            sequence,
            time,
            position,
            values: vec![1.0, -0.5],
        }
    }

    fn bits(v: &[f64]) -> Vec<u64> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// The estimator refuses a reading outside the domain without changing anything (the check
    /// the core makes first, so here it stands for any refused update): the step closes on the last
    /// good state, predicted to the step time, exactly as a step without readings; it is counted in
    /// the mission's view; the next step assimilates again.
    #[test]
    fn a_refused_update_closes_the_step_on_the_last_good_state_and_the_mission_goes_on() {
        let spec = example_spec();
        let grid = spec.grid(1 << 30, FILTER_COPIES).unwrap();
        let filter = || {
            let config = EstimatorConfig::for_model(&spec.model, spec.assimilation);
            Mutex::new(Filter::new(grid.clone(), spec.model, config, 0.0, None).unwrap())
        };
        let (est, twin) = (filter(), filter());
        let lag = |e: &Mutex<Filter>| Mutex::new(FixedLag::new(&e.lock().unwrap(), 0));
        let (est_lag, twin_lag) = (lag(&est), lag(&twin));
        let job = |step: u64, batch: Vec<Reading>| StepJob {
            step,
            time_s: step as f64 * spec.sample_period_s,
            batch,
        };
        let first = vec![reading(0, 5.0, [130.0, 170.0])];
        let one = run_step(&est, &est_lag, job(1, first.clone())).unwrap();
        assert_eq!(one.refused, []);
        run_step(&twin, &twin_lag, job(1, first)).unwrap();

        let outside = [-5.0, 330.0];
        let refused = run_step(&est, &est_lag, job(2, vec![reading(1, 7.0, outside)])).unwrap();
        let message = refusal_message(&refused.refused).expect("the update was refused");
        assert!(message.contains("outside the domain"), "{message}");
        let empty = run_step(&twin, &twin_lag, job(2, Vec::new())).unwrap();
        assert_eq!(bits(&refused.clarity), bits(&empty.clarity));
        assert_eq!(bits(&refused.variance), bits(&empty.variance));
        for c in 0..2 {
            assert_eq!(bits(&refused.mean[c]), bits(&empty.mean[c]));
        }
        // Nothing was assimilated: clarity only decayed, and never reads 1.
        assert!(
            refused
                .clarity
                .iter()
                .zip(&one.clarity)
                .all(|(now, before)| now <= before && *now < 1.0)
        );
        assert_eq!(refused.visits, vec![outside]);

        let three = run_step(
            &est,
            &est_lag,
            job(3, vec![reading(2, 15.0, [420.0, 330.0])]),
        )
        .unwrap();
        assert_eq!(three.refused, []);
        let mut near = Vec::new();
        grid.nearest([420.0, 330.0], 1, &mut near);
        assert!(three.clarity[near[0]] > refused.clarity[near[0]]);

        // The core counts the refusal and the view reports it.
        let feasibility = crate::preflight::feasibility::report(&spec, &grid).unwrap();
        let now = Instant::now();
        let mut core = MissionCore::new(1, spec.clone(), grid.clone(), feasibility, now).unwrap();
        for maps in [one, refused, three] {
            core.apply(Change::StepReady(maps), now);
        }
        let view = core.view();
        assert_eq!(view.steps_refused, 1);
        let last = view.last_refusal.expect("the last refusal");
        assert_eq!((last.step, last.message), (2, message));
        assert_eq!(view.step, 3);
        assert_eq!(view.error, None);
    }
}
