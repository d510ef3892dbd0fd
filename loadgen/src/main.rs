//! policystop-loadgen: drives a running policystop-server over loopback gRPC and reports what a
//! fleet of controllers would see.
//!
//! - `stop-check`: N concurrent StopCheck sessions, each streaming episodes of `--steps` steps at
//!   `--rate-hz` (0 = as fast as the server answers). Client-observed step latency (send → decision)
//!   p50/p99/p99.9, steps/s, errors, and the server's CPU and resident memory from /proc.
//! - `score-episodes`: ScoreEpisodes throughput (prefix scores per second) on a test set.
//! - `memory`: resident memory per open session (N sessions held open with k buffered steps).
//!
//! Every run is bounded in count (`--sessions × --episodes × --steps`) and in time
//! (`--max-seconds`), talks to loopback addresses only, and prints one JSON object per run (also
//! appended to `--json FILE`). The client code is generated from the same proto file as the
//! server's (build.rs).

mod procstat;

/// The client generated from proto/policystop/v1/policystop.proto (see build.rs).
// StopCheckResponse's `opened` (the detector's info, sensor names included) outweighs its
// `decision`; it is sent once per session, so the size of the oneof costs nothing worth boxing.
#[allow(clippy::large_enum_variant)]
mod pb {
    tonic::include_proto!("policystop.v1");
}

use std::io::Write;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use clap::{Parser, Subcommand};
use hdrhistogram::Histogram;
use pb::{policy_stop_client::PolicyStopClient, stop_check_request, stop_check_response};
use serde_json::{json, Value};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::{Channel, Endpoint};

use procstat::ProcSampler;

