//! The gRPC API (proto/effloc.proto): tonic over the same `AppState` and batcher as
//! HTTP, plus grpc.health.v1 (following readiness) and, with --grpc-reflection, server
//! reflection; served by the accept loop every listener shares (connections.rs).

use std::convert::Infallible;
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use bytes::Bytes;
use futures::{Stream, StreamExt};
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tonic::codegen::http;
use tonic::service::interceptor::InterceptedService;
use tonic::service::Routes;
use tonic::{Code, Request, Response, Status, Streaming};

use crate::connections::{self, ConnectionDraining, ConnectionLimits, Protocols};
use crate::grpc_budget::{BudgetedMessages, QueueAhead, Reservations};
use crate::grpc_metrics::{code_label, count_call, count_frame, CallCount, ServedScene, METHODS};
use crate::peer_uploads::PeerAddr;
use crate::scene_header::scene_header;
use crate::state::{AppState, Readiness};
use effloc_confidence::Confidence;
use effloc_core::memory::{ByteBudget, Reservation};
use effloc_core::metrics::Protocol;
use effloc_core::pose::Quaternion;
use effloc_engine::model::ModelDescription;
use effloc_scenes::repository::RouteError;
use effloc_service::models::{Audience, ModelList, SceneListing};
use effloc_service::refinement::{RefineMode, RefineRequest};
use effloc_service::routing::{routed_scene, SCENE_HEADER};
use effloc_service::{
    Answer, Arrival, ErrorKind, FrameRequest, ModelRef, RefinementReport, Served, ServiceError, Upload, UploadError,
};

/// The messages and services of proto/effloc.proto, as tonic generates them (the
/// proto's comments document them).
#[allow(missing_docs)]
pub mod pb {
    tonic::include_proto!("effloc.v1");
    pub(crate) const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("effloc_descriptor");
}

use pb::relocalizer_server::{Relocalizer, RelocalizerServer};

/// Frames of one stream in flight at once: enough for them to batch together.
const STREAM_CONCURRENCY: usize = 8;
/// Headroom over --max-body-bytes for the rest of the message, so an oversized
/// image reaches our own check (RESOURCE_EXHAUSTED) rather than tonic's (OUT_OF_RANGE).
const MESSAGE_OVERHEAD: usize = 64 * 1024;

/// The gRPC status code of each kind of service error: the one place they are mapped.
fn code_of(kind: ErrorKind) -> Code {
    match kind {
        ErrorKind::Unavailable => Code::Unavailable,
        ErrorKind::TooManyRequests => Code::ResourceExhausted,
        ErrorKind::DeadlineExceeded => Code::DeadlineExceeded,
        ErrorKind::NotFound => Code::NotFound,
        ErrorKind::BadImage | ErrorKind::Unprocessable | ErrorKind::BadRequest | ErrorKind::UnsupportedMediaType => {
            Code::InvalidArgument
        }
        // Over --max-body-bytes: what tonic's own message limit answers too.
        ErrorKind::PayloadTooLarge => Code::ResourceExhausted,
        ErrorKind::UploadTimeout => Code::DeadlineExceeded,
        ErrorKind::Internal => Code::Internal,
    }
}

/// A failure of one frame, before or inside the pipeline.
pub(crate) struct FrameFailure {
    code: Code,
    reason: &'static str,
    message: String,
    /// When the service knows how long a retry should wait.
    retry_after: Option<Duration>,
}

impl From<ServiceError> for FrameFailure {
    fn from(error: ServiceError) -> Self {
        let retry_after = error.retry_after();
        FrameFailure { code: code_of(error.kind()), reason: error.reason(), message: error.to_string(), retry_after }
    }
}

/// The metadata key of gRPC's retry pushback (gRFC A6): milliseconds a client's
/// retry policy waits before it tries again.
const RETRY_PUSHBACK: &str = "grpc-retry-pushback-ms";

