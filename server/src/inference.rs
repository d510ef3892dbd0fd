//! libtorch inference off the async runtime: a dedicated thread pool runs every module call, so
//! a slow detector never blocks tokio's workers. No autograd anywhere.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tch::{Kind, Tensor};
use tokio::sync::oneshot;

use crate::bundle::Detector;
use crate::config::InferenceConfig;
use crate::error::InferenceError;

/// A batch in the module contract's layout: `obs [B,T,Do]`, `act [B,T,Da]` row-major, zero
/// padded past each episode's length.
#[derive(Debug, Clone)]
pub struct Batch {
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub lengths: Vec<i64>,
    pub steps: usize,
}

impl Batch {
    /// One episode of `steps` steps, unpadded.
    pub fn single(obs: Vec<f32>, act: Vec<f32>, steps: usize) -> Self {
        Batch { obs, act, lengths: vec![steps as i64], steps }
    }

    pub fn size(&self) -> usize {
        self.lengths.len()
    }

    /// Stacks single episodes of (possibly) different lengths into one zero-padded batch.
    pub fn stack(parts: &[&Batch], obs_dim: usize, act_dim: usize) -> Batch {
        let steps = parts.iter().map(|p| p.steps).max().unwrap_or(0);
        let rows: usize = parts.iter().map(|p| p.size()).sum();
        let mut obs = vec![0.0; rows * steps * obs_dim];
        let mut act = vec![0.0; rows * steps * act_dim];
        let mut lengths = Vec::with_capacity(rows);
        let mut row = 0;
        for part in parts {
            for b in 0..part.size() {
                let (o, a) = (part.steps * obs_dim, part.steps * act_dim);
                obs[row * steps * obs_dim..][..o].copy_from_slice(&part.obs[b * o..][..o]);
                act[row * steps * act_dim..][..a].copy_from_slice(&part.act[b * a..][..a]);
                lengths.push(part.lengths[b]);
                row += 1;
            }
        }
        Batch { obs, act, lengths, steps }
    }
}

/// A TorchScript detector module with its input sizes.
pub struct ScoringModule {
    module: tch::CModule,
    obs_dim: usize,
    act_dim: usize,
    receptive_field: Option<usize>,
    /// A `receptive_field()` that returned something unusable; warm-up refuses the bundle.
    bad_receptive_field: Option<String>,
}

impl ScoringModule {
    /// Wraps a loaded module; reads its optional `receptive_field()` method
    /// (docs/bundle-format.md): how many trailing steps `score_last` needs.
    pub fn new(module: tch::CModule, obs_dim: usize, act_dim: usize) -> Self {
        let (receptive_field, bad_receptive_field) =
            match module.method_is::<tch::IValue>("receptive_field", &[]) {
                // no such method: score_last needs the whole prefix (bundles without the extension)
                Err(_) => (None, None),
                Ok(tch::IValue::Int(w)) if w >= 1 => (Some(w as usize), None),
                Ok(other) => (None, Some(format!("{other:?}"))),
            };
        ScoringModule { module, obs_dim, act_dim, receptive_field, bad_receptive_field }
    }

