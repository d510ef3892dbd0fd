//! Configuration: defaults < TOML file < environment (POLICYSTOP_*) < command-line flags.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::Parser;
use serde::Deserialize;

use crate::device::ComputeDevice;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SessionConfig {
    pub max_sessions: usize,
    pub idle_timeout_ms: u64,
    /// Caps every detector's horizon; `None` uses each detector's own `max_horizon`.
    pub max_episode_steps: Option<usize>,
    /// Score whole-prefix detectors (no `receptive_field`) only every k-th step; the steps in
    /// between repeat the last score against their own threshold (detection delay <= k-1 steps).
    pub score_every: usize,
}

impl Default for SessionConfig {
    fn default() -> Self {
        SessionConfig { max_sessions: 1024, idle_timeout_ms: 10_000, max_episode_steps: None, score_every: 1 }
    }
}

impl SessionConfig {
    pub fn idle_timeout(&self) -> Duration {
        Duration::from_millis(self.idle_timeout_ms)
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InferenceConfig {
    pub workers: usize,
    pub intra_op_threads: usize,
    /// Most StopCheck steps of one detector scored in one module call (1 disables batching).
    pub max_batch: usize,
    /// How long a worker waits for more steps to batch; 0 batches only what is already queued.
    pub batch_wait_us: u64,
    /// libtorch's profiling graph executor (re-specialises for every new prefix length).
    pub jit_profiling: bool,
    /// Where the modules run: `cpu`, `cuda` or `cuda:N`.
    pub device: ComputeDevice,
}

impl Default for InferenceConfig {
    fn default() -> Self {
        InferenceConfig {
            workers: 2,
            intra_op_threads: 1,
            max_batch: 16,
            batch_wait_us: 0,
            jit_profiling: false,
            device: ComputeDevice::Cpu,
        }
    }
}

/// TLS on the gRPC port: `cert` + `key` (PEM) turn it on; `client_ca` requires client
/// certificates signed by that CA (mutual TLS).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TlsConfig {
    pub cert: Option<PathBuf>,
    pub key: Option<PathBuf>,
    pub client_ca: Option<PathBuf>,
}

impl TlsConfig {
    pub fn enabled(&self) -> bool {
        self.cert.is_some()
    }
}

/// Bearer-token authentication: with `token_file` set, every RPC except health needs
/// `authorization: Bearer <token>`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AuthConfig {
    pub token_file: Option<PathBuf>,
}

/// Transport limits against clients that hold resources (docs/server.md, SECURITY.md).
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LimitsConfig {
    /// HTTP/2 SETTINGS_MAX_CONCURRENT_STREAMS: streams one connection may have open at once.
    pub max_concurrent_streams: u32,
    /// Streams a client may reset before their accept before the connection is closed with GOAWAY
    /// (the HTTP/2 "rapid reset" attack, CVE-2023-44487).
    pub max_pending_accept_reset_streams: usize,
    /// Largest header block a request may send.
    pub max_header_list_bytes: u32,
    /// The server pings every connection this often (0 disables) ...
    pub http2_keepalive_interval_ms: u64,
    /// ... and closes it when a ping is not answered within this time.
    pub http2_keepalive_timeout_ms: u64,
    /// TCP keepalive on accepted sockets (0 disables).
    pub tcp_keepalive_ms: u64,
    /// A TLS handshake not finished within this time drops the connection.
    pub tls_handshake_timeout_ms: u64,
}

impl Default for LimitsConfig {
    fn default() -> Self {
        LimitsConfig {
            max_concurrent_streams: 256,
            max_pending_accept_reset_streams: 20,
            max_header_list_bytes: 16 * 1024,
            http2_keepalive_interval_ms: 30_000,
            http2_keepalive_timeout_ms: 10_000,
            tcp_keepalive_ms: 60_000,
            tls_handshake_timeout_ms: 10_000,
        }
    }
}

/// A replica name fit for the `policystop-replica` header: 1 to 128 visible ASCII characters.
fn is_header_safe(name: &str) -> bool {
    !name.is_empty() && name.len() <= 128 && name.bytes().all(|b| b.is_ascii_graphic())
}

fn millis(ms: u64) -> Option<Duration> {
    (ms > 0).then(|| Duration::from_millis(ms))
}

impl LimitsConfig {
    pub fn http2_keepalive_interval(&self) -> Option<Duration> {
        millis(self.http2_keepalive_interval_ms)
    }

