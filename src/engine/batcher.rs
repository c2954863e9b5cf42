//! The dynamic batcher: one queue per loaded model version (a lane), feeding the
//! inference workers that every scene shares, each an OS thread.
//!
//! A worker takes the next lane in turn that has a batch due (round robin, so a busy
//! scene cannot starve a quiet one), up to `max_batch` of that lane's jobs: a batch
//! holds frames of one model. When a lane has fewer, the batch is due once its oldest
//! job has waited `max_delay`. Jobs whose client went away or whose deadline passed
//! are dropped before they cost inference. Closing the queue lets the workers finish
//! every job already in it, then exit.
//!
//! Each model version has one session, which every worker runs at once
//! (`engine::shared_run`), on the intra-op pool every session shares: the threads are
//! per process, never per scene, so many scenes do not oversubscribe the cores, and a
//! lone request spreads over the pool's idle threads, answering one client on every
//! core.

use std::collections::VecDeque;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use crate::engine::model::{Engine, EngineError, ModelSpec, RawOutput};
use crate::metrics::{DropReason, Metrics};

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
    pub raw: RawOutput,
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

/// One model version as the batcher runs it: its session, which every worker may run
/// at once, and an id that gives the version's jobs one lane.
pub struct Runner {
    id: u64,
    spec: Arc<ModelSpec>,
    engine: Engine,
    /// Declared after `engine`, so dropped after it: the freed weights go back to
    /// the system (glibc keeps freed heap memory otherwise, and an evicted scene
    /// would not lower the RSS).
    _trim: TrimOnDrop,
}

struct TrimOnDrop;

impl Drop for TrimOnDrop {
    fn drop(&mut self) {
        crate::memory::return_freed_memory();
    }
}

impl Runner {
    pub fn new(engine: Engine) -> Runner {
        static NEXT_ID: AtomicU64 = AtomicU64::new(0);
        Runner {
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            spec: Arc::new(engine.spec().clone()),
            engine,
            _trim: TrimOnDrop,
        }
    }

    pub fn spec(&self) -> &Arc<ModelSpec> {
        &self.spec
    }

    /// Runs batches of 1 and of `max_batch` `runs` times each, from `workers` threads
    /// at once, so the first real requests do not pay for ONNX Runtime's lazy
    /// initialisation (or grow the shared arena). Blocking.
    pub fn warm_up(&self, max_batch: usize, runs: usize, workers: usize) -> Result<(), EngineError> {
        std::thread::scope(|scope| {
            let runs: Vec<_> =
                (0..workers.max(1)).map(|_| scope.spawn(|| self.engine.warm_up(&[1, max_batch], runs))).collect();
            runs.into_iter()
                .try_for_each(|run| run.join().unwrap_or_else(|_| Err(EngineError::Run("warm-up panicked".into()))))
        })
    }
}

#[derive(Debug, thiserror::Error)]
#[error("the batcher is shut down")]
pub struct Closed;

struct Queue {
    state: Mutex<QueueState>,
    changed: Condvar,
}

/// One model version's waiting jobs.
struct Lane {
    runner: Arc<Runner>,
    jobs: VecDeque<Job>,
}

struct QueueState {
    /// Lanes with jobs waiting; a lane goes when it empties.
    lanes: Vec<Lane>,
    /// The lane to look at first next time: round robin.
    next: usize,
    closed: bool,
}

/// A batch taken from the queue, with what was left waiting (read under the same lock).
struct Taken {
    runner: Arc<Runner>,
    jobs: Vec<Job>,
    /// Jobs left in this lane.
    left_in_lane: usize,
}