#[derive(Parser)]
#[command(name = "policystop-loadgen", about = "Load generator for policystop-server (loopback only)")]
struct Cli {
    /// Server address; must be a loopback address.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    target: String,
    /// Server process id, for CPU (utime+stime) and VmRSS from /proc.
    #[arg(long)]
    server_pid: Option<u32>,
    /// Appends each run's JSON result as one line to this file.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Free-form label copied into the result (e.g. "rust" or "python-grpcio").
    #[arg(long, default_value = "")]
    label: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Concurrent StopCheck sessions.
    StopCheck {
        #[arg(long)]
        detector: String,
        #[arg(long, default_value_t = 1)]
        sessions: usize,
        /// Episodes per session, run one after the other.
        #[arg(long, default_value_t = 1)]
        episodes: usize,
        #[arg(long, default_value_t = 200)]
        steps: usize,
        /// Steps per second per session; 0 sends the next step as soon as a decision arrives.
        #[arg(long, default_value_t = 10.0)]
        rate_hz: f64,
        /// Sessions sharing one HTTP/2 connection (1 = one connection per robot).
        #[arg(long, default_value_t = 1)]
        sessions_per_connection: usize,
        /// Untimed episodes run by one session before the measured run (module warm-up).
        #[arg(long, default_value_t = 1)]
        warmup_episodes: usize,
        #[arg(long, default_value_t = 120.0)]
        max_seconds: f64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// ScoreEpisodes throughput.
    ScoreEpisodes {
        #[arg(long)]
        detector: String,
        #[arg(long, default_value_t = 200)]
        episodes: usize,
        #[arg(long, default_value_t = 200)]
        steps: usize,
        /// Episodes per request.
        #[arg(long, default_value_t = 50)]
        per_request: usize,
        /// Passes over the test set (bounded by --max-seconds too).
        #[arg(long, default_value_t = 1)]
        repeats: usize,
        #[arg(long, default_value_t = 300.0)]
        max_seconds: f64,
        #[arg(long, default_value_t = 2)]
        seed: u64,
    },
    /// Resident memory per open session: opens N sessions, sends k steps on each, holds them.
    Memory {
        #[arg(long)]
        detector: String,
        #[arg(long, default_value_t = 256)]
        sessions: usize,
        /// Steps buffered per session before measuring.
        #[arg(long, default_value_t = 1)]
        steps: usize,
        #[arg(long, default_value_t = 64)]
        sessions_per_connection: usize,
        #[arg(long, default_value_t = 60.0)]
        max_seconds: f64,
    },
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    ensure_loopback(&cli.target)?;
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let mut result = runtime.block_on(run(&cli))?;
    result["label"] = json!(cli.label);
    let line = serde_json::to_string(&result)?;
    println!("{line}");
    if let Some(path) = &cli.json {
        let mut f = std::fs::OpenOptions::new().create(true).append(true).open(path)?;
        writeln!(f, "{line}")?;
    }
    Ok(())
}

fn ensure_loopback(target: &str) -> anyhow::Result<()> {
    let rest = target.strip_prefix("http://").context("target must be http://HOST:PORT")?;
    let host = rest.rsplit_once(':').map(|(h, _)| h).unwrap_or(rest);
    let host = host.trim_start_matches('[').trim_end_matches(']');
    let loopback = host == "localhost"
        || host.parse::<std::net::IpAddr>().map(|ip| ip.is_loopback()).unwrap_or(false);
    if !loopback {
        bail!("refusing non-loopback target {target}: the load generator drives loopback servers only");
    }
    Ok(())
}

async fn connect(target: &str) -> anyhow::Result<PolicyStopClient<Channel>> {
    let channel = Endpoint::from_shared(target.to_owned())?
        .tcp_nodelay(true)
        .connect_timeout(Duration::from_secs(5))
        .connect()
        .await
        .with_context(|| format!("connecting to {target}"))?;
    Ok(PolicyStopClient::new(channel)
        .max_decoding_message_size(256 << 20)
        .max_encoding_message_size(256 << 20))
}

async fn run(cli: &Cli) -> anyhow::Result<Value> {
    let client = connect(&cli.target).await?;
    match &cli.command {
        Command::StopCheck {
            detector,
            sessions,
            episodes,
            steps,
            rate_hz,
            sessions_per_connection,
            warmup_episodes,
            max_seconds,
            seed,
        } => {
            let info = detector_info(&client, detector).await?;
            let spec = SessionSpec {
                detector: detector.clone(),
                obs_dim: info.obs_dim as usize,
                act_dim: info.act_dim as usize,
                plan_len: plan_len(&info),
                sensor_len: info.sensors.len(),
                steps: *steps,
                episodes: *episodes,
                rate_hz: *rate_hz,
                seed: *seed,
            };
            stop_check(cli, client, spec, *sessions, *sessions_per_connection, *warmup_episodes, *max_seconds)
                .await
        }
        Command::ScoreEpisodes { detector, episodes, steps, per_request, repeats, max_seconds, seed } => {
            let info = detector_info(&client, detector).await?;
            score_episodes(cli, client, &info, *episodes, *steps, *per_request, *repeats, *max_seconds, *seed)
                .await
        }
        Command::Memory { detector, sessions, steps, sessions_per_connection, max_seconds } => {
            let info = detector_info(&client, detector).await?;
            memory(cli, &info, *sessions, *steps, *sessions_per_connection, *max_seconds).await
        }
    }
}

async fn detector_info(client: &PolicyStopClient<Channel>, name: &str) -> anyhow::Result<pb::DetectorInfo> {
    let mut client = client.clone();
    Ok(client
        .get_detector(pb::GetDetectorRequest { name: name.to_owned() })
        .await
        .with_context(|| format!("GetDetector {name}"))?
        .into_inner())
}

/// Deterministic pseudo-random values in [-1, 1) (splitmix64): no data files needed, and every
/// run and baseline sees the same episodes for the same seed.
struct Values(u64);

impl Values {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        ((z >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.next()).collect()
    }
}

/// Values of one step's plan for a detector that declares one (0: it needs none). The load
/// generator sends zeros for plans and sensor readings (one per channel the detector declares):
/// what they hold does not change what scoring them costs.
fn plan_len(info: &pb::DetectorInfo) -> usize {
    info.plan_steps as usize * info.act_dim as usize
}

#[derive(Clone)]
struct SessionSpec {
    detector: String,
    obs_dim: usize,
    act_dim: usize,
    plan_len: usize,
    sensor_len: usize,
    steps: usize,
    episodes: usize,
    rate_hz: f64,
    seed: u64,
}

#[derive(Default)]
struct Tally {
    latency_us: Option<Histogram<u64>>,
    server_us: Option<Histogram<u64>>,
    steps: u64,
    episodes: u64,
    errors: u64,
    late_steps: u64,
    first_errors: Vec<String>,
}

impl Tally {
    fn new() -> Self {
        Tally {
            latency_us: Some(Histogram::new_with_bounds(1, 60_000_000, 3).expect("histogram bounds")),
            server_us: Some(Histogram::new_with_bounds(1, 60_000_000, 3).expect("histogram bounds")),
            ..Tally::default()
        }
    }

