//! What one server lets its tenants use: how many sessions, how much memory they hold
//! together, and how fast each session may step. Each limit is per server process.
//!
//! The step rate is a generic cell rate algorithm (GCRA, the token bucket written as
//! one "theoretical arrival time"): one atomic per session, no lock, no allocation, and
//! a state that carries over when a session's config is replaced, so that a client
//! cannot refill its bucket by re-sending its config.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// Default `--max-sessions`.
pub const DEFAULT_MAX_SESSIONS: usize = 10_000;
/// Default `--session-memory-mib`: the memory all sessions together may hold.
pub const DEFAULT_SESSION_MEMORY_MIB: usize = 4096;
/// Default `--step-rate-factor`: a session may step this many times per sample period.
pub const DEFAULT_STEP_RATE_FACTOR: f64 = 10.0;
/// Default `--step-burst`: steps a session may take back to back above its rate.
pub const DEFAULT_STEP_BURST: u32 = 1000;

/// What the server accepts, from its flags.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    /// Most sessions hosted at once.
    pub max_sessions: usize,
    /// Most bytes that the hosted sessions may hold together, by their estimate
    /// (`SessionController::footprint_bytes` plus the server's own per-session records).
    pub session_memory_bytes: usize,
    /// A session may step `step_rate_factor / ts` times per second on average; `None`
    /// lifts the limit.
    pub step_rate_factor: Option<f64>,
    /// Steps a session may take back to back beyond its average rate.
    pub step_burst: u32,
    /// The span of each session's recording, in seconds (0: none); see
    /// `crate::recorder` for its memory.
    pub recording_seconds: f64,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_sessions: DEFAULT_MAX_SESSIONS,
            session_memory_bytes: DEFAULT_SESSION_MEMORY_MIB << 20,
            step_rate_factor: Some(DEFAULT_STEP_RATE_FACTOR),
            step_burst: DEFAULT_STEP_BURST,
            recording_seconds: crate::recorder::DEFAULT_RECORDING_SECONDS,
        }
    }
}

impl Limits {
    /// The step-rate limit of a session with sample period `ts` (in s).
    pub fn step_rate(&self, ts: f64) -> StepRate {
        let interval_ns = self
            .step_rate_factor
            .map(|factor| (ts / factor * 1e9).round().clamp(1.0, u64::MAX as f64) as u64);
        StepRate {
            interval_ns,
            tolerance_ns: interval_ns.map_or(0, |interval| interval.saturating_mul(u64::from(self.step_burst))),
            theoretical_arrival_ns: AtomicU64::new(0),
        }
    }
}

/// The clock the step rates of one registry count in.
#[derive(Debug, Clone, Copy)]
pub struct RateClock {
    epoch: Instant,
}

impl Default for RateClock {
    fn default() -> Self {
        Self { epoch: Instant::now() }
    }
}

impl RateClock {
    /// Nanoseconds since the clock started.
    pub fn now_ns(&self) -> u64 {
        u64::try_from(self.epoch.elapsed().as_nanos()).unwrap_or(u64::MAX)
    }
}

/// A step was over the session's rate: when the next one would be admitted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OverRate {
    /// How long until a step is admitted again.
    pub retry_after: Duration,
}

/// One session's step-rate limit.
#[derive(Debug)]
pub struct StepRate {
    /// The average time between steps, or `None` without a limit.
    interval_ns: Option<u64>,
    /// How far ahead of real time the steps may run: burst × interval.
    tolerance_ns: u64,
    /// When the next step is due if steps came at exactly the average rate. A step
    /// that arrives earlier than `theoretical_arrival − tolerance` is over the rate.
    theoretical_arrival_ns: AtomicU64,
}

impl StepRate {
    /// This limit, starting where `previous` stands (a replaced config keeps its debt).
    pub fn carrying(self, previous: &StepRate) -> Self {
        self.theoretical_arrival_ns.store(
            previous.theoretical_arrival_ns.load(Ordering::Relaxed),
            Ordering::Relaxed,
        );
        self
    }

