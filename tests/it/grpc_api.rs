//! The gRPC API against a real `effloc serve`, with a tonic client generated from
//! proto/effloc.proto.

use crate::common;

use common::{fixture, grey_png, metric, Server};
use effloc::api::grpc::pb::relocalizer_client::RelocalizerClient;
use effloc::api::grpc::pb::{GetModelRequest, RelocalizeRequest, RelocalizeResponse};
use futures::StreamExt;
use serde_json::Value;
use tonic::transport::Channel;
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

const FRAMES: [&str; 4] =
    ["street_640x480_q90.jpg", "street_640x480_q75.jpg", "plaza_1280x960_q75.jpg", "portrait_480x640_q90.jpg"];

async fn client(server: &Server) -> RelocalizerClient<Channel> {
    RelocalizerClient::connect(format!("http://{}", server.grpc)).await.expect("gRPC connect")
}

fn request(file: &str, frame_id: &str) -> RelocalizeRequest {
    RelocalizeRequest { image: fixture(file), frame_id: frame_id.to_string(), ..Default::default() }
}

/// Sends `frames` on one stream and collects every answer.
async fn stream_all(grpc: &mut RelocalizerClient<Channel>, frames: Vec<RelocalizeRequest>) -> Vec<RelocalizeResponse> {
    grpc.relocalize_stream(futures::stream::iter(frames))
        .await
        .unwrap()
        .into_inner()
        .map(|r| r.unwrap())
        .collect()
        .await
}

fn position(r: &RelocalizeResponse) -> [f64; 3] {
    let p = r.position.as_ref().expect("position");
    [p.x, p.y, p.z]
}

async fn http_pose(server: &Server, file: &str) -> Value {
    common::post_fixture(server, file).await
}