    fn error(&mut self, what: String) {
        self.errors += 1;
        if self.first_errors.len() < 5 {
            self.first_errors.push(what);
        }
    }

    fn merge(&mut self, other: Tally) {
        if let (Some(a), Some(b)) = (self.latency_us.as_mut(), other.latency_us.as_ref()) {
            let _ = a.add(b);
        }
        if let (Some(a), Some(b)) = (self.server_us.as_mut(), other.server_us.as_ref()) {
            let _ = a.add(b);
        }
        self.steps += other.steps;
        self.episodes += other.episodes;
        self.errors += other.errors;
        self.late_steps += other.late_steps;
        for e in other.first_errors {
            if self.first_errors.len() < 5 {
                self.first_errors.push(e);
            }
        }
    }
}

fn quantiles(h: &Histogram<u64>) -> Value {
    if h.is_empty() {
        return Value::Null;
    }
    json!({
        "p50": h.value_at_quantile(0.5),
        "p90": h.value_at_quantile(0.9),
        "p99": h.value_at_quantile(0.99),
        "p999": h.value_at_quantile(0.999),
        "max": h.max(),
        "mean": (h.mean() * 10.0).round() / 10.0,
    })
}

/// One session: `spec.episodes` episodes, one StopCheck stream each.
async fn run_session(
    client: PolicyStopClient<Channel>,
    spec: SessionSpec,
    session: usize,
    phase: Duration,
    deadline: Instant,
    measured: bool,
) -> Tally {
    let mut tally = Tally::new();
    let mut values = Values(spec.seed.wrapping_mul(1_000_003).wrapping_add(session as u64));
    let period = if spec.rate_hz > 0.0 { Some(Duration::from_secs_f64(1.0 / spec.rate_hz)) } else { None };
    if period.is_some() {
        tokio::time::sleep(phase).await;
    }
    for episode in 0..spec.episodes {
        if Instant::now() >= deadline {
            break;
        }
        let id = format!("loadgen-{}-{}-{session}-{episode}-{}", std::process::id(), spec.seed, measured as u8);
        match run_episode(&client, &spec, &id, period, deadline, &mut values, &mut tally).await {
            Ok(()) => tally.episodes += 1,
            Err(e) => tally.error(format!("{id}: {e:#}")),
        }
    }
    tally
}

async fn run_episode(
    client: &PolicyStopClient<Channel>,
    spec: &SessionSpec,
    episode_id: &str,
    period: Option<Duration>,
    deadline: Instant,
    values: &mut Values,
    tally: &mut Tally,
) -> anyhow::Result<()> {
    let mut client = client.clone();
    let (tx, rx) = mpsc::channel(4);
    let open = pb::StopCheckRequest {
        kind: Some(stop_check_request::Kind::Open(pb::OpenSession {
            detector: spec.detector.clone(),
            episode_id: episode_id.to_owned(),
            labels: Default::default(),
        })),
    };
    tx.send(open).await.context("queueing open")?;
    let mut inbound = client.stop_check(ReceiverStream::new(rx)).await.context("StopCheck")?.into_inner();
    match inbound.message().await.context("reading opened")? {
        Some(pb::StopCheckResponse { kind: Some(stop_check_response::Kind::Opened(_)) }) => {}
        other => bail!("expected `opened`, got {other:?}"),
    }
    let latency = tally.latency_us.as_mut().expect("histogram");
    let mut next = tokio::time::Instant::now();
    for index in 0..spec.steps {
        if Instant::now() >= deadline {
            break;
        }
        if let Some(period) = period {
            let now = tokio::time::Instant::now();
            if now > next + period {
                // the previous answer came after this step was due: a robot would be late too
                tally.late_steps += 1;
                next = now;
            } else {
                tokio::time::sleep_until(next).await;
            }
            next += period;
        }
        let step = pb::StopCheckRequest {
            kind: Some(stop_check_request::Kind::Step(pb::Step {
                index: index as u32,
                observation: values.vec(spec.obs_dim),
                action: values.vec(spec.act_dim),
                planned_actions: vec![0.0; spec.plan_len],
                sensors: vec![0.0; spec.sensor_len],
            })),
        };
        let sent = Instant::now();
        tx.send(step).await.context("queueing step")?;
        let reply = inbound.message().await.with_context(|| format!("step {index}"))?;
        let us = (sent.elapsed().as_micros() as u64).max(1);
        match reply {
            Some(pb::StopCheckResponse { kind: Some(stop_check_response::Kind::Decision(d)) })
                if d.index == index as u32 && d.accepted && d.score.is_some() =>
            {
                let _ = latency.record(us);
                let _ = tally.server_us.as_mut().expect("histogram").record(d.server_latency_us.max(1));
                tally.steps += 1;
            }
            other => bail!("step {index}: unexpected answer {other:?}"),
        }
    }
    drop(tx); // half-close: the server ends the stream with OK
    while inbound.message().await.context("draining")?.is_some() {}
    Ok(())
}

async fn stop_check(
    cli: &Cli,
    client: PolicyStopClient<Channel>,
    spec: SessionSpec,
    sessions: usize,
    per_connection: usize,
    warmup_episodes: usize,
    max_seconds: f64,
) -> anyhow::Result<Value> {
    if warmup_episodes > 0 {
        let warm = SessionSpec { episodes: warmup_episodes, rate_hz: 0.0, seed: spec.seed ^ 0xABCD, ..spec.clone() };
        let t = run_session(client.clone(), warm, usize::MAX, Duration::ZERO, Instant::now() + Duration::from_secs(60), false)
            .await;
        if t.errors > 0 {
            bail!("warm-up failed: {:?}", t.first_errors);
        }
    }
    let mut clients = Vec::new();
    for _ in 0..sessions.div_ceil(per_connection.max(1)) {
        clients.push(connect(&cli.target).await?);
    }
    let sampler = ProcSampler::start(cli.server_pid);
    let started = Instant::now();
    let deadline = started + Duration::from_secs_f64(max_seconds);
    let period = if spec.rate_hz > 0.0 { 1.0 / spec.rate_hz } else { 0.0 };
    let tasks: Vec<_> = (0..sessions)
        .map(|s| {
            let client = clients[s / per_connection.max(1)].clone();
            // sessions start spread over one period, as independent robots would
            let phase = Duration::from_secs_f64(period * s as f64 / sessions as f64);
            tokio::spawn(run_session(client, spec.clone(), s, phase, deadline, true))
        })
        .collect();
    let mut tally = Tally::new();
    for task in tasks {
        match task.await {
            Ok(t) => tally.merge(t),
            Err(e) => tally.error(format!("session task: {e}")),
        }
    }
    let elapsed = started.elapsed().as_secs_f64();
    let server = sampler.finish().await;
    let truncated = Instant::now() >= deadline;
    let h = tally.latency_us.as_ref().expect("histogram");
    Ok(json!({
        "mode": "stop_check",
        "detector": spec.detector,
        "sessions": sessions,
        "sessions_per_connection": per_connection,
        "episodes_per_session": spec.episodes,
        "steps_per_episode": spec.steps,
        "rate_hz": spec.rate_hz,
        "elapsed_s": round3(elapsed),
        "steps": tally.steps,
        "episodes": tally.episodes,
        "errors": tally.errors,
        "first_errors": tally.first_errors,
        "late_steps": tally.late_steps,
        "truncated_by_time": truncated,
        "steps_per_s": round3(tally.steps as f64 / elapsed),
        "latency_us": quantiles(h),
        "server_latency_us": quantiles(tally.server_us.as_ref().expect("histogram")),
        "server": server,
    }))
}

#[allow(clippy::too_many_arguments)]
async fn score_episodes(
    cli: &Cli,
    client: PolicyStopClient<Channel>,
    info: &pb::DetectorInfo,
    episodes: usize,
    steps: usize,
    per_request: usize,
    repeats: usize,
    max_seconds: f64,
    seed: u64,
) -> anyhow::Result<Value> {
    let (obs_dim, act_dim) = (info.obs_dim as usize, info.act_dim as usize);
    let mut values = Values(seed);
    let test_set: Vec<pb::Episode> = (0..episodes)
        .map(|e| pb::Episode {
            episode_id: format!("test-{e}"),
            length: steps as u32,
            observations: values.vec(steps * obs_dim),
            actions: values.vec(steps * act_dim),
            planned_actions: vec![0.0; steps * plan_len(info)],
            sensors: vec![0.0; steps * info.sensors.len()],
        })
        .collect();
    let requests: Vec<pb::ScoreEpisodesRequest> = test_set
        .chunks(per_request.max(1))
        .map(|chunk| pb::ScoreEpisodesRequest { detector: info.name.clone(), episodes: chunk.to_vec() })
        .collect();
    // warm-up: one small request
    let mut warm = client.clone();
    let first = pb::ScoreEpisodesRequest { detector: info.name.clone(), episodes: test_set[..1].to_vec() };
    warm.score_episodes(first).await.context("ScoreEpisodes warm-up")?;

    let sampler = ProcSampler::start(cli.server_pid);
    let started = Instant::now();
    let deadline = started + Duration::from_secs_f64(max_seconds);
    let (mut prefixes, mut scored_episodes, mut errors, mut passes) = (0u64, 0u64, 0u64, 0usize);
    let mut request_ms = Histogram::<u64>::new_with_bounds(1, 3_600_000, 3)?;
    let mut first_errors = Vec::new();
    'passes: for _ in 0..repeats.max(1) {
        for request in &requests {
            if Instant::now() >= deadline {
                break 'passes;
            }
            let mut c = client.clone();
            let sent = Instant::now();
            match c.score_episodes(request.clone()).await {
                Ok(response) => {
                    let _ = request_ms.record((sent.elapsed().as_millis() as u64).max(1));
                    for e in response.into_inner().episodes {
                        if e.scores.len() == steps {
                            prefixes += steps as u64;
                            scored_episodes += 1;
                        } else {
                            errors += 1;
                        }
                    }
                }
                Err(status) => {
                    errors += 1;
                    if first_errors.len() < 5 {
                        first_errors.push(status.to_string());
                    }
                }
            }
        }
        passes += 1;
    }
    let elapsed = started.elapsed().as_secs_f64();
    let server = sampler.finish().await;
    Ok(json!({
        "mode": "score_episodes",
        "detector": info.name,
        "test_episodes": episodes,
        "steps_per_episode": steps,
        "episodes_per_request": per_request,
        "passes": passes,
        "elapsed_s": round3(elapsed),
        "episodes_scored": scored_episodes,
        "prefix_scores": prefixes,
        "prefix_scores_per_s": round3(prefixes as f64 / elapsed),
        "errors": errors,
        "first_errors": first_errors,
        "request_ms": quantiles(&request_ms),
        "server": server,
    }))
}