impl From<FrameFailure> for Status {
    fn from(f: FrameFailure) -> Status {
        let mut status = Status::new(f.code, format!("{}: {}", f.reason, f.message));
        if let Some(after) = f.retry_after {
            let millis = (after.as_secs_f64() * 1000.0).ceil() as u64;
            status.metadata_mut().insert(RETRY_PUSHBACK, millis.into());
        }
        status
    }
}

/// The `effloc.v1.Relocalizer` service: every call through the service's front door.
pub struct RelocalizerService {
    state: Arc<AppState>,
}

impl RelocalizerService {
    /// One frame; `header` is the call's `x-effloc-scene` metadata, if it has one.
    /// Returns the scene that served it (a known one, for the metrics) and its answer.
    async fn relocalize_frame(
        &self,
        mut request: pb::RelocalizeRequest,
        reserved: Option<Reservation>,
        header: Option<&str>,
    ) -> (Option<String>, Result<pb::RelocalizeResponse, FrameFailure>) {
        let (served, result) = match self.serve_frame(&mut request, reserved, header).await {
            Ok(Served { scene, result, .. }) => (scene, result),
            Err(error) => (None, Err(error)),
        };
        (served, result.map(|answer| to_response(request.frame_id, answer)).map_err(FrameFailure::from))
    }

    /// The frame through the front door, once its scene and parameters are readable.
    async fn serve_frame(
        &self,
        request: &mut pb::RelocalizeRequest,
        reserved: Option<Reservation>,
        header: Option<&str>,
    ) -> Result<Served, ServiceError> {
        let scene = routed_scene(header, &request.scene)?;
        let refine = refine_request(request)?;
        let service = self.state.service()?.clone();
        let frame = FrameRequest { protocol: Protocol::Grpc, scene, refine };
        // The image moves into the pipeline (no copy); the rest of the message stays.
        let image = std::mem::take(&mut request.image).into();
        let message = GrpcMessage { image, reserved, limit: self.state.max_body_bytes };
        Ok(service.serve(frame, message).await)
    }
}

/// A gRPC message as the front door reads it: whole already (tonic buffered it), its
/// bytes reserved at its prefix before that (`grpc_budget`); a message that came
/// otherwise (none here) is counted from now on.
struct GrpcMessage {
    image: Bytes,
    reserved: Option<Reservation>,
    /// `--max-body-bytes`: tonic's own limit has headroom for the rest of the message.
    limit: usize,
}

impl Arrival for GrpcMessage {
    async fn arrive(self, budget: &ByteBudget) -> Result<Upload, ServiceError> {
        let GrpcMessage { image, reserved, limit } = self;
        if image.len() > limit {
            return Err(UploadError::TooLarge { size: Some(image.len()), limit }.into());
        }
        let reservation = match reserved {
            Some(reservation) => reservation,
            None => budget.try_reserve(image.len())?,
        };
        Ok(Upload::new(image, reservation))
    }
}

/// The request's refinement choice and camera, checked before it is admitted.
fn refine_request(request: &pb::RelocalizeRequest) -> Result<RefineRequest, ServiceError> {
    let mode = match pb::RefineMode::try_from(request.refine) {
        Ok(pb::RefineMode::RefineOn) => RefineMode::On,
        Ok(pb::RefineMode::RefineOff) => RefineMode::Off,
        // An unknown value from a newer client: the server's default.
        _ => RefineMode::SceneDefault,
    };
    let intrinsics = match &request.intrinsics {
        Some(k) => Some(RefineRequest::parse_intrinsics(&format!("{},{},{},{}", k.fx, k.fy, k.cx, k.cy))?),
        None => None,
    };
    Ok(RefineRequest { mode, intrinsics })
}

fn model_ref(model: ModelRef) -> pb::ModelRef {
    let ModelRef { name, variant, scene, trained, precision, version } = model;
    pb::ModelRef { name, variant, scene, trained, version, precision }
}

