//! The one error type of the HTTP service and the extractors that turn malformed requests into it.
//!
//! Every refusal is a JSON [`ErrorBody`] `{"error", "field"}`: 400 for a body that is not JSON,
//! 422 for JSON that does not make a valid value (the field is its JSON path, e.g.
//! `model.temporal.lengthscale_s`), 401/403 for missing or wrong tokens, 404/409/410 for the state
//! of the mission. Handlers only ever see valid values.

use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, PathRejection, QueryRejection};
use axum::extract::{FromRequest, FromRequestParts, Path, Query, Request};
use axum::http::StatusCode;
use axum::http::request::Parts;
use axum::response::{IntoResponse, Response};
use serde::de::DeserializeOwned;

use super::strict::Strict;
use crate::api::{ErrorBody, FieldError};
use crate::mission::refusal::{Refusal, RefusalKind};

/// An error answer: status, message and the offending field.
#[derive(Debug, Clone, PartialEq)]
pub struct ApiError {
    pub status: StatusCode,
    pub message: String,
    pub field: Option<String>,
}

impl ApiError {
    pub fn new(status: StatusCode, message: impl Into<String>) -> Self {
        Self {
            status,
            message: message.into(),
            field: None,
        }
    }

    pub fn with_field(mut self, field: impl Into<String>) -> Self {
        self.field = Some(field.into());
        self
    }

    /// 422 naming `field`.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::new(StatusCode::UNPROCESSABLE_ENTITY, message).with_field(field)
    }

    pub fn bad_request(message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, message)
    }

    pub fn unauthorized(message: impl Into<String>) -> Self {
        Self::new(StatusCode::UNAUTHORIZED, message)
    }

    pub fn forbidden(message: impl Into<String>) -> Self {
        Self::new(StatusCode::FORBIDDEN, message)
    }

    pub fn not_found(message: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, message)
    }

    pub fn conflict(message: impl Into<String>) -> Self {
        Self::new(StatusCode::CONFLICT, message)
    }

    pub fn gone(message: impl Into<String>) -> Self {
        Self::new(StatusCode::GONE, message)
    }

    pub fn unavailable(message: impl Into<String>) -> Self {
        Self::new(StatusCode::SERVICE_UNAVAILABLE, message)
    }

    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, message)
    }
}

impl From<FieldError> for ApiError {
    fn from(e: FieldError) -> Self {
        ApiError::invalid(e.field, e.message)
    }
}

