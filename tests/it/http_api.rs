//! The HTTP API against a real `effloc serve` on loopback, with the tiny fixture model.

use crate::common;

use std::path::Path;
use std::time::Duration;

use common::{angle_deg, fixture, golden, grey_png, metric, openapi_validator, png_header_claiming, Quat, Server};
use reqwest::{Client, StatusCode};
use serde_json::Value;

const JPEG: &str = "image/jpeg";

async fn post(
    client: &Client,
    server: &Server,
    content_type: &str,
    body: Vec<u8>,
) -> (StatusCode, reqwest::header::HeaderMap, Value) {
    let r = client
        .post(server.url("/v1/relocalize"))
        .header("content-type", content_type)
        .body(body)
        .send()
        .await
        .expect("request sent");
    let (status, headers) = (r.status(), r.headers().clone());
    let body = r.json::<Value>().await.expect("JSON body");
    (status, headers, body)
}

fn quat(v: &Value) -> Quat {
    serde_json::from_value(v.clone()).expect("quaternion")
}

async fn assert_still_serving(client: &Client, server: &Server) {
    assert_eq!(client.get(server.url("/livez")).send().await.unwrap().status(), 200);
    let (status, _, body) = post(client, server, JPEG, fixture("street_640x480_q90.jpg")).await;
    assert_eq!(status, 200, "server stopped serving: {body}");
}

#[tokio::test(flavor = "multi_thread")]
async fn poses_match_the_golden_pytorch_outputs() {
    let server = Server::start(&[]);
    server.wait_ready().await;
    let client = Client::new();
    let (mut worst_position, mut worst_log_q, mut worst_angle) = (0f64, 0f64, 0f64);
    for frame in golden() {
        let content_type = if frame.file.ends_with(".png") { "image/png" } else { JPEG };
        let (status, _, body) = post(&client, &server, content_type, fixture(&frame.file)).await;
        assert_eq!(status, 200, "{}: {body}", frame.file);
        for i in 0..3 {
            worst_position = worst_position.max((body["position"][i].as_f64().unwrap() - frame.position[i]).abs());
            worst_log_q = worst_log_q.max((body["log_quaternion"][i].as_f64().unwrap() - frame.output[3 + i]).abs());
        }
        worst_angle = worst_angle.max(angle_deg(quat(&body["orientation"]), frame.orientation));
        assert_eq!(body["model"]["trained"], false);
        assert_eq!(body["model"]["name"], "effloc-tiny-fixture");
    }
    println!("served vs PyTorch golden: max |dposition| = {worst_position:.2e} m, max |dlog q| = {worst_log_q:.2e}, max angle = {worst_angle:.2e} deg");
    // Preprocessing is bit-exact with Pillow + torchvision; what remains is ONNX
    // Runtime vs PyTorch float rounding (translation std here is 8 m).
    assert!(worst_position <= 1e-4, "position differs by {worst_position}");
    assert!(worst_log_q <= 1e-5, "log q differs by {worst_log_q}");
    assert!(worst_angle <= 1e-3, "orientation differs by {worst_angle} deg");
}

#[tokio::test(flavor = "multi_thread")]
async fn by_default_jpegs_are_decoded_at_a_reduced_dct_scale_and_pngs_exactly() {
    let model = common::fixtures().join("tiny.onnx").display().to_string();
    let server = Server::start_with(&["--model".into(), model]);
    server.wait_ready().await;
    let client = Client::new();
    let (mut jpeg_moved, mut png_moved) = (0f64, 0f64);
    for frame in golden() {
        let png = frame.file.ends_with(".png");
        let (status, _, body) =
            post(&client, &server, if png { "image/png" } else { JPEG }, fixture(&frame.file)).await;
        assert_eq!(status, 200, "{}: {body}", frame.file);
        let moved =
            (0..3).map(|i| (body["position"][i].as_f64().unwrap() - frame.position[i]).abs()).fold(0f64, f64::max);
        if png {
            png_moved = png_moved.max(moved);
        } else {
            jpeg_moved = jpeg_moved.max(moved);
        }
    }
    // The random tiny model amplifies pixel changes; a trained one moved by ~1 mm
    // (BENCHMARKS.md). Here it only has to show which path ran.
    assert!(png_moved <= 1e-4, "PNGs are decoded exactly: moved {png_moved}");
    assert!(jpeg_moved > 1e-4, "JPEGs decoded at a reduced scale should differ from the exact reference");
}

