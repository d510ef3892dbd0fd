//! An episode as the server reasons about it, apart from the protocol: a step, the decision that
//! answers it and why the policy must stop, plus the rules StopCheck and ScoreEpisodes share, so
//! that both RPCs refuse the same inputs and stop at the same step. `convert` maps these types to
//! and from the `pb` messages.

use crate::bundle::Manifest;

/// One step of an episode, as StopCheck receives it.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub index: u32,
    /// The observation before the action, `obs_dim` values.
    pub observation: Vec<f32>,
    /// The executed action, `act_dim` values.
    pub action: Vec<f32>,
}

/// Why the policy must stop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    ThresholdCrossed,
    InvalidShape,
    NonFiniteInput,
    StepOutOfOrder,
    HorizonExceeded,
    DetectorFailure,
}

/// The first stop of a session: it latches, and every later decision carries it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stop {
    pub reason: StopReason,
    /// The step at which the stop latched.
    pub index: u32,
}

/// The answer to one step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepDecision {
    pub index: u32,
    /// The aggregated score after this step; `None` when the step was rejected or the detector
    /// failed.
    pub score: Option<f32>,
    /// The threshold in force at this step (infinite where none is).
    pub threshold: f32,
    pub stopped: Option<Stop>,
    /// Whether the step was buffered; a rejected step leaves the session unchanged.
    pub accepted: bool,
    /// Why the step was rejected or not scored, for people; empty otherwise.
    pub detail: String,
}

impl StepDecision {
    pub fn stop(&self) -> bool {
        self.stopped.is_some()
    }

    pub fn reason(&self) -> Option<StopReason> {
        self.stopped.map(|s| s.reason)
    }

    pub fn stop_index(&self) -> Option<u32> {
        self.stopped.map(|s| s.index)
    }
}

/// The stop rule: an aggregated score stops the episode when it lies above its step's threshold,
/// or when it is not finite (no comparison could clear it).
pub fn stops(score: f32, threshold: f32) -> bool {
    score > threshold || !score.is_finite()
}

