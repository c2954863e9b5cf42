//! The folder watch: which model files there are (scan), what was last seen of each
//! (stamps), and one pass that brings the scenes in line with them (sync): changed and
//! added files loaded or listed on disk, scenes whose file is gone removed.

use super::*;

/// What was last seen of a file, so a poll reads only files that changed.
#[derive(Clone, PartialEq)]
pub(super) struct Stamp {
    pub(super) modified: Option<SystemTime>,
    pub(super) len: u64,
}

/// A model file opened once, for reading: what was checked is what is read.
pub(super) struct ModelFile {
    pub(super) file: std::fs::File,
    pub(super) len: u64,
    max_bytes: u64,
}

/// Opens a model file and checks what was opened (not the path, which may change
/// between a check and a read): a regular file (a FIFO or a device would block or
/// never end a read; the open itself does not block on one), within `max_bytes`, and,
/// in a model folder, not a link to somewhere outside it (a folder is what an operator
/// grants; a symlink must not widen that to the whole file system). Links within the
/// folder (Kubernetes' `..data` of a ConfigMap or Secret volume) are fine.
pub(super) fn open_model(folder: Option<&Path>, path: &Path, max_bytes: u64) -> Result<ModelFile, String> {
    use std::os::unix::fs::OpenOptionsExt;
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK | libc::O_CLOEXEC)
        .open(path)
        .map_err(|e| e.to_string())?;
    let meta = file.metadata().map_err(|e| e.to_string())?;
    if !meta.file_type().is_file() {
        return Err("not a regular file".to_string());
    }
    if let Some(folder) = folder {
        let real_folder = folder.canonicalize().map_err(|e| e.to_string())?;
        // The file this handle holds, wherever the path points by now.
        let real_file = std::fs::read_link(format!("/proc/self/fd/{}", std::os::fd::AsRawFd::as_raw_fd(&file)))
            .or_else(|_| path.canonicalize())
            .map_err(|e| e.to_string())?;
        if !real_file.starts_with(&real_folder) {
            return Err(format!(
                "it links to {}, outside the model folder {}; copy the file in instead",
                real_file.display(),
                real_folder.display()
            ));
        }
    }
    if meta.len() > max_bytes {
        return Err(format!("{} bytes, over --max-model-bytes ({max_bytes})", meta.len()));
    }
    Ok(ModelFile { file, len: meta.len(), max_bytes })
}

impl ModelFile {
    /// The whole file, read from the handle that was checked; a file that grew past
    /// `--max-model-bytes` since is refused, not read to its end.
    pub(super) fn read_all(mut self) -> Result<Vec<u8>, String> {
        use std::io::Read;
        let mut bytes = Vec::with_capacity(self.len as usize);
        (&mut self.file).take(self.max_bytes + 1).read_to_end(&mut bytes).map_err(|e| e.to_string())?;
        if bytes.len() as u64 > self.max_bytes {
            return Err(format!("it grew past --max-model-bytes ({}) while it was read", self.max_bytes));
        }
        Ok(bytes)
    }
}

pub(super) fn stamp_of(path: &Path) -> std::io::Result<Stamp> {
    let meta = std::fs::metadata(path)?;
    Ok(Stamp { modified: meta.modified().ok(), len: meta.len() })
}

