//! Access: the admin token for mission setup and fleet launch, per-agent tokens scoped to one
//! mission and one agent, and read-only GETs open on loopback (DESIGN "Security").
//!
//! Tokens are compared in constant time and never logged.

use std::net::SocketAddr;
use std::sync::Arc;

use axum::extract::{ConnectInfo, FromRequestParts, Request, State};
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

/// Checks that the request carries `agent`'s token of this mission.
pub fn agent(headers: &HeaderMap, mission: &MissionHandle, agent: u32) -> Result<(), ApiError> {
    let hash = hash_token(require_bearer(headers)?);
    let core = mission.core();
    match core.token_hash(agent) {
        Some(t) if same(&hash, t) => Ok(()),
        _ => {
            // Say whose token it is when it belongs to another agent of the mission.
            let owner = (0..core.agents.len() as u32)
                .find(|&i| core.token_hash(i).is_some_and(|t| same(&hash, t)));
            Err(match owner {
                Some(o) => ApiError::forbidden(format!(
                    "this is agent {o}'s token; it cannot act as agent {agent}"
                )),
                None => ApiError::forbidden(format!(
                    "not agent {agent}'s token of mission {}",
                    mission.id
                )),
            })
        }
    }
}

/// Checks that the request carries the token of some agent of this mission, or the admin token.
pub fn any_agent(app: &App, headers: &HeaderMap, mission: &MissionHandle) -> Result<(), ApiError> {
    let token = require_bearer(headers)?;
    if same(token, &app.config.admin_token) {
        return Ok(());
    }
    let hash = hash_token(token);
    let core = mission.core();
    let mut ok = false;
    for i in 0..core.agents.len() as u32 {
        // No early exit: the time taken does not depend on which agent matched.
        ok |= core.token_hash(i).is_some_and(|t| same(&hash, t));
    }
    if ok {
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
    let local = peer.is_some_and(|p| p.ip().is_loopback());
    let open = req.uri().path() == "/healthz";
    if !read || local || open || app.config.open_reads {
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
    fn bearer_is_parsed_case_insensitively() {
        let mut h = HeaderMap::new();
        h.insert(header::AUTHORIZATION, "bearer abc".parse().unwrap());
        assert_eq!(bearer(&h), Some("abc"));
        h.insert(header::AUTHORIZATION, "Basic abc".parse().unwrap());
        assert_eq!(bearer(&h), None);
    }
}
