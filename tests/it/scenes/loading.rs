//! Loading a version: the optimised-model cache, answering on the optimising session
//! then settling, start-up's settling, the bound on loads at once.

use super::*;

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
