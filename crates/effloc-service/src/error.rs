//! The one error kind of a request, from its front door to its answer: what went
//! wrong ([`ServiceError`], with the upload's and the request's own failures), what
//! kind of failure that is ([`ErrorKind`], decided once), and its machine-readable
//! reason (the same words in HTTP and gRPC). Each protocol maps a kind once: to a
//! status code in `api::http`, to a gRPC code in `api::grpc`.

use std::time::Duration;

use crate::routing::SceneHeaderError;
use effloc_core::memory::OverBudget;
use effloc_geometry::IntrinsicsError;
use effloc_image::preprocess::PreprocessError;
use effloc_scenes::repository::RouteError;

/// Why a request was not answered with a pose: every failure of the data path, from
/// the front door's to inference's.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// Start-up's scenes are still loading or warming up.
    #[error("the model is still loading or warming up; retry shortly")]
    NotReady,
    /// SIGTERM received: nothing new is accepted.
    #[error("the server is shutting down")]
    ShuttingDown,
    /// The scene's queue (`--queue-capacity`) is full.
    #[error("scene `{scene}`'s request queue is full ({capacity} requests); retry shortly")]
    Overloaded {
        /// The scene named.
        scene: String,
        /// Its queue's places.
        capacity: usize,
    },
    /// The client's address has `--max-uploads-per-peer` uploads, or
    /// `--max-upload-bytes-per-peer` bytes, arriving already.
    #[error("this client address has {0} arriving already; send fewer at once")]
    TooManyUploads(PeerShare),
    /// The scene named cannot take it (unknown, loading, failed, no room, paced).
    #[error(transparent)]
    Route(#[from] RouteError),
    /// The image cannot be decoded, or is not one the service uses.
    #[error(transparent)]
    Image(#[from] PreprocessError),
    /// The byte budget (`--max-inflight-bytes`) cannot hold it now.
    #[error(transparent)]
    OverBudget(#[from] OverBudget),
    /// Not answered within the request timeout.
    #[error("the request did not finish within {timeout:?}")]
    DeadlineExceeded {
        /// `--request-timeout-ms`.
        timeout: Duration,
    },
    /// The cause (ONNX Runtime's own words, which may name files and internals) goes
    /// to the log, not to the client.
    #[error("inference failed; the cause is in the server's log")]
    Inference(String),
    /// With `--refuse-out-of-scene`, a frame the scene index judges not of the scene.
    #[error(
        "the frame does not look like scene `{scene}` (confidence score {score:.3}, similarity {similarity:.3} \
         below the scene's threshold {threshold:.3}); this server refuses out-of-scene frames"
    )]
    OutOfScene {
        /// The scene named.
        scene: String,
        /// The frame's confidence score.
        score: f64,
        /// Its descriptor's similarity to the nearest training frame.
        similarity: f64,
        /// The similarity the scene's calibration asks for.
        threshold: f64,
    },
    /// The request's camera cannot be used for refinement.
    #[error(transparent)]
    Intrinsics(#[from] IntrinsicsError),
    /// The image did not arrive as one the service takes (too large, too slow, late,
    /// of another media type, a malformed body).
    #[error(transparent)]
    Upload(#[from] UploadError),
    /// A gRPC call's `x-effloc-scene` metadata cannot be used.
    #[error(transparent)]
    SceneHeader(#[from] SceneHeaderError),
    /// A request parameter other than the camera is malformed (`?refine=maybe`).
    #[error("{0}")]
    InvalidParameter(String),
}

/// Why a request's image did not arrive as one the service reads. Each front end reads
/// its body its own way (an HTTP body, a gRPC message) and says what went wrong in
/// these words, so the two answer alike.
#[derive(Debug, thiserror::Error)]
pub enum UploadError {
    /// Over `--max-body-bytes`: the size when it is known (a whole gRPC message), else
    /// found while reading (an HTTP body that declared none, or lied).
    #[error("{}", too_large(*size, *limit))]
    TooLarge {
        /// The image's size, when it arrived whole.
        size: Option<usize>,
        /// `--max-body-bytes`.
        limit: usize,
    },
    /// Fell behind `--min-upload-rate` after its grace: its reserved bytes go back.
    #[error(
        "the image arrived slower than {min_bytes_per_sec} bytes/s (--min-upload-rate): {received} bytes in \
         {elapsed:.1?}; send it faster or retry"
    )]
    TooSlow {
        /// `--min-upload-rate`.
        min_bytes_per_sec: u64,
        /// Bytes that had arrived.
        received: u64,
        /// Since the upload began.
        elapsed: Duration,
    },
    /// Not whole within the request timeout.
    #[error("the image did not arrive within {timeout:?}")]
    Timeout {
        /// The time it had.
        timeout: Duration,
    },
    /// A stream's next frame did not arrive whole within the request timeout: the
    /// stream ends (a stalled message would hold its buffer).
    #[error("no whole frame arrived within {gap:?}; open a new stream to go on")]
    StreamStalled {
        /// `--request-timeout-ms`, the longest wait for a frame.
        gap: Duration,
    },
    /// An HTTP body of neither an image type nor `multipart/form-data` (`None`: no
    /// `Content-Type` at all).
    #[error("{}", unsupported_media_type(given.as_deref()))]
    UnsupportedMediaType {
        /// The media type given.
        given: Option<String>,
    },
    /// A multipart body the parser refuses (its words).
    #[error("{0}")]
    BadMultipart(String),
    /// A multipart body without the `image` field.
    #[error("multipart body has no field named `image`")]
    MissingImageField,
    /// The body could not be read (the framework's words).
    #[error("{0}")]
    Unreadable(String),
}

fn too_large(size: Option<usize>, limit: usize) -> String {
    match size {
        Some(size) => format!("image is {size} bytes, over the limit of {limit} (--max-body-bytes)"),
        None => format!("request body is over the limit of {limit} bytes (--max-body-bytes)"),
    }
}

fn unsupported_media_type(given: Option<&str>) -> String {
    match given {
        Some(other) => {
            format!("Content-Type {other} is not supported; send image/jpeg, image/png or multipart/form-data")
        }
        None => "missing Content-Type; send image/jpeg, image/png or multipart/form-data".to_string(),
    }
}

/// What kind of failure a `ServiceError` is: decided once (`ServiceError::kind`) and
/// mapped once to an HTTP status (`api::http`) and once to a gRPC code (`api::grpc`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorKind {
    /// Retry shortly: warming up, shutting down, a queue or the byte budget full, the
    /// scene loading, failed or without room.
    Unavailable,
    /// This client has too much under way: retry when some of it has finished.
    TooManyRequests,
    /// The request did not finish within the request timeout.
    DeadlineExceeded,
    /// No such scene, or no default one.
    NotFound,
    /// The body is no image the service can read (empty, unknown format, undecodable).
    BadImage,
    /// A request is malformed: a parameter (the camera's intrinsics, `refine`), the
    /// scene metadata, a multipart body.
    BadRequest,
    /// A readable image the service will not use (too small, too large, too elongated), or
    /// a frame refused as out of scene.
    Unprocessable,
    /// The image is over the size the server takes (`--max-body-bytes`).
    PayloadTooLarge,
    /// The image did not arrive in time (the request timeout, or below the minimum
    /// upload rate).
    UploadTimeout,
    /// An HTTP body of a media type the service does not read.
    UnsupportedMediaType,
    /// Inference failed on the server's side.
    Internal,
}

