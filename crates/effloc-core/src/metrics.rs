//! The Prometheus registry: base units (seconds), `_total` counters, and only
//! bounded labels (protocol, endpoint, status code, drop reason, and the scenes
//! loaded now: a removed scene's series are removed with it).

use std::time::Duration;

use std::collections::{HashMap, HashSet};
use std::sync::RwLock;

use prometheus::core::{Collector, MetricVec, MetricVecBuilder};
use prometheus::{
    Encoder, GaugeVec, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, IntGaugeVec, Opts, Registry,
    TextEncoder,
};

/// What the `effloc_model_info` series of a scene's serving version says.
#[derive(Debug, Clone, Copy)]
pub struct ModelLabels<'a> {
    /// The scene it serves.
    pub scene: &'a str,
    /// The model's name (`effloc.name`).
    pub name: &'a str,
    /// The network variant (`effloc`, `small`, `posenet`, ...).
    pub variant: &'a str,
    /// False for seeded random weights.
    pub trained: bool,
    /// `fp32` or `int8`.
    pub precision: &'a str,
    /// The first hex digits of the file's SHA-256.
    pub version: &'a str,
}

/// Which front end a request came through: the only values of the `protocol` label.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Protocol {
    /// The HTTP API.
    Http,
    /// The gRPC API.
    Grpc,
    /// The one-shot `effloc relocalize` command (no server; its metrics are never scraped).
    Local,
}

impl Protocol {
    /// The label's value.
    pub fn as_str(self) -> &'static str {
        match self {
            Protocol::Http => "http",
            Protocol::Grpc => "grpc",
            Protocol::Local => "local",
        }
    }
}

/// Why an accepted request never reached the network.
#[derive(Debug, Clone, Copy)]
pub enum DropReason {
    /// The client went away while it waited.
    Cancelled,
    /// Its deadline passed in the queue.
    Expired,
}

/// Every series the server exports, in one Prometheus registry (`/metrics`).
pub struct Metrics {
    registry: Registry,
    requests: IntCounterVec,
    request_seconds: HistogramVec,
    decode_seconds: HistogramVec,
    preprocess_seconds: HistogramVec,
    queue_seconds: HistogramVec,
    inference_seconds: HistogramVec,
    batch_size: HistogramVec,
    queue_depth: IntGaugeVec,
    in_flight: IntGaugeVec,
    dropped: IntCounterVec,
    inference_failures: IntCounterVec,
    admitted: IntGaugeVec,
    admission_capacity: IntGaugeVec,
    inflight_bytes: IntGauge,
    inflight_bytes_budget: IntGauge,
    ready: IntGauge,
    scene_ready: IntGaugeVec,
    reloads: IntCounterVec,
    reload_failed: IntGaugeVec,
    model_info: GaugeVec,
    confidence_score: HistogramVec,
    out_of_scene: IntCounterVec,
    refine_seconds: HistogramVec,
    refinements: IntCounterVec,
    connections_closed: IntCounterVec,
    lone_batches: IntCounter,
    lone_matchings: IntCounter,
    residency: Residency,
    /// The scenes whose series exist. Checked under this lock by every per-scene
    /// write, and changed under it with the series, so a request of a removed scene
    /// that is answered late cannot bring the scene's series back.
    live_scenes: RwLock<HashSet<String>>,
}

/// Latency buckets from 1 ms to 10 s: a batch-1 inference is ~20 ms here.
fn latency_buckets() -> Vec<f64> {
    vec![0.001, 0.0025, 0.005, 0.01, 0.015, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0]
}

/// Every `outcome` of `effloc_refinements_total` (each exists at 0 from a scene's start).
pub(crate) const REFINE_OUTCOMES: [&str; 13] = [
    "refined",
    "no_nearby_frames",
    "few_matches",
    "no_pose",
    "few_inliers",
    "low_inlier_ratio",
    "focal_mismatch",
    "planar",
    "unconfirmed",
    "far_from_regressed",
    "out_of_scene",
    "unknown_camera",
    "failed",
];

/// The `scene` label of requests that reached no scene (other endpoints, unknown scenes).
pub const NO_SCENE: &str = "";

const MODEL_INFO_LABELS: [&str; 6] = ["scene", "name", "variant", "trained", "precision", "version"];

