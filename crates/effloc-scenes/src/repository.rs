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
//! serving path. Start-up's loads run side by side too, and the versions they optimise
//! settle onto their own sessions (`engine::runner::Settle`) once the service is ready,
//! while the cap allows (`residency::settles_after_start_up`): start-up's cores go to
//! the loads.
//!
//! At start-up any bad or duplicate file is an error (a deployment with a broken model
//! should not start). Later, a file that fails to load leaves the scene's previous
//! version serving, and says so in the log, in `/v1/models` and in
//! `effloc_model_reload_failed`.
//!
//! In parts, each job with its owner: this file is the facade (opens the repository,
//! routes a request's scene name, lists the scenes) over the slot table (`slot`: a
//! scene's state machine, pure, unit-tested); `load` is the loader (its own state:
//! bytes to a ready version, and the settles); `resident` the residency of a request
//! (acquire, load on request, evict, with the pure policy of `scenes::residency`);
//! `folder` the watch of the files and its `Catalog` (stamps, broken and pending files);
//! `swap` puts a new version of a resident scene in place (and reloads).

mod folder;
mod load;
mod resident;
mod slot;
mod swap;

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, RwLock, RwLockReadGuard, RwLockWriteGuard};
use std::time::{Duration, Instant, SystemTime};

use ort::environment::Environment;
use serde::Serialize;
use tokio::sync::{watch, Semaphore};

use crate::load_pacing::{Bucket, LoadPacing};
use crate::names::echoed;
use crate::residency::{self, Resident};
use effloc_confidence::geometric::{self, GeometricCalibration};
use effloc_confidence::{IndexError, SceneIndex};
use effloc_core::memory::resident_bytes;
use effloc_core::metrics::{GaugeGuard, Metrics, ModelLabels};
use effloc_core::onnx_metadata::{metadata_value, read_file_metadata};
use effloc_engine::model::{ModelError, ModelSpec, Threads};
use effloc_engine::optimized_cache::{optimize_uncached, Optimized, OptimizedCache, Provenance};
use effloc_engine::runner::{Runner, SessionPlan, Settle, WarmUp};
use effloc_engine::session_layout::session_layout;
use effloc_geometry::SceneMap;
use effloc_image::decode::ImageLimits;
use effloc_image::preprocess::Preprocessor;

use folder::{open_model, stamp_of, Catalog, Stamp};
use load::{elapsed_ms, model_labels, Loader, SettleWhen};
use resident::residents;
pub use resident::Acquired;
// The version name where the scene tests look it up; it is the model file's own.
pub use effloc_engine::model::version_of;
pub use load::LoadTimings;
pub use slot::SceneState;
use slot::{Slot, Step};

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
    /// ONNX Runtime's intra-op threads spin between ops (`--intra-op-spinning`).
    pub spinning: bool,
    /// The largest batch a version runs (its warm-up runs every size up to it).
    pub max_batch: usize,
    /// Warm-up inferences per batch size before a version serves.
    pub warmup_runs: usize,
    /// Requests each version admits at once.
    pub queue_capacity: usize,
    /// What an image may be to be decoded.
    pub limits: ImageLimits,
    /// JPEGs decoded at a DCT-scaled size where the network's input allows it.
    pub dct_scaling: bool,
    /// Turn frames upright by their EXIF orientation before preprocessing.
    pub apply_exif_orientation: bool,
    /// Larger model files are refused before they are read.
    pub max_model_bytes: u64,
    /// What resident scenes may hold together (`residency::expected_bytes` of each).
    pub max_resident_bytes: u64,
    /// Which scenes start-up loads.
    pub preload: Preload,
    /// Where optimised models are kept between loads (`None`: optimised at every load).
    pub optimized_cache: Option<OptimizedCache>,
    /// Loads that may run at once (`--max-concurrent-loads`): start-up's side by side,
    /// later ones (on request, reloads) in the places of `Repository::loads`.
    pub max_concurrent_loads: usize,
    /// How fast requests may make cold scenes load (`--max-cold-loads-per-minute`).
    pub cold_load_pacing: LoadPacing,
}

