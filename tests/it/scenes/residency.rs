//! More scenes than memory: loads on request, least recently used evicted under the
//! cap, a growing reload makes room, a client cycling through cold scenes is paced.

use super::*;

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
