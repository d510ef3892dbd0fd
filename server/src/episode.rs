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
    /// The policy's planned chunk at this step, `plan_steps x act_dim` values where the detector
    /// declares a plan; read by nothing otherwise.
    pub planned_actions: Vec<f32>,
    /// The monitor's sensor readings at this step, one per channel where the detector declares
    /// sensors; read by nothing otherwise.
    pub sensors: Vec<f32>,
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
    MissingInput,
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

/// The protocol's name of the plan, in a step and in an episode alike.
pub const PLANNED_ACTIONS: &str = "planned_actions";
/// The protocol's name of the sensor readings, in a step and in an episode alike.
pub const SENSORS: &str = "sensors";

/// The first input check that failed, for a step or a whole episode.
#[derive(Debug, Clone, PartialEq)]
pub enum InvalidInput {
    /// `field` has `got` values where `rows` steps of `dim` values belong.
    Shape { field: &'static str, got: usize, rows: usize, dim: usize },
    /// The value of step `row` at `at` within the step (its column; for a plan, its row and
    /// column) is NaN or infinite.
    NonFinite { field: &'static str, row: usize, at: Vec<usize> },
    /// `detector` reads the policy's planned chunk, `plan_steps x act_dim` values, with every
    /// step, and none was sent.
    MissingPlan { detector: String, plan_steps: usize, act_dim: usize },
    /// `detector` reads its monitor sensor channels `sensors`, one value each, with every step,
    /// and none was sent.
    MissingSensors { detector: String, sensors: Vec<String> },
}

impl InvalidInput {
    pub fn reason(&self) -> StopReason {
        match self {
            InvalidInput::Shape { .. } => StopReason::InvalidShape,
            InvalidInput::NonFinite { .. } => StopReason::NonFiniteInput,
            InvalidInput::MissingPlan { .. } | InvalidInput::MissingSensors { .. } => StopReason::MissingInput,
        }
    }
}

/// `[i][j]...`: a position as the messages name it.
pub fn subscript(at: &[usize]) -> String {
    at.iter().map(|i| format!("[{i}]")).collect()
}

/// The input rule of both RPCs, field by field in the order given: each field `(name, values,
/// shape)` holds exactly `rows` steps of one `shape` each (`[dim]`, or `[plan_steps, act_dim]`
/// for a plan), row-major, all of them finite.
pub fn check_inputs<const N: usize>(fields: [(&'static str, &[f32], &[usize]); N], rows: usize) -> Result<(), InvalidInput> {
    for (field, values, shape) in fields {
        let dim: usize = shape.iter().product();
        if values.len() != rows * dim {
            return Err(InvalidInput::Shape { field, got: values.len(), rows, dim });
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            let mut rest = i % dim;
            let mut at = vec![0; shape.len()];
            for (k, &extent) in shape.iter().enumerate().rev() {
                at[k] = rest % extent;
                rest /= extent;
            }
            return Err(InvalidInput::NonFinite { field, row: i / dim, at });
        }
    }
    Ok(())
}

/// The rule of both RPCs for the inputs a detector may declare, the plan then the sensors: a
/// detector that declares one needs it with every step as much as the action, and its absence
/// has a reason of its own, so that a client which never sends it learns what it must add; a
/// detector that declares none never reads it, so whatever is sent there is not checked (a
/// client may always send its plan and its sensors).
pub fn check_declared(detector: &str, manifest: &Manifest, plans: &[f32], sensors: &[f32], rows: usize) -> Result<(), InvalidInput> {
    if manifest.plan_steps > 0 {
        if plans.is_empty() {
            let (plan_steps, act_dim) = (manifest.plan_steps, manifest.act_dim);
            return Err(InvalidInput::MissingPlan { detector: detector.to_owned(), plan_steps, act_dim });
        }
        check_inputs([(PLANNED_ACTIONS, plans, &[manifest.plan_steps, manifest.act_dim])], rows)?;
    }
    if manifest.sensor_dim() > 0 {
        if sensors.is_empty() {
            return Err(InvalidInput::MissingSensors { detector: detector.to_owned(), sensors: manifest.sensors.clone() });
        }
        check_inputs([(SENSORS, sensors, &[manifest.sensor_dim()])], rows)?;
    }
    Ok(())
}

/// The module's `act` rows (docs/bundle-format.md) of checked inputs: each step's action, then
/// its plan where the detector declares one.
pub fn act_rows(manifest: &Manifest, actions: Vec<f32>, plans: &[f32]) -> Vec<f32> {
    append_to_rows(actions, manifest.act_dim, plans, manifest.plan_width())
}

/// The module's `obs` rows (docs/bundle-format.md) of checked inputs: each step's observation,
/// then its sensor readings where the detector declares sensors.
pub fn obs_rows(manifest: &Manifest, observations: Vec<f32>, sensors: &[f32]) -> Vec<f32> {
    append_to_rows(observations, manifest.obs_dim, sensors, manifest.sensor_dim())
}

/// Rows of `dim` values, each followed by its step's `extra_dim` values of `extra`; the rows
/// unchanged (and `extra` unread) where `extra_dim` is 0.
fn append_to_rows(rows: Vec<f32>, dim: usize, extra: &[f32], extra_dim: usize) -> Vec<f32> {
    if extra_dim == 0 {
        return rows;
    }
    rows.chunks(dim).zip(extra.chunks(extra_dim)).flat_map(|(row, extra)| row.iter().chain(extra)).copied().collect()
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
        InvalidInput::NonFinite { field, row, at } => format!("{field}[{row}]{} is NaN or infinite", subscript(at)),
        InvalidInput::MissingPlan { detector, plan_steps, act_dim } => format!(
            "detector `{detector}` needs {PLANNED_ACTIONS} with every step (the policy's planned chunk: \
             {plan_steps} steps x {act_dim} values, row-major [length, {plan_steps}, {act_dim}]); this episode sent none"
        ),
        InvalidInput::MissingSensors { detector, sensors } => format!(
            "detector `{detector}` needs {SENSORS} with every step ({}, row-major [length, {}]); this episode sent none",
            sensor_channels(sensors),
            sensors.len()
        ),
    }
}

/// `its monitor sensor channels a, b: 2 values, in that order`: what a client must send.
pub fn sensor_channels(sensors: &[String]) -> String {
    format!("its monitor sensor channels {}: {} values, in that order", sensors.join(", "), sensors.len())
}

/// An episode's inputs as ScoreEpisodes receives them, row-major.
#[derive(Debug, Clone, Copy)]
pub struct EpisodeInputs<'a> {
    pub length: usize,
    pub observations: &'a [f32],
    pub actions: &'a [f32],
    pub planned_actions: &'a [f32],
    pub sensors: &'a [f32],
}

/// Checks a whole episode for ScoreEpisodes: its length within the detector's horizon, then its
/// inputs by the rules StopCheck applies to each step.
pub fn check_episode(detector: &str, manifest: &Manifest, episode: EpisodeInputs) -> Result<(), InvalidEpisode> {
    let EpisodeInputs { length, observations, actions, planned_actions, sensors } = episode;
    if length == 0 || length > manifest.max_horizon {
        return Err(InvalidEpisode::Length { length, max_horizon: manifest.max_horizon });
    }
    check_inputs([("observations", observations, &[manifest.obs_dim]), ("actions", actions, &[manifest.act_dim])], length)
        .and_then(|()| check_declared(detector, manifest, planned_actions, sensors, length))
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

    fn inputs<'a>(length: usize, observations: &'a [f32], actions: &'a [f32], planned_actions: &'a [f32]) -> EpisodeInputs<'a> {
        EpisodeInputs { length, observations, actions, planned_actions, sensors: &[] }
    }

