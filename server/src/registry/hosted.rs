//! One hosted session: its controller behind the seq rules, its step rate, its
//! recording and its counters, behind the session's own lock; and how a config becomes
//! one.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use zmpc_control::{ControlLaw, NIS_WINDOW, NisVerdict, SessionController};
use zmpc_proto::{
    ErrorCode, InnovationStats, Plant, SessionActivity, SessionConfig, SessionInfo, SessionStats, SolveStatus,
};

use crate::error::ServiceError;
use crate::limits::StepRate;
use crate::recorder::{Recorder, unix_ns};

/// How many recent solve times each session keeps for its p50/p99.
const SOLVE_TIME_WINDOW: usize = 1024;

/// Above this worst-case number of multiply-adds, a step runs on the blocking pool
/// instead of an async worker (about 0.1 ms of work).
const HEAVY_STEP_WORK: usize = 200_000;

/// At most how many samples of a new nonlinear session are rehearsed before it is
/// refused as too slow. The least time counts, so that one run preempted by another
/// thread does not refuse a session this server can run.
const REHEARSALS: usize = 3;

/// What the server keeps for a session besides its controller: the ring of solve
/// times, the SessionInfo, the map entry and the locks.
const HOSTED_OVERHEAD_BYTES: usize = SOLVE_TIME_WINDOW * std::mem::size_of::<u64>() + 4096;

/// One MPC session hosted by this server: its controller behind the seq rules, and
/// what goes with it.
#[derive(Debug)]
pub struct Hosted {
    /// Whether one step may take long enough to stall an async worker (a tune may
    /// change it).
    pub(super) heavy: AtomicBool,
    /// Whether its law has a preparation phase to run after each Command (nonlinear MPC's
    /// real-time iteration). A retune keeps the law's kind.
    pub(super) prepares: bool,
    /// The bytes the session holds, by estimate, as the memory budget counts them.
    pub(super) footprint_bytes: AtomicUsize,
    /// How fast the session may step.
    pub(super) step_rate: StepRate,
    /// The CPU time its steps and preparations took, in nanoseconds of the threads
    /// that ran them.
    pub(super) cpu_ns: AtomicU64,
    /// The controller and what goes with it.
    pub(super) state: Mutex<HostedState>,
}

impl Hosted {
    /// Whether steps of this session should run on the blocking pool.
    pub fn is_heavy(&self) -> bool {
        self.heavy.load(Ordering::Relaxed)
    }

    /// Whether the session prepares its next step after each Command
    /// ([`super::Registry::prepare`]).
    pub fn prepares(&self) -> bool {
        self.prepares
    }

    pub(super) fn footprint_bytes(&self) -> usize {
        self.footprint_bytes.load(Ordering::Relaxed)
    }

    /// The CPU seconds its steps and preparations took.
    pub(super) fn cpu_seconds(&self) -> f64 {
        self.cpu_ns.load(Ordering::Relaxed) as f64 * 1e-9
    }

    /// Runs `work` (a step or a preparation of this session) and counts the CPU time
    /// of the calling thread it took.
    pub(super) fn counting_cpu<T>(&self, work: impl FnOnce() -> T) -> T {
        let started = thread_cpu_ns();
        let result = work();
        self.cpu_ns
            .fetch_add(thread_cpu_ns().saturating_sub(started), Ordering::Relaxed);
        result
    }

    pub(super) fn lock(&self) -> Result<MutexGuard<'_, HostedState>, ServiceError> {
        self.state
            .lock()
            .map_err(|_| ServiceError::Internal("session lock poisoned".to_string()))
    }
}

/// One measured state's mean NIS.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct StateInnovation {
    /// The state index.
    pub(super) state: usize,
    /// Its name (`theta`, `x2`).
    pub(super) name: String,
    /// Its mean normalised innovation squared.
    pub(super) nis: f64,
}

