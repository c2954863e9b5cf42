//! A real `effloc serve` process on ephemeral loopback ports, for the integration
//! tests, plus the fixtures' golden outputs.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::Deserialize;

pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

pub fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(fixtures().join(name)).unwrap_or_else(|e| panic!("fixture {name}: {e}"))
}

#[derive(Debug, Deserialize)]
pub struct GoldenFrame {
    pub file: String,
    pub output: [f64; 6],
    pub position: [f64; 3],
    pub orientation: Quat,
}

#[derive(Debug, Deserialize, Clone, Copy)]
pub struct Quat {
    pub w: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// Angle between two orientations in degrees, accurate for tiny angles (the chord
/// between the quaternions, not acos of a dot product near 1).
pub fn angle_deg(a: Quat, b: Quat) -> f64 {
    let d = |s: f64| {
        ((a.w - s * b.w).powi(2) + (a.x - s * b.x).powi(2) + (a.y - s * b.y).powi(2) + (a.z - s * b.z).powi(2)).sqrt()
    };
    let chord = d(1.0).min(d(-1.0));
    (4.0 * (chord / 2.0).asin()).to_degrees()
}

pub fn golden() -> Vec<GoldenFrame> {
    #[derive(Deserialize)]
    struct Doc {
        frames: Vec<GoldenFrame>,
    }
    let text = std::fs::read_to_string(fixtures().join("golden.json")).expect("golden.json");
    serde_json::from_str::<Doc>(&text).expect("golden.json parses").frames
}

pub fn binary() -> &'static str {
    env!("CARGO_BIN_EXE_effloc")
}

pub struct Server {
    child: Child,
    pub http: SocketAddr,
    pub grpc: SocketAddr,
    /// `--admin-addr`'s, when given.
    pub admin: Option<SocketAddr>,
    /// `--admin-token-file`'s token, when given: /metrics on the public port needs it.
    pub admin_token: Option<String>,
    logs: Arc<Mutex<Vec<String>>>,
}

impl Server {
    /// Starts the tiny fixture model with `extra` flags and waits for "listening".
    /// Exact JPEG decoding: these tests compare with the PyTorch reference bit for bit.
    pub fn start(extra: &[&str]) -> Server {
        let model = fixtures().join("tiny.onnx");
        let mut args: Vec<String> =
            vec!["--model".into(), model.display().to_string(), "--jpeg-decoding".into(), "exact".into()];
        args.extend(extra.iter().map(|s| s.to_string()));
        Server::start_with(&args)
    }

