//! The relocalization pipeline every front end shares: its front door
//! ([`front_door`]: admission, then the image's arrival) -> decode and preprocess on
//! the blocking pool (scenes taking turns) -> batcher -> pose -> refinement -> the
//! [`Answer`]; the one error kind of all of it ([`error`]) and the scene a request
//! names ([`routing`]).

#![warn(missing_docs)]

pub mod answer;
pub mod error;
pub mod fair_gate;
pub mod front_door;
pub mod models;
pub mod occupancy;
pub mod refinement;
pub mod routing;

use std::sync::Arc;
use std::time::{Duration, Instant};

use bytes::Bytes;
use serde::Serialize;
use tokio::sync::oneshot;

use crate::fair_gate::FairGate;
use crate::occupancy::Occupancy;
use crate::refinement::{RefineError, RefineRequest, RefineStage};
use effloc_confidence::{score, Confidence, SceneIndex};
use effloc_core::memory::{ByteBudget, Reservation};
use effloc_core::metrics::{GaugeGuard, Metrics, Protocol};
use effloc_core::pose::{Pose, Quaternion};
use effloc_engine::batcher::{BatchConfig, Batcher, InferenceError, Job};
use effloc_geometry::refine::{Outcome, Refinement};
use effloc_geometry::RefineParams;
use effloc_image::decode::ImageLimits;
use effloc_image::preprocess::PreprocessTiming;
use effloc_scenes::repository::{Acquired, Repository, RouteError, SceneModel};

pub use answer::{Answer, ModelRef, PoseSource, RefinementReport, RegressedPose};
pub use error::{ErrorKind, PeerShare, ServiceError, UploadError};
pub use front_door::{Arrival, FrameRequest, Served};

/// How the pipeline runs (the `serve` flags it reads).
#[derive(Debug, Clone, Copy)]
pub struct ServiceConfig {
    /// The batcher's policy (`--max-batch`, `--max-delay-ms`).
    pub batch: BatchConfig,
    /// Inference workers, one ONNX Runtime session each per scene.
    pub inference_workers: usize,
    /// Images decoded and preprocessed in parallel, shared by every scene.
    pub preprocess_workers: usize,
    /// The longest a request may take from its admission (`--request-timeout-ms`).
    pub request_timeout: Duration,
    /// Bytes admitted requests may hold at once (bodies, decoded frames, tensors).
    pub memory_budget: usize,
    /// Answer frames that are not of the scene (in_scene false) with an error
    /// instead of a pose (scenes with a scene index only).
    pub refuse_out_of_scene: bool,
    /// Answer the nearest training frame's orientation with the regressed position
    /// (scenes with a scene index only).
    pub fused_pose: bool,
    /// Geometric refinement (scenes whose model carries a map).
    pub refine: RefineConfig,
}

/// The refinement stage's settings.
#[derive(Debug, Clone, Copy)]
pub struct RefineConfig {
    /// Refinements run at once, one thread each.
    pub workers: usize,
    /// What a refinement matches and accepts.
    pub params: RefineParams,
    /// Refine when a request does not say.
    pub default_on: bool,
    /// The decoder's limits (the refinement decodes the frame at full size again).
    pub limits: ImageLimits,
    /// Threads a refinement's matching may use when its request is the only one in
    /// the pipeline (the cores are then idle once the network has answered); 1: never
    /// more than its own.
    pub alone_threads: usize,
}

/// Milliseconds spent in each stage of one request.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Timing {
    /// Waiting for the scene's model to load (a cold scene; 0 when resident).
    pub load_ms: f64,
    /// The image's bytes to pixels.
    pub decode_ms: f64,
    /// Resize, crop and normalisation.
    pub preprocess_ms: f64,
    /// Waiting in the batcher's queue.
    pub queue_ms: f64,
    /// The batch's inference.
    pub inference_ms: f64,
    /// What geometric refinement added after the network's answer (0 when it did not
    /// run): its matching and PnP, and its features where they were not extracted while
    /// the network ran (`refinement.elapsed_ms` is all of its work).
    pub refine_ms: f64,
    /// From the admission to the answer.
    pub total_ms: f64,
}

