//! Service-wide counters, rendered in the Prometheus text format at `GET /metrics`.

use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};

use zmpc_proto::ErrorCode;

/// How a step reached the service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    /// The `step` queryable.
    Query,
    /// The `measurement` subscriber.
    Stream,
    /// `POST /api/v1/sessions/{id}/step`.
    Http,
}

impl Transport {
    const ALL: [Transport; 3] = [Transport::Query, Transport::Stream, Transport::Http];

    fn label(self) -> &'static str {
        match self {
            Transport::Query => "query",
            Transport::Stream => "stream",
            Transport::Http => "http",
        }
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// Upper bounds of the time histograms' buckets, in nanoseconds.
const BUCKETS_NS: [u64; 13] = [
    500,
    1_000,
    2_000,
    5_000,
    10_000,
    20_000,
    50_000,
    100_000,
    200_000,
    500_000,
    1_000_000,
    10_000_000,
    100_000_000,
];

/// A cumulative histogram of durations, lock-free.
#[derive(Debug, Default)]
struct Histogram {
    /// Count of samples at or below each bound of `BUCKETS_NS`.
    buckets: [AtomicU64; BUCKETS_NS.len()],
    /// Sum of the samples, in ns.
    sum_ns: AtomicU64,
    /// Number of samples.
    count: AtomicU64,
}

impl Histogram {
    fn record(&self, ns: u64) {
        self.sum_ns.fetch_add(ns, Ordering::Relaxed);
        self.count.fetch_add(1, Ordering::Relaxed);
        for (bucket, bound) in self.buckets.iter().zip(BUCKETS_NS) {
            if ns <= bound {
                bucket.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Appends the histogram `name` (in seconds) in the Prometheus text format.
    fn render(&self, out: &mut String, name: &str, help: &str) {
        let load = |counter: &AtomicU64| counter.load(Ordering::Relaxed);
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} histogram");
        for (bound, bucket) in BUCKETS_NS.iter().zip(&self.buckets) {
            let _ = writeln!(out, "{name}_bucket{{le=\"{}\"}} {}", *bound as f64 / 1e9, load(bucket));
        }
        let count = load(&self.count);
        let _ = writeln!(out, "{name}_bucket{{le=\"+Inf\"}} {count}");
        let _ = writeln!(out, "{name}_sum {}", load(&self.sum_ns) as f64 / 1e9);
        let _ = writeln!(out, "{name}_count {count}");
    }
}

/// Lock-free counters shared by every task.
#[derive(Debug, Default)]
pub struct Metrics {
    /// Steps answered, by transport.
    steps: [AtomicU64; 3],
    /// Errors replied, by code (in `ErrorCode::ALL` order).
    errors: [AtomicU64; ErrorCode::ALL.len()],
    /// Controller step times.
    solve: Histogram,
    /// Zenoh step handling times: from the message's arrival in the server's callback
    /// to its reply handed to zenoh (decode, step, encode, send).
    handling: Histogram,
    /// Sessions currently configured.
    sessions: AtomicU64,
}

impl Metrics {
    /// Counts one answered step and its solve time.
    pub fn record_step(&self, transport: Transport, solve_ns: u64) {
        self.steps[transport.index()].fetch_add(1, Ordering::Relaxed);
        self.solve.record(solve_ns);
    }

    /// Records how long the server held one zenoh step, arrival to reply sent.
    pub fn record_handling(&self, handling: std::time::Duration) {
        self.handling
            .record(u64::try_from(handling.as_nanos()).unwrap_or(u64::MAX));
    }

    /// Counts one error reply.
    pub fn record_error(&self, code: ErrorCode) {
        if let Some(index) = ErrorCode::ALL.iter().position(|candidate| *candidate == code) {
            self.errors[index].fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Sets the number of configured sessions.
    pub fn set_sessions(&self, count: usize) {
        self.sessions.store(count as u64, Ordering::Relaxed);
    }

    /// The Prometheus text exposition of every metric.
    pub fn render(&self) -> String {
        let mut out = String::with_capacity(2048);
        let load = |counter: &AtomicU64| counter.load(Ordering::Relaxed);
        let _ = writeln!(
            out,
            "# HELP zmpc_steps_total Steps answered, by transport.\n# TYPE zmpc_steps_total counter"
        );
        for transport in Transport::ALL {
            let _ = writeln!(
                out,
                "zmpc_steps_total{{transport=\"{}\"}} {}",
                transport.label(),
                load(&self.steps[transport.index()])
            );
        }
        let _ = writeln!(
            out,
            "# HELP zmpc_errors_total Error replies, by code.\n# TYPE zmpc_errors_total counter"
        );
        for (code, counter) in ErrorCode::ALL.iter().zip(&self.errors) {
            let _ = writeln!(out, "zmpc_errors_total{{code=\"{code}\"}} {}", load(counter));
        }
        self.solve
            .render(&mut out, "zmpc_solve_seconds", "Time of one controller step.");
        self.handling.render(
            &mut out,
            "zmpc_step_handling_seconds",
            "Time the server holds one zenoh step, from its arrival in the callback to its reply handed to zenoh.",
        );
        let _ = writeln!(
            out,
            "# HELP zmpc_sessions Sessions configured.\n# TYPE zmpc_sessions gauge"
        );
        let _ = writeln!(out, "zmpc_sessions {}", load(&self.sessions));
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_counts_and_a_cumulative_histogram() {
        let metrics = Metrics::default();
        metrics.record_step(Transport::Query, 800);
        metrics.record_step(Transport::Stream, 30_000);
        metrics.record_error(ErrorCode::StaleMeasurement);
        metrics.set_sessions(2);
        let text = metrics.render();
        assert!(text.contains("zmpc_steps_total{transport=\"query\"} 1\n"));
        assert!(text.contains("zmpc_errors_total{code=\"stale_measurement\"} 1\n"));
        assert!(
            text.contains("zmpc_solve_seconds_bucket{le=\"0.000001\"} 1\n"),
            "{text}"
        );
        assert!(text.contains("zmpc_solve_seconds_bucket{le=\"0.00005\"} 2\n"));
        assert!(text.contains("zmpc_solve_seconds_count 2\n"));
        assert!(text.contains("zmpc_sessions 2\n"));
        metrics.record_handling(std::time::Duration::from_micros(30));
        let text = metrics.render();
        assert!(text.contains("zmpc_step_handling_seconds_bucket{le=\"0.00002\"} 0\n"));
        assert!(text.contains("zmpc_step_handling_seconds_bucket{le=\"0.00005\"} 1\n"));
        assert!(text.contains("zmpc_step_handling_seconds_sum 0.00003\n"), "{text}");
    }
}