/// Which scenes start-up loads before the service is ready (`--preload`, parsed by the
/// command line's `PreloadArg`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preload {
    /// Every scene that fits under the resident cap, by name (new files too, while they
    /// fit); the rest on their first request.
    All,
    /// Only the default scene; every other on its first request (many scenes shared
    /// by pods behind a consistent-hashing balancer: each loads only its share).
    None,
}

/// Why the repository cannot open: the server does not start (a deployment with a broken
/// model should not), and the error names the file.
#[derive(Debug, thiserror::Error)]
pub enum RepositoryError {
    /// The `--models` folder cannot be listed.
    #[error("{}: cannot read the model folder: {message}", .path.display())]
    Folder {
        /// The folder.
        path: PathBuf,
        /// The system's words.
        message: String,
    },
    /// A file did not load (one line naming it).
    #[error("{}", .0)]
    Load(String),
    /// Two files name the same scene.
    #[error("scene `{scene}` is in two files: {} and {}; each scene needs one file", .first.display(), .second.display())]
    DuplicateScene {
        /// The scene both name.
        scene: String,
        /// The file read first.
        first: PathBuf,
        /// The other.
        second: PathBuf,
    },
    /// `--default-scene` names no scene there is.
    #[error("--default-scene `{scene}` is not among the scenes loaded ({})", list(.known))]
    UnknownDefault {
        /// The scene the flag names.
        scene: String,
        /// The scenes there are.
        known: Vec<String>,
    },
}

/// Why a request could not be given a model.
#[derive(Debug, Clone, thiserror::Error)]
pub enum RouteError {
    /// `scene` is the client's string as it may be echoed (`names::echoed`); the
    /// scenes there are are not listed (GET /v1/models does, behind the API's token).
    #[error("no scene `{scene}` is served here; GET /v1/models lists the scenes")]
    UnknownScene {
        /// The name asked for, as it may be echoed.
        scene: String,
    },
    /// No scene named, and several served without `--default-scene`.
    #[error(
        "no default scene (several are served and no --default-scene was given); \
             call /v1/scenes/{{scene}}/relocalize with a scene GET /v1/models lists"
    )]
    NoDefaultScene,
    /// Its load is under way (and outlasted the request's wait).
    #[error("scene `{scene}` is still loading or warming up; retry shortly")]
    Loading {
        /// The scene.
        scene: String,
    },
    /// The reason (a load error that names server files) is for the log and the admin
    /// listing, not for clients.
    #[error("scene `{scene}` has no working model (its file failed to load; the server's log says why)")]
    Failed {
        /// The scene.
        scene: String,
        /// Why its file did not load.
        reason: String,
    },
    /// The resident cap has no room for it (its scenes in use cannot be evicted).
    #[error("scene `{scene}` cannot be loaded now: {reason}")]
    NoRoom {
        /// The scene.
        scene: String,
        /// What the eviction policy said.
        reason: String,
    },
    /// Cold loads come faster than `--max-cold-loads-per-minute`: nothing was loaded
    /// or evicted for this request.
    #[error("scene `{scene}` is not resident and cold loads are at their bound (--max-cold-loads-per-minute); \
             retry in {:.1} s", .retry_after.as_secs_f64())]
    LoadsPaced {
        /// The scene.
        scene: String,
        /// Until the next cold load may start.
        retry_after: Duration,
    },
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
    /// What the file's metadata and signature say.
    pub spec: Arc<ModelSpec>,
    /// The first hex digits of the file's SHA-256.
    pub version: String,
    /// Resident memory the process grew by while this version loaded (approximate:
    /// measured around a load that runs alone); a version optimised by its load counts
    /// from the load's start until it settled onto its own sessions.
    pub memory_bytes: Arc<AtomicU64>,
    /// Where the load's time went.
    pub timings: LoadTimings,
    /// Its sessions, run by the batcher's workers.
    pub runner: Arc<Runner>,
    /// Bytes to its input tensor, with its limits and decoding choices.
    pub preprocessor: Preprocessor,
    /// The training frames' descriptors and poses, when the export has them: then
    /// every answer carries a confidence.
    pub index: Option<Arc<SceneIndex>>,
    /// The scene's map (`effloc map attach`), when the file carries one: then its
    /// poses can be refined against the scene's geometry.
    pub map: Option<Arc<SceneMap>>,
    /// The confidence of the poses refined against that map, when it was calibrated:
    /// refined poses then answer a confidence built on their geometry.
    pub geometric: Option<Arc<GeometricCalibration>>,
    /// Its queue's places (`--queue-capacity`): a request holds one until answered.
    pub admission: Arc<Semaphore>,
    /// How many places that is.
    pub queue_capacity: usize,
}

