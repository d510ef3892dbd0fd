//! The tonic handlers: thin translations between the protocol and sessions / inference; the
//! message conversions themselves live in `convert`.

use std::collections::HashMap;
use std::pin::Pin;
use std::sync::{Arc, OnceLock};
use std::time::Instant;

use futures::Stream;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::{Code, Request, Response, Status, Streaming};
use tracing::{debug, info, warn};

use crate::bundle::Detector;
use crate::config::SessionConfig;
use crate::convert::{self, detector_info};
use crate::episode::{act_rows, check_episode, obs_rows, score_episode, EpisodeInputs, Step};
use crate::error::{OpenError, ScoreError};
use crate::inference::InferencePool;
use crate::metrics;
use crate::pb::{self, policy_stop_server::PolicyStop, stop_check_request, stop_check_response};
use crate::scoring::Batch;
use crate::session::{Session, SessionClaim, SessionTable};

/// The detectors that passed loading, by name. Empty until loading has finished.
pub type DetectorSet = HashMap<String, Arc<Detector>>;

pub struct ServiceState {
    pub detectors: OnceLock<DetectorSet>,
    pub pool: InferencePool,
    pub sessions: Arc<SessionTable>,
    pub session_config: SessionConfig,
    pub shutdown: CancellationToken,
    /// Sent as `policystop-replica` with every StopCheck and ScoreEpisodes response.
    pub replica: MetadataValue<Ascii>,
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

impl PolicyStopService {
    /// Behind a balancer, the client learns from the response headers which replica holds its
    /// session (and a failover test which robots a killed replica served).
    fn with_replica_header<T>(&self, mut response: Response<T>) -> Response<T> {
        response.metadata_mut().insert(REPLICA_HEADER, self.state.replica.clone());
        response
    }
}

pub const REPLICA_HEADER: &str = "policystop-replica";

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
        Ok(self.with_replica_header(Response::new(Box::pin(ReceiverStream::new(rx)))))
    }

    async fn score_episodes(
        &self,
        request: Request<pb::ScoreEpisodesRequest>,
    ) -> Result<Response<pb::ScoreEpisodesResponse>, Status> {
        let result = score_episodes(&self.state, request.into_inner()).await;
        if let Err(status) = &result {
            metrics::record_rpc_error("ScoreEpisodes", status.code());
        }
        result.map(|r| self.with_replica_header(Response::new(r)))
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
        let decision = decide(state, &mut session, step.into()).await;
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
) -> Result<(Session, SessionClaim), OpenError> {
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

async fn decide(state: &ServiceState, session: &mut Session, step: Step) -> pb::StepDecision {
    let started = Instant::now();
    let decision = match session.check(&step) {
        Err(rejection) => session.reject(step.index, &rejection),
        Ok(()) => match session.push(&step) {
            Some(batch) => {
                let scored = state.pool.score_newest(Arc::clone(&session.detector().module), batch).await;
                session.record_scored(step.index, scored)
            }
            None => session.record_unscored(step.index),
        },
    };
    let elapsed = started.elapsed();
    metrics::observe_step_latency(&session.detector().name, elapsed.as_secs_f64());
    convert::step_decision(decision, (elapsed.as_micros() as u64).max(1))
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
        let inputs = EpisodeInputs {
            length: episode.length as usize,
            observations: &episode.observations,
            actions: &episode.actions,
            planned_actions: &episode.planned_actions,
            sensors: &episode.sensors,
        };
        check_episode(&detector.name, m, inputs).map_err(|problem| ScoreError::BadEpisode {
            index,
            id: episode.episode_id.clone(),
            problem: problem.to_string(),
        })?;
    }
    let n = request.episodes.len();
    let jobs = request.episodes.into_iter().enumerate().map(|(index, episode)| {
        let detector = Arc::clone(&detector);
        async move {
            let steps = episode.length as usize;
            let obs = obs_rows(&detector.manifest, episode.observations, &episode.sensors);
            let act = act_rows(&detector.manifest, episode.actions, &episode.planned_actions);
            let raw = state
                .pool
                .score_all(Arc::clone(&detector.module), Batch::single(obs, act, steps))
                .await
                .map_err(|source| ScoreError::Inference { index, id: episode.episode_id.clone(), source })?;
            Ok::<_, ScoreError>(convert::episode_scores(episode.episode_id, score_episode(&detector.manifest, &raw)))
        }
    });
    let episodes = futures::future::try_join_all(jobs).await?;
    metrics::record_episodes_scored(&detector.name, n);
    Ok(pb::ScoreEpisodesResponse { episodes })
}