/// A model's description under the proto's names (the public port's: the operator's
/// fields, 7-10, stay empty, as HTTP's public list leaves them out).
fn model_info(model: ModelDescription, version: &str) -> pb::ModelInfo {
    let ModelDescription { name, variant, scene, trained, precision, input, preprocessing, internals } = model;
    let reference = ModelRef { name, variant, scene, trained, precision, version: version.to_string() };
    let mut info = pb::ModelInfo {
        model: Some(model_ref(reference)),
        input_size: input.size,
        resize: preprocessing.resize,
        crop: preprocessing.crop,
        mean: preprocessing.mean.to_vec(),
        std: preprocessing.std.to_vec(),
        ..Default::default()
    };
    if let Some(internals) = internals {
        info.translation_mean = internals.translation.mean.to_vec();
        info.translation_std = internals.translation.std.to_vec();
        info.output_layout = internals.output.layout.unwrap_or_default();
        info.metadata = internals.metadata.into_iter().collect();
    }
    info
}

/// A scene's listing under the proto's names (fields 4, 6 and 7 are the operator's).
fn scene_status(listing: SceneListing) -> pb::SceneStatus {
    let SceneListing { model, scene, state, default, version, operator } = listing;
    let version = version.unwrap_or_default();
    let mut status = pb::SceneStatus {
        scene,
        state: serde_json::to_value(state).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default(),
        default,
        model: model.map(|model| model_info(model, &version)),
        version,
        ..Default::default()
    };
    if let Some(operator) = operator {
        status.path = operator.path.display().to_string();
        status.memory_bytes = operator.memory_bytes.unwrap_or_default();
        status.error = operator.error.unwrap_or_default();
    }
    status
}

/// The answer, field by field under the proto's names.
fn to_response(frame_id: String, answer: Answer) -> pb::RelocalizeResponse {
    let Answer {
        position,
        orientation,
        log_quaternion: [lx, ly, lz],
        pose_source,
        regressed,
        refinement,
        confidence,
        model,
        batch_size,
        timing,
    } = answer;
    pb::RelocalizeResponse {
        frame_id,
        position: Some(self::position(position)),
        orientation: Some(quaternion(orientation)),
        log_quaternion: Some(pb::LogQuaternion { x: lx, y: ly, z: lz }),
        model: Some(model_ref(model)),
        batch_size: batch_size as u32,
        timing: Some(pb::Timing {
            decode_ms: timing.decode_ms,
            preprocess_ms: timing.preprocess_ms,
            queue_ms: timing.queue_ms,
            inference_ms: timing.inference_ms,
            total_ms: timing.total_ms,
            load_ms: timing.load_ms,
            refine_ms: timing.refine_ms,
        }),
        error: None,
        confidence: confidence.as_ref().map(self::confidence),
        pose_source: pose_source.label().to_string(),
        refinement: refinement.map(self::refinement),
        regressed_position: regressed.map(|p| self::position(p.position)),
        regressed_orientation: regressed.map(|p| quaternion(p.orientation)),
    }
}

fn position([x, y, z]: [f64; 3]) -> pb::Position {
    pb::Position { x, y, z }
}

fn quaternion(q: Quaternion) -> pb::Quaternion {
    pb::Quaternion { w: q.w, x: q.x, y: q.y, z: q.z }
}

/// Absent numbers are 0 (proto3 scalars); `reason` is empty for a refined pose.
fn refinement(r: RefinementReport) -> pb::Refinement {
    pb::Refinement {
        reason: r.reason.unwrap_or_default().to_string(),
        matches: r.matches as u32,
        inliers: r.inliers as u32,
        reprojection_error_px: r.reprojection_error_px.unwrap_or(0.0),
        frames: r.frames,
        elapsed_ms: r.elapsed_ms,
        uncertainty: r.uncertainty.map(|u| pb::Uncertainty { position_m: u.position_m, rotation_deg: u.rotation_deg }),
        focal_ratio: r.focal_ratio.unwrap_or(0.0),
        plane_share: r.plane_share.unwrap_or(0.0),
        coverage: r.coverage.unwrap_or(0.0),
        view_agreement: r.view_agreement,
    }
}

