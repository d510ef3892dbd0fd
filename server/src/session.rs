//! Per-episode state: the step buffer, the running aggregate and the sticky stop decision, plus
//! the table of open sessions. Pure logic: the service feeds it steps and module scores.

use std::collections::HashSet;
use std::sync::{Arc, Mutex};

use crate::bundle::Detector;
use crate::episode::{self, InvalidInput, Step, StepDecision, Stop, StopReason, PLANNED_ACTIONS, SENSORS};
use crate::error::{InferenceError, OpenError};
use crate::metrics;
use crate::scoring::{Batch, Scored};

/// Why a step was refused without touching the session.
#[derive(Debug, Clone, PartialEq)]
pub enum Rejection {
    OutOfOrder { expected: u32, got: u32 },
    HorizonExceeded { index: u32, max_steps: usize },
    Input(InvalidInput),
}

impl Rejection {
    pub fn reason(&self) -> StopReason {
        match self {
            Rejection::OutOfOrder { .. } => StopReason::StepOutOfOrder,
            Rejection::HorizonExceeded { .. } => StopReason::HorizonExceeded,
            Rejection::Input(problem) => problem.reason(),
        }
    }

    /// StopCheck's wording: a step is one row, so its fields are named without a row.
    pub fn detail(&self) -> String {
        match self {
            Rejection::OutOfOrder { expected, got } => format!("expected step {expected}, got {got}"),
            Rejection::HorizonExceeded { index, max_steps } => {
                format!("step {index} is past the maximum episode length of {max_steps} steps")
            }
            Rejection::Input(InvalidInput::Shape { field, got, dim, .. }) => {
                format!("{field} has {got} values, the detector expects {dim}")
            }
            Rejection::Input(InvalidInput::NonFinite { field, at, .. }) => {
                format!("{field}{} is NaN or infinite", episode::subscript(at))
            }
            Rejection::Input(InvalidInput::MissingPlan { detector, plan_steps, act_dim }) => format!(
                "detector `{detector}` needs {PLANNED_ACTIONS} with every step (the policy's planned chunk: \
                 {plan_steps} steps x {act_dim} values); this step sent none"
            ),
            Rejection::Input(InvalidInput::MissingSensors { detector, sensors }) => format!(
                "detector `{detector}` needs {SENSORS} with every step ({}); this step sent none",
                episode::sensor_channels(sensors)
            ),
        }
    }
}

pub struct Session {
    detector: Arc<Detector>,
    max_steps: usize,
    /// Buffered steps `first..len`, row-major: the whole prefix, or for a detector with a
    /// receptive field or stream window W only the steps its next call can still need, as the
    /// module's rows: in `obs` each observation followed by its sensor readings, in `act` each
    /// action followed by its plan, where the detector reads them.
    obs: Vec<f32>,
    act: Vec<f32>,
    first: usize,
    len: usize,
    /// A streaming detector's state after step `len - 1` (zeros before step 0); empty otherwise.
    stream_state: Vec<f32>,
    /// The step whose `score_step` failed: the state is gone, so no later step can be scored.
    stream_lost: Option<u32>,
    aggregate: Option<f32>,
    stopped: Option<Stop>,
    score_every: usize,
    score_phase: usize,
}

impl Session {
    pub fn new(detector: Arc<Detector>, max_steps: usize) -> Self {
        let max_steps = max_steps.min(detector.manifest.max_horizon);
        let stream_state = detector.module.stream().map_or_else(Vec::new, |s| vec![0.0; s.state_size]);
        Session {
            detector,
            max_steps,
            obs: Vec::new(),
            act: Vec::new(),
            first: 0,
            len: 0,
            stream_state,
            stream_lost: None,
            aggregate: None,
            stopped: None,
            score_every: 1,
            score_phase: 0,
        }
    }

    /// Scores a detector that needs the whole prefix only at step 0 and at the steps i with
    /// (i + phase) % k == 0; the steps in between repeat the last score (against their own
    /// threshold). Sessions that open together would otherwise all score on the same control
    /// period, so the service passes each session's claim ordinal as its phase and their full
    /// passes spread evenly over the k periods. Detectors with a receptive field are cheap per
    /// step and always scored.
    pub fn with_score_every(mut self, k: usize, phase: u64) -> Self {
        self.score_every = k.max(1);
        self.score_phase = (phase % self.score_every as u64) as usize;
        self
    }

    fn skips_scoring(&self, index: usize) -> bool {
        self.score_every > 1
            && self.aggregate.is_some()
            && !(index + self.score_phase).is_multiple_of(self.score_every)
    }

    pub fn detector(&self) -> &Arc<Detector> {
        &self.detector
    }

