//! The HTTP API (see openapi.yaml): axum routes over the shared `AppState`, and the
//! mapping of every error to a status code and a JSON body.

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, FromRequest, MatchedPath, Multipart, Path, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde_json::json;

use crate::auth::AuthError;
use crate::peer_uploads::{PeerAddr, UploadPlace};
use crate::state::{AppState, Readiness};
use crate::upload_rate;
use effloc_core::memory::ByteBudget;
use effloc_core::metrics::{Protocol, NO_SCENE};
use effloc_scenes::repository::ReloadError;
use effloc_service::models::{Audience, ModelList};
use effloc_service::refinement::{RefineMode, RefineRequest};
use effloc_service::{Arrival, ErrorKind, FrameRequest, Served, ServiceError, Upload, UploadError};

/// The HTTP API's description, served at `/openapi.yaml`.
pub const OPENAPI_YAML: &str = include_str!("../../../openapi.yaml");
/// Seconds a client should wait before retrying an overloaded or warming server.
const RETRY_AFTER_SECONDS: &str = "1";

/// An error answer: `{"error": {"code": ..., "message": ...}}`, plus `confidence`
/// when a frame was refused as out of scene.
#[derive(Debug)]
pub struct ApiError {
    status: StatusCode,
    code: &'static str,
    message: String,
    /// An out-of-scene refusal's score, similarity and threshold.
    confidence: Option<serde_json::Value>,
    /// A 503's Retry-After when the service knows it (else `RETRY_AFTER_SECONDS`).
    retry_after: Option<Duration>,
}

impl ApiError {
    fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> ApiError {
        ApiError { status, code, message: message.into(), confidence: None, retry_after: None }
    }

    /// The answer's HTTP status.
    pub fn status(&self) -> StatusCode {
        self.status
    }

