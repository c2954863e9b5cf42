//! The dynamic batcher: one bounded-by-admission queue feeding inference workers,
//! each an OS thread that owns one ONNX Runtime session.
//!
//! A worker takes what is queued, up to `max_batch`; when that is fewer, it waits at
//! most `max_delay` (counted from the oldest job's arrival) for more. Jobs whose
//! client went away or whose deadline passed are dropped before they cost inference.
//! Closing the queue lets the workers finish every job already in it, then exit.
//!
//! A lone request (a batch of one, nothing else waiting, no other worker running)
//! goes to the lone-request session when there is one: it has more intra-op threads,
//! so an idle service answers one client on every core. Under load the workers' own
//! one-thread sessions run everything, which is what throughput wants.

use std::collections::VecDeque;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use crate::metrics::{DropReason, Metrics};
use crate::model::{Engine, Engines, OUTPUT_WIDTH};

#[derive(Debug, Clone, Copy)]
pub struct BatchConfig {
    pub max_batch: usize,
    pub max_delay: Duration,
}

#[derive(Debug, Clone, thiserror::Error)]
pub enum InferenceError {
    #[error("{0}")]
    Failed(String),
    #[error("the request's deadline passed while it waited in the queue")]
    DeadlineExceeded,
}

/// One image's result, with how long it waited and how long its batch ran.
#[derive(Debug, Clone)]
pub struct BatchOutput {
    pub raw: [f32; OUTPUT_WIDTH],
    pub batch_size: usize,
    pub queued: Duration,
    pub inference: Duration,
}

pub struct Job {
    /// One image's preprocessed tensor (3 x S x S floats).
    pub input: Vec<f32>,
    pub enqueued: Instant,
    pub deadline: Instant,
    pub reply: oneshot::Sender<Result<BatchOutput, InferenceError>>,
}

#[derive(Debug, thiserror::Error)]
#[error("the batcher is shut down")]
pub struct Closed;

struct Queue {
    state: Mutex<QueueState>,
    changed: Condvar,
}

struct QueueState {
    jobs: VecDeque<Job>,
    closed: bool,
}

impl Queue {
    fn lock(&self) -> MutexGuard<'_, QueueState> {
        // A worker that panicked mid-batch left the queue itself consistent.
        self.state.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Blocks until a batch is due; `None` once closed and drained. Also returns
    /// how many jobs are left waiting, read under the same lock.
    fn next_batch(&self, config: BatchConfig) -> Option<(Vec<Job>, usize)> {
        let mut state = self.lock();
        loop {
            if let Some(oldest) = state.jobs.front() {
                let due = oldest.enqueued + config.max_delay;
                let now = Instant::now();
                if state.jobs.len() >= config.max_batch || now >= due || state.closed {
                    let n = state.jobs.len().min(config.max_batch);
                    let batch = state.jobs.drain(..n).collect();
                    return Some((batch, state.jobs.len()));
                }
                state = self.changed.wait_timeout(state, due - now).unwrap_or_else(|p| p.into_inner()).0;
            } else if state.closed {
                return None;
            } else {
                state = self.changed.wait(state).unwrap_or_else(|p| p.into_inner());
            }
        }
    }
}

pub struct Batcher {
    queue: Arc<Queue>,
    workers: Mutex<Vec<JoinHandle<()>>>,
    metrics: Arc<Metrics>,
}

impl Batcher {
    pub fn start(engines: Engines, config: BatchConfig, metrics: Arc<Metrics>) -> Batcher {
        assert!(config.max_batch >= 1, "max_batch must be at least 1");
        let queue = Arc::new(Queue {
            state: Mutex::new(QueueState { jobs: VecDeque::new(), closed: false }),
            changed: Condvar::new(),
        });
        let shared = Arc::new(Shared { lone: engines.lone.map(Mutex::new), running: AtomicUsize::new(0) });
        let workers = engines
            .workers
            .into_iter()
            .enumerate()
            .map(|(i, engine)| {
                let (queue, metrics, shared) = (queue.clone(), metrics.clone(), shared.clone());
                std::thread::Builder::new()
                    .name(format!("effloc-infer-{i}"))
                    .spawn(move || run_worker(engine, &queue, config, &metrics, &shared))
                    .expect("spawn inference thread")
            })
            .collect();
        Batcher { queue, workers: Mutex::new(workers), metrics }
    }

