//! The tonic handlers: thin translations between the protocol and sessions / inference.

use std::collections::HashMap;
use std::pin::Pin;
use std::sync::{Arc, OnceLock};
use std::time::Instant;

use futures::Stream;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Code, Request, Response, Status, Streaming};
use tracing::{debug, info, warn};

use crate::bundle::{Aggregation, Detector};
use crate::config::SessionConfig;
use crate::error::{OpenError, ScoreError};
use crate::inference::{Batch, InferencePool};
use crate::metrics;
use crate::pb::{self, policy_stop_server::PolicyStop, stop_check_request, stop_check_response};
use crate::session::{Session, SessionTable};

/// The detectors that passed loading, by name. Empty until loading has finished.
pub type DetectorSet = HashMap<String, Arc<Detector>>;

pub struct ServiceState {
    pub detectors: OnceLock<DetectorSet>,
    pub pool: InferencePool,
    pub sessions: Arc<SessionTable>,
    pub session_config: SessionConfig,
    pub shutdown: CancellationToken,
}

#[derive(Clone)]
pub struct PolicyStopService {
    state: Arc<ServiceState>,
}

impl PolicyStopService {
    pub fn new(state: Arc<ServiceState>) -> Self {
        PolicyStopService { state }
    }
}

impl ServiceState {
    fn detectors(&self) -> Result<&DetectorSet, Status> {
        self.detectors.get().ok_or_else(|| Status::unavailable("detector bundles are still loading"))
    }

    fn detector(&self, name: &str) -> Result<Option<Arc<Detector>>, Status> {
        Ok(self.detectors()?.get(name).cloned())
    }
}

type ResponseStream = Pin<Box<dyn Stream<Item = Result<pb::StopCheckResponse, Status>> + Send>>;

#[tonic::async_trait]
impl PolicyStop for PolicyStopService {
    type StopCheckStream = ResponseStream;

    async fn stop_check(
        &self,
        request: Request<Streaming<pb::StopCheckRequest>>,
    ) -> Result<Response<Self::StopCheckStream>, Status> {
        self.state.detectors()?;
        let (tx, rx) = mpsc::channel(8);
        tokio::spawn(run_stop_check(Arc::clone(&self.state), request.into_inner(), tx));
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn score_episodes(
        &self,
        request: Request<pb::ScoreEpisodesRequest>,
    ) -> Result<Response<pb::ScoreEpisodesResponse>, Status> {
        let result = score_episodes(&self.state, request.into_inner()).await;
        if let Err(status) = &result {
            metrics::record_rpc_error("ScoreEpisodes", status.code());
        }
        result.map(Response::new)
    }

    async fn list_detectors(
        &self,
        _request: Request<pb::ListDetectorsRequest>,
    ) -> Result<Response<pb::ListDetectorsResponse>, Status> {
        let mut detectors: Vec<_> = self.state.detectors()?.values().map(|d| detector_info(d)).collect();
        detectors.sort_by(|a, b| a.name.cmp(&b.name));
        Ok(Response::new(pb::ListDetectorsResponse { detectors }))
    }

    async fn get_detector(
        &self,
        request: Request<pb::GetDetectorRequest>,
    ) -> Result<Response<pb::DetectorInfo>, Status> {
        let name = request.into_inner().name;
        match self.state.detector(&name)? {
            Some(d) => Ok(Response::new(detector_info(&d))),
            None => Err(Status::not_found(format!("unknown detector `{name}`"))),
        }
    }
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
    }
}

type Outbound = mpsc::Sender<Result<pb::StopCheckResponse, Status>>;

/// What the next read from a StopCheck stream produced.
enum Inbound {
    Message(pb::StopCheckRequest),
    HalfClosed,
    Failed(Status),
}

async fn next_inbound(state: &ServiceState, inbound: &mut Streaming<pb::StopCheckRequest>) -> Inbound {
    let idle = state.session_config.idle_timeout();
    tokio::select! {
        _ = state.shutdown.cancelled() => Inbound::Failed(Status::unavailable("server shutting down")),
        read = tokio::time::timeout(idle, inbound.message()) => match read {
            Err(_) => Inbound::Failed(Status::deadline_exceeded(format!(
                "session idle for more than {} ms", idle.as_millis()))),
            Ok(Ok(Some(message))) => Inbound::Message(message),
            Ok(Ok(None)) => Inbound::HalfClosed,
            Ok(Err(status)) => Inbound::Failed(inbound_error(status)),
        },
    }
}

