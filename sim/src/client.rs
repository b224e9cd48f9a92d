//! The one blocking client of the mission server's HTTP API (server/docs/api.md): the agent process
//! ([`crate::remote`]), the launcher and demo ([`crate::launch`]) and the end-to-end tests (tests/)
//! all speak to a server through it.
//!
//! A [`Client`] holds a base URL, an optional token (sent as `Authorization: Bearer`), its timeouts
//! and, for the agent process, a retry policy. It has one method per route, taking and returning the
//! wire types of [`clarity_server::api`]; a route that answers with anything but success is a
//! [`ClientError::Refused`] holding the status, the server's [`ErrorBody`] (`{error, field}`) and
//! `Retry-After`, so a caller can branch, and a test can assert, on them. [`Client::get`] and
//! [`Client::post`] reach any JSON route as any type, and [`Client::raw`] sends bytes as they are
//! (for the tests that send malformed requests on purpose).
//!
//! Retries ([`ClientBuilder::retry_for`], off by default): a request that gets no answer, a 5xx or a
//! 429 (the server's per-agent rate limit) is sent again with exponential backoff (100 ms doubling
//! to 5 s) until it gets another answer or the time is up ([`ClientError::Unreachable`]). The
//! agent's requests are idempotent (proposals and measurements by (agent, step) and (agent,
//! sequence)), so a repeat after a lost answer is safe.

use crate::scenario::Scenario;
use clarity_server::api::{
    AgentCredentials, AgentView, ClockSpec, ControllerKind, ErrorBody, FleetAt, FleetRequest,
    FleetSeriesStep, FleetStart, FleetView, HistoryPoint, MapView, MeasurementAck,
    MeasurementBatch, MissionSpec, MissionStatus, MissionView, PointView, Proposal,
    ProposalOutcome, RegisterAgent, Rejoined, RobotKind, StatsView, StepState, Telemetry,
    TruthUpload,
};
use reqwest::header::{AUTHORIZATION, CONTENT_TYPE, RETRY_AFTER};
use serde::Serialize;
use serde::de::DeserializeOwned;
use std::fmt;
use std::time::{Duration, Instant};
use thiserror::Error;

pub use reqwest::header::HeaderMap;
pub use reqwest::{Method, StatusCode};

/// Why a request did not give what its method returns.
#[derive(Debug, Error)]
pub enum ClientError {
    /// The HTTP client could not be built.
    #[error("HTTP client: {0}")]
    Setup(#[source] reqwest::Error),
    /// No answer (connection refused or reset, a timeout, a body that stopped arriving).
    #[error("{method} {path}: no answer: {source}")]
    Transport {
        method: Method,
        path: String,
        #[source]
        source: reqwest::Error,
    },
    /// Retrying: nothing but transport errors, 5xx and 429 answers for `seconds`.
    #[error("{method} {path}: no answer for {seconds:.0} s: {last}")]
    Unreachable {
        method: Method,
        path: String,
        seconds: f64,
        /// The last transport error or status.
        last: String,
    },
    /// An answer that is not a success.
    #[error("{0}")]
    Refused(Box<Refusal>),
    /// A success whose body is not what the route answers.
    #[error("{method} {path}: the answer is not the expected JSON: {reason}")]
    BadAnswer {
        method: Method,
        path: String,
        reason: String,
    },
    /// [`Client::wait_finished`] gave up.
    #[error("mission {mission} did not finish within {seconds:.0} s (at step {step})")]
    NotFinished {
        mission: u64,
        seconds: f64,
        step: u64,
    },
}

/// A refusal: the request, the status and what the server said.
#[derive(Debug, Clone)]
pub struct Refusal {
    pub method: Method,
    pub path: String,
    pub status: StatusCode,
    /// The body as the API documents every refusal (`{"error", "field"}`), if it is that.
    pub body: Option<ErrorBody>,
    /// The body as text.
    pub text: String,
    /// `Retry-After` in whole seconds (429).
    pub retry_after: Option<u64>,
}

impl fmt::Display for Refusal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} {}: {}: {}",
            self.method, self.path, self.status, self.text
        )
    }
}

impl ClientError {
    /// The refusal, if the server answered with one.
    pub fn refusal(&self) -> Option<&Refusal> {
        match self {
            ClientError::Refused(r) => Some(r),
            _ => None,
        }
    }

    /// The status of a refusal.
    pub fn status(&self) -> Option<StatusCode> {
        self.refusal().map(|r| r.status)
    }