    pub fn http2_keepalive_timeout(&self) -> Option<Duration> {
        millis(self.http2_keepalive_timeout_ms)
    }

    pub fn tcp_keepalive(&self) -> Option<Duration> {
        millis(self.tcp_keepalive_ms)
    }

    pub fn tls_handshake_timeout(&self) -> Duration {
        Duration::from_millis(self.tls_handshake_timeout_ms)
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub models_dir: PathBuf,
    pub listen: SocketAddr,
    /// `off` disables the metrics endpoint.
    pub metrics_listen: String,
    /// Names this replica in the `policystop-replica` response header of every StopCheck and
    /// ScoreEpisodes call, so that a robot behind a balancer (and its logs) knows which replica
    /// served a stream; `None` uses the host name (a container's or pod's name).
    pub replica_id: Option<String>,
    pub max_message_bytes: usize,
    pub log_format: LogFormat,
    pub shutdown_grace_ms: u64,
    pub sessions: SessionConfig,
    pub inference: InferenceConfig,
    pub tls: TlsConfig,
    pub auth: AuthConfig,
    pub limits: LimitsConfig,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            models_dir: PathBuf::from("models"),
            listen: SocketAddr::from(([127, 0, 0, 1], 50051)),
            metrics_listen: "127.0.0.1:9464".into(),
            replica_id: None,
            max_message_bytes: 16 * 1024 * 1024,
            log_format: LogFormat::Text,
            shutdown_grace_ms: 5_000,
            sessions: SessionConfig::default(),
            inference: InferenceConfig::default(),
            tls: TlsConfig::default(),
            auth: AuthConfig::default(),
            limits: LimitsConfig::default(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("invalid config file {path}: {source}")]
    Parse { path: PathBuf, source: Box<toml::de::Error> },
    #[error("invalid metrics_listen `{0}`: an address such as 127.0.0.1:9464, or `off`")]
    MetricsListen(String),
    #[error("{0} must be at least 1")]
    Zero(&'static str),
    #[error("TLS needs both tls.cert and tls.key (only {0} is set)")]
    TlsIncomplete(&'static str),
    #[error("tls.client_ca (mutual TLS) needs tls.cert and tls.key")]
    ClientCaWithoutTls,
    #[error("invalid replica_id `{0}`: 1 to 128 visible ASCII characters")]
    ReplicaId(String),
}

/// Command-line flags; each also reads its POLICYSTOP_* environment variable.
#[derive(Debug, Default, Parser)]
#[command(name = "policystop-server", version, about = "Runtime safety monitor for imitation policies")]
pub struct Cli {
    /// TOML configuration file.
    #[arg(long, env = "POLICYSTOP_CONFIG")]
    pub config: Option<PathBuf>,
    /// Directory with one detector bundle per subdirectory.
    #[arg(long, env = "POLICYSTOP_MODELS_DIR")]
    pub models_dir: Option<PathBuf>,
    /// gRPC listen address (port 0 picks a free port; the chosen one is logged).
    #[arg(long, env = "POLICYSTOP_LISTEN")]
    pub listen: Option<SocketAddr>,
    /// Prometheus listen address, or `off`.
    #[arg(long, env = "POLICYSTOP_METRICS_LISTEN")]
    pub metrics_listen: Option<String>,
    #[arg(long, env = "POLICYSTOP_MAX_SESSIONS")]
    pub max_sessions: Option<usize>,
    #[arg(long, env = "POLICYSTOP_IDLE_TIMEOUT_MS")]
    pub idle_timeout_ms: Option<u64>,
    #[arg(long, env = "POLICYSTOP_MAX_EPISODE_STEPS")]
    pub max_episode_steps: Option<usize>,
    #[arg(long, env = "POLICYSTOP_INFERENCE_WORKERS")]
    pub inference_workers: Option<usize>,
    #[arg(long, env = "POLICYSTOP_INTRA_OP_THREADS")]
    pub intra_op_threads: Option<usize>,
    /// Most StopCheck steps of one detector per module call (1 disables cross-session batching).
    #[arg(long, env = "POLICYSTOP_MAX_BATCH")]
    pub max_batch: Option<usize>,
    /// Microseconds a worker waits for more steps to batch (0: only what is already queued).
    #[arg(long, env = "POLICYSTOP_BATCH_WAIT_US")]
    pub batch_wait_us: Option<u64>,
    /// libtorch's profiling graph executor: true or false.
    #[arg(long, env = "POLICYSTOP_JIT_PROFILING")]
    pub jit_profiling: Option<bool>,
    /// Where the detectors run: cpu (default), cuda or cuda:N.
    #[arg(long, env = "POLICYSTOP_DEVICE")]
    pub device: Option<ComputeDevice>,
    /// This replica's name in the `policystop-replica` response header (default: the host name).
    #[arg(long, env = "POLICYSTOP_REPLICA_ID")]
    pub replica_id: Option<String>,
    /// Score whole-prefix detectors only every k-th step (costs up to k-1 steps of detection delay).
    #[arg(long, env = "POLICYSTOP_SCORE_EVERY")]
    pub score_every: Option<usize>,
    #[arg(long, env = "POLICYSTOP_MAX_MESSAGE_BYTES")]
    pub max_message_bytes: Option<usize>,
    #[arg(long, env = "POLICYSTOP_LOG_FORMAT", value_enum)]
    pub log_format: Option<LogFormat>,
    #[arg(long, env = "POLICYSTOP_SHUTDOWN_GRACE_MS")]
    pub shutdown_grace_ms: Option<u64>,
    /// Server certificate chain (PEM); with --tls-key turns TLS on.
    #[arg(long, env = "POLICYSTOP_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// Server private key (PEM).
    #[arg(long, env = "POLICYSTOP_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
    /// CA certificate(s) (PEM) that client certificates must chain to: mutual TLS.
    #[arg(long, env = "POLICYSTOP_TLS_CLIENT_CA")]
    pub tls_client_ca: Option<PathBuf>,
    /// File holding the bearer token every RPC but health must present.
    #[arg(long, env = "POLICYSTOP_AUTH_TOKEN_FILE")]
    pub auth_token_file: Option<PathBuf>,
    #[arg(long, env = "POLICYSTOP_MAX_CONCURRENT_STREAMS")]
    pub max_concurrent_streams: Option<u32>,
    #[arg(long, env = "POLICYSTOP_MAX_PENDING_ACCEPT_RESET_STREAMS")]
    pub max_pending_accept_reset_streams: Option<usize>,
    #[arg(long, env = "POLICYSTOP_HTTP2_KEEPALIVE_INTERVAL_MS")]
    pub http2_keepalive_interval_ms: Option<u64>,
    #[arg(long, env = "POLICYSTOP_HTTP2_KEEPALIVE_TIMEOUT_MS")]
    pub http2_keepalive_timeout_ms: Option<u64>,
}

impl Config {
    pub fn from_toml(text: &str, path: &std::path::Path) -> Result<Config, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::Parse { path: path.to_owned(), source: Box::new(e) })
    }

    /// The file named by `--config` (if any) with the flags and environment laid over it.
    pub fn load(cli: Cli) -> Result<Config, ConfigError> {
        let mut config = match &cli.config {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .map_err(|source| ConfigError::Read { path: path.clone(), source })?;
                Config::from_toml(&text, path)?
            }
            None => Config::default(),
        };
        config.apply(cli);
        config.validate()?;
        Ok(config)
    }

