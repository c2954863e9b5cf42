//! The scene repository: every model file served, by scene, and how a file's change
//! becomes a new version without a request noticing.
//!
//! A scene is named by its file's `effloc.scene` metadata. A version is one file's
//! bytes, named by their SHA-256: it is read once, every session of it is built from
//! those bytes, checked and warmed up off the serving path, and only then swapped in.
//! A request holds the `Arc` of the version that admitted it, so it finishes on that
//! version even if a newer one is swapped in or the scene is removed meanwhile; the
//! old sessions are freed when the last such request is answered.
//!
//! At start-up any bad or duplicate file is an error (a deployment with a broken model
//! should not start). Later, a file that fails to load leaves the scene's previous
//! version serving, and says so in the log, in `/v1/models` and in
//! `effloc_model_reload_failed`.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock, RwLockReadGuard, RwLockWriteGuard};
use std::time::{Instant, SystemTime};

use ort::environment::Environment;
use serde::Serialize;
use sha2::{Digest, Sha256};
use tokio::sync::Semaphore;

use crate::confidence::{IndexError, SceneIndex};
use crate::engine::batcher::Sessions;
use crate::engine::model::{Engine, EngineOptions, ModelSpec};
use crate::image::decode::ImageLimits;
use crate::image::preprocess::Preprocessor;
use crate::metrics::Metrics;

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
    pub inference_workers: usize,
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
    pub sessions: Arc<Sessions>,
    pub preprocessor: Preprocessor,
    /// The training frames' descriptors and poses, when the export has them: then
    /// every answer carries a confidence.
    pub index: Option<Arc<SceneIndex>>,
    pub admission: Arc<Semaphore>,
    pub queue_capacity: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SceneState {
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
    serving: Option<Arc<SceneModel>>,
    /// The serving version has been warmed up (start-up versions warm after binding).
    warm: bool,
    error: Option<String>,
}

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
        };
        let files = repository.scan().map_err(|message| match &repository.source {
            Source::Directory(path) => RepositoryError::Folder { path: path.clone(), message },
            Source::File(_) => RepositoryError::Load(message),
        })?;
        for (path, stamp) in files {
            let started = Instant::now();
            let model = repository
                .load_version(&path, false, None)
                .map_err(RepositoryError::Load)?
                .expect("a load with no serving version always loads");
            let mut inner = repository.write();
            if let Some(first) = inner.scenes.get(&model.spec.scene) {
                return Err(RepositoryError::DuplicateScene {
                    scene: model.spec.scene.clone(),
                    first: first.path.clone(),
                    second: path,
                });
            }
            tracing::info!(scene = %model.spec.scene, version = %model.version, path = %path.display(),
                           name = %model.spec.name, variant = %model.spec.variant, precision = %model.spec.precision,
                           input_size = model.spec.input_size, memory_mib = model.memory_bytes >> 20,
                           lone_request_session = model.sessions.has_lone_session(),
                           elapsed_ms = started.elapsed().as_millis() as u64, "scene loaded");
            if !model.spec.trained {
                tracing::warn!(scene = %model.spec.scene,
                    "the model is NOT trained (seeded random weights): its poses are meaningless; \
                     export a trained checkpoint with `python -m effloc.export --checkpoint ...`");
            }
            repository.metrics.add_scene(&model.spec.scene, model.queue_capacity);
            repository.metrics.set_model(&model.spec, &model.version);
            let scene = model.spec.scene.clone();
            inner.stamps.insert(path.clone(), stamp);
            inner.scenes.insert(scene, Slot { path, serving: Some(Arc::new(model)), warm: false, error: None });
        }
        if let Some(scene) = &repository.default_scene {
            let known = repository.scene_names();
            if !known.contains(scene) {
                return Err(RepositoryError::UnknownDefault { scene: scene.clone(), known });
            }
        }
        Ok(repository)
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
            let result = model.sessions.warm_up(self.settings.max_batch, self.settings.warmup_runs);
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
    }

    /// Ready to take traffic: the default scene is warm, or with no default every
    /// scene has finished loading (ready or failed) and at least one is ready.
    pub fn is_ready(&self) -> bool {
        let statuses = self.list();
        match self.current_default(&self.read()) {
            Some(scene) => statuses.iter().any(|s| s.scene == scene && s.state == SceneState::Ready),
            None => {
                statuses.iter().all(|s| s.state != SceneState::Loading)
                    && statuses.iter().any(|s| s.state == SceneState::Ready)
            }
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

    /// The version a request for `scene` (or the default scene) runs on.
    pub fn resolve(&self, scene: Option<&str>) -> Result<Arc<SceneModel>, RouteError> {
        let inner = self.read();
        let known = || inner.scenes.keys().cloned().collect::<Vec<_>>();
        let name = match scene {
            Some(name) => name.to_string(),
            None => self.current_default(&inner).ok_or_else(|| RouteError::NoDefaultScene { known: known() })?,
        };
        let Some(slot) = inner.scenes.get(&name) else {
            return Err(RouteError::UnknownScene { scene: name, known: known() });
        };
        match (&slot.serving, slot.warm) {
            (Some(model), true) => Ok(model.clone()),
            (Some(_), false) => Err(RouteError::Loading { scene: name }),
            (None, _) => match &slot.error {
                Some(reason) => Err(RouteError::Failed { scene: name, reason: reason.clone() }),
                None => Err(RouteError::Loading { scene: name }),
            },
        }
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
                state: match (&slot.serving, slot.warm) {
                    (Some(_), true) => SceneState::Ready,
                    (None, _) if slot.error.is_some() => SceneState::Failed,
                    _ => SceneState::Loading,
                },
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
            let _ = self.load_and_swap(path, stamp).await;
        }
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
        // nothing new) keep that version and its warm sessions.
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
        let previous = inner
            .scenes
            .insert(scene.clone(), Slot { path: path.clone(), serving: Some(model.clone()), warm: true, error: None });
        let previous_version = previous.and_then(|slot| slot.serving.map(|m| m.version.clone()));
        if previous_version.is_none() {
            self.metrics.add_scene(&scene, model.queue_capacity);
        }
        self.metrics.set_model(&model.spec, &model.version);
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
        // The index is read here once; the sessions get the model without it.
        let (bytes, index) = SceneIndex::split_from_model(&file).map_err(|e| match e {
            // Not a protobuf at all: the file is no model, whatever its index.
            IndexError::Model(e) => open(e.to_string()),
            e => format!("{}: {e}", path.display()),
        })?;
        drop(file);
        let s = &self.settings;
        let options = EngineOptions { intra_threads: s.intra_threads, spinning: s.spinning };
        let workers = (0..s.inference_workers)
            .map(|_| Engine::from_bytes(&self.env, path, &bytes, options))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| e.to_string())?;
        let lone = (s.lone_request_threads > s.intra_threads)
            .then(|| {
                let options = EngineOptions { intra_threads: s.lone_request_threads, ..options };
                Engine::from_bytes(&self.env, path, &bytes, options)
            })
            .transpose()
            .map_err(|e| e.to_string())?;
        drop(bytes);
        let sessions = Sessions::new(workers, lone);
        if warm {
            sessions
                .warm_up(s.max_batch, s.warmup_runs)
                .map_err(|e| format!("{}: warm-up inference failed: {e}", path.display()))?;
        }
        let spec = sessions.spec().clone();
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
            preprocessor: Preprocessor::new(&spec, s.limits)
                .with_dct_scaling(s.dct_scaling)
                .with_exif_orientation(s.apply_exif_orientation),
            spec,
            version,
            memory_bytes: resident_bytes().saturating_sub(rss_before),
            sessions: Arc::new(sessions),
            admission: Arc::new(Semaphore::new(s.queue_capacity)),
            queue_capacity: s.queue_capacity,
        }))
    }

    fn read(&self) -> RwLockReadGuard<'_, Inner> {
        // Every write leaves the maps consistent; a panic elsewhere cannot tear them.
        self.inner.read().unwrap_or_else(|p| p.into_inner())
    }

    fn write(&self) -> RwLockWriteGuard<'_, Inner> {
        self.inner.write().unwrap_or_else(|p| p.into_inner())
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
