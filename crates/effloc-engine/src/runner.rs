//! A model version as the batcher runs it: its sessions (`engine::session_layout`) over
//! its optimised model, how they are built and warmed up, and the one swap a version
//! makes when it began on the session that optimised it (`Settle`): a first load is
//! ready after one session build instead of two, and ends with the memory of a cached
//! one.

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock, Weak};
use std::time::Instant;

use ort::environment::Environment;

use crate::model::{Engine, EngineError, ModelError, ModelSpec, OptimizedModel, Threads};
use crate::session_layout::SessionLayout;

/// One model version as the batcher runs it: its sessions now (`Sessions`), swapped
/// once when a version that began on the session that optimised it settles.
pub struct Runner {
    pub(super) id: u64,
    pub(super) spec: Arc<ModelSpec>,
    sessions: RwLock<Arc<Sessions>>,
    /// What the version's own sessions are built from, until they are (`Settle`): held
    /// here, not by the settle waiting its turn, so a version evicted first frees it.
    unsettled: Mutex<Option<SessionPlan>>,
    /// Taken while the lone session runs (it is for one batch at a time).
    pub(super) lone_busy: AtomicBool,
}

/// A version's sessions: the one every worker runs at once, the lone-request one (more
/// threads, for a batch of one while nothing else runs), and, when there are both,
/// the optimised model whose bytes both use as their weights.
pub(super) struct Sessions {
    pub(super) workers: Engine,
    pub(super) lone: Option<Engine>,
    /// Declared after the sessions, so dropped after them: they read its bytes. None
    /// when the workers' session is the only one and owns its weights.
    _model: Option<OptimizedModel>,
    /// Declared last, so dropped last: the freed weights go back to the system (glibc
    /// keeps freed heap memory otherwise, and an evicted scene would not lower the RSS).
    _trim: TrimOnDrop,
}

struct TrimOnDrop;

impl Drop for TrimOnDrop {
    fn drop(&mut self) {
        effloc_core::memory::return_freed_memory();
    }
}

fn panicked(path: &Path) -> ModelError {
    ModelError::Open { path: path.to_path_buf(), message: "building a session panicked".into() }
}

/// How a version's sessions are warmed up: batches of 1 and of `max_batch`, `runs`
/// times each, from `workers` threads at once.
#[derive(Debug, Clone, Copy)]
pub struct WarmUp {
    /// The largest batch warmed up.
    pub max_batch: usize,
    /// Times each batch size runs.
    pub runs: usize,
    /// Threads running them at once.
    pub workers: usize,
}

/// What a version's own sessions need: its optimised model and how to lay it out.
pub struct SessionPlan {
    /// The optimised graph every session is built from.
    pub model: OptimizedModel,
    /// Intra-op threads of the workers' session.
    pub worker_threads: usize,
    /// Whether they spin between ops.
    pub spinning: bool,
    /// Which sessions to build (lone-request session or not).
    pub layout: SessionLayout,
}

impl Sessions {
    /// `plan`'s sessions (`engine::session_layout`): the workers' with `worker_threads`
    /// intra-op threads of its own (1: the calling worker only, so the workers never
    /// contend for a pool), and, with a lone-request session, one on the environment's
    /// shared pool, both reading their weights from the model's bytes. Without it the
    /// workers' session owns its weights and the model is dropped. Blocking.
    fn build(env: &Environment, path: &Path, plan: SessionPlan) -> Result<Sessions, ModelError> {
        let SessionPlan { model, worker_threads, spinning, layout } = plan;
        let own = Threads::Own { intra_threads: worker_threads, spinning };
        let (workers, lone, model) = if layout == SessionLayout::WithLoneRequest {
            // Built side by side (two cores: about the time of one).
            // SAFETY: both sessions become fields of the Sessions that owns `model`,
            // declared before it, so they are dropped before its bytes.
            let (workers, lone) = std::thread::scope(|scope| {
                let lone = scope.spawn(|| unsafe { model.session(env, path, Threads::Shared) });
                let workers = unsafe { model.session(env, path, own) };
                (workers, lone.join().unwrap_or_else(|_| Err(panicked(path))))
            });
            (workers?, Some(lone?), Some(model))
        } else {
            (model.into_session(env, path, own)?, None, None)
        };
        Ok(Sessions { workers, lone, _model: model, _trim: TrimOnDrop })
    }

