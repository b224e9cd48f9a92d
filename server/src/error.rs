//! The one error type of the information model and estimator: every variant names what was wrong.

/// What was wrong with an input to the information model or the estimator.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    #[error("{field} must be finite, got {value}")]
    NotFinite { field: &'static str, value: f64 },
    #[error("{field} must be > 0, got {value}")]
    NotPositive { field: &'static str, value: f64 },
    #[error("{field} must be in {range}, got {value}")]
    OutOfRange {
        field: &'static str,
        value: f64,
        range: &'static str,
    },
    #[error("{what} is empty")]
    Empty { what: &'static str },
    #[error("{field} = ({x}, {y}) lies outside the domain [{x0}, {x1}] x [{y0}, {y1}]")]
    OutsideDomain {
        field: &'static str,
        x: f64,
        y: f64,
        x0: f64,
        x1: f64,
        y0: f64,
        y1: f64,
    },
    #[error("{field}: expected {expected} values, got {got}")]
    WrongLength {
        field: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("measurement time {time} s is before the filter time {filter_time} s")]
    InThePast { time: f64, filter_time: f64 },
    #[error(
        "a grid of {points} points with {states} temporal states each needs {bytes_needed} bytes of covariance, \
         over the memory budget of {budget} bytes"
    )]
    OverMemoryBudget {
        points: u128,
        states: usize,
        // u128: a grid refused for its size may need more than u64::MAX bytes.
        bytes_needed: u128,
        budget: u64,
    },
    #[error("{what} is not positive definite")]
    NotPositiveDefinite { what: &'static str },
    #[error(
        "the exact assimilation keeps every measured position in the state: the memory budget of \
         {budget} bytes holds {capacity} measured positions besides the grid, and this batch needs \
         {needed}"
    )]
    ExactStateFull {
        capacity: usize,
        needed: usize,
        budget: u64,
    },
    #[error("{field}: {reason}")]
    NotApplicable {
        field: &'static str,
        reason: &'static str,
    },
}

impl ModelError {
    /// The field (or thing) the error is about, as the model names it.
    pub fn field(&self) -> &'static str {
        match self {
            ModelError::NotFinite { field, .. }
            | ModelError::NotPositive { field, .. }
            | ModelError::OutOfRange { field, .. }
            | ModelError::OutsideDomain { field, .. }
            | ModelError::WrongLength { field, .. }
            | ModelError::NotApplicable { field, .. } => field,
            ModelError::Empty { what } | ModelError::NotPositiveDefinite { what } => what,
            ModelError::InThePast { .. } => "time",
            ModelError::OverMemoryBudget { .. } => "grid",
            ModelError::ExactStateFull { .. } => "assimilation",
        }
    }
}

pub type Result<T, E = ModelError> = std::result::Result<T, E>;

/// `value` if it is finite, else [`ModelError::NotFinite`] naming `field`.
pub fn finite(field: &'static str, value: f64) -> Result<f64> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(ModelError::NotFinite { field, value })
    }
}

/// `value` if it is finite and > 0.
pub fn positive(field: &'static str, value: f64) -> Result<f64> {
    finite(field, value)?;
    if value > 0.0 {
        Ok(value)
    } else {
        Err(ModelError::NotPositive { field, value })
    }
}

/// `value` if it is finite and in [lo, hi].
pub fn in_range(
    field: &'static str,
    value: f64,
    lo: f64,
    hi: f64,
    range: &'static str,
) -> Result<f64> {
    finite(field, value)?;
    if (lo..=hi).contains(&value) {
        Ok(value)
    } else {
        Err(ModelError::OutOfRange {
            field,
            value,
            range,
        })
    }
}