impl ServiceError {
    /// What kind of failure it is: the one thing each protocol maps.
    pub fn kind(&self) -> ErrorKind {
        match self {
            ServiceError::NotReady
            | ServiceError::ShuttingDown
            | ServiceError::Overloaded { .. }
            | ServiceError::OverBudget(_)
            | ServiceError::Route(
                RouteError::Loading { .. }
                | RouteError::Failed { .. }
                | RouteError::NoRoom { .. }
                | RouteError::LoadsPaced { .. },
            ) => ErrorKind::Unavailable,
            ServiceError::DeadlineExceeded { .. } => ErrorKind::DeadlineExceeded,
            ServiceError::TooManyUploads(_) => ErrorKind::TooManyRequests,
            ServiceError::Route(RouteError::UnknownScene { .. } | RouteError::NoDefaultScene) => ErrorKind::NotFound,
            ServiceError::Image(
                PreprocessError::Empty | PreprocessError::UnsupportedFormat | PreprocessError::Undecodable(_),
            ) => ErrorKind::BadImage,
            ServiceError::Image(
                PreprocessError::TooSmall { .. }
                | PreprocessError::TooManyPixels { .. }
                | PreprocessError::Elongated { .. }
                | PreprocessError::TooManyScans { .. },
            )
            | ServiceError::OutOfScene { .. } => ErrorKind::Unprocessable,
            ServiceError::Inference(_) => ErrorKind::Internal,
            ServiceError::Intrinsics(_) | ServiceError::SceneHeader(_) | ServiceError::InvalidParameter(_) => {
                ErrorKind::BadRequest
            }
            ServiceError::Upload(e) => match e {
                UploadError::TooLarge { .. } => ErrorKind::PayloadTooLarge,
                UploadError::TooSlow { .. } | UploadError::Timeout { .. } | UploadError::StreamStalled { .. } => {
                    ErrorKind::UploadTimeout
                }
                UploadError::UnsupportedMediaType { .. } => ErrorKind::UnsupportedMediaType,
                UploadError::BadMultipart(_) | UploadError::MissingImageField | UploadError::Unreadable(_) => {
                    ErrorKind::BadRequest
                }
            },
        }
    }