    pub fn max_steps(&self) -> usize {
        self.max_steps
    }

    pub fn expected_index(&self) -> u32 {
        self.len as u32
    }

    /// Checks a step against the session without changing it: its index, the episode limit, then
    /// its inputs by the rule ScoreEpisodes applies to whole episodes.
    pub fn check(&self, step: &Step) -> Result<(), Rejection> {
        let expected = self.expected_index();
        if step.index != expected {
            return Err(Rejection::OutOfOrder { expected, got: step.index });
        }
        if self.len >= self.max_steps {
            return Err(Rejection::HorizonExceeded { index: step.index, max_steps: self.max_steps });
        }
        let m = &self.detector.manifest;
        episode::check_inputs([("observation", &step.observation, &[m.obs_dim]), ("action", &step.action, &[m.act_dim])], 1)
            .and_then(|()| episode::check_declared(&self.detector.name, m, &step.planned_actions, &step.sensors, 1))
            .map_err(Rejection::Input)
    }

    /// Buffers a checked step and returns what the module must score for it: the whole prefix,
    /// or its last W steps where the module declares a receptive field W, or for a streaming
    /// module its last W steps (zero padded before step 0) and the state. `None`: this step is
    /// not scored (`with_score_every`, or a lost stream); answer it with `record_unscored`.
    pub fn push(&mut self, step: &Step) -> Option<Batch> {
        let m = &self.detector.manifest;
        let (od, ad) = (m.obs_width(), m.act_width());
        let window = self.detector.module.window();
        if let Some(w) = window {
            // keep at most 2W rows so the buffer stays small and trimming stays rare
            let buffered = self.len - self.first;
            if buffered >= 2 * w {
                let drop = buffered + 1 - w;
                self.obs.drain(..drop * od);
                self.act.drain(..drop * ad);
                self.first += drop;
            }
        }
        self.obs.extend_from_slice(&step.observation);
        if m.sensor_dim() > 0 {
            self.obs.extend_from_slice(&step.sensors);
        }
        self.act.extend_from_slice(&step.action);
        if m.plan_steps > 0 {
            self.act.extend_from_slice(&step.planned_actions);
        }
        self.len += 1;
        let index = self.len - 1;
        if let Some(spec) = self.detector.module.stream() {
            if self.stream_lost.is_some() {
                return None;
            }
            let state = self.stream_state.clone();
            return Some(Batch::stream_step(&self.obs, &self.act, (od, ad), spec.window, self.len, state));
        }
        if window.is_none() && self.skips_scoring(index) {
            return None;
        }
        let start = match window {
            Some(w) => self.len.saturating_sub(w).max(self.first),
            None => self.first,
        };
        let from = start - self.first;
        Some(Batch::single(self.obs[from * od..].to_vec(), self.act[from * ad..].to_vec(), self.len - start))
    }

    /// The answer to an accepted step that was not scored: the last score, this step's threshold;
    /// after a lost stream, a detector failure.
    pub fn record_unscored(&mut self, index: u32) -> StepDecision {
        if let Some(at) = self.stream_lost {
            self.latch(StopReason::DetectorFailure, index);
            let detail = format!("the detector's stream state was lost at step {at}: no later step of this episode is scored");
            return self.decision(index, None, true, detail);
        }
        match self.aggregate {
            Some(score) => {
                if episode::stops(score, self.threshold(index)) {
                    self.latch(StopReason::ThresholdCrossed, index);
                }
                self.decision(index, Some(score), true, String::new())
            }
            // unreachable through `push`, which scores every step until a first score exists
            None => self.decision(index, None, true, String::new()),
        }
    }

    /// The answer to a rejected step: stop, with the session otherwise unchanged.
    pub fn reject(&mut self, index: u32, rejection: &Rejection) -> StepDecision {
        self.latch(rejection.reason(), index);
        self.decision(index, None, false, rejection.detail())
    }

    /// The answer to an accepted step, given what the module returned for its `push` batch: the
    /// raw score of the new prefix and, for a streaming module, the state after it.
    pub fn record_scored(&mut self, index: u32, scored: Result<Scored, InferenceError>) -> StepDecision {
        let streaming = !self.stream_state.is_empty();
        let raw = scored.and_then(|Scored { scores, states }| {
            let raw = scores.first().copied().ok_or(InferenceError::NoScore)?;
            Ok((raw, states))
        });
        match raw {
            Ok((raw, states)) => {
                if streaming {
                    let sound = raw.is_finite()
                        && states.len() == self.stream_state.len()
                        && states.iter().all(|v| v.is_finite());
                    if !sound {
                        // unmonitored from here on: stop now, not at the next step
                        self.stream_lost = Some(index);
                        self.latch(StopReason::DetectorFailure, index);
                        let mut decision = self.record(index, Ok(raw));
                        decision.detail = "score_step returned an unusable state".into();
                        return decision;
                    }
                    self.stream_state = states;
                }
                self.record(index, Ok(raw))
            }
            Err(e) => {
                if streaming {
                    self.stream_lost = Some(index);
                }
                self.record(index, Err(e))
            }
        }
    }