    fn apply(&mut self, cli: Cli) {
        let Cli {
            config: _,
            models_dir,
            listen,
            metrics_listen,
            max_sessions,
            idle_timeout_ms,
            max_episode_steps,
            inference_workers,
            intra_op_threads,
            max_batch,
            batch_wait_us,
            jit_profiling,
            device,
            replica_id,
            score_every,
            max_message_bytes,
            log_format,
            shutdown_grace_ms,
            tls_cert,
            tls_key,
            tls_client_ca,
            auth_token_file,
            max_concurrent_streams,
            max_pending_accept_reset_streams,
            http2_keepalive_interval_ms,
            http2_keepalive_timeout_ms,
        } = cli;
        fn set<T>(slot: &mut T, value: Option<T>) {
            if let Some(v) = value {
                *slot = v;
            }
        }
        set(&mut self.models_dir, models_dir);
        set(&mut self.listen, listen);
        set(&mut self.metrics_listen, metrics_listen);
        set(&mut self.sessions.max_sessions, max_sessions);
        set(&mut self.sessions.idle_timeout_ms, idle_timeout_ms);
        if max_episode_steps.is_some() {
            self.sessions.max_episode_steps = max_episode_steps;
        }
        set(&mut self.inference.workers, inference_workers);
        set(&mut self.inference.intra_op_threads, intra_op_threads);
        set(&mut self.inference.max_batch, max_batch);
        set(&mut self.inference.batch_wait_us, batch_wait_us);
        set(&mut self.inference.jit_profiling, jit_profiling);
        set(&mut self.inference.device, device);
        if replica_id.is_some() {
            self.replica_id = replica_id;
        }
        set(&mut self.sessions.score_every, score_every);
        set(&mut self.max_message_bytes, max_message_bytes);
        set(&mut self.log_format, log_format);
        set(&mut self.shutdown_grace_ms, shutdown_grace_ms);
        for (slot, value) in [
            (&mut self.tls.cert, tls_cert),
            (&mut self.tls.key, tls_key),
            (&mut self.tls.client_ca, tls_client_ca),
            (&mut self.auth.token_file, auth_token_file),
        ] {
            if value.is_some() {
                *slot = value;
            }
        }
        set(&mut self.limits.max_concurrent_streams, max_concurrent_streams);
        set(&mut self.limits.max_pending_accept_reset_streams, max_pending_accept_reset_streams);
        set(&mut self.limits.http2_keepalive_interval_ms, http2_keepalive_interval_ms);
        set(&mut self.limits.http2_keepalive_timeout_ms, http2_keepalive_timeout_ms);
    }

