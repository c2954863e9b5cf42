//! The scene repository: every model file served, by scene, and how a file's change
//! becomes a new version without a request noticing.
//!
//! A scene is named by its file's `effloc.scene` metadata. A version is one file's
//! bytes, named by their SHA-256: it is read once, every session of it is built from
//! those bytes, checked and warmed up off the serving path, and only then swapped in.
//! A request holds the `Arc` of the version that admitted it, so it finishes on that
//! version even if a newer one is swapped in or the scene is removed meanwhile; the
//! old session is freed when the last such request is answered.
//!
//! Every file in the folder is a known scene, named from its metadata alone (a few KiB
//! read, `onnx_metadata::read_file_metadata`); a scene is *resident* once its session
//! is built. Start-up loads the scenes that fit under `--max-resident-bytes` (or, with
//! `--preload none`, only the default scene); any other loads on its first request,
//! which waits for it, and the least recently used idle scene is evicted when the cap
//! needs room (`residency::make_room`). Loads of different scenes run at once, off the
//! serving path.
//!
//! At start-up any bad or duplicate file is an error (a deployment with a broken model
//! should not start). Later, a file that fails to load leaves the scene's previous
//! version serving, and says so in the log, in `/v1/models` and in
//! `effloc_model_reload_failed`.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, RwLock, RwLockReadGuard, RwLockWriteGuard};
use std::time::{Duration, Instant, SystemTime};

use ort::environment::Environment;
use serde::Serialize;
use sha2::{Digest, Sha256};
use tokio::sync::{watch, Semaphore};

use crate::confidence::{IndexError, SceneIndex};
use crate::engine::batcher::Runner;
use crate::engine::model::{ModelSpec, OptimizedModel};
use crate::engine::optimized_cache::{optimize_uncached, OptimizedCache, Provenance};
use crate::image::decode::ImageLimits;
use crate::image::preprocess::{PreprocessSpec, Preprocessor};
use crate::metrics::{Metrics, ModelLabels};
use crate::onnx_metadata::read_file_metadata;
use crate::scenes::residency::{self, Resident};

/// Hex digits of the SHA-256 kept as the version name: unique enough to tell files apart.
const VERSION_DIGITS: usize = 12;

/// Where the scenes come from.
#[derive(Debug, Clone)]
pub enum Source {
    /// One model file: one scene (`--model`).
    File(PathBuf),
    /// Every `*.onnx` in a folder (`--models`); hidden files are skipped, so a file
    /// written as `.name.onnx.tmp` and renamed into place is seen only when whole.
    Directory(PathBuf),
}

/// How every version is loaded and served.
#[derive(Debug, Clone)]
pub struct LoadSettings {
    /// Threads that run one version's batches at once (its warm-up runs as many).
    pub inference_workers: usize,
    /// Intra-op threads of the workers' session.
    pub intra_threads: usize,
    /// Intra-op threads of the lone-request session; <= `intra_threads`: none.
    pub lone_request_threads: usize,
    pub spinning: bool,
    pub max_batch: usize,
    pub warmup_runs: usize,
    /// Requests each version admits at once.
    pub queue_capacity: usize,
    pub limits: ImageLimits,
    pub dct_scaling: bool,
    /// Turn frames upright by their EXIF orientation before preprocessing.
    pub apply_exif_orientation: bool,
    /// Larger model files are refused before they are read.
    pub max_model_bytes: u64,
    /// What resident scenes may hold together (`residency::expected_bytes` of each).
    pub max_resident_bytes: u64,
    pub preload: Preload,
    /// Where optimised models are kept between loads (`None`: optimised at every load).
    pub optimized_cache: Option<OptimizedCache>,
}

/// Which scenes start-up loads before the service is ready.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Preload {
    /// Every scene that fits under the resident cap, by name (new files too, while they
    /// fit); the rest on their first request.
    All,
    /// Only the default scene; every other on its first request (many scenes shared
    /// by pods behind a consistent-hashing balancer: each loads only its share).
    None,
}

#[derive(Debug, thiserror::Error)]
pub enum RepositoryError {
    #[error("{}: cannot read the model folder: {message}", .path.display())]
    Folder { path: PathBuf, message: String },
    #[error("{}", .0)]
    Load(String),
    #[error("scene `{scene}` is in two files: {} and {}; each scene needs one file", .first.display(), .second.display())]
    DuplicateScene { scene: String, first: PathBuf, second: PathBuf },
    #[error("--default-scene `{scene}` is not among the scenes loaded ({})", list(.known))]
    UnknownDefault { scene: String, known: Vec<String> },
}

/// Why a request could not be given a model.
#[derive(Debug, Clone, thiserror::Error)]
pub enum RouteError {
    #[error("no scene `{scene}` is loaded; scenes: {}", list(.known))]
    UnknownScene { scene: String, known: Vec<String> },
    #[error("no default scene (several are loaded and no --default-scene was given); \
             call /v1/scenes/{{scene}}/relocalize with one of: {}", list(.known))]
    NoDefaultScene { known: Vec<String> },
    #[error("scene `{scene}` is still loading or warming up; retry shortly")]
    Loading { scene: String },
    /// The reason (a load error that names server files) is for the log and the admin
    /// listing, not for clients.
    #[error("scene `{scene}` has no working model (its file failed to load; the server's log says why)")]
    Failed { scene: String, reason: String },
    #[error("scene `{scene}` cannot be loaded now: {reason}")]
    NoRoom { scene: String, reason: String },
}

fn list(names: &[String]) -> String {
    if names.is_empty() {
        "none".to_string()
    } else {
        names.join(", ")
    }
}