    /// Trailing steps `score_last` needs (`None`: the whole prefix).
    pub fn receptive_field(&self) -> Option<usize> {
        self.receptive_field
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    fn inputs(&self, batch: &Batch) -> [Tensor; 3] {
        let (b, t) = (batch.size() as i64, batch.steps as i64);
        [
            Tensor::from_slice(&batch.obs).view([b, t, self.obs_dim as i64]),
            Tensor::from_slice(&batch.act).view([b, t, self.act_dim as i64]),
            Tensor::from_slice(&batch.lengths),
        ]
    }

    /// Raw score of the full prefix of each episode: `[B]`.
    pub fn score_last(&self, batch: &Batch) -> Result<Vec<f32>, InferenceError> {
        let out = self.module.method_ts("score_last", &self.inputs(batch))?;
        to_scores(out, "score_last", vec![batch.size() as i64])
    }

    /// Raw score of every prefix of each episode: `[B*T]`, row-major.
    pub fn score_all(&self, batch: &Batch) -> Result<Vec<f32>, InferenceError> {
        let out = self.module.forward_ts(&self.inputs(batch))?;
        to_scores(out, "forward", vec![batch.size() as i64, batch.steps as i64])
    }
}

fn to_scores(out: Tensor, method: &'static str, expected: Vec<i64>) -> Result<Vec<f32>, InferenceError> {
    if out.size() != expected {
        return Err(InferenceError::Shape { method, got: out.size(), expected });
    }
    let scores = Vec::<f32>::try_from(out.to_kind(Kind::Float).contiguous().view(-1))?;
    Ok(scores)
}

/// Runs both entry points once on zeros at a short and at the full horizon, checking shapes and
/// that `score_last` agrees with the last column of `forward`. A module that declares a
/// `receptive_field()` must give the same `score_last` on its last W steps as on the whole
/// prefix (checked on deterministic pseudo-random input), or it is refused.
pub fn warm_up(module: &ScoringModule, max_horizon: usize) -> Result<(), InferenceError> {
    let _no_grad = tch::no_grad_guard();
    if let Some(bad) = &module.bad_receptive_field {
        return Err(InferenceError::BadReceptiveField(bad.clone()));
    }
    if let Some(window) = module.receptive_field.filter(|&w| w < max_horizon) {
        let mut x = 0x2545_F491_4F6C_DD1Du64;
        let mut values = |n: usize| -> Vec<f32> {
            (0..n)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    (x >> 40) as f32 / (1u64 << 23) as f32 - 1.0
                })
                .collect()
        };
        let (od, ad) = (module.obs_dim, module.act_dim);
        let (obs, act) = (values(max_horizon * od), values(max_horizon * ad));
        let full = module.score_last(&Batch::single(obs.clone(), act.clone(), max_horizon))?[0];
        let start = max_horizon - window;
        let windowed =
            module.score_last(&Batch::single(obs[start * od..].to_vec(), act[start * ad..].to_vec(), window))?[0];
        if !(full.is_finite() && (full - windowed).abs() <= 1e-5 * (1.0 + full.abs())) {
            return Err(InferenceError::WindowMismatch { window, horizon: max_horizon, full, windowed });
        }
    }
    for steps in [1.min(max_horizon), max_horizon] {
        let batch = Batch::single(
            vec![0.0; steps * module.obs_dim],
            vec![0.0; steps * module.act_dim],
            steps,
        );
        let last = module.score_last(&batch)?;
        let all = module.score_all(&batch)?;
        if !last.iter().chain(all.iter()).all(|s| s.is_finite()) {
            return Err(InferenceError::NonFinite { method: "warm-up" });
        }
        let (a, b) = (last[0], all[steps - 1]);
        if (a - b).abs() > 1e-4 * (1.0 + a.abs().max(b.abs())) {
            return Err(InferenceError::Inconsistent { last: a, forward: b });
        }
    }
    Ok(())
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Method {
    Last,
    All,
}

struct Job {
    detector: Arc<Detector>,
    method: Method,
    batch: Batch,
    reply: oneshot::Sender<Result<Vec<f32>, InferenceError>>,
}

impl Job {
    /// Whether `other` can share one `score_last` call with this job.
    fn batches_with(&self, other: &Job) -> bool {
        self.method == Method::Last && other.method == Method::Last && Arc::ptr_eq(&self.detector, &other.detector)
    }
}

/// How the pool runs module calls (see `InferenceConfig`).
#[derive(Debug, Clone)]
pub struct PoolOptions {
    pub workers: usize,
    pub intra_op_threads: usize,
    /// Most StopCheck steps of one detector scored in one `score_last` call (1 = no batching).
    pub max_batch: usize,
    /// How long a worker holding a step waits for more steps of the same detector before it
    /// runs the batch; 0 batches only what is already queued (no added latency).
    pub batch_wait: Duration,
    /// libtorch's profiling graph executor. Off by default: it re-specialises the graph for every
    /// new prefix length, which made the first episode of a session several times slower.
    pub jit_profiling: bool,
}

impl PoolOptions {
    pub fn from_config(config: &InferenceConfig) -> Self {
        PoolOptions {
            workers: config.workers,
            intra_op_threads: config.intra_op_threads,
            max_batch: config.max_batch,
            batch_wait: Duration::from_micros(config.batch_wait_us),
            jit_profiling: config.jit_profiling,
        }
    }
}

/// A fixed set of OS threads that own all libtorch work.
pub struct InferencePool {
    jobs: Option<crossbeam_channel::Sender<Job>>,
    workers: Vec<JoinHandle<()>>,
}

impl InferencePool {
    pub fn new(workers: usize, intra_op_threads: usize) -> Self {
        Self::with_options(PoolOptions::from_config(&InferenceConfig {
            workers,
            intra_op_threads,
            ..InferenceConfig::default()
        }))
    }

    pub fn from_config(config: &InferenceConfig) -> Self {
        Self::with_options(PoolOptions::from_config(config))
    }

    pub fn with_options(options: PoolOptions) -> Self {
        // libtorch's intra-op pool is process-wide; each job then uses up to this many threads.
        tch::set_num_threads(options.intra_op_threads.max(1) as i32);
        tch::jit::set_profiling_mode(options.jit_profiling);
        let (tx, rx) = crossbeam_channel::unbounded::<Job>();
        let workers = (0..options.workers.max(1))
            .map(|i| {
                let rx = rx.clone();
                let options = options.clone();
                std::thread::Builder::new()
                    .name(format!("inference-{i}"))
                    .spawn(move || {
                        let _no_grad = tch::no_grad_guard();
                        work(&rx, &options);
                    })
                    .expect("spawning an inference thread")
            })
            .collect();
        InferencePool { jobs: Some(tx), workers }
    }

    pub async fn score_last(&self, detector: Arc<Detector>, batch: Batch) -> Result<Vec<f32>, InferenceError> {
        self.submit(detector, Method::Last, batch).await
    }

