//! Wires configuration, bundles, inference, health, reflection and metrics into one tonic server
//! with graceful shutdown.

use std::collections::HashMap;
use std::future::Future;
use std::path::PathBuf;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use anyhow::Context;
use tokio::net::TcpListener;
use tonic::transport::server::TcpIncoming;
use tokio_util::sync::CancellationToken;
use tonic_health::ServingStatus;
use tracing::{error, info, warn};

use crate::auth::{AuthLayer, AuthToken};
use crate::bundle::{self, LoadOutcome};
use crate::config::Config;
use crate::device::ComputeDevice;
use crate::health::Health;
use crate::inference::InferencePool;
use crate::pb::policy_stop_server::PolicyStopServer;
use crate::service::{DetectorSet, PolicyStopService, ServiceState};
use crate::session::SessionTable;
use crate::{metrics, pb};

/// Serves until `shutdown` resolves, then drains: health NOT_SERVING, open streams end after
/// their in-flight step, and the process waits at most `shutdown_grace_ms` for connections.
pub async fn run(config: Config, shutdown: impl Future<Output = ()> + Send + 'static) -> anyhow::Result<()> {
    // Secrets, certificates and the device first: a misconfigured server must not start at all.
    let device = config.inference.device;
    device.check_available()?;
    let auth_token = config.auth.token_file.as_deref().map(AuthToken::from_file).transpose()?;
    let tls = crate::tls::server_tls(&config.tls, config.limits.tls_handshake_timeout())?;
    if !config.listen.ip().is_loopback() && (tls.is_none() || auth_token.is_none()) {
        warn!(addr = %config.listen, tls = tls.is_some(), auth = auth_token.is_some(),
              "listening beyond loopback without both TLS and a bearer token: see SECURITY.md");
    }
    let listener = TcpListener::bind(config.listen)
        .await
        .with_context(|| format!("binding {}", config.listen))?;
    let local = listener.local_addr()?;
    if let Some(addr) = config.metrics_addr()? {
        metrics::install(addr).with_context(|| format!("starting the metrics endpoint on {addr}"))?;
        info!(%addr, "metrics endpoint listening");
    }

    let (reporter, health_service) = tonic_health::server::health_reporter();
    let health = Health::new(reporter);
    health.set_overall(ServingStatus::NotServing).await;

    let replica = config.replica_name();
    let token = CancellationToken::new();
    let state = Arc::new(ServiceState {
        detectors: OnceLock::new(),
        pool: InferencePool::from_config(&config.inference),
        sessions: SessionTable::new(config.sessions.max_sessions),
        session_config: config.sessions.clone(),
        shutdown: token.clone(),
        replica: replica.parse().context("replica name as a header value")?,
    });

    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;
    let api = PolicyStopServer::new(PolicyStopService::new(Arc::clone(&state)))
        .max_decoding_message_size(config.max_message_bytes)
        .max_encoding_message_size(config.max_message_bytes);

    info!(addr = %local, %device, %replica, "gRPC listening; loading bundles");
    tokio::spawn(load_detectors(config.models_dir.clone(), device, Arc::clone(&state), health.clone()));

    let drain = {
        let (health, token) = (health.clone(), token.clone());
        async move {
            shutdown.await;
            info!("shutdown requested: NOT_SERVING, draining sessions");
            health.set_all_not_serving().await;
            token.cancel();
        }
    };
    let limits = &config.limits;
    let mut builder = tonic::transport::Server::builder()
        .max_concurrent_streams(limits.max_concurrent_streams)
        .http2_max_pending_accept_reset_streams(Some(limits.max_pending_accept_reset_streams))
        .http2_max_header_list_size(limits.max_header_list_bytes)
        .http2_keepalive_interval(limits.http2_keepalive_interval())
        .http2_keepalive_timeout(limits.http2_keepalive_timeout());
    if let Some(tls) = tls {
        builder = builder.tls_config(tls).context("TLS configuration")?;
    }
    info!(tls = config.tls.enabled(), mutual_tls = config.tls.client_ca.is_some(), auth = auth_token.is_some(),
          max_concurrent_streams = limits.max_concurrent_streams, "transport security");
    let incoming = TcpIncoming::from(listener).with_nodelay(Some(true)).with_keepalive(limits.tcp_keepalive());
    let serve = builder
        .layer(crate::oversize::OversizeStatusLayer)
        .layer(AuthLayer::new(auth_token))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(api)
        .serve_with_incoming_shutdown(incoming, drain);

    let grace = Duration::from_millis(config.shutdown_grace_ms);
    tokio::select! {
        result = serve => result.context("gRPC server")?,
        _ = async { token.cancelled().await; tokio::time::sleep(grace).await } => {
            warn!(grace_ms = config.shutdown_grace_ms, "connections still open after the grace period; closing");
        }
    }
    info!("stopped");
    Ok(())
}

async fn load_detectors(models_dir: PathBuf, device: ComputeDevice, state: Arc<ServiceState>, health: Health) {
    let dir = models_dir.clone();
    let outcomes = match tokio::task::spawn_blocking(move || bundle::load_models_dir(&dir, device)).await {
        Ok(Ok(outcomes)) => outcomes,
        Ok(Err(e)) => {
            error!(models_dir = %models_dir.display(), "cannot read the models directory: {e}");
            Vec::new()
        }
        Err(e) => {
            error!("bundle loading task failed: {e}");
            Vec::new()
        }
    };
    let mut detectors: DetectorSet = HashMap::new();
    let mut refused = 0;
    for outcome in outcomes {
        match outcome {
            LoadOutcome::Loaded(d) => {
                let m = &d.manifest;
                info!(detector = %d.name, kind = %m.kind, obs_dim = m.obs_dim, act_dim = m.act_dim,
                      plan_steps = m.plan_steps, sensors = ?m.sensors, max_horizon = m.max_horizon, calibrated = m.calibration.is_some(),
                      sha256 = %m.module_sha256, "bundle loaded");
                health.set_detector_serving(&d.name).await;
                detectors.insert(d.name.clone(), d);
            }
            LoadOutcome::Refused { name, path, error } => {
                refused += 1;
                // One line per refusal, whatever libtorch's message looks like.
                let reason = error.to_string().split_whitespace().collect::<Vec<_>>().join(" ");
                error!(detector = %name, path = %path.display(), "bundle refused: {reason}");
            }
        }
    }
    metrics::set_bundles(detectors.len(), refused);
    let serving = !detectors.is_empty();
    let _ = state.detectors.set(detectors);
    if state.shutdown.is_cancelled() {
        return;
    }
    if serving {
        health.set_overall(ServingStatus::Serving).await;
        info!("SERVING");
    } else {
        error!(models_dir = %models_dir.display(), "no bundle could be loaded; staying NOT_SERVING");
    }
}
