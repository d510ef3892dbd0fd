//! Prometheus metrics through the `metrics` facade; names are listed in docs/server.md.

use std::net::SocketAddr;

use metrics_exporter_prometheus::{Matcher, PrometheusBuilder};

use crate::episode::StopReason;
use crate::pb;

pub const STEP_LATENCY: &str = "policystop_step_latency_seconds";
pub const SESSIONS_OPEN: &str = "policystop_sessions_open";
pub const STOPS: &str = "policystop_stops_total";
pub const RPC_ERRORS: &str = "policystop_rpc_errors_total";
pub const EPISODES_SCORED: &str = "policystop_score_episodes_total";
pub const BUNDLES_LOADED: &str = "policystop_bundles_loaded";
pub const BUNDLES_REFUSED: &str = "policystop_bundles_refused";

/// Serves `/metrics` on `addr`. Must run inside the tokio runtime.
pub fn install(addr: SocketAddr) -> Result<(), metrics_exporter_prometheus::BuildError> {
    PrometheusBuilder::new()
        .with_http_listener(addr)
        .set_buckets_for_metric(
            Matcher::Full(STEP_LATENCY.to_owned()),
            &[50e-6, 100e-6, 200e-6, 500e-6, 1e-3, 2e-3, 5e-3, 10e-3, 20e-3, 50e-3, 0.1, 0.5],
        )?
        .install()
}

pub fn observe_step_latency(detector: &str, seconds: f64) {
    metrics::histogram!(STEP_LATENCY, "detector" => detector.to_owned()).record(seconds);
}

pub fn set_open_sessions(n: usize) {
    metrics::gauge!(SESSIONS_OPEN).set(n as f64);
}

/// The `reason` label is the proto enum name, as docs/server.md lists it.
pub fn record_stop(detector: &str, reason: StopReason) {
    let reason = pb::StopReason::from(reason).as_str_name();
    metrics::counter!(STOPS, "detector" => detector.to_owned(), "reason" => reason)
        .increment(1);
}

pub fn record_rpc_error(rpc: &'static str, code: tonic::Code) {
    metrics::counter!(RPC_ERRORS, "rpc" => rpc, "code" => format!("{code:?}")).increment(1);
}

pub fn record_episodes_scored(detector: &str, n: usize) {
    metrics::counter!(EPISODES_SCORED, "detector" => detector.to_owned()).increment(n as u64);
}

pub fn set_bundles(loaded: usize, refused: usize) {
    metrics::gauge!(BUNDLES_LOADED).set(loaded as f64);
    metrics::gauge!(BUNDLES_REFUSED).set(refused as f64);
}
