//! The dynamic batcher: one queue per loaded model version (a lane), feeding the
//! inference workers that every scene shares, each an OS thread.
//!
//! A worker takes the next lane in turn that has a batch due (round robin, so a busy
//! scene cannot starve a quiet one), up to `max_batch` of that lane's jobs: a batch
//! holds frames of one model. When a lane has fewer, the batch is due once its oldest
//! job has waited `max_delay` (that decision is `engine::batch_policy`, a pure
//! function). Jobs whose client went away or whose deadline passed are dropped before
//! they cost inference. Closing the queue lets the workers finish
//! every job already in it, then exit.
//!
//! Each model version has one worker session, which every worker runs at once
//! (`engine::shared_run`) on its own thread (no intra-op pool: the workers never
//! contend for one), so the threads are per worker, never per scene, and many scenes
//! do not oversubscribe the cores. A lone request (a batch of one, nothing else
//! waiting, no other worker running) goes to the version's lone-request session, on
//! the intra-op pool every scene shares: an idle service answers one client on every
//! core. Both sessions read their weights from one optimised model (`OptimizedModel`);
//! a version without a lone-request session (an INT8 one, or `--lone-request-threads
//! 0`: `engine::session_layout`) has one session that owns its weights.
//! A version optimised by its load serves on the session that optimised it until its
//! own are built (`engine::runner::Settle`).

use std::collections::VecDeque;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use crate::batch_policy::{self, Decision, LaneView};
use crate::model::RawOutput;
use crate::runner::Runner;
use effloc_core::metrics::{DropReason, Metrics};

/// The batching policy (`--max-batch`, `--max-delay-ms`).
#[derive(Debug, Clone, Copy)]
pub struct BatchConfig {
    /// The most images one inference runs.
    pub max_batch: usize,
    /// The longest the first queued image waits for others to join it.
    pub max_delay: Duration,
}

/// Why a job got no output.
#[derive(Debug, Clone, thiserror::Error)]
pub enum InferenceError {
    /// Its batch's inference failed (the cause, for the log).
    #[error("{0}")]
    Failed(String),
    /// It waited past its deadline: it was not run.
    #[error("the request's deadline passed while it waited in the queue")]
    DeadlineExceeded,
}

/// One image's result, with how long it waited and how long its batch ran.
#[derive(Debug, Clone)]
pub struct BatchOutput {
    /// The network's outputs for it.
    pub raw: RawOutput,
    /// Images in its batch.
    pub batch_size: usize,
    /// From its enqueueing to its batch's start.
    pub queued: Duration,
    /// Its batch's inference.
    pub inference: Duration,
}

/// One image queued for inference.
pub struct Job {
    /// One image's preprocessed tensor (3 x S x S floats).
    pub input: Vec<f32>,
    /// When it was queued.
    pub enqueued: Instant,
    /// Past this, it is dropped rather than run.
    pub deadline: Instant,
    /// Where its output goes (a dropped receiver: its client left, it is skipped).
    pub reply: oneshot::Sender<Result<BatchOutput, InferenceError>>,
}

/// The batcher takes no more jobs (shutting down).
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
    /// Jobs left in this lane, and in all lanes.
    left_in_lane: usize,
    left_in_all: usize,
}

impl Queue {
    fn lock(&self) -> MutexGuard<'_, QueueState> {
        // A worker that panicked mid-batch left the queue itself consistent.
        self.state.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Blocks until a batch is due; `None` once closed and drained. What to take, or
    /// how long to wait, is `batch_policy::decide`'s.
    fn next_batch(&self, config: BatchConfig) -> Option<Taken> {
        let mut state = self.lock();
        loop {
            let now = Instant::now();
            let views: Vec<LaneView> = state
                .lanes
                .iter()
                .map(|lane| LaneView {
                    waiting: lane.jobs.len(),
                    oldest: lane.jobs.front().map_or(now, |j| j.enqueued),
                })
                .collect();
            match batch_policy::decide(&views, state.next, state.closed, now, config.max_batch, config.max_delay) {
                Decision::Done => return None,
                Decision::WaitForWork => {
                    state = self.changed.wait(state).unwrap_or_else(|p| p.into_inner());
                }
                Decision::WaitUntil(due) => {
                    let wait = due.saturating_duration_since(now);
                    state = self.changed.wait_timeout(state, wait).unwrap_or_else(|p| p.into_inner()).0;
                }
                Decision::Take { lane: i, count } => {
                    let lane = &mut state.lanes[i];
                    let jobs: Vec<Job> = lane.jobs.drain(..count).collect();
                    let runner = lane.runner.clone();
                    let left_in_lane = lane.jobs.len();
                    if left_in_lane == 0 {
                        state.lanes.remove(i);
                    }
                    state.next = batch_policy::next_after(i, left_in_lane == 0, state.lanes.len());
                    let left_in_all = state.lanes.iter().map(|l| l.jobs.len()).sum();
                    return Some(Taken { runner, jobs, left_in_lane, left_in_all });
                }
            }
        }
    }
}

/// The dynamic batcher: a queue per scene version and the inference workers that
/// take a batch from one queue at a time, in turn.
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
        let running = Arc::new(AtomicUsize::new(0));
        let workers = (0..worker_count)
            .map(|index| {
                let (queue, metrics, running) = (queue.clone(), metrics.clone(), running.clone());
                std::thread::Builder::new()
                    .name(format!("effloc-infer-{index}"))
                    .spawn(move || run_worker(&queue, config, &metrics, &running))
                    .expect("spawn inference thread")
            })
            .collect();
        Batcher { queue, worker_count, workers: Mutex::new(workers), metrics }
    }

    /// The inference workers it runs.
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

/// `running` counts the workers running a batch now (the lone session is for when
/// none other is).
fn run_worker(queue: &Queue, config: BatchConfig, metrics: &Metrics, running: &AtomicUsize) {
    let mut input = Vec::new();
    while let Some(Taken { runner, jobs, left_in_lane, left_in_all }) = queue.next_batch(config) {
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
        let others_running = running.fetch_add(1, Ordering::SeqCst) > 0;
        // Alone in every sense: one job, none waiting, no other batch running.
        let sessions = runner.sessions();
        let lone = (jobs.len() == 1 && left_in_all == 0 && !others_running)
            .then_some(sessions.lone.as_ref())
            .flatten()
            .filter(|_| !runner.lone_busy.swap(true, Ordering::SeqCst));
        if lone.is_some() {
            metrics.lone_batch();
        }
        let result = catch_unwind(AssertUnwindSafe(|| lone.unwrap_or(&sessions.workers).run(&input, jobs.len())));
        if lone.is_some() {
            runner.lone_busy.store(false, Ordering::SeqCst);
        }
        running.fetch_sub(1, Ordering::SeqCst);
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
