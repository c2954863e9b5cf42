//! Who may do what: a second listen address for /metrics and the admin routes, and a
//! bearer token on the relocalization API (HTTP and gRPC), against a real server.

use crate::common;

use common::{fixture, metric, Server};
use effloc::api::grpc::pb::relocalizer_client::RelocalizerClient;
use effloc::api::grpc::pb::{ListModelsRequest, RelocalizeRequest};
use reqwest::{Client, StatusCode};
use serde_json::Value;
use tonic::Code;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

const FRAME: &str = "street_640x480_q90.jpg";

fn token_file(name: &str, token: &str) -> String {
    let path = common::scratch_dir(name).join("token");
    std::fs::write(&path, format!("{token}\n")).unwrap();
    path.display().to_string()
}

async fn post(client: &Client, url: String, token: Option<&str>) -> (StatusCode, Value) {
    let mut request = client.post(url).header("content-type", "image/jpeg").body(fixture(FRAME));
    if let Some(token) = token {
        request = request.bearer_auth(token);
    }
    let r = request.send().await.expect("answered");
    (r.status(), r.json().await.unwrap_or(Value::Null))
}

#[tokio::test(flavor = "multi_thread")]
async fn metrics_and_admin_routes_move_to_the_admin_address() {
    let admin_token = token_file("access-admin", "admin-secret-0123456789");
    let server = Server::start(&["--admin-addr", "127.0.0.1:0", "--admin-token-file", &admin_token]);
    server.wait_ready().await;
    let admin = server.admin.expect("the admin address is logged");
    let client = Client::new();
    // The public address no longer serves them...
    assert_eq!(client.get(server.url("/metrics")).send().await.unwrap().status(), 404);
    let reload =
        client.post(server.url("/v1/models/fixture/reload")).bearer_auth("admin-secret-0123456789").send().await;
    assert_eq!(reload.unwrap().status(), 404);
    // ... the admin address does, and answers its probes.
    let metrics = client.get(format!("http://{admin}/metrics")).send().await.unwrap();
    assert_eq!(metrics.status(), 200);
    assert!(metrics.text().await.unwrap().contains("effloc_ready 1"));
    let reload =
        client.post(format!("http://{admin}/v1/models/fixture/reload")).bearer_auth("admin-secret-0123456789").send();
    let outcome: Value = reload.await.unwrap().json().await.unwrap();
    assert_eq!(outcome["changed"], false, "{outcome}");
    assert_eq!(client.get(format!("http://{admin}/readyz")).send().await.unwrap().status(), 200);
    // The model list there names files and versions: the admin token's.
    let models = format!("http://{admin}/v1/models");
    assert_eq!(client.get(&models).send().await.unwrap().status(), 401);
    assert_eq!(client.get(&models).bearer_auth("wrong-token-0123456789").send().await.unwrap().status(), 401);
    let full: Value =
        client.get(&models).bearer_auth("admin-secret-0123456789").send().await.unwrap().json().await.unwrap();
    assert!(full["models"][0]["path"].as_str().unwrap().ends_with("tiny.onnx"), "{full}");
    assert_eq!(full["models"][0]["metadata"]["effloc.variant"], "tiny", "{full}");
    assert_eq!(full["models"][0]["translation"]["std"], serde_json::json!([8.0, 4.0, 0.5]), "{full}");
    // The public one names scenes, states and versions, with or without the admin token.
    for token in [None, Some("admin-secret-0123456789")] {
        let mut request = client.get(server.url("/v1/models"));
        if let Some(token) = token {
            request = request.bearer_auth(token);
        }
        let public: Value = request.send().await.unwrap().json().await.unwrap();
        assert_eq!(public["models"][0]["version"], full["models"][0]["version"], "{public}");
        assert!(public["models"][0].get("path").is_none() && public["models"][0].get("metadata").is_none(), "{public}");
    }
    // The API stays on the public address only.
    let (status, _) = post(&client, server.url("/v1/relocalize"), None).await;
    assert_eq!(status, 200);
    let (status, _) = post(&client, format!("http://{admin}/v1/relocalize"), None).await;
    assert_eq!(status, 404);
}