impl Metrics {
    /// Every series registered, empty.
    pub fn new() -> Metrics {
        let registry = Registry::new();
        let register = |collector: Box<dyn prometheus::core::Collector>| {
            registry.register(collector).expect("unique metric");
        };
        let histograms = |name: &str, help: &str, labels: &[&str], buckets: Vec<f64>| {
            let h =
                HistogramVec::new(HistogramOpts::new(name, help).buckets(buckets), labels).expect("valid histogram");
            register(Box::new(h.clone()));
            h
        };
        let counters = |name: &str, help: &str, labels: &[&str]| {
            let c = IntCounterVec::new(Opts::new(name, help), labels).expect("valid counter");
            register(Box::new(c.clone()));
            c
        };
        let gauges = |name: &str, help: &str, labels: &[&str]| {
            let g = IntGaugeVec::new(Opts::new(name, help), labels).expect("valid gauge");
            register(Box::new(g.clone()));
            g
        };
        let stage = |name: &str, help: &str| histograms(name, help, &["scene"], latency_buckets());

        let requests = counters(
            "effloc_requests_total",
            "Requests answered, by protocol, endpoint, status code and scene (\"\" when none was reached)",
            &["protocol", "endpoint", "status", "scene"],
        );
        let request_seconds = histograms(
            "effloc_request_duration_seconds",
            "Relocalization time from arrival to answer",
            &["protocol", "scene"],
            latency_buckets(),
        );
        let in_flight = gauges("effloc_requests_in_flight", "Relocalization requests being served now", &["protocol"]);
        let dropped = counters(
            "effloc_dropped_requests_total",
            "Accepted requests dropped before inference, by scene and reason",
            &["scene", "reason"],
        );
        let inference_failures = counters(
            "effloc_inference_failures_total",
            "Inference batches that failed, by kind (error, panic)",
            &["kind"],
        );
        let admitted = gauges(
            "effloc_admitted_requests",
            "Relocalization requests admitted and not yet answered, per scene (at its effloc_admission_capacity, 503)",
            &["scene"],
        );
        let admission_capacity =
            gauges("effloc_admission_capacity", "Requests each scene admits at once (--queue-capacity)", &["scene"]);
        let queue_depth = gauges("effloc_queue_depth", "Accepted requests not yet in a running batch", &["scene"]);
        let scene_ready =
            gauges("effloc_scene_ready", "1 while a version of the scene is warmed up and serving", &["scene"]);
        let reloads = counters(
            "effloc_model_reloads_total",
            "Model files loaded after start-up, by scene and result (success, failure)",
            &["scene", "result"],
        );
        let reload_failed = gauges(
            "effloc_model_reload_failed",
            "1 while the scene's newest file failed to load (its previous version, if any, still serves)",
            &["scene"],
        );
        let batch_size = histograms(
            "effloc_batch_size",
            "Images per inference batch",
            &["scene"],
            vec![1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0],
        );
        let confidence_score = histograms(
            "effloc_confidence_score",
            "Confidence score of each answered pose (scenes with a scene index); a falling median is scene drift",
            &["scene"],
            vec![0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65, 0.7, 0.8, 0.9, 1.0],
        );
        let out_of_scene = counters(
            "effloc_out_of_scene_total",
            "Frames judged not of the scene (in_scene false), by scene and action (answered, refused)",
            &["scene", "action"],
        );
        let refinements = counters(
            "effloc_refinements_total",
            "Geometric refinements, by scene and outcome (refined, or why the regressed pose was kept)",
            &["scene", "outcome"],
        );
        let connections_closed = counters(
            "effloc_connections_closed_total",
            "Connections closed, by listener (http, admin, grpc) and why: ended (by the client), silent (no \
             request within the header timeout), idle, max_age, send_timeout (an answer its client did not take), \
             shutdown",
            &["listener", "reason"],
        );
        for listener in ["http", "admin", "grpc"] {
            for reason in ["ended", "silent", "idle", "max_age", "send_timeout", "shutdown"] {
                connections_closed.with_label_values(&[listener, reason]);
            }
        }
        let model_info = GaugeVec::new(
            Opts::new("effloc_model_info", "The model version serving each scene (value 1)"),
            &MODEL_INFO_LABELS,
        )
        .expect("valid gauge");
        register(Box::new(model_info.clone()));
        let lone_batches = IntCounter::new(
            "effloc_lone_request_batches_total",
            "Batches of one run on the lone-request session (more threads: nothing else was running)",
        )
        .expect("valid counter");
        register(Box::new(lone_batches.clone()));
        let lone_matchings = IntCounter::new(
            "effloc_lone_request_matchings_total",
            "Refinements whose matching spread over the idle cores (its request was the only one in the service)",
        )
        .expect("valid counter");
        register(Box::new(lone_matchings.clone()));
        let inflight_bytes = IntGauge::new(
            "effloc_inflight_bytes",
            "Bytes held by admitted requests (bodies, decoded frames, tensors): at the budget, 503",
        )
        .expect("valid gauge");
        register(Box::new(inflight_bytes.clone()));
        let inflight_bytes_budget =
            IntGauge::new("effloc_inflight_bytes_budget", "The byte budget (--max-inflight-bytes)")
                .expect("valid gauge");
        register(Box::new(inflight_bytes_budget.clone()));
        let residency = Residency::new(&register);
        let ready =
            IntGauge::new("effloc_ready", "1 once the default scene (or every scene) is warmed up, 0 otherwise")
                .expect("valid gauge");
        register(Box::new(ready.clone()));
        // Every label value a counter can take exists from the start at 0, so that
        // `increase()` sees its first event and dashboards show a flat line, not nothing.
        for kind in ["error", "panic"] {
            inference_failures.with_label_values(&[kind]);
        }
        for protocol in [Protocol::Http, Protocol::Grpc] {
            in_flight.with_label_values(&[protocol.as_str()]);
        }
        Metrics {
            decode_seconds: stage("effloc_decode_duration_seconds", "Image decoding time"),
            preprocess_seconds: stage("effloc_preprocess_duration_seconds", "Resize, crop and normalisation time"),
            queue_seconds: stage("effloc_queue_duration_seconds", "Time from enqueue to the start of its batch"),
            inference_seconds: stage("effloc_inference_duration_seconds", "ONNX Runtime time per batch"),
            refine_seconds: stage(
                "effloc_refine_duration_seconds",
                "Geometric refinement time after the network's answer (waiting for a place, matching, PnP; \
                 decoding and features where they did not run beside the network)",
            ),
            refinements,
            connections_closed,
            registry,
            requests,
            request_seconds,
            batch_size,
            queue_depth,
            in_flight,
            dropped,
            inference_failures,
            admitted,
            admission_capacity,
            inflight_bytes,
            inflight_bytes_budget,
            ready,
            lone_batches,
            lone_matchings,
            residency,
            scene_ready,
            reloads,
            reload_failed,
            model_info,
            confidence_score,
            out_of_scene,
            live_scenes: RwLock::new(HashSet::new()),
        }
    }