#[tokio::test(flavor = "multi_thread")]
async fn multipart_and_octet_stream_uploads_give_the_same_pose() {
    let server = Server::start(&[]);
    server.wait_ready().await;
    let client = Client::new();
    let bytes = fixture("plaza_1280x960_q75.jpg");
    let (_, _, raw) = post(&client, &server, JPEG, bytes.clone()).await;
    let form = reqwest::multipart::Form::new()
        .text("note", "ignored")
        .part("image", reqwest::multipart::Part::bytes(bytes.clone()).file_name("frame.jpg"));
    let multipart: Value =
        client.post(server.url("/v1/relocalize")).multipart(form).send().await.unwrap().json().await.unwrap();
    let (_, _, octets) = post(&client, &server, "application/octet-stream", bytes).await;
    assert_eq!(raw["position"], multipart["position"]);
    assert_eq!(raw["position"], octets["position"]);
    assert_eq!(raw["orientation"], multipart["orientation"]);
}

#[tokio::test(flavor = "multi_thread")]
async fn responses_validate_against_openapi() {
    let server = Server::start(&[]);
    server.wait_ready().await;
    let client = Client::new();
    let (status, _, body) = post(&client, &server, JPEG, fixture("street_640x480_q75.jpg")).await;
    assert_eq!(status, 200);
    let relocalization = openapi_validator("Relocalization");
    assert!(
        relocalization.is_valid(&body),
        "{:?}",
        relocalization.iter_errors(&body).map(|e| e.to_string()).collect::<Vec<_>>()
    );
    let q = quat(&body["orientation"]);
    assert!(((q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z).sqrt() - 1.0).abs() < 1e-9 && q.w >= 0.0);

    let (status, _, error) = post(&client, &server, JPEG, b"not an image".to_vec()).await;
    assert_eq!(status, 400);
    assert!(openapi_validator("Error").is_valid(&error), "{error}");

    let models: Value = client.get(server.url("/v1/models")).send().await.unwrap().json().await.unwrap();
    let info = openapi_validator("ModelInfo");
    assert!(info.is_valid(&models["models"][0]), "{models}");
    assert!(openapi_validator("SceneStatus").is_valid(&models["models"][0]), "{models}");
    assert_eq!(models["models"][0]["state"], "ready");
    assert_eq!(models["default_scene"], "fixture");
    assert_eq!(models["models"][0]["variant"], "tiny");
    // A file exported before `effloc.precision` existed is fp32.
    assert_eq!(models["models"][0]["precision"], "fp32");
    // No admin listener, no admin token: the public list, and /metrics open (it warns).
    assert!(models["models"][0].get("path").is_none(), "{models}");

    let ready: Value = client.get(server.url("/readyz")).send().await.unwrap().json().await.unwrap();
    assert!(openapi_validator("Readiness").is_valid(&ready));
    let spec = client.get(server.url("/openapi.yaml")).send().await.unwrap().text().await.unwrap();
    assert_eq!(spec, common::binary_openapi());
}

