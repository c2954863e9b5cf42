//! The relocalization pipeline shared by HTTP and gRPC: admission -> decode and
//! preprocess on the blocking pool -> batcher -> pose. Also the server's readiness.

use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use bytes::Bytes;
use serde::Serialize;
use tokio::sync::{oneshot, watch, Semaphore};

use crate::batcher::{BatchConfig, Batcher, InferenceError, Job};
use crate::decode::ImageLimits;
use crate::metrics::{GaugeGuard, Metrics};
use crate::model::{Engines, ModelSpec};
use crate::pose::Pose;
use crate::preprocess::{PreprocessError, Preprocessor};

#[derive(Debug, Clone, Copy)]
pub struct ServiceConfig {
    pub batch: BatchConfig,
    /// Requests admitted at once (decoding, queued or running); the next is refused.
    pub queue_capacity: usize,
    /// Images decoded and preprocessed in parallel.
    pub preprocess_workers: usize,
    pub request_timeout: Duration,
    pub limits: ImageLimits,
    /// Decode JPEGs at a reduced DCT scale (faster, not bit-exact with the reference).
    pub dct_scaling: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("the model is still loading or warming up; retry shortly")]
    NotReady,
    #[error("the server is shutting down")]
    ShuttingDown,
    #[error("the request queue is full ({capacity} requests); retry shortly")]
    Overloaded { capacity: usize },
    #[error(transparent)]
    Image(#[from] PreprocessError),
    #[error("the request did not finish within {timeout:?}")]
    DeadlineExceeded { timeout: Duration },
    #[error("inference failed: {0}")]
    Inference(String),
}

impl ServiceError {
    /// Machine-readable cause, the same in the HTTP and gRPC APIs.
    pub fn reason(&self) -> &'static str {
        match self {
            ServiceError::NotReady => "not_ready",
            ServiceError::ShuttingDown => "shutting_down",
            ServiceError::Overloaded { .. } => "overloaded",
            ServiceError::DeadlineExceeded { .. } => "deadline_exceeded",
            ServiceError::Inference(_) => "inference_failed",
            ServiceError::Image(e) => match e {
                PreprocessError::Empty => "empty_body",
                PreprocessError::UnsupportedFormat => "unsupported_image_format",
                PreprocessError::Undecodable(_) => "undecodable_image",
                PreprocessError::TooSmall { .. } => "image_too_small",
                PreprocessError::TooManyPixels { .. } => "image_too_large",
            },
        }
    }
}

/// Milliseconds spent in each stage of one request.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Timing {
    pub decode_ms: f64,
    pub preprocess_ms: f64,
    pub queue_ms: f64,
    pub inference_ms: f64,
    pub total_ms: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Relocalization {
    pub pose: Pose,
    /// Images in the batch this one ran in.
    pub batch_size: usize,
    pub timing: Timing,
}

pub struct Relocalizer {
    preprocessor: Preprocessor,
    batcher: Batcher,
    admission: Arc<Semaphore>,
    preprocess_slots: Arc<Semaphore>,
    config: ServiceConfig,
    spec: Arc<ModelSpec>,
    metrics: Arc<Metrics>,
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

impl Relocalizer {
    /// `spec` is the engines' model (the front ends share the same `Arc`).
    pub fn start(engines: Engines, spec: Arc<ModelSpec>, config: ServiceConfig, metrics: Arc<Metrics>) -> Relocalizer {
        metrics.set_admission_capacity(config.queue_capacity);
        Relocalizer {
            preprocessor: Preprocessor::new(&spec, config.limits).with_dct_scaling(config.dct_scaling),
            batcher: Batcher::start(engines, config.batch, metrics.clone()),
            admission: Arc::new(Semaphore::new(config.queue_capacity)),
            preprocess_slots: Arc::new(Semaphore::new(config.preprocess_workers.max(1))),
            config,
            spec,
            metrics,
        }
    }