    /// Runs `write` if `scene` is loaded, with its series kept from being removed meanwhile.
    fn if_live(&self, scene: &str, write: impl FnOnce()) {
        let live = self.live_scenes.read().unwrap_or_else(|p| p.into_inner());
        if live.contains(scene) {
            write();
        }
    }

    /// A scene joins the series: its per-scene series exist from now on at 0.
    pub fn add_scene(&self, scene: &str, admission_capacity: usize) {
        let mut live = self.live_scenes.write().unwrap_or_else(|p| p.into_inner());
        live.insert(scene.to_string());
        for reason in ["cancelled", "expired"] {
            self.dropped.with_label_values(&[scene, reason]);
        }
        for result in ["success", "failure"] {
            self.reloads.with_label_values(&[scene, result]);
        }
        for protocol in [Protocol::Http, Protocol::Grpc] {
            self.request_seconds.with_label_values(&[protocol.as_str(), scene]);
        }
        for vec in [&self.decode_seconds, &self.preprocess_seconds, &self.queue_seconds, &self.inference_seconds] {
            vec.with_label_values(&[scene]);
        }
        self.batch_size.with_label_values(&[scene]);
        self.confidence_score.with_label_values(&[scene]);
        for action in ["answered", "refused"] {
            self.out_of_scene.with_label_values(&[scene, action]);
        }
        self.refine_seconds.with_label_values(&[scene]);
        for outcome in REFINE_OUTCOMES {
            self.refinements.with_label_values(&[scene, outcome]);
        }
        self.admitted.with_label_values(&[scene]);
        self.admission_capacity.with_label_values(&[scene]).set(admission_capacity as i64);
        self.queue_depth.with_label_values(&[scene]);
        self.scene_ready.with_label_values(&[scene]);
        self.reload_failed.with_label_values(&[scene]);
    }

