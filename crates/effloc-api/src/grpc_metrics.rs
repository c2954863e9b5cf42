//! gRPC request metrics, counted in one place: where each call's answer leaves the
//! server (the `Calls` service wraps every call with [`count_call`]), as HTTP's
//! middleware counts each response. A call's code is read off its answer: a
//! trailers-only answer's `grpc-status` header (every refusal, before or in tonic or
//! the handler) or, for a unary call that answered, its trailers. The scene is the one
//! the handler was served by ([`ServedScene`], a slot the call carries, since a
//! `Status` carries no extensions). A stream is many relocalizations in one call:
//! its frames are counted one by one where they are answered (the stream's map, with
//! [`count_frame`]); the call itself is counted here only when it is refused whole.

use std::pin::Pin;
use std::sync::{Arc, OnceLock};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use bytes::Bytes;
use http_body::{Body, Frame, SizeHint};
use tonic::codegen::http;
use tonic::{Code, Status};

use effloc_core::metrics::{Metrics, Protocol, NO_SCENE};

/// The methods counted, by the name under `/effloc.v1.Relocalizer/` (only ours: a
/// label per path a client makes up would grow without bound).
pub(crate) const METHODS: [&str; 4] = ["Relocalize", "RelocalizeStream", "GetModel", "ListModels"];

/// The streamed method, whose frames are counted one by one.
const STREAM: &str = "RelocalizeStream";

/// The scene that served a call (a request extension the handler fills in): the
/// `scene` label of its count, empty where none did.
#[derive(Clone, Default)]
pub(crate) struct ServedScene(Arc<OnceLock<String>>);

impl ServedScene {
    /// The scene that served this call; the first one named stays.
    pub(crate) fn record(&self, scene: &str) {
        let _ = self.0.set(scene.to_string());
    }

    fn label(&self) -> &str {
        self.0.get().map(String::as_str).unwrap_or(NO_SCENE)
    }
}

/// The metrics' label of a gRPC status code.
pub(crate) fn code_label(code: Code) -> &'static str {
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::NotFound => "NOT_FOUND",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::Unavailable => "UNAVAILABLE",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::Unauthenticated => "UNAUTHENTICATED",
        Code::Internal => "INTERNAL",
        _ => "OTHER",
    }
}

/// One call being counted: what its count will say once its code is known.
pub(crate) struct CallCount {
    method: &'static str,
    scene: ServedScene,
    started: Instant,
    metrics: Arc<Metrics>,
}

impl CallCount {
    /// A call to `method` (one of [`METHODS`]) that arrived at `started`.
    pub(crate) fn new(method: &'static str, scene: ServedScene, started: Instant, metrics: Arc<Metrics>) -> Self {
        CallCount { method, scene, started, metrics }
    }

    /// Counts the call as answered with `code`; a relocalization answered OK `elapsed`
    /// after its arrival (the upload included, as on HTTP).
    fn observe(&self, code: Code, elapsed: Duration) {
        let timed = (code == Code::Ok && self.method == "Relocalize").then_some(elapsed);
        self.metrics.observe_request(Protocol::Grpc, self.method, code_label(code), self.scene.label(), timed);
    }
}

/// Counts `response`, the call's answer: at once when it is trailers-only, else (a
/// unary call) when its trailers pass; a stream's answer is left to its frames.
pub(crate) fn count_call(
    count: CallCount,
    response: http::Response<tonic::body::Body>,
) -> http::Response<tonic::body::Body> {
    let answered = count.started.elapsed();
    if let Some(status) = Status::from_header_map(response.headers()) {
        count.observe(status.code(), answered);
        return response;
    }
    if count.method == STREAM {
        return response;
    }
    response.map(|body| tonic::body::Body::new(CountedBody { body, count: Some((count, answered)) }))
}

/// Counts one frame of a stream, answered with `code` by `scene` (`elapsed` after the
/// frame's message arrived, for a frame answered OK).
pub(crate) fn count_frame(metrics: &Metrics, code: Code, scene: Option<&str>, elapsed: Option<Duration>) {
    let elapsed = elapsed.filter(|_| code == Code::Ok);
    metrics.observe_request(Protocol::Grpc, STREAM, code_label(code), scene.unwrap_or(NO_SCENE), elapsed);
}

/// A unary answer's body, counted when its trailers (the call's status) pass; one
/// dropped before them (the client went away) is counted CANCELLED.
struct CountedBody {
    body: tonic::body::Body,
    /// The count still to make, and when the answer was ready (its relocalization time).
    count: Option<(CallCount, Duration)>,
}

