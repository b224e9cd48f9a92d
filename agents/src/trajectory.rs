//! Uniformly time-sampled trajectories of model states.
//!
//! A trajectory is the samples x_k = x(t0 + k dt), k = 0..n, with their positions as a
//! [`PositionTrack`]: the piecewise-linear reference between samples and the rest region after the
//! end, which is what every safety check refers to. The track and [`Disc`] live in
//! `clarity_server::mission::plan` (the server arbitrates separation on them) and are re-exported here.

use nalgebra::Vector2;

pub use clarity_server::mission::plan::{Disc, PositionTrack};

/// A trajectory could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrajectoryError {
    /// The position track is invalid (the error names the field).
    #[error(transparent)]
    Track(#[from] clarity_server::ModelError),
    /// Samples and positions must have the same length.
    #[error("states ({states}) and positions ({positions}) differ in length")]
    LengthMismatch {
        /// Number of states.
        states: usize,
        /// Number of positions.
        positions: usize,
    },
}

fn same_length(states: usize, positions: usize) -> Result<(), TrajectoryError> {
    if states != positions {
        return Err(TrajectoryError::LengthMismatch { states, positions });
    }
    Ok(())
}

/// A trajectory of model states with its position track.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory<S> {
    states: Vec<S>,
    track: PositionTrack,
}

impl<S: Copy> Trajectory<S> {
    /// Validating constructor: `positions[k]` must be the position of `states[k]`.
    pub fn new(
        t0: f64,
        dt: f64,
        states: Vec<S>,
        positions: Vec<Vector2<f64>>,
        rest: Disc,
    ) -> Result<Self, TrajectoryError> {
        same_length(states.len(), positions.len())?;
        Ok(Self {
            states,
            track: PositionTrack::new(t0, dt, positions, rest)?,
        })
    }

    /// Overwrites this trajectory in place (reusing its buffers, so committing allocates nothing once
    /// capacity is reached). Validated as [`Trajectory::new`]; on error the trajectory is unchanged.
    pub(crate) fn assign(
        &mut self,
        t0: f64,
        dt: f64,
        states: &[S],
        positions: &[Vector2<f64>],
        rest: Disc,
    ) -> Result<(), TrajectoryError> {
        same_length(states.len(), positions.len())?;
        self.track.assign(t0, dt, positions, rest)?;
        self.states.clear();
        self.states.extend_from_slice(states);
        Ok(())
    }

    /// Appends samples. Validated; on error the trajectory is unchanged.
    pub(crate) fn extend(
        &mut self,
        states: &[S],
        positions: &[Vector2<f64>],
    ) -> Result<(), TrajectoryError> {
        same_length(states.len(), positions.len())?;
        self.track.extend(positions)?;
        self.states.extend_from_slice(states);
        Ok(())
    }

    /// The sampled states.
    pub fn states(&self) -> &[S] {
        &self.states
    }
    /// The position track.
    pub fn track(&self) -> &PositionTrack {
        &self.track
    }
    /// Start time (s).
    pub fn t0(&self) -> f64 {
        self.track.t0()
    }
    /// Sample step (s).
    pub fn dt(&self) -> f64 {
        self.track.dt()
    }
    /// Time of the last sample (s).
    pub fn t_end(&self) -> f64 {
        self.track.t_end()
    }
    /// Reference position at t (see [`PositionTrack::position`]).
    pub fn position(&self, t: f64) -> Option<Vector2<f64>> {
        self.track.position(t)
    }
    /// The sample at or just before t (clamped to the last one); `None` before t0.
    pub fn state_at_or_before(&self, t: f64) -> Option<S> {
        let (t0, dt) = (self.track.t0(), self.track.dt());
        if !t.is_finite() || t < t0 {
            return None;
        }
        let k = ((t - t0) / dt).floor() as usize;
        Some(self.states[k.min(self.states.len() - 1)])
    }
    /// The final state.
    pub fn final_state(&self) -> S {
        self.states[self.states.len() - 1]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clarity_server::ModelError;

    #[test]
    fn constructor_rejects_bad_input_naming_the_field() {
        let p = vec![Vector2::zeros()];
        let d = Disc::point(Vector2::zeros());
        assert!(matches!(
            Trajectory::new(0.0, 0.0, vec![1.0f64], p.clone(), d),
            Err(TrajectoryError::Track(ModelError::NotPositive {
                field: "track.dt",
                ..
            }))
        ));
        assert!(matches!(
            Trajectory::new(0.0, 1.0, vec![1.0f64, 2.0], p.clone(), d),
            Err(TrajectoryError::LengthMismatch {
                states: 2,
                positions: 1
            })
        ));
    }

    #[test]
    fn assign_and_extend_validate_and_leave_the_trajectory_unchanged_on_error() {
        let d = Disc::point(Vector2::zeros());
        let mut tr =
            Trajectory::new(0.0, 1.0, vec![0.0f64, 1.0], vec![Vector2::zeros(); 2], d).unwrap();
        let before = tr.clone();
        let bad = [Vector2::new(f64::NAN, 0.0)];
        assert!(tr.assign(1.0, 1.0, &[0.0], &bad, d).is_err());
        assert!(tr.extend(&[0.0], &bad).is_err());
        assert!(tr.extend(&[0.0, 1.0], &bad).is_err());
        assert_eq!(tr, before);
        tr.assign(2.0, 0.5, &[3.0], &[Vector2::new(1.0, 1.0)], d)
            .unwrap();
        tr.extend(&[4.0], &[Vector2::new(2.0, 1.0)]).unwrap();
        assert_eq!(tr.states(), &[3.0, 4.0]);
        assert_eq!(tr.t_end(), 2.5);
        assert_eq!(tr.position(2.25), Some(Vector2::new(1.5, 1.0)));
    }
}
