//! Files replaced, broken, removed and added while serving: versions swap without an
//! error, a broken file leaves the old version serving, removal drains.

use super::*;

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
