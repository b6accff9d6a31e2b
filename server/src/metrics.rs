//! Request counters and latency histograms, rendered in Prometheus text format.
//! Hand-rolled: a mutex-guarded map is plenty at the request rates of a map server.

use crate::sync::Locked;
use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;
use std::time::Duration;

/// Upper bounds (seconds) of the latency histogram buckets.
const BUCKETS: [f64; 14] = [0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0];

#[derive(Default)]
struct Series {
    /// Count per status code.
    codes: BTreeMap<String, u64>,
    buckets: [u64; BUCKETS.len()],
    count: u64,
    sum_s: f64,
}

#[derive(Default)]
pub struct Metrics {
    /// Keyed by (surface, method): surface is "grpc" or "http", method the RPC or route.
    series: Mutex<BTreeMap<(&'static str, String), Series>>,
}

impl Metrics {
    pub fn observe(&self, surface: &'static str, method: &str, code: &str, elapsed: Duration) {
        let mut all = self.series.locked();
        let s = all.entry((surface, method.to_string())).or_default();
        *s.codes.entry(code.to_string()).or_default() += 1;
        let secs = elapsed.as_secs_f64();
        for (i, le) in BUCKETS.iter().enumerate() {
            if secs <= *le {
                s.buckets[i] += 1;
            }
        }
        s.count += 1;
        s.sum_s += secs;
    }

    /// The Prometheus exposition text; `gauges` are extra (name, help, value) lines.
    pub fn render(&self, gauges: &[(&str, &str, f64)]) -> String {
        let all = self.series.locked();
        let mut out = String::new();
        out.push_str("# HELP placedb_requests_total Requests handled, by surface, method and status code.\n");
        out.push_str("# TYPE placedb_requests_total counter\n");
        for ((surface, method), s) in all.iter() {
            for (code, n) in &s.codes {
                let _ = writeln!(
                    out,
                    "placedb_requests_total{{surface=\"{surface}\",method=\"{method}\",code=\"{code}\"}} {n}"
                );
            }
        }
        out.push_str("# HELP placedb_request_duration_seconds Request latency, by surface and method.\n");
        out.push_str("# TYPE placedb_request_duration_seconds histogram\n");
        for ((surface, method), s) in all.iter() {
            let labels = format!("surface=\"{surface}\",method=\"{method}\"");
            for (le, n) in BUCKETS.iter().zip(s.buckets.iter()) {
                let _ = writeln!(out, "placedb_request_duration_seconds_bucket{{{labels},le=\"{le}\"}} {n}");
            }
            let _ = writeln!(out, "placedb_request_duration_seconds_bucket{{{labels},le=\"+Inf\"}} {}", s.count);
            let _ = writeln!(out, "placedb_request_duration_seconds_sum{{{labels}}} {}", s.sum_s);
            let _ = writeln!(out, "placedb_request_duration_seconds_count{{{labels}}} {}", s.count);
        }
        for (name, help, value) in gauges {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {value}");
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_and_buckets_are_cumulative() {
        let m = Metrics::default();
        m.observe("grpc", "Query", "OK", Duration::from_millis(3));
        m.observe("grpc", "Query", "InvalidArgument", Duration::from_millis(30));
        let text = m.render(&[("placedb_places", "Places held.", 7.0)]);
        assert!(text.contains("placedb_requests_total{surface=\"grpc\",method=\"Query\",code=\"OK\"} 1"));
        assert!(text.contains("le=\"0.005\"} 1"));
        assert!(text.contains("le=\"0.05\"} 2"));
        assert!(text.contains("placedb_request_duration_seconds_count{surface=\"grpc\",method=\"Query\"} 2"));
        assert!(text.contains("placedb_places 7"));
    }
}
