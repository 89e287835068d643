//! What `GET /metrics` reports, in the Prometheus (OpenMetrics) text format.

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RouteStatus {
    pub route: String,
    pub status: u16,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct Route {
    pub route: String,
}

/// The server's counters and histograms; clones share them.
#[derive(Clone)]
pub struct Metrics {
    pub requests: Family<RouteStatus, Counter>,
    pub request_seconds: Family<Route, Histogram>,
    pub queue_wait: Histogram,
    pub inference: Histogram,
    pub batch_size: Histogram,
    pub queue_depth: Gauge,
    pub pairs: Counter,
}

/// Latency buckets from 1 ms to about 33 s.
fn seconds() -> Histogram {
    Histogram::new(exponential_buckets(0.001, 2.0, 16))
}

impl Default for Metrics {
    fn default() -> Self {
        Self {
            requests: Family::default(),
            request_seconds: Family::new_with_constructor(seconds),
            queue_wait: seconds(),
            inference: seconds(),
            batch_size: Histogram::new(exponential_buckets(1.0, 2.0, 10)),
            queue_depth: Gauge::default(),
            pairs: Counter::default(),
        }
    }
}

impl Metrics {
    /// The text a Prometheus scrape reads.
    pub fn encode(&self) -> String {
        let mut registry = Registry::with_prefix("rcfusion");
        registry.register(
            "requests",
            "HTTP requests by route and status",
            self.requests.clone(),
        );
        registry.register(
            "request_duration_seconds",
            "Time from a request's arrival to its answer, by route",
            self.request_seconds.clone(),
        );
        registry.register(
            "queue_wait_seconds",
            "Time a job waited in the queue before its batch started",
            self.queue_wait.clone(),
        );
        registry.register(
            "inference_seconds",
            "Time of one forward pass",
            self.inference.clone(),
        );
        registry.register(
            "batch_size",
            "Pairs in one forward pass",
            self.batch_size.clone(),
        );
        registry.register(
            "queue_depth",
            "Pairs accepted and waiting for a forward pass",
            self.queue_depth.clone(),
        );
        registry.register("pairs", "Pairs classified", self.pairs.clone());
        let mut text = String::new();
        prometheus_client::encoding::text::encode(&mut text, &registry)
            .expect("writing to a String cannot fail");
        text
    }
}