    /// A scene left the repository: its series go too (the `scene` label stays
    /// bounded by the scenes loaded now).
    pub fn remove_scene(&self, scene: &str) {
        let mut live = self.live_scenes.write().unwrap_or_else(|p| p.into_inner());
        live.remove(scene);
        remove_scene_series(&self.requests, scene);
        remove_scene_series(&self.request_seconds, scene);
        for vec in [&self.decode_seconds, &self.preprocess_seconds, &self.queue_seconds, &self.inference_seconds] {
            remove_scene_series(vec, scene);
        }
        remove_scene_series(&self.batch_size, scene);
        remove_scene_series(&self.confidence_score, scene);
        remove_scene_series(&self.out_of_scene, scene);
        remove_scene_series(&self.refine_seconds, scene);
        remove_scene_series(&self.refinements, scene);
        remove_scene_series(&self.dropped, scene);
        remove_scene_series(&self.reloads, scene);
        for vec in [&self.admitted, &self.admission_capacity, &self.queue_depth, &self.scene_ready, &self.reload_failed]
        {
            remove_scene_series(vec, scene);
        }
        remove_scene_series(&self.model_info, scene);
    }

    /// `model` now serves its scene; the previous version's series goes.
    pub fn set_model(&self, model: ModelLabels<'_>) {
        remove_scene_series(&self.model_info, model.scene);
        let trained = if model.trained { "true" } else { "false" };
        self.model_info
            .with_label_values(&[model.scene, model.name, model.variant, trained, model.precision, model.version])
            .set(1.0);
    }

    /// `effloc_ready`: 1 while /readyz says ready.
    pub fn set_ready(&self, ready: bool) {
        self.ready.set(i64::from(ready));
    }

    /// `effloc_connections_closed_total{listener, reason}`: one more connection closed, and why.
    pub fn connection_closed(&self, listener: &str, reason: &str) {
        self.connections_closed.with_label_values(&[listener, reason]).inc();
    }

    /// One more batch run alone on the lone-request session (both cores).
    pub fn lone_batch(&self) {
        self.lone_batches.inc();
    }

    /// One more refinement whose matching spread over more than its own thread.
    pub fn lone_matching(&self) {
        self.lone_matchings.inc();
    }

    /// The resident cap (`--max-resident-bytes`) as a gauge, beside what is resident.
    pub fn set_resident_cap(&self, bytes: u64) {
        self.residency.cap.set(i64::try_from(bytes).unwrap_or(i64::MAX));
    }

    /// Scenes resident now and the bytes the cap counts for them.
    pub fn set_resident(&self, scenes: usize, bytes: u64) {
        self.residency.scenes.set(scenes as i64);
        self.residency.bytes.set(i64::try_from(bytes).unwrap_or(i64::MAX));
    }

    /// One more scene evicted to make room.
    pub fn evicted(&self) {
        self.residency.evictions.inc();
    }

    /// Raised while a load after start-up runs.
    pub fn loads_running(&self) -> IntGauge {
        self.residency.loads_running.clone()
    }

    /// Raised while a version optimised by its load serves on its optimising session,
    /// before it settles onto its own (`engine::runner::Settle`).
    pub fn versions_settling(&self) -> IntGauge {
        self.residency.versions_settling.clone()
    }

    /// One more load a request started, `loaded` or `failed`.
    pub fn loaded_on_request(&self, ok: bool) {
        self.residency.loads.with_label_values(&[if ok { "loaded" } else { "failed" }]).inc();
    }

    /// A request's cold load refused at `--max-cold-loads-per-minute`.
    pub fn cold_load_paced(&self) {
        self.residency.loads.with_label_values(&["paced"]).inc();
    }

    /// A version loaded; `source` is where its optimised model came from.
    pub fn optimized_model(&self, source: &str) {
        self.residency.optimized_models.with_label_values(&[source]).inc();
    }

    /// How long a request waited for its scene to load.
    pub fn observe_cold_start(&self, waited: std::time::Duration) {
        self.residency.cold_start_seconds.observe(waited.as_secs_f64());
    }

    /// Whether `scene` has a warm version serving (a removed scene gets no series).
    pub fn set_scene_ready(&self, scene: &str, ready: bool) {
        self.if_live(scene, || self.scene_ready.with_label_values(&[scene]).set(i64::from(ready)));
    }

    /// One more reload of `scene`, and whether its newest file failed.
    pub fn reloaded(&self, scene: &str, ok: bool) {
        self.if_live(scene, || {
            self.reloads.with_label_values(&[scene, if ok { "success" } else { "failure" }]).inc();
            self.reload_failed.with_label_values(&[scene]).set(i64::from(!ok));
        });
    }

