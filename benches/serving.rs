//! The served benchmark: effloc and the Python peer (bench/peer) under the same
//! load, interleaved, against the in-process ceiling measured in the same run.
//!
//!     scripts/bench.sh            (sets up, then: cargo bench --bench serving)
//!
//! Load: wrk (closed loop) POSTing a 1280x960 q90 frame at concurrency 1, 4, 16
//! and 64, each server in turn, for several rounds; the tables quote medians over
//! the rounds. Prints markdown and, with `--out FILE`, writes it there too.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

const CONCURRENCY: [usize; 4] = [1, 4, 16, 64];
const FRAME: &str = "tests/fixtures/plaza_1280x960_q90.jpg";
const EFFLOC_ADDR: &str = "127.0.0.1:18080";
const PEER_ADDR: &str = "127.0.0.1:18081";

struct Options {
    rounds: usize,
    seconds: u64,
    out: Option<PathBuf>,
    /// Only the cheaper-poses comparison (`--cheaper-only`).
    cheaper_only: bool,
    /// Only the model-repository measurements (`--scenes-only`).
    scenes_only: bool,
    /// Only the open-loop overload run (`--overload-only`).
    overload_only: bool,
    /// Only how long a scene takes to load (`--loads-only`).
    loads_only: bool,
    /// Only the cost of the confidence: the default model with and without its
    /// scene index (`--confidence-only`).
    confidence_only: bool,
    /// Another build's binary to compare the scenes measurements with (`--baseline BIN`).
    baseline: Option<PathBuf>,
}

fn options() -> Options {
    let mut o = Options {
        rounds: 3,
        seconds: 8,
        out: None,
        cheaper_only: false,
        scenes_only: false,
        overload_only: false,
        loads_only: false,
        confidence_only: false,
        baseline: None,
    };
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--rounds" => o.rounds = it.next().expect("--rounds N").parse().expect("number"),
            "--seconds" => o.seconds = it.next().expect("--seconds N").parse().expect("number"),
            "--out" => o.out = Some(PathBuf::from(it.next().expect("--out FILE"))),
            "--cheaper-only" => o.cheaper_only = true,
            "--scenes-only" => o.scenes_only = true,
            "--overload-only" => o.overload_only = true,
            "--loads-only" => o.loads_only = true,
            "--confidence-only" => o.confidence_only = true,
            "--baseline" => o.baseline = Some(PathBuf::from(it.next().expect("--baseline BIN"))),
            _ => {} // cargo bench passes --bench
        }
    }
    o
}

fn http_status(addr: &str, path: &str) -> Option<u16> {
    let mut s = TcpStream::connect(addr).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(2))).ok()?;
    write!(s, "GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n").ok()?;
    let mut head = [0u8; 12];
    s.read_exact(&mut head).ok()?;
    std::str::from_utf8(&head[9..12]).ok()?.parse().ok()
}

/// The body of a GET (HTTP/1.0: the server closes when done).
fn http_get(addr: &str, path: &str) -> String {
    let mut s = TcpStream::connect(addr).expect("connect");
    write!(s, "GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n").expect("send");
    let mut text = String::new();
    s.read_to_string(&mut text).expect("read");
    text.split_once("\r\n\r\n").map(|(_, body)| body.to_string()).unwrap_or_default()
}

/// Images and batches run so far, over every scene: (sum, count) of effloc_batch_size.
fn batch_totals(addr: &str) -> (f64, f64) {
    let metrics = http_get(addr, "/metrics");
    let total = |prefix: &str| -> f64 {
        metrics
            .lines()
            .filter(|l| l.starts_with(prefix))
            .filter_map(|l| l.rsplit(' ').next().and_then(|v| v.parse::<f64>().ok()))
            .sum()
    };
    (total("effloc_batch_size_sum{"), total("effloc_batch_size_count{"))
}

