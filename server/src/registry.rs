//! The sessions: one controller each, keyed by session id, shared by the Zenoh bus and
//! the HTTP API so that a change through either is visible through both at once.
//!
//! Locking: the map is behind a std `RwLock` held only to look up or swap an entry;
//! each session's controller is behind its own std `Mutex`, held only for one step (a
//! few microseconds). Neither is ever held across an `.await`, and no session's lock
//! delays another's. Configuration writes are serialised by an async mutex so that the
//! store and the map always agree on the last write, and so that the quota checks see
//! every earlier write.
//!
//! Limits (`crate::limits`): a config is checked against `--max-sessions` before it is
//! built and against the memory budget after (the estimate needs the built controller),
//! and before anything is persisted; each step against its session's rate before the
//! seq rules, so that a refused step leaves the session as it was.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, RwLock};

use zenoh::time::{NTP64, Timestamp};
use zmpc_control::{ConfigError, Controller, Refusal, SessionController};
use zmpc_proto::{
    ClusterServer, Command, ConfigChange, ConfigRecord, ErrorCode, LivePoint, LiveUpdate, Measurement, SessionActivity,
    SessionConfig, SessionInfo, SessionList, SessionListEntry, SessionStats, SessionStatus, SessionTune, SolveStatus,
    decode_json, encode_json,
    limits::{MAX_LIVE_POINTS, MAX_PAYLOAD_BYTES},
    validate_session_id,
};
use zmpc_recording::Recording;

use hdrhistogram::Histogram;

use crate::error::{Refused, ServiceError};
use crate::limits::{Limits, RateClock, StepRate};
use crate::membership::{Membership, owner_among};
use crate::metrics::{Metrics, Transport};
use crate::recorder::{Recorder, unix_ns};
use crate::store::{Store, StoredRecord};

/// How many recent solve times each session keeps for its p50/p99.
const SOLVE_TIME_WINDOW: usize = 1024;

/// Above this worst-case number of multiply-adds, a step runs on the blocking pool
/// instead of an async worker (about 0.1 ms of work).
const HEAVY_STEP_WORK: usize = 200_000;

/// What the server keeps for a session besides its controller: the ring of solve
/// times, the SessionInfo, the map entry and the locks.
const HOSTED_OVERHEAD_BYTES: usize = SOLVE_TIME_WINDOW * std::mem::size_of::<u64>() + 4096;

/// A step's reply: its Command, encoded once as the wire carries it, and recorded as
/// such.
#[derive(Debug, Clone)]
pub struct EncodedCommand(Vec<u8>);

impl EncodedCommand {
    /// The JSON bytes.
    pub fn into_bytes(self) -> Vec<u8> {
        self.0
    }
}

/// One MPC session hosted by this server: its controller behind the seq rules, and
/// what goes with it.
#[derive(Debug)]
pub struct Hosted {
    /// Whether one step may take long enough to stall an async worker (a tune may
    /// change it).
    heavy: AtomicBool,
    /// The bytes the session holds, by estimate, as the memory budget counts them.
    footprint_bytes: AtomicUsize,
    /// How fast the session may step.
    step_rate: StepRate,
    /// The controller and what goes with it.
    state: Mutex<HostedState>,
}

impl Hosted {
    /// Whether steps of this session should run on the blocking pool.
    pub fn is_heavy(&self) -> bool {
        self.heavy.load(Ordering::Relaxed)
    }

    fn footprint_bytes(&self) -> usize {
        self.footprint_bytes.load(Ordering::Relaxed)
    }

    fn lock(&self) -> Result<MutexGuard<'_, HostedState>, ServiceError> {
        self.state
            .lock()
            .map_err(|_| ServiceError::Internal("session lock poisoned".to_string()))
    }
}

#[derive(Debug)]
struct HostedState {
    /// The controller behind the seq rules; its memory is x(k−1), u(k−1), the last
    /// Command (replayed for a repeated seq) and the recent plans (for `lead`).
    controller: SessionController,
    /// What `configure` returned.
    info: SessionInfo,
    /// Steps answered.
    steps: u64,
    /// Measurements refused.
    errors: u64,
    /// Measurements refused, by the position of their code in `ErrorCode::ALL`.
    errors_by_code: [u64; ErrorCode::ALL.len()],
    /// Steps answered, by the position of their status in `SolveStatus::ALL`.
    statuses: [u64; SolveStatus::ALL.len()],
    /// When the last step was answered, in Unix ns.
    last_step_ns: Option<u64>,
    /// Ring of recent solve times, in ns.
    solve_ns: Vec<u64>,
    /// Next write position in `solve_ns` once it is full.
    solve_ns_next: usize,
    /// The recording of the last samples.
    recorder: Recorder,
}