    pub async fn score_all(&self, detector: Arc<Detector>, batch: Batch) -> Result<Vec<f32>, InferenceError> {
        self.submit(detector, Method::All, batch).await
    }

    async fn submit(&self, detector: Arc<Detector>, method: Method, batch: Batch) -> Result<Vec<f32>, InferenceError> {
        let (reply, answer) = oneshot::channel();
        let jobs = self.jobs.as_ref().ok_or(InferenceError::PoolClosed)?;
        jobs.send(Job { detector, method, batch, reply }).map_err(|_| InferenceError::PoolClosed)?;
        answer.await.map_err(|_| InferenceError::PoolClosed)?
    }
}

/// One worker's loop: take a job; if it is a StopCheck step, gather the steps of the same
/// detector already queued (or arriving within `batch_wait`) into one call. A job of another
/// kind met while gathering ends the gathering and runs next.
fn work(rx: &crossbeam_channel::Receiver<Job>, options: &PoolOptions) {
    let mut held: Option<Job> = None;
    loop {
        let job = match held.take() {
            Some(job) => job,
            None => match rx.recv() {
                Ok(job) => job,
                Err(_) => return,
            },
        };
        if job.method != Method::Last || options.max_batch <= 1 {
            run_job(job);
            continue;
        }
        let mut group = vec![job];
        let deadline = Instant::now() + options.batch_wait;
        while group.len() < options.max_batch {
            let next = match rx.try_recv() {
                Ok(job) => job,
                Err(crossbeam_channel::TryRecvError::Disconnected) => break,
                Err(crossbeam_channel::TryRecvError::Empty) => {
                    let now = Instant::now();
                    if now >= deadline {
                        break;
                    }
                    match rx.recv_timeout(deadline - now) {
                        Ok(job) => job,
                        Err(_) => break,
                    }
                }
            };
            if group[0].batches_with(&next) {
                group.push(next);
            } else {
                held = Some(next);
                break;
            }
        }
        if group.len() == 1 {
            run_job(group.pop().expect("one job"));
        } else {
            run_group(group);
        }
    }
}

fn run_job(job: Job) {
    let Job { detector, method, batch, reply } = job;
    // A panic inside a module call must cost one answer, not a worker thread.
    let result = catch_unwind(AssertUnwindSafe(|| match method {
        Method::Last => detector.module.score_last(&batch),
        Method::All => detector.module.score_all(&batch),
    }))
    .unwrap_or(Err(InferenceError::Panicked));
    let _ = reply.send(result);
}

/// Several sessions' steps of one detector in one `score_last` call (zero-padded to the longest
/// prefix, as the contract allows). If the batched call fails, every step is retried alone, so
/// one session's failure never becomes another's.
fn run_group(group: Vec<Job>) {
    let module = &group[0].detector.module;
    let parts: Vec<&Batch> = group.iter().map(|j| &j.batch).collect();
    let stacked = Batch::stack(&parts, module.obs_dim, module.act_dim);
    let result = catch_unwind(AssertUnwindSafe(|| module.score_last(&stacked))).unwrap_or(Err(InferenceError::Panicked));
    match result {
        Ok(scores) if scores.len() == stacked.size() => {
            let mut offset = 0;
            for job in group {
                let n = job.batch.size();
                let _ = job.reply.send(Ok(scores[offset..offset + n].to_vec()));
                offset += n;
            }
        }
        _ => group.into_iter().for_each(run_job),
    }
}

impl Drop for InferencePool {
    fn drop(&mut self) {
        self.jobs.take();
        for worker in self.workers.drain(..) {
            let _ = worker.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stacking_pads_each_episode_with_zeros_to_the_longest() {
        let a = Batch::single(vec![1.0, 2.0], vec![10.0], 1); // obs_dim 2, act_dim 1
        let b = Batch::single(vec![3.0, 4.0, 5.0, 6.0, 7.0, 8.0], vec![11.0, 12.0, 13.0], 3);
        let s = Batch::stack(&[&a, &b], 2, 1);
        assert_eq!((s.size(), s.steps), (2, 3));
        assert_eq!(s.lengths, vec![1, 3]);
        assert_eq!(s.obs, vec![1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]);
        assert_eq!(s.act, vec![10.0, 0.0, 0.0, 11.0, 12.0, 13.0]);
    }

    #[test]
    fn stacking_keeps_multi_row_parts_in_order() {
        let two = Batch { obs: vec![1.0, 2.0], act: vec![3.0, 4.0], lengths: vec![1, 1], steps: 1 };
        let one = Batch::single(vec![5.0, 6.0], vec![7.0, 8.0], 2);
        let s = Batch::stack(&[&two, &one], 1, 1);
        assert_eq!(s.lengths, vec![1, 1, 2]);
        assert_eq!(s.obs, vec![1.0, 0.0, 2.0, 0.0, 5.0, 6.0]);
        assert_eq!(s.act, vec![3.0, 0.0, 4.0, 0.0, 7.0, 8.0]);
    }
}