/// What the pipeline found for one frame, in full (the evaluation reads the refinement's
/// own type); the protocols answer its [`Answer`].
#[derive(Clone)]
pub struct Relocalization {
    /// The answer: refined where refinement was accepted, else the network's.
    pub pose: Pose,
    /// The network's pose, when the answer is another (refined).
    pub regressed: Option<Pose>,
    /// What refinement did, when it ran (scenes with a map, unless the request opted out).
    pub refinement: Option<Refinement>,
    /// Images in the batch this one ran in.
    pub batch_size: usize,
    /// Where the time went.
    pub timing: Timing,
    /// How far the pose can be trusted; `None` when the model has no scene index.
    pub confidence: Option<Confidence>,
    /// The model version that answered.
    pub model: Arc<SceneModel>,
}

/// An uploaded image with the budget's bytes held for it. Both go with the image
/// into its decode and are given back when that ends, not when the caller leaves:
/// a request that times out mid-decode still holds what its decode holds.
pub struct Upload {
    bytes: Bytes,
    _reservation: Option<Reservation>,
}

impl Upload {
    /// `bytes`, held in the budget by `reservation`.
    pub fn new(bytes: Bytes, reservation: Reservation) -> Upload {
        Upload { bytes, _reservation: Some(reservation) }
    }

    /// An image outside any budget (the one-shot command line).
    pub fn unbudgeted(bytes: Bytes) -> Upload {
        Upload { bytes, _reservation: None }
    }
}

/// A request admitted to its scene: the model version that will answer it and its
/// place in that scene's queue (--queue-capacity), given back when dropped, and the
/// front end's in-flight gauge, raised until then.
pub(crate) struct Admission {
    model: Arc<SceneModel>,
    /// How long it waited for its scene to load (zero when resident).
    load: Duration,
    _permit: tokio::sync::OwnedSemaphorePermit,
    _counted: GaugeGuard,
    _in_flight: GaugeGuard,
}

impl Admission {
    /// The scene it was admitted to (the metrics' `scene` label).
    pub fn scene(&self) -> &str {
        &self.model.spec.scene
    }
}

/// Why a request was not admitted, and the scene it named when that is a known one
/// (so a refusal is still counted under its scene).
#[derive(Debug)]
pub(crate) struct Refusal {
    pub scene: Option<String>,
    pub error: ServiceError,
}

impl From<Refusal> for ServiceError {
    fn from(refusal: Refusal) -> ServiceError {
        refusal.error
    }
}

/// The pipeline over every scene: the repository routes, the batcher's workers and
/// the decoding places are shared.
pub struct Relocalizer {
    repository: Arc<Repository>,
    batcher: Batcher,
    refine: RefineStage,
    preprocess_gate: FairGate,
    budget: ByteBudget,
    /// The requests in the pipeline (the refinement stage reads it too).
    occupancy: Occupancy,
    config: ServiceConfig,
    metrics: Arc<Metrics>,
}

/// Indexes smaller than this are searched on the request's own task (tens of
/// microseconds); larger ones on the blocking pool.
const INLINE_INDEX_FRAMES: usize = 5_000;

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

impl Relocalizer {
    /// The pipeline over `repository`'s scenes, its batcher's workers started.
    pub fn start(repository: Arc<Repository>, config: ServiceConfig, metrics: Arc<Metrics>) -> Relocalizer {
        let occupancy = Occupancy::default();
        Relocalizer {
            repository,
            batcher: Batcher::start(config.inference_workers, config.batch, metrics.clone()),
            refine: RefineStage::new(config.refine, occupancy.clone()),
            preprocess_gate: FairGate::new(config.preprocess_workers),
            budget: ByteBudget::new(config.memory_budget, metrics.inflight_bytes(config.memory_budget)),
            occupancy,
            config,
            metrics,
        }
    }

    /// The scenes it routes to.
    pub fn repository(&self) -> &Arc<Repository> {
        &self.repository
    }

    /// The byte budget, for the front ends to reserve a body before reading it.
    pub fn budget(&self) -> &ByteBudget {
        &self.budget
    }