impl Queue {
    fn lock(&self) -> MutexGuard<'_, QueueState> {
        // A worker that panicked mid-batch left the queue itself consistent.
        self.state.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Blocks until a batch is due; `None` once closed and drained.
    fn next_batch(&self, config: BatchConfig) -> Option<Taken> {
        let mut state = self.lock();
        loop {
            if state.lanes.is_empty() {
                if state.closed {
                    return None;
                }
                state = self.changed.wait(state).unwrap_or_else(|p| p.into_inner());
                continue;
            }
            let now = Instant::now();
            let count = state.lanes.len();
            let mut earliest_due: Option<Instant> = None;
            let mut chosen = None;
            for step in 0..count {
                let i = (state.next + step) % count;
                let lane = &state.lanes[i];
                let due = lane.jobs.front().map_or(now, |oldest| oldest.enqueued + config.max_delay);
                if lane.jobs.len() >= config.max_batch || now >= due || state.closed {
                    chosen = Some(i);
                    break;
                }
                earliest_due = Some(earliest_due.map_or(due, |e| e.min(due)));
            }
            let Some(i) = chosen else {
                let wait = earliest_due.map_or(config.max_delay, |due| due.saturating_duration_since(now));
                state = self.changed.wait_timeout(state, wait).unwrap_or_else(|p| p.into_inner()).0;
                continue;
            };
            let lane = &mut state.lanes[i];
            let n = lane.jobs.len().min(config.max_batch);
            let jobs: Vec<Job> = lane.jobs.drain(..n).collect();
            let runner = lane.runner.clone();
            let left_in_lane = lane.jobs.len();
            if left_in_lane == 0 {
                state.lanes.remove(i);
                state.next = if state.lanes.is_empty() { 0 } else { i % state.lanes.len() };
            } else {
                state.next = (i + 1) % state.lanes.len();
            }
            return Some(Taken { runner, jobs, left_in_lane });
        }
    }
}

pub struct Batcher {
    queue: Arc<Queue>,
    worker_count: usize,
    workers: Mutex<Vec<JoinHandle<()>>>,
    metrics: Arc<Metrics>,
}

impl Batcher {
    /// Starts `worker_count` inference threads.
    pub fn start(worker_count: usize, config: BatchConfig, metrics: Arc<Metrics>) -> Batcher {
        assert!(config.max_batch >= 1, "max_batch must be at least 1");
        assert!(worker_count >= 1, "at least one inference worker");
        let queue = Arc::new(Queue {
            state: Mutex::new(QueueState { lanes: Vec::new(), next: 0, closed: false }),
            changed: Condvar::new(),
        });
        let workers = (0..worker_count)
            .map(|index| {
                let (queue, metrics) = (queue.clone(), metrics.clone());
                std::thread::Builder::new()
                    .name(format!("effloc-infer-{index}"))
                    .spawn(move || run_worker(&queue, config, &metrics))
                    .expect("spawn inference thread")
            })
            .collect();
        Batcher { queue, worker_count, workers: Mutex::new(workers), metrics }
    }

    pub fn worker_count(&self) -> usize {
        self.worker_count
    }

    /// Queues one job for `runner`'s model.
    pub fn submit(&self, runner: &Arc<Runner>, job: Job) -> Result<(), Closed> {
        let mut state = self.queue.lock();
        if state.closed {
            return Err(Closed);
        }
        let waiting = match state.lanes.iter_mut().find(|lane| lane.runner.id == runner.id) {
            Some(lane) => {
                lane.jobs.push_back(job);
                lane.jobs.len()
            }
            None => {
                state.lanes.push(Lane { runner: runner.clone(), jobs: VecDeque::from([job]) });
                1
            }
        };
        self.metrics.set_queue_depth(&runner.spec.scene, waiting);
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

fn run_worker(queue: &Queue, config: BatchConfig, metrics: &Metrics) {
    let mut input = Vec::new();
    while let Some(Taken { runner, jobs, left_in_lane }) = queue.next_batch(config) {
        let scene = runner.spec.scene.as_str();
        metrics.set_queue_depth(scene, left_in_lane);
        let now = Instant::now();
        let jobs: Vec<Job> = jobs
            .into_iter()
            .filter_map(|job| {
                if job.reply.is_closed() {
                    metrics.dropped(scene, DropReason::Cancelled);
                    None
                } else if now >= job.deadline {
                    metrics.dropped(scene, DropReason::Expired);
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
        // A lone batch spreads over the shared pool's idle threads by itself.
        let result = catch_unwind(AssertUnwindSafe(|| runner.engine.run(&input, jobs.len())));
        let inference = started.elapsed();
        metrics.observe_batch(scene, jobs.len(), inference);
        let batch_size = jobs.len();
        match result {
            Ok(Ok(rows)) => {
                for (job, raw) in jobs.into_iter().zip(rows) {
                    let queued = started - job.enqueued;
                    metrics.observe_queue(scene, queued);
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