/// A scene as `GET /v1/models` and gRPC `ListModels` describe it.
#[derive(Debug, Clone)]
pub struct SceneStatus {
    /// Its name (a file that never loaded: the file's stem).
    pub scene: String,
    /// On disk, loading, ready or failed.
    pub state: SceneState,
    /// The scene of requests that name none.
    pub default: bool,
    /// The model file.
    pub path: PathBuf,
    /// The version serving now, if any.
    pub serving: Option<Arc<ModelSpec>>,
    /// That version's name.
    pub version: Option<String>,
    /// The resident memory its load added (approximate).
    pub memory_bytes: Option<u64>,
    /// Why the newest file could not be loaded (the previous version, if any, serves).
    pub error: Option<String>,
    /// The serving version's scene index, if it has one.
    pub index: Option<Arc<SceneIndex>>,
}

/// What a reload of one scene did.
#[derive(Debug, Clone, Serialize)]
pub struct ReloadOutcome {
    /// The scene reloaded.
    pub scene: String,
    /// The version serving now.
    pub version: String,
    /// The version that served before, if any.
    pub previous_version: Option<String>,
    /// False when the file's bytes were those already serving.
    pub changed: bool,
}

/// Why an admin reload did not put a new version in place.
#[derive(Debug, Clone, thiserror::Error)]
pub enum ReloadError {
    /// No such scene (or it cannot be routed to).
    #[error(transparent)]
    Route(#[from] RouteError),
    /// The file did not load: the old version keeps serving.
    #[error("{reason} (version {serving} keeps serving)")]
    Failed {
        /// Why.
        reason: String,
        /// The version that keeps serving.
        serving: String,
    },
    /// The file is gone, and with it the scene.
    #[error("scene `{scene}`'s file {} is gone; the scene was removed", .path.display())]
    Removed {
        /// The scene removed.
        scene: String,
        /// Its file, gone.
        path: PathBuf,
    },
}

/// One scene start-up loads: `model` when it was loaded already, to learn its scene.
struct StartUpLoad {
    scene: String,
    path: PathBuf,
    cost: u64,
    model: Option<SceneModel>,
}

/// The repository's state, under one lock: a swap changes a scene's slot and its
/// file's entry in the catalog at once.
#[derive(Default)]
struct Inner {
    /// The slot table: every scene's state machine (`slot`).
    scenes: BTreeMap<String, Slot>,
    /// The files beyond their scenes (`folder::Catalog`).
    catalog: Catalog,
    /// The cold loads requests may still start now (`load_pacing`).
    cold_loads: Option<Bucket>,
}

/// Every scene served, by name: the facade over the slot table, the loader, the
/// residency and the folder's catalog (see the module's comment).
pub struct Repository {
    /// Bytes to ready versions (`load`).
    loader: Arc<Loader>,
    source: Source,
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
            loader: Arc::new(Loader::new(env, &source, settings, metrics.clone())),
            source,
            default_scene,
            metrics,
            inner: RwLock::new(Inner::default()),
            syncing: tokio::sync::Mutex::new(()),
            tick: AtomicU64::new(0),
            started: AtomicBool::new(false),
        };
        repository.metrics.set_resident_cap(repository.loader.settings.max_resident_bytes);
        let files = repository.scan().map_err(|message| match &repository.source {
            Source::Directory(path) => RepositoryError::Folder { path: path.clone(), message },
            Source::File(_) => RepositoryError::Load(message),
        })?;
        // Every file's scene first, from its metadata: the scenes are known before any loads.
        let mut preloaded = Vec::new();
        for (path, stamp) in files {
            let (scene, loaded) = repository.loader.scene_of_file(&path).map_err(RepositoryError::Load)?;
            let mut inner = repository.write();
            if let Some(first) = inner.scenes.get(&scene) {
                return Err(RepositoryError::DuplicateScene { scene, first: first.path.clone(), second: path });
            }
            let cost = residency::expected_bytes(stamp.len);
            inner.catalog.record(path.clone(), stamp);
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
        if repository.loader.settings.preload == Preload::All {
            order.extend(repository.scene_names().into_iter().filter(|s| Some(s) != default.as_ref()));
        }
        let mut held = 0u64;
        let mut plan = Vec::new();
        for scene in order {
            let (path, cost) = {
                let inner = repository.read();
                let slot = &inner.scenes[&scene];
                (slot.path.clone(), slot.cost)
            };
            if held + cost > repository.loader.settings.max_resident_bytes {
                tracing::info!(%scene, cost_mib = cost >> 20, held_mib = held >> 20,
                               cap_mib = repository.loader.settings.max_resident_bytes >> 20,
                               "not loaded at start-up: over --max-resident-bytes; it loads on its first request");
                continue;
            }
            held += cost;
            let model =
                preloaded.iter().position(|m: &SceneModel| m.spec.scene == scene).map(|i| preloaded.swap_remove(i));
            plan.push(StartUpLoad { scene, path, cost, model });
        }
        let costs: Vec<u64> = plan.iter().map(|load| load.cost).collect();
        let deferred = residency::settles_after_start_up(&costs, repository.loader.settings.max_resident_bytes);
        for (load, model) in repository.load_at_start_up(plan, deferred)? {
            repository.metrics.add_scene(&load.scene, model.queue_capacity);
            repository.metrics.set_model(model_labels(&model));
            repository.write().scenes.insert(load.scene, Slot::serving(load.path, load.cost, Arc::new(model), false));
        }
        repository.update_resident_metrics();
        Ok(repository)
    }