    /// The server's `{error, field}` of a refusal.
    pub fn error_body(&self) -> Option<&ErrorBody> {
        self.refusal().and_then(|r| r.body.as_ref())
    }

    /// Whether the request timed out (the client's timeout, not the server's answer).
    pub fn is_timeout(&self) -> bool {
        matches!(self, ClientError::Transport { source, .. } if source.is_timeout())
    }
}

/// Any answer, as it came: what [`Client::raw`] returns.
#[derive(Debug, Clone)]
pub struct RawAnswer {
    pub status: StatusCode,
    pub headers: HeaderMap,
    pub body: Vec<u8>,
}

impl RawAnswer {
    /// The body as text (lossy).
    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }

    /// The body as JSON `T`.
    pub fn json<T: DeserializeOwned>(&self) -> serde_json::Result<T> {
        serde_json::from_slice(&self.body)
    }

    /// A header's value, if it is text.
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.get(name).and_then(|v| v.to_str().ok())
    }
}

/// `GET /healthz`.
#[derive(Debug, Clone, PartialEq, Eq, serde::Deserialize)]
pub struct Health {
    pub status: String,
    pub version: String,
}

/// A map of `GET /api/missions/{id}/maps/...`; the component of those that have one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MapKind {
    Clarity,
    Mean(usize),
    Variance,
    Truth(usize),
    Error(usize),
}

impl MapKind {
    fn query(self) -> (&'static str, Option<usize>) {
        match self {
            MapKind::Clarity => ("clarity", None),
            MapKind::Mean(c) => ("mean", Some(c)),
            MapKind::Variance => ("variance", None),
            MapKind::Truth(c) => ("truth", Some(c)),
            MapKind::Error(c) => ("error", Some(c)),
        }
    }
}

/// How a request authenticates.
#[derive(Clone)]
enum Auth {
    Bearer(String),
    /// The whole `Authorization` header value.
    Header(String),
}

/// Options of a [`Client`]: [`Client::builder`].
#[derive(Debug, Clone)]
pub struct ClientBuilder {
    base: String,
    token: Option<String>,
    timeout: Duration,
    connect_timeout: Option<Duration>,
    give_up: Option<Duration>,
    pooled: bool,
}

impl ClientBuilder {
    /// The bearer token of every request.
    pub fn token(mut self, token: &str) -> Self {
        self.token = Some(token.to_string());
        self
    }

    /// The whole request's timeout (default 60 s; a long poll holds a request up to 25 s).
    pub fn timeout(mut self, timeout: Duration) -> Self {
        self.timeout = timeout;
        self
    }

    /// The connection's timeout (default: the request's).
    pub fn connect_timeout(mut self, timeout: Duration) -> Self {
        self.connect_timeout = Some(timeout);
        self
    }

    /// Retry transport errors, 5xx and 429 answers for up to `give_up` (module docs).
    pub fn retry_for(mut self, give_up: Duration) -> Self {
        self.give_up = Some(give_up);
        self
    }

    /// A fresh connection for every request: after a 413 the server closes the connection without
    /// reading the rest of the body, and a pooled connection would be dead.
    pub fn fresh_connections(mut self) -> Self {
        self.pooled = false;
        self
    }

    pub fn build(self) -> Result<Client, ClientError> {
        let mut http = reqwest::blocking::Client::builder().timeout(self.timeout);
        if let Some(t) = self.connect_timeout {
            http = http.connect_timeout(t);
        }
        if !self.pooled {
            http = http.pool_max_idle_per_host(0);
        }
        Ok(Client {
            http: http.build().map_err(ClientError::Setup)?,
            base: self.base.trim_end_matches('/').to_string(),
            auth: self.token.map(Auth::Bearer),
            give_up: self.give_up,
        })
    }
}

/// A blocking client of one server (module docs). Cloning it is cheap and shares its connections.
#[derive(Clone)]
pub struct Client {
    http: reqwest::blocking::Client,
    base: String,
    auth: Option<Auth>,
    give_up: Option<Duration>,
}

impl fmt::Debug for Client {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // Never the token.
        f.debug_struct("Client")
            .field("base", &self.base)
            .field("authenticated", &self.auth.is_some())
            .field("give_up", &self.give_up)
            .finish()
    }
}

const NO_BODY: Option<&()> = None;

