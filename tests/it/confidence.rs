//! The confidence beside every pose, against a real `effloc serve` on the tiny model
//! with a scene index (tests/fixtures/tiny-indexed.onnx, whose training frames are
//! the fixture frames): the served confidence is evaluation's (confidence-golden.json,
//! computed in Python), over HTTP and gRPC; a frame of elsewhere is refused 422 /
//! INVALID_ARGUMENT when asked; a model without an index answers without one.

use crate::common;

use common::{fixture, fixtures, metric, openapi_validator, post_fixture, Server};
use effloc::api::grpc::pb::relocalizer_client::RelocalizerClient;
use effloc::api::grpc::pb::RelocalizeRequest;
use serde::Deserialize;
use serde_json::Value;
use tonic::Code;

#[derive(Deserialize)]
struct Golden {
    frames: Vec<GoldenFrame>,
}

#[derive(Deserialize)]
struct GoldenFrame {
    file: String,
    in_scene: bool,
    score: f64,
    expected_error: Expected,
    nearest: Nearest,
}

#[derive(Deserialize)]
struct Expected {
    position_m: f64,
    rotation_deg: f64,
}

#[derive(Deserialize)]
struct Nearest {
    name: String,
    similarity: f64,
}

fn golden() -> Vec<GoldenFrame> {
    let text = std::fs::read_to_string(fixtures().join("confidence-golden.json")).expect("confidence-golden.json");
    serde_json::from_str::<Golden>(&text).expect("golden parses").frames
}

fn indexed(extra: &[&str]) -> Server {
    let model = fixtures().join("tiny-indexed.onnx");
    let mut args: Vec<String> =
        vec!["--model".into(), model.display().to_string(), "--jpeg-decoding".into(), "exact".into()];
    args.extend(extra.iter().map(|s| s.to_string()));
    Server::start_with(&args)
}

/// The service (ONNX Runtime) and the evaluation (PyTorch) compute the descriptor in
/// fp32 with different kernels, and ONNX Runtime picks its kernels by CPU: on an AMD
/// EPYC the largest difference from the golden was 1.16e-6 of the value (an expected
/// rotation error of 51.49996 vs 51.49990 deg), where the machines CI passed on stayed
/// under 1e-6. 1e-5 leaves room for other CPUs and still catches any real change.
fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-5 * b.abs().max(1e-3)
}

#[tokio::test]
async fn http_answers_the_confidence_evaluation_computed() {
    // The scene index is described in the operator's model list (the admin listener's).
    let server = indexed(&["--admin-addr", "127.0.0.1:0"]);
    server.wait_ready().await;
    let schema = openapi_validator("Relocalization");
    for g in golden() {
        let answer = post_fixture(&server, &g.file).await;
        assert!(schema.is_valid(&answer), "{answer}");
        let c = &answer["confidence"];
        assert_eq!(c["in_scene"], g.in_scene, "{}: {c}", g.file);
        assert_eq!(c["nearest"]["name"], g.nearest.name.as_str(), "{}", g.file);
        assert_eq!(c["basis"], "descriptor", "{}: no map, so no geometry: {c}", g.file);
        let mut compared = vec![(&c["score"], g.score), (&c["nearest"]["similarity"], g.nearest.similarity)];
        if g.in_scene {
            compared.push((&c["expected_error"]["position_m"], g.expected_error.position_m));
            compared.push((&c["expected_error"]["rotation_deg"], g.expected_error.rotation_deg));
        } else {
            // No calibration frame says what the error of a pose of elsewhere is.
            assert!(c.get("expected_error").is_none(), "{}: {c}", g.file);
        }
        for (served, expected) in compared {
            assert!(close(served.as_f64().unwrap(), expected), "{}: served {served}, evaluation {expected}", g.file);
        }
    }
    let models: Value = reqwest::get(server.admin_url("/v1/models")).await.unwrap().json().await.unwrap();
    assert_eq!(models["models"][0]["descriptor"]["name"], "descriptor");
    assert_eq!(models["models"][0]["scene_index"]["frames"], 6);
    assert_eq!(models["models"][0]["scene_index"]["calibration"]["source"], "none (a test fixture; set by hand)");
    // The index is not part of the metadata the model list repeats.
    assert!(models["models"][0]["metadata"].get("effloc.index.descriptors").is_none());
    let text = reqwest::get(server.admin_url("/metrics")).await.unwrap().text().await.unwrap();
    assert_eq!(metric(&text, "effloc_confidence_score_count{scene=\"fixture\"}"), Some(golden().len() as f64));
    assert_eq!(metric(&text, "effloc_out_of_scene_total{action=\"answered\",scene=\"fixture\"}"), Some(1.0));
}

