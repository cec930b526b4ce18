//! Prometheus metrics for one server, through `metrics` and `metrics-exporter-prometheus` without
//! its HTTP listener: `/metrics` renders them.
//!
//! Each server owns its recorder (so several servers in one process, as in tests, do not mix).
//! Inference workers run the generator under [`crate::core::observe`] with this server's
//! [`Metrics`] as the observer, so the core's decode-batch reports land in this server's exporter.

use metrics::{Gauge, Recorder};
use metrics_exporter_prometheus::{
    Matcher, PrometheusBuilder, PrometheusHandle, PrometheusRecorder,
};
use std::sync::Arc;
use std::time::Duration;

pub const HTTP_REQUESTS: &str = "fc4dfs_http_requests_total";
pub const HTTP_DURATION: &str = "fc4dfs_http_request_duration_seconds";
pub const TIME_TO_FIRST_FRAME: &str = "fc4dfs_time_to_first_frame_seconds";
pub const FRAMES_GENERATED: &str = "fc4dfs_frames_generated_total";
pub const QUEUE_DEPTH: &str = "fc4dfs_queue_depth";
pub const IN_FLIGHT: &str = "fc4dfs_in_flight_requests";
pub const WORKERS_BUSY: &str = "fc4dfs_workers_busy";
pub const REJECTED: &str = "fc4dfs_rejected_total";
/// Jobs a worker gave up on because their client had not taken the output by the deadline.
pub const ABANDONED: &str = "fc4dfs_jobs_abandoned_total";
/// Bytes of finished JSON/GLB documents held for their clients (the response budget in use).
pub const RESPONSE_BYTES: &str = "fc4dfs_response_bytes_held";
/// Frames per decode call, as the generation core reports them ([`crate::core::GenerationObserver`]).
pub const DECODE_BATCH_SIZE: &str = "fc4dfs_decode_batch_size";

const SECONDS_BUCKETS: &[f64] = &[
    0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0,
];
const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0];

/// The metrics of one server.
pub struct Metrics {
    recorder: Arc<PrometheusRecorder>,
    handle: PrometheusHandle,
    queue_depth: Gauge,
    in_flight: Gauge,
    workers_busy: Gauge,
    response_bytes: Gauge,
}

impl Metrics {
    pub fn new() -> Self {
        let recorder = PrometheusBuilder::new()
            .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), SECONDS_BUCKETS)
            .and_then(|b| {
                b.set_buckets_for_metric(Matcher::Full(DECODE_BATCH_SIZE.into()), BATCH_BUCKETS)
            })
            .map(PrometheusBuilder::build_recorder)
            // Bucket lists are non-empty constants, so the builder cannot refuse them; keep going
            // with summaries rather than failing if it ever does.
            .unwrap_or_else(|_| PrometheusBuilder::new().build_recorder());
        let handle = recorder.handle();
        let recorder = Arc::new(recorder);
        describe(&*recorder);
        let (queue_depth, in_flight, workers_busy, response_bytes) =
            metrics::with_local_recorder(&*recorder, || {
                (
                    metrics::gauge!(QUEUE_DEPTH),
                    metrics::gauge!(IN_FLIGHT),
                    metrics::gauge!(WORKERS_BUSY),
                    metrics::gauge!(RESPONSE_BYTES),
                )
            });
        for gauge in [&queue_depth, &in_flight, &workers_busy, &response_bytes] {
            gauge.set(0.0);
        }
        Self {
            recorder,
            handle,
            queue_depth,
            in_flight,
            workers_busy,
            response_bytes,
        }
    }

    /// Run `f` with this server's recorder as the thread's recorder (for `metrics::*!` macros).
    pub fn scoped<T>(&self, f: impl FnOnce() -> T) -> T {
        metrics::with_local_recorder(&*self.recorder, f)
    }

    /// Also make this recorder the process-wide one (for the binary; a no-op if one is set).
    pub fn install_global(&self) {
        if metrics::set_global_recorder(SharedRecorder(self.recorder.clone())).is_err() {
            tracing::debug!("a global metrics recorder was already installed");
        }
    }

    /// Prometheus text exposition of every metric.
    pub fn render(&self) -> String {
        self.handle.render()
    }

    /// Drain histogram buffers (call now and then).
    pub fn upkeep(&self) {
        self.handle.run_upkeep();
    }

    pub fn record_request(&self, route: &str, method: &str, status: u16, elapsed: Duration) {
        let (route, method, status) = (route.to_string(), method.to_string(), status.to_string());
        self.scoped(|| {
            metrics::counter!(HTTP_REQUESTS, "route" => route.clone(), "method" => method, "status" => status)
                .increment(1);
            metrics::histogram!(HTTP_DURATION, "route" => route).record(elapsed.as_secs_f64());
        });
    }

    pub fn record_rejection(&self, reason: &'static str) {
        self.scoped(|| metrics::counter!(REJECTED, "reason" => reason).increment(1));
    }

    pub fn record_first_frame(&self, elapsed: Duration) {
        self.scoped(|| metrics::histogram!(TIME_TO_FIRST_FRAME).record(elapsed.as_secs_f64()));
    }

    pub fn record_frames(&self, frames: u64) {
        self.scoped(|| metrics::counter!(FRAMES_GENERATED).increment(frames));
    }

    pub fn queue_depth(&self) -> &Gauge {
        &self.queue_depth
    }

    pub fn in_flight(&self) -> &Gauge {
        &self.in_flight
    }

    pub fn workers_busy(&self) -> &Gauge {
        &self.workers_busy
    }

    pub fn response_bytes(&self) -> &Gauge {
        &self.response_bytes
    }

    pub fn record_abandoned(&self) {
        self.scoped(|| metrics::counter!(ABANDONED).increment(1));
    }
}