    /// The average steps per second admitted, or `None` without a limit.
    pub fn per_second(&self) -> Option<f64> {
        self.interval_ns.map(|interval| 1e9 / interval as f64)
    }

    /// Admits a step arriving at `now_ns`, or says how long until one would be.
    pub fn admit(&self, now_ns: u64) -> Result<(), OverRate> {
        let Some(interval) = self.interval_ns else {
            return Ok(());
        };
        let mut due = self.theoretical_arrival_ns.load(Ordering::Relaxed);
        loop {
            let start = due.max(now_ns);
            let ahead = start - now_ns;
            if ahead > self.tolerance_ns {
                return Err(OverRate {
                    retry_after: Duration::from_nanos(ahead - self.tolerance_ns),
                });
            }
            match self.theoretical_arrival_ns.compare_exchange_weak(
                due,
                start.saturating_add(interval),
                Ordering::Relaxed,
                Ordering::Relaxed,
            ) {
                Ok(_) => return Ok(()),
                Err(actual) => due = actual,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn limits(factor: f64, burst: u32) -> Limits {
        Limits {
            step_rate_factor: Some(factor),
            step_burst: burst,
            ..Limits::default()
        }
    }

    #[test]
    fn a_burst_then_the_average_rate() {
        // ts = 0.1 s, factor 10: one step per 10 ms on average, 5 back to back on top.
        let rate = limits(10.0, 5).step_rate(0.1);
        assert_eq!(rate.per_second(), Some(100.0));
        let now = 1_000 * MS;
        for step in 0..6 {
            assert_eq!(rate.admit(now), Ok(()), "step {step} of the burst");
        }
        let refused = rate.admit(now).expect_err("over the burst");
        assert_eq!(refused.retry_after, Duration::from_millis(10));
        assert!(rate.admit(now + 9 * MS).is_err());
        assert_eq!(rate.admit(now + 10 * MS), Ok(()));
        // Paced at the average rate, every step is admitted.
        for k in 2..1000 {
            assert_eq!(rate.admit(now + k * 10 * MS), Ok(()), "paced step {k}");
        }
    }

    #[test]
    fn an_idle_session_earns_no_more_than_its_burst() {
        let rate = limits(10.0, 3).step_rate(0.1);
        let later = 3_600_000 * MS;
        let admitted = (0..100).filter(|_| rate.admit(later).is_ok()).count();
        assert_eq!(admitted, 4);
    }

    #[test]
    fn a_replaced_config_keeps_the_debt() {
        let limits = limits(10.0, 2);
        let old = limits.step_rate(0.1);
        while old.admit(0).is_ok() {}
        let new = limits.step_rate(0.1).carrying(&old);
        assert!(new.admit(0).is_err());
        assert!(
            limits.step_rate(0.1).admit(0).is_ok(),
            "a new session starts with a full burst"
        );
    }

    #[test]
    fn without_a_factor_nothing_is_refused() {
        let lifted = Limits {
            step_rate_factor: None,
            ..Limits::default()
        };
        let rate = lifted.step_rate(0.1);
        assert_eq!(rate.per_second(), None);
        assert!((0..100_000).all(|_| rate.admit(0).is_ok()));
    }

    #[test]
    fn concurrent_steps_are_admitted_exactly_to_the_burst() {
        let rate = std::sync::Arc::new(limits(10.0, 999).step_rate(0.1));
        let admitted: usize = std::thread::scope(|scope| {
            let handles: Vec<_> = (0..4)
                .map(|_| {
                    let rate = std::sync::Arc::clone(&rate);
                    scope.spawn(move || (0..1000).filter(|_| rate.admit(5 * MS).is_ok()).count())
                })
                .collect();
            handles.into_iter().map(|handle| handle.join().expect("thread")).sum()
        });
        assert_eq!(admitted, 1000);
    }
}
