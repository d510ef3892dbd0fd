//! The inference pool: libtorch work off the async runtime. A dedicated thread pool runs every
//! module call, so a slow detector never blocks tokio's workers, and batches StopCheck steps of
//! the same module across sessions. A job is a scoring module and a batch in its layout; the pool
//! knows nothing of bundles or sessions. No autograd anywhere.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use crate::config::InferenceConfig;
use crate::error::InferenceError;
use crate::scoring::{Batch, Scored, ScoringModule};

#[derive(Clone, Copy, PartialEq, Eq)]
enum Method {
    Last,
    All,
}

struct Job {
    module: Arc<ScoringModule>,
    method: Method,
    batch: Batch,
    reply: oneshot::Sender<Result<Scored, InferenceError>>,
}

impl Job {
    /// Whether `other` can share one `score_last` call with this job.
    fn batches_with(&self, other: &Job) -> bool {
        self.method == Method::Last && other.method == Method::Last && Arc::ptr_eq(&self.module, &other.module)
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
    /// new prefix length, so a session's first episode would pay a recompilation at every step.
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

    /// StopCheck: the raw score of each row's newest prefix (`ScoringModule::score_newest`).
    pub async fn score_newest(&self, module: Arc<ScoringModule>, batch: Batch) -> Result<Scored, InferenceError> {
        self.submit(module, Method::Last, batch).await
    }

    /// ScoreEpisodes: the raw score of every prefix, `[B*T]`.
    pub async fn score_all(&self, module: Arc<ScoringModule>, batch: Batch) -> Result<Vec<f32>, InferenceError> {
        Ok(self.submit(module, Method::All, batch).await?.scores)
    }

    async fn submit(&self, module: Arc<ScoringModule>, method: Method, batch: Batch) -> Result<Scored, InferenceError> {
        let (reply, answer) = oneshot::channel();
        let jobs = self.jobs.as_ref().ok_or(InferenceError::PoolClosed)?;
        jobs.send(Job { module, method, batch, reply }).map_err(|_| InferenceError::PoolClosed)?;
        answer.await.map_err(|_| InferenceError::PoolClosed)?
    }
}

/// One worker's loop: take a job; if it is a StopCheck step, gather the steps of the same
/// module already queued (or arriving within `batch_wait`) into one call. A job of another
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
    let Job { module, method, batch, reply } = job;
    // A panic inside a module call must cost one answer, not a worker thread.
    let result = catch_unwind(AssertUnwindSafe(|| match method {
        Method::Last => module.score_newest(&batch),
        Method::All => module.score_all(&batch).map(|scores| Scored { scores, states: Vec::new() }),
    }))
    .unwrap_or(Err(InferenceError::Panicked));
    let _ = reply.send(result);
}

/// Several sessions' steps of one module in one `score_last` (or `score_step`) call, zero-padded
/// to the longest prefix as the contract allows. If the batched call fails, every step is retried
/// alone, so one session's failure never becomes another's.
fn run_group(group: Vec<Job>) {
    let module = &group[0].module;
    let parts: Vec<&Batch> = group.iter().map(|j| &j.batch).collect();
    let stacked = Batch::stack(&parts, module.obs_width(), module.act_width());
    let result = catch_unwind(AssertUnwindSafe(|| module.score_newest(&stacked))).unwrap_or(Err(InferenceError::Panicked));
    let state_size = module.stream().map_or(0, |s| s.state_size);
    match result {
        Ok(out) if out.scores.len() == stacked.size() && out.states.len() == stacked.size() * state_size => {
            let mut offset = 0;
            for job in group {
                let n = job.batch.size();
                let scored = Scored {
                    scores: out.scores[offset..offset + n].to_vec(),
                    states: out.states[offset * state_size..(offset + n) * state_size].to_vec(),
                };
                let _ = job.reply.send(Ok(scored));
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