impl crate::core::GenerationObserver for Metrics {
    fn decode_batch(&self, frames: usize) {
        self.scoped(|| metrics::histogram!(DECODE_BATCH_SIZE).record(frames as f64));
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

fn describe(recorder: &dyn Recorder) {
    use metrics::Unit;
    let items: [(&'static str, Unit, &'static str, u8); 11] = [
        (
            ABANDONED,
            Unit::Count,
            "generation jobs abandoned at the deadline (client not reading)",
            0,
        ),
        (
            RESPONSE_BYTES,
            Unit::Bytes,
            "bytes of finished documents held until their clients read them",
            1,
        ),
        (
            HTTP_REQUESTS,
            Unit::Count,
            "HTTP requests by route, method and status",
            0,
        ),
        (
            HTTP_DURATION,
            Unit::Seconds,
            "time to the response head, by route",
            2,
        ),
        (
            TIME_TO_FIRST_FRAME,
            Unit::Seconds,
            "from admission to the first generated frame",
            2,
        ),
        (FRAMES_GENERATED, Unit::Count, "frames generated", 0),
        (
            QUEUE_DEPTH,
            Unit::Count,
            "generation jobs waiting for an inference worker",
            1,
        ),
        (
            IN_FLIGHT,
            Unit::Count,
            "generation requests admitted and not finished",
            1,
        ),
        (
            WORKERS_BUSY,
            Unit::Count,
            "inference workers running a job",
            1,
        ),
        (
            REJECTED,
            Unit::Count,
            "requests refused for load (429) by reason",
            0,
        ),
        (
            DECODE_BATCH_SIZE,
            Unit::Count,
            "frames per mesh-decoder call",
            2,
        ),
    ];
    for (name, unit, help, kind) in items {
        match kind {
            0 => recorder.describe_counter(name.into(), Some(unit), help.into()),
            1 => recorder.describe_gauge(name.into(), Some(unit), help.into()),
            _ => recorder.describe_histogram(name.into(), Some(unit), help.into()),
        }
    }
}

/// Lets the `Arc`'d server recorder also serve as the global one.
struct SharedRecorder(Arc<PrometheusRecorder>);

impl Recorder for SharedRecorder {
    fn describe_counter(
        &self,
        key: metrics::KeyName,
        unit: Option<metrics::Unit>,
        description: metrics::SharedString,
    ) {
        self.0.describe_counter(key, unit, description)
    }
    fn describe_gauge(
        &self,
        key: metrics::KeyName,
        unit: Option<metrics::Unit>,
        description: metrics::SharedString,
    ) {
        self.0.describe_gauge(key, unit, description)
    }
    fn describe_histogram(
        &self,
        key: metrics::KeyName,
        unit: Option<metrics::Unit>,
        description: metrics::SharedString,
    ) {
        self.0.describe_histogram(key, unit, description)
    }
    fn register_counter(
        &self,
        key: &metrics::Key,
        metadata: &metrics::Metadata<'_>,
    ) -> metrics::Counter {
        self.0.register_counter(key, metadata)
    }
    fn register_gauge(
        &self,
        key: &metrics::Key,
        metadata: &metrics::Metadata<'_>,
    ) -> metrics::Gauge {
        self.0.register_gauge(key, metadata)
    }
    fn register_histogram(
        &self,
        key: &metrics::Key,
        metadata: &metrics::Metadata<'_>,
    ) -> metrics::Histogram {
        self.0.register_histogram(key, metadata)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_gauges_counters_and_scoped_pipeline_metrics() {
        let metrics = Metrics::new();
        metrics.in_flight().increment(2.0);
        metrics.record_request("/health", "GET", 200, Duration::from_millis(3));
        metrics.scoped(|| metrics::histogram!(DECODE_BATCH_SIZE).record(8.0));
        let text = metrics.render();
        assert!(text.contains("fc4dfs_in_flight_requests 2"), "{text}");
        assert!(
            text.contains(
                r#"fc4dfs_http_requests_total{route="/health",method="GET",status="200"} 1"#
            ),
            "{text}"
        );
        assert!(
            text.contains("fc4dfs_decode_batch_size_bucket{le=\"8\"} 1"),
            "{text}"
        );
        let other = Metrics::new();
        assert!(!other.render().contains("fc4dfs_http_requests_total{"));
    }
}
