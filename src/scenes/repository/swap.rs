//! A new version of a resident scene: loaded beside the serving one, then swapped in
//! (a request holds the version that admitted it); a reload that fails leaves the old
//! version serving and says why, without naming the server's folder to clients.

use super::*;

impl Repository {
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

    pub(super) fn failed_reload(&self, scene: &str, reason: String) -> ReloadError {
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
    pub(super) fn without_folder(&self, text: &str) -> String {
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
    pub(super) fn refuse(&self, path: PathBuf, serving_scene: Option<String>, reason: String) -> ReloadError {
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
    pub(super) async fn load_and_swap(
        self: &Arc<Self>,
        path: PathBuf,
        stamp: Stamp,
    ) -> Result<ReloadOutcome, ReloadError> {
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
        let loaded = self
            .blocking_load(move || loader.load_version(&load_path, true, unchanged.as_deref()))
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
}
