//! Access: the admin token for mission setup and fleet launch, per-agent tokens scoped to one
//! mission and one agent, and read-only GETs open on loopback (design.md "Security").
//!
//! Tokens are compared in constant time and never logged.

use std::net::SocketAddr;
use std::sync::Arc;

use axum::extract::{ConnectInfo, FromRequestParts, RawPathParams, Request, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, Method, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use subtle::ConstantTimeEq;

use super::error::ApiError;
use super::runtime::{App, MissionHandle};

/// A fresh random token: 32 hex digits (128 bits from the OS-seeded CSPRNG).
pub fn new_token() -> String {
    let bytes: [u8; 16] = rand::random();
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// SHA-256 of a token, hex: what the server keeps and stores instead of the token.
pub fn hash_token(token: &str) -> String {
    use sha2::{Digest, Sha256};
    Sha256::digest(token.as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Constant-time equality (the length is not secret).
pub fn same(a: &str, b: &str) -> bool {
    a.as_bytes().ct_eq(b.as_bytes()).into()
}

/// The bearer token of a request, if any.
pub fn bearer(headers: &HeaderMap) -> Option<&str> {
    let value = headers.get(header::AUTHORIZATION)?.to_str().ok()?;
    let (scheme, token) = value.split_once(' ')?;
    scheme
        .eq_ignore_ascii_case("bearer")
        .then(|| token.trim())
        .filter(|t| !t.is_empty())
}

fn require_bearer(headers: &HeaderMap) -> Result<&str, ApiError> {
    bearer(headers).ok_or_else(|| ApiError::unauthorized("missing `Authorization: Bearer <token>`"))
}

/// Proof that the request carries the admin token.
pub struct Admin;

impl FromRequestParts<Arc<App>> for Admin {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, app: &Arc<App>) -> Result<Self, ApiError> {
        let token = require_bearer(&parts.headers)?;
        if same(token, &app.config.admin_token) {
            Ok(Admin)
        } else {
            Err(ApiError::forbidden("this needs the admin token"))
        }
    }
}

/// The agent of `mission` whose token this is, if any. Every agent's hash is compared (no early
/// exit), so the time taken does not depend on which agent matched.
pub fn owner(mission: &MissionHandle, token: &str) -> Option<u32> {
    let hash = hash_token(token);
    let core = mission.core();
    let mut found = None;
    for i in 0..core.agents.len() as u32 {
        if core.token_hash(i).is_some_and(|t| same(&hash, t)) {
            found = Some(i);
        }
    }
    found
}

/// Who a request speaks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Caller {
    Admin,
    Agent(u32),
}

/// The mission of the request's path and the caller its token proves: found from the path and the
/// headers alone, before the body is read, so a request without a valid token costs no body
/// reading or parsing. 400 for a malformed mission id, 404 for no such
/// mission, 401 without a token, 403 for a token that is neither the admin's nor one of the
/// mission's agents', or, on a route of one agent (`.../agents/{agent}/...`), not that agent's.
pub struct MissionCaller {
    pub mission: Arc<MissionHandle>,
    pub caller: Caller,
}

impl FromRequestParts<Arc<App>> for MissionCaller {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, app: &Arc<App>) -> Result<Self, ApiError> {
        let params = RawPathParams::from_request_parts(parts, app)
            .await
            .map_err(|e| ApiError::bad_request(e.body_text()))?;
        let id = params
            .iter()
            .find(|(k, _)| *k == "id")
            .map(|(_, v)| v)
            .ok_or_else(|| ApiError::internal("this route has no mission id"))?;
        let id: u64 = id
            .parse()
            .map_err(|_| ApiError::bad_request(format!("invalid mission id {id:?}")))?;
        let mission = app.mission(id)?;
        let token = require_bearer(&parts.headers)?;
        let caller = if same(token, &app.config.admin_token) {
            Caller::Admin
        } else {
            match owner(&mission, token) {
                Some(i) => Caller::Agent(i),
                None => {
                    return Err(ApiError::forbidden(format!("not a token of mission {id}")));
                }
            }
        };
        let me = Self { mission, caller };
        // A route of one agent (`.../agents/{agent}/...`) is that agent's alone.
        if let Some((_, agent)) = params.iter().find(|(k, _)| *k == "agent") {
            let agent: u32 = agent
                .parse()
                .map_err(|_| ApiError::bad_request(format!("invalid agent index {agent:?}")))?;
            me.agent(agent)?;
        }
        Ok(me)
    }
}

impl MissionCaller {
    /// The caller must be `agent` itself. The refusal does not say whose token it is.
    pub fn agent(&self, agent: u32) -> Result<(), ApiError> {
        match self.caller {
            Caller::Agent(i) if i == agent => Ok(()),
            _ => Err(ApiError::forbidden(format!(
                "not agent {agent}'s token of mission {}",
                self.mission.id
            ))),
        }
    }
}

/// Checks that the request carries `agent`'s token of this mission.
pub fn agent(headers: &HeaderMap, mission: &MissionHandle, agent: u32) -> Result<(), ApiError> {
    let token = require_bearer(headers)?;
    match owner(mission, token) {
        Some(i) if i == agent => Ok(()),
        _ => Err(ApiError::forbidden(format!(
            "not agent {agent}'s token of mission {}",
            mission.id
        ))),
    }
}

/// Checks that the request carries the token of some agent of this mission, or the admin token.
pub fn any_agent(app: &App, headers: &HeaderMap, mission: &MissionHandle) -> Result<(), ApiError> {
    let token = require_bearer(headers)?;
    if same(token, &app.config.admin_token) || owner(mission, token).is_some() {
        Ok(())
    } else {
        Err(ApiError::forbidden(format!(
            "not a token of mission {}",
            mission.id
        )))
    }
}

/// Middleware: a read-only request (GET, HEAD) from outside loopback needs the admin token or a
/// token of the mission it reads, unless the server was started with open reads. Writes are
/// checked by their handlers.
pub async fn read_guard(State(app): State<Arc<App>>, req: Request, next: Next) -> Response {
    let read = matches!(*req.method(), Method::GET | Method::HEAD);
    let peer = req
        .extensions()
        .get::<ConnectInfo<SocketAddr>>()
        .map(|c| c.0);
    let local = peer.is_some_and(|p| is_loopback(p.ip()));
    let open = req.uri().path() == "/healthz";
    if !read || open || app.config.open_reads {
        return next.run(req).await;
    }
    // Loopback reads need no token, but only under one of this server's own names: a page of
    // another site that a browser resolves to 127.0.0.1 (DNS rebinding) sends its own name.
    if local && bearer(req.headers()).is_none() {
        return match host_is_ours(req.headers(), &app.config.public_addr) {
            Ok(()) => next.run(req).await,
            Err(e) => e.into_response(),
        };
    }
    if local {
        return next.run(req).await;
    }
    let allowed = match bearer(req.headers()) {
        None => Err(ApiError::unauthorized(
            "reads from outside loopback need `Authorization: Bearer <token>`",
        )),
        Some(t) if same(t, &app.config.admin_token) => Ok(()),
        Some(_) => {
            let id = req
                .uri()
                .path()
                .strip_prefix("/api/missions/")
                .and_then(|rest| rest.split('/').next())
                .and_then(|id| id.parse::<u64>().ok());
            match id.map(|id| app.mission(id)) {
                Some(Ok(m)) => any_agent(&app, req.headers(), &m),
                _ => Err(ApiError::forbidden("this needs the admin token")),
            }
        }
    };
    match allowed {
        Ok(()) => next.run(req).await,
        Err(e) => e.into_response(),
    }
}

/// Whether `ip` is a loopback address, IPv4-mapped IPv6 ones (`::ffff:127.0.0.1`, what a server
/// bound to `[::]` sees of an IPv4 loopback client) included.
pub fn is_loopback(ip: std::net::IpAddr) -> bool {
    match ip {
        std::net::IpAddr::V4(v4) => v4.is_loopback(),
        std::net::IpAddr::V6(v6) => {
            v6.is_loopback() || v6.to_ipv4_mapped().is_some_and(|v4| v4.is_loopback())
        }
    }
}

/// Checks that the `Host` header names this server: `localhost` (or a name under `.localhost`), a
/// loopback address, or the address it is bound to, with any port. 403 otherwise, naming the host.
pub fn host_is_ours(headers: &HeaderMap, bound: &SocketAddr) -> Result<(), ApiError> {
    let Some(host) = headers.get(header::HOST).and_then(|h| h.to_str().ok()) else {
        // HTTP/1.0 without Host: no browser sends that.
        return Ok(());
    };
    let name = match host.strip_prefix('[') {
        // [v6]:port
        Some(rest) => rest.split(']').next().unwrap_or(""),
        None => host.rsplit_once(':').map_or(host, |(n, _)| n),
    };
    let name = name.trim_end_matches('.').to_ascii_lowercase();
    let ours = name == "localhost"
        || name.ends_with(".localhost")
        || name
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| is_loopback(ip) || ip == bound.ip());
    if ours {
        Ok(())
    } else {
        Err(ApiError::forbidden(format!(
            "Host {host:?} is not a name of this server (reads without a token from loopback \
             must name localhost or a loopback address)"
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_32_hex_digits_and_distinct() {
        let (a, b) = (new_token(), new_token());
        assert_eq!(a.len(), 32);
        assert!(a.chars().all(|c| c.is_ascii_hexdigit()));
        assert_ne!(a, b);
        assert!(same(&a, &a.clone()));
        assert!(!same(&a, &b));
        assert!(!same(&a, &a[..31]));
    }

    #[test]
    fn only_this_servers_names_are_ours() {
        let bound: SocketAddr = "127.0.0.1:8080".parse().unwrap();
        let host = |h: &str| {
            let mut m = HeaderMap::new();
            m.insert(header::HOST, h.parse().unwrap());
            host_is_ours(&m, &bound).is_ok()
        };
        for h in [
            "localhost:8080",
            "LOCALHOST",
            "app.localhost:1",
            "127.0.0.1:8080",
            "[::1]:8080",
            "127.0.0.2",
        ] {
            assert!(host(h), "{h}");
        }
        for h in [
            "evil.example",
            "evil.example:8080",
            "localhost.evil.example",
            "10.0.0.1:8080",
        ] {
            assert!(!host(h), "{h}");
        }
        assert!(is_loopback("::ffff:127.0.0.1".parse().unwrap()));
        assert!(!is_loopback("::ffff:10.0.0.1".parse().unwrap()));
    }

    #[test]
    fn bearer_is_parsed_case_insensitively() {
        let mut h = HeaderMap::new();
        h.insert(header::AUTHORIZATION, "bearer abc".parse().unwrap());
        assert_eq!(bearer(&h), Some("abc"));
        h.insert(header::AUTHORIZATION, "Basic abc".parse().unwrap());
        assert_eq!(bearer(&h), None);
    }
}