fn confidence(c: &Confidence) -> pb::Confidence {
    pb::Confidence {
        score: c.score,
        in_scene: c.in_scene,
        expected_error: c
            .expected_error
            .map(|e| pb::ExpectedError { position_m: e.position_m, rotation_deg: e.rotation_deg }),
        basis: c.basis.label().to_string(),
        nearest: Some(pb::NearestFrame {
            name: c.nearest.name.clone(),
            similarity: c.nearest.similarity,
            position: Some(position(c.nearest.position)),
            orientation: Some(quaternion(c.nearest.orientation)),
        }),
    }
}

type ResponseStream = Pin<Box<dyn Stream<Item = Result<pb::RelocalizeResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Relocalizer for RelocalizerService {
    async fn relocalize(
        &self,
        request: Request<pb::RelocalizeRequest>,
    ) -> Result<Response<pb::RelocalizeResponse>, Status> {
        let header = scene_header(request.metadata()).map_err(|e| FrameFailure::from(ServiceError::from(e)))?;
        let reserved = request.extensions().get::<Reservations>().and_then(Reservations::take);
        let served = request.extensions().get::<ServedScene>().cloned().unwrap_or_default();
        let frame = request.into_inner();
        let (scene, answer) = self.relocalize_frame(frame, reserved, header.as_deref()).await;
        if let Some(scene) = &scene {
            served.record(scene);
        }
        Ok(Response::new(answer?))
    }

    type RelocalizeStreamStream = ResponseStream;

    async fn relocalize_stream(
        &self,
        request: Request<Streaming<pb::RelocalizeRequest>>,
    ) -> Result<Response<Self::RelocalizeStreamStream>, Status> {
        let service = Arc::new(RelocalizerService { state: self.state.clone() });
        let metrics = self.state.metrics.clone();
        // The stream's scene header holds for each of its frames.
        let header: Option<Arc<str>> =
            scene_header(request.metadata()).map_err(|e| FrameFailure::from(ServiceError::from(e)))?.map(Into::into);
        // When its connection starts to close (shutdown, idle, max age) a stream stops
        // taking frames, answers the ones it took, and ends: a camera that streams
        // forever must hold neither the server nor its connection. A stream whose next
        // frame does not arrive whole within --request-timeout-ms is ended too
        // (DEADLINE_EXCEEDED): a stalled message would hold its buffer.
        // `buffered` runs up to STREAM_CONCURRENCY frames at once (so they batch)
        // and yields their answers in the order the frames came in.
        let draining = match request.extensions().get::<ConnectionDraining>() {
            Some(ConnectionDraining(token)) => token.clone(),
            None => CancellationToken::new(),
        };
        let gap = self.state.request_timeout;
        let reservations = request.extensions().get::<Reservations>().cloned().unwrap_or_default();
        let frames = tokio_stream::StreamExt::timeout(request.into_inner().take_until(draining.cancelled_owned()), gap);
        let frames = frames.scan(false, move |ended, frame| {
            let next = match frame {
                _ if *ended => None,
                Ok(frame) => Some(frame),
                Err(_) => {
                    *ended = true;
                    Some(Err(FrameFailure::from(ServiceError::from(UploadError::StreamStalled { gap })).into()))
                }
            };
            std::future::ready(next)
        });
        let responses = frames
            .map(move |frame| {
                let (service, metrics) = (service.clone(), metrics.clone());
                let header = header.clone();
                // Here, in the frames' order (the futures below run out of order).
                let reserved = frame.as_ref().ok().and_then(|_| reservations.take());
                async move {
                    // Each frame is counted as a relocalization of its own; one refused
                    // before it arrived whole ends the stream with its status.
                    let frame = frame.inspect_err(|status| count_frame(&metrics, status.code(), None, None))?;
                    let frame_id = frame.frame_id.clone();
                    let started = Instant::now();
                    let (scene, answer) = service.relocalize_frame(frame, reserved, header.as_deref()).await;
                    let code = answer.as_ref().map_or_else(|f| f.code, |_| Code::Ok);
                    count_frame(&metrics, code, scene.as_deref(), Some(started.elapsed()));
                    Ok(match answer {
                        Ok(response) => response,
                        Err(f) => pb::RelocalizeResponse {
                            frame_id,
                            error: Some(pb::FrameError {
                                code: code_label(f.code).into(),
                                reason: f.reason.into(),
                                message: f.message,
                            }),
                            ..Default::default()
                        },
                    })
                }
            })
            .buffered(STREAM_CONCURRENCY);
        Ok(Response::new(Box::pin(responses)))
    }

    async fn get_model(&self, request: Request<pb::GetModelRequest>) -> Result<Response<pb::ModelInfo>, Status> {
        let served = request.extensions().get::<ServedScene>().cloned().unwrap_or_default();
        let scene = request.into_inner().scene;
        let scene = (!scene.is_empty()).then_some(scene.as_str());
        let models = ModelList::of(self.state.repository(), Audience::Public).models;
        let serving = |s: &SceneListing| s.model.is_some();
        let found = match scene {
            Some(name) => models.into_iter().find(|s| s.scene == name && serving(s)),
            None => models.into_iter().find(|s| s.default && serving(s)),
        };
        let Some(SceneListing { model: Some(model), scene, version, .. }) = found else {
            let error = match self.state.repository().scene_name(scene) {
                Err(route) => ServiceError::Route(route),
                // Known but not resident: it loads on its first relocalization.
                Ok(scene) => ServiceError::Route(RouteError::Loading { scene }),
            };
            return Err(FrameFailure::from(error).into());
        };
        served.record(&scene);
        Ok(Response::new(model_info(model, version.as_deref().unwrap_or_default())))
    }

    async fn list_models(&self, _: Request<pb::ListModelsRequest>) -> Result<Response<pb::ListModelsResponse>, Status> {
        let ModelList { default_scene, models } = ModelList::of(self.state.repository(), Audience::Public);
        Ok(Response::new(pb::ListModelsResponse {
            scenes: models.into_iter().map(scene_status).collect(),
            default_scene: default_scene.unwrap_or_default(),
        }))
    }
}