impl HostedState {
    fn new(controller: SessionController, info: SessionInfo, recorder: Recorder) -> Self {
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

    fn count_error(&mut self, code: ErrorCode) {
        self.errors += 1;
        if let Some(slot) = ErrorCode::ALL.iter().position(|known| *known == code) {
            self.errors_by_code[slot] += 1;
        }
    }

    fn activity(&self, now_ns: u64) -> SessionActivity {
        SessionActivity {
            errors_by_code: nonzero(ErrorCode::ALL.iter().map(|code| code.as_str()), &self.errors_by_code),
            statuses: nonzero(SolveStatus::ALL.iter().map(|status| status.as_str()), &self.statuses),
            last_step_age_s: self.last_step_ns.map(|at| now_ns.saturating_sub(at) as f64 * 1e-9),
        }
    }

    fn record_solve(&mut self, solve_ns: u64) {
        if self.solve_ns.len() < SOLVE_TIME_WINDOW {
            self.solve_ns.push(solve_ns);
        } else {
            self.solve_ns[self.solve_ns_next] = solve_ns;
            self.solve_ns_next = (self.solve_ns_next + 1) % SOLVE_TIME_WINDOW;
        }
    }

    fn stats(&self) -> SessionStats {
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
        }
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

/// Every session of this server.
#[derive(Debug)]
pub struct Registry {
    /// Sessions by id.
    sessions: RwLock<BTreeMap<String, Arc<Hosted>>>,
    /// Where configurations are persisted before any reply.
    store: Arc<Store>,
    /// Service-wide counters.
    metrics: Arc<Metrics>,
    /// Serialises configuration writes (create, replace, delete).
    config_writes: tokio::sync::Mutex<()>,
    /// What the sessions may use together and each.
    limits: Limits,
    /// The clock of the step rates.
    clock: RateClock,
    /// The live servers, for owners and the `server` of Commands.
    membership: Arc<Membership>,
    /// Counts the changes of the set of sessions (created, deleted, retuned).
    population: tokio::sync::watch::Sender<u64>,
    /// The count of `population` whose sessions the bus has declared (or claims to wait
    /// for); `None` without a bus.
    served: tokio::sync::watch::Sender<Option<u64>>,
}

/// How long a config write waits for the bus to declare what it changed.
const SERVE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

/// The stamp a write takes: `proposed` (a fresh HLC timestamp), or just after the
/// stored record's stamp when that is not older, so that a write this server accepts
/// always supersedes what it holds, as an HLC update would make it.
fn later_stamp(proposed: Timestamp, stored: Option<&StoredRecord>) -> Timestamp {
    match stored.and_then(|record| record.stamp.as_deref()).and_then(parse_stamp) {
        Some(stored) if stored >= proposed => Timestamp::new(NTP64(stored.get_time().0 + 1), *proposed.get_id()),
        _ => proposed,
    }
}

/// A store failure, as the internal error it is to every interface.
fn store_error(error: crate::store::StoreError) -> ServiceError {
    ServiceError::Internal(error.to_string())
}

/// Whether a tune from `a` to `b` keeps the controller's dimensions, as a tune does.
fn same_model(a: &SessionConfig, b: &SessionConfig) -> bool {
    a.plant == b.plant && a.ts == b.ts && a.np == b.np && a.nc == b.nc
}

/// A stored or received stamp; an unreadable one orders as the oldest.
fn parse_stamp(text: &str) -> Option<Timestamp> {
    text.parse().ok()
}

/// The record a write leaves for the other servers.
fn record_of(id: &str, config: Option<SessionConfig>, stamp: Timestamp, tune: bool) -> ConfigRecord {
    ConfigRecord {
        id: id.to_string(),
        config,
        stamp: stamp.to_string(),
        tune,
    }
}

/// Builds the controller and its SessionInfo from a config.
fn build(id: &str, config: &SessionConfig) -> Result<(SessionController, SessionInfo), ServiceError> {
    let controller = Controller::new(config).map_err(ServiceError::BadConfig)?;
    let info = controller.info(id);
    let controller = SessionController::new(controller).map_err(ServiceError::BadConfig)?;
    Ok((controller, info))
}

fn new_hosted(
    controller: SessionController,
    info: SessionInfo,
    step_rate: StepRate,
    recorder: Recorder,
) -> Arc<Hosted> {
    Arc::new(Hosted {
        heavy: AtomicBool::new(is_heavy(controller.controller())),
        footprint_bytes: AtomicUsize::new(footprint_of(&controller, recorder.footprint_bytes())),
        step_rate,
        state: Mutex::new(HostedState::new(controller, info, recorder)),
    })
}

fn is_heavy(controller: &Controller) -> bool {
    controller.worst_case_work() > HEAVY_STEP_WORK
}

/// The bytes a session holds, as the memory budget counts them: its controller, its
/// recording's most and the server's records.
fn footprint_of(controller: &SessionController, recording_bytes: usize) -> usize {
    controller.footprint_bytes() + recording_bytes + HOSTED_OVERHEAD_BYTES
}

/// Mebibytes, for messages.
fn mib(bytes: usize) -> f64 {
    bytes as f64 / f64::from(1 << 20)
}

impl Registry {
    /// Opens the registry over `store`, restoring every stored session. A stored config
    /// that no longer validates is logged and skipped, never fatal. Stored sessions are
    /// restored even beyond `limits` (a lowered quota drops no acknowledged config);
    /// the quota then refuses new sessions until enough are deleted.
    pub fn restore(
        store: Arc<Store>,
        metrics: Arc<Metrics>,
        limits: Limits,
        membership: Arc<Membership>,
    ) -> Result<Self, crate::store::StoreError> {
        let mut sessions = BTreeMap::new();
        for (id, json) in store.load_all()? {
            let restored = decode_json::<SessionConfig>(json.as_bytes(), usize::MAX)
                .map_err(|error| ServiceError::decode("stored config", error))
                .and_then(|config| build(&id, &config));
            match restored {
                Ok((controller, info)) => {
                    let step_rate = limits.step_rate(info.config.ts);
                    let recorder = Recorder::new(
                        limits.recording_seconds,
                        controller.controller(),
                        ConfigChange::Configure,
                    );
                    sessions.insert(id, new_hosted(controller, info, step_rate, recorder));
                }
                Err(error) => tracing::error!(session = %id, %error, "stored session could not be restored; skipped"),
            }
        }
        let footprint: usize = sessions.values().map(|hosted| hosted.footprint_bytes()).sum();
        tracing::info!(
            sessions = sessions.len(),
            memory_mib = mib(footprint),
            "sessions restored"
        );
        if sessions.len() > limits.max_sessions || footprint > limits.session_memory_bytes {
            tracing::warn!(
                sessions = sessions.len(),
                memory_mib = mib(footprint),
                "the stored sessions exceed the quota; new sessions are refused until some are deleted"
            );
        }
        metrics.set_sessions(sessions.len(), footprint);
        Ok(Self {
            sessions: RwLock::new(sessions),
            store,
            metrics,
            config_writes: tokio::sync::Mutex::new(()),
            limits,
            clock: RateClock::default(),
            membership,
            population: tokio::sync::watch::Sender::new(0),
            served: tokio::sync::watch::Sender::new(None),
        })
    }

    /// The live servers, as this server sees them.
    pub fn membership(&self) -> &Arc<Membership> {
        &self.membership
    }

    /// Publishes how many sessions there are and the bytes they hold.
    fn publish_population(&self, sessions: &BTreeMap<String, Arc<Hosted>>) {
        let footprint = sessions.values().map(|hosted| hosted.footprint_bytes()).sum();
        self.metrics.set_sessions(sessions.len(), footprint);
        self.population.send_modify(|count| *count += 1);
    }

    /// A receiver that sees every change of the set of sessions.
    pub fn watch_population(&self) -> tokio::sync::watch::Receiver<u64> {
        self.population.subscribe()
    }

    /// Records that the bus has declared what the sessions of population count
    /// `generation` need (`None`: no bus declares anything).
    pub fn mark_served(&self, generation: Option<u64>) {
        self.served.send_if_modified(|served| {
            let changed = *served != generation;
            *served = generation;
            changed
        });
    }

    /// Waits (bounded) until the bus has declared what the sessions as they are now
    /// need: so that a config write is answered only once the owner's subscriber and
    /// queryable for a new session exist, and a cart streaming right after it loses
    /// nothing. At once without a bus.
    pub async fn await_served(&self) {
        let target = *self.population.borrow();
        let mut served = self.served.subscribe();
        let done = served.wait_for(|served| served.is_none_or(|generation| generation >= target));
        if tokio::time::timeout(SERVE_TIMEOUT, done).await.is_err() {
            tracing::warn!("the bus did not declare a session's keys within {SERVE_TIMEOUT:?}");
        }
    }

    /// The ids of the sessions this server owns, ordered; none while the live set
    /// awaits confirmation.
    pub fn owned_ids(&self) -> Vec<String> {
        if !self.membership.is_confirmed() {
            return Vec::new();
        }
        let live = self.membership.live();
        let me = self.membership.self_id();
        self.read()
            .keys()
            .filter(|id| owner_among(&live, id) == Some(me))
            .cloned()
            .collect()
    }

    /// Refuses a new session `id` when the server already hosts `--max-sessions`.
    fn check_session_count(&self, id: &str) -> Result<(), ServiceError> {
        let sessions = self.read();
        if sessions.contains_key(id) || sessions.len() < self.limits.max_sessions {
            return Ok(());
        }
        Err(ServiceError::QuotaExceeded(format!(
            "the server hosts {} sessions, its limit (--max-sessions {}); delete one first",
            sessions.len(),
            self.limits.max_sessions
        )))
    }

    /// Refuses `footprint_bytes` as session `id`'s when the sessions would then hold
    /// more than the memory budget (a replaced or retuned session's own bytes are freed
    /// by the swap).
    fn check_footprint(&self, id: &str, footprint_bytes: usize) -> Result<(), ServiceError> {
        let sessions = self.read();
        let others: usize = sessions
            .iter()
            .filter(|(other, _)| other.as_str() != id)
            .map(|(_, other)| other.footprint_bytes())
            .sum();
        let budget = self.limits.session_memory_bytes;
        if others.saturating_add(footprint_bytes) <= budget {
            return Ok(());
        }
        Err(ServiceError::QuotaExceeded(format!(
            "this session needs {:.2} MiB, and {:.2} MiB of the server's {:.0} MiB session memory \
             (--session-memory-mib) are left; use a shorter horizon or fewer constraints",
            mib(footprint_bytes),
            mib(budget.saturating_sub(others)),
            mib(budget)
        )))
    }

    /// The service-wide counters.
    pub fn metrics(&self) -> &Arc<Metrics> {
        &self.metrics
    }

    fn read(&self) -> std::sync::RwLockReadGuard<'_, BTreeMap<String, Arc<Hosted>>> {
        self.sessions.read().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    fn write(&self) -> std::sync::RwLockWriteGuard<'_, BTreeMap<String, Arc<Hosted>>> {
        self.sessions.write().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The hosted session `id`, checking the id's form first.
    pub fn hosted(&self, id: &str) -> Result<Arc<Hosted>, ServiceError> {
        validate_session_id(id).map_err(ServiceError::BadSessionId)?;
        self.read()
            .get(id)
            .cloned()
            .ok_or_else(|| ServiceError::UnknownSession(id.to_string()))
    }

    /// Whether a session `id` exists.
    pub fn contains(&self, id: &str) -> bool {
        self.read().contains_key(id)
    }

    /// Number of sessions.
    pub fn len(&self) -> usize {
        self.read().len()
    }

    /// Whether there are no sessions.
    pub fn is_empty(&self) -> bool {
        self.read().is_empty()
    }

    /// Creates or replaces session `id` from a config payload, as a write stamped
    /// `stamp`. The config is validated and checked against the quotas, then persisted,
    /// then swapped in (resetting the controller state, but not the step rate). Returns
    /// the SessionInfo, whether the session was created, and the record for the other
    /// servers.
    pub async fn configure(
        self: &Arc<Self>,
        id: &str,
        payload: &[u8],
        stamp: Timestamp,
    ) -> Result<(SessionInfo, bool, ConfigRecord), ServiceError> {
        validate_session_id(id).map_err(ServiceError::BadSessionId)?;
        let config: SessionConfig =
            decode_json(payload, MAX_PAYLOAD_BYTES).map_err(|error| ServiceError::decode("config", error))?;
        let _writing = self.config_writes.lock().await;
        self.check_session_count(id)?;
        let registry = Arc::clone(self);
        let owned_id = id.to_string();
        // Building a controller for a large horizon and persisting both take
        // milliseconds: keep them off the async workers. Writes are serialised, so at
        // most one session over the budget is ever built, and then dropped.
        let hosted = tokio::task::spawn_blocking(move || {
            let (controller, info) = build(&owned_id, &config)?;
            let hosted = registry.replacement(&owned_id, controller, info);
            registry.check_footprint(&owned_id, hosted.footprint_bytes())?;
            let stamp = registry.persist(&owned_id, &hosted.lock()?.info.config, stamp)?;
            Ok::<_, ServiceError>((hosted, stamp))
        })
        .await
        .map_err(|error| ServiceError::Internal(error.to_string()))??;
        let (hosted, stamp) = hosted;
        let info = hosted.lock()?.info.clone();
        let created = self.swap_in(id, hosted);
        tracing::info!(session = %id, created, "session configured");
        let record = record_of(id, Some(info.config.clone()), stamp, false);
        Ok((info, created, record))
    }

    /// The session that replaces `id` (or creates it) with `controller`, its step rate
    /// carried over from the running session so that a replace does not refill the
    /// rate's bucket. Its recording starts empty; [`Registry::swap_in`] carries the
    /// running one's over.
    fn replacement(&self, id: &str, controller: SessionController, info: SessionInfo) -> Arc<Hosted> {
        let step_rate = self.limits.step_rate(info.config.ts);
        let step_rate = match self.read().get(id) {
            Some(previous) => step_rate.carrying(&previous.step_rate),
            None => step_rate,
        };
        let recorder = Recorder::new(
            self.limits.recording_seconds,
            controller.controller(),
            ConfigChange::Configure,
        );
        new_hosted(controller, info, step_rate, recorder)
    }

    /// Writes `config` as session `id`'s with a stamp after the stored one's; returns
    /// the stamp written. Blocks.
    fn persist(&self, id: &str, config: &SessionConfig, stamp: Timestamp) -> Result<Timestamp, ServiceError> {
        let stamp = later_stamp(stamp, self.store.record(id).map_err(store_error)?.as_ref());
        self.write_config(id, config, &stamp.to_string())?;
        Ok(stamp)
    }

    /// Writes `config` as session `id`'s with `stamp`, as it stands. Blocks.
    fn write_config(&self, id: &str, config: &SessionConfig, stamp: &str) -> Result<(), ServiceError> {
        let json = serde_json::to_string(config).map_err(|error| ServiceError::Internal(error.to_string()))?;
        self.store.put(id, &json, stamp).map_err(store_error)?;
        Ok(())
    }

    /// Puts `hosted` in the map as session `id`, with the replaced session's recording
    /// (taken between two of its steps); returns whether it is new.
    fn swap_in(&self, id: &str, hosted: Arc<Hosted>) -> bool {
        let mut sessions = self.write();
        let previous = sessions.insert(id.to_string(), Arc::clone(&hosted));
        if let Some(previous) = &previous
            && let (Ok(mut old), Ok(mut new)) = (previous.lock(), hosted.lock())
        {
            let new = &mut *new;
            std::mem::swap(&mut new.recorder, &mut old.recorder);
            new.recorder
                .reconfigure(new.controller.controller(), ConfigChange::Configure);
        }
        self.publish_population(&sessions);
        previous.is_none()
    }

    /// Retunes session `id` from a SessionTune payload, between two steps: the tuned
    /// config is validated, checked against the memory budget and persisted, then its
    /// controller takes over the running one's memory under the session's lock (so no
    /// step in between is lost). A tune naming `plant`, `ts`, `np` or `nc` is refused as
    /// `bad_config` naming that field; a refused tune leaves the session untouched.
    /// Returns the new SessionInfo and the record for the other servers.
    pub async fn tune(
        self: &Arc<Self>,
        id: &str,
        payload: &[u8],
        stamp: Timestamp,
    ) -> Result<(SessionInfo, ConfigRecord), ServiceError> {
        let tune: SessionTune =
            decode_json(payload, MAX_PAYLOAD_BYTES).map_err(|error| match SessionTune::fixed_field(&error) {
                Some(field) => ServiceError::BadConfig(ConfigError::field(
                    field,
                    "a tune cannot change the model's dimensions or discretisation; replace the config with PUT",
                )),
                None => ServiceError::decode("tune", error),
            })?;
        let hosted = self.hosted(id)?;
        let _writing = self.config_writes.lock().await;
        let config = hosted.lock()?.info.config.tuned(&tune);
        let registry = Arc::clone(self);
        let owned_id = id.to_string();
        let tuned = tokio::task::spawn_blocking(move || {
            let tuned = Controller::new(&config).map_err(ServiceError::BadConfig)?;
            let info = tuned.info(&owned_id);
            // The budget is checked with the tuned controller's arrays and recording in
            // place of the running one's, before anything is persisted.
            let retuned_footprint = {
                let state = hosted.lock()?;
                footprint_of(&state.controller, 0) - state.controller.controller().footprint_bytes()
                    + tuned.footprint_bytes()
                    + Recorder::footprint_for(registry.limits.recording_seconds, &tuned)
            };
            registry.check_footprint(&owned_id, retuned_footprint)?;
            let stamp = registry.persist(&owned_id, &info.config, stamp)?;
            Ok::<_, ServiceError>((tuned, info, stamp))
        })
        .await
        .map_err(|error| ServiceError::Internal(error.to_string()))??;
        let (tuned, info, stamp) = tuned;
        self.retune_hosted(&*self.hosted(id)?, tuned, &info)?;
        tracing::info!(session = %id, "session retuned");
        let record = record_of(id, Some(info.config.clone()), stamp, true);
        Ok((info, record))
    }

    /// Hands `hosted`'s memory to the `tuned` controller under its lock.
    fn retune_hosted(&self, hosted: &Hosted, tuned: Controller, info: &SessionInfo) -> Result<(), ServiceError> {
        {
            let mut state = hosted.lock()?;
            let heavy = is_heavy(&tuned);
            state
                .controller
                .retune(tuned)
                .map_err(|_| ServiceError::Internal("the tuned controller has other dimensions".to_string()))?;
            state.info = info.clone();
            let state = &mut *state;
            state
                .recorder
                .reconfigure(state.controller.controller(), ConfigChange::Tune);
            hosted.heavy.store(heavy, Ordering::Relaxed);
            hosted.footprint_bytes.store(
                footprint_of(&state.controller, state.recorder.footprint_bytes()),
                Ordering::Relaxed,
            );
        }
        self.publish_population(&self.read());
        Ok(())
    }

    /// Removes session `id`, from the store first, leaving a tombstone stamped
    /// `stamp`. Returns the record for the other servers.
    pub async fn delete(self: &Arc<Self>, id: &str, stamp: Timestamp) -> Result<ConfigRecord, ServiceError> {
        self.hosted(id)?;
        let _writing = self.config_writes.lock().await;
        let registry = Arc::clone(self);
        let owned_id = id.to_string();
        let stamp = tokio::task::spawn_blocking(move || registry.bury(&owned_id, stamp))
            .await
            .map_err(|error| ServiceError::Internal(error.to_string()))??;
        if self.remove(id) {
            Ok(record_of(id, None, stamp, false))
        } else {
            Err(ServiceError::UnknownSession(id.to_string()))
        }
    }

    /// Deletes `id` from the store with a tombstone after the stored stamp; returns the
    /// tombstone's stamp. Blocks.
    fn bury(&self, id: &str, stamp: Timestamp) -> Result<Timestamp, ServiceError> {
        let stamp = later_stamp(stamp, self.store.record(id).map_err(store_error)?.as_ref());
        self.store.delete(id, &stamp.to_string()).map_err(store_error)?;
        Ok(stamp)
    }

    /// Takes session `id` out of the map; returns whether it was there.
    fn remove(&self, id: &str) -> bool {
        let mut sessions = self.write();
        let removed = sessions.remove(id).is_some();
        self.publish_population(&sessions);
        removed
    }

    /// Applies another server's write if it is newer than what this server holds (the
    /// last writer wins, by HLC stamp; deletes leave tombstones): a config replaces the
    /// session (a tune hands over the controller's memory when the dimensions allow), a
    /// delete removes it. Quotas are not checked: the server that accepted the write
    /// checked its own, and refusing here would lose an acknowledged config. Returns
    /// whether the record was newer.
    pub async fn apply(self: &Arc<Self>, record: ConfigRecord) -> Result<bool, ServiceError> {
        validate_session_id(&record.id).map_err(ServiceError::BadSessionId)?;
        let stamp = parse_stamp(&record.stamp).ok_or_else(|| {
            ServiceError::BadConfig(ConfigError::field("stamp", "not a zenoh timestamp <ntp64>/<id>"))
        })?;
        let _writing = self.config_writes.lock().await;
        let registry = Arc::clone(self);
        tokio::task::spawn_blocking(move || registry.apply_blocking(&record, stamp))
            .await
            .map_err(|error| ServiceError::Internal(error.to_string()))?
    }

    fn apply_blocking(&self, record: &ConfigRecord, stamp: Timestamp) -> Result<bool, ServiceError> {
        let stored = self.store.record(&record.id).map_err(store_error)?;
        if stored
            .as_ref()
            .and_then(|stored| stored.stamp.as_deref())
            .and_then(parse_stamp)
            .is_some_and(|stored| stored >= stamp)
        {
            return Ok(false);
        }
        let id = record.id.as_str();
        let Some(config) = &record.config else {
            self.store.delete(id, &record.stamp).map_err(store_error)?;
            self.remove(id);
            tracing::info!(session = %id, "session deleted by another server");
            return Ok(true);
        };
        let running = self.read().get(id).cloned();
        let retunable = match (&running, record.tune) {
            // The lock is released before the retune takes it again.
            (Some(hosted), true) => same_model(&hosted.lock()?.info.config, config),
            _ => false,
        };
        if let (true, Some(hosted)) = (retunable, &running) {
            let tuned = Controller::new(config).map_err(ServiceError::BadConfig)?;
            let info = tuned.info(id);
            self.write_config(id, &info.config, &record.stamp)?;
            self.retune_hosted(hosted, tuned, &info)?;
            tracing::info!(session = %id, "session retuned by another server");
            return Ok(true);
        }
        let (controller, info) = build(id, config)?;
        self.write_config(id, &info.config, &record.stamp)?;
        self.swap_in(id, self.replacement(id, controller, info));
        tracing::info!(session = %id, "session configured by another server");
        Ok(true)
    }

    /// Every record this server holds, configs and tombstones, for a joining server.
    pub fn records(&self) -> Result<Vec<ConfigRecord>, ServiceError> {
        let records = self
            .store
            .records()
            .map_err(|error| ServiceError::Internal(error.to_string()))?;
        Ok(records
            .into_iter()
            .filter_map(|record| {
                let config = match record.config {
                    Some(json) => Some(decode_json::<SessionConfig>(json.as_bytes(), usize::MAX).ok()?),
                    None => None,
                };
                Some(ConfigRecord {
                    id: record.id,
                    config,
                    // A record from before stamps orders as the oldest.
                    stamp: record.stamp.unwrap_or_else(|| "0/1".to_string()),
                    tune: false,
                })
            })
            .collect())
    }

    /// After the live set changed from `previous`: marks the sessions this server now
    /// owns and did not as taken over, so that each resumes from its edge's next
    /// Measurement as after a gap. Returns how many.
    pub fn take_over_from(&self, previous: &[String]) -> usize {
        let live = self.membership.live();
        let me = self.membership.self_id();
        let gained: Vec<Arc<Hosted>> = self
            .read()
            .iter()
            .filter(|(id, _)| owner_among(&live, id) == Some(me) && owner_among(previous, id) != Some(me))
            .map(|(_, hosted)| Arc::clone(hosted))
            .collect();
        for hosted in &gained {
            if let Ok(mut state) = hosted.lock() {
                state.controller.take_over();
                let config = state.info.config.clone();
                state.recorder.log_change(ConfigChange::TakeOver, config);
            }
        }
        gained.len()
    }

    /// Every live server with how many of this server's sessions it owns.
    pub fn owners(&self) -> Vec<ClusterServer> {
        let live = self.membership.live();
        let mut counts = vec![0; live.len()];
        for id in self.read().keys() {
            if let Some(slot) = owner_among(&live, id).and_then(|owner| live.iter().position(|s| s == owner)) {
                counts[slot] += 1;
            }
        }
        live.iter()
            .zip(counts)
            .map(|(id, sessions)| ClusterServer {
                id: id.clone(),
                sessions,
            })
            .collect()
    }

    /// The current config of session `id`, with all defaults filled in.
    pub fn config(&self, id: &str) -> Result<SessionConfig, ServiceError> {
        Ok(self.hosted(id)?.lock()?.info.config.clone())
    }

    /// The SessionInfo of `id` with live statistics.
    pub fn status(&self, id: &str) -> Result<SessionStatus, ServiceError> {
        let hosted = self.hosted(id)?;
        let state = hosted.lock()?;
        let mut stats = state.stats();
        stats.last_command = stats.last_command.map(|command| self.signed(command));
        Ok(SessionStatus {
            info: state.info.clone(),
            stats,
            owner: self.membership.owner_of(id),
        })
    }

    /// Every session with its counters, ordered by id.
    pub fn list(&self) -> SessionList {
        let now_ns = unix_ns();
        let sessions: Vec<(String, Arc<Hosted>)> = self
            .read()
            .iter()
            .map(|(id, hosted)| (id.clone(), Arc::clone(hosted)))
            .collect();
        let sessions = sessions
            .into_iter()
            .filter_map(|(id, hosted)| {
                let state = hosted.lock().ok()?;
                Some(SessionListEntry {
                    steps: state.steps,
                    errors: state.errors,
                    activity: state.activity(now_ns),
                    spectral_radius: state.info.spectral_radius,
                    warnings: state.info.warnings.clone(),
                    owner: self.membership.owner_of(&id),
                    id,
                })
            })
            .collect();
        SessionList { sessions }
    }

    /// Forgets the controller state of `id`: the next step takes Δx = 0, u(k−1) = 0, and
    /// any seq is accepted.
    pub fn reset(&self, id: &str) -> Result<(), ServiceError> {
        let hosted = self.hosted(id)?;
        let mut state = hosted.lock()?;
        state.controller.reset();
        let config = state.info.config.clone();
        state.recorder.log_change(ConfigChange::Reset, config);
        Ok(())
    }

    /// Counts a refusal in the metrics and pairs it with the seq, for the error reply.
    fn refused(&self, seq: Option<u64>, error: ServiceError) -> Refused {
        self.metrics.record_error(error.code());
        Refused { seq, error }
    }

    /// Decodes a Measurement payload and steps the session a lookup found, here on the
    /// calling thread, or refuses the lookup's error. For ordinary sessions; see
    /// [`Registry::step_on_pool`].
    pub fn step_found(
        &self,
        found: Result<Arc<Hosted>, ServiceError>,
        payload: &[u8],
        transport: Transport,
    ) -> Result<EncodedCommand, Refused> {
        let hosted = found.map_err(|error| self.refused(None, error))?;
        self.step_payload(&hosted, payload, transport)
    }

    /// Decodes a Measurement payload and steps `hosted`.
    fn step_payload(&self, hosted: &Hosted, payload: &[u8], transport: Transport) -> Result<EncodedCommand, Refused> {
        let received_ns = unix_ns();
        let measurement: Measurement = match decode_json(payload, MAX_PAYLOAD_BYTES) {
            Ok(measurement) => measurement,
            Err(error) => {
                let error = ServiceError::decode("Measurement", error);
                if let Ok(mut state) = hosted.lock() {
                    state.count_error(error.code());
                }
                return Err(self.refused(None, error));
            }
        };
        let seq = measurement.seq;
        self.step_hosted(hosted, &measurement, payload, received_ns, transport)
            .map_err(|error| self.refused(Some(seq), error))
    }

    /// Decodes a Measurement payload and steps session `id`, on the right pool: inline
    /// for ordinary sessions, on the blocking pool for sessions whose worst-case step is
    /// heavy (large QPs), so that no async worker stalls.
    pub async fn step_on_pool(
        registry: &Arc<Registry>,
        id: &str,
        payload: Vec<u8>,
        transport: Transport,
    ) -> Result<EncodedCommand, Refused> {
        let hosted = match registry.hosted(id) {
            Ok(hosted) if hosted.is_heavy() => hosted,
            found => return registry.step_found(found, &payload, transport),
        };
        let registry = Arc::clone(registry);
        tokio::task::spawn_blocking(move || registry.step_payload(&hosted, &payload, transport))
            .await
            .unwrap_or_else(|error| {
                Err(Refused {
                    seq: None,
                    error: ServiceError::Internal(error.to_string()),
                })
            })
    }

    /// Steps `hosted` with a Measurement received at `received_ns` (decoded from
    /// `payload`), applying the seq rules: a repeat of the last seq gets the same
    /// Command, an older seq is stale, and after a gap in seq the step takes Δx = 0. A
    /// refused Measurement leaves the controller untouched. An answered one goes into
    /// the session's recording as its payload, with the Command as it is sent.
    fn step_hosted(
        &self,
        hosted: &Hosted,
        measurement: &Measurement,
        payload: &[u8],
        received_ns: u64,
        transport: Transport,
    ) -> Result<EncodedCommand, ServiceError> {
        if let Err(over) = hosted.step_rate.admit(self.clock.now_ns()) {
            let error = ServiceError::RateLimited {
                per_second: hosted.step_rate.per_second().unwrap_or(f64::INFINITY),
                burst: self.limits.step_burst,
                retry_after: over.retry_after,
            };
            hosted.lock()?.count_error(error.code());
            return Err(error);
        }
        let mut state = hosted.lock()?;
        let command = match state.controller.answer(measurement) {
            // A repeated seq: the same Command again, nothing solved, nothing counted.
            Ok(answer) if answer.replayed => return Ok(EncodedCommand(encode_json(&self.signed(answer.command)))),
            Ok(answer) => self.signed(answer.command),
            Err(refusal) => {
                let error = match refusal {
                    Refusal::Stale { seq, last } => ServiceError::StaleMeasurement { seq, last },
                    Refusal::Step(error) => ServiceError::BadMeasurement(error),
                };
                state.count_error(error.code());
                return Err(error);
            }
        };
        let solve_ns = command.solve_ns;
        state.steps += 1;
        state.record_solve(solve_ns);
        if let Some(slot) = SolveStatus::ALL.iter().position(|status| *status == command.status) {
            state.statuses[slot] += 1;
        }
        let encoded = encode_json(&command);
        let sent_ns = unix_ns();
        state.last_step_ns = Some(sent_ns);
        state.recorder.push(payload, received_ns, &encoded, sent_ns);
        drop(state);
        self.metrics.record_step(transport, solve_ns);
        Ok(EncodedCommand(encoded))
    }

    /// The recording of session `id`: its last samples and the configuration changes
    /// among them. The samples are shared under the session's lock and copied after.
    pub fn recording(&self, id: &str) -> Result<Recording, ServiceError> {
        let snapshot = self.hosted(id)?.lock()?.recorder.snapshot();
        Ok(snapshot.recording())
    }

    /// The live view of session `id` from sample index `from` on (0 at first): the
    /// samples since, decimated to [`MAX_LIVE_POINTS`], with the counters; and the index
    /// to ask from next.
    pub fn live(&self, id: &str, from: u64) -> Result<(LiveUpdate, u64), ServiceError> {
        let hosted = self.hosted(id)?;
        let (steps, errors, samples, next, c) = {
            let state = hosted.lock()?;
            let (samples, next) = state.recorder.since(from, MAX_LIVE_POINTS);
            let c = state.controller.controller().output_matrix().clone();
            (state.steps, state.errors, samples, next, c)
        };
        let points = samples
            .iter()
            .filter_map(|step| {
                let (command, measurement) = (step.command.as_ref()?, &step.measurement);
                let x = command
                    .state_estimate
                    .clone()
                    .unwrap_or_else(|| measurement.state.clone());
                let y = (0..c.nrows())
                    .map(|i| (0..c.ncols().min(x.len())).map(|j| c[(i, j)] * x[j]).sum())
                    .collect();
                Some(LivePoint {
                    seq: measurement.seq,
                    at_ms: step.received_ns as f64 * 1e-6,
                    y,
                    r: measurement.reference.leading(c.nrows()).to_vec(),
                    x,
                    u: command.u.clone(),
                    du: command.du.clone(),
                    solve_us: command.solve_ns as f64 * 1e-3,
                    status: command.status,
                })
            })
            .collect();
        let update = LiveUpdate {
            steps,
            errors,
            now_ms: unix_ns() as f64 * 1e-6,
            points,
        };
        Ok((update, next))
    }

    /// `command` with this server's zenoh id as its `server`.
    fn signed(&self, mut command: Command) -> Command {
        command.server = Some(self.membership.self_id().to_string());
        command
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn registry(label: &str) -> (Arc<Registry>, std::path::PathBuf) {
        let dir = std::env::temp_dir().join(format!("zmpc-registry-{label}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let store = Arc::new(Store::open(&dir).expect("store"));
        let registry = Registry::restore(
            store,
            Arc::new(Metrics::default()),
            Limits::default(),
            Arc::new(Membership::new("7e57")),
        )
        .expect("registry");
        (Arc::new(registry), dir)
    }

    fn record(config: Option<SessionConfig>, time: u64, id: u8) -> ConfigRecord {
        let id = zenoh::time::TimestampId::try_from([id]).expect("id");
        record_of("a", config, Timestamp::new(NTP64(time), id), false)
    }

    fn with_np(np: usize) -> Option<SessionConfig> {
        Some(SessionConfig {
            np,
            ..SessionConfig::default()
        })
    }

    #[tokio::test(flavor = "multi_thread")]
    async fn a_recording_counts_in_the_memory_budget() {
        let open = |label: &str, recording_seconds: f64| {
            let dir = std::env::temp_dir().join(format!("zmpc-registry-{label}-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&dir);
            let limits = Limits {
                session_memory_bytes: 1 << 20,
                recording_seconds,
                ..Limits::default()
            };
            let store = Arc::new(Store::open(&dir).expect("store"));
            let membership = Arc::new(Membership::new("7e57"));
            let registry =
                Registry::restore(store, Arc::new(Metrics::default()), limits, membership).expect("registry");
            (Arc::new(registry), dir)
        };
        let stamp = || Timestamp::new(NTP64(1), zenoh::time::TimestampId::try_from([1]).expect("id"));
        // With 60 s recordings, one paper session (about 0.68 MB) fits in 1 MiB, a
        // second does not.
        let (recorded, dir) = open("budget-recorded", 60.0);
        recorded.configure("a", b"{}", stamp()).await.expect("the first fits");
        let refused = recorded
            .configure("b", b"{}", stamp())
            .await
            .expect_err("the second does not");
        assert_eq!(refused.code(), ErrorCode::QuotaExceeded);
        std::fs::remove_dir_all(&dir).expect("clean up");
        // Without, both fit.
        let (unrecorded, dir) = open("budget-unrecorded", 0.0);
        for id in ["a", "b"] {
            unrecorded.configure(id, b"{}", stamp()).await.expect("fits");
        }
        std::fs::remove_dir_all(&dir).expect("clean up");
    }

    #[tokio::test(flavor = "multi_thread")]
    async fn the_last_writer_wins_and_tombstones_count_as_writes() {
        let (registry, dir) = registry("lww");
        assert!(registry.apply(record(with_np(12), 50, 1)).await.expect("applies"));
        assert!(
            !registry.apply(record(with_np(13), 30, 1)).await.expect("older"),
            "an older write loses"
        );
        // Equal times order by the writer's id.
        assert!(registry.apply(record(with_np(14), 50, 2)).await.expect("tie"));
        assert!(!registry.apply(record(with_np(15), 50, 1)).await.expect("tie"));
        assert_eq!(registry.config("a").expect("kept").np, 14);
        assert!(!registry.apply(record(None, 40, 1)).await.expect("older delete"));
        assert!(registry.contains("a"));
        assert!(registry.apply(record(None, 60, 1)).await.expect("delete"));
        assert!(!registry.contains("a"));
        // The tombstone outranks a late, older put.
        assert!(!registry.apply(record(with_np(16), 55, 3)).await.expect("late put"));
        assert!(!registry.contains("a"));
        let records = registry.records().expect("records");
        assert_eq!(records.len(), 1);
        assert!(records[0].config.is_none());
        // A local write after the tombstone stamps later than it, even from a clock
        // that lags.
        let lagging = Timestamp::new(NTP64(10), zenoh::time::TimestampId::try_from([9]).expect("id"));
        let (_, created, written) = registry.configure("a", b"{}", lagging).await.expect("configure");
        assert!(created);
        let written: Timestamp = written.stamp.parse().expect("stamp");
        assert!(written.get_time().0 > 60);
        std::fs::remove_dir_all(&dir).expect("clean up");
    }
}