impl Client {
    /// The options for a client of the server at `base` (`http://127.0.0.1:8080`).
    pub fn builder(base: &str) -> ClientBuilder {
        ClientBuilder {
            base: base.to_string(),
            token: None,
            timeout: Duration::from_secs(60),
            connect_timeout: None,
            give_up: None,
            pooled: true,
        }
    }

    /// A client of the server at `base` without a token, with the default options.
    pub fn new(base: &str) -> Result<Self, ClientError> {
        Self::builder(base).build()
    }

    /// The same client (same connections and options) with `token`.
    pub fn with_token(&self, token: &str) -> Self {
        Self {
            auth: Some(Auth::Bearer(token.to_string())),
            ..self.clone()
        }
    }

    /// The same client without a token.
    pub fn without_token(&self) -> Self {
        Self {
            auth: None,
            ..self.clone()
        }
    }

    /// The same client sending `value` as the whole `Authorization` header (other schemes, broken
    /// headers: for the tests of authentication).
    pub fn with_authorization(&self, value: &str) -> Self {
        Self {
            auth: Some(Auth::Header(value.to_string())),
            ..self.clone()
        }
    }

    /// The base URL, without a trailing `/`.
    pub fn base(&self) -> &str {
        &self.base
    }

    // -----------------------------------------------------------------------------------------
    // Requests
    // -----------------------------------------------------------------------------------------

    /// Sends `method path` with `body` (bytes and content type), retrying if so built; the answer
    /// as it came.
    fn send(
        &self,
        method: Method,
        path: &str,
        body: Option<(Vec<u8>, Option<&str>)>,
    ) -> Result<RawAnswer, ClientError> {
        let url = format!("{}{path}", self.base);
        let started = Instant::now();
        let mut wait = Duration::from_millis(100);
        loop {
            let mut req = self.http.request(method.clone(), &url);
            match &self.auth {
                None => {}
                Some(Auth::Bearer(t)) => req = req.bearer_auth(t),
                Some(Auth::Header(h)) => req = req.header(AUTHORIZATION, h),
            }
            if let Some((bytes, content_type)) = &body {
                if let Some(t) = content_type {
                    req = req.header(CONTENT_TYPE, *t);
                }
                req = req.body(bytes.clone());
            }
            let last = match req.send() {
                Ok(resp)
                    if self.give_up.is_none()
                        || !(resp.status().is_server_error()
                            || resp.status() == StatusCode::TOO_MANY_REQUESTS) =>
                {
                    let status = resp.status();
                    let headers = resp.headers().clone();
                    let body = resp.bytes().map_err(|source| ClientError::Transport {
                        method: method.clone(),
                        path: path.to_string(),
                        source,
                    })?;
                    return Ok(RawAnswer {
                        status,
                        headers,
                        body: body.to_vec(),
                    });
                }
                // Retrying: 5xx and 429 are waited out like a lost answer.
                Ok(resp) => resp.status().to_string(),
                Err(source) => {
                    if self.give_up.is_none() {
                        return Err(ClientError::Transport {
                            method,
                            path: path.to_string(),
                            source,
                        });
                    }
                    source.to_string()
                }
            };
            let give_up = self.give_up.unwrap_or_default();
            if started.elapsed() >= give_up {
                return Err(ClientError::Unreachable {
                    method,
                    path: path.to_string(),
                    seconds: started.elapsed().as_secs_f64(),
                    last,
                });
            }
            std::thread::sleep(wait);
            wait = (wait * 2).min(Duration::from_secs(5));
        }
    }

    /// Sends `body` as JSON; the answer if it is a success, else [`ClientError::Refused`].
    fn request<B: Serialize + ?Sized>(
        &self,
        method: Method,
        path: &str,
        body: Option<&B>,
    ) -> Result<RawAnswer, ClientError> {
        let answer = self.send_json(method.clone(), path, body)?;
        if answer.status.is_success() {
            Ok(answer)
        } else {
            Err(refused(method, path, answer))
        }
    }

    /// Sends `body` as JSON to any route and returns any answer as it came (only a transport error
    /// is an error): for the tests that count or pin statuses, successes included.
    pub fn send_json<B: Serialize + ?Sized>(
        &self,
        method: Method,
        path: &str,
        body: Option<&B>,
    ) -> Result<RawAnswer, ClientError> {
        let bytes = match body {
            Some(b) => Some((
                serde_json::to_vec(b).map_err(|e| ClientError::BadAnswer {
                    method: method.clone(),
                    path: path.to_string(),
                    reason: format!("the request does not serialise: {e}"),
                })?,
                Some("application/json"),
            )),
            None => None,
        };
        self.send(method, path, bytes)
    }