fn wait_for(addr: &str, path: &str, what: &str) {
    let deadline = Instant::now() + Duration::from_secs(120);
    while http_status(addr, path) != Some(200) {
        assert!(Instant::now() < deadline, "{what} did not come up on {addr}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

struct Guard(Child);

/// `effloc serve` with its defaults (plus `extra`) on the benchmark's port.
fn start_effloc(binary: &Path, extra: &[&str]) -> Guard {
    start_effloc_on(binary, "models/effloc.onnx", extra)
}

fn start_effloc_on(binary: &Path, model: &str, extra: &[&str]) -> Guard {
    Guard(
        Command::new(binary)
            .args(["serve", "--model", model, "--addr", EFFLOC_ADDR, "--grpc-addr", "127.0.0.1:18051"])
            .args(extra)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .spawn()
            .expect("effloc serve"),
    )
}

impl Drop for Guard {
    fn drop(&mut self) {
        // SAFETY: signalling our own child.
        unsafe { libc::kill(self.0.id() as libc::pid_t, libc::SIGTERM) };
        let _ = self.0.wait();
    }
}

/// (VmRSS, VmHWM) in MiB.
fn rss_mib(pid: u32) -> (f64, f64) {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let field = |name: &str| {
        status
            .lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(0.0)
            / 1024.0
    };
    (field("VmRSS:"), field("VmHWM:"))
}

#[derive(Clone, Copy, Default)]
struct Run {
    rps: f64,
    p50_ms: f64,
    p90_ms: f64,
    p99_ms: f64,
    errors: u64,
    requests: u64,
}

fn wrk(addr: &str, concurrency: usize, seconds: u64) -> Run {
    wrk_paths(addr, concurrency, seconds, &["/v1/relocalize"])
}

/// wrk over `paths`, each connection taking them in turn (bench/post.lua).
fn wrk_paths(addr: &str, concurrency: usize, seconds: u64, paths: &[&str]) -> Run {
    let out = Command::new("wrk")
        .args([
            "-t",
            &concurrency.min(2).to_string(),
            "-c",
            &concurrency.to_string(),
            "-d",
            &format!("{seconds}s"),
            "--timeout",
            "10s",
        ])
        .args(["-s", "bench/post.lua", &format!("http://{addr}{}", paths[0])])
        .env("WRK_BODY", FRAME)
        .env("WRK_PATHS", paths.join(","))
        .output()
        .expect("wrk (apt-get install wrk; scripts/bench.sh does)");
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().find_map(|l| l.strip_prefix("WRKJSON ")).unwrap_or_else(|| panic!("wrk output:\n{text}"));
    let v: Value = serde_json::from_str(line).expect("wrk JSON");
    let requests = v["requests"].as_u64().unwrap();
    let errors = v["non2xx"].as_u64().unwrap() + v["socket_errors"].as_u64().unwrap();
    Run {
        rps: (requests - errors.min(requests)) as f64 / (v["duration_us"].as_f64().unwrap() / 1e6),
        p50_ms: v["p50_us"].as_f64().unwrap() / 1e3,
        p90_ms: v["p90_us"].as_f64().unwrap() / 1e3,
        p99_ms: v["p99_us"].as_f64().unwrap() / 1e3,
        errors,
        requests,
    }
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let n = xs.len();
    if n % 2 == 1 {
        xs[n / 2]
    } else {
        (xs[n / 2 - 1] + xs[n / 2]) / 2.0
    }
}

fn summarize(runs: &[Run]) -> Run {
    Run {
        rps: median(runs.iter().map(|r| r.rps).collect()),
        p50_ms: median(runs.iter().map(|r| r.p50_ms).collect()),
        p90_ms: median(runs.iter().map(|r| r.p90_ms).collect()),
        p99_ms: median(runs.iter().map(|r| r.p99_ms).collect()),
        errors: runs.iter().map(|r| r.errors).sum(),
        requests: runs.iter().map(|r| r.requests).sum(),
    }
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = cpu
        .lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split(':').nth(1))
        .unwrap_or("unknown")
        .trim()
        .to_string();
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let mem = std::fs::read_to_string("/proc/meminfo").unwrap_or_default();
    let mem_gib =
        mem.lines().next().and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0)
            / 1048576.0;
    format!("{cores} cores ({model}), {mem_gib:.0} GiB, no GPU")
}

/// The Python peer (bench/peer: FastAPI + ONNX Runtime) serving `model`.
fn start_peer(model: &str) -> Guard {
    let peer = Guard(
        Command::new(".venv-peer/bin/uvicorn")
            .args([
                "--app-dir",
                "bench/peer",
                "app:app",
                "--workers",
                "2",
                "--port",
                "18081",
                "--host",
                "127.0.0.1",
                "--log-level",
                "warning",
            ])
            .env("PEER_MODEL", model)
            .stdout(Stdio::null())
            .spawn()
            .expect("peer (.venv-peer: scripts/bench.sh makes it)"),
    );
    wait_for(PEER_ADDR, "/livez", "the Python peer");
    peer
}

fn ceiling(effloc: &Path, model: &str) -> effloc::bench::CeilingReport {
    let out = Command::new(effloc).args(["bench", "--json", "--model", model]).output().expect("effloc bench");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("ceiling JSON")
}

/// What the confidence costs a served pose: the default model with its scene index
/// against the same file with the index stripped (the service then answers no
/// confidence), interleaved, c=1 and c=16; and the search per frame from `effloc
/// bench`. Returns markdown.
fn confidence(effloc: &Path, o: &Options) -> String {
    const INDEXED: &str = "models/zoo/synthetic-room.onnx";
    const STRIPPED: &str = "target/bench/synthetic-room-no-index.onnx";
    let bytes = std::fs::read(INDEXED).expect("the default model");
    let (stripped, index) = effloc::onnx_metadata::split_off(&bytes, "effloc.index").expect("ONNX");
    assert!(!index.is_empty(), "{INDEXED} has no scene index");
    std::fs::create_dir_all("target/bench").expect("target/bench");
    std::fs::write(STRIPPED, stripped).expect("write the stripped model");
    let configs = [("with its scene index (confidence)", INDEXED), ("index stripped (no confidence)", STRIPPED)];
    let (mut c1, mut c16) = (vec![Vec::new(); 2], vec![Vec::new(); 2]);
    for round in 0..o.rounds {
        // Alternate who goes first: the machine's noise drifts.
        let order = if round % 2 == 0 { [0, 1] } else { [1, 0] };
        for i in order {
            let (name, model) = configs[i];
            let _server = start_effloc_on(effloc, model, &[]);
            wait_for(EFFLOC_ADDR, "/readyz", name);
            wrk(EFFLOC_ADDR, 4, 2);
            c1[i].push(wrk(EFFLOC_ADDR, 1, o.seconds));
            c16[i].push(wrk(EFFLOC_ADDR, 16, o.seconds));
            eprintln!("[bench] round {round} {name:<36} c=16 {:6.1} req/s", c16[i].last().unwrap().rps);
        }
    }
    let c1: Vec<Run> = c1.iter().map(|r| summarize(r)).collect();
    let c16: Vec<Run> = c16.iter().map(|r| summarize(r)).collect();
    let mut md = format!(
        "### The confidence's cost\n\nMachine: {}. `scripts/bench.sh --confidence-only`: the default model served \
         with its defaults (DCT-scaled decoding), wrk POSTing the 1280x960 q90 frame, medians of {} rounds of {} s:\n\n\
         | model | c=16 req/s | vs no index | c=16 p50 / p99 ms | c=1 p50 ms |\n|---|---:|---:|---:|---:|\n",
        machine(),
        o.rounds,
        o.seconds
    );
    for (i, (name, _)) in configs.iter().enumerate() {
        md.push_str(&format!(
            "| {name} | {:.1} | {:.3} x | {:.1} / {:.1} | {:.1} |\n",
            c16[i].rps,
            c16[i].rps / c16[1].rps,
            c16[i].p50_ms,
            c16[i].p99_ms,
            c1[i].p50_ms
        ));
    }
    let report = ceiling(effloc, INDEXED);
    md.push_str("\nThe search per frame (`effloc bench`, one core, process CPU time):\n\n");
    md.push_str(
        "| index | frames | descriptor width | CPU us / frame | index MiB |\n| --- | --- | --- | --- | --- |\n",
    );
    for r in &report.confidence {
        md.push_str(&format!(
            "| {} | {} | {} | {:.1} | {:.1} |\n",
            r.index, r.frames, r.dim, r.cpu_us_per_frame, r.index_mib
        ));
    }
    md
}

/// One served configuration of the cheaper-poses comparison.
struct Config {
    name: &'static str,
    model: &'static str,
    flags: &'static [&'static str],
}