    /// Whether `scene`'s newest file failed to load (its previous version serves).
    pub fn set_reload_failed(&self, scene: &str, failed: bool) {
        self.if_live(scene, || self.reload_failed.with_label_values(&[scene]).set(i64::from(failed)));
    }

    /// One answer of `endpoint` over `protocol`, by status and scene; a relocalization that
    /// succeeded also its time from arrival to answer.
    pub fn observe_request(
        &self,
        protocol: Protocol,
        endpoint: &str,
        status: &str,
        scene: &str,
        elapsed: Option<Duration>,
    ) {
        // A scene removed while this request ran is counted without its scene.
        let live = self.live_scenes.read().unwrap_or_else(|p| p.into_inner());
        let scene = if live.contains(scene) { scene } else { NO_SCENE };
        self.requests.with_label_values(&[protocol.as_str(), endpoint, status, scene]).inc();
        if let Some(elapsed) = elapsed {
            self.request_seconds.with_label_values(&[protocol.as_str(), scene]).observe(elapsed.as_secs_f64());
        }
    }

    /// The gauge of `protocol`'s relocalizations in progress (raised by a `GaugeGuard`).
    pub fn in_flight(&self, protocol: Protocol) -> IntGauge {
        self.in_flight.with_label_values(&[protocol.as_str()])
    }

    /// One frame's decode and its resize, crop and normalisation.
    pub fn observe_preprocess(&self, scene: &str, decode: Duration, transform: Duration) {
        self.if_live(scene, || {
            self.decode_seconds.with_label_values(&[scene]).observe(decode.as_secs_f64());
            self.preprocess_seconds.with_label_values(&[scene]).observe(transform.as_secs_f64());
        });
    }

    /// One batch of `scene`: its size and its inference time.
    pub fn observe_batch(&self, scene: &str, size: usize, inference: Duration) {
        self.if_live(scene, || {
            self.batch_size.with_label_values(&[scene]).observe(size as f64);
            self.inference_seconds.with_label_values(&[scene]).observe(inference.as_secs_f64());
        });
    }

    /// How long one of `scene`'s jobs waited in the batcher's queue.
    pub fn observe_queue(&self, scene: &str, waited: Duration) {
        self.if_live(scene, || self.queue_seconds.with_label_values(&[scene]).observe(waited.as_secs_f64()));
    }

    /// One pose's confidence; `refused`: it was out of scene and not answered.
    pub fn observe_confidence(&self, scene: &str, score: f64, in_scene: bool, refused: bool) {
        self.if_live(scene, || {
            self.confidence_score.with_label_values(&[scene]).observe(score);
            if !in_scene {
                self.out_of_scene.with_label_values(&[scene, if refused { "refused" } else { "answered" }]).inc();
            }
        });
    }

    /// One refinement's outcome and duration.
    pub fn observe_refinement(&self, scene: &str, outcome: &str, took: std::time::Duration) {
        self.if_live(scene, || {
            self.refine_seconds.with_label_values(&[scene]).observe(took.as_secs_f64());
            self.refinements.with_label_values(&[scene, outcome]).inc();
        });
    }

    /// Jobs of `scene` in the batcher's queue now.
    pub fn set_queue_depth(&self, scene: &str, depth: usize) {
        self.if_live(scene, || self.queue_depth.with_label_values(&[scene]).set(depth as i64));
    }

    /// One more failed inference: an error of ONNX Runtime, or a panic caught.
    pub fn inference_failed(&self, panicked: bool) {
        self.inference_failures.with_label_values(&[if panicked { "panic" } else { "error" }]).inc();
    }

    /// The gauge a byte budget keeps up to date, its size set.
    pub fn inflight_bytes(&self, budget: usize) -> IntGauge {
        self.inflight_bytes_budget.set(budget as i64);
        self.inflight_bytes.clone()
    }

    /// The scene's admitted-requests gauge; a removed scene's is detached (its
    /// changes go nowhere).
    pub fn admitted(&self, scene: &str) -> IntGauge {
        let live = self.live_scenes.read().unwrap_or_else(|p| p.into_inner());
        match self.admitted.get_metric_with_label_values(&[scene]) {
            Ok(gauge) if live.contains(scene) => gauge,
            _ => IntGauge::new("effloc_admitted_requests_detached", "detached").expect("valid gauge"),
        }
    }