    /// Runs `warm`'s batches from its workers at once (and the lone session's batch of
    /// one), so the first real requests do not pay for ONNX Runtime's lazy
    /// initialisation or grow the shared arena. Blocking.
    fn warm_up(&self, warm: WarmUp) -> Result<(), EngineError> {
        std::thread::scope(|scope| {
            let runs: Vec<_> = (0..warm.workers.max(1))
                .map(|_| scope.spawn(|| self.workers.warm_up(&[1, warm.max_batch], warm.runs)))
                .collect();
            runs.into_iter()
                .try_for_each(|run| run.join().unwrap_or_else(|_| Err(EngineError::Run("warm-up panicked".into()))))
        })?;
        match &self.lone {
            Some(lone) => lone.warm_up(&[1], warm.runs),
            None => Ok(()),
        }
    }
}

/// A version serving on the session that optimised it, until `run` builds its own.
/// Blocking; meant for a thread of its own, after the version is ready.
pub struct Settle {
    runner: Weak<Runner>,
}

/// What settling a version cost.
#[derive(Debug, Clone, Copy)]
pub struct Settled {
    /// Building the own sessions.
    pub sessions_ms: u64,
    /// Warming them up.
    pub warm_up_ms: u64,
}

impl Settle {
    /// Builds the version's own sessions from its optimised model, warms them up and
    /// swaps them in for the optimising session, which goes when its last batch ends.
    /// `None` when the version went (evicted or replaced) before they were in.
    pub fn run(self, env: &Environment, path: &Path, warm: WarmUp) -> Result<Option<Settled>, String> {
        // The version is not held while its sessions are built: it may still be evicted.
        let plan = self.runner.upgrade().and_then(|r| r.unsettled.lock().unwrap_or_else(|p| p.into_inner()).take());
        let Some(plan) = plan else { return Ok(None) };
        let started = Instant::now();
        let sessions = Sessions::build(env, path, plan).map_err(|e| e.to_string())?;
        let sessions_ms = started.elapsed().as_millis() as u64;
        let warmed = Instant::now();
        sessions.warm_up(warm).map_err(|e| format!("{}: warm-up inference failed: {e}", path.display()))?;
        let settled = Settled { sessions_ms, warm_up_ms: warmed.elapsed().as_millis() as u64 };
        let Some(runner) = self.runner.upgrade() else { return Ok(None) };
        // Swapped under the lock, dropped after it: freeing a session (and trimming the
        // heap) must not hold up the workers reading the sessions meanwhile.
        let first =
            std::mem::replace(&mut *runner.sessions.write().unwrap_or_else(|p| p.into_inner()), Arc::new(sessions));
        drop(first);
        Ok(Some(settled))
    }
}

impl Runner {
    /// A version on its own sessions (`Sessions::build`), built from `plan`. Blocking.
    pub fn new(env: &Environment, path: &Path, plan: SessionPlan) -> Result<Runner, ModelError> {
        Ok(Runner::over(Sessions::build(env, path, plan)?))
    }

    /// A version that serves now on `first`, the session that optimised its model (as
    /// the workers' session, owning its weights), and `Settle`s onto the sessions of
    /// `plan` later: a first load is ready without building them.
    pub fn on_optimizing_session(first: Engine, plan: SessionPlan) -> (Arc<Runner>, Settle) {
        let mut runner = Runner::over(Sessions { workers: first, lone: None, _model: None, _trim: TrimOnDrop });
        runner.unsettled = Mutex::new(Some(plan));
        let runner = Arc::new(runner);
        let settle = Settle { runner: Arc::downgrade(&runner) };
        (runner, settle)
    }

    fn over(sessions: Sessions) -> Runner {
        static NEXT_ID: AtomicU64 = AtomicU64::new(0);
        Runner {
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            spec: Arc::new(sessions.workers.spec().clone()),
            sessions: RwLock::new(Arc::new(sessions)),
            unsettled: Mutex::new(None),
            lone_busy: AtomicBool::new(false),
        }
    }

    /// The sessions serving now (a batch keeps the ones it began on).
    pub(super) fn sessions(&self) -> Arc<Sessions> {
        self.sessions.read().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// The model its sessions run.
    pub fn spec(&self) -> &Arc<ModelSpec> {
        &self.spec
    }

    /// Whether an idle service's lone requests run on both cores' session.
    pub fn has_lone_session(&self) -> bool {
        self.sessions().lone.is_some()
    }

    /// Warms up the sessions serving now (`Sessions::warm_up`). Blocking.
    pub fn warm_up(&self, warm: WarmUp) -> Result<(), EngineError> {
        self.sessions().warm_up(warm)
    }
}