/// tonic reports a message over the decoding limit as OUT_OF_RANGE; gRPC's convention (and ours)
/// is RESOURCE_EXHAUSTED.
pub fn inbound_error(status: Status) -> Status {
    if status.code() == Code::OutOfRange && status.message().contains("message length too large") {
        Status::resource_exhausted(status.message().to_owned())
    } else {
        status
    }
}

async fn run_stop_check(state: Arc<ServiceState>, mut inbound: Streaming<pb::StopCheckRequest>, tx: Outbound) {
    if let Err(status) = serve_session(&state, &mut inbound, &tx).await {
        metrics::record_rpc_error("StopCheck", status.code());
        debug!(code = ?status.code(), message = status.message(), "StopCheck stream ends");
        let _ = tx.send(Err(status)).await;
    }
}

/// Runs one session to its end. `Ok` ends the stream with OK status; `Err` with that status.
async fn serve_session(
    state: &ServiceState,
    inbound: &mut Streaming<pb::StopCheckRequest>,
    tx: &Outbound,
) -> Result<(), Status> {
    let open = match next_inbound(state, inbound).await {
        Inbound::Message(pb::StopCheckRequest { kind: Some(stop_check_request::Kind::Open(open)) }) => open,
        Inbound::Message(_) => return Err(OpenError::NotOpened.into()),
        Inbound::HalfClosed => return Ok(()),
        Inbound::Failed(status) => return Err(status),
    };
    let (mut session, _claim) = open_session(state, &open)?;
    info!(episode = %open.episode_id, detector = %open.detector, labels = ?open.labels, "session opened");
    let opened = pb::SessionOpened {
        episode_id: open.episode_id.clone(),
        detector: Some(detector_info(session.detector())),
        max_episode_steps: session.max_steps() as u32,
        idle_timeout_ms: state.session_config.idle_timeout_ms,
    };
    send(tx, stop_check_response::Kind::Opened(opened)).await?;

    loop {
        let step = match next_inbound(state, inbound).await {
            Inbound::Message(pb::StopCheckRequest { kind: Some(stop_check_request::Kind::Step(step)) }) => step,
            Inbound::Message(pb::StopCheckRequest { kind: Some(stop_check_request::Kind::Open(_)) }) => {
                return Err(OpenError::AlreadyOpened.into())
            }
            Inbound::Message(pb::StopCheckRequest { kind: None }) => {
                return Err(Status::invalid_argument("empty StopCheckRequest"))
            }
            Inbound::HalfClosed => {
                info!(episode = %open.episode_id, steps = session.expected_index(), "session closed by client");
                return Ok(());
            }
            Inbound::Failed(status) => {
                if status.code() != Code::Cancelled {
                    warn!(episode = %open.episode_id, code = ?status.code(), "session ended: {}", status.message());
                }
                return Err(status);
            }
        };
        let decision = decide(state, &mut session, &step).await;
        send(tx, stop_check_response::Kind::Decision(decision)).await?;
    }
}

const MAX_CLIENT_TEXT: usize = 256;
const MAX_LABELS: usize = 32;

/// Episode ids and labels are logged: bounded length and no control characters, so a client
/// cannot forge log lines or flood the log.
fn check_client_text(field: &'static str, text: &str) -> Result<(), OpenError> {
    if text.len() > MAX_CLIENT_TEXT {
        return Err(OpenError::BadText { field, problem: format!("longer than {MAX_CLIENT_TEXT} bytes") });
    }
    if text.chars().any(char::is_control) {
        return Err(OpenError::BadText { field, problem: "contains control characters".into() });
    }
    Ok(())
}