    /// A request whose success is JSON `T`.
    fn call<T: DeserializeOwned, B: Serialize + ?Sized>(
        &self,
        method: Method,
        path: &str,
        body: Option<&B>,
    ) -> Result<T, ClientError> {
        let answer = self.request(method.clone(), path, body)?;
        parse(method, path, &answer.body)
    }

    /// A request whose success has no body worth reading (204).
    fn call_empty<B: Serialize + ?Sized>(
        &self,
        method: Method,
        path: &str,
        body: Option<&B>,
    ) -> Result<(), ClientError> {
        self.request(method, path, body).map(|_| ())
    }

    /// A GET whose success is text.
    fn text(&self, path: &str) -> Result<String, ClientError> {
        let answer = self.request(Method::GET, path, NO_BODY)?;
        String::from_utf8(answer.body).map_err(|e| ClientError::BadAnswer {
            method: Method::GET,
            path: path.to_string(),
            reason: e.to_string(),
        })
    }

    /// `GET path` (under the base URL) as JSON `T`: any route, for what has no method here.
    pub fn get<T: DeserializeOwned>(&self, path: &str) -> Result<T, ClientError> {
        self.call(Method::GET, path, NO_BODY)
    }

    /// `POST body` as JSON to `path` and the JSON answer as `T`: any route, any body.
    pub fn post<B: Serialize + ?Sized, T: DeserializeOwned>(
        &self,
        path: &str,
        body: &B,
    ) -> Result<T, ClientError> {
        self.call(Method::POST, path, Some(body))
    }

    /// `GET path`: the bytes of its successful answer.
    pub fn get_bytes(&self, path: &str) -> Result<Vec<u8>, ClientError> {
        self.request(Method::GET, path, NO_BODY).map(|a| a.body)
    }

    /// Sends `body` exactly as given (with the `Content-Type` `content_type`, if any) and returns
    /// any answer as it came: for requests the typed methods cannot make (malformed bytes, wrong
    /// methods, limits). Only a transport error is an error.
    pub fn raw(
        &self,
        method: Method,
        path: &str,
        body: Option<&[u8]>,
        content_type: Option<&str>,
    ) -> Result<RawAnswer, ClientError> {
        self.send(method, path, body.map(|b| (b.to_vec(), content_type)))
    }

    // -----------------------------------------------------------------------------------------
    // Routes
    // -----------------------------------------------------------------------------------------

    /// `GET /healthz`.
    pub fn health(&self) -> Result<Health, ClientError> {
        self.get("/healthz")
    }

    /// `GET /metrics`: the Prometheus text.
    pub fn metrics(&self) -> Result<String, ClientError> {
        self.text("/metrics")
    }

    /// `GET /api/openapi.json`.
    pub fn openapi(&self) -> Result<serde_json::Value, ClientError> {
        self.get("/api/openapi.json")
    }

    /// `GET /api/missions`.
    pub fn missions(&self) -> Result<Vec<MissionView>, ClientError> {
        self.get("/api/missions")
    }

    /// `POST /api/missions` (admin).
    pub fn create(&self, spec: &MissionSpec) -> Result<MissionView, ClientError> {
        self.post("/api/missions", spec)
    }

    /// `GET /api/missions/{id}`.
    pub fn mission(&self, id: u64) -> Result<MissionView, ClientError> {
        self.get(&mission_path(id))
    }

    /// `DELETE /api/missions/{id}` (admin).
    pub fn delete_mission(&self, id: u64) -> Result<(), ClientError> {
        self.call_empty(Method::DELETE, &mission_path(id), NO_BODY)
    }

    /// `POST /api/missions/{id}/pause` (admin).
    pub fn pause(&self, id: u64) -> Result<MissionView, ClientError> {
        self.call(
            Method::POST,
            &format!("{}/pause", mission_path(id)),
            NO_BODY,
        )
    }

    /// `POST /api/missions/{id}/resume` (admin).
    pub fn resume(&self, id: u64) -> Result<MissionView, ClientError> {
        self.call(
            Method::POST,
            &format!("{}/resume", mission_path(id)),
            NO_BODY,
        )
    }