    /// One image in, one pose out, from `scene`'s model (`None`: the default scene).
    pub async fn relocalize(
        &self,
        protocol: Protocol,
        scene: Option<&str>,
        image: Upload,
        refine: RefineRequest,
    ) -> Result<Relocalization, ServiceError> {
        let admission = self.admit(protocol, scene).await?;
        self.relocalize_admitted(admission, image, refine).await
    }

    /// A request's first step, the same for both front ends, before either reads an
    /// upload: the scene resolved once (`None`: the default scene), the front end's
    /// in-flight gauge raised, the version that will answer, and a place in its queue;
    /// or why not (a full scene refuses the upload unread). A scene not resident is
    /// loaded first; that wait is bounded by the request timeout (past it, 503
    /// `not_ready`: the load goes on and a retry finds the scene) and reported apart,
    /// as `load_ms`.
    pub(crate) async fn admit(&self, protocol: Protocol, scene: Option<&str>) -> Result<Admission, Refusal> {
        let in_flight = GaugeGuard::new(self.metrics.in_flight(protocol));
        let name = self.repository.scene_name(scene).map_err(|e| Refusal { scene: None, error: e.into() })?;
        let refused = |error: ServiceError| Refusal { scene: Some(name.clone()), error };
        let acquire = self.repository.acquire(&name);
        let Acquired { model, cold_wait } = match tokio::time::timeout(self.config.request_timeout, acquire).await {
            Ok(acquired) => acquired.map_err(|e| refused(e.into()))?,
            Err(_) => return Err(refused(ServiceError::Route(RouteError::Loading { scene: name.clone() }))),
        };
        let permit =
            model.admission.clone().try_acquire_owned().map_err(|_| {
                refused(ServiceError::Overloaded { scene: name.clone(), capacity: model.queue_capacity })
            })?;
        let counted = GaugeGuard::new(self.metrics.admitted(&name));
        Ok(Admission {
            model,
            load: cold_wait.unwrap_or_default(),
            _permit: permit,
            _counted: counted,
            _in_flight: in_flight,
        })
    }

    /// The pipeline for an admitted request. Dropping the future (client gone) gives
    /// back its admission at once and its decoding place and bytes when its decode
    /// ends; the batcher skips the job if it is still queued.
    pub(crate) async fn relocalize_admitted(
        &self,
        admission: Admission,
        image: Upload,
        refine: RefineRequest,
    ) -> Result<Relocalization, ServiceError> {
        let arrived = Instant::now();
        let _occupant = self.occupancy.enter();
        let model = admission.model.clone();
        let scene = model.spec.scene.clone();
        let timeout = self.config.request_timeout;
        let deadline = arrived + timeout;
        let result = tokio::time::timeout_at(deadline.into(), self.run(model, image, refine, arrived, deadline))
            .await
            .map_err(|_| ServiceError::DeadlineExceeded { timeout })
            .map(|answer| {
                answer.map(|mut answer| {
                    answer.timing.load_ms = ms(admission.load);
                    answer.timing.total_ms += answer.timing.load_ms;
                    answer
                })
            })?;
        if let Err(ServiceError::Inference(cause)) = &result {
            tracing::error!(%cause, %scene, "request failed");
        }
        drop(admission);
        result
    }

