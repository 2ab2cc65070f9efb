//! Prometheus text metrics: request latency histograms by route and status, plus gauges the
//! handler fills in when scraped (queue depth, gallery size, indexing backlog).
//!
//! Recording takes a read lock and bumps atomics; the write lock is taken only the first time a
//! (route, status) pair is seen, so requests do not serialise on metrics.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::RwLock;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// Upper bounds of the latency buckets, seconds.
const BUCKETS: [f64; 12] = [0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0];

#[derive(Default)]
struct Histogram {
    counts: [AtomicU64; BUCKETS.len()],
    count: AtomicU64,
    sum_micros: AtomicU64,
}

impl Histogram {
    fn observe(&self, seconds: f64) {
        for (bound, count) in BUCKETS.iter().zip(&self.counts) {
            if seconds <= *bound {
                count.fetch_add(1, Ordering::Relaxed);
            }
        }
        self.count.fetch_add(1, Ordering::Relaxed);
        self.sum_micros.fetch_add((seconds * 1e6) as u64, Ordering::Relaxed);
    }
}

#[derive(Default)]
pub struct Metrics {
    requests: RwLock<BTreeMap<(String, u16), Histogram>>,
}

/// Point-in-time values reported with the histograms.
pub struct Gauges {
    pub queue_depth: usize,
    pub queue_capacity: usize,
    /// Seconds: the EWMA of photos' service time, and the wait budget (0 until measured).
    pub service_s: f64,
    pub wait_budget_s: f64,
    pub panoramas: usize,
    pub windows: usize,
    pub segments: usize,
    pub indexing_backlog: i64,
    pub ready: bool,
}

impl Metrics {
    pub fn observe(&self, route: &str, status: u16, elapsed: Duration) {
        let key = (route.to_string(), status);
        if let Some(h) = self.requests.read().expect("metrics lock").get(&key) {
            h.observe(elapsed.as_secs_f64());
            return;
        }
        self.requests.write().expect("metrics lock").entry(key).or_default().observe(elapsed.as_secs_f64());
    }

    pub fn render(&self, gauges: &Gauges) -> String {
        let mut out = String::new();
        out.push_str("# HELP panoloc_http_request_duration_seconds HTTP request latency by route and status.\n");
        out.push_str("# TYPE panoloc_http_request_duration_seconds histogram\n");
        for ((route, status), h) in self.requests.read().expect("metrics lock").iter() {
            let labels = format!("route=\"{}\",status=\"{status}\"", escape(route));
            for (bound, count) in BUCKETS.iter().zip(&h.counts) {
                let _ = writeln!(
                    out,
                    "panoloc_http_request_duration_seconds_bucket{{{labels},le=\"{bound}\"}} {}",
                    count.load(Ordering::Relaxed)
                );
            }
            let count = h.count.load(Ordering::Relaxed);
            let _ = writeln!(out, "panoloc_http_request_duration_seconds_bucket{{{labels},le=\"+Inf\"}} {count}");
            let sum = h.sum_micros.load(Ordering::Relaxed) as f64 / 1e6;
            let _ = writeln!(out, "panoloc_http_request_duration_seconds_sum{{{labels}}} {sum}");
            let _ = writeln!(out, "panoloc_http_request_duration_seconds_count{{{labels}}} {count}");
        }
        let gauge = |out: &mut String, name: &str, help: &str, value: f64| {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {value}");
        };
        gauge(
            &mut out,
            "panoloc_encode_queue_depth",
            "Decode/encode jobs queued or running.",
            gauges.queue_depth as f64,
        );
        gauge(
            &mut out,
            "panoloc_encode_queue_capacity",
            "Jobs the encode pool holds before answering 503.",
            gauges.queue_capacity as f64,
        );
        gauge(
            &mut out,
            "panoloc_encode_service_seconds",
            "Recent photos' decode, encode and search time (EWMA).",
            gauges.service_s,
        );
        gauge(
            &mut out,
            "panoloc_encode_wait_budget_seconds",
            "A photo is admitted while its expected wait fits this.",
            gauges.wait_budget_s,
        );
        gauge(&mut out, "panoloc_gallery_panoramas", "Searchable panoramas.", gauges.panoramas as f64);
        gauge(&mut out, "panoloc_gallery_windows", "Searchable window descriptors.", gauges.windows as f64);
        gauge(&mut out, "panoloc_gallery_segments", "Sealed segments.", gauges.segments as f64);
        gauge(
            &mut out,
            "panoloc_indexing_backlog",
            "Acknowledged uploads not yet indexed.",
            gauges.indexing_backlog as f64,
        );
        gauge(
            &mut out,
            "panoloc_ready",
            "1 once the gallery and encoder are loaded.",
            if gauges.ready { 1.0 } else { 0.0 },
        );
        out
    }
}

fn escape(label: &str) -> String {
    label.replace('\\', "\\\\").replace('"', "\\\"").replace('\n', "\\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_are_cumulative() {
        let m = Metrics::default();
        m.observe("/v1/localize", 200, Duration::from_millis(7));
        m.observe("/v1/localize", 200, Duration::from_millis(70));
        m.observe("/v1/localize", 503, Duration::from_millis(1));
        let text = m.render(&Gauges {
            queue_depth: 1,
            queue_capacity: 9,
            service_s: 0.25,
            wait_budget_s: 0.75,
            panoramas: 3,
            windows: 48,
            segments: 1,
            indexing_backlog: 2,
            ready: true,
        });
        assert!(text.contains(r#"bucket{route="/v1/localize",status="200",le="0.005"} 0"#), "{text}");
        assert!(text.contains(r#"bucket{route="/v1/localize",status="200",le="0.01"} 1"#), "{text}");
        assert!(text.contains(r#"bucket{route="/v1/localize",status="200",le="0.1"} 2"#), "{text}");
        assert!(text.contains(r#"count{route="/v1/localize",status="200"} 2"#), "{text}");
        assert!(text.contains(r#"count{route="/v1/localize",status="503"} 1"#), "{text}");
        assert!(text.contains("panoloc_indexing_backlog 2"), "{text}");
        assert!(text.contains("panoloc_encode_wait_budget_seconds 0.75"), "{text}");
    }
}
