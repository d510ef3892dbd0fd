//! Configuration: defaults < TOML file < environment (POLICYSTOP_*) < command-line flags.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::Parser;
use serde::Deserialize;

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
}

impl Default for SessionConfig {
    fn default() -> Self {
        SessionConfig { max_sessions: 1024, idle_timeout_ms: 10_000, max_episode_steps: None }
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
}

impl Default for InferenceConfig {
    fn default() -> Self {
        InferenceConfig { workers: 2, intra_op_threads: 1 }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub models_dir: PathBuf,
    pub listen: SocketAddr,
    /// `off` disables the metrics endpoint.
    pub metrics_listen: String,
    pub max_message_bytes: usize,
    pub log_format: LogFormat,
    pub shutdown_grace_ms: u64,
    pub sessions: SessionConfig,
    pub inference: InferenceConfig,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            models_dir: PathBuf::from("models"),
            listen: SocketAddr::from(([127, 0, 0, 1], 50051)),
            metrics_listen: "127.0.0.1:9464".into(),
            max_message_bytes: 16 * 1024 * 1024,
            log_format: LogFormat::Text,
            shutdown_grace_ms: 5_000,
            sessions: SessionConfig::default(),
            inference: InferenceConfig::default(),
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
    #[arg(long, env = "POLICYSTOP_MAX_MESSAGE_BYTES")]
    pub max_message_bytes: Option<usize>,
    #[arg(long, env = "POLICYSTOP_LOG_FORMAT", value_enum)]
    pub log_format: Option<LogFormat>,
    #[arg(long, env = "POLICYSTOP_SHUTDOWN_GRACE_MS")]
    pub shutdown_grace_ms: Option<u64>,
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
            max_message_bytes,
            log_format,
            shutdown_grace_ms,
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
        set(&mut self.max_message_bytes, max_message_bytes);
        set(&mut self.log_format, log_format);
        set(&mut self.shutdown_grace_ms, shutdown_grace_ms);
    }

    fn validate(&self) -> Result<(), ConfigError> {
        self.metrics_addr()?;
        for (name, value) in [
            ("sessions.max_sessions", self.sessions.max_sessions),
            ("inference.workers", self.inference.workers),
            ("inference.intra_op_threads", self.inference.intra_op_threads),
            ("max_message_bytes", self.max_message_bytes),
            ("sessions.max_episode_steps", self.sessions.max_episode_steps.unwrap_or(1)),
        ] {
            if value == 0 {
                return Err(ConfigError::Zero(name));
            }
        }
        if self.sessions.idle_timeout_ms == 0 {
            return Err(ConfigError::Zero("sessions.idle_timeout_ms"));
        }
        Ok(())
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
    fn metrics_can_be_switched_off() {
        let mut config = Config::default();
        config.apply(Cli { metrics_listen: Some("off".into()), ..Cli::default() });
        assert_eq!(config.metrics_addr().unwrap(), None);
    }
}