fn assert_same_pose(grpc: &RelocalizeResponse, http: &Value) {
    let q = grpc.orientation.as_ref().unwrap();
    for (i, v) in position(grpc).iter().enumerate() {
        assert!((v - http["position"][i].as_f64().unwrap()).abs() <= 1e-9, "{grpc:?} vs {http}");
    }
    for (v, k) in [(q.w, "w"), (q.x, "x"), (q.y, "y"), (q.z, "z")] {
        assert!((v - http["orientation"][k].as_f64().unwrap()).abs() <= 1e-9, "{grpc:?} vs {http}");
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn unary_and_streaming_poses_equal_the_http_poses() {
    let server = Server::start(&["--max-delay-ms", "0"]);
    server.wait_ready().await;
    let mut grpc = client(&server).await;
    let frames: Vec<RelocalizeRequest> =
        FRAMES.iter().enumerate().map(|(i, f)| request(f, &format!("frame-{i}"))).collect();
    let mut streamed = grpc.relocalize_stream(futures::stream::iter(frames)).await.unwrap().into_inner();
    for (i, file) in FRAMES.iter().enumerate() {
        let http = http_pose(&server, file).await;
        let unary = grpc.relocalize(request(file, "one")).await.unwrap().into_inner();
        assert_eq!(unary.frame_id, "one");
        assert_same_pose(&unary, &http);
        let from_stream = streamed.next().await.expect("a response per frame").unwrap();
        assert_eq!(from_stream.frame_id, format!("frame-{i}"));
        assert_same_pose(&from_stream, &http);
        let model = unary.model.unwrap();
        assert_eq!((model.name.as_str(), model.trained), ("effloc-tiny-fixture", false));
        assert!(unary.timing.unwrap().total_ms > 0.0);
    }
    assert!(streamed.next().await.is_none(), "stream ends after the last frame");

    let info = grpc.get_model(GetModelRequest::default()).await.unwrap().into_inner();
    assert_eq!((info.input_size, info.resize, info.crop), (256, 256, 256));
    // The operator's fields are left empty on the public port.
    assert!(info.translation_std.is_empty() && info.metadata.is_empty() && info.output_layout.is_empty(), "{info:?}");
}

#[tokio::test(flavor = "multi_thread")]
async fn concurrent_streams_of_50_frames_answer_in_order_and_batch() {
    let server = Server::start(&["--max-batch", "8", "--max-delay-ms", "10", "--inference-workers", "1"]);
    server.wait_ready().await;
    let streams: Vec<_> = (0..4)
        .map(|c| {
            let addr = server.grpc;
            tokio::spawn(async move {
                let mut grpc = RelocalizerClient::connect(format!("http://{addr}")).await.unwrap();
                let frames: Vec<RelocalizeRequest> =
                    (0..50).map(|i| request(FRAMES[(i + c) % FRAMES.len()], &format!("{c}-{i}"))).collect();
                (c, stream_all(&mut grpc, frames).await)
            })
        })
        .collect();
    let mut largest_batch = 0;
    for stream in streams {
        let (c, responses) = stream.await.unwrap();
        assert_eq!(responses.len(), 50);
        for (i, r) in responses.iter().enumerate() {
            assert_eq!(r.frame_id, format!("{c}-{i}"), "out of order");
            assert!(r.error.is_none(), "{:?}", r.error);
            largest_batch = largest_batch.max(r.batch_size);
        }
    }
    println!("largest batch across 4 streams: {largest_batch}");
    assert!(largest_batch > 1, "no batch larger than 1 formed");
    let metrics = reqwest::get(server.url("/metrics")).await.unwrap().text().await.unwrap();
    assert_eq!(
        metric(
            &metrics,
            r#"effloc_requests_total{endpoint="RelocalizeStream",protocol="grpc",scene="fixture",status="OK"}"#
        ),
        Some(200.0)
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn a_bad_frame_fails_alone_and_the_stream_goes_on() {
    let server = Server::start(&[]);
    server.wait_ready().await;
    let mut grpc = client(&server).await;
    let frames = vec![
        request(FRAMES[0], "good-1"),
        RelocalizeRequest { image: b"garbage".to_vec(), frame_id: "bad".into(), ..Default::default() },
        RelocalizeRequest { image: vec![], frame_id: "empty".into(), ..Default::default() },
        request(FRAMES[1], "good-2"),
    ];
    let responses = stream_all(&mut grpc, frames).await;
    let ids: Vec<&str> = responses.iter().map(|r| r.frame_id.as_str()).collect();
    assert_eq!(ids, ["good-1", "bad", "empty", "good-2"]);
    assert!(responses[0].error.is_none() && responses[3].error.is_none());
    let bad = responses[1].error.as_ref().unwrap();
    assert_eq!((bad.code.as_str(), bad.reason.as_str()), ("INVALID_ARGUMENT", "unsupported_image_format"));
    assert_eq!(responses[2].error.as_ref().unwrap().reason, "empty_body");
    assert!(responses[1].position.is_none());
}

#[tokio::test(flavor = "multi_thread")]
async fn errors_map_to_grpc_codes() {
    let server = Server::start(&["--max-body-bytes", "200000"]);
    server.wait_ready().await;
    let mut grpc = client(&server).await;
    let cases: Vec<(&str, Vec<u8>, Code, &str)> = vec![
        ("empty", vec![], Code::InvalidArgument, "empty_body"),
        ("garbage", b"nope".to_vec(), Code::InvalidArgument, "unsupported_image_format"),
        ("truncated", fixture(FRAMES[0])[..5000].to_vec(), Code::InvalidArgument, "undecodable_image"),
        ("too small", grey_png(8, 8, 100), Code::InvalidArgument, "image_too_small"),
        ("a strip", common::png_header_claiming(32, 4000), Code::InvalidArgument, "image_too_elongated"),
        ("over the size limit", fixture("plaza_1280x960_q90.jpg"), Code::ResourceExhausted, "body_too_large"),
    ];
    for (what, image, code, reason) in cases {
        let status = grpc
            .relocalize(RelocalizeRequest { image, frame_id: what.into(), ..Default::default() })
            .await
            .unwrap_err();
        assert_eq!(status.code(), code, "{what}: {status:?}");
        assert!(status.message().starts_with(reason), "{what}: {}", status.message());
    }
    // still serving
    grpc.relocalize(request(FRAMES[0], "after")).await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn inference_failure_is_internal_and_overload_is_unavailable() {
    let model = common::fixtures().join("fails_on_bright.onnx").display().to_string();
    let server = Server::start_with(&[
        "--model".into(),
        model,
        "--queue-capacity".into(),
        "1".into(),
        "--max-delay-ms".into(),
        "300".into(),
        "--max-batch".into(),
        "4".into(),
    ]);
    server.wait_ready().await;
    let mut grpc = client(&server).await;
    let bright = RelocalizeRequest { image: grey_png(64, 64, 250), frame_id: "bright".into(), ..Default::default() };
    assert_eq!(grpc.relocalize(bright).await.unwrap_err().code(), Code::Internal);
    // One request holds the only place for ~300 ms; the next is refused at once.
    let mut other = grpc.clone();
    let held = tokio::spawn(async move {
        other
            .relocalize(RelocalizeRequest {
                image: grey_png(64, 64, 30),
                frame_id: "held".into(),
                ..Default::default()
            })
            .await
    });
    tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    let refused = grpc
        .relocalize(RelocalizeRequest { image: grey_png(64, 64, 30), frame_id: "refused".into(), ..Default::default() })
        .await
        .unwrap_err();
    assert_eq!(refused.code(), Code::Unavailable);
    assert!(refused.message().starts_with("overloaded"), "{}", refused.message());
    assert!(held.await.unwrap().is_ok());
}

#[tokio::test(flavor = "multi_thread")]
async fn health_reports_not_serving_until_warm_up_is_done() {
    let server = Server::start(&["--warmup-runs", "300"]);
    let channel = Channel::from_shared(format!("http://{}", server.grpc)).unwrap().connect().await.unwrap();
    let mut health = HealthClient::new(channel.clone());
    let check = |service: &str| HealthCheckRequest { service: service.into() };
    let before = health.check(check("effloc.v1.Relocalizer")).await.unwrap().into_inner();
    assert_eq!(before.status(), ServingStatus::NotServing);
    let unready = RelocalizerClient::new(channel).relocalize(request(FRAMES[0], "early")).await.unwrap_err();
    assert_eq!(unready.code(), Code::Unavailable);
    assert!(unready.message().starts_with("not_ready"));
    server.wait_ready().await;
    // The health service follows readiness through a watch channel: give it a moment.
    let mut status = ServingStatus::NotServing;
    for _ in 0..100 {
        status = health.check(check("")).await.unwrap().into_inner().status();
        if status == ServingStatus::Serving {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    }
    assert_eq!(status, ServingStatus::Serving);
    assert_eq!(
        health.check(check("effloc.v1.Relocalizer")).await.unwrap().into_inner().status(),
        ServingStatus::Serving
    );
}

/// Reflection is opt-in (`--grpc-reflection`): off, it is UNIMPLEMENTED.
#[tokio::test(flavor = "multi_thread")]
async fn reflection_lists_the_services_only_when_enabled() {
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    use tonic_reflection::pb::v1::ServerReflectionRequest;

    let ask = || ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let closed = Server::start(&[]);
    let channel = Channel::from_shared(format!("http://{}", closed.grpc)).unwrap().connect().await.unwrap();
    let refused = ServerReflectionClient::new(channel).server_reflection_info(futures::stream::iter(vec![ask()])).await;
    assert_eq!(refused.unwrap_err().code(), Code::Unimplemented);

    let server = Server::start(&["--grpc-reflection"]);
    let channel = Channel::from_shared(format!("http://{}", server.grpc)).unwrap().connect().await.unwrap();
    let mut reflection = ServerReflectionClient::new(channel);
    let mut answers = reflection.server_reflection_info(futures::stream::iter(vec![ask()])).await.unwrap().into_inner();
    let Some(MessageResponse::ListServicesResponse(list)) = answers.next().await.unwrap().unwrap().message_response
    else {
        panic!("no service list");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.contains(&"effloc.v1.Relocalizer".to_string()), "{names:?}");
    assert!(names.contains(&"grpc.health.v1.Health".to_string()), "{names:?}");
}

#[tokio::test(flavor = "multi_thread")]
async fn metrics_have_a_protocol_dimension_and_pass_promtool() {
    let server = Server::start(&[]);
    server.wait_ready().await;
    let mut grpc = client(&server).await;
    grpc.relocalize(request(FRAMES[0], "a")).await.unwrap();
    let _ = grpc.relocalize(RelocalizeRequest { image: vec![], frame_id: "b".into(), ..Default::default() }).await;
    http_pose(&server, FRAMES[1]).await;
    let _ = reqwest::Client::new()
        .post(server.url("/v1/relocalize"))
        .header("content-type", "image/png")
        .body("x")
        .send()
        .await;
    let text = reqwest::get(server.url("/metrics")).await.unwrap().text().await.unwrap();
    let version = effloc::scenes::repository::version_of(&std::fs::read(common::fixtures().join("tiny.onnx")).unwrap());
    let model_info = format!(
        r#"effloc_model_info{{name="effloc-tiny-fixture",precision="fp32",scene="fixture",trained="false",variant="tiny",version="{version}"}} 1"#
    );
    for sample in [
        r#"effloc_requests_total{endpoint="Relocalize",protocol="grpc",scene="fixture",status="OK"} 1"#,
        r#"effloc_requests_total{endpoint="Relocalize",protocol="grpc",scene="fixture",status="INVALID_ARGUMENT"} 1"#,
        r#"effloc_requests_total{endpoint="/v1/relocalize",protocol="http",scene="fixture",status="200"} 1"#,
        r#"effloc_requests_total{endpoint="/v1/relocalize",protocol="http",scene="fixture",status="400"} 1"#,
        r#"effloc_request_duration_seconds_count{protocol="grpc",scene="fixture"} 1"#,
        model_info.as_str(),
        // One request at a time: each ran alone, on the lone-request session.
        "effloc_lone_request_batches_total 2",
        r#"effloc_inference_failures_total{kind="error"} 0"#,
        r#"effloc_admission_capacity{scene="fixture"} 64"#,
        r#"effloc_scene_ready{scene="fixture"} 1"#,
        r#"effloc_model_reload_failed{scene="fixture"} 0"#,
    ] {
        assert!(text.lines().any(|l| l == sample), "missing `{sample}` in\n{text}");
    }
    for family in [
        "effloc_decode_duration_seconds",
        "effloc_preprocess_duration_seconds",
        "effloc_queue_duration_seconds",
        "effloc_inference_duration_seconds",
        "effloc_batch_size",
        "effloc_queue_depth",
        "effloc_requests_in_flight",
    ] {
        assert!(text.contains(&format!("# TYPE {family} ")), "no {family}");
    }
    // `promtool check metrics` (Debian's prometheus package, installed by scripts/setup.sh --test)
    let mut promtool = std::process::Command::new("promtool")
        .args(["check", "metrics"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("promtool on PATH (scripts/setup.sh --test installs it)");
    use std::io::Write;
    promtool.stdin.take().unwrap().write_all(text.as_bytes()).unwrap();
    let out = promtool.wait_with_output().unwrap();
    let report = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success() && report.trim().is_empty(), "promtool: {report}");
}

#[tokio::test(flavor = "multi_thread")]
async fn sigterm_ends_open_streams_after_answering_their_frames() {
    let mut server = Server::start(&[]);
    server.wait_ready().await;
    let mut grpc = client(&server).await;
    let (frames, incoming) = tokio::sync::mpsc::channel(4);
    let mut responses =
        grpc.relocalize_stream(tokio_stream::wrappers::ReceiverStream::new(incoming)).await.unwrap().into_inner();
    frames.send(request(FRAMES[0], "before")).await.unwrap();
    assert_eq!(responses.next().await.unwrap().unwrap().frame_id, "before");
    server.signal_terminate();
    // The client keeps its side open; the server must still end the stream and exit.
    let end = tokio::time::timeout(std::time::Duration::from_secs(10), responses.next()).await.expect("stream ended");
    assert!(end.is_none() || end.unwrap().is_err());
    let status = server.wait_exit(std::time::Duration::from_secs(10));
    assert!(status.success(), "{status}");
    drop(frames);
}