/// The trained scene model in fp32 and int8, exact and DCT-scaled decoding; each
/// against its in-process ceiling and the Python peer serving the same file; and the
/// shared intra-op pool (a lone request on both cores) against a one-thread pool at c=1.
/// Returns markdown.
fn cheaper_poses(effloc: &Path, o: &Options) -> String {
    const FP32: &str = "models/zoo/synthetic-room.onnx";
    const INT8: &str = "models/zoo/synthetic-room-int8.onnx";
    let configs = [
        Config { name: "fp32, exact decoding", model: FP32, flags: &["--jpeg-decoding", "exact"] },
        Config { name: "fp32, DCT-scaled decoding", model: FP32, flags: &["--jpeg-decoding", "dct-scaled"] },
        Config { name: "int8, exact decoding", model: INT8, flags: &["--jpeg-decoding", "exact"] },
        Config { name: "int8, DCT-scaled decoding", model: INT8, flags: &["--jpeg-decoding", "dct-scaled"] },
        Config {
            name: "fp32, exact, one-thread intra-op pool",
            model: FP32,
            flags: &["--jpeg-decoding", "exact", "--intra-threads", "1"],
        },
    ];
    let ceilings = [(FP32, ceiling(effloc, FP32)), (INT8, ceiling(effloc, INT8))];
    let ceiling_of = |c: &Config| {
        let r = &ceilings.iter().find(|(m, _)| *m == c.model).unwrap().1;
        if c.flags.contains(&"dct-scaled") {
            r.ceiling_dct_scaled
        } else {
            r.ceiling_exact
        }
    };
    let mut c1: Vec<Vec<Run>> = vec![Vec::new(); configs.len()];
    let mut c16: Vec<Vec<Run>> = vec![Vec::new(); configs.len()];
    let mut peer16: Vec<Vec<Run>> = vec![Vec::new(); 2];
    for round in 0..o.rounds {
        for (i, c) in configs.iter().enumerate() {
            let _server = start_effloc_on(effloc, c.model, c.flags);
            wait_for(EFFLOC_ADDR, "/readyz", c.name);
            wrk(EFFLOC_ADDR, 4, 2); // warm the allocator and caches
            c1[i].push(wrk(EFFLOC_ADDR, 1, o.seconds));
            c16[i].push(wrk(EFFLOC_ADDR, 16, o.seconds));
            eprintln!(
                "[bench] round {round} {:<38} c=1 p50 {:6.1} ms   c=16 {:6.1} req/s p99 {:6.1} ms",
                c.name,
                c1[i].last().unwrap().p50_ms,
                c16[i].last().unwrap().rps,
                c16[i].last().unwrap().p99_ms
            );
        }
        for (j, model) in [FP32, INT8].iter().enumerate() {
            let peer = start_peer(model);
            wrk(PEER_ADDR, 4, 2);
            peer16[j].push(wrk(PEER_ADDR, 16, o.seconds));
            drop(peer);
            eprintln!("[bench] round {round} peer on {model}: c=16 {:6.1} req/s", peer16[j].last().unwrap().rps);
        }
    }
    let c1: Vec<Run> = c1.iter().map(|r| summarize(r)).collect();
    let c16: Vec<Run> = c16.iter().map(|r| summarize(r)).collect();
    let peer16: Vec<Run> = peer16.iter().map(|r| summarize(r)).collect();
    let mut md = String::from(
        "### Cheaper poses: precision and decoding, on the trained synthetic-room model\n\n\
         | configuration | in-process ceiling img/s | c=16 req/s | vs ceiling | c=16 p99 ms \
         | Python peer, same file, c=16 req/s | p99 ms | vs peer | c=1 p50 ms |\n\
         | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for (i, c) in configs.iter().enumerate() {
        let peer = &peer16[usize::from(c.model == INT8)];
        md.push_str(&format!(
            "| {} | {:.1} | {:.1} | {:.2} x | {:.1} | {:.1} | {:.1} | {:.2} x, p99 {:.2} x | {:.1} |
",
            c.name,
            ceiling_of(c),
            c16[i].rps,
            c16[i].rps / ceiling_of(c),
            c16[i].p99_ms,
            peer.rps,
            peer.p99_ms,
            c16[i].rps / peer.rps,
            c16[i].p99_ms / peer.p99_ms,
            c1[i].p50_ms
        ));
    }
    let fp32 = &ceilings[0].1;
    let pre_ms = fp32.preprocess.iter().find(|r| r.frame == "plaza_1280x960_q90.jpg").unwrap().exact_cpu_ms;
    let two_threads =
        fp32.inference.iter().find(|r| r.batch == 1 && r.intra_threads == 2 && !r.spinning).unwrap().wall_ms_per_batch;
    let best = (0..4).max_by(|&a, &b| c16[a].rps.partial_cmp(&c16[b].rps).unwrap()).unwrap();
    md.push_str(&format!(
        "\nc=1: p50 {:.1} ms with the shared two-thread pool vs {:.1} ms with one thread; preprocessing ({pre_ms:.1} ms) + \
         two-thread batch-1 inference ({two_threads:.1} ms) = {:.1} ms: {:.2} x.\n\
         Fastest at c=16: {} at {:.1} req/s = {:.2} x the fp32 peer (accuracy of each configuration: \
         `python -m effloc.tools.served_accuracy`, BENCHMARKS.md).\n",
        c1[0].p50_ms,
        c1[4].p50_ms,
        pre_ms + two_threads,
        c1[0].p50_ms / (pre_ms + two_threads),
        configs[best].name,
        c16[best].rps,
        c16[best].rps / peer16[0].rps
    ));
    for (model, report) in &ceilings {
        md.push_str(&format!(
            "
#### In-process ceiling of `{model}`

{}",
            report.markdown()
        ));
    }
    md
}