    async fn run(
        &self,
        model: Arc<SceneModel>,
        image: Upload,
        refine: RefineRequest,
        arrived: Instant,
        deadline: Instant,
    ) -> Result<Relocalization, ServiceError> {
        let scene = model.spec.scene.as_str();
        // A scene with a map refines (unless the request opts out); the upload (and
        // its bytes in the budget) then stays until the refinement has decoded it.
        let map = model.map.clone().filter(|_| self.refine.wanted(&refine));
        // What the decode holds at its peak (by image kind) and the tensor, until the answer:
        // from the header, before any pixel is allocated. An image over --max-pixels
        // reserves nothing: the decoder refuses it (422) from the same header.
        let decode_bytes = model.preprocessor.decoded_bytes(&image.bytes);
        let frame = self.budget.try_reserve(decode_bytes + model.preprocessor.output_len() * 4)?;
        // The frame's features need nothing from the network: where the gate refuses
        // no frame before matching, and the budget holds a second decode of it (after
        // the first, so a full budget refuses no more than before), they are extracted
        // on the refinement's places while the network runs; otherwise after it, as
        // the refinement's first step.
        let early_features = map.as_ref().filter(|_| self.refine.extracts_early()).and_then(|map| {
            let second_decode = self.budget.try_reserve(decode_bytes).ok()?;
            Some(self.refine.features(map.clone(), image.bytes.clone(), refine, Some(second_decode)))
        });
        let regress = self.regress(&model, image, frame, map.is_some(), deadline);
        let (network, early) = match early_features {
            Some(features) => {
                let (network, features) = tokio::try_join!(regress, async { Ok::<_, ServiceError>(features.await) })?;
                (network, Some(features))
            }
            None => (regress.await?, None),
        };
        // `_frame`: held to the answer; it covers the refinement's decode where that
        // runs after the network's.
        let Regressed {
            mut pose,
            network_pose,
            mut confidence,
            batch_size,
            queued,
            inference,
            prep,
            upload,
            frame: _frame,
        } = network;
        let (mut regressed, mut refinement, mut refine_ms) = (None, None, 0.0);
        if let (Some(map), Some(upload)) = (map, upload) {
            // The network's nearest training frame is matched first: where the regressed
            // pose is far off, it is often the frame that sees the same place.
            let extra: Vec<usize> =
                confidence.as_ref().and_then(|c| map.frame_named(&c.nearest.name)).into_iter().collect();
            let started = Instant::now();
            let in_scene = confidence.as_ref().map(|c| c.in_scene);
            let refined =
                self.refine.refine(map, early, upload.bytes.clone(), refine, network_pose, extra, in_scene).await;
            drop(upload);
            refine_ms = ms(started.elapsed());
            match refined {
                Ok(r) => {
                    self.metrics.observe_refinement(scene, outcome_label(&r), started.elapsed());
                    if r.matching_threads > 1 {
                        self.metrics.lone_matching();
                    }
                    if let Outcome::Refined { position, orientation } = r.outcome {
                        regressed = Some(pose);
                        let [w, x, y, z] = orientation;
                        pose = Pose { position, ..pose }.with_orientation(Quaternion { w, x, y, z });
                        // A calibrated map vouches for its refined poses itself.
                        if let (Some(calibration), Some(deviation)) = (&model.geometric, r.uncertainty) {
                            confidence = confidence.map(|c| c.refined(calibration, &deviation));
                        }
                    }
                    refinement = Some(r);
                }
                Err(RefineError::Failed(cause)) => {
                    // The regressed pose still answers; the cause goes to the log.
                    tracing::warn!(%cause, %scene, "refinement failed; answering the regressed pose");
                    self.metrics.observe_refinement(scene, "failed", started.elapsed());
                }
                Err(RefineError::Intrinsics(e)) => return Err(e.into()),
            }
        }
        if let Some(c) = &confidence {
            self.metrics.observe_confidence(scene, c.score, c.in_scene, false);
        }
        Ok(Relocalization {
            pose,
            regressed,
            refinement,
            confidence,
            batch_size,
            timing: Timing {
                load_ms: 0.0,
                decode_ms: ms(prep.decode),
                preprocess_ms: ms(prep.transform),
                queue_ms: ms(queued),
                inference_ms: ms(inference),
                refine_ms,
                total_ms: ms(arrived.elapsed()),
            },
            model,
        })
    }

