//! The answer to one frame, the same for every protocol: HTTP serializes it as it is
//! (openapi.yaml's `Relocalization`), gRPC renames it field by field
//! (proto/effloc.proto's `RelocalizeResponse`), `effloc predict` prints it beside the
//! image's path. A new field is added here once.

use serde::Serialize;

use crate::{Relocalization, Timing};
use effloc_confidence::Confidence;
use effloc_core::pose::{Pose, Quaternion};
use effloc_engine::model::ModelSpec;
use effloc_geometry::refine::{Outcome, Refinement};
use effloc_geometry::Uncertainty;
use effloc_scenes::repository::SceneModel;

/// One frame's pose and everything said about it.
#[derive(Debug, Clone, Serialize)]
pub struct Answer {
    /// Metres, in the scene's frame.
    pub position: [f64; 3],
    /// The camera's orientation, w first, w >= 0.
    pub orientation: Quaternion,
    /// The orientation's log-quaternion (the network's output, for a regressed pose).
    pub log_quaternion: [f64; 3],
    /// Which pose `position` and `orientation` are.
    pub pose_source: PoseSource,
    /// The network's pose, when the answer is the refined one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub regressed: Option<RegressedPose>,
    /// What refinement did (scenes with a map, unless the request opted out).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub refinement: Option<RefinementReport>,
    /// How far the pose can be trusted; absent when the model has no scene index.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub confidence: Option<Confidence>,
    /// The model version that answered.
    pub model: ModelRef,
    /// Images in the batch this one ran in.
    pub batch_size: usize,
    /// Where the time went.
    pub timing: Timing,
}

/// Where an answer's pose came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseSource {
    /// The scene's geometry: PnP on the frame's matches with the map.
    Refined,
    /// The network's regression (no map, refinement off, or its pose not accepted).
    Regressed,
}

impl PoseSource {
    /// The word both protocols answer (`pose_source`).
    pub fn label(self) -> &'static str {
        match self {
            PoseSource::Refined => "refined",
            PoseSource::Regressed => "regressed",
        }
    }
}

/// The network's pose beside a refined answer.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct RegressedPose {
    /// Metres, in the scene's frame.
    pub position: [f64; 3],
    /// W first, w >= 0.
    pub orientation: Quaternion,
}

/// The refinement's evidence; `reason` (and its numbers, `detail`) say why the
/// regressed pose was kept.
#[derive(Debug, Clone, Serialize)]
pub struct RefinementReport {
    /// Why the regressed pose was kept; absent when the refined one answers.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<&'static str>,
    /// The rejection's own numbers (inliers, shift, ...), without its tag.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub detail: Option<serde_json::Value>,
    /// 2D-3D correspondences the matching found.
    pub matches: usize,
    /// Those the accepted (or last) pose explains.
    pub inliers: usize,
    /// The inliers' median reprojection error, pixels.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reprojection_error_px: Option<f64>,
    /// How far the pose could move and still explain its inliers (the geometric confidence's input).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub uncertainty: Option<Uncertainty>,
    /// The focal length the inliers fit best over the one used (a wrong camera shows here).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub focal_ratio: Option<f64>,
    /// The largest share of the inliers on one plane (a picture seen elsewhere).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub plane_share: Option<f64>,
    /// The share of an 8 x 6 grid over the image that holds an inlier.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub coverage: Option<f64>,
    /// How well the image shows the mapped views around the pose (a picture hanging elsewhere too).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub view_agreement: Option<f64>,
    /// The mapped frames matched, nearest first.
    pub frames: Vec<String>,
    /// The refinement's own time.
    pub elapsed_ms: f64,
}

/// The model version that answered: its identity and the first hex digits of its
/// file's SHA-256.
#[derive(Debug, Clone, Serialize)]
pub struct ModelRef {
    /// The model's name (`effloc.name`).
    pub name: String,
    /// The network variant.
    pub variant: String,
    /// The scene it serves.
    pub scene: String,
    /// False for seeded random weights.
    pub trained: bool,
    /// `fp32` or `int8`.
    pub precision: String,
    /// The first hex digits of the file's SHA-256.
    pub version: String,
}

impl ModelRef {
    /// The reference of `spec`'s model at `version`.
    pub fn new(spec: &ModelSpec, version: &str) -> ModelRef {
        ModelRef {
            name: spec.name.clone(),
            variant: spec.variant.clone(),
            scene: spec.scene.clone(),
            trained: spec.trained,
            precision: spec.precision.clone(),
            version: version.to_string(),
        }
    }
}

impl From<&SceneModel> for ModelRef {
    fn from(model: &SceneModel) -> ModelRef {
        ModelRef::new(&model.spec, &model.version)
    }
}

impl From<&Refinement> for RefinementReport {
    fn from(r: &Refinement) -> RefinementReport {
        let (reason, detail) = match &r.outcome {
            Outcome::Refined { .. } => (None, None),
            Outcome::Regressed(why) => {
                let mut detail = serde_json::to_value(why).unwrap_or_default();
                if let Some(map) = detail.as_object_mut() {
                    map.remove("reason");
                }
                let detail = detail.as_object().is_some_and(|m| !m.is_empty()).then_some(detail);
                (Some(why.label()), detail)
            }
        };
        RefinementReport {
            reason,
            detail,
            matches: r.matches,
            inliers: r.inliers,
            reprojection_error_px: r.reprojection_error_px,
            uncertainty: r.uncertainty,
            focal_ratio: r.focal_ratio,
            plane_share: r.plane_share,
            coverage: r.coverage,
            view_agreement: r.view_agreement,
            frames: r.frames.clone(),
            elapsed_ms: r.elapsed_ms,
        }
    }
}

impl From<&Relocalization> for Answer {
    fn from(r: &Relocalization) -> Answer {
        let Pose { position, orientation, log_quaternion } = r.pose;
        Answer {
            position,
            orientation,
            log_quaternion,
            pose_source: if r.regressed.is_some() { PoseSource::Refined } else { PoseSource::Regressed },
            regressed: r.regressed.map(|p| RegressedPose { position: p.position, orientation: p.orientation }),
            refinement: r.refinement.as_ref().map(RefinementReport::from),
            confidence: r.confidence.clone(),
            model: r.model.as_ref().into(),
            batch_size: r.batch_size,
            timing: r.timing,
        }
    }
}