    /// A 401 for a missing or wrong token of the route's `flag` (its token file).
    fn unauthorized(error: AuthError, flag: &str) -> ApiError {
        ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", format!("{error} (the {flag}'s)"))
    }
}

/// The HTTP status of each kind of service error: the one place they are mapped.
fn status_of(kind: ErrorKind) -> StatusCode {
    match kind {
        // A request that ran out of time may succeed on a retry: 503 with Retry-After.
        ErrorKind::Unavailable | ErrorKind::DeadlineExceeded => StatusCode::SERVICE_UNAVAILABLE,
        ErrorKind::TooManyRequests => StatusCode::TOO_MANY_REQUESTS,
        ErrorKind::NotFound => StatusCode::NOT_FOUND,
        ErrorKind::BadImage | ErrorKind::BadRequest => StatusCode::BAD_REQUEST,
        ErrorKind::PayloadTooLarge => StatusCode::PAYLOAD_TOO_LARGE,
        ErrorKind::UploadTimeout => StatusCode::REQUEST_TIMEOUT,
        ErrorKind::UnsupportedMediaType => StatusCode::UNSUPPORTED_MEDIA_TYPE,
        ErrorKind::Unprocessable => StatusCode::UNPROCESSABLE_ENTITY,
        ErrorKind::Internal => StatusCode::INTERNAL_SERVER_ERROR,
    }
}

impl From<ServiceError> for ApiError {
    fn from(error: ServiceError) -> ApiError {
        let status = status_of(error.kind());
        let confidence = match &error {
            ServiceError::OutOfScene { score, similarity, threshold, .. } => {
                Some(json!({"score": score, "in_scene": false, "similarity": similarity, "threshold": threshold}))
            }
            _ => None,
        };
        ApiError {
            confidence,
            retry_after: error.retry_after(),
            ..ApiError::new(status, error.reason(), error.to_string())
        }
    }
}

impl From<ReloadError> for ApiError {
    fn from(error: ReloadError) -> ApiError {
        match error {
            ReloadError::Route(route) => ServiceError::Route(route).into(),
            ReloadError::Removed { .. } => ApiError::new(StatusCode::NOT_FOUND, "unknown_scene", error.to_string()),
            ReloadError::Failed { .. } => {
                ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "reload_failed", error.to_string())
            }
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut error = json!({"code": self.code, "message": self.message});
        if let Some(confidence) = self.confidence {
            error["confidence"] = confidence;
        }
        let body = Json(json!({ "error": error }));
        let mut response = (self.status, body).into_response();
        if self.status == StatusCode::SERVICE_UNAVAILABLE || self.status == StatusCode::TOO_MANY_REQUESTS {
            let retry_after = match self.retry_after {
                // Whole seconds, rounded up: a client retrying earlier is refused again.
                Some(after) => HeaderValue::from(after.as_secs_f64().ceil().max(1.0) as u64),
                None => HeaderValue::from_static(RETRY_AFTER_SECONDS),
            };
            response.headers_mut().insert(header::RETRY_AFTER, retry_after);
        }
        if self.status == StatusCode::UNAUTHORIZED {
            response.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        response
    }
}

/// The scene a response came from, for the request counter's `scene` label.
#[derive(Clone)]
struct ServedScene(String);

/// `?refine=true|false` and `?intrinsics=fx,fy,cx,cy`: read before anything is admitted,
/// so a malformed one is refused at once (400) and holds nothing.
fn refine_request(query: Option<&str>) -> Result<RefineRequest, ServiceError> {
    let mut request = RefineRequest::default();
    for pair in query.unwrap_or("").split('&').filter(|p| !p.is_empty()) {
        let (key, value) = pair.split_once('=').unwrap_or((pair, ""));
        let value = percent_decoded(value);
        match key {
            "refine" => {
                request.mode = match value.as_str() {
                    "true" | "1" | "on" => RefineMode::On,
                    "false" | "0" | "off" => RefineMode::Off,
                    other => {
                        let other: String = other.chars().take(40).collect();
                        return Err(ServiceError::InvalidParameter(format!(
                            "refine={other:?}: expected true or false"
                        )));
                    }
                }
            }
            "intrinsics" => {
                request.intrinsics = Some(RefineRequest::parse_intrinsics(&value)?);
            }
            _ => {}
        }
    }
    Ok(request)
}

/// `%2C` -> `,` (clients encode the commas of `intrinsics`); other escapes as they come.
fn percent_decoded(value: &str) -> String {
    let bytes = value.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        let hex = |b: u8| (b as char).to_digit(16).map(|d| d as u8);
        match bytes[i] {
            b'%' if i + 2 < bytes.len() => match (hex(bytes[i + 1]), hex(bytes[i + 2])) {
                (Some(h), Some(l)) => {
                    out.push(h * 16 + l);
                    i += 3;
                    continue;
                }
                _ => out.push(b'%'),
            },
            b'+' => out.push(b' '),
            b => out.push(b),
        }
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// The routes a client calls: relocalization and the model list (behind
/// `--api-token-file`'s token when there is one), probes and the API description;
/// with `separate_admin`, /metrics and the admin routes are left to [`admin_router`].
pub fn router(state: Arc<AppState>, separate_admin: bool) -> Router {
    let body_limit = state.max_body_bytes;
    let api = Router::new()
        .route("/v1/scenes/{scene}/relocalize", post(relocalize_in_scene))
        .route("/v1/relocalize", post(relocalize_in_default))
        // The path fleet backends are told to call: the default scene.
        .route("/relocalize", post(relocalize_in_default))
        .route("/v1/models", if separate_admin { get(public_models) } else { get(models_for_caller) })
        .route_layer(middleware::from_fn_with_state(state.clone(), require_api_token));
    let mut router = api.merge(probes());
    if !separate_admin {
        // On the public port, /metrics is the admin's too when an admin token is set.
        router = router.merge(
            admin_routes().route_layer(middleware::from_fn_with_state(state.clone(), require_admin_token_if_set)),
        );
    }
    router
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn_with_state(state.clone(), count_requests))
        .layer(DefaultBodyLimit::max(body_limit))
        .with_state(state)
}

/// What `--admin-addr` serves: /metrics, the admin routes, the whole model list
/// (behind `--admin-token-file`'s token when there is one: it names files, load errors
/// and metadata) and the probes.
pub fn admin_router(state: Arc<AppState>) -> Router {
    let models_list = Router::new()
        .route("/v1/models", get(admin_models))
        .route_layer(middleware::from_fn_with_state(state.clone(), require_admin_token_if_set));
    admin_routes()
        .merge(probes())
        .merge(models_list)
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn_with_state(state.clone(), count_requests))
        .with_state(state)
}

fn probes() -> Router<Arc<AppState>> {
    Router::new().route("/livez", get(livez)).route("/readyz", get(readyz)).route("/openapi.yaml", get(openapi))
}

fn admin_routes() -> Router<Arc<AppState>> {
    Router::new().route("/metrics", get(metrics)).route("/v1/models/{scene}/reload", post(reload))
}

/// With `--api-token-file`, the API answers 401 (before reading the body) without it.
async fn require_api_token(State(state): State<Arc<AppState>>, request: Request, next: Next) -> Response {
    if let Some(token) = &state.api_token {
        if let Err(error) = token.check(authorization(request.headers())) {
            return closing_connection(ApiError::unauthorized(error, "--api-token-file").into_response());
        }
    }
    next.run(request).await
}

/// With `--admin-token-file`, 401 without its token; without the flag, open.
async fn require_admin_token_if_set(State(state): State<Arc<AppState>>, request: Request, next: Next) -> Response {
    if let Some(token) = &state.admin_token {
        if let Err(error) = token.check(authorization(request.headers())) {
            return ApiError::unauthorized(error, "--admin-token-file").into_response();
        }
    }
    next.run(request).await
}

fn authorization(headers: &HeaderMap) -> Option<&str> {
    headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok())
}