async fn memory(
    cli: &Cli,
    info: &pb::DetectorInfo,
    sessions: usize,
    steps: usize,
    per_connection: usize,
    max_seconds: f64,
) -> anyhow::Result<Value> {
    let Some(pid) = cli.server_pid else { bail!("memory needs --server-pid") };
    let deadline = Instant::now() + Duration::from_secs_f64(max_seconds);
    let mut clients = Vec::new();
    for _ in 0..sessions.div_ceil(per_connection.max(1)) {
        clients.push(connect(&cli.target).await?);
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let before = procstat::rss_kib(pid)?;
    let spec = SessionSpec {
        detector: info.name.clone(),
        obs_dim: info.obs_dim as usize,
        act_dim: info.act_dim as usize,
        plan_len: plan_len(info),
        sensor_len: info.sensors.len(),
        steps,
        episodes: 1,
        rate_hz: 0.0,
        seed: 9,
    };
    let barrier = Arc::new(tokio::sync::Barrier::new(sessions + 1));
    let release = Arc::new(tokio::sync::Notify::new());
    let failures = Arc::new(Mutex::new(Vec::<String>::new()));
    let mut tasks = Vec::new();
    for s in 0..sessions {
        let (client, spec, barrier, release, failures) = (
            clients[s / per_connection.max(1)].clone(),
            spec.clone(),
            Arc::clone(&barrier),
            Arc::clone(&release),
            Arc::clone(&failures),
        );
        tasks.push(tokio::spawn(async move {
            let held = hold_session(client, &spec, s, deadline).await;
            if let Err(e) = &held {
                failures.lock().unwrap_or_else(|p| p.into_inner()).push(format!("{e:#}"));
            }
            let notified = release.notified();
            barrier.wait().await;
            notified.await;
            drop(held);
        }));
    }
    barrier.wait().await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let held = procstat::rss_kib(pid)?;
    release.notify_waiters();
    for t in tasks {
        let _ = t.await;
    }
    let errors = failures.lock().unwrap_or_else(|p| p.into_inner()).clone();
    let buffered_kib = (steps * (spec.obs_dim + spec.sensor_len + spec.act_dim + spec.plan_len) * 4) as f64 / 1024.0;
    let per_session = (held as f64 - before as f64) / sessions as f64;
    Ok(json!({
        "mode": "memory",
        "detector": info.name,
        "sessions": sessions,
        "steps_buffered": steps,
        "sessions_per_connection": per_connection,
        "rss_kib_before": before,
        "rss_kib_held": held,
        "rss_kib_per_session": round3(per_session),
        "buffered_kib_per_session": round3(buffered_kib),
        "rss_kib_per_session_beyond_buffer": round3(per_session - buffered_kib),
        "errors": errors.len(),
        "first_errors": errors.into_iter().take(5).collect::<Vec<_>>(),
    }))
}

/// Opens a session and sends `steps` steps; the returned stream keeps the session open.
async fn hold_session(
    client: PolicyStopClient<Channel>,
    spec: &SessionSpec,
    s: usize,
    deadline: Instant,
) -> anyhow::Result<(mpsc::Sender<pb::StopCheckRequest>, tonic::Streaming<pb::StopCheckResponse>)> {
    let mut client = client;
    let mut values = Values(s as u64);
    let (tx, rx) = mpsc::channel(4);
    tx.send(pb::StopCheckRequest {
        kind: Some(stop_check_request::Kind::Open(pb::OpenSession {
            detector: spec.detector.clone(),
            episode_id: format!("memory-{}-{s}", std::process::id()),
            labels: Default::default(),
        })),
    })
    .await?;
    let mut inbound = client.stop_check(ReceiverStream::new(rx)).await?.into_inner();
    inbound.message().await?.context("no `opened`")?;
    for index in 0..spec.steps {
        if Instant::now() >= deadline {
            bail!("time limit");
        }
        tx.send(pb::StopCheckRequest {
            kind: Some(stop_check_request::Kind::Step(pb::Step {
                index: index as u32,
                observation: values.vec(spec.obs_dim),
                action: values.vec(spec.act_dim),
                planned_actions: vec![0.0; spec.plan_len],
                sensors: vec![0.0; spec.sensor_len],
            })),
        })
        .await?;
        inbound.message().await?.context("stream ended")?;
    }
    Ok((tx, inbound))
}

fn round3(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}
