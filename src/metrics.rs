//! The Prometheus registry: base units (seconds), `_total` counters, and only
//! bounded labels (protocol, endpoint, status code, drop reason).

use std::time::Duration;

use prometheus::{
    Encoder, GaugeVec, Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, IntGaugeVec, Opts,
    Registry, TextEncoder,
};

use crate::model::ModelSpec;

/// Which front end a request came through: the only values of the `protocol` label.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Protocol {
    Http,
    Grpc,
}

impl Protocol {
    pub fn as_str(self) -> &'static str {
        match self {
            Protocol::Http => "http",
            Protocol::Grpc => "grpc",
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

pub struct Metrics {
    registry: Registry,
    requests: IntCounterVec,
    request_seconds: HistogramVec,
    decode_seconds: Histogram,
    preprocess_seconds: Histogram,
    queue_seconds: Histogram,
    inference_seconds: Histogram,
    batch_size: Histogram,
    queue_depth: IntGauge,
    in_flight: IntGaugeVec,
    dropped: IntCounterVec,
    inference_failures: IntCounterVec,
    admitted: IntGauge,
    admission_capacity: IntGauge,
    lone_batches: IntCounter,
    ready: IntGauge,
    model_info: GaugeVec,
}

/// Latency buckets from 1 ms to 10 s: a batch-1 inference is ~20 ms here.
fn latency_buckets() -> Vec<f64> {
    vec![0.001, 0.0025, 0.005, 0.01, 0.015, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0]
}

impl Metrics {
    pub fn new() -> Metrics {
        let registry = Registry::new();
        let histogram = |name: &str, help: &str| {
            let h = Histogram::with_opts(HistogramOpts::new(name, help).buckets(latency_buckets()))
                .expect("valid histogram");
            registry.register(Box::new(h.clone())).expect("unique metric");
            h
        };
        let requests = IntCounterVec::new(
            Opts::new("effloc_requests_total", "Requests answered, by protocol, endpoint and status code"),
            &["protocol", "endpoint", "status"],
        )
        .expect("valid counter");
        let request_seconds = HistogramVec::new(
            HistogramOpts::new("effloc_request_duration_seconds", "Relocalization time from arrival to answer")
                .buckets(latency_buckets()),
            &["protocol"],
        )
        .expect("valid histogram");
        let in_flight = IntGaugeVec::new(
            Opts::new("effloc_requests_in_flight", "Relocalization requests being served now"),
            &["protocol"],
        )
        .expect("valid gauge");
        let dropped = IntCounterVec::new(
            Opts::new("effloc_dropped_requests_total", "Accepted requests dropped before inference, by reason"),
            &["reason"],
        )
        .expect("valid counter");
        let inference_failures = IntCounterVec::new(
            Opts::new("effloc_inference_failures_total", "Inference batches that failed, by kind (error, panic)"),
            &["kind"],
        )
        .expect("valid counter");
        let admitted = IntGauge::new(
            "effloc_admitted_requests",
            "Relocalization requests admitted and not yet answered (at effloc_admission_capacity, 503)",
        )
        .expect("valid gauge");
        let admission_capacity =
            IntGauge::new("effloc_admission_capacity", "Requests admitted at once (--queue-capacity)")
                .expect("valid gauge");
        let lone_batches = IntCounter::new(
            "effloc_lone_request_batches_total",
            "Batches of one run on the lone-request session (more threads: nothing else was running)",
        )
        .expect("valid counter");
        let model_info = GaugeVec::new(
            Opts::new("effloc_model_info", "The loaded model (value 1)"),
            &["name", "variant", "scene", "trained", "precision"],
        )
        .expect("valid gauge");
        let queue_depth =
            IntGauge::new("effloc_queue_depth", "Accepted requests not yet in a running batch").expect("valid gauge");
        let ready = IntGauge::new("effloc_ready", "1 once the model is loaded and warmed up, 0 otherwise")
            .expect("valid gauge");
        let batch_size = Histogram::with_opts(
            HistogramOpts::new("effloc_batch_size", "Images per inference batch")
                .buckets(vec![1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0]),
        )
        .expect("valid histogram");
        for collector in [
            Box::new(requests.clone()) as Box<dyn prometheus::core::Collector>,
            Box::new(request_seconds.clone()),
            Box::new(in_flight.clone()),
            Box::new(dropped.clone()),
            Box::new(inference_failures.clone()),
            Box::new(admitted.clone()),
            Box::new(admission_capacity.clone()),
            Box::new(lone_batches.clone()),
            Box::new(model_info.clone()),
            Box::new(queue_depth.clone()),
            Box::new(ready.clone()),
            Box::new(batch_size.clone()),
        ] {
            registry.register(collector).expect("unique metric");
        }
        // Every label value a counter can take exists from the start at 0, so that
        // `increase()` sees its first event and dashboards show a flat line, not nothing.
        for reason in ["cancelled", "expired"] {
            dropped.with_label_values(&[reason]);
        }
        for kind in ["error", "panic"] {
            inference_failures.with_label_values(&[kind]);
        }
        for protocol in [Protocol::Http, Protocol::Grpc] {
            request_seconds.with_label_values(&[protocol.as_str()]);
            in_flight.with_label_values(&[protocol.as_str()]);
        }
        Metrics {
            decode_seconds: histogram("effloc_decode_duration_seconds", "Image decoding time"),
            preprocess_seconds: histogram("effloc_preprocess_duration_seconds", "Resize, crop and normalisation time"),
            queue_seconds: histogram("effloc_queue_duration_seconds", "Time from enqueue to the start of its batch"),
            inference_seconds: histogram("effloc_inference_duration_seconds", "ONNX Runtime time per batch"),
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
            lone_batches,
            ready,
            model_info,
        }
    }

    pub fn set_model(&self, spec: &ModelSpec) {
        let trained = if spec.trained { "true" } else { "false" };
        self.model_info
            .with_label_values(&[
                spec.name.as_str(),
                spec.variant.as_str(),
                spec.scene.as_str(),
                trained,
                spec.precision.as_str(),
            ])
            .set(1.0);
    }

    pub fn set_ready(&self, ready: bool) {
        self.ready.set(i64::from(ready));
    }

    pub fn observe_request(&self, protocol: Protocol, endpoint: &str, status: &str, elapsed: Option<Duration>) {
        self.requests.with_label_values(&[protocol.as_str(), endpoint, status]).inc();
        if let Some(elapsed) = elapsed {
            self.request_seconds.with_label_values(&[protocol.as_str()]).observe(elapsed.as_secs_f64());
        }
    }

    pub fn in_flight(&self, protocol: Protocol) -> IntGauge {
        self.in_flight.with_label_values(&[protocol.as_str()])
    }

    pub fn observe_preprocess(&self, decode: Duration, transform: Duration) {
        self.decode_seconds.observe(decode.as_secs_f64());
        self.preprocess_seconds.observe(transform.as_secs_f64());
    }

    pub fn observe_batch(&self, size: usize, inference: Duration) {
        self.batch_size.observe(size as f64);
        self.inference_seconds.observe(inference.as_secs_f64());
    }

    pub fn observe_queue(&self, waited: Duration) {
        self.queue_seconds.observe(waited.as_secs_f64());
    }

    pub fn queue_depth(&self) -> &IntGauge {
        &self.queue_depth
    }

    pub fn inference_failed(&self, panicked: bool) {
        self.inference_failures.with_label_values(&[if panicked { "panic" } else { "error" }]).inc();
    }

    pub fn lone_batch(&self) {
        self.lone_batches.inc();
    }

    pub fn admitted(&self) -> &IntGauge {
        &self.admitted
    }

    pub fn set_admission_capacity(&self, capacity: usize) {
        self.admission_capacity.set(capacity as i64);
    }

    pub fn dropped(&self, reason: DropReason) {
        let label = match reason {
            DropReason::Cancelled => "cancelled",
            DropReason::Expired => "expired",
        };
        self.dropped.with_label_values(&[label]).inc();
    }

    /// The text exposition format.
    pub fn render(&self) -> String {
        let mut out = Vec::new();
        TextEncoder::new().encode(&self.registry.gather(), &mut out).expect("text encoding cannot fail");
        String::from_utf8(out).expect("prometheus text is UTF-8")
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics::new()
    }
}

/// A gauge raised for as long as the guard lives.
pub struct GaugeGuard(IntGauge);

impl GaugeGuard {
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