/// The longest a unary call may take beyond --request-timeout-ms before the call
/// itself is ended: the pipeline's own deadline (which counts from the message's
/// arrival and labels the answer with its scene) fires first; this one ends a call
/// whose message never finishes arriving.
const RECEIVE_MARGIN: Duration = Duration::from_millis(250);

/// Serves until `stop` is cancelled, then finishes the calls in progress.
pub async fn serve(
    listener: TcpListener,
    state: Arc<AppState>,
    limits: ConnectionLimits,
    reflection: bool,
    stop: CancellationToken,
) -> anyhow::Result<()> {
    let (health, health_service) = tonic_health::server::health_reporter();
    let limit = state.max_body_bytes + MESSAGE_OVERHEAD;
    let relocalizer = RelocalizerServer::new(RelocalizerService { state: state.clone() })
        .max_decoding_message_size(limit)
        .max_encoding_message_size(limit);
    // With --api-token-file every Relocalizer call needs `authorization: Bearer <token>`
    // metadata; health (and reflection, when enabled) stay open.
    let token = state.api_token.clone();
    let relocalizer = InterceptedService::new(relocalizer, move |request: Request<()>| match &token {
        None => Ok(request),
        Some(token) => {
            let given = request.metadata().get("authorization").and_then(|v| v.to_str().ok());
            match token.check(given) {
                Ok(()) => Ok(request),
                Err(error) => Err(Status::unauthenticated(format!("unauthorized: {error} (the --api-token-file's)"))),
            }
        }
    });
    let mut routes = Routes::new(health_service).add_service(relocalizer);
    if reflection {
        let reflection = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .build_v1()?;
        routes = routes.add_service(reflection);
    }

    // Health follows readiness: NOT_SERVING while warming up and once shutting down.
    let mut readiness = state.watch_readiness();
    tokio::spawn(async move {
        loop {
            let status = if *readiness.borrow_and_update() == Readiness::Ready {
                tonic_health::ServingStatus::Serving
            } else {
                tonic_health::ServingStatus::NotServing
            };
            health.set_service_status("", status).await;
            health.set_service_status("effloc.v1.Relocalizer", status).await;
            if readiness.changed().await.is_err() {
                break;
            }
        }
    });

    let metrics = state.metrics.clone();
    let calls = Calls { routes: routes.prepare(), deadline: state.request_timeout + RECEIVE_MARGIN, state };
    let closes: connections::CloseCounter = Arc::new(move |why| metrics.connection_closed("grpc", why.label()));
    connections::serve(listener, calls, Protocols::Http2, limits, closes, stop).await?;
    Ok(())
}

