//! Error types. Each maps to one gRPC status (service level) or one in-band stop reason.

use std::path::PathBuf;

/// Why a bundle directory was refused at start-up.
#[derive(Debug, thiserror::Error)]
pub enum BundleError {
    #[error("cannot read {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path} resolves to {target}, outside {root}: bundles are read only from the models directory")]
    OutsideModelsDir { path: PathBuf, target: PathBuf, root: PathBuf },
    #[error("malformed manifest {path}: {source}")]
    ManifestSyntax { path: PathBuf, source: serde_json::Error },
    #[error("invalid manifest: {0}")]
    ManifestInvalid(String),
    #[error("unsupported schema_version {found} (this server reads {supported})")]
    UnsupportedSchema { found: u32, supported: u32 },
    #[error("module sha256 mismatch: manifest says {expected}, file has {actual}")]
    HashMismatch { expected: String, actual: String },
    #[error("TorchScript load failed: {0}")]
    Load(tch::TchError),
    #[error("warm-up inference failed: {0}")]
    WarmUp(#[from] InferenceError),
    #[error("the module cannot run on {device}: warm-up failed: {source}")]
    WarmUpOnDevice { device: crate::device::ComputeDevice, source: InferenceError },
}

/// A failed libtorch call or a module that broke its contract.
#[derive(Debug, thiserror::Error)]
pub enum InferenceError {
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    #[error("module `{method}` returned shape {got:?}, contract says {expected:?}")]
    Shape { method: &'static str, got: Vec<i64>, expected: Vec<i64> },
    #[error("module `{method}` returned non-finite scores")]
    NonFinite { method: &'static str },
    #[error("score_last gave {last} but the last column of forward gave {forward}")]
    Inconsistent { last: f32, forward: f32 },
    #[error("receptive_field() says {window} steps, but score_last of a {horizon}-step prefix gave {full} and of its last {window} steps {windowed}")]
    WindowMismatch { window: usize, horizon: usize, full: f32, windowed: f32 },
    #[error("{0}")]
    BadExtension(String),
    #[error("stream_spec() declares score_step, but streaming a whole episode gave {streamed} at step {step} where forward gave {forward}")]
    StreamMismatch { step: usize, forward: f32, streamed: f32 },
    #[error("module `{0}` must return a tuple of two tensors")]
    NotATuple(&'static str),
    #[error("module call panicked")]
    Panicked,
    #[error("inference pool is shut down")]
    PoolClosed,
    #[error("the module call returned no score")]
    NoScore,
}

/// Why a session could not be opened; the stream ends with the mapped status.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    #[error("the first message of a StopCheck stream must be `open`")]
    NotOpened,
    #[error("a StopCheck stream opens exactly one session")]
    AlreadyOpened,
    #[error("{0} must not be empty")]
    Empty(&'static str),
    #[error("{field} {problem}")]
    BadText { field: &'static str, problem: String },
    #[error("unknown detector `{0}`")]
    UnknownDetector(String),
    #[error("detector `{0}` has no calibrated thresholds; StopCheck needs them")]
    Uncalibrated(String),
    #[error("episode `{0}` is already open on another stream")]
    EpisodeInUse(String),
    #[error("session table full ({0} sessions open)")]
    TableFull(usize),
}

impl From<OpenError> for tonic::Status {
    fn from(e: OpenError) -> Self {
        let msg = e.to_string();
        match e {
            OpenError::NotOpened | OpenError::AlreadyOpened | OpenError::Uncalibrated(_) => {
                tonic::Status::failed_precondition(msg)
            }
            OpenError::Empty(_) | OpenError::BadText { .. } => tonic::Status::invalid_argument(msg),
            OpenError::UnknownDetector(_) => tonic::Status::not_found(msg),
            OpenError::EpisodeInUse(_) => tonic::Status::already_exists(msg),
            OpenError::TableFull(_) => tonic::Status::resource_exhausted(msg),
        }
    }
}

/// Why a ScoreEpisodes request was refused as a whole.
#[derive(Debug, thiserror::Error)]
pub enum ScoreError {
    #[error("unknown detector `{0}`")]
    UnknownDetector(String),
    #[error("episode {index} (`{id}`): {problem}")]
    BadEpisode { index: usize, id: String, problem: String },
    #[error("episode {index} (`{id}`): {source}")]
    Inference { index: usize, id: String, source: InferenceError },
}

impl From<ScoreError> for tonic::Status {
    fn from(e: ScoreError) -> Self {
        let msg = e.to_string();
        match e {
            ScoreError::UnknownDetector(_) => tonic::Status::not_found(msg),
            ScoreError::BadEpisode { .. } => tonic::Status::invalid_argument(msg),
            ScoreError::Inference { .. } => tonic::Status::internal(msg),
        }
    }
}