    pub fn submit(&self, job: Job) -> Result<(), Closed> {
        let mut state = self.queue.lock();
        if state.closed {
            return Err(Closed);
        }
        state.jobs.push_back(job);
        self.metrics.queue_depth().set(state.jobs.len() as i64);
        drop(state);
        // Every idle worker may be waiting for a batch to fill: wake them all.
        self.queue.changed.notify_all();
        Ok(())
    }

    /// Stops taking jobs, lets the workers finish every queued one, and joins them.
    /// Blocking: call it from a blocking context.
    pub fn shutdown(&self) {
        self.queue.lock().closed = true;
        self.queue.changed.notify_all();
        let workers = std::mem::take(&mut *self.workers.lock().unwrap_or_else(|p| p.into_inner()));
        for worker in workers {
            let _ = worker.join();
        }
    }
}

/// What the workers share besides the queue.
struct Shared {
    lone: Option<Mutex<Engine>>,
    /// Workers running a batch now.
    running: AtomicUsize,
}

fn run_worker(mut engine: Engine, queue: &Queue, config: BatchConfig, metrics: &Metrics, shared: &Shared) {
    let mut input = Vec::with_capacity(config.max_batch * engine.spec().image_len());
    while let Some((jobs, waiting)) = queue.next_batch(config) {
        metrics.queue_depth().set(waiting as i64);
        let now = Instant::now();
        let jobs: Vec<Job> = jobs
            .into_iter()
            .filter_map(|job| {
                if job.reply.is_closed() {
                    metrics.dropped(DropReason::Cancelled);
                    None
                } else if now >= job.deadline {
                    metrics.dropped(DropReason::Expired);
                    let _ = job.reply.send(Err(InferenceError::DeadlineExceeded));
                    None
                } else {
                    Some(job)
                }
            })
            .collect();
        if jobs.is_empty() {
            continue;
        }
        input.clear();
        for job in &jobs {
            input.extend_from_slice(&job.input);
        }
        let started = Instant::now();
        // A failing (or panicking) run answers its own batch with an error; the
        // worker, and the server, keep serving.
        let others_running = shared.running.fetch_add(1, Ordering::SeqCst) > 0;
        // Alone in every sense: one job, none waiting, no other batch running.
        let lone = (jobs.len() == 1 && waiting == 0 && !others_running)
            .then(|| shared.lone.as_ref().and_then(|m| m.try_lock().ok()))
            .flatten();
        if lone.is_some() {
            metrics.lone_batch();
        }
        let result = catch_unwind(AssertUnwindSafe(|| match lone {
            Some(mut lone_engine) => lone_engine.run(&input, jobs.len()),
            None => engine.run(&input, jobs.len()),
        }));
        shared.running.fetch_sub(1, Ordering::SeqCst);
        let inference = started.elapsed();
        metrics.observe_batch(jobs.len(), inference);
        let batch_size = jobs.len();
        match result {
            Ok(Ok(rows)) => {
                for (job, raw) in jobs.into_iter().zip(rows) {
                    let queued = started - job.enqueued;
                    metrics.observe_queue(queued);
                    let _ = job.reply.send(Ok(BatchOutput { raw, batch_size, queued, inference }));
                }
            }
            Ok(Err(error)) => {
                tracing::error!(%error, batch_size, "inference failed");
                metrics.inference_failed(false);
                for job in jobs {
                    let _ = job.reply.send(Err(InferenceError::Failed(error.to_string())));
                }
            }
            Err(_) => {
                tracing::error!(batch_size, "inference panicked");
                metrics.inference_failed(true);
                for job in jobs {
                    let _ = job.reply.send(Err(InferenceError::Failed("inference panicked".into())));
                }
            }
        }
    }
}