#[derive(Debug)]
pub(super) struct HostedState {
    /// The controller behind the seq rules; its memory is x(k−1), u(k−1), the last
    /// Command (replayed for a repeated seq) and the recent plans (for `lead`).
    pub(super) controller: SessionController,
    /// What `configure` returned.
    pub(super) info: SessionInfo,
    /// Steps answered.
    pub(super) steps: u64,
    /// Measurements refused.
    pub(super) errors: u64,
    /// Measurements refused, by the position of their code in `ErrorCode::ALL`.
    pub(super) errors_by_code: [u64; ErrorCode::ALL.len()],
    /// Steps answered, by the position of their status in `SolveStatus::ALL`.
    pub(super) statuses: [u64; SolveStatus::ALL.len()],
    /// When the last step was answered, in Unix ns.
    pub(super) last_step_ns: Option<u64>,
    /// Ring of recent solve times, in ns.
    pub(super) solve_ns: Vec<u64>,
    /// Next write position in `solve_ns` once it is full.
    pub(super) solve_ns_next: usize,
    /// The recording of the last samples.
    pub(super) recorder: Recorder,
}

impl HostedState {
    pub(super) fn new(controller: SessionController, info: SessionInfo, recorder: Recorder) -> Self {
        Self {
            controller,
            info,
            steps: 0,
            errors: 0,
            errors_by_code: [0; ErrorCode::ALL.len()],
            statuses: [0; SolveStatus::ALL.len()],
            last_step_ns: None,
            solve_ns: Vec::with_capacity(SOLVE_TIME_WINDOW),
            solve_ns_next: 0,
            recorder,
        }
    }

    pub(super) fn count_error(&mut self, code: ErrorCode) {
        self.errors += 1;
        if let Some(slot) = ErrorCode::ALL.iter().position(|known| *known == code) {
            self.errors_by_code[slot] += 1;
        }
    }

    pub(super) fn activity(&self, now_ns: u64) -> SessionActivity {
        SessionActivity {
            errors_by_code: nonzero(ErrorCode::ALL.iter().map(|code| code.as_str()), &self.errors_by_code),
            statuses: nonzero(SolveStatus::ALL.iter().map(|status| status.as_str()), &self.statuses),
            last_step_age_s: self.last_step_ns.map(|at| now_ns.saturating_sub(at) as f64 * 1e-9),
        }
    }

    pub(super) fn record_solve(&mut self, solve_ns: u64) {
        if self.solve_ns.len() < SOLVE_TIME_WINDOW {
            self.solve_ns.push(solve_ns);
        } else {
            self.solve_ns[self.solve_ns_next] = solve_ns;
            self.solve_ns_next = (self.solve_ns_next + 1) % SOLVE_TIME_WINDOW;
        }
    }

    pub(super) fn stats(&self) -> SessionStats {
        // Three significant digits: the quantiles are within 0.1 % of the solve times.
        // The histogram grows to the largest time recorded, so `record` cannot fail.
        let mut recent = Histogram::<u64>::new(3).ok();
        if let Some(histogram) = recent.as_mut() {
            for solve_ns in &self.solve_ns {
                let _ = histogram.record(*solve_ns);
            }
        }
        let quantile = |q: f64| {
            recent
                .as_ref()
                .filter(|histogram| !histogram.is_empty())
                .map(|histogram| histogram.value_at_quantile(q))
        };
        SessionStats {
            steps: self.steps,
            errors: self.errors,
            last_command: self.controller.last_command().cloned(),
            solve_ns_p50: quantile(0.5),
            solve_ns_p99: quantile(0.99),
            activity: self.activity(unix_ns()),
            innovation: self.innovation(),
        }
    }

    /// The estimator's innovation statistics, for a session with one.
    pub(super) fn innovation(&self) -> Option<InnovationStats> {
        let (nis, samples) = self.controller.estimator()?.nis();
        Some(InnovationStats {
            samples: samples as u32,
            nis,
        })
    }

    /// Each measured state's mean NIS, and the samples averaged, for a session with an
    /// estimator.
    pub(super) fn innovation_by_state(&self) -> Option<(Vec<StateInnovation>, usize)> {
        let estimator = self.info.config.estimator.as_ref()?;
        let stats = self.innovation()?;
        let names = zmpc_recording::state_names(&self.info.config.plant);
        let states = estimator
            .measured
            .iter()
            .zip(&stats.nis)
            .map(|(&state, &nis)| StateInnovation {
                state,
                name: names.get(state).cloned().unwrap_or_else(|| format!("x{state}")),
                nis,
            })
            .collect();
        Some((states, stats.samples as usize))
    }

