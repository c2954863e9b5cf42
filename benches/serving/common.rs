//! What every scenario shares: servers on ephemeral ports, a small HTTP client, wrk,
//! and the statistics the tables quote.

use std::io::{BufRead, BufReader};
use std::net::TcpListener;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use serde_json::Value;

pub const FRAME: &str = "tests/fixtures/plaza_1280x960_q90.jpg";

/// A server this benchmark started, on a port the system chose; stopped (SIGTERM,
/// then reaped) when dropped.
pub struct Server {
    child: Child,
    /// `host:port` of its HTTP listener.
    pub addr: String,
}

impl Server {
    /// `effloc serve` with `args`, on ephemeral HTTP and gRPC ports; returns once it
    /// listens (its log's first JSON line names the addresses).
    pub fn effloc(binary: &Path, args: &[&str]) -> Server {
        let mut child = Command::new(binary)
            .arg("serve")
            .args(args)
            .args(["--addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0", "--log-format", "json"])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("effloc serve");
        let stderr = child.stderr.take().expect("stderr piped");
        let (tx, rx) = std::sync::mpsc::channel();
        // Reads the log to the end, so the server never blocks on a full pipe.
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if let Ok(v) = serde_json::from_str::<Value>(&line) {
                    if let Some(addr) = v["http_addr"].as_str() {
                        let _ = tx.send(addr.to_string());
                    }
                }
            }
        });
        match rx.recv_timeout(Duration::from_secs(120)) {
            Ok(addr) => Server { child, addr },
            Err(_) => {
                let _ = child.kill();
                panic!("{} serve {args:?} did not start listening", binary.display());
            }
        }
    }

    /// Another program serving HTTP on `port` (the Python peer).
    pub fn other(child: Child, port: u16) -> Server {
        Server { child, addr: format!("127.0.0.1:{port}") }
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Waits for the process to exit by itself (after a signal sent meanwhile).
    pub fn wait(mut self) -> std::process::ExitStatus {
        let status = self.child.wait().expect("the server exits");
        std::mem::forget(self); // reaped: nothing for Drop to signal
        status
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        // SAFETY: signalling our own child.
        unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
        let _ = self.child.wait();
    }
}

/// A port free now, for a program that cannot be told to take one (the Python peer).
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).expect("a free port").port()
}

/// The effloc under test, on the default model with `extra`.
pub fn start_effloc(binary: &Path, extra: &[&str]) -> Server {
    start_effloc_on(binary, "models/effloc.onnx", extra)
}

pub fn start_effloc_on(binary: &Path, model: &str, extra: &[&str]) -> Server {
    let mut args = vec!["--model", model];
    args.extend_from_slice(extra);
    Server::effloc(binary, &args)
}

/// The Python peer (bench/peer: FastAPI + ONNX Runtime) serving `model`.
pub fn start_peer(model: &str) -> Server {
    let port = free_port();
    let child = Command::new(".venv-peer/bin/uvicorn")
        .args(["--app-dir", "bench/peer", "app:app", "--workers", "2", "--port", &port.to_string()])
        .args(["--host", "127.0.0.1", "--log-level", "warning"])
        .env("PEER_MODEL", model)
        .stdout(Stdio::null())
        .spawn()
        .expect("peer (.venv-peer: scripts/bench.sh makes it)");
    let peer = Server::other(child, port);
    wait_for(&peer.addr, "/livez", "the Python peer");
    peer
}

/// The benchmark's HTTP client (the tests' reqwest) on a runtime of its own: the
/// scenarios themselves are plain threads.
fn http() -> &'static (tokio::runtime::Runtime, reqwest::Client) {
    static HTTP: OnceLock<(tokio::runtime::Runtime, reqwest::Client)> = OnceLock::new();
    HTTP.get_or_init(|| {
        let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("a runtime");
        let client = reqwest::Client::builder().timeout(Duration::from_secs(60)).build().expect("an HTTP client");
        (runtime, client)
    })
}

/// A GET's status and body; `None` when nothing answers.
pub fn get(addr: &str, path: &str) -> Option<(u16, String)> {
    let (runtime, client) = http();
    runtime.block_on(async {
        let r = client.get(format!("http://{addr}{path}")).timeout(Duration::from_secs(2)).send().await.ok()?;
        let status = r.status().as_u16();
        Some((status, r.text().await.ok()?))
    })
}

