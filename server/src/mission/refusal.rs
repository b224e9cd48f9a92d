//! Why the lockstep state machine refused a request: what kind of refusal, what was wrong, and the
//! field it names. The HTTP service maps each kind to its status code; the state machine itself
//! knows nothing of HTTP.

use crate::api::FieldError;

/// What kind of refusal (the HTTP service answers 422, 409, 404, 410, 413, 429, 500).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RefusalKind {
    /// The request does not make a valid value here (names its field).
    Invalid,
    /// The request conflicts with the mission's state (finished, not ready, a different resend).
    Conflict,
    /// No such agent.
    NotFound,
    /// The step asked for is no longer kept.
    Gone,
    /// More than any state of the mission could ever take.
    TooLarge,
    /// More than the mission takes now; the same request succeeds once the step closes.
    Busy,
    /// The mission's own state broke an invariant.
    Internal,
}

/// A refused request: nothing changed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{message}")]
pub struct Refusal {
    pub kind: RefusalKind,
    pub message: String,
    pub field: Option<String>,
}

/// What a check of the lockstep state machine returns.
pub type Checked<T> = std::result::Result<T, Refusal>;

impl Refusal {
    pub fn new(kind: RefusalKind, message: impl Into<String>) -> Self {
        Self {
            kind,
            message: message.into(),
            field: None,
        }
    }

    pub fn with_field(mut self, field: impl Into<String>) -> Self {
        self.field = Some(field.into());
        self
    }

    /// An invalid value of `field`.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::new(RefusalKind::Invalid, message).with_field(field)
    }

    pub fn conflict(message: impl Into<String>) -> Self {
        Self::new(RefusalKind::Conflict, message)
    }

    pub fn not_found(message: impl Into<String>) -> Self {
        Self::new(RefusalKind::NotFound, message)
    }

    pub fn gone(message: impl Into<String>) -> Self {
        Self::new(RefusalKind::Gone, message)
    }

    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(RefusalKind::Internal, message)
    }
}

impl From<FieldError> for Refusal {
    fn from(e: FieldError) -> Self {
        Self::invalid(e.field, e.message)
    }
}