    /// One job dropped before inference, and why.
    pub fn dropped(&self, scene: &str, reason: DropReason) {
        let label = match reason {
            DropReason::Cancelled => "cancelled",
            DropReason::Expired => "expired",
        };
        self.if_live(scene, || self.dropped.with_label_values(&[scene, label]).inc());
    }

    /// The text exposition format.
    pub fn render(&self) -> String {
        let mut out = Vec::new();
        TextEncoder::new().encode(&self.registry.gather(), &mut out).expect("text encoding cannot fail");
        String::from_utf8(out).expect("prometheus text is UTF-8")
    }
}

/// Removes every series of `vec` whose `scene` label is `scene`.
fn remove_scene_series<T: MetricVecBuilder>(vec: &MetricVec<T>, scene: &str) {
    for family in vec.collect() {
        for metric in family.get_metric() {
            let labels: HashMap<&str, &str> =
                metric.get_label().iter().map(|pair| (pair.name(), pair.value())).collect();
            if labels.get("scene") == Some(&scene) {
                let _ = vec.remove(&labels);
            }
        }
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics::new()
    }
}

/// Which scenes are in memory, and what loading and evicting them costs
/// (`--max-resident-bytes`; not per scene, so a fleet's worth of scenes adds no series).
struct Residency {
    scenes: IntGauge,
    bytes: IntGauge,
    cap: IntGauge,
    loads: IntCounterVec,
    evictions: IntCounter,
    cold_start_seconds: prometheus::Histogram,
    optimized_models: IntCounterVec,
    loads_running: IntGauge,
    versions_settling: IntGauge,
}

impl Residency {
    fn new(register: &dyn Fn(Box<dyn prometheus::core::Collector>)) -> Residency {
        let gauge = |name: &str, help: &str| {
            let g = IntGauge::new(name, help).expect("valid gauge");
            register(Box::new(g.clone()));
            g
        };
        let loads = IntCounterVec::new(
            Opts::new(
                "effloc_scene_loads_total",
                "Scenes loaded on a request (cold), by outcome (paced: refused at --max-cold-loads-per-minute)",
            ),
            &["outcome"],
        )
        .expect("valid counter");
        register(Box::new(loads.clone()));
        for outcome in ["loaded", "failed", "paced"] {
            loads.with_label_values(&[outcome]);
        }
        let evictions =
            IntCounter::new("effloc_scene_evictions_total", "Resident scenes evicted to make room under the cap")
                .expect("valid counter");
        register(Box::new(evictions.clone()));
        let cold_start_seconds = prometheus::Histogram::with_opts(
            HistogramOpts::new(
                "effloc_cold_start_duration_seconds",
                "How long a request for a scene not resident waited for its load",
            )
            .buckets(vec![0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0]),
        )
        .expect("valid histogram");
        register(Box::new(cold_start_seconds.clone()));
        let optimized_models = IntCounterVec::new(
            Opts::new(
                "effloc_optimized_models_total",
                "Versions loaded, by where their optimised model came from (cached: the on-disk cache; optimized: now)",
            ),
            &["source"],
        )
        .expect("valid counter");
        register(Box::new(optimized_models.clone()));
        for source in ["cached", "optimized"] {
            optimized_models.with_label_values(&[source]);
        }
        Residency {
            scenes: gauge("effloc_resident_scenes", "Scenes whose model is in memory"),
            bytes: gauge("effloc_resident_bytes", "What the resident scenes count against --max-resident-bytes"),
            cap: gauge("effloc_resident_bytes_cap", "--max-resident-bytes"),
            loads,
            evictions,
            cold_start_seconds,
            optimized_models,
            loads_running: gauge(
                "effloc_scene_loads_running",
                "Loads running after start-up (on request, reloads); at most --max-concurrent-loads",
            ),
            versions_settling: gauge(
                "effloc_scene_versions_settling",
                "Versions optimised by their load that serve on the optimising session while their own sessions are built",
            ),
        }
    }
}

/// A gauge raised for as long as the guard lives.
pub struct GaugeGuard(IntGauge);

impl GaugeGuard {
    /// Raises `gauge` until the guard is dropped.
    pub fn new(gauge: IntGauge) -> GaugeGuard {
        gauge.inc();
        GaugeGuard(gauge)
    }
}

impl Drop for GaugeGuard {
    fn drop(&mut self) {
        self.0.dec();
    }
}
