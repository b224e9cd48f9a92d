//! The per-agent rate limit: a token bucket per (mission, agent), drawn on by every write
//! (POST, PUT, DELETE) an agent's token makes under `/api/missions/{id}/` — measurements,
//! proposals, heartbeats, rejoins, truths. An empty bucket answers 429 with `Retry-After`, before
//! the body is read and before any check, so a refused request costs little and changes nothing.
//!
//! The agent is the token's owner, found once by its hash among the mission's agents and then
//! remembered: only valid tokens get a bucket, so wrong tokens cannot fill memory (they fall
//! through to the handlers, which refuse them). Reads, the admin token and requests without a
//! token are not limited.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use axum::extract::rejection::RawPathParamsRejection;
use axum::extract::{RawPathParams, Request, State};
use axum::http::{HeaderValue, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::auth::{bearer, hash_token, same};
use super::error::ApiError;
use super::runtime::App;

/// A token bucket: `burst` requests at once, refilled at `rate` per second.
#[derive(Debug, Clone, Copy)]
struct Bucket {
    tokens: f64,
    at: Instant,
}

/// Every agent's bucket, keyed by (mission, token hash): a token belongs to one (mission, agent).
pub struct RateLimit {
    /// Requests per second; 0 turns the limit off.
    rate: f64,
    burst: f64,
    buckets: Mutex<HashMap<(u64, String), Bucket>>,
}

impl RateLimit {
    pub fn new(rate: f64, burst: f64) -> Self {
        Self {
            rate,
            burst: burst.max(1.0),
            buckets: Mutex::new(HashMap::new()),
        }
    }

    /// Takes one request from the bucket of `token_hash` in `mission`, if it has one; else the
    /// seconds until it will. `known` says whether the token is one of the mission's agents'
    /// (asked, without the buckets' lock, only until it is).
    fn take(
        &self,
        mission: u64,
        token_hash: String,
        now: Instant,
        known: impl FnOnce() -> bool,
    ) -> Result<(), f64> {
        let key = (mission, token_hash);
        let fresh = !self.lock().contains_key(&key);
        if fresh && !known() {
            return Ok(());
        }
        let mut buckets = self.lock();
        let bucket = buckets.entry(key).or_insert(Bucket {
            tokens: self.burst,
            at: now,
        });
        let elapsed = now.saturating_duration_since(bucket.at).as_secs_f64();
        bucket.tokens = (bucket.tokens + elapsed * self.rate).min(self.burst);
        bucket.at = bucket.at.max(now);
        if bucket.tokens >= 1.0 {
            bucket.tokens -= 1.0;
            Ok(())
        } else {
            Err((1.0 - bucket.tokens) / self.rate)
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<(u64, String), Bucket>> {
        self.buckets.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Forgets the buckets of missions that no longer exist.
    fn prune(&self, exists: impl Fn(u64) -> bool) {
        self.lock().retain(|(m, _), _| exists(*m));
    }
}

/// The mission id of a routed request below a mission (`/api/missions/{id}/...`): its `id` path
/// parameter as the router decoded it (`%31` is mission 1), and only on routes that have more
/// than the mission itself.
fn mission_of(path: &str, params: &RawPathParams) -> Option<u64> {
    let rest = path.strip_prefix("/api/missions/")?.split_once('/')?.1;
    (!rest.is_empty()).then_some(())?;
    params
        .iter()
        .find(|(k, _)| *k == "id")
        .and_then(|(_, v)| v.parse().ok())
}

/// Middleware: the rate limit of agents' writes.
pub async fn agent_rate(
    State((app, limit)): State<(Arc<App>, Arc<RateLimit>)>,
    params: Result<RawPathParams, RawPathParamsRejection>,
    req: Request,
    next: Next,
) -> Response {
    let write = !matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
    let id = params.ok().and_then(|p| mission_of(req.uri().path(), &p));
    let (Some(id), Some(token)) = (id, bearer(req.headers())) else {
        return next.run(req).await;
    };
    if limit.rate <= 0.0 || !write || same(token, &app.config.admin_token) {
        return next.run(req).await;
    }
    let Ok(mission) = app.mission(id) else {
        return next.run(req).await;
    };
    let hash = hash_token(token);
    let known = || {
        let core = mission.core();
        let mut found = false;
        for i in 0..core.agents.len() as u32 {
            found |= core.token_hash(i).is_some_and(|t| same(&hash, t));
        }
        if found {
            limit.prune(|m| app.mission(m).is_ok());
        }
        found
    };
    match limit.take(id, hash.clone(), Instant::now(), known) {
        Ok(()) => next.run(req).await,
        Err(wait_s) => {
            let mut res = ApiError::new(
                StatusCode::TOO_MANY_REQUESTS,
                format!(
                    "this agent's rate limit ({} requests/s, bursts of {}) is spent; retry in {:.0} ms",
                    limit.rate,
                    limit.burst,
                    (wait_s * 1000.0).ceil()
                ),
            )
            .into_response();
            // Whole seconds (RFC 9110), at least 1.
            let secs = wait_s.ceil().max(1.0) as u64;
            if let Ok(v) = HeaderValue::from_str(&secs.to_string()) {
                res.headers_mut().insert(header::RETRY_AFTER, v);
            }
            res
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn a_bucket_allows_its_burst_then_its_rate() {
        let limit = RateLimit::new(10.0, 3.0);
        let t0 = Instant::now();
        let take = |dt_ms: u64, hash: &str| {
            limit.take(1, hash.into(), t0 + Duration::from_millis(dt_ms), || true)
        };
        for _ in 0..3 {
            assert_eq!(take(0, "a"), Ok(()));
        }
        let wait = take(0, "a").unwrap_err();
        assert!((wait - 0.1).abs() < 1e-9, "{wait}");
        // Another agent's bucket is its own.
        assert_eq!(take(0, "b"), Ok(()));
        // 100 ms refill one request.
        assert_eq!(take(100, "a"), Ok(()));
        assert!(take(100, "a").is_err());
        // Never more than the burst.
        for _ in 0..3 {
            assert_eq!(take(10_000, "a"), Ok(()));
        }
        assert!(take(10_000, "a").is_err());
    }

    #[test]
    fn unknown_tokens_get_no_bucket() {
        let limit = RateLimit::new(1.0, 1.0);
        let now = Instant::now();
        for _ in 0..10 {
            assert_eq!(limit.take(1, "x".into(), now, || false), Ok(()));
        }
        assert!(limit.buckets.lock().unwrap().is_empty());
    }
}