#[tokio::test(flavor = "multi_thread")]
async fn every_bad_request_gets_its_status_and_the_server_keeps_serving() {
    let server = Server::start(&["--max-body-bytes", "150000", "--max-pixels", "2000000"]);
    server.wait_ready().await;
    let client = Client::new();
    let good = fixture("street_640x480_q90.jpg");
    let cases: Vec<(&str, &str, Vec<u8>, u16, &str)> = vec![
        ("empty body", JPEG, vec![], 400, "empty_body"),
        ("garbage", JPEG, b"definitely not a jpeg".to_vec(), 400, "unsupported_image_format"),
        ("truncated JPEG", JPEG, good[..good.len() / 2].to_vec(), 400, "undecodable_image"),
        ("JPEG header only", JPEG, good[..600].to_vec(), 400, "undecodable_image"),
        ("too small", "image/png", grey_png(16, 12, 128), 422, "image_too_small"),
        ("a strip", "image/png", common::png_header_claiming(32, 4000), 422, "image_too_elongated"),
        ("decompression bomb", "image/png", png_header_claiming(60_000, 60_000), 422, "image_too_large"),
        ("over max pixels", "image/png", png_header_claiming(2000, 1001), 422, "image_too_large"),
        ("body over the limit", JPEG, fixture("plaza_1280x960_q90.jpg"), 413, "body_too_large"),
        ("wrong media type", "text/plain", good.clone(), 415, "unsupported_media_type"),
    ];
    for (what, content_type, body, status, code) in cases {
        let (got, _, answer) = post(&client, &server, content_type, body).await;
        assert_eq!(got.as_u16(), status, "{what}: {answer}");
        assert_eq!(answer["error"]["code"], code, "{what}: {answer}");
        assert!(!answer["error"]["message"].as_str().unwrap().is_empty());
        assert_still_serving(&client, &server).await;
    }
    let no_type = client.post(server.url("/v1/relocalize")).body(good.clone()).send().await.unwrap();
    assert_eq!(no_type.status(), 415);
    let form = reqwest::multipart::Form::new().part("picture", reqwest::multipart::Part::bytes(good));
    let r = client.post(server.url("/v1/relocalize")).multipart(form).send().await.unwrap();
    assert_eq!(r.status(), 400);
    assert_eq!(r.json::<Value>().await.unwrap()["error"]["code"], "missing_image_field");
    let r = client.get(server.url("/v1/nothing-here")).send().await.unwrap();
    assert_eq!(r.status(), 404);
    let r = client.get(server.url("/v1/relocalize")).send().await.unwrap();
    assert_eq!(r.status(), 405);
    assert_still_serving(&client, &server).await;
}

