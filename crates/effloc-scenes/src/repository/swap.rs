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
                None => return Err(RouteError::UnknownScene { scene: echoed(scene) }.into()),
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
                self.write().catalog.broken(path, reason.clone());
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
        // A file that could never be resident under the cap is not read at all.
        let (needed, cap) = (residency::expected_bytes(stamp.len), self.loader.settings.max_resident_bytes);
        if needed > cap {
            self.write().catalog.record(path.clone(), stamp);
            let reason = format!("{}: {}", path.display(), residency::NoRoom::LargerThanCap { needed, cap });
            return Err(self.refuse(path, serving_here.map(|(scene, _)| scene), reason));
        }
        if serving_here.is_none() {
            self.write().catalog.loading(&path, true);
        }
        let started = Instant::now();
        let loader = self.loader.clone();
        let load_path = path.clone();
        let unchanged = serving_version.clone();
        let loaded = self
            .loader
            .blocking_load(move || loader.load_version(&load_path, true, unchanged.as_deref(), SettleWhen::Loaded))
            .await
            .unwrap_or_else(|e| Err(format!("{}: the loading task failed: {e}", path.display())));
        self.write().catalog.loading(&path, false);
        let serving_scene = serving_here.as_ref().map(|(scene, _)| scene.as_str());
        let stamp_len = stamp.len;
        let mut inner = self.write();
        inner.catalog.record(path.clone(), stamp);
        let outcome = {
            let named = loaded.as_ref().map(|model| model.as_ref().map(|m| m.spec.scene.as_str()));
            let served_from = |scene: &str| inner.scenes.get(scene).map(|slot| slot.path.as_path());
            decide_swap(&path, named.map_err(String::as_str), serving_scene, served_from)
        };
        let (scene, renamed_from) = match outcome {
            Swap::Unchanged { scene } => {
                if let Some(slot) = inner.scenes.get_mut(&scene) {
                    slot.error = None;
                }
                self.metrics.set_reload_failed(&scene, false);
                // `load_version` says unchanged only when given the serving version.
                let version = serving_version.expect("unchanged from a serving version");
                return Ok(ReloadOutcome {
                    scene,
                    version: version.clone(),
                    previous_version: Some(version),
                    changed: false,
                });
            }
            Swap::Refuse { serving_scene, reason } => {
                drop(inner);
                return Err(self.refuse(path, serving_scene, reason));
            }
            Swap::Install { scene, renamed_from } => (scene, renamed_from),
        };
        let model = loaded.ok().flatten().expect("a version to swap in was loaded");
        // The new version replaces the old one under the resident cap: others make room
        // for it as for a load on request, or it does not swap in.
        let cost = residency::expected_bytes(stamp_len);
        let replaced: Vec<&str> = [Some(scene.as_str()), renamed_from.as_deref()].into_iter().flatten().collect();
        match residency::make_room(&residents(&inner, &replaced), cost, self.loader.settings.max_resident_bytes) {
            Ok(victims) => self.evict(&mut inner, victims, &scene),
            Err(no_room) => {
                if matches!(no_room, residency::NoRoom::InUse { .. }) {
                    // Room may come: the next pass of the folder watch tries again.
                    inner.catalog.read_again(&path);
                }
                drop(inner);
                let reason = format!("{}: no room for the new version: {no_room}", path.display());
                return Err(self.refuse(path, serving_scene.map(str::to_string), reason));
            }
        }
        inner.catalog.mended(&path);
        if let Some(old_scene) = renamed_from {
            inner.scenes.remove(&old_scene);
            self.metrics.remove_scene(&old_scene);
            tracing::info!(scene = %old_scene, path = %path.display(), new_scene = %scene, "scene renamed by its file");
        }
        let model = Arc::new(model);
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
                       path = %path.display(), memory_mib = model.memory_bytes.load(Ordering::Relaxed) >> 20,
                       elapsed_ms = started.elapsed().as_millis() as u64,
                       "model loaded, warmed up and swapped in");
        drop(inner);
        self.update_resident_metrics();
        Ok(ReloadOutcome { scene, version: model.version.clone(), previous_version, changed: true })
    }
}