/// Counts every answer by endpoint (the route pattern, so the label stays bounded)
/// and scene (only one that answered, so it is a loaded one).
async fn count_requests(State(state): State<Arc<AppState>>, request: Request, next: Next) -> Response {
    let endpoint = request
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| "unmatched".to_string());
    let started = Instant::now();
    let response = next.run(request).await;
    let scene = response.extensions().get::<ServedScene>().map(|s| s.0.as_str()).unwrap_or(NO_SCENE);
    let relocalization = endpoint.ends_with("relocalize") && response.status() == StatusCode::OK;
    let elapsed = relocalization.then(|| started.elapsed());
    state.metrics.observe_request(Protocol::Http, &endpoint, response.status().as_str(), scene, elapsed);
    response
}

async fn relocalize_in_scene(
    State(state): State<Arc<AppState>>,
    Path(scene): Path<String>,
    request: Request,
) -> Result<Response, ApiError> {
    relocalize(state, Some(scene), request).await
}

async fn relocalize_in_default(State(state): State<Arc<AppState>>, request: Request) -> Result<Response, ApiError> {
    relocalize(state, None, request).await
}

async fn relocalize(state: Arc<AppState>, scene: Option<String>, request: Request) -> Result<Response, ApiError> {
    // Refused before (or while) reading the body: hyper will not reuse this connection,
    // so the answer says so, or a keep-alive client sends its next request into a socket
    // that is closing (seen as IncompleteMessage in the tests).
    let service = match state.service() {
        Ok(service) => service.clone(),
        Err(error) => return Ok(closing_connection(ApiError::from(error).into_response())),
    };
    let refine = match refine_request(request.uri().query()) {
        Ok(refine) => refine,
        Err(error) => return Ok(closing_connection(ApiError::from(error).into_response())),
    };
    // One of the peer's places for uploads arriving, until its image has arrived.
    let place = match state.start_upload(request.extensions().get::<PeerAddr>().copied()) {
        Ok(place) => place,
        Err(error) => return Ok(closing_connection(ApiError::from(error).into_response())),
    };
    let frame = FrameRequest { protocol: Protocol::Http, scene: scene.as_deref(), refine };
    let Served { scene, image_read, result } = service.serve(frame, HttpBody { state: &state, request, place }).await;
    let mut response = match result {
        Ok(answer) => Json(answer).into_response(),
        Err(error) if image_read => ApiError::from(error).into_response(),
        Err(error) => closing_connection(ApiError::from(error).into_response()),
    };
    if let Some(scene) = scene {
        response.extensions_mut().insert(ServedScene(scene));
    }
    Ok(response)
}

/// An HTTP body as the front door reads it: its bytes reserved before it is read (its
/// declared size, or the largest allowed when it declares none), within the client
/// address's share of the bytes arriving and then the budget (over either, refused
/// unread); read no slower than `--min-upload-rate` and within the request timeout, so
/// a client trickling its upload holds neither a connection and a task nor the bytes
/// reserved for it.
struct HttpBody<'a> {
    state: &'a AppState,
    request: Request,
    /// The peer's place for an upload arriving, given back once the image is here.
    place: Option<UploadPlace>,
}

impl Arrival for HttpBody<'_> {
    async fn arrive(self, budget: &ByteBudget) -> Result<Upload, ServiceError> {
        let HttpBody { state, request, mut place } = self;
        let declared = request
            .headers()
            .get(header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok()?.parse::<usize>().ok())
            .unwrap_or(state.max_body_bytes)
            .min(state.max_body_bytes);
        if let Some(place) = place.as_mut() {
            place.set_arriving(declared as u64)?;
        }
        let reservation = budget.try_reserve(declared)?;
        let (parts, body_stream) = request.into_parts();
        let (body_stream, slow) = upload_rate::limit(body_stream, state.upload_rate);
        let request = Request::from_parts(parts, body_stream);
        let image =
            match tokio::time::timeout(state.request_timeout, read_image(state, request, state.max_body_bytes)).await {
                Ok(Ok(image)) => image,
                Ok(Err(error)) => return Err(slow.too_slow().map_or(error, |slow| UploadError::from(slow).into())),
                Err(_) => return Err(UploadError::Timeout { timeout: state.request_timeout }.into()),
            };
        // The image is here: the peer's place goes to its next upload.
        drop(place);
        Ok(Upload::new(image, reservation))
    }
}

fn closing_connection(mut response: Response) -> Response {
    response.headers_mut().insert(header::CONNECTION, HeaderValue::from_static("close"));
    response
}