    #[test]
    fn episode_problems_name_the_episode_fields_by_row_and_column() {
        let m = manifest(None);
        let problem = |length: usize, obs: &[f32], act: &[f32]| check_episode("d", &m, inputs(length, obs, act, &[])).unwrap_err().to_string();
        assert_eq!(problem(0, &[], &[]), "length 0 outside 1..=4");
        assert_eq!(problem(5, &[0.0; 15], &[0.0; 5]), "length 5 outside 1..=4");
        assert_eq!(problem(2, &[0.0; 5], &[0.0; 2]), "observations has 5 values, expected length 2 x 3");
        assert_eq!(problem(2, &[0.0; 6], &[0.0; 3]), "actions has 3 values, expected length 2 x 1");
        assert_eq!(problem(2, &[0.0, 0.0, 0.0, 0.0, f32::NAN, 0.0], &[0.0; 2]), "observations[1][1] is NaN or infinite");
        assert_eq!(problem(2, &[0.0; 6], &[0.0, f32::INFINITY]), "actions[1][0] is NaN or infinite");
        assert_eq!(check_episode("d", &m, inputs(2, &[0.0; 6], &[0.0; 2], &[])), Ok(()));
    }

    #[test]
    fn an_episode_for_a_planning_detector_needs_every_steps_plan() {
        let m = manifest(None).with_plan_steps(2); // obs 3, act 1: a plan is 2 x 1 per step
        let (obs, act) = ([0.0; 6], [0.0; 2]);
        let check = |plans: &[f32]| check_episode("planner", &m, inputs(2, &obs, &act, plans));
        assert_eq!(check(&[0.0; 4]), Ok(()));
        let missing = check(&[]).unwrap_err();
        assert_eq!(missing, InvalidEpisode::Input(InvalidInput::MissingPlan { detector: "planner".into(), plan_steps: 2, act_dim: 1 }));
        assert_eq!(
            missing.to_string(),
            "detector `planner` needs planned_actions with every step (the policy's planned chunk: 2 steps x 1 values, \
             row-major [length, 2, 1]); this episode sent none"
        );
        assert_eq!(check(&[0.0; 3]).unwrap_err().to_string(), "planned_actions has 3 values, expected length 2 x 2");
        assert_eq!(check(&[0.0, 0.0, f32::NAN, 0.0]).unwrap_err().to_string(), "planned_actions[1][0][0] is NaN or infinite");
        // observations and actions are checked first, as before
        let bad_obs = check_episode("planner", &m, inputs(2, &obs[..5], &act, &[]));
        assert!(matches!(bad_obs, Err(InvalidEpisode::Input(InvalidInput::Shape { field: "observations", .. }))));
        // a detector without a plan ignores whatever comes
        let plain = manifest(None);
        assert_eq!(check_episode("d", &plain, inputs(2, &obs, &act, &[f32::NAN; 5])), Ok(()));
        assert_eq!(act_rows(&plain, act.to_vec(), &[f32::NAN; 5]), act.to_vec(), "and does not store it");
    }

