//! The HTTP API (see openapi.yaml): axum routes over the shared `AppState`, and the
//! mapping of every error to a status code and a JSON body.

use std::sync::Arc;
use std::time::Instant;

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, FromRequest, MatchedPath, Multipart, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Serialize;
use serde_json::json;

use crate::metrics::{GaugeGuard, Protocol};
use crate::model::ModelSpec;
use crate::pose::{Pose, Quaternion};
use crate::preprocess::PreprocessError;
use crate::service::{AppState, Readiness, Relocalization, ServiceError, Timing};

pub const OPENAPI_YAML: &str = include_str!("../openapi.yaml");
/// Seconds a client should wait before retrying an overloaded or warming server.
const RETRY_AFTER_SECONDS: &str = "1";

/// An error answer: `{"error": {"code": ..., "message": ...}}`.
#[derive(Debug)]
pub struct ApiError {
    status: StatusCode,
    code: &'static str,
    message: String,
}

impl ApiError {
    fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> ApiError {
        ApiError { status, code, message: message.into() }
    }
}

impl From<ServiceError> for ApiError {
    fn from(error: ServiceError) -> ApiError {
        let status = match &error {
            ServiceError::NotReady
            | ServiceError::ShuttingDown
            | ServiceError::Overloaded { .. }
            | ServiceError::DeadlineExceeded { .. } => StatusCode::SERVICE_UNAVAILABLE,
            ServiceError::Inference(_) => StatusCode::INTERNAL_SERVER_ERROR,
            ServiceError::Image(PreprocessError::TooSmall { .. } | PreprocessError::TooManyPixels { .. }) => {
                StatusCode::UNPROCESSABLE_ENTITY
            }
            ServiceError::Image(_) => StatusCode::BAD_REQUEST,
        };
        ApiError::new(status, error.reason(), error.to_string())
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = Json(json!({"error": {"code": self.code, "message": self.message}}));
        let mut response = (self.status, body).into_response();
        if self.status == StatusCode::SERVICE_UNAVAILABLE {
            response.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from_static(RETRY_AFTER_SECONDS));
        }
        response
    }
}

#[derive(Serialize)]
struct ModelRef<'a> {
    name: &'a str,
    variant: &'a str,
    scene: &'a str,
    trained: bool,
}

impl<'a> From<&'a ModelSpec> for ModelRef<'a> {
    fn from(spec: &'a ModelSpec) -> Self {
        ModelRef { name: &spec.name, variant: &spec.variant, scene: &spec.scene, trained: spec.trained }
    }
}

#[derive(Serialize)]
struct RelocalizeResponse<'a> {
    position: [f64; 3],
    orientation: Quaternion,
    log_quaternion: [f64; 3],
    model: ModelRef<'a>,
    batch_size: usize,
    timing: Timing,
}

pub fn router(state: Arc<AppState>) -> Router {
    let body_limit = state.max_body_bytes;
    Router::new()
        .route("/v1/relocalize", post(relocalize))
        .route("/v1/models", get(models))
        .route("/livez", get(livez))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/openapi.yaml", get(openapi))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn_with_state(state.clone(), count_requests))
        .layer(DefaultBodyLimit::max(body_limit))
        .with_state(state)
}

/// Counts every answer by endpoint (the route pattern, so the label stays bounded).
async fn count_requests(State(state): State<Arc<AppState>>, request: Request, next: Next) -> Response {
    let endpoint = request
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| "unmatched".to_string());
    let started = Instant::now();
    let response = next.run(request).await;
    let elapsed = (endpoint == "/v1/relocalize").then(|| started.elapsed());
    state.metrics.observe_request(Protocol::Http, &endpoint, response.status().as_str(), elapsed);
    response
}

async fn relocalize(State(state): State<Arc<AppState>>, request: Request) -> Result<Response, ApiError> {
    // Refused before (or while) reading the body: hyper will not reuse this connection,
    // so the answer says so, or a keep-alive client sends its next request into a socket
    // that is closing (seen as IncompleteMessage in the tests).
    let service = match state.service() {
        Ok(service) => service.clone(),
        Err(error) => return Ok(closing_connection(ApiError::from(error).into_response())),
    };
    let _in_flight = GaugeGuard::new(state.metrics.in_flight(Protocol::Http));
    // A client trickling its upload must not hold a connection and a task forever.
    let image = match tokio::time::timeout(state.request_timeout, read_image(&state, request)).await {
        Ok(Ok(image)) => image,
        Ok(Err(error)) => return Ok(closing_connection(error.into_response())),
        Err(_) => {
            let error = ApiError::new(
                StatusCode::REQUEST_TIMEOUT,
                "body_timeout",
                format!("the image did not arrive within {:?}", state.request_timeout),
            );
            return Ok(closing_connection(error.into_response()));
        }
    };
    let result = service.relocalize(image).await?;
    Ok(Json(to_response(&result, service.spec())).into_response())
}

fn closing_connection(mut response: Response) -> Response {
    response.headers_mut().insert(header::CONNECTION, HeaderValue::from_static("close"));
    response
}

fn to_response<'a>(result: &Relocalization, spec: &'a ModelSpec) -> RelocalizeResponse<'a> {
    let Pose { position, orientation, log_quaternion } = result.pose;
    RelocalizeResponse {
        position,
        orientation,
        log_quaternion,
        model: spec.into(),
        batch_size: result.batch_size,
        timing: result.timing,
    }
}

/// The image is the body (`image/jpeg`, `image/png`, `application/octet-stream`) or
/// the `image` field of a `multipart/form-data` body.
async fn read_image(state: &Arc<AppState>, request: Request) -> Result<Bytes, ApiError> {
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
                .map_err(|r| ApiError::new(StatusCode::BAD_REQUEST, "bad_multipart", r.body_text()))?;
            loop {
                let field = form.next_field().await.map_err(|e| body_error(e.status(), e.body_text()))?;
                let Some(field) = field else {
                    return Err(ApiError::new(
                        StatusCode::BAD_REQUEST,
                        "missing_image_field",
                        "multipart body has no field named `image`",
                    ));
                };
                if field.name() == Some("image") {
                    return field.bytes().await.map_err(|e| body_error(e.status(), e.body_text()));
                }
            }
        }
        Some(other) => Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            format!("Content-Type {other} is not supported; send image/jpeg, image/png or multipart/form-data"),
        )),
        None => Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            "missing Content-Type; send image/jpeg, image/png or multipart/form-data",
        )),
    }
}

fn media_type(headers: &HeaderMap) -> Option<String> {
    let value = headers.get(header::CONTENT_TYPE)?.to_str().ok()?;
    Some(value.split(';').next().unwrap_or("").trim().to_ascii_lowercase())
}

fn body_error(status: StatusCode, text: String) -> ApiError {
    if status == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::new(status, "body_too_large", format!("request body is over the limit: {text}"))
    } else {
        ApiError::new(StatusCode::BAD_REQUEST, "bad_body", text)
    }
}

async fn models(State(state): State<Arc<AppState>>) -> Json<serde_json::Value> {
    Json(json!({"models": [state.spec.describe()]}))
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