#[tokio::test(flavor = "multi_thread")]
async fn the_api_token_guards_relocalization_over_http_and_grpc() {
    let api_token = token_file("access-api", "api-secret-0123456789");
    let server = Server::start(&["--api-token-file", &api_token]);
    server.wait_ready().await;
    let client = Client::new();
    for path in ["/v1/relocalize", "/relocalize", "/v1/scenes/fixture/relocalize"] {
        let (status, body) = post(&client, server.url(path), None).await;
        assert_eq!(status, 401, "{path}: {body}");
        assert_eq!(body["error"]["code"], "unauthorized");
        let (status, _) = post(&client, server.url(path), Some("wrong")).await;
        assert_eq!(status, 401, "{path}");
        let (status, body) = post(&client, server.url(path), Some("api-secret-0123456789")).await;
        assert_eq!(status, 200, "{path}: {body}");
    }
    let r = client.get(server.url("/v1/models")).send().await.unwrap();
    assert_eq!(r.status(), 401);
    assert_eq!(r.headers()["www-authenticate"], "Bearer");
    assert_eq!(
        client.get(server.url("/v1/models")).bearer_auth("api-secret-0123456789").send().await.unwrap().status(),
        200
    );
    // Probes, metrics and the API description stay open (they carry no poses).
    for path in ["/livez", "/readyz", "/openapi.yaml", "/metrics"] {
        assert_eq!(client.get(server.url(path)).send().await.unwrap().status(), 200, "{path}");
    }

    let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", server.grpc)).unwrap();
    let channel = channel.connect().await.unwrap();
    let mut grpc = RelocalizerClient::new(channel.clone());
    let frame = || RelocalizeRequest { image: fixture(FRAME), frame_id: "f".into(), ..Default::default() };
    let refused = grpc.relocalize(frame()).await.unwrap_err();
    assert_eq!(refused.code(), Code::Unauthenticated, "{refused:?}");
    assert_eq!(grpc.list_models(ListModelsRequest {}).await.unwrap_err().code(), Code::Unauthenticated);
    let mut request = tonic::Request::new(frame());
    request.metadata_mut().insert("authorization", "Bearer api-secret-0123456789".parse().unwrap());
    let answer = grpc.relocalize(request).await.unwrap().into_inner();
    assert_eq!(answer.model.unwrap().scene, "fixture");
    let health = HealthClient::new(channel).check(HealthCheckRequest { service: String::new() }).await;
    assert!(health.is_ok(), "health stays open: {health:?}");
    // A refused call is a request answered, counted alike on both protocols.
    let text = client.get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
    for (sample, count) in [
        (r#"effloc_requests_total{endpoint="/v1/relocalize",protocol="http",scene="",status="401"}"#, 2.0),
        (r#"effloc_requests_total{endpoint="Relocalize",protocol="grpc",scene="",status="UNAUTHENTICATED"}"#, 1.0),
        (r#"effloc_requests_total{endpoint="ListModels",protocol="grpc",scene="",status="UNAUTHENTICATED"}"#, 1.0),
        (r#"effloc_requests_total{endpoint="Relocalize",protocol="grpc",scene="fixture",status="OK"}"#, 1.0),
    ] {
        assert_eq!(metric(&text, sample), Some(count), "{sample}\n{text}");
    }
}

/// An empty, short or two-word token file stops start-up with a line that names the
/// file and the problem.
#[tokio::test(flavor = "multi_thread")]
async fn a_bad_token_file_stops_start_up() {
    for (name, content, says) in [
        ("access-empty", "  \n", "the token file is empty"),
        ("access-short", "s3cret\n", "the token is 6 characters; use at least 16"),
        ("access-two", "first-token-0123 second-token-4567\n", "the token contains whitespace"),
    ] {
        let path = common::scratch_dir(name).join("token");
        std::fs::write(&path, content).unwrap();
        let out = std::process::Command::new(common::binary())
            .args(["serve", "--model", "tests/fixtures/tiny.onnx", "--api-token-file", path.to_str().unwrap()])
            .args(["--addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0"])
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{name}");
        assert!(stderr.contains(says) && stderr.contains(path.to_str().unwrap()), "{name}: {stderr}");
    }
}
