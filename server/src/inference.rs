//! libtorch inference off the async runtime: a dedicated thread pool runs every module call, so
//! a slow detector never blocks tokio's workers. No autograd anywhere.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Arc;
use std::thread::JoinHandle;

use tch::{Kind, Tensor};
use tokio::sync::oneshot;

use crate::bundle::Detector;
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
}

/// A TorchScript detector module with its input sizes.
pub struct ScoringModule {
    module: tch::CModule,
    obs_dim: usize,
    act_dim: usize,
}

impl ScoringModule {
    pub fn new(module: tch::CModule, obs_dim: usize, act_dim: usize) -> Self {
        ScoringModule { module, obs_dim, act_dim }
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
/// that `score_last` agrees with the last column of `forward`.
pub fn warm_up(module: &ScoringModule, max_horizon: usize) -> Result<(), InferenceError> {
    let _no_grad = tch::no_grad_guard();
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

/// A fixed set of OS threads that own all libtorch work.
pub struct InferencePool {
    jobs: Option<crossbeam_channel::Sender<Job>>,
    workers: Vec<JoinHandle<()>>,
}

impl InferencePool {
    pub fn new(workers: usize, intra_op_threads: usize) -> Self {
        // libtorch's intra-op pool is process-wide; each job then uses up to this many threads.
        tch::set_num_threads(intra_op_threads.max(1) as i32);
        let (tx, rx) = crossbeam_channel::unbounded::<Job>();
        let workers = (0..workers.max(1))
            .map(|i| {
                let rx = rx.clone();
                std::thread::Builder::new()
                    .name(format!("inference-{i}"))
                    .spawn(move || {
                        let _no_grad = tch::no_grad_guard();
                        for job in rx {
                            run_job(job);
                        }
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

impl Drop for InferencePool {
    fn drop(&mut self) {
        self.jobs.take();
        for worker in self.workers.drain(..) {
            let _ = worker.join();
        }
    }
}