/// The image is the body (`image/jpeg`, `image/png`, `application/octet-stream`) or
/// the `image` field of a `multipart/form-data` body, of at most `limit` bytes (the
/// router's body limit). Public for the fuzzers.
pub async fn read_image<S: Send + Sync>(state: &S, request: Request, limit: usize) -> Result<Bytes, ServiceError> {
    let body_error = |status: StatusCode, text: String| -> ServiceError {
        if status == StatusCode::PAYLOAD_TOO_LARGE {
            UploadError::TooLarge { size: None, limit }.into()
        } else {
            UploadError::Unreadable(text).into()
        }
    };
    let media_type = media_type(request.headers());
    match media_type.as_deref() {
        Some("image/jpeg" | "image/jpg" | "image/png" | "application/octet-stream") => {
            Bytes::from_request(request, state)
                .await
                .map_err(|rejection| body_error(rejection.status(), rejection.body_text()))
        }
        Some("multipart/form-data") => {
            let mut form = Multipart::from_request(request, state)
                .await
                .map_err(|r| ServiceError::from(UploadError::BadMultipart(r.body_text())))?;
            loop {
                let field = form.next_field().await.map_err(|e| body_error(e.status(), e.body_text()))?;
                let Some(field) = field else { return Err(UploadError::MissingImageField.into()) };
                if field.name() == Some("image") {
                    return field.bytes().await.map_err(|e| body_error(e.status(), e.body_text()));
                }
            }
        }
        other => Err(UploadError::UnsupportedMediaType { given: other.map(String::from) }.into()),
    }
}

fn media_type(headers: &HeaderMap) -> Option<String> {
    let value = headers.get(header::CONTENT_TYPE)?.to_str().ok()?;
    Some(value.split(';').next().unwrap_or("").trim().to_ascii_lowercase())
}

/// The public model list: every scene's name, state and version, and what a client
/// needs to send it frames (the model's identity and preprocessing).
async fn public_models(State(state): State<Arc<AppState>>) -> Json<ModelList> {
    list_models(&state, Audience::Public)
}

/// The operator's model list: the public one plus each scene's file, load error,
/// memory, metadata and scene index.
async fn admin_models(State(state): State<Arc<AppState>>) -> Json<ModelList> {
    list_models(&state, Audience::Operator)
}

/// `/v1/models` on a public port that also serves the admin routes (no `--admin-addr`):
/// the operator's list for a request with the admin token, the public one otherwise.
async fn models_for_caller(State(state): State<Arc<AppState>>, headers: HeaderMap) -> Json<ModelList> {
    let admin = state.admin_token.as_ref().is_some_and(|token| token.check(authorization(&headers)).is_ok());
    list_models(&state, if admin { Audience::Operator } else { Audience::Public })
}

fn list_models(state: &AppState, audience: Audience) -> Json<ModelList> {
    Json(ModelList::of(state.repository(), audience))
}

/// `POST /v1/models/{scene}/reload`: loads the scene's file now, with the admin token.
async fn reload(
    State(state): State<Arc<AppState>>,
    Path(scene): Path<String>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    authorize_admin(&state, &headers)?;
    let outcome = state.repository().reload(&scene).await;
    state.refresh_readiness();
    let mut response = Json(outcome?).into_response();
    response.extensions_mut().insert(ServedScene(scene));
    Ok(response)
}

fn authorize_admin(state: &AppState, headers: &HeaderMap) -> Result<(), ApiError> {
    let Some(token) = &state.admin_token else {
        return Err(ApiError::new(
            StatusCode::FORBIDDEN,
            "admin_disabled",
            "admin routes are disabled; start the server with --admin-token-file",
        ));
    };
    token.check(authorization(headers)).map_err(|error| ApiError::unauthorized(error, "--admin-token-file"))
}

async fn livez() -> Json<serde_json::Value> {
    Json(json!({"status": "alive"}))
}

async fn readyz(State(state): State<Arc<AppState>>) -> Response {
    let readiness = state.readiness();
    let status = if readiness == Readiness::Ready { StatusCode::OK } else { StatusCode::SERVICE_UNAVAILABLE };
    let mut response = (status, Json(json!({"status": readiness}))).into_response();
    if status != StatusCode::OK {
        response.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from_static(RETRY_AFTER_SECONDS));
    }
    response
}

async fn metrics(State(state): State<Arc<AppState>>) -> impl IntoResponse {
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4; charset=utf-8")], state.metrics.render())
}

async fn openapi() -> impl IntoResponse {
    ([(header::CONTENT_TYPE, "application/yaml")], OPENAPI_YAML)
}

async fn not_found() -> ApiError {
    ApiError::new(StatusCode::NOT_FOUND, "not_found", "no such endpoint; see /openapi.yaml")
}

async fn method_not_allowed() -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        "method not allowed on this endpoint; see /openapi.yaml",
    )
}
