//! Long-lived requests, bounded: long polls (`GET .../steps/{k}`, a lockstep
//! proposal waiting for its arbitration) and event streams (`GET .../events`) each hold a
//! [`PollPermit`] while they wait. A client may hold [`PER_CLIENT`] at once, everyone together
//! [`TOTAL`]; past either the request is refused with 429 at once. Waiting requests cost every
//! change of their mission a wake-up, so they must not be unbounded.
//!
//! A client is the token it presents when that token is the admin's or one of the mission's
//! agents' (each agent its own client), else its IP address: clients without a valid token share
//! one allowance per address.

use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::sync::{Arc, Mutex};

use axum::extract::{ConnectInfo, FromRequestParts, RawPathParams};
use axum::http::StatusCode;
use axum::http::request::Parts;

use super::auth::{bearer, hash_token, owner, same};
use super::error::ApiError;
use super::runtime::App;

/// Most long-lived requests one client may hold at once.
pub const PER_CLIENT: usize = 8;
/// Most long-lived requests one address without a valid token may hold at once (the dashboards
/// of one machine: one event stream per open page).
pub const PER_ADDRESS: usize = 32;
/// Most long-lived requests all clients together may hold at once.
pub const TOTAL: usize = 1_024;

/// Who holds a long-lived request.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
enum Client {
    /// The SHA-256 of a valid token.
    Token(String),
    Address(IpAddr),
}

/// The long-lived requests held, by client.
#[derive(Default)]
pub struct Polls {
    held: Mutex<(usize, HashMap<Client, usize>)>,
}

impl Polls {
    fn acquire(self: &Arc<Self>, client: Client) -> Result<PollPermit, ApiError> {
        let mut held = self.held.lock().unwrap_or_else(|e| e.into_inner());
        let (total, by_client) = &mut *held;
        let limit = match client {
            Client::Token(_) => PER_CLIENT,
            Client::Address(_) => PER_ADDRESS,
        };
        let mine = by_client.get(&client).copied().unwrap_or(0);
        if *total >= TOTAL {
            return Err(too_many(format!(
                "the server already holds its limit of {TOTAL} long polls and event streams; retry later"
            )));
        }
        if mine >= limit {
            return Err(too_many(format!(
                "this client already holds its limit of {limit} long polls and event streams at once"
            )));
        }
        *total += 1;
        *by_client.entry(client.clone()).or_insert(0) += 1;
        Ok(PollPermit {
            polls: self.clone(),
            client: Some(client),
        })
    }

    /// Long-lived requests held now (all clients).
    pub fn held(&self) -> usize {
        self.held.lock().unwrap_or_else(|e| e.into_inner()).0
    }
}

fn too_many(message: String) -> ApiError {
    ApiError::new(StatusCode::TOO_MANY_REQUESTS, message)
}

/// One long-lived request's place, given back on drop.
pub struct PollPermit {
    polls: Arc<Polls>,
    client: Option<Client>,
}

impl Drop for PollPermit {
    fn drop(&mut self) {
        let Some(client) = self.client.take() else {
            return;
        };
        let mut held = self.polls.held.lock().unwrap_or_else(|e| e.into_inner());
        let (total, by_client) = &mut *held;
        *total = total.saturating_sub(1);
        if let Some(n) = by_client.get_mut(&client) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                by_client.remove(&client);
            }
        }
    }
}

impl FromRequestParts<Arc<App>> for PollPermit {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, app: &Arc<App>) -> Result<Self, ApiError> {
        let token = bearer(&parts.headers).map(str::to_owned);
        let token = token.as_deref();
        let mission = RawPathParams::from_request_parts(parts, app)
            .await
            .ok()
            .and_then(|p| {
                p.iter()
                    .find(|(k, _)| *k == "id")
                    .and_then(|(_, v)| v.parse::<u64>().ok())
            })
            .and_then(|id| app.mission(id).ok());
        let valid = token.is_some_and(|t| {
            same(t, &app.config.admin_token)
                || mission.as_ref().is_some_and(|m| owner(m, t).is_some())
        });
        let client = match token {
            Some(t) if valid => Client::Token(hash_token(t)),
            _ => {
                let ip = parts
                    .extensions
                    .get::<ConnectInfo<SocketAddr>>()
                    .map_or(IpAddr::from([0, 0, 0, 0]), |c| c.0.ip());
                Client::Address(ip)
            }
        };
        app.polls.acquire(client)
    }
}
