//! One scene's slot and its state machine: on disk, loading, ready or failed, the one
//! `state()` that routing and the listing both read, and the step a request takes from
//! it (its version now, a load to wait for, or why neither). Generic over the version
//! it serves, so the unit tests below need no ONNX Runtime.

use super::*;

/// Where a scene stands, as the model lists say it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SceneState {
    /// Known from its file, not resident: loads on its first request.
    OnDisk,
    /// A load is under way (requests wait for it).
    Loading,
    /// A warm version serves.
    Ready,
    /// Its file did not load and no version serves.
    Failed,
}

/// One scene: its file, and the version it serves (`M`: `Arc<SceneModel>` in the
/// service, any cloneable value in the tests).
pub(super) struct Slot<M = Arc<SceneModel>> {
    pub(super) path: PathBuf,
    /// What the scene counts against the resident cap (from its file's size).
    pub(super) cost: u64,
    pub(super) serving: Option<M>,
    /// The serving version has been warmed up (start-up versions warm after binding).
    pub(super) warm: bool,
    pub(super) error: Option<String>,
    /// A load on request in flight: its requests wait until it says `true`.
    pub(super) loading: Option<watch::Receiver<bool>>,
    /// The repository's tick when a request last resolved to it.
    pub(super) last_used: AtomicU64,
}

impl<M: Clone> Slot<M> {
    pub(super) fn on_disk(path: PathBuf, cost: u64) -> Slot<M> {
        Slot { path, cost, serving: None, warm: false, error: None, loading: None, last_used: AtomicU64::new(0) }
    }

    pub(super) fn serving(path: PathBuf, cost: u64, model: M, warm: bool) -> Slot<M> {
        Slot { serving: Some(model), warm, ..Slot::on_disk(path, cost) }
    }

    pub(super) fn state(&self) -> SceneState {
        match (&self.serving, self.warm) {
            (Some(_), true) => SceneState::Ready,
            (Some(_), false) => SceneState::Loading,
            (None, _) if self.loading.is_some() => SceneState::Loading,
            (None, _) if self.error.is_some() => SceneState::Failed,
            (None, _) => SceneState::OnDisk,
        }
    }

    /// Counts against the cap: resident, or loading.
    pub(super) fn holds_memory(&self) -> bool {
        self.serving.is_some() || self.loading.is_some()
    }

    /// The end of a load on request: its version serves, warm, or its error is kept
    /// (and the room it held is free again).
    pub(super) fn finish_load(&mut self, loaded: Result<M, String>) {
        self.loading = None;
        match loaded {
            Ok(model) => {
                self.serving = Some(model);
                self.warm = true;
                self.error = None;
            }
            Err(reason) => self.error = Some(reason),
        }
    }

    /// What a request for this slot's scene gets now: the warm version (marked used at
    /// `tick`), a load on request to wait for, or why neither; `None` when the scene is
    /// on disk and the caller must start its load.
    pub(super) fn step(&self, scene: &str, tick: u64) -> Option<Result<Step<M>, RouteError>> {
        match (self.state(), &self.serving, &self.loading) {
            (SceneState::Ready, Some(model), _) => {
                self.last_used.store(tick, Ordering::Relaxed);
                Some(Ok(Step::Ready(model.clone())))
            }
            (SceneState::Loading, _, Some(done)) => Some(Ok(Step::Wait(done.clone()))),
            // A start-up or reload version not warm yet: no load on request to wait for.
            (SceneState::Loading, ..) => Some(Err(RouteError::Loading { scene: scene.to_string() })),
            (SceneState::Failed, ..) => Some(Err(RouteError::Failed {
                scene: scene.to_string(),
                reason: self.error.clone().unwrap_or_default(),
            })),
            _ => None,
        }
    }
}

/// One step of acquiring a scene: its version now, or a load to wait for.
pub(super) enum Step<M = Arc<SceneModel>> {
    Ready(M),
    Wait(watch::Receiver<bool>),
    /// The cap is held by scenes in use (running requests, loads): look again shortly.
    Full,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn slot() -> Slot<u32> {
        Slot::on_disk(PathBuf::from("lobby.onnx"), 10)
    }

    #[test]
    fn a_known_file_is_on_disk_and_asks_for_its_load() {
        let slot = slot();
        assert_eq!(slot.state(), SceneState::OnDisk);
        assert!(!slot.holds_memory());
        assert!(slot.step("lobby", 1).is_none(), "on disk: the caller loads it");
    }

    #[test]
    fn a_load_on_request_is_waited_for_and_holds_its_room() {
        let (_tell, done) = watch::channel(false);
        let slot = Slot { loading: Some(done), ..slot() };
        assert_eq!(slot.state(), SceneState::Loading);
        assert!(slot.holds_memory(), "a load in flight counts against the cap");
        assert!(matches!(slot.step("lobby", 1), Some(Ok(Step::Wait(_)))));
    }

    #[test]
    fn a_finished_load_serves_or_fails_and_gives_its_room_back() {
        let (_tell, done) = watch::channel(false);
        let mut loaded = Slot { loading: Some(done.clone()), error: Some("an old failure".into()), ..slot() };
        loaded.finish_load(Ok(7));
        assert_eq!(loaded.state(), SceneState::Ready);
        assert_eq!((loaded.serving, loaded.error.as_deref()), (Some(7), None));

        let mut failed = Slot { loading: Some(done), ..slot() };
        failed.finish_load(Err("no such file".into()));
        assert_eq!(failed.state(), SceneState::Failed);
        assert!(!failed.holds_memory(), "a failed load holds no room under the cap");
        assert!(matches!(failed.step("lobby", 1), Some(Err(RouteError::Failed { .. }))));
    }

    #[test]
    fn a_version_not_warm_yet_is_loading_with_nothing_to_wait_for() {
        let slot = Slot::serving(PathBuf::from("lobby.onnx"), 10, 7u32, false);
        assert_eq!(slot.state(), SceneState::Loading);
        match slot.step("lobby", 1) {
            Some(Err(RouteError::Loading { scene })) => assert_eq!(scene, "lobby"),
            _ => panic!("expected a Loading refusal"),
        }
    }

    #[test]
    fn a_warm_version_is_served_and_marked_used() {
        let slot = Slot::serving(PathBuf::from("lobby.onnx"), 10, 7u32, true);
        assert_eq!(slot.state(), SceneState::Ready);
        assert!(matches!(slot.step("lobby", 42), Some(Ok(Step::Ready(7)))));
        assert_eq!(slot.last_used.load(Ordering::Relaxed), 42, "the recency eviction reads");
    }

    #[test]
    fn a_failed_file_says_so_and_a_serving_version_outranks_an_old_error() {
        let failed = Slot { error: Some("bad file".into()), ..slot() };
        assert_eq!(failed.state(), SceneState::Failed);
        match failed.step("lobby", 1) {
            Some(Err(RouteError::Failed { scene, reason })) => {
                assert_eq!((scene.as_str(), reason.as_str()), ("lobby", "bad file"))
            }
            _ => panic!("expected a Failed refusal"),
        }
        // A reload that failed leaves the previous version serving: still ready.
        let serving = Slot {
            error: Some("bad replacement".into()),
            ..Slot::serving(PathBuf::from("lobby.onnx"), 10, 7u32, true)
        };
        assert_eq!(serving.state(), SceneState::Ready);
    }
}