/// The first input check that failed, for a step or a whole episode.
#[derive(Debug, Clone, PartialEq)]
pub enum InvalidInput {
    /// `field` has `got` values where `rows` steps of `dim` values belong.
    Shape { field: &'static str, got: usize, rows: usize, dim: usize },
    /// `field[row][column]` is NaN or infinite.
    NonFinite { field: &'static str, row: usize, column: usize },
}

impl InvalidInput {
    pub fn reason(&self) -> StopReason {
        match self {
            InvalidInput::Shape { .. } => StopReason::InvalidShape,
            InvalidInput::NonFinite { .. } => StopReason::NonFiniteInput,
        }
    }
}

/// The input rule of both RPCs, field by field in the order given: each field `(name, values,
/// dim)` holds exactly `rows` steps of `dim` values, row-major, all of them finite.
pub fn check_inputs(fields: [(&'static str, &[f32], usize); 2], rows: usize) -> Result<(), InvalidInput> {
    for (field, values, dim) in fields {
        if values.len() != rows * dim {
            return Err(InvalidInput::Shape { field, got: values.len(), rows, dim });
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(InvalidInput::NonFinite { field, row: i / dim, column: i % dim });
        }
    }
    Ok(())
}

/// Why ScoreEpisodes refuses an episode; the message names the episode's fields as the protocol
/// does.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InvalidEpisode {
    #[error("length {length} outside 1..={max_horizon}")]
    Length { length: usize, max_horizon: usize },
    #[error("{}", episode_input_detail(.0))]
    Input(InvalidInput),
}

fn episode_input_detail(problem: &InvalidInput) -> String {
    match problem {
        InvalidInput::Shape { field, got, rows, dim } => {
            format!("{field} has {got} values, expected length {rows} x {dim}")
        }
        InvalidInput::NonFinite { field, row, column } => format!("{field}[{row}][{column}] is NaN or infinite"),
    }
}

/// Checks a whole episode of `length` steps for ScoreEpisodes: its length within the detector's
/// horizon, then its inputs by the rule StopCheck applies to each step.
pub fn check_episode(manifest: &Manifest, length: usize, observations: &[f32], actions: &[f32]) -> Result<(), InvalidEpisode> {
    if length == 0 || length > manifest.max_horizon {
        return Err(InvalidEpisode::Length { length, max_horizon: manifest.max_horizon });
    }
    check_inputs([("observations", observations, manifest.obs_dim), ("actions", actions, manifest.act_dim)], length)
        .map_err(InvalidEpisode::Input)
}

/// ScoreEpisodes' answer for one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeScores {
    /// The aggregated score after every step.
    pub scores: Vec<f32>,
    /// The first step the stop rule stops at; `None` if none does or the detector is uncalibrated.
    pub stop_index: Option<u32>,
}

/// Aggregates the module's raw score of every prefix as a session would, step by step, and finds
/// the first step that stops.
pub fn score_episode(manifest: &Manifest, raw: &[f32]) -> EpisodeScores {
    let mut aggregate = None;
    let scores: Vec<f32> = raw
        .iter()
        .map(|&r| {
            let s = manifest.aggregation.fold(aggregate, r);
            aggregate = Some(s);
            s
        })
        .collect();
    let stop_index = scores
        .iter()
        .enumerate()
        .position(|(t, &s)| manifest.threshold(t).is_some_and(|threshold| stops(s, threshold)))
        .map(|t| t as u32);
    EpisodeScores { scores, stop_index }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bundle::Aggregation;

    fn manifest(thresholds: Option<Vec<f32>>) -> Manifest {
        Manifest::for_tests(3, 1, 4, Aggregation::RunningMax, thresholds)
    }

    #[test]
    fn episode_problems_name_the_episode_fields_by_row_and_column() {
        let m = manifest(None);
        let problem = |length: usize, obs: &[f32], act: &[f32]| check_episode(&m, length, obs, act).unwrap_err().to_string();
        assert_eq!(problem(0, &[], &[]), "length 0 outside 1..=4");
        assert_eq!(problem(5, &[0.0; 15], &[0.0; 5]), "length 5 outside 1..=4");
        assert_eq!(problem(2, &[0.0; 5], &[0.0; 2]), "observations has 5 values, expected length 2 x 3");
        assert_eq!(problem(2, &[0.0; 6], &[0.0; 3]), "actions has 3 values, expected length 2 x 1");
        assert_eq!(problem(2, &[0.0, 0.0, 0.0, 0.0, f32::NAN, 0.0], &[0.0; 2]), "observations[1][1] is NaN or infinite");
        assert_eq!(problem(2, &[0.0; 6], &[0.0, f32::INFINITY]), "actions[1][0] is NaN or infinite");
        assert_eq!(check_episode(&m, 2, &[0.0; 6], &[0.0; 2]), Ok(()));
    }

    #[test]
    fn an_episode_aggregates_like_a_session_and_stops_at_the_first_crossing() {
        let calibrated = manifest(Some(vec![1.0, 1.0, 5.0, 5.0]));
        let scored = score_episode(&calibrated, &[0.5, 2.0, 0.1, 0.3]);
        assert_eq!(scored, EpisodeScores { scores: vec![0.5, 2.0, 2.0, 2.0], stop_index: Some(1) });
        assert_eq!(score_episode(&calibrated, &[0.5, 0.5, 0.5, 4.0]).stop_index, None);
        assert_eq!(score_episode(&calibrated, &[f32::NAN, 0.5]).stop_index, Some(0), "a non-finite score stops");
        assert_eq!(score_episode(&manifest(None), &[0.5, 9.0]).stop_index, None, "uncalibrated: no stop");
    }

    #[test]
    fn inputs_are_checked_field_by_field_shape_before_values() {
        let obs = [0.0, 1.0, 2.0, f32::NAN];
        let act = [0.0, 1.0];
        assert_eq!(check_inputs([("o", &obs, 2), ("a", &act, 1)], 2), Err(InvalidInput::NonFinite { field: "o", row: 1, column: 1 }));
        assert_eq!(check_inputs([("o", &obs[..2], 2), ("a", &[f32::NAN], 1)], 2), Err(InvalidInput::Shape { field: "o", got: 2, rows: 2, dim: 2 }));
        assert_eq!(check_inputs([("o", &obs[..2], 2), ("a", &[f32::INFINITY], 1)], 1), Err(InvalidInput::NonFinite { field: "a", row: 0, column: 0 }));
        assert_eq!(check_inputs([("o", &obs[..2], 2), ("a", &act[..1], 1)], 1), Ok(()));
    }

    #[test]
    fn the_stop_rule_stops_above_the_threshold_and_on_non_finite_scores() {
        assert!(!stops(1.0, 1.0));
        assert!(stops(1.5, 1.0));
        assert!(stops(f32::NAN, 1.0));
        assert!(stops(f32::INFINITY, f32::INFINITY));
        assert!(!stops(f32::MAX, f32::INFINITY));
    }
}