fn open_session(
    state: &ServiceState,
    open: &pb::OpenSession,
) -> Result<(Session, crate::session::SessionClaim), OpenError> {
    if open.detector.is_empty() {
        return Err(OpenError::Empty("detector"));
    }
    if open.episode_id.is_empty() {
        return Err(OpenError::Empty("episode_id"));
    }
    check_client_text("episode_id", &open.episode_id)?;
    if open.labels.len() > MAX_LABELS {
        return Err(OpenError::BadText { field: "labels", problem: format!("more than {MAX_LABELS}") });
    }
    for (key, value) in &open.labels {
        check_client_text("label key", key)?;
        check_client_text("label value", value)?;
    }
    let detector = state
        .detectors
        .get()
        .and_then(|set| set.get(&open.detector))
        .cloned()
        .ok_or_else(|| OpenError::UnknownDetector(open.detector.clone()))?;
    if detector.manifest.calibration.is_none() {
        return Err(OpenError::Uncalibrated(open.detector.clone()));
    }
    let claim = state.sessions.claim(&open.episode_id)?;
    let max_steps = state.session_config.max_episode_steps.unwrap_or(usize::MAX);
    let session = Session::new(detector, max_steps)
        .with_score_every(state.session_config.score_every, claim.ordinal());
    Ok((session, claim))
}

async fn decide(state: &ServiceState, session: &mut Session, step: &pb::Step) -> pb::StepDecision {
    let started = Instant::now();
    let mut decision = match session.check(step) {
        Err(rejection) => session.reject(step.index, &rejection),
        Ok(()) => match session.push(step) {
            Some(batch) => {
                let scored = state.pool.score_newest(Arc::clone(session.detector()), batch).await;
                session.record_scored(step.index, scored)
            }
            None => session.record_unscored(step.index),
        },
    };
    let elapsed = started.elapsed();
    decision.server_latency_us = (elapsed.as_micros() as u64).max(1);
    metrics::observe_step_latency(&session.detector().name, elapsed.as_secs_f64());
    decision
}

async fn send(tx: &Outbound, kind: stop_check_response::Kind) -> Result<(), Status> {
    tx.send(Ok(pb::StopCheckResponse { kind: Some(kind) }))
        .await
        .map_err(|_| Status::cancelled("client went away"))
}

async fn score_episodes(
    state: &ServiceState,
    request: pb::ScoreEpisodesRequest,
) -> Result<pb::ScoreEpisodesResponse, Status> {
    let detector = state
        .detector(&request.detector)?
        .ok_or_else(|| ScoreError::UnknownDetector(request.detector.clone()))?;
    let m = &detector.manifest;
    for (index, episode) in request.episodes.iter().enumerate() {
        validate_episode(m, episode).map_err(|problem| ScoreError::BadEpisode {
            index,
            id: episode.episode_id.clone(),
            problem,
        })?;
    }
    let n = request.episodes.len();
    let jobs = request.episodes.into_iter().enumerate().map(|(index, episode)| {
        let detector = Arc::clone(&detector);
        async move {
            let steps = episode.length as usize;
            let raw = state
                .pool
                .score_all(Arc::clone(&detector), Batch::single(episode.observations, episode.actions, steps))
                .await
                .map_err(|source| ScoreError::Inference { index, id: episode.episode_id.clone(), source })?;
            Ok::<_, ScoreError>(episode_scores(&detector, episode.episode_id, &raw))
        }
    });
    let episodes = futures::future::try_join_all(jobs).await?;
    metrics::record_episodes_scored(&detector.name, n);
    Ok(pb::ScoreEpisodesResponse { episodes })
}

fn validate_episode(m: &crate::bundle::Manifest, episode: &pb::Episode) -> Result<(), String> {
    let t = episode.length as usize;
    if t == 0 || t > m.max_horizon {
        return Err(format!("length {t} outside 1..={}", m.max_horizon));
    }
    for (field, values, dim) in [("observations", &episode.observations, m.obs_dim), ("actions", &episode.actions, m.act_dim)] {
        if values.len() != t * dim {
            return Err(format!("{field} has {} values, expected length {t} x {dim}", values.len()));
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(format!("{field}[{}][{}] is NaN or infinite", i / dim, i % dim));
        }
    }
    Ok(())
}

/// Aggregates the module's raw prefix scores and finds the first threshold crossing.
fn episode_scores(detector: &Detector, episode_id: String, raw: &[f32]) -> pb::EpisodeScores {
    let m = &detector.manifest;
    let mut aggregate = None;
    let scores: Vec<f32> = raw
        .iter()
        .map(|&r| {
            let s = m.aggregation.fold(aggregate, r);
            aggregate = Some(s);
            s
        })
        .collect();
    let stop_index = scores
        .iter()
        .enumerate()
        .position(|(t, &s)| m.threshold(t).is_some_and(|thr| s > thr || !s.is_finite()))
        .map(|t| t as u32);
    pb::EpisodeScores { episode_id, scores, stop_index }
}
