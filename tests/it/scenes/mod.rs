//! Many scenes in one server: the model repository (`--models DIR`), routing by
//! scene over HTTP and gRPC, hot reload (poll, SIGHUP, admin route) under load,
//! removal, and fairness between a saturated scene and a quiet one. Real processes,
//! real sockets, real ONNX files (the tiny fixture with its scene metadata rewritten).
//! One file per concern, as the repository's own parts: `routing` (scenes answer
//! their own poses, the default route, fairness between scenes), `swaps` (files
//! replaced, broken, removed and added while serving), `loading` (the optimised-model
//! cache, settling, the load bound) and `residency` (more scenes than memory).

mod loading;
mod residency;
mod routing;
mod swaps;

use crate::common;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::{fixture, fixtures, metric, model_with_metadata, openapi_validator, scratch_dir, Server};
use effloc::api::grpc::pb::relocalizer_client::RelocalizerClient;
use effloc::api::grpc::pb::{GetModelRequest, ListModelsRequest, RelocalizeRequest};
use effloc::scenes::repository::version_of;
use reqwest::Client;
use serde_json::Value;
use tonic::Code;

const FRAMES: [&str; 3] = ["street_640x480_q90.jpg", "plaza_1280x960_q75.jpg", "portrait_480x640_q90.jpg"];
/// garage's translation statistics differ from the fixture's, so the same network
/// gives it other positions: a frame sent to the wrong scene would show.
const GARAGE_TRANSLATION_MEAN: &str = "[100.0, -50.0, 3.0]";

/// The fixture model as `scene`, optionally with other translation statistics.
fn scene_file(dir: &Path, file: &str, scene: &str, translation_mean: Option<&str>) -> PathBuf {
    let target = dir.join(file);
    let mut replace = vec![("effloc.scene", scene)];
    if let Some(mean) = translation_mean {
        replace.push(("effloc.translation_mean", mean));
    }
    model_with_metadata(&fixtures().join("tiny.onnx"), &target, &replace);
    target
}

/// Replaces `path` the way a deployment should: write aside, then rename over it.
fn replace_atomically(path: &Path, bytes: &[u8]) {
    let aside = path.with_file_name(format!(".{}.tmp", path.file_name().unwrap().to_string_lossy()));
    std::fs::write(&aside, bytes).unwrap();
    std::fs::rename(&aside, path).unwrap();
}

/// The admin token of every server these tests start: the operator's model list
/// (files, load errors, memory) and /metrics are behind it on the public port.
const ADMIN_TOKEN: &str = "s3cret-token-0123456789";

fn serve(args: &[&str]) -> Server {
    let token_file = scratch_dir("scenes-admin-token").join("token");
    if !token_file.exists() {
        std::fs::write(&token_file, ADMIN_TOKEN).unwrap();
    }
    let mut all: Vec<String> = vec!["--jpeg-decoding".into(), "exact".into()];
    all.extend(["--admin-token-file".to_string(), token_file.display().to_string()]);
    all.extend(args.iter().map(|s| s.to_string()));
    Server::start_with(&all)
}

async fn relocalize(client: &Client, server: &Server, path: &str, frame: &str) -> (u16, Value) {
    let r = client
        .post(server.url(path))
        .header("content-type", "image/jpeg")
        .body(fixture(frame))
        .send()
        .await
        .expect("request sent");
    let status = r.status().as_u16();
    (status, r.json().await.expect("JSON body"))
}

fn position(body: &Value) -> [f64; 3] {
    serde_json::from_value(body["position"].clone()).expect("position")
}

fn max_difference(a: [f64; 3], b: [f64; 3]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

async fn models(client: &Client, server: &Server) -> Value {
    client.get(server.url("/v1/models")).bearer_auth(ADMIN_TOKEN).send().await.unwrap().json().await.unwrap()
}

fn scene_entry<'a>(models: &'a Value, scene: &str) -> &'a Value {
    models["models"].as_array().unwrap().iter().find(|m| m["scene"] == scene).unwrap_or_else(|| panic!("{models}"))
}

async fn metrics_text(client: &Client, server: &Server) -> String {
    client.get(server.url("/metrics")).bearer_auth(ADMIN_TOKEN).send().await.unwrap().text().await.unwrap()
}

/// Polls /v1/models until `check` holds (a reload is asynchronous).
async fn wait_for_models(client: &Client, server: &Server, what: &str, check: impl Fn(&Value) -> bool) -> Value {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let models = models(client, server).await;
        if check(&models) {
            return models;
        }
        assert!(Instant::now() < deadline, "{what} never happened: {models}\nlogs:\n{}", server.logs().join("\n"));
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