    pub fn start_with(args: &[String]) -> Server {
        let mut command = Command::new(binary());
        command
            .arg("serve")
            .args(["--addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0", "--log-format", "json"])
            .args(args)
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        let mut child = command.spawn().expect("spawn effloc serve");
        let stderr = child.stderr.take().expect("stderr piped");
        let logs = Arc::new(Mutex::new(Vec::new()));
        let (tx, rx) = std::sync::mpsc::channel();
        let sink = logs.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) {
                    if let (Some(h), Some(g)) = (v["http_addr"].as_str(), v["grpc_addr"].as_str()) {
                        let admin = v["admin_addr"].as_str().map(|a| a.parse::<SocketAddr>().unwrap());
                        let _ = tx.send((h.parse::<SocketAddr>().unwrap(), g.parse::<SocketAddr>().unwrap(), admin));
                    }
                }
                sink.lock().unwrap().push(line);
            }
        });
        let (http, grpc, admin) = match rx.recv_timeout(Duration::from_secs(60)) {
            Ok(addrs) => addrs,
            Err(_) => {
                let _ = child.kill();
                panic!("server did not start; logs:\n{}", logs.lock().unwrap().join("\n"));
            }
        };
        let admin_token = args
            .iter()
            .position(|a| a == "--admin-token-file")
            .and_then(|i| args.get(i + 1))
            .map(|file| std::fs::read_to_string(file).expect("the admin token file").trim().to_string());
        Server { child, http, grpc, admin, admin_token, logs }
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{}", self.http, path)
    }

    /// `path` on the admin listener when the server has one (`--admin-addr`), else on
    /// the public port: /metrics and the operator's model list are there.
    pub fn admin_url(&self, path: &str) -> String {
        format!("http://{}{}", self.admin.unwrap_or(self.http), path)
    }

    pub fn logs(&self) -> Vec<String> {
        self.logs.lock().unwrap().clone()
    }

    /// Polls /readyz until it answers 200.
    /// Ready, and every version loaded at start-up settled onto its own sessions (a
    /// first load answers on its optimising session until then): the steady state the
    /// tests check. `wait_answering` is readiness alone.
    pub async fn wait_ready(&self) {
        self.wait_answering().await;
        self.wait_settled().await;
    }

    /// /readyz answers 200.
    pub async fn wait_answering(&self) {
        let client = reqwest::Client::new();
        let deadline = Instant::now() + Duration::from_secs(60);
        while Instant::now() < deadline {
            if let Ok(r) = client.get(self.url("/readyz")).send().await {
                if r.status() == 200 {
                    return;
                }
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        panic!("server never became ready; logs:\n{}", self.logs().join("\n"));
    }

    /// No version serves on its optimising session (`effloc_scene_versions_settling` 0).
    pub async fn wait_settled(&self) {
        let client = reqwest::Client::new();
        // /metrics moves to the admin address when there is one.
        let metrics = self.admin_url("/metrics");
        let deadline = Instant::now() + Duration::from_secs(60);
        while Instant::now() < deadline {
            let mut request = client.get(&metrics);
            if let Some(token) = &self.admin_token {
                request = request.bearer_auth(token);
            }
            if let Ok(r) = request.send().await {
                let text = r.text().await.unwrap_or_default();
                if metric(&text, "effloc_scene_versions_settling") == Some(0.0) {
                    return;
                }
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        panic!("the versions never settled; logs:\n{}", self.logs().join("\n"));
    }

    /// (VmRSS, VmHWM) of the server process, in bytes.
    pub fn memory(&self) -> (u64, u64) {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).expect("/proc status");
        let field = |name: &str| -> u64 {
            status
                .lines()
                .find(|l| l.starts_with(name))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
                .unwrap_or(0)
                * 1024
        };
        (field("VmRSS:"), field("VmHWM:"))
    }

    /// Threads of the server process (the blocking pool's among them).
    pub fn threads(&self) -> usize {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).expect("/proc status");
        status.lines().find_map(|l| l.strip_prefix("Threads:")?.trim().parse().ok()).expect("Threads:")
    }

    pub fn signal_terminate(&self) {
        self.signal(libc::SIGTERM);
    }

    pub fn signal(&self, signal: libc::c_int) {
        // SAFETY: kill(2) on our own child's pid.
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, signal);
        }
    }

    /// Waits for the process to exit (after `signal_terminate`).
    pub fn wait_exit(&mut self, timeout: Duration) -> ExitStatus {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(status) = self.child.try_wait().expect("try_wait") {
                return status;
            }
            if Instant::now() > deadline {
                let _ = self.child.kill();
                panic!("server did not exit within {timeout:?}; logs:\n{}", self.logs().join("\n"));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// One metric sample's value from Prometheus text, e.g. `effloc_batch_size_count`.
pub fn metric(text: &str, name_and_labels: &str) -> Option<f64> {
    text.lines().filter(|l| !l.starts_with('#')).find_map(|l| {
        l.strip_prefix(name_and_labels).and_then(|rest| rest.strip_prefix(' ')).map(|v| v.trim().parse().unwrap())
    })
}

/// A PNG of `width` x `height` filled with one grey level.
pub fn grey_png(width: u32, height: u32, level: u8) -> Vec<u8> {
    let img = image::RgbImage::from_pixel(width, height, image::Rgb([level, level, level]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).expect("encode png");
    out.into_inner()
}

/// A PNG header claiming `width` x `height` (no pixel data): a decompression bomb's
/// first bytes, which the server must refuse from the header alone.
pub fn png_header_claiming(width: u32, height: u32) -> Vec<u8> {
    let mut ihdr = b"IHDR".to_vec();
    ihdr.extend_from_slice(&width.to_be_bytes());
    ihdr.extend_from_slice(&height.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]); // 8-bit RGB
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    out.extend_from_slice(&13u32.to_be_bytes());
    out.extend_from_slice(&ihdr);
    out.extend_from_slice(&crc32(&ihdr).to_be_bytes());
    // The start of the compressed pixel data (a zlib header), as a real file has.
    let idat = b"IDAT\x78\x9c".to_vec();
    out.extend_from_slice(&2u32.to_be_bytes());
    out.extend_from_slice(&idat);
    out.extend_from_slice(&crc32(&idat).to_be_bytes());
    out
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

/// openapi.yaml as the binary serves it (and as committed).
pub fn binary_openapi() -> &'static str {
    include_str!("../../../openapi.yaml")
}

/// POSTs a fixture frame to the server's HTTP API; returns the JSON answer.
pub async fn post_fixture(server: &Server, file: &str) -> serde_json::Value {
    let content_type = if file.ends_with(".png") { "image/png" } else { "image/jpeg" };
    reqwest::Client::new()
        .post(server.url("/v1/relocalize"))
        .header("content-type", content_type)
        .body(fixture(file))
        .send()
        .await
        .expect("request sent")
        .json()
        .await
        .expect("JSON answer")
}

/// Writes a copy of the ONNX model `source` to `target` with some `effloc.*`
/// metadata values replaced (e.g. another scene name): a second real model file for
/// the repository tests, without PyTorch.
pub fn model_with_metadata(source: &Path, target: &Path, replace: &[(&str, &str)]) {
    let bytes = std::fs::read(source).expect("read model");
    let rewritten = effloc::onnx_metadata::with_metadata(&bytes, replace).expect("rewrite metadata");
    std::fs::write(target, rewritten).expect("write model");
}

/// A fresh empty folder under the target directory, for one test's files.
pub fn scratch_dir(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create scratch dir");
    dir
}

/// OpenAPI 3.0's `nullable: true` as JSON Schema says it: the type or null.
pub fn nullable_as_json_schema(value: &mut serde_json::Value) {
    match value {
        serde_json::Value::Object(map) => {
            if map.remove("nullable") == Some(serde_json::Value::Bool(true)) {
                if let Some(t) = map.get("type").cloned() {
                    map.insert("type".into(), serde_json::json!([t, "null"]));
                }
            }
            map.values_mut().for_each(nullable_as_json_schema);
        }
        serde_json::Value::Array(items) => items.iter_mut().for_each(nullable_as_json_schema),
        _ => {}
    }
}

/// A validator for one of openapi.yaml's schemas.
pub fn openapi_validator(schema: &str) -> jsonschema::Validator {
    let mut doc: serde_json::Value = serde_yaml::from_str(binary_openapi()).expect("openapi.yaml parses");
    nullable_as_json_schema(&mut doc);
    let root = serde_json::json!({
        "$ref": format!("#/components/schemas/{schema}"),
        "components": doc["components"],
    });
    jsonschema::validator_for(&root).expect("schema compiles")
}
