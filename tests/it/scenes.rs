//! Many scenes in one server: the model repository (`--models DIR`), routing by
//! scene over HTTP and gRPC, hot reload (poll, SIGHUP, admin route) under load,
//! removal, and fairness between a saturated scene and a quiet one. Real processes,
//! real sockets, real ONNX files (the tiny fixture with its scene metadata rewritten).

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

#[tokio::test(flavor = "multi_thread")]
async fn two_scenes_answer_with_their_own_poses() {
    let dir = scratch_dir("two-scenes");
    let lobby = scene_file(&dir, "lobby.onnx", "lobby", None);
    let garage = scene_file(&dir, "garage.onnx", "garage", Some(GARAGE_TRANSLATION_MEAN));
    // A scene of another variant and precision: the trained room's INT8 export.
    let zoo = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/zoo/synthetic-room-int8.onnx");
    std::fs::copy(&zoo, dir.join("room.onnx")).unwrap();
    let both = serve(&["--models", dir.to_str().unwrap(), "--default-scene", "lobby"]);
    let lobby_alone = serve(&["--model", lobby.to_str().unwrap()]);
    let garage_alone = serve(&["--model", garage.to_str().unwrap()]);
    let room_alone = serve(&["--model", zoo.to_str().unwrap()]);
    for server in [&both, &lobby_alone, &garage_alone, &room_alone] {
        server.wait_ready().await;
    }
    let client = Client::new();
    for frame in FRAMES {
        for (path, alone, scene) in [
            ("/v1/scenes/lobby/relocalize", &lobby_alone, "lobby"),
            ("/v1/scenes/garage/relocalize", &garage_alone, "garage"),
            ("/v1/scenes/synthetic-room/relocalize", &room_alone, "synthetic-room"),
            ("/v1/relocalize", &lobby_alone, "lobby"),
            ("/relocalize", &lobby_alone, "lobby"),
        ] {
            let (status, body) = relocalize(&client, &both, path, frame).await;
            assert_eq!(status, 200, "{path}: {body}");
            let (_, expected) = relocalize(&client, alone, "/v1/relocalize", frame).await;
            let difference = max_difference(position(&body), position(&expected));
            assert!(difference < 1e-6, "{path} {frame}: {difference} m from the single-model server");
            assert_eq!(body["model"]["scene"], scene);
            assert_eq!(body["model"]["version"], expected["model"]["version"]);
        }
    }
    let (_, in_room) = relocalize(&client, &both, "/v1/scenes/synthetic-room/relocalize", FRAMES[0]).await;
    assert_eq!(
        (in_room["model"]["variant"].as_str(), in_room["model"]["precision"].as_str()),
        (Some("effloc"), Some("int8"))
    );
    let (_, in_lobby) = relocalize(&client, &both, "/v1/scenes/lobby/relocalize", FRAMES[0]).await;
    let (_, in_garage) = relocalize(&client, &both, "/v1/scenes/garage/relocalize", FRAMES[0]).await;
    assert!(max_difference(position(&in_lobby), position(&in_garage)) > 10.0, "the two scenes gave one pose");

    // An unknown scene is a 404 before the upload is read; it lists no scenes (the
    // model list does) and echoes a long name cut.
    let (status, body) = relocalize(&client, &both, "/v1/scenes/attic/relocalize", FRAMES[0]).await;
    assert_eq!(status, 404, "{body}");
    assert_eq!(body["error"]["code"], "unknown_scene");
    assert!(body["error"].get("scenes").is_none(), "{body}");
    assert!(!body["error"]["message"].as_str().unwrap().contains("garage"), "{body}");
    assert!(openapi_validator("Error").is_valid(&body), "{body}");
    let long = "x".repeat(4000);
    let (status, body) = relocalize(&client, &both, &format!("/v1/scenes/{long}/relocalize"), FRAMES[0]).await;
    assert_eq!((status, body["error"]["code"].as_str()), (404, Some("unknown_scene")), "{body}");
    let message = body["error"]["message"].as_str().unwrap();
    assert!(message.len() < 300 && message.contains(&format!("{}…", "x".repeat(64))), "{message}");

    let listed = models(&client, &both).await;
    assert_eq!(listed["default_scene"], "lobby");
    for (scene, file) in [("lobby", &lobby), ("garage", &garage)] {
        let entry = scene_entry(&listed, scene);
        assert_eq!(entry["state"], "ready", "{entry}");
        assert_eq!(entry["version"], version_of(&std::fs::read(file).unwrap()), "{entry}");
        assert!(entry["memory_bytes"].as_u64().unwrap() > 0, "{entry}");
        assert_eq!(entry["default"], scene == "lobby");
        assert!(openapi_validator("SceneStatus").is_valid(entry), "{entry}");
        assert!(entry["path"].as_str().unwrap().ends_with(&format!("{scene}.onnx")), "{entry}");
    }
    // Without the admin token, the list names scenes, states and versions, not files,
    // memory, load errors or metadata.
    let public: Value = client.get(both.url("/v1/models")).send().await.unwrap().json().await.unwrap();
    for entry in public["models"].as_array().unwrap() {
        for operators in ["path", "memory_bytes", "error", "metadata", "scene_index", "translation"] {
            assert!(entry.get(operators).is_none(), "{operators} on the public list: {entry}");
        }
        assert!(entry["version"].is_string() && entry["preprocessing"]["crop"].is_u64(), "{entry}");
        assert!(openapi_validator("SceneStatus").is_valid(entry), "{entry}");
    }
    assert_eq!(client.get(both.url("/metrics")).send().await.unwrap().status(), 401);

    // gRPC: the scene field routes, an empty one is the default, ListModels lists both.
    let mut grpc = RelocalizerClient::connect(format!("http://{}", both.grpc)).await.unwrap();
    let frame = |scene: &str| RelocalizeRequest {
        image: fixture(FRAMES[0]),
        frame_id: "f".into(),
        scene: scene.into(),
        ..Default::default()
    };
    let answer = grpc.relocalize(frame("garage")).await.unwrap().into_inner();
    let p = answer.position.unwrap();
    assert!(max_difference([p.x, p.y, p.z], position(&in_garage)) < 1e-6);
    assert_eq!(answer.model.unwrap().scene, "garage");
    assert_eq!(grpc.relocalize(frame("")).await.unwrap().into_inner().model.unwrap().scene, "lobby");
    let status = grpc.relocalize(frame("attic")).await.unwrap_err();
    assert_eq!(status.code(), Code::NotFound, "{status:?}");
    assert!(status.message().contains("unknown_scene") && !status.message().contains("garage"), "{status:?}");
    // The x-effloc-scene metadata (what a sharding balancer hashes on) names the scene
    // a message leaves empty, and must agree with one it names.
    let with_header = |scene: &str, header: &str| {
        let mut request = tonic::Request::new(frame(scene));
        request.metadata_mut().insert("x-effloc-scene", header.parse().unwrap());
        request
    };
    let answer = grpc.relocalize(with_header("", "garage")).await.unwrap().into_inner();
    assert_eq!(answer.model.unwrap().scene, "garage");
    assert_eq!(
        grpc.relocalize(with_header("garage", "garage")).await.unwrap().into_inner().model.unwrap().scene,
        "garage"
    );
    let status = grpc.relocalize(with_header("lobby", "garage")).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(status.message().starts_with("scene_header:") && status.message().contains("`lobby`"), "{status:?}");
    let list = grpc.list_models(ListModelsRequest {}).await.unwrap().into_inner();
    let mut scenes: Vec<(String, String)> = list.scenes.iter().map(|s| (s.scene.clone(), s.state.clone())).collect();
    scenes.sort();
    let ready = |scene: &str| (scene.to_string(), "ready".to_string());
    assert_eq!(scenes, [ready("garage"), ready("lobby"), ready("synthetic-room")]);
    assert_eq!(list.default_scene, "lobby");
    assert!(list.scenes.iter().all(|s| s.path.is_empty() && s.error.is_empty() && s.memory_bytes == 0), "{list:?}");
    let info = grpc.get_model(GetModelRequest { scene: "garage".into() }).await.unwrap().into_inner();
    assert_eq!(info.model.unwrap().scene, "garage");
    assert!(info.translation_mean.is_empty() && info.metadata.is_empty(), "the operator's fields on the public port");

    // Every per-scene series carries its scene.
    let text = metrics_text(&client, &both).await;
    for scene in ["lobby", "garage"] {
        let requests = format!(
            r#"effloc_requests_total{{endpoint="/v1/scenes/{{scene}}/relocalize",protocol="http",scene="{scene}",status="200"}}"#
        );
        assert_eq!(metric(&text, &requests), Some(FRAMES.len() as f64 + 1.0), "{requests}\n{text}");
        assert!(metric(&text, &format!(r#"effloc_batch_size_count{{scene="{scene}"}}"#)).unwrap() >= 3.0);
        assert_eq!(metric(&text, &format!(r#"effloc_queue_depth{{scene="{scene}"}}"#)), Some(0.0));
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn start_up_refuses_duplicate_scenes_and_a_missing_default() {
    let dir = scratch_dir("duplicate-scenes");
    scene_file(&dir, "a.onnx", "lobby", None);
    scene_file(&dir, "b.onnx", "lobby", None);
    let out = std::process::Command::new(common::binary())
        .args(["serve", "--models", dir.to_str().unwrap(), "--addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    let line = stderr.lines().find(|l| l.starts_with("effloc: error:")).unwrap_or_else(|| panic!("{stderr}"));
    assert!(
        line.contains("scene `lobby` is in two files") && line.contains("a.onnx") && line.contains("b.onnx"),
        "{line}"
    );

    std::fs::remove_file(dir.join("b.onnx")).unwrap();
    let out = std::process::Command::new(common::binary())
        .args(["serve", "--models", dir.to_str().unwrap(), "--default-scene", "attic"])
        .args(["--addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("--default-scene `attic` is not among the scenes loaded (lobby)"), "{stderr}");
}

#[tokio::test(flavor = "multi_thread")]
async fn several_scenes_without_a_default_refuse_the_default_route() {
    let dir = scratch_dir("no-default");
    scene_file(&dir, "lobby.onnx", "lobby", None);
    scene_file(&dir, "garage.onnx", "garage", Some(GARAGE_TRANSLATION_MEAN));
    let server = serve(&["--models", dir.to_str().unwrap()]);
    server.wait_ready().await;
    let client = Client::new();
    let (status, body) = relocalize(&client, &server, "/v1/relocalize", FRAMES[0]).await;
    assert_eq!(status, 404, "{body}");
    assert_eq!(body["error"]["code"], "no_default_scene");
    assert_eq!(models(&client, &server).await["default_scene"], Value::Null);
}

/// Clients send without pause while the file is replaced: every answer is a 200,
/// each client sees the old version, then the new one, and never the old again.
#[tokio::test(flavor = "multi_thread")]
async fn a_file_replaced_under_load_swaps_versions_without_an_error() {
    let dir = scratch_dir("reload-under-load");
    let lobby = scene_file(&dir, "lobby.onnx", "lobby", None);
    let old_version = version_of(&std::fs::read(&lobby).unwrap());
    let staged = scratch_dir("reload-under-load-staged");
    let replacement = scene_file(&staged, "lobby.onnx", "lobby", Some(GARAGE_TRANSLATION_MEAN));
    let new_bytes = std::fs::read(&replacement).unwrap();
    let new_version = version_of(&new_bytes);
    let server = serve(&["--models", dir.to_str().unwrap(), "--poll-interval-ms", "100"]);
    server.wait_ready().await;
    let client = Client::new();
    let stop = Arc::new(AtomicBool::new(false));
    let senders: Vec<_> = (0..3)
        .map(|_| {
            let (client, url, stop) = (client.clone(), server.url("/v1/scenes/lobby/relocalize"), stop.clone());
            tokio::spawn(async move {
                let mut seen = Vec::new();
                while !stop.load(Ordering::Relaxed) {
                    let r = client.post(&url).header("content-type", "image/jpeg").body(fixture(FRAMES[0])).send();
                    let r = r.await.expect("request sent");
                    let status = r.status().as_u16();
                    let body: Value = r.json().await.unwrap();
                    seen.push((status, body["model"]["version"].as_str().unwrap_or("").to_string(), body));
                }
                seen
            })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(500)).await;
    replace_atomically(&lobby, &new_bytes);
    wait_for_models(&client, &server, "the swap", |m| scene_entry(m, "lobby")["version"] == new_version.as_str()).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    stop.store(true, Ordering::Relaxed);
    let mut new_seen = 0;
    for sender in senders {
        let seen = sender.await.unwrap();
        for (status, version, body) in &seen {
            assert_eq!(*status, 200, "{body}");
            assert!(version == &old_version || version == &new_version, "{body}");
        }
        let versions: Vec<&str> = seen.iter().map(|(_, v, _)| v.as_str()).collect();
        let first_new = versions.iter().position(|v| *v == new_version).expect("this client never saw the new version");
        assert!(first_new > 0, "this client never saw the old version");
        assert!(versions[first_new..].iter().all(|v| *v == new_version), "went back to the old version: {versions:?}");
        // The new version's own statistics: positions moved with the translation mean.
        let (old_body, new_body) = (&seen[first_new - 1].2, &seen[first_new].2);
        assert!(max_difference(position(old_body), position(new_body)) > 10.0);
        new_seen += versions.len() - first_new;
    }
    assert!(new_seen > 0);
    let text = metrics_text(&client, &server).await;
    assert_eq!(metric(&text, r#"effloc_model_reloads_total{result="success",scene="lobby"}"#), Some(1.0), "{text}");
    assert!(text.contains(&format!(r#"version="{new_version}""#)) && !text.contains(&old_version), "{text}");
}

/// A broken replacement (here: truncated) is refused; the old version keeps serving
/// and says so. The admin route needs its token, and loads a good file at once.
#[tokio::test(flavor = "multi_thread")]
async fn a_corrupt_replacement_keeps_the_old_version_serving() {
    let dir = scratch_dir("corrupt-replacement");
    let lobby = scene_file(&dir, "lobby.onnx", "lobby", None);
    let good = std::fs::read(&lobby).unwrap();
    let old_version = version_of(&good);
    let server = serve(&["--models", dir.to_str().unwrap(), "--poll-interval-ms", "100"]);
    server.wait_ready().await;
    let client = Client::new();

    replace_atomically(&lobby, &good[..good.len() / 2]);
    let listed =
        wait_for_models(&client, &server, "the failure report", |m| !scene_entry(m, "lobby")["error"].is_null()).await;
    let entry = scene_entry(&listed, "lobby");
    assert_eq!(entry["state"], "ready", "{entry}");
    assert!(openapi_validator("SceneStatus").is_valid(entry), "{entry}");
    assert_eq!(entry["version"], old_version.as_str(), "{entry}");
    assert!(entry["error"].as_str().unwrap().contains("lobby.onnx"), "{entry}");
    let (status, body) = relocalize(&client, &server, "/v1/relocalize", FRAMES[0]).await;
    assert_eq!((status, body["model"]["version"].as_str()), (200, Some(old_version.as_str())), "{body}");
    let text = metrics_text(&client, &server).await;
    assert_eq!(metric(&text, r#"effloc_model_reload_failed{scene="lobby"}"#), Some(1.0), "{text}");
    assert_eq!(metric(&text, r#"effloc_model_reloads_total{result="failure",scene="lobby"}"#), Some(1.0), "{text}");
    assert!(server.logs().iter().any(|l| l.contains("model reload failed")), "not in the log");

    let reload = server.url("/v1/models/lobby/reload");
    let r = client.post(&reload).send().await.unwrap();
    assert_eq!(r.status(), 401);
    assert_eq!(r.headers()["www-authenticate"], "Bearer");
    assert_eq!(client.post(&reload).bearer_auth("wrong").send().await.unwrap().status(), 401);
    let r = client.post(&reload).bearer_auth("s3cret-token-0123456789").send().await.unwrap();
    assert_eq!(r.status(), 422);
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["error"]["code"], "reload_failed", "{body}");
    assert!(body["error"]["message"].as_str().unwrap().contains(&old_version), "{body}");
    // It names the file, not where the server keeps it.
    let message = body["error"]["message"].as_str().unwrap();
    assert!(message.contains("lobby.onnx") && !message.contains(&dir.display().to_string()), "{body}");

    // A good new file, through the admin route: loaded and swapped before it answers.
    let staged = scratch_dir("corrupt-replacement-staged");
    let fixed = std::fs::read(scene_file(&staged, "lobby.onnx", "lobby", Some(GARAGE_TRANSLATION_MEAN))).unwrap();
    std::fs::write(&lobby, &fixed).unwrap();
    let r = client.post(&reload).bearer_auth("s3cret-token-0123456789").send().await.unwrap();
    assert_eq!(r.status(), 200);
    let outcome: Value = r.json().await.unwrap();
    assert!(openapi_validator("ReloadOutcome").is_valid(&outcome), "{outcome}");
    assert_eq!(outcome["version"], version_of(&fixed), "{outcome}");
    assert_eq!(outcome["previous_version"], old_version.as_str());
    assert_eq!(outcome["changed"], true);
    let (_, body) = relocalize(&client, &server, "/v1/relocalize", FRAMES[0]).await;
    assert_eq!(body["model"]["version"], version_of(&fixed));
    assert_eq!(scene_entry(&models(&client, &server).await, "lobby")["error"], Value::Null);
    let text = metrics_text(&client, &server).await;
    assert_eq!(metric(&text, r#"effloc_model_reload_failed{scene="lobby"}"#), Some(0.0), "{text}");
    // Again: the bytes are those serving, nothing changes.
    let outcome: Value =
        client.post(&reload).bearer_auth("s3cret-token-0123456789").send().await.unwrap().json().await.unwrap();
    assert_eq!(outcome["changed"], false, "{outcome}");
}

#[tokio::test(flavor = "multi_thread")]
async fn without_an_admin_token_the_reload_route_is_disabled() {
    let server = Server::start(&[]);
    server.wait_ready().await;
    let r = Client::new().post(server.url("/v1/models/fixture/reload")).bearer_auth("x").send().await.unwrap();
    assert_eq!(r.status(), 403);
    assert_eq!(r.json::<Value>().await.unwrap()["error"]["code"], "admin_disabled");
}

/// The `.ort` entries of an optimised-model cache folder (and no half-written ones).
fn cache_entries(cache: &Path) -> Vec<PathBuf> {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(cache).unwrap().map(|e| e.unwrap().path()).collect();
    entries.sort();
    let hidden: Vec<&PathBuf> =
        entries.iter().filter(|p| p.file_name().unwrap().to_string_lossy().starts_with('.')).collect();
    assert!(hidden.is_empty(), "files written aside were left behind: {hidden:?}");
    entries
}

/// A version is optimised once: a restart reads the optimised models from the cache
/// and answers the same poses bit for bit; a damaged entry is optimised again, not a
/// failed scene; the cache stays under its byte cap; a folder others may write is
/// not used (and the service serves without it).
#[tokio::test(flavor = "multi_thread")]
async fn a_scene_loaded_again_reads_its_optimised_model_from_the_cache() {
    let dir = scratch_dir("optimized-cache-models");
    let cache = scratch_dir("optimized-cache");
    scene_file(&dir, "a.onnx", "a", None);
    scene_file(&dir, "b.onnx", "b", Some(GARAGE_TRANSLATION_MEAN));
    let (dir_arg, cache_arg) = (dir.display().to_string(), cache.display().to_string());
    let client = Client::new();
    let serve_with_cache = |extra: &[&str]| {
        let mut args = vec!["--models", &dir_arg, "--default-scene", "a", "--optimized-cache", &cache_arg];
        args.extend_from_slice(extra);
        serve(&args)
    };
    let answers = |server: Server| {
        let client = client.clone();
        async move {
            server.wait_ready().await;
            let mut poses = Vec::new();
            for scene in ["a", "b"] {
                let (status, body) =
                    relocalize(&client, &server, &format!("/v1/scenes/{scene}/relocalize"), FRAMES[0]).await;
                assert_eq!(status, 200, "{body}");
                poses.push((body["position"].clone(), body["orientation"].clone()));
            }
            let text = metrics_text(&client, &server).await;
            let count = |source: &str| {
                metric(&text, &format!("effloc_optimized_models_total{{source=\"{source}\"}}")).unwrap_or(-1.0)
            };
            let counts = (count("optimized"), count("cached"));
            (server, poses, counts)
        }
    };

    // First start: both optimised and kept.
    let (mut server, first, counts) = answers(serve_with_cache(&[])).await;
    assert_eq!(counts, (2.0, 0.0), "a cold cache optimises every version");
    server.signal_terminate();
    server.wait_exit(Duration::from_secs(30));
    let entries = cache_entries(&cache);
    assert_eq!(entries.len(), 2, "one entry per version: {entries:?}");

    // Restart: read back, the same answers.
    let (mut server, again, counts) = answers(serve_with_cache(&[])).await;
    assert_eq!(counts, (0.0, 2.0), "a restart optimises nothing");
    assert_eq!(again, first, "a cached optimised model answers exactly as a fresh one");
    server.signal_terminate();
    server.wait_exit(Duration::from_secs(30));

    // A damaged entry (here cut in half) is optimised again and replaced.
    let damaged = &entries[0];
    let whole = std::fs::read(damaged).unwrap();
    std::fs::write(damaged, &whole[..whole.len() / 2]).unwrap();
    let (mut server, after_damage, counts) = answers(serve_with_cache(&[])).await;
    assert_eq!(counts, (1.0, 1.0), "only the damaged entry is optimised again");
    assert_eq!(after_damage, first);
    assert!(
        server.logs().iter().any(|l| l.contains("the cached optimised model did not load")),
        "the damaged entry is reported"
    );
    // (Optimising is not byte-for-byte repeatable: the next start shows the entry whole.)
    assert!(std::fs::metadata(damaged).unwrap().len() > whole.len() as u64 / 2, "the damaged entry is written anew");
    server.signal_terminate();
    server.wait_exit(Duration::from_secs(30));

    // A third version with a cap of one entry: the cache keeps the newest only.
    scene_file(&dir, "c.onnx", "c", Some("[7.0, 7.0, 7.0]"));
    let one_entry = (whole.len() + 1).to_string();
    let (mut server, _, counts) = answers(serve_with_cache(&["--optimized-cache-bytes", &one_entry])).await;
    assert_eq!(counts, (1.0, 2.0), "the rewritten entry is read back; only the new version is optimised");
    server.signal_terminate();
    server.wait_exit(Duration::from_secs(30));
    assert_eq!(cache_entries(&cache).len(), 1, "the cap holds one entry");

    // A folder anyone may write is not trusted: a warning, then loads without it.
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&cache, std::fs::Permissions::from_mode(0o777)).unwrap();
    let (server, unusable, counts) = answers(serve_with_cache(&[])).await;
    assert_eq!(counts, (3.0, 0.0), "without the cache every load optimises");
    assert_eq!(unusable, first);
    assert!(server.logs().iter().any(|l| l.contains("others may write to it")), "the refusal says why");
}

/// A version's first load (nothing cached) answers on the session that optimised it
/// and settles onto its own sessions after (full EffLoc fp32: the workers' one and the
/// lone-request one): the same poses before and after, the settling gauge back at 0,
/// the lone-request session serving once settled. A load from the cache serves on its
/// own sessions at once, with the same answers, and has nothing to settle.
#[tokio::test(flavor = "multi_thread")]
async fn a_first_load_answers_on_its_optimising_session_then_settles() {
    let dir = scratch_dir("settling-models");
    let cache = scratch_dir("settling-cache");
    let zoo = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/zoo/synthetic-room.onnx");
    std::fs::copy(&zoo, dir.join("room.onnx")).unwrap();
    let (dir_arg, cache_arg) = (dir.display().to_string(), cache.display().to_string());
    let args = ["--models", dir_arg.as_str(), "--optimized-cache", cache_arg.as_str(), "--lone-request-threads", "2"];
    let client = Client::new();
    let pose = |body: &Value| -> Vec<f64> {
        let p = (0..3).map(|i| &body["position"][i]);
        let q = ["w", "x", "y", "z"].map(|k| &body["orientation"][k]);
        p.chain(q).map(|v| v.as_f64().expect("a pose component")).collect()
    };
    let lone_batches = |text: &str| metric(text, "effloc_lone_request_batches_total").expect("the lone-batch counter");
    let loaded_line = |server: &Server| {
        server.logs().into_iter().find(|l| l.contains("\"scene loaded\"")).expect("a `scene loaded` line")
    };

    let mut server = serve(&args);
    server.wait_answering().await;
    let line = loaded_line(&server);
    assert!(line.contains("\"settles\":true") && line.contains("\"optimized_model\":\"optimized\""), "{line}");
    let settling = |text: &str| metric(text, "effloc_scene_versions_settling").expect("the settling gauge");
    let settling_before = settling(&metrics_text(&client, &server).await);
    let (status, body) = relocalize(&client, &server, "/v1/relocalize", FRAMES[0]).await;
    assert_eq!(status, 200, "{body}");
    let at_ready = pose(&body);
    let text = metrics_text(&client, &server).await;
    if settling_before == 1.0 && settling(&text) == 1.0 {
        // Unsettled throughout: it ran on the optimising session, which has no lone one.
        assert_eq!(lone_batches(&text), 0.0, "an unsettled version has no lone-request session");
        println!("the request at ready ran on the optimising session");
    } else {
        println!("the version settled around the request at ready (gauge {settling_before} before)");
    }
    server.wait_settled().await;
    assert!(server.logs().iter().any(|l| l.contains("scene settled")), "the settle is logged");
    let before = lone_batches(&metrics_text(&client, &server).await);
    let (status, body) = relocalize(&client, &server, "/v1/relocalize", FRAMES[0]).await;
    assert_eq!(status, 200, "{body}");
    let settled = pose(&body);
    let text = metrics_text(&client, &server).await;
    assert_eq!(lone_batches(&text), before + 1.0, "once settled, a lone request runs on the lone-request session");
    assert_eq!(metric(&text, "effloc_scene_versions_settling"), Some(0.0));
    let worst = at_ready.iter().zip(&settled).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
    println!("optimising session vs own sessions: max |difference| = {worst:.2e}");
    assert!(worst <= 1e-5, "the optimising session answers as the version's own sessions: {at_ready:?} vs {settled:?}");
    server.signal_terminate();
    server.wait_exit(Duration::from_secs(30));

    // From the cache: on its own sessions at once.
    let server = serve(&args);
    server.wait_answering().await;
    let line = loaded_line(&server);
    assert!(
        line.contains("\"settles\":false") && line.contains("\"lone_request_session\":true"),
        "a cached load serves on its own sessions: {line}"
    );
    assert_eq!(metric(&metrics_text(&client, &server).await, "effloc_scene_versions_settling"), Some(0.0));
    let (status, body) = relocalize(&client, &server, "/v1/relocalize", FRAMES[0]).await;
    assert_eq!(status, 200, "{body}");
    assert_eq!(pose(&body), settled, "the cached version answers as the settled one, bit for bit");
}

/// Start-up loads its scenes side by side and, where the cap has room for a version
/// twice (an unsettled version holds its optimising session and the bytes of its own),
/// settles them once the service is ready instead of beside the next loads: every
/// `scene settled` line after the warm-ups and the `start-up done` line, which counts
/// them. A cap with room for each version once settles every one as it loads, one with
/// room for one more defers the first only; every scene answers as its own file says.
#[tokio::test(flavor = "multi_thread")]
async fn start_up_settles_its_first_loads_once_ready_while_the_cap_has_room() {
    let dir = scratch_dir("start-up-settles");
    let files: Vec<PathBuf> = (0..3)
        .map(|i| scene_file(&dir, &format!("s{i}.onnx"), &format!("s{i}"), (i == 1).then_some(GARAGE_TRANSLATION_MEAN)))
        .collect();
    let costs: Vec<u64> =
        files.iter().map(|f| effloc::scenes::residency::expected_bytes(std::fs::metadata(f).unwrap().len())).collect();
    let all_once: u64 = costs.iter().sum();
    let client = Client::new();
    // (cap, how many versions settle after start-up); `None`: the default cap (half the memory).
    for (cap, deferred) in [(None, 3), (Some(all_once), 0), (Some(all_once + costs[0]), 1)] {
        let cache = scratch_dir("start-up-settles-cache");
        let (dir_arg, cache_arg) = (dir.display().to_string(), cache.display().to_string());
        let cap_arg = cap.map(|c| c.to_string());
        let mut args = vec!["--models", dir_arg.as_str(), "--optimized-cache", cache_arg.as_str()];
        args.extend(["--max-concurrent-loads", "2", "--poll-interval-ms", "0"]);
        if let Some(cap) = &cap_arg {
            args.extend(["--max-resident-bytes", cap.as_str()]);
        }
        let server = serve(&args);
        server.wait_ready().await;
        let logs = server.logs();
        let lines = |what: &str| -> Vec<usize> { (0..logs.len()).filter(|&i| logs[i].contains(what)).collect() };
        let (loaded, warmed, settled) = (lines("\"scene loaded\""), lines("scene warmed up"), lines("scene settled"));
        assert_eq!((loaded.len(), warmed.len(), settled.len()), (3, 3, 3), "cap {cap:?}:\n{}", logs.join("\n"));
        let done = lines("start-up done");
        match deferred {
            0 => assert!(done.is_empty(), "nothing waits for start-up with no room: {:?}", done),
            n => {
                assert_eq!(done.len(), 1, "cap {cap:?}");
                let line = &logs[done[0]];
                assert!(line.contains(&format!("\"versions\":{n}")), "cap {cap:?}: {line}");
                let after: Vec<&usize> = settled.iter().filter(|&&i| i > done[0]).collect();
                assert!(after.len() >= n, "cap {cap:?}: {n} settles after start-up, lines {settled:?} vs {done:?}");
                assert!(warmed.iter().all(|&w| w < done[0]), "start-up is done after its warm-ups");
            }
        }
        let mut positions = Vec::new();
        for i in 0..3 {
            let (status, body) = relocalize(&client, &server, &format!("/v1/scenes/s{i}/relocalize"), FRAMES[0]).await;
            assert_eq!(status, 200, "{body}");
            assert_eq!(body["model"]["scene"], format!("s{i}"));
            positions.push(position(&body));
        }
        assert!(max_difference(positions[0], positions[2]) < 1e-6, "s0 and s2 are the same network and statistics");
        assert!(max_difference(positions[0], positions[1]) > 10.0, "s1's translation statistics move its poses");
    }
}

/// Loads after start-up wait for a load place (`--max-concurrent-loads`): four cold
/// scenes requested at once load one at a time under a bound of 1, and all four answer;
/// without the bound they overlap (so the gauge this reads would show a broken bound).
#[tokio::test(flavor = "multi_thread")]
async fn cold_loads_beyond_the_bound_wait_their_turn() {
    let dir = scratch_dir("concurrent-loads");
    let int8 = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/zoo/synthetic-room-int8.onnx");
    for i in 0..4 {
        let scene = format!("s{i}");
        model_with_metadata(&int8, &dir.join(format!("{scene}.onnx")), &[("effloc.scene", &scene)]);
    }
    let dir_arg = dir.display().to_string();
    let client = Client::new();
    let mut peaks = Vec::new();
    for bound in ["1", "4"] {
        // No cache: every load optimises, long enough to be seen running. The last of
        // four loads in turn waits for all four: a request timeout to match.
        let server = serve(&[
            "--models",
            &dir_arg,
            "--preload",
            "none",
            "--max-concurrent-loads",
            bound,
            "--optimized-cache-bytes",
            "0",
            "--request-timeout-ms",
            "120000",
        ]);
        server.wait_ready().await;
        let server = Arc::new(server);
        let requests: Vec<_> = (0..4)
            .map(|i| {
                let (client, server) = (client.clone(), server.clone());
                tokio::spawn(async move {
                    relocalize(&client, &server, &format!("/v1/scenes/s{i}/relocalize"), FRAMES[0]).await
                })
            })
            .collect();
        let mut peak = 0.0f64;
        while !requests.iter().all(|r| r.is_finished()) {
            let running = metric(&metrics_text(&client, &server).await, "effloc_scene_loads_running").unwrap();
            peak = peak.max(running);
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        for request in requests {
            let (status, body) = request.await.unwrap();
            assert_eq!(status, 200, "{body}");
            assert!(body["timing"]["load_ms"].as_f64().unwrap() > 0.0, "each was a cold load: {body}");
        }
        peaks.push(peak);
    }
    assert_eq!(peaks[0], 1.0, "a bound of 1 runs one load at a time");
    assert!(peaks[1] >= 2.0, "without the bound the loads overlap: peak {}", peaks[1]);
}

/// Removing a file removes its scene (new requests: 404) after the requests it had
/// admitted are answered; adding one adds a scene; SIGHUP triggers both.
#[tokio::test(flavor = "multi_thread")]
async fn sighup_removes_and_adds_scenes_and_removal_drains() {
    let dir = scratch_dir("remove-and-add");
    scene_file(&dir, "lobby.onnx", "lobby", None);
    let garage = scene_file(&dir, "garage.onnx", "garage", Some(GARAGE_TRANSLATION_MEAN));
    // One worker, batches that wait 1.5 s to fill: garage's requests stay queued.
    let server = serve(&[
        "--models",
        dir.to_str().unwrap(),
        "--default-scene",
        "lobby",
        "--poll-interval-ms",
        "0",
        "--inference-workers",
        "1",
        "--max-batch",
        "64",
        "--max-delay-ms",
        "1500",
    ]);
    server.wait_ready().await;
    let client = Client::new();
    let queued: Vec<_> = (0..4)
        .map(|_| {
            let (client, url) = (client.clone(), server.url("/v1/scenes/garage/relocalize"));
            tokio::spawn(async move {
                let r = client.post(url).header("content-type", "image/jpeg").body(fixture(FRAMES[0])).send().await;
                let r = r.expect("accepted request answered");
                (r.status().as_u16(), r.json::<Value>().await.unwrap())
            })
        })
        .collect();
    let deadline = Instant::now() + Duration::from_secs(10);
    while metric(&metrics_text(&client, &server).await, r#"effloc_queue_depth{scene="garage"}"#) != Some(4.0) {
        assert!(Instant::now() < deadline, "garage's requests never queued");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    std::fs::remove_file(&garage).unwrap();
    scene_file(&dir, "attic.onnx", "attic", None);
    std::fs::write(dir.join("broken.onnx"), b"not a model").unwrap();
    server.signal(libc::SIGHUP);
    let listed = wait_for_models(&client, &server, "the removal and the additions", |m| {
        let scenes: Vec<&str> = m["models"].as_array().unwrap().iter().filter_map(|e| e["scene"].as_str()).collect();
        scenes == ["attic", "lobby", "broken"] && scene_entry(m, "broken")["state"] == "failed"
    })
    .await;
    // A new file that does not load is listed with its reason, and harms no other scene.
    let broken = scene_entry(&listed, "broken");
    assert!(broken["error"].as_str().unwrap().contains("broken.onnx"), "{broken}");
    assert!(openapi_validator("SceneStatus").is_valid(broken), "{broken}");
    assert_eq!(scene_entry(&listed, "attic")["state"], "ready");
    let (status, body) = relocalize(&client, &server, "/v1/scenes/garage/relocalize", FRAMES[0]).await;
    assert_eq!(status, 404, "{body}");
    for request in queued {
        let (status, body) = request.await.unwrap();
        assert_eq!(status, 200, "an admitted request was dropped with its scene: {body}");
        assert_eq!(body["model"]["scene"], "garage");
    }
    let (status, body) = relocalize(&client, &server, "/v1/scenes/attic/relocalize", FRAMES[0]).await;
    assert_eq!((status, body["model"]["scene"].as_str()), (200, Some("attic")), "{body}");
    // The removed scene's series are gone: the label is bounded by the scenes loaded.
    let text = metrics_text(&client, &server).await;
    assert!(!text.contains(r#"scene="garage""#), "{text}");
    assert!(text.contains(r#"effloc_scene_ready{scene="attic"} 1"#), "{text}");
}

/// One worker, batches of two: a deep backlog in one scene, then one frame for
/// another. Taking turns, the quiet scene's frame runs in the next batch; first come
/// first served, it would wait for the whole backlog.
#[tokio::test(flavor = "multi_thread")]
async fn a_busy_scene_cannot_starve_a_quiet_one() {
    let dir = scratch_dir("fairness");
    scene_file(&dir, "busy.onnx", "busy", None);
    scene_file(&dir, "quiet.onnx", "quiet", None);
    let server = serve(&[
        "--models",
        dir.to_str().unwrap(),
        "--inference-workers",
        "1",
        "--lone-request-threads",
        "0",
        "--max-batch",
        "2",
        // 40 uploads at once from this one address: the per-address bound is not what
        // this measures.
        "--max-uploads-per-peer",
        "0",
    ]);
    server.wait_ready().await;
    let client = Client::new();
    let backlog = 40;
    let busy_done = Arc::new(AtomicUsize::new(0));
    let busy: Vec<_> = (0..backlog)
        .map(|_| {
            let (client, url, done) = (client.clone(), server.url("/v1/scenes/busy/relocalize"), busy_done.clone());
            tokio::spawn(async move {
                let r = client.post(url).header("content-type", "image/jpeg").body(fixture(FRAMES[1])).send().await;
                let status = r.expect("answered").status().as_u16();
                done.fetch_add(1, Ordering::SeqCst);
                status
            })
        })
        .collect();
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let text = metrics_text(&client, &server).await;
        if metric(&text, r#"effloc_admitted_requests{scene="busy"}"#).unwrap_or(0.0) >= (backlog - 4) as f64 {
            break;
        }
        assert!(Instant::now() < deadline, "the backlog never formed");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let done_before = busy_done.load(Ordering::SeqCst);
    let (status, body) = relocalize(&client, &server, "/v1/scenes/quiet/relocalize", FRAMES[0]).await;
    let done_during = busy_done.load(Ordering::SeqCst) - done_before;
    assert_eq!(status, 200, "{body}");
    for request in busy {
        assert_eq!(request.await.unwrap(), 200);
    }
    let waiting = backlog - done_before;
    println!("quiet frame answered while {done_during} of {waiting} waiting busy frames were answered");
    assert!(done_during * 2 < waiting, "the quiet frame waited for {done_during} of {waiting} busy frames");
}

/// More scenes than memory: 200 scene files (190 copies of the tiny fixture and 10 of
/// the INT8 room model, each under its own name with its own translation statistics)
/// in a service whose resident cap holds about 20 of them. Clients cycling through
/// every scene twice get only 200s, each with its own scene's pose; the scenes load on
/// request and the least recently used are evicted; the resident bytes never pass the
/// cap, and neither does the process's RSS growth.
#[tokio::test(flavor = "multi_thread")]
async fn two_hundred_scenes_share_a_cap_of_twenty() {
    const TINY: usize = 190;
    const INT8: usize = 10;
    let dir = scratch_dir("two-hundred");
    let int8 = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/zoo/synthetic-room-int8.onnx");
    let scene_of = |i: usize| format!("s{i:03}");
    let mean_of = |i: usize| format!("[{i}.0, 0.0, 0.0]");
    for i in 0..TINY + INT8 {
        let source = if i < TINY { fixtures().join("tiny.onnx") } else { int8.clone() };
        let (scene, mean) = (scene_of(i), mean_of(i));
        let replace = [("effloc.scene", scene.as_str()), ("effloc.translation_mean", mean.as_str())];
        model_with_metadata(&source, &dir.join(format!("{scene}.onnx")), &replace);
    }
    let cost = |path: PathBuf| effloc::scenes::residency::expected_bytes(std::fs::metadata(path).unwrap().len());
    let (tiny_cost, int8_cost) = (cost(dir.join("s000.onnx")), cost(dir.join(format!("{}.onnx", scene_of(TINY)))));
    let cap = 2 * int8_cost + 18 * tiny_cost;
    let server = serve(&[
        "--models",
        dir.to_str().unwrap(),
        "--preload",
        "none",
        "--max-resident-bytes",
        &cap.to_string(),
        "--poll-interval-ms",
        "0",
        // Residency under churn is what this measures, not the pacing of cold loads.
        "--max-cold-loads-per-minute",
        "0",
    ]);
    server.wait_ready().await;
    let client = Client::new();
    let listed = models(&client, &server).await;
    let states: Vec<&str> = listed["models"].as_array().unwrap().iter().map(|m| m["state"].as_str().unwrap()).collect();
    assert_eq!(states.len(), TINY + INT8);
    assert!(states.iter().all(|s| *s == "on_disk"), "nothing loads before its request: {states:?}");
    assert!(openapi_validator("SceneStatus").is_valid(scene_entry(&listed, "s000")));

    // Position of each scene = the frame's regressed position + its translation mean
    // (the network and its std are the same in every copy of one model).
    let (_, base_tiny) = relocalize(&client, &server, "/v1/scenes/s000/relocalize", FRAMES[0]).await;
    let (_, base_int8) =
        relocalize(&client, &server, &format!("/v1/scenes/{}/relocalize", scene_of(TINY)), FRAMES[0]).await;
    let (base_tiny, base_int8) = (position(&base_tiny), position(&base_int8));
    // The process with ONNX Runtime initialised and two scenes (inside the cap) resident.
    let rss_at_start = server.memory().0;
    let next = Arc::new(AtomicUsize::new(0));
    let peak_resident = Arc::new(AtomicUsize::new(0));
    let started = Instant::now();
    let clients: Vec<_> = (0..4)
        .map(|_| {
            let (client, next, peak) = (client.clone(), next.clone(), peak_resident.clone());
            let url = server.url("");
            tokio::spawn(async move {
                let mut cold = 0usize;
                loop {
                    let n = next.fetch_add(1, Ordering::SeqCst);
                    if n >= 2 * (TINY + INT8) {
                        return cold;
                    }
                    let i = n % (TINY + INT8);
                    let r = client
                        .post(format!("{url}/v1/scenes/s{i:03}/relocalize"))
                        .header("content-type", "image/jpeg")
                        .body(fixture(FRAMES[0]))
                        .send()
                        .await
                        .unwrap();
                    let status = r.status().as_u16();
                    let body: Value = r.json().await.unwrap();
                    assert_eq!(status, 200, "scene s{i:03}: {body}");
                    assert_eq!(body["model"]["scene"], format!("s{i:03}"));
                    let (base, of) = if i < TINY { (base_tiny, 0) } else { (base_int8, TINY) };
                    let expected = [base[0] + (i - of) as f64, base[1], base[2]];
                    assert!(max_difference(position(&body), expected) < 1e-3, "s{i:03}: {body} vs {expected:?}");
                    if body["timing"]["load_ms"].as_f64().unwrap() > 0.0 {
                        cold += 1;
                    }
                    let metrics = client.get(format!("{url}/metrics")).bearer_auth(ADMIN_TOKEN).send().await;
                    let text = metrics.unwrap().text().await.unwrap();
                    let resident = metric(&text, "effloc_resident_bytes").unwrap() as usize;
                    peak.fetch_max(resident, Ordering::SeqCst);
                }
            })
        })
        .collect();
    let mut cold = 0;
    for c in clients {
        cold += c.await.unwrap();
    }
    let elapsed = started.elapsed();
    let text = metrics_text(&client, &server).await;
    let loads = metric(&text, r#"effloc_scene_loads_total{outcome="loaded"}"#).unwrap();
    let evictions = metric(&text, "effloc_scene_evictions_total").unwrap();
    let resident_scenes = metric(&text, "effloc_resident_scenes").unwrap();
    let (rss, hwm) = server.memory();
    println!(
        "{} requests in {elapsed:?}: {cold} cold (load_ms > 0), {loads} loads, {evictions} evictions, {resident_scenes} resident; \
         cap {} MiB, peak resident {} MiB; RSS {} MiB with 2 scenes, {} MiB after (peak {} MiB, with loads in flight)",
        4 * (TINY + INT8) / 2,
        cap >> 20,
        peak_resident.load(Ordering::SeqCst) >> 20,
        rss_at_start >> 20,
        rss >> 20,
        hwm >> 20
    );
    assert!(peak_resident.load(Ordering::SeqCst) as u64 <= cap, "the resident bytes passed the cap");
    // Two passes over 200 scenes with room for ~20: nearly every request is cold.
    assert!(loads >= (2 * (TINY + INT8) - 40) as f64, "{loads} loads");
    assert!(evictions >= loads - 22.0, "{evictions} evictions for {loads} loads");
    assert!(resident_scenes <= 20.0 + 2.0, "{resident_scenes} resident");
    // What was loaded and evicted went back: the process grew by no more than the cap
    // (plus the shared arena's growth and the allocator's slack, 64 MiB). Loads in
    // flight hold their file's bytes and ONNX Runtime's graph beside the cap: the peak
    // is printed above, not bounded here.
    assert!(
        rss <= rss_at_start + cap + (64 << 20),
        "RSS {} MiB from {} MiB, cap {} MiB",
        rss >> 20,
        rss_at_start >> 20,
        cap >> 20
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn a_reload_that_grows_a_scene_makes_room_under_the_cap() {
    let dir = scratch_dir("reload-under-cap");
    let zoo = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/zoo");
    for scene in ["atrium", "lobby", "garage"] {
        scene_file(&dir, &format!("{scene}.onnx"), scene, None);
    }
    let cost = |path: &Path| effloc::scenes::residency::expected_bytes(std::fs::metadata(path).unwrap().len());
    let staged = scratch_dir("reload-under-cap-staged");
    let int8 = staged.join("garage-int8.onnx");
    model_with_metadata(&zoo.join("synthetic-room-int8.onnx"), &int8, &[("effloc.scene", "garage")]);
    let fp32 = staged.join("lobby-fp32.onnx");
    model_with_metadata(&zoo.join("synthetic-room.onnx"), &fp32, &[("effloc.scene", "lobby")]);
    let (tiny_cost, int8_cost) = (cost(&dir.join("atrium.onnx")), cost(&int8));
    // Three tiny scenes fit, and one tiny with the INT8 one; two tiny with it do not.
    let cap = tiny_cost + int8_cost + tiny_cost / 2;
    assert!(cost(&fp32) > cap, "the fp32 model must not fit the cap at all");
    let token = ADMIN_TOKEN;
    let server = serve(&[
        "--models",
        dir.to_str().unwrap(),
        "--max-resident-bytes",
        &cap.to_string(),
        "--poll-interval-ms",
        "0",
    ]);
    server.wait_ready().await;
    let client = Client::new();
    // Used in this order: atrium is the least recently used.
    for scene in ["atrium", "lobby", "garage"] {
        let (status, body) = relocalize(&client, &server, &format!("/v1/scenes/{scene}/relocalize"), FRAMES[0]).await;
        assert_eq!(status, 200, "{body}");
    }
    let reload = |scene: &str| client.post(server.url(&format!("/v1/models/{scene}/reload"))).bearer_auth(token).send();

    // garage grows (tiny -> INT8): atrium makes room for it.
    std::fs::copy(&int8, dir.join("garage.onnx")).unwrap();
    let r = reload("garage").await.unwrap();
    assert_eq!(r.status(), 200);
    let outcome: Value = r.json().await.unwrap();
    assert_eq!(outcome["changed"], true, "{outcome}");
    let listed = models(&client, &server).await;
    let state = |scene: &str| scene_entry(&listed, scene)["state"].as_str().unwrap().to_string();
    assert_eq!((state("atrium"), state("lobby"), state("garage")), ("on_disk".into(), "ready".into(), "ready".into()));
    let text = metrics_text(&client, &server).await;
    assert_eq!(metric(&text, "effloc_scene_evictions_total"), Some(1.0), "{text}");
    let resident = metric(&text, "effloc_resident_bytes").unwrap();
    assert_eq!(resident, (tiny_cost + int8_cost) as f64, "{text}");
    assert!(resident <= cap as f64);
    let (status, body) = relocalize(&client, &server, "/v1/scenes/garage/relocalize", FRAMES[0]).await;
    assert_eq!((status, body["model"]["precision"].as_str()), (200, Some("int8")), "{body}");

    // lobby would need more than the whole cap: refused, the old version serves on.
    let old_lobby = version_of(&std::fs::read(dir.join("lobby.onnx")).unwrap());
    std::fs::copy(&fp32, dir.join("lobby.onnx")).unwrap();
    let r = reload("lobby").await.unwrap();
    assert_eq!(r.status(), 422);
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["error"]["code"], "reload_failed", "{body}");
    assert!(body["error"]["message"].as_str().unwrap().contains("--max-resident-bytes"), "{body}");
    let (status, body) = relocalize(&client, &server, "/v1/scenes/lobby/relocalize", FRAMES[0]).await;
    assert_eq!((status, body["model"]["version"].as_str()), (200, Some(old_lobby.as_str())), "{body}");
    let text = metrics_text(&client, &server).await;
    assert!(metric(&text, "effloc_resident_bytes").unwrap() <= cap as f64, "{text}");
    std::fs::remove_dir_all(&dir).unwrap();
    std::fs::remove_dir_all(&staged).unwrap();
}

/// A client naming one cold scene after another, beside a client of one resident
/// scene, with room for two scenes: at `--max-cold-loads-per-minute 12` (a burst of 3)
/// the cycling client gets one load into the free room and its burst of loads that
/// evict, then 503 `scene_loading` with
/// Retry-After, and neither loads nor evicts anything more; the other client's scene
/// stays resident (every answer warm). Unbounded (0), the same run loads and evicts
/// on every cycling request (the resident scene, used between them, is the most
/// recently used and stays: what pacing saves there is the loads' cores).
#[tokio::test(flavor = "multi_thread")]
async fn a_client_cycling_through_cold_scenes_is_paced() {
    const SCENES: usize = 8;
    let dir = scratch_dir("cold-cycling");
    for i in 0..SCENES {
        let (scene, mean) = (format!("s{i}"), format!("[{i}.0, 0.0, 0.0]"));
        let replace = [("effloc.scene", scene.as_str()), ("effloc.translation_mean", mean.as_str())];
        model_with_metadata(&fixtures().join("tiny.onnx"), &dir.join(format!("{scene}.onnx")), &replace);
    }
    let cost = effloc::scenes::residency::expected_bytes(std::fs::metadata(dir.join("s0.onnx")).unwrap().len());
    let client = Client::new();
    let mut runs = Vec::new();
    for per_minute in ["12", "0"] {
        let server = serve(&[
            "--models",
            dir.to_str().unwrap(),
            "--default-scene",
            "s0",
            "--preload",
            "none",
            "--max-resident-bytes",
            &(2 * cost).to_string(),
            "--poll-interval-ms",
            "0",
            "--max-cold-loads-per-minute",
            per_minute,
        ]);
        server.wait_ready().await;
        let (mut paced, mut warm_answers) = (0, 0);
        let started = Instant::now();
        for round in 0..3 {
            for i in 1..SCENES {
                let r = client
                    .post(server.url(&format!("/v1/scenes/s{i}/relocalize")))
                    .header("content-type", "image/jpeg")
                    .body(fixture(FRAMES[0]))
                    .send()
                    .await
                    .unwrap();
                let status = r.status().as_u16();
                let retry_after = r.headers().get("retry-after").map(|v| v.to_str().unwrap().to_string());
                let body: Value = r.json().await.unwrap();
                match status {
                    200 => assert_eq!(body["model"]["scene"], format!("s{i}"), "{body}"),
                    503 => {
                        assert_eq!(body["error"]["code"], "scene_loading", "round {round}, s{i}: {body}");
                        assert!(openapi_validator("Error").is_valid(&body), "{body}");
                        let seconds: u64 = retry_after.expect("a Retry-After").parse().unwrap();
                        assert!((1..=5).contains(&seconds), "Retry-After {seconds} at 12 loads a minute");
                        paced += 1;
                    }
                    other => panic!("s{i}: {other} {body}"),
                }
                let (status, body) = relocalize(&client, &server, "/v1/relocalize", FRAMES[0]).await;
                assert_eq!(status, 200, "{body}");
                if body["timing"]["load_ms"].as_f64().unwrap() == 0.0 {
                    warm_answers += 1;
                }
            }
        }
        let elapsed = started.elapsed();
        if per_minute == "12" {
            // gRPC says the same, with the wait as gRPC's retry pushback.
            let mut grpc = RelocalizerClient::connect(format!("http://{}", server.grpc)).await.unwrap();
            let request = RelocalizeRequest {
                image: fixture(FRAMES[0]),
                frame_id: "f".into(),
                scene: "s7".into(),
                ..Default::default()
            };
            let status = grpc.relocalize(request).await.unwrap_err();
            assert_eq!(status.code(), Code::Unavailable, "{status:?}");
            assert!(status.message().starts_with("scene_loading:"), "{status:?}");
            let pushback: u64 =
                status.metadata().get("grpc-retry-pushback-ms").unwrap().to_str().unwrap().parse().unwrap();
            assert!((1..=5000).contains(&pushback), "{pushback} ms");
        }
        let text = metrics_text(&client, &server).await;
        let count = |name: &str| metric(&text, name).unwrap();
        let (loads, refused, evictions) = (
            count(r#"effloc_scene_loads_total{outcome="loaded"}"#),
            count(r#"effloc_scene_loads_total{outcome="paced"}"#),
            count("effloc_scene_evictions_total"),
        );
        println!(
            "--max-cold-loads-per-minute {per_minute}: 21 cycling requests in {elapsed:?}: {loads} loads, {refused} paced \
             (503), {evictions} evictions; the resident scene's client: {warm_answers} of 21 answers warm"
        );
        runs.push((loads, paced, evictions, warm_answers, elapsed));
    }
    let (loads, paced, evictions, warm, elapsed) = runs[0];
    // One into the free room (not paced), the burst, and one a 5 s for the time it took.
    let allowed = 1.0 + 3.0 + (elapsed.as_secs_f64() / 5.0).floor();
    assert!(loads <= allowed && evictions <= allowed, "{loads} loads, {evictions} evictions in {elapsed:?}");
    // The others found their scene resident (the one the last load brought in).
    assert!(paced as f64 >= 21.0 - loads - 3.0 && paced >= 15, "{paced} paced, {loads} loads");
    assert_eq!(warm, 21, "the resident scene stayed resident");
    let (loads, paced, evictions, _, _) = runs[1];
    assert_eq!((loads, paced), (21.0, 0), "unbounded, every cycling request loads");
    assert!(evictions >= 20.0, "{evictions} evictions unbounded");
}