    fn validate(&self) -> Result<(), ConfigError> {
        self.metrics_addr()?;
        for (name, value) in [
            ("sessions.max_sessions", self.sessions.max_sessions),
            ("inference.workers", self.inference.workers),
            ("inference.intra_op_threads", self.inference.intra_op_threads),
            ("inference.max_batch", self.inference.max_batch),
            ("sessions.score_every", self.sessions.score_every),
            ("max_message_bytes", self.max_message_bytes),
            ("sessions.max_episode_steps", self.sessions.max_episode_steps.unwrap_or(1)),
        ] {
            if value == 0 {
                return Err(ConfigError::Zero(name));
            }
        }
        for (name, value) in [
            ("sessions.idle_timeout_ms", self.sessions.idle_timeout_ms),
            ("limits.max_concurrent_streams", self.limits.max_concurrent_streams.into()),
            ("limits.max_header_list_bytes", self.limits.max_header_list_bytes.into()),
            ("limits.tls_handshake_timeout_ms", self.limits.tls_handshake_timeout_ms),
        ] {
            if value == 0 {
                return Err(ConfigError::Zero(name));
            }
        }
        match (&self.tls.cert, &self.tls.key) {
            (Some(_), None) => return Err(ConfigError::TlsIncomplete("tls.cert")),
            (None, Some(_)) => return Err(ConfigError::TlsIncomplete("tls.key")),
            (None, None) if self.tls.client_ca.is_some() => return Err(ConfigError::ClientCaWithoutTls),
            _ => {}
        }
        if let Some(id) = self.replica_id.as_ref().filter(|id| !is_header_safe(id)) {
            return Err(ConfigError::ReplicaId(id.clone()));
        }
        Ok(())
    }

    /// `replica_id`, or the kernel's host name (in a container, the container's; in Kubernetes,
    /// the pod's), or `unnamed`.
    pub fn replica_name(&self) -> String {
        self.replica_id.clone().unwrap_or_else(|| {
            std::fs::read_to_string("/proc/sys/kernel/hostname")
                .ok()
                .map(|h| h.trim().to_owned())
                .filter(|h| is_header_safe(h))
                .unwrap_or_else(|| "unnamed".into())
        })
    }