    /// Resident scenes and the bytes they count, for the metrics.
    fn update_resident_metrics(&self) {
        let inner = self.read();
        let resident: Vec<&Slot> = inner.scenes.values().filter(|slot| slot.serving.is_some()).collect();
        self.metrics.set_resident(resident.len(), resident.iter().map(|slot| slot.cost).sum());
    }

    /// For a one-shot run (`effloc predict`): the versions start-up optimised keep
    /// answering on their optimising sessions (the same answers, bit for bit) and do
    /// not settle, so no session builds compete with the work and delay the exit.
    pub fn skip_settles_after_start_up(&self) {
        self.loader.skip_settles();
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
            let result = model.runner.warm_up(self.loader.warm_up_plan());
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
        self.loader.release_settles();
    }

    /// Loads `plan`'s scenes (those not loaded already) side by side, as many at once as
    /// `--max-concurrent-loads` (a first load's optimisation runs on one core); the first
    /// `deferred` settle after start-up. Each with its version, in `plan`'s order, or the
    /// first error in that order. Loaded side by side, no load's growth of the process is
    /// its own: each version counts a share, by cost, of what they grew it by together.
    fn load_at_start_up(
        &self,
        plan: Vec<StartUpLoad>,
        deferred: usize,
    ) -> Result<Vec<(StartUpLoad, SceneModel)>, RepositoryError> {
        let (rss_before, started) = (resident_bytes(), Instant::now());
        let to_load: Vec<usize> = (0..plan.len()).filter(|&i| plan[i].model.is_none()).collect();
        let next = std::sync::atomic::AtomicUsize::new(0);
        let failed = AtomicBool::new(false);
        let done: std::sync::Mutex<Vec<Option<Result<SceneModel, String>>>> =
            std::sync::Mutex::new((0..to_load.len()).map(|_| None).collect());
        let places = self.loader.settings.max_concurrent_loads.clamp(1, to_load.len().max(1));
        std::thread::scope(|scope| {
            for _ in 0..places {
                scope.spawn(|| loop {
                    // Claimed in order: when one fails, every load before it has run.
                    let k = next.fetch_add(1, Ordering::Relaxed);
                    if k >= to_load.len() || failed.load(Ordering::Relaxed) {
                        break;
                    }
                    let (i, started) = (to_load[k], Instant::now());
                    let when = if i < deferred { SettleWhen::AfterStartUp } else { SettleWhen::Loaded };
                    let loaded = self
                        .loader
                        .load_version(&plan[i].path, false, None, when)
                        .map(|model| model.expect("a load with no serving version always loads"));
                    match &loaded {
                        Ok(model) => self.loader.log_loaded(model, &plan[i].path, started, places == 1),
                        Err(_) => failed.store(true, Ordering::Relaxed),
                    }
                    done.lock().unwrap_or_else(|p| p.into_inner())[k] = Some(loaded);
                });
            }
        });
        let grown = resident_bytes().saturating_sub(rss_before);
        let mut loaded = done.into_inner().unwrap_or_else(|p| p.into_inner()).into_iter();
        let (mut versions, mut side_by_side) = (Vec::with_capacity(plan.len()), Vec::new());
        for mut load in plan {
            let model = match load.model.take() {
                Some(model) => {
                    self.loader.log_loaded(&model, &load.path, Instant::now(), true);
                    model
                }
                None => match loaded.next().flatten() {
                    Some(Ok(model)) => {
                        side_by_side.push(versions.len());
                        model
                    }
                    Some(Err(reason)) => return Err(RepositoryError::Load(reason)),
                    None => return Err(RepositoryError::Load(format!("{}: not loaded", load.path.display()))),
                },
            };
            versions.push((load, model));
        }
        let counted: u64 = side_by_side.iter().map(|&i| versions[i].0.cost).sum();
        if places > 1 && counted > 0 {
            for &i in &side_by_side {
                let (load, model) = &versions[i];
                let share = u128::from(grown) * u128::from(load.cost) / u128::from(counted);
                model.memory_bytes.store(share as u64, Ordering::Relaxed);
            }
            tracing::info!(
                scenes = side_by_side.len(),
                places,
                memory_mib = grown >> 20,
                elapsed_ms = elapsed_ms(started),
                "start-up's loads done, side by side (each version counts its share of the memory)"
            );
        }
        Ok(versions)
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

    /// The scene of requests that name none: `--default-scene`, else the only scene.
    pub fn default_scene(&self) -> Option<String> {
        self.current_default(&self.read())
    }

    /// The scene, when there is exactly one.
    pub fn only_scene(&self) -> Option<String> {
        let inner = self.read();
        match inner.scenes.len() {
            1 => inner.scenes.keys().next().cloned(),
            _ => None,
        }
    }

    /// Every scene's name, sorted.
    pub fn scene_names(&self) -> Vec<String> {
        self.read().scenes.keys().cloned().collect()
    }

    /// The admission places of the version serving `scene` now, if it is resident and
    /// warm (nothing is loaded, and the scene's recency is left as it was): what a
    /// front end may look at before it reads a request, to refuse one that would find
    /// the queue full. The places themselves are taken by `Relocalizer::admit`.
    pub fn queue_of(&self, scene: &str) -> Option<(Arc<Semaphore>, usize)> {
        let inner = self.read();
        let slot = inner.scenes.get(scene)?;
        let model = slot.serving.as_ref().filter(|_| slot.state() == SceneState::Ready)?;
        Some((model.admission.clone(), model.queue_capacity))
    }

    /// The scene a request for `scene` (or the default scene) names, loaded or not.
    pub fn scene_name(&self, scene: Option<&str>) -> Result<String, RouteError> {
        let inner = self.read();
        let name = match scene {
            Some(name) => name.to_string(),
            None => self.current_default(&inner).ok_or(RouteError::NoDefaultScene)?,
        };
        if !inner.scenes.contains_key(&name) {
            return Err(RouteError::UnknownScene { scene: echoed(&name) });
        }
        Ok(name)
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
                memory_bytes: slot.serving.as_ref().map(|m| m.memory_bytes.load(Ordering::Relaxed)),
                error: slot.error.clone(),
                index: slot.serving.as_ref().and_then(|m| m.index.clone()),
            })
            .collect();
        statuses.extend(inner.catalog.statuses());
        statuses
    }

    fn read(&self) -> RwLockReadGuard<'_, Inner> {
        // Every write leaves the maps consistent; a panic elsewhere cannot tear them.
        self.inner.read().unwrap_or_else(|p| p.into_inner())
    }

    fn write(&self) -> RwLockWriteGuard<'_, Inner> {
        self.inner.write().unwrap_or_else(|p| p.into_inner())
    }
}