impl From<Refusal> for ApiError {
    fn from(r: Refusal) -> Self {
        let status = match r.kind {
            RefusalKind::Invalid => StatusCode::UNPROCESSABLE_ENTITY,
            RefusalKind::Conflict => StatusCode::CONFLICT,
            RefusalKind::NotFound => StatusCode::NOT_FOUND,
            RefusalKind::Gone => StatusCode::GONE,
            RefusalKind::TooLarge => StatusCode::PAYLOAD_TOO_LARGE,
            RefusalKind::Busy => StatusCode::TOO_MANY_REQUESTS,
            RefusalKind::Internal => StatusCode::INTERNAL_SERVER_ERROR,
        };
        ApiError {
            status,
            message: r.message,
            field: r.field,
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = ErrorBody {
            error: self.message,
            field: self.field,
        };
        let mut res = (self.status, axum::Json(body)).into_response();
        if self.status == StatusCode::UNAUTHORIZED {
            res.headers_mut().insert(
                axum::http::header::WWW_AUTHENTICATE,
                axum::http::HeaderValue::from_static("Bearer"),
            );
        }
        res
    }
}

pub type ApiResult<T> = Result<T, ApiError>;

/// The field a deserialisation error is about: the JSON path where it happened, extended by the
/// field the message names (`missing field `x``, or a model error's own field name).
pub fn field_of(path: &str, message: &str) -> Option<String> {
    let path = if path == "." { "" } else { path };
    let quoted = |prefix: &str| -> Option<String> {
        let rest = message.strip_prefix(prefix)?;
        let end = rest.find('`')?;
        Some(rest[..end].to_string())
    };
    let leaf = quoted("missing field `")
        .or_else(|| quoted("unknown field `"))
        .or_else(|| {
            // Model errors start with their field: "temporal_kernel.lengthscale_s must be > 0".
            let (first, rest) = message.split_once(' ')?;
            let first = first.trim_end_matches(':');
            let named = rest.starts_with("must ")
                || rest.starts_with("lies ")
                || rest.starts_with("= (")
                || rest.starts_with("is empty")
                || message.split_once(':').is_some_and(|(f, _)| f == first);
            let ident = !first.is_empty()
                && first
                    .chars()
                    .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_' || c == '.');
            (named && ident).then(|| first.rsplit('.').next().unwrap_or(first).to_string())
        });
    match (path.is_empty(), leaf) {
        (true, None) => None,
        (true, Some(leaf)) => Some(leaf),
        (false, None) => Some(path.to_string()),
        (false, Some(leaf)) if path.rsplit('.').next() == Some(leaf.as_str()) => {
            Some(path.to_string())
        }
        (false, Some(leaf)) => Some(format!("{path}.{leaf}")),
    }
}

/// Parses a JSON body into `T`: 400 if it is not JSON, 422 naming the field if it is not a `T`
/// (read through [`Strict`]: an array is no object).
pub fn parse_json<T: DeserializeOwned>(body: &[u8]) -> ApiResult<T> {
    let mut de = serde_json::Deserializer::from_slice(body);
    let value = serde_path_to_error::deserialize::<_, T>(Strict(&mut de)).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        let message = inner.to_string();
        let invalid = |text: String| {
            ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, text)
                .with_field_opt(field_of(&path, &message))
        };
        match inner.classify() {
            serde_json::error::Category::Data => {
                invalid(format!("invalid request body: {message}"))
            }
            // serde_json reports some values of the wrong type as syntax ("expected value" for a
            // number where an enum's name belongs): the body is JSON, so it is a 422.
            _ if serde_json::from_slice::<serde_json::Value>(body).is_ok() => invalid(format!(
                "invalid request body: not a value this field can take ({message})"
            )),
            _ => ApiError::bad_request(format!("request body is not valid JSON: {message}"))
                .with_field_opt(field_of(&path, "")),
        }
    })?;
    de.end()
        .map_err(|e| ApiError::bad_request(format!("request body is not valid JSON: {e}")))?;
    Ok(value)
}

impl ApiError {
    fn with_field_opt(mut self, field: Option<String>) -> Self {
        self.field = field;
        self
    }
}

/// A JSON body, parsed with [`parse_json`].
#[derive(Debug, Clone)]
pub struct Body<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequest<S> for Body<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        // A body announced larger than the limit is refused before any of it is read.
        let announced = req
            .headers()
            .get(axum::http::header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.trim().parse::<u128>().ok());
        if let Some(n) = announced
            && n > super::BODY_LIMIT as u128
        {
            return Err(ApiError::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                format!(
                    "the body is {n} bytes; the limit is {} bytes",
                    super::BODY_LIMIT
                ),
            ));
        }
        let limit = req
            .extensions()
            .get::<super::serve::Timeouts>()
            .copied()
            .unwrap_or_default()
            .body;
        let bytes = tokio::time::timeout(limit, Bytes::from_request(req, state))
            .await
            .map_err(|_| {
                ApiError::new(
                    StatusCode::REQUEST_TIMEOUT,
                    format!(
                        "the request body did not arrive within {} s",
                        limit.as_secs_f64()
                    ),
                )
            })?
            .map_err(|e: BytesRejection| ApiError::new(e.status(), e.body_text()))?;
        parse_json(&bytes).map(Body)
    }
}

/// Path parameters; a malformed one is a 400 naming the parameter.
#[derive(Debug, Clone)]
pub struct PathParams<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned + Send> FromRequestParts<S> for PathParams<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        Path::<T>::from_request_parts(parts, state)
            .await
            .map(|Path(t)| PathParams(t))
            .map_err(|e: PathRejection| ApiError::bad_request(e.body_text()))
    }
}

