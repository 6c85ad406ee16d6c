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

/// Upper bounds of the solve-time histogram buckets, in nanoseconds.
const SOLVE_BUCKETS_NS: [u64; 10] = [
    500, 1_000, 2_000, 5_000, 10_000, 20_000, 50_000, 100_000, 1_000_000, 10_000_000,
];

/// Lock-free counters shared by every task.
#[derive(Debug, Default)]
pub struct Metrics {
    /// Steps answered, by transport.
    steps: [AtomicU64; 3],
    /// Errors replied, by code (in `ErrorCode::ALL` order).
    errors: [AtomicU64; ErrorCode::ALL.len()],
    /// Cumulative solve-time histogram: count of solves at or below each bucket bound.
    solve_buckets: [AtomicU64; SOLVE_BUCKETS_NS.len()],
    /// Sum of solve times, in ns.
    solve_sum_ns: AtomicU64,
    /// Number of solves.
    solve_count: AtomicU64,
    /// Sessions currently configured.
    sessions: AtomicU64,
}

impl Metrics {
    /// Counts one answered step and its solve time.
    pub fn record_step(&self, transport: Transport, solve_ns: u64) {
        self.steps[transport.index()].fetch_add(1, Ordering::Relaxed);
        self.solve_sum_ns.fetch_add(solve_ns, Ordering::Relaxed);
        self.solve_count.fetch_add(1, Ordering::Relaxed);
        for (bucket, bound) in self.solve_buckets.iter().zip(SOLVE_BUCKETS_NS) {
            if solve_ns <= bound {
                bucket.fetch_add(1, Ordering::Relaxed);
            }
        }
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
        let _ = writeln!(
            out,
            "# HELP zmpc_solve_seconds Time of one controller step.\n# TYPE zmpc_solve_seconds histogram"
        );
        for (bound, bucket) in SOLVE_BUCKETS_NS.iter().zip(&self.solve_buckets) {
            let _ = writeln!(
                out,
                "zmpc_solve_seconds_bucket{{le=\"{}\"}} {}",
                *bound as f64 / 1e9,
                load(bucket)
            );
        }
        let count = load(&self.solve_count);
        let _ = writeln!(out, "zmpc_solve_seconds_bucket{{le=\"+Inf\"}} {count}");
        let _ = writeln!(out, "zmpc_solve_seconds_sum {}", load(&self.solve_sum_ns) as f64 / 1e9);
        let _ = writeln!(out, "zmpc_solve_seconds_count {count}");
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
    }
}