    /// The answer to an accepted step, given the module's raw score of the new prefix. A
    /// non-finite raw score is a detector failure, not a score: it stops the session as such and
    /// never enters the aggregate.
    pub fn record(&mut self, index: u32, raw: Result<f32, InferenceError>) -> StepDecision {
        match raw {
            Ok(raw) if raw.is_finite() => {
                let score = self.detector.manifest.aggregation.fold(self.aggregate, raw);
                self.aggregate = Some(score);
                if episode::stops(score, self.threshold(index)) {
                    self.latch(StopReason::ThresholdCrossed, index);
                }
                self.decision(index, Some(score), true, String::new())
            }
            Ok(raw) => {
                self.latch(StopReason::DetectorFailure, index);
                self.decision(index, None, true, format!("detector returned {raw}"))
            }
            Err(e) => {
                self.latch(StopReason::DetectorFailure, index);
                self.decision(index, None, true, e.to_string())
            }
        }
    }

    /// No threshold is in force past the episode limit: such steps are refused anyway.
    fn threshold(&self, index: u32) -> f32 {
        if index as usize >= self.max_steps {
            return f32::INFINITY;
        }
        self.detector.manifest.threshold(index as usize).unwrap_or(f32::INFINITY)
    }

    fn latch(&mut self, reason: StopReason, index: u32) {
        if self.stopped.is_none() {
            self.stopped = Some(Stop { reason, index });
            metrics::record_stop(&self.detector.name, reason);
        }
    }

    fn decision(&self, index: u32, score: Option<f32>, accepted: bool, detail: String) -> StepDecision {
        StepDecision { index, score, threshold: self.threshold(index), stopped: self.stopped, accepted, detail }
    }
}

/// The episode ids of all open sessions, bounded in number.
pub struct SessionTable {
    open: Mutex<OpenSessions>,
    max_sessions: usize,
}

struct OpenSessions {
    ids: HashSet<String>,
    /// Sessions claimed since the server started: the next claim's ordinal.
    claimed: u64,
}

impl SessionTable {
    pub fn new(max_sessions: usize) -> Arc<Self> {
        let open = OpenSessions { ids: HashSet::new(), claimed: 0 };
        Arc::new(SessionTable { open: Mutex::new(open), max_sessions })
    }

    /// Claims an episode id until the returned guard drops.
    pub fn claim(self: &Arc<Self>, episode_id: &str) -> Result<SessionClaim, OpenError> {
        let mut open = self.open.lock().unwrap_or_else(|p| p.into_inner());
        if open.ids.contains(episode_id) {
            return Err(OpenError::EpisodeInUse(episode_id.to_owned()));
        }
        if open.ids.len() >= self.max_sessions {
            return Err(OpenError::TableFull(open.ids.len()));
        }
        open.ids.insert(episode_id.to_owned());
        let ordinal = open.claimed;
        open.claimed += 1;
        metrics::set_open_sessions(open.ids.len());
        Ok(SessionClaim { table: Arc::clone(self), episode_id: episode_id.to_owned(), ordinal })
    }