#[tokio::test(flavor = "multi_thread")]
async fn inference_failure_is_a_500_and_the_server_keeps_serving() {
    let model = common::fixtures().join("fails_on_bright.onnx").display().to_string();
    let server = Server::start_with(&["--model".into(), model]);
    server.wait_ready().await;
    let client = Client::new();
    for _ in 0..3 {
        let (status, _, body) = post(&client, &server, "image/png", grey_png(64, 64, 250)).await;
        assert_eq!(status, 500, "{body}");
        assert_eq!(body["error"]["code"], "inference_failed");
        // ONNX Runtime's own message (node names, file paths) is logged, not answered.
        assert_eq!(body["error"]["message"], "inference failed; the cause is in the server's log", "{body}");
        let (status, _, body) = post(&client, &server, "image/png", grey_png(64, 64, 40)).await;
        assert_eq!(status, 200, "{body}");
    }
    assert!(
        server.logs().iter().any(|l| l.contains("request failed") && l.contains("cause")),
        "the cause was not logged"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn concurrent_clients_form_batches_and_batching_changes_no_result() {
    // One worker (so batches form), and a lone-request session all the same (the
    // default would give one worker none: 1 x 1 thread is no more than its own).
    let server = Server::start(&[
        "--max-batch",
        "8",
        "--max-delay-ms",
        "20",
        "--inference-workers",
        "1",
        "--lone-request-threads",
        "2",
    ]);
    server.wait_ready().await;
    let client = Client::new();
    let files =
        ["street_640x480_q90.jpg", "street_640x480_q75.jpg", "plaza_1280x960_q90.jpg", "portrait_480x640_q90.jpg"];
    let mut alone = Vec::new();
    for file in files {
        let (status, _, body) = post(&client, &server, JPEG, fixture(file)).await;
        assert_eq!((status, body["batch_size"].as_u64()), (StatusCode::OK, Some(1)));
        alone.push(body);
    }
    let tasks: Vec<_> = (0..32)
        .map(|i| {
            let (client, url, file) = (client.clone(), server.url("/v1/relocalize"), files[i % files.len()]);
            tokio::spawn(async move {
                let body = client.post(url).header("content-type", JPEG).body(fixture(file)).send().await.unwrap();
                (i % files.len(), body.json::<Value>().await.unwrap())
            })
        })
        .collect();
    let (mut largest_batch, mut worst) = (0, 0f64);
    for task in tasks {
        let (which, body) = task.await.unwrap();
        largest_batch = largest_batch.max(body["batch_size"].as_u64().unwrap());
        for key in ["position", "log_quaternion"] {
            for i in 0..3 {
                worst = worst.max((body[key][i].as_f64().unwrap() - alone[which][key][i].as_f64().unwrap()).abs());
            }
        }
    }
    println!("largest batch {largest_batch}; max |batched - alone| = {worst:.2e}");
    assert!(largest_batch > 1, "no batch larger than 1 formed");
    assert!(worst <= 1e-5, "batching changed a result by {worst}");
    let metrics = client.get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
    let (batches, images) = (
        metric(&metrics, r#"effloc_batch_size_count{scene="fixture"}"#).unwrap(),
        metric(&metrics, r#"effloc_batch_size_sum{scene="fixture"}"#).unwrap(),
    );
    assert!(images > batches, "metrics show no batching: {images} images in {batches} batches");
    // The four lone requests ran on the two-thread lone-request session, the batches on
    // the worker's own: the results above agree to 1e-5 across both.
    let lone = metric(&metrics, "effloc_lone_request_batches_total").unwrap();
    assert!((4.0..batches).contains(&lone), "{lone} lone batches of {batches}");
    assert_eq!(
        metric(
            &metrics,
            r#"effloc_requests_total{endpoint="/v1/relocalize",protocol="http",scene="fixture",status="200"}"#
        ),
        Some(36.0)
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn a_full_queue_answers_503_with_retry_after() {
    let server = Server::start(&[
        "--queue-capacity",
        "2",
        "--max-batch",
        "2",
        "--max-delay-ms",
        "200",
        "--inference-workers",
        "1",
    ]);
    server.wait_ready().await;
    let client = Client::new();
    let tasks: Vec<_> = (0..12)
        .map(|_| {
            let (client, url) = (client.clone(), server.url("/v1/relocalize"));
            tokio::spawn(async move {
                let r = client
                    .post(url)
                    .header("content-type", JPEG)
                    .body(fixture("street_640x480_q75.jpg"))
                    .send()
                    .await
                    .unwrap();
                let retry_after = r.headers().get("retry-after").map(|v| v.to_str().unwrap().to_string());
                (r.status(), retry_after, r.json::<Value>().await.unwrap())
            })
        })
        .collect();
    let (mut ok, mut rejected) = (0, 0);
    for task in tasks {
        let (status, retry_after, body) = task.await.unwrap();
        match status.as_u16() {
            200 => ok += 1,
            503 => {
                rejected += 1;
                assert_eq!(body["error"]["code"], "overloaded");
                assert_eq!(retry_after.as_deref(), Some("1"));
            }
            other => panic!("unexpected status {other}: {body}"),
        }
    }
    println!("{ok} answered, {rejected} rejected");
    assert!(ok >= 2 && rejected >= 1, "{ok} answered, {rejected} rejected");
    assert_still_serving(&client, &server).await;
}

#[tokio::test(flavor = "multi_thread")]
async fn readiness_flips_only_after_warm_up() {
    // Many warm-up runs make the warming window long enough to observe.
    let server = Server::start(&["--warmup-runs", "300"]);
    let client = Client::new();
    assert_eq!(client.get(server.url("/livez")).send().await.unwrap().status(), 200);
    let r = client.get(server.url("/readyz")).send().await.unwrap();
    assert_eq!(r.status(), 503);
    assert!(r.headers().contains_key("retry-after"));
    assert_eq!(r.json::<Value>().await.unwrap()["status"], "warming_up");
    let (status, headers, body) = post(&client, &server, JPEG, fixture("street_640x480_q90.jpg")).await;
    assert_eq!((status.as_u16(), body["error"]["code"].as_str()), (503, Some("not_ready")));
    // Refused before its body was read: the connection closes, and the answer says so.
    assert_eq!(headers.get("connection").and_then(|v| v.to_str().ok()), Some("close"));
    let metrics = client.get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert_eq!(metric(&metrics, "effloc_ready"), Some(0.0));
    server.wait_ready().await;
    assert!(server.logs().iter().any(|l| l.contains("warm-up done")), "no warm-up log line");
    let metrics = client.get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert_eq!(metric(&metrics, "effloc_ready"), Some(1.0));
    assert_still_serving(&client, &server).await;
}

#[tokio::test(flavor = "multi_thread")]
async fn sigterm_under_load_finishes_every_accepted_request() {
    // A long batching delay holds the accepted requests in the queue while SIGTERM lands.
    let mut server = Server::start(&["--max-batch", "64", "--max-delay-ms", "1500", "--inference-workers", "1"]);
    server.wait_ready().await;
    let client = Client::new();
    let accepted = 10;
    let tasks: Vec<_> = (0..accepted)
        .map(|_| {
            let (client, url) = (client.clone(), server.url("/v1/relocalize"));
            tokio::spawn(async move {
                let r =
                    client.post(url).header("content-type", JPEG).body(fixture("street_640x480_q75.jpg")).send().await;
                r.map(|r| r.status())
            })
        })
        .collect();
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    loop {
        let metrics = client.get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
        if metric(&metrics, r#"effloc_queue_depth{scene="fixture"}"#) == Some(accepted as f64) {
            break;
        }
        assert!(std::time::Instant::now() < deadline, "requests never queued");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    server.signal_terminate();
    for task in tasks {
        assert_eq!(task.await.unwrap().expect("accepted request lost").as_u16(), 200);
    }
    let status = server.wait_exit(Duration::from_secs(20));
    assert!(status.success(), "exit status {status}");
    assert!(server.logs().iter().any(|l| l.contains("shut down cleanly")));
}

#[test]
fn bad_models_stop_start_up_with_one_line_naming_the_file() {
    let fixtures = common::fixtures();
    // A scene index whose header sizes every search at 2^62 neighbours (before: each
    // request's search asked for that capacity and panicked).
    let crafted = common::scratch_dir("crafted-index").join("crafted.onnx");
    let bytes = std::fs::read(fixtures.join("tiny-indexed.onnx")).unwrap();
    let header = effloc::onnx_metadata::metadata_value(&bytes, "effloc.index").unwrap().expect("an index header");
    let mut header: Value = serde_json::from_str(&header).unwrap();
    header["k"] = serde_json::json!(1u64 << 62);
    common::model_with_metadata(
        &fixtures.join("tiny-indexed.onnx"),
        &crafted,
        &[("effloc.index", &header.to_string())],
    );
    let cases = [
        (fixtures.join("does_not_exist.onnx"), "no such file"),
        (fixtures.join("golden.json"), "cannot open model"),
        (fixtures.join("not_effloc.onnx"), "not an EffLoc model"),
        (crafted, "more than the 6 frames"),
    ];
    for (path, problem) in cases {
        let out = std::process::Command::new(common::binary())
            .args(["serve", "--addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0", "--model"])
            .arg(&path)
            .output()
            .expect("run effloc");
        assert!(!out.status.success(), "{} started", path.display());
        let stderr = String::from_utf8_lossy(&out.stderr);
        let last = stderr.lines().last().unwrap_or_default();
        assert!(last.contains(&path.display().to_string()) && last.contains(problem), "{}: {stderr}", path.display());
    }
}

#[test]
fn missing_onnx_runtime_says_what_to_run() {
    let out = std::process::Command::new(common::binary())
        .args(["inspect", "tests/fixtures/tiny.onnx"])
        .env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so")
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("scripts/fetch-onnxruntime.sh") && !stderr.contains("panicked"), "{stderr}");
}

/// `predict` answers on the session that optimised its model (an empty cache) and
/// exits without settling onto other sessions: nothing it would use again.
#[test]
fn predict_and_inspect_print_json() {
    let cache = common::scratch_dir("predict-cache");
    let out = std::process::Command::new(common::binary())
        .args(["predict", "--model", "tests/fixtures/tiny.onnx", "--optimized-cache"])
        .arg(&cache)
        .args(["tests/fixtures/street_640x480_q90.jpg", "tests/fixtures/corridor_800x600.png"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("scene loaded") && stderr.contains("settles=true"), "a first load: {stderr}");
    assert!(!stderr.contains("scene settled"), "a one-shot run does not settle: {stderr}");
    let lines: Vec<Value> =
        String::from_utf8(out.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 2);
    let golden = golden();
    let expected = golden.iter().find(|g| g.file == "corridor_800x600.png").unwrap();
    assert!((lines[1]["position"][0].as_f64().unwrap() - expected.position[0]).abs() < 1e-4);

    let out = std::process::Command::new(common::binary())
        .args(["inspect", "tests/fixtures/tiny.onnx"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["input"]["shape"], serde_json::json!(["batch", 3, 256, 256]));
    assert_eq!(report["metadata"]["effloc.scene"], "fixture");
}

#[tokio::test(flavor = "multi_thread")]
async fn requests_whose_client_left_are_dropped_before_inference() {
    let server = Server::start(&["--max-batch", "64", "--max-delay-ms", "1000", "--inference-workers", "1"]);
    server.wait_ready().await;
    let impatient = Client::builder().timeout(Duration::from_millis(300)).build().unwrap();
    let tasks: Vec<_> = (0..5)
        .map(|_| {
            let (client, url) = (impatient.clone(), server.url("/v1/relocalize"));
            tokio::spawn(async move {
                client.post(url).header("content-type", JPEG).body(fixture("street_640x480_q75.jpg")).send().await
            })
        })
        .collect();
    for task in tasks {
        assert!(task.await.unwrap().is_err(), "the client should have timed out");
    }
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let metrics = Client::new().get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert_eq!(
        metric(&metrics, r#"effloc_dropped_requests_total{reason="cancelled",scene="fixture"}"#),
        Some(5.0),
        "{metrics}"
    );
    // Only the warm-up ran inference: no batch was spent on the abandoned requests.
    assert_eq!(metric(&metrics, r#"effloc_batch_size_count{scene="fixture"}"#), Some(0.0));
    assert_still_serving(&Client::new(), &server).await;
}

#[tokio::test(flavor = "multi_thread")]
async fn a_trickling_upload_times_out_with_408() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let server = Server::start(&["--request-timeout-ms", "500"]);
    server.wait_ready().await;
    let mut socket = tokio::net::TcpStream::connect(server.http).await.unwrap();
    let head = "POST /v1/relocalize HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\nContent-Length: 100000\r\n\r\n";
    socket.write_all(head.as_bytes()).await.unwrap();
    socket.write_all(&fixture("street_640x480_q90.jpg")[..1000]).await.unwrap();
    let mut answer = vec![0u8; 4096];
    let n = tokio::time::timeout(Duration::from_secs(5), socket.read(&mut answer)).await.expect("answered").unwrap();
    let text = String::from_utf8_lossy(&answer[..n]);
    assert!(text.starts_with("HTTP/1.1 408"), "{text}");
    assert!(text.contains("body_timeout"), "{text}");
    assert_still_serving(&Client::new(), &server).await;
}

/// Without a lone-request session a version's one session owns its weights (the
/// optimised model's bytes are dropped): it answers what the two sessions over the
/// shared bytes answer. An INT8 version has that one session whatever the flags
/// (`engine::session_layout`).
#[tokio::test(flavor = "multi_thread")]
async fn without_a_lone_request_session_every_batch_runs_on_the_workers() {
    let client = Client::new();
    let metrics = |server: &Server| {
        let (client, url) = (client.clone(), server.url("/metrics"));
        async move { client.get(url).send().await.unwrap().text().await.unwrap() }
    };
    let lone = |text: &str| metric(text, "effloc_lone_request_batches_total");
    let (shared, owned) =
        (Server::start(&["--lone-request-threads", "2"]), Server::start(&["--lone-request-threads", "0"]));
    shared.wait_ready().await;
    owned.wait_ready().await;
    let files = ["street_640x480_q90.jpg", "portrait_480x640_q90.jpg"];
    for file in files {
        let (status, _, with_lone) = post(&client, &shared, JPEG, fixture(file)).await;
        assert_eq!(status, StatusCode::OK);
        let (status, _, alone) = post(&client, &owned, JPEG, fixture(file)).await;
        assert_eq!(status, StatusCode::OK);
        for key in ["position", "log_quaternion"] {
            for i in 0..3 {
                let (a, b) = (with_lone[key][i].as_f64().unwrap(), alone[key][i].as_f64().unwrap());
                assert!((a - b).abs() <= 1e-5, "{file} {key}[{i}]: {a} over the shared bytes, {b} owned");
            }
        }
    }
    assert_eq!(lone(&metrics(&shared).await), Some(2.0), "a lone request runs on its own session");
    let owned_metrics = metrics(&owned).await;
    assert_eq!(lone(&owned_metrics), Some(0.0));
    assert_eq!(metric(&owned_metrics, r#"effloc_batch_size_count{scene="fixture"}"#), Some(2.0));

    let int8 = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/zoo/synthetic-room-int8.onnx");
    let server = Server::start_with(&[
        "--model".into(),
        int8.display().to_string(),
        "--lone-request-threads".into(),
        "2".into(),
    ]);
    server.wait_ready().await;
    for file in files {
        let (status, _, body) = post(&client, &server, JPEG, fixture(file)).await;
        assert_eq!(status, StatusCode::OK, "{body}");
    }
    assert_eq!(lone(&metrics(&server).await), Some(0.0), "an INT8 version got a lone-request session");
    let models: Value = client.get(server.url("/v1/models")).send().await.unwrap().json().await.unwrap();
    assert_eq!(models["models"][0]["precision"], "int8", "{models}");
}

/// A scene's queue counts uploads from their headers: with --queue-capacity 2 and two
/// uploads still arriving, a third is refused 503 `overloaded` at once, before its body
/// is sent; once they are gone a request is served again.
#[tokio::test(flavor = "multi_thread")]
async fn a_full_scene_refuses_an_upload_before_reading_it() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let server = Server::start(&["--queue-capacity", "2"]);
    server.wait_ready().await;
    let head = |len: usize| {
        format!("POST /v1/relocalize HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\nContent-Length: {len}\r\n\r\n")
    };
    let mut uploading = Vec::new();
    for _ in 0..2 {
        let mut socket = tokio::net::TcpStream::connect(server.http).await.unwrap();
        socket.write_all(head(1 << 20).as_bytes()).await.unwrap();
        socket.write_all(&[0xFF, 0xD8]).await.unwrap();
        uploading.push(socket);
    }
    let client = Client::new();
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    loop {
        let text = client.get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
        if metric(&text, r#"effloc_admitted_requests{scene="fixture"}"#) == Some(2.0) {
            break;
        }
        assert!(std::time::Instant::now() < deadline, "the uploads were never admitted:\n{text}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let frame = fixture("street_640x480_q75.jpg");
    let mut third = tokio::net::TcpStream::connect(server.http).await.unwrap();
    third.write_all(head(frame.len()).as_bytes()).await.unwrap();
    let mut answer = vec![0u8; 4096];
    let n = tokio::time::timeout(Duration::from_secs(5), third.read(&mut answer))
        .await
        .expect("no answer before the body was sent")
        .unwrap();
    let text = String::from_utf8_lossy(&answer[..n]);
    assert!(text.starts_with("HTTP/1.1 503") && text.contains("overloaded"), "{text}");
    drop(uploading);
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    loop {
        let r = client.post(server.url("/v1/relocalize")).header("content-type", JPEG).body(frame.clone());
        match r.send().await.unwrap().status().as_u16() {
            200 => break,
            status => assert!(std::time::Instant::now() < deadline, "still {status} after the uploads left"),
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