    /// `POST /api/missions/{id}/agents` (admin).
    pub fn register(
        &self,
        id: u64,
        agent: &RegisterAgent,
    ) -> Result<AgentCredentials, ClientError> {
        self.post(&format!("{}/agents", mission_path(id)), agent)
    }

    /// `GET /api/missions/{id}/agents`.
    pub fn agents(&self, id: u64) -> Result<Vec<AgentView>, ClientError> {
        self.get(&format!("{}/agents", mission_path(id)))
    }

    /// `POST /api/missions/{id}/agents/{agent}/rejoin` (that agent).
    pub fn rejoin(&self, id: u64, agent: u32) -> Result<Rejoined, ClientError> {
        let path = format!("{}/agents/{agent}/rejoin", mission_path(id));
        self.call(Method::POST, &path, NO_BODY)
    }

    /// `POST /api/missions/{id}/agents/{agent}/heartbeat` (that agent).
    pub fn heartbeat(&self, id: u64, agent: u32, t: &Telemetry) -> Result<(), ClientError> {
        let path = format!("{}/agents/{agent}/heartbeat", mission_path(id));
        self.call_empty(Method::POST, &path, Some(t))
    }

    /// `POST /api/missions/{id}/agents/{agent}/proposals` (that agent; lockstep: a long poll until
    /// the step's arbitration).
    pub fn propose(
        &self,
        id: u64,
        agent: u32,
        proposal: &Proposal,
    ) -> Result<ProposalOutcome, ClientError> {
        let path = format!("{}/agents/{agent}/proposals", mission_path(id));
        self.post(&path, proposal)
    }

    /// `POST /api/missions/{id}/measurements` (the batch's agent).
    pub fn post_measurements(
        &self,
        id: u64,
        batch: &MeasurementBatch,
    ) -> Result<MeasurementAck, ClientError> {
        self.post(&format!("{}/measurements", mission_path(id)), batch)
    }

    /// `GET /api/missions/{id}/steps/{k}?format=f64`: a long poll; `None` when it ended without the
    /// step (204: ask again). The maps come as f64 bytes, the same values as the JSON form's.
    pub fn step(&self, id: u64, k: u64) -> Result<Option<StepState>, ClientError> {
        let path = format!("{}/steps/{k}?format=f64", mission_path(id));
        let answer = self.request(Method::GET, &path, NO_BODY)?;
        if answer.status == StatusCode::NO_CONTENT {
            return Ok(None);
        }
        StepState::from_f64_body(&answer.body)
            .map(Some)
            .map_err(|e| ClientError::BadAnswer {
                method: Method::GET,
                path,
                reason: e.to_string(),
            })
    }

    /// `PUT /api/missions/{id}/truth` (an agent of the mission, or admin).
    pub fn put_truth(&self, id: u64, truth: &TruthUpload) -> Result<(), ClientError> {
        self.call_empty(
            Method::PUT,
            &format!("{}/truth", mission_path(id)),
            Some(truth),
        )
    }

    /// `GET /api/missions/{id}/maps/{kind}` (`?component=c` for those with one), at `step` or the
    /// latest.
    pub fn map(&self, id: u64, kind: MapKind, step: Option<u64>) -> Result<MapView, ClientError> {
        self.get(&map_path(id, kind, step, false))
    }