    /// The configuration's warnings, and a warning for each measured state whose mean
    /// NIS over a whole window is beyond [`NisVerdict`]'s band.
    pub(super) fn warnings(&self) -> Vec<String> {
        let mut warnings = self.info.warnings.clone();
        let Some((states, NIS_WINDOW)) = self.innovation_by_state() else {
            return warnings;
        };
        for StateInnovation { state, name, nis } in states {
            let why = match NisVerdict::of(nis) {
                Some(NisVerdict::High) => {
                    "the sensor is noisier than estimator.measurement_noise says, or the model is wrong"
                }
                Some(NisVerdict::Low) => "the sensor is less noisy than estimator.measurement_noise says",
                None => continue,
            };
            warnings.push(format!(
                "estimator: the innovations of {name} (state {state}) are {nis:.3}× what the filter expects \
                 (mean NIS over the last {NIS_WINDOW} samples, expected 1): {why}"
            ));
        }
        warnings
    }
}

/// The counts that are not zero, by name.
fn nonzero<'a>(names: impl Iterator<Item = &'a str>, counts: &[u64]) -> BTreeMap<String, u64> {
    names
        .zip(counts)
        .filter(|(_, count)| **count > 0)
        .map(|(name, count)| (name.to_string(), *count))
        .collect()
}

/// Builds the controller and its SessionInfo from a config.
pub(super) fn build(id: &str, config: &SessionConfig) -> Result<(SessionController, SessionInfo), ServiceError> {
    let controller = ControlLaw::new(config).map_err(ServiceError::BadConfig)?;
    let info = controller.info(id);
    let controller = SessionController::new(controller).map_err(ServiceError::BadConfig)?;
    Ok((controller, info))
}

pub(super) fn new_hosted(
    controller: SessionController,
    info: SessionInfo,
    step_rate: StepRate,
    recorder: Recorder,
) -> Arc<Hosted> {
    Arc::new(Hosted {
        heavy: AtomicBool::new(is_heavy(controller.controller())),
        prepares: matches!(controller.controller(), ControlLaw::Nonlinear(_)),
        footprint_bytes: AtomicUsize::new(footprint_of(&controller, recorder.footprint_bytes())),
        step_rate,
        cpu_ns: AtomicU64::new(0),
        state: Mutex::new(HostedState::new(controller, info, recorder)),
    })
}

/// Whether a session's steps and preparations run on the blocking pool: those of a
/// law whose worst case is heavy, and those of a nonlinear law on a user's model, whose
/// cost its dimensions do not bound (its tape may be long).
pub(super) fn is_heavy(controller: &ControlLaw) -> bool {
    let on_a_model =
        matches!(controller, ControlLaw::Nonlinear(_)) && matches!(controller.config().plant, Plant::Model(_));
    on_a_model || controller.worst_case_work() > HEAVY_STEP_WORK
}

/// The calling thread's CPU time, in nanoseconds.
fn thread_cpu_ns() -> u64 {
    let now = rustix::time::clock_gettime(rustix::time::ClockId::ThreadCPUTime);
    now.tv_sec as u64 * 1_000_000_000 + now.tv_nsec as u64
}

/// Refuses a law whose sample does not fit in half its sample period on this server:
/// a nonlinear law's feedback and next preparation, rehearsed on a copy at its
/// reference point, the least of up to [`REHEARSALS`] runs. A linear law's step is
/// bounded by the limits on its dimensions and is not timed.
pub(super) fn check_sample_time(law: &ControlLaw) -> Result<(), ServiceError> {
    let ControlLaw::Nonlinear(controller) = law else {
        return Ok(());
    };
    let allowed = Duration::from_secs_f64(law.config().ts / 2.0);
    let mut rehearsal = controller.clone();
    let mut measured = Duration::MAX;
    for _ in 0..REHEARSALS {
        let started = Instant::now();
        rehearsal.rehearse();
        measured = measured.min(started.elapsed());
        if measured <= allowed {
            return Ok(());
        }
    }
    Err(ServiceError::TooSlow { measured, allowed })
}

/// The bytes a session holds, as the memory budget counts them: its controller, its
/// recording's most and the server's records.
pub(super) fn footprint_of(controller: &SessionController, recording_bytes: usize) -> usize {
    controller.footprint_bytes() + recording_bytes + HOSTED_OVERHEAD_BYTES
}