    pub fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    /// One image in, one pose out. Dropping the future (client gone) releases its
    /// place at once, and the batcher skips the job if it is still queued.
    pub async fn relocalize(&self, image: Bytes) -> Result<Relocalization, ServiceError> {
        let arrived = Instant::now();
        let _admitted = self
            .admission
            .clone()
            .try_acquire_owned()
            .map_err(|_| ServiceError::Overloaded { capacity: self.config.queue_capacity })?;
        let _counted = GaugeGuard::new(self.metrics.admitted().clone());
        let timeout = self.config.request_timeout;
        let deadline = arrived + timeout;
        tokio::time::timeout_at(deadline.into(), self.run(image, arrived, deadline))
            .await
            .map_err(|_| ServiceError::DeadlineExceeded { timeout })?
    }

    async fn run(&self, image: Bytes, arrived: Instant, deadline: Instant) -> Result<Relocalization, ServiceError> {
        let slot = self.preprocess_slots.acquire().await.map_err(|_| ServiceError::ShuttingDown)?;
        let preprocessor = self.preprocessor.clone();
        let (input, prep) = tokio::task::spawn_blocking(move || {
            let mut input = vec![0f32; preprocessor.output_len()];
            preprocessor.prepare(&image, &mut input).map(|timing| (input, timing))
        })
        .await
        .map_err(|e| ServiceError::Inference(format!("preprocessing task failed: {e}")))??;
        drop(slot);
        self.metrics.observe_preprocess(prep.decode, prep.transform);

        let (reply, answer) = oneshot::channel();
        self.batcher
            .submit(Job { input, enqueued: Instant::now(), deadline, reply })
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
        Ok(Relocalization {
            pose: Pose::from_output(&out.raw, &self.spec.translation),
            batch_size: out.batch_size,
            timing: Timing {
                decode_ms: ms(prep.decode),
                preprocess_ms: ms(prep.transform),
                queue_ms: ms(out.queued),
                inference_ms: ms(out.inference),
                total_ms: ms(arrived.elapsed()),
            },
        })
    }

    /// Finishes every queued job, then stops the workers. Blocking.
    pub fn shutdown(&self) {
        self.batcher.shutdown();
    }
}

/// What both front ends share: the model's description, the metrics, and the
/// service once it is warm. Live from the start; ready once the service is set.
pub struct AppState {
    pub spec: Arc<ModelSpec>,
    pub metrics: Arc<Metrics>,
    pub max_body_bytes: usize,
    /// Also bounds how long a client may take to send its image.
    pub request_timeout: Duration,
    service: OnceLock<Arc<Relocalizer>>,
    readiness: watch::Sender<Readiness>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Readiness {
    WarmingUp,
    Ready,
    ShuttingDown,
}

impl AppState {
    pub fn new(
        spec: Arc<ModelSpec>,
        metrics: Arc<Metrics>,
        max_body_bytes: usize,
        request_timeout: Duration,
    ) -> AppState {
        metrics.set_model(&spec);
        metrics.set_ready(false);
        let (readiness, _) = watch::channel(Readiness::WarmingUp);
        AppState { spec, metrics, max_body_bytes, request_timeout, service: OnceLock::new(), readiness }
    }

    pub fn set_ready(&self, service: Arc<Relocalizer>) {
        let _ = self.service.set(service);
        let became_ready = self.readiness.send_if_modified(|r| {
            let was_warming = *r == Readiness::WarmingUp;
            if was_warming {
                *r = Readiness::Ready;
            }
            was_warming
        });
        self.metrics.set_ready(became_ready);
    }

    /// From now on new requests are refused and probes say so; accepted ones finish.
    pub fn begin_shutdown(&self) {
        self.readiness.send_replace(Readiness::ShuttingDown);
        self.metrics.set_ready(false);
    }

    pub fn readiness(&self) -> Readiness {
        *self.readiness.borrow()
    }

    /// Follows readiness changes (the gRPC health service does).
    pub fn watch_readiness(&self) -> watch::Receiver<Readiness> {
        self.readiness.subscribe()
    }

    pub fn service(&self) -> Result<&Arc<Relocalizer>, ServiceError> {
        match self.readiness() {
            Readiness::Ready => Ok(self.service.get().expect("ready implies a service")),
            Readiness::WarmingUp => Err(ServiceError::NotReady),
            Readiness::ShuttingDown => Err(ServiceError::ShuttingDown),
        }
    }

    /// The running service, whatever the readiness (for draining at shutdown).
    pub fn running_service(&self) -> Option<&Arc<Relocalizer>> {
        self.service.get()
    }
}
