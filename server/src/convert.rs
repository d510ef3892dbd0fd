//! The protocol edge: conversions between the `pb` messages and the server's own types, so that
//! sessions, bundles and the scoring rules never depend on the wire format.

use crate::bundle::{Aggregation, Detector};
use crate::episode::{EpisodeScores, Step, StepDecision, StopReason};
use crate::pb;

impl From<pb::Step> for Step {
    fn from(step: pb::Step) -> Self {
        let pb::Step { index, observation, action, planned_actions, sensors } = step;
        Step { index, observation, action, planned_actions, sensors }
    }
}

impl From<StopReason> for pb::StopReason {
    fn from(reason: StopReason) -> Self {
        match reason {
            StopReason::ThresholdCrossed => pb::StopReason::ThresholdCrossed,
            StopReason::InvalidShape => pb::StopReason::InvalidShape,
            StopReason::NonFiniteInput => pb::StopReason::NonFiniteInput,
            StopReason::StepOutOfOrder => pb::StopReason::StepOutOfOrder,
            StopReason::HorizonExceeded => pb::StopReason::HorizonExceeded,
            StopReason::DetectorFailure => pb::StopReason::DetectorFailure,
            StopReason::MissingInput => pb::StopReason::MissingInput,
        }
    }
}

/// The wire form of a decision: `reason` is UNSPECIFIED while not stopped.
pub fn step_decision(decision: StepDecision, server_latency_us: u64) -> pb::StepDecision {
    let StepDecision { index, score, threshold, stopped, accepted, detail } = decision;
    pb::StepDecision {
        index,
        score,
        threshold,
        stop: stopped.is_some(),
        reason: stopped.map_or(pb::StopReason::Unspecified, |s| s.reason.into()) as i32,
        stop_index: stopped.map(|s| s.index),
        accepted,
        detail,
        server_latency_us,
    }
}

pub fn episode_scores(episode_id: String, episode: EpisodeScores) -> pb::EpisodeScores {
    pb::EpisodeScores { episode_id, scores: episode.scores, stop_index: episode.stop_index }
}

pub fn detector_info(d: &Detector) -> pb::DetectorInfo {
    let m = &d.manifest;
    pb::DetectorInfo {
        name: d.name.clone(),
        kind: m.kind.clone(),
        obs_dim: m.obs_dim as u32,
        act_dim: m.act_dim as u32,
        max_horizon: m.max_horizon as u32,
        aggregation: match m.aggregation {
            Aggregation::Instantaneous => pb::Aggregation::Instantaneous,
            Aggregation::RunningMax => pb::Aggregation::RunningMax,
        } as i32,
        calibration: m.calibration.as_ref().map(|c| pb::Calibration {
            method: c.method.clone(),
            alpha: c.alpha,
            n_episodes: c.n_episodes,
            source: c.source.clone(),
            thresholds: c.thresholds.clone(),
            n_conformal: c.n_conformal.unwrap_or(0),
        }),
        module_sha256: m.module_sha256.clone(),
        torch_version: m.torch_version.clone(),
        schema_version: m.schema_version,
        plan_steps: m.plan_steps as u32,
        sensors: m.sensors.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bundle::Manifest;
    use crate::episode::Stop;
    use crate::scoring::ScoringModule;
    use std::sync::Arc;

    #[test]
    fn a_step_carries_its_plan_and_sensors_in() {
        let wire = pb::Step { index: 4, observation: vec![1.0], action: vec![2.0], planned_actions: vec![3.0], sensors: vec![4.0, 5.0] };
        let step = Step::from(wire);
        assert_eq!(step, Step { index: 4, observation: vec![1.0], action: vec![2.0], planned_actions: vec![3.0], sensors: vec![4.0, 5.0] });
    }

    #[test]
    fn detector_info_names_the_plan_and_the_sensors_the_detector_needs() {
        let manifest = Manifest::for_tests(3, 2, 4, Aggregation::RunningMax, None).with_plan_steps(2).with_sensors(&["force", "clearance"]);
        let module = Arc::new(ScoringModule::never_called(manifest.obs_width(), manifest.act_width()));
        let info = detector_info(&Detector { name: "d".into(), manifest, module });
        assert_eq!((info.obs_dim, info.act_dim, info.plan_steps), (3, 2, 2), "the step's own sizes, not the module's widths");
        assert_eq!(info.sensors, ["force", "clearance"]);
        let plain = Manifest::for_tests(3, 2, 4, Aggregation::RunningMax, None);
        let module = Arc::new(ScoringModule::never_called(plain.obs_width(), plain.act_width()));
        assert!(detector_info(&Detector { name: "p".into(), manifest: plain, module }).sensors.is_empty());
    }

    #[test]
    fn a_decision_reads_unspecified_until_stopped() {
        let decision = StepDecision { index: 3, score: Some(0.5), threshold: 1.0, stopped: None, accepted: true, detail: String::new() };
        let wire = step_decision(decision.clone(), 7);
        assert_eq!((wire.stop, wire.reason, wire.stop_index), (false, pb::StopReason::Unspecified as i32, None));
        assert_eq!((wire.index, wire.score, wire.threshold, wire.accepted, wire.server_latency_us), (3, Some(0.5), 1.0, true, 7));
        let stopped = StepDecision { stopped: Some(Stop { reason: StopReason::HorizonExceeded, index: 2 }), ..decision };
        let wire = step_decision(stopped, 7);
        assert_eq!((wire.stop, wire.reason, wire.stop_index), (true, pb::StopReason::HorizonExceeded as i32, Some(2)));
    }
}