    /// The same map as `?format=f32`: its values as little-endian f32.
    pub fn map_f32(
        &self,
        id: u64,
        kind: MapKind,
        step: Option<u64>,
    ) -> Result<Vec<f32>, ClientError> {
        let path = map_path(id, kind, step, true);
        let bytes = self.get_bytes(&path)?;
        if bytes.len() % 4 != 0 {
            return Err(ClientError::BadAnswer {
                method: Method::GET,
                path,
                reason: format!("{} bytes are not f32 values", bytes.len()),
            });
        }
        Ok(bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }

    /// `GET /api/missions/{id}/point?x=&y=` (`&step=k` at a past step's nearest grid node).
    pub fn point(
        &self,
        id: u64,
        x: f64,
        y: f64,
        step: Option<u64>,
    ) -> Result<PointView, ClientError> {
        let mut path = format!("{}/point?x={x}&y={y}", mission_path(id));
        if let Some(k) = step {
            path.push_str(&format!("&step={k}"));
        }
        self.get(&path)
    }

    /// `GET /api/missions/{id}/stats`, over `[x0, y0, x1, y1]` or the whole domain.
    pub fn stats(&self, id: u64, rect: Option<[f64; 4]>) -> Result<StatsView, ClientError> {
        let mut path = format!("{}/stats", mission_path(id));
        if let Some([x0, y0, x1, y1]) = rect {
            path.push_str(&format!("?x0={x0}&y0={y0}&x1={x1}&y1={y1}"));
        }
        self.get(&path)
    }

    /// `GET /api/missions/{id}/history`.
    pub fn history(&self, id: u64) -> Result<Vec<HistoryPoint>, ClientError> {
        self.get(&format!("{}/history", mission_path(id)))
    }

    /// `GET /api/missions/{id}/series.csv`.
    pub fn series_csv(&self, id: u64) -> Result<String, ClientError> {
        self.text(&format!("{}/series.csv", mission_path(id)))
    }

    /// `GET /api/missions/{id}/recording.rrd` (`?every=n`).
    pub fn recording(&self, id: u64, every: Option<usize>) -> Result<Vec<u8>, ClientError> {
        let mut path = format!("{}/recording.rrd", mission_path(id));
        if let Some(n) = every {
            path.push_str(&format!("?every={n}"));
        }
        self.get_bytes(&path)
    }

    /// `GET /api/missions/{id}/trajectories` at `step` or the latest.
    pub fn trajectories(&self, id: u64, step: Option<u64>) -> Result<FleetAt, ClientError> {
        let mut path = format!("{}/trajectories", mission_path(id));
        if let Some(k) = step {
            path.push_str(&format!("?step={k}"));
        }
        self.get(&path)
    }

    /// `GET /api/missions/{id}/agents/series?from=&to=`.
    pub fn agent_series(
        &self,
        id: u64,
        from: Option<u64>,
        to: Option<u64>,
    ) -> Result<Vec<FleetSeriesStep>, ClientError> {
        self.get(&series_path(id, "series", from, to))
    }

    /// `GET /api/missions/{id}/agents/series.csv?from=&to=`.
    pub fn agent_series_csv(
        &self,
        id: u64,
        from: Option<u64>,
        to: Option<u64>,
    ) -> Result<String, ClientError> {
        self.text(&series_path(id, "series.csv", from, to))
    }

    /// `POST /api/missions/{id}/fleet` (admin): launches agent processes.
    pub fn launch(&self, id: u64, request: &FleetRequest) -> Result<FleetView, ClientError> {
        self.post(&format!("{}/fleet", mission_path(id)), request)
    }

    /// `GET /api/missions/{id}/fleet`.
    pub fn fleet(&self, id: u64) -> Result<FleetView, ClientError> {
        self.get(&format!("{}/fleet", mission_path(id)))
    }

    /// `DELETE /api/missions/{id}/fleet` (admin): once every process has exited.
    pub fn stop_fleet(&self, id: u64) -> Result<FleetView, ClientError> {
        self.call(
            Method::DELETE,
            &format!("{}/fleet", mission_path(id)),
            NO_BODY,
        )
    }

    // -----------------------------------------------------------------------------------------
    // Simulated missions (the demo and the tests)
    // -----------------------------------------------------------------------------------------

    /// Creates the simulated mission of `scenario` (admin).
    pub fn create_mission(
        &self,
        scenario: &Scenario,
        seed: u64,
        separation_m: f64,
        clock: ClockSpec,
    ) -> Result<MissionView, ClientError> {
        self.create(&scenario.mission_spec(seed, separation_m, clock))
    }

    /// Launches `count` agent processes flying `controller` "from base" (admin).
    pub fn launch_fleet(
        &self,
        id: u64,
        count: usize,
        controller: ControllerKind,
    ) -> Result<FleetView, ClientError> {
        self.launch(
            id,
            &FleetRequest {
                // Past u32 the server refuses it as past its limit, as it would the count itself.
                count: u32::try_from(count).unwrap_or(u32::MAX),
                robot: RobotKind::SingleIntegrator,
                controller,
                start: FleetStart::FromBase,
            },
        )
    }

    /// Polls the mission until it has finished or `timeout` passes.
    pub fn wait_finished(&self, id: u64, timeout: Duration) -> Result<MissionView, ClientError> {
        let until = Instant::now() + timeout;
        loop {
            let view = self.mission(id)?;
            if view.status == MissionStatus::Finished {
                return Ok(view);
            }
            if Instant::now() >= until {
                return Err(ClientError::NotFinished {
                    mission: id,
                    seconds: timeout.as_secs_f64(),
                    step: view.step,
                });
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

fn mission_path(id: u64) -> String {
    format!("/api/missions/{id}")
}

fn map_path(id: u64, kind: MapKind, step: Option<u64>, f32: bool) -> String {
    let (name, component) = kind.query();
    let mut query = Vec::new();
    if let Some(c) = component {
        query.push(format!("component={c}"));
    }
    if let Some(k) = step {
        query.push(format!("step={k}"));
    }
    if f32 {
        query.push("format=f32".to_string());
    }
    let mut path = format!("{}/maps/{name}", mission_path(id));
    if !query.is_empty() {
        path.push('?');
        path.push_str(&query.join("&"));
    }
    path
}

fn series_path(id: u64, route: &str, from: Option<u64>, to: Option<u64>) -> String {
    let mut query = Vec::new();
    if let Some(f) = from {
        query.push(format!("from={f}"));
    }
    if let Some(t) = to {
        query.push(format!("to={t}"));
    }
    let mut path = format!("{}/agents/{route}", mission_path(id));
    if !query.is_empty() {
        path.push('?');
        path.push_str(&query.join("&"));
    }
    path
}

fn refused(method: Method, path: &str, answer: RawAnswer) -> ClientError {
    let retry_after = answer
        .header(RETRY_AFTER.as_str())
        .and_then(|v| v.trim().parse().ok());
    ClientError::Refused(Box::new(Refusal {
        method,
        path: path.to_string(),
        status: answer.status,
        body: serde_json::from_slice(&answer.body).ok(),
        text: String::from_utf8_lossy(&answer.body).into_owned(),
        retry_after,
    }))
}

fn parse<T: DeserializeOwned>(method: Method, path: &str, body: &[u8]) -> Result<T, ClientError> {
    serde_json::from_slice(body).map_err(|e| ClientError::BadAnswer {
        method,
        path: path.to_string(),
        reason: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn map_paths_carry_their_component_step_and_format() {
        assert_eq!(
            map_path(3, MapKind::Clarity, None, false),
            "/api/missions/3/maps/clarity"
        );
        assert_eq!(
            map_path(3, MapKind::Mean(1), Some(7), true),
            "/api/missions/3/maps/mean?component=1&step=7&format=f32"
        );
        assert_eq!(
            map_path(3, MapKind::Variance, Some(2), false),
            "/api/missions/3/maps/variance?step=2"
        );
        assert_eq!(
            series_path(4, "series.csv", Some(2), None),
            "/api/missions/4/agents/series.csv?from=2"
        );
    }

    #[test]
    fn a_refusal_keeps_the_status_the_error_body_and_retry_after() {
        let mut headers = HeaderMap::new();
        headers.insert(RETRY_AFTER, "3".parse().unwrap());
        let answer = RawAnswer {
            status: StatusCode::TOO_MANY_REQUESTS,
            headers,
            body: br#"{"error":"rate limit","field":null}"#.to_vec(),
        };
        let e = refused(Method::POST, "/api/missions/1/measurements", answer);
        assert_eq!(e.status(), Some(StatusCode::TOO_MANY_REQUESTS));
        assert_eq!(
            e.error_body(),
            Some(&ErrorBody {
                error: "rate limit".into(),
                field: None
            })
        );
        assert_eq!(e.refusal().and_then(|r| r.retry_after), Some(3));
        assert_eq!(
            e.to_string(),
            "POST /api/missions/1/measurements: 429 Too Many Requests: \
             {\"error\":\"rate limit\",\"field\":null}"
        );
    }

    #[test]
    fn the_debug_form_never_shows_the_token() {
        let c = Client::new("http://127.0.0.1:1/")
            .unwrap()
            .with_token("s3cret");
        assert_eq!(c.base(), "http://127.0.0.1:1");
        assert!(!format!("{c:?}").contains("s3cret"));
    }

    #[test]
    fn no_answer_without_retries_is_a_transport_error_and_with_them_unreachable() {
        // A port nothing listens on: bind one and close it.
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let url = format!("http://127.0.0.1:{port}");
        let e = Client::new(&url).unwrap().health().unwrap_err();
        assert!(matches!(e, ClientError::Transport { .. }), "{e}");
        let e = Client::builder(&url)
            .retry_for(Duration::from_millis(250))
            .build()
            .unwrap()
            .health()
            .unwrap_err();
        assert!(matches!(e, ClientError::Unreachable { .. }), "{e}");
    }
}
