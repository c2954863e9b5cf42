//! The model list, the same for every protocol: each scene's name, state and version,
//! the description of the model serving it, and for the operator its file, memory,
//! load error and scene index. HTTP's `GET /v1/models` serializes [`ModelList`] as it
//! is; gRPC's `ListModels` and `GetModel` rename it. What the public port may see is
//! decided here, once ([`Audience`]).

use std::path::PathBuf;

use serde::Serialize;

pub use effloc_engine::model::Audience;
use effloc_engine::model::ModelDescription;
use effloc_scenes::repository::{Repository, SceneState, SceneStatus};

/// Every scene the repository knows, and the default one.
#[derive(Debug, Clone, Serialize)]
pub struct ModelList {
    /// The scene of requests that name none.
    pub default_scene: Option<String>,
    /// Every scene, then every file that never loaded and every new one loading.
    pub models: Vec<SceneListing>,
}

/// One scene as a model list shows it.
#[derive(Debug, Clone, Serialize)]
pub struct SceneListing {
    /// The serving version's model; absent while none serves.
    #[serde(flatten)]
    pub model: Option<ModelDescription>,
    /// Its name: what a request names (a failed or loading file: its file stem).
    pub scene: String,
    /// On disk, loading, ready or failed.
    pub state: SceneState,
    /// The scene of requests that name none.
    pub default: bool,
    /// The version serving now (the first hex digits of its file's SHA-256).
    pub version: Option<String>,
    /// The operator's part; `None` on the public port.
    #[serde(flatten)]
    pub operator: Option<SceneInternals>,
}

/// What only the operator is told of a scene.
#[derive(Debug, Clone, Serialize)]
pub struct SceneInternals {
    /// The model file.
    pub path: PathBuf,
    /// Resident memory its loading added (approximate).
    pub memory_bytes: Option<u64>,
    /// Why the newest file could not be loaded (the previous version, if any, serves).
    pub error: Option<String>,
    /// The serving version's scene index: frames, descriptor width, calibration.
    pub scene_index: Option<serde_json::Value>,
}

impl ModelList {
    /// The repository's scenes as `audience` may see them.
    pub fn of(repository: &Repository, audience: Audience) -> ModelList {
        ModelList {
            default_scene: repository.default_scene(),
            models: repository.list().iter().map(|status| SceneListing::new(status, audience)).collect(),
        }
    }
}

impl SceneListing {
    /// `status` as `audience` may see it.
    pub fn new(status: &SceneStatus, audience: Audience) -> SceneListing {
        let operator = (audience == Audience::Operator).then(|| SceneInternals {
            path: status.path.clone(),
            memory_bytes: status.memory_bytes,
            error: status.error.clone(),
            scene_index: status.index.as_ref().map(|index| index.describe()),
        });
        SceneListing {
            model: status.serving.as_ref().map(|spec| spec.description(audience)),
            scene: status.scene.clone(),
            state: status.state,
            default: status.default,
            version: status.version.clone(),
            operator,
        }
    }
}