/// One POST of a JPEG frame: (status, latency in ms, JSON body).
pub fn post_frame(addr: &str, path: &str, frame: &[u8]) -> (u16, f64, Value) {
    let (runtime, client) = http();
    let started = Instant::now();
    runtime.block_on(async {
        let r = client
            .post(format!("http://{addr}{path}"))
            .header("content-type", "image/jpeg")
            .body(frame.to_vec())
            .send()
            .await
            .expect("the POST is answered");
        let status = r.status().as_u16();
        let body = r.json::<Value>().await.unwrap_or(Value::Null);
        (status, started.elapsed().as_secs_f64() * 1e3, body)
    })
}

/// Images and batches run so far, over every scene: (sum, count) of effloc_batch_size.
pub fn batch_totals(addr: &str) -> (f64, f64) {
    let metrics = get(addr, "/metrics").map(|(_, body)| body).unwrap_or_default();
    let total = |prefix: &str| -> f64 {
        metrics
            .lines()
            .filter(|l| l.starts_with(prefix))
            .filter_map(|l| l.rsplit(' ').next().and_then(|v| v.parse::<f64>().ok()))
            .sum()
    };
    (total("effloc_batch_size_sum{"), total("effloc_batch_size_count{"))
}

pub fn wait_for(addr: &str, path: &str, what: &str) {
    let deadline = Instant::now() + Duration::from_secs(120);
    while get(addr, path).map(|(status, _)| status) != Some(200) {
        assert!(Instant::now() < deadline, "{what} did not come up on {addr}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Waits until no version serves on its optimising session (the settling gauge at 0;
/// a build without the gauge never settles: it is settled once ready).
pub fn wait_settled(addr: &str) {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let metrics = get(addr, "/metrics").map(|(_, body)| body).unwrap_or_default();
        let settling = metrics
            .lines()
            .find(|l| l.starts_with("effloc_scene_versions_settling "))
            .and_then(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
            .unwrap_or(0.0);
        if settling == 0.0 {
            return;
        }
        assert!(Instant::now() < deadline, "the versions on {addr} did not settle");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// (VmRSS, VmHWM) in MiB.
pub fn rss_mib(pid: u32) -> (f64, f64) {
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
pub struct Run {
    pub rps: f64,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub errors: u64,
    pub requests: u64,
}

pub fn wrk(addr: &str, concurrency: usize, seconds: u64) -> Run {
    wrk_paths(addr, concurrency, seconds, &["/v1/relocalize"])
}

/// wrk over `paths`, each connection taking them in turn (bench/post.lua).
pub fn wrk_paths(addr: &str, concurrency: usize, seconds: u64, paths: &[&str]) -> Run {
    wrk_body(addr, concurrency, seconds, paths, FRAME)
}

/// wrk over `paths` POSTing `body` (a JPEG, or a PNG by its name).
pub fn wrk_body(addr: &str, concurrency: usize, seconds: u64, paths: &[&str], body: &str) -> Run {
    let kind = if body.ends_with(".png") { "image/png" } else { "image/jpeg" };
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
        .env("WRK_BODY", body)
        .env("WRK_TYPE", kind)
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

pub fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let n = xs.len();
    if n % 2 == 1 {
        xs[n / 2]
    } else {
        (xs[n / 2 - 1] + xs[n / 2]) / 2.0
    }
}

pub fn summarize(runs: &[Run]) -> Run {
    Run {
        rps: median(runs.iter().map(|r| r.rps).collect()),
        p50_ms: median(runs.iter().map(|r| r.p50_ms).collect()),
        p90_ms: median(runs.iter().map(|r| r.p90_ms).collect()),
        p99_ms: median(runs.iter().map(|r| r.p99_ms).collect()),
        errors: runs.iter().map(|r| r.errors).sum(),
        requests: runs.iter().map(|r| r.requests).sum(),
    }
}

pub fn machine() -> String {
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

pub fn ceiling(effloc: &Path, model: &str) -> effloc::bench::CeilingReport {
    let out = Command::new(effloc).args(["bench", "--json", "--model", model]).output().expect("effloc bench");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("ceiling JSON")
}
