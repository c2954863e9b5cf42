//! Each scene answers with its own poses, over HTTP and gRPC; the default route; a
//! busy scene cannot starve a quiet one.

use super::*;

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