    /// How long the client should wait before it retries, when the service knows
    /// better than the usual second (HTTP `Retry-After`, gRPC `grpc-retry-pushback-ms`).
    pub fn retry_after(&self) -> Option<Duration> {
        match self {
            ServiceError::Route(RouteError::LoadsPaced { retry_after, .. }) => Some(*retry_after),
            _ => None,
        }
    }

    /// Machine-readable cause, the same in the HTTP and gRPC APIs.
    pub fn reason(&self) -> &'static str {
        match self {
            ServiceError::NotReady | ServiceError::Route(RouteError::Loading { .. }) => "not_ready",
            ServiceError::ShuttingDown => "shutting_down",
            ServiceError::Overloaded { .. } | ServiceError::OverBudget(_) => "overloaded",
            ServiceError::TooManyUploads(_) => "too_many_uploads",
            ServiceError::DeadlineExceeded { .. } => "deadline_exceeded",
            ServiceError::Inference(_) => "inference_failed",
            ServiceError::OutOfScene { .. } => "out_of_scene",
            ServiceError::Intrinsics(_) => "invalid_intrinsics",
            ServiceError::SceneHeader(_) => "scene_header",
            ServiceError::InvalidParameter(_) => "invalid_parameter",
            ServiceError::Upload(e) => match e {
                UploadError::TooLarge { .. } => "body_too_large",
                UploadError::TooSlow { .. } => "body_too_slow",
                UploadError::Timeout { .. } | UploadError::StreamStalled { .. } => "body_timeout",
                UploadError::UnsupportedMediaType { .. } => "unsupported_media_type",
                UploadError::BadMultipart(_) => "bad_multipart",
                UploadError::MissingImageField => "missing_image_field",
                UploadError::Unreadable(_) => "bad_body",
            },
            ServiceError::Route(RouteError::UnknownScene { .. }) => "unknown_scene",
            ServiceError::Route(RouteError::NoDefaultScene) => "no_default_scene",
            ServiceError::Route(RouteError::Failed { .. }) => "scene_unavailable",
            ServiceError::Route(RouteError::NoRoom { .. }) => "overloaded",
            ServiceError::Route(RouteError::LoadsPaced { .. }) => "scene_loading",
            ServiceError::Image(e) => match e {
                PreprocessError::Empty => "empty_body",
                PreprocessError::UnsupportedFormat => "unsupported_image_format",
                PreprocessError::Undecodable(_) => "undecodable_image",
                PreprocessError::TooSmall { .. } => "image_too_small",
                PreprocessError::TooManyPixels { .. } => "image_too_large",
                PreprocessError::Elongated { .. } => "image_too_elongated",
                PreprocessError::TooManyScans { .. } => "image_too_complex",
            },
        }
    }
}

/// What a client address has arriving at its bound.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeerShare {
    /// That many uploads (`--max-uploads-per-peer`).
    Uploads(usize),
    /// That many bytes in all (`--max-upload-bytes-per-peer`).
    Bytes(u64),
}

impl std::fmt::Display for PeerShare {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PeerShare::Uploads(n) => write!(f, "{n} uploads (--max-uploads-per-peer)"),
            PeerShare::Bytes(n) => write!(f, "uploads of {n} bytes in all (--max-upload-bytes-per-peer)"),
        }
    }
}