    /// The network's answer for one frame: decode and preprocess, inference, and its
    /// confidence (or the refusal of a frame out of the scene). `frame`: the budget's
    /// bytes for the decode and the tensor; `keep_upload`: give the upload back for the
    /// refinement rather than dropping it after the decode.
    async fn regress(
        &self,
        model: &Arc<SceneModel>,
        image: Upload,
        frame: Reservation,
        keep_upload: bool,
        deadline: Instant,
    ) -> Result<Regressed, ServiceError> {
        let scene = model.spec.scene.as_str();
        let place = self.preprocess_gate.enter(scene).await;
        let preprocessor = model.preprocessor.clone();
        // The place, the body and the frame's bytes move into the decode: a dropped
        // JoinHandle does not stop a blocking task, so if the caller goes they are
        // given back when the decode ends, and no more decodes run than places.
        let (input, prep, frame, upload) = tokio::task::spawn_blocking(move || {
            let _place = place;
            let mut input = vec![0f32; preprocessor.output_len()];
            let prepared = preprocessor.prepare(&image.bytes, &mut input);
            let upload = keep_upload.then_some(image);
            prepared.map(|timing| (input, timing, frame, upload))
        })
        .await
        .map_err(|e| ServiceError::Inference(format!("preprocessing task failed: {e}")))??;
        self.metrics.observe_preprocess(scene, prep.decode, prep.transform);

        let (reply, answer) = oneshot::channel();
        self.batcher
            .submit(&model.runner, Job { input, enqueued: Instant::now(), deadline, reply })
            .map_err(|_| ServiceError::ShuttingDown)?;
        let out =
            answer.await.map_err(|_| ServiceError::Inference("the inference worker stopped".into()))?.map_err(|e| {
                match e {
                    InferenceError::DeadlineExceeded => {
                        ServiceError::DeadlineExceeded { timeout: self.config.request_timeout }
                    }
                    InferenceError::Failed(message) => ServiceError::Inference(message),
                }
            })?;
        let mut pose = Pose::from_output(&out.raw.pose, &model.spec.translation);
        let network_pose = pose;
        let confidence = match &model.index {
            Some(index) => {
                let confidence = self.assess(index.clone(), out.raw.descriptor, pose).await?;
                let refused = self.config.refuse_out_of_scene && !confidence.in_scene;
                if refused {
                    self.metrics.observe_confidence(scene, confidence.score, confidence.in_scene, refused);
                    return Err(ServiceError::OutOfScene {
                        scene: scene.to_string(),
                        score: confidence.score,
                        similarity: confidence.nearest.similarity,
                        threshold: index.calibration.threshold,
                    });
                }
                if self.config.fused_pose {
                    pose = pose.with_orientation(confidence.nearest.orientation);
                }
                Some(confidence)
            }
            None => None,
        };
        let (batch_size, queued, inference) = (out.batch_size, out.queued, out.inference);
        Ok(Regressed { pose, network_pose, confidence, batch_size, queued, inference, prep, upload, frame })
    }

    /// The pose's confidence. A search over a large index (~0.5 ms per 10 k frames
    /// here) runs on the blocking pool rather than on an async worker.
    async fn assess(
        &self,
        index: Arc<SceneIndex>,
        descriptor: Vec<f32>,
        pose: Pose,
    ) -> Result<Confidence, ServiceError> {
        let missing = || ServiceError::Inference("the model returned no descriptor for the scene index".into());
        if descriptor.len() != index.dim() {
            return Err(missing());
        }
        let confidence = if index.len() < INLINE_INDEX_FRAMES {
            score::assess(&index, &descriptor, &pose)
        } else {
            tokio::task::spawn_blocking(move || score::assess(&index, &descriptor, &pose))
                .await
                .map_err(|e| ServiceError::Inference(format!("confidence task failed: {e}")))?
        };
        confidence.ok_or_else(missing)
    }

    /// Finishes every queued job, then stops the workers. Blocking.
    ///
    /// (Refinements in progress belong to requests still being answered: the front
    /// ends' drain waits for those.)
    pub fn shutdown(&self) {
        self.batcher.shutdown();
    }
}

/// The network's answer for one frame, before any refinement.
struct Regressed {
    /// The pose to answer (with the nearest training frame's orientation under --fused-pose).
    pose: Pose,
    /// The network's own pose, the refinement's prior.
    network_pose: Pose,
    confidence: Option<Confidence>,
    batch_size: usize,
    queued: Duration,
    inference: Duration,
    prep: PreprocessTiming,
    /// The upload, kept for the refinement.
    upload: Option<Upload>,
    /// The budget's bytes of the frame's decode and tensor.
    frame: Reservation,
}

/// The `outcome` label of the refinement metrics: `refined`, or why the regressed pose was kept.
fn outcome_label(r: &Refinement) -> &'static str {
    match &r.outcome {
        Outcome::Refined { .. } => "refined",
        Outcome::Regressed(why) => why.label(),
    }
}