/// What a finished reload does to the scenes.
#[derive(Debug, PartialEq, Eq)]
pub(super) enum Swap {
    /// The same bytes as the version serving `scene`: it keeps serving, its old error cleared.
    Unchanged { scene: String },
    /// The file cannot serve; the scene it served (if any) keeps its version.
    Refuse { serving_scene: Option<String>, reason: String },
    /// The new version serves `scene`; the file's old scene name, when it changed, goes.
    Install { scene: String, renamed_from: Option<String> },
}

/// The commit step of a reload, decided from the load's result alone: `loaded` is the
/// scene the new version names, `None` for bytes unchanged from the serving version, or
/// why it failed; `serving_scene` is the scene `path` served until now; `served_from`
/// says which file serves a scene now. Pure: the tests below drive it without a model.
pub(super) fn decide_swap<'a>(
    path: &Path,
    loaded: Result<Option<&str>, &str>,
    serving_scene: Option<&str>,
    served_from: impl Fn(&str) -> Option<&'a Path>,
) -> Swap {
    let refuse = |reason: String| Swap::Refuse { serving_scene: serving_scene.map(str::to_string), reason };
    match (loaded, serving_scene) {
        (Err(reason), _) => refuse(reason.to_string()),
        (Ok(None), Some(scene)) => Swap::Unchanged { scene: scene.to_string() },
        (Ok(None), None) => refuse(format!("{}: unchanged", path.display())),
        (Ok(Some(scene)), _) => match served_from(scene).filter(|other| *other != path) {
            Some(other) => refuse(format!(
                "{}: scene `{scene}` is already served from {}; each scene needs one file",
                path.display(),
                other.display()
            )),
            None => Swap::Install {
                scene: scene.to_string(),
                renamed_from: serving_scene.filter(|old| *old != scene).map(str::to_string),
            },
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lobby_file(scene: &str) -> Option<&'static Path> {
        (scene == "lobby").then(|| Path::new("/m/lobby.onnx"))
    }

    #[test]
    fn a_new_version_swaps_in_for_the_scene_its_file_served() {
        let swap = decide_swap(Path::new("/m/lobby.onnx"), Ok(Some("lobby")), Some("lobby"), lobby_file);
        assert_eq!(swap, Swap::Install { scene: "lobby".into(), renamed_from: None });
    }

    #[test]
    fn a_new_file_adds_its_scene() {
        let swap = decide_swap(Path::new("/m/atrium.onnx"), Ok(Some("atrium")), None, lobby_file);
        assert_eq!(swap, Swap::Install { scene: "atrium".into(), renamed_from: None });
    }

    #[test]
    fn a_file_that_now_names_another_scene_renames_it() {
        let swap = decide_swap(Path::new("/m/lobby.onnx"), Ok(Some("hall")), Some("lobby"), lobby_file);
        assert_eq!(swap, Swap::Install { scene: "hall".into(), renamed_from: Some("lobby".into()) });
    }

    #[test]
    fn unchanged_bytes_keep_the_serving_version() {
        let swap = decide_swap(Path::new("/m/lobby.onnx"), Ok(None), Some("lobby"), lobby_file);
        assert_eq!(swap, Swap::Unchanged { scene: "lobby".into() });
    }

    #[test]
    fn a_second_file_for_a_served_scene_is_refused_and_names_both_files() {
        let swap = decide_swap(Path::new("/m/copy.onnx"), Ok(Some("lobby")), None, lobby_file);
        match swap {
            Swap::Refuse { serving_scene: None, reason } => {
                assert!(reason.contains("/m/copy.onnx") && reason.contains("/m/lobby.onnx"), "{reason}")
            }
            other => panic!("expected a refusal, got {other:?}"),
        }
        // The file that served another scene keeps serving it.
        let swap = decide_swap(Path::new("/m/atrium.onnx"), Ok(Some("lobby")), Some("atrium"), lobby_file);
        assert!(matches!(swap, Swap::Refuse { serving_scene: Some(s), .. } if s == "atrium"));
    }

    #[test]
    fn a_failed_load_leaves_the_serving_version_and_says_why() {
        let swap = decide_swap(Path::new("/m/lobby.onnx"), Err("bad protobuf"), Some("lobby"), lobby_file);
        assert_eq!(swap, Swap::Refuse { serving_scene: Some("lobby".into()), reason: "bad protobuf".into() });
    }
}
