//! The loader: bytes to a ready version. The file read once and checked, its
//! optimised model (from the cache or made now), the sessions built from it, warmed
//! up, and what it cost; and the settles of the versions it optimised onto their own
//! sessions, one at a time. It holds no scene: residency (a load on request), the
//! folder's watch and the swaps ask it for versions.

use super::*;

/// Where a version's load spent its time (the log's `scene loaded` line).
#[derive(Debug, Clone, Copy)]
pub struct LoadTimings {
    /// Where its optimised model came from.
    pub source: Provenance,
    /// Reading the file, checking it and splitting off the scene index.
    pub read_ms: u64,
    /// Optimising the graph, or reading it from the cache.
    pub optimize_ms: u64,
    /// Building the sessions from the optimised model.
    pub sessions_ms: u64,
    /// Warm-up inference (0 when it runs later, as at start-up).
    pub warm_up_ms: u64,
}

/// When a version optimised by its load settles onto its own sessions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum SettleWhen {
    /// As soon as it is loaded, beside whatever runs then.
    Loaded,
    /// Once start-up is done: start-up's loads keep the cores, and the service is ready
    /// sooner (`residency::settles_after_start_up` says which versions may wait).
    AfterStartUp,
}

pub(super) fn elapsed_ms(since: Instant) -> u64 {
    since.elapsed().as_millis() as u64
}

/// The labels a version's `effloc_model_info` series carries.
pub(super) fn model_labels<'a>(model: &'a SceneModel) -> ModelLabels<'a> {
    let spec = &model.spec;
    ModelLabels {
        scene: &spec.scene,
        name: &spec.name,
        variant: &spec.variant,
        trained: spec.trained,
        precision: &spec.precision,
        version: &model.version,
    }
}

/// A settle waiting for start-up to end.
pub(super) type SettleJob = Box<dyn FnOnce() + Send>;

/// Runs `job` on the blocking pool, or here where there is no runtime.
fn run_blocking(job: impl FnOnce() + Send + 'static) {
    match tokio::runtime::Handle::try_current() {
        Ok(runtime) => drop(runtime.spawn_blocking(job)),
        Err(_) => job(),
    }
}

/// What loads versions, with what it needs for that and nothing of the scenes.
pub(super) struct Loader {
    env: Environment,
    /// The models' folder, when the source is one (a file of its own is opened by path).
    folder: Option<PathBuf>,
    pub(super) settings: LoadSettings,
    metrics: Arc<Metrics>,
    /// Taken by the version settling now (`settle_later`): one at a time.
    settling: Arc<std::sync::Mutex<()>>,
    /// The settles of start-up's versions, until start-up is done (`None` after).
    settle_after_start_up: std::sync::Mutex<Option<Vec<SettleJob>>>,
    /// Places for loads after start-up (on request, reloads): each holds its file and
    /// ONNX Runtime's graph, ~2-3 x the file, beyond what the resident cap counts.
    loads: Semaphore,
}

impl Loader {
    pub(super) fn new(env: Environment, source: &Source, settings: LoadSettings, metrics: Arc<Metrics>) -> Loader {
        let folder = match source {
            Source::Directory(folder) => Some(folder.clone()),
            Source::File(_) => None,
        };
        let loads = Semaphore::new(settings.max_concurrent_loads.max(1));
        Loader {
            env,
            folder,
            settings,
            metrics,
            settling: Arc::default(),
            settle_after_start_up: std::sync::Mutex::new(Some(Vec::new())),
            loads,
        }
    }