impl CountedBody {
    fn finish(&mut self, code: Code) {
        if let Some((count, answered)) = self.count.take() {
            count.observe(code, answered);
        }
    }
}

impl Body for CountedBody {
    type Data = Bytes;
    type Error = Status;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, Status>>> {
        let polled = Pin::new(&mut self.body).poll_frame(cx);
        match &polled {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(trailers) = frame.trailers_ref() {
                    let code = Status::from_header_map(trailers).map_or(Code::Ok, |s| s.code());
                    self.finish(code);
                }
            }
            Poll::Ready(Some(Err(status))) => self.finish(status.code()),
            // Ended without trailers: not a gRPC answer a client can read.
            Poll::Ready(None) => self.finish(Code::Unknown),
            Poll::Pending => {}
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.body.size_hint()
    }
}

impl Drop for CountedBody {
    fn drop(&mut self) {
        self.finish(Code::Cancelled);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use http_body_util::BodyExt;

    fn count(metrics: &Arc<Metrics>, method: &'static str, scene: &ServedScene) -> CallCount {
        CallCount::new(method, scene.clone(), Instant::now(), metrics.clone())
    }

    fn sample(metrics: &Metrics, labels: &str) -> Option<f64> {
        let text = metrics.render();
        let line = format!("effloc_requests_total{{{labels}}} ");
        text.lines().find_map(|l| l.strip_prefix(&line)).map(|v| v.parse().unwrap())
    }

    fn answered(body: &'static [u8], code: Code) -> http::Response<tonic::body::Body> {
        let mut trailers = http::HeaderMap::new();
        Status::new(code, "").add_header(&mut trailers).unwrap();
        let frames = futures::stream::iter([
            Ok::<_, Status>(Frame::data(Bytes::from_static(body))),
            Ok(Frame::trailers(trailers)),
        ]);
        http::Response::new(tonic::body::Body::new(http_body_util::StreamBody::new(frames)))
    }

    #[tokio::test]
    async fn a_trailers_only_refusal_is_counted_at_once_with_the_served_scene() {
        let metrics = Arc::new(Metrics::new());
        metrics.add_scene("lobby", 4);
        let scene = ServedScene::default();
        scene.record("lobby");
        count_call(count(&metrics, "Relocalize", &scene), Status::invalid_argument("bad").into_http());
        let labels = r#"endpoint="Relocalize",protocol="grpc",scene="lobby",status="INVALID_ARGUMENT""#;
        assert_eq!(sample(&metrics, labels), Some(1.0));
    }

    #[tokio::test]
    async fn a_unary_answer_is_counted_when_its_trailers_pass() {
        let metrics = Arc::new(Metrics::new());
        let scene = ServedScene::default();
        let response = count_call(count(&metrics, "GetModel", &scene), answered(b"x", Code::Ok));
        let labels = r#"endpoint="GetModel",protocol="grpc",scene="",status="OK""#;
        assert_eq!(sample(&metrics, labels), None, "counted before its status was sent");
        let collected = response.into_body().collect().await.unwrap();
        assert!(collected.trailers().is_some());
        assert_eq!(sample(&metrics, labels), Some(1.0));
    }

    #[tokio::test]
    async fn an_answer_dropped_unsent_is_counted_cancelled_once() {
        let metrics = Arc::new(Metrics::new());
        let response = count_call(count(&metrics, "ListModels", &ServedScene::default()), answered(b"x", Code::Ok));
        drop(response);
        let labels = r#"endpoint="ListModels",protocol="grpc",scene="",status="CANCELLED""#;
        assert_eq!(sample(&metrics, labels), Some(1.0));
        assert_eq!(sample(&metrics, r#"endpoint="ListModels",protocol="grpc",scene="",status="OK""#), None);
    }

    #[tokio::test]
    async fn a_stream_that_answers_is_left_to_its_frames() {
        let metrics = Arc::new(Metrics::new());
        let response = count_call(count(&metrics, STREAM, &ServedScene::default()), answered(b"x", Code::Ok));
        response.into_body().collect().await.unwrap();
        assert!(!metrics.render().contains(r#"endpoint="RelocalizeStream""#));
        count_frame(&metrics, Code::DeadlineExceeded, None, Some(Duration::from_millis(3)));
        let labels = r#"endpoint="RelocalizeStream",protocol="grpc",scene="",status="DEADLINE_EXCEEDED""#;
        assert_eq!(sample(&metrics, labels), Some(1.0));
    }
}
