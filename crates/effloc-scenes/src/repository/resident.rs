//! Residency at request time: the version a request runs on, the scene loaded first
//! when it is not resident (evicting what the cap needs, paced), and what the eviction
//! policy (`scenes::residency`, pure) is shown of the slot table.

use super::*;

/// A request's model, and how long it waited for its scene to load (cold start).
pub struct Acquired {
    /// The version that answers.
    pub model: Arc<SceneModel>,
    /// How long the request waited for its scene to load; `None` when it was resident.
    pub cold_wait: Option<Duration>,
}

/// How often a request waiting for room under the cap looks again (a scene in use
/// frees its room when its last request ends, which nothing announces).
const ROOM_POLL: Duration = Duration::from_millis(20);

impl Repository {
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
        let check = |slot: &Slot| slot.step(&name, self.tick.fetch_add(1, Ordering::Relaxed));
        let gone = |_: &Inner| RouteError::UnknownScene { scene: echoed(&name) };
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
        let victims = match residency::make_room(&residents(&inner, &[]), cost, self.loader.settings.max_resident_bytes)
        {
            Ok(victims) => victims,
            Err(residency::NoRoom::InUse { .. }) => return Ok(Step::Full),
            Err(no_room) => return Err(RouteError::NoRoom { scene: name.clone(), reason: no_room.to_string() }),
        };
        // A load that evicts is what thrashes: paced. One into free room is not (a pod
        // taking its share of a fleet's scenes; the cap bounds how many there are).
        let pacing = self.loader.settings.cold_load_pacing;
        let bucket = inner.cold_loads.get_or_insert_with(|| Bucket::full(pacing));
        if !victims.is_empty() {
            if let Err(retry_after) = bucket.take(pacing, Instant::now()) {
                self.metrics.cold_load_paced();
                return Err(RouteError::LoadsPaced { scene: name.clone(), retry_after });
            }
        }
        self.evict(&mut inner, victims, &name);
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
        let loader = self.loader.clone();
        let load_path = path.clone();
        let loaded = self
            .loader
            .blocking_load(move || loader.load_version(&load_path, true, None, SettleWhen::Loaded))
            .await
            .unwrap_or_else(|e| Err(format!("{}: the loading task failed: {e}", path.display())))
            .map(|model| model.expect("a load with no serving version always loads"));
        // A file that now names another scene is not this scene's version.
        let loaded = loaded.and_then(|model| {
            if model.spec.scene == scene {
                return Ok(model);
            }
            Err(format!(
                "{}: the file now names scene `{}`; it is renamed at the next scan of the folder",
                path.display(),
                model.spec.scene
            ))
        });
        let mut inner = self.write();
        // (A scene removed while it loaded keeps no series.)
        if let Some(slot) = inner.scenes.get_mut(&scene) {
            match &loaded {
                Ok(model) => {
                    self.loader.log_loaded(model, &path, started, true);
                    self.metrics.add_scene(&scene, model.queue_capacity);
                    self.metrics.set_model(model_labels(model));
                    self.metrics.set_scene_ready(&scene, true);
                }
                Err(reason) => tracing::error!(%scene, %reason, "load on request failed"),
            }
            self.metrics.loaded_on_request(loaded.is_ok());
            slot.finish_load(loaded.map(Arc::new));
        }
        drop(inner);
        self.update_resident_metrics();
        let _ = tell.send(true);
    }

    /// Evicts `victims` (chosen by `residency::make_room`) to make room for `for_scene`.
    pub(super) fn evict(&self, inner: &mut Inner, victims: Vec<String>, for_scene: &str) {
        for victim in victims {
            if let Some(slot) = inner.scenes.get_mut(&victim) {
                // Requests hold their version's Arc: none does (the policy checked).
                slot.serving = None;
                slot.warm = false;
                self.metrics.set_scene_ready(&victim, false);
                self.metrics.evicted();
                tracing::info!(scene = %victim, freed_mib = slot.cost >> 20, %for_scene,
                               "scene evicted (least recently used)");
            }
        }
    }

    /// Fits under the resident cap beside what is resident and loading now.
    pub(super) fn fits(&self, bytes: u64) -> bool {
        let held: u64 = self.read().scenes.values().filter(|slot| slot.holds_memory()).map(|slot| slot.cost).sum();
        held + bytes <= self.loader.settings.max_resident_bytes
    }
}

/// What the eviction policy sees of the scenes that hold memory (resident or loading),
/// but for `except`.
pub(super) fn residents(inner: &Inner, except: &[&str]) -> Vec<Resident> {
    inner
        .scenes
        .iter()
        .filter(|(scene, slot)| slot.holds_memory() && !except.contains(&scene.as_str()))
        .map(|(scene, slot)| Resident {
            scene: scene.clone(),
            bytes: slot.cost,
            last_used: slot.last_used.load(Ordering::Relaxed),
            in_use: slot.loading.is_some() || slot.serving.as_ref().is_some_and(|m| Arc::strong_count(m) > 1),
        })
        .collect()
}