    /// The metrics address, or `None` when disabled.
    pub fn metrics_addr(&self) -> Result<Option<SocketAddr>, ConfigError> {
        match self.metrics_listen.as_str() {
            "off" | "" => Ok(None),
            s => s.parse().map(Some).map_err(|_| ConfigError::MetricsListen(s.to_owned())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_override_the_file_and_the_file_overrides_defaults() {
        let mut config = Config::from_toml(
            "listen = \"127.0.0.1:7000\"\n[sessions]\nmax_sessions = 8\nidle_timeout_ms = 50\n",
            std::path::Path::new("t.toml"),
        )
        .unwrap();
        assert_eq!(config.sessions.max_sessions, 8);
        assert_eq!(config.inference.workers, 2, "unset keys keep their defaults");
        config.apply(Cli { max_sessions: Some(3), ..Cli::default() });
        assert_eq!(config.sessions.max_sessions, 3);
        assert_eq!(config.sessions.idle_timeout_ms, 50);
        assert_eq!(config.listen.port(), 7000);
    }

    #[test]
    fn unknown_keys_and_bad_values_are_refused() {
        let err = Config::from_toml("max_sesions = 3\n", std::path::Path::new("t.toml")).unwrap_err();
        assert!(err.to_string().contains("t.toml"), "{err}");
        let mut config = Config::default();
        config.apply(Cli { metrics_listen: Some("nowhere".into()), ..Cli::default() });
        assert!(matches!(config.validate(), Err(ConfigError::MetricsListen(_))));
        let mut config = Config::default();
        config.apply(Cli { inference_workers: Some(0), ..Cli::default() });
        assert!(matches!(config.validate(), Err(ConfigError::Zero("inference.workers"))));
    }

    #[test]
    fn tls_auth_and_limits_from_file_and_flags() {
        let mut config = Config::from_toml(
            "[tls]\ncert = \"c.pem\"\nkey = \"k.pem\"\n[auth]\ntoken_file = \"t\"\n\
             [limits]\nmax_concurrent_streams = 8\nhttp2_keepalive_interval_ms = 0\n",
            std::path::Path::new("t.toml"),
        )
        .unwrap();
        assert!(config.tls.enabled() && config.tls.client_ca.is_none());
        assert_eq!(config.auth.token_file.as_deref(), Some(std::path::Path::new("t")));
        assert_eq!(config.limits.http2_keepalive_interval(), None, "0 disables");
        assert_eq!(config.limits.max_pending_accept_reset_streams, 20, "unset limits keep their defaults");
        config.apply(Cli {
            tls_client_ca: Some("ca.pem".into()),
            max_concurrent_streams: Some(4),
            ..Cli::default()
        });
        assert_eq!(config.limits.max_concurrent_streams, 4);
        assert!(config.tls.client_ca.is_some());
        config.validate().unwrap();
        assert!(Config::from_toml("[tls]\ncertificate = \"c\"\n", std::path::Path::new("t.toml")).is_err());
    }

    #[test]
    fn incomplete_tls_is_refused() {
        let mut config = Config::default();
        config.apply(Cli { tls_cert: Some("c.pem".into()), ..Cli::default() });
        assert!(matches!(config.validate(), Err(ConfigError::TlsIncomplete("tls.cert"))));
        let mut config = Config::default();
        config.apply(Cli { tls_client_ca: Some("ca.pem".into()), ..Cli::default() });
        assert!(matches!(config.validate(), Err(ConfigError::ClientCaWithoutTls)));
        let mut config = Config::default();
        config.apply(Cli { max_concurrent_streams: Some(0), ..Cli::default() });
        assert!(matches!(config.validate(), Err(ConfigError::Zero("limits.max_concurrent_streams"))));
    }

    #[test]
    fn device_and_replica_id_come_from_the_file_or_the_flags() {
        let mut config = Config::from_toml(
            "replica_id = \"server-1\"\n[inference]\ndevice = \"cuda:1\"\n",
            std::path::Path::new("t.toml"),
        )
        .unwrap();
        assert_eq!(config.inference.device, ComputeDevice::Cuda(1));
        assert_eq!(config.replica_name(), "server-1");
        config.apply(Cli { device: Some(ComputeDevice::Cpu), ..Cli::default() });
        assert_eq!(config.inference.device, ComputeDevice::Cpu);
        let err = Config::from_toml("[inference]\ndevice = \"tpu\"\n", std::path::Path::new("t.toml")).unwrap_err();
        assert!(err.to_string().contains("invalid device `tpu`"), "{err}");
        config.apply(Cli { replica_id: Some("two words".into()), ..Cli::default() });
        assert!(matches!(config.validate(), Err(ConfigError::ReplicaId(_))));
        assert!(!Config::default().replica_name().is_empty(), "the host name, or `unnamed`");
    }

    #[test]
    fn metrics_can_be_switched_off() {
        let mut config = Config::default();
        config.apply(Cli { metrics_listen: Some("off".into()), ..Cli::default() });
        assert_eq!(config.metrics_addr().unwrap(), None);
    }
}
