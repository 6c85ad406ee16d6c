//! Service-wide counters, exposed at `GET /metrics` in the Prometheus text format.
//!
//! The counters are plain atomics, since they are touched on zenoh's receive threads at
//! every step; the exposition is `prometheus-client`'s, through a [`Collector`] that
//! reads them at each scrape. (Its own `Histogram` locks a mutex per observation.)

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, NoLabelSet};
use prometheus_client::metrics::MetricType;
use prometheus_client::registry::Registry;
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

/// A histogram of durations, lock-free: one atomic increment per sample.
#[derive(Debug, Default)]
struct Histogram {
    /// Samples in each bucket: above the previous bound of `BUCKETS_NS`, at or below
    /// this one (the last bucket: above every bound).
    buckets: [AtomicU64; BUCKETS_NS.len() + 1],
    /// Sum of the samples, in ns.
    sum_ns: AtomicU64,
}

impl Histogram {
    fn record(&self, ns: u64) {
        self.sum_ns.fetch_add(ns, Ordering::Relaxed);
        let bucket = BUCKETS_NS.partition_point(|bound| *bound < ns);
        self.buckets[bucket].fetch_add(1, Ordering::Relaxed);
    }

    /// Encodes the histogram `name`, in seconds.
    fn encode(&self, encoder: &mut DescriptorEncoder, name: &str, help: &str) -> Result<(), std::fmt::Error> {
        let bounds = BUCKETS_NS.iter().map(|ns| *ns as f64 / 1e9).chain([f64::INFINITY]);
        let buckets: Vec<(f64, u64)> = bounds.zip(self.buckets.iter().map(load)).collect();
        let count = buckets.iter().map(|(_, count)| count).sum();
        let sum = load(&self.sum_ns) as f64 / 1e9;
        encoder
            .encode_descriptor(name, help, None, MetricType::Histogram)?
            .encode_histogram::<NoLabelSet>(sum, count, &buckets, None)
    }
}

fn load(counter: &AtomicU64) -> u64 {
    counter.load(Ordering::Relaxed)
}

/// Lock-free counters shared by every task.
#[derive(Debug, Default)]
pub struct Metrics {
    /// Steps answered, by transport.
    steps: [AtomicU64; 3],
    /// Step queries and Measurements that reached a session's own callbacks.
    received: [AtomicU64; 2],
    /// Sessions this server claims (answers).
    claimed: AtomicU64,
    /// Errors replied, by code (in `ErrorCode::ALL` order).
    errors: [AtomicU64; ErrorCode::ALL.len()],
    /// Controller step times.
    solve: Histogram,
    /// Zenoh step handling times: from the message's arrival in the server's callback
    /// to its reply handed to zenoh (decode, step, encode, send).
    handling: Histogram,
    /// The send within it: zenoh's reply or put of the encoded Command.
    sending: Histogram,
    /// Sessions currently configured.
    sessions: AtomicU64,
    /// The bytes they hold by estimate, as the memory budget counts them.
    session_memory_bytes: AtomicU64,
}

impl Metrics {
    /// Counts one answered step and its solve time.
    pub fn record_step(&self, transport: Transport, solve_ns: u64) {
        self.steps[transport.index()].fetch_add(1, Ordering::Relaxed);
        self.solve.record(solve_ns);
    }