/// Query parameters; a malformed one is a 400 naming the parameter.
#[derive(Debug, Clone)]
pub struct QueryParams<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequestParts<S> for QueryParams<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        Query::<T>::from_request_parts(parts, state)
            .await
            .map(|Query(t)| QueryParams(t))
            .map_err(|e: QueryRejection| ApiError::bad_request(e.body_text()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::MissionSpec;
    use serde_json::json;

    #[test]
    fn fields_are_json_paths_extended_by_the_named_leaf() {
        assert_eq!(
            field_of(
                "model.temporal",
                "temporal_kernel.lengthscale_s must be > 0, got -1"
            )
            .as_deref(),
            Some("model.temporal.lengthscale_s")
        );
        assert_eq!(
            field_of("model.temporal", "missing field `sigma`").as_deref(),
            Some("model.temporal.sigma")
        );
        assert_eq!(
            field_of(
                "readings[2].time",
                "invalid type: string \"x\", expected f64"
            )
            .as_deref(),
            Some("readings[2].time")
        );
        assert_eq!(
            field_of(".", "missing field `name`").as_deref(),
            Some("name")
        );
        assert_eq!(
            field_of("plan", "tube_radius must be in [0, inf), got -1").as_deref(),
            Some("plan.tube_radius")
        );
        assert_eq!(
            field_of("plan.track", "track.dt must be > 0, got 0").as_deref(),
            Some("plan.track.dt")
        );
        assert_eq!(
            field_of(
                "plan.track",
                "track.positions is empty at line 1 column 100"
            )
            .as_deref(),
            Some("plan.track.positions")
        );
        assert_eq!(field_of(".", "trailing characters"), None);
    }

    #[test]
    fn a_negative_lengthscale_in_a_spec_names_its_json_path() {
        let spec = crate::api::tests_support::example_json()
            .replace("\"lengthscale_s\":600.0", "\"lengthscale_s\":-1.0");
        let e = parse_json::<MissionSpec>(spec.as_bytes()).unwrap_err();
        assert_eq!(e.status, StatusCode::UNPROCESSABLE_ENTITY);
        assert_eq!(e.field.as_deref(), Some("model.temporal.lengthscale_s"));
        let e = parse_json::<MissionSpec>(b"{\"name\": ").unwrap_err();
        assert_eq!(e.status, StatusCode::BAD_REQUEST);
    }

    #[test]
    fn json_of_the_wrong_shape_is_a_422_naming_the_field() {
        let spec: serde_json::Value =
            serde_json::from_str(&crate::api::tests_support::example_json()).unwrap();
        // The spec with the key at `path` (a JSON pointer) set to `v`.
        let with = |path: &str, v: serde_json::Value| {
            let mut s = spec.clone();
            let (parent, key) = path.rsplit_once('/').unwrap();
            s.pointer_mut(parent).unwrap()[key] = v;
            parse_json::<MissionSpec>(s.to_string().as_bytes()).unwrap_err()
        };
        for (path, value, field) in [
            // serde_json calls these syntax errors.
            ("/model/temporal/kind", json!(7), "model.temporal.kind"),
            ("/safety/base", json!([1.0, 2.0, 3.0]), "safety.base"),
            // An array for a struct.
            ("/domain", json!([0, 0, 1000, 800]), "domain"),
            // Inside the tagged enums.
            ("/clock/deadline_s", json!("5"), "clock.deadline_s"),
            ("/clock/bogus", json!(1), "clock.bogus"),
            (
                "/safety/no_fly/0/center",
                json!([1.0]),
                "safety.no_fly[0].center",
            ),
            (
                "/safety/no_fly/0/vertices",
                json!([]),
                "safety.no_fly[0].vertices",
            ),
            ("/model/spatial/bogus", json!(1), "model.spatial.bogus"),
        ] {
            let e = with(path, value);
            assert_eq!(e.status, StatusCode::UNPROCESSABLE_ENTITY, "{path}: {e:?}");
            assert_eq!(e.field.as_deref(), Some(field), "{path}: {e:?}");
        }
        let e = with("/clock", json!({"mode": "accelerated"}));
        assert_eq!(e.field.as_deref(), Some("clock.factor"), "{e:?}");
        // Still 400: not JSON.
        let e = parse_json::<MissionSpec>(b"{\"name\": NaN}").unwrap_err();
        assert_eq!(e.status, StatusCode::BAD_REQUEST);
    }
}