    #[test]
    fn an_episode_for_a_sensing_detector_needs_every_steps_sensors() {
        let m = manifest(None).with_sensors(&["contact_force", "tool_clearance"]); // obs 3, act 1, 2 sensors
        let (obs, act) = ([0.0; 6], [0.0; 2]);
        let check = |sensors: &[f32]| check_episode("sensing", &m, EpisodeInputs { sensors, ..inputs(2, &obs, &act, &[]) });
        assert_eq!(check(&[0.0; 4]), Ok(()));
        let missing = check(&[]).unwrap_err();
        let declared = vec!["contact_force".to_owned(), "tool_clearance".to_owned()];
        assert_eq!(missing, InvalidEpisode::Input(InvalidInput::MissingSensors { detector: "sensing".into(), sensors: declared }));
        assert_eq!(missing.to_string(),
            "detector `sensing` needs sensors with every step (its monitor sensor channels contact_force, tool_clearance: \
             2 values, in that order, row-major [length, 2]); this episode sent none");
        assert_eq!(check(&[0.0; 3]).unwrap_err().to_string(), "sensors has 3 values, expected length 2 x 2");
        assert_eq!(check(&[0.0, 0.0, 0.0, f32::NAN]).unwrap_err().to_string(), "sensors[1][1] is NaN or infinite");
        // observations and actions are checked first, as before
        let bad_act = check_episode("sensing", &m, inputs(2, &obs, &act[..1], &[]));
        assert!(matches!(bad_act, Err(InvalidEpisode::Input(InvalidInput::Shape { field: "actions", .. }))));
        // and a plan before the sensors
        let both = m.clone().with_plan_steps(1);
        let neither = check_episode("sensing", &both, inputs(2, &obs, &act, &[]));
        assert!(matches!(neither, Err(InvalidEpisode::Input(InvalidInput::MissingPlan { .. }))), "{neither:?}");
        let no_sensors = check_episode("sensing", &both, inputs(2, &obs, &act, &[0.0; 2]));
        assert!(matches!(no_sensors, Err(InvalidEpisode::Input(InvalidInput::MissingSensors { .. }))), "{no_sensors:?}");
        assert_eq!(InvalidInput::MissingSensors { detector: "d".into(), sensors: vec![] }.reason(), StopReason::MissingInput);
        // a detector without sensors ignores whatever comes
        let plain = manifest(None);
        assert_eq!(check_episode("d", &plain, EpisodeInputs { sensors: &[f32::NAN; 5], ..inputs(2, &obs, &act, &[]) }), Ok(()));
        assert_eq!(obs_rows(&plain, obs.to_vec(), &[f32::NAN; 5]), obs.to_vec(), "and does not store them");
    }