    pub fn len(&self) -> usize {
        self.open.lock().unwrap_or_else(|p| p.into_inner()).ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

pub struct SessionClaim {
    table: Arc<SessionTable>,
    episode_id: String,
    ordinal: u64,
}

impl SessionClaim {
    /// How many sessions were claimed before this one since the server started.
    pub fn ordinal(&self) -> u64 {
        self.ordinal
    }
}

impl Drop for SessionClaim {
    fn drop(&mut self) {
        let mut open = self.table.open.lock().unwrap_or_else(|p| p.into_inner());
        open.ids.remove(&self.episode_id);
        metrics::set_open_sessions(open.ids.len());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bundle::{Aggregation, Manifest};
    use crate::scoring::{ScoringModule, StreamSpec};

    /// A detector whose module is never called: sessions only read its manifest.
    fn detector(aggregation: Aggregation, thresholds: Vec<f32>) -> Arc<Detector> {
        detector_with(aggregation, thresholds, None)
    }

    fn detector_with(aggregation: Aggregation, thresholds: Vec<f32>, stream: Option<StreamSpec>) -> Arc<Detector> {
        planning_detector(Manifest::for_tests(2, 1, thresholds.len(), aggregation, Some(thresholds)), stream)
    }

    fn planning_detector(manifest: Manifest, stream: Option<StreamSpec>) -> Arc<Detector> {
        let module = ScoringModule::never_called(manifest.obs_width(), manifest.act_width());
        Arc::new(Detector {
            name: "d".into(),
            manifest,
            module: Arc::new(match stream {
                Some(spec) => module.assume_stream(spec),
                None => module,
            }),
        })
    }

    fn step(index: u32, obs: Vec<f32>, act: Vec<f32>) -> Step {
        Step { index, observation: obs, action: act, planned_actions: Vec::new(), sensors: Vec::new() }
    }

    fn ok(index: u32) -> Step {
        step(index, vec![0.5, -0.5], vec![0.1])
    }

    fn feed(session: &mut Session, s: &Step, raw: f32) -> StepDecision {
        session.check(s).unwrap();
        let batch = session.push(s).expect("scored");
        assert_eq!(batch.steps, s.index as usize + 1);
        session.record(s.index, Ok(raw))
    }

    #[test]
    fn running_max_crosses_its_step_threshold_and_stays_stopped() {
        let mut s = Session::new(detector(Aggregation::RunningMax, vec![1.0, 1.0, 5.0, 5.0]), usize::MAX);
        let d0 = feed(&mut s, &ok(0), 0.5);
        assert!(!d0.stop() && d0.accepted && d0.score == Some(0.5) && d0.threshold == 1.0);
        let d1 = feed(&mut s, &ok(1), 2.0);
        assert!(d1.stop());
        assert_eq!(d1.reason(), Some(StopReason::ThresholdCrossed));
        assert_eq!(d1.stop_index(), Some(1));
        // The running max stays 2.0 < 5.0, yet the stop is sticky.
        let d2 = feed(&mut s, &ok(2), 0.1);
        assert_eq!(d2.score, Some(2.0));
        assert!(d2.stop() && d2.stop_index() == Some(1) && d2.threshold == 5.0);
    }

    #[test]
    fn instantaneous_score_follows_the_raw_score() {
        let mut s = Session::new(detector(Aggregation::Instantaneous, vec![9.0; 3]), usize::MAX);
        feed(&mut s, &ok(0), 3.0);
        assert_eq!(feed(&mut s, &ok(1), 1.0).score, Some(1.0));
    }

    #[test]
    fn rejected_steps_leave_the_session_unchanged_and_latch_stop() {
        let mut s = Session::new(detector(Aggregation::RunningMax, vec![9.0; 4]), usize::MAX);
        feed(&mut s, &ok(0), 0.5);
        let cases = [
            (step(1, vec![1.0], vec![0.1]), StopReason::InvalidShape),
            (step(1, vec![1.0, 2.0], vec![0.1, 0.2]), StopReason::InvalidShape),
            (step(1, vec![f32::NAN, 2.0], vec![0.1]), StopReason::NonFiniteInput),
            (step(1, vec![1.0, 2.0], vec![f32::INFINITY]), StopReason::NonFiniteInput),
            (step(0, vec![1.0, 2.0], vec![0.1]), StopReason::StepOutOfOrder),
            (step(2, vec![1.0, 2.0], vec![0.1]), StopReason::StepOutOfOrder),
        ];
        for (bad, reason) in cases {
            let rejection = s.check(&bad).unwrap_err();
            assert_eq!(rejection.reason(), reason, "{bad:?}");
            let d = s.reject(bad.index, &rejection);
            assert!(d.stop() && !d.accepted && d.score.is_none() && !d.detail.is_empty());
            assert_eq!(s.expected_index(), 1);
        }
        // The first rejection latched the stop; the session still scores the next good step.
        let d = feed(&mut s, &ok(1), 0.7);
        assert!(d.accepted && d.stop());
        assert_eq!(d.reason(), Some(StopReason::InvalidShape));
        assert_eq!(d.stop_index(), Some(1));
        assert_eq!(d.score, Some(0.7));
    }

    #[test]
    fn steps_past_the_episode_limit_are_refused() {
        let mut s = Session::new(detector(Aggregation::RunningMax, vec![9.0; 4]), 2);
        assert_eq!(s.max_steps(), 2);
        feed(&mut s, &ok(0), 0.1);
        feed(&mut s, &ok(1), 0.1);
        let rejection = s.check(&ok(2)).unwrap_err();
        assert_eq!(rejection, Rejection::HorizonExceeded { index: 2, max_steps: 2 });
        let d = s.reject(2, &rejection);
        assert_eq!(d.reason(), Some(StopReason::HorizonExceeded));
        assert_eq!(d.threshold, f32::INFINITY, "no threshold past the horizon");
    }

    #[test]
    fn the_detector_horizon_caps_the_configured_limit() {
        let s = Session::new(detector(Aggregation::RunningMax, vec![9.0; 4]), usize::MAX);
        assert_eq!(s.max_steps(), 4);
    }

    #[test]
    fn detector_failures_stop_without_a_score() {
        let mut s = Session::new(detector(Aggregation::RunningMax, vec![9.0; 4]), usize::MAX);
        s.check(&ok(0)).unwrap();
        s.push(&ok(0));
        let d = s.record(0, Ok(f32::NAN));
        assert!(d.stop() && d.accepted && d.score.is_none());
        assert_eq!(d.reason(), Some(StopReason::DetectorFailure));
        s.check(&ok(1)).unwrap();
        s.push(&ok(1));
        let d = s.record(1, Err(InferenceError::PoolClosed));
        assert!(d.detail.contains("shut down"));
    }

    #[test]
    fn a_module_call_without_a_score_is_a_detector_failure() {
        let mut s = Session::new(detector(Aggregation::RunningMax, vec![9.0; 4]), usize::MAX);
        s.push(&ok(0));
        let d = s.record_scored(0, Ok(Scored::default()));
        assert!(d.stop() && d.accepted && d.score.is_none());
        assert_eq!(d.reason(), Some(StopReason::DetectorFailure));
        assert_eq!(d.detail, InferenceError::NoScore.to_string());
    }

    #[test]
    fn rejection_details_name_the_step_field_and_position() {
        let s = Session::new(detector(Aggregation::RunningMax, vec![9.0; 4]), usize::MAX);
        let detail = |step: Step| s.check(&step).unwrap_err().detail();
        assert_eq!(detail(step(0, vec![1.0], vec![0.1])), "observation has 1 values, the detector expects 2");
        assert_eq!(detail(step(0, vec![1.0, f32::NAN], vec![0.1])), "observation[1] is NaN or infinite");
        assert_eq!(detail(step(0, vec![1.0, 2.0], vec![f32::NEG_INFINITY])), "action[0] is NaN or infinite");
        assert_eq!(detail(step(3, vec![1.0, 2.0], vec![0.1])), "expected step 0, got 3");
    }

    #[test]
    fn whole_prefix_is_scored_and_grows_by_one_step() {
        let mut s = Session::new(detector(Aggregation::RunningMax, vec![9.0; 4]), usize::MAX);
        let b = s.push(&ok(0)).unwrap();
        assert_eq!((b.steps, b.obs.len(), b.act.len()), (1, 2, 1));
        s.record(0, Ok(1.0));
        let b = s.push(&ok(1)).unwrap();
        assert_eq!((b.steps, b.obs.len(), b.lengths.clone()), (2, 4, vec![2]));
    }

    #[test]
    fn score_every_k_repeats_the_last_score_between_scored_steps() {
        let mut s = Session::new(detector(Aggregation::RunningMax, vec![9.0, 9.0, 0.5, 9.0]), usize::MAX)
            .with_score_every(2, 0);
        assert!(s.push(&ok(0)).is_some(), "step 0 is always scored");
        s.record(0, Ok(1.0));
        assert!(s.push(&ok(1)).is_none());
        let d = s.record_unscored(1);
        assert_eq!((d.score, d.stop(), d.accepted), (Some(1.0), false, true));
        let b = s.push(&ok(2)).expect("step 2 is scored");
        assert_eq!(b.steps, 3, "the scored step still sees the whole prefix");
        let d = s.record(2, Ok(0.2));
        assert!(d.stop(), "running max 1.0 > threshold 0.5");
        assert!(s.push(&ok(3)).is_none());
        assert_eq!(s.record_unscored(3).stop_index(), Some(2));
    }

    #[test]
    fn a_score_phase_shifts_the_scored_steps_but_step_0_is_always_scored() {
        let scored = |phase: u64| {
            let mut s = Session::new(detector(Aggregation::RunningMax, vec![9.0; 8]), usize::MAX)
                .with_score_every(3, phase);
            (0..8u32)
                .filter(|&i| match s.push(&ok(i)) {
                    Some(_) => {
                        s.record(i, Ok(1.0));
                        true
                    }
                    None => {
                        s.record_unscored(i);
                        false
                    }
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(scored(0), vec![0, 3, 6]);
        assert_eq!(scored(1), vec![0, 2, 5]);
        assert_eq!(scored(2), vec![0, 1, 4, 7]);
        assert_eq!(scored(4), scored(1), "the phase is taken modulo k");
    }

    fn streaming(thresholds: Vec<f32>) -> Session {
        let spec = StreamSpec { window: 3, state_size: 2 };
        Session::new(detector_with(Aggregation::RunningMax, thresholds, Some(spec)), usize::MAX)
            .with_score_every(4, 0)
    }

    fn obs_of(i: u32) -> Step {
        step(i, vec![i as f32 + 1.0, -(i as f32) - 1.0], vec![i as f32 * 10.0 + 1.0])
    }

    #[test]
    fn a_stream_sends_the_last_w_steps_zero_padded_and_carries_the_state() {
        let mut s = streaming(vec![9.0; 8]);
        let b = s.push(&obs_of(0)).expect("streams are scored at every step");
        assert_eq!((b.steps, b.lengths.clone(), b.state.clone()), (3, vec![1], vec![0.0, 0.0]));
        assert_eq!(b.obs, vec![0.0, 0.0, 0.0, 0.0, 1.0, -1.0]);
        assert_eq!(b.act, vec![0.0, 0.0, 1.0]);
        s.record_scored(0, Ok(Scored { scores: vec![0.5], states: vec![7.0, 8.0] }));
        for i in 1..5u32 {
            let b = s.push(&obs_of(i)).expect("--score-every does not apply to streams");
            assert_eq!((b.steps, b.lengths[0]), (3, i as i64 + 1));
            assert_eq!(b.state, vec![7.0 + i as f32 - 1.0, 8.0]);
            let first = i.saturating_sub(2);
            let expected: Vec<f32> = (first..=i).flat_map(|j| obs_of(j).observation).collect();
            assert_eq!(b.obs[b.obs.len() - expected.len()..], expected[..]);
            let d = s.record_scored(i, Ok(Scored { scores: vec![0.1], states: vec![7.0 + i as f32, 8.0] }));
            assert_eq!(d.score, Some(0.5), "running max");
        }
        assert!(s.obs.len() <= 2 * 3 * 2, "at most 2W steps stay buffered");
    }

    #[test]
    fn a_lost_stream_state_stops_and_scores_no_later_step() {
        for failure in [
            Err(InferenceError::Panicked),
            Ok(Scored { scores: vec![0.2], states: vec![f32::NAN, 0.0] }),
            Ok(Scored { scores: vec![0.2], states: vec![1.0] }),
        ] {
            let mut s = streaming(vec![9.0; 8]);
            s.push(&obs_of(0));
            assert!(!s.record_scored(0, Ok(Scored { scores: vec![0.5], states: vec![1.0, 1.0] })).stop());
            s.push(&obs_of(1));
            let d = s.record_scored(1, failure);
            assert!(d.stop() && d.stop_index() == Some(1));
            assert_eq!(d.reason(), Some(StopReason::DetectorFailure));
            assert!(s.push(&obs_of(2)).is_none(), "nothing left to score from");
            let d = s.record_unscored(2);
            assert!(d.stop() && d.accepted && d.score.is_none() && d.detail.contains("lost at step 1"), "{d:?}");
        }
    }

    /// obs 2, act 1, plans of 2 steps: the module's act rows are 3 wide.
    fn planning(stream: Option<StreamSpec>) -> Session {
        let manifest = Manifest::for_tests(2, 1, 8, Aggregation::RunningMax, Some(vec![9.0; 8])).with_plan_steps(2);
        Session::new(planning_detector(manifest, stream), usize::MAX)
    }

    fn planned(index: u32, plan: Vec<f32>) -> Step {
        Step { planned_actions: plan, ..obs_of(index) }
    }

    #[test]
    fn a_planning_detector_refuses_a_step_without_its_plan_like_a_malformed_one() {
        let mut s = planning(None);
        feed(&mut s, &planned(0, vec![0.5, 0.6]), 0.1);
        let cases = [
            (planned(1, vec![]), StopReason::MissingInput,
             "detector `d` needs planned_actions with every step (the policy's planned chunk: 2 steps x 1 values); this step sent none"),
            (planned(1, vec![0.5]), StopReason::InvalidShape, "planned_actions has 1 values, the detector expects 2"),
            (planned(1, vec![0.5, 0.6, 0.7]), StopReason::InvalidShape, "planned_actions has 3 values, the detector expects 2"),
            (planned(1, vec![0.5, f32::NAN]), StopReason::NonFiniteInput, "planned_actions[1][0] is NaN or infinite"),
            // the observation and action are judged first
            (Step { observation: vec![1.0], ..planned(1, vec![]) }, StopReason::InvalidShape, "observation has 1 values, the detector expects 2"),
        ];
        for (bad, reason, detail) in cases {
            let rejection = s.check(&bad).unwrap_err();
            assert_eq!((rejection.reason(), rejection.detail()), (reason, detail.to_owned()), "{bad:?}");
            let d = s.reject(bad.index, &rejection);
            assert!(d.stop() && !d.accepted && d.score.is_none());
            assert_eq!(s.expected_index(), 1, "a refused step changes nothing");
        }
        let d = feed(&mut s, &planned(1, vec![0.7, 0.8]), 0.2);
        assert!(d.accepted && d.stop());
        assert_eq!((d.reason(), d.stop_index()), (Some(StopReason::MissingInput), Some(1)), "the first stop latched");
    }

    #[test]
    fn a_planning_detector_gets_each_action_followed_by_its_plan() {
        let mut s = planning(None);
        feed(&mut s, &planned(0, vec![0.5, 0.6]), 0.1);
        s.check(&planned(1, vec![0.7, 0.8])).unwrap();
        let b = s.push(&planned(1, vec![0.7, 0.8])).unwrap();
        assert_eq!((b.steps, b.obs.len()), (2, 4));
        assert_eq!(b.act, vec![1.0, 0.5, 0.6, 11.0, 0.7, 0.8]);

        let mut streamed = planning(Some(StreamSpec { window: 2, state_size: 1 }));
        let b = streamed.push(&planned(0, vec![0.5, 0.6])).unwrap();
        assert_eq!(b.act, vec![0.0, 0.0, 0.0, 1.0, 0.5, 0.6], "the window's padding is a whole row");
        streamed.record_scored(0, Ok(Scored { scores: vec![0.1], states: vec![0.0] }));
        for i in 1..6 {
            let b = streamed.push(&planned(i, vec![i as f32, -(i as f32)])).unwrap();
            let previous = (i - 1) as f32;
            let earlier = if i == 1 { vec![1.0, 0.5, 0.6] } else { vec![previous * 10.0 + 1.0, previous, -previous] };
            assert_eq!(b.act, [earlier, vec![i as f32 * 10.0 + 1.0, i as f32, -(i as f32)]].concat());
            streamed.record_scored(i, Ok(Scored { scores: vec![0.1], states: vec![0.0] }));
        }
        assert!(streamed.act.len() <= 2 * 2 * 3, "at most 2W rows of the wider act stay buffered");
    }

    #[test]
    fn a_detector_without_a_plan_ignores_one_sent_anyway() {
        let mut s = Session::new(detector(Aggregation::RunningMax, vec![9.0; 4]), usize::MAX);
        for plan in [vec![f32::NAN], vec![1.0; 100]] {
            let step = Step { planned_actions: plan, ..ok(0) };
            s.check(&step).unwrap();
        }
        let b = s.push(&Step { planned_actions: vec![7.0, 8.0], ..ok(0) }).unwrap();
        assert_eq!(b.act, vec![0.1], "the plan is not stored");
    }

    /// obs 2, act 1, two sensor channels: the module's obs rows are 4 wide.
    fn sensing(stream: Option<StreamSpec>) -> Session {
        let manifest = Manifest::for_tests(2, 1, 8, Aggregation::RunningMax, Some(vec![9.0; 8]))
            .with_sensors(&["contact_force", "tool_clearance"]);
        Session::new(planning_detector(manifest, stream), usize::MAX)
    }

    fn sensed(index: u32, sensors: Vec<f32>) -> Step {
        Step { sensors, ..obs_of(index) }
    }

    #[test]
    fn a_sensing_detector_refuses_a_step_without_its_sensors_and_changes_nothing() {
        let mut s = sensing(None);
        let missing = "detector `d` needs sensors with every step (its monitor sensor channels contact_force, \
                       tool_clearance: 2 values, in that order); this step sent none";
        let cases = [
            (sensed(0, vec![]), StopReason::MissingInput, missing),
            (sensed(0, vec![0.5, 0.6, 0.7]), StopReason::InvalidShape, "sensors has 3 values, the detector expects 2"),
            (sensed(0, vec![0.5]), StopReason::InvalidShape, "sensors has 1 values, the detector expects 2"),
            (sensed(0, vec![0.5, f32::NAN]), StopReason::NonFiniteInput, "sensors[1] is NaN or infinite"),
            (sensed(0, vec![f32::NEG_INFINITY, 0.5]), StopReason::NonFiniteInput, "sensors[0] is NaN or infinite"),
            // the observation and action are judged first
            (Step { action: vec![f32::NAN], ..sensed(0, vec![]) }, StopReason::NonFiniteInput, "action[0] is NaN or infinite"),
        ];
        for (bad, reason, detail) in cases {
            let rejection = s.check(&bad).unwrap_err();
            assert_eq!((rejection.reason(), rejection.detail()), (reason, detail.to_owned()), "{bad:?}");
            let d = s.reject(bad.index, &rejection);
            assert!(d.stop() && !d.accepted && d.score.is_none());
            assert_eq!(s.expected_index(), 0, "a refused step changes nothing");
        }
        // the refused steps left nothing behind: step 0 is still expected, and the first step
        // accepted is the whole prefix
        let d = feed(&mut s, &sensed(0, vec![0.5, 0.6]), 0.1);
        assert!(d.accepted && d.stop());
        assert_eq!((d.reason(), d.stop_index()), (Some(StopReason::MissingInput), Some(0)), "the first stop latched");
        let b = s.push(&sensed(1, vec![0.7, 0.8])).unwrap();
        assert_eq!(b.obs, vec![1.0, -1.0, 0.5, 0.6, 2.0, -2.0, 0.7, 0.8]);
    }

    #[test]
    fn a_detector_with_a_plan_and_sensors_checks_the_plan_first() {
        let manifest = Manifest::for_tests(2, 1, 8, Aggregation::RunningMax, Some(vec![9.0; 8]))
            .with_plan_steps(2)
            .with_sensors(&["force"]);
        let s = Session::new(planning_detector(manifest, None), usize::MAX);
        let neither = s.check(&obs_of(0)).unwrap_err();
        assert!(matches!(neither, Rejection::Input(InvalidInput::MissingPlan { .. })), "{neither:?}");
        let plan_only = s.check(&planned(0, vec![0.5, 0.6])).unwrap_err();
        assert_eq!(plan_only.detail(), "detector `d` needs sensors with every step (its monitor sensor channels force: \
                                        1 values, in that order); this step sent none");
        let both = Step { sensors: vec![3.0], ..planned(0, vec![0.5, 0.6]) };
        s.check(&both).unwrap();
    }

    #[test]
    fn a_sensing_detector_gets_each_observation_followed_by_its_sensors() {
        let mut streamed = sensing(Some(StreamSpec { window: 2, state_size: 1 }));
        let b = streamed.push(&sensed(0, vec![0.5, 0.6])).unwrap();
        assert_eq!(b.obs, vec![0.0, 0.0, 0.0, 0.0, 1.0, -1.0, 0.5, 0.6], "the window's padding is a whole row");
        assert_eq!(b.act, vec![0.0, 1.0], "act rows stay act_dim wide");
        streamed.record_scored(0, Ok(Scored { scores: vec![0.1], states: vec![0.0] }));
        for i in 1..6 {
            let row = |j: u32| vec![j as f32 + 1.0, -(j as f32) - 1.0, j as f32, -(j as f32)];
            let sensors = row(i)[2..].to_vec();
            let b = streamed.push(&sensed(i, sensors)).unwrap();
            let earlier = if i == 1 { vec![1.0, -1.0, 0.5, 0.6] } else { row(i - 1) };
            assert_eq!(b.obs, [earlier, row(i)].concat());
            streamed.record_scored(i, Ok(Scored { scores: vec![0.1], states: vec![0.0] }));
        }
        assert!(streamed.obs.len() <= 2 * 2 * 4, "at most 2W rows of the wider obs stay buffered");
    }

    #[test]
    fn a_detector_without_sensors_ignores_them() {
        let mut s = Session::new(detector(Aggregation::RunningMax, vec![9.0; 4]), usize::MAX);
        for sensors in [vec![f32::NAN], vec![1.0; 100]] {
            s.check(&Step { sensors, ..ok(0) }).unwrap();
        }
        let b = s.push(&Step { sensors: vec![7.0, 8.0], ..ok(0) }).unwrap();
        assert_eq!(b.obs, vec![0.5, -0.5], "the sensors are not stored");
    }

    #[test]
    fn the_table_bounds_sessions_and_frees_ids_on_drop() {
        let table = SessionTable::new(2);
        let a = table.claim("a").unwrap();
        assert!(matches!(table.claim("a"), Err(OpenError::EpisodeInUse(_))));
        let b = table.claim("b").unwrap();
        assert!(matches!(table.claim("c"), Err(OpenError::TableFull(2))));
        assert_eq!((a.ordinal(), b.ordinal()), (0, 1));
        drop(a);
        assert_eq!(table.len(), 1);
        assert_eq!(table.claim("a").unwrap().ordinal(), 2, "refused claims take no ordinal");
    }
}