impl Repository {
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
        let (changed, gone) = self.read().catalog.changes(&files);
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
            if resident
                || (self.loader.settings.preload == Preload::All && self.fits(residency::expected_bytes(stamp.len)))
            {
                let _ = self.load_and_swap(path, stamp).await;
            } else {
                self.note_on_disk(path, stamp).await;
            }
        }
        self.update_resident_metrics();
    }

    /// A new or changed file whose scene is not resident: its scene is read from the
    /// metadata and listed on disk (loaded on its first request); a file that says no
    /// scene is listed failed, with the reason.
    pub(super) async fn note_on_disk(self: &Arc<Self>, path: PathBuf, stamp: Stamp) {
        let reader = self.loader.clone();
        let read_path = path.clone();
        let named = tokio::task::spawn_blocking(move || reader.scene_of_file(&read_path).map(|(scene, _)| scene))
            .await
            .unwrap_or_else(|e| Err(format!("{}: the reading task failed: {e}", path.display())));
        let cost = residency::expected_bytes(stamp.len);
        let mut inner = self.write();
        inner.catalog.record(path.clone(), stamp);
        let previous = inner.scenes.iter().find(|(_, slot)| slot.path == path).map(|(scene, _)| scene.clone());
        let scene = match named {
            Ok(scene) => scene,
            Err(reason) => {
                tracing::error!(path = %path.display(), %reason, "model file refused");
                match previous.and_then(|scene| inner.scenes.get_mut(&scene)) {
                    Some(slot) => slot.error = Some(reason),
                    None => {
                        inner.catalog.broken(path, reason);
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
            inner.catalog.broken(path, reason);
            return;
        }
        inner.catalog.mended(&path);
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

    /// The file is gone: its scene goes (admitted requests finish on their version).
    pub(super) fn remove_file(&self, path: &Path) {
        let mut inner = self.write();
        inner.catalog.forget(path);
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
    pub(super) fn scan(&self) -> Result<Vec<(PathBuf, Stamp)>, String> {
        match &self.source {
            Source::File(path) => match stamp_of(path) {
                Ok(stamp) => Ok(vec![(path.clone(), stamp)]),
                // Start-up reports a missing file through the load; a poll keeps serving.
                Err(_) if self.read().catalog.is_empty() => Ok(vec![(path.clone(), Stamp { modified: None, len: 0 })]),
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
}

/// What the repository knows of its files beyond the scenes they serve: each file's
/// stamp as last read (a changed stamp is a file to read again), the files that never
/// loaded (with why), and the new files loading now (their scene is known once loaded).
#[derive(Default)]
pub(super) struct Catalog {
    stamps: HashMap<PathBuf, Stamp>,
    broken: BTreeMap<PathBuf, String>,
    pending: BTreeSet<PathBuf>,
}

impl Catalog {
    /// `path` was read as of `stamp`.
    pub(super) fn record(&mut self, path: PathBuf, stamp: Stamp) {
        self.stamps.insert(path, stamp);
    }

    /// Read `path` again at the next pass (its stamp forgotten).
    pub(super) fn read_again(&mut self, path: &Path) {
        self.stamps.remove(path);
    }

    /// No file has been read yet.
    pub(super) fn is_empty(&self) -> bool {
        self.stamps.is_empty()
    }

    /// Of the files there are now: those new or changed since they were read, and the
    /// files read before that are gone.
    pub(super) fn changes(&self, files: &[(PathBuf, Stamp)]) -> (Vec<(PathBuf, Stamp)>, Vec<PathBuf>) {
        let changed = files.iter().filter(|(path, stamp)| self.stamps.get(path) != Some(stamp)).cloned().collect();
        let gone = self.stamps.keys().filter(|path| !files.iter().any(|(p, _)| p == *path)).cloned().collect();
        (changed, gone)
    }

    /// `path` did not load, for `reason`: listed failed until it does.
    pub(super) fn broken(&mut self, path: PathBuf, reason: String) {
        self.broken.insert(path, reason);
    }

    /// `path` loaded (or serves a scene now): no longer listed failed.
    pub(super) fn mended(&mut self, path: &Path) {
        self.broken.remove(path);
    }

    /// The file is gone.
    pub(super) fn forget(&mut self, path: &Path) {
        self.stamps.remove(path);
        self.broken.remove(path);
    }

    /// A new file's load started (`true`) or ended (`false`).
    pub(super) fn loading(&mut self, path: &Path, loading: bool) {
        if loading {
            self.pending.insert(path.to_path_buf());
        } else {
            self.pending.remove(path);
        }
    }

    /// The files no scene lists: each that never loaded (failed) and each new one
    /// loading, named by its file stem.
    pub(super) fn statuses(&self) -> impl Iterator<Item = SceneStatus> + '_ {
        let listed = |path: &PathBuf, state: SceneState, error: Option<String>| SceneStatus {
            scene: path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default(),
            state,
            default: false,
            path: path.clone(),
            serving: None,
            version: None,
            memory_bytes: None,
            error,
            index: None,
        };
        let broken =
            self.broken.iter().map(move |(path, reason)| listed(path, SceneState::Failed, Some(reason.clone())));
        broken.chain(self.pending.iter().map(move |path| listed(path, SceneState::Loading, None)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    pub(super) fn a_model_folder_admits_its_own_files_and_links_within_it_only() {
        let root = std::env::temp_dir().join(format!("effloc-admissible-{}", std::process::id()));
        let (folder, outside) = (root.join("scenes"), root.join("elsewhere"));
        std::fs::create_dir_all(folder.join("..data")).unwrap();
        std::fs::create_dir_all(&outside).unwrap();
        std::fs::write(folder.join("lobby.onnx"), [0u8; 100]).unwrap();
        std::fs::write(folder.join("..data/garage.onnx"), [0u8; 100]).unwrap();
        std::fs::write(outside.join("secret.onnx"), [0u8; 100]).unwrap();
        std::os::unix::fs::symlink(folder.join("..data/garage.onnx"), folder.join("garage.onnx")).unwrap();
        std::os::unix::fs::symlink(outside.join("secret.onnx"), folder.join("escape.onnx")).unwrap();

        let admissible =
            |folder: Option<&Path>, name: &str, max: u64| open_model(folder, &root.join(name), max).map(|_| ());
        assert_eq!(admissible(Some(&folder), "scenes/lobby.onnx", 1000), Ok(()));
        assert_eq!(admissible(Some(&folder), "scenes/garage.onnx", 1000), Ok(()), "a link within the folder");
        let escape = admissible(Some(&folder), "scenes/escape.onnx", 1000).unwrap_err();
        assert!(escape.contains("outside the model folder"), "{escape}");
        // A lone --model file may be anywhere; the size cap holds for both.
        assert_eq!(admissible(None, "scenes/escape.onnx", 1000), Ok(()));
        let big = admissible(None, "scenes/lobby.onnx", 99).unwrap_err();
        assert_eq!(big, "100 bytes, over --max-model-bytes (99)");
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn what_is_read_is_the_file_that_was_checked() {
        let root = std::env::temp_dir().join(format!("effloc-open-once-{}", std::process::id()));
        let (folder, outside) = (root.join("scenes"), root.join("elsewhere"));
        std::fs::create_dir_all(&folder).unwrap();
        std::fs::create_dir_all(&outside).unwrap();
        // A FIFO is refused at once (the open does not wait for a writer).
        let fifo = folder.join("fifo.onnx");
        let c_path = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        assert_eq!(unsafe { libc::mkfifo(c_path.as_ptr(), 0o600) }, 0);
        let started = Instant::now();
        assert_eq!(open_model(Some(&folder), &fifo, 1000).err().as_deref(), Some("not a regular file"));
        assert!(started.elapsed() < Duration::from_secs(1));
        // The link is swapped to point outside after the check: the handle still
        // reads the file that was checked.
        std::fs::write(folder.join("a.onnx"), b"inside").unwrap();
        std::fs::write(outside.join("secret.onnx"), b"secret").unwrap();
        std::os::unix::fs::symlink(folder.join("a.onnx"), folder.join("link.onnx")).unwrap();
        let opened = open_model(Some(&folder), &folder.join("link.onnx"), 1000).unwrap();
        std::fs::remove_file(folder.join("link.onnx")).unwrap();
        std::os::unix::fs::symlink(outside.join("secret.onnx"), folder.join("link.onnx")).unwrap();
        assert_eq!(opened.read_all().unwrap(), b"inside");
        // A file that grows past the cap after its check is not read to its end.
        std::fs::write(folder.join("grows.onnx"), [0u8; 100]).unwrap();
        let opened = open_model(Some(&folder), &folder.join("grows.onnx"), 1000).unwrap();
        std::fs::write(folder.join("grows.onnx"), [0u8; 5000]).unwrap();
        let grown = opened.read_all().unwrap_err();
        assert!(grown.contains("grew past --max-model-bytes (1000)"), "{grown}");
        std::fs::remove_dir_all(&root).unwrap();
    }
}