    #[test]
    fn obs_rows_put_each_steps_sensors_after_its_observation() {
        let m = Manifest::for_tests(2, 1, 4, Aggregation::RunningMax, None).with_sensors(&["force", "clearance", "heat"]);
        let observations = vec![1.0, 2.0, 3.0, 4.0];
        let sensors = [10.0, 11.0, 12.0, 30.0, 31.0, 32.0];
        let rows = obs_rows(&m, observations, &sensors);
        assert_eq!(rows, vec![1.0, 2.0, 10.0, 11.0, 12.0, 3.0, 4.0, 30.0, 31.0, 32.0]);
        assert_eq!(rows.len(), 2 * m.obs_width());
        assert_eq!(act_rows(&m, vec![5.0, 6.0], &sensors), vec![5.0, 6.0], "sensors widen obs, not act");
    }

    #[test]
    fn act_rows_put_each_steps_plan_after_its_action() {
        let m = Manifest::for_tests(1, 2, 4, Aggregation::RunningMax, None).with_plan_steps(2);
        let actions = vec![1.0, 2.0, 3.0, 4.0];
        let plans = [10.0, 11.0, 12.0, 13.0, 30.0, 31.0, 32.0, 33.0];
        let rows = act_rows(&m, actions, &plans);
        assert_eq!(rows, vec![1.0, 2.0, 10.0, 11.0, 12.0, 13.0, 3.0, 4.0, 30.0, 31.0, 32.0, 33.0]);
        assert_eq!(rows.len(), 2 * m.act_width());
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
        assert_eq!(check_inputs([("o", &obs, &[2]), ("a", &act, &[1])], 2), Err(InvalidInput::NonFinite { field: "o", row: 1, at: vec![1] }));
        assert_eq!(check_inputs([("o", &obs[..2], &[2]), ("a", &[f32::NAN], &[1])], 2), Err(InvalidInput::Shape { field: "o", got: 2, rows: 2, dim: 2 }));
        assert_eq!(check_inputs([("o", &obs[..2], &[2]), ("a", &[f32::INFINITY], &[1])], 1), Err(InvalidInput::NonFinite { field: "a", row: 0, at: vec![0] }));
        assert_eq!(check_inputs([("o", &obs[..2], &[2]), ("a", &act[..1], &[1])], 1), Ok(()));
        // a field of several rows per step names the row within the step too
        let plans = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, f32::NAN, 0.0, 0.0, 0.0, 0.0];
        assert_eq!(check_inputs([("p", &plans, &[3, 2])], 2), Err(InvalidInput::NonFinite { field: "p", row: 1, at: vec![0, 1] }));
        assert_eq!(check_inputs([("p", &plans[..11], &[3, 2])], 2), Err(InvalidInput::Shape { field: "p", got: 11, rows: 2, dim: 6 }));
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