/// One loaded version of one scene's model: what a request needs from admission to
/// its answer.
pub struct SceneModel {
    pub spec: Arc<ModelSpec>,
    /// The first hex digits of the file's SHA-256.
    pub version: String,
    /// Resident memory the process grew by while this version loaded (approximate:
    /// measured around a load that runs alone).
    pub memory_bytes: u64,
    /// Where the load's time went.
    pub timings: LoadTimings,
    pub runner: Arc<Runner>,
    pub preprocessor: Preprocessor,
    /// The training frames' descriptors and poses, when the export has them: then
    /// every answer carries a confidence.
    pub index: Option<Arc<SceneIndex>>,
    pub admission: Arc<Semaphore>,
    pub queue_capacity: usize,
}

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

fn elapsed_ms(since: Instant) -> u64 {
    since.elapsed().as_millis() as u64
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SceneState {
    /// Known from its file, not resident: loads on its first request.
    OnDisk,
    Loading,
    Ready,
    Failed,
}

/// A scene as `GET /v1/models` and gRPC `ListModels` describe it.
#[derive(Debug, Clone)]
pub struct SceneStatus {
    pub scene: String,
    pub state: SceneState,
    pub default: bool,
    pub path: PathBuf,
    /// The version serving now, if any.
    pub serving: Option<Arc<ModelSpec>>,
    pub version: Option<String>,
    pub memory_bytes: Option<u64>,
    /// Why the newest file could not be loaded (the previous version, if any, serves).
    pub error: Option<String>,
    /// The serving version's scene index, if it has one.
    pub index: Option<Arc<SceneIndex>>,
}

/// What a reload of one scene did.
#[derive(Debug, Clone, Serialize)]
pub struct ReloadOutcome {
    pub scene: String,
    pub version: String,
    pub previous_version: Option<String>,
    /// False when the file's bytes were those already serving.
    pub changed: bool,
}

#[derive(Debug, Clone, thiserror::Error)]
pub enum ReloadError {
    #[error(transparent)]
    Route(#[from] RouteError),
    #[error("{reason} (version {serving} keeps serving)")]
    Failed { reason: String, serving: String },
    #[error("scene `{scene}`'s file {} is gone; the scene was removed", .path.display())]
    Removed { scene: String, path: PathBuf },
}

struct Slot {
    path: PathBuf,
    /// What the scene counts against the resident cap (from its file's size).
    cost: u64,
    serving: Option<Arc<SceneModel>>,
    /// The serving version has been warmed up (start-up versions warm after binding).
    warm: bool,
    error: Option<String>,
    /// A load on request in flight: its requests wait until it says `true`.
    loading: Option<watch::Receiver<bool>>,
    /// The repository's tick when a request last resolved to it.
    last_used: AtomicU64,
}

impl Slot {
    fn on_disk(path: PathBuf, cost: u64) -> Slot {
        Slot { path, cost, serving: None, warm: false, error: None, loading: None, last_used: AtomicU64::new(0) }
    }

    fn serving(path: PathBuf, cost: u64, model: Arc<SceneModel>, warm: bool) -> Slot {
        Slot { serving: Some(model), warm, ..Slot::on_disk(path, cost) }
    }

    fn state(&self) -> SceneState {
        match (&self.serving, self.warm) {
            (Some(_), true) => SceneState::Ready,
            (Some(_), false) => SceneState::Loading,
            (None, _) if self.loading.is_some() => SceneState::Loading,
            (None, _) if self.error.is_some() => SceneState::Failed,
            (None, _) => SceneState::OnDisk,
        }
    }

    /// Counts against the cap: resident, or loading.
    fn holds_memory(&self) -> bool {
        self.serving.is_some() || self.loading.is_some()
    }
}

/// A request's model, and how long it waited for its scene to load (cold start).
pub struct Acquired {
    pub model: Arc<SceneModel>,
    pub cold_wait: Option<Duration>,
}

/// One step of acquiring a scene: its version now, or a load to wait for.
enum Step {
    Ready(Arc<SceneModel>),
    Wait(watch::Receiver<bool>),
    /// The cap is held by scenes in use (running requests, loads): look again shortly.
    Full,
}

/// How often a request waiting for room under the cap looks again (a scene in use
/// frees its room when its last request ends, which nothing announces).
const ROOM_POLL: Duration = Duration::from_millis(20);

/// What was last seen of a file, so a poll reads only files that changed.
#[derive(Clone, PartialEq)]
struct Stamp {
    modified: Option<SystemTime>,
    len: u64,
}

#[derive(Default)]
struct Inner {
    scenes: BTreeMap<String, Slot>,
    /// Files that never loaded, by path, with the reason.
    broken: BTreeMap<PathBuf, String>,
    /// New files loading now (their scene is known once loaded).
    pending: BTreeSet<PathBuf>,
    stamps: HashMap<PathBuf, Stamp>,
}

pub struct Repository {
    env: Environment,
    source: Source,
    settings: LoadSettings,
    default_scene: Option<String>,
    metrics: Arc<Metrics>,
    inner: RwLock<Inner>,
    /// One pass over the files at a time: polls, SIGHUP and admin reloads queue up.
    syncing: tokio::sync::Mutex<()>,
    /// Grows by one per resolved request: the recency the eviction policy reads.
    tick: AtomicU64,
    /// Start-up's loads and warm-ups are done.
    started: AtomicBool,
}

impl Repository {
    /// Loads every scene (sessions built, not yet warmed). Blocking. Any bad or
    /// duplicate file is an error naming it.
    pub fn open(
        env: Environment,
        source: Source,
        settings: LoadSettings,
        default_scene: Option<String>,
        metrics: Arc<Metrics>,
    ) -> Result<Repository, RepositoryError> {
        let repository = Repository {
            env,
            source,
            settings,
            default_scene,
            metrics,
            inner: RwLock::new(Inner::default()),
            syncing: tokio::sync::Mutex::new(()),
            tick: AtomicU64::new(0),
            started: AtomicBool::new(false),
        };
        repository.metrics.set_resident_cap(repository.settings.max_resident_bytes);
        let files = repository.scan().map_err(|message| match &repository.source {
            Source::Directory(path) => RepositoryError::Folder { path: path.clone(), message },
            Source::File(_) => RepositoryError::Load(message),
        })?;
        // Every file's scene first, from its metadata: the scenes are known before any loads.
        let mut preloaded = Vec::new();
        for (path, stamp) in files {
            let (scene, loaded) = repository.scene_of_file(&path).map_err(RepositoryError::Load)?;
            let mut inner = repository.write();
            if let Some(first) = inner.scenes.get(&scene) {
                return Err(RepositoryError::DuplicateScene { scene, first: first.path.clone(), second: path });
            }
            let cost = residency::expected_bytes(stamp.len);
            inner.stamps.insert(path.clone(), stamp);
            inner.scenes.insert(scene.clone(), Slot::on_disk(path, cost));
            if let Some(model) = loaded {
                preloaded.push(model);
            }
        }
        if let Some(scene) = &repository.default_scene {
            let known = repository.scene_names();
            if !known.contains(scene) {
                return Err(RepositoryError::UnknownDefault { scene: scene.clone(), known });
            }
        }
        // Then the loads: every scene that fits (by name, the default first), or the default only.
        let default = repository.default_scene();
        let mut order: Vec<String> = default.iter().cloned().collect();
        if repository.settings.preload == Preload::All {
            order.extend(repository.scene_names().into_iter().filter(|s| Some(s) != default.as_ref()));
        }
        let mut held = 0u64;
        for scene in order {
            let (path, cost) = {
                let inner = repository.read();
                let slot = &inner.scenes[&scene];
                (slot.path.clone(), slot.cost)
            };
            if held + cost > repository.settings.max_resident_bytes {
                tracing::info!(%scene, cost_mib = cost >> 20, held_mib = held >> 20,
                               cap_mib = repository.settings.max_resident_bytes >> 20,
                               "not loaded at start-up: over --max-resident-bytes; it loads on its first request");
                continue;
            }
            let started = Instant::now();
            let model = match preloaded.iter().position(|m: &SceneModel| m.spec.scene == scene) {
                Some(i) => preloaded.swap_remove(i),
                None => repository
                    .load_version(&path, false, None)
                    .map_err(RepositoryError::Load)?
                    .expect("a load with no serving version always loads"),
            };
            held += cost;
            repository.log_loaded(&model, &path, started);
            repository.metrics.add_scene(&scene, model.queue_capacity);
            repository.metrics.set_model(model_labels(&model));
            repository.write().scenes.insert(scene, Slot::serving(path, cost, Arc::new(model), false));
        }
        repository.update_resident_metrics();
        Ok(repository)
    }

    fn log_loaded(&self, model: &SceneModel, path: &Path, started: Instant) {
        tracing::info!(scene = %model.spec.scene, version = %model.version, path = %path.display(),
                       name = %model.spec.name, variant = %model.spec.variant, precision = %model.spec.precision,
                       input_size = model.spec.input_size, memory_mib = model.memory_bytes >> 20,
                       lone_request_session = model.runner.has_lone_session(),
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
    fn scene_of_file(&self, path: &Path) -> Result<(String, Option<SceneModel>), String> {
        let folder = match &self.source {
            Source::Directory(folder) => Some(folder.as_path()),
            Source::File(_) => None,
        };
        let named = admissible(folder, path, self.settings.max_model_bytes)
            .ok()
            .and_then(|()| read_file_metadata(path, crate::confidence::index::KEY_PREFIX).ok())
            .and_then(|entries| entries.into_iter().find(|(key, _)| key == "effloc.scene").map(|(_, v)| v));
        match named {
            Some(scene) => Ok((scene, None)),
            None => {
                let model = self.load_version(path, false, None)?.expect("a load with no serving version always loads");
                Ok((model.spec.scene.clone(), Some(model)))
            }
        }
    }

    /// Resident scenes and the bytes they count, for the metrics.
    fn update_resident_metrics(&self) {
        let inner = self.read();
        let resident: Vec<&Slot> = inner.scenes.values().filter(|slot| slot.serving.is_some()).collect();
        self.metrics.set_resident(resident.len(), resident.iter().map(|slot| slot.cost).sum());
    }

    /// Warms up every version loaded by `open`. Blocking; a scene whose warm-up
    /// inference fails is marked failed and the others go on.
    pub fn warm_up(&self) {
        let pending: Vec<(String, Arc<SceneModel>)> = self
            .read()
            .scenes
            .iter()
            .filter(|(_, slot)| !slot.warm)
            .filter_map(|(scene, slot)| slot.serving.clone().map(|m| (scene.clone(), m)))
            .collect();
        for (scene, model) in pending {
            let started = Instant::now();
            let s = &self.settings;
            let result = model.runner.warm_up(s.max_batch, s.warmup_runs, s.inference_workers);
            let mut inner = self.write();
            let Some(slot) = inner.scenes.get_mut(&scene) else { continue };
            match result {
                Ok(()) => {
                    slot.warm = true;
                    self.metrics.set_scene_ready(&scene, true);
                    tracing::info!(%scene, elapsed_ms = started.elapsed().as_millis() as u64, "scene warmed up: ready");
                }
                Err(error) => {
                    tracing::error!(%scene, %error, "warm-up inference failed: the scene stays unavailable");
                    slot.serving = None;
                    slot.error = Some(format!("warm-up inference failed: {error}"));
                }
            }
        }
        self.update_resident_metrics();
        self.started.store(true, Ordering::SeqCst);
    }

    /// Ready to take traffic: start-up's loads are warm, and the default scene (or,
    /// with none, some scene) can answer: resident, or on disk to load on request. A
    /// cold load in flight keeps the service ready: its requests wait for it.
    pub fn is_ready(&self) -> bool {
        if !self.started.load(Ordering::SeqCst) {
            return false;
        }
        let inner = self.read();
        match self.current_default(&inner) {
            Some(scene) => inner.scenes.get(&scene).is_some_and(|slot| slot.state() != SceneState::Failed),
            None => inner.scenes.values().any(|slot| slot.state() != SceneState::Failed),
        }
    }

    /// The explicit default, else the only scene there is.
    fn current_default(&self, inner: &Inner) -> Option<String> {
        self.default_scene.clone().or_else(|| match inner.scenes.keys().collect::<Vec<_>>().as_slice() {
            [only] => Some((*only).clone()),
            _ => None,
        })
    }

    pub fn default_scene(&self) -> Option<String> {
        self.current_default(&self.read())
    }

    pub fn scene_names(&self) -> Vec<String> {
        self.read().scenes.keys().cloned().collect()
    }

    /// The scene a request for `scene` (or the default scene) names, loaded or not.
    pub fn scene_name(&self, scene: Option<&str>) -> Result<String, RouteError> {
        let inner = self.read();
        let known = || inner.scenes.keys().cloned().collect::<Vec<_>>();
        let name = match scene {
            Some(name) => name.to_string(),
            None => self.current_default(&inner).ok_or_else(|| RouteError::NoDefaultScene { known: known() })?,
        };
        if !inner.scenes.contains_key(&name) {
            return Err(RouteError::UnknownScene { scene: name, known: known() });
        }
        Ok(name)
    }

    /// The version a request for `scene` (a name `scene_name` gave) runs on; a scene not
    /// resident is loaded first, and this waits for it (the caller bounds the wait).
    pub async fn acquire(self: &Arc<Self>, scene: &str) -> Result<Acquired, RouteError> {
        let started = Instant::now();
        let mut cold = false;
        loop {
            match self.resident_or_load(scene)? {
                Step::Ready(model) => {
                    if cold {
                        self.metrics.observe_cold_start(started.elapsed());
                    }
                    return Ok(Acquired { model, cold_wait: cold.then(|| started.elapsed()) });
                }
                Step::Wait(mut done) => {
                    cold = true;
                    // An error means the load's task ended without a word: look again.
                    let _ = done.wait_for(|done| *done).await;
                }
                Step::Full => {
                    cold = true;
                    tokio::time::sleep(ROOM_POLL).await;
                }
            }
        }
    }

    /// The warm version of the scene, or a load of it to wait for (started here if none
    /// is under way, after evicting what the cap needs), or why neither.
    fn resident_or_load(self: &Arc<Self>, scene: &str) -> Result<Step, RouteError> {
        let name = scene.to_string();
        let check = |slot: &Slot| -> Option<Result<Step, RouteError>> {
            match (slot.state(), &slot.serving, &slot.loading) {
                (SceneState::Ready, Some(model), _) => {
                    slot.last_used.store(self.tick.fetch_add(1, Ordering::Relaxed), Ordering::Relaxed);
                    Some(Ok(Step::Ready(model.clone())))
                }
                (SceneState::Loading, _, Some(done)) => Some(Ok(Step::Wait(done.clone()))),
                (SceneState::Loading, ..) => Some(Err(RouteError::Loading { scene: name.clone() })),
                (SceneState::Failed, ..) => Some(Err(RouteError::Failed {
                    scene: name.clone(),
                    reason: slot.error.clone().unwrap_or_default(),
                })),
                _ => None, // on disk: load it
            }
        };
        let gone = |inner: &Inner| RouteError::UnknownScene {
            scene: name.clone(),
            known: inner.scenes.keys().cloned().collect(),
        };
        {
            let inner = self.read();
            let Some(slot) = inner.scenes.get(&name) else { return Err(gone(&inner)) };
            if let Some(step) = check(slot) {
                return step;
            }
        }
        let mut inner = self.write();
        let Some(slot) = inner.scenes.get(&name) else { return Err(gone(&inner)) };
        if let Some(step) = check(slot) {
            return step;
        }
        let (path, cost) = (slot.path.clone(), slot.cost);
        let resident: Vec<Resident> = inner
            .scenes
            .iter()
            .filter(|(_, slot)| slot.holds_memory())
            .map(|(scene, slot)| Resident {
                scene: scene.clone(),
                bytes: slot.cost,
                last_used: slot.last_used.load(Ordering::Relaxed),
                in_use: slot.loading.is_some() || slot.serving.as_ref().is_some_and(|m| Arc::strong_count(m) > 1),
            })
            .collect();
        let victims = match residency::make_room(&resident, cost, self.settings.max_resident_bytes) {
            Ok(victims) => victims,
            Err(residency::NoRoom::InUse { .. }) => return Ok(Step::Full),
            Err(no_room) => return Err(RouteError::NoRoom { scene: name.clone(), reason: no_room.to_string() }),
        };
        for victim in victims {
            if let Some(slot) = inner.scenes.get_mut(&victim) {
                // Requests hold their version's Arc: none does (the policy checked).
                slot.serving = None;
                slot.warm = false;
                self.metrics.set_scene_ready(&victim, false);
                self.metrics.evicted();
                tracing::info!(scene = %victim, freed_mib = slot.cost >> 20, for_scene = %name, "scene evicted (least recently used)");
            }
        }
        let (tell, done) = watch::channel(false);
        let slot = inner.scenes.get_mut(&name).expect("looked up under this lock");
        slot.loading = Some(done.clone());
        drop(inner);
        self.update_resident_metrics();
        let repository = self.clone();
        tokio::spawn(async move { repository.load_on_request(name, path, tell).await });
        Ok(Step::Wait(done))
    }

    /// The load a request started: off the async threads; every waiting request is
    /// told when it ends, loaded or not.
    async fn load_on_request(self: Arc<Self>, scene: String, path: PathBuf, tell: watch::Sender<bool>) {
        let started = Instant::now();
        let loader = self.clone();
        let load_path = path.clone();
        let loaded = tokio::task::spawn_blocking(move || loader.load_version(&load_path, true, None))
            .await
            .unwrap_or_else(|e| Err(format!("{}: the loading task failed: {e}", path.display())))
            .map(|model| model.expect("a load with no serving version always loads"));
        let mut inner = self.write();
        if let Some(slot) = inner.scenes.get_mut(&scene) {
            slot.loading = None;
            match loaded {
                Ok(model) if model.spec.scene == scene => {
                    self.log_loaded(&model, &path, started);
                    self.metrics.add_scene(&scene, model.queue_capacity);
                    self.metrics.set_model(model_labels(&model));
                    self.metrics.set_scene_ready(&scene, true);
                    self.metrics.loaded_on_request(true);
                    slot.serving = Some(Arc::new(model));
                    slot.warm = true;
                    slot.error = None;
                }
                Ok(model) => {
                    let reason = format!(
                        "{}: the file now names scene `{}`; it is renamed at the next scan of the folder",
                        path.display(),
                        model.spec.scene
                    );
                    tracing::error!(%scene, %reason, "load on request failed");
                    self.metrics.loaded_on_request(false);
                    slot.error = Some(reason);
                }
                Err(reason) => {
                    tracing::error!(%scene, %reason, "load on request failed");
                    self.metrics.loaded_on_request(false);
                    slot.error = Some(reason);
                }
            }
        }
        drop(inner);
        self.update_resident_metrics();
        let _ = tell.send(true);
    }

    /// Every scene, then every file that never loaded and every new one loading
    /// (those two named by their file stem).
    pub fn list(&self) -> Vec<SceneStatus> {
        let inner = self.read();
        let default = self.current_default(&inner);
        let mut statuses: Vec<SceneStatus> = inner
            .scenes
            .iter()
            .map(|(scene, slot)| SceneStatus {
                scene: scene.clone(),
                state: slot.state(),
                default: default.as_deref() == Some(scene),
                path: slot.path.clone(),
                serving: slot.serving.as_ref().map(|m| m.spec.clone()),
                version: slot.serving.as_ref().map(|m| m.version.clone()),
                memory_bytes: slot.serving.as_ref().map(|m| m.memory_bytes),
                error: slot.error.clone(),
                index: slot.serving.as_ref().and_then(|m| m.index.clone()),
            })
            .collect();
        statuses.extend(inner.broken.iter().map(|(path, reason)| SceneStatus {
            scene: path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default(),
            state: SceneState::Failed,
            default: false,
            path: path.clone(),
            serving: None,
            version: None,
            memory_bytes: None,
            error: Some(reason.clone()),
            index: None,
        }));
        statuses.extend(inner.pending.iter().map(|path| SceneStatus {
            scene: path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default(),
            state: SceneState::Loading,
            default: false,
            path: path.clone(),
            serving: None,
            version: None,
            memory_bytes: None,
            error: None,
            index: None,
        }));
        statuses
    }

    /// One pass: loads changed and added files, removes scenes whose file is gone.
    pub async fn sync(self: &Arc<Self>) {
        let _one_at_a_time = self.syncing.lock().await;
        let files = match self.scan() {
            Ok(files) => files,
            Err(message) => {
                tracing::error!(%message, "cannot scan the models; nothing changes");
                return;
            }
        };
        let (changed, gone) = {
            let inner = self.read();
            let changed: Vec<(PathBuf, Stamp)> =
                files.iter().filter(|(path, stamp)| inner.stamps.get(path) != Some(stamp)).cloned().collect();
            let gone: Vec<PathBuf> =
                inner.stamps.keys().filter(|path| !files.iter().any(|(p, _)| p == *path)).cloned().collect();
            (changed, gone)
        };
        for path in gone {
            self.remove_file(&path);
        }
        for (path, stamp) in changed {
            let (resident, loading) = {
                let inner = self.read();
                let slot = inner.scenes.values().find(|slot| slot.path == path);
                (slot.is_some_and(|s| s.serving.is_some()), slot.is_some_and(|s| s.loading.is_some()))
            };
            if loading {
                continue; // its load on request reads the file; the next pass looks again
            }
            if resident || (self.settings.preload == Preload::All && self.fits(residency::expected_bytes(stamp.len))) {
                let _ = self.load_and_swap(path, stamp).await;
            } else {
                self.note_on_disk(path, stamp).await;
            }
        }
        self.update_resident_metrics();
    }

    /// Fits under the resident cap beside what is resident and loading now.
    fn fits(&self, bytes: u64) -> bool {
        let held: u64 = self.read().scenes.values().filter(|slot| slot.holds_memory()).map(|slot| slot.cost).sum();
        held + bytes <= self.settings.max_resident_bytes
    }

    /// A new or changed file whose scene is not resident: its scene is read from the
    /// metadata and listed on disk (loaded on its first request); a file that says no
    /// scene is listed failed, with the reason.
    async fn note_on_disk(self: &Arc<Self>, path: PathBuf, stamp: Stamp) {
        let reader = self.clone();
        let read_path = path.clone();
        let named = tokio::task::spawn_blocking(move || reader.scene_of_file(&read_path).map(|(scene, _)| scene))
            .await
            .unwrap_or_else(|e| Err(format!("{}: the reading task failed: {e}", path.display())));
        let cost = residency::expected_bytes(stamp.len);
        let mut inner = self.write();
        inner.stamps.insert(path.clone(), stamp);
        let previous = inner.scenes.iter().find(|(_, slot)| slot.path == path).map(|(scene, _)| scene.clone());
        let scene = match named {
            Ok(scene) => scene,
            Err(reason) => {
                tracing::error!(path = %path.display(), %reason, "model file refused");
                match previous.and_then(|scene| inner.scenes.get_mut(&scene)) {
                    Some(slot) => slot.error = Some(reason),
                    None => {
                        inner.broken.insert(path, reason);
                    }
                }
                return;
            }
        };
        if let Some(other) = inner.scenes.get(&scene).filter(|slot| slot.path != path) {
            let reason = format!(
                "{}: scene `{scene}` is already served from {}; each scene needs one file",
                path.display(),
                other.path.display()
            );
            tracing::error!(path = %path.display(), %reason, "model file refused");
            inner.broken.insert(path, reason);
            return;
        }
        inner.broken.remove(&path);
        if let Some(old) = previous.filter(|old| *old != scene) {
            inner.scenes.remove(&old);
            self.metrics.remove_scene(&old);
            tracing::info!(scene = %old, path = %path.display(), new_scene = %scene, "scene renamed by its file");
        }
        if !inner.scenes.contains_key(&scene) {
            tracing::info!(%scene, path = %path.display(), cost_mib = cost >> 20, "scene found: loads on its first request");
        }
        inner.scenes.insert(scene, Slot::on_disk(path, cost));
    }

    /// Reloads the file of one scene now, changed or not (`POST /v1/models/{scene}/reload`).
    pub async fn reload(self: &Arc<Self>, scene: &str) -> Result<ReloadOutcome, ReloadError> {
        let _one_at_a_time = self.syncing.lock().await;
        let path = {
            let inner = self.read();
            match inner.scenes.get(scene) {
                Some(slot) => slot.path.clone(),
                None => {
                    let known = inner.scenes.keys().cloned().collect();
                    return Err(RouteError::UnknownScene { scene: scene.to_string(), known }.into());
                }
            }
        };
        let Ok(stamp) = stamp_of(&path) else {
            if matches!(self.source, Source::Directory(_)) {
                self.remove_file(&path);
                return Err(ReloadError::Removed { scene: scene.to_string(), path });
            }
            let reason = format!("{}: the file is gone", path.display());
            return Err(self.failed_reload(scene, reason));
        };
        self.load_and_swap(path, stamp).await
    }

    fn failed_reload(&self, scene: &str, reason: String) -> ReloadError {
        let mut inner = self.write();
        let serving = inner.scenes.get_mut(scene).and_then(|slot| {
            slot.error = Some(reason.clone());
            slot.serving.as_ref().map(|m| m.version.clone())
        });
        self.metrics.reloaded(scene, false);
        tracing::error!(%scene, %reason, serving = serving.as_deref().unwrap_or("none"),
                        "model reload failed: the previous version keeps serving");
        ReloadError::Failed { reason: self.without_folder(&reason), serving: serving.unwrap_or_else(|| "none".into()) }
    }

    /// `text` with the model folder's path taken out (file names stay): a reason that
    /// goes to a client names no server paths. The log keeps the whole text.
    fn without_folder(&self, text: &str) -> String {
        let folder = match &self.source {
            Source::Directory(folder) => folder.as_path(),
            Source::File(file) => file.parent().unwrap_or(Path::new("")),
        };
        let mut prefixes = vec![folder.to_path_buf()];
        prefixes.extend(folder.canonicalize().ok());
        prefixes
            .iter()
            .filter(|p| !p.as_os_str().is_empty())
            .fold(text.to_string(), |text, prefix| text.replace(&format!("{}/", prefix.display()), ""))
    }

    /// A file that cannot serve: the scene it served (if any) keeps its version and
    /// records why; a new file is listed as broken.
    fn refuse(&self, path: PathBuf, serving_scene: Option<String>, reason: String) -> ReloadError {
        match serving_scene {
            Some(scene) => self.failed_reload(&scene, reason),
            None => {
                tracing::error!(path = %path.display(), %reason, "new model file refused");
                self.write().broken.insert(path, reason.clone());
                ReloadError::Failed { reason, serving: "none".into() }
            }
        }
    }

    /// Loads `path` off the async threads and, if it is good, swaps it in for its scene.
    async fn load_and_swap(self: &Arc<Self>, path: PathBuf, stamp: Stamp) -> Result<ReloadOutcome, ReloadError> {
        let serving_here = {
            let inner = self.read();
            inner
                .scenes
                .iter()
                .find(|(_, slot)| slot.path == path)
                .map(|(scene, slot)| (scene.clone(), slot.serving.clone()))
        };
        // The same bytes as the serving version (a touch, or a reload that asked for
        // nothing new) keep that version and its warm session.
        let serving_version = serving_here.as_ref().and_then(|(_, m)| m.as_ref().map(|m| m.version.clone()));
        if serving_here.is_none() {
            self.write().pending.insert(path.clone());
        }
        let started = Instant::now();
        let loader = self.clone();
        let load_path = path.clone();
        let unchanged = serving_version.clone();
        let loaded = tokio::task::spawn_blocking(move || loader.load_version(&load_path, true, unchanged.as_deref()))
            .await
            .unwrap_or_else(|e| Err(format!("{}: the loading task failed: {e}", path.display())));
        self.write().pending.remove(&path);
        if let (Ok(None), Some((scene, _)), Some(version)) = (&loaded, &serving_here, &serving_version) {
            let mut inner = self.write();
            inner.stamps.insert(path.clone(), stamp);
            if let Some(slot) = inner.scenes.get_mut(scene) {
                slot.error = None;
            }
            self.metrics.set_reload_failed(scene, false);
            return Ok(ReloadOutcome {
                scene: scene.clone(),
                version: version.clone(),
                previous_version: Some(version.clone()),
                changed: false,
            });
        }
        let loaded = loaded.and_then(|model| model.ok_or_else(|| format!("{}: unchanged", path.display())));
        let mut inner = self.write();
        inner.stamps.insert(path.clone(), stamp);
        let model = match loaded {
            Ok(model) => model,
            Err(reason) => {
                drop(inner);
                return Err(self.refuse(path, serving_here.map(|(scene, _)| scene), reason));
            }
        };
        let scene = model.spec.scene.clone();
        if let Some(other) = inner.scenes.get(&scene).filter(|slot| slot.path != path) {
            let reason = format!(
                "{}: scene `{scene}` is already served from {}; each scene needs one file",
                path.display(),
                other.path.display()
            );
            drop(inner);
            return Err(self.refuse(path, serving_here.map(|(scene, _)| scene), reason));
        }
        inner.broken.remove(&path);
        // The file now names another scene: the old name goes.
        if let Some((old_scene, _)) = serving_here.as_ref().filter(|(old, _)| *old != scene) {
            inner.scenes.remove(old_scene);
            self.metrics.remove_scene(old_scene);
            tracing::info!(scene = %old_scene, path = %path.display(), new_scene = %scene, "scene renamed by its file");
        }
        let model = Arc::new(model);
        let cost = residency::expected_bytes(inner.stamps.get(&path).map_or(0, |stamp| stamp.len));
        let slot = Slot::serving(path.clone(), cost, model.clone(), true);
        let previous = inner.scenes.insert(scene.clone(), slot);
        // A new version keeps its scene's place in the eviction order.
        let last_used = previous
            .as_ref()
            .map_or(self.tick.fetch_add(1, Ordering::Relaxed), |slot| slot.last_used.load(Ordering::Relaxed));
        inner.scenes[&scene].last_used.store(last_used, Ordering::Relaxed);
        let previous_version = previous.as_ref().and_then(|slot| slot.serving.as_ref().map(|m| m.version.clone()));
        if previous_version.is_none() {
            self.metrics.add_scene(&scene, model.queue_capacity);
        }
        self.metrics.set_model(model_labels(&model));
        self.metrics.set_scene_ready(&scene, true);
        self.metrics.reloaded(&scene, true);
        tracing::info!(%scene, version = %model.version, previous_version = previous_version.as_deref().unwrap_or("none"),
                       path = %path.display(), memory_mib = model.memory_bytes >> 20,
                       elapsed_ms = started.elapsed().as_millis() as u64,
                       "model loaded, warmed up and swapped in");
        Ok(ReloadOutcome { scene, version: model.version.clone(), previous_version, changed: true })
    }

    /// The file is gone: its scene goes (admitted requests finish on their version).
    fn remove_file(&self, path: &Path) {
        let mut inner = self.write();
        inner.stamps.remove(path);
        inner.broken.remove(path);
        if matches!(self.source, Source::File(_)) {
            return;
        }
        let scene = inner.scenes.iter().find(|(_, slot)| slot.path == path).map(|(scene, _)| scene.clone());
        if let Some(scene) = scene {
            inner.scenes.remove(&scene);
            self.metrics.remove_scene(&scene);
            tracing::info!(%scene, path = %path.display(), "model file removed: scene removed");
        }
    }

    /// The model files there are now, with their stamps.
    fn scan(&self) -> Result<Vec<(PathBuf, Stamp)>, String> {
        match &self.source {
            Source::File(path) => match stamp_of(path) {
                Ok(stamp) => Ok(vec![(path.clone(), stamp)]),
                // Start-up reports a missing file through the load; a poll keeps serving.
                Err(_) if self.read().stamps.is_empty() => Ok(vec![(path.clone(), Stamp { modified: None, len: 0 })]),
                Err(e) => Err(format!("{}: {e}", path.display())),
            },
            Source::Directory(folder) => {
                let entries = std::fs::read_dir(folder).map_err(|e| e.to_string())?;
                let mut files: Vec<(PathBuf, Stamp)> = entries
                    .filter_map(Result::ok)
                    .map(|entry| entry.path())
                    .filter(|path| {
                        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                        !name.starts_with('.') && name.ends_with(".onnx") && path.is_file()
                    })
                    .filter_map(|path| stamp_of(&path).ok().map(|stamp| (path, stamp)))
                    .collect();
                files.sort_by(|a, b| a.0.cmp(&b.0));
                Ok(files)
            }
        }
    }

    /// Reads the file once and builds every session from those bytes; `warm` runs the
    /// warm-up too; `None` when the bytes are `unchanged_from`'s. Blocking. The error
    /// is one line naming the file.
    fn load_version(
        &self,
        path: &Path,
        warm: bool,
        unchanged_from: Option<&str>,
    ) -> Result<Option<SceneModel>, String> {
        let rss_before = resident_bytes();
        let started = Instant::now();
        let open = |message: String| format!("{}: cannot open model: {message}", path.display());
        if !path.is_file() {
            return Err(open("no such file (the README's first command puts the default model in place)".into()));
        }
        let folder = match &self.source {
            Source::Directory(folder) => Some(folder.as_path()),
            Source::File(_) => None,
        };
        admissible(folder, path, self.settings.max_model_bytes).map_err(open)?;
        let file = std::fs::read(path).map_err(|e| open(e.to_string()))?;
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
        let s = &self.settings;
        let read_ms = elapsed_ms(started);
        let built = Instant::now();
        let (optimized, mut source) = self.optimized_model(path, &bytes)?;
        let optimize_ms = elapsed_ms(built);
        let lone_request = s.lone_request_threads > s.intra_threads;
        let new_runner = |optimized| Runner::new(&self.env, path, optimized, s.intra_threads, s.spinning, lone_request);
        let runner = match (new_runner(optimized), source, &s.optimized_cache) {
            (Ok(runner), _, _) => runner,
            (Err(e), Provenance::Cached, Some(cache)) => {
                tracing::warn!(path = %path.display(), error = %e, cache = %cache.dir().display(),
                               "the cached optimised model did not load: optimising again");
                cache.forget(&bytes);
                let (optimized, again) = self.optimized_model(path, &bytes)?;
                source = again;
                new_runner(optimized).map_err(|e| e.to_string())?
            }
            (Err(e), _, _) => return Err(e.to_string()),
        };
        drop(bytes);
        // What parsing and optimising the graph allocated and freed goes back now.
        crate::memory::return_freed_memory();
        let sessions_ms = elapsed_ms(built) - optimize_ms;
        let warmed = Instant::now();
        if warm {
            runner
                .warm_up(s.max_batch, s.warmup_runs, s.inference_workers)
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
        Ok(Some(SceneModel {
            index: index.map(Arc::new),
            preprocessor: Preprocessor::new(preprocessing(&spec), s.limits)
                .with_dct_scaling(s.dct_scaling)
                .with_exif_orientation(s.apply_exif_orientation),
            spec,
            version,
            memory_bytes: resident_bytes().saturating_sub(rss_before),
            timings,
            runner: Arc::new(runner),
            admission: Arc::new(Semaphore::new(s.queue_capacity)),
            queue_capacity: s.queue_capacity,
        }))
    }

    /// `onnx`'s optimised model, from the cache when there is one. Blocking.
    fn optimized_model(&self, path: &Path, onnx: &[u8]) -> Result<(OptimizedModel, Provenance), String> {
        match &self.settings.optimized_cache {
            Some(cache) => cache.optimized(&self.env, path, onnx),
            None => optimize_uncached(&self.env, path, onnx).map(|model| (model, Provenance::Optimized)),
        }
        .map_err(|e| e.to_string())
    }

    fn read(&self) -> RwLockReadGuard<'_, Inner> {
        // Every write leaves the maps consistent; a panic elsewhere cannot tear them.
        self.inner.read().unwrap_or_else(|p| p.into_inner())
    }

    fn write(&self) -> RwLockWriteGuard<'_, Inner> {
        self.inner.write().unwrap_or_else(|p| p.into_inner())
    }
}

/// What the image pipeline needs of a model's metadata.
pub fn preprocessing(spec: &ModelSpec) -> PreprocessSpec {
    PreprocessSpec { resize: spec.resize, crop: spec.crop, mean: spec.mean, std: spec.std }
}

/// The labels a version's `effloc_model_info` series carries.
fn model_labels<'a>(model: &'a SceneModel) -> ModelLabels<'a> {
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

/// Whether a model file may be read: within `max_bytes`, and, in a model folder, not a
/// link to somewhere outside it (a folder is what an operator grants; a symlink must not
/// widen that to the whole file system). Links within the folder (Kubernetes' `..data`
/// of a ConfigMap or Secret volume) are fine.
fn admissible(folder: Option<&Path>, path: &Path, max_bytes: u64) -> Result<(), String> {
    if let Some(folder) = folder {
        let (real_folder, real_file) = match (folder.canonicalize(), path.canonicalize()) {
            (Ok(folder), Ok(file)) => (folder, file),
            (Err(e), _) | (_, Err(e)) => return Err(e.to_string()),
        };
        if !real_file.starts_with(&real_folder) {
            return Err(format!(
                "it links to {}, outside the model folder {}; copy the file in instead",
                real_file.display(),
                real_folder.display()
            ));
        }
    }
    let len = std::fs::metadata(path).map_err(|e| e.to_string())?.len();
    if len > max_bytes {
        return Err(format!("{len} bytes, over --max-model-bytes ({max_bytes})"));
    }
    Ok(())
}

fn stamp_of(path: &Path) -> std::io::Result<Stamp> {
    let meta = std::fs::metadata(path)?;
    Ok(Stamp { modified: meta.modified().ok(), len: meta.len() })
}

/// The version name of a model file's bytes.
pub fn version_of(bytes: &[u8]) -> String {
    let digest = Sha256::digest(bytes);
    digest.iter().map(|b| format!("{b:02x}")).collect::<String>()[..VERSION_DIGITS].to_string()
}

/// This process's resident memory, from /proc (0 where there is none).
pub fn resident_bytes() -> u64 {
    let pages = std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1).and_then(|v| v.parse::<u64>().ok()))
        .unwrap_or(0);
    // SAFETY: sysconf has no preconditions.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
    pages * u64::try_from(page).unwrap_or(4096)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_model_folder_admits_its_own_files_and_links_within_it_only() {
        let root = std::env::temp_dir().join(format!("effloc-admissible-{}", std::process::id()));
        let (folder, outside) = (root.join("scenes"), root.join("elsewhere"));
        std::fs::create_dir_all(folder.join("..data")).unwrap();
        std::fs::create_dir_all(&outside).unwrap();
        std::fs::write(folder.join("lobby.onnx"), [0u8; 100]).unwrap();
        std::fs::write(folder.join("..data/garage.onnx"), [0u8; 100]).unwrap();
        std::fs::write(outside.join("secret.onnx"), [0u8; 100]).unwrap();
        std::os::unix::fs::symlink(folder.join("..data/garage.onnx"), folder.join("garage.onnx")).unwrap();
        std::os::unix::fs::symlink(outside.join("secret.onnx"), folder.join("escape.onnx")).unwrap();

        assert_eq!(admissible(Some(&folder), &folder.join("lobby.onnx"), 1000), Ok(()));
        assert_eq!(admissible(Some(&folder), &folder.join("garage.onnx"), 1000), Ok(()), "a link within the folder");
        let escape = admissible(Some(&folder), &folder.join("escape.onnx"), 1000).unwrap_err();
        assert!(escape.contains("outside the model folder"), "{escape}");
        // A lone --model file may be anywhere; the size cap holds for both.
        assert_eq!(admissible(None, &folder.join("escape.onnx"), 1000), Ok(()));
        let big = admissible(None, &folder.join("lobby.onnx"), 99).unwrap_err();
        assert_eq!(big, "100 bytes, over --max-model-bytes (99)");
        std::fs::remove_dir_all(&root).unwrap();
    }
}