    /// Runs `load` on the blocking pool once a load place is free (`--max-concurrent-loads`):
    /// loads beyond the cores only share them, and each holds memory the cap does not count.
    pub(super) async fn blocking_load<T: Send + 'static>(
        &self,
        load: impl FnOnce() -> T + Send + 'static,
    ) -> Result<T, tokio::task::JoinError> {
        let _place = self.loads.acquire().await.expect("the load semaphore is never closed");
        let _running = GaugeGuard::new(self.metrics.loads_running());
        tokio::task::spawn_blocking(load).await
    }

    /// Start-up's versions will not settle (`Repository::skip_settles_after_start_up`).
    pub(super) fn skip_settles(&self) {
        let skipped = self.settle_after_start_up.lock().unwrap_or_else(|p| p.into_inner()).take();
        tracing::debug!(versions = skipped.map_or(0, |jobs| jobs.len()), "settles after start-up skipped");
    }

    /// `alone`: the load ran by itself, so what the process grew by is its memory
    /// (loads side by side say theirs together, `Repository::load_at_start_up`).
    pub(super) fn log_loaded(&self, model: &SceneModel, path: &Path, started: Instant, alone: bool) {
        let memory_mib = alone.then(|| model.memory_bytes.load(Ordering::Relaxed) >> 20);
        tracing::info!(scene = %model.spec.scene, version = %model.version, path = %path.display(),
                       name = %model.spec.name, variant = %model.spec.variant, precision = %model.spec.precision,
                       input_size = model.spec.input_size, memory_mib,
                       lone_request_session = model.runner.has_lone_session(),
                       settles = model.timings.source == Provenance::Optimized,
                       optimized_model = model.timings.source.label(), read_ms = model.timings.read_ms,
                       optimize_ms = model.timings.optimize_ms, sessions_ms = model.timings.sessions_ms,
                       warm_up_ms = model.timings.warm_up_ms, elapsed_ms = elapsed_ms(started), "scene loaded");
        if !model.spec.trained {
            tracing::warn!(scene = %model.spec.scene,
                "the model is NOT trained (seeded random weights): its poses are meaningless; \
                 export a trained checkpoint with `python -m effloc.export --checkpoint ...`");
        }
    }

    /// The scene a file serves, from its metadata alone. A file whose metadata does not
    /// say is loaded whole instead: then the error is the load's own (which says what is
    /// wrong with the file), or the model comes back with its scene. Blocking.
    pub(super) fn scene_of_file(&self, path: &Path) -> Result<(String, Option<SceneModel>), String> {
        let named = open_model(self.folder.as_deref(), path, self.settings.max_model_bytes)
            .ok()
            .and_then(|opened| {
                read_file_metadata(opened.file, opened.len, &[effloc_confidence::index::KEY_PREFIX, "effloc.map"]).ok()
            })
            .and_then(|entries| entries.into_iter().find(|(key, _)| key == "effloc.scene").map(|(_, v)| v));
        match named {
            Some(scene) => Ok((scene, None)),
            None => {
                let model = self
                    .load_version(path, false, None, SettleWhen::Loaded)?
                    .expect("a load with no serving version always loads");
                Ok((model.spec.scene.clone(), Some(model)))
            }
        }
    }

    /// Reads the file once and builds every session from those bytes; `warm` runs the
    /// warm-up too; `None` when the bytes are `unchanged_from`'s. A version optimised now
    /// settles onto its own sessions as `settle` says. Blocking. The error is one line
    /// naming the file.
    pub(super) fn load_version(
        &self,
        path: &Path,
        warm: bool,
        unchanged_from: Option<&str>,
        settle: SettleWhen,
    ) -> Result<Option<SceneModel>, String> {
        let rss_before = resident_bytes();
        let started = Instant::now();
        let open = |message: String| format!("{}: cannot open model: {message}", path.display());
        if !path.is_file() {
            return Err(open("no such file (the README's first command puts the default model in place)".into()));
        }
        let file = open_model(self.folder.as_deref(), path, self.settings.max_model_bytes)
            .and_then(|m| m.read_all())
            .map_err(open)?;
        let version = version_of(&file);
        if unchanged_from == Some(version.as_str()) {
            return Ok(None);
        }
        // The index is read here once; the session gets the model without it.
        let (bytes, index) = SceneIndex::split_from_model(&file).map_err(|e| match e {
            // Not a protobuf at all: the file is no model, whatever its index.
            IndexError::Model(e) => open(e.to_string()),
            e => format!("{}: {e}", path.display()),
        })?;
        drop(file);
        // So is the map (a corrupt one refuses the whole version: better the old
        // version than a new one that silently lost its refinement).
        let (bytes, map, beside_map) =
            SceneMap::split_from_model(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
        // The refined poses' confidence, calibrated with this map (`effloc map calibrate`).
        let geometric = match beside_map.iter().find(|(key, _)| key == geometric::METADATA_KEY) {
            Some((_, text)) if map.is_some() => {
                Some(GeometricCalibration::from_json(text).map_err(|e| format!("{}: {e}", path.display()))?)
            }
            _ => None,
        };
        let s = &self.settings;
        let read_ms = elapsed_ms(started);
        let built = Instant::now();
        let threads = Threads::Own { intra_threads: s.intra_threads, spinning: s.spinning };
        let optimized = self.optimized_model(path, &bytes, threads)?;
        let optimize_ms = elapsed_ms(built);
        // Files exported before the key existed are fp32 (as `ModelSpec` reads them).
        let precision = metadata_value(&bytes, "effloc.precision").ok().flatten().unwrap_or_default();
        let layout = session_layout(&precision, s.lone_request_threads, s.intra_threads);
        // Optimised now: it serves on the session that optimised it, and settles onto
        // its own sessions after (`Runner::on_optimizing_session`); from the cache, on them.
        let runner_of = |optimized: Optimized| -> Result<(Arc<Runner>, Option<Settle>), ModelError> {
            let plan =
                SessionPlan { model: optimized.model, worker_threads: s.intra_threads, spinning: s.spinning, layout };
            match optimized.optimizing_session {
                Some(first) => {
                    let (runner, settle) = Runner::on_optimizing_session(first, plan);
                    Ok((runner, Some(settle)))
                }
                None => Runner::new(&self.env, path, plan).map(|r| (Arc::new(r), None)),
            }
        };
        let mut source = optimized.source;
        let (runner, settle_job) = match (runner_of(optimized), source, &s.optimized_cache) {
            (Ok(built), _, _) => built,
            (Err(e), Provenance::Cached, Some(cache)) => {
                tracing::warn!(path = %path.display(), error = %e, cache = %cache.dir().display(),
                               "the cached optimised model did not load: optimising again");
                cache.forget(&bytes);
                let again = self.optimized_model(path, &bytes, threads)?;
                source = again.source;
                runner_of(again).map_err(|e| e.to_string())?
            }
            (Err(e), _, _) => return Err(e.to_string()),
        };
        drop(bytes);
        // What parsing and optimising the graph allocated and freed goes back now.
        effloc_core::memory::return_freed_memory();
        let sessions_ms = elapsed_ms(built) - optimize_ms;
        let warmed = Instant::now();
        if warm {
            runner
                .warm_up(self.warm_up_plan())
                .map_err(|e| format!("{}: warm-up inference failed: {e}", path.display()))?;
        }
        let timings = LoadTimings { source, read_ms, optimize_ms, sessions_ms, warm_up_ms: elapsed_ms(warmed) };
        self.metrics.optimized_model(source.label());
        let spec = runner.spec().clone();
        if let Some(index) = &index {
            match &spec.descriptor {
                Some((_, width)) if *width == index.dim() => {}
                Some((name, width)) => {
                    return Err(format!(
                        "{}: the scene index holds {}-wide descriptors but output `{name}` is {width} wide",
                        path.display(),
                        index.dim()
                    ))
                }
                None => {
                    return Err(format!(
                        "{}: the model has a scene index but no `descriptor` output (re-run python -m effloc.index)",
                        path.display()
                    ))
                }
            }
        }
        if let Some(map) = &map {
            if map.scene != spec.scene {
                return Err(format!(
                    "{}: its map is of scene `{}`, the model of `{}` (rebuild it with --scene {})",
                    path.display(),
                    map.scene,
                    spec.scene,
                    spec.scene
                ));
            }
        }
        let model = SceneModel {
            index: index.map(Arc::new),
            map: map.map(Arc::new),
            geometric: geometric.map(Arc::new),
            preprocessor: Preprocessor::new(spec.preprocess_spec(), s.limits)
                .with_dct_scaling(s.dct_scaling)
                .with_exif_orientation(s.apply_exif_orientation),
            spec,
            version,
            memory_bytes: Arc::new(AtomicU64::new(resident_bytes().saturating_sub(rss_before))),
            timings,
            runner,
            admission: Arc::new(Semaphore::new(s.queue_capacity)),
            queue_capacity: s.queue_capacity,
        };
        if let Some(job) = settle_job {
            self.settle_later(job, &model, path, settle);
        }
        Ok(Some(model))
    }

    pub(super) fn warm_up_plan(&self) -> WarmUp {
        let s = &self.settings;
        WarmUp { max_batch: s.max_batch, runs: s.warmup_runs, workers: s.inference_workers }
    }

    /// Settles a version that serves on its optimising session onto its own sessions,
    /// on the blocking pool (inline outside a runtime), one version at a time: the
    /// memory a settle holds beyond the cap (the own sessions while they are built
    /// beside the serving one) is one version's, however many loads finish at once.
    /// `AfterStartUp`: queued until `release_settles`, unless start-up is already done.
    /// The version's memory then changes by what the process's RSS changed by around
    /// the settle.
    fn settle_later(&self, settle: Settle, model: &SceneModel, path: &Path, when: SettleWhen) {
        let (env, path, warm) = (self.env.clone(), path.to_path_buf(), self.warm_up_plan());
        let one_at_a_time = self.settling.clone();
        let (scene, version, memory) = (model.spec.scene.clone(), model.version.clone(), model.memory_bytes.clone());
        let settling = GaugeGuard::new(self.metrics.versions_settling());
        let job = move || {
            let _turn = one_at_a_time.lock().unwrap_or_else(|p| p.into_inner());
            let rss_before = resident_bytes();
            match settle.run(&env, &path, warm) {
                Ok(Some(settled)) => {
                    effloc_core::memory::return_freed_memory();
                    let change = resident_bytes() as i64 - rss_before as i64;
                    let settled_bytes = (memory.load(Ordering::Relaxed) as i64 + change).max(0) as u64;
                    memory.store(settled_bytes, Ordering::Relaxed);
                    tracing::info!(%scene, %version, sessions_ms = settled.sessions_ms, warm_up_ms = settled.warm_up_ms,
                                   memory_mib = settled_bytes >> 20,
                                   "scene settled: serving on its own sessions, the optimising one dropped");
                }
                Ok(None) => tracing::debug!(%scene, %version, "version gone before it settled"),
                Err(error) => tracing::warn!(%scene, %version, %error,
                                             "settling failed: the version keeps serving on its optimising session"),
            }
            drop(settling);
        };
        if when == SettleWhen::AfterStartUp {
            let mut queued = self.settle_after_start_up.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(queued) = queued.as_mut() {
                queued.push(Box::new(job));
                return;
            }
        }
        run_blocking(job);
    }

    /// Ends start-up's wait: the versions it loaded settle now, one at a time, in the
    /// order their loads finished.
    pub(super) fn release_settles(&self) {
        let queued = self.settle_after_start_up.lock().unwrap_or_else(|p| p.into_inner()).take().unwrap_or_default();
        if !queued.is_empty() {
            tracing::info!(versions = queued.len(), "start-up done: its versions settle onto their own sessions now");
            run_blocking(move || queued.into_iter().for_each(|job| job()));
        }
    }

    /// `onnx`'s optimised model, from the cache when there is one. Blocking.
    pub(super) fn optimized_model(&self, path: &Path, onnx: &[u8], threads: Threads) -> Result<Optimized, String> {
        match &self.settings.optimized_cache {
            Some(cache) => cache.optimized(&self.env, path, onnx, threads),
            None => optimize_uncached(&self.env, path, onnx, threads),
        }
        .map_err(|e| e.to_string())
    }
}