    /// Counts a step query (`Query`) or a Measurement (`Stream`) that reached the
    /// callbacks of a session this server claims.
    pub fn record_received(&self, transport: Transport) {
        if let Some(counter) = self.received.get(transport.index()) {
            counter.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Sets the number of sessions this server claims.
    pub fn set_claimed(&self, count: usize) {
        self.claimed.store(count as u64, Ordering::Relaxed);
    }

    /// Records how long the server held one zenoh step, arrival to reply sent, and how
    /// much of it was zenoh's sending of the reply.
    pub fn record_handling(&self, handling: std::time::Duration, sending: std::time::Duration) {
        let ns = |duration: std::time::Duration| u64::try_from(duration.as_nanos()).unwrap_or(u64::MAX);
        self.handling.record(ns(handling));
        self.sending.record(ns(sending));
    }

    /// Counts one error reply.
    pub fn record_error(&self, code: ErrorCode) {
        if let Some(index) = ErrorCode::ALL.iter().position(|candidate| *candidate == code) {
            self.errors[index].fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Sets the number of configured sessions and the bytes they hold.
    pub fn set_sessions(&self, count: usize, memory_bytes: usize) {
        self.sessions.store(count as u64, Ordering::Relaxed);
        self.session_memory_bytes.store(memory_bytes as u64, Ordering::Relaxed);
    }

    /// The Prometheus text exposition (version 0.0.4) of every metric, with the
    /// sessions' own.
    pub fn render(self: &Arc<Self>, sessions: SessionMetrics) -> String {
        let mut registry = Registry::default();
        registry.register_collector(Box::new(Arc::clone(self)));
        registry.register_collector(Box::new(sessions));
        let mut out = String::with_capacity(4096);
        // Writing into a String cannot fail.
        let _ = prometheus_client::encoding::prometheus_text::encode(&mut out, &registry);
        out
    }
}

/// One measured state's mean NIS in an estimating session, for `zmpc_estimator_nis`.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionInnovation {
    /// The session id.
    pub session: String,
    /// The measured state's name (`theta`, `x2`).
    pub state: String,
    /// Its mean normalised innovation squared over the filter's last samples.
    pub nis: f64,
}

/// The metrics of each session at one scrape.
#[derive(Debug, Default)]
pub struct SessionMetrics {
    /// Each session's CPU seconds in its steps and preparations, by session id.
    pub cpu_seconds: Vec<(String, f64)>,
    /// Each estimating session's innovations, for `zmpc_estimator_nis`.
    pub innovations: Vec<SessionInnovation>,
}

impl Collector for SessionMetrics {
    fn encode(&self, mut encoder: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        let mut cpu = encoder.encode_descriptor(
            "zmpc_session_cpu_seconds",
            "CPU time of a session's steps and preparations, on the threads that ran them.",
            None,
            MetricType::Counter,
        )?;
        for (session, seconds) in &self.cpu_seconds {
            cpu.encode_family(&[("session", session.as_str())])?
                .encode_counter::<NoLabelSet, _, u64>(seconds, None)?;
        }
        let mut gauge = encoder.encode_descriptor(
            "zmpc_estimator_nis",
            "Mean normalised innovation squared of each measured state over an estimating session's last 100 samples; expected 1.",
            None,
            MetricType::Gauge,
        )?;
        for innovation in &self.innovations {
            gauge
                .encode_family(&[
                    ("session", innovation.session.as_str()),
                    ("state", innovation.state.as_str()),
                ])?
                .encode_gauge(&innovation.nis)?;
        }
        Ok(())
    }
}

/// The content type of [`Metrics::render`].
pub const CONTENT_TYPE: &str = prometheus_client::encoding::prometheus_text::CONTENT_TYPE;

impl Collector for Metrics {
    fn encode(&self, mut encoder: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        // Counters are named without `_total`: the encoder appends it.
        let mut steps =
            encoder.encode_descriptor("zmpc_steps", "Steps answered, by transport.", None, MetricType::Counter)?;
        for transport in Transport::ALL {
            steps
                .encode_family(&[("transport", transport.label())])?
                .encode_counter::<NoLabelSet, _, u64>(&load(&self.steps[transport.index()]), None)?;
        }
        let mut received = encoder.encode_descriptor(
            "zmpc_zenoh_received",
            "Step queries and Measurements that reached this server, by transport: those of the sessions it claims.",
            None,
            MetricType::Counter,
        )?;
        for transport in [Transport::Query, Transport::Stream] {
            received
                .encode_family(&[("transport", transport.label())])?
                .encode_counter::<NoLabelSet, _, u64>(&load(&self.received[transport.index()]), None)?;
        }
        let mut errors =
            encoder.encode_descriptor("zmpc_errors", "Error replies, by code.", None, MetricType::Counter)?;
        for (code, counter) in ErrorCode::ALL.iter().zip(&self.errors) {
            errors
                .encode_family(&[("code", code.as_str())])?
                .encode_counter::<NoLabelSet, _, u64>(&load(counter), None)?;
        }
        self.solve
            .encode(&mut encoder, "zmpc_solve_seconds", "Time of one controller step.")?;
        self.handling.encode(
            &mut encoder,
            "zmpc_step_handling_seconds",
            "Time the server holds one zenoh step, from its arrival in the callback to its reply handed to zenoh.",
        )?;
        self.sending.encode(
            &mut encoder,
            "zmpc_step_send_seconds",
            "Time of zenoh's reply or put of a step's Command, the last part of its handling.",
        )?;
        encoder
            .encode_descriptor("zmpc_sessions", "Sessions configured.", None, MetricType::Gauge)?
            .encode_gauge(&(load(&self.sessions) as i64))?;
        encoder
            .encode_descriptor(
                "zmpc_sessions_claimed",
                "Sessions this server claims and answers (in a cluster, those it owns).",
                None,
                MetricType::Gauge,
            )?
            .encode_gauge(&(load(&self.claimed) as i64))?;
        encoder
            .encode_descriptor(
                "zmpc_session_memory_bytes",
                "Bytes the sessions hold by estimate, as --session-memory-mib counts them.",
                None,
                MetricType::Gauge,
            )?
            .encode_gauge(&(load(&self.session_memory_bytes) as i64))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_counts_and_a_cumulative_histogram() {
        let metrics = Arc::new(Metrics::default());
        metrics.record_step(Transport::Query, 800);
        metrics.record_step(Transport::Stream, 30_000);
        metrics.record_error(ErrorCode::StaleMeasurement);
        metrics.set_sessions(2, 40_000);
        metrics.set_claimed(1);
        metrics.record_received(Transport::Stream);
        let text = metrics.render(SessionMetrics::default());
        assert!(
            text.contains("zmpc_zenoh_received_total{transport=\"stream\"} 1\n"),
            "{text}"
        );
        assert!(text.contains("zmpc_zenoh_received_total{transport=\"query\"} 0\n"));
        assert!(text.contains("zmpc_sessions_claimed 1\n"));
        assert!(text.contains("zmpc_steps_total{transport=\"query\"} 1\n"));
        assert!(text.contains("zmpc_errors_total{code=\"stale_measurement\"} 1\n"));
        assert!(text.contains("zmpc_solve_seconds_bucket{le=\"1e-06\"} 1\n"), "{text}");
        assert!(text.contains("zmpc_solve_seconds_bucket{le=\"5e-05\"} 2\n"));
        assert!(text.contains("zmpc_solve_seconds_count 2\n"));
        assert!(text.contains("zmpc_sessions 2\n"));
        assert!(text.contains("zmpc_session_memory_bytes 40000\n"), "{text}");
        metrics.record_handling(
            std::time::Duration::from_micros(30),
            std::time::Duration::from_micros(12),
        );
        let text = metrics.render(SessionMetrics::default());
        assert!(text.contains("zmpc_step_handling_seconds_bucket{le=\"2e-05\"} 0\n"));
        assert!(text.contains("zmpc_step_handling_seconds_bucket{le=\"5e-05\"} 1\n"));
        assert!(text.contains("zmpc_step_handling_seconds_sum 0.00003\n"), "{text}");
        assert!(text.contains("zmpc_step_send_seconds_bucket{le=\"1e-05\"} 0\n"));
        assert!(text.contains("zmpc_step_send_seconds_bucket{le=\"2e-05\"} 1\n"));
        assert!(text.contains("zmpc_step_send_seconds_sum 0.000012\n"), "{text}");
    }

    #[test]
    fn renders_each_sessions_cpu_seconds_and_innovations() {
        let metrics = Arc::new(Metrics::default());
        let sessions = SessionMetrics {
            cpu_seconds: vec![("cart-1".to_string(), 1.5), ("tank".to_string(), 0.0)],
            innovations: vec![SessionInnovation {
                session: "cart-1".to_string(),
                state: "theta".to_string(),
                nis: 0.75,
            }],
        };
        let text = metrics.render(sessions);
        assert!(
            text.contains("# TYPE zmpc_session_cpu_seconds_total counter\n"),
            "{text}"
        );
        assert!(
            text.contains("zmpc_session_cpu_seconds_total{session=\"cart-1\"} 1.5\n"),
            "{text}"
        );
        assert!(
            text.contains("zmpc_session_cpu_seconds_total{session=\"tank\"} 0.0\n"),
            "{text}"
        );
        assert!(
            text.contains("zmpc_estimator_nis{session=\"cart-1\",state=\"theta\"} 0.75\n"),
            "{text}"
        );
    }
}
