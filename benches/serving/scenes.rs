//! Many scenes in one service: start-up, memory and load time per scene, throughput
//! with 1 and 8 scenes, cold against warm requests, and fairness between scenes.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::common::*;
use crate::Options;

/// A model repository of `n` scenes (`s0`..), each the trained model under another
/// scene name: `target/bench/scenes/<n>/s<i>.onnx`.
pub fn scene_repository(n: usize) -> PathBuf {
    scene_repository_of("models/zoo/synthetic-room.onnx", n)
}

/// `n` copies of `model` under scene names `s0`.. : `target/bench/scenes/<file stem>-<n>/`.
pub fn scene_repository_of(model: &str, n: usize) -> PathBuf {
    let stem = Path::new(model).file_stem().expect("a model file").to_string_lossy().into_owned();
    let model = std::fs::read(model).expect("the trained zoo model");
    let dir = Path::new("target/bench/scenes").join(format!("{stem}-{n}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create the repository folder");
    for i in 0..n {
        let scene = format!("s{i}");
        let bytes = effloc::onnx_metadata::with_metadata(&model, &[("effloc.scene", &scene)]).unwrap();
        std::fs::write(dir.join(format!("{scene}.onnx")), bytes).expect("write a scene");
    }
    dir
}

pub fn start_repository(binary: &Path, repository: &Path, extra: &[&str]) -> Server {
    let repository = repository.to_str().expect("UTF-8 path");
    let mut args = vec!["--models", repository, "--poll-interval-ms", "0"];
    args.extend_from_slice(extra);
    Server::effloc(binary, &args)
}

/// Serves `repository` (scenes `s0`..`s{n-1}`) with `extra` flags until ready, then one
/// second of requests to every scene: (seconds to /readyz, RSS when ready and settled,
/// RSS after the requests), in MiB. The server stops when this returns.
pub fn start_and_touch(binary: &Path, repository: &Path, n: usize, extra: &[&str]) -> (f64, f64, f64) {
    let started = Instant::now();
    let server = start_repository(binary, repository, extra);
    wait_for(&server.addr, "/readyz", "effloc --models");
    let ready_s = started.elapsed().as_secs_f64();
    wait_settled(&server.addr);
    let (rss_ready, _) = rss_mib(server.pid());
    let paths: Vec<String> = (0..n).map(|i| format!("/v1/scenes/s{i}/relocalize")).collect();
    let paths: Vec<&str> = paths.iter().map(String::as_str).collect();
    assert_eq!(wrk_paths(&server.addr, 1, 1, &paths).errors, 0, "errors while touching every scene");
    (ready_s, rss_ready, rss_mib(server.pid()).0)
}

/// How long a scene takes to load, read to ready: start-up to /readyz with 1 and with
/// 8 full-EffLoc scenes (the slope is one scene's load and warm-up), for this build
/// with an empty optimised-model cache (every version optimised, a scene's first
/// load) and with a warm one (a scene loaded again: after an eviction or a restart),
/// beside `baseline`'s; the configurations interleaved, alternating their order. Then
/// the cold requests' `load_ms` with `--preload none`, empty against warm cache.
pub fn loads(effloc: &Path, baseline: Option<&Path>, o: &Options) -> String {
    let cache = Path::new("target/bench/optimized-cache");
    let cache_arg = cache.to_str().expect("UTF-8 path");
    let empty_cache = || {
        let _ = std::fs::remove_dir_all(cache);
    };
    // (label, binary, whether the cache is emptied before each start)
    let mut configs: Vec<(&str, &Path, Option<bool>)> = vec![
        ("this build, first load (empty cache)", effloc, Some(true)),
        ("this build, loaded again (cache)", effloc, Some(false)),
    ];
    if let Some(baseline) = baseline {
        configs.push(("baseline", baseline, None));
    }
    let repositories = [(1usize, scene_repository(1)), (8, scene_repository(8))];
    let mut ready: Vec<Vec<Vec<f64>>> = vec![vec![Vec::new(); repositories.len()]; configs.len()];
    let mut settled = ready.clone();
    for round in 0..o.rounds {
        let mut order: Vec<usize> = (0..configs.len()).collect();
        if round % 2 == 1 {
            order.reverse();
        }
        for (r, (n, repository)) in repositories.iter().enumerate() {
            for &c in &order {
                let (label, binary, empty) = configs[c];
                let mut extra = Vec::new();
                if let Some(empty) = empty {
                    if empty {
                        empty_cache();
                    } else {
                        // Warm it first: a start that keeps every version not there yet.
                        let warmer = start_repository(binary, repository, &["--optimized-cache", cache_arg]);
                        wait_for(&warmer.addr, "/readyz", "effloc --models (warming the cache)");
                        drop(warmer);
                    }
                    extra = vec!["--optimized-cache", cache_arg];
                }
                let started = Instant::now();
                let server = start_repository(binary, repository, &extra);
                wait_for(&server.addr, "/readyz", "effloc --models");
                let seconds = started.elapsed().as_secs_f64();
                wait_settled(&server.addr);
                let settled_s = started.elapsed().as_secs_f64();
                drop(server);
                eprintln!(
                    "[bench] round {round} {label:<38} {n} scenes: ready in {seconds:.2} s, settled in {settled_s:.2} s"
                );
                ready[c][r].push(seconds);
                settled[c][r].push(settled_s);
            }
        }
    }
    let mut md = format!(
        "## Loading a scene\n\nMachine: {}.\n\nThe trained synthetic-room model (full EffLoc fp32, 50 MiB) copied under \
         other scene names; start to /readyz, medians of {} rounds (the configurations interleaved, alternating their \
         order); per scene = (8 scenes - 1 scene) / 7: one scene's read, optimisation (or cache read), sessions and \
         warm-up. Settled: until no version serves on its optimising session any more (a first load answers on it \
         and builds its own sessions after; the baseline has none).\n\n\
         | build | 1 scene | 8 scenes | per scene | vs baseline | settled: 1 scene | 8 scenes | per scene |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|\n",
        machine(),
        o.rounds
    );
    let slope = |r: &Vec<Vec<f64>>| (median(r[1].clone()) - median(r[0].clone())) / 7.0;
    let per_scene: Vec<f64> = ready.iter().map(slope).collect();
    for (c, (label, _, _)) in configs.iter().enumerate() {
        let vs = match baseline {
            Some(_) => format!("{:.2}x", per_scene[c] / per_scene[configs.len() - 1]),
            None => "-".into(),
        };
        md += &format!(
            "| {label} | {:.2} s | {:.2} s | **{:.2} s** | {vs} | {:.2} s | {:.2} s | {:.2} s |\n",
            median(ready[c][0].clone()),
            median(ready[c][1].clone()),
            per_scene[c],
            median(settled[c][0].clone()),
            median(settled[c][1].clone()),
            slope(&settled[c])
        );
    }

    eprintln!("[bench] loads: cold requests, empty against warm cache (--preload none)");
    let frame = std::fs::read(FRAME).expect("the benchmark frame");
    let mut rows = String::new();
    // (label, empty the cache first, let each load settle before the next request)
    let runs = [
        ("empty cache, each load alone (settled before the next)", true, true),
        ("empty cache, back to back", true, false),
        ("warm cache", false, false),
    ];
    for (label, empty, alone) in runs {
        if empty {
            empty_cache();
        }
        let server =
            start_repository(effloc, &repositories[1].1, &["--preload", "none", "--optimized-cache", cache_arg]);
        wait_for(&server.addr, "/readyz", "effloc --models --preload none");
        let (mut cold, mut load) = (Vec::new(), Vec::new());
        // Several scenes and no --default-scene: none is loaded at start-up.
        for i in 0..8 {
            let (status, ms, body) = post_frame(&server.addr, &format!("/v1/scenes/s{i}/relocalize"), &frame);
            assert_eq!(status, 200, "cold request: {body}");
            cold.push(ms);
            load.push(body["timing"]["load_ms"].as_f64().unwrap_or(0.0));
            if alone {
                wait_settled(&server.addr);
            }
        }
        drop(server);
        rows += &format!(
            "| {label} | {:.0} ms | {:.0} ms | {:.0} ms |\n",
            median(cold),
            median(load.clone()),
            load.iter().cloned().fold(0.0, f64::max)
        );
    }
    md += &format!(
        "\nA scene's first request with `--preload none` (8 scenes, one client, 8 cold requests each):\n\n\
         | optimised-model cache | cold request p50 | `load_ms` p50 | `load_ms` max |\n|---|---:|---:|---:|\n{rows}"
    );
    md
}

/// The model repository: start-up and RSS per added scene, throughput with 1 and 8
/// scenes loaded under the same total load (beside `baseline`'s, interleaved, when
/// given: `--baseline BIN`), cold against warm requests, and a quiet scene's latency
/// while another is saturated. Returns markdown.
pub fn scenes(effloc: &Path, baseline: Option<&Path>, o: &Options) -> String {
    let mut md = format!("## Many scenes in one service\n\nMachine: {}.\n\n", machine());
    md += "The trained synthetic-room model (full EffLoc fp32) copied under other scene names, served with \
           `--models DIR` and the defaults (2 workers, DCT-scaled decoding); wrk POSTs the 1280x960 q90 frame.\n\n";
    let mut builds: Vec<(&str, &Path)> = vec![("this build", effloc)];
    if let Some(baseline) = baseline {
        builds.push(("baseline", baseline));
    }

    eprintln!("[bench] scenes: start-up and memory per scene");
    md += "| build | scenes loaded | start to /readyz | RSS when ready | RSS after 1 s of requests to every scene |\n|---|---:|---:|---:|---:|\n";
    let mut per_scene = String::new();
    for (label, binary) in &builds {
        let mut points = Vec::new();
        for n in [1usize, 2, 4, 8] {
            let (ready_s, rss_ready, rss_used) = start_and_touch(binary, &scene_repository(n), n, &[]);
            eprintln!("[bench] {label}, {n} scenes: ready in {ready_s:.1} s, RSS {rss_ready:.0} MiB, {rss_used:.0} MiB after requests");
            md += &format!("| {label} | {n} | {ready_s:.1} s | {rss_ready:.0} MiB | {rss_used:.0} MiB |\n");
            points.push((n as f64, ready_s, rss_ready, rss_used));
        }
        let (first, last) = (points[0], points[points.len() - 1]);
        let per = |a: f64, b: f64| (b - a) / (last.0 - first.0);
        per_scene += &format!(
            "- {label}: per added scene (1 -> 8) **{:.2} s** of start-up (load and warm-up), **{:.0} MiB** RSS when ready, \
             {:.0} MiB after requests.\n",
            per(first.1, last.1),
            per(first.2, last.2),
            per(first.3, last.3)
        );
    }
    let weights = |model: &str| std::fs::metadata(model).map(|m| m.len() as f64 / 1048576.0).unwrap_or(0.0);
    md += &format!("\n{per_scene}\nThe model file is {:.0} MiB.\n\n", weights("models/zoo/synthetic-room.onnx"));

    eprintln!("[bench] scenes: memory per INT8 scene");
    const INT8: &str = "models/zoo/synthetic-room-int8.onnx";
    md += "The INT8 export (`models/zoo/synthetic-room-int8.onnx`; depthwise convolutions and stage 2 kept in fp32):\n\n\
           | build | scenes loaded | start to /readyz | RSS when ready | RSS after requests | per added scene |\n|---|---:|---:|---:|---:|---:|\n";
    for (label, binary) in &builds {
        let mut points = Vec::new();
        for n in [1usize, 8] {
            let (ready_s, rss_ready, rss_used) = start_and_touch(binary, &scene_repository_of(INT8, n), n, &[]);
            points.push((ready_s, rss_ready, rss_used));
            let per = if n == 8 {
                format!("{:.2} s, {:.0} MiB", (ready_s - points[0].0) / 7.0, (rss_ready - points[0].1) / 7.0)
            } else {
                "".into()
            };
            eprintln!("[bench] {label}, {n} INT8 scenes: ready in {ready_s:.1} s, RSS {rss_ready:.0} MiB");
            md += &format!("| {label} | {n} | {ready_s:.1} s | {rss_ready:.0} MiB | {rss_used:.0} MiB | {per} |\n");
        }
    }
    md += &format!("\nThe INT8 file is {:.0} MiB.\n\n", weights(INT8));

    eprintln!("[bench] scenes: throughput, 1 vs 8 scenes loaded, c=16 (and c=1 on one)");
    let one = scene_repository(1);
    let eight = scene_repository(8);
    let all_eight: Vec<String> = (0..8).map(|i| format!("/v1/scenes/s{i}/relocalize")).collect();
    let all_eight: Vec<&str> = all_eight.iter().map(String::as_str).collect();
    let configs: [(&str, &Path, Vec<&str>, usize); 4] = [
        ("1 scene loaded", &one, vec!["/v1/scenes/s0/relocalize"], 16),
        ("8 scenes loaded, load on one", &eight, vec!["/v1/scenes/s0/relocalize"], 16),
        ("8 scenes loaded, load spread over all 8", &eight, all_eight.clone(), 16),
        ("1 scene loaded, 1 client", &one, vec!["/v1/scenes/s0/relocalize"], 1),
    ];
    let mut runs: Vec<Vec<Vec<Run>>> = vec![vec![Vec::new(); configs.len()]; builds.len()];
    let mut mean_batches: Vec<Vec<Vec<f64>>> = vec![vec![Vec::new(); configs.len()]; builds.len()];
    for round in 0..o.rounds {
        for (i, (name, repository, paths, clients)) in configs.iter().enumerate() {
            // Alternate which build goes first: the machine's noise drifts.
            let mut order: Vec<usize> = (0..builds.len()).collect();
            if (round + i) % 2 == 1 {
                order.reverse();
            }
            for b in order {
                let (label, binary) = builds[b];
                let server = start_repository(binary, repository, &[]);
                wait_for(&server.addr, "/readyz", "effloc --models");
                wrk_paths(&server.addr, 16, 2, paths); // warm every scene's sessions
                let before = batch_totals(&server.addr);
                let run = wrk_paths(&server.addr, *clients, o.seconds, paths);
                let after = batch_totals(&server.addr);
                let mean_batch = (after.0 - before.0) / (after.1 - before.1).max(1.0);
                eprintln!(
                    "[bench] round {round} {label:<10} {name:<40} {:6.1} req/s  p50 {:6.1} ms  p99 {:6.1} ms  mean batch {mean_batch:.2}  errors {}",
                    run.rps, run.p50_ms, run.p99_ms, run.errors
                );
                runs[b][i].push(run);
                mean_batches[b][i].push(mean_batch);
                drop(server);
            }
        }
    }
    md += &format!(
        "Throughput, medians of {} rounds of {} s (each round restarts the server per configuration{}):\n\n\
         | build | configuration | clients | req/s | vs 1 scene | vs baseline | p50 | p99 | mean batch | errors |\n\
         |---|---|---:|---:|---:|---:|---:|---:|---:|---:|\n",
        o.rounds,
        o.seconds,
        if builds.len() > 1 { "; the builds interleaved, alternating which goes first" } else { "" }
    );
    for (b, (label, _)) in builds.iter().enumerate() {
        let base = summarize(&runs[b][0]);
        for (i, (name, _, _, clients)) in configs.iter().enumerate() {
            let r = summarize(&runs[b][i]);
            let vs_baseline = match builds.len() {
                1 => "-".to_string(),
                _ => format!("{:.2}x", r.rps / summarize(&runs[builds.len() - 1][i]).rps),
            };
            let vs_one = if *clients == 16 { format!("{:.2}x", r.rps / base.rps) } else { "-".into() };
            md += &format!(
                "| {label} | {name} | {clients} | {:.1} | {vs_one} | {vs_baseline} | {:.1} ms | {:.1} ms | {:.2} | {} |\n",
                r.rps,
                r.p50_ms,
                r.p99_ms,
                median(mean_batches[b][i].clone()),
                r.errors
            );
        }
    }
    md += "\nA batch holds frames of one scene: spread over 8 scenes, 16 clients fill smaller batches.\n";

    eprintln!("[bench] scenes: cold against warm requests (--preload none)");
    let frame = std::fs::read(FRAME).expect("the benchmark frame");
    let server = start_repository(effloc, &eight, &["--preload", "none"]);
    wait_for(&server.addr, "/readyz", "effloc --models --preload none");
    let (mut cold, mut loads, mut warm) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..8 {
        let path = format!("/v1/scenes/s{i}/relocalize");
        let (status, ms, body) = post_frame(&server.addr, &path, &frame);
        assert_eq!(status, 200, "cold request: {body}");
        cold.push(ms);
        loads.push(body["timing"]["load_ms"].as_f64().unwrap_or(0.0));
        for _ in 0..3 {
            let (status, ms, body) = post_frame(&server.addr, &path, &frame);
            assert_eq!(status, 200, "warm request: {body}");
            warm.push(ms);
        }
    }
    drop(server);
    md += &format!(
        "\nCold against warm, one client, 8 scenes served with `--preload none` (each scene's first request loads it): \
         cold requests p50 **{:.0} ms** (of which `load_ms`, reading the file to a warm session, p50 **{:.0} ms**, \
         max {:.0} ms), warm requests p50 {:.1} ms (8 cold, 24 warm).\n",
        median(cold),
        median(loads.clone()),
        loads.iter().cloned().fold(0.0, f64::max),
        median(warm)
    );

    eprintln!("[bench] scenes: a quiet scene while another is saturated");
    let two = scene_repository(2);
    md += &format!(
        "\nFairness: scene s0 saturated by closed-loop clients while one client sends to s1 (2 scenes loaded), \
         medians of {} rounds{}:\n\n| build | traffic | req/s | p50 | p90 | p99 | errors |\n|---|---|---:|---:|---:|---:|---:|\n",
        o.rounds,
        if builds.len() > 1 { ", the builds one after the other" } else { "" }
    );
    for (label, binary) in &builds {
        let server = start_repository(binary, &two, &[]);
        wait_for(&server.addr, "/readyz", "effloc --models");
        wrk_paths(&server.addr, 16, 2, &["/v1/scenes/s0/relocalize", "/v1/scenes/s1/relocalize"]);
        let mut alone = Vec::new();
        // (busy clients, the quiet scene's runs, the busy scene's runs)
        let mut beside: Vec<(usize, Vec<Run>, Vec<Run>)> =
            [16, 48].iter().map(|&c| (c, Vec::new(), Vec::new())).collect();
        for round in 0..o.rounds {
            alone.push(wrk_paths(&server.addr, 1, o.seconds, &["/v1/scenes/s1/relocalize"]));
            for (clients, quiet, busy) in beside.iter_mut() {
                let (seconds, clients, addr) = (o.seconds, *clients, server.addr.clone());
                let saturating =
                    std::thread::spawn(move || wrk_paths(&addr, clients, seconds + 2, &["/v1/scenes/s0/relocalize"]));
                std::thread::sleep(Duration::from_secs(1));
                quiet.push(wrk_paths(&server.addr, 1, o.seconds, &["/v1/scenes/s1/relocalize"]));
                busy.push(saturating.join().expect("the saturating load"));
                eprintln!(
                    "[bench] {label} round {round} s0 at c={clients}: quiet s1 p99 {:.1} ms (alone {:.1} ms), busy s0 p99 {:.1} ms",
                    quiet[round].p99_ms, alone[round].p99_ms, busy[round].p99_ms
                );
            }
        }
        drop(server);
        let mut rows = vec![("s1 alone (1 client)".to_string(), summarize(&alone))];
        for (clients, quiet, busy) in &beside {
            rows.push((format!("s1 (1 client) beside s0 at {clients} clients"), summarize(quiet)));
            rows.push((format!("s0 ({clients} clients)"), summarize(busy)));
        }
        for (name, r) in rows {
            md += &format!(
                "| {label} | {name} | {:.1} | {:.1} ms | {:.1} ms | {:.1} ms | {} |\n",
                r.rps, r.p50_ms, r.p90_ms, r.p99_ms, r.errors
            );
        }
    }
    md
}