/// A model repository of `n` scenes (`s0`..), each the trained model under another
/// scene name: `target/bench/scenes/<n>/s<i>.onnx`.
fn scene_repository(n: usize) -> PathBuf {
    scene_repository_of("models/zoo/synthetic-room.onnx", n)
}

/// `n` copies of `model` under scene names `s0`.. : `target/bench/scenes/<file stem>-<n>/`.
fn scene_repository_of(model: &str, n: usize) -> PathBuf {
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

fn start_repository(binary: &Path, repository: &Path, extra: &[&str]) -> Guard {
    let repository = repository.to_str().expect("UTF-8 path");
    Guard(
        Command::new(binary)
            .args(["serve", "--models", repository, "--addr", EFFLOC_ADDR, "--grpc-addr", "127.0.0.1:18051"])
            .args(["--poll-interval-ms", "0"])
            .args(extra)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .spawn()
            .expect("effloc serve --models"),
    )
}

/// Serves `repository` (scenes `s0`..`s{n-1}`) until ready, then one second of requests to
/// every scene: (seconds to /readyz, RSS when ready, RSS after the requests), in MiB. The
/// server stops when this returns.
fn start_and_touch(binary: &Path, repository: &Path, n: usize) -> (f64, f64, f64) {
    let started = Instant::now();
    let server = start_repository(binary, repository, &[]);
    wait_for(EFFLOC_ADDR, "/readyz", "effloc --models");
    let ready_s = started.elapsed().as_secs_f64();
    let (rss_ready, _) = rss_mib(server.0.id());
    let paths: Vec<String> = (0..n).map(|i| format!("/v1/scenes/s{i}/relocalize")).collect();
    let paths: Vec<&str> = paths.iter().map(String::as_str).collect();
    assert_eq!(wrk_paths(EFFLOC_ADDR, 1, 1, &paths).errors, 0, "errors while touching every scene");
    (ready_s, rss_ready, rss_mib(server.0.id()).0)
}

/// One HTTP/1.0 POST of the benchmark frame: (status, latency in ms, JSON body).
fn post_frame(addr: &str, path: &str, frame: &[u8]) -> (u16, f64, Value) {
    let started = Instant::now();
    let mut s = TcpStream::connect(addr).expect("connect");
    write!(
        s,
        "POST {path} HTTP/1.0\r\nHost: {addr}\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\n\r\n",
        frame.len()
    )
    .expect("send");
    s.write_all(frame).expect("send the frame");
    let mut text = String::new();
    s.read_to_string(&mut text).expect("read");
    let ms = started.elapsed().as_secs_f64() * 1e3;
    let status = text.get(9..12).and_then(|c| c.parse().ok()).unwrap_or(0);
    let body = text.split_once("\r\n\r\n").map(|(_, b)| b).unwrap_or_default();
    (status, ms, serde_json::from_str(body).unwrap_or(Value::Null))
}

/// How long a scene takes to load, read to ready: start-up to /readyz with 1 and with
/// 8 full-EffLoc scenes (the slope is one scene's load and warm-up), for this build
/// with an empty optimised-model cache (every version optimised, a scene's first
/// load) and with a warm one (a scene loaded again: after an eviction or a restart),
/// beside `baseline`'s; the configurations interleaved, alternating their order. Then
/// the cold requests' `load_ms` with `--preload none`, empty against warm cache.
fn loads(effloc: &Path, baseline: Option<&Path>, o: &Options) -> String {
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
                        wait_for(EFFLOC_ADDR, "/readyz", "effloc --models (warming the cache)");
                        drop(warmer);
                    }
                    extra = vec!["--optimized-cache", cache_arg];
                }
                let started = Instant::now();
                let server = start_repository(binary, repository, &extra);
                wait_for(EFFLOC_ADDR, "/readyz", "effloc --models");
                let seconds = started.elapsed().as_secs_f64();
                drop(server);
                eprintln!("[bench] round {round} {label:<38} {n} scenes: ready in {seconds:.2} s");
                ready[c][r].push(seconds);
            }
        }
    }
    let mut md = format!(
        "## Loading a scene\n\nMachine: {}.\n\nThe trained synthetic-room model (full EffLoc fp32, 50 MiB) copied under \
         other scene names; start to /readyz, medians of {} rounds (the configurations interleaved, alternating their \
         order); per scene = (8 scenes - 1 scene) / 7: one scene's read, optimisation (or cache read), sessions and \
         warm-up.\n\n| build | 1 scene | 8 scenes | per scene | vs baseline |\n|---|---:|---:|---:|---:|\n",
        machine(),
        o.rounds
    );
    let per_scene: Vec<f64> = ready.iter().map(|r| (median(r[1].clone()) - median(r[0].clone())) / 7.0).collect();
    for (c, (label, _, _)) in configs.iter().enumerate() {
        let vs = match baseline {
            Some(_) => format!("{:.2}x", per_scene[c] / per_scene[configs.len() - 1]),
            None => "-".into(),
        };
        md += &format!(
            "| {label} | {:.2} s | {:.2} s | **{:.2} s** | {vs} |\n",
            median(ready[c][0].clone()),
            median(ready[c][1].clone()),
            per_scene[c]
        );
    }

    eprintln!("[bench] loads: cold requests, empty against warm cache (--preload none)");
    let frame = std::fs::read(FRAME).expect("the benchmark frame");
    let mut rows = String::new();
    for (label, empty) in [("empty cache", true), ("warm cache", false)] {
        if empty {
            empty_cache();
        }
        let server =
            start_repository(effloc, &repositories[1].1, &["--preload", "none", "--optimized-cache", cache_arg]);
        wait_for(EFFLOC_ADDR, "/readyz", "effloc --models --preload none");
        let (mut cold, mut load) = (Vec::new(), Vec::new());
        // Several scenes and no --default-scene: none is loaded at start-up.
        for i in 0..8 {
            let (status, ms, body) = post_frame(EFFLOC_ADDR, &format!("/v1/scenes/s{i}/relocalize"), &frame);
            assert_eq!(status, 200, "cold request: {body}");
            cold.push(ms);
            load.push(body["timing"]["load_ms"].as_f64().unwrap_or(0.0));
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
fn scenes(effloc: &Path, baseline: Option<&Path>, o: &Options) -> String {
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
            let (ready_s, rss_ready, rss_used) = start_and_touch(binary, &scene_repository(n), n);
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
            let (ready_s, rss_ready, rss_used) = start_and_touch(binary, &scene_repository_of(INT8, n), n);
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
                wait_for(EFFLOC_ADDR, "/readyz", "effloc --models");
                wrk_paths(EFFLOC_ADDR, 16, 2, paths); // warm every scene's sessions
                let before = batch_totals(EFFLOC_ADDR);
                let run = wrk_paths(EFFLOC_ADDR, *clients, o.seconds, paths);
                let after = batch_totals(EFFLOC_ADDR);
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
    wait_for(EFFLOC_ADDR, "/readyz", "effloc --models --preload none");
    let (mut cold, mut loads, mut warm) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..8 {
        let path = format!("/v1/scenes/s{i}/relocalize");
        let (status, ms, body) = post_frame(EFFLOC_ADDR, &path, &frame);
        assert_eq!(status, 200, "cold request: {body}");
        cold.push(ms);
        loads.push(body["timing"]["load_ms"].as_f64().unwrap_or(0.0));
        for _ in 0..3 {
            let (status, ms, body) = post_frame(EFFLOC_ADDR, &path, &frame);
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
        wait_for(EFFLOC_ADDR, "/readyz", "effloc --models");
        wrk_paths(EFFLOC_ADDR, 16, 2, &["/v1/scenes/s0/relocalize", "/v1/scenes/s1/relocalize"]);
        let mut alone = Vec::new();
        // (busy clients, the quiet scene's runs, the busy scene's runs)
        let mut beside: Vec<(usize, Vec<Run>, Vec<Run>)> =
            [16, 48].iter().map(|&c| (c, Vec::new(), Vec::new())).collect();
        for round in 0..o.rounds {
            alone.push(wrk_paths(EFFLOC_ADDR, 1, o.seconds, &["/v1/scenes/s1/relocalize"]));
            for (clients, quiet, busy) in beside.iter_mut() {
                let (seconds, clients) = (o.seconds, *clients);
                let saturating = std::thread::spawn(move || {
                    wrk_paths(EFFLOC_ADDR, clients, seconds + 2, &["/v1/scenes/s0/relocalize"])
                });
                std::thread::sleep(Duration::from_secs(1));
                quiet.push(wrk_paths(EFFLOC_ADDR, 1, o.seconds, &["/v1/scenes/s1/relocalize"]));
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

/// One request of the open-loop run: when it was sent, how long it took, what came back
/// (0: no HTTP answer: connection refused or reset).
struct Sent {
    at: Duration,
    latency: Duration,
    status: u16,
}

/// Sends POSTs of the benchmark frame at `rate` per second for `seconds`, each on its
/// own schedule whatever the server does (open loop: wrk's closed loop would slow down
/// with the server and never overload it). `during(elapsed)` runs every 100 ms.
fn open_loop(rate: f64, seconds: f64, mut during: impl FnMut(Duration)) -> Vec<Sent> {
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    let body = bytes::Bytes::from(std::fs::read(FRAME).expect("the benchmark frame"));
    runtime.block_on(async move {
        let client = reqwest::Client::builder().pool_max_idle_per_host(256).build().unwrap();
        let url = format!("http://{EFFLOC_ADDR}/v1/relocalize");
        let started = tokio::time::Instant::now();
        let count = (rate * seconds) as usize;
        let (results_tx, mut results_rx) = tokio::sync::mpsc::unbounded_channel();
        let mut next_tick = started;
        for i in 0..count {
            let due = started + Duration::from_secs_f64(i as f64 / rate);
            if due >= next_tick {
                during(started.elapsed());
                next_tick += Duration::from_millis(100);
            }
            tokio::time::sleep_until(due).await;
            let (client, url, body, tx) = (client.clone(), url.clone(), body.clone(), results_tx.clone());
            tokio::spawn(async move {
                let sent = tokio::time::Instant::now();
                let response = client.post(&url).header("content-type", "image/jpeg").body(body).send().await;
                let status = match response {
                    Ok(r) => {
                        let status = r.status().as_u16();
                        let _ = r.bytes().await;
                        status
                    }
                    Err(_) => 0,
                };
                let _ = tx.send(Sent { at: sent - started, latency: sent.elapsed(), status });
            });
        }
        drop(results_tx);
        let mut all = Vec::with_capacity(count);
        while let Some(sent) = results_rx.recv().await {
            all.push(sent);
        }
        all
    })
}

fn percentile_ms(latencies: &mut [f64], p: f64) -> f64 {
    if latencies.is_empty() {
        return f64::NAN;
    }
    latencies.sort_by(|a, b| a.partial_cmp(b).unwrap());
    latencies[((latencies.len() as f64 - 1.0) * p).round() as usize]
}

/// Open-loop overload: 3 x the measured capacity for 30 s, then again with SIGTERM
/// halfway. Returns markdown.
fn overload(effloc: &Path) -> String {
    eprintln!("[bench] overload: capacity (closed loop, c=16)");
    let server = start_effloc(effloc, &[]);
    wait_for(EFFLOC_ADDR, "/readyz", "effloc");
    wrk(EFFLOC_ADDR, 16, 2);
    let capacity = wrk(EFFLOC_ADDR, 16, 8).rps;
    let rate = 3.0 * capacity;
    eprintln!("[bench] overload: {rate:.0} req/s offered (3 x {capacity:.1}) for 30 s");
    let pid = server.0.id();
    let mut peak_rss = 0f64;
    let sent = open_loop(rate, 30.0, |_| peak_rss = peak_rss.max(rss_mib(pid).0));
    drop(server);
    let count = |status: u16| sent.iter().filter(|s| s.status == status).count();
    let mut ok: Vec<f64> = sent.iter().filter(|s| s.status == 200).map(|s| s.latency.as_secs_f64() * 1e3).collect();
    let mut refused: Vec<f64> =
        sent.iter().filter(|s| s.status == 503).map(|s| s.latency.as_secs_f64() * 1e3).collect();
    let other = sent.len() - count(200) - count(503);
    let mut md = format!(
        "## Open-loop overload\n\nMachine: {}. `scripts/bench.sh --overload-only`: the trained default model with the \
         default flags; capacity measured closed-loop (wrk, c=16, 8 s): **{capacity:.1} req/s**. Then requests of the \
         1280x960 q90 frame sent at a fixed **{rate:.0} req/s (3 x capacity) for 30 s**, each on its own schedule \
         (the load generator runs on the same 2 cores).\n\n\
         | sent | 200 | 503 | other | 200 p50 / p99 | 503 p50 / p99 | peak RSS |\n|---:|---:|---:|---:|---:|---:|---:|\n\
         | {} | {} | {} | {other} | {:.0} / {:.0} ms | {:.1} / {:.1} ms | {peak_rss:.0} MiB |\n",
        machine(),
        sent.len(),
        count(200),
        count(503),
        percentile_ms(&mut ok, 0.5),
        percentile_ms(&mut ok, 0.99),
        percentile_ms(&mut refused, 0.5),
        percentile_ms(&mut refused, 0.99),
    );

    eprintln!("[bench] overload: again, with SIGTERM after 15 s");
    let mut server = start_effloc(effloc, &[]);
    wait_for(EFFLOC_ADDR, "/readyz", "effloc");
    let pid = server.0.id();
    let mut signalled: Option<Duration> = None;
    let sent = open_loop(rate, 30.0, |elapsed| {
        if signalled.is_none() && elapsed >= Duration::from_secs(15) {
            // SAFETY: signalling our own child.
            unsafe { libc::kill(pid as libc::pid_t, libc::SIGTERM) };
            signalled = Some(elapsed);
        }
    });
    let exit = server.0.wait().expect("effloc exits");
    std::mem::forget(server); // already reaped
    let at = signalled.expect("SIGTERM was sent");
    let before: Vec<&Sent> = sent.iter().filter(|s| s.at < at).collect();
    let unanswered_before = before.iter().filter(|s| s.status == 0).count();
    let after = sent.len() - before.len();
    let answered_after = sent.iter().filter(|s| s.at >= at && s.status != 0).count();
    md += &format!(
        "\nWith SIGTERM 15 s in: of the {} requests sent before it, {} were answered 200, {} 503, and **{unanswered_before} \
         got no answer**; of the {after} sent after it, {answered_after} got an HTTP answer (503 shutting_down while \
         draining) and the rest found the port closed. Exit status: **{}**.\n",
        before.len(),
        before.iter().filter(|s| s.status == 200).count(),
        before.iter().filter(|s| s.status == 503).count(),
        exit.code().map_or("killed".to_string(), |c| c.to_string()),
    );
    md
}

fn main() {
    let o = options();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    std::env::set_current_dir(root).unwrap();
    let effloc = root.join("target/release/effloc");
    assert!(effloc.is_file(), "build first: cargo build --release (scripts/bench.sh does)");
    if o.cheaper_only || o.scenes_only || o.overload_only || o.confidence_only || o.loads_only {
        let md = if o.loads_only {
            loads(&effloc, o.baseline.as_deref(), &o)
        } else if o.cheaper_only {
            cheaper_poses(&effloc, &o)
        } else if o.confidence_only {
            confidence(&effloc, &o)
        } else if o.scenes_only {
            scenes(&effloc, o.baseline.as_deref(), &o)
        } else {
            overload(&effloc)
        };
        println!("{md}");
        if let Some(out) = o.out {
            if let Some(dir) = out.parent() {
                std::fs::create_dir_all(dir).expect("create --out's folder");
            }
            std::fs::write(&out, &md).expect("write --out");
        }
        return;
    }

    eprintln!("[bench] in-process ceiling");
    let ceiling_out = Command::new(&effloc).args(["bench", "--json"]).output().expect("effloc bench");
    assert!(ceiling_out.status.success(), "{}", String::from_utf8_lossy(&ceiling_out.stderr));
    let report: effloc::bench::CeilingReport = serde_json::from_slice(&ceiling_out.stdout).expect("ceiling JSON");
    let ceiling_md = report.markdown();

    eprintln!("[bench] starting effloc and the Python peer");
    let server = start_effloc(&effloc, &["--jpeg-decoding", "exact"]);
    let peer = start_peer("models/effloc.onnx");
    wait_for(EFFLOC_ADDR, "/readyz", "effloc");

    let pid = server.0.id();
    let mut effloc_runs: Vec<Vec<Run>> = vec![Vec::new(); CONCURRENCY.len()];
    let mut peer_runs: Vec<Vec<Run>> = vec![Vec::new(); CONCURRENCY.len()];
    let mut served = 0u64;
    let mut rss_checkpoints: Vec<(u64, f64)> = Vec::new();
    for round in 0..o.rounds {
        for (i, &c) in CONCURRENCY.iter().enumerate() {
            // Alternate who goes first: the machine's noise drifts.
            let order: [bool; 2] = if (round + i) % 2 == 0 { [true, false] } else { [false, true] };
            for is_effloc in order {
                let run = wrk(if is_effloc { EFFLOC_ADDR } else { PEER_ADDR }, c, o.seconds);
                eprintln!(
                    "[bench] round {round} c={c:<2} {:<6} {:6.1} req/s  p50 {:7.1} ms  p99 {:7.1} ms  errors {}",
                    if is_effloc { "effloc" } else { "peer" },
                    run.rps,
                    run.p50_ms,
                    run.p99_ms,
                    run.errors
                );
                if is_effloc {
                    served += run.requests;
                    rss_checkpoints.push((served, rss_mib(pid).0));
                    effloc_runs[i].push(run);
                } else {
                    peer_runs[i].push(run);
                }
            }
        }
    }
    // Soak: 10,000 more requests at c=16; RSS after the first and the tenth thousand.
    eprintln!("[bench] soak: 10,000 requests at c=16");
    let (mut soaked, mut rss_first_k, mut rss_tenth_k) = (0u64, None, 0.0);
    while soaked < 10_000 {
        soaked += wrk(EFFLOC_ADDR, 16, 10).requests;
        let rss = rss_mib(pid).0;
        if rss_first_k.is_none() && soaked >= 1000 {
            rss_first_k = Some((soaked, rss));
        }
        rss_tenth_k = rss;
    }
    let rss_first_k = rss_first_k.expect("at least 1000 requests");
    let (_, peak_rss) = rss_mib(pid);
    drop(server);

    // The opt-in DCT-scaled decoding, served the same way at c=16.
    let scaled_server = start_effloc(&effloc, &["--jpeg-decoding", "dct-scaled"]);
    wait_for(EFFLOC_ADDR, "/readyz", "effloc --jpeg-decoding dct-scaled");
    let mut scaled_runs = Vec::new();
    let mut peer_c16 = Vec::new();
    for _ in 0..o.rounds {
        scaled_runs.push(wrk(EFFLOC_ADDR, 16, o.seconds));
        peer_c16.push(wrk(PEER_ADDR, 16, o.seconds));
    }
    drop(scaled_server);
    drop(peer);
    let scaled = summarize(&scaled_runs);
    let peer_again = summarize(&peer_c16);

    let e: Vec<Run> = effloc_runs.iter().map(|r| summarize(r)).collect();
    let p: Vec<Run> = peer_runs.iter().map(|r| summarize(r)).collect();
    let ceiling_rps = report.ceiling_exact;
    let c16 = CONCURRENCY.iter().position(|&c| c == 16).unwrap();
    let pre_ms =
        report.preprocess.iter().find(|r| r.frame == "plaza_1280x960_q90.jpg").expect("1280x960 frame").exact_cpu_ms;
    let infer1_ms =
        report.inference.iter().find(|r| r.batch == 1 && r.intra_threads == 1).expect("batch 1").wall_ms_per_batch;
    let (low, high) = rss_checkpoints.iter().fold((f64::MAX, 0f64), |(lo, hi), (_, r)| (lo.min(*r), hi.max(*r)));

    let mut md = String::new();
    md.push_str(&format!(
        "Machine: {}. Model: `models/effloc.onnx` (EffLoc M5, 256x256). Frame: 1280x960 JPEG q90. \
                          {} rounds of {} s per server and concurrency, interleaved; medians over rounds.\n\n",
        machine(),
        o.rounds,
        o.seconds
    ));
    md.push_str("### Served over HTTP (wrk, closed loop)\n\n| concurrency | effloc req/s | p50 ms | p90 ms | p99 ms | errors | Python peer req/s | p50 ms | p90 ms | p99 ms | errors |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n");
    for (i, c) in CONCURRENCY.iter().enumerate() {
        md.push_str(&format!(
            "| {c} | {:.1} | {:.1} | {:.1} | {:.1} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {} |\n",
            e[i].rps,
            e[i].p50_ms,
            e[i].p90_ms,
            e[i].p99_ms,
            e[i].errors,
            p[i].rps,
            p[i].p50_ms,
            p[i].p90_ms,
            p[i].p99_ms,
            p[i].errors
        ));
    }
    let mark = |ok: bool| if ok { "met" } else { "not met" };
    let r_ceiling = e[c16].rps / ceiling_rps;
    let r_peer = e[c16].rps / p[c16].rps;
    let r_p99 = e[c16].p99_ms / p[c16].p99_ms;
    let r_p50 = e[0].p50_ms / (pre_ms + infer1_ms);
    let growth = rss_tenth_k - rss_first_k.1;
    md.push_str(&format!(
        "\nWith DCT-scaled decoding (`--jpeg-decoding dct-scaled`, the default since the cheaper-poses measurements), c=16: {:.1} req/s, p50 {:.1} ms, p99 {:.1} ms, {} errors; the Python peer in the same \
         interleaved runs: {:.1} req/s ({:.2} x).\n",
        scaled.rps, scaled.p50_ms, scaled.p99_ms, scaled.errors, peer_again.rps, scaled.rps / peer_again.rps));
    md.push_str(&format!(
        "\nMemory: peak RSS of effloc {peak_rss:.0} MiB; RSS between {low:.0} and {high:.0} MiB across the load levels above \
         (allocator high-water after the c=64 runs); soak at c=16 after the rounds: {:.1} MiB after {} requests, {:.1} MiB after {soaked}.\n\n",
        rss_first_k.1, rss_first_k.0, rss_tenth_k));
    md.push_str("### Targets\n\n| target | measured | verdict |\n| --- | --- | --- |\n");
    md.push_str(&format!(
        "| throughput at c=16 >= 0.9 x ceiling ({ceiling_rps:.1} img/s) | {:.1} req/s = {r_ceiling:.2} x | {} |\n",
        e[c16].rps,
        mark(r_ceiling >= 0.9)
    ));
    md.push_str(&format!("| throughput at c=16 >= 1.5 x Python peer | {:.2} x | {} |\n", r_peer, mark(r_peer >= 1.5)));
    md.push_str(&format!(
        "| p99 at c=16 <= 0.5 x Python peer's | {:.1} / {:.1} ms = {r_p99:.2} x | {} |\n",
        e[c16].p99_ms,
        p[c16].p99_ms,
        mark(r_p99 <= 0.5)
    ));
    md.push_str(&format!("| p50 at c=1 <= 1.1 x (preprocess {pre_ms:.1} + batch-1 inference {infer1_ms:.1} ms) | {:.1} ms = {r_p50:.2} x | {} |\n", e[0].p50_ms, mark(r_p50 <= 1.1)));
    md.push_str(&format!(
        "| RSS stable (soak: first vs tenth thousand requests) | {growth:+.1} MiB | {} |\n",
        mark(growth.abs() <= 0.02 * rss_first_k.1)
    ));
    md.push_str("\n### In-process ceiling\n\n");
    md.push_str(&ceiling_md);
    md.push('\n');
    md.push_str(&cheaper_poses(&effloc, &o));
    md.push('\n');
    md.push_str(&scenes(&effloc, o.baseline.as_deref(), &o));
    md.push('\n');
    md.push_str(&overload(&effloc));
    println!("{md}");
    if let Some(out) = o.out {
        std::fs::write(&out, &md).expect("write --out");
        eprintln!("[bench] wrote {}", out.display());
    }
}