#[tokio::test]
async fn grpc_answers_the_same_confidence() {
    let server = indexed(&[]);
    server.wait_ready().await;
    let mut grpc = RelocalizerClient::connect(format!("http://{}", server.grpc)).await.unwrap();
    for g in golden() {
        let request = RelocalizeRequest { image: fixture(&g.file), frame_id: g.file.clone(), ..Default::default() };
        let answer = grpc.relocalize(request).await.unwrap().into_inner();
        let c = answer.confidence.expect("a confidence");
        assert_eq!(c.in_scene, g.in_scene, "{}", g.file);
        assert!(close(c.score, g.score), "{}: {} vs {}", g.file, c.score, g.score);
        assert_eq!(c.basis, "descriptor");
        match c.expected_error {
            Some(expected) => assert!(g.in_scene && close(expected.position_m, g.expected_error.position_m)),
            None => assert!(!g.in_scene, "{}: an in-scene frame without its expected error", g.file),
        }
        let nearest = c.nearest.expect("nearest");
        assert_eq!(nearest.name, g.nearest.name);
        assert!(nearest.orientation.expect("orientation").w >= 0.0);
    }
}

#[tokio::test]
async fn a_fleet_that_asks_gets_no_pose_for_a_frame_of_elsewhere() {
    let server = indexed(&["--refuse-out-of-scene"]);
    server.wait_ready().await;
    let elsewhere = golden().into_iter().find(|g| !g.in_scene).expect("an out-of-scene fixture");
    let response = reqwest::Client::new()
        .post(server.url("/v1/relocalize"))
        .header("content-type", "image/png")
        .body(fixture(&elsewhere.file))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 422);
    let body: Value = response.json().await.unwrap();
    assert!(openapi_validator("Error").is_valid(&body), "{body}");
    assert_eq!(body["error"]["code"], "out_of_scene");
    assert_eq!(body["error"]["confidence"]["in_scene"], false);
    assert!(close(body["error"]["confidence"]["score"].as_f64().unwrap(), elsewhere.score));
    // Frames of the scene are answered as before.
    let inside = post_fixture(&server, "corridor_800x600.png").await;
    assert_eq!(inside["confidence"]["in_scene"], true);

    let mut grpc = RelocalizerClient::connect(format!("http://{}", server.grpc)).await.unwrap();
    let request = RelocalizeRequest { image: fixture(&elsewhere.file), ..Default::default() };
    let status = grpc.relocalize(request).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(status.message().contains("does not look like scene `fixture`"), "{}", status.message());
    let text = reqwest::get(server.url("/metrics")).await.unwrap().text().await.unwrap();
    assert_eq!(metric(&text, "effloc_out_of_scene_total{action=\"refused\",scene=\"fixture\"}"), Some(2.0));
}

#[tokio::test]
async fn the_fused_pose_is_the_regressed_position_with_the_nearest_frames_orientation() {
    let regressed = indexed(&[]);
    let fused = indexed(&["--pose", "fused"]);
    regressed.wait_ready().await;
    fused.wait_ready().await;
    let (a, b) = (
        post_fixture(&regressed, "plaza_1280x960_q90.jpg").await,
        post_fixture(&fused, "plaza_1280x960_q90.jpg").await,
    );
    assert_eq!(a["position"], b["position"]);
    assert_eq!(b["orientation"], b["confidence"]["nearest"]["orientation"]);
    assert_ne!(a["orientation"], b["orientation"]);
    assert_eq!(a["confidence"], b["confidence"]);
}

#[tokio::test]
async fn a_model_without_an_index_answers_without_a_confidence() {
    let server = Server::start(&["--refuse-out-of-scene"]);
    server.wait_ready().await;
    let answer = post_fixture(&server, "elsewhere_640x480.png").await;
    assert!(answer.get("confidence").is_none(), "{answer}");
    assert!(answer["position"].is_array());
}