/// The queue a unary call will be admitted to, when its headers say which before its
/// message does: the `x-effloc-scene` metadata, or the only scene there is (a message
/// naming another would be refused anyway). `None` otherwise (the message decides).
fn queue_ahead(state: &AppState, headers: &http::HeaderMap) -> Option<QueueAhead> {
    let repository = state.repository();
    let scene = match headers.get(SCENE_HEADER) {
        Some(value) => value.to_str().ok().filter(|s| !s.is_empty())?.to_string(),
        None => repository.only_scene()?,
    };
    let (admission, capacity) = repository.queue_of(&scene)?;
    Some(QueueAhead { scene, admission, capacity })
}

/// Every gRPC call, each bounded by a deadline from its start (a unary call whose
/// message stalls half-sent is ended, DEADLINE_EXCEEDED, rather than held) and each
/// of ours counted by its answer (`grpc_metrics`).
#[derive(Clone)]
struct Calls {
    routes: Routes,
    deadline: Duration,
    state: Arc<AppState>,
}

impl hyper::service::Service<http::Request<hyper::body::Incoming>> for Calls {
    type Response = http::Response<tonic::body::Body>;
    type Error = Infallible;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Infallible>> + Send>>;

    fn call(&self, request: http::Request<hyper::body::Incoming>) -> Self::Future {
        let method = (request.uri().path().strip_prefix("/effloc.v1.Relocalizer/"))
            .and_then(|m| METHODS.into_iter().find(|known| *known == m));
        let (deadline, state) = (self.deadline, self.state.clone());
        let served = ServedScene::default();
        let count = method.map(|m| CallCount::new(m, served.clone(), Instant::now(), state.metrics.clone()));
        let counted = move |response| match count {
            Some(count) => count_call(count, response),
            None => response,
        };
        // A relocalization is an upload: one of its peer's places, or refused unread.
        let place = match method {
            Some("Relocalize" | "RelocalizeStream") => {
                match state.start_upload(request.extensions().get::<PeerAddr>().copied()) {
                    Ok(place) => place,
                    Err(error) => {
                        let response = counted(Status::from(FrameFailure::from(error)).into_http());
                        return Box::pin(async move { Ok(response) });
                    }
                }
            }
            _ => None,
        };
        // Every message paid for at its prefix, before tonic buffers it.
        let (parts, body) = request.into_parts();
        let reservations = Reservations::default();
        let budget = state.running_service().budget().clone();
        let limit = state.max_body_bytes + MESSAGE_OVERHEAD;
        let queue = if method == Some("Relocalize") { queue_ahead(&state, &parts.headers) } else { None };
        let body = BudgetedMessages::new(body, budget, limit, reservations.clone(), state.upload_rate)
            .with_queue(queue)
            .holding(place);
        let mut request = http::Request::from_parts(parts, body);
        request.extensions_mut().insert(reservations);
        request.extensions_mut().insert(served);
        let call = tonic::codegen::Service::call(&mut self.routes.clone(), request);
        Box::pin(async move {
            let response = match tokio::time::timeout(deadline, call).await {
                Ok(Ok(response)) => response,
                Ok(Err(never)) => match never {},
                Err(_) => {
                    // The pipeline's own deadline fires first: what is left is a
                    // message that never arrived whole.
                    let failure = FrameFailure::from(ServiceError::from(UploadError::Timeout { timeout: deadline }));
                    Status::from(failure).into_http()
                }
            };
            Ok(counted(response))
        })
    }
}
